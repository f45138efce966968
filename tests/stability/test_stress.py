"""Stability stress corpus of the inverse renderer (issue 6, item 3).

Each class stresses :func:`relight.inverse.invert` one way on the base scene of
:mod:`tests.stability.scene` (642 vertices, 1595 samples, 8 photos, n = 8, 3 materials of
Lambert + Phong 50 + Phong 500, a sky with a broad sun per photo, observations the model's own
predictions). Every case asserts that the result is finite (light, weights, materials,
residuals), that the fit RMSE is bounded, that the errors stay within the bound stated in the
test id and docstring at each level, and that they degrade smoothly along a sweep; the
condition estimate of the first iteration's lighting systems is asserted finite and below
``MAX_CONDITION`` and reported (``-rP`` prints each case's row; ``--junitxml`` records it).

The bounds were measured on the default inverse options (10 outer iterations, smoothness
1e-3, L1 IRLS) and set 2-3 dB (or 30-50 %) short of the measured values; the measured table
is in ``docs/benchmarks.md`` (stability section), and ``python -m tests.stability.cases``
reprints it. The clean fit is not exact: its RMSE is about 4 % of the mean observation (the
Laplacian smoothness against the sun at n = 8, and 10 iterations), so the fit RMSE is bounded
against ``hypot(clean RMSE, noise RMS)``, not against the noise alone.

Only the levels of ``cases.LEVELS[kind][0]`` run by default (about 40 s on 2 cores); set
``RELIGHT_STRESS=full`` for the whole sweep.
"""

from __future__ import annotations

import math
from typing import ClassVar

import numpy as np
import pytest

from relight.evaluation import albedo_psnr
from relight.inverse import invert
from relight.metrics import psnr_hdr

from . import cases
from .conftest import Corpus, full_only, levels
from .scene import Fit, default_options, fit, nonfinite, quantise

#: Largest acceptable condition estimate of a lighting system (measured: 2.3e4-5.2e4).
MAX_CONDITION = 1e6

#: Largest acceptable mean irradiance error of the lights, any case of the sweeps
#: (measured 0.08-0.18).
MAX_LIGHT_ERROR = 0.25

#: Most an error measure may get better from one level of a sweep to the next (it should
#: get worse or stay): noise in the measures, not a trend.
SLACK_DB = 1.0


def check_finite(f: Fit) -> None:
    """No NaN or Inf anywhere in the result; the condition estimate finite and bounded."""
    bad = nonfinite(f.result)
    assert not bad, f"non-finite values in {bad}"
    assert math.isfinite(f.condition) and 1.0 <= f.condition < MAX_CONDITION, f.condition
    assert np.all(f.result.light >= 0) and np.all(f.result.weights >= 0)


def check_smooth(psnr: list[float], what: str, slack: float = SLACK_DB) -> None:
    """PSNR non-increasing along a sweep, within ``slack`` dB per step."""
    steps = np.diff(psnr)
    assert np.all(steps <= slack), f"{what}: PSNR {np.round(psnr, 2).tolist()} rose by > {slack}"


def pct(level: float) -> str:
    return f"{100 * level:g}%"


def params(kind: str, bounds: dict[float, float], name: str, fmt=pct) -> list:
    """Pytest params of sweep ``kind``, one per level, with the bound in the id; levels outside
    the fast subset are marked :data:`full_only`."""
    fast = cases.LEVELS[kind][0]
    return [
        pytest.param(
            level,
            bound,
            id=f"{kind}={fmt(level)}-{name}>={bound:g}dB",
            marks=() if level in fast else full_only,
        )
        for level, bound in bounds.items()
    ]


# --------------------------------------------------------------------------------------------
# Sweeps
# --------------------------------------------------------------------------------------------


@pytest.mark.xdist_group("stress_noise")
class TestImageNoise:
    """Multiplicative Gaussian noise of 0-5 %.

    Bounds: albedo PSNR >= 25 dB up to 2 % and >= 24 dB at 5 % (measured 28.3-28.5 and 27.3);
    fit RMSE <= 1.3 x hypot(clean RMSE, noise RMS) (measured ratio <= 1.0); irradiance error
    <= 0.25 (measured 0.09-0.10).
    """

    BOUNDS: ClassVar[dict[float, float]] = {
        0.0: 25.0,
        0.005: 25.0,
        0.01: 25.0,
        0.02: 25.0,
        0.05: 24.0,
    }

    @pytest.mark.parametrize(("level", "bound"), params("noise", BOUNDS, "albedo"))
    def test_level(self, corpus: Corpus, report, level: float, bound: float) -> None:
        f = corpus.sweep("noise", level)
        report("noise", pct(level), f)
        check_finite(f)
        assert f.albedo_psnr >= bound, f.albedo_psnr
        assert f.light_error <= MAX_LIGHT_ERROR, f.light_error
        floor = corpus.clean().rmse
        assert f.rmse <= 1.3 * math.hypot(floor, f.noise_rms), (f.rmse, floor, f.noise_rms)

    def test_clean_fit_floor(self, corpus: Corpus) -> None:
        """Noiseless data: RMSE <= 6 % of the mean observation (measured 4.4 %)."""
        f = corpus.clean()
        assert f.rmse <= 0.06 * corpus.scene.clean.mean(), f.rmse

    def test_degrades_smoothly(self, corpus: Corpus) -> None:
        """Albedo PSNR does not rise by > 1 dB from one noise level to the next."""
        fits = [corpus.sweep("noise", level) for level in levels("noise")]
        check_smooth([f.albedo_psnr for f in fits], "noise")
        noise = [f.noise_rms for f in fits]
        assert np.all(np.diff(noise) > 0), noise


@pytest.mark.xdist_group("stress_outliers")
class TestOutlierPixels:
    """0-20 % of the samples replaced by shadows (x 0-0.2) or highlights (x 3-5), 0.5 % noise.

    An outlier lands directly in the albedo of its vertex (a vertex has 2.5 samples on
    average: nothing to outvote it), so the albedo PSNR over all vertices falls fast (measured
    28.2, 22.1, 16.5, 12.4, 10.7 dB); the bounds are on the vertices none of whose samples is
    an outlier: >= 25 dB up to 5 %, >= 23 dB at 10 %, >= 21 dB at 20 % (measured 28.2, 28.0,
    27.9, 26.3, 23.9), and on the lights (irradiance error <= 0.25, measured 0.09-0.13).
    """

    BOUNDS: ClassVar[dict[float, float]] = {0.0: 25.0, 0.02: 25.0, 0.05: 25.0, 0.1: 23.0, 0.2: 21.0}

    @pytest.mark.parametrize(("level", "bound"), params("outliers", BOUNDS, "inlier-albedo"))
    def test_level(self, corpus: Corpus, report, level: float, bound: float) -> None:
        f = corpus.sweep("outliers", level)
        report("outliers", pct(level), f)
        check_finite(f)
        assert f.extra["untouched_psnr"] >= bound, f.extra
        assert f.albedo_psnr >= 8.0, f.albedo_psnr  # all vertices, outliers' included
        assert f.light_error <= MAX_LIGHT_ERROR, f.light_error
        # the residual of the inlier samples: <= 6 % + 1.5 x the outlier fraction (relative)
        assert f.extra["inlier_rmse_rel"] <= 0.06 + 1.5 * level, f.extra

    def test_degrades_smoothly(self, corpus: Corpus) -> None:
        """Both PSNRs fall monotonically (1 dB slack) with the outlier fraction."""
        fits = [corpus.sweep("outliers", level) for level in levels("outliers")]
        check_smooth([f.extra["untouched_psnr"] for f in fits], "outliers, untouched vertices")
        check_smooth([f.albedo_psnr for f in fits], "outliers, all vertices")


@pytest.mark.xdist_group("stress_interreflection")
class TestUnmodelledInterreflection:
    """One-bounce indirect light the model lacks, alpha x (albedo x blocked fraction x mean
    radiance of the photo): alpha = 1 adds 3.4 % to the mean observation.

    Bounds: albedo PSNR >= 25 dB at alpha 0.5, >= 23.5 dB at 1, >= 20 dB at 2 (measured 27.7,
    26.0, 22.8); fit RMSE <= clean RMSE + 1.5 x the added light's RMS.
    """

    BOUNDS: ClassVar[dict[float, float]] = {0.0: 25.0, 0.5: 25.0, 1.0: 23.5, 2.0: 20.0}

    @pytest.mark.parametrize(
        ("level", "bound"), params("interreflection", BOUNDS, "albedo", fmt=lambda a: f"{a:g}")
    )
    def test_level(self, corpus: Corpus, report, level: float, bound: float) -> None:
        f = corpus.sweep("interreflection", level)
        report("interreflection", f"alpha {level:g}", f)
        check_finite(f)
        assert f.albedo_psnr >= bound, f.albedo_psnr
        assert f.light_error <= MAX_LIGHT_ERROR, f.light_error
        assert f.rmse <= corpus.clean().rmse + 1.5 * f.noise_rms, (f.rmse, f.noise_rms)

    def test_degrades_smoothly(self, corpus: Corpus) -> None:
        fits = [corpus.sweep("interreflection", level) for level in levels("interreflection")]
        check_smooth([f.albedo_psnr for f in fits], "interreflection")


@pytest.mark.xdist_group("stress_normals")
class TestPerturbedNormals:
    """The transport built with every normal tilted by 0-10 degrees (visibility recomputed);
    the observations from the true geometry.

    Bounds: albedo PSNR >= 25 dB at 2 degrees, >= 23.5 at 5, >= 20.5 at 10 (measured 27.6,
    26.1, 23.1); fit RMSE <= 8 % of the mean observation up to 5 degrees, 22 % at 10
    (measured 4.9 %, 6.5 %, 15.9 %). Level 0 rebuilds the transport from the true normals and
    must give the clean fit (albedo PSNR within 0.3 dB).
    """

    BOUNDS: ClassVar[dict[float, float]] = {0.0: 25.0, 2.0: 25.0, 5.0: 23.5, 10.0: 20.5}
    RMSE: ClassVar[dict[float, float]] = {0.0: 0.08, 2.0: 0.08, 5.0: 0.08, 10.0: 0.22}

    @pytest.mark.parametrize(
        ("level", "bound"), params("normals", BOUNDS, "albedo", fmt=lambda d: f"{d:g}deg")
    )
    def test_level(self, corpus: Corpus, report, level: float, bound: float) -> None:
        f = corpus.sweep("normals", level)
        report("normals", f"{level:g} deg", f)
        check_finite(f)
        assert f.albedo_psnr >= bound, f.albedo_psnr
        assert f.light_error <= MAX_LIGHT_ERROR, f.light_error
        assert f.rmse <= self.RMSE[level] * corpus.scene.clean.mean(), f.rmse
        if level == 0:  # views from the camera centres in float64: not bit for bit
            assert abs(f.albedo_psnr - corpus.clean().albedo_psnr) <= 0.3, f.albedo_psnr

    def test_degrades_smoothly(self, corpus: Corpus) -> None:
        fits = [corpus.sweep("normals", level) for level in levels("normals")]
        check_smooth([f.albedo_psnr for f in fits], "normals")
        rmse = [f.rmse for f in fits]
        assert np.all(np.diff(rmse) >= -0.1 * rmse[0]), rmse


@pytest.mark.xdist_group("stress_jitter")
class TestJitteredVertices:
    """Vertices moved by 0-1 % of the bounding-box diagonal (RMS) for the transport (normals
    and visibility recomputed: a median normal change of 0.5, 2.6, 5.2 degrees).

    Bounds: albedo PSNR >= 25 dB at 0.1 %, >= 23.5 dB at 0.5 %, >= 19.5 dB at 1 % (measured
    28.1, 26.3, 22.4); fit RMSE <= 8 % of the mean observation up to 0.5 %, 15 % at 1 %
    (measured 4.4 %, 5.6 %, 10.1 %).
    """

    BOUNDS: ClassVar[dict[float, float]] = {0.0: 25.0, 0.001: 25.0, 0.005: 23.5, 0.01: 19.5}
    RMSE: ClassVar[dict[float, float]] = {0.0: 0.08, 0.001: 0.08, 0.005: 0.08, 0.01: 0.15}

    @pytest.mark.parametrize(("level", "bound"), params("jitter", BOUNDS, "albedo"))
    def test_level(self, corpus: Corpus, report, level: float, bound: float) -> None:
        f = corpus.sweep("jitter", level)
        report("jitter", pct(level), f)
        check_finite(f)
        assert f.albedo_psnr >= bound, f.albedo_psnr
        assert f.light_error <= MAX_LIGHT_ERROR, f.light_error
        assert f.rmse <= self.RMSE[level] * corpus.scene.clean.mean(), f.rmse

    def test_degrades_smoothly(self, corpus: Corpus) -> None:
        fits = [corpus.sweep("jitter", level) for level in levels("jitter")]
        check_smooth([f.albedo_psnr for f in fits], "jitter")


# --------------------------------------------------------------------------------------------
# Exposure
# --------------------------------------------------------------------------------------------


@pytest.mark.xdist_group("stress_exposure")
class TestDarkPhotos:
    """Photos 0 and 1 scaled by 1e-2-1e-4 before 8-bit quantisation (white: the brightest
    clean sample; all photos quantised).

    At 1e-2, 35 % of their samples quantise to 0 and their lights come out 0.64 x as bright as
    ``factor`` x the truth (rounding down): bound [0.4, 1.5]. At 1e-3 and below every dark
    sample is 0 and their lights must be exactly 0. Bounds: albedo PSNR >= 22 dB at 1e-2,
    >= 20 dB below (measured 24.8, 22.4, 22.4); the other photos' irradiance error <= 0.25
    (measured 0.12-0.15).
    """

    BOUNDS: ClassVar[dict[float, float]] = {1e-2: 22.0, 1e-3: 20.0, 1e-4: 20.0}

    @pytest.mark.parametrize(
        ("level", "bound"), params("dark", BOUNDS, "albedo", fmt=lambda s: f"x{s:g}")
    )
    def test_level(self, corpus: Corpus, report, level: float, bound: float) -> None:
        f = corpus.sweep("dark", level)
        report("dark", f"x {level:g}", f)
        check_finite(f)
        assert f.albedo_psnr >= bound, f.albedo_psnr
        assert f.extra["light_error_others"] <= MAX_LIGHT_ERROR, f.extra
        if f.extra["zero_fraction"] == 1.0:
            assert np.all(f.result.light[list(cases.STRESSED_PHOTOS)] == 0)
        else:
            assert 0.4 <= f.extra["dark_light_ratio"] <= 1.5, f.extra
        # the fit of the bright photos is unharmed: RMSE <= 2 x the clean fit's
        bright = [i for i in range(corpus.scene.n_photos) if i not in cases.STRESSED_PHOTOS]
        assert f.result.photo_rmse[bright].mean() <= 2 * corpus.clean().result.photo_rmse.mean()

    @full_only
    def test_degrades_smoothly(self, corpus: Corpus) -> None:
        fits = [corpus.sweep("dark", level) for level in levels("dark")]
        check_smooth([f.albedo_psnr for f in fits], "dark")

    @full_only
    def test_every_photo_dark_keeps_finite(self, corpus: Corpus) -> None:
        """Every photo at 3e-3 before quantisation (5 % of the samples non-zero, green and red
        almost all 0): finite, and the gauge's observed set is not empty."""
        s = corpus.scene
        rgb = quantise(3e-3 * s.clean, float(s.clean.max()))
        res = invert(s.transport, s.samples(rgb), default_options())
        assert not nonfinite(res)
        assert res.observed.any()

    @full_only
    @pytest.mark.xfail(
        strict=True,
        reason="a channel with almost no signal (every photo dark, < 1 % of green samples "
        "non-zero): the green light runs away to ~2e3 x the data while every observed "
        "vertex's green albedo is 0, so the gauge (mean albedo 0.5 per channel) fails (the "
        "fit warns and lists it in gauge.unmet_channels; the lights are not bounded yet); "
        "docs/benchmarks.md, stability section",
    )
    def test_every_photo_dark_light_stays_at_data_scale(self, corpus: Corpus) -> None:
        """Per channel, the largest light <= 20 x (largest observation / reference albedo)
        (measured 0.8-1.4 on the clean fit, 1e3 in green here)."""
        s = corpus.scene
        clean = corpus.clean().result
        ratio = clean.light.max(axis=(0, 1, 2)) / (s.clean.max(axis=0) / 0.5)
        assert np.all(ratio <= 20), ratio  # the check holds on healthy data
        rgb = quantise(3e-3 * s.clean, float(s.clean.max()))
        res = invert(s.transport, s.samples(rgb), default_options())
        ratio = res.light.max(axis=(0, 1, 2)) / (np.maximum(rgb.max(axis=0), 1e-300) / 0.5)
        assert np.all(ratio <= 20), ratio

    def test_all_zero_observations(self, corpus: Corpus) -> None:
        """Every observation 0 (black photos): refused with a clear ValueError."""
        s = corpus.scene
        with pytest.raises(ValueError, match="every sample of positive confidence is 0"):
            invert(s.transport, s.samples(np.zeros_like(s.clean)), default_options())

    def test_global_exposure_is_a_gauge(self, corpus: Corpus, report) -> None:
        """Every clean observation x 1e-6: the clean fit up to the scale and rounding.

        Bounds: the two albedos >= 60 dB against each other (measured 123 dB, weights within
        2.3e-5), the same albedo PSNR to 0.5 dB, the lights within 1 % of their peak after the
        1e-6 (measured 1.2e-4).
        """
        s = corpus.scene
        one = corpus.clean()
        tiny = corpus.fit(("exposure", 1e-6), lambda: cases.scaled_exposure(s, 1e-6))
        report("exposure", "x 1e-6", tiny)
        check_finite(tiny)
        both = one.result.observed & tiny.result.observed
        mutual = psnr_hdr(tiny.result.weights[both, 0], one.result.weights[both, 0])
        assert mutual >= 60.0, mutual
        assert abs(tiny.albedo_psnr - one.albedo_psnr) <= 0.5
        diff = np.abs(tiny.result.light / 1e-6 - one.result.light).max()
        assert diff <= 0.01 * one.result.light.max(), diff


@pytest.mark.xdist_group("stress_overexposed")
class TestOverexposedPhotos:
    """Photos 0 and 1 clipped at the level that masks 20-80 % of their samples, whose
    confidence is then 0 (as the samples stage does); 0.5 % noise.

    Bounds: albedo PSNR >= 25 dB at 20 %, >= 23 dB at 50 %, >= 18.5 dB at 80 % (measured 27.8,
    25.5, 21.3); the clipped photos' irradiance error <= 0.16, 0.22, 0.32 (measured 0.12,
    0.16, 0.22); the others' <= 0.25. A photo clipped everywhere is refused with a message
    naming it.
    """

    BOUNDS: ClassVar[dict[float, float]] = {0.2: 25.0, 0.5: 23.0, 0.8: 18.5}
    LIGHT: ClassVar[dict[float, float]] = {0.2: 0.16, 0.5: 0.22, 0.8: 0.32}

    @pytest.mark.parametrize(
        ("level", "bound"), params("overexposed", BOUNDS, "albedo", fmt=lambda f: f"{f:.0%}")
    )
    def test_level(self, corpus: Corpus, report, level: float, bound: float) -> None:
        f = corpus.sweep("overexposed", level)
        report("overexposed", f"{level:.0%} masked", f)
        check_finite(f)
        assert abs(f.extra["masked"] - level) < 0.02, f.extra
        assert f.albedo_psnr >= bound, f.albedo_psnr
        assert f.extra["light_error_clipped"] <= self.LIGHT[level], f.extra
        assert f.extra["light_error_others"] <= MAX_LIGHT_ERROR, f.extra
        floor = corpus.clean().rmse
        assert f.rmse <= 1.3 * math.hypot(floor, f.noise_rms), (f.rmse, floor)

    @full_only
    def test_degrades_smoothly(self, corpus: Corpus) -> None:
        fits = [corpus.sweep("overexposed", level) for level in levels("overexposed")]
        check_smooth([f.albedo_psnr for f in fits], "overexposed")
        errs = [f.extra["light_error_clipped"] for f in fits]
        assert np.all(np.diff(errs) >= -0.02), errs

    def test_photo_clipped_everywhere_is_refused(self, corpus: Corpus) -> None:
        rgb, kappa = cases.clipped_confidence(corpus.scene, 1.0)
        with pytest.raises(ValueError, match=r"photos \[0, 1\] have no sample"):
            invert(corpus.scene.transport, corpus.scene.samples(rgb, kappa), default_options())


# --------------------------------------------------------------------------------------------
# Few or uninformative photos
# --------------------------------------------------------------------------------------------


@pytest.mark.xdist_group("stress_photos")
class TestFewPhotos:
    """One photo, two photos, and all photos under the same light; 1 % noise.

    With one or two photos the light x albedo split is weakly determined, so the bounds are on
    what is recoverable: the re-render error of the fitted views (RMSE <= 2 % of the mean
    observation, measured 0.87 % and 0.98 %; fit RMSE <= 1.5 x noise, measured 0.95 and 0.81),
    not on the albedo. The albedo and the held-out photos predicted from the fitted reflectance
    under their true lights are reported (measured 23.8 / 24.8 dB albedo, 26.4 / 27.2 dB
    held-out PSNR-H after a per-channel scale) and only bounded loosely (>= 15 dB).
    """

    @pytest.mark.parametrize(
        "keep",
        [
            pytest.param([0], id="one-photo-rerender<=2%"),
            pytest.param([0, 4], id="two-photos-rerender<=2%"),
        ],
    )
    def test_few_photos(self, corpus: Corpus, report, keep: list[int]) -> None:
        f = corpus.fit(("photos", tuple(keep)), lambda: cases.few_photos(corpus.scene, keep))
        report(f"{len(keep)} photo(s)", str(keep), f)
        check_finite(f)
        assert f.extra["fitted_view_rel"] <= 0.02, f.extra
        assert f.rmse_over_noise <= 1.5, f.rmse_over_noise
        assert f.albedo_psnr >= 15.0 and f.extra["heldout_psnr"] >= 15.0, f.extra

    def test_same_light_everywhere(self, corpus: Corpus, report) -> None:
        """All 8 photos under one light: finite; the estimated lights agree to an irradiance
        error <= 0.3 against their mean (measured 0.21: each photo sees one side of the object,
        so each map is determined on its own half of the sphere only); albedo PSNR >= 15 dB
        (measured 17.5: less than the 28 of varied lights, one light gives no diversity)."""
        scene = corpus.variant("same_light")
        f = corpus.fit(("same_light", 0), lambda: cases.same_light(scene))
        report("same light", "8 photos", f)
        check_finite(f)
        assert f.extra["light_spread"] <= 0.3, f.extra
        assert f.albedo_psnr >= 15.0, f.albedo_psnr
        assert f.rmse_over_noise <= 5.0, f.rmse_over_noise


# --------------------------------------------------------------------------------------------
# Materials and precision
# --------------------------------------------------------------------------------------------


@pytest.mark.xdist_group("stress_materials")
class TestRareMaterial:
    """A third material on 15 vertices (the others: two materials on two halves), 1 % noise.

    Bounds: finite; no runaway albedo (largest <= 20 x the median, measured 5.8); the two
    well-observed materials' albedo PSNR >= 23 dB (measured 25.7); the rare vertices' PSNR
    (same per-channel scale) >= 12 dB (measured 17.0).
    """

    def test_rare_material(self, corpus: Corpus, report) -> None:
        scene = corpus.variant("rare")
        assert int((scene.material == 2).sum()) == 15
        f = corpus.fit(("rare", 15), lambda: cases.rare_material(scene))
        report("rare material", "15 vertices", f)
        check_finite(f)
        assert f.extra["rare_observed"] >= 10, f.extra
        assert f.extra["max_albedo_ratio"] <= 20.0, f.extra
        assert f.albedo_psnr >= 23.0, f.albedo_psnr
        assert f.extra["rare_psnr"] >= 12.0, f.extra


@pytest.mark.xdist_group("stress_precision")
class TestPrecision:
    """Observations and transport matrix in float32 against float64, 1 % noise.

    Bounds: the two albedos >= 40 dB against each other (measured 76 dB), their PSNRs against
    the truth within 0.5 dB (measured equal to 0.01 dB), the lights within 5 % of their peak
    (measured: weights within 3.9e-3 at worst, lights within 1.4 %: the float32 rounding of
    the input, 6e-8, amplified ~1e5 by 10 iterations of systems of condition 2.7e4).
    """

    def test_float32_against_float64(self, corpus: Corpus, report) -> None:
        s = corpus.scene
        f32 = corpus.fit(("precision", 32), lambda: cases.precision(s, np.float32))
        f64 = corpus.fit(("precision", 64), lambda: cases.precision(s, np.float64))
        report("precision", "float32", f32)
        report("precision", "float64", f64)
        for f in (f32, f64):
            check_finite(f)
        both = f32.result.observed & f64.result.observed
        mutual = albedo_psnr(f32.result.weights[:, 0], f64.result.weights[:, 0], both)["psnr"]
        assert mutual >= 40.0, mutual
        assert abs(f32.albedo_psnr - f64.albedo_psnr) <= 0.5
        diff = np.abs(f32.result.light - f64.result.light).max()
        assert diff <= 0.05 * f64.result.light.max(), diff
        assert f32.result.light.dtype == np.float64  # the solver works in float64 either way


@pytest.mark.xdist_group("stress_free_albedo")
class TestFreeAlbedoRounds:
    """The workflow's last steps, the free albedo and its rounds of lights and albedo
    (``free_albedo``, ``free_albedo_iterations`` 30), on the clean observations, 5 % image
    noise and 10 % outlier pixels.

    Bounds: finite; the gauge met again (mean albedo 0.5 per channel); the rounds ended by
    their rule before the cap, their objective no higher than the free albedo step's; the
    albedo PSNR within 0.5 dB of the fit without the two steps and the irradiance error within
    0.02 of it (measured: 27.90 -> 28.00, 26.93 -> 26.94 and 12.43 -> 12.41 dB; 0.107 ->
    0.103, 0.110 -> 0.109, 0.122 -> 0.122; 4 and 7 rounds, and on the outliers one round,
    undone: it raised the objective by 0.007 %).
    """

    @pytest.mark.parametrize(
        ("kind", "level"), [("clean", 0.0), ("noise", 0.05), ("outliers", 0.1)]
    )
    def test_rounds(self, corpus: Corpus, report, kind: str, level: float) -> None:
        s = corpus.scene
        plain = corpus.clean() if kind == "clean" else corpus.sweep(kind, level)
        rgb = {
            "clean": lambda: s.clean,
            "noise": lambda: cases.noisy_observations(s, level),
            "outliers": lambda: cases.outlier_observations(s, level)[0],
        }[kind]()
        opts = default_options(free_albedo=True, free_albedo_iterations=30)
        f = corpus.fit(("free albedo rounds", kind, level), lambda: fit(s, rgb, options=opts))
        report("free albedo rounds", f"{kind} {pct(level)}", f)
        check_finite(f)
        res = f.result
        np.testing.assert_allclose(res.weights[res.observed, 0].mean(axis=0), 0.5, rtol=1e-6)
        step = res.free_albedo
        assert step["converged"] and 1 <= len(step["rounds"]) < 30, step["rounds"]
        assert step["objective_final"] <= step["objective_after"], step
        assert f.albedo_psnr >= plain.albedo_psnr - 0.5, (f.albedo_psnr, plain.albedo_psnr)
        assert f.light_error <= plain.light_error + 0.02, (f.light_error, plain.light_error)


def test_fast_subset_is_a_subset() -> None:
    """Every fast level is one of the full sweep's, and the full sweep adds levels."""
    for kind, (fast, full) in cases.LEVELS.items():
        assert set(fast) <= set(full), kind
    assert any(len(full) > len(fast) for fast, full in cases.LEVELS.values())
