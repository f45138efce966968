"""Tests for relight.reflectance: HSV k-means initialisation, blending weights (B1), materials
(B2), the scale ambiguities (B3) and their alternation."""

from __future__ import annotations

import time

import numpy as np
import pytest
from scipy.optimize import nnls

from relight import reflectance as rf

# --------------------------------------------------------------------------------------------
# Synthetic data
# --------------------------------------------------------------------------------------------


def sparse_beta(rng: np.random.Generator, n_v: int, n_m: int, max_support: int) -> np.ndarray:
    """Non-negative weights with 1..max_support materials per vertex, values in [0.3, 1.5]."""
    beta = np.zeros((n_v, n_m))
    for x in range(n_v):
        k = int(rng.integers(1, max_support + 1))
        idx = rng.choice(n_m, k, replace=False)
        beta[x, idx] = rng.uniform(0.3, 1.5, k)
    return beta


def sample_rows(
    rng: np.random.Generator, n_v: int, rows_each: int, n_b: int, *, dtype: type = np.float64
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``vertex`` (shuffled, ``rows_each`` per vertex), ``a`` uniform in (0, 1), weights."""
    vertex = np.repeat(np.arange(n_v), rows_each)
    rng.shuffle(vertex)
    n_rows = vertex.size
    a = rng.uniform(0.0, 1.0, (n_rows, n_b, 3)).astype(dtype)
    weights = rng.uniform(0.5, 1.0, (n_rows, 3))
    return vertex, a, weights


def explicit_rows(
    a: np.ndarray, y: np.ndarray, weights: np.ndarray, vertex: np.ndarray, c: np.ndarray, x: int
) -> tuple[np.ndarray, np.ndarray]:
    """``sqrt(W) M_x`` ((rows * 3), M) and ``sqrt(W) y`` of one vertex, built row by row."""
    mat, rhs = [], []
    for p in np.flatnonzero(vertex == x):
        for ch in range(3):
            s = np.sqrt(weights[p, ch])
            mat.append(
                [
                    s * sum(c[m, b, ch] * a[p, b, ch] for b in range(a.shape[1]))
                    for m in range(c.shape[0])
                ]
            )
            rhs.append(s * y[p, ch])
    return np.array(mat), np.array(rhs)


RGB_PRIMARIES = np.array([[0.8, 0.1, 0.1], [0.1, 0.7, 0.15], [0.1, 0.15, 0.9]])


def shaded_groups(rng: np.random.Generator, n_each: int) -> tuple[np.ndarray, np.ndarray]:
    """Red, green and blue vertices with shading (brightness x0.05..x1) and 2 % chroma noise."""
    colours, truth = [], []
    for g, base in enumerate(RGB_PRIMARIES):
        shade = rng.uniform(0.05, 1.0, (n_each, 1))
        noise = 1.0 + 0.02 * rng.standard_normal((n_each, 3))
        colours.append(shade * base * noise)
        truth.append(np.full(n_each, g))
    return np.concatenate(colours), np.concatenate(truth)


def same_partition(labels: np.ndarray, truth: np.ndarray) -> bool:
    """Whether two labellings are equal up to a permutation of the labels."""
    pairs = set(zip(labels.tolist(), truth.tolist(), strict=True))
    return len(pairs) == len(set(labels.tolist())) == len(set(truth.tolist()))


# --------------------------------------------------------------------------------------------
# Colours
# --------------------------------------------------------------------------------------------


class TestRgbToHsv:
    def test_hand_values(self):
        hsv = rf.rgb_to_hsv(
            [[1, 0, 0], [0, 0.5, 0], [0, 0, 2], [0.3, 0.3, 0.3], [0, 0, 0], [1, 1, 0], [1, 0, 1]]
        )
        expected = [
            [0, 1, 1],
            [1 / 3, 1, 0.5],
            [2 / 3, 1, 2],
            [0, 0, 0.3],
            [0, 0, 0],
            [1 / 6, 1, 1],
            [5 / 6, 1, 1],
        ]
        np.testing.assert_allclose(hsv, expected, atol=1e-15)

    def test_matches_colour_science(self):
        colour = pytest.importorskip("colour")
        rgb = np.random.default_rng(0).uniform(0, 1, (500, 3))
        np.testing.assert_allclose(rf.rgb_to_hsv(rgb), colour.RGB_to_HSV(rgb), atol=1e-12)

    def test_hue_saturation_invariant_to_brightness(self):
        rgb = np.random.default_rng(1).uniform(0.01, 1, (100, 3))
        a, b = rf.rgb_to_hsv(rgb), rf.rgb_to_hsv(0.037 * rgb)
        np.testing.assert_allclose(a[:, :2], b[:, :2], atol=1e-12)
        np.testing.assert_allclose(b[:, 2], 0.037 * a[:, 2], rtol=1e-12)

    def test_shape_error(self):
        with pytest.raises(ValueError, match=r"rgb.shape=\(4, 2\) but expected \(\.\.\., 3\)"):
            rf.rgb_to_hsv(np.zeros((4, 2)))


class TestVertexMeanColours:
    def test_hand_computed_median_and_mean(self):
        vertex = np.array([0, 0, 0, 0, 2, 2, 2])
        y = np.zeros((7, 3))
        y[:, 0] = [1, 2, 3, 10, 3, 1, 2]
        y[:, 1] = [4, 1, 3, 2, 5, 5, 5]
        y[:, 2] = 7.0
        w = np.array([1, 1, 1, 5, 1, 1, 2], dtype=float)
        med, valid = rf.vertex_mean_colours(vertex, y, w, 3)
        np.testing.assert_array_equal(valid, [True, False, True])
        # vertex 0, red: sorted (1,1) (2,1) (3,1) (10,5), half of 8 first reached at 10.
        # vertex 0, green: sorted (1,1) (2,5) (3,1) (4,1): cumulative 1, 6 -> 2.
        # vertex 2, red: sorted (1,1) (2,2) (3,1): cumulative 1, 3 >= 2 -> 2.
        np.testing.assert_allclose(med, [[10, 2, 7], [0, 0, 0], [2, 5, 7]])
        mean, _ = rf.vertex_mean_colours(vertex, y, w, 3, statistic="mean")
        np.testing.assert_allclose(mean[0], [(1 + 2 + 3 + 50) / 8, (4 + 1 + 3 + 10) / 8, 7])
        np.testing.assert_allclose(mean[2], [(3 + 1 + 4) / 4, 5, 7])

    def test_equal_weights_is_numpy_median(self):
        rng = np.random.default_rng(2)
        vertex = rng.integers(0, 50, 2000)
        y = rng.uniform(0, 1, (2000, 3))
        med, valid = rf.vertex_mean_colours(vertex, y, np.ones(2000), 50)
        assert valid.all()
        ref = np.stack([np.median(y[vertex == x], axis=0) for x in range(50)])
        np.testing.assert_allclose(med, ref, atol=1e-15)

    def test_zero_weight_samples_are_left_out(self):
        vertex = np.array([0, 0, 0, 1])
        y = np.array([[1.0, 1, 1], [2, 2, 2], [100, 100, 100], [5, 5, 5]])
        w = np.array([[1, 1, 1], [1, 1, 1], [0, 0, 0], [1, 0, 1]], dtype=float)
        med, valid = rf.vertex_mean_colours(vertex, y, w, 2)
        np.testing.assert_allclose(med[0], [1.5, 1.5, 1.5])
        # Vertex 1 has no weight in green: not valid, colour 0.
        np.testing.assert_array_equal(valid, [True, False])
        np.testing.assert_array_equal(med[1], 0.0)

    def test_errors(self):
        y = np.zeros((3, 3))
        with pytest.raises(ValueError, match=r"statistic='mode' but expected one of 'median'"):
            rf.vertex_mean_colours([0, 1, 2], y, np.ones(3), 3, statistic="mode")
        with pytest.raises(ValueError, match=r"vertex holds indices in \[0, 5\] but expected"):
            rf.vertex_mean_colours([0, 1, 5], y, np.ones(3), 3)
        with pytest.raises(ValueError, match="negative value"):
            rf.vertex_mean_colours([0, 1, 2], y, -np.ones(3), 3)
        with pytest.raises(ValueError, match=r"weights.shape=\(2,\) but expected \(3,\)"):
            rf.vertex_mean_colours([0, 1, 2], y, np.ones(2), 3)


class TestHsvKmeansInit:
    def test_separates_shaded_rgb_groups_exactly(self):
        rng = np.random.default_rng(3)
        rgb, truth = shaded_groups(rng, 200)
        for chroma_weighted in (True, False):
            labels, centres, colours = rf.hsv_kmeans_init(
                rgb, np.ones(len(rgb), bool), 3, chroma_weighted=chroma_weighted
            )
            assert centres.shape == (3, 3) and colours.shape == (3, 3)
            assert same_partition(labels, truth)
            # Each cluster's median colour has the hue of its group.
            for m in range(3):
                group = truth[labels == m][0]
                assert np.argmax(colours[m]) == np.argmax(RGB_PRIMARIES[group])

    def test_ignores_brightness(self):
        rng = np.random.default_rng(4)
        rgb, _ = shaded_groups(rng, 100)
        ok = np.ones(len(rgb), bool)
        labels, _, _ = rf.hsv_kmeans_init(rgb, ok, 3, seed=5)
        scaled = rgb * rng.uniform(0.01, 100.0, (len(rgb), 1))
        np.testing.assert_array_equal(rf.hsv_kmeans_init(scaled, ok, 3, seed=5)[0], labels)

    def test_deterministic_and_invalid_labelled_minus_one(self):
        rng = np.random.default_rng(6)
        rgb = rng.uniform(0, 1, (500, 3))
        valid = rng.random(500) > 0.2
        rgb[~valid] = 0.0
        first = rf.hsv_kmeans_init(rgb, valid, 5, seed=11)
        second = rf.hsv_kmeans_init(rgb, valid, 5, seed=11)
        for u, v in zip(first, second, strict=True):
            np.testing.assert_array_equal(u, v)
        labels = first[0]
        np.testing.assert_array_equal(labels[~valid], -1)
        assert set(labels[valid].tolist()) == set(range(5))
        # Ordered by decreasing cluster size.
        sizes = np.bincount(labels[valid])
        assert np.all(np.diff(sizes) <= 0)

    def test_grey_vertices(self):
        rng = np.random.default_rng(7)
        grey = rng.uniform(0.1, 1, (50, 1)) * np.ones((1, 3))
        grey += 1e-6 * rng.standard_normal(grey.shape)  # hue is noise, saturation ~1e-5
        red = rng.uniform(0.1, 1, (50, 1)) * RGB_PRIMARIES[0]
        rgb = np.concatenate([grey, red, np.zeros((5, 3))])
        is_red = np.repeat([0, 1, 0], [50, 50, 5])
        labels, _, colours = rf.hsv_kmeans_init(rgb, np.ones(len(rgb), bool), 2)
        # Chroma weighting: grey (and black) vertices at the origin, whatever their hue.
        assert same_partition(labels, is_red)
        assert np.all(np.isfinite(colours))
        # Exactly grey vertices alone: one cluster, either feature set, no crash.
        for cw in (True, False):
            labels, centres, colours = rf.hsv_kmeans_init(
                np.full((20, 3), 0.4), np.ones(20, bool), 4, chroma_weighted=cw
            )
            np.testing.assert_array_equal(labels, 0)
            assert centres.shape == (1, 3)
            np.testing.assert_allclose(colours, [[0.4, 0.4, 0.4]])

    def test_fewer_distinct_colours_than_materials(self):
        rgb = np.repeat(RGB_PRIMARIES[:2], 10, axis=0) * np.linspace(0.2, 1, 20)[:, None]
        labels, centres, colours = rf.hsv_kmeans_init(rgb, np.ones(20, bool), 6)
        assert centres.shape == (2, 3) and colours.shape == (2, 3)
        assert same_partition(labels, np.repeat([0, 1], 10))

    def test_no_valid_vertex(self):
        labels, centres, colours = rf.hsv_kmeans_init(np.ones((4, 3)), np.zeros(4, bool), 3)
        np.testing.assert_array_equal(labels, -1)
        assert centres.shape == (0, 3) and colours.shape == (0, 3)

    def test_errors(self):
        with pytest.raises(ValueError, match=r"mean_rgb.shape=\(4,\) but expected \(V, 3\)"):
            rf.hsv_kmeans_init(np.ones(4), np.ones(4, bool), 2)
        with pytest.raises(ValueError, match=r"valid.shape=\(3,\), dtype=bool but expected"):
            rf.hsv_kmeans_init(np.ones((4, 3)), np.ones(3, bool), 2)
        with pytest.raises(ValueError, match="n_materials=0 but expected an integer >= 1"):
            rf.hsv_kmeans_init(np.ones((4, 3)), np.ones(4, bool), 0)
        with pytest.raises(ValueError, match="NaN/Inf"):
            rf.hsv_kmeans_init(np.full((4, 3), np.nan), np.ones(4, bool), 2)


class TestInitialMaterials:
    def test_hand_computed(self):
        labels = np.array([0, 1, 1, -1])
        colours = np.array([[0.2, 0.4, 0.1], [0.3, 0.3, 0.6]])
        irr = np.array([1.0, 2.0, 4.0, 100.0])
        c, beta = rf.initial_materials(labels, colours, irr, basis_size=3, specular_fraction=0.1)
        assert c.shape == (2, 3, 3)
        np.testing.assert_allclose(c[0, 0], np.pi * colours[0] / 1.0)
        np.testing.assert_allclose(c[1, 0], np.pi * colours[1] / 3.0)  # mean E over {2, 4}
        np.testing.assert_allclose(c[1, 1:], 0.1 * np.pi * 0.4 / 3.0)
        np.testing.assert_array_equal(beta, [[1, 0], [0, 1], [0, 1], [0, 0]])

    def test_default_irradiance_and_zero_specular(self):
        c, beta = rf.initial_materials(
            np.array([0, 0]), np.array([[0.5, 0.25, 0.0]]), basis_size=2, specular_fraction=0.0
        )
        np.testing.assert_array_equal(beta, [[1], [1]])
        np.testing.assert_allclose(c[0, 0], [0.5, 0.25, 0.0])
        np.testing.assert_array_equal(c[0, 1], 0.0)

    def test_errors(self):
        with pytest.raises(ValueError, match=r"labels hold values in \[0, 2\] but expected"):
            rf.initial_materials(np.array([0, 2]), np.ones((2, 3)), basis_size=1)
        with pytest.raises(ValueError, match=r"irradiance.shape=\(3,\) but expected \(2,\)"):
            rf.initial_materials(np.array([0, 1]), np.ones((2, 3)), np.ones(3), basis_size=1)
        with pytest.raises(ValueError, match="basis_size=0 but expected an integer >= 1"):
            rf.initial_materials(np.array([0, 1]), np.ones((2, 3)), basis_size=0)


# --------------------------------------------------------------------------------------------
# Batched NNLS
# --------------------------------------------------------------------------------------------


METHODS = [rf.BlendMethod.ACTIVE_SET, rf.BlendMethod.ENUMERATE, rf.BlendMethod.COORDINATE]


class TestLobeMaterials:
    def test_one_grey_material_per_specular_lobe(self):
        c, free = rf.lobe_materials(3)
        assert c.shape == (2, 3, 3) and free.shape == (2, 3)
        np.testing.assert_array_equal(c[0, 1], 1.0)
        np.testing.assert_array_equal(c[1, 2], 1.0)
        assert c.sum() == 6.0
        np.testing.assert_array_equal(free, [[False, True, False], [False, False, True]])
        c1, free1 = rf.lobe_materials(1)  # Lambert alone: none
        assert c1.shape == (0, 1, 3) and free1.shape == (0, 1)

    def test_error(self):
        with pytest.raises(ValueError, match="basis_size=0"):
            rf.lobe_materials(0)


class TestNnlsGram:
    @pytest.mark.parametrize("method", METHODS)
    def test_hand_computed(self, method):
        g = np.array([[[1.0, 0], [0, 1]], [[2, 1], [1, 2]], [[2, 1], [1, 2]], [[2, 1], [1, 2]]])
        h = np.array([[1.0, -1], [1, 1], [3, -3], [-1, -1]])
        x, kkt, _ = rf.nnls_gram(g, h, method=method)
        np.testing.assert_allclose(x, [[1, 0], [1 / 3, 1 / 3], [1.5, 0], [0, 0]], atol=1e-12)
        assert kkt.max() < 1e-12

    @pytest.mark.parametrize("method", METHODS)
    def test_matches_scipy_nnls(self, method):
        rng = np.random.default_rng(8)
        n, m, rows = 200, 5, 12
        mats = rng.standard_normal((n, rows, m))
        rhs = rng.standard_normal((n, rows))
        g = np.einsum("nrm,nrk->nmk", mats, mats)
        h = np.einsum("nrm,nr->nm", mats, rhs)
        x, kkt, _ = rf.nnls_gram(g, h, method=method, max_iter=20000)
        ref = np.stack([nnls(mats[i], rhs[i])[0] for i in range(n)])
        np.testing.assert_allclose(x, ref, atol=1e-8)
        assert kkt.max() < 1e-8
        assert x.min() >= 0

    def test_warm_start_and_dead_unknowns(self):
        rng = np.random.default_rng(9)
        mats = rng.standard_normal((50, 10, 4))
        mats[:, :, 2] = 0.0  # a column no data touches
        g = np.einsum("nrm,nrk->nmk", mats, mats)
        h = np.einsum("nrm,nr->nm", mats, rng.standard_normal((50, 10)))
        h[:, 2] = -0.1  # the L1 term only
        cold, _, it_cold = rf.nnls_gram(g, h)
        warm, kkt, it_warm = rf.nnls_gram(g, h, x0=cold)
        np.testing.assert_allclose(warm, cold, atol=1e-13)
        np.testing.assert_array_equal(cold[:, 2], 0.0)
        assert it_warm <= 2 < it_cold and kkt.max() < 1e-12
        # Any feasible start leads to the same minimiser.
        start = np.random.default_rng(90).uniform(0, 3, cold.shape)
        for method in ("active_set", "coordinate"):
            x, kkt, _ = rf.nnls_gram(g, h, x0=start, method=method, max_iter=50000)
            np.testing.assert_allclose(x, cold, atol=1e-8)

    def test_errors(self):
        g = np.eye(2)[None]
        with pytest.raises(ValueError, match="method='lbfgs' but expected one of 'active_set'"):
            rf.nnls_gram(g, np.ones((1, 2)), method="lbfgs")
        with pytest.raises(ValueError, match=r"h.shape=\(1, 3\) but expected \(1, 2\)"):
            rf.nnls_gram(g, np.ones((1, 3)))
        with pytest.raises(ValueError, match="unbounded"):
            rf.nnls_gram(np.zeros((1, 2, 2)), np.ones((1, 2)))
        with pytest.raises(ValueError, match="M=11 but expected M <= 10"):
            rf.nnls_gram(np.eye(11)[None], np.ones((1, 11)), method="enumerate")


# --------------------------------------------------------------------------------------------
# B1: blending weights
# --------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def blend_problem() -> dict[str, np.ndarray]:
    """2000 vertices, M = 4, B = 3, 30 samples each, sparse ground-truth beta, no noise."""
    rng = np.random.default_rng(10)
    n_v, n_m, n_b = 2000, 4, 3
    c = rng.uniform(0.05, 1.0, (n_m, n_b, 3))
    beta = sparse_beta(rng, n_v, n_m, 2)
    vertex, a, weights = sample_rows(rng, n_v, 30, n_b)
    y = rf.predict(a, vertex, rf.vertex_weights(beta, c))
    return {"c": c, "beta": beta, "vertex": vertex, "a": a, "weights": weights, "y": y}


class TestBlendingGram:
    def test_matches_explicit_rows(self, blend_problem):
        p = blend_problem
        gram, h, counts = rf.blending_gram(p["a"], p["y"], p["weights"], p["vertex"], p["c"], 2001)
        assert gram.shape == (2001, 4, 4) and h.shape == (2001, 4)
        np.testing.assert_array_equal(counts[:2000], 30)
        assert counts[2000] == 0 and np.all(gram[2000] == 0) and np.all(h[2000] == 0)
        for x in (0, 17, 1999):
            mat, rhs = explicit_rows(p["a"], p["y"], p["weights"], p["vertex"], p["c"], x)
            np.testing.assert_allclose(gram[x], mat.T @ mat, rtol=1e-12)
            np.testing.assert_allclose(h[x], mat.T @ rhs, rtol=1e-12)
        np.testing.assert_array_equal(gram, gram.transpose(0, 2, 1))

    def test_hand_computed(self):
        # One vertex, one sample, M = 2, B = 1: M_x = [[c0 a], [c1 a]] per channel.
        a = np.array([[[1.0, 2.0, 0.0]]])
        c = np.array([[[1.0, 1.0, 1.0]], [[0.0, 3.0, 0.0]]])
        gram, h, counts = rf.blending_gram(a, np.array([[1.0, 1.0, 5.0]]), [2.0], [0], c, 1)
        # Rows: red (1, 0), green (2, 6), blue (0, 0); weight 2.
        np.testing.assert_allclose(gram[0], 2 * np.array([[1 + 4, 12], [12, 36]]))
        np.testing.assert_allclose(h[0], 2 * np.array([1 + 2, 6]))
        np.testing.assert_array_equal(counts, [1])


class TestSolveBlending:
    @pytest.mark.parametrize("method", [rf.BlendMethod.ACTIVE_SET, rf.BlendMethod.ENUMERATE])
    def test_recovers_sparse_ground_truth(self, blend_problem, method):
        p = blend_problem
        res = rf.solve_blending(
            p["a"], p["y"], p["weights"], p["vertex"], p["c"], 2000, l1=0.0, method=method
        )
        assert res.valid.all() and res.beta.shape == (2000, 4)
        np.testing.assert_allclose(res.beta, p["beta"], atol=1e-10)
        np.testing.assert_array_equal(res.beta > 1e-9, p["beta"] > 0)
        assert res.kkt.max() < 1e-8
        assert res.l1_absolute == 0.0

    def test_l1_zeroes_small_weights(self):
        rng = np.random.default_rng(11)
        n_v, n_m = 400, 3
        # Distinct materials, each dominated by its own basis and channel: with non-negative
        # rows, nearly collinear columns would pass the L1 shrinkage of the main weight on.
        c = rng.uniform(0.0, 0.1, (n_m, 3, 3))
        for m in range(n_m):
            c[m, m, m] = 1.0
        beta = np.zeros((n_v, n_m))
        main = rng.integers(0, n_m, n_v)
        small = (main + 1 + rng.integers(0, n_m - 1, n_v)) % n_m
        beta[np.arange(n_v), main] = rng.uniform(0.5, 1.5, n_v)
        beta[np.arange(n_v), small] = 0.005
        vertex, a, weights = sample_rows(rng, n_v, 30, 3)
        y = rf.predict(a, vertex, rf.vertex_weights(beta, c))
        exact = rf.solve_blending(a, y, weights, vertex, c, n_v, l1=0.0)
        np.testing.assert_allclose(exact.beta, beta, atol=1e-10)
        sparse = rf.solve_blending(a, y, weights, vertex, c, n_v, l1=0.02)
        assert sparse.l1_absolute > 0 and sparse.kkt.max() < 1e-8
        np.testing.assert_array_equal(sparse.beta[np.arange(n_v), small], 0.0)
        assert np.all(sparse.beta[np.arange(n_v), main] > 0.4)
        # The lasso path: a larger L1 weight never increases sum(beta).
        sums = [
            rf.solve_blending(a, y, weights, vertex, c, n_v, l1=t).beta.sum()
            for t in (0.0, 0.01, 0.05, 0.2)
        ]
        assert np.all(np.diff(sums) <= 1e-9)

    def test_equals_per_vertex_scipy_nnls(self, blend_problem):
        p = blend_problem
        rng = np.random.default_rng(12)
        noisy = p["y"] + 0.05 * rng.standard_normal(p["y"].shape)
        subset = rng.choice(2000, 25, replace=False)
        res0 = rf.solve_blending(p["a"], noisy, p["weights"], p["vertex"], p["c"], 2000, l1=0.0)
        res1 = rf.solve_blending(p["a"], noisy, p["weights"], p["vertex"], p["c"], 2000, l1=0.01)
        for x in subset:
            mat, rhs = explicit_rows(p["a"], noisy, p["weights"], p["vertex"], p["c"], x)
            np.testing.assert_allclose(res0.beta[x], nnls(mat, rhs)[0], atol=1e-8)
            # With L1: 1/2 ||mat b - rhs||^2 + lam 1^T b is ||R b - R^-T (h - lam)||^2 / 2 + const.
            gram = mat.T @ mat
            chol = np.linalg.cholesky(gram).T
            d = np.linalg.solve(chol.T, mat.T @ rhs - res1.l1_absolute)
            np.testing.assert_allclose(res1.beta[x], nnls(chol, d)[0], atol=1e-8)
        assert (res1.beta == 0).sum() > (res0.beta == 0).sum()

    def test_vertices_without_rows_stay_invalid(self, blend_problem):
        p = blend_problem
        weights = p["weights"].copy()
        weights[p["vertex"] == 7] = 0.0  # observed only with zero weight
        res = rf.solve_blending(p["a"], p["y"], weights, p["vertex"], p["c"], 2003, l1=1e-3)
        np.testing.assert_array_equal(np.flatnonzero(~res.valid), [7, 2000, 2001, 2002])
        np.testing.assert_array_equal(res.beta[~res.valid], 0.0)
        np.testing.assert_array_equal(res.kkt[~res.valid], 0.0)

    def test_no_rows_at_all(self):
        res = rf.solve_blending(
            np.zeros((0, 2, 3)),
            np.zeros((0, 3)),
            np.zeros(0),
            np.zeros(0, int),
            np.ones((3, 2, 3)),
            5,
        )
        assert res.beta.shape == (5, 3) and not res.valid.any() and res.iterations == 0
        c, kkt = rf.solve_materials(
            np.zeros((0, 2, 3)), np.zeros((0, 3)), np.zeros(0), np.zeros(0, int), np.ones((5, 3))
        )
        np.testing.assert_array_equal(c, 0.0)
        np.testing.assert_array_equal(kkt, 0.0)

    def test_float32_rows_and_broadcast_weights(self, blend_problem):
        p = blend_problem
        ref = rf.solve_blending(
            p["a"], p["y"], p["weights"][:, 0], p["vertex"], p["c"], 2000, l1=1e-3
        )
        bcast = np.repeat(p["weights"][:, :1], 3, axis=1)
        same = rf.solve_blending(p["a"], p["y"], bcast, p["vertex"], p["c"], 2000, l1=1e-3)
        np.testing.assert_allclose(same.beta, ref.beta, atol=1e-12)
        single = rf.solve_blending(
            p["a"].astype(np.float32), p["y"], bcast, p["vertex"], p["c"], 2000, l1=1e-3
        )
        np.testing.assert_allclose(single.beta, ref.beta, atol=1e-5)
        assert single.kkt.max() < 1e-8

    def test_coordinate_descent_converges_to_the_same(self, blend_problem):
        p = blend_problem
        ref = rf.solve_blending(p["a"], p["y"], p["weights"], p["vertex"], p["c"], 2000, l1=0.01)
        cd = rf.solve_blending(
            p["a"],
            p["y"],
            p["weights"],
            p["vertex"],
            p["c"],
            2000,
            l1=0.01,
            method="coordinate",
            sweeps=20000,
            beta0=ref.beta * 0.9,
        )
        np.testing.assert_allclose(cd.beta, ref.beta, atol=1e-6)

    def test_ridge_equals_augmented_nnls_and_bounds_an_unseen_weight(self, blend_problem):
        p = blend_problem
        rng = np.random.default_rng(14)
        noisy = p["y"] + 0.05 * rng.standard_normal(p["y"].shape)
        ridge = np.array([0.0, 0.0, 0.1, 0.3])
        res = rf.solve_blending(
            p["a"], noisy, p["weights"], p["vertex"], p["c"], 2000, l1=0.0, ridge=ridge
        )
        gram, _, _ = rf.blending_gram(p["a"], noisy, p["weights"], p["vertex"], p["c"], 2000)
        rho = ridge * np.median(gram[:, np.arange(4), np.arange(4)], axis=0)
        for x in rng.choice(2000, 20, replace=False):
            mat, rhs = explicit_rows(p["a"], noisy, p["weights"], p["vertex"], p["c"], x)
            # + 1/2 rho_m beta_m^2 is the row sqrt(rho_m) e_m with right-hand side 0.
            aug = np.vstack([mat, np.diag(np.sqrt(rho))])
            ref = nnls(aug, np.concatenate([rhs, np.zeros(4)]))[0]
            np.testing.assert_allclose(res.beta[x], ref, atol=1e-8)
        assert res.kkt.max() < 1e-8
        # A pure material that one vertex's samples barely see (a highlight that none of them
        # catches): without the ridge its weight is the noise over ~0, with it about 0.
        c = np.concatenate([p["c"], np.zeros((1, 3, 3))])
        c[4, 2, :] = 1.0
        a = p["a"].copy()
        a[p["vertex"] == 5, 2, :] = 1e-9
        y = noisy.copy()
        loose = rf.solve_blending(a, y, p["weights"], p["vertex"], c, 2000, l1=0.0)
        bound = rf.solve_blending(
            a, y, p["weights"], p["vertex"], c, 2000, l1=0.0, ridge=[0, 0, 0, 0, 0.01]
        )
        assert loose.beta[5, 4] > 1e3 and bound.beta[5, 4] < 1e-3
        np.testing.assert_allclose(
            rf.solve_blending(p["a"], noisy, p["weights"], p["vertex"], p["c"], 2000).beta,
            rf.solve_blending(
                p["a"], noisy, p["weights"], p["vertex"], p["c"], 2000, ridge=np.zeros(4)
            ).beta,
        )

    def test_errors(self, blend_problem):
        p = blend_problem
        args = (p["a"], p["y"], p["weights"], p["vertex"])
        with pytest.raises(ValueError, match=r"ridge.shape=\(3,\) but expected \(4,\)"):
            rf.solve_blending(*args, p["c"], 2000, ridge=[0.0, 0.0, 0.0])
        with pytest.raises(ValueError, match="ridge holds negative values"):
            rf.solve_blending(*args, p["c"], 2000, ridge=[0.0, 0.0, 0.0, -1.0])
        with pytest.raises(ValueError, match=r"c.shape=\(4, 2, 3\) but expected \(M, 3, 3\)"):
            rf.solve_blending(*args, p["c"][:, :2], 2000)
        with pytest.raises(ValueError, match=r"y.shape=\(10, 3\) but expected \(60000, 3\)"):
            rf.solve_blending(p["a"], p["y"][:10], p["weights"], p["vertex"], p["c"], 2000)
        with pytest.raises(ValueError, match=r"but expected \[0, 1000\)"):
            rf.solve_blending(*args, p["c"], 1000)
        with pytest.raises(ValueError, match=r"l1=-1\.0 but expected a finite number in"):
            rf.solve_blending(*args, p["c"], 2000, l1=-1.0)
        with pytest.raises(ValueError, match="method='qp' but expected one of"):
            rf.solve_blending(*args, p["c"], 2000, method="qp")
        with pytest.raises(ValueError, match="negative value"):
            rf.solve_blending(*args, -p["c"], 2000)


# --------------------------------------------------------------------------------------------
# B2: materials
# --------------------------------------------------------------------------------------------


class TestSolveMaterials:
    def test_recovers_ground_truth(self, blend_problem):
        p = blend_problem
        c, kkt = rf.solve_materials(
            p["a"], p["y"], p["weights"], p["vertex"], p["beta"], n_materials=4
        )
        np.testing.assert_allclose(c, p["c"], atol=1e-10)
        assert kkt.shape == (3,) and kkt.max() < 1e-8

    def test_matches_scipy_nnls_on_explicit_rows(self):
        rng = np.random.default_rng(13)
        n_v, n_m, n_b = 60, 3, 2
        beta = sparse_beta(rng, n_v, n_m, 3)
        vertex, a, weights = sample_rows(rng, n_v, 8, n_b)
        y = rng.uniform(0, 1, (vertex.size, 3))  # no consistent c: many bounds active
        c, kkt = rf.solve_materials(a, y, weights, vertex, beta)
        for ch in range(3):
            x = (beta[vertex][:, :, None] * a[:, None, :, ch]).reshape(vertex.size, n_m * n_b)
            s = np.sqrt(weights[:, ch])
            ref = nnls(x * s[:, None], y[:, ch] * s)[0].reshape(n_m, n_b)
            np.testing.assert_allclose(c[:, :, ch], ref, atol=1e-10)
        assert kkt.max() < 1e-8

    def test_unconstrained_coefficients_are_zero(self, blend_problem):
        p = blend_problem
        beta = np.concatenate([p["beta"], np.zeros((2000, 1))], axis=1)  # material 4 unused
        a = p["a"].copy()
        a[:, 2, :] = 0.0  # basis 2 never lit
        y = rf.predict(a, p["vertex"], rf.vertex_weights(p["beta"], p["c"]))
        c, kkt = rf.solve_materials(a, y, p["weights"], p["vertex"], beta)
        np.testing.assert_array_equal(c[4], 0.0)
        np.testing.assert_array_equal(c[:, 2], 0.0)
        np.testing.assert_allclose(c[:4, :2], p["c"][:, :2], atol=1e-10)
        assert kkt.max() < 1e-8

    def test_held_coefficients_stay_zero_and_the_rest_are_optimal(self, blend_problem):
        p = blend_problem
        rng = np.random.default_rng(15)
        noisy = p["y"] + 0.05 * rng.standard_normal(p["y"].shape)
        free = np.ones((4, 3), dtype=bool)
        free[3] = [False, False, True]  # a pure specular material: only lobe 2
        free[1, 0] = False
        c, kkt = rf.solve_materials(p["a"], noisy, p["weights"], p["vertex"], p["beta"], free=free)
        np.testing.assert_array_equal(c[~free], 0.0)
        assert kkt.max() < 1e-8
        cols = np.flatnonzero(free.reshape(-1))
        for ch in range(3):
            x = (p["beta"][p["vertex"]][:, :, None] * p["a"][:, None, :, ch]).reshape(-1, 12)
            s = np.sqrt(p["weights"][:, ch])
            ref = nnls(x[:, cols] * s[:, None], noisy[:, ch] * s)[0]
            np.testing.assert_allclose(c[:, :, ch].reshape(-1)[cols], ref, atol=1e-9)
        everything = rf.solve_materials(p["a"], noisy, p["weights"], p["vertex"], p["beta"])[0]
        all_free = rf.solve_materials(
            p["a"], noisy, p["weights"], p["vertex"], p["beta"], free=np.ones((4, 3), bool)
        )[0]
        np.testing.assert_array_equal(all_free, everything)

    def test_errors(self, blend_problem):
        p = blend_problem
        args = (p["a"], p["y"], p["weights"], p["vertex"])
        with pytest.raises(ValueError, match=r"free.shape=\(4, 2\), dtype=bool but expected"):
            rf.solve_materials(*args, p["beta"], free=np.ones((4, 2), bool))
        with pytest.raises(ValueError, match=r"free.shape=\(4, 3\), dtype=int64 but expected"):
            rf.solve_materials(*args, p["beta"], free=np.ones((4, 3), int))
        with pytest.raises(ValueError, match=r"n_materials=3 but beta.shape=\(2000, 4\)"):
            rf.solve_materials(*args, p["beta"], n_materials=3)
        with pytest.raises(ValueError, match=r"but expected \[0, 10\)"):
            rf.solve_materials(*args, p["beta"][:10])
        with pytest.raises(ValueError, match="beta holds 1 negative value"):
            beta = p["beta"].copy()
            beta[0, 0] = -1.0
            rf.solve_materials(*args, beta)


class TestThreads:
    """``workers`` in B1 and B2: the same answer, bit for bit, on one thread or two."""

    @pytest.fixture(scope="class")
    @staticmethod
    def large():
        """10 000 vertices x 8 samples (80 000 rows: several sub-blocks, chunks and parts)."""
        rng = np.random.default_rng(14)
        n_v, n_m, n_b = 10_000, 4, 3
        c = rng.uniform(0.05, 1.0, (n_m, n_b, 3))
        beta = sparse_beta(rng, n_v, n_m, 2)
        vertex, a, weights = sample_rows(rng, n_v, 8, n_b, dtype=np.float32)
        y = rf.predict(a, vertex, rf.vertex_weights(beta, c))
        y = y * rng.uniform(0.8, 1.2, y.shape)  # inconsistent data: bounds become active
        return {"c": c, "beta": beta, "vertex": vertex, "a": a, "weights": weights, "y": y}

    def test_blending_does_not_depend_on_workers(self, large):
        p = large
        args = (p["a"], p["y"], p["weights"], p["vertex"], p["c"], 10_000)
        one = rf.solve_blending(*args, l1=1e-3, workers=1)
        two = rf.solve_blending(*args, l1=1e-3, workers=2)
        assert one.valid.all() and np.count_nonzero(one.beta == 0) > 1000
        np.testing.assert_array_equal(one.beta, two.beta)
        np.testing.assert_array_equal(one.kkt, two.kkt)
        assert one.iterations == two.iterations and one.l1_absolute == two.l1_absolute

    def test_materials_do_not_depend_on_workers(self, large):
        p = large
        args = (p["a"], p["y"], p["weights"], p["vertex"], p["beta"])
        one, kkt_one = rf.solve_materials(*args, workers=1)
        two, kkt_two = rf.solve_materials(*args, workers=2)
        np.testing.assert_array_equal(one, two)
        np.testing.assert_array_equal(kkt_one, kkt_two)
        assert kkt_one.max() < 1e-8


# --------------------------------------------------------------------------------------------
# B3 and helpers
# --------------------------------------------------------------------------------------------


class TestVertexWeightsAndPredict:
    def test_hand_computed(self):
        beta = np.array([[1.0, 2.0], [0.0, 0.5]])
        c = np.zeros((2, 2, 3))
        c[0, 0] = [0.1, 0.2, 0.3]
        c[1, 1] = [1.0, 0.0, 2.0]
        w = rf.vertex_weights(beta, c)
        np.testing.assert_allclose(w[0], [[0.1, 0.2, 0.3], [2.0, 0.0, 4.0]])
        np.testing.assert_allclose(w[1], [[0, 0, 0], [0.5, 0.0, 1.0]])
        a = np.ones((3, 2, 3))
        a[2, 1] = 10.0
        pred = rf.predict(a, np.array([0, 1, 1]), w)
        np.testing.assert_allclose(pred, [[2.1, 0.2, 4.3], [0.5, 0, 1], [5, 0, 10]])
        y = pred + np.array([[1.0, 0, 0], [0, 0, 0], [0, 0, 2]])
        weights = np.array([3.0, 1.0, 0.5])
        assert rf.data_term(a, y, weights, np.array([0, 1, 1]), w) == pytest.approx(3 + 2)

    def test_errors(self):
        with pytest.raises(ValueError, match="with the same M"):
            rf.vertex_weights(np.ones((3, 2)), np.ones((3, 1, 3)))
        with pytest.raises(ValueError, match=r"w.shape=\(2, 1, 3\) but expected \(V, 2, 3\)"):
            rf.predict(np.ones((4, 2, 3)), np.zeros(4, int), np.ones((2, 1, 3)))


def random_model(seed: int) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    c = rng.uniform(0, 2, (4, 3, 3))
    c[2] = 0.0  # an all-zero material
    beta = rng.uniform(0, 1, (50, 4)) * (rng.random((50, 4)) > 0.3)
    return c, beta


class TestRenormalise:
    def test_predictions_unchanged_and_max_one(self):
        c, beta = random_model(14)
        c2, beta2 = rf.renormalise(c, beta)
        np.testing.assert_allclose(
            rf.vertex_weights(beta2, c2), rf.vertex_weights(beta, c), rtol=1e-12, atol=1e-15
        )
        np.testing.assert_allclose(c2.reshape(4, -1).max(axis=1), [1, 1, 0, 1])
        np.testing.assert_array_equal(beta2[:, 2], beta[:, 2])  # all-zero material skipped

    def test_idempotent(self):
        c2, beta2 = rf.renormalise(*random_model(15))
        c3, beta3 = rf.renormalise(c2, beta2)
        np.testing.assert_allclose(c3, c2, rtol=1e-15)
        np.testing.assert_allclose(beta3, beta2, rtol=1e-15)

    def test_error(self):
        with pytest.raises(ValueError, match="the same M"):
            rf.renormalise(np.ones((2, 1, 3)), np.ones((4, 3)))


class TestFixGauge:
    def test_radiance_invariant_and_reference_albedo(self):
        rng = np.random.default_rng(16)
        c, beta = random_model(16)
        vertex = rng.integers(0, 50, 400)
        a = rng.uniform(0, 1, (400, 3, 3))
        before = rf.predict(a, vertex, rf.vertex_weights(beta, c))
        c2, beta2, scale = rf.fix_gauge(c, beta, reference_albedo=0.5)
        after = rf.predict(a / scale, vertex, rf.vertex_weights(beta2, c2))
        np.testing.assert_allclose(after, before, rtol=1e-12, atol=1e-15)
        valid = (beta > 0).any(axis=1)
        np.testing.assert_allclose(rf.vertex_weights(beta2, c2)[valid, 0].mean(axis=0), 0.5)
        # Renormalising afterwards keeps the gauge (it does not change w).
        c3, beta3 = rf.renormalise(c2, beta2)
        np.testing.assert_allclose(rf.vertex_weights(beta3, c3)[valid, 0].mean(axis=0), 0.5)
        # A second application is the identity.
        _, _, again = rf.fix_gauge(c3, beta3)
        np.testing.assert_allclose(again, 1.0, rtol=1e-14)

    def test_hand_computed_with_mask(self):
        c = np.zeros((1, 2, 3))
        c[0, 0] = [0.2, 0.4, 0.0]  # no diffuse blue: that channel is left alone
        c[0, 1] = 1.0
        beta = np.array([[1.0], [3.0], [100.0]])
        c2, _, scale = rf.fix_gauge(c, beta, reference_albedo=0.6, valid=np.array([1, 1, 0], bool))
        # Mean Lambert weight over vertices 0, 1: 2 * (0.2, 0.4, 0).
        np.testing.assert_allclose(scale, [0.6 / 0.4, 0.6 / 0.8, 1.0])
        np.testing.assert_allclose(c2[0, 1], scale)

    def test_errors(self):
        c, beta = random_model(17)
        with pytest.raises(ValueError, match=r"reference_albedo=0\.0 but expected a number > 0"):
            rf.fix_gauge(c, beta, reference_albedo=0.0)
        with pytest.raises(ValueError, match=r"lambert_index=3 but expected in \[0, 3\)"):
            rf.fix_gauge(c, beta, lambert_index=3)
        with pytest.raises(ValueError, match=r"valid.shape=\(3,\), dtype=bool but expected"):
            rf.fix_gauge(c, beta, valid=np.ones(3, bool))


# --------------------------------------------------------------------------------------------
# The material step end to end
# --------------------------------------------------------------------------------------------


class TestAlternation:
    def test_residual_falls_monotonically_from_the_hsv_init(self):
        rng = np.random.default_rng(18)
        n_v, n_b = 600, 3
        c_true = np.zeros((3, n_b, 3))
        c_true[:, 0] = RGB_PRIMARIES  # diffuse red, green, blue
        c_true[:, 1] = rng.uniform(0.05, 0.3, (3, 1))
        c_true[:, 2] = rng.uniform(0.0, 0.2, (3, 1))
        beta_true = np.zeros((n_v, 3))
        group = np.repeat([0, 1, 2], n_v // 3)
        beta_true[np.arange(n_v), group] = rng.uniform(0.5, 1.5, n_v)
        mixed = rng.random(n_v) < 0.2
        beta_true[mixed, (group[mixed] + 1) % 3] = rng.uniform(0.1, 0.5, mixed.sum())
        vertex, a, weights = sample_rows(rng, n_v, 30, n_b)
        y = rf.predict(a, vertex, rf.vertex_weights(beta_true, c_true))

        colours, valid = rf.vertex_mean_colours(vertex, y, weights, n_v)
        labels, _, median = rf.hsv_kmeans_init(colours, valid, 3, seed=0)
        c, beta = rf.initial_materials(labels, median, basis_size=n_b)
        residual = [rf.data_term(a, y, weights, vertex, rf.vertex_weights(beta, c))]
        for _ in range(20):
            blend = rf.solve_blending(a, y, weights, vertex, c, n_v, l1=0.0, beta0=beta)
            beta = blend.beta
            c, kkt = rf.solve_materials(a, y, weights, vertex, beta)
            assert blend.kkt.max() < 1e-8 and kkt.max() < 1e-8
            c, beta, light_scale = rf.fix_gauge(c, beta, valid=blend.valid)
            a = a / light_scale  # the lighting takes the inverse factor
            c, beta = rf.renormalise(c, beta)
            residual.append(rf.data_term(a, y, weights, vertex, rf.vertex_weights(beta, c)))
        r = np.array(residual)
        print("\nalternation residual:", " ".join(f"{v:.3g}" for v in r))
        assert np.all(r[1:] <= r[:-1] * (1 + 1e-12))
        assert r[-1] < 1e-6 * r[0]


@pytest.mark.slow
class TestBlendingBenchmark:
    """Timings of B1 at the size of ALGORITHMS.md 7.4 (printed; the check is the KKT)."""

    def test_1e5_vertices_m6_60_rows(self):
        rng = np.random.default_rng(19)
        n_v, n_m, n_b, rows_each = 100_000, 6, 3, 60
        c = rng.uniform(0.05, 1.0, (n_m, n_b, 3))
        beta = np.zeros((n_v, n_m))
        for _ in range(3):
            pick = rng.integers(0, n_m, n_v)
            beta[np.arange(n_v), pick] = rng.uniform(0.2, 1.5, n_v)
        vertex = rng.permutation(np.repeat(np.arange(n_v), rows_each))
        a = rng.random((vertex.size, n_b, 3), dtype=np.float32)
        weights = rng.random((vertex.size, 3), dtype=np.float32) + np.float32(0.5)
        y = rf.predict(a, vertex, rf.vertex_weights(beta, c))
        y += 0.01 * rng.standard_normal(y.shape)

        t0 = time.perf_counter()
        res = rf.solve_blending(a, y, weights, vertex, c, n_v, l1=1e-3)
        total = time.perf_counter() - t0
        assert res.valid.all() and res.kkt.max() < 1e-8
        lines = [
            f"solve_blending (active set): {total:.2f} s = Gram {res.seconds['gram']:.2f} s + "
            f"solve {res.seconds['solve']:.2f} s ({res.iterations} iterations), "
            f"KKT max {res.kkt.max():.1e}"
        ]
        # The other solvers on the first quarter of the vertices (cost is linear in V).
        part = vertex < n_v // 4
        gram, h, _ = rf.blending_gram(a[part], y[part], weights[part], vertex[part], c, n_v // 4)
        h -= res.l1_absolute
        for method, cap in (("active_set", None), ("enumerate", None), ("coordinate", 200)):
            t0 = time.perf_counter()
            _, kkt, it = rf.nnls_gram(gram, h, method=method, max_iter=cap)
            lines.append(
                f"nnls_gram {method} on 1/4: {time.perf_counter() - t0:.2f} s, {it} "
                f"iterations, KKT max {kkt.max():.1e} median {np.median(kkt):.1e}"
            )
        print("\n1e5 vertices x M=6 x B=3 x 60 rows:\n  " + "\n  ".join(lines))
