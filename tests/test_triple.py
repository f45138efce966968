"""Tests for relight.triple: tripling coefficients, triple products and the transport matrix."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
import scipy.sparse

from relight import haar, triple


def hdr_map(rng: np.random.Generator, n: int, m: int = 1) -> np.ndarray:
    """m HDR-like maps: a smooth sky with noise plus a 2x2 sun 1e4 times brighter."""
    t = (np.arange(n) + 0.5) / n
    sky = 0.1 + np.add.outer(t, t**2) + 0.05 * rng.random((m, n, n))
    for r in range(m):
        i, j = rng.integers(0, max(n - 1, 1), size=2)
        sky[r, i : i + 2, j : j + 2] += 1e4
    return sky


def rel_err(x: np.ndarray, ref: np.ndarray) -> float:
    return float(np.max(np.abs(x - ref)) / np.max(np.abs(ref)))


class TestTriplingEntries:
    @pytest.mark.parametrize(("n", "nnz"), [(1, 1), (2, 16), (4, 184), (8, 1288), (32, 38920)])
    def test_nnz(self, n, nnz):
        e = triple.tripling_entries(n)
        assert e.nnz == nnz
        # 1 + 2 (n^2 - 1) + 3 sum_wavelets (1 + 3 l).
        levels = haar.coefficient_levels(n).ravel()
        wav = levels[levels >= 0]
        assert nnz == 1 + 2 * (n * n - 1) + 3 * int(np.sum(1 + 3 * wav))

    def test_sorted_unique_and_symmetric(self):
        e = triple.tripling_entries(8)
        keys = list(zip(e.i.tolist(), e.j.tolist(), e.m.tolist(), strict=True))
        assert keys == sorted(keys)
        assert len(set(keys)) == len(keys)
        table = dict(zip(keys, e.values.tolist(), strict=True))
        for (i, j, m), v in table.items():
            for perm in itertools.permutations((i, j, m)):
                assert table[perm] == v

    def test_values_are_powers_of_two_over_n(self):
        e = triple.tripling_entries(8)
        assert set(np.unique(np.abs(e.values) * 8).tolist()) == {1.0, 2.0, 4.0}

    def test_read_only(self):
        e = triple.tripling_entries(4)
        with pytest.raises(ValueError, match="read-only"):
            e.values[0] = 1.0

    def test_rejects_bad_n(self):
        with pytest.raises(ValueError, match="n=6 but expected a power of two"):
            triple.tripling_entries(6)


class TestTriplingTensor:
    @pytest.mark.parametrize("n", [1, 2, 4, 8])
    def test_equals_brute_force(self, n):
        # Entry for entry, signs included: the rules against sum_k H_ik H_jk H_mk.
        d_rules = triple.tripling_tensor(n)
        d_brute = triple.brute_force_tripling(n)
        np.testing.assert_allclose(d_rules, d_brute, rtol=0, atol=1e-15)
        assert np.array_equal(d_rules != 0, np.abs(d_brute) > 1e-12)

    def test_nnz_n8(self):
        d = triple.tripling_tensor(8)
        assert d.shape == (64, 64, 64)
        assert np.count_nonzero(d) == 1288
        assert d.size == 262144

    def test_sparse_unfolding(self):
        dense = triple.tripling_tensor(4)
        sp = triple.tripling_tensor(4, sparse=True)
        assert isinstance(sp, scipy.sparse.csr_matrix)
        assert sp.shape == (16, 256)
        np.testing.assert_array_equal(sp.toarray(), dense.reshape(16, 256))
        assert triple.tripling_tensor(32, sparse=True).nnz == 38920

    def test_contracts_to_pixel_triple_sum(self):
        rng = np.random.default_rng(0)
        a, b, c = rng.normal(size=(3, 4, 4))
        d = triple.tripling_tensor(4)
        ha, hb, hc = (haar.haar2d(x).ravel() for x in (a, b, c))
        value = np.einsum("ijm,i,j,m->", d, ha, hb, hc)
        assert value == pytest.approx(np.sum(a * b * c), rel=1e-13)

    def test_rejects_large_dense(self):
        with pytest.raises(ValueError, match=r"n=32 but expected n <= 16 for the dense tensor"):
            triple.tripling_tensor(32)


class TestBruteForceTripling:
    def test_symmetric_and_hand_value(self):
        d = triple.brute_force_tripling(2)
        assert d[0, 0, 0] == pytest.approx(0.5)  # (phi, phi, phi): 1 / n
        assert d[1, 2, 3] == pytest.approx(0.5)  # three types on one square: 2^0 / n
        assert d[1, 1, 0] == pytest.approx(0.5)  # a wavelet twice with phi: 1 / n
        assert d[0, 0, 1] == pytest.approx(0.0, abs=1e-16)  # (phi, phi, psi)
        np.testing.assert_allclose(d, np.transpose(d, (1, 2, 0)), atol=1e-16)

    def test_rejects_large_n(self):
        with pytest.raises(ValueError, match=r"n=16 but expected n <= 8"):
            triple.brute_force_tripling(16)


class TestMeanPyramid:
    def test_hand_computed_ramp(self):
        ramp = np.arange(1.0, 17.0).reshape(4, 4)
        # Whole map 8.5; level-0 square also 8.5; level-1 squares: 2x2 means.
        quads = np.array([[3.5, 5.5], [11.5, 13.5]])
        expected = np.empty((4, 4))
        expected[0, 0] = expected[0, 1] = expected[1, 0] = expected[1, 1] = 8.5
        expected[0:2, 2:4] = expected[2:4, 0:2] = expected[2:4, 2:4] = quads
        np.testing.assert_allclose(triple.mean_pyramid(haar.haar2d(ramp)), expected, atol=1e-14)
        np.testing.assert_allclose(triple.mean_pyramid_from_map(ramp), expected, atol=1e-14)

    @pytest.mark.parametrize("n", [1, 2, 8, 64])
    def test_coeffs_and_map_agree(self, n):
        rng = np.random.default_rng(1)
        x = rng.lognormal(size=(3, n, n))
        from_coeffs = triple.mean_pyramid(haar.haar2d(x))
        np.testing.assert_allclose(from_coeffs, triple.mean_pyramid_from_map(x), rtol=1e-13)
        np.testing.assert_allclose(from_coeffs[:, 0, 0], x.mean(axis=(-2, -1)), rtol=1e-13)

    def test_matches_definition(self):
        rng = np.random.default_rng(2)
        n = 16
        x = rng.normal(size=(n, n))
        means = triple.mean_pyramid(haar.haar2d(x))
        levels = haar.coefficient_levels(n)
        p, q = haar.coefficient_squares(n)
        for r, c in itertools.product(range(n), range(n)):
            size = n >> max(levels[r, c], 0)
            square = x[p[r, c] * size : (p[r, c] + 1) * size, q[r, c] * size : (q[r, c] + 1) * size]
            assert means[r, c] == pytest.approx(square.mean(), abs=1e-13)

    def test_float32_stays_float32(self):
        assert triple.mean_pyramid(np.ones((4, 4), dtype=np.float32)).dtype == np.float32

    def test_rejects_bad_shape(self):
        with pytest.raises(ValueError, match=r"coeffs.shape=\(4, 2\) but expected"):
            triple.mean_pyramid(np.zeros((4, 2)))


class TestTripleProduct:
    @pytest.mark.parametrize("n", [8, 32, 64])
    def test_equals_pixel_sum_random(self, n):
        rng = np.random.default_rng(n)
        a, b, c = rng.random((3, 4, n, n))
        value = triple.triple_product(haar.haar2d(a), haar.haar2d(b), haar.haar2d(c))
        assert value.shape == (4,)
        np.testing.assert_allclose(value, np.sum(a * b * c, axis=(-2, -1)), rtol=1e-12, atol=0)

    @pytest.mark.parametrize("n", [8, 32, 64])
    def test_equals_pixel_sum_hdr(self, n):
        rng = np.random.default_rng(100 + n)
        light = hdr_map(rng, n, 20)
        vis = (rng.random((20, n, n)) > 0.4).astype(float)
        brdf = rng.lognormal(sigma=2.0, size=(20, n, n))
        ref = np.sum(light * vis * brdf, axis=(-2, -1))
        value = triple.triple_product(haar.haar2d(vis), haar.haar2d(brdf), haar.haar2d(light))
        # Per product: the wavelet-domain terms cancel (1e4 sun, lognormal BRDF), so the
        # error is ~1e-13 relative, well above the ~1e-15 of benign maps but below 1e-12.
        np.testing.assert_allclose(value, ref, rtol=1e-12, atol=0)

    def test_single_maps_give_0d(self):
        rng = np.random.default_rng(3)
        a, b, c = rng.normal(size=(3, 8, 8))
        value = triple.triple_product(haar.haar2d(a), haar.haar2d(b), haar.haar2d(c))
        assert isinstance(value, np.ndarray) and value.shape == ()
        assert float(value) == pytest.approx(np.sum(a * b * c), rel=1e-12, abs=1e-12)

    def test_n1(self):
        assert float(triple.triple_product([[2.0]], [[3.0]], [[4.0]])) == 24.0

    def test_broadcasting_equals_loop(self):
        rng = np.random.default_rng(4)
        a = rng.normal(size=(3, 1, 8, 8))
        b = rng.normal(size=(1, 4, 8, 8))
        c = rng.normal(size=(8, 8))
        value = triple.triple_product(a, b, c)
        assert value.shape == (3, 4)
        for i, j in np.ndindex(3, 4):
            assert value[i, j] == pytest.approx(
                float(triple.triple_product(a[i, 0], b[0, j], c)), rel=1e-13, abs=1e-14
            )

    def test_symmetric_in_its_arguments(self):
        rng = np.random.default_rng(5)
        a, b, c = rng.normal(size=(3, 2, 16, 16))
        ref = triple.triple_product(a, b, c)
        for perm in itertools.permutations((a, b, c)):
            np.testing.assert_allclose(triple.triple_product(*perm), ref, rtol=1e-12, atol=1e-13)

    def test_blocks_equal_single_pass(self, monkeypatch):
        rng = np.random.default_rng(6)
        a, b = rng.normal(size=(2, 21, 8, 8))
        c = rng.normal(size=(8, 8))
        expected = triple.triple_product(a, b, c)
        monkeypatch.setattr(triple, "_TRIPLE_BLOCK_ELEMENTS", 4 * 64)
        np.testing.assert_allclose(triple.triple_product(a, b, c), expected, rtol=1e-14)

    def test_float32(self):
        rng = np.random.default_rng(7)
        x = rng.random((3, 2, 16, 16)).astype(np.float32)
        value = triple.triple_product(*(haar.haar2d(m) for m in x))
        assert value.dtype == np.float32
        ref = np.sum(x.astype(np.float64).prod(axis=0), axis=(-2, -1))
        np.testing.assert_allclose(value, ref, rtol=1e-5)

    def test_rejects_mismatched_n(self):
        with pytest.raises(ValueError, match="but expected the same"):
            triple.triple_product(np.zeros((4, 4)), np.zeros((8, 8)), np.zeros((4, 4)))

    def test_rejects_non_broadcasting(self):
        with pytest.raises(ValueError, match="leading shapes that broadcast"):
            triple.triple_product(np.zeros((2, 4, 4)), np.zeros((3, 4, 4)), np.zeros((4, 4)))


class TestCoeffPyramid:
    def test_from_coeffs(self):
        rng = np.random.default_rng(8)
        c = haar.haar2d(rng.random((8, 8)))
        pyr = triple.CoeffPyramid.from_coeffs(c)
        assert pyr.n == 8
        np.testing.assert_array_equal(pyr.means, triple.mean_pyramid(c))

    def test_rejects_bad_shapes(self):
        with pytest.raises(ValueError, match=r"means.shape=\(4, 4\) but expected"):
            triple.CoeffPyramid(coeffs=np.zeros((8, 8)), means=np.zeros((4, 4)))
        with pytest.raises(ValueError, match=r"coeffs.shape=\(1, 2, 4, 4\) but expected"):
            triple.CoeffPyramid.from_coeffs(np.zeros((1, 2, 4, 4)))


class TestTripleProductSparse:
    @staticmethod
    def factors(rng: np.random.Generator, m: int, n: int):
        brdf = haar.haar2d(rng.lognormal(sigma=1.5, size=(m, n, n)))
        vis = haar.haar2d((rng.random((m, n, n)) > 0.3).astype(float))
        light = haar.haar2d(hdr_map(rng, n)[0])
        return brdf, vis, light

    @pytest.mark.parametrize("n", [1, 2, 8, 32])
    def test_nothing_truncated_equals_dense(self, n):
        rng = np.random.default_rng(9)
        brdf, vis, light = self.factors(rng, 5, n)
        a = haar.truncate(brdf, n * n)
        b = haar.truncate(vis, n * n)
        value = triple.triple_product_sparse(a, b, light)
        assert value.shape == (5,)
        assert rel_err(value, triple.triple_product(brdf, vis, light)) < 1e-12

    @pytest.mark.parametrize("selection", list(haar.Selection))
    @pytest.mark.parametrize(("n", "ka", "kb"), [(8, 10, 20), (32, 64, 64), (32, 1, 200)])
    def test_truncated_equals_dense_of_truncated(self, n, ka, kb, selection):
        rng = np.random.default_rng(10)
        brdf, vis, light = self.factors(rng, 7, n)
        a = haar.truncate(brdf, ka, selection)
        b = haar.truncate(vis, kb, selection)
        value = triple.triple_product_sparse(a, b, triple.CoeffPyramid.from_coeffs(light))
        ref = triple.triple_product(a.dense(), b.dense(), light)
        assert rel_err(value, ref) < 1e-12

    def test_per_row_dense_factor(self):
        rng = np.random.default_rng(11)
        brdf, vis, _ = self.factors(rng, 6, 16)
        lights = haar.haar2d(hdr_map(rng, 16, 6))
        a, b = haar.truncate(brdf, 30), haar.truncate(vis, 40)
        value = triple.triple_product_sparse(a, b, lights)
        assert rel_err(value, triple.triple_product(a.dense(), b.dense(), lights)) < 1e-12

    def test_blocks_and_partial_last_block(self, monkeypatch):
        rng = np.random.default_rng(12)
        brdf, vis, light = self.factors(rng, 23, 8)
        a, b = haar.truncate(brdf, 9), haar.truncate(vis, 13)
        expected = triple.triple_product(a.dense(), b.dense(), light)
        monkeypatch.setattr(triple, "_SPARSE_BLOCK_BYTES", 5 * 64 * 8)  # 5 rows per block
        np.testing.assert_allclose(triple.triple_product_sparse(a, b, light), expected, rtol=1e-12)

    def test_argument_roles_are_symmetric(self):
        rng = np.random.default_rng(13)
        brdf, vis, light = self.factors(rng, 4, 16)
        a, b = haar.truncate(brdf, 25), haar.truncate(vis, 50)
        np.testing.assert_allclose(
            triple.triple_product_sparse(a, b, light),
            triple.triple_product_sparse(b, a, light),
            rtol=1e-12,
        )

    def test_float32(self):
        rng = np.random.default_rng(14)
        brdf, vis, light = (x.astype(np.float32) for x in self.factors(rng, 3, 8))
        a, b = haar.truncate(brdf, 16), haar.truncate(vis, 16)
        value = triple.triple_product_sparse(a, b, light)
        assert value.dtype == np.float32
        ref = triple.triple_product(a.dense().astype(float), b.dense().astype(float), light)
        np.testing.assert_allclose(value, ref, rtol=1e-4)

    def test_rejects_mismatches(self):
        a = haar.truncate(np.ones((2, 4, 4)), 3)
        with pytest.raises(ValueError, match=r"a.n=4, b.n=8 but expected the same map side"):
            triple.triple_product_sparse(a, haar.truncate(np.ones((2, 8, 8)), 3), np.ones((4, 4)))
        with pytest.raises(ValueError, match=r"a\.m=2, b\.m=3 but expected the same number"):
            triple.triple_product_sparse(a, haar.truncate(np.ones((3, 4, 4)), 3), np.ones((4, 4)))
        with pytest.raises(ValueError, match=r"c.shape=\(3, 4, 4\) but expected \(4, 4\) or"):
            triple.triple_product_sparse(a, a, np.ones((3, 4, 4)))
        with pytest.raises(TypeError, match="but expected SparseCoeffs"):
            triple.triple_product_sparse(np.ones((2, 4, 4)), a, np.ones((4, 4)))  # type: ignore[arg-type]


class TestTransportMatrix:
    @pytest.mark.parametrize("n", [2, 8, 32])
    def test_bilinear_form_equals_pixel_sum(self, n):
        rng = np.random.default_rng(15)
        v = (rng.random((n, n)) > 0.5) * rng.random((n, n))
        f = rng.lognormal(size=(n, n))
        light = hdr_map(rng, n)[0]
        t = triple.transport_matrix(haar.haar2d(v))
        assert isinstance(t, scipy.sparse.csr_matrix) and t.shape == (n * n, n * n)
        value = haar.haar2d(f).ravel() @ (t @ haar.haar2d(light).ravel())
        assert value == pytest.approx(np.sum(v * f * light), rel=1e-12)

    def test_symmetric(self):
        rng = np.random.default_rng(16)
        t = triple.transport_matrix(haar.haar2d(rng.normal(size=(32, 32))))
        assert abs(t - t.T).max() == 0.0

    @pytest.mark.parametrize("value", [1.0, 0.37])
    def test_constant_visibility_is_scaled_identity(self, value):
        # sum_k c f_k L_k = c <f, L>, so T = c I.
        t = triple.transport_matrix(haar.haar2d(np.full((16, 16), value)))
        assert t.nnz == 256
        np.testing.assert_allclose(t.toarray(), value * np.eye(256), atol=1e-15)

    @pytest.mark.parametrize("n", [4, 8])
    def test_equals_tensor_contraction(self, n):
        rng = np.random.default_rng(17)
        v_hat = haar.haar2d(rng.normal(size=(n, n)))
        expected = np.einsum("kjm,k->jm", triple.brute_force_tripling(n), v_hat.ravel())
        np.testing.assert_allclose(
            triple.transport_matrix(v_hat).toarray(), expected, rtol=0, atol=1e-14
        )

    def test_diagonal_is_the_mean_pyramid(self):
        rng = np.random.default_rng(18)
        v_hat = haar.haar2d(rng.random((16, 16)))
        np.testing.assert_allclose(
            triple.transport_matrix(v_hat).diagonal(),
            triple.mean_pyramid(v_hat).ravel(),
            rtol=1e-13,
        )

    def test_sparse_input_equals_dense_of_it(self):
        rng = np.random.default_rng(19)
        v = haar.truncate(haar.haar2d(rng.random((1, 32, 32))), 64)
        t_sparse = triple.transport_matrix(v)
        t_dense = triple.transport_matrix(v.dense()[0])
        assert abs(t_sparse - t_dense).max() == pytest.approx(0.0, abs=1e-15)
        assert t_sparse.nnz == t_dense.nnz < t_dense.shape[0] * 4

    def test_float32(self):
        t = triple.transport_matrix(np.ones((4, 4), dtype=np.float32))
        assert t.dtype == np.float32

    def test_rejects_batches(self):
        with pytest.raises(ValueError, match=r"v_hat.shape=\(2, 4, 4\) but expected \(n, n\)"):
            triple.transport_matrix(np.zeros((2, 4, 4)))
        with pytest.raises(
            ValueError, match=r"v_hat\.m=2 but expected a SparseCoeffs with one row"
        ):
            triple.transport_matrix(haar.truncate(np.ones((2, 4, 4)), 2))
