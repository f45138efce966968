"""The stress cases: each perturbs the base scene at one level and inverts it.

Every function takes the base :class:`~tests.stability.scene.Scene` (and a level) and returns
a :class:`~tests.stability.scene.Fit` whose ``extra`` holds the case's own measures. The
tests (``test_stress.py``) assert on them; run as a script,
``.venv/bin/python -m tests.stability.cases``, this module sweeps every level of every case
and prints the Markdown table of ``docs/benchmarks.md`` (stability section).
"""

from __future__ import annotations

import math
import sys
import time
from collections.abc import Callable
from dataclasses import replace
from typing import Any

import numpy as np
import scipy.sparse as sp

from relight.evaluation import albedo_psnr, light_errors
from relight.inverse import photo_ranges
from relight.mesh import make_mesh
from relight.metrics import psnr_hdr
from relight.transport import Transport

from .scene import (
    TABLE_HEADER,
    Fit,
    Scene,
    build_scene,
    fit,
    interreflection,
    multiplicative_noise,
    outliers,
    predict,
    quantise,
    rebuild_transport,
    rotate_normals,
)

#: The photos made dark or overexposed (2 of the 8).
STRESSED_PHOTOS = (0, 1)

#: Sweep levels of each case: (fast subset, full sweep). The fast subset runs in CI.
LEVELS: dict[str, tuple[tuple[float, ...], tuple[float, ...]]] = {
    "noise": ((0.0, 0.01, 0.05), (0.0, 0.005, 0.01, 0.02, 0.05)),
    "outliers": ((0.0, 0.1), (0.0, 0.02, 0.05, 0.1, 0.2)),
    "interreflection": ((0.0, 1.0), (0.0, 0.5, 1.0, 2.0)),
    "normals": ((0.0, 5.0), (0.0, 2.0, 5.0, 10.0)),
    "jitter": ((0.0, 0.005), (0.0, 0.001, 0.005, 0.01)),
    "dark": ((1e-3,), (1e-2, 1e-3, 1e-4)),
    "overexposed": ((0.5,), (0.2, 0.5, 0.8)),
}


def clean(scene: Scene) -> Fit:
    """The unperturbed observations (the floor every case is compared with)."""
    return fit(scene, scene.clean)


def noisy_observations(scene: Scene, sigma: float) -> np.ndarray:
    """The observations of :func:`noise` (seeded)."""
    return multiplicative_noise(scene.clean, sigma, seed=7)


def outlier_observations(scene: Scene, fraction: float) -> tuple[np.ndarray, np.ndarray]:
    """The observations of :func:`outlier_pixels` and which samples are outliers (seeded)."""
    return outliers(scene.clean, fraction, seed=8)


def noise(scene: Scene, sigma: float) -> Fit:
    """Multiplicative Gaussian image noise of relative RMS ``sigma``."""
    return fit(scene, noisy_observations(scene, sigma))


def outlier_pixels(scene: Scene, fraction: float) -> Fit:
    """``fraction`` of the samples are shadows (x 0-0.2) or highlights (x 3-5); 0.5 % noise."""
    rgb, hit = outlier_observations(scene, fraction)
    f = fit(scene, rgb)
    # the fit against the clean data on the inlier samples: what IRLS should recover
    res = f.result
    w = res.weights[scene.vertex]
    pred = predict(scene.transport, scene.photo, res.light, w)
    inlier = ~hit
    rel = float(np.sqrt(np.mean((pred[inlier] - rgb[inlier]) ** 2)) / np.mean(scene.clean[inlier]))
    # the albedo of the vertices none of whose samples is an outlier
    touched = np.zeros(scene.n_vertices, bool)
    touched[scene.vertex[hit]] = True
    untouched = albedo_psnr(res.weights[:, 0], scene.w_true[:, 0], res.observed & ~touched)
    return replace(
        f,
        extra={
            "inlier_rmse_rel": rel,
            "outliers": int(hit.sum()),
            "untouched_psnr": float(untouched["psnr"]),
            "untouched_vertices": int(untouched["n_vertices"]),
        },
    )


def unmodelled_interreflection(scene: Scene, alpha: float) -> Fit:
    """Indirect light the model lacks (:func:`~tests.stability.scene.interreflection`)."""
    rgb = interreflection(scene, alpha)
    f = fit(scene, rgb)
    added = float(np.mean(rgb - scene.clean) / np.mean(scene.clean))
    return replace(f, extra={"indirect_fraction": added})


def perturbed_normals(scene: Scene, degrees: float) -> Fit:
    """The transport built with every normal tilted by ``degrees`` (observations: true)."""
    normals = rotate_normals(scene.mesh.normals, degrees, seed=9)
    transport = rebuild_transport(scene, normals=normals)
    return fit(scene, scene.clean, transport=transport)


def jittered_vertices(scene: Scene, fraction: float) -> Fit:
    """The transport built from vertices moved by ``fraction`` of the bbox diagonal (RMS)."""
    rng = np.random.default_rng(10)
    sigma = fraction * scene.mesh.diagonal / math.sqrt(3.0)
    moved = scene.mesh.vertices + sigma * rng.normal(size=scene.mesh.vertices.shape)
    transport = rebuild_transport(scene, vertices=moved)
    cos = np.sum(make_mesh(moved, scene.mesh.faces).normals * scene.mesh.normals, axis=1)
    tilt = np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))
    return replace(
        fit(scene, scene.clean, transport=transport),
        extra={"median_normal_change_deg": float(np.median(tilt))},
    )


def same_light(scene: Scene) -> Fit:
    """Every photo under one light (``scene`` must be built with ``same_light=True``).

    ``extra["light_spread"]``: the largest scale-invariant irradiance error of a photo's
    estimated light against the mean of the estimates (0 when they all agree up to scale).
    """
    f = fit(scene, multiplicative_noise(scene.clean, 0.01, seed=11))
    light = f.result.light
    mean = light.mean(axis=0)
    spread = max(light_errors(est, mean)["irradiance_error"] for est in light)
    return replace(f, extra={"light_spread": float(spread)})


def few_photos(scene: Scene, keep: list[int]) -> Fit:
    """Only the photos ``keep``, 1 % noise.

    ``extra``: ``fitted_view_rel`` (the fit's RMSE over the mean observation: the re-render
    error on the fitted views) and ``heldout_rel_*`` (the other photos predicted from the fitted
    reflectance under their true lights, after a per-channel scale: relative RMSE; the
    reflectance the few photos allow).
    """
    sub = scene.photos(keep)
    rgb = multiplicative_noise(sub.clean, 0.01, seed=12)
    f = fit(sub, rgb)
    res = f.result
    fitted_rel = float(res.photo_rmse.mean() / np.mean(rgb))
    others = [i for i in range(scene.n_photos) if i not in keep]
    held = scene.photos(others)
    pred = predict(held.transport, held.photo, held.lights, res.weights[held.vertex])
    seen = res.observed[held.vertex]
    psnr = psnr_hdr(pred[seen], held.clean[seen], scale=True)
    return replace(
        f,
        extra={
            "fitted_view_rel": fitted_rel,
            "heldout_psnr": float(psnr),
            "observed_vertices": int(res.observed.sum()),
        },
    )


def dark_photos(scene: Scene, factor: float) -> Fit:
    """Photos 0 and 1 scaled by ``factor`` before 8-bit quantisation (white: the brightest
    clean sample); every photo is quantised.

    ``extra``: ``dark_light_ratio`` (mean estimated light of the dark photos over their true
    light times ``factor``, relative to the same ratio of the other photos: 1 when the dark
    photos' lights come out ``factor`` times darker), ``zero_fraction`` (dark samples that
    quantised to 0), ``light_error_others`` (mean irradiance error of the other photos).
    """
    white = float(scene.clean.max())
    rgb = quantise(scene.clean, white)
    ranges = photo_ranges(scene.photo, scene.n_photos)
    dark = np.zeros(len(rgb), bool)
    for i in STRESSED_PHOTOS:
        dark[ranges[i]] = True
    rgb[dark] = quantise(factor * scene.clean[dark], white)
    reference = scene.clean.copy()
    reference[dark] *= factor
    f = fit(scene, rgb, reference=reference)
    est = f.result.light.mean(axis=(1, 2, 3)) / scene.lights.mean(axis=(1, 2, 3))
    bright = [i for i in range(scene.n_photos) if i not in STRESSED_PHOTOS]
    ratio = float(np.mean(est[list(STRESSED_PHOTOS)]) / factor / np.mean(est[bright]))
    others = [light_errors(f.result.light[i], scene.lights[i])["irradiance_error"] for i in bright]
    return replace(
        f,
        extra={
            "dark_light_ratio": ratio,
            "zero_fraction": float(np.mean(np.all(rgb[dark] == 0, axis=1))),
            "light_error_others": float(np.mean(others)),
        },
    )


def clipped_confidence(scene: Scene, fraction: float) -> tuple[np.ndarray, np.ndarray]:
    """Photos 0 and 1 clipped at the level that masks ``fraction`` of their samples.

    As the linearise and samples stages do, a sample whose footprint touches a clipped pixel
    gets confidence 0 (its value is the clip level, useless as data).

    Returns
    -------
    rgb : ndarray of shape (P, 3)
    confidence : ndarray of shape (P,)
    """
    rgb = multiplicative_noise(scene.clean, 0.005, seed=13)
    kappa = np.ones(len(rgb))
    ranges = photo_ranges(scene.photo, scene.n_photos)
    for i in STRESSED_PHOTOS:
        sl = ranges[i]
        peak = rgb[sl].max(axis=1)
        level = np.quantile(peak, 1.0 - fraction) if fraction < 1 else -1.0
        clipped = peak >= level
        rgb[sl] = np.minimum(rgb[sl], max(level, 0.0))
        kappa[sl] = np.where(clipped, 0.0, 1.0)
    return rgb, kappa


def overexposed_photos(scene: Scene, fraction: float) -> Fit:
    """Photos 0 and 1 overexposed: ``fraction`` of their samples clipped, confidence 0.

    ``extra``: ``light_error_clipped`` (mean irradiance error of the two photos' lights),
    ``light_error_others``, ``masked`` (fraction of the two photos' samples masked).
    """
    rgb, kappa = clipped_confidence(scene, fraction)
    f = fit(scene, rgb, kappa)
    errs = [
        light_errors(f.result.light[i], scene.lights[i])["irradiance_error"]
        for i in range(scene.n_photos)
    ]
    hit = list(STRESSED_PHOTOS)
    rest = [i for i in range(scene.n_photos) if i not in STRESSED_PHOTOS]
    ranges = photo_ranges(scene.photo, scene.n_photos)
    masked = np.concatenate([kappa[ranges[i]] for i in hit]) == 0
    return replace(
        f,
        extra={
            "light_error_clipped": float(np.mean([errs[i] for i in hit])),
            "light_error_others": float(np.mean([errs[i] for i in rest])),
            "masked": float(masked.mean()),
        },
    )


def rare_material(scene: Scene) -> Fit:
    """A third material on a few vertices (``scene`` built with ``rare_vertices``), 1 % noise.

    The albedo PSNR is over the two well-observed materials; ``extra``: ``rare_psnr`` (over
    the rare vertices, with the same per-channel scale as the others), ``max_albedo_ratio``
    (largest diffuse albedo over the median of the observed vertices, any channel).
    """
    common = scene.material < 2
    f = fit(scene, multiplicative_noise(scene.clean, 0.01, seed=14), mask=common)
    res = f.result
    albedo = res.weights[:, 0]
    scale = np.asarray(albedo_psnr(albedo, scene.w_true[:, 0], res.observed & common)["scale"])
    rare = (scene.material == 2) & res.observed
    rare_psnr = psnr_hdr(albedo[rare] * scale, scene.w_true[rare, 0])
    median = np.median(albedo[res.observed], axis=0)
    ratio = float(np.max(albedo[res.observed] / np.maximum(median, 1e-300)))
    return replace(
        f,
        extra={
            "rare_psnr": float(rare_psnr),
            "max_albedo_ratio": ratio,
            "rare_observed": int(rare.sum()),
        },
    )


def float64_transport(transport: Transport) -> Transport:
    """The same rows with a float64 matrix (the transport stage writes float32)."""
    m = sp.csr_matrix(transport.matrix, dtype=np.float64)
    return Transport(transport.resolution, transport.keep, transport.n_lobes, m)


def precision(scene: Scene, dtype: type[np.floating[Any]]) -> Fit:
    """Observations (and transport matrix) in ``dtype``, 1 % noise."""
    rgb = multiplicative_noise(scene.clean, 0.01, seed=15).astype(dtype)
    transport = scene.transport if dtype == np.float32 else float64_transport(scene.transport)
    return fit(scene, rgb, transport=transport)


def scaled_exposure(scene: Scene, factor: float) -> Fit:
    """Every clean observation times ``factor`` (a global exposure)."""
    return fit(scene, factor * scene.clean, reference=factor * scene.clean)


SWEEPS: dict[str, Callable[[Scene, float], Fit]] = {
    "noise": noise,
    "outliers": outlier_pixels,
    "interreflection": unmodelled_interreflection,
    "normals": perturbed_normals,
    "jitter": jittered_vertices,
    "dark": dark_photos,
    "overexposed": overexposed_photos,
}


def _extra(f: Fit) -> str:
    return ", ".join(
        f"{k} {v:.4g}" if isinstance(v, float) else f"{k} {v}" for k, v in f.extra.items()
    )


def main() -> None:
    """Sweep every case at every level of the full set and print the table."""
    t_all = time.perf_counter()
    base = build_scene()
    print(
        f"base scene: {base.n_vertices} vertices, {len(base.vertex)} samples, "
        f"{base.n_photos} photos, n = {base.resolution}, basis {', '.join(base.basis.names)}\n"
    )
    print(TABLE_HEADER + " extra |")
    rows: list[tuple[str, str, Fit]] = [("clean", "-", clean(base))]
    for kind, fn in SWEEPS.items():
        for level in LEVELS[kind][1]:
            rows.append((kind, f"{level:g}", fn(base, level)))
            print(rows[-1][2].row(kind, f"{level:g}") + f" {_extra(rows[-1][2])} |", flush=True)
    extra_cases: list[tuple[str, str, Callable[[], Fit]]] = [
        ("same light", "1 % noise", lambda: same_light(build_scene(same_light=True))),
        ("one photo", "photo 0", lambda: few_photos(base, [0])),
        ("two photos", "photos 0, 4", lambda: few_photos(base, [0, 4])),
        ("rare material", "15 vertices", lambda: rare_material(build_scene(rare_vertices=15))),
        ("float32", "1 % noise", lambda: precision(base, np.float32)),
        ("float64", "1 % noise", lambda: precision(base, np.float64)),
        ("exposure", "x 1e-6", lambda: scaled_exposure(base, 1e-6)),
    ]
    for name, label, make in extra_cases:
        f = make()
        print(f.row(name, label) + f" {_extra(f)} |", flush=True)
    print(f"\ntotal {time.perf_counter() - t_all:.0f} s", file=sys.stderr)


if __name__ == "__main__":
    main()
