"""Tests for relight.haar: the nonstandard orthonormal 2D Haar transform and truncation."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest
import scipy.sparse

from relight import haar

DTYPES = [np.float32, np.float64]
# Relative tolerances per dtype for round trips and Parseval.
RTOL = {np.float32: 2e-6, np.float64: 1e-13}

# A 4x4 ramp x[i, j] = 4 i + j + 1 and its coefficients, by hand (ALGORITHMS.md 2.2):
# level-1 groups give averages [[7, 11], [23, 27]], psi^(j) = -1, psi^(i) = -4, psi^(ij) = 0;
# the level-0 group of the averages gives 34, -4, -16, 0.
RAMP_4 = np.arange(1.0, 17.0).reshape(4, 4)
RAMP_4_COEFFS = np.array(
    [
        [34.0, -4.0, -1.0, -1.0],
        [-16.0, 0.0, -1.0, -1.0],
        [-4.0, -4.0, 0.0, 0.0],
        [-4.0, -4.0, 0.0, 0.0],
    ]
)
# A unit pixel at (i, j) = (1, 2): it is "c" of the level-1 group (0, 1), so that group gives
# avg +1/2, psi^(j) +1/2, psi^(i) -1/2, psi^(ij) -1/2; the averages [[0, 1/2], [0, 0]] put it at
# "b" of the level-0 group: avg 1/4, psi^(j) -1/4, psi^(i) +1/4, psi^(ij) -1/4.
DELTA_4 = np.zeros((4, 4))
DELTA_4[1, 2] = 1.0
DELTA_4_COEFFS = np.array(
    [
        [0.25, -0.25, 0.0, 0.5],
        [0.25, -0.25, 0.0, 0.0],
        [0.0, -0.5, 0.0, -0.5],
        [0.0, 0.0, 0.0, 0.0],
    ]
)


def hdr_sky_sun(n: int, sun_value: float = 2000.0) -> np.ndarray:
    """A smooth sky (0.2 .. 1.7) plus a 3x3-texel sun 2000 times brighter, off the dyadic grid."""
    t = (np.arange(n) + 0.5) / n
    sky = 0.2 + np.add.outer(t, 0.5 * t**2)
    r0, c0 = n // 4 + 1, 5 * n // 8 + 1
    sky[r0 : r0 + 3, c0 : c0 + 3] += sun_value
    return sky


def basis_function(n: int, level: int, ctype: int, p: int, q: int) -> np.ndarray:
    """The discrete orthonormal basis function of a coefficient, built from its definition."""
    if ctype == haar.CoefficientType.SCALING:
        return np.full((n, n), 1.0 / n)
    size = n >> level  # side of the support square in pixels
    half = size // 2
    local_i = np.where(np.arange(size) < half, 1.0, -1.0)  # psi along the first index
    local_j = local_i.copy()
    ones = np.ones(size)
    if ctype == haar.CoefficientType.PSI_J:
        pattern = np.outer(ones, local_j)
    elif ctype == haar.CoefficientType.PSI_I:
        pattern = np.outer(local_i, ones)
    else:
        pattern = np.outer(local_i, local_j)
    out = np.zeros((n, n))
    out[p * size : (p + 1) * size, q * size : (q + 1) * size] = pattern * (2.0**level / n)
    return out


class TestHaar2d:
    def test_smoke_shape_and_dtype(self):
        rng = np.random.default_rng(0)
        for dtype in DTYPES:
            x = rng.normal(size=(3, 8, 8)).astype(dtype)
            c = haar.haar2d(x)
            assert c.shape == x.shape
            assert c.dtype == dtype
        assert haar.haar2d(np.ones((4, 4), dtype=np.int64)).dtype == np.float64
        assert haar.haar2d(np.ones((4, 4), dtype=np.float16)).dtype == np.float64

    def test_hand_computed_2x2(self):
        # a, b, c, d = 1, 2, 3, 4: (a+b+c+d)/2, (a-b+c-d)/2, (a+b-c-d)/2, (a-b-c+d)/2.
        np.testing.assert_array_equal(
            haar.haar2d(np.array([[1.0, 2.0], [3.0, 4.0]])), [[5.0, -1.0], [-2.0, 0.0]]
        )

    @pytest.mark.parametrize(
        ("pixels", "coeffs"), [(RAMP_4, RAMP_4_COEFFS), (DELTA_4, DELTA_4_COEFFS)]
    )
    def test_hand_computed_4x4(self, pixels, coeffs):
        np.testing.assert_allclose(haar.haar2d(pixels), coeffs, rtol=0, atol=1e-15)

    def test_n1_is_identity(self):
        x = np.array([[[3.5]], [[-2.0]]])
        np.testing.assert_array_equal(haar.haar2d(x), x)
        np.testing.assert_array_equal(haar.ihaar2d(x), x)

    def test_constant_map_has_only_the_scaling_coefficient(self):
        c = haar.haar2d(np.full((16, 16), 2.5))
        assert c[0, 0] == pytest.approx(2.5 * 16)
        c[0, 0] = 0.0
        np.testing.assert_array_equal(c, 0.0)

    @pytest.mark.parametrize("dtype", DTYPES)
    def test_parseval(self, dtype):
        rng = np.random.default_rng(1)
        x = rng.lognormal(sigma=2.0, size=(20, 32, 32)).astype(dtype)
        c = haar.haar2d(x)
        e_pix = np.sum(x.astype(np.float64) ** 2, axis=(-2, -1))
        e_coef = np.sum(c.astype(np.float64) ** 2, axis=(-2, -1))
        np.testing.assert_allclose(e_coef, e_pix, rtol=10 * RTOL[dtype])

    @pytest.mark.parametrize("dtype", DTYPES)
    def test_round_trip(self, dtype):
        rng = np.random.default_rng(2)
        x = rng.normal(size=(4, 2, 64, 64)).astype(dtype)
        y = haar.ihaar2d(haar.haar2d(x))
        assert y.dtype == dtype
        np.testing.assert_allclose(y, x, rtol=0, atol=RTOL[dtype] * np.abs(x).max() * 4)

    def test_batch_equals_loop_of_singles(self):
        rng = np.random.default_rng(3)
        x = rng.normal(size=(5, 3, 16, 16))
        c = haar.haar2d(x)
        for idx in np.ndindex(5, 3):
            np.testing.assert_array_equal(c[idx], haar.haar2d(x[idx]))

    def test_large_batch_blocks_equal_single_pass(self, monkeypatch):
        rng = np.random.default_rng(4)
        x = rng.normal(size=(37, 8, 8))
        expected = np.stack([haar.haar2d(m) for m in x])
        monkeypatch.setattr(haar, "_BLOCK_ELEMENTS", 5 * 64)  # 5 maps per block, 37 = 7*5 + 2
        np.testing.assert_array_equal(haar.haar2d(x), expected)
        np.testing.assert_array_equal(haar.ihaar2d(expected), haar.ihaar2d(expected[None])[0])

    def test_non_contiguous_input(self):
        rng = np.random.default_rng(5)
        x = rng.normal(size=(16, 16, 3))
        view = np.moveaxis(x, -1, 0)
        np.testing.assert_allclose(haar.haar2d(view), haar.haar2d(view.copy()), atol=1e-15)

    def test_linear(self):
        rng = np.random.default_rng(6)
        x, y = rng.normal(size=(2, 8, 8))
        np.testing.assert_allclose(
            haar.haar2d(2.0 * x - 3.0 * y), 2.0 * haar.haar2d(x) - 3.0 * haar.haar2d(y), atol=1e-13
        )

    @pytest.mark.parametrize("shape", [(4, 8), (3, 6, 6), (8,), (5, 5), (0, 0)])
    def test_rejects_bad_shapes(self, shape):
        with pytest.raises(ValueError, match=r"maps.shape=.* but expected \(\.\.\., n, n\)"):
            haar.haar2d(np.zeros(shape))

    def test_rejects_complex(self):
        with pytest.raises(TypeError, match=r"maps\.dtype=complex128 but expected a real"):
            haar.haar2d(np.zeros((4, 4), dtype=complex))


class TestIhaar2d:
    def test_hand_computed_2x2(self):
        np.testing.assert_array_equal(
            haar.ihaar2d(np.array([[5.0, -1.0], [-2.0, 0.0]])), [[1.0, 2.0], [3.0, 4.0]]
        )

    @pytest.mark.parametrize(
        ("pixels", "coeffs"), [(RAMP_4, RAMP_4_COEFFS), (DELTA_4, DELTA_4_COEFFS)]
    )
    def test_hand_computed_4x4(self, pixels, coeffs):
        np.testing.assert_allclose(haar.ihaar2d(coeffs), pixels, rtol=0, atol=1e-14)

    def test_inverse_of_forward_and_back(self):
        rng = np.random.default_rng(7)
        c = rng.normal(size=(3, 32, 32))
        np.testing.assert_allclose(haar.haar2d(haar.ihaar2d(c)), c, atol=1e-13)

    def test_float32_stays_float32(self):
        assert haar.ihaar2d(np.ones((2, 4, 4), dtype=np.float32)).dtype == np.float32

    def test_rejects_non_power_of_two(self):
        with pytest.raises(ValueError, match=r"coeffs.shape=\(6, 6\) but expected"):
            haar.ihaar2d(np.zeros((6, 6)))


class TestHaarMatrix:
    @pytest.mark.parametrize("n", [1, 2, 4, 8, 16])
    def test_orthonormal(self, n):
        h = haar.haar_matrix(n)
        assert h.shape == (n * n, n * n)
        np.testing.assert_allclose(h @ h.T, np.eye(n * n), atol=1e-14)
        np.testing.assert_allclose(h.T @ h, np.eye(n * n), atol=1e-14)

    def test_matches_transform(self):
        rng = np.random.default_rng(8)
        x = rng.normal(size=(8, 8))
        np.testing.assert_allclose(
            haar.haar_matrix(8) @ x.ravel(), haar.haar2d(x).ravel(), atol=1e-14
        )

    def test_entries_are_plus_minus_2l_over_n(self):
        h = haar.haar_matrix(8)
        levels = np.maximum(haar.coefficient_levels(8).ravel(), 0)
        nonzero = h != 0
        magnitude = np.where(nonzero, np.abs(h), np.nan)
        np.testing.assert_allclose(np.nanmax(magnitude, axis=1), 2.0**levels / 8, rtol=1e-15)
        np.testing.assert_allclose(np.nanmin(magnitude, axis=1), 2.0**levels / 8, rtol=1e-15)

    @pytest.mark.parametrize("n", [0, 3, 12, -4, 2.0, True])
    def test_rejects_bad_n(self, n):
        with pytest.raises(ValueError, match="but expected a power of two"):
            haar.haar_matrix(n)

    def test_rejects_large_n(self):
        with pytest.raises(ValueError, match=r"n=128 but expected n <= 64"):
            haar.haar_matrix(128)


class TestCoefficientLayout:
    """coefficient_levels, coefficient_types and coefficient_squares."""

    def test_hand_computed_n4(self):
        np.testing.assert_array_equal(
            haar.coefficient_levels(4),
            [[-1, 0, 1, 1], [0, 0, 1, 1], [1, 1, 1, 1], [1, 1, 1, 1]],
        )
        np.testing.assert_array_equal(
            haar.coefficient_types(4), [[0, 1, 1, 1], [2, 3, 1, 1], [2, 2, 3, 3], [2, 2, 3, 3]]
        )
        p, q = haar.coefficient_squares(4)
        np.testing.assert_array_equal(p, [[0, 0, 0, 0], [0, 0, 1, 1], [0, 0, 0, 0], [1, 1, 1, 1]])
        np.testing.assert_array_equal(q, [[0, 0, 0, 1], [0, 0, 0, 1], [0, 1, 0, 1], [0, 1, 0, 1]])

    @pytest.mark.parametrize("n", [1, 2, 8, 64])
    def test_counts_per_level_and_type(self, n):
        levels = haar.coefficient_levels(n)
        types = haar.coefficient_types(n)
        p, q = haar.coefficient_squares(n)
        assert np.count_nonzero(levels == -1) == 1
        assert levels[0, 0] == -1
        assert types[0, 0] == haar.CoefficientType.SCALING
        for lev in range(int(np.log2(n))):
            at = levels == lev
            for t in (1, 2, 3):
                sel = at & (types == t)
                assert np.count_nonzero(sel) == 4**lev
                # Every square of the level appears exactly once per type.
                squares = {(int(a), int(b)) for a, b in zip(p[sel], q[sel], strict=True)}
                assert squares == {(a, b) for a in range(2**lev) for b in range(2**lev)}

    @pytest.mark.parametrize("n", [2, 4, 8, 16])
    def test_rows_of_haar_matrix_are_the_dyadic_basis(self, n):
        # Every row of H is supported exactly on the coefficient's square, with the
        # +-2^l / n sign pattern of its type.
        h = haar.haar_matrix(n)
        levels = haar.coefficient_levels(n).ravel()
        types = haar.coefficient_types(n).ravel()
        p, q = (a.ravel() for a in haar.coefficient_squares(n))
        for k in range(n * n):
            expected = basis_function(n, levels[k], types[k], p[k], q[k])
            np.testing.assert_allclose(h[k].reshape(n, n), expected, atol=1e-15, err_msg=f"{k=}")

    def test_returns_copies(self):
        levels = haar.coefficient_levels(4)
        levels[0, 0] = 99
        assert haar.coefficient_levels(4)[0, 0] == -1

    def test_rejects_bad_n(self):
        for fn in (haar.coefficient_levels, haar.coefficient_types, haar.coefficient_squares):
            with pytest.raises(ValueError, match="n=6 but expected a power of two"):
                fn(6)


class TestSparseCoeffs:
    def make(self) -> haar.SparseCoeffs:
        return haar.SparseCoeffs(
            n=4,
            indices=np.array([[0, 3, 9], [0, 1, 15]]),
            values=np.array([[1.0, 2, 3], [4, 5, 6]]),
        )

    def test_dense(self):
        s = self.make()
        d = s.dense()
        assert d.shape == (2, 4, 4)
        assert s.indices.dtype == np.int32
        assert (s.m, s.k) == (2, 3)
        assert d[0, 0, 3] == 2.0 and d[0, 2, 1] == 3.0 and d[1, 3, 3] == 6.0
        assert np.count_nonzero(d) == 6

    def test_to_csr(self):
        s = self.make()
        csr = s.to_csr()
        assert isinstance(csr, scipy.sparse.csr_matrix)
        assert csr.shape == (2, 16)
        np.testing.assert_array_equal(csr.toarray(), s.dense().reshape(2, 16))

    def test_rejects_unsorted(self):
        with pytest.raises(ValueError, match="not strictly increasing"):
            haar.SparseCoeffs(n=4, indices=np.array([[3, 0]]), values=np.ones((1, 2)))

    def test_rejects_out_of_range(self):
        with pytest.raises(ValueError, match=r"indices span \[0, 16\] but expected \[0, 16\)"):
            haar.SparseCoeffs(n=4, indices=np.array([[0, 16]]), values=np.ones((1, 2)))

    def test_rejects_shape_mismatch(self):
        with pytest.raises(ValueError, match=r"values.shape=\(1, 3\) but expected"):
            haar.SparseCoeffs(n=4, indices=np.array([[0, 1]]), values=np.ones((1, 3)))
        with pytest.raises(ValueError, match=r"indices.shape=\(2,\) but expected \(m, k\)"):
            haar.SparseCoeffs(n=4, indices=np.array([0, 1]), values=np.ones(2))

    def test_rejects_bad_dtypes_and_n(self):
        with pytest.raises(TypeError, match=r"indices\.dtype=float64"):
            haar.SparseCoeffs(n=4, indices=np.array([[0.0]]), values=np.ones((1, 1)))
        with pytest.raises(TypeError, match=r"values\.dtype=int64"):
            haar.SparseCoeffs(n=4, indices=np.array([[0]]), values=np.ones((1, 1), dtype=int))
        with pytest.raises(ValueError, match="n=5 but expected a power of two"):
            haar.SparseCoeffs(n=5, indices=np.array([[0]]), values=np.ones((1, 1)))


class TestTruncate:
    @pytest.mark.parametrize("selection", list(haar.Selection))
    def test_keeps_scaling_and_sorted(self, selection):
        rng = np.random.default_rng(10)
        # A map whose scaling coefficient is far from the largest: zero mean, big details.
        x = rng.normal(size=(6, 16, 16))
        x -= x.mean(axis=(-2, -1), keepdims=True)
        s = haar.truncate(haar.haar2d(x), 5, selection)
        assert s.indices.shape == (6, 5) and s.values.shape == (6, 5)
        np.testing.assert_array_equal(s.indices[:, 0], 0)
        assert np.all(np.diff(s.indices, axis=1) > 0)

    def test_keeps_the_largest(self):
        rng = np.random.default_rng(11)
        c = rng.normal(size=(4, 8, 8))
        s = haar.truncate(c, 10)
        flat = np.abs(c.reshape(4, 64))
        for r in range(4):
            others = np.delete(flat[r], s.indices[r])
            kept = np.abs(s.values[r, 1:])  # index 0 is the scaling coefficient
            rest = np.setdiff1d(s.indices[r], [0])
            assert kept.size == rest.size
            assert kept.min() >= others.max()
            np.testing.assert_array_equal(s.values[r], c.reshape(4, 64)[r, s.indices[r]])

    @pytest.mark.parametrize("dtype", DTYPES)
    def test_full_k_is_exact(self, dtype):
        rng = np.random.default_rng(12)
        c = rng.normal(size=(3, 8, 8)).astype(dtype)
        s = haar.truncate(c, 64)
        assert s.values.dtype == dtype
        np.testing.assert_array_equal(s.dense(), c)

    def test_area_weighted_differs_on_hdr_map(self):
        # A sky plus a tiny, very bright sun: by magnitude the fine sun wavelets win, by
        # area the coarse sky structure is kept too.
        c = haar.haar2d(hdr_sky_sun(32)[None])
        mag = haar.truncate(c, 8, haar.Selection.MAGNITUDE)
        area = haar.truncate(c, 8, "area_weighted")
        assert set(mag.indices[0]) != set(area.indices[0])
        levels = haar.coefficient_levels(32).ravel()
        assert levels[area.indices[0]].mean() < levels[mag.indices[0]].mean() - 1
        # Magnitude selection is the better L2 approximation of the factor itself.
        assert haar.approximation_error(c, 8) < haar.approximation_error(c, 8, "area_weighted")

    def test_rejects_bad_k(self):
        c = np.zeros((1, 4, 4))
        bad_k: list[Any] = [0, 17, 2.5, True]
        for k in bad_k:
            with pytest.raises(ValueError, match=r"k=.* but expected an integer in \[1, n \* n"):
                haar.truncate(c, k)

    def test_rejects_bad_selection(self):
        with pytest.raises(ValueError, match="selection='largest' but expected one of"):
            haar.truncate(np.zeros((1, 4, 4)), 2, "largest")

    def test_rejects_bad_input(self):
        with pytest.raises(ValueError, match=r"coeffs.shape=\(4, 4\) but expected \(m, n, n\)"):
            haar.truncate(np.zeros((4, 4)), 2)
        c = np.zeros((2, 4, 4))
        c[1, 2, 2] = np.nan
        with pytest.raises(ValueError, match="1 non-finite value"):
            haar.truncate(c, 2)


class TestApproximationError:
    def test_zero_at_full_k_and_monotone(self):
        rng = np.random.default_rng(13)
        c = haar.haar2d(rng.lognormal(size=(5, 16, 16)))
        assert np.all(haar.approximation_error(c, 256) == 0.0)
        for selection in haar.Selection:
            errs = np.stack([haar.approximation_error(c, k, selection) for k in (1, 4, 16, 64)])
            assert np.all(np.diff(errs, axis=0) <= 1e-15)
            assert np.all((errs >= 0) & (errs <= 1))

    @pytest.mark.parametrize("selection", list(haar.Selection))
    def test_equals_pixel_domain_error(self, selection):
        rng = np.random.default_rng(14)
        x = rng.lognormal(size=(4, 16, 16))
        c = haar.haar2d(x)
        s = haar.truncate(c, 20, selection)
        approx = haar.ihaar2d(s.dense())
        expected = np.linalg.norm((approx - x).reshape(4, -1), axis=1) / np.linalg.norm(
            x.reshape(4, -1), axis=1
        )
        np.testing.assert_allclose(haar.approximation_error(c, 20, selection), expected, rtol=1e-10)

    def test_zero_map(self):
        assert haar.approximation_error(np.zeros((2, 4, 4)), 1).tolist() == [0.0, 0.0]

    def test_large_batch_blocks(self, monkeypatch):
        rng = np.random.default_rng(15)
        c = rng.normal(size=(23, 8, 8))
        expected = haar.approximation_error(c, 7)
        expected_idx = haar.truncate(c, 7).indices
        monkeypatch.setattr(haar, "_BLOCK_ELEMENTS", 4 * 64)
        np.testing.assert_array_equal(haar.approximation_error(c, 7), expected)
        np.testing.assert_array_equal(haar.truncate(c, 7).indices, expected_idx)
