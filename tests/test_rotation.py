"""Tests for relight.rotation: resampling and wavelet rotation into local frames, tables."""

from __future__ import annotations

import math
import os
import time
from typing import Any, ClassVar

import numpy as np
import pytest
import scipy.sparse as sp

from relight import rotation, sphere
from relight.haar import haar2d, haar_matrix, ihaar2d
from relight.rotation import (
    Blend,
    Domain,
    RotationTable,
    build_rotation_table,
    cached_rotation_table,
    resampling_matrix,
    rotate,
    rotate_exact,
    rotate_to_world,
    rotation_table_filename,
    wavelet_rotation_matrix,
)

TWO_PI = 2.0 * math.pi
# A normal in no special position, plus the special ones: poles, equator (both frame branches).
NORMALS = {
    "generic": (0.3, -0.5, 0.8),
    "+z": (0.0, 0.0, 1.0),
    "-z": (0.0, 0.0, -1.0),
    "+x equator": (1.0, 0.0, 0.0),
    "+x equator lower branch": (1.0, 0.0, -0.0),
    "lower": (-0.2, 0.7, -0.6),
}
# Tolerance of "exact" comparisons per dtype of the stored table.
TABLE_TOL = {"float64": 1e-12, "float32": 2e-6}


def random_unit(rng: np.random.Generator, k: int) -> np.ndarray:
    v = rng.normal(size=(k, 3))
    return v / np.linalg.norm(v, axis=1, keepdims=True)


def smooth_world(n: int) -> np.ndarray:
    """A smooth, non-symmetric world map on the n x n octahedral map (values 0.5 .. 2.3)."""
    d = sphere.oct_texel_directions(n)
    lobe = np.exp(-4.0 * (1.0 - d @ np.array([0.48, 0.6, 0.64])))
    return 1.0 + 0.5 * d[..., 0] + 0.3 * d[..., 1] * d[..., 2] + 0.4 * lobe


def local_to_world(normal: np.ndarray, local: np.ndarray, n_s: int, ss: int = 4) -> np.ndarray:
    """Resample a local hemi-octahedral map back to world texels (the inverse frame).

    Texel means over the sub-texels of each world texel that fall in the local upper
    hemisphere; NaN for world texels entirely below it.
    """
    frames, _ = sphere.local_frames(np.asarray(normal, dtype=np.float64)[None])
    dirs, weights = sphere.oct_supersample(n_s, ss)
    local_dirs = dirs @ frames[0].T  # frames @ d for every sub-texel direction d
    up = local_dirs[..., 2] >= 0
    st = sphere.hemioct_encode(np.where(up[..., None], local_dirs, (0.0, 0.0, 1.0)))
    i, j = sphere.st_to_texel(st, local.shape[0])
    w = weights * up
    with np.errstate(invalid="ignore"):
        return (w * local[j, i]).sum(-1) / w.sum(-1)


@pytest.fixture(scope="module")
def pixel_table() -> RotationTable:
    return build_rotation_table(16, 8, 8, domain="pixel", threshold=0.0, dtype="float64")


@pytest.fixture(scope="module")
def wavelet_table() -> RotationTable:
    return build_rotation_table(16, 8, 8, domain="wavelet", threshold=0.0, dtype="float64")


# --------------------------------------------------------------------------------------------


class TestResamplingMatrix:
    def test_shape_and_format(self):
        s = resampling_matrix(NORMALS["generic"], 16, 8)
        assert isinstance(s, sp.csr_matrix)
        assert s.shape == (64, 256)
        assert s.dtype == np.float64
        assert s.has_canonical_format

    @pytest.mark.parametrize("name", list(NORMALS))
    @pytest.mark.parametrize(("n_s", "n_t", "ss"), [(16, 8, 4), (16, 16, 4), (8, 16, 2)])
    def test_rows_sum_to_one(self, name, n_s, n_t, ss):
        s = resampling_matrix(NORMALS[name], n_s, n_t, ss)
        np.testing.assert_allclose(np.asarray(s.sum(axis=1)).ravel(), 1.0, atol=1e-14)
        assert s.data.min() > 0.0
        assert s.data.max() <= 1.0 + 1e-15

    def test_plus_z_sees_the_upper_hemisphere(self):
        n_s, n_t = 16, 16
        up = (sphere.oct_texel_directions(n_s)[..., 2] > 0).astype(np.float64)
        local = (resampling_matrix((0.0, 0.0, 1.0), n_s, n_t) @ up.ravel()).reshape(n_t, n_t)
        # Only the ring of texels on the horizon sees world texels straddling the equator.
        np.testing.assert_allclose(local[1:-1, 1:-1], 1.0, rtol=1e-14)
        ring = np.concatenate([local[0], local[-1], local[:, 0], local[:, -1]])
        assert np.all((ring >= 0.0) & (ring < 1.0))

    def test_minus_z_sees_the_lower_hemisphere(self):
        n_s, n_t = 16, 8
        down = (sphere.oct_texel_directions(n_s)[..., 2] < 0).astype(np.float64)
        local = (resampling_matrix((0.0, 0.0, -1.0), n_s, n_t) @ down.ravel()).reshape(n_t, n_t)
        np.testing.assert_allclose(local[1:-1, 1:-1], 1.0, rtol=1e-14)

    def test_plus_z_is_the_identity_on_directions(self):
        # With n = +z the frame is the identity: every local sub-texel lands in the world texel
        # that contains the same direction.
        n = 8
        s = resampling_matrix((0.0, 0.0, 1.0), n, n, ss=1)
        centres = sphere.hemioct_texel_directions(n).reshape(-1, 3)
        i, j = sphere.st_to_texel(sphere.oct_encode(centres), n)
        expected = sp.csr_matrix((np.ones(n * n), (np.arange(n * n), j * n + i)), (n * n, n * n))
        np.testing.assert_array_equal(s.toarray(), expected.toarray())

    @pytest.mark.parametrize(("ss", "tol"), [(4, 0.08), (8, 0.04)])
    def test_column_masses_are_source_solid_angles(self, ss, tol):
        # sum_t Omega_t S[t, s] is the solid angle of source texel s seen in the hemisphere: all
        # of it for texels inside the upper diamond, 2 pi in total. The binning error ~ 1/ss.
        n_s = n_t = 16
        s = resampling_matrix((0.0, 0.0, 1.0), n_s, n_t, ss)
        mass = s.T @ sphere.hemioct_solid_angles(n_t).ravel()
        assert mass.sum() == pytest.approx(TWO_PI, rel=1e-13)
        st = sphere.texel_centres_st(n_s).reshape(-1, 2)
        inside = np.abs(st).sum(axis=1) + 2.02 / n_s < 1.0
        omega = sphere.oct_solid_angles(n_s).ravel()
        rel = mass[inside] / omega[inside] - 1.0
        assert np.abs(rel).max() < tol

    def test_normal_need_not_be_unit(self):
        a = resampling_matrix(NORMALS["generic"], 16, 8)
        b = resampling_matrix(3.5 * np.asarray(NORMALS["generic"]), 16, 8)
        assert (a != b).nnz == 0

    @pytest.mark.parametrize("n", [8, 16, 32])
    def test_round_trip_to_local_and_back(self, n):
        # Rotate into the local frame and re-project the local hemisphere to world texels: the
        # map comes back on the hemisphere around n (up to 80 degrees from it). The error is
        # that of two piecewise-constant resamplings and falls about as 1/n (measured max
        # relative error 0.057 / 0.029 / 0.016 at n = 8 / 16 / 32).
        tol = {8: 0.08, 16: 0.04, 32: 0.022}[n]
        world = smooth_world(n)
        rng = np.random.default_rng(7)
        for normal in random_unit(rng, 4):
            local = rotate_exact(normal[None], world, n)[0]
            back = local_to_world(normal, local, n)
            cos = sphere.oct_texel_directions(n) @ normal
            region = (cos > math.cos(math.radians(80.0))) & np.isfinite(back)
            err = np.abs(back - world)[region].max() / np.abs(world).max()
            assert err < tol

    def test_round_trip_error_falls_with_resolution(self):
        normal = np.asarray(NORMALS["generic"]) / np.linalg.norm(NORMALS["generic"])
        errs = []
        for n in (8, 16, 32):
            world = smooth_world(n)
            back = local_to_world(normal, rotate_exact(normal[None], world, n)[0], n)
            region = sphere.oct_texel_directions(n) @ normal > math.cos(math.radians(80.0))
            errs.append(np.sqrt(np.mean((back - world)[region] ** 2)))
        assert errs[0] > 1.6 * errs[1] > 1.6**2 * errs[2]

    @pytest.mark.parametrize(
        ("args", "match"),
        [
            (((1.0, 0.0), 16, 8), r"normal.shape=\(2,\) but expected \(3,\)"),
            (((0.0, 0.0, 0.0), 16, 8), "zero-length or non-finite"),
            (((math.nan, 0.0, 1.0), 16, 8), "zero-length or non-finite"),
            (((0.0, 0.0, 1.0), 12, 8), "n_source=12 but expected a power of two"),
            (((0.0, 0.0, 1.0), 16, 1), "n_target=1 but expected a power of two"),
            (((0.0, 0.0, 1.0), 16, 8.0), "n_target=8.0 but expected a power of two"),
            (((0.0, 0.0, 1.0), 16, 8, 0), "ss=0 but expected an integer >= 1"),
        ],
    )
    def test_invalid(self, args, match):
        with pytest.raises(ValueError, match=match):
            resampling_matrix(*args)


class TestWaveletRotationMatrix:
    @pytest.mark.parametrize("name", ["generic", "-z", "+x equator lower branch"])
    @pytest.mark.parametrize(("n_s", "n_t"), [(16, 8), (8, 16)])
    def test_threshold_zero_is_the_haar_product(self, name, n_s, n_t):
        s = resampling_matrix(NORMALS[name], n_s, n_t)
        r = wavelet_rotation_matrix(NORMALS[name], n_s, n_t, threshold=0.0)
        assert isinstance(r, sp.csr_matrix)
        assert r.shape == (n_t * n_t, n_s * n_s)
        h_s, h_t = haar_matrix(n_s), haar_matrix(n_t)
        np.testing.assert_allclose(r.toarray(), h_t @ s.toarray() @ h_s.T, rtol=0, atol=1e-14)
        # ... and back: H_t^T R H_s == S.
        np.testing.assert_allclose(h_t.T @ r.toarray() @ h_s, s.toarray(), rtol=0, atol=1e-14)

    def test_rotates_coefficients(self):
        n_s, n_t = 16, 8
        world = smooth_world(n_s)
        r = wavelet_rotation_matrix(NORMALS["generic"], n_s, n_t, threshold=0.0)
        local = rotate_exact(np.array([NORMALS["generic"]]), world, n_t)[0]
        coefs = (r @ haar2d(world).ravel()).reshape(n_t, n_t)
        np.testing.assert_allclose(coefs, haar2d(local), atol=1e-13)
        np.testing.assert_allclose(ihaar2d(coefs), local, atol=1e-13)

    @pytest.mark.parametrize("threshold", [1e-2, 1e-3])
    def test_threshold_error_is_the_dropped_energy(self, threshold):
        # H is orthonormal: the error of H_t^T R H_s against S is exactly the Frobenius norm of
        # the dropped entries, each below threshold * max|R|.
        n_s, n_t = 16, 16
        r0 = wavelet_rotation_matrix(NORMALS["generic"], n_s, n_t, threshold=0.0)
        r = wavelet_rotation_matrix(NORMALS["generic"], n_s, n_t, threshold=threshold)
        bound = threshold * np.abs(r0.data).max()
        assert np.abs(r.data).min() >= bound
        dropped = (r0 - r).toarray()
        assert np.abs(dropped).max() < bound
        h_s, h_t = haar_matrix(n_s), haar_matrix(n_t)
        s = resampling_matrix(NORMALS["generic"], n_s, n_t).toarray()
        err = np.linalg.norm(h_t.T @ r.toarray() @ h_s - s)
        assert err == pytest.approx(np.linalg.norm(dropped), rel=1e-9)
        assert err <= bound * math.sqrt(r0.nnz - r.nnz)

    def test_sparsity_and_error_at_32(self):
        # ALGORITHMS.md 4.4 (32x32 hemi from 32x32 full, 4x4 supersampling): about 26k / 31k /
        # 31.5k non-zeros (2.5 / 3.0 / 3.0 %) at 1e-2 / 1e-3 / 1e-4, against ~2.75k for S.
        n = 32
        normal = NORMALS["generic"]
        s = resampling_matrix(normal, n, n)
        r0 = wavelet_rotation_matrix(normal, n, n, threshold=0.0)
        norm0 = np.linalg.norm(r0.data)
        nnz, errs = [], []
        for threshold in (1e-2, 1e-3, 1e-4):
            r = wavelet_rotation_matrix(normal, n, n, threshold=threshold)
            nnz.append(r.nnz)
            errs.append(sp.linalg.norm(r0 - r) / norm0)
        assert 2000 < s.nnz < 3500
        assert nnz[0] < nnz[1] < nnz[2] <= r0.nnz < 0.04 * n**4
        assert 0.02 * n**4 < nnz[0]
        assert errs[0] < 3e-2
        assert errs[1] < 1.5e-3
        assert errs[2] < 1e-4

    @pytest.mark.parametrize("threshold", [-1e-3, math.inf, math.nan, "1e-3", True])
    def test_invalid_threshold(self, threshold):
        with pytest.raises(ValueError, match="but expected a finite float >= 0"):
            wavelet_rotation_matrix(NORMALS["generic"], 8, 8, threshold=threshold)


class TestBuildRotationTable:
    def test_fields_and_shapes(self, pixel_table):
        t = pixel_table
        assert (t.n_source, t.n_target, t.m, t.ss, t.threshold) == (16, 8, 8, 4, 0.0)
        assert t.domain is Domain.PIXEL
        assert t.n_normals == 64
        assert t.n_matrices == 64 + 16
        assert t.matrices.shape == (80 * 64, 256)
        assert t.dtype == np.float64
        np.testing.assert_array_equal(t.normals, sphere.oct_texel_directions(8).reshape(-1, 3))
        assert t.nbytes == t.matrices.data.nbytes + t.matrices.indices.nbytes + (
            t.matrices.indptr.nbytes
        )

    def test_equator_twins(self, pixel_table):
        fn = pixel_table.frame_normals
        np.testing.assert_array_equal(fn[:64], pixel_table.normals)
        twins = fn[64:]
        assert twins.shape == (16, 3)
        assert np.all(twins[:, 2] == 0.0) and np.all(np.signbit(twins[:, 2]))
        on_equator = pixel_table.normals[:, 2] == 0.0
        np.testing.assert_array_equal(twins[:, :2], pixel_table.normals[on_equator, :2])

    @pytest.mark.parametrize("k", [0, 9, 27, 63, 64, 79])
    def test_matrices_are_those_of_the_frame_normals(self, pixel_table, wavelet_table, k):
        normal = pixel_table.frame_normals[k]
        s = resampling_matrix(normal, 16, 8)
        assert abs(pixel_table.matrix(k) - s).max() < 1e-15
        r = wavelet_rotation_matrix(normal, 16, 8, threshold=0.0)
        assert abs(wavelet_table.matrix(k) - r).max() < 1e-15

    def test_default_is_float32_wavelet_thresholded(self):
        t = build_rotation_table(8, 8, 4)
        assert t.domain is Domain.WAVELET and t.dtype == np.float32 and t.threshold == 1e-3
        r = wavelet_rotation_matrix(t.frame_normals[5], 8, 8, threshold=1e-3)
        got = t.matrix(5)
        assert got.nnz == r.nnz
        np.testing.assert_allclose(got.toarray(), r.toarray(), rtol=1e-6, atol=1e-7)

    def test_matrix_index_checked(self, pixel_table):
        with pytest.raises(ValueError, match=r"k=80 but expected an integer in \[0, 80\)"):
            pixel_table.matrix(80)

    @pytest.mark.parametrize(
        ("kwargs", "match"),
        [
            ({"m": 6}, "m=6 but expected a power of two >= 2"),
            ({"domain": "haar"}, "domain='haar' but expected one of 'pixel', 'wavelet'"),
            ({"dtype": np.int32}, "expected one of \\['float32', 'float64'\\]"),
            ({"ss": -1}, "ss=-1 but expected"),
            ({"threshold": -0.1}, "threshold=-0.1 but expected"),
        ],
    )
    def test_invalid(self, kwargs, match):
        args = {"n_source": 8, "n_target": 8, "m": 4, **kwargs}
        with pytest.raises(ValueError, match=match):
            build_rotation_table(**args)

    def test_table_validates_its_fields(self, pixel_table):
        fields = {
            "n_source": 16,
            "n_target": 8,
            "m": 8,
            "ss": 4,
            "threshold": 0.0,
            "domain": "pixel",
        }
        with pytest.raises(TypeError, match="expected a scipy sparse matrix"):
            RotationTable(**fields, matrices=np.zeros((80 * 64, 256)))
        with pytest.raises(ValueError, match=r"matrices.shape=\(64, 256\) but expected"):
            RotationTable(**fields, matrices=sp.csr_matrix((64, 256)))
        t = RotationTable(**fields, matrices=pixel_table.matrices)
        assert t.domain is Domain.PIXEL


class TestRotationTableIO:
    def test_round_trip(self, wavelet_table, tmp_path):
        path = tmp_path / "table.npz"
        wavelet_table.save(path)
        back = RotationTable.load(path)
        for name in ("n_source", "n_target", "m", "ss", "threshold", "domain"):
            assert getattr(back, name) == getattr(wavelet_table, name)
        assert back.domain is Domain.WAVELET
        for name in ("data", "indices", "indptr"):
            np.testing.assert_array_equal(
                getattr(back.matrices, name), getattr(wavelet_table.matrices, name)
            )
        assert back.matrices.dtype == wavelet_table.matrices.dtype

    def test_save_is_atomic_and_overwrites(self, pixel_table, wavelet_table, tmp_path):
        path = tmp_path / "t.npz"
        wavelet_table.save(path)
        pixel_table.save(path)
        assert RotationTable.load(path).domain is Domain.PIXEL
        assert sorted(os.listdir(tmp_path)) == ["t.npz"]  # no temporary file left behind

    def test_missing_file(self, tmp_path):
        with pytest.raises(FileNotFoundError, match="no such rotation table file"):
            RotationTable.load(tmp_path / "nope.npz")

    @pytest.mark.parametrize("damage", ["garbage", "truncated", "other npz", "bad index"])
    def test_corrupt_file_names_the_file(self, pixel_table, tmp_path, damage):
        path = tmp_path / "bad.npz"
        if damage == "garbage":
            path.write_bytes(b"not a zip file at all")
        elif damage == "truncated":
            pixel_table.save(path)
            path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
        elif damage == "other npz":
            np.savez(path, x=np.arange(3))
        else:
            good = tmp_path / "good.npz"
            pixel_table.save(good)
            with np.load(good) as npz:
                arrays = {name: npz[name] for name in npz.files}
            arrays["indices"] = arrays["indices"].copy()
            arrays["indices"][3] = 10_000  # a column index out of range
            with open(path, "wb") as fh:
                np.savez(fh, **arrays)
        with pytest.raises(ValueError, match=r"bad\.npz: not a readable rotation table"):
            RotationTable.load(path)


class TestCachedRotationTable:
    ARGS: ClassVar[dict[str, Any]] = {
        "n_source": 8,
        "n_target": 8,
        "m": 4,
        "ss": 2,
        "domain": "pixel",
        "threshold": 1e-3,
    }

    def test_filename(self):
        assert rotation_table_filename(**self.ARGS) == "rotation_pixel_s8_t8_m4_ss2_th0.001.npz"
        name = rotation_table_filename(32, 32, 32, 4, Domain.WAVELET, 1e-4, dtype="float64")
        assert name == "rotation_wavelet_s32_t32_m32_ss4_th0.0001_float64.npz"

    def test_builds_then_hits(self, tmp_path, monkeypatch):
        first = cached_rotation_table(tmp_path / "cache", **self.ARGS)
        path = tmp_path / "cache" / rotation_table_filename(**self.ARGS)
        assert path.is_file()
        mtime = path.stat().st_mtime_ns

        def no_build(*args, **kwargs):
            raise AssertionError("the cache was rebuilt")

        monkeypatch.setattr(rotation, "build_rotation_table", no_build)
        time.sleep(0.01)
        second = cached_rotation_table(tmp_path / "cache", **self.ARGS)
        assert path.stat().st_mtime_ns == mtime
        assert (second.matrices != first.matrices).nnz == 0

    def test_corrupt_file_is_rebuilt_with_a_warning(self, tmp_path, caplog):
        path = tmp_path / rotation_table_filename(**self.ARGS)
        path.write_bytes(b"\x00" * 100)
        with caplog.at_level("WARNING", logger="relight.rotation"):
            table = cached_rotation_table(tmp_path, **self.ARGS)
        assert str(path) in caplog.text and "rebuilding" in caplog.text
        assert RotationTable.load(path).matrices.nnz == table.matrices.nnz > 0

    def test_mismatched_file_is_rebuilt(self, tmp_path, caplog):
        path = tmp_path / rotation_table_filename(**self.ARGS)
        build_rotation_table(**{**self.ARGS, "ss": 1}).save(path)
        with caplog.at_level("WARNING", logger="relight.rotation"):
            table = cached_rotation_table(tmp_path, **self.ARGS)
        assert "'ss': 1" in caplog.text
        assert table.ss == 2 and RotationTable.load(path).ss == 2


class TestRotate:
    @pytest.mark.parametrize("dtype", ["float64", "float32"])
    @pytest.mark.parametrize("blend", ["bilinear", "nearest"])
    def test_pixel_table_is_exact_at_sampled_normals(self, dtype, blend):
        table = build_rotation_table(16, 8, 8, domain="pixel", dtype=dtype)
        world = smooth_world(16)
        normals = table.frame_normals  # the grid and the lower-branch twins of the equator
        got = rotate(table, normals, world, blend=blend)
        assert got.shape == (80, 8, 8) and got.dtype == np.float64
        np.testing.assert_allclose(got, rotate_exact(normals, world, 8), atol=TABLE_TOL[dtype])

    def test_wavelet_table_is_exact_at_sampled_normals(self, wavelet_table):
        world = smooth_world(16)
        normals = wavelet_table.frame_normals
        coefs = rotate(wavelet_table, normals, haar2d(world))
        np.testing.assert_allclose(ihaar2d(coefs), rotate_exact(normals, world, 8), atol=1e-12)

    @pytest.mark.parametrize("where", ["anywhere", "near the equator", "near -z"])
    def test_bilinear_beats_nearest_between_samples(self, pixel_table, where):
        # Measured rms errors (n_s = 16, n_t = 8, m = 8): bilinear 0.029 / nearest 0.074 for
        # random normals.
        rng = np.random.default_rng(11)
        normals = random_unit(rng, 200)
        if where == "near the equator":
            normals[:, 2] = rng.uniform(-0.1, 0.1, 200)
        elif where == "near -z":
            normals[:, 2] = -np.abs(normals[:, 2]) - 3.0
        world = smooth_world(16)
        exact = rotate_exact(normals, world, 8)
        err = {
            blend: np.sqrt(np.mean((rotate(pixel_table, normals, world, blend) - exact) ** 2))
            for blend in ("bilinear", "nearest")
        }
        assert err["bilinear"] < 0.6 * err["nearest"]
        assert err["bilinear"] < 0.05

    def test_equator_does_not_blend_turned_frames(self, pixel_table):
        # Just below the equator near +x the tangent frame is turned by 180 degrees against the
        # sampled equator normals' (n_z = +0): their lower-branch twins must be used.
        normals = np.array([[1.0, 0.05, -0.01], [1.0, 0.05, 0.01], [0.7, -0.7, -0.02]])
        world = smooth_world(16)
        exact = rotate_exact(normals, world, 8)
        got = rotate(pixel_table, normals, world)
        assert np.abs(got - exact).max() < 0.1 * np.ptp(exact)

    def test_error_falls_with_grid(self):
        rng = np.random.default_rng(12)
        normals = random_unit(rng, 100)
        world = smooth_world(16)
        exact = rotate_exact(normals, world, 8)
        errs = []
        for m in (4, 8, 16):
            table = build_rotation_table(16, 8, m, domain="pixel")
            errs.append(np.sqrt(np.mean((rotate(table, normals, world) - exact) ** 2)))
        assert errs[0] > 1.5 * errs[1] > 1.5**2 * errs[2]

    def test_nearest_uses_one_sampled_matrix(self, pixel_table):
        k = 27
        normal = pixel_table.normals[k] + (0.02, -0.01, 0.015)
        world = smooth_world(16)
        got = rotate(pixel_table, normal[None], world, blend=Blend.NEAREST)
        expected = rotate_exact(pixel_table.normals[k][None], world, 8)
        np.testing.assert_allclose(got, expected, atol=1e-13)

    @pytest.mark.parametrize("table_name", ["pixel_table", "wavelet_table"])
    def test_batch_of_world_maps(self, request, table_name):
        table = request.getfixturevalue(table_name)
        rng = np.random.default_rng(13)
        normals = random_unit(rng, 9)
        worlds = rng.uniform(0.0, 1.0, size=(9, 16, 16))
        got = rotate(table, normals, worlds)
        assert got.shape == (9, 8, 8)
        for k in range(9):
            one = rotate(table, normals[k : k + 1], worlds[k])[0]
            np.testing.assert_allclose(got[k], one, atol=1e-14)

    def test_many_normals_one_map_takes_the_full_product(self, pixel_table):
        # The path that multiplies every stored matrix at once agrees with the row-selection
        # path used for few normals.
        rng = np.random.default_rng(14)
        normals = random_unit(rng, 300)
        world = smooth_world(16)
        full = rotate(pixel_table, normals, world)
        few = np.concatenate(
            [rotate(pixel_table, normals[k : k + 3], world) for k in range(0, 300, 3)]
        )
        np.testing.assert_allclose(full, few, atol=1e-14)

    def test_constant_map_stays_constant(self, pixel_table):
        normals = random_unit(np.random.default_rng(15), 20)
        got = rotate(pixel_table, normals, np.full((16, 16), 2.5))
        np.testing.assert_allclose(got, 2.5, rtol=1e-13)

    def test_no_normals(self, pixel_table):
        assert rotate(pixel_table, np.zeros((0, 3)), np.zeros((16, 16))).shape == (0, 8, 8)

    @pytest.mark.parametrize(
        ("normals", "world", "blend", "match"),
        [
            (np.zeros((2, 2)), np.zeros((16, 16)), "bilinear", r"normals.shape=\(2, 2\)"),
            (np.zeros((2, 3)), np.zeros((16, 16)), "bilinear", "zero-length or non-finite"),
            (np.ones((2, 3)), np.zeros((8, 8)), "bilinear", r"world.shape=\(8, 8\) but"),
            (np.ones((2, 3)), np.zeros((3, 16, 16)), "bilinear", r"\(2, 16, 16\)"),
            (np.ones((2, 3)), np.zeros((16, 16)), "cubic", "'bilinear', 'nearest'"),
        ],
    )
    def test_invalid(self, pixel_table, normals, world, blend, match):
        with pytest.raises(ValueError, match=match):
            rotate(pixel_table, normals, world, blend=blend)

    def test_table_type_checked(self):
        with pytest.raises(TypeError, match="expected RotationTable"):
            rotate("table", np.ones((1, 3)), np.zeros((16, 16)))  # type: ignore[arg-type]


class TestRotateExact:
    def test_matches_resampling_matrix(self):
        world = smooth_world(16)
        normals = np.array(list(NORMALS.values()))
        got = rotate_exact(normals, world, 8)
        assert got.shape == (len(NORMALS), 8, 8) and got.dtype == np.float64
        for k, normal in enumerate(normals):
            expected = resampling_matrix(normal, 16, 8) @ world.ravel()
            np.testing.assert_allclose(got[k].ravel(), expected, atol=1e-14)

    def test_batch_of_world_maps(self):
        rng = np.random.default_rng(21)
        normals = random_unit(rng, 5)
        worlds = rng.uniform(size=(5, 16, 16))
        got = rotate_exact(normals, worlds, 8, ss=2)
        for k in range(5):
            np.testing.assert_allclose(got[k], rotate_exact(normals[k : k + 1], worlds[k], 8, 2)[0])

    def test_upper_hemisphere_of_a_rotated_cap(self):
        # A world map equal to 1 on the hemisphere around n gives ~1 in n's local frame.
        normal = np.array([0.48, 0.6, 0.64])
        n = 32
        world = (sphere.oct_texel_directions(n) @ normal > 0).astype(np.float64)
        local = rotate_exact(normal[None], world, 16)[0]
        np.testing.assert_allclose(local[2:-2, 2:-2], 1.0, rtol=1e-14)
        assert local.mean() > 0.9

    def test_invalid(self):
        with pytest.raises(ValueError, match=r"world_map.shape=\(16, 8\) but expected"):
            rotate_exact(np.ones((1, 3)), np.zeros((16, 8)), 8)
        with pytest.raises(ValueError, match=r"world_map.shape\[-1\]=12 but expected"):
            rotate_exact(np.ones((1, 3)), np.zeros((12, 12)), 8)
        with pytest.raises(ValueError, match=r"world_map.shape=\(2, 16, 16\) but expected"):
            rotate_exact(np.ones((3, 3)), np.zeros((2, 16, 16)), 8)
        with pytest.raises(ValueError, match="n_target=6 but expected a power of two"):
            rotate_exact(np.ones((1, 3)), np.zeros((16, 16)), 6)


@pytest.fixture(scope="module")
def small_pixel_table():
    return build_rotation_table(16, 8, 8, ss=2, domain="pixel", threshold=0.0)


class TestRotateToWorld:
    """The transposed rotation that carries local texel integrals to the world map."""

    def test_adjoint_of_rotate(self, small_pixel_table):
        rng = np.random.default_rng(11)
        normals = rng.normal(size=(20, 3))
        local = rng.uniform(size=(20, 2, 64))
        world = rng.uniform(size=(20, 16, 16))
        moved = rotate_to_world(small_pixel_table, normals, local)  # (20, 2, 256)
        there = rotate(small_pixel_table, normals, world).reshape(20, 64)
        lhs = np.einsum("kcs,ks->kc", moved, world.reshape(20, -1))
        rhs = np.einsum("kct,kt->kc", local, there)
        np.testing.assert_allclose(lhs, rhs, rtol=1e-6)

    def test_integrals_conserved(self, small_pixel_table):
        rng = np.random.default_rng(12)
        normals = rng.normal(size=(30, 3))
        local = rng.uniform(size=(30, 3, 8, 8))
        moved = rotate_to_world(small_pixel_table, normals, local)
        np.testing.assert_allclose(moved.sum(-1), local.reshape(30, 3, -1).sum(-1), rtol=1e-5)

    def test_lands_on_the_normals_side(self, small_pixel_table):
        normals = np.array([[0.0, 0.0, 1.0], [0.6, -0.8, 0.0], [0.0, 0.0, -1.0]])
        moved = rotate_to_world(small_pixel_table, normals, np.ones((3, 1, 64)))
        dirs = sphere.oct_texel_directions(16).reshape(-1, 3)
        for k, nrm in enumerate(normals):
            mass = moved[k, 0]
            # blending spans sampled normals up to ~25 degrees away on an 8 x 8 grid
            below = mass[dirs @ nrm < -0.5].sum()
            assert below < 1e-9 * mass.sum()
            assert mass[dirs @ nrm > 0].sum() > 0.8 * mass.sum()  # measured 0.85-0.92

    def test_errors(self, small_pixel_table):
        with pytest.raises(ValueError, match="expected"):
            rotate_to_world(small_pixel_table, np.ones((2, 3)), np.ones((3, 1, 64)))
        wavelet = build_rotation_table(8, 8, 4, ss=1, domain="wavelet")
        with pytest.raises(ValueError, match="pixel"):
            rotate_to_world(wavelet, np.ones((1, 3)), np.ones((1, 1, 64)))
