"""Bad input, file by file and through the workflow: each gives an error naming what is wrong.

The corpus is generated into ``tmp_path`` by :mod:`tests.badinputs` (seeded). Library calls must
raise the package's error with a message that starts with, or names, the file; workflow runs
must stop with that message on stderr and without a Python traceback of our code.
"""

from __future__ import annotations

import json
import logging
import re
from pathlib import Path

import numpy as np
import pytest
import yaml

from relight.imageio import MIN_SIZE, ImageError, atomic_path, read_photo
from relight.inventory import InventoryError, build_inventory, check_photo_folder
from relight.linearise import Encoding, LineariseOptions, linearise
from relight.mesh import MeshError, load_mesh
from relight.scene import SceneError, load_scene, resolve_scene

from . import badinputs
from .conftest import ROOT, run_snakemake

SCHEMA = yaml.safe_load((ROOT / "workflow/schemas/scene.schema.yaml").read_text())
SCENES = ROOT / "config" / "scenes"
TRACEBACK = "Traceback (most recent call last)"

# What each refused photo must say, after "<path>: ".
REFUSED_MESSAGES = {
    "corrupt_jpeg": r"cannot decode JPEG: corrupt data, the decoder had to make up pixels "
    r"\(Corrupt JPEG data",
    "corrupt_jpeg_header": r"cannot decode: not a readable JPEG, PNG or TIFF \(unknown content\)",
    "truncated_jpeg": r"cannot decode JPEG: truncated or corrupt data",
    "truncated_png": r"cannot decode PNG: truncated or corrupt data",
    "zero_byte": r"empty file \(0 bytes\)",
    "huge_png": r"the header claims 10000000000 pixels, more than max_pixels=100000000; "
    r"refused before decoding",
    "tiny_png": rf"4 x 4 pixels is smaller than the minimum {MIN_SIZE} x {MIN_SIZE}",
}


def _case(name: str, folder: Path) -> Path:
    return badinputs.write_case(name, folder, seed=3)


class TestReadPhotoCorpus:
    """``relight.imageio.read_photo`` on each file of the corpus."""

    @pytest.mark.parametrize("name", sorted(badinputs.REFUSED))
    def test_refused_with_the_file_named(self, tmp_path, name):
        path = _case(name, tmp_path)
        with pytest.raises(ImageError, match="^" + re.escape(f"{path}: ") + REFUSED_MESSAGES[name]):
            read_photo(path)

    def test_corpus_covers_every_refused_case(self):
        assert set(REFUSED_MESSAGES) == set(badinputs.REFUSED)

    def test_harmless_decoder_warning_is_not_an_error(self, tmp_path, caplog):
        # Stray bytes before a marker: libjpeg warns "extraneous bytes", the pixels are whole.
        rgb = badinputs.smooth_rgb(np.random.default_rng(5), 64, 64)
        data = badinputs.jpeg_bytes(rgb)
        path = tmp_path / "extra.jpg"
        sos = data.index(b"\xff\xda")
        path.write_bytes(data[:sos] + b"\x00\x01" + data[sos:])
        clean = tmp_path / "clean.jpg"
        clean.write_bytes(data)
        with caplog.at_level(logging.WARNING, logger="relight.imageio"):
            photo = read_photo(path)
        np.testing.assert_array_equal(photo.pixels, read_photo(clean).pixels)
        assert "extraneous bytes" in caplog.text and str(path) in caplog.text

    def test_png16_read_as_16_bit(self, tmp_path):
        path = _case("png16", tmp_path)
        codes = np.random.default_rng(3).integers(0, 65536, size=(32, 32, 3), dtype=np.uint16)
        photo = read_photo(path)
        assert photo.bit_depth == 16 and not photo.is_float
        np.testing.assert_array_equal(photo.pixels, codes.astype(np.float32) / 65535)
        assert len(np.unique(photo.pixels)) > 256  # finer than 8 bits

    def test_cmyk_jpeg_comes_out_rgb(self, tmp_path):
        path = _case("cmyk_jpeg", tmp_path)
        rgb = badinputs.smooth_rgb(np.random.default_rng(3))
        photo = read_photo(path)
        assert photo.shape == (32, 32) and photo.bit_depth == 8
        # CMYK round trip through JPEG at quality 95: a few code values
        assert np.abs(photo.pixels * 255 - rgb).mean() < 4

    def test_grayscale_replicated_to_rgb(self, tmp_path):
        path = _case("gray_png", tmp_path)
        gray = badinputs.smooth_rgb(np.random.default_rng(3))[..., 0]
        photo = read_photo(path)
        for c in range(3):
            np.testing.assert_array_equal(photo.pixels[..., c] * 255, gray)

    def test_nan_and_inf_exr_masked_out(self, tmp_path):
        photo = read_photo(_case("nan_exr", tmp_path))
        assert np.isnan(photo.pixels).sum() == 1 and np.isinf(photo.pixels).sum() == 2
        out = linearise(photo, None, LineariseOptions(encoding=Encoding.LINEAR))
        bad = np.zeros((32, 32), bool)
        bad[1, 2] = bad[3, 4] = bad[5, 6] = bad[7, 8] = True
        np.testing.assert_array_equal(~out.valid, bad)
        assert out.stats["invalid"] == 4 and np.isfinite(out.rgb).all()
        assert (out.rgb[bad] == 0).all()

    def test_float_photo_in_srgb_scene_is_an_error(self, tmp_path):
        photo = read_photo(_case("nan_exr", tmp_path))
        with pytest.raises(ValueError, match=re.escape(f"{photo.path}: a float image")):
            linearise(photo, None, LineariseOptions(encoding=Encoding.SRGB))

    def test_reading_never_modifies_the_file(self, tmp_path):
        for name in badinputs.PHOTO_CASES:
            path = _case(name, tmp_path)
            before = path.read_bytes()
            try:
                read_photo(path)
            except ImageError:
                pass
            assert path.read_bytes() == before, name


class TestInventoryCorpus:
    """``relight.inventory``: bad photos among good ones, masks that do not pair up."""

    @pytest.fixture
    def folder(self, tmp_path):
        scene = badinputs.given_scene(tmp_path / "data", masks=False)
        photos = scene.parent / "photos"
        for name in badinputs.REFUSED:
            _case(name, photos)
        for name in ("cmyk_jpeg", "png16", "gray_png"):
            _case(name, photos)
        return photos

    def test_refused_photos_skipped_with_reason(self, folder):
        inv = build_inventory(folder)
        skipped = {Path(s["path"]).stem: s["reason"] for s in inv["skipped"]}
        assert set(skipped) == set(badinputs.REFUSED)
        for stem, reason in skipped.items():
            assert re.match(
                re.escape(str(folder / stem)) + r"\.\w+: " + REFUSED_MESSAGES[stem], reason
            )
        used = sorted(p["stem"] for p in inv["photos"])
        assert used == ["cmyk_jpeg", "gray_png", "png16", "view_000", "view_001", "view_002"]

    def test_fail_policy_names_the_first_bad_file(self, folder):
        with pytest.raises(ImageError, match=re.escape(str(folder / "corrupt_jpeg.jpg"))):
            build_inventory(folder, on_unreadable="fail")

    def test_mask_without_photo(self, tmp_path):
        scene = badinputs.given_scene(tmp_path / "data")
        masks = scene.parent / "masks"
        (masks / "view_001.png").rename(masks / "view_01.png")
        with pytest.raises(
            InventoryError, match=re.escape(f"{masks / 'view_01.png'}: mask matches no photo")
        ):
            check_photo_folder(scene.parent / "photos", masks)

    def test_photo_without_mask(self, tmp_path):
        scene = badinputs.given_scene(tmp_path / "data")
        (scene.parent / "masks" / "view_002.png").unlink()
        photo = scene.parent / "photos" / "view_002.png"
        with pytest.raises(InventoryError, match=re.escape(f"{photo}: no mask named view_002.*")):
            build_inventory(scene.parent / "photos", masks_dir=scene.parent / "masks")

    def test_mask_of_another_size(self, tmp_path):
        scene = badinputs.given_scene(tmp_path / "data")
        mask = scene.parent / "masks" / "view_000.png"
        mask.write_bytes(badinputs.png_bytes(np.full((16, 32), 255, np.uint8)))
        with pytest.raises(
            ImageError, match=re.escape(f"{mask}: mask is 32 x 16 (W x H) but the photo is 32 x 32")
        ):
            build_inventory(scene.parent / "photos", masks_dir=scene.parent / "masks")

    def test_too_few_photos(self, tmp_path):
        empty = tmp_path / "photos"
        empty.mkdir()
        (empty / "notes.txt").write_text("not a photo")
        with pytest.raises(InventoryError, match=re.escape(f"{empty}: no photos")):
            check_photo_folder(empty)
        scene = badinputs.given_scene(tmp_path / "data", n_photos=2)
        with pytest.raises(InventoryError, match=r"2 photos but at least 3 are needed"):
            check_photo_folder(scene.parent / "photos", min_photos=3)

    def test_every_photo_unreadable(self, tmp_path):
        for name in ("zero_byte", "truncated_png"):
            _case(name, tmp_path)
        with pytest.raises(
            InventoryError, match=re.escape(f"{tmp_path}: none of the 2 photos is usable")
        ):
            build_inventory(tmp_path)


class TestSceneFile:
    """``relight.scene``: keys, types and names of scene files."""

    def _write(self, path: Path, data: dict) -> Path:
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(yaml.safe_dump(data))
        return path

    def test_unknown_key_named_with_the_allowed_ones(self, tmp_path):
        path = self._write(tmp_path / "s.yaml", {"synthetic": {}, "photo": "pics"})
        with pytest.raises(
            SceneError,
            match=re.escape(f"{path}: unknown key photo was unexpected; allowed here: description"),
        ):
            load_scene(path, SCHEMA)

    def test_nested_unknown_key(self, tmp_path):
        path = self._write(tmp_path / "s.yaml", {"synthetic": {"n_photo": 3}})
        with pytest.raises(
            SceneError, match=re.escape(f"{path}: unknown key synthetic/n_photo was unexpected;")
        ):
            load_scene(path, SCHEMA)

    @pytest.mark.parametrize(
        ("data", "key"),
        [
            ({"synthetic": {"width": "big"}}, "synthetic/width"),
            ({"synthetic": {"n_photos": 0}}, "synthetic/n_photos"),
            ({"photos": 3}, "photos"),
            ({"photos": "p", "encoding": "gamma"}, "encoding"),
            ({"photos": "p", "geometry": {"source": "given", "mesh": ["a"]}}, "geometry/mesh"),
        ],
    )
    def test_wrong_type_names_the_key(self, tmp_path, data, key):
        path = self._write(tmp_path / "s.yaml", data)
        with pytest.raises(SceneError, match=re.escape(f"{path}: key {key}: ")):
            load_scene(path, SCHEMA)

    def test_not_yaml(self, tmp_path):
        path = tmp_path / "s.yaml"
        path.write_text("photos: [unclosed\n")
        with pytest.raises(SceneError, match=re.escape(f"{path}: not valid YAML")):
            load_scene(path, SCHEMA)

    @pytest.mark.parametrize(
        "name", ["../tiny", "a/../b", "..", "a..b", "sub/tiny", "/abs/tiny", "tiny\n", ""]
    )
    def test_scene_name_with_slash_or_dots(self, name):
        with pytest.raises(SceneError, match=r"not allowed|expected a scene name"):
            resolve_scene(name, SCENES)

    def test_explicit_path_is_allowed(self, tmp_path, monkeypatch):
        path = self._write(tmp_path / "deep" / "mine.yaml", {"synthetic": {}})
        monkeypatch.chdir(tmp_path / "deep")
        assert resolve_scene("../deep/mine.yaml", SCENES) == path
        assert resolve_scene(str(path), SCENES) == path

    @pytest.mark.parametrize("name", ["../out", "a/b", "..", ".hidden", "x..y"])
    def test_name_key_cannot_leave_the_results_folder(self, tmp_path, name):
        path = self._write(tmp_path / "s.yaml", {"synthetic": {}, "name": name})
        with pytest.raises(
            SceneError, match=re.escape(f"{path}: scene name {name!r} would not be a safe")
        ):
            load_scene(path, SCHEMA)


def _wildcard_constraint(name: str) -> re.Pattern[str]:
    text = (ROOT / "workflow" / "rules" / "common.smk").read_text()
    m = re.search(rf'^    {name}=r"(.*)",$', text, re.MULTILINE)
    assert m, f"no wildcard constraint for {name} in common.smk"
    return re.compile(m.group(1))


class TestOutputNames:
    """No scene or photo name can put an output outside ``results/<scene>/``."""

    @pytest.mark.parametrize("value", ["..", "a..b", "../x", ".x", "a/b", "-x", "x\\y"])
    def test_scene_wildcard_refuses(self, value):
        assert not _wildcard_constraint("scene").fullmatch(value)

    @pytest.mark.parametrize("value", ["tiny", "my_scene.v2", "Liberty-2"])
    def test_scene_wildcard_accepts(self, value):
        assert _wildcard_constraint("scene").fullmatch(value)

    @pytest.mark.parametrize("value", ["..", ".hidden", "a/b", "a\\b"])
    def test_photo_wildcard_refuses(self, value):
        assert not _wildcard_constraint("photo").fullmatch(value)

    @pytest.mark.parametrize("value", ["view_000", "IMG 0001.final", "a..b"])
    def test_photo_wildcard_accepts(self, value):
        assert _wildcard_constraint("photo").fullmatch(value)

    def test_hidden_photo_files_are_not_photos(self, tmp_path):
        scene = badinputs.given_scene(tmp_path / "data", masks=False)
        photos = scene.parent / "photos"
        for name in ("...png", "..png", ".hidden.png"):
            (photos / name).write_bytes((photos / "view_000.png").read_bytes())
        files = check_photo_folder(photos)
        assert [f.name for f in files] == ["view_000.png", "view_001.png", "view_002.png"]
        assert all(_wildcard_constraint("photo").fullmatch(f.stem) for f in files)


class TestMeshCorpus:
    """``relight.mesh.load_mesh`` on broken meshes."""

    def test_degenerate_faces_dropped_and_counted(self, tmp_path, caplog):
        vertices, faces = badinputs.icosphere(1)
        extra = np.array([[0, 0, 1], [1, 2, 1], [3, 3, 3]])  # repeated vertices
        flat = np.array([[0, len(vertices), len(vertices) + 1]])  # zero area
        points = np.vstack([vertices, vertices[0], vertices[0]])
        path = badinputs.write_ply(tmp_path / "m.ply", points, np.vstack([faces, extra, flat]))
        with caplog.at_level(logging.WARNING, logger="relight.mesh"):
            mesh = load_mesh(path)
        np.testing.assert_array_equal(mesh.faces, faces)
        np.testing.assert_allclose(mesh.vertices, points)  # order and count kept
        assert mesh.valid[: len(vertices)].all() and not mesh.valid[len(vertices) :].any()
        assert f"{path}: dropped 4 degenerate faces" in caplog.text

    @pytest.mark.parametrize("suffix", [".ply", ".obj"])
    def test_no_faces(self, tmp_path, suffix):
        vertices, _ = badinputs.icosphere(1)
        path = tmp_path / f"points{suffix}"
        if suffix == ".ply":
            badinputs.write_ply(path, vertices, np.zeros((0, 3), int))
        else:
            path.write_text("".join(f"v {x} {y} {z}\n" for x, y, z in vertices))
        with pytest.raises(
            MeshError, match=re.escape(f"{path}: ") + r"(no triangle faces|the mesh has no faces)"
        ):
            load_mesh(path)

    def test_only_degenerate_faces(self, tmp_path):
        vertices, _ = badinputs.icosphere(1)
        path = badinputs.write_ply(tmp_path / "m.ply", vertices, np.array([[0, 0, 1], [2, 2, 2]]))
        with pytest.raises(MeshError, match=re.escape(f"{path}: all 2 faces are degenerate")):
            load_mesh(path)

    def test_face_index_out_of_range(self, tmp_path):
        vertices, faces = badinputs.icosphere(1)
        path = badinputs.write_ply(tmp_path / "m.ply", vertices, np.vstack([faces, [[0, 1, 999]]]))
        with pytest.raises(MeshError, match=re.escape(f"{path}: ")):
            load_mesh(path)

    @pytest.mark.parametrize("content", [b"", b"ply\nformat ascii 1.0\nelement vertex 3\n"])
    def test_empty_or_truncated(self, tmp_path, content):
        path = tmp_path / "m.ply"
        path.write_bytes(content)
        with pytest.raises(MeshError, match=re.escape(f"{path}: ")):
            load_mesh(path)


class TestAtomicLeftovers:
    """``relight.imageio.atomic_path`` after a writer was killed (SIGKILL skips clean-up)."""

    def test_stale_temporary_files_removed_by_the_next_write(self, tmp_path):
        target = tmp_path / "a.npz"
        stale = tmp_path / ".a.npz.0badc0de.tmp.npz"
        other = tmp_path / ".b.npz.0badc0de.tmp.npz"  # another target's: left alone
        stale.write_bytes(b"half")
        other.write_bytes(b"half")
        with atomic_path(target) as tmp:
            tmp.write_bytes(b"whole")
        assert target.read_bytes() == b"whole"
        assert not stale.exists() and other.exists()
        assert sorted(p.name for p in tmp_path.iterdir()) == [other.name, "a.npz"]


# ---- through the workflow --------------------------------------------------------------------


def _dry_run(workdir: Path, scene: str | Path):
    return run_snakemake(workdir, "-n", "--config", f"scene={scene}", check=False)


def _assert_clear_failure(proc, *needles: str) -> str:
    out = proc.stdout + proc.stderr
    assert proc.returncode != 0, out[-3000:]
    for needle in needles:
        assert needle in out, f"{needle!r} not in:\n{out[-3000:]}"
    return out


@pytest.mark.slow
@pytest.mark.xdist_group("bad_inputs")
class TestWorkflowPlanning:
    """Bad scenes stop ``snakemake -n`` while planning: the message names the file or key."""

    def test_unknown_key_and_wrong_type(self, tmp_path):
        scene = badinputs.given_scene(tmp_path / "data", scene={"bogus": 1, "encoding": 8})
        out = _assert_clear_failure(
            _dry_run(tmp_path, scene), f"{scene}: unknown key bogus", f"{scene}: key encoding"
        )
        assert TRACEBACK not in out and not (tmp_path / "results").exists()

    @pytest.mark.parametrize("name", ["../tiny", "x..y"])
    def test_unsafe_scene_name(self, tmp_path, name):
        out = _assert_clear_failure(_dry_run(tmp_path, name), f"scene name {name!r} is not allowed")
        assert TRACEBACK not in out and not (tmp_path / "results").exists()

    def test_mask_name_mismatch(self, tmp_path):
        scene = badinputs.given_scene(tmp_path / "data")
        masks = scene.parent / "masks"
        (masks / "view_001.png").rename(masks / "view-001.png")
        out = _assert_clear_failure(
            _dry_run(tmp_path, scene), f"{masks / 'view-001.png'}: mask matches no photo"
        )
        assert TRACEBACK not in out

    def test_too_few_photos_for_reconstruction(self, tmp_path):
        scene = badinputs.given_scene(
            tmp_path / "data", n_photos=2, scene={"geometry": {"source": "reconstruct"}}
        )
        out = _assert_clear_failure(
            _dry_run(tmp_path, scene), "needs at least 3 photos", str(scene.parent / "photos")
        )
        assert TRACEBACK not in out


@pytest.fixture(scope="module")
def corpus_run(tmp_path_factory):
    """The front stages of a given scene whose photo folder holds the whole corpus and whose mesh
    has degenerate faces."""
    root = tmp_path_factory.mktemp("corpus")
    accepted = ("cmyk_jpeg", "png16", "gray_png")
    scene = badinputs.given_scene(root / "data", extra=(*badinputs.REFUSED, *accepted))
    vertices, faces = badinputs.icosphere()
    badinputs.write_ply(scene.parent / "mesh.ply", vertices, np.vstack([faces, [[0, 0, 1]]]))
    base = root / "results" / "given"
    proc = run_snakemake(
        root,
        "results/given/inventory.json",
        "results/given/geometry/report.json",
        "--config",
        f"scene={scene}",
    )
    return scene, base, proc


@pytest.fixture(scope="module")
def failed_jobs(tmp_path_factory):
    """A run whose inventory (fail policy, corrupt photo) and geometry (no faces) fail."""
    root = tmp_path_factory.mktemp("failing")
    scene = badinputs.given_scene(root / "data", masks=False, extra=("corrupt_jpeg",))
    vertices, _ = badinputs.icosphere()
    badinputs.write_ply(scene.parent / "mesh.ply", vertices, np.zeros((0, 3), int))
    base = root / "results" / "given"
    targets = ("results/given/inventory.json", "results/given/geometry/report.json")
    proc = run_snakemake(
        root,
        "--keep-going",
        *targets,
        "--config",
        f"scene={scene}",
        "on_unreadable_photo=fail",
        check=False,
    )
    return scene, base, proc


@pytest.mark.slow
@pytest.mark.xdist_group("bad_inputs")
class TestWorkflowRuns:
    def test_bad_photos_skipped_and_named(self, corpus_run):
        scene, base, proc = corpus_run
        inventory = json.loads((base / "inventory.json").read_text())
        skipped = {Path(s["path"]).stem for s in inventory["skipped"]}
        assert skipped == set(badinputs.REFUSED)
        assert len(inventory["photos"]) == 6
        log = (base / "logs" / "inventory.log").read_text()
        for stem in badinputs.REFUSED:
            path = next((scene.parent / "photos").glob(f"{stem}.*"))
            assert f"skipped unreadable photo: {path}: " in log and str(path) in proc.stderr
        assert TRACEBACK not in proc.stderr

    def test_degenerate_face_repaired_and_reported(self, corpus_run):
        scene, base, _ = corpus_run
        report = json.loads((base / "geometry" / "report.json").read_text())
        _, faces = badinputs.icosphere()
        assert report["faces"] == len(faces)
        log = (base / "logs" / "geometry_given.log").read_text()
        assert f"{scene.parent / 'mesh.ply'}: dropped 1 degenerate faces" in log

    def test_failed_jobs_name_the_file(self, failed_jobs):
        scene, base, proc = failed_jobs
        _assert_clear_failure(
            proc,
            f"{scene.parent / 'photos' / 'corrupt_jpeg.jpg'}: cannot decode JPEG: corrupt data",
            f"{scene.parent / 'mesh.ply'}: no triangle faces found",
        )
        assert (
            not (base / "inventory.json").exists()
            and not (base / "geometry" / "report.json").exists()
        )
        leftovers = [p for p in base.rglob("*") if ".tmp" in p.name]
        assert leftovers == []

    def test_failed_jobs_print_no_traceback(self, failed_jobs):
        _, _, proc = failed_jobs
        assert TRACEBACK not in proc.stderr


def test_corpus_is_not_stored_in_the_repo():
    tracked = {p.name for p in (ROOT / "tests").rglob("*") if p.is_file()}
    suffixes = {Path(n).suffix for n in tracked}
    assert not suffixes & {".jpg", ".png", ".exr", ".ply"}
