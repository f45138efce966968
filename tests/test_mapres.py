"""Tests of relight.mapres: the map resolution a scene's basis BRDFs need."""

import math

import pytest

from relight.brdf import BRDFBasis, CookTorrance, Lafortune, Lambert, Phong
from relight.mapres import (
    AUTO,
    MAX_RESOLUTION,
    MIN_RESOLUTION,
    resolution_for_sigma,
    resolve_resolution,
    unresolved_lobes,
)
from relight.model import basis_from_config


def _phong(*exponents):
    return basis_from_config({"basis": "phong", "exponents": list(exponents)})


class TestResolutionForSigma:
    def test_texel_no_wider_than_sigma(self):
        for sigma in (0.5, 0.2, 0.1, 0.06, 0.056):
            n = resolution_for_sigma(sigma)
            assert math.sqrt(4 * math.pi) / n <= sigma
            if n > MIN_RESOLUTION:  # and the next coarser map would be too coarse
                assert math.sqrt(4 * math.pi) / (n // 2) > sigma

    def test_values_by_hand(self):
        # texels: 12.7 deg at n = 16, 6.3 at 32, 3.2 at 64
        assert resolution_for_sigma(math.radians(13)) == 16
        assert resolution_for_sigma(math.radians(12)) == 32
        assert resolution_for_sigma(math.radians(6.4)) == 32
        assert resolution_for_sigma(math.radians(6.2)) == 64

    def test_bounds(self):
        assert resolution_for_sigma(None) == MIN_RESOLUTION
        assert resolution_for_sigma(10.0) == MIN_RESOLUTION
        assert resolution_for_sigma(1e-4) == MAX_RESOLUTION

    @pytest.mark.parametrize("sigma", [0, -0.1, math.nan, math.inf, True, "0.1"])
    def test_bad_sigma(self, sigma):
        with pytest.raises(ValueError, match="but expected a positive finite angle"):
            resolution_for_sigma(sigma)


class TestResolveResolution:
    @pytest.mark.parametrize(
        ("exponents", "n", "sharpest"),
        [
            ((), 16, None),  # Lambert only: a diffuse scene needs no 64 x 64 map
            ((10,), 16, "phong_n10"),
            ((50,), 32, "phong_n50"),
            ((50, 200), 64, "phong_n200"),
            ((50, 500), 64, "phong_n500"),  # the demo's basis: capped
        ],
    )
    def test_auto_from_the_sharpest_phong_lobe(self, exponents, n, sharpest):
        choice = resolve_resolution(AUTO, _phong(*exponents))
        assert choice.resolution == n and choice.sharpest == sharpest
        assert choice.requested == "auto" and f"n = {n}" in choice.reason

    def test_larger_exponent_never_smaller_map(self):
        sizes = [resolve_resolution(AUTO, _phong(e)).resolution for e in (1, 5, 20, 80, 320, 1e4)]
        assert sizes == sorted(sizes) and sizes[0] < sizes[-1]

    def test_lobe_order_does_not_matter(self):
        a = resolve_resolution(AUTO, BRDFBasis((Lambert(), Phong(500.0), Phong(50.0))))
        assert a.resolution == 64 and a.sharpest == "phong_n500"

    def test_other_lobe_kinds(self):
        lafortune = BRDFBasis((Lambert(), Lafortune(-1.0, 1.0, 50.0)))
        assert resolve_resolution(AUTO, lafortune).resolution == 32
        rough = BRDFBasis((Lambert(), CookTorrance(0.5, 1.5)))
        assert resolve_resolution(AUTO, rough).resolution == 16

    def test_merl_basis(self):
        from pathlib import Path

        fits = Path(__file__).resolve().parents[2] / "shared" / "data" / "brdf"
        csv = next(iter(sorted(fits.glob("*.csv"))), None) if fits.is_dir() else None
        if csv is None:
            pytest.skip("no MERL fits in ../shared/data/brdf")
        basis = basis_from_config({"basis": "merl", "merl_fits": str(csv)})
        choice = resolve_resolution(AUTO, basis)
        assert choice.sharpest in basis.names and choice.resolution in (16, 32, 64)

    def test_an_integer_is_kept(self):
        choice = resolve_resolution(8)
        assert (choice.resolution, choice.requested, choice.sharpest) == (8, 8, None)
        assert "as configured" in choice.reason
        assert resolve_resolution(32, _phong(500)).resolution == 32  # the basis is not asked

    @pytest.mark.parametrize("bad", [0, 1, 12, "32", "Auto", None, 32.0, True])
    def test_bad_request(self, bad):
        with pytest.raises(ValueError, match=r"visibility\.resolution=.* but expected 'auto'"):
            resolve_resolution(bad, _phong(50))

    def test_auto_needs_a_basis(self):
        with pytest.raises(ValueError, match="needs the scene's basis"):
            resolve_resolution(AUTO)

    def test_as_dict_is_json(self):
        import json

        d = resolve_resolution(AUTO, _phong(50)).as_dict()
        assert json.loads(json.dumps(d)) == d and d["resolution"] == 32


class TestResolutionCap:
    """``visibility.max_resolution``: the largest n that ``auto`` picks (workflow default 32)."""

    def test_the_default_basis_stays_at_32_and_a_diffuse_one_gets_16(self):
        capped = resolve_resolution(AUTO, _phong(50, 500), max_resolution=32)
        assert capped.resolution == 32 and "visibility.max_resolution 32" in capped.reason
        assert resolve_resolution(AUTO, _phong(), max_resolution=32).resolution == 16
        assert resolve_resolution(AUTO, _phong(10), max_resolution=32).resolution == 16
        assert resolve_resolution(AUTO, _phong(50, 500), max_resolution=64).resolution == 64

    def test_an_integer_ignores_the_cap(self):
        assert resolve_resolution(64, max_resolution=16).resolution == 64

    @pytest.mark.parametrize("cap", [8, 48, 128, True, "32"])
    def test_bad_cap(self, cap):
        with pytest.raises(ValueError, match=r"max_resolution=.* but expected 16, 32 or 64"):
            resolve_resolution(AUTO, _phong(50), max_resolution=cap)


class TestUnresolvedLobes:
    """The lobes sharper than the texels of an n x n map (``inverse.unresolved_error``)."""

    def test_default_basis(self):
        # Phong 50: sigma 8.1 deg; Phong 500: 2.6 deg; texels 25.4, 12.7, 6.3, 3.2 deg
        basis = _phong(50, 500)
        assert unresolved_lobes(basis, 8) == (1, 2)
        assert unresolved_lobes(basis, 16) == (1, 2)
        assert unresolved_lobes(basis, 32) == (2,)
        assert unresolved_lobes(basis, 64) == (2,)
        assert unresolved_lobes(basis, 128) == ()

    def test_order_and_lambert(self):
        assert unresolved_lobes(BRDFBasis((Lambert(), Phong(500.0), Phong(50.0))), 32) == (1,)
        assert unresolved_lobes(_phong(), 2) == ()  # Lambert is never listed

    def test_agrees_with_the_texel_width(self):
        for e in (10.0, 50.0, 200.0, 500.0, 5000.0):
            sigma = Phong(e).support(1e-3).sigma
            for n in (8, 16, 32, 64):
                listed = unresolved_lobes(_phong(e), n) == (1,)
                assert listed == (sigma < math.sqrt(4 * math.pi) / n), (e, n)

    @pytest.mark.parametrize("n", [0, -32, 32.0, True, "32"])
    def test_bad_resolution(self, n):
        with pytest.raises(ValueError, match="expected a positive integer"):
            unresolved_lobes(_phong(50), n)

    def test_bad_basis(self):
        with pytest.raises(ValueError, match="expected a BRDFBasis"):
            unresolved_lobes([Lambert(), Phong(50.0)], 32)
