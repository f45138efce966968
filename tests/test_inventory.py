"""Tests of relight.inventory: decodable photos, their masks and their cameras."""

import json
import re
from pathlib import Path

import numpy as np
import pytest

from relight.cameras import pinhole_view, write_colmap_text
from relight.imageio import ImageError, write_exr, write_mask, write_png
from relight.inventory import (
    InventoryError,
    build_inventory,
    thumbnail,
    thumbnail_difference,
    write_inventory,
)

from .conftest import SHARED_DATA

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


def _shaded_sphere(light, size=192, albedo=(0.7, 0.5, 0.3)):
    """8-bit sRGB image of a Lambertian sphere lit from ``light`` (a synthetic photo)."""
    from relight.linearise import linear_to_srgb

    y, x = np.mgrid[-1 : 1 : size * 1j, -1 : 1 : size * 1j]
    inside = x * x + y * y < 1
    normal = np.stack([x, -y, np.sqrt(np.clip(1 - x * x - y * y, 0, 1))], axis=-1)
    light = np.asarray(light, dtype=float) / np.linalg.norm(light)
    shade = np.clip(normal @ light, 0, 1) * inside
    rgb = 0.05 + 0.9 * shade[..., None] * np.asarray(albedo)
    return np.rint(255 * linear_to_srgb(rgb.astype(np.float32))).astype(np.uint8)


def _reencode(src, dst, quality, scale=1.0):
    from PIL import Image

    im = Image.open(src).convert("RGB")
    if scale != 1.0:
        im = im.resize((round(im.width * scale), round(im.height * scale)), Image.LANCZOS)
    im.save(dst, "JPEG", quality=quality)


class TestDuplicates:
    """Photos that add no new information: identical bytes, the same view and light."""

    @pytest.fixture
    def spheres(self, tmp_path):
        folder = tmp_path / "photos"
        write_png(folder / "a.png", _shaded_sphere([0.3, 0.4, 1.0]))
        # same view, a light 20 degrees away: a different photo
        write_png(folder / "b.png", _shaded_sphere([0.65, 0.4, 0.9]))
        return folder

    def test_distinct_synthetic_photos_kept(self, spheres):
        inv = build_inventory(spheres)
        assert [p["stem"] for p in inv["photos"]] == ["a", "b"] and inv["skipped"] == []
        assert all(len(p["sha256"]) == 64 for p in inv["photos"])

    def test_byte_identical_copy_skipped(self, spheres, caplog):
        (spheres / "c.png").write_bytes((spheres / "a.png").read_bytes())
        with caplog.at_level("WARNING", logger="relight.inventory"):
            inv = build_inventory(spheres)
        assert [p["stem"] for p in inv["photos"]] == ["a", "b"]
        assert inv["skipped"] == [
            {
                "path": str(spheres / "c.png"),
                "reason": "byte-identical to a.png (kept)",
                "duplicate_of": str(spheres / "a.png"),
                "difference": 0.0,
            }
        ]
        assert re.search(r"c\.png: byte-identical to a\.png", caplog.text)

    @pytest.mark.parametrize(("quality", "scale"), [(95, 1.0), (40, 1.0), (85, 0.5)])
    def test_reencoded_copy_skipped(self, spheres, caplog, quality, scale):
        _reencode(spheres / "b.png", spheres / "b_copy.jpg", quality, scale)
        with caplog.at_level("WARNING", logger="relight.inventory"):
            inv = build_inventory(spheres)
        assert [p["stem"] for p in inv["photos"]] == ["a", "b"]
        (dup,) = inv["skipped"]
        assert dup["path"] == str(spheres / "b_copy.jpg")
        assert dup["duplicate_of"] == str(spheres / "b.png")
        assert 0 < dup["difference"] < 0.03
        assert "b_copy.jpg" in caplog.text and "same view and light as b.png" in caplog.text

    def test_threshold_none_keeps_near_duplicates(self, spheres):
        _reencode(spheres / "b.png", spheres / "b_copy.jpg", 95)
        inv = build_inventory(spheres, duplicate_threshold=None)
        assert [p["stem"] for p in inv["photos"]] == ["a", "b", "b_copy"]

    def test_other_exposure_kept(self, spheres):
        # the same view and light at 0.7x the exposure: kept (the brighter may clip, the
        # darker not), only a scale of less than the threshold counts as the same photo
        darker = (_shaded_sphere([0.3, 0.4, 1.0]).astype(float) / 255) ** 2.2 * 0.7
        write_png(spheres / "c.png", np.rint(255 * darker ** (1 / 2.2)).astype(np.uint8))
        assert len(build_inventory(spheres)["photos"]) == 3

    def test_bad_threshold(self, spheres):
        with pytest.raises(ValueError, match="duplicate_threshold=-1 but expected"):
            build_inventory(spheres, duplicate_threshold=-1)

    def test_inventory_json_lists_the_duplicate(self, spheres, tmp_path):
        (spheres / "c.png").write_bytes((spheres / "a.png").read_bytes())
        out = tmp_path / "inventory.json"
        write_inventory(out, build_inventory(spheres))
        data = json.loads(out.read_text())
        assert [s["duplicate_of"] for s in data["skipped"]] == [str(spheres / "a.png")]


class TestThumbnail:
    def test_shape_and_linear_mean(self):
        from relight.imageio import Photo

        pixels = np.full((30, 120, 3), 0.5, np.float32)
        photo = Photo(path=Path("t.png"), pixels=pixels, is_float=False, bit_depth=8)
        thumb = thumbnail(photo, "srgb", side=16)
        assert thumb.shape == (4, 16, 3) and thumb.dtype == np.float32
        np.testing.assert_allclose(thumb, 0.21404, atol=1e-4)  # sRGB 0.5 decoded
        np.testing.assert_allclose(thumbnail(photo, "linear", side=16), 0.5, atol=1e-6)

    def test_float_photo_not_decoded_and_cleaned(self):
        from relight.imageio import Photo

        pixels = np.full((8, 8, 3), 2.0, np.float32)
        pixels[0, 0] = np.nan
        pixels[0, 1] = -1.0
        photo = Photo(path=Path("t.png"), pixels=pixels, is_float=True, bit_depth=32)
        thumb = thumbnail(photo, "linear", side=8)
        assert np.isfinite(thumb).all() and thumb.min() == 0.0 and thumb.max() == 2.0

    def test_bad_arguments(self):
        from relight.imageio import Photo

        photo = Photo(
            path=Path("t.png"), pixels=np.zeros((4, 4, 3), np.float32), is_float=False, bit_depth=8
        )
        with pytest.raises(ValueError, match="encoding='gamma' but expected"):
            thumbnail(photo, "gamma")
        with pytest.raises(ValueError, match="side=0 but expected"):
            thumbnail(photo, side=0)

    def test_difference_by_hand(self):
        a = np.ones((2, 2, 3))
        assert thumbnail_difference(a, a) == 0.0
        assert thumbnail_difference(a, 1.1 * a) == pytest.approx(0.1 / 1.05)
        assert thumbnail_difference(a, np.ones((2, 3, 3))) == np.inf
        assert thumbnail_difference(0 * a, 0 * a) == 0.0


@pytest.mark.slow
@pytest.mark.slow
@pytest.mark.skipif(not (SHARED_DATA / "liberty" / "images").is_dir(), reason="no Liberty data")
class TestDuplicatesOnLiberty:
    """The threshold against real photos: 135 Internet photos of the Statue of Liberty."""

    def test_no_liberty_photo_is_a_duplicate_and_a_reencoded_copy_is(self, tmp_path):
        import shutil

        src = sorted((SHARED_DATA / "liberty" / "images").iterdir())
        folder = tmp_path / "photos"
        folder.mkdir()
        for f in src:
            (folder / f.name).symlink_to(f)
        # a copy of one photo at JPEG quality 40: a user's second download of the same photo
        _reencode(src[3], folder / "zz_copy.jpg", 40)
        shutil.copy(src[5], folder / "zz_same_bytes.jpg")
        inv = build_inventory(folder)
        assert len(inv["photos"]) == len(src)
        dups = {Path(s["path"]).name: Path(s["duplicate_of"]).name for s in inv["skipped"]}
        assert dups == {"zz_copy.jpg": src[3].name, "zz_same_bytes.jpg": src[5].name}
