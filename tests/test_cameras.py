"""Tests of relight.cameras: COLMAP model I/O and projection."""

import numpy as np
import pycolmap
import pytest
from scipy.spatial.transform import Rotation

from relight.cameras import (
    CameraError,
    View,
    _quaternion_from_rotation,
    distortion_folds,
    pinhole_view,
    read_colmap_model,
    write_colmap_text,
)


def _folding_view():
    """SIMPLE_RADIAL with k = -0.45 (a Liberty photo's SfM fit): its distortion turns back at
    undistorted radius 1 / sqrt(3 * 0.45) = 0.861, distorted radius 0.574, inside the image
    corners' 0.654."""
    camera = pycolmap.Camera(
        model="SIMPLE_RADIAL", width=800, height=1200, params=[1103.5, 400.0, 600.0, -0.45]
    )
    return View(
        name="fold", camera=camera, cam_from_world=np.concatenate([np.eye(3), [[0], [0], [0.0]]], 1)
    )


def _random_views(rng, k=5):
    views = []
    for i in range(k):
        rot = Rotation.random(random_state=rng.integers(1 << 31)).as_matrix()
        t = rng.normal(size=3)
        views.append(
            pinhole_view(
                f"img_{i}.png",
                width=320,
                height=240,
                focal=300.0 + 10 * i,
                cam_from_world=np.concatenate([rot, t[:, None]], 1),
            )
        )
    return views


class TestQuaternion:
    def test_matches_scipy(self):
        rng = np.random.default_rng(0)
        for rot in Rotation.random(200, random_state=0).as_matrix():
            q = _quaternion_from_rotation(rot)
            ref = Rotation.from_matrix(rot).as_quat(scalar_first=True)
            ref = ref if ref[0] >= 0 else -ref
            np.testing.assert_allclose(q, ref, atol=1e-12)
        assert rng is not None

    def test_identity_and_half_turns(self):
        np.testing.assert_allclose(_quaternion_from_rotation(np.eye(3)), [1, 0, 0, 0])
        q = _quaternion_from_rotation(np.diag([1.0, -1.0, -1.0]))
        np.testing.assert_allclose(np.abs(q), [0, 1, 0, 0], atol=1e-12)


class TestColmapModel:
    def test_round_trip_through_pycolmap(self, tmp_path):
        views = _random_views(np.random.default_rng(1))
        write_colmap_text(tmp_path, views)
        back = read_colmap_model(tmp_path)
        assert [v.name for v in back] == [v.name for v in views]
        for a, b in zip(views, back, strict=True):
            np.testing.assert_allclose(a.cam_from_world, b.cam_from_world, atol=1e-9)
            np.testing.assert_allclose(a.camera.params, b.camera.params)
        rec = pycolmap.Reconstruction(str(tmp_path))
        assert rec.num_reg_images() == len(views)

    def test_missing_folder(self, tmp_path):
        with pytest.raises(CameraError, match="does not exist"):
            read_colmap_model(tmp_path / "nope")

    def test_empty_folder(self, tmp_path):
        with pytest.raises(CameraError, match="no COLMAP model"):
            read_colmap_model(tmp_path)

    def test_corrupt_model(self, tmp_path):
        (tmp_path / "cameras.txt").write_text("1 PINHOLE 10\n")
        (tmp_path / "images.txt").write_text("garbage\n")
        with pytest.raises(CameraError, match="cannot read"):
            read_colmap_model(tmp_path)


class TestProject:
    def test_pinhole_by_hand(self):
        view = pinhole_view(
            "a",
            width=200,
            height=100,
            focal=50.0,
            cam_from_world=np.concatenate([np.eye(3), [[0], [0], [2.0]]], 1),
        )
        uv, depth = view.project(np.array([[0.0, 0.0, 0.0], [0.4, -0.2, 2.0], [0, 0, -5.0]]))
        np.testing.assert_allclose(uv[0], [100, 50])
        np.testing.assert_allclose(uv[1], [100 + 50 * 0.1, 50 - 50 * 0.05])
        np.testing.assert_allclose(depth, [2, 4, -3])
        assert np.isnan(uv[2]).all()
        np.testing.assert_allclose(view.centre, [0, 0, -2])

    def test_centre_projects_nowhere_and_points_reproject(self):
        view = _random_views(np.random.default_rng(2), 1)[0]
        rng = np.random.default_rng(3)
        pts_cam = np.column_stack([rng.uniform(-1, 1, (50, 2)), rng.uniform(2, 5, 50)])
        rot, t = view.cam_from_world[:, :3], view.cam_from_world[:, 3]
        pts_world = (pts_cam - t) @ rot
        uv, depth = view.project(pts_world)
        np.testing.assert_allclose(depth, pts_cam[:, 2])
        np.testing.assert_allclose(uv[:, 0], 300 * pts_cam[:, 0] / pts_cam[:, 2] + 160)

    def test_shape_error(self):
        view = _random_views(np.random.default_rng(4), 1)[0]
        with pytest.raises(ValueError, match=r"expected \(k, 3\)"):
            view.project(np.zeros((4, 2)))

    def test_points_beyond_a_distortion_fold_project_nowhere(self):
        view = _folding_view()
        # Undistorted radii on both sides of the fold at 0.861, along x.
        r = np.array([0.2, 0.5, 0.8, 0.95, 1.1])
        pts = np.column_stack([r, np.zeros(5), np.ones(5)])
        uv, depth = view.project(pts)
        np.testing.assert_allclose(depth, 1.0)
        inside = r < 1 / np.sqrt(3 * 0.45)
        assert np.isfinite(uv[inside]).all()
        assert np.isnan(uv[~inside]).all()  # they would land on pixels of points nearer the axis
        # The raw model folds them back into the image: 1.1 lands at radius 0.50.
        raw = np.asarray(view.camera.img_from_cam(pts[-1:]))[0]
        assert abs((raw[0] - 400.0) / 1103.5 - 1.1 * (1 - 0.45 * 1.1**2)) < 1e-9
        # Points inside the fold are unchanged: distorted radius r (1 + k r^2).
        np.testing.assert_allclose(
            (uv[inside, 0] - 400.0) / 1103.5, r[inside] * (1 - 0.45 * r[inside] ** 2), atol=1e-12
        )


class TestPixelRays:
    def test_rays_reproject_to_their_pixels(self):
        view = _random_views(np.random.default_rng(5), 1)[0]
        uv = np.random.default_rng(6).uniform([0, 0], [320, 240], size=(100, 2))
        dirs = view.pixel_rays(uv)
        np.testing.assert_allclose(np.linalg.norm(dirs, axis=1), 1.0)
        back, depth = view.project(view.centre + 3.0 * dirs)
        np.testing.assert_allclose(back, uv, atol=1e-8)
        assert np.all(depth > 0)

    def test_shape_error(self):
        view = _random_views(np.random.default_rng(7), 1)[0]
        with pytest.raises(ValueError, match=r"expected \(k, 2\)"):
            view.pixel_rays(np.zeros((3, 3)))

    def test_corners_beyond_a_distortion_fold_have_no_ray(self):
        view = _folding_view()
        uv = np.array([[0.5, 0.5], [400.0, 600.0], [400.0, 1.0], [799.5, 1199.5]])
        dirs = view.pixel_rays(uv)
        assert np.isnan(dirs[[0, 3]]).all()  # corners: distorted radius 0.654 > 0.574
        np.testing.assert_allclose(np.linalg.norm(dirs[[1, 2]], axis=1), 1.0)
        back, _ = view.project(view.centre + 2.0 * dirs[[1, 2]])
        np.testing.assert_allclose(back, uv[[1, 2]], atol=1e-6)


def _camera(model: str, params: list[float]) -> pycolmap.Camera:
    return pycolmap.Camera(model=model, width=800, height=1200, params=params)


class TestDistortionFolds:
    """A radial distortion that turns back inside the frame (pixels without a ray)."""

    @pytest.mark.parametrize(
        ("model", "params"),
        [
            ("SIMPLE_PINHOLE", [1103, 400, 600]),
            ("PINHOLE", [1103, 1103, 400, 600]),
            ("SIMPLE_RADIAL", [1103, 400, 600, 0.1]),
            # turns back at distorted radius 0.86, beyond the corners' 0.654
            ("SIMPLE_RADIAL", [1103, 400, 600, -0.2]),
            ("RADIAL", [1103, 400, 600, -0.1, 0.02]),
            ("OPENCV", [1103, 1103, 400, 600, -0.1, 0.02, 0.001, 0.001]),
        ],
    )
    def test_plausible_lenses_do_not_fold(self, model, params):
        assert not distortion_folds(_camera(model, params))

    @pytest.mark.parametrize("k", [-0.454, -0.6, -2.0])
    def test_a_fold_inside_the_frame_is_found(self, k):
        """k = -0.454: the Liberty photo of the tenth session, fold at radius 0.571 < 0.654."""
        assert distortion_folds(_camera("SIMPLE_RADIAL", [1103, 400, 600, k]))

    def test_the_fold_at_the_corner(self):
        """SIMPLE_RADIAL turns back at distorted radius 2 / (3 sqrt(-3 k)): just in, just out."""
        corner = np.hypot(400, 600) / 1103
        k_edge = -4.0 / (27.0 * corner**2)  # the fold exactly at the corner
        assert distortion_folds(_camera("SIMPLE_RADIAL", [1103, 400, 600, 1.05 * k_edge]))
        assert not distortion_folds(_camera("SIMPLE_RADIAL", [1103, 400, 600, 0.95 * k_edge]))
