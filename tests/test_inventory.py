"""Tests of relight.inventory: decodable photos, their masks and their cameras."""

import json
import re

import numpy as np
import pytest

from relight.cameras import pinhole_view, write_colmap_text
from relight.imageio import ImageError, write_exr, write_mask, write_png
from relight.inventory import InventoryError, build_inventory, write_inventory

# (stem, width, height): distinct sizes so that a mix-up of photos shows
PHOTOS = [("a", 16, 12), ("b", 20, 10), ("c", 9, 14)]


def _photo(rng, w, h):
    return rng.integers(0, 256, size=(h, w, 3), dtype=np.uint8)


@pytest.fixture
def photos(tmp_path):
    folder = tmp_path / "photos"
    rng = np.random.default_rng(0)
    for stem, w, h in PHOTOS:
        write_png(folder / f"{stem}.png", _photo(rng, w, h))
    return folder


def _write_masks(folder, sizes, suffix=".png"):
    rng = np.random.default_rng(1)
    for stem, w, h in sizes:
        mask = rng.uniform(size=(h, w)) > 0.5
        if suffix == ".exr":
            write_exr(folder / f"{stem}.exr", mask.astype(np.float32), channels=("Y",))
        else:
            write_mask(folder / f"{stem}{suffix}", mask)


def _cameras(folder, names):
    views = [
        pinhole_view(
            n,
            width=16,
            height=12,
            focal=20.0,
            cam_from_world=np.column_stack([np.eye(3), [0.1 * i, 0.0, 3.0]]),
        )
        for i, n in enumerate(names)
    ]
    write_colmap_text(folder, views)
    return folder


class TestBuildInventory:
    def test_good_photos(self, photos):
        inv = build_inventory(photos)
        assert inv["skipped"] == []
        assert inv["photos_dir"] == str(photos.resolve())
        assert [p["stem"] for p in inv["photos"]] == ["a", "b", "c"]
        for entry, (stem, w, h) in zip(inv["photos"], PHOTOS, strict=True):
            assert entry["name"] == f"{stem}.png"
            assert entry["path"] == str((photos / f"{stem}.png").resolve())
            assert (entry["width"], entry["height"]) == (w, h)
            assert entry["mask"] is None

    def test_hidden_and_other_files_ignored(self, photos):
        (photos / "notes.txt").write_text("not a photo")
        write_png(photos / ".hidden.png", _photo(np.random.default_rng(2), 10, 10))
        inv = build_inventory(photos)
        assert [p["stem"] for p in inv["photos"]] == ["a", "b", "c"]
        assert inv["skipped"] == []

    def test_corrupt_photo_skipped(self, photos):
        (photos / "x.png").write_bytes(np.random.default_rng(3).bytes(500))
        inv = build_inventory(photos, on_unreadable="skip")
        assert [p["stem"] for p in inv["photos"]] == ["a", "b", "c"]
        assert len(inv["skipped"]) == 1
        skipped = inv["skipped"][0]
        assert skipped["path"] == str(photos / "x.png")
        assert "x.png" in skipped["reason"]

    def test_truncated_photo_skipped(self, photos):
        data = (photos / "b.png").read_bytes()
        (photos / "b.png").write_bytes(data[: len(data) // 2])
        inv = build_inventory(photos)
        assert [p["stem"] for p in inv["photos"]] == ["a", "c"]
        assert [s["path"] for s in inv["skipped"]] == [str(photos / "b.png")]

    def test_corrupt_photo_fails(self, photos):
        (photos / "x.png").write_bytes(np.random.default_rng(3).bytes(500))
        with pytest.raises(ImageError, match=r"x\.png"):
            build_inventory(photos, on_unreadable="fail")

    def test_bad_on_unreadable(self, photos):
        with pytest.raises(
            ValueError, match=r"on_unreadable='ignore' but expected 'skip' or 'fail'"
        ):
            build_inventory(photos, on_unreadable="ignore")

    def test_empty_folder(self, tmp_path):
        (tmp_path / "readme.txt").write_text("no photos here")
        with pytest.raises(InventoryError, match="no photos"):
            build_inventory(tmp_path)

    def test_all_unreadable(self, tmp_path):
        rng = np.random.default_rng(4)
        for name in ("p.png", "q.jpg"):
            (tmp_path / name).write_bytes(rng.bytes(300))
        with pytest.raises(InventoryError, match=r"none of the 2 photos is usable.*p\.png"):
            build_inventory(tmp_path)

    def test_too_small_photo_skipped(self, photos):
        write_png(photos / "tiny.png", _photo(np.random.default_rng(5), 4, 4))
        inv = build_inventory(photos)
        assert len(inv["photos"]) == 3
        assert inv["skipped"][0]["path"].endswith("tiny.png")
        assert "minimum" in inv["skipped"][0]["reason"]

    def test_shared_stem_is_an_error(self, photos):
        (photos / "a.tif").write_bytes((photos / "a.png").read_bytes())
        with pytest.raises(InventoryError, match=r"a\.png and a\.tif share the name 'a'"):
            build_inventory(photos)


class TestMasks:
    def test_each_photo_paired(self, photos, tmp_path):
        masks = tmp_path / "masks"
        _write_masks(masks, PHOTOS)
        inv = build_inventory(photos, masks_dir=masks)
        for entry in inv["photos"]:
            assert entry["mask"] == str((masks / f"{entry['stem']}.png").resolve())

    def test_mask_of_another_suffix(self, photos, tmp_path):
        masks = tmp_path / "masks"
        _write_masks(masks, PHOTOS, suffix=".exr")
        inv = build_inventory(photos, masks_dir=masks)
        assert [e["mask"] for e in inv["photos"]] == [
            str((masks / f"{s}.exr").resolve()) for s, _, _ in PHOTOS
        ]

    def test_orphan_mask(self, photos, tmp_path):
        masks = tmp_path / "masks"
        _write_masks(masks, [*PHOTOS, ("zzz", 16, 12)])
        with pytest.raises(InventoryError, match=re.escape(str(masks / "zzz.png"))):
            build_inventory(photos, masks_dir=masks)

    def test_photo_without_mask(self, photos, tmp_path):
        masks = tmp_path / "masks"
        _write_masks(masks, [PHOTOS[0], PHOTOS[2]])
        with pytest.raises(InventoryError, match=re.escape(str(photos / "b.png")) + ": no mask"):
            build_inventory(photos, masks_dir=masks)

    def test_mask_of_wrong_size(self, photos, tmp_path):
        masks = tmp_path / "masks"
        _write_masks(masks, [PHOTOS[0], ("b", 10, 20), PHOTOS[2]])
        with pytest.raises(ImageError, match=re.escape(str(masks / "b.png")) + ": mask is 10 x 20"):
            build_inventory(photos, masks_dir=masks)


class TestCameras:
    def test_photo_not_in_model_skipped(self, photos, tmp_path):
        cams = _cameras(tmp_path / "sparse", ["a.png", "c.png"])
        inv = build_inventory(photos, cameras_dir=cams)
        assert [p["name"] for p in inv["photos"]] == ["a.png", "c.png"]
        assert inv["skipped"] == [
            {"path": str(photos / "b.png"), "reason": "not in the camera model"}
        ]

    def test_camera_without_photo_is_a_warning(self, photos, tmp_path, caplog):
        cams = _cameras(tmp_path / "sparse", ["a.png", "b.png", "c.png", "d.png"])
        with caplog.at_level("WARNING", logger="relight.inventory"):
            inv = build_inventory(photos, cameras_dir=cams)
        assert len(inv["photos"]) == 3
        assert "camera d.png has no photo" in caplog.text

    def test_no_photo_in_model(self, photos, tmp_path):
        cams = _cameras(tmp_path / "sparse", ["other.png"])
        with pytest.raises(InventoryError, match="not in the camera model"):
            build_inventory(photos, cameras_dir=cams)


class TestEncoding:
    @pytest.fixture
    def with_exr(self, photos):
        rgb = np.random.default_rng(7).uniform(0, 4, size=(11, 13, 3)).astype(np.float32)
        write_exr(photos / "d.exr", rgb)
        return photos

    def test_exr_in_srgb_scene(self, with_exr):
        with pytest.raises(InventoryError, match=r"d\.exr: .*encoding: srgb"):
            build_inventory(with_exr, encoding="srgb")

    def test_exr_in_linear_scene(self, with_exr):
        inv = build_inventory(with_exr, encoding="linear")
        d = inv["photos"][-1]
        assert (d["name"], d["width"], d["height"]) == ("d.exr", 13, 11)
        assert len(inv["photos"]) == 4


class TestWriteInventory:
    def test_json_round_trip(self, photos, tmp_path):
        masks = tmp_path / "masks"
        _write_masks(masks, [*PHOTOS, ("x", 16, 12)])
        (photos / "x.png").write_bytes(b"\x89PNG broken")
        inv = build_inventory(photos, masks_dir=masks)
        out = tmp_path / "out" / "inventory.json"
        out.parent.mkdir()
        write_inventory(out, inv)
        assert json.loads(out.read_text()) == inv
        assert out.read_text().endswith("\n")
        assert sorted(p.name for p in out.parent.iterdir()) == ["inventory.json"]
