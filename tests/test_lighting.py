"""Tests for relight.lighting: Laplacian prior, streamed Gram, non-negative QP, lighting step."""

from __future__ import annotations

import itertools
from collections.abc import Iterator

import numpy as np
import pytest
import scipy.linalg
import scipy.optimize
import scipy.sparse as sp

from relight import lighting, sphere
from relight.haar import haar2d
from relight.lighting import (
    IRLS,
    LaplacianKind,
    LightingOptions,
    edge_weights,
    gram,
    kkt_residual,
    laplacian,
    robust_loss,
    solve_lighting,
    solve_nonneg_qp,
)

GRAM_TOL = {np.float32: 1e-12, np.float64: 1e-12}


def sky_with_sun(n: int) -> np.ndarray:
    """A sky-like positive map (brighter towards +Z, dim ground) plus one bright texel, flat."""
    dirs = sphere.oct_texel_directions(n).reshape(-1, 3)
    z = dirs[:, 2]
    light = 0.3 + 0.8 * np.sqrt(np.maximum(z, 0.0)) + 0.1 * dirs[:, 0]
    light[np.argmax(dirs @ np.array([0.4, -0.3, 0.866]))] += 20.0
    return light


def positive_rows(rng: np.random.Generator, m: int, n_var: int) -> np.ndarray:
    """Well-conditioned random positive rows (cond(A^T A) about 3 N)."""
    return rng.random((m, n_var))


def realistic_rows(rng: np.random.Generator, m: int, n: int) -> np.ndarray:
    """Rows (cosine lobe around a random normal) x (random occluding cap) x texel solid angle.

    float32, like the transport assembly's; ``sum(row) <= 1`` is the unoccluded irradiance of
    a unit-albedo Lambertian surface under a unit constant light.
    """
    dirs = sphere.oct_texel_directions(n).reshape(-1, 3)
    d_omega = sphere.oct_solid_angles(n).ravel()
    out = np.empty((m, n * n), dtype=np.float32)
    for s in range(0, m, 8192):
        k = min(8192, m - s)
        normal = rng.normal(size=(k, 3))
        normal /= np.linalg.norm(normal, axis=1, keepdims=True)
        cap = rng.normal(size=(k, 3))
        cap /= np.linalg.norm(cap, axis=1, keepdims=True)
        half_angle = rng.uniform(0.0, np.radians(60.0), size=k)
        cosine = np.maximum(normal @ dirs.T, 0.0)
        visible = (cap @ dirs.T) < np.cos(half_angle)[:, None]
        out[s : s + k] = cosine * visible * (d_omega / np.pi)
    return out


def rel_err(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.linalg.norm(np.ravel(a) - np.ravel(b)) / np.linalg.norm(np.ravel(b)))


def chunks_of(a: np.ndarray, sizes: list[int]) -> list[np.ndarray]:
    edges = np.cumsum([0, *sizes])
    assert edges[-1] == a.shape[0]
    return [a[edges[k] : edges[k + 1]] for k in range(len(sizes))]


# --------------------------------------------------------------------------------------------
# laplacian
# --------------------------------------------------------------------------------------------


class TestLaplacian:
    @pytest.mark.parametrize("kind", ["membrane", "bending"])
    @pytest.mark.parametrize("angle_weighted", [False, True])
    def test_shape_dtype_format(self, kind, angle_weighted):
        q = laplacian(8, kind=kind, angle_weighted=angle_weighted)
        assert isinstance(q, sp.csr_matrix)
        assert q.shape == (64, 64)
        assert q.dtype == np.float64
        assert q.has_sorted_indices

    def test_values_by_hand_n2(self):
        # n = 2: four quadrant texels, flat 0=(0,0), 1=(1,0), 2=(0,1), 3=(1,1). Each pair of
        # neighbours in the 4-cycle 0-1-3-2 shares two sides (one interior, one glued border
        # side), so every off-diagonal entry is -2 and the degree is 4.
        expected = np.array(
            [[4, -2, -2, 0], [-2, 4, 0, -2], [-2, 0, 4, -2], [0, -2, -2, 4]], dtype=float
        )
        np.testing.assert_array_equal(laplacian(2).toarray(), expected)

    @pytest.mark.parametrize("n", [4, 8, 16])
    @pytest.mark.parametrize("kind", ["membrane", "bending"])
    @pytest.mark.parametrize("angle_weighted", [False, True])
    def test_symmetric_psd_constant_null_space(self, n, kind, angle_weighted):
        q = laplacian(n, kind=kind, angle_weighted=angle_weighted).toarray()
        np.testing.assert_array_equal(q, q.T)
        np.testing.assert_allclose(q @ np.ones(n * n), 0.0, atol=1e-12 * np.abs(q).max())
        eig = np.linalg.eigvalsh(q)
        assert eig[0] >= -1e-12 * eig[-1]
        assert eig[1] > 1e-8 * eig[-1]  # connected: the null space is the constants only

    @pytest.mark.parametrize("n", [4, 8, 16])
    def test_every_texel_has_four_neighbours_counting_the_wrap(self, n):
        q = laplacian(n).toarray()
        np.testing.assert_array_equal(np.diag(q), 4.0)
        off = q - np.diag(np.diag(q))
        np.testing.assert_array_equal(off.sum(axis=1), -4.0)
        assert np.trace(q) / 2 == 2 * n * n  # 2 n^2 shared sides (edges)
        # Distinct neighbours: 4, except the two texels at each of the four edge midpoints
        # (the cone points +-X, +-Y), which share two sides and so have 3 with one -2 entry.
        distinct = np.count_nonzero(off, axis=1)
        double = np.argwhere(off == -2.0)
        i, j = np.meshgrid(np.arange(n), np.arange(n), indexing="xy")
        i, j = i.ravel(), j.ravel()
        h = n // 2
        midpoint = ((i == n - 1) | (i == 0)) & ((j == h) | (j == h - 1))
        midpoint |= ((j == n - 1) | (j == 0)) & ((i == h) | (i == h - 1))
        np.testing.assert_array_equal(distinct, np.where(midpoint, 3, 4))
        assert {tuple(p) for p in double} == {
            (a, b) for a in np.flatnonzero(midpoint) for b in np.flatnonzero(off[a] == -2)
        }
        assert len(double) == 8

    @pytest.mark.parametrize("n", [8, 32])
    def test_edges_join_texels_that_are_close_on_the_sphere(self, n):
        q = sp.coo_matrix(laplacian(n))
        dirs = sphere.oct_texel_directions(n).reshape(-1, 3)
        off = q.row != q.col
        cos = np.einsum("kc,kc->k", dirs[q.row[off]], dirs[q.col[off]])
        angle = np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))
        # ALGORITHMS.md 1.2: at n = 32 interior neighbours are at most 8.7 degrees apart.
        assert angle.max() <= 8.7 * 32 / n * 1.01

    def test_wrap_edges_through_oct_wrap_index(self):
        n = 8
        q = laplacian(n).toarray()
        # Right border texel (n-1, j) borders (n-1, n-1-j); the corners ring the south pole.
        for j in range(n):
            assert q[j * n + n - 1, (n - 1 - j) * n + n - 1] < 0
        corners = [0, n - 1, (n - 1) * n, n * n - 1]
        assert q[0, (n - 1) * n] < 0 and q[0, n - 1] < 0  # (0,0)-(0,n-1) and (0,0)-(n-1,0)
        assert q[n * n - 1, n - 1] < 0 and q[n * n - 1, (n - 1) * n] < 0
        assert q[0, n * n - 1] == 0 and q[n - 1, (n - 1) * n] == 0  # 4-cycle, no diagonals
        assert all(q[c, c] == 4 for c in corners)

    def test_smooth_map_has_much_smaller_energy_than_random(self):
        n = 16
        dirs = sphere.oct_texel_directions(n).reshape(-1, 3)
        x, y, z = dirs.T
        smooth = x + 0.5 * y * z + 0.3 * z * z
        smooth -= smooth.mean()
        noise = np.random.default_rng(0).normal(size=n * n)
        for kind, factor in (("membrane", 0.05), ("bending", 0.01)):
            q = laplacian(n, kind=kind)
            e_smooth = smooth @ (q @ smooth) / (smooth @ smooth)
            e_noise = noise @ (q @ noise) / (noise @ noise)
            assert e_smooth < factor * e_noise, (kind, e_smooth, e_noise)

    def test_smooth_energy_falls_as_one_over_n_squared(self):
        energies = []
        for n in (16, 32):
            dirs = sphere.oct_texel_directions(n).reshape(-1, 3)
            f = dirs[:, 0] + 0.5 * dirs[:, 1] * dirs[:, 2]
            energies.append(f @ (laplacian(n) @ f) / (f @ f))
        assert 3.0 < energies[0] / energies[1] < 5.0

    def test_bending_is_membrane_squared(self):
        m = laplacian(8, angle_weighted=True)
        b = laplacian(8, kind=LaplacianKind.BENDING, angle_weighted=True)
        np.testing.assert_allclose(b.toarray(), (m @ m).toarray(), rtol=1e-14, atol=1e-12)

    def test_angle_weights_have_mean_one(self):
        n = 16
        q = laplacian(n, angle_weighted=True)
        assert q.diagonal().sum() == pytest.approx(2 * (2 * n * n), rel=1e-12)
        weights = -q.toarray()[~np.eye(n * n, dtype=bool)]
        assert weights.min() >= 0
        assert weights.max() > 1.5 * weights[weights > 0].min()  # genuinely non-uniform

    @pytest.mark.parametrize("n", [0, 3, -2, 2.0, True])
    def test_bad_n(self, n):
        with pytest.raises(ValueError, match="positive even integer"):
            laplacian(n)

    def test_bad_kind_lists_allowed(self):
        with pytest.raises(ValueError, match="'membrane', 'bending'"):
            laplacian(8, kind="thin_plate")


# --------------------------------------------------------------------------------------------
# gram
# --------------------------------------------------------------------------------------------


class TestGram:
    def test_matches_direct_products(self):
        rng = np.random.default_rng(1)
        a = rng.normal(size=(500, 37))
        y = rng.normal(size=500)
        w = rng.random(500)
        h, g, stats = gram(a, y, w, chunk=64)
        np.testing.assert_allclose(h, a.T @ (w[:, None] * a), rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(g, a.T @ (w * y), rtol=1e-12, atol=1e-12)
        assert h.dtype == np.float64 and g.dtype == np.float64
        np.testing.assert_array_equal(h, h.T)
        assert stats.n_rows == stats.n_rows_total == 500
        assert stats.max_diag == pytest.approx(np.max(np.diag(h)))
        assert stats.min_diag == pytest.approx(np.min(np.diag(h)))
        assert stats.weighted_sum_sq == pytest.approx(np.sum(w * y * y), rel=1e-12)
        assert stats.n_unobserved == 0

    def test_values_by_hand(self):
        a = np.array([[1.0, 2.0], [0.0, 1.0], [3.0, 0.0]])
        y = np.array([1.0, 2.0, 3.0])
        w = np.array([1.0, 4.0, 0.0])
        h, g, stats = gram(a, y, w)
        np.testing.assert_array_equal(h, [[1.0, 2.0], [2.0, 8.0]])
        np.testing.assert_array_equal(g, [1.0, 10.0])
        assert stats.n_rows == 2 and stats.weighted_sum_sq == 17.0

    def test_streaming_equals_one_shot(self):
        rng = np.random.default_rng(2)
        a = rng.random((3000, 64))
        y = rng.random(3000)
        w = rng.random(3000)
        h0, g0, _ = gram(a, y, w, chunk=1 << 20)
        pieces = chunks_of(a, [7, 993, 1500, 1, 499])
        for rows in (
            pieces,  # a list of chunks
            iter(pieces),  # a one-shot iterator is fine for gram
            lambda: iter(pieces),  # a factory
            sp.csr_matrix(a),  # sparse
            sp.csr_array(a),
            a,  # dense, small chunks
        ):
            h, g, _ = gram(rows, y, w, chunk=256)
            np.testing.assert_allclose(h, h0, rtol=1e-12)
            np.testing.assert_allclose(g, g0, rtol=1e-12)

    @pytest.mark.parametrize("dtype", [np.float32, np.float64])
    def test_float64_gram_from_any_rows(self, dtype):
        rng = np.random.default_rng(3)
        a = rng.random((2000, 64)).astype(dtype)
        y = rng.random(2000).astype(dtype)
        h, g, _ = gram(a, y)
        assert h.dtype == np.float64 and g.dtype == np.float64
        a64, y64 = a.astype(np.float64), y.astype(np.float64)
        np.testing.assert_allclose(h, a64.T @ a64, rtol=GRAM_TOL[dtype])
        np.testing.assert_allclose(g, a64.T @ y64, rtol=GRAM_TOL[dtype])

    def test_float32_accumulation_would_lose_digits(self):
        # The reason for float64: an accumulated float32 Gram differs at the 1e-5 level.
        rng = np.random.default_rng(4)
        a = rng.random((20000, 16)).astype(np.float32)
        h, _, _ = gram(a, np.ones(20000, dtype=np.float32))
        h32 = np.zeros((16, 16), dtype=np.float32)
        for s in range(0, 20000, 100):
            h32 += a[s : s + 100].T @ a[s : s + 100]
        assert rel_err(h32, h) > 1e-7
        assert rel_err(h, a.astype(np.float64).T @ a.astype(np.float64)) < 1e-13

    def test_zero_weight_rows_are_never_read(self):
        rng = np.random.default_rng(5)
        a = rng.random((100, 9))
        y = rng.random(100)
        w = np.ones(100)
        w[::3] = 0.0
        h0, g0, _ = gram(a[w > 0], y[w > 0])
        a_bad, y_bad = a.copy(), y.copy()
        a_bad[::3] = np.nan
        y_bad[::3] = np.inf
        h, g, stats = gram(a_bad, y_bad, w, chunk=10)
        np.testing.assert_allclose(h, h0, rtol=1e-13)
        np.testing.assert_allclose(g, g0, rtol=1e-13)
        assert stats.n_rows == 66 and stats.n_rows_total == 100

    def test_nested_lists_are_dense_rows(self):
        h, g, _ = gram([[1.0, 2.0], [0.0, 1.0]], [1.0, 1.0])
        np.testing.assert_array_equal(h, [[1.0, 2.0], [2.0, 5.0]])
        np.testing.assert_array_equal(g, [1.0, 3.0])

    def test_unobserved_columns_are_counted(self):
        a = np.zeros((10, 5))
        a[:, :3] = 1.0
        _, _, stats = gram(a, np.ones(10))
        assert stats.n_unobserved == 2 and stats.min_diag == 0.0

    def test_shape_mismatch(self):
        with pytest.raises(ValueError, match=r"rows.shape\[0\]=10 but targets.shape=\(9,\)"):
            gram(np.ones((10, 4)), np.ones(9))
        with pytest.raises(ValueError, match=r"weights.shape=\(3,\) but expected \(10,\)"):
            gram(np.ones((10, 4)), np.ones(10), np.ones(3))
        with pytest.raises(ValueError, match=r"rows.shape=\(10,\) but expected \(m, n\^2\)"):
            gram(np.ones(10), np.ones(10))
        with pytest.raises(ValueError, match=r"targets.shape=\(10, 1\) but expected \(m,\)"):
            gram(np.ones((10, 4)), np.ones((10, 1)))

    def test_stream_mismatch(self):
        pieces = [np.ones((4, 3)), np.ones((4, 2))]
        with pytest.raises(ValueError, match=r"chunk of shape \(4, 2\) but expected \(m_c, 3\)"):
            gram(pieces, np.ones(8))
        with pytest.raises(ValueError, match=r"rows yield 4 rows but targets.shape=\(8,\)"):
            gram([np.ones((4, 3))], np.ones(8))
        with pytest.raises(ValueError, match="more than 3 rows"):
            gram([np.ones((4, 3))], np.ones(3))
        with pytest.raises(ValueError, match=r"chunk of shape \(3,\) but expected \(m_c, n\^2\)"):
            gram(iter([np.ones(3)]), np.ones(3))

    def test_non_finite_values_are_counted(self):
        a = np.ones((10, 4))
        a[2, 1] = np.nan
        a[7, 3] = np.inf
        with pytest.raises(ValueError, match="rows hold 2 NaN/Inf value"):
            gram(a, np.ones(10), chunk=3)
        y = np.ones(10)
        y[[1, 4, 5]] = np.nan
        with pytest.raises(ValueError, match="targets hold 3 NaN/Inf value"):
            gram(np.ones((10, 4)), y)

    def test_bad_weights(self):
        with pytest.raises(ValueError, match="weights holds 1 negative value"):
            gram(np.ones((3, 2)), np.ones(3), [1.0, -1.0, 1.0])
        with pytest.raises(ValueError, match="weights holds 1 NaN/Inf value"):
            gram(np.ones((3, 2)), np.ones(3), [1.0, np.nan, 1.0])

    @pytest.mark.parametrize("chunk", [0, -1, 2.5, True])
    def test_bad_chunk(self, chunk):
        with pytest.raises(ValueError, match=r"chunk=.* but expected a positive integer"):
            gram(np.ones((3, 2)), np.ones(3), chunk=chunk)

    def test_complex_rows_rejected(self):
        with pytest.raises(ValueError, match=r"rows\.dtype=complex128 but expected a real"):
            gram(np.ones((3, 2), dtype=complex), np.ones(3))


# --------------------------------------------------------------------------------------------
# solve_nonneg_qp and kkt_residual
# --------------------------------------------------------------------------------------------


def random_spd(rng: np.random.Generator, n_var: int, cond: float) -> np.ndarray:
    """A dense SPD matrix with log-spaced eigenvalues from 1 down to 1 / cond."""
    basis, _ = np.linalg.qr(rng.normal(size=(n_var, n_var)))
    h = (basis * np.logspace(0.0, -np.log10(cond), n_var)) @ basis.T
    return 0.5 * (h + h.T)


def cholesky_reduced_nnls(h: np.ndarray, g: np.ndarray) -> np.ndarray:
    """Cross-check (ALGORITHMS.md 7.1): scipy nnls on (R, R^-T g) with H = R^T R."""
    r = scipy.linalg.cholesky(h)
    d = scipy.linalg.solve_triangular(r, g, trans="T")
    x, _ = scipy.optimize.nnls(r, d, maxiter=50 * h.shape[0])
    return x


class TestKKTResidual:
    def test_values_by_hand(self):
        h = np.array([[2.0, 0.0], [0.0, 1.0]])
        g = np.array([2.0, -1.0])
        assert kkt_residual(h, g, [1.0, 0.0]) == 0.0
        # x = (0.5, 0): grad = (-1, 1), min(x, grad) = (-1, 0), max|g| = 2.
        assert kkt_residual(h, g, [0.5, 0.0]) == 0.5
        # x = (1, 2): grad = (0, 3), min = (0, 2).
        assert kkt_residual(h, g, [1.0, 2.0]) == 1.0

    def test_zero_g(self):
        assert kkt_residual(np.eye(2), np.zeros(2), np.zeros(2)) == 0.0


class TestSolveNonnegQP:
    def test_values_by_hand(self):
        h = np.array([[2.0, 0.0], [0.0, 1.0]])
        r = solve_nonneg_qp(h, np.array([2.0, -1.0]))
        np.testing.assert_allclose(r.x, [1.0, 0.0], rtol=1e-15, atol=0)  # Jacobi-scaled: 1 ulp
        assert r.objective == pytest.approx(-1.0, rel=1e-15)
        assert r.kkt <= 1e-15 and r.converged
        assert "converged" in r.message

    def test_interior_solution_equals_linear_solve(self):
        rng = np.random.default_rng(10)
        h = random_spd(rng, 200, 1e4)
        x_true = rng.uniform(0.5, 2.0, size=200)
        g = h @ x_true
        r = solve_nonneg_qp(h, g, x0=np.ones(200))
        np.testing.assert_allclose(r.x, np.linalg.solve(h, g), rtol=1e-9)
        assert r.iterations == 1  # all free from the warm start: one factorisation
        assert r.kkt < 1e-12

    @pytest.mark.parametrize("n_var", [20, 100, 300])
    def test_active_bounds_match_scipy_nnls(self, n_var):
        rng = np.random.default_rng(n_var)
        a = rng.normal(size=(3 * n_var, n_var))
        b = rng.normal(size=3 * n_var)
        h, g = a.T @ a, a.T @ b
        r = solve_nonneg_qp(h, g)
        x_ref = cholesky_reduced_nnls(h, g)
        n_active = int(np.count_nonzero(r.x == 0))
        assert 0.2 * n_var < n_active < 0.8 * n_var  # a real mix of bound and free
        np.testing.assert_allclose(r.x, x_ref, atol=1e-10 * np.abs(x_ref).max())
        np.testing.assert_array_equal(r.x == 0, x_ref == 0)
        assert r.kkt < 1e-10
        assert kkt_residual(h, g, x_ref) < 1e-10
        x_direct, _ = scipy.optimize.nnls(a, b)
        np.testing.assert_allclose(r.x, x_direct, atol=1e-10 * np.abs(x_ref).max())
        assert np.all(r.x >= 0)

    def test_warm_start_from_solution_takes_one_iteration(self):
        rng = np.random.default_rng(11)
        a = rng.normal(size=(300, 100))
        h, g = a.T @ a, a.T @ rng.normal(size=300)
        cold = solve_nonneg_qp(h, g)
        assert cold.iterations > 1
        warm = solve_nonneg_qp(h, g, x0=cold.x)
        assert warm.iterations == 1
        np.testing.assert_allclose(warm.x, cold.x, rtol=1e-12, atol=1e-15)

    @pytest.mark.parametrize(
        ("n_var", "cond"),
        [(64, 1e2), (64, 1e6), (64, 1e8), (256, 1e2), (256, 1e6), (256, 1e8), (1024, 1e8)],
    )
    def test_random_psd_problems_satisfy_kkt(self, n_var, cond):
        rng = np.random.default_rng(int(n_var + np.log10(cond)))
        h = random_spd(rng, n_var, cond)
        g = rng.normal(size=n_var)
        r = solve_nonneg_qp(h, g)
        assert r.converged and r.kkt <= 1e-10
        assert np.all(r.x >= 0) and np.any(r.x == 0) and np.any(r.x > 0)
        assert kkt_residual(h, g, r.x) == r.kkt
        # The objective cannot be improved by any feasible perturbation (convexity + KKT).
        for _ in range(5):
            trial = np.maximum(r.x + 1e-3 * rng.normal(size=n_var) * (r.x.max() + 1), 0.0)
            assert 0.5 * trial @ h @ trial - g @ trial >= r.objective

    def test_jacobi_scaling_makes_units_irrelevant(self):
        rng = np.random.default_rng(12)
        a = rng.normal(size=(200, 50))
        h, g = a.T @ a, a.T @ rng.normal(size=200)
        d = np.logspace(-3, 3, 50)  # x = d * u: a badly scaled problem with the same solution
        r = solve_nonneg_qp(h, g)
        r_scaled = solve_nonneg_qp(h / d[:, None] / d[None, :], g / d)
        np.testing.assert_allclose(r_scaled.x / d, r.x, rtol=1e-8, atol=1e-12)
        assert r_scaled.iterations == r.iterations

    def test_zero_g_gives_zero(self):
        r = solve_nonneg_qp(np.eye(3), np.zeros(3))
        np.testing.assert_array_equal(r.x, 0.0)
        assert r.iterations == 0 and r.converged

    def test_all_bounds_active(self):
        r = solve_nonneg_qp(np.eye(3), -np.ones(3))
        np.testing.assert_array_equal(r.x, 0.0)
        assert r.iterations == 0 and r.kkt == 0.0

    def test_zero_rows_fixed_at_zero_or_unbounded(self):
        h = np.diag([2.0, 0.0, 1.0])
        r = solve_nonneg_qp(h, np.array([2.0, -1.0, 1.0]))
        np.testing.assert_allclose(r.x, [1.0, 0.0, 1.0])
        with pytest.raises(ValueError, match=r"1 unknown\(s\) have h\[k, k\] = 0 and g\[k\] > 0"):
            solve_nonneg_qp(h, np.array([2.0, 1.0, 1.0]))
        h_bad = h.copy()
        h_bad[1, 0] = h_bad[0, 1] = 0.5
        with pytest.raises(ValueError, match="zero diagonal entry with a non-zero"):
            solve_nonneg_qp(h_bad, np.ones(3))

    def test_not_converged_raises_or_reports(self):
        rng = np.random.default_rng(13)
        h = random_spd(rng, 200, 1e6)
        g = rng.normal(size=200)
        with pytest.raises(RuntimeError, match=r"did not converge: KKT .* > tol .* max_iter=1"):
            solve_nonneg_qp(h, g, max_iter=1)
        r = solve_nonneg_qp(h, g, max_iter=1, raise_on_failure=False)
        assert not r.converged and r.kkt > 1e-10 and r.iterations == 1
        assert "max_iter=1" in r.message and np.all(r.x >= 0)

    def test_indefinite_matrix_rejected(self):
        h = np.array([[1.0, 2.0], [2.0, 1.0]])
        with pytest.raises(ValueError, match="not positive definite"):
            solve_nonneg_qp(h, np.ones(2))
        with pytest.raises(ValueError, match="1 negative diagonal"):
            solve_nonneg_qp(np.diag([1.0, -1.0]), np.ones(2))

    def test_input_errors(self):
        with pytest.raises(ValueError, match=r"h.shape=\(2, 3\) but expected \(N, N\)"):
            solve_nonneg_qp(np.ones((2, 3)), np.ones(2))
        with pytest.raises(ValueError, match=r"g.shape=\(3,\) but expected \(2,\)"):
            solve_nonneg_qp(np.eye(2), np.ones(3))
        with pytest.raises(ValueError, match=r"x0.shape=\(3,\) but expected \(2,\)"):
            solve_nonneg_qp(np.eye(2), np.ones(2), x0=np.ones(3))
        h = np.eye(3)
        h[0, 1] = np.nan
        with pytest.raises(ValueError, match="hold 1 NaN/Inf"):
            solve_nonneg_qp(h, np.ones(3))
        with pytest.raises(ValueError, match="x0 holds 1 NaN/Inf"):
            solve_nonneg_qp(np.eye(2), np.ones(2), x0=[np.nan, 1.0])
        with pytest.raises(ValueError, match="expected h symmetric"):
            solve_nonneg_qp(np.array([[1.0, 0.1], [0.0, 1.0]]), np.ones(2))
        with pytest.raises(ValueError, match="tol=0 but expected a number in"):
            solve_nonneg_qp(np.eye(2), np.ones(2), tol=0)
        with pytest.raises(ValueError, match="max_iter=0 but expected a positive integer"):
            solve_nonneg_qp(np.eye(2), np.ones(2), max_iter=0)


# --------------------------------------------------------------------------------------------
# LightingOptions
# --------------------------------------------------------------------------------------------


class TestLightingOptions:
    def test_defaults(self):
        o = LightingOptions()
        assert o.smoothness == 1e-3 and o.irls_iterations == 3 and o.tol == 1e-10
        assert o.laplacian is LaplacianKind.MEMBRANE and o.irls is IRLS.L1

    def test_strings_become_enums(self):
        o = LightingOptions(irls="huber", laplacian="bending")
        assert o.irls is IRLS.HUBER and o.laplacian is LaplacianKind.BENDING

    def test_keyword_only(self):
        with pytest.raises(TypeError):
            LightingOptions(1e-3)  # type: ignore[misc]

    @pytest.mark.parametrize(
        ("kwargs", "match"),
        [
            ({"irls": "l2"}, "irls='l2' but expected one of 'l1', 'huber', 'none'"),
            ({"laplacian": "x"}, "laplacian='x' but expected one of 'membrane', 'bending'"),
            ({"smoothness": -1.0}, "smoothness=-1.0 but expected a finite number >= 0"),
            ({"smoothness": float("nan")}, "smoothness=nan"),
            ({"irls_iterations": 0}, "irls_iterations=0 but expected an integer >= 1"),
            ({"max_iter": 1.5}, "max_iter=1.5 but expected an integer >= 1"),
            ({"tol": 1e-6}, r"tol=1e-06 but expected in \(0, 1e-8\]"),
            ({"l1_epsilon": 0.0}, "l1_epsilon=0.0 but expected a finite number > 0"),
            ({"huber_k": -1.0}, "huber_k=-1.0"),
            ({"chunk": 0}, "chunk=0"),
            ({"angle_weighted": 1}, "angle_weighted=1 but expected a bool"),
            ({"smoothness": "big"}, "smoothness='big' but expected a number"),
        ],
    )
    def test_invalid(self, kwargs, match):
        with pytest.raises(ValueError, match=match):
            LightingOptions(**kwargs)


# --------------------------------------------------------------------------------------------
# solve_lighting
# --------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def well_posed():
    """n = 8, 2000 random positive rows, exact targets of a sky-plus-sun truth."""
    rng = np.random.default_rng(20)
    n = 8
    truth = sky_with_sun(n)
    rows = positive_rows(rng, 2000, n * n)
    return n, rows, rows @ truth, truth


class TestSolveLighting:
    @pytest.mark.parametrize("irls", ["none", "l1", "huber"])
    def test_recovers_truth_exactly_without_noise(self, well_posed, irls):
        n, rows, y, truth = well_posed
        opts = LightingOptions(smoothness=1e-12, irls=irls)
        r = solve_lighting(rows, y, np.ones(len(y)), n, opts)
        assert rel_err(r.light, truth) < 1e-6
        assert r.light.shape == (n, n) and r.light.dtype == np.float64
        assert r.kkt <= 1e-10 and r.residual_rms < 1e-8 * np.abs(y).mean()
        # map layout: light[j, i] is the texel with flat index j * n + i
        k = int(np.argmax(truth))
        assert r.light[k // n, k % n] == pytest.approx(truth[k], rel=1e-6)

    def test_outliers_l1_beats_plain_least_squares(self, well_posed):
        n, rows, y, truth = well_posed
        rng = np.random.default_rng(21)
        noisy = y * (1.0 + 0.01 * rng.normal(size=y.size))
        outlier = rng.random(y.size) < 0.05
        noisy[outlier] *= 3.0
        kappa = np.ones(y.size)
        errors = {}
        results = {}
        for irls in ("none", "l1", "huber"):
            opts = LightingOptions(irls=irls, smoothness=1e-6)  # the prior's bias aside
            res = solve_lighting(rows, noisy, kappa, n, opts)
            errors[irls] = rel_err(res.light, truth)
            results[irls] = res
        print(
            f"\n5 % outliers x3, n = {n}, m = {y.size}: relative error none "
            f"{errors['none']:.4f}, l1 {errors['l1']:.4f}, huber {errors['huber']:.4f}"
        )
        assert errors["l1"] < 0.25 * errors["none"]
        assert errors["huber"] < 0.25 * errors["none"]
        # The outliers end with small IRLS weights: they are what IRLS finds.
        w = results["l1"].weights
        assert np.median(w[outlier]) < 0.1 * np.median(w[~outlier])
        # Plain least squares minimises the (unweighted, kappa = 1) residual; IRLS does not.
        assert results["none"].residual_rms <= results["l1"].residual_rms

    def test_zero_confidence_rows_do_not_influence(self, well_posed):
        n, rows, y, _ = well_posed
        rng = np.random.default_rng(22)
        kappa = rng.uniform(0.2, 1.0, size=y.size)
        noisy = y * (1.0 + 0.02 * rng.normal(size=y.size))
        kappa[rng.random(y.size) < 0.2] = 0.0
        ref = solve_lighting(rows, noisy, kappa, n)
        rows2, y2 = rows.copy(), noisy.copy()
        left_out = kappa == 0
        y2[left_out] = rng.uniform(-100, 100, size=left_out.sum())
        rows2[np.flatnonzero(left_out)[::2]] = np.nan
        y2[np.flatnonzero(left_out)[1::2]] = np.nan
        other = solve_lighting(rows2, y2, kappa, n)
        np.testing.assert_array_equal(other.light, ref.light)
        np.testing.assert_array_equal(other.weights, ref.weights)
        assert np.all(ref.weights[left_out] == 0) and np.all(ref.weights[~left_out] > 0)
        assert ref.n_rows == int(np.count_nonzero(~left_out))

    def test_float32_rows_same_answer_as_float64(self):
        rng = np.random.default_rng(23)
        n = 8
        rows32 = realistic_rows(rng, 3000, n)
        y = rows32.astype(np.float64) @ sky_with_sun(n)
        r32 = solve_lighting(rows32, y, np.ones(y.size), n)
        r64 = solve_lighting(rows32.astype(np.float64), y, np.ones(y.size), n)
        np.testing.assert_allclose(r32.light, r64.light, rtol=1e-9, atol=1e-12)

    def test_streamed_and_sparse_rows_equal_dense(self, well_posed):
        n, rows, y, _ = well_posed
        kappa = np.linspace(0.0, 1.0, y.size)
        ref = solve_lighting(rows, y, kappa, n, LightingOptions(smoothness=1e-4))
        pieces = chunks_of(rows, [100, 900, 1000])

        class Stream:
            def __iter__(self) -> Iterator[np.ndarray]:
                yield from pieces

        for source in (pieces, Stream(), lambda: iter(pieces), sp.csr_matrix(rows)):
            r = solve_lighting(source, y, kappa, n, LightingOptions(smoothness=1e-4, chunk=300))
            np.testing.assert_allclose(r.light, ref.light, rtol=1e-9, atol=1e-12)
            np.testing.assert_allclose(r.weights, ref.weights, rtol=1e-7)

    def test_result_fields(self, well_posed):
        n, rows, y, _ = well_posed
        kappa = np.ones(y.size)
        opts = LightingOptions(irls_iterations=4)
        r = solve_lighting(rows, y, kappa, n, opts)
        assert len(r.iterations) == 4 and all(k >= 1 for k in r.iterations)
        assert r.weights.shape == (y.size,) and np.all(r.weights > 0)
        assert np.all(r.light >= 0)
        assert set(r.seconds) == {"gram", "solve", "residual", "check", "condition", "select"}
        # lambda is relative to the data Gram of the last pass (whose weights are not returned)
        none = solve_lighting(rows, y, kappa, n, LightingOptions(irls="none"))
        _, _, stats = gram(rows, y)
        assert none.lambda_ == pytest.approx(1e-3 * stats.max_diag, rel=1e-12)
        assert none.iterations == (none.iterations[0],)
        np.testing.assert_array_equal(none.weights, 1.0)

    def test_condition_estimate(self, well_posed):
        n, rows, y, _ = well_posed
        r = solve_lighting(rows, y, np.ones(y.size), n, LightingOptions(irls="none"))
        h, _, stats = gram(rows, y)
        h = h + 1e-3 * stats.max_diag * laplacian(n).toarray()
        exact_1norm = np.linalg.norm(h, 1) * np.linalg.norm(np.linalg.inv(h), 1)
        assert 0.3 * exact_1norm <= r.condition <= exact_1norm * (1 + 1e-8)

    def test_warm_start_converges_fast_to_the_same_answer(self, well_posed):
        n, rows, y, _ = well_posed
        kappa = np.ones(y.size)
        opts = LightingOptions(irls="none", smoothness=1e-2)
        cold = solve_lighting(rows, y, kappa, n, opts)
        warm = solve_lighting(rows, y, kappa, n, opts, x0=cold.light)
        assert warm.iterations == (1,)
        np.testing.assert_allclose(warm.light, cold.light, rtol=1e-10, atol=1e-13)

    def test_positivity_is_active_on_realistic_rows(self):
        # Black ground: the unconstrained solution goes negative, the solve clamps to 0.
        rng = np.random.default_rng(24)
        n = 8
        rows = realistic_rows(rng, 4000, n)
        truth = np.where(sphere.oct_texel_directions(n)[..., 2].ravel() > 0, 1.0, 0.0)
        y = rows.astype(np.float64) @ truth * (1.0 + 0.02 * rng.normal(size=4000))
        r = solve_lighting(rows, y, np.ones(4000), n, LightingOptions(smoothness=1e-4))
        assert np.count_nonzero(r.light == 0) > 0
        assert r.kkt <= 1e-10
        assert r.condition > 1e3  # a deconvolution: far worse conditioned than random rows

    @pytest.mark.parametrize(("kind", "angle_weighted"), [("bending", False), ("membrane", True)])
    def test_other_priors(self, well_posed, kind, angle_weighted):
        n, rows, y, truth = well_posed
        opts = LightingOptions(laplacian=kind, angle_weighted=angle_weighted, smoothness=1e-12)
        r = solve_lighting(rows, y, np.ones(y.size), n, opts)
        assert rel_err(r.light, truth) < 1e-6

    def test_shape_errors(self, well_posed):
        n, rows, y, _ = well_posed
        kappa = np.ones(y.size)
        with pytest.raises(ValueError, match=r"rows.shape=\(2000, 64\) but expected \(2000, 256\)"):
            solve_lighting(rows, y, kappa, 16)
        with pytest.raises(ValueError, match=r"rows.shape=\(2000, 64\) but expected \(1999, 64\)"):
            solve_lighting(rows, y[:-1], kappa[:-1], n)
        with pytest.raises(ValueError, match=r"confidence.shape=\(3,\) but expected \(2000,\)"):
            solve_lighting(rows, y, kappa[:3], n)
        with pytest.raises(ValueError, match=r"x0.shape=\(4, 4\) but expected \(8, 8\)"):
            solve_lighting(rows, y, kappa, n, x0=np.ones((4, 4)))
        with pytest.raises(ValueError, match="rows have 64 columns but expected n\\^2 = 256"):
            solve_lighting([rows], y, kappa, 16)
        with pytest.raises(ValueError, match="n=7 but expected a positive even integer"):
            solve_lighting(rows, y, kappa, 7)

    def test_value_errors(self, well_posed):
        n, rows, y, _ = well_posed
        kappa = np.ones(y.size)
        bad_kappa = kappa.copy()
        bad_kappa[[3, 4]] = -1.0
        with pytest.raises(ValueError, match="confidence holds 2 negative value"):
            solve_lighting(rows, y, bad_kappa, n)
        bad_kappa[[3, 4]] = np.nan
        with pytest.raises(ValueError, match="confidence holds 2 NaN/Inf value"):
            solve_lighting(rows, y, bad_kappa, n)
        bad_rows = rows.copy()
        bad_rows[[1, 2, 3], 5] = np.nan
        with pytest.raises(ValueError, match="rows hold 3 NaN/Inf value"):
            solve_lighting(bad_rows, y, kappa, n)
        bad_y = y.copy()
        bad_y[7] = np.inf
        with pytest.raises(ValueError, match="targets hold 1 NaN/Inf value"):
            solve_lighting(rows, bad_y, kappa, n)
        with pytest.raises(ValueError, match="confidence is 0 on every row"):
            solve_lighting(rows, y, np.zeros(y.size), n)
        with pytest.raises(ValueError, match="one-shot iterator"):
            solve_lighting(iter([rows]), y, kappa, n)
        with pytest.raises(ValueError, match="expected a LightingOptions"):
            solve_lighting(rows, y, kappa, n, {"irls": "l1"})  # type: ignore[arg-type]


@pytest.mark.slow
class TestLightingTiming:
    """Measures (prints) one lighting solve on 1e5 realistic rows; checks only KKT."""

    @pytest.mark.parametrize("n", [16, 32])
    def test_time_1e5_realistic_rows(self, n):
        rng = np.random.default_rng(30 + n)
        m = 100_000
        rows = realistic_rows(rng, m, n)
        dirs = sphere.oct_texel_directions(n).reshape(-1, 3)
        truth = np.where(dirs[:, 2] > 0, 0.3 + 0.7 * np.sqrt(np.maximum(dirs[:, 2], 0)), 0.05)
        truth[np.argmax(dirs @ np.array([0.3, 0.2, 0.933]))] += 30.0
        clean = rows.astype(np.float64) @ truth
        y = clean * (1.0 + 0.02 * rng.normal(size=m))
        y[rng.random(m) < 0.05] *= 3.0
        r = solve_lighting(rows, y, np.ones(m), n, LightingOptions(irls="l1"))
        passes = len(r.iterations)
        pred = rel_err(rows.astype(np.float64) @ r.light.ravel(), clean)
        print(
            f"\nn = {n}, {m} float32 rows, irls l1: per pass Gram "
            f"{r.seconds['gram'] / passes:.2f} s, solve {r.seconds['solve'] / passes:.3f} s; "
            f"final residuals {r.seconds['residual']:.2f} s; iterations {r.iterations}, KKT "
            f"{r.kkt:.1e}, cond(H) {r.condition:.1e}, map error {rel_err(r.light, truth):.3f}, "
            f"prediction error {pred:.4f}"
        )
        assert r.kkt <= 1e-10


class TestSmoothnessSelection:
    """``LightingOptions.smoothness_grid``: the weight chosen by hold-out validation."""

    GRID = (1e-1, 1e-2, 1e-3, 1e-4, 1e-5, 1e-6)

    @staticmethod
    def sunlit(noise: float, m: int = 3000, n: int = 8, seed: int = 5):
        rng = np.random.default_rng(seed)
        rows = realistic_rows(rng, m, n).astype(np.float64)
        clean = rows @ sky_with_sun(n)
        return n, rows, clean, clean * (1.0 + noise * rng.normal(size=m))

    @pytest.mark.parametrize(("noise", "ratio"), [(0.01, 0.5), (0.2, 0.75)])
    def test_sun_is_resolved_better_than_with_the_fixed_weight(self, noise, ratio):
        # Measured: prediction error 0.0009 (1 %) and 0.017 (20 %) selected, against 0.054 and
        # 0.028 with the fixed 1e-3 that blurs the sun.
        n, rows, clean, y = self.sunlit(noise)
        chosen = solve_lighting(
            rows, y, np.ones(y.size), n, LightingOptions(smoothness_grid=self.GRID)
        )
        fixed = solve_lighting(rows, y, np.ones(y.size), n, LightingOptions())
        err_chosen = rel_err(rows @ chosen.light.ravel(), clean)
        err_fixed = rel_err(rows @ fixed.light.ravel(), clean)
        assert chosen.smoothness < 1e-3
        assert err_chosen < ratio * err_fixed

    def test_noisier_rows_never_choose_a_rougher_map(self):
        chosen = []
        for noise in (0.001, 0.05, 0.2):
            n, rows, _, y = self.sunlit(noise)
            r = solve_lighting(
                rows, y, np.ones(y.size), n, LightingOptions(smoothness_grid=self.GRID)
            )
            chosen.append(r.smoothness)
        assert chosen == sorted(chosen)
        assert chosen[0] < chosen[-1]

    def test_a_smooth_truth_with_few_noisy_rows_chooses_a_smooth_map(self):
        # 200 rows for 64 unknowns, 30 % noise, a sky without a sun: roughness only fits noise.
        rng = np.random.default_rng(7)
        n = 8
        rows = realistic_rows(rng, 200, n).astype(np.float64)
        dirs = sphere.oct_texel_directions(n).reshape(-1, 3)
        truth = 1.0 + 0.5 * dirs[:, 2]
        clean = rows @ truth
        y = clean * (1.0 + 0.3 * rng.normal(size=200))
        opts = LightingOptions(smoothness_grid=self.GRID)
        r = solve_lighting(rows, y, np.ones(200), n, opts)
        rough = solve_lighting(rows, y, np.ones(200), n, LightingOptions(smoothness=1e-6))
        assert r.smoothness >= 1e-3
        assert rel_err(r.light, truth) < 0.5 * rel_err(rough.light, truth)

    def test_losses_lambda_and_determinism(self):
        n, rows, _, y = self.sunlit(0.05)
        opts = LightingOptions(smoothness_grid=self.GRID[::-1])  # any order; sorted descending
        assert opts.smoothness_grid == self.GRID
        a = solve_lighting(rows, y, np.ones(y.size), n, opts)
        b = solve_lighting(rows, y, np.ones(y.size), n, opts)
        np.testing.assert_array_equal(a.light, b.light)
        assert len(a.holdout_loss) == len(self.GRID)
        assert a.holdout_loss[self.GRID.index(a.smoothness)] == min(a.holdout_loss)
        # lambda is the chosen relative weight times the all-rows Gram's largest diagonal
        fixed = solve_lighting(
            rows, y, np.ones(y.size), n, LightingOptions(smoothness=a.smoothness)
        )
        assert a.lambda_ == pytest.approx(fixed.lambda_, rel=1e-12)
        np.testing.assert_allclose(a.light, fixed.light, rtol=1e-6, atol=1e-9 * a.light.max())
        assert a.seconds["select"] > 0 and fixed.seconds["select"] == 0

    def test_too_few_rows_fall_back_to_the_fixed_weight(self):
        n, rows, _, y = self.sunlit(0.05, m=100)
        r = solve_lighting(rows, y, np.ones(100), n, LightingOptions(smoothness_grid=self.GRID))
        assert r.smoothness == 1e-3 and r.holdout_loss == ()

    def test_zero_confidence_rows_are_never_held_out_or_read(self):
        n, rows, _, y = self.sunlit(0.05)
        kappa = np.ones(y.size)
        kappa[::3] = 0.0
        rows_nan, y_nan = rows.copy(), y.copy()
        rows_nan[::3] = np.nan
        y_nan[::3] = np.nan
        opts = LightingOptions(smoothness_grid=self.GRID)
        a = solve_lighting(rows, y, kappa, n, opts)
        b = solve_lighting(rows_nan, y_nan, kappa, n, opts)
        np.testing.assert_array_equal(a.light, b.light)
        assert np.all(np.isfinite(a.holdout_loss))

    @pytest.mark.parametrize(
        ("kwargs", "match"),
        [
            ({"smoothness_grid": "1e-3"}, "smoothness_grid='1e-3' but expected a sequence"),
            ({"smoothness_grid": (1e-3, 0.0)}, r"expected finite numbers > 0 \(got 0.0\)"),
            ({"smoothness_grid": (float("inf"),)}, "got inf"),
            (
                {"holdout_fraction": 0.0},
                r"holdout_fraction=0.0 but expected a number in \(0, 0.5\]",
            ),
            ({"holdout_fraction": 0.7}, "holdout_fraction=0.7"),
        ],
    )
    def test_invalid(self, kwargs, match):
        with pytest.raises(ValueError, match=match):
            LightingOptions(**kwargs)


class TestReweightedSmoothness:
    """``LightingOptions.reweighted_smoothness``: lambda in the reweighted IRLS passes."""

    @staticmethod
    def objective(rows, y, x, lam, n, options):
        """Regularised smoothed-L1 objective ``sum rho(A x - y) + lam / 2 x^T Q x``."""
        eps = options.l1_epsilon * float(np.median(np.abs(y)))
        used = np.ones(y.size, dtype=bool)
        q = laplacian(n)
        x = x.ravel()
        return float(robust_loss(rows @ x - y, used, options, eps).sum() + 0.5 * lam * x @ (q @ x))

    def test_first_pass_weight_is_kept_and_each_pass_descends(self):
        # Measured (3000 rows, n = 8, 5 % noise): lambda stays 0.197 from the second pass on
        # with "first_pass" and is 0.56-0.71 with "each_pass"; with "first_pass" the objective
        # falls each pass (191.2, 185.1, 182.7, 181.8 after 2-5), and the prediction error
        # after 5 passes is 0.042 against 0.070.
        n, rows, clean, y = TestSmoothnessSelection.sunlit(0.05, seed=7)
        ones = np.ones(y.size)
        lam, objective, err = {}, [], {}
        for mode in ("first_pass", "each_pass"):
            for k in range(2, 6):
                opts = LightingOptions(irls_iterations=k, reweighted_smoothness=mode)
                r = solve_lighting(rows, y, ones, n, opts)
                lam.setdefault(mode, []).append(r.lambda_)
                if mode == "first_pass":
                    objective.append(self.objective(rows, y, r.light, r.lambda_, n, opts))
                err[mode] = rel_err(rows @ r.light.ravel(), clean)
        first = np.array(lam["first_pass"])
        np.testing.assert_allclose(first, first[0], rtol=1e-12)
        assert all(b <= a * (1 + 1e-9) for a, b in itertools.pairwise(objective))
        assert min(lam["each_pass"]) > 2 * first[0]
        assert err["first_pass"] < err["each_pass"]

    def test_unknown_mode_is_refused(self):
        with pytest.raises(ValueError, match="reweighted_smoothness"):
            LightingOptions(reweighted_smoothness="sometimes")


class TestGramPrecision:
    """``LightingOptions.gram_precision``: float32 Gram products, checked against float64."""

    @pytest.fixture(scope="class")
    @staticmethod
    def noisy_realistic():
        """n = 16, 20 000 float32 rows of cosine x cap x solid angle, sky-plus-sun, 1 % noise."""
        rng = np.random.default_rng(30)
        n = 16
        rows = realistic_rows(rng, 20000, n)
        clean = rows.astype(np.float64) @ sky_with_sun(n)
        return n, rows, clean, clean * (1.0 + 0.01 * rng.normal(size=clean.size))

    @pytest.mark.parametrize("transform", [None, "haar"])
    def test_float32_map_is_float64_map_to_noise_level(self, noisy_realistic, transform):
        # Measured: maps 9.3e-5 (pixel rows) and 5.4e-5 (Haar rows) apart, KKT against the
        # exact objective 6.1e-8 and 3.0e-8, prediction error 0.016 for both precisions.
        n, pixel_rows, clean, y = noisy_realistic
        rows = pixel_rows
        if transform == "haar":
            rows = np.asarray(haar2d(rows.reshape(-1, n, n)), dtype=np.float32).reshape(-1, n * n)
        ones = np.ones(y.size)
        res = {
            p: solve_lighting(
                rows, y, ones, n, LightingOptions(gram_precision=p), transform=transform
            )
            for p in ("float64", "float32")
        }
        exact, fast = res["float64"], res["float32"]
        assert rel_err(fast.light, exact.light) < 3e-3
        assert 0 < fast.kkt <= 1e-5 and exact.kkt <= 1e-10
        assert fast.gram_refits == 0 and exact.gram_refits == 0
        assert fast.residual_rms == pytest.approx(exact.residual_rms, rel=1e-3)
        assert fast.seconds["check"] > 0 and exact.seconds["check"] == 0
        errors = [rel_err(pixel_rows @ r.light.ravel(), clean) for r in (exact, fast)]
        assert errors[1] == pytest.approx(errors[0], rel=1e-3)

    def test_rank_deficient_gram_is_solved_again_in_float64(self):
        # Two columns equal to 1e-7 and no smoothness: cond(H) about 1e16. The float32 Gram's
        # solve fails its check (or the solve), so the pass is redone with the float64 Gram,
        # which with one pass ("none") is exactly the float64 run.
        rng = np.random.default_rng(31)
        n = 8
        rows = positive_rows(rng, 500, n * n)
        rows[:, 1] = rows[:, 0] * (1.0 + 1e-7 * rng.normal(size=500))
        y = rows @ sky_with_sun(n)
        res = {
            p: solve_lighting(
                rows,
                y,
                np.ones(y.size),
                n,
                LightingOptions(irls="none", smoothness=0.0, gram_precision=p),
            )
            for p in ("float64", "float32")
        }
        assert res["float32"].gram_refits == 1
        np.testing.assert_array_equal(res["float32"].light, res["float64"].light)
        assert res["float32"].kkt == res["float64"].kkt <= 1e-10

    def test_float32_overflow_is_made_in_float64(self, well_posed):
        # Rows of 1e25 overflow float32 products (1e50 > 3.4e38): every chunk is made in
        # float64, so with one pass of unit weights the map is the float64 one, bit for bit.
        n, rows, y, _ = well_posed
        big, ones = rows * 1e25, np.ones(y.size)
        res = {
            p: solve_lighting(
                big,
                y * 1e25,
                ones,
                n,
                LightingOptions(irls="none", smoothness=1e-6, gram_precision=p),
            )
            for p in ("float64", "float32")
        }
        np.testing.assert_array_equal(res["float32"].light, res["float64"].light)
        assert res["float32"].gram_refits == 0 and res["float32"].kkt <= 1e-10

    def test_bad_rows_are_still_counted(self, well_posed):
        n, rows, y, _ = well_posed
        bad = rows.copy()
        bad[[3, 700], [5, 9]] = np.nan
        with pytest.raises(ValueError, match="rows hold 2 NaN/Inf"):
            solve_lighting(bad, y, np.ones(y.size), n, LightingOptions(gram_precision="float32"))

    def test_unknown_precision_is_refused(self):
        with pytest.raises(ValueError, match="gram_precision"):
            LightingOptions(gram_precision="float16")


class TestEdgePreservingPrior:
    """``LightingOptions.smoothness_huber``: Huber weights on the membrane prior's edges."""

    @staticmethod
    def huber(d: np.ndarray, delta: float) -> np.ndarray:
        a = np.abs(d)
        return np.where(a <= delta, 0.5 * d**2, delta * a - 0.5 * delta**2)

    def test_weights_by_hand(self):
        n = 4
        x = np.ones(n * n)
        x[5] = 17.0  # mean 2, so delta = 0.5 * 2 = 1 and the spike's four edges differ by 16
        w = edge_weights(x, n, 0.5)
        a, b = lighting._texel_edges(n)
        spike = (a == 5) | (b == 5)
        assert w.shape == (2 * n * n,) and int(spike.sum()) == 4
        np.testing.assert_allclose(w[spike], 1.0 / 16.0)
        np.testing.assert_array_equal(w[~spike], 1.0)

    def test_zero_or_constant_map_has_unit_weights(self):
        np.testing.assert_array_equal(edge_weights(np.zeros((8, 8)), 8, 1.0), 1.0)
        np.testing.assert_array_equal(edge_weights(np.full((8, 8), 3.0), 8, 1.0), 1.0)

    def test_weighted_quadratic_majorises_huber(self):
        # h(d') <= h(d) + w / 2 (d'^2 - d^2) with w = min(1, delta / |d|), equality at d' = d.
        rng = np.random.default_rng(11)
        n = 8
        x = rng.gamma(0.5, size=n * n)
        x[rng.integers(n * n)] += 40.0
        delta = 1.3 * x.mean()
        w = edge_weights(x, n, 1.3)
        a, b = lighting._texel_edges(n)
        d0 = x[a] - x[b]
        for _ in range(20):
            x1 = np.maximum(x + rng.normal(scale=3.0, size=n * n), 0.0)
            d1 = x1[a] - x1[b]
            bound = self.huber(d0, delta) + 0.5 * w * (d1**2 - d0**2)
            assert np.all(self.huber(d1, delta) <= bound + 1e-9)
        np.testing.assert_allclose(
            self.huber(d0, delta), self.huber(d0, delta) + 0.5 * w * (d0**2 - d0**2)
        )

    def test_laplacian_is_the_unit_weight_case(self):
        n = 8
        a, b, base = lighting._membrane_edges(n, True)
        q = lighting._weighted_membrane(a, b, base, n * n)
        assert abs(q - laplacian(n, angle_weighted=True)).max() < 1e-12

    def test_sun_is_not_spread(self):
        # Measured (n = 8, 3000 realistic rows, 1 % noise, two passes): prediction error
        # 0.0379 quadratic against 0.0071 at c = 0.5; map error 0.41 against 0.081; the sun's
        # texel holds 0.263 and 0.367 of the map's power (truth 0.390).
        n, rows, clean, y = TestSmoothnessSelection.sunlit(0.01)
        truth = sky_with_sun(n)
        k = int(np.argmax(truth))
        res = {
            c: solve_lighting(
                rows, y, np.ones(y.size), n, LightingOptions(irls_iterations=2, smoothness_huber=c)
            )
            for c in (0.0, 0.5)
        }
        err = {c: rel_err(rows @ r.light.ravel(), clean) for c, r in res.items()}
        share = {c: r.light.ravel()[k] / r.light.sum() for c, r in res.items()}
        assert err[0.5] < 0.3 * err[0.0]
        assert rel_err(res[0.5].light, truth) < 0.3 * rel_err(res[0.0].light, truth)
        assert share[0.0] < 0.3 < share[0.5] < truth[k] / truth.sum()

    def test_warm_start_sets_the_first_pass_weights(self):
        n, rows, _, y = TestSmoothnessSelection.sunlit(0.01)
        one = LightingOptions(irls_iterations=1, smoothness_huber=0.5)
        quadratic = LightingOptions(irls_iterations=1)
        cold = solve_lighting(rows, y, np.ones(y.size), n, one)
        plain = solve_lighting(rows, y, np.ones(y.size), n, quadratic)
        # Without a warm start the first pass is the quadratic prior's ...
        np.testing.assert_allclose(cold.light, plain.light, rtol=0, atol=1e-12)
        # ... with one, its edges are reweighted from it, and the pass minimises that QP.
        warm = solve_lighting(rows, y, np.ones(y.size), n, one, x0=sky_with_sun(n))
        assert rel_err(warm.light, sky_with_sun(n)) < 0.5 * rel_err(cold.light, sky_with_sun(n))
        assert warm.kkt <= 1e-10

    @pytest.mark.parametrize(
        ("kwargs", "match"),
        [
            ({"smoothness_huber": -1.0}, "smoothness_huber=-1.0 but expected a finite number"),
            ({"smoothness_huber": float("inf")}, "smoothness_huber=inf"),
            ({"smoothness_huber": True}, "smoothness_huber=True"),
            ({"smoothness_huber": 1.0, "laplacian": "bending"}, "membrane prior's edges"),
        ],
    )
    def test_invalid(self, kwargs, match):
        with pytest.raises(ValueError, match=match):
            LightingOptions(**kwargs)

    def test_edge_weights_errors(self):
        with pytest.raises(ValueError, match="x has 10 texels but expected n\\^2 = 16"):
            edge_weights(np.ones(10), 4, 1.0)
        with pytest.raises(ValueError, match="huber=0 but expected a finite number > 0"):
            edge_weights(np.ones(16), 4, 0)
