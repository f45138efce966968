"""Tests for relight.sphere: octahedral, hemi-octahedral and lat-long maps, local frames."""

from __future__ import annotations

import math

import numpy as np
import pytest

from relight import sphere

FOUR_PI = 4.0 * math.pi
TWO_PI = 2.0 * math.pi
THREE_SQRT3 = 3.0 * math.sqrt(3.0)
ROUND_TRIP_TOL = {np.float32: 1e-6, np.float64: 1e-14}


def random_unit(rng: np.random.Generator, k: int) -> np.ndarray:
    v = rng.normal(size=(k, 3))
    return v / np.linalg.norm(v, axis=1, keepdims=True)


def special_directions() -> np.ndarray:
    """Axes, the equator, points on the x = 0 / y = 0 meridians, and signed zeros."""
    r = 1.0 / math.sqrt(2.0)
    axes = np.concatenate([np.eye(3), -np.eye(3)])
    phi = np.linspace(0.0, TWO_PI, 37)
    equator = np.stack([np.cos(phi), np.sin(phi), np.zeros_like(phi)], axis=1)
    zeros = [
        (0.0, -0.0, -1.0),
        (-0.0, 0.0, -1.0),
        (-0.0, -0.0, -1.0),
        (0.0, -0.0, 1.0),
        (1.0, -0.0, -0.0),
        (-0.0, 1.0, -0.0),
        (r, 0.0, -r),
        (r, -0.0, -r),
        (-r, 0.0, -r),
        (0.0, r, -r),
        (-0.0, -r, -r),
        (0.0, -r, r),
        (r, r, -0.0),
    ]
    return np.concatenate([axes, equator, np.array(zeros)])


def upper(dirs: np.ndarray) -> np.ndarray:
    out = dirs.copy()
    out[:, 2] = np.abs(out[:, 2])
    return out


def texel_grid(n: int) -> tuple[np.ndarray, np.ndarray]:
    """(i, j) index arrays in the m[j, i] layout."""
    return np.meshgrid(np.arange(n), np.arange(n), indexing="xy")


def angle(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Angle between unit vectors, accurate for small angles."""
    return 2.0 * np.arcsin(np.clip(0.5 * np.linalg.norm(a - b, axis=-1), 0.0, 1.0))


def jacobian_quadrature(n: int, sub: int, hemi: bool) -> np.ndarray:
    """Texel solid angles by the midpoint rule on a (sub x sub) grid per texel."""
    fine = n * sub
    c = -1.0 + (2.0 * np.arange(fine) + 1.0) / fine
    s, t = np.meshgrid(c, c, indexing="xy")
    if hemi:
        px, py = 0.5 * (s + t), 0.5 * (s - t)
        q = np.stack([px, py, 1.0 - np.abs(px) - np.abs(py)], axis=-1)
        jac = 0.5 / np.linalg.norm(q, axis=-1) ** 3
    else:
        z = 1.0 - np.abs(s) - np.abs(t)
        low = z < 0
        x = np.where(low, (1.0 - np.abs(t)) * np.where(s >= 0, 1.0, -1.0), s)
        y = np.where(low, (1.0 - np.abs(s)) * np.where(t >= 0, 1.0, -1.0), t)
        jac = 1.0 / np.linalg.norm(np.stack([x, y, z], axis=-1), axis=-1) ** 3
    return (jac * (2.0 / fine) ** 2).reshape(n, sub, n, sub).sum(axis=(1, 3))


def smooth_field(dirs: np.ndarray) -> np.ndarray:
    """A smooth RGB field: low-order polynomials in (x, y, z)."""
    x, y, z = dirs[..., 0], dirs[..., 1], dirs[..., 2]
    return np.stack(
        [
            1.0 + 0.5 * x + 0.3 * y + 0.2 * z + 0.4 * x * y + 0.25 * z * z - 0.3 * x * z,
            2.0 - 0.4 * x * x + 0.1 * y * z,
            1.0 + 0.2 * x * y * z + 0.3 * y,
        ],
        axis=-1,
    )


SIZE_FUNCTIONS = [
    sphere.texel_centres_st,
    sphere.oct_texel_directions,
    sphere.hemioct_texel_directions,
    sphere.oct_solid_angles,
    sphere.hemioct_solid_angles,
]


class TestMapSize:
    @pytest.mark.parametrize("func", SIZE_FUNCTIONS)
    @pytest.mark.parametrize("n", [0, -2, 3, 7, 2.0, True, "8", None])
    def test_rejects_bad_n(self, func, n) -> None:
        with pytest.raises(ValueError, match="expected a positive even integer"):
            func(n)

    @pytest.mark.parametrize("func", SIZE_FUNCTIONS)
    def test_accepts_numpy_integer(self, func) -> None:
        assert func(np.int64(4)).shape[:2] == (4, 4)


class TestOctEncodeDecode:
    @pytest.mark.parametrize("dtype", [np.float32, np.float64])
    def test_round_trip(self, dtype) -> None:
        rng = np.random.default_rng(0)
        dirs = np.concatenate([random_unit(rng, 5000), special_directions()]).astype(dtype)
        st = sphere.oct_encode(dirs)
        back = sphere.oct_decode(st)
        assert st.dtype == dtype and back.dtype == dtype
        np.testing.assert_allclose(back, dirs, rtol=0, atol=ROUND_TRIP_TOL[dtype])

    def test_round_trip_from_square(self) -> None:
        rng = np.random.default_rng(0)
        st = rng.uniform(-1.0, 1.0, size=(5000, 2))
        np.testing.assert_allclose(sphere.oct_encode(sphere.oct_decode(st)), st, atol=1e-14)

    def test_range_and_shapes(self) -> None:
        rng = np.random.default_rng(0)
        dirs = rng.normal(size=(4, 5, 3))
        st = sphere.oct_encode(dirs)
        assert st.shape == (4, 5, 2)
        assert np.all(np.abs(st) <= 1.0)
        assert sphere.oct_decode(st).shape == (4, 5, 3)
        assert sphere.oct_encode([0.0, 0.0, 1.0]).shape == (2,)

    def test_known_values(self) -> None:
        dirs = [[0, 0, 1], [1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, -1], [1, 1, 1]]
        expected = [[0, 0], [1, 0], [-1, 0], [0, 1], [0, -1], [1, 1], [1 / 3, 1 / 3]]
        np.testing.assert_allclose(sphere.oct_encode(dirs), expected, atol=1e-16)
        # Lower half: (1, 1, -1) / 3 lands on the fold of the first quadrant's corner triangle.
        np.testing.assert_allclose(sphere.oct_encode([1, 1, -1]), [2 / 3, 2 / 3], atol=1e-16)

    def test_sign_plus_never_zero(self) -> None:
        # -Z with signed zeros must go to the corner (1, 1), never to (0, 0) or an edge midpoint.
        st = sphere.oct_encode([[0.0, 0.0, -1.0], [-0.0, -0.0, -1.0]])
        np.testing.assert_array_equal(st, [[1.0, 1.0], [1.0, 1.0]])

    def test_scale_invariant(self) -> None:
        rng = np.random.default_rng(0)
        dirs = rng.normal(size=(100, 3))
        scale = rng.uniform(1e-3, 1e3, size=(100, 1))
        np.testing.assert_allclose(
            sphere.oct_encode(dirs * scale), sphere.oct_encode(dirs), atol=1e-15
        )

    def test_border_is_glued(self) -> None:
        t = np.linspace(0.0, 1.0, 11)
        one = np.ones_like(t)
        for edge in ([one, t], [-one, t], [t, one], [t, -one]):
            a = sphere.oct_decode(np.stack(edge, axis=-1))
            flipped = [edge[0], -edge[1]] if np.all(np.abs(edge[0]) == 1) else [-edge[0], edge[1]]
            b = sphere.oct_decode(np.stack(flipped, axis=-1))
            np.testing.assert_allclose(a, b, atol=1e-15)
        corners = sphere.oct_decode([[1, 1], [1, -1], [-1, 1], [-1, -1]])
        np.testing.assert_allclose(corners, np.tile([0.0, 0.0, -1.0], (4, 1)), atol=1e-16)

    def test_decode_is_unit(self) -> None:
        rng = np.random.default_rng(0)
        w = sphere.oct_decode(rng.uniform(-1.0, 1.0, size=(1000, 2)))
        np.testing.assert_allclose(np.linalg.norm(w, axis=-1), 1.0, atol=1e-15)

    def test_degenerate_gives_nan(self) -> None:
        st = sphere.oct_encode([[0, 0, 0], [np.nan, 0, 1], [np.inf, 0, 0], [1e308, 1e308, 0]])
        assert np.all(np.isnan(st))
        w = sphere.oct_decode([[1.5, 0.0], [0.0, -1.01], [np.nan, 0.0]])
        assert np.all(np.isnan(w))

    def test_bad_shapes(self) -> None:
        with pytest.raises(ValueError, match=r"dirs.shape=\(4, 2\) but expected \(\.\.\., 3\)"):
            sphere.oct_encode(np.zeros((4, 2)))
        with pytest.raises(ValueError, match=r"st.shape=\(4, 3\) but expected \(\.\.\., 2\)"):
            sphere.oct_decode(np.zeros((4, 3)))
        with pytest.raises(ValueError, match="expected"):
            sphere.oct_encode(1.0)


class TestHemioctEncodeDecode:
    @pytest.mark.parametrize("dtype", [np.float32, np.float64])
    def test_round_trip(self, dtype) -> None:
        rng = np.random.default_rng(0)
        dirs = upper(np.concatenate([random_unit(rng, 5000), special_directions()]))
        dirs = dirs.astype(dtype)
        st = sphere.hemioct_encode(dirs)
        back = sphere.hemioct_decode(st)
        assert st.dtype == dtype and back.dtype == dtype
        np.testing.assert_allclose(back, dirs, rtol=0, atol=ROUND_TRIP_TOL[dtype])

    def test_round_trip_from_square(self) -> None:
        rng = np.random.default_rng(0)
        st = rng.uniform(-1.0, 1.0, size=(5000, 2))
        np.testing.assert_allclose(sphere.hemioct_encode(sphere.hemioct_decode(st)), st, atol=1e-14)

    def test_known_values(self) -> None:
        dirs = [[0, 0, 1], [1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [1, 1, 0]]
        expected = [[0, 0], [1, 1], [-1, -1], [1, -1], [-1, 1], [1, 0]]
        np.testing.assert_allclose(sphere.hemioct_encode(dirs), expected, atol=1e-16)

    def test_lower_hemisphere_is_nan(self) -> None:
        st = sphere.hemioct_encode([[0.3, 0.2, -0.1], [0.0, 0.0, -1.0], [1.0, 0.0, -0.0]])
        assert np.all(np.isnan(st[:2]))
        np.testing.assert_array_equal(st[2], [1.0, 1.0])  # z = -0.0 is on the horizon

    def test_decode_outside_is_nan_and_inside_is_upper(self) -> None:
        rng = np.random.default_rng(0)
        w = sphere.hemioct_decode(rng.uniform(-1.0, 1.0, size=(1000, 2)))
        assert np.all(w[:, 2] >= 0)
        np.testing.assert_allclose(np.linalg.norm(w, axis=-1), 1.0, atol=1e-15)
        assert np.all(np.isnan(sphere.hemioct_decode([[1.2, 0.0], [0.0, -1.5]])))

    def test_border_is_horizon(self) -> None:
        t = np.linspace(-1.0, 1.0, 21)
        one = np.ones_like(t)
        border = np.concatenate([np.stack(e, axis=-1) for e in ([one, t], [-one, t], [t, one])])
        np.testing.assert_allclose(sphere.hemioct_decode(border)[:, 2], 0.0, atol=1e-16)

    def test_bad_shapes(self) -> None:
        with pytest.raises(ValueError, match=r"dirs.shape=\(2,\) but expected \(\.\.\., 3\)"):
            sphere.hemioct_encode([0.0, 1.0])
        with pytest.raises(ValueError, match=r"st.shape=\(2, 1\) but expected \(\.\.\., 2\)"):
            sphere.hemioct_decode(np.zeros((2, 1)))


class TestTexelIndexing:
    @pytest.mark.parametrize("n", [2, 8, 32])
    def test_centres_layout(self, n) -> None:
        st = sphere.texel_centres_st(n)
        assert st.shape == (n, n, 2) and st.dtype == np.float64
        c = -1.0 + (2.0 * np.arange(n) + 1.0) / n
        np.testing.assert_array_equal(st[0, :, 0], c)  # columns index s
        np.testing.assert_array_equal(st[:, 0, 1], c)  # rows index t
        np.testing.assert_array_equal(st[:, 3 % n, 0], c[3 % n])

    @pytest.mark.parametrize("n", [2, 8, 32])
    def test_centres_map_to_their_texel(self, n) -> None:
        i, j = sphere.st_to_texel(sphere.texel_centres_st(n), n)
        ii, jj = texel_grid(n)
        np.testing.assert_array_equal(i, ii)
        np.testing.assert_array_equal(j, jj)
        assert i.dtype == np.intp

    def test_edges_and_clipping(self) -> None:
        i, j = sphere.st_to_texel([[-1.0, 1.0], [1.0, -1.0], [0.0, -0.0], [-0.25, 0.2499]], 4)
        np.testing.assert_array_equal(i, [0, 3, 2, 1])
        np.testing.assert_array_equal(j, [3, 0, 2, 2])

    def test_errors(self) -> None:
        with pytest.raises(ValueError, match="non-finite"):
            sphere.st_to_texel([[np.nan, 0.0]], 4)
        with pytest.raises(ValueError, match="n=5 but expected a positive even integer"):
            sphere.st_to_texel([[0.0, 0.0]], 5)


class TestTexelDirections:
    @pytest.mark.parametrize("n", [2, 8, 16])
    def test_unit_and_consistent_with_decode(self, n) -> None:
        d = sphere.oct_texel_directions(n)
        assert d.shape == (n, n, 3) and d.dtype == np.float64
        np.testing.assert_allclose(np.linalg.norm(d, axis=-1), 1.0, atol=1e-15)
        np.testing.assert_array_equal(d, sphere.oct_decode(sphere.texel_centres_st(n)))
        h = sphere.hemioct_texel_directions(n)
        assert h.shape == (n, n, 3)
        assert np.all(h[..., 2] > 0)

    def test_symmetries_permute_texels(self) -> None:
        n = 16
        d = sphere.oct_texel_directions(n)
        # Mirrors x -> -x (i -> n - 1 - i) and y -> -y (j -> n - 1 - j).
        np.testing.assert_allclose(d[:, ::-1], d * [-1, 1, 1], atol=1e-15)
        np.testing.assert_allclose(d[::-1, :], d * [1, -1, 1], atol=1e-15)
        # Rotation by 90 degrees about z takes texel (i, j) to (n - 1 - j, i).
        rotated = np.stack([-d[..., 1], d[..., 0], d[..., 2]], axis=-1)
        ii, jj = texel_grid(n)
        np.testing.assert_allclose(rotated, d[ii, n - 1 - jj], atol=1e-15)
        # Mirror z -> -z lands exactly on texel centres.
        mirrored = d * [1, 1, -1]
        i, j = sphere.st_to_texel(sphere.oct_encode(mirrored), n)
        np.testing.assert_allclose(d[j, i], mirrored, atol=1e-15)


class TestSolidAngles:
    @pytest.mark.parametrize("n", [8, 16, 32, 64, 128])
    def test_sums(self, n) -> None:
        oct_sa = sphere.oct_solid_angles(n)
        hemi_sa = sphere.hemioct_solid_angles(n)
        assert oct_sa.shape == (n, n) and hemi_sa.shape == (n, n)
        assert np.all(oct_sa > 0) and np.all(hemi_sa > 0)
        assert abs(oct_sa.sum() / FOUR_PI - 1.0) < 1e-12
        assert abs(hemi_sa.sum() / TWO_PI - 1.0) < 1e-12

    @pytest.mark.parametrize("hemi", [False, True])
    def test_against_jacobian_quadrature(self, hemi) -> None:
        n = 8
        exact = sphere.hemioct_solid_angles(n) if hemi else sphere.oct_solid_angles(n)
        # Richardson extrapolation of the 32- and 64-sub-sample midpoint rules of
        # d omega = ds dt / ||q||^3 (halved for the hemi map): accurate to about 4e-9.
        ref = (4.0 * jacobian_quadrature(n, 64, hemi) - jacobian_quadrature(n, 32, hemi)) / 3.0
        np.testing.assert_allclose(exact, ref, rtol=1e-7)
        # The one-point midpoint rule is far off on the fold lines, so the check can fail.
        midpoint = jacobian_quadrature(n, 1, hemi)
        assert np.max(np.abs(midpoint / exact - 1.0)) > 0.1

    @pytest.mark.parametrize("func", [sphere.oct_solid_angles, sphere.hemioct_solid_angles])
    def test_ratio_tends_to_three_sqrt_three(self, func) -> None:
        # The smallest texel (at an axis, where the Jacobian is 1 with a kink) exceeds (2/n)^2
        # by a term of order 1/n, so the ratio approaches 3 sqrt(3) at first order.
        deficit = {n: 1.0 - (sa := func(n)).max() / sa.min() / THREE_SQRT3 for n in (128, 256)}
        assert 0.0 < deficit[128] < 0.035
        assert 0.0 < deficit[256] < 0.02
        assert 1.8 < deficit[128] / deficit[256] < 2.2

    def test_oct_symmetries(self) -> None:
        n = 16
        sa = sphere.oct_solid_angles(n)
        np.testing.assert_allclose(sa[:, ::-1], sa, rtol=1e-13)
        np.testing.assert_allclose(sa[::-1, :], sa, rtol=1e-13)
        np.testing.assert_allclose(sa.T, sa, rtol=1e-13)
        d = sphere.oct_texel_directions(n)
        i, j = sphere.st_to_texel(sphere.oct_encode(d * [1, 1, -1]), n)
        np.testing.assert_allclose(sa[j, i], sa, rtol=1e-13)

    def test_hemi_symmetries(self) -> None:
        sa = sphere.hemioct_solid_angles(16)
        for other in (sa[:, ::-1], sa[::-1, :], sa.T, np.rot90(sa)):
            np.testing.assert_allclose(other, sa, rtol=1e-13)


class TestSupersample:
    @pytest.mark.parametrize(
        ("func", "coarse_dirs", "coarse_sa", "encode"),
        [
            (
                sphere.oct_supersample,
                sphere.oct_texel_directions,
                sphere.oct_solid_angles,
                sphere.oct_encode,
            ),
            (
                sphere.hemioct_supersample,
                sphere.hemioct_texel_directions,
                sphere.hemioct_solid_angles,
                sphere.hemioct_encode,
            ),
        ],
    )
    def test_supersample(self, func, coarse_dirs, coarse_sa, encode) -> None:
        n, ss = 8, 3
        dirs, weights = func(n, ss)
        assert dirs.shape == (n, n, ss * ss, 3) and weights.shape == (n, n, ss * ss)
        np.testing.assert_allclose(weights.sum(axis=-1), coarse_sa(n), rtol=1e-13)
        # Every sub-sample lies in its own texel.
        i, j = sphere.st_to_texel(encode(dirs), n)
        ii, jj = texel_grid(n)
        np.testing.assert_array_equal(i, np.broadcast_to(ii[..., None], i.shape))
        np.testing.assert_array_equal(j, np.broadcast_to(jj[..., None], j.shape))
        # Sub-sample b * ss + a of texel (i, j) is texel (i ss + a, j ss + b) of the fine map.
        fine = coarse_dirs(n * ss)
        a, b = 2, 1
        np.testing.assert_array_equal(dirs[5, 4, b * ss + a], fine[5 * ss + b, 4 * ss + a])
        # ss = 1 is the plain map.
        d1, w1 = func(n, 1)
        np.testing.assert_array_equal(d1[:, :, 0], coarse_dirs(n))
        np.testing.assert_array_equal(w1[:, :, 0], coarse_sa(n))

    @pytest.mark.parametrize("ss", [0, -1, 1.5])
    def test_bad_ss(self, ss) -> None:
        with pytest.raises(ValueError, match="expected a positive integer"):
            sphere.oct_supersample(8, ss)
        with pytest.raises(ValueError, match="expected a positive integer"):
            sphere.hemioct_supersample(8, ss)

    def test_bad_n(self) -> None:
        with pytest.raises(ValueError, match="positive even integer"):
            sphere.oct_supersample(3, 2)


class TestOctWrapIndex:
    def test_in_range_unchanged(self) -> None:
        ii, jj = texel_grid(8)
        i, j = sphere.oct_wrap_index(ii, jj, 8)
        np.testing.assert_array_equal(i, ii)
        np.testing.assert_array_equal(j, jj)

    def test_rule(self) -> None:
        n = 8
        cases = {
            (n, 2): (n - 1, n - 3),
            (-1, 2): (0, n - 3),
            (3, n): (n - 4, n - 1),
            (3, -1): (n - 4, 0),
            (n, n): (0, 0),
            (-1, -1): (n - 1, n - 1),
            (n, -1): (0, n - 1),
            (-1, n): (n - 1, 0),
            (n + 1, 0): (n - 2, n - 1),
        }
        src = np.array(list(cases))
        i, j = sphere.oct_wrap_index(src[:, 0], src[:, 1], n)
        np.testing.assert_array_equal(np.stack([i, j], axis=1), np.array(list(cases.values())))

    def test_matches_continuous_rule(self) -> None:
        # Neighbours across an edge are the texels holding the continuously wrapped centres.
        n = 16
        c = -1.0 + (2.0 * np.arange(n) + 1.0) / n
        k = np.arange(n)
        i, j = sphere.oct_wrap_index(np.full(n, n), k, n)  # right of s = 1
        np.testing.assert_array_equal(
            np.stack(sphere.st_to_texel(np.stack([np.full(n, 2.0 - (1.0 + 1.0 / n)), -c], -1), n)),
            np.stack([i, j]),
        )
        i, j = sphere.oct_wrap_index(k, np.full(n, -1), n)  # below t = -1
        np.testing.assert_array_equal(
            np.stack(sphere.st_to_texel(np.stack([-c, np.full(n, -2.0 + (1.0 + 1.0 / n))], -1), n)),
            np.stack([i, j]),
        )

    def test_border_steps_are_small(self) -> None:
        n = 32
        d = sphere.oct_texel_directions(n)
        interior = max(angle(d[:, 1:], d[:, :-1]).max(), angle(d[1:], d[:-1]).max())
        k = np.arange(n)
        src_i = np.concatenate([np.full(n, n - 1), np.zeros(n, int), k, k])
        src_j = np.concatenate([k, k, np.full(n, n - 1), np.zeros(n, int)])
        nb_i = np.concatenate([np.full(n, n), np.full(n, -1), k, k])
        nb_j = np.concatenate([k, k, np.full(n, n), np.full(n, -1)])
        wi, wj = sphere.oct_wrap_index(nb_i, nb_j, n)
        steps = angle(d[src_j, src_i], d[wj, wi])
        assert np.all(steps > 0)  # a real neighbour, not the texel itself
        assert steps.max() <= interior
        # ALGORITHMS.md 1.2: about 5.2 degrees across the border, 8.7 inside, at n = 32.
        assert math.degrees(steps.max()) == pytest.approx(5.2, abs=0.1)
        assert math.degrees(interior) == pytest.approx(8.7, abs=0.1)
        # The wrapped neighbour is among the four nearest other texel centres.
        dots = np.einsum("kc,jic->kji", d[src_j, src_i], d).reshape(len(src_i), -1)
        rank = (dots > np.einsum("kc,kc->k", d[src_j, src_i], d[wj, wi])[:, None]).sum(axis=1)
        assert np.all(rank <= 4)  # rank 0 is the texel itself

    def test_symmetric(self) -> None:
        n = 8
        k = np.arange(n)
        i, j = sphere.oct_wrap_index(np.full(n, n), k, n)  # right neighbours of column n - 1
        back_i, back_j = sphere.oct_wrap_index(i + 1, j, n)
        np.testing.assert_array_equal(back_i, np.full(n, n - 1))
        np.testing.assert_array_equal(back_j, k)

    def test_errors(self) -> None:
        with pytest.raises(ValueError, match=r"outside \[-8, 16\)"):
            sphere.oct_wrap_index(16, 0, 8)
        with pytest.raises(ValueError, match="expected integer indices"):
            sphere.oct_wrap_index(1.0, 0, 8)
        with pytest.raises(ValueError, match="positive even integer"):
            sphere.oct_wrap_index(0, 0, 7)


class TestOctBilinear:
    def test_reproduces_texel_values(self) -> None:
        rng = np.random.default_rng(0)
        n = 16
        m = rng.uniform(size=(n, n, 3))
        np.testing.assert_allclose(
            sphere.oct_bilinear(m, sphere.oct_texel_directions(n)), m, atol=1e-12
        )

    def test_constant(self) -> None:
        rng = np.random.default_rng(0)
        dirs = np.concatenate([random_unit(rng, 2000), special_directions()])
        np.testing.assert_allclose(sphere.oct_bilinear(np.full((8, 8), 2.5), dirs), 2.5)

    def test_continuous_across_border(self) -> None:
        rng = np.random.default_rng(0)
        m = rng.uniform(size=(16, 16))
        eps = 1e-9
        a = rng.uniform(0.05, 1.5, size=50)
        # Points on the four lower meridians (the square's edges) and at -Z (the corners),
        # nudged to either side of the seam.
        seams = [
            (np.cos(a), 0 * a, -np.sin(a), [0, 1, 0]),
            (-np.cos(a), 0 * a, -np.sin(a), [0, 1, 0]),
            (0 * a, np.cos(a), -np.sin(a), [1, 0, 0]),
            (0 * a, -np.cos(a), -np.sin(a), [1, 0, 0]),
        ]
        for x, y, z, nudge in seams:
            d = np.stack([x, y, z], axis=-1)
            plus = sphere.oct_bilinear(m, d + eps * np.array(nudge))
            minus = sphere.oct_bilinear(m, d - eps * np.array(nudge))
            np.testing.assert_allclose(plus, minus, atol=1e-6)
        pole = np.array([[eps, eps, -1], [-eps, eps, -1], [eps, -eps, -1], [-eps, -eps, -1]])
        vals = sphere.oct_bilinear(m, pole)
        np.testing.assert_allclose(vals, vals[0], atol=1e-6)
        corners = m[[0, 0, -1, -1], [0, -1, 0, -1]]
        assert vals[0] == pytest.approx(corners.mean(), abs=1e-6)

    def test_shapes(self) -> None:
        rng = np.random.default_rng(0)
        dirs = rng.normal(size=(5, 7, 3))
        assert sphere.oct_bilinear(np.ones((8, 8)), dirs).shape == (5, 7)
        assert sphere.oct_bilinear(np.ones((8, 8, 3)), dirs).shape == (5, 7, 3)
        assert sphere.oct_bilinear(np.ones((8, 8, 3)), [0.0, 0.0, 1.0]).shape == (3,)

    def test_errors(self) -> None:
        with pytest.raises(ValueError, match=r"map_.shape=\(8, 4\) but expected \(n, n\)"):
            sphere.oct_bilinear(np.ones((8, 4)), [[0.0, 0.0, 1.0]])
        with pytest.raises(ValueError, match="positive even integer"):
            sphere.oct_bilinear(np.ones((5, 5)), [[0.0, 0.0, 1.0]])
        with pytest.raises(ValueError, match="zero-length or non-finite"):
            sphere.oct_bilinear(np.ones((8, 8)), [[0.0, 0.0, 0.0]])
        with pytest.raises(ValueError, match="expected"):
            sphere.oct_bilinear(np.ones((8, 8)), [[0.0, 1.0]])


class TestLatlong:
    def test_directions(self) -> None:
        d = sphere.latlong_directions(8, 16)
        assert d.shape == (8, 16, 3) and d.dtype == np.float64
        np.testing.assert_allclose(np.linalg.norm(d, axis=-1), 1.0, atol=1e-15)
        assert np.all(d[0, :, 2] > 0.9) and np.all(d[-1, :, 2] < -0.9)  # row 0 is +Z
        assert np.all(np.diff(d[:, 0, 2]) < 0)

    def test_round_trip(self) -> None:
        h, w = 32, 64
        u, v = sphere.direction_to_latlong(sphere.latlong_directions(h, w), h, w)
        rows, cols = np.mgrid[0:h, 0:w]
        np.testing.assert_allclose(u, cols + 0.5, atol=1e-12)
        np.testing.assert_allclose(v, rows + 0.5, atol=1e-12)

    def test_known_directions(self) -> None:
        h, w = 16, 32
        dirs = [[1, 0, 0], [0, 1, 0], [-1, 0, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1], [2, 0, 2]]
        u, v = sphere.direction_to_latlong(dirs, h, w)
        np.testing.assert_allclose(u[:4], [0, w / 4, w / 2, 3 * w / 4], atol=1e-12)
        np.testing.assert_allclose(v, [h / 2] * 4 + [0, h, h / 4], atol=1e-12)
        # Just below the seam: u stays in [0, w).
        u, _ = sphere.direction_to_latlong([[1.0, -1e-300, 0.0], [1.0, -1e-17, 0.0]], h, w)
        assert np.all((u >= 0) & (u < w))

    def test_degenerate_gives_nan(self) -> None:
        u, v = sphere.direction_to_latlong([[0.0, 0.0, 0.0], [np.nan, 1.0, 0.0]], 4, 8)
        assert np.all(np.isnan(u)) and np.all(np.isnan(v))

    def test_solid_angles(self) -> None:
        for h in (1, 7, 64, 256):
            sa = sphere.latlong_solid_angles(h, 2 * h)
            assert sa.shape == (h, 2 * h)
            assert abs(sa.sum() / FOUR_PI - 1.0) < 1e-13
        sa = sphere.latlong_solid_angles(8, 16)
        theta = np.pi * np.arange(9) / 8
        np.testing.assert_allclose(sa[:, 3], TWO_PI / 16 * -np.diff(np.cos(theta)), rtol=1e-13)

    @pytest.mark.parametrize(
        "func",
        [
            sphere.latlong_directions,
            sphere.latlong_solid_angles,
            lambda h, w: sphere.direction_to_latlong([0.0, 0.0, 1.0], h, w),
            lambda h, w: sphere.oct_to_latlong(np.ones((4, 4)), h, w),
        ],
    )
    def test_rejects_wrong_aspect(self, func) -> None:
        with pytest.raises(ValueError, match=r"h=8, w=8 but expected w == 2 \* h"):
            func(8, 8)
        with pytest.raises(ValueError, match="h=0 but expected a positive integer"):
            func(0, 0)


class TestLatlongBilinear:
    def test_reproduces_pixel_values(self) -> None:
        rng = np.random.default_rng(0)
        img = rng.uniform(size=(8, 16, 3))
        np.testing.assert_allclose(
            sphere.latlong_bilinear(img, sphere.latlong_directions(8, 16)), img, atol=1e-12
        )

    def test_wraps_in_u(self) -> None:
        rng = np.random.default_rng(0)
        img = rng.uniform(size=(8, 16))
        z = np.linspace(-0.9, 0.9, 9)
        r = np.sqrt(1 - z**2)
        eps = 1e-10
        plus = sphere.latlong_bilinear(img, np.stack([r, r * eps, z], axis=-1))
        minus = sphere.latlong_bilinear(img, np.stack([r, -r * eps, z], axis=-1))
        np.testing.assert_allclose(plus, minus, atol=1e-8)
        # On the seam the value is the mean of the first and last columns (rows interpolated).
        _, v = sphere.direction_to_latlong(np.stack([r, 0 * r, z], axis=-1), 8, 16)
        rows = np.arange(8)
        seam = 0.5 * (img[:, 0] + img[:, -1])
        np.testing.assert_allclose(plus, np.interp(v - 0.5, rows, seam), atol=1e-8)

    def test_clamps_in_v(self) -> None:
        rng = np.random.default_rng(0)
        img = rng.uniform(size=(8, 16))
        # Within half a pixel of the poles only the first / last row is used.
        d = sphere.latlong_directions(64, 128)
        vals = sphere.latlong_bilinear(img, d[[0, -1]])
        u = (np.arange(128) + 0.5) / 8.0 - 0.5
        cols = np.arange(17)
        for row, got in ((img[0], vals[0]), (img[-1], vals[1])):
            np.testing.assert_allclose(got, np.interp(u % 16, cols, np.append(row, row[0])))

    def test_constant_and_shapes(self) -> None:
        rng = np.random.default_rng(0)
        dirs = rng.normal(size=(3, 4, 3))
        assert sphere.latlong_bilinear(np.full((4, 8), 2.0), dirs).shape == (3, 4)
        vals = sphere.latlong_bilinear(np.full((4, 8, 2), 2.0), dirs)
        assert vals.shape == (3, 4, 2)
        np.testing.assert_allclose(vals, 2.0)

    def test_errors(self) -> None:
        with pytest.raises(ValueError, match=r"h=8, w=8 but expected w == 2 \* h"):
            sphere.latlong_bilinear(np.ones((8, 8)), [0.0, 0.0, 1.0])
        with pytest.raises(ValueError, match=r"img.shape=\(8,\) but expected \(H, W\)"):
            sphere.latlong_bilinear(np.ones(8), [0.0, 0.0, 1.0])
        with pytest.raises(ValueError, match="zero-length or non-finite"):
            sphere.latlong_bilinear(np.ones((4, 8)), [[np.inf, 0.0, 1.0]])


class TestLatlongOctConversion:
    def test_constant(self) -> None:
        img = np.ones((16, 32, 3)) * [0.5, 1.0, 2.0]
        m = sphere.latlong_to_oct(img, 8)
        assert m.shape == (8, 8, 3)
        np.testing.assert_allclose(m, np.broadcast_to([0.5, 1.0, 2.0], m.shape), rtol=1e-13)
        back = sphere.oct_to_latlong(m, 16, 32)
        assert back.shape == (16, 32, 3)
        np.testing.assert_allclose(back, img, rtol=1e-13)
        assert sphere.latlong_to_oct(img[..., 0], 8, ss=2).shape == (8, 8)
        assert sphere.oct_to_latlong(m[..., 0], 4, 8, ss=1).shape == (4, 8)

    def test_bright_pixel_at_plus_x(self) -> None:
        h, w, n = 64, 128, 16
        img = np.zeros((h, w))
        u, v = sphere.direction_to_latlong([1.0, 0.0, 0.0], h, w)
        img[int(v), int(u)] = 1.0  # the pixel whose corner (u, v) = (0, h / 2) is +X
        m = sphere.latlong_to_oct(img, n)
        i, j = sphere.st_to_texel(sphere.oct_encode([1.0, 0.0, 0.0]), n)
        assert (int(i), int(j)) == (n - 1, n // 2)
        assert np.unravel_index(np.argmax(m), m.shape) == (j, i)

    def test_bright_top_row_at_plus_z(self) -> None:
        h, w, n = 32, 64, 16
        img = np.zeros((h, w))
        img[0] = 1.0
        m = sphere.latlong_to_oct(img, n)
        c = [n // 2 - 1, n // 2]
        centre = m[np.ix_(c, c)]
        np.testing.assert_allclose(centre, centre[0, 0], rtol=1e-12)
        assert centre[0, 0] == pytest.approx(m.max(), rel=1e-12)
        assert np.count_nonzero(m > 0.5 * m.max()) == 4

    def test_round_trip_error_falls(self) -> None:
        h, w = 64, 128
        img = smooth_field(sphere.latlong_directions(h, w))
        weights = sphere.latlong_solid_angles(h, w)[..., None]
        rms = {}
        for n in (16, 32, 64):
            back = sphere.oct_to_latlong(sphere.latlong_to_oct(img, n), h, w)
            rms[n] = math.sqrt(np.sum(weights * (back - img) ** 2) / (3 * FOUR_PI))
        # Measured: 8.1e-3, 2.4e-3, 7.3e-4 (the map RMS is about 1.4).
        assert rms[64] < 2e-3
        assert rms[16] > rms[32] > rms[64]
        assert rms[16] / rms[64] > 5.0

    def test_texel_means_match_analytic(self) -> None:
        h, w, n = 128, 256, 16
        m = sphere.latlong_to_oct(smooth_field(sphere.latlong_directions(h, w)), n)
        dirs, weights = sphere.oct_supersample(n, 16)
        ref = np.einsum("jik,jikc->jic", weights, smooth_field(dirs)) / weights.sum(-1)[..., None]
        np.testing.assert_allclose(m, ref, atol=2e-3)

    def test_one_bright_pixel_keeps_its_power(self) -> None:
        # A 4 x 4 sub-sampling at n = 32 counted such a source by the sub-texel centres near it:
        # a 128 x 256 probe whose brightest pixel held most of its power came out 11.6 % high.
        h, w, n = 128, 256, 32
        omega_ll = sphere.latlong_solid_angles(h, w)
        omega = sphere.oct_solid_angles(n)
        rng = np.random.default_rng(4)
        for _ in range(6):
            img = np.full((h, w), 0.01)
            r, c = int(rng.integers(8, h - 8)), int(rng.integers(w))
            img[r, c] = 1e4
            power = float(np.sum(img * omega_ll))
            m = sphere.latlong_to_oct(img, n)
            assert float(np.sum(m * omega)) == pytest.approx(power, rel=0.01)

    def test_fine_map_is_averaged_over_blocks_first(self) -> None:
        h, w, n = 1024, 2048, 8
        img = smooth_field(sphere.latlong_directions(h, w))
        rng = np.random.default_rng(5)
        img[rng.integers(h, size=50), rng.integers(w, size=50)] += 500.0
        omega_ll = sphere.latlong_solid_angles(h, w)[..., None]
        m = sphere.latlong_to_oct(img, n)
        power = np.sum(m * sphere.oct_solid_angles(n)[..., None], axis=(0, 1))
        np.testing.assert_allclose(power, np.sum(img * omega_ll, axis=(0, 1)), rtol=0.01)
        # The block means keep the power exactly: 32 x 32 blocks leave 32 = 4 n rows.
        coarse = sphere._latlong_block_mean(img, 32)
        assert coarse.shape == (32, 64, 3)
        np.testing.assert_allclose(
            np.sum(coarse * sphere.latlong_solid_angles(32, 64)[..., None], axis=(0, 1)),
            np.sum(img * omega_ll, axis=(0, 1)),
            rtol=1e-12,
        )
        np.testing.assert_allclose(m, sphere.latlong_to_oct(coarse, n), rtol=1e-12)

    def test_errors(self) -> None:
        with pytest.raises(ValueError, match=r"h=8, w=8 but expected w == 2 \* h"):
            sphere.latlong_to_oct(np.ones((8, 8, 3)), 4)
        with pytest.raises(ValueError, match="positive even integer"):
            sphere.latlong_to_oct(np.ones((4, 8, 3)), 3)
        with pytest.raises(ValueError, match=r"m.shape=\(4, 8\) but expected \(n, n\)"):
            sphere.oct_to_latlong(np.ones((4, 8)), 4, 8)
        with pytest.raises(ValueError, match="ss=0 but expected a positive integer"):
            sphere.oct_to_latlong(np.ones((4, 4)), 4, 8, ss=0)


class TestLocalFrames:
    @staticmethod
    def normals() -> np.ndarray:
        rng = np.random.default_rng(0)
        special = [
            [0, 0, 1],
            [0, 0, -1],
            [0.0, -0.0, -2.0],
            [1, 0, 0],
            [0, -1, 0],
            [1e-9, 0, -1],
            [0, 1e-12, -1],
            [1, 1, 1e-300],
            [3, -4, 0],
        ]
        scale = rng.uniform(1e-6, 1e6, size=(500, 1))
        return np.concatenate([rng.normal(size=(500, 3)) * scale, special])

    def test_orthonormal_right_handed(self) -> None:
        nrm = self.normals()
        frames, valid = sphere.local_frames(nrm)
        assert frames.shape == (len(nrm), 3, 3) and valid.shape == (len(nrm),)
        assert valid.dtype == np.bool_ and np.all(valid)
        eye = np.broadcast_to(np.eye(3), frames.shape)
        np.testing.assert_allclose(frames @ frames.transpose(0, 2, 1), eye, atol=1e-14)
        np.testing.assert_allclose(np.linalg.det(frames), 1.0, atol=1e-14)
        unit = nrm / np.linalg.norm(nrm, axis=1, keepdims=True)
        np.testing.assert_allclose(frames[:, 2], unit, atol=1e-15)

    def test_normal_maps_to_plus_z(self) -> None:
        nrm = self.normals()
        frames, _ = sphere.local_frames(nrm)
        unit = nrm / np.linalg.norm(nrm, axis=1, keepdims=True)
        expected = np.broadcast_to([0.0, 0.0, 1.0], unit.shape)
        np.testing.assert_allclose(sphere.to_local(frames, unit), expected, atol=1e-14)

    def test_invalid_normals(self) -> None:
        nrm = [[0, 0, 0], [np.nan, 0, 1], [np.inf, 0, 0], [1e-13, 0, 0], [0, 2, 0]]
        frames, valid = sphere.local_frames(nrm)
        np.testing.assert_array_equal(valid, [False, False, False, False, True])
        np.testing.assert_array_equal(frames[:4], np.broadcast_to(np.eye(3), (4, 3, 3)))
        assert np.all(np.isfinite(frames))

    def test_to_local_to_world_inverse(self) -> None:
        rng = np.random.default_rng(0)
        frames, _ = sphere.local_frames(rng.normal(size=(200, 3)))
        vecs = rng.normal(size=(200, 3))
        np.testing.assert_allclose(
            sphere.to_world(frames, sphere.to_local(frames, vecs)), vecs, atol=1e-14
        )
        np.testing.assert_allclose(
            sphere.to_local(frames, sphere.to_world(frames, vecs)), vecs, atol=1e-14
        )
        np.testing.assert_allclose(
            sphere.to_local(frames, vecs), np.einsum("kij,kj->ki", frames, vecs)
        )

    def test_errors(self) -> None:
        with pytest.raises(ValueError, match=r"normals.shape=\(4,\) but expected \(n, 3\)"):
            sphere.local_frames(np.ones(4))
        frames, _ = sphere.local_frames(np.ones((3, 3)))
        with pytest.raises(ValueError, match=r"vecs.shape=\(2, 3\) but expected \(3, 3\)"):
            sphere.to_local(frames, np.ones((2, 3)))
        with pytest.raises(ValueError, match=r"frames.shape=\(3, 3\) but expected \(n, 3, 3\)"):
            sphere.to_world(np.eye(3), np.ones((3, 3)))
