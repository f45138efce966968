"""Tests of structure from motion (relight.sfm): alignment kernels and the pycolmap stage."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pycolmap
import pytest
from scipy.spatial.transform import Rotation

from relight.cameras import distortion_folds, read_colmap_model
from relight.imageio import write_mask, write_png
from relight.sfm import (
    SfmError,
    SfmOptions,
    Similarity,
    _drop_folded,
    retrieval_pairs,
    run_sfm,
    similarity_align,
    upright_similarity,
)
from relight.synthetic import SyntheticOptions, _look_at, generate_scene

# A scene SIFT can match across its changing lights: fine, contrasted albedo texture, enough
# samples per pixel that render noise does not make features, neighbours ~15 deg apart.
SCENE = SyntheticOptions(
    n_photos=24,
    width=400,
    height=400,
    spp=32,
    subdivisions=6,
    texture_wavelength=0.05,
    texture_contrast=0.9,
    seed=3,
)


class TestSimilarityAlign:
    def test_recovers_a_known_similarity(self):
        rng = np.random.default_rng(0)
        src = rng.normal(size=(50, 3))
        rot = Rotation.random(random_state=1).as_matrix()
        dst = 2.5 * src @ rot.T + [1.0, -2.0, 3.0]
        s = similarity_align(src, dst)
        assert s.scale == pytest.approx(2.5, rel=1e-12)
        np.testing.assert_allclose(s.rotation, rot, atol=1e-12)
        np.testing.assert_allclose(s.translation, [1.0, -2.0, 3.0], atol=1e-12)
        np.testing.assert_allclose(s.apply(src), dst, atol=1e-12)
        np.testing.assert_allclose(s.matrix[:, :3], 2.5 * rot, atol=1e-12)

    def test_least_squares_with_noise(self):
        rng = np.random.default_rng(2)
        src = rng.normal(size=(2000, 3))
        dst = 0.5 * src + rng.normal(scale=0.01, size=src.shape)
        s = similarity_align(src, dst)
        assert s.scale == pytest.approx(0.5, abs=2e-3)
        np.testing.assert_allclose(s.rotation, np.eye(3), atol=5e-3)

    def test_mirror_gives_a_proper_rotation(self):
        rng = np.random.default_rng(3)
        src = rng.normal(size=(20, 3))
        s = similarity_align(src, src * [1.0, 1.0, -1.0])
        assert np.linalg.det(s.rotation) == pytest.approx(1.0)
        np.testing.assert_allclose(s.rotation @ s.rotation.T, np.eye(3), atol=1e-12)

    def test_pycolmap_round_trip(self):
        rot = Rotation.from_euler("xyz", [10, 20, 30], degrees=True).as_matrix()
        s = Similarity(scale=2.0, rotation=rot, translation=np.array([1.0, 2.0, 3.0]))
        np.testing.assert_allclose(np.asarray(s.to_pycolmap().matrix()), s.matrix, atol=1e-12)

    @pytest.mark.parametrize(
        ("src", "dst", "match"),
        [
            (np.zeros((5, 3)), np.zeros((4, 3)), r"a.shape=\(5, 3\) and b.shape=\(4, 3\)"),
            (np.zeros((2, 3)), np.zeros((2, 3)), r"n >= 3"),
            (np.zeros((5, 2)), np.zeros((5, 2)), r"a.shape=\(5, 2\)"),
            (np.outer(np.arange(5.0), [1, 2, 3]), np.zeros((5, 3)), "collinear"),
            (np.full((4, 3), np.nan), np.zeros((4, 3)), "NaN"),
        ],
    )
    def test_rejects(self, src, dst, match):
        with pytest.raises(ValueError, match=match):
            similarity_align(src, dst)


def _ring_cameras(tilt: np.ndarray, n: int = 12) -> tuple[np.ndarray, np.ndarray]:
    """Cameras on a ring looking at the origin, +Z up, then rotated by ``tilt``."""
    centres, rots = [], []
    for k in range(n):
        az = 2 * np.pi * k / n
        c = 4.0 * np.array([np.cos(az) * np.cos(0.3), np.sin(az) * np.cos(0.3), np.sin(0.3)])
        cam_from_world = _look_at(c, np.zeros(3))
        centres.append(tilt @ c)
        rots.append(tilt @ cam_from_world[:, :3].T)  # world_from_cam in the tilted frame
    return np.array(centres), np.array(rots)


class TestUprightSimilarity:
    def test_undoes_a_tilt_and_normalises(self):
        tilt = Rotation.from_euler("xz", [35, 70], degrees=True).as_matrix()
        rng = np.random.default_rng(0)
        points = rng.normal(size=(5000, 3)) * 0.3 + [0.0, 0.0, 0.2]
        centres, rots = _ring_cameras(tilt)
        s = upright_similarity(centres, rots, 3.0 * points @ tilt.T + tilt @ [1.0, 2.0, 0.0])
        # world +Z of the truth maps to +Z
        up = s.rotation @ tilt @ [0.0, 0.0, 1.0]
        np.testing.assert_allclose(up, [0.0, 0.0, 1.0], atol=1e-9)
        assert np.linalg.det(s.rotation) == pytest.approx(1.0)
        given = 3.0 * points @ tilt.T + tilt @ [1.0, 2.0, 0.0]
        out = s.apply(given)
        np.testing.assert_allclose(s.apply(np.median(given, axis=0)[None]), 0.0, atol=1e-9)
        radius = np.quantile(np.linalg.norm(out, axis=1), 0.95)
        assert radius == pytest.approx(1.0, rel=1e-9)

    def test_rejects(self):
        with pytest.raises(ValueError, match="expected"):
            upright_similarity(np.zeros((0, 3)), np.zeros((0, 3, 3)), np.zeros((0, 3)))


class TestRetrievalPairs:
    def test_pairs_stay_within_groups(self):
        rng = np.random.default_rng(0)
        words = rng.normal(size=(3, 40, 128)) * 40 + 128  # three scenes, 40 words each
        descriptors = []
        for k in range(12):
            group = k % 3
            idx = rng.integers(0, 40, size=300)
            descriptors.append(words[group, idx] + rng.normal(size=(300, 128)))
        pairs = retrieval_pairs(descriptors, n_neighbours=3, n_words=64, seed=0)
        assert pairs == sorted(set(pairs))
        assert all(i < j for i, j in pairs)
        assert all(i % 3 == j % 3 for i, j in pairs)
        # each image has its 3 same-group partners
        for k in range(12):
            assert sum(k in p for p in pairs) == 3

    def test_small_inputs(self):
        assert retrieval_pairs([np.zeros((5, 128))], 3) == []
        with pytest.raises(ValueError, match="n_neighbours"):
            retrieval_pairs([np.zeros((5, 128))] * 2, 0)


class TestSfmOptions:
    @pytest.mark.parametrize(
        ("kwargs", "match"),
        [
            ({"matcher": "vocab"}, r"matcher.*'exhaustive', 'retrieval'"),
            ({"camera_mode": "rig"}, r"camera_mode.*'per_image', 'single'"),
            ({"camera_model": "FISH"}, "COLMAP model"),
            ({"min_registered": 2}, "min_registered=2"),
            ({"max_image_size": 10}, "max_image_size=10"),
            ({"num_threads": 0}, "num_threads"),
            ({"default_focal_length_factor": 0.0}, "default_focal_length_factor"),
        ],
    )
    def test_rejects(self, kwargs, match):
        with pytest.raises(ValueError, match=match):
            SfmOptions(**kwargs)

    def test_auto_matcher(self):
        opts = SfmOptions(exhaustive_max_photos=50)
        assert opts.resolved_matcher(50) == "exhaustive"
        assert opts.resolved_matcher(51) == "retrieval"
        assert SfmOptions(matcher="sequential").resolved_matcher(5) == "sequential"


def _noise_photos(folder: Path, n: int, seed: int) -> list[str]:
    rng = np.random.default_rng(seed)
    folder.mkdir(parents=True)
    names = []
    for k in range(n):
        name = f"noise_{k}.png"
        write_png(folder / name, rng.integers(0, 256, size=(160, 200, 3), dtype=np.uint8))
        names.append(name)
    return names


class TestRunSfmInputs:
    """Bad input fails fast with a clear message (no synthetic scene needed)."""

    def test_too_few_photos(self, tmp_path):
        names = _noise_photos(tmp_path / "photos", 2, 0)
        with pytest.raises(SfmError, match=r"2 photos given .* at least 3"):
            run_sfm(tmp_path / "photos", names, None, tmp_path / "work", tmp_path / "out")

    def test_missing_photo_and_mask(self, tmp_path):
        names = _noise_photos(tmp_path / "photos", 3, 0)
        with pytest.raises(SfmError, match="1 photos not found"):
            run_sfm(tmp_path / "photos", [*names, "nope.png"], None, tmp_path / "w", tmp_path / "o")
        (tmp_path / "masks").mkdir()
        write_mask(tmp_path / "masks" / "noise_0.png", np.ones((160, 200), bool))
        with pytest.raises(SfmError, match=r"noise_1.png: no mask named noise_1\.\*"):
            run_sfm(tmp_path / "photos", names, tmp_path / "masks", tmp_path / "w", tmp_path / "o")

    @pytest.mark.slow
    def test_unregistrable_photos(self, tmp_path):
        names = _noise_photos(tmp_path / "photos", 6, 1)
        opts = SfmOptions(max_num_features=512)
        with pytest.raises(SfmError, match="registered 0 of 6 photos") as err:
            run_sfm(tmp_path / "photos", names, None, tmp_path / "work", tmp_path / "out", opts)
        assert "overlap" in str(err.value)
        assert not (tmp_path / "out").exists()


@pytest.fixture(scope="module")
def synthetic_sfm(tmp_path_factory) -> dict:
    """A rendered synthetic scene and the SfM of its photos and masks."""
    root = tmp_path_factory.mktemp("sfm")
    generate_scene(SCENE, root / "scene")
    before = sorted((p.name, p.stat().st_mtime_ns) for p in (root / "scene" / "masks").iterdir())
    # one camera took every photo: shared intrinsics are far better constrained
    opts = SfmOptions(camera_mode="single", seed=0)
    report = run_sfm(
        root / "scene" / "photos", None, root / "scene" / "masks", root / "work", root / "out", opts
    )
    after = sorted((p.name, p.stat().st_mtime_ns) for p in (root / "scene" / "masks").iterdir())
    return {"root": root, "report": report, "masks_before": before, "masks_after": after}


@pytest.mark.slow
@pytest.mark.xdist_group("sfm")
class TestRunSfm:
    def test_every_photo_registers(self, synthetic_sfm):
        report = synthetic_sfm["report"]
        assert report.n_photos == SCENE.n_photos
        assert report.unregistered == []
        assert report.n_registered == SCENE.n_photos
        assert report.mean_reprojection_error < 1.0
        assert report.n_points > 300
        assert report.mean_track_length > 2.0
        assert set(report.seconds) == {"prepare", "extract", "match", "map", "align", "undistort"}

    def test_centres_match_the_truth(self, synthetic_sfm):
        root = synthetic_sfm["root"]
        truth = {v.name: v.centre for v in read_colmap_model(root / "scene" / "sparse")}
        est = {v.name: v.centre for v in read_colmap_model(root / "out" / "sparse")}
        names = sorted(est)
        a = np.array([est[n] for n in names])
        b = np.array([truth[n] for n in names])
        s = similarity_align(a, b)
        scene_size = float(np.linalg.norm(b.max(0) - b.min(0)))
        err = np.linalg.norm(s.apply(a) - b, axis=1)
        assert err.max() < 0.01 * scene_size, (err.max(), scene_size)

    def test_model_is_upright(self, synthetic_sfm):
        root = synthetic_sfm["root"]
        truth = {v.name: v for v in read_colmap_model(root / "scene" / "sparse")}
        est = {v.name: v for v in read_colmap_model(root / "out" / "sparse")}
        names = sorted(est)
        s = similarity_align(
            np.array([est[n].centre for n in names]), np.array([truth[n].centre for n in names])
        )
        tilt = np.degrees(np.arccos(np.clip((s.rotation @ [0.0, 0.0, 1.0])[2], -1.0, 1.0)))
        # The cameras look at the object from -10 to 55 deg of elevation, so the mean camera
        # up leans away from the side most cameras are on (measured: 3.5 deg).
        assert tilt < 5.0, tilt
        points = np.array(
            [p.xyz for p in pycolmap.Reconstruction(root / "out" / "sparse").points3D.values()]
        )
        assert np.quantile(np.linalg.norm(points, axis=1), 0.95) == pytest.approx(1.0, rel=1e-6)

    def test_a_folding_camera_is_deregistered(self, synthetic_sfm):
        """None folds here; given a folding distortion, every photo of the model leaves it."""
        root = synthetic_sfm["root"]
        assert synthetic_sfm["report"].folded == []
        rec = pycolmap.Reconstruction(root / "out" / "sparse")
        assert _drop_folded(rec) == []
        (camera,) = rec.cameras.values()  # camera_mode="single"
        corner = np.hypot(camera.width, camera.height) / 2 / camera.focal_length
        folding = pycolmap.Camera(
            model="SIMPLE_RADIAL",
            width=camera.width,
            height=camera.height,
            params=[camera.focal_length, camera.width / 2, camera.height / 2, -0.3 / corner**2],
        )
        assert distortion_folds(folding)
        camera.model = folding.model
        camera.params = folding.params
        names = sorted(rec.image(i).name for i in rec.reg_image_ids())
        assert _drop_folded(rec) == names
        assert rec.num_reg_images() == 0 and rec.num_points3D() == 0

    def test_outputs(self, synthetic_sfm):
        root = synthetic_sfm["root"]
        out = root / "out"
        report = json.loads((out / "report.json").read_text())
        assert report["n_registered"] == SCENE.n_photos
        assert (out / "sparse" / "cameras.txt").is_file()
        assert (out / "sparse" / "points3D.ply").is_file()
        undistorted = pycolmap.Reconstruction(out / "undistorted" / "sparse")
        assert {c.model.name for c in undistorted.cameras.values()} == {"PINHOLE"}
        assert len(list((out / "undistorted" / "images").iterdir())) == SCENE.n_photos
        masks = sorted(p.name for p in (out / "undistorted" / "masks").iterdir())
        assert masks == [f"{Path(n).stem}.png" for n in SCENE.photo_names()]
        # inputs untouched, COLMAP's masks live in the work folder
        assert synthetic_sfm["masks_after"] == synthetic_sfm["masks_before"]
        assert (root / "work" / "masks" / "view_000.png.png").is_file()
        assert not list(root.glob(".out.tmp-*"))
