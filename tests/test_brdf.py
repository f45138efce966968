"""Tests for relight.brdf: basis lobes, albedos, slices on the (hemi-)octahedral maps, MERL."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from relight import brdf, sphere

MERL_CSV = (
    Path(__file__).resolve().parents[2]
    / "shared"
    / "data"
    / "brdf"
    / "merl_lafortune1_ngan2005.csv"
)
needs_merl = pytest.mark.skipif(not MERL_CSV.is_file(), reason=f"{MERL_CSV} is not available")

ALL_LOBES: list[brdf.Lobe] = [
    brdf.Lambert(),
    brdf.Phong(50.0),
    brdf.Phong(500.0),
    brdf.Lafortune(-0.638, 0.431, 14.1),
    brdf.Lafortune(-0.707, 5e-8, 2.29),
    brdf.Lafortune(-0.316, 0.894, 1.01),
    brdf.CookTorrance(0.15),
]
LOBE_IDS = [lobe.name for lobe in ALL_LOBES]


def view(theta_deg: float, phi_deg: float = 0.0) -> np.ndarray:
    t, p = math.radians(theta_deg), math.radians(phi_deg)
    return np.array([math.sin(t) * math.cos(p), math.sin(t) * math.sin(p), math.cos(t)])


def random_upper(rng: np.random.Generator, k: int, max_theta_deg: float = 89.0) -> np.ndarray:
    """Directions uniform in solid angle above the horizon, up to ``max_theta_deg``."""
    z = rng.uniform(math.cos(math.radians(max_theta_deg)), 1.0, k)
    phi = rng.uniform(0.0, 2.0 * math.pi, k)
    r = np.sqrt(1.0 - z * z)
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1)


def random_unit(rng: np.random.Generator, k: int) -> np.ndarray:
    v = rng.normal(size=(k, 3))
    return v / np.linalg.norm(v, axis=1, keepdims=True)


def quadrature_albedo(lobe: brdf.Lobe, wo: np.ndarray, n: int = 256, ss: int = 2) -> float:
    """Brute-force hemi-octahedral quadrature of ``int f cos`` (a reference, not the code)."""
    d, w = sphere.hemioct_supersample(n, ss)
    return float(np.sum(lobe.eval(d, wo) * d[..., 2] * w))


# --------------------------------------------------------------------------------------------
# Micro-facet terms
# --------------------------------------------------------------------------------------------


class TestBeckmannDistribution:
    @pytest.mark.parametrize("m", [0.05, 0.15, 0.3, 0.6])
    def test_normalised_with_cos_h(self, m: float) -> None:
        d, w = sphere.hemioct_supersample(256, 2)
        total = np.sum(brdf.beckmann_distribution(d[..., 2], m) * d[..., 2] * w)
        assert total == pytest.approx(1.0, abs=1e-3)

    def test_value_by_hand(self) -> None:
        m = 0.2
        theta = 0.1
        expected = math.exp(-(math.tan(theta) ** 2) / m**2) / (
            math.pi * m**2 * math.cos(theta) ** 4
        )
        assert brdf.beckmann_distribution(math.cos(theta), m) == pytest.approx(expected, rel=1e-12)
        assert brdf.beckmann_distribution(1.0, m) == pytest.approx(1.0 / (math.pi * m * m))

    def test_zero_below_horizon_and_dtype(self) -> None:
        c = np.array([-0.5, 0.0, 0.5], dtype=np.float32)
        d = brdf.beckmann_distribution(c, 0.3)
        assert d.dtype == np.float32
        assert d[0] == 0.0 and d[1] == 0.0 and d[2] > 0.0

    @pytest.mark.parametrize("m", [0.0, -0.1, math.nan, math.inf])
    def test_bad_roughness(self, m: float) -> None:
        with pytest.raises(ValueError, match="roughness"):
            brdf.beckmann_distribution(0.5, m)


class TestFresnelDielectric:
    @pytest.mark.parametrize("eta", [1.33, 1.5, 2.4])
    def test_normal_incidence(self, eta: float) -> None:
        assert brdf.fresnel_dielectric(1.0, eta) == pytest.approx(((eta - 1) / (eta + 1)) ** 2)

    def test_grazing_tends_to_one_monotonically(self) -> None:
        c = np.linspace(0.0, 1.0, 201)
        f = brdf.fresnel_dielectric(c, 1.5)
        assert f[0] == pytest.approx(1.0)
        assert brdf.fresnel_dielectric(1e-4, 1.5) > 0.99
        assert np.all(np.diff(f) <= 1e-15)

    def test_by_hand_at_60_degrees(self) -> None:
        # Rs, Rp from Snell's law for eta = 1.5 at 60 degrees incidence.
        ci = 0.5
        ct = math.sqrt(1.0 - (math.sin(math.radians(60.0)) / 1.5) ** 2)
        rs = ((ci - 1.5 * ct) / (ci + 1.5 * ct)) ** 2
        rp = ((ct - 1.5 * ci) / (ct + 1.5 * ci)) ** 2
        assert brdf.fresnel_dielectric(ci, 1.5) == pytest.approx(0.5 * (rs + rp), rel=1e-12)

    def test_total_internal_reflection(self) -> None:
        assert brdf.fresnel_dielectric(0.2, 1.0 / 1.5) == 1.0

    def test_schlick_close_for_glass(self) -> None:
        c = np.linspace(0.0, 1.0, 1001)
        exact = brdf.fresnel_dielectric(c, 1.5)
        schlick = brdf.fresnel_schlick(c, 1.5)
        assert schlick[-1] == pytest.approx(0.04)
        assert np.max(np.abs(exact - schlick)) < 0.04

    def test_bad_eta(self) -> None:
        with pytest.raises(ValueError, match="eta"):
            brdf.fresnel_dielectric(0.5, 0.0)
        with pytest.raises(ValueError, match="eta"):
            brdf.fresnel_schlick(0.5, -1.0)


class TestVcavityGeometry:
    def test_symmetric_and_bounded(self) -> None:
        rng = np.random.default_rng(3)
        wi, wo = random_upper(rng, 500), random_upper(rng, 500)
        h = wi + wo
        h /= np.linalg.norm(h, axis=1, keepdims=True)
        ch, coh = h[:, 2], np.sum(wo * h, axis=1)
        g1 = brdf.vcavity_geometry(wi[:, 2], wo[:, 2], ch, coh)
        g2 = brdf.vcavity_geometry(wo[:, 2], wi[:, 2], ch, coh)
        np.testing.assert_array_equal(g1, g2)
        assert np.all((g1 >= 0) & (g1 <= 1))

    def test_one_at_normal_incidence(self) -> None:
        assert brdf.vcavity_geometry(1.0, 1.0, 1.0, 1.0) == 1.0


class TestCosineLobeIntegral:
    @pytest.mark.parametrize("exponent", [1.0, 5.0, 50.0, 500.0])
    def test_matches_brute_force(self, exponent: float) -> None:
        d, w = sphere.hemioct_supersample(256, 2)
        for theta in (0.0, 30.0, 60.0, 85.0, 100.0):
            axis = np.array([math.sin(math.radians(theta)), 0.0, math.cos(math.radians(theta))])
            ref = np.sum(np.maximum(d @ axis, 0.0) ** exponent * d[..., 2] * w)
            got = brdf.cosine_lobe_integral(exponent, axis[2])
            assert got == pytest.approx(ref, rel=2e-4, abs=1e-9)

    def test_closed_forms(self) -> None:
        assert brdf.cosine_lobe_integral(7.0, 1.0) == pytest.approx(2 * math.pi / 9, rel=1e-12)
        # Axis on the horizon, N = 3: 2 int u^3 sqrt(1 - u^2) du = 4 / 15.
        assert brdf.cosine_lobe_integral(3.0, 0.0) == pytest.approx(4.0 / 15.0, rel=1e-6)
        assert brdf.cosine_lobe_integral(3.0, -1.0) == pytest.approx(0.0, abs=1e-12)

    def test_bad_exponent(self) -> None:
        with pytest.raises(ValueError, match="exponent"):
            brdf.cosine_lobe_integral(0.0, 1.0)


# --------------------------------------------------------------------------------------------
# Lobes
# --------------------------------------------------------------------------------------------


class TestLobeProperties:
    """Properties every lobe must have."""

    @pytest.mark.parametrize("lobe", ALL_LOBES, ids=LOBE_IDS)
    def test_protocol(self, lobe: brdf.Lobe) -> None:
        assert isinstance(lobe, brdf.Lobe)
        assert isinstance(lobe.name, str) and lobe.name

    @pytest.mark.parametrize("lobe", ALL_LOBES, ids=LOBE_IDS)
    def test_helmholtz_reciprocity(self, lobe: brdf.Lobe) -> None:
        rng = np.random.default_rng(11)
        wi, wo = random_upper(rng, 2000), random_upper(rng, 2000)
        f1, f2 = lobe.eval(wi, wo), lobe.eval(wo, wi)
        np.testing.assert_allclose(f1, f2, rtol=1e-10, atol=1e-300)
        assert np.all(f1 >= 0)

    @pytest.mark.parametrize("lobe", ALL_LOBES, ids=LOBE_IDS)
    def test_zero_below_horizon(self, lobe: brdf.Lobe) -> None:
        rng = np.random.default_rng(12)
        up, down = random_upper(rng, 300), -random_upper(rng, 300)
        horizon = up.copy()
        horizon[:, 2] = 0.0
        for wi, wo in ((down, up), (up, down), (down, down), (horizon, up), (up, horizon)):
            assert np.all(lobe.eval(wi, wo) == 0.0)
        assert np.all(lobe.directional_albedo(down) == 0.0)

    @pytest.mark.parametrize("lobe", ALL_LOBES, ids=LOBE_IDS)
    def test_albedo_at_most_one(self, lobe: brdf.Lobe) -> None:
        theta = np.linspace(0.0, 89.9, 300)
        wo = np.stack([view(t) for t in theta])
        a = lobe.directional_albedo(wo)
        assert np.all(a >= 0) and np.all(a <= 1.0 + 1e-9)

    @pytest.mark.parametrize("lobe", ALL_LOBES, ids=LOBE_IDS)
    def test_albedo_matches_quadrature(self, lobe: brdf.Lobe) -> None:
        for theta in (0.0, 35.0, 70.0):
            wo = view(theta, 30.0)
            ref = quadrature_albedo(lobe, wo)
            assert lobe.directional_albedo(wo) == pytest.approx(ref, rel=2e-3, abs=1e-6)

    @pytest.mark.parametrize("lobe", ALL_LOBES, ids=LOBE_IDS)
    def test_isotropic_and_normalises_inputs(self, lobe: brdf.Lobe) -> None:
        rng = np.random.default_rng(13)
        wi, wo = random_upper(rng, 200), random_upper(rng, 200)
        rot = np.array([[0.6, -0.8, 0.0], [0.8, 0.6, 0.0], [0.0, 0.0, 1.0]])  # about z
        np.testing.assert_allclose(lobe.eval(wi @ rot.T, wo @ rot.T), lobe.eval(wi, wo), rtol=1e-9)
        np.testing.assert_allclose(lobe.eval(3.0 * wi, 0.5 * wo), lobe.eval(wi, wo), rtol=1e-12)

    @pytest.mark.parametrize("lobe", ALL_LOBES, ids=LOBE_IDS)
    def test_float32_stays_float32(self, lobe: brdf.Lobe) -> None:
        rng = np.random.default_rng(14)
        wi, wo = random_upper(rng, 50), random_upper(rng, 50)
        f32 = lobe.eval(wi.astype(np.float32), wo.astype(np.float32))
        assert f32.dtype == np.float32
        np.testing.assert_allclose(f32, lobe.eval(wi, wo), rtol=2e-3, atol=1e-6)

    def test_bad_shapes(self) -> None:
        with pytest.raises(ValueError, match=r"wi.shape=\(4, 2\)"):
            brdf.Phong(10.0).eval(np.zeros((4, 2)), np.zeros((4, 3)))
        with pytest.raises(ValueError, match="broadcast"):
            brdf.Phong(10.0).eval(np.ones((4, 3)), np.ones((5, 3)))

    def test_zero_length_direction_gives_zero(self) -> None:
        assert brdf.Lambert().eval([0.0, 0.0, 0.0], [0.0, 0.0, 1.0]) == 0.0


class TestLambert:
    def test_value(self) -> None:
        assert brdf.Lambert().eval(view(10.0), view(50.0, 90.0)) == pytest.approx(1.0 / math.pi)

    def test_albedo_one_for_every_view(self) -> None:
        wo = np.stack([view(t, p) for t in (0.0, 30.0, 60.0, 89.0) for p in (0.0, 120.0)])
        np.testing.assert_array_equal(brdf.Lambert().directional_albedo(wo), 1.0)
        for w in wo:
            assert quadrature_albedo(brdf.Lambert(), w) == pytest.approx(1.0, abs=1e-4)


class TestPhong:
    # ALGORITHMS.md 6.2, measured reference values for N = 500.
    @pytest.mark.parametrize(
        ("theta", "expected"),
        [(0.0, 1.000), (20.0, 0.940), (40.0, 0.766), (60.0, 0.500), (75.0, 0.26)],
    )
    def test_albedo_reference_values_n500(self, theta: float, expected: float) -> None:
        assert brdf.Phong(500.0).directional_albedo(view(theta)) == pytest.approx(
            expected, rel=0.01
        )

    @pytest.mark.parametrize("exponent", [1.0, 50.0, 500.0, 10000.0])
    def test_albedo_exactly_one_at_normal_incidence(self, exponent: float) -> None:
        # int (N + 2)/(2 pi) cos^(N+1) = 1: the normalisation, whatever N.
        a = brdf.Phong(exponent).directional_albedo([0.0, 0.0, 1.0])
        assert a == pytest.approx(1.0, abs=1e-9)

    def test_albedo_n50_table(self) -> None:
        a = brdf.Phong(50.0).directional_albedo(np.stack([view(t) for t in (0, 20, 40, 60, 75)]))
        np.testing.assert_allclose(a, [1.0, 0.9397, 0.7660, 0.5000, 0.2605], atol=2e-4)

    def test_value_by_hand(self) -> None:
        n_ = 50.0
        alpha = math.radians(5.0)
        wi = [math.sin(alpha), 0.0, math.cos(alpha)]
        expected = (n_ + 2) / (2 * math.pi) * math.cos(alpha) ** n_
        assert brdf.Phong(n_).eval(wi, [0.0, 0.0, 1.0]) == pytest.approx(expected, rel=1e-12)
        # The mirror direction of wo = (sin t, 0, cos t) is (-sin t, 0, cos t): the peak.
        wo = view(40.0)
        mirror = np.array([-wo[0], -wo[1], wo[2]])
        assert brdf.Phong(n_).eval(mirror, wo) == pytest.approx((n_ + 2) / (2 * math.pi))

    @pytest.mark.parametrize("exponent", [0.0, -1.0, math.inf])
    def test_bad_exponent(self, exponent: float) -> None:
        with pytest.raises(ValueError, match="exponent"):
            brdf.Phong(exponent)


class TestLafortune:
    def test_phong_shape_is_phong(self) -> None:
        rng = np.random.default_rng(21)
        wi, wo = random_upper(rng, 500), random_upper(rng, 500)
        for n_ in (3.0, 50.0, 500.0):
            phong = brdf.Phong(n_)
            for lobe in (brdf.Lafortune(-1.0, 1.0, n_), brdf.Lafortune(-0.577, 0.577, n_)):
                assert lobe.normaliser == pytest.approx(phong.normaliser, rel=1e-9)
                np.testing.assert_allclose(lobe.eval(wi, wo), phong.eval(wi, wo), rtol=1e-9)

    def test_value_by_hand(self) -> None:
        lobe = brdf.Lafortune(-0.6, 0.4, 10.0)
        wi, wo = np.array(view(30.0, 180.0)), np.array(view(50.0))
        bracket = (-0.6 * (wi[0] * wo[0] + wi[1] * wo[1]) + 0.4 * wi[2] * wo[2]) / 0.6
        assert lobe.eval(wi, wo) == pytest.approx(lobe.normaliser * bracket**10, rel=1e-12)

    @pytest.mark.parametrize(
        ("cxy", "cz", "exponent"),
        [(-0.638, 0.431, 14.1), (-0.579, 0.574, 630.0), (-0.707, 5e-8, 2.29), (-0.3, 0.9, 20.0)],
    )
    def test_peak_albedo_is_one(self, cxy: float, cz: float, exponent: float) -> None:
        lobe = brdf.Lafortune(cxy, cz, exponent)
        theta = np.radians(np.linspace(0.0, 90.0, 2001))
        wo = np.stack([np.sin(theta), np.zeros_like(theta), np.cos(theta)], axis=1)
        wo[-1] = [1.0, 0.0, 1e-12]
        a = lobe.directional_albedo(wo)
        assert a.max() == pytest.approx(1.0, abs=2e-3)
        assert a.max() <= 1.0 + 1e-9

    def test_grazing_lobe_vanishes_at_normal_incidence(self) -> None:
        lobe = brdf.Lafortune(-0.707, 0.0, 3.0)
        assert lobe.directional_albedo([0.0, 0.0, 1.0]) == 0.0
        assert lobe.directional_albedo(view(85.0)) > 0.8

    def test_bad_parameters(self) -> None:
        with pytest.raises(ValueError, match="not both zero"):
            brdf.Lafortune(0.0, 0.0, 10.0)
        with pytest.raises(ValueError, match="exponent"):
            brdf.Lafortune(-0.5, 0.5, 0.0)
        with pytest.raises(ValueError, match="cxy"):
            brdf.Lafortune(math.nan, 0.5, 10.0)
        with pytest.raises(ValueError, match="no reflectance"):
            brdf.Lafortune(0.0, -1.0, 10.0)  # lobe axis always below the horizon


class TestCookTorrance:
    def test_value_by_hand(self) -> None:
        ct = brdf.CookTorrance(0.2, eta=1.5)
        wi, wo = view(20.0, 180.0), view(40.0)
        h = (wi + wo) / np.linalg.norm(wi + wo)
        d = brdf.beckmann_distribution(h[2], 0.2)
        f = brdf.fresnel_dielectric(float(wi @ h), 1.5)
        g = min(1.0, 2 * h[2] * wo[2] / (wo @ h), 2 * h[2] * wi[2] / (wo @ h))
        expected = d * f * g / (4 * wi[2] * wo[2])
        assert ct.eval(wi, wo) == pytest.approx(expected, rel=1e-10)

    def test_albedo_near_f0_at_normal_incidence(self) -> None:
        for m in (0.05, 0.15):
            assert brdf.CookTorrance(m).directional_albedo([0, 0, 1]) == pytest.approx(0.04, 1e-2)

    def test_albedo_rises_towards_grazing(self) -> None:
        a = brdf.CookTorrance(0.1).directional_albedo(np.stack([view(t) for t in (0, 40, 80)]))
        assert a[0] < a[1] < a[2]

    def test_bad_parameters(self) -> None:
        with pytest.raises(ValueError, match="roughness"):
            brdf.CookTorrance(0.0)
        with pytest.raises(ValueError, match="eta"):
            brdf.CookTorrance(0.1, eta=-1.5)


# --------------------------------------------------------------------------------------------
# Bases
# --------------------------------------------------------------------------------------------


class TestBRDFBasis:
    def test_default_basis(self) -> None:
        basis = brdf.default_basis()
        assert basis.names == ("lambert", "phong_n50", "phong_n500")
        assert len(basis) == 3

    def test_eval_stacks_lobes(self) -> None:
        rng = np.random.default_rng(31)
        wi, wo = random_upper(rng, 20).reshape(4, 5, 3), random_upper(rng, 20).reshape(4, 5, 3)
        basis = brdf.BRDFBasis((brdf.Lambert(), brdf.Phong(50.0), brdf.CookTorrance(0.2)))
        f = basis.eval(wi, wo)
        assert f.shape == (4, 5, 3)
        for b, lobe in enumerate(basis.lobes):
            np.testing.assert_allclose(f[..., b], lobe.eval(wi, wo), rtol=1e-12)
        assert basis.directional_albedo(wo).shape == (4, 5, 3)

    def test_list_becomes_tuple(self) -> None:
        basis = brdf.BRDFBasis([brdf.Lambert(), brdf.Phong(5.0)])  # type: ignore[arg-type]
        assert isinstance(basis.lobes, tuple)

    def test_errors(self) -> None:
        with pytest.raises(ValueError, match="at least one"):
            brdf.BRDFBasis(())
        with pytest.raises(ValueError, match="distinct"):
            brdf.BRDFBasis((brdf.Phong(5.0), brdf.Phong(5.0)))
        with pytest.raises(TypeError, match="Lobe"):
            brdf.BRDFBasis((brdf.Lambert(), "phong"))  # type: ignore[arg-type]


# --------------------------------------------------------------------------------------------
# Slices
# --------------------------------------------------------------------------------------------


class TestTabulateSlice:
    def test_shapes(self) -> None:
        basis = brdf.default_basis()
        assert brdf.tabulate_slice(basis, view(30.0), 16).shape == (3, 16, 16)
        wo = np.stack([view(10.0), view(20.0)])
        assert brdf.tabulate_slice(basis, wo, 8, ss=2).shape == (2, 3, 8, 8)

    def test_matches_brute_force_without_adaptivity(self) -> None:
        basis = brdf.default_basis()
        wo = view(35.0, 20.0)
        tau = brdf.tabulate_slice(basis, wo, 16, ss=3, adaptive=False)
        d, w = sphere.hemioct_supersample(16, 3)
        ref = np.einsum("jisb,jis->bji", basis.eval(d, wo), d[..., 2] * w)
        np.testing.assert_allclose(tau, ref, rtol=1e-9, atol=1e-14)

    @pytest.mark.parametrize("theta", [0.0, 20.0, 40.0, 60.0])
    def test_phong500_energy_adaptive_n32(self, theta: float) -> None:
        lobe = brdf.Phong(500.0)
        tau = brdf.tabulate_slice(brdf.BRDFBasis((lobe,)), view(theta), 32)
        assert tau.sum() == pytest.approx(lobe.directional_albedo(view(theta)), rel=1e-3)

    def test_point_sampling_much_worse(self) -> None:
        lobe = brdf.Phong(500.0)
        basis = brdf.BRDFBasis((lobe,))
        thetas = (0.0, 20.0, 40.0, 60.0)
        wo = np.stack([view(t) for t in thetas])
        albedo = lobe.directional_albedo(wo)
        point = brdf.tabulate_slice(basis, wo, 32, ss=1, adaptive=False).sum(axis=(1, 2, 3))
        adaptive = brdf.tabulate_slice(basis, wo, 32, ss=1).sum(axis=(1, 2, 3))
        err_point = np.abs(point / albedo - 1.0)
        err_adaptive = np.abs(adaptive / albedo - 1.0)
        assert err_point.max() > 0.01
        assert err_adaptive.max() < 1e-3
        assert err_point.max() > 20 * err_adaptive.max()

    @pytest.mark.parametrize("n", [16, 32, 64])
    def test_default_basis_energy_equals_albedo(self, n: int) -> None:
        basis = brdf.default_basis()
        wo = np.stack([view(t, 37.0) for t in (0.0, 30.0, 60.0, 80.0)])
        energy = brdf.tabulate_slice(basis, wo, n).sum(axis=(-1, -2))
        np.testing.assert_allclose(energy, basis.directional_albedo(wo), rtol=1e-3)

    def test_views_below_horizon_and_zero_views_give_zero(self) -> None:
        wo = np.array([[0.3, 0.0, -0.9], [0.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
        tau = brdf.tabulate_slice(brdf.default_basis(), wo, 8)
        assert np.all(tau[:2] == 0.0) and tau[2].sum() > 0

    def test_errors(self) -> None:
        basis = brdf.default_basis()
        with pytest.raises(ValueError, match=r"wo.shape=\(2, 2\)"):
            brdf.tabulate_slice(basis, np.zeros((2, 2)), 8)
        with pytest.raises(ValueError, match="non-finite"):
            brdf.tabulate_slice(basis, [0.0, math.nan, 1.0], 8)
        with pytest.raises(ValueError, match="n=7"):
            brdf.tabulate_slice(basis, view(0.0), 7)
        with pytest.raises(ValueError, match="ss=0"):
            brdf.tabulate_slice(basis, view(0.0), 8, ss=0)
        with pytest.raises(TypeError, match="BRDFBasis"):
            brdf.tabulate_slice(brdf.Phong(5.0), view(0.0), 8)  # type: ignore[arg-type]


def _random_samples(seed: int, k: int, max_view_deg: float) -> tuple[np.ndarray, ...]:
    """Random world normals and views within ``max_view_deg`` of them, and the local views."""
    rng = np.random.default_rng(seed)
    normals = random_unit(rng, k)
    frames, _ = sphere.local_frames(normals)
    views_local = random_upper(rng, k, max_view_deg)
    return normals, sphere.to_world(frames, views_local), views_local


class TestWorldSlices:
    def test_shape_and_dtype(self) -> None:
        normals, views, _ = _random_samples(40, 5, 60.0)
        tau = brdf.world_slices(brdf.default_basis(), normals, views, 16)
        assert tau.shape == (5, 3, 16, 16)
        assert tau.dtype == np.float32

    def test_matches_local_frame_brute_force(self) -> None:
        # f_b(Q w, Q v) max(0, n . w) d omega with Q = local_frames(normals), no adaptivity.
        basis = brdf.BRDFBasis((brdf.Lambert(), brdf.Phong(20.0), brdf.CookTorrance(0.3)))
        normals, views, _ = _random_samples(41, 4, 70.0)
        n, ss = 8, 3
        tau = brdf.world_slices(basis, normals, views, n, ss=ss, adaptive=False)
        d, w = sphere.oct_supersample(n, ss)
        frames, _ = sphere.local_frames(normals)
        for k in range(normals.shape[0]):
            w_local = d @ frames[k].T
            v_local = frames[k] @ views[k]
            f = basis.eval(w_local, v_local)
            ref = np.einsum("jisb,jis->bji", f, np.maximum(w_local[..., 2], 0.0) * w)
            np.testing.assert_allclose(tau[k], ref, rtol=2e-4, atol=2e-5 * ref.max())

    def test_energy_equals_albedo_phong500(self) -> None:
        normals, views, views_local = _random_samples(42, 400, 80.0)
        lobe = brdf.Phong(500.0)
        tau = brdf.world_slices(brdf.BRDFBasis((lobe,)), normals, views, 32, ss=2)
        energy = tau.sum(axis=(1, 2, 3), dtype=np.float64)
        np.testing.assert_allclose(energy, lobe.directional_albedo(views_local), rtol=5e-3)

    @pytest.mark.parametrize("n", [16, 32])
    def test_energy_equals_albedo_default_basis(self, n: int) -> None:
        basis = brdf.default_basis()
        normals, views, views_local = _random_samples(43, 300, 75.0)
        energy = brdf.world_slices(basis, normals, views, n).sum(axis=(-1, -2), dtype=np.float64)
        np.testing.assert_allclose(energy, basis.directional_albedo(views_local), rtol=5e-3)

    def test_below_tangent_plane_is_zero(self) -> None:
        normals, views, _ = _random_samples(44, 50, 80.0)
        n = 32
        tau = brdf.world_slices(brdf.default_basis(), normals, views, n)
        centres = sphere.oct_texel_directions(n).reshape(-1, 3)
        below = normals @ centres.T < -0.2  # texels well below the plane (radius < 0.14 rad)
        flat = tau.reshape(50, 3, -1)
        assert np.all(flat.transpose(1, 0, 2)[:, below] == 0.0)
        above = normals @ centres.T > 0.2
        assert np.all(flat[:, 0][above] > 0.0)  # Lambert is positive everywhere above

    def test_normal_up_agrees_with_local_tabulation(self) -> None:
        basis = brdf.BRDFBasis((brdf.Lambert(), brdf.Phong(50.0), brdf.Phong(500.0)))
        n = 64
        wo = np.stack([view(t, 28.0) for t in (0.0, 30.0, 60.0)])
        normals = np.tile([0.0, 0.0, 1.0], (3, 1))
        world = brdf.world_slices(basis, normals, wo, n).astype(np.float64)
        local = brdf.tabulate_slice(basis, wo, n)
        np.testing.assert_allclose(world.sum(axis=(-1, -2)), local.sum(axis=(-1, -2)), rtol=1e-3)
        # Mean over a texel ~ f cos at its centre, for texels holding a few explicit directions
        # in both maps (the texels differ: compare each with the value at its own centre).
        om_world, om_local = sphere.oct_solid_angles(n), sphere.hemioct_solid_angles(n)
        centre_world = sphere.oct_texel_directions(n)
        centre_local = sphere.hemioct_texel_directions(n)
        thetas = (0.0, 30.0, 60.0)
        checks = [(k, 0, d) for k in range(3) for d in (view(10, 40), view(45, 200), view(70, 300))]
        checks += [(k, 1, view(t + 2.0, 208.0)) for k, t in enumerate(thetas)]  # Phong(50) peak
        for k, b, d in checks:
            iw, jw = sphere.st_to_texel(sphere.oct_encode(d), n)
            il, jl = sphere.st_to_texel(sphere.hemioct_encode(d), n)
            cw, cl = centre_world[jw, iw], centre_local[jl, il]
            lobe = basis.lobes[b]
            expect_w = float(lobe.eval(cw, wo[k])) * cw[2]
            expect_l = float(lobe.eval(cl, wo[k])) * cl[2]
            assert world[k, b, jw, iw] / om_world[jw, iw] == pytest.approx(expect_w, rel=0.03)
            assert local[k, b, jl, il] / om_local[jl, il] == pytest.approx(expect_l, rel=0.03)

    def test_chunks_and_threads_do_not_change_the_result(self) -> None:
        normals, views, _ = _random_samples(45, 300, 80.0)
        basis = brdf.default_basis()
        serial = brdf.SliceOptions(workers=1)
        one = brdf.world_slices(basis, normals, views, 16, options=serial)
        two = brdf.world_slices(basis, normals, views, 16, options=brdf.SliceOptions(workers=2))
        single = brdf.world_slices(basis, normals[7:8], views[7:8], 16, options=serial)
        np.testing.assert_allclose(two, one, rtol=1e-6, atol=1e-9)
        np.testing.assert_allclose(single[0], one[7], rtol=1e-5, atol=1e-8)

    def test_degenerate_samples_give_zero(self) -> None:
        normals = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, 0.0, 1.0], [0, 0, 1.0]])
        views = np.array([[0.0, 0.0, 1.0], [0.0, 0.0, -1.0], [0.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
        tau = brdf.world_slices(brdf.default_basis(), normals, views, 8)
        assert np.all(tau[:3] == 0.0) and np.all(tau[3].sum(axis=(-1, -2)) > 0.9)

    def test_errors(self) -> None:
        basis = brdf.default_basis()
        with pytest.raises(ValueError, match=r"normals.shape=\(3,\)"):
            brdf.world_slices(basis, np.zeros(3), np.zeros(3), 8)
        with pytest.raises(ValueError, match=r"views.shape=\(2, 3\) but expected \(3, 3\)"):
            brdf.world_slices(basis, np.ones((3, 3)), np.ones((2, 3)), 8)
        with pytest.raises(ValueError, match=r"n=6\.5"):
            brdf.world_slices(basis, np.ones((3, 3)), np.ones((3, 3)), 6.5)  # type: ignore[arg-type]
        with pytest.raises(TypeError, match="SliceOptions"):
            brdf.world_slices(basis, np.ones((3, 3)), np.ones((3, 3)), 8, options={})  # type: ignore[arg-type]


class TestSliceOptions:
    def test_defaults(self) -> None:
        opts = brdf.SliceOptions()
        assert (opts.rtol, opts.cut, opts.max_refine, opts.workers) == (5e-4, 1e-5, 16, 1)
        assert opts.resolved_workers() == 1
        assert brdf.SliceOptions(workers=None).resolved_workers() >= 1
        assert brdf.SliceOptions(workers=3).resolved_workers() == 3

    def test_keyword_only(self) -> None:
        with pytest.raises(TypeError):
            brdf.SliceOptions(1e-3)  # type: ignore[call-arg]

    @pytest.mark.parametrize(
        ("kwargs", "match"),
        [
            ({"rtol": 0.0}, "rtol"),
            ({"rtol": 1.5}, "rtol"),
            ({"cut": -1e-3}, "cut"),
            ({"max_refine": 0}, "max_refine"),
            ({"workers": 0}, "workers=0"),
        ],
    )
    def test_bad_values(self, kwargs: dict[str, float], match: str) -> None:
        with pytest.raises(ValueError, match=match):
            brdf.SliceOptions(**kwargs)  # type: ignore[arg-type]

    def test_tighter_rtol_is_more_accurate(self) -> None:
        lobe = brdf.Phong(500.0)
        basis = brdf.BRDFBasis((lobe,))
        wo = np.stack([view(t) for t in (0.0, 20.0, 40.0)])
        albedo = lobe.directional_albedo(wo)
        errs = []
        for rtol in (2e-2, 1e-3):
            opts = brdf.SliceOptions(rtol=rtol)
            tau = brdf.tabulate_slice(basis, wo, 16, ss=1, options=opts)
            errs.append(np.abs(tau.sum(axis=(1, 2, 3)) / albedo - 1).max())
        assert errs[1] < errs[0]
        assert errs[1] < 1e-3


# --------------------------------------------------------------------------------------------
# MERL clusters
# --------------------------------------------------------------------------------------------


class TestBasisFromMerl:
    def test_synthetic_groups_are_recovered(self) -> None:
        params = np.array(
            [[-0.577, 0.577, n_] for n_ in (45.0, 50.0, 55.0, 48.0, 52.0, 50.0)]
            + [[-0.577, 0.577, n_] for n_ in (4500.0, 5000.0, 5500.0, 5000.0)]
        )
        basis, clusters = brdf.basis_from_merl(params, n_clusters=2, n_lobes=2)
        assert clusters.sizes.tolist() == [6, 4]
        assert basis.names[0] == "lambert"
        first, second = clusters.lobes
        assert isinstance(first, brdf.Lafortune) and isinstance(second, brdf.Lafortune)
        assert first.exponent == pytest.approx(50.0)
        assert second.exponent == pytest.approx(5000.0)
        # A Phong-shaped fit stays exactly Phong-shaped.
        assert first.normaliser == pytest.approx(brdf.Phong(50.0).normaliser)

    def test_phong_shape(self) -> None:
        params = np.array([[-0.65, 0.43, 20.0], [-0.64, 0.44, 20.0], [-0.58, 0.57, 900.0]])
        fitted, _ = brdf.basis_from_merl(params, n_clusters=2, n_lobes=2)
        phong, clusters = brdf.basis_from_merl(params, n_clusters=2, n_lobes=2, shape="phong")
        assert phong.names == ("lambert", "phong_n20", "phong_n900")
        assert clusters.sizes.tolist() == [2, 1]
        # The fitted |C_xy| > C_z lobe is a grazing lobe; its Phong counterpart is not.
        wo = [0.0, 0.0, 1.0]
        assert fitted.lobes[1].directional_albedo(wo) < 0.05
        assert phong.lobes[1].directional_albedo(wo) == pytest.approx(1.0)
        with pytest.raises(ValueError, match=r"shape='cook'.*\['fitted', 'phong'\]"):
            brdf.basis_from_merl(params, n_clusters=2, n_lobes=2, shape="cook")

    @needs_merl
    def test_merl_table(self) -> None:
        basis, clusters = brdf.basis_from_merl(MERL_CSV, n_clusters=10, n_lobes=6, seed=0)
        assert len(basis) == 7
        assert isinstance(basis.lobes[0], brdf.Lambert)
        assert len(clusters.materials) == 100
        assert int(clusters.sizes.sum()) == 100
        assert np.all(np.diff(clusters.sizes) <= 0)
        np.testing.assert_array_equal(np.bincount(clusters.labels, minlength=10), clusters.sizes)
        assert basis.lobes[1:] == clusters.lobes[:6]
        assert all(m in clusters.materials for m in clusters.medoids)

    @needs_merl
    def test_deterministic_for_a_seed(self) -> None:
        b1, c1 = brdf.basis_from_merl(MERL_CSV, seed=3)
        b2, c2 = brdf.basis_from_merl(str(MERL_CSV), seed=3)
        assert b1 == b2
        np.testing.assert_array_equal(c1.labels, c2.labels)
        np.testing.assert_array_equal(c1.sizes, c2.sizes)

    @needs_merl
    @pytest.mark.parametrize("n_lobes", [0, 3, 10])
    def test_requested_number_of_lobes(self, n_lobes: int) -> None:
        basis, clusters = brdf.basis_from_merl(MERL_CSV, n_clusters=10, n_lobes=n_lobes)
        assert len(basis) == n_lobes + 1
        assert len(clusters.lobes) == 10

    @needs_merl
    def test_array_input_matches_csv(self) -> None:
        names, params = brdf.read_merl_lafortune(MERL_CSV)
        assert params.shape == (100, 3) and names[0] == "alum-bronze"
        b1, c1 = brdf.basis_from_merl(MERL_CSV)
        b2, c2 = brdf.basis_from_merl(params)
        assert b1 == b2
        np.testing.assert_array_equal(c1.labels, c2.labels)

    def test_missing_file(self, tmp_path: Path) -> None:
        missing = tmp_path / "nope.csv"
        with pytest.raises(FileNotFoundError, match=r"nope\.csv"):
            brdf.basis_from_merl(missing)

    def test_missing_column(self, tmp_path: Path) -> None:
        bad = tmp_path / "bad.csv"
        bad.write_text("material,cxy,n\nfoo,-0.5,10\n")
        with pytest.raises(ValueError, match=r"bad\.csv.*\['cz'\]"):
            brdf.basis_from_merl(bad)

    def test_bad_value(self, tmp_path: Path) -> None:
        bad = tmp_path / "bad_value.csv"
        bad.write_text("material,cxy,cz,n\nfoo,-0.5,0.5,10\nbar,-0.5,oops,10\n")
        with pytest.raises(ValueError, match=r"bad_value\.csv.* line 3: column 'cz' is 'oops'"):
            brdf.basis_from_merl(bad, n_clusters=1, n_lobes=1)

    def test_empty_table(self, tmp_path: Path) -> None:
        empty = tmp_path / "empty.csv"
        empty.write_text("material,cxy,cz,n\n")
        with pytest.raises(ValueError, match="no data rows"):
            brdf.basis_from_merl(empty)

    def test_bad_arguments(self) -> None:
        params = np.array([[-0.5, 0.5, 10.0], [-0.5, 0.5, 100.0], [-0.5, 0.5, 1000.0]])
        with pytest.raises(ValueError, match="n_clusters=4"):
            brdf.basis_from_merl(params, n_clusters=4, n_lobes=1)
        with pytest.raises(ValueError, match="n_lobes=3"):
            brdf.basis_from_merl(params, n_clusters=2, n_lobes=3)
        with pytest.raises(ValueError, match=r"source.shape=\(3, 2\)"):
            brdf.basis_from_merl(params[:, :2], n_clusters=2, n_lobes=1)
        with pytest.raises(ValueError, match="n > 0"):
            brdf.basis_from_merl([[-0.5, 0.5, -1.0]], n_clusters=1, n_lobes=1)
