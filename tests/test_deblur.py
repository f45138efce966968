"""Tests for relight.deblur: the footprint's blur of a per-vertex albedo and its inverse."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp
from scipy.spatial import ConvexHull

from relight.deblur import deblur_albedo, footprint_blur, ring_mean
from relight.metrics import psnr_hdr


def _sphere(n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """``n`` random points on the unit sphere and their convex hull's triangles."""
    rng = np.random.default_rng(seed)
    points = rng.normal(size=(n, 3))
    points /= np.linalg.norm(points, axis=1, keepdims=True)
    return points, ConvexHull(points).simplices


def _blurred(albedo: np.ndarray, blur: np.ndarray, faces: np.ndarray) -> np.ndarray:
    mean, _ = ring_mean(faces, np.ones(len(albedo), bool))
    return np.asarray((1 - blur)[:, None] * albedo + blur[:, None] * (mean @ albedo))


class TestFootprintBlur:
    def test_share_of_the_workflows_footprint(self):
        """A 2.2 px footprint at footprint_scale 0.5 with a 0.5 px point spread: b = 0.27,
        near the nineteenth session's geometric estimate, 0.28 (docs/benchmarks.md)."""
        b = footprint_blur(np.full(4, 2.2), np.array([0, 0, 1, 1]), 3)
        np.testing.assert_allclose(b[:2], 0.269, atol=0.002)
        assert b[2] == 0.0  # no sample

    def test_grows_with_the_point_spread_and_the_scale(self):
        f, v = np.array([2.0, 2.0]), np.array([0, 0])
        sharp = footprint_blur(f, v, 1, psf_px=0.0)[0]
        soft = footprint_blur(f, v, 1, psf_px=1.0)[0]
        wide = footprint_blur(f, v, 1, footprint_scale=1.0)[0]
        assert 0 < sharp < soft < 1 and wide > sharp

    def test_mean_over_a_vertexs_samples(self):
        b = footprint_blur(np.array([1.0, 4.0, 1.0]), np.array([0, 0, 1]), 2)
        one = footprint_blur(np.array([4.0]), np.array([0]), 1)[0]
        np.testing.assert_allclose(b[0], 0.5 * (b[1] + one))

    @pytest.mark.parametrize(
        ("footprint", "vertex", "match"),
        [
            (np.ones(3), np.zeros(2, int), "expected"),
            (np.array([1.0, 0.0]), np.zeros(2, int), "positive"),
            (np.array([1.0, np.nan]), np.zeros(2, int), "positive"),
            (np.ones(2), np.array([0, 5]), "outside"),
        ],
    )
    def test_bad_input(self, footprint, vertex, match):
        with pytest.raises(ValueError, match=match):
            footprint_blur(footprint, vertex, 3)
        with pytest.raises(ValueError, match="footprint_scale"):
            footprint_blur(np.ones(1), np.zeros(1, int), 1, footprint_scale=0.0)


class TestRingMean:
    def test_rows_average_the_kept_neighbours(self):
        faces = np.array([[0, 1, 2], [0, 2, 3]])
        mean, degree = ring_mean(faces, np.array([True, True, True, False]))
        np.testing.assert_array_equal(degree, [2, 2, 2])
        dense = mean.toarray()
        np.testing.assert_allclose(dense.sum(axis=1), 1.0)
        np.testing.assert_allclose(dense[0], [0, 0.5, 0.5])

    def test_bad_faces(self):
        with pytest.raises(ValueError, match=r"\(F, 3\)"):
            ring_mean(np.zeros((2, 2), int), np.ones(3, bool))


class TestDeblurAlbedo:
    @pytest.fixture
    def scene(self):
        """A texture on a sphere of 1 500 vertices, blurred by b = 0.28 and seen with noise of
        a known variance that differs per vertex (as with its number of samples)."""
        rng = np.random.default_rng(4)
        points, faces = _sphere(1500, 3)
        n_v = len(points)
        truth = 0.5 * (1 + 0.4 * rng.uniform(-1, 1, size=(n_v, 3)))
        blur = np.full(n_v, 0.28)
        variance = (0.01 * rng.uniform(0.5, 2.0, size=(n_v, 1))) ** 2 * np.ones((1, 3))
        observed = np.ones(n_v, bool)
        noisy = _blurred(truth, blur, faces) + rng.normal(size=truth.shape) * np.sqrt(variance)
        return {
            "truth": truth,
            "blur": blur,
            "faces": faces,
            "variance": variance,
            "observed": observed,
            "noisy": noisy,
        }

    def test_recovers_the_detail_the_blur_took(self, scene):
        """Measured: 25.33 -> 30.91 dB, the blurred albedo against the deblurred one."""
        out, info = deblur_albedo(
            scene["noisy"], scene["variance"], scene["blur"], scene["faces"], scene["observed"]
        )
        before = psnr_hdr(scene["noisy"], scene["truth"])
        after = psnr_hdr(out, scene["truth"])
        assert after > before + 4.0, (before, after)
        assert all(t is not None and t > 0 for t in info["tau2"])
        assert all(info["cg_converged"])
        np.testing.assert_allclose(info["median_blur"], 0.28)

    def test_noise_that_explains_the_detail_leaves_it(self, scene):
        """A variance 100 x the detail's: every channel is left as it is."""
        variance = np.full_like(scene["variance"], 1.0)
        out, info = deblur_albedo(
            scene["noisy"], variance, scene["blur"], scene["faces"], scene["observed"]
        )
        np.testing.assert_array_equal(out, scene["noisy"])
        assert info["tau2"] == [None, None, None]

    def test_exact_without_noise_is_the_inverse(self, scene):
        """No noise to speak of: the prior's pull is negligible and the result is the blur's
        inverse (the truth)."""
        clean = _blurred(scene["truth"], scene["blur"], scene["faces"])
        out, _ = deblur_albedo(
            clean, np.full_like(clean, 1e-12), scene["blur"], scene["faces"], scene["observed"]
        )
        np.testing.assert_allclose(out, scene["truth"], atol=1e-5)

    def test_no_blur_and_unobserved_vertices_are_kept(self, scene):
        zero, _ = deblur_albedo(
            scene["noisy"],
            scene["variance"],
            np.zeros_like(scene["blur"]),
            scene["faces"],
            scene["observed"],
        )
        np.testing.assert_array_equal(zero, scene["noisy"])
        observed = scene["observed"].copy()
        observed[:100] = False
        out, _ = deblur_albedo(
            scene["noisy"], scene["variance"], scene["blur"], scene["faces"], observed
        )
        np.testing.assert_array_equal(out[:100], scene["noisy"][:100])
        assert np.all(out >= 0)

    def test_bad_input(self, scene):
        args = [scene["noisy"], scene["variance"], scene["blur"], scene["faces"], scene["observed"]]
        with pytest.raises(ValueError, match=r"\(V, 3\)"):
            deblur_albedo(scene["noisy"][:, :2], *args[1:])
        bad_blur = scene["blur"].copy()
        bad_blur[0] = 0.6
        with pytest.raises(ValueError, match="blur"):
            deblur_albedo(*args[:2], bad_blur, *args[3:])
        bad_var = scene["variance"].copy()
        bad_var[0, 0] = 0.0
        with pytest.raises(ValueError, match="variance"):
            deblur_albedo(args[0], bad_var, *args[2:])

    def test_matches_a_direct_solve(self, scene):
        """The conjugate gradients reach the normal equations' solution."""
        out, info = deblur_albedo(
            scene["noisy"], scene["variance"], scene["blur"], scene["faces"], scene["observed"]
        )
        mean, degree = ring_mean(scene["faces"], scene["observed"])
        b = scene["blur"]
        op = sp.diags(1 - b) + sp.diags(b) @ mean
        f, s = scene["noisy"][:, 0], scene["variance"][:, 0]
        prior = 1 / (info["tau2"][0] * b.mean() ** 2)
        system = (op.T @ sp.diags(1 / s) @ op + prior * sp.identity(len(f))).toarray()
        direct = np.linalg.solve(system, op.T @ (f / s) + prior * f)
        np.testing.assert_allclose(out[:, 0], np.maximum(direct, 0), atol=1e-6)
        assert degree.min() >= 3
