"""The inverse renderer: per-photo lighting and per-vertex reflectance, by alternation.

Haber et al. 2009, section 5; ALGORITHMS.md 5.4. Given the samples (vertex ``x_p``, photo
``i_p``, linear RGB ``y_p``, confidence ``kappa_p``) and their transport rows ``r_pb`` (sparse
Haar rows per basis BRDF, :mod:`relight.transport`), the model is

    y_pc ~ sum_b w[x_p, b, c] <r_pb, L_{i_p, c}>,    w[x, b, c] = sum_m beta[x, m] c[m, b, c],

and :func:`invert` minimises the robust data term over the lighting ``L >= 0`` (one octahedral
map per photo and channel) and the reflectance ``beta, c >= 0`` by alternating

* **A**, per photo and channel, the lighting QP with IRLS restarted from 1
  (:func:`relight.lighting.solve_lighting`, rows ``sum_b w_b r_pb`` carried from the Haar to
  the pixel domain through the Gram);
* **B1**, the per-vertex blending weights (:func:`relight.reflectance.solve_blending`) and
  **B2**, the per-material coefficients (:func:`relight.reflectance.solve_materials`), with
  the IRLS weights of A's final residuals;
* **B3**, the gauge: mean diffuse albedo ``reference_albedo`` in every channel
  (:func:`relight.reflectance.fix_gauge`, the lighting divided by the same factor) and the
  per-material scale (:func:`relight.reflectance.renormalise`);

until the relative decrease of the robust objective falls below ``tol``. The initialisation is
the paper's HSV k-means (:func:`relight.reflectance.hsv_kmeans_init`).
"""

from __future__ import annotations

import enum
import json
import logging
import math
import os
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, TypeVar

import numpy as np
import numpy.typing as npt

from relight import reflectance as refl
from relight.brdf import BRDFBasis
from relight.haar import haar2d, ihaar2d
from relight.lighting import (
    LightingOptions,
    LightingResult,
    irls_weights,
    robust_loss,
    solve_lighting,
)
from relight.mapres import unresolved_lobes
from relight.threads import map_threads
from relight.transport import Transport

__all__ = [
    "InverseOptions",
    "InverseResult",
    "SampleSet",
    "invert",
    "options_from_config",
    "photo_ranges",
    "run_relight",
    "with_unresolved_lobes",
]

log = logging.getLogger(__name__)

Float64Array = npt.NDArray[np.float64]
_R = TypeVar("_R")


@dataclass(kw_only=True)
class InverseOptions:
    """Options of :func:`invert` (the ``inverse:`` block of the workflow config).

    Attributes
    ----------
    n_materials : int
        ``M``, materials found by the HSV k-means initialisation (>= 1).
    max_iterations : int
        Most outer iterations (A, B1, B2, B3), >= 1.
    tol : float
        Stop when the robust objective falls by less than this fraction in one iteration.
    lighting : LightingOptions
        The lighting QP (smoothness, IRLS, solver tolerance and iteration cap). With a
        ``smoothness_grid``, each outer iteration chooses every photo's weight by hold-out
        validation on its green channel and reuses it for red and blue.
    lighting_rows_per_texel : float
        Most samples per photo in the lighting step, as a multiple of the ``n^2`` unknowns of
        a map, drawn at random once (seeded) from those of positive confidence; 0 uses all.
        A few rows per unknown determine the lighting (its cost grows with the rows); the
        material step always uses every sample.
    material_iterations : int
        Rounds of B1, B2, B3 (with IRLS weights from the latest residuals) per lighting step.
        They cost a fraction of a lighting step and let the reflectance settle for the
        lighting before it is re-estimated.
    blend_l1 : float
        Relative L1 weight of the blending weights (:func:`relight.reflectance.solve_blending`).
        0 by default: on the Mitsuba scenes of ``docs/benchmarks.md`` even 1e-3 cost 1.9-3.4 dB
        of albedo PSNR (it shifts the fit along the weakly constrained split between the
        Lambert and the broad lobes) for no gain in relighting.
    reference_albedo : float
        The gauge: the mean diffuse albedo over the observed vertices, every channel.
    specular_fraction : float or tuple of float
        Initial weight of the non-Lambert basis BRDFs relative to the diffuse albedo. With
        several values, the first outer iteration is run from each and the one with the
        lowest robust objective goes on (the others cost one iteration each). The default
        tries 0 and 0.05: on the Mitsuba scenes of ``docs/benchmarks.md`` a diffuse object
        started at 0.05 keeps spurious highlights for many iterations (8 dB of relit PSNR-H),
        and a glossy one started at 0 settles slower; the first iteration's objective tells
        them apart.
    chroma_weighted : bool
        Chroma-weighted HSV features for the k-means (:func:`relight.reflectance.hsv_kmeans_init`).
    seed : int
    min_irradiance : float
        A vertex whose samples' Lambert response to a unit light is at most this fraction of
        the median vertex's is left out (unobserved): its albedo would be the data over ~0.
    max_albedo_ratio : float
        A vertex whose diffuse albedo exceeds this multiple of the median (any channel) is left
        out of the gauge and, at the end, counted as unobserved (filled from its neighbours).
    threads : int
        Lighting solves run at once, each on one BLAS thread; 0 uses every core this process
        may run on. The result does not depend on it.
    extrapolation : bool
        In the material rounds from the second on, after B1 and B2, try the reflectance
        stepped on along the round's change, ``x + s (x - x_0)`` for the materials and the
        blending weights (``x_0`` as the round found them; clipped at 0), and keep it if its
        robust objective under the same lights is lower: the line search of alternating
        least squares (R. Bro, "Multi-way analysis in the food industry", PhD thesis,
        University of Amsterdam, 1998). ``s`` starts at 1, grows 1.5 x after a step taken
        (to at most 16) and halves after one refused (to at least 1). Each try costs two
        objective evaluations (no transport is read); the history records the step of every
        try (``extrapolated``, 0 where refused). Off here, on in the workflow's
        ``config/config.yaml`` (docs/benchmarks.md, "Eleventh session": better relighting on
        the Mitsuba scenes, a worse albedo on the 100K benchmark).
    drop_lobe_share : float
        A specular basis BRDF whose share of the predicted radiance (summed over the used
        samples) stays below this for two outer iterations in a row is dropped: its weights
        are fixed at 0 and its transport rows are no longer read. 0 keeps every lobe. Lambert
        is never dropped.
    unresolved_error : float
        Relative error ``alpha`` of the radiance that the ``unresolved_lobes`` predict. The
        transport at n misplaces the highlights of lobes sharper than its texels, so after the
        alternation one more blending step (B1, which sets each vertex's albedo), with the
        lights and materials fixed, divides each sample's weight by ``1 + (alpha s / tau)^2``:
        ``s`` is that radiance under the converged lights and reflectance (per channel), and
        ``tau`` the residuals' robust scale (1.4826 x their median absolute value over the
        used samples, per channel; at least the smoothed-L1 epsilon). The factor is fixed for
        the step's ``material_iterations`` IRLS rounds. The alternation itself, its lights and
        materials and its history are those of a fit without the option. The step is skipped
        when every unresolved lobe has been dropped (``drop_lobe_share``). 0 (the default)
        skips it.
    unresolved_lobes : tuple of int
        Indices of the basis BRDFs that ``unresolved_error`` applies to (never 0, Lambert);
        :func:`run_relight` fills them in from the basis and the map resolution
        (:func:`relight.mapres.unresolved_lobes`) when they are not given.
    vertex_specular : float
        0 (the default here; 0.01 in the workflow's ``config/config.yaml``) blends only the
        ``n_materials`` k-means materials, the paper's model,
        in which a vertex's blending weights scale its diffuse albedo and its highlights
        together. A positive value appends one pure specular material per non-Lambert basis
        BRDF (:func:`relight.reflectance.lobe_materials`; grey at the start, its colour fitted
        by B2), so that each vertex may add its own amount of each lobe; the value is the
        relative ridge weight on those blending weights
        (:func:`relight.reflectance.solve_blending`'s ``ridge``), which holds a vertex whose
        samples catch no highlight of a lobe near 0 in it. They are added once, after the
        second outer iteration (when ``drop_lobe_share`` has had its two iterations to drop
        a lobe), for the lobes in use whose share of the predicted radiance is at least
        ``vertex_specular_share``, and appended last in basis order, with weight 0. A
        diffuse object thus gets none: per-vertex highlights fitted to its noise cost 3.7 dB
        of relit PSNR-H on eval_diffuse (docs/benchmarks.md, "Seventeenth session").
    vertex_specular_share : float
        The share of the predicted radiance (summed over the used samples, as for
        ``drop_lobe_share``) that a lobe needs after the second iteration to get a pure
        specular material.
    free_albedo : bool
        After the alternation (and the step of ``unresolved_error``), solve each observed
        vertex's diffuse albedo freely per channel, the lights and the specular weights fixed:
        weighted least squares over its samples with their last IRLS weights (and that
        step's factor), at least 0. A blend of a few material colours cannot hold a texture's
        variation in hue, and with the lights fixed a vertex's albedo is a problem of its own.
        The albedo then no longer equals ``beta`` times the materials' (``beta`` and ``c``
        stay those of the alternation); the gauge is met again on the new albedo.
    free_albedo_iterations : int
        With ``free_albedo``, the most rounds that follow its step: each is the lighting step
        (A, for the free albedo and the specular weights as they are), then the free albedo
        again, with the gauge met. They stop when the robust objective falls by less than
        ``tol`` in a round; a round that raises it is undone and ends them. The alternation's
        lights are those that a blend of a few material colours explains best; in these
        rounds they follow the free albedo instead (docs/benchmarks.md, "Twentieth
        session"). 0 (the default here) runs the free albedo step alone; without
        ``free_albedo`` there are no rounds.
    albedo_deblur : bool
        With ``free_albedo``, last, undo the footprint's blur of the free albedo: a sample
        averages its photo over a footprint, so a vertex's samples see a blend of it and its
        1-ring (:mod:`relight.deblur`). The blur per vertex comes from its samples'
        footprints (``SampleSet.footprint_px``, ``footprint_scale``, ``psf_px``), the
        regularisation from each vertex's least-squares variance; the gauge is met again.
        Needs the samples' footprints and the mesh's faces (:func:`invert`'s ``faces``); it
        is skipped, and says so, without them.
    footprint_scale : float
        The samples stage's ``footprint_scale`` that drew the footprints (for
        ``albedo_deblur``).
    psf_px : float
        The photos' point spread, a Gaussian's standard deviation in pixels (for
        ``albedo_deblur``).
    """

    n_materials: int = 3
    max_iterations: int = 10
    tol: float = 1e-3
    lighting: LightingOptions = field(default_factory=LightingOptions)
    lighting_rows_per_texel: float = 8.0
    material_iterations: int = 4
    blend_l1: float = 0.0
    reference_albedo: float = 0.5
    specular_fraction: float | tuple[float, ...] = (0.0, 0.05)
    chroma_weighted: bool = True
    seed: int = 0
    threads: int = 0
    min_irradiance: float = 1e-3
    max_albedo_ratio: float = 100.0
    drop_lobe_share: float = 1e-4
    extrapolation: bool = False
    unresolved_error: float = 0.0
    unresolved_lobes: tuple[int, ...] = ()
    vertex_specular: float = 0.0
    vertex_specular_share: float = 0.01
    free_albedo: bool = False
    free_albedo_iterations: int = 0
    albedo_deblur: bool = False
    footprint_scale: float = 0.5
    psf_px: float = 0.5

    def __post_init__(self) -> None:
        if isinstance(self.lighting, dict):
            self.lighting = LightingOptions(**self.lighting)
        if not isinstance(self.lighting, LightingOptions):
            raise ValueError(f"lighting={self.lighting!r} but expected a LightingOptions")
        for name, low in (
            ("n_materials", 1),
            ("max_iterations", 1),
            ("material_iterations", 1),
            ("seed", 0),
            ("threads", 0),
            ("free_albedo_iterations", 0),
        ):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < low:
                raise ValueError(f"{name}={value!r} but expected an integer >= {low}")
        for name in (
            "tol",
            "blend_l1",
            "reference_albedo",
            "lighting_rows_per_texel",
            "min_irradiance",
            "max_albedo_ratio",
            "drop_lobe_share",
            "unresolved_error",
            "vertex_specular",
            "vertex_specular_share",
            "footprint_scale",
            "psf_px",
        ):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int | float):
                raise ValueError(f"{name}={value!r} but expected a number")
            if not (math.isfinite(value) and value >= 0):
                raise ValueError(f"{name}={value!r} but expected a finite number >= 0")
        if self.reference_albedo <= 0:
            raise ValueError(f"{self.reference_albedo=} but expected > 0")
        if self.footprint_scale <= 0:
            raise ValueError(f"{self.footprint_scale=} but expected > 0")
        starts = self.specular_fraction
        values = list(starts) if isinstance(starts, list | tuple) else [starts]
        if not values or any(
            isinstance(v, bool)
            or not isinstance(v, int | float)
            or not (math.isfinite(v) and v >= 0)
            for v in values
        ):
            raise ValueError(
                f"specular_fraction={starts!r} but expected a finite number >= 0 or a "
                "non-empty list of them"
            )
        self.specular_fraction = (
            tuple(float(v) for v in values) if len(values) > 1 else float(values[0])
        )
        for name in ("chroma_weighted", "extrapolation", "free_albedo", "albedo_deblur"):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(f"{name}={getattr(self, name)!r} but expected a bool")
        lobes = self.unresolved_lobes
        if not isinstance(lobes, list | tuple) or any(
            isinstance(b, bool) or not isinstance(b, int) or b < 1 for b in lobes
        ):
            raise ValueError(
                f"unresolved_lobes={lobes!r} but expected a sequence of basis indices >= 1 "
                "(0 is Lambert)"
            )
        self.unresolved_lobes = tuple(sorted({int(b) for b in lobes}))


def options_from_config(inverse: dict[str, Any], n_materials: int) -> InverseOptions:
    """:class:`InverseOptions` from the workflow's ``inverse:`` block (flat keys, see schema)."""
    cfg = dict(inverse)
    lighting = LightingOptions(
        smoothness=cfg.pop("smoothness", 1e-3),
        irls=cfg.pop("irls", "l1"),
        irls_iterations=cfg.pop("irls_iterations", 2),  # the schema's default
        tol=cfg.pop("qp_tol", 1e-10),
        max_iter=cfg.pop("qp_max_iter", 200),
        smoothness_grid=tuple(cfg.pop("smoothness_grid", ())),
        holdout_fraction=cfg.pop("holdout_fraction", 0.2),
        reweighted_smoothness=cfg.pop("reweighted_smoothness", "first_pass"),
        gram_precision=cfg.pop("gram_precision", "float32"),
        smoothness_huber=cfg.pop("smoothness_huber", 0.0),
    )
    return InverseOptions(n_materials=n_materials, lighting=lighting, **cfg)


@dataclass(frozen=True, kw_only=True)
class SampleSet:
    """The samples the inverse renderer fits, sorted by photo.

    Attributes
    ----------
    vertex : ndarray of shape (P,), int
    photo : ndarray of shape (P,), int
        Non-decreasing photo index in ``[0, n_photos)``.
    rgb : ndarray of shape (P, 3)
        Linear radiance.
    confidence : ndarray of shape (P,)
        ``kappa >= 0``.
    n_vertices, n_photos : int
    footprint_px : ndarray of shape (P,), optional
        Each sample's footprint side in pixels (``samples.npz``), for
        ``InverseOptions.albedo_deblur``; positive where ``confidence > 0``.
    """

    vertex: np.ndarray
    photo: np.ndarray
    rgb: np.ndarray
    confidence: np.ndarray
    n_vertices: int
    n_photos: int
    footprint_px: np.ndarray | None = None

    def __post_init__(self) -> None:
        p = self.vertex.shape[0]
        shapes = (self.vertex.shape, self.photo.shape, self.rgb.shape, self.confidence.shape)
        if shapes != ((p,), (p,), (p, 3), (p,)):
            raise ValueError(
                f"vertex, photo, rgb, confidence shapes {shapes} but expected "
                "(P,), (P,), (P, 3), (P,)"
            )
        if p and (self.vertex.min() < 0 or self.vertex.max() >= self.n_vertices):
            raise ValueError(f"vertex indices outside [0, {self.n_vertices})")
        if p and (np.any(np.diff(self.photo) < 0) or self.photo.min() < 0):
            raise ValueError("photo indices must be non-negative and sorted (non-decreasing)")
        if p and self.photo.max() >= self.n_photos:
            raise ValueError(f"photo indices outside [0, {self.n_photos})")
        used = self.confidence > 0
        if not np.all(np.isfinite(self.confidence)) or np.any(self.confidence < 0):
            raise ValueError("confidence holds negative or non-finite values")
        bad = int(np.count_nonzero(~np.isfinite(self.rgb[used])))
        if bad:
            raise ValueError(f"rgb holds {bad} NaN/Inf value(s) in samples of positive confidence")
        if self.footprint_px is not None:
            fp = np.asarray(self.footprint_px)
            if fp.shape != (p,):
                raise ValueError(f"footprint_px.shape={fp.shape} but expected ({p},)")
            if not np.all(np.isfinite(fp[used])) or np.any(fp[used] <= 0):
                raise ValueError("footprint_px holds values that are not positive and finite")


@dataclass(frozen=True, kw_only=True)
class InverseResult:
    """Result of :func:`invert`.

    Attributes
    ----------
    light : ndarray of shape (I, n, n, 3), float64
        Texel-mean radiance of each photo's world-frame octahedral map, in the gauge below.
    c : ndarray of shape (M, B, 3)
        Material coefficients (each material's largest is 1; ``c[m, 0]`` is its diffuse part).
    beta : ndarray of shape (V, M)
        Blending weights.
    weights : ndarray of shape (V, B, 3)
        Per-vertex basis weights ``beta c``; ``weights[:, 0]`` is the diffuse albedo.
    observed : ndarray of shape (V,), bool
        Vertices with a sample of positive confidence (the others have weights 0).
    labels : ndarray of shape (V,), int
        The initial HSV k-means segmentation (-1: not observed).
    photo_rmse : ndarray of shape (I, 3)
        RMS of ``prediction - observation`` over each photo's samples of positive confidence,
        in the input's radiance units.
    photo_rows : ndarray of shape (I,), int
        Samples of each photo used by the lighting step.
    iterations : int
    converged : bool
        The relative decrease fell below ``tol`` (else ``max_iterations`` was reached).
    history : list of dict
        Per outer iteration: ``objective`` (robust), ``rmse``, ``seconds`` per step, and
        ``lobe_share`` (each basis BRDF's share of the predicted radiance) where it was
        computed (``drop_lobe_share`` or ``vertex_specular`` on, two or more lobes in use).
    lighting : list of dict
        Per photo the last lighting solves' diagnostics (condition, KKT, lambda, rows, RMS).
    gauge : dict
        How the light/albedo scale was fixed.
    seconds : dict of str to float
    lobes_dropped : list of dict
        Each drop of basis BRDFs (``options.drop_lobe_share``): the iteration, the lobe indices
        and their shares of the predicted radiance.
    lobes_below : ndarray of shape (B,), int
        For each basis BRDF in use, the iterations in a row its share has stayed under
        ``options.drop_lobe_share`` (what a resumed fit goes on counting from).
    extrapolation_step : float
        The step ``s`` the next extrapolated try would take (``options.extrapolation``; what a
        resumed fit goes on from).
    start : dict
        With several ``options.specular_fraction`` values: each one, its first iteration's
        robust objective and seconds, and the one chosen; empty otherwise.
    unresolved : dict
        The final blending step of ``options.unresolved_error``: ``alpha``, ``lobes``, the
        robust objective (the samples' own weights) before and after it, and its seconds;
        empty where it did not run.
    free_albedo : dict
        The step of ``options.free_albedo``: ``vertices`` solved, the robust objective
        before and after, ``seconds`` ({} when it did not run); with
        ``options.free_albedo_iterations``, also its ``rounds`` (per round: the robust
        objective after the lights and after the albedo, the RMSE, the vertices freed, the
        seconds, ``discarded`` for a round undone), whether they ``converged`` (met the
        ``tol`` rule, or were stopped by a rise) and the ``objective_final``; with
        ``options.albedo_deblur``, ``deblur``: :func:`relight.deblur.deblur_albedo`'s info,
        the ``vertices`` solved, the robust objective before and after and the ``seconds``
        (or ``skipped`` with the reason).
    vertex_specular : dict
        The pure specular materials of ``options.vertex_specular``: the ``iteration`` after
        which they were decided, their ``lobes`` (basis indices, in the order of the last
        materials of ``c``) and those lobes' ``shares``; empty where not decided.
    """

    light: Float64Array
    c: Float64Array
    beta: Float64Array
    weights: Float64Array
    observed: np.ndarray
    labels: np.ndarray
    photo_rmse: Float64Array
    photo_rows: np.ndarray
    iterations: int
    converged: bool
    history: list[dict[str, Any]]
    lighting: list[dict[str, Any]]
    gauge: dict[str, Any]
    seconds: dict[str, float]
    lobes_dropped: list[dict[str, Any]] = field(default_factory=list)
    lobes_below: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.intp))
    extrapolation_step: float = 1.0
    start: dict[str, Any] = field(default_factory=dict)
    unresolved: dict[str, Any] = field(default_factory=dict)
    vertex_specular: dict[str, Any] = field(default_factory=dict)
    free_albedo: dict[str, Any] = field(default_factory=dict)


def photo_ranges(photo: np.ndarray, n_photos: int) -> list[slice]:
    """Slices of each photo's samples in a photo-sorted sample array."""
    bounds = np.searchsorted(photo, np.arange(n_photos + 1), side="left")
    return [slice(int(bounds[i]), int(bounds[i + 1])) for i in range(n_photos)]


def _map_tasks(fn: Callable[[Any], _R], tasks: Sequence[Any], workers: int) -> list[_R]:
    """:func:`relight.threads.map_threads`, for independent per-photo work.

    Used for the lighting solves (each photo and channel warm-starts from its own previous
    map), the basis radiances and the reweighting (each photo writes its own rows; scipy's
    sparse products release the GIL). So the result does not depend on ``workers``.
    """
    return map_threads(fn, tasks, workers)


def _plausible(albedo: Float64Array, valid: np.ndarray, ratio: float) -> np.ndarray:
    """``valid`` less the vertices whose diffuse albedo (V, 3) exceeds ``ratio`` x the median.

    The median is over ``valid``, per channel. A vertex that sees only texels the lighting
    left at 0 fits any albedo (data over ~0); one such vertex can outweigh all others in the
    mean that fixes the gauge (measured on Liberty: one vertex at 1e18 x the median scaled
    every light by 1e14).
    """
    if not valid.any():
        return valid
    median = np.median(albedo[valid], axis=0)
    runaway = (albedo > ratio * np.maximum(median, 1e-300)).any(axis=1)
    return np.asarray(valid & ~runaway)


def _lighting_subset(confidence: np.ndarray, limit: int, rng: np.random.Generator) -> np.ndarray:
    used = np.flatnonzero(confidence > 0)
    if limit and used.size > limit:
        used = np.sort(rng.choice(used, size=limit, replace=False))
    return used


def _irls_all(
    r: Float64Array, kappa: np.ndarray, y: np.ndarray, options: LightingOptions
) -> tuple[Float64Array, Float64Array]:
    """IRLS weights and robust losses of one photo's residuals (m, 3), per channel."""
    used = kappa > 0
    omega = np.zeros_like(r)
    loss = np.zeros_like(r)
    for ch in range(3):
        eps = _epsilon(y[used, ch], options)
        omega[:, ch] = irls_weights(r[:, ch], used, options, eps)
        loss[:, ch] = robust_loss(r[:, ch], used, options, eps)
    return omega, loss


def _epsilon(y_used: np.ndarray, options: LightingOptions) -> float:
    abs_y = np.abs(y_used)
    typical = float(np.median(abs_y)) if abs_y.size else 1.0
    typical = typical or (float(abs_y.max()) if abs_y.size else 1.0) or 1.0
    return options.l1_epsilon * typical


def invert(
    transport: Transport,
    samples: SampleSet,
    options: InverseOptions | None = None,
    *,
    progress: Callable[[dict[str, Any]], None] | None = None,
    faces: np.ndarray | None = None,
) -> InverseResult:
    """Fit per-photo lighting and per-vertex reflectance to the samples.

    Parameters
    ----------
    transport : Transport
        Rows of every sample (same order as ``samples``), ``n_lobes`` basis BRDFs with the
        Lambert BRDF first.
    samples : SampleSet
    options : InverseOptions, optional
    progress : callable, optional
        Called with each iteration's history entry.
    faces : ndarray of shape (F, 3), int, optional
        The mesh's triangles over the samples' vertices, for ``options.albedo_deblur``.

    Returns
    -------
    InverseResult

    Raises
    ------
    ValueError
        If the transport and samples disagree in size, no sample has positive confidence, a
        photo has none (its lighting would be undetermined; drop it first), or
        ``options.unresolved_lobes`` names a basis BRDF the transport does not have.
    """
    opts = InverseOptions() if options is None else options
    setup = _prepare(transport, samples, opts)
    starts = opts.specular_fraction
    if not isinstance(starts, tuple):
        result = _invert(transport, samples, opts, setup, progress=progress, faces=faces)
        return _with_setup_seconds(result, setup)
    probes = [
        _invert(
            transport,
            samples,
            replace(opts, specular_fraction=f, max_iterations=1),
            setup,
            final_step=opts.max_iterations == 1,
            faces=faces,
        )
        for f in starts
    ]
    objectives = [r.history[-1]["objective"] for r in probes]
    best = int(np.argmin(objectives))
    log.info(
        "inverse: first iteration from specular_fraction %s: robust objective %s; going on from %g",
        ", ".join(f"{f:g}" for f in starts),
        ", ".join(f"{v:.6g}" for v in objectives),
        starts[best],
    )
    start = {
        "specular_fraction": list(starts),
        "objective": objectives,
        "chosen": starts[best],
        "seconds": [round(r.seconds["total"], 3) for r in probes],
    }
    chosen = replace(opts, specular_fraction=starts[best])
    if progress is not None:
        progress(probes[best].history[-1])
    others = sum(r.seconds["total"] for k, r in enumerate(probes) if k != best)
    if opts.max_iterations == 1:
        result = probes[best]
    else:
        result = _invert(
            transport, samples, chosen, setup, progress=progress, resume=probes[best], faces=faces
        )
    result = _with_setup_seconds(result, setup)
    seconds = dict(result.seconds)
    seconds["total"] += others
    return replace(result, start=start, seconds=seconds)


def _with_setup_seconds(result: InverseResult, setup: _Setup) -> InverseResult:
    """The set-up's seconds added, once, to ``init`` and ``total``."""
    seconds = dict(result.seconds)
    seconds["init"] += setup.seconds
    seconds["total"] += setup.seconds
    return replace(result, seconds=seconds)


@dataclass(frozen=True, kw_only=True)
class _Setup:
    """What every start of :func:`invert` shares: the data, the row subsets, the k-means."""

    kappa: Float64Array
    used: np.ndarray
    ranges: list[slice]
    vertex: np.ndarray
    lambert: Float64Array
    y: Float64Array
    y_scale: float
    subsets: list[np.ndarray]
    per_photo: list[Transport]
    light_rows: list[Transport]
    valid: np.ndarray
    labels: np.ndarray
    cluster_colours: Float64Array
    seconds: float


def _prepare(transport: Transport, samples: SampleSet, opts: InverseOptions) -> _Setup:
    """Check the data, leave out what cannot be fitted, draw the row subsets, run the k-means."""
    t_start = time.perf_counter()
    p_total = samples.vertex.shape[0]
    if transport.n_samples != p_total:
        raise ValueError(
            f"transport has {transport.n_samples} samples but samples has {p_total}: expected "
            "the transport of exactly these samples"
        )
    n = transport.resolution
    n_v = samples.n_vertices
    n_i = samples.n_photos
    if opts.unresolved_lobes and max(opts.unresolved_lobes) >= transport.n_lobes:
        raise ValueError(
            f"unresolved_lobes={opts.unresolved_lobes} but the transport has "
            f"{transport.n_lobes} basis BRDFs (indices 1..{transport.n_lobes - 1})"
        )
    kappa = samples.confidence.astype(np.float64)
    used = kappa > 0
    if not used.any():
        raise ValueError("no sample has positive confidence: nothing to fit")
    ranges = photo_ranges(samples.photo, n_i)
    empty = [i for i, sl in enumerate(ranges) if not used[sl].any()]
    if empty:
        raise ValueError(
            f"photos {empty} have no sample of positive confidence: their lighting is "
            "undetermined (leave them out)"
        )
    vertex = samples.vertex.astype(np.intp)
    # A vertex that sees almost none of the sphere (its samples' Lambert response to a unit
    # light is tiny: deep in a crevice, or occluded by geometry the camera missed) has an albedo
    # the data cannot set: y / ~0. Its samples are left out and it counts as unobserved (filled
    # from its neighbours later); kept, such vertices take huge albedos and, through the gauge
    # on the mean albedo, scale every light by as much (tests/test_inverse.py makes six).
    ones_hat = haar2d(np.ones((1, n, n)))[0].reshape(n * n)
    response = np.asarray(transport.matrix @ ones_hat).reshape(p_total, transport.n_lobes)
    lambert = np.zeros(n_v)
    np.maximum.at(lambert, vertex, response[:, 0])
    seen = np.zeros(n_v, dtype=bool)
    seen[vertex[used]] = True
    floor = opts.min_irradiance * float(np.median(lambert[seen]))
    weak = seen & (lambert <= floor)
    if weak.any():
        kappa = np.where(weak[vertex], 0.0, kappa)
        used = kappa > 0
        log.warning(
            "inverse: %d of %d seen vertices see almost none of the sphere (unit-light response "
            "<= %.3g x the median): their samples are left out",
            int(weak.sum()),
            int(seen.sum()),
            opts.min_irradiance,
        )
        empty = [i for i, sl in enumerate(ranges) if not used[sl].any()]
        if empty:
            raise ValueError(
                f"photos {empty} have samples only on vertices that see almost none of the "
                "sphere: their lighting is undetermined (leave them out)"
            )
    if not np.any(samples.rgb[used] > 0):
        raise ValueError("every sample of positive confidence is 0 (black photos?): nothing to fit")
    # Work in units where the median observation is 1 (ALGORITHMS.md 8.4); undone at the end.
    y_scale = float(np.median(samples.rgb[used])) or float(np.abs(samples.rgb[used]).max()) or 1.0
    y = np.where(used[:, None], samples.rgb / y_scale, 0.0).astype(np.float64)
    rng = np.random.default_rng(opts.seed)
    per_photo = [transport.subset(sl) for sl in ranges]
    limit = math.ceil(opts.lighting_rows_per_texel * n * n)
    subsets = [_lighting_subset(kappa[sl], limit, rng) for sl in ranges]
    light_rows = [
        t if len(sub) == t.n_samples else t.subset(sub)
        for t, sub in zip(per_photo, subsets, strict=True)
    ]
    n_rows = np.array([len(sub) for sub in subsets])
    n_avail = np.array([int(np.count_nonzero(kappa[sl] > 0)) for sl in ranges])
    if np.any(n_rows < n_avail):
        log.info(
            "inverse: the lighting step reads %d of %d samples (at most %g per unknown of a "
            "map, lighting_rows_per_texel); the material step reads all",
            int(n_rows.sum()),
            int(n_avail.sum()),
            opts.lighting_rows_per_texel,
        )
    # The initialisation (ALGORITHMS.md 5.7): the paper's HSV k-means on per-vertex colours.
    colours, valid = refl.vertex_mean_colours(vertex, y, kappa, n_v)
    labels, _, cluster_colours = refl.hsv_kmeans_init(
        colours, valid, opts.n_materials, seed=opts.seed, chroma_weighted=opts.chroma_weighted
    )
    log.info(
        "inverse: %d samples, %d vertices (%d observed), %d photos, n = %d, %d lobes, "
        "%d materials from k-means",
        p_total,
        n_v,
        int(valid.sum()),
        n_i,
        n,
        transport.n_lobes,
        cluster_colours.shape[0],
    )
    return _Setup(
        kappa=kappa,
        used=used,
        ranges=ranges,
        vertex=vertex,
        lambert=lambert,
        y=y,
        y_scale=y_scale,
        subsets=subsets,
        per_photo=per_photo,
        light_rows=light_rows,
        valid=valid,
        labels=labels,
        cluster_colours=cluster_colours,
        seconds=time.perf_counter() - t_start,
    )


class _Kept:
    """Copies of one outer iteration's state, restored if the next one raises the objective."""

    def __init__(
        self,
        iteration: int,
        light: np.ndarray,
        a: np.ndarray,
        c: np.ndarray,
        beta: np.ndarray,
        total_scale: np.ndarray,
        below: np.ndarray,
        diagnostics: list[dict[str, Any]],
        active: np.ndarray,
    ) -> None:
        self.iteration = iteration
        self.active = active.copy()
        self._state = (
            light.copy(),
            a.copy(),
            c.copy(),
            beta.copy(),
            total_scale.copy(),
            below.copy(),
            [dict(d) for d in diagnostics],
        )

    def same_structure(self, c: np.ndarray, active: np.ndarray) -> bool:
        """Whether the materials and the lobes in use are still those of the copy."""
        return c.shape == self._state[2].shape and np.array_equal(active, self.active)

    def restore(self) -> tuple[Any, ...]:
        """The copied light, a, c, beta, total scale, lobe counters and lighting diagnostics."""
        return self._state


def _invert(
    transport: Transport,
    samples: SampleSet,
    opts: InverseOptions,
    setup: _Setup,
    *,
    progress: Callable[[dict[str, Any]], None] | None = None,
    resume: InverseResult | None = None,
    final_step: bool = True,
    faces: np.ndarray | None = None,
) -> InverseResult:
    """:func:`invert` from one start; ``resume``: go on from that result's iterations.

    ``final_step``: run the blending step of ``options.unresolved_error`` after the
    alternation (a start that another fit goes on from does not).

    Going on takes the result's lights, materials, blending weights, history, gauge, lobes in
    use and lobe-drop counts, so the iterations that follow are those of an unbroken run.
    ``setup`` (:func:`_prepare`) is shared by every start; its seconds are not counted here
    (:func:`invert` adds them once).
    """
    t_start = time.perf_counter()
    p_total = samples.vertex.shape[0]
    n = transport.resolution
    n_b = transport.n_lobes
    n_v = samples.n_vertices
    n_i = samples.n_photos
    kappa, used, ranges, vertex = setup.kappa, setup.used, setup.ranges, setup.vertex
    y, y_scale, subsets = setup.y, setup.y_scale, setup.subsets
    per_photo_all, light_rows_all = setup.per_photo, setup.light_rows
    # The basis BRDFs in use (options.drop_lobe_share) and the rows of just those.
    active = np.arange(n_b)
    below = np.zeros(n_b, dtype=np.intp)
    lobes_dropped: list[dict[str, Any]] = []
    per_photo, light_rows = per_photo_all, light_rows_all
    workers = opts.threads or len(os.sched_getaffinity(0))
    seconds = {
        "init": 0.0,
        "lighting": 0.0,
        "basis": 0.0,
        "blending": 0.0,
        "materials": 0.0,
        "extrapolation": 0.0,
    }

    # ---- initialisation (ALGORITHMS.md 5.7) ---------------------------------------------
    t0 = time.perf_counter()
    labels = setup.labels
    observed = setup.valid.copy()
    light = np.zeros((n_i, n, n, 3))
    if resume is None:
        c, beta = refl.initial_materials(
            labels,
            setup.cluster_colours,
            np.pi * setup.lambert,
            basis_size=n_b,
            specular_fraction=float(opts.specular_fraction),  # type: ignore[arg-type]
        )
    else:  # the state after resume's iterations (its gauge and lobes in use included)
        c, beta, labels = resume.c.copy(), resume.beta.copy(), resume.labels
        light = resume.light / y_scale
        lobes_dropped = [dict(d) for d in resume.lobes_dropped]
        gone = {int(b) for d in lobes_dropped for b in d["lobes"]}
        active = np.array([b for b in range(n_b) if b not in gone], dtype=np.intp)
        if len(active) < n_b:
            per_photo = [t.lobes(active) for t in per_photo_all]
            light_rows = [t.lobes(active) for t in light_rows_all]
        if resume.lobes_below.shape == (n_b,):
            below = resume.lobes_below.copy()
    # The pure specular materials of options.vertex_specular, last, one per lobe in
    # ``specular["lobes"]``; decided once, after the second iteration.
    specular: dict[str, Any] = dict(resume.vertex_specular) if resume is not None else {}
    ridge: Float64Array | None = None
    free: np.ndarray | None = None

    def specular_structure() -> tuple[Float64Array | None, np.ndarray | None]:
        """B1's ridge and B2's free coefficients for the pure specular materials."""
        lobes_ = specular.get("lobes", [])
        if not lobes_:
            return None, None
        m0 = c.shape[0] - len(lobes_)
        ridge_ = np.zeros(c.shape[0])
        ridge_[m0:] = opts.vertex_specular
        free_ = np.ones((c.shape[0], n_b), dtype=bool)
        free_[m0:] = refl.lobe_materials(n_b)[1][[b - 1 for b in lobes_]]
        return ridge_, free_

    ridge, free = specular_structure()
    seconds["init"] = time.perf_counter() - t0

    history: list[dict[str, Any]] = []
    diagnostics: list[dict[str, Any]] = [{} for _ in range(n_i)]
    total_scale = np.ones(3)
    first_iteration = 1
    if resume is not None:
        history = [dict(h) for h in resume.history]
        diagnostics = [dict(d) for d in resume.lighting]
        total_scale = np.array(resume.gauge["light_scale_applied"], dtype=np.float64)
        first_iteration = resume.iterations + 1
        for key in seconds:
            seconds[key] += resume.seconds.get(key, 0.0)
    weights_pc = np.zeros((p_total, 3))
    a = np.zeros((p_total, n_b, 3), dtype=np.float32)

    def residual(sl: slice, w_: Float64Array) -> Float64Array:
        """Prediction minus observation (m, 3) of one photo's samples."""
        return np.asarray(np.einsum("pbc,pbc->pc", a[sl], w_[vertex[sl]]) - y[sl])

    def robust(w_: Float64Array) -> tuple[float, float]:
        """The robust objective and the sum of squared residuals over the used samples."""
        total, sq_ = 0.0, 0.0
        for sl_ in ranges:
            r_ = residual(sl_, w_)
            _, loss = _irls_all(r_, kappa[sl_], y[sl_], opts.lighting)
            total += float(np.sum(kappa[sl_, None] * loss))
            sq_ += float(np.sum((r_[used[sl_]]) ** 2))
        return total, sq_

    def model_error_factor(w_: Float64Array, lobes: np.ndarray) -> npt.NDArray[np.float32]:
        """1 / (1 + (alpha s / tau)^2) per sample and channel (options.unresolved_error)."""
        s_ = np.zeros((p_total, 3), dtype=np.float32)
        r_ = np.zeros((p_total, 3), dtype=np.float32)
        for sl_ in ranges:
            s_[sl_] = np.einsum("pbc,pbc->pc", a[sl_][:, lobes], w_[vertex[sl_]][:, lobes])
            r_[sl_] = np.abs(residual(sl_, w_))
        floor = opts.lighting.l1_epsilon * np.median(np.abs(y[used]), axis=0)
        tau = np.maximum(1.4826 * np.median(r_[used], axis=0), floor)
        return np.asarray(1.0 / (1.0 + (opts.unresolved_error * s_ / tau) ** 2), np.float32)

    def blending_step(weights_: np.ndarray) -> refl.BlendResult:
        """B1 for the current materials, warm-started from the current blending weights."""
        return refl.solve_blending(
            a,
            y,
            weights_,
            vertex,
            c,
            n_v,
            l1=opts.blend_l1,
            beta0=beta,
            workers=workers,
            ridge=ridge,
        )

    def reweight(w_: Float64Array) -> None:
        """Every sample's confidence times the IRLS weight of its current residual."""

        def one(i_: int) -> None:
            sl = ranges[i_]
            omega, _ = _irls_all(residual(sl, w_), kappa[sl], y[sl], opts.lighting)
            weights_pc[sl] = kappa[sl, None] * omega

        _map_tasks(one, range(n_i), workers)

    def lighting_step(w_: Float64Array, first: bool) -> None:
        """A: every photo's lights for the weights ``w_``, into ``light`` and ``diagnostics``."""

        def lighting_task(task: tuple[int, int, LightingOptions]) -> LightingResult:
            i_, ch_, lighting_ = task
            sub_ = subsets[i_]
            sl_ = ranges[i_]
            # Densified once per photo and channel, read by every IRLS pass.
            w_rows = w_[vertex[sl_][sub_], :, ch_][:, active]
            rows = light_rows[i_].combined(w_rows).toarray()
            transform: str | None = "haar"
            if rows.shape[0] < n * n:
                # Fewer rows than texels: synthesising the rows once is cheaper than carrying
                # each pass's Gram to the pixel domain (0.67-0.85 x a solve's time at n = 64
                # with 2 700-2 900 rows; 1.00-1.12 x at n = 32, where there are more rows than
                # texels; bench/lighting_rows.py, docs/benchmarks.md "Sixteenth session").
                rows = ihaar2d(rows.reshape(-1, n, n)).reshape(-1, n * n)
                transform = None
            return solve_lighting(
                rows,
                y[sl_][sub_][:, ch_],
                kappa[sl_][sub_],
                n,
                lighting_,
                x0=light[i_, :, :, ch_],
                transform=transform,
                estimate_condition=first,
            )

        if opts.lighting.smoothness_grid:
            # The smoothness is chosen per photo on green (hold-out validation) and reused
            # for red and blue: a third of the selection's cost.
            green = _map_tasks(lighting_task, [(i, 1, opts.lighting) for i in range(n_i)], workers)
            fixed = [
                replace(opts.lighting, smoothness=r.smoothness, smoothness_grid=()) for r in green
            ]
            others = _map_tasks(
                lighting_task, [(i, ch, fixed[i]) for i in range(n_i) for ch in (0, 2)], workers
            )
            solved = [r for i in range(n_i) for r in (others[2 * i], green[i], others[2 * i + 1])]
        else:
            tasks = [(i, ch, opts.lighting) for i in range(n_i) for ch in range(3)]
            solved = _map_tasks(lighting_task, tasks, workers)
        for i in range(n_i):
            results = solved[3 * i : 3 * i + 3]
            for ch, res in enumerate(results):
                light[i, :, :, ch] = res.light
            diagnostics[i] = {
                "rows": len(subsets[i]),
                "condition": [r.condition for r in results]
                if first
                else diagnostics[i].get("condition"),
                "kkt": [r.kkt for r in results],
                "lambda": [r.lambda_ for r in results],
                "smoothness": [r.smoothness for r in results],
                "qp_iterations": [list(r.iterations) for r in results],
                "gram_refits": [r.gram_refits for r in results],
                "residual_rms": [r.residual_rms * y_scale for r in results],
            }

    def basis_step() -> None:
        """Every sample's radiance per basis BRDF under the current lights, into ``a``."""

        def basis_task(i_: int) -> None:
            light_hat = haar2d(light[i_].transpose(2, 0, 1)).transpose(1, 2, 0)
            if len(active) == n_b:
                a[ranges[i_]] = per_photo[i_].basis_radiance(light_hat)
            else:
                a[ranges[i_], active] = per_photo[i_].basis_radiance(light_hat)

        # One photo per thread: the sparse products release the GIL and write disjoint rows.
        _map_tasks(basis_task, range(n_i), workers)

    previous = history[-1]["objective"] if history else math.inf
    kept: _Kept | None = None  # the last iteration's state, for a rise (Stopping)
    converged = False
    iteration = first_iteration - 1
    # The extrapolation's step (options.extrapolation), carried on by a resumed fit.
    step = 1.0 if resume is None else resume.extrapolation_step
    for iteration in range(first_iteration, opts.max_iterations + 1):
        t_it = time.perf_counter()
        w = refl.vertex_weights(beta, c)
        step_seconds: dict[str, float] = {}

        # ---- A: lighting, per photo and channel -----------------------------------------
        t0 = time.perf_counter()
        lighting_step(w, iteration == 1)
        step_seconds["lighting"] = time.perf_counter() - t0

        # ---- basis radiance and IRLS weights of every sample ----------------------------
        t0 = time.perf_counter()
        basis_step()
        reweight(w)
        step_seconds["basis"] = time.perf_counter() - t0

        # ---- B1, B2, B3: reflectance and gauge, a few rounds for the fixed lighting ------
        step_seconds["blending"] = step_seconds["materials"] = 0.0
        taken: list[float] = []
        for inner in range(opts.material_iterations):
            if inner > 0:  # IRLS weights of the new reflectance's residuals
                t0 = time.perf_counter()
                reweight(refl.vertex_weights(beta, c))
                step_seconds["basis"] += time.perf_counter() - t0
            t0 = time.perf_counter()
            c_start, beta_start = c, beta
            blend = blending_step(weights_pc)
            beta = blend.beta
            step_seconds["blending"] += time.perf_counter() - t0
            t0 = time.perf_counter()
            c, _ = refl.solve_materials(
                a, y, weights_pc, vertex, beta, n_materials=c.shape[0], workers=workers, free=free
            )
            if len(active) < n_b:  # dropped lobes have zero columns: keep them at 0
                c[:, np.setdiff1d(np.arange(n_b), active)] = 0.0
            step_seconds["materials"] += time.perf_counter() - t0
            if opts.extrapolation and inner > 0:  # the last round's change, stepped on
                t0 = time.perf_counter()
                c_e = np.maximum(c + step * (c - c_start), 0.0)
                beta_e = np.maximum(beta + step * (beta - beta_start), 0.0)
                objective_new, _ = robust(refl.vertex_weights(beta, c))
                objective_e, _ = robust(refl.vertex_weights(beta_e, c_e))
                if objective_e < objective_new:
                    c, beta = c_e, beta_e
                    taken.append(step)
                    step = min(1.5 * step, 16.0)
                else:
                    taken.append(0.0)
                    step = max(1.0, step / 2)
                step_seconds["extrapolation"] = (
                    step_seconds.get("extrapolation", 0.0) + time.perf_counter() - t0
                )
            t0 = time.perf_counter()
            c, beta, scale = refl.fix_gauge(
                c,
                beta,
                reference_albedo=opts.reference_albedo,
                valid=_plausible(
                    refl.vertex_weights(beta, c)[:, 0],
                    observed & blend.valid,
                    opts.max_albedo_ratio,
                ),
            )
            c, beta = refl.renormalise(c, beta)
            light /= scale[None, None, None, :]
            a /= scale[None, None, :].astype(np.float32)
            total_scale *= scale
            step_seconds["materials"] += time.perf_counter() - t0

        # ---- drop basis BRDFs that predict (almost) nothing ------------------------------
        w = refl.vertex_weights(beta, c)
        deciding = opts.vertex_specular > 0 and not specular and iteration >= 2
        share = np.zeros(n_b)
        shared = (opts.drop_lobe_share > 0 or deciding) and len(active) > 1
        if shared:
            contribution = np.zeros(n_b)
            for sl in ranges:
                part = np.abs(a[sl] * w[vertex[sl]]) * used[sl, None, None]
                contribution += part.sum(axis=(0, 2))
            share = contribution / max(float(contribution.sum()), np.finfo(float).tiny)
        if opts.drop_lobe_share > 0 and len(active) > 1:
            for b in active[1:]:
                below[b] = below[b] + 1 if share[b] < opts.drop_lobe_share else 0
            drop = [int(b) for b in active[1:] if below[b] >= 2]
            if drop:
                active = np.array([b for b in active if b not in drop])
                c[:, drop] = 0.0
                lobes_now = specular.get("lobes", [])
                m0 = c.shape[0] - len(lobes_now)
                # their pure specular materials are all 0 now: so are those weights
                beta[:, [m0 + j for j, b in enumerate(lobes_now) if b in drop]] = 0.0
                a[:, drop] = 0.0
                w = refl.vertex_weights(beta, c)
                per_photo = [t.lobes(active) for t in per_photo_all]
                light_rows = [t.lobes(active) for t in light_rows_all]
                lobes_dropped.append(
                    {"iteration": iteration, "lobes": drop, "share": share[drop].tolist()}
                )
                log.info(
                    "iteration %d: basis BRDFs %s predict %s of the radiance: dropped, "
                    "%d of %d in use",
                    iteration,
                    drop,
                    ", ".join(f"{v:.2g}" for v in share[drop]),
                    len(active),
                    n_b,
                )

        # ---- pure specular materials (options.vertex_specular), decided once --------------
        if deciding:
            chosen = [int(b) for b in active[1:] if share[b] >= opts.vertex_specular_share]
            specular = {
                "iteration": iteration,
                "lobes": chosen,
                "shares": [float(share[b]) for b in chosen],
            }
            if chosen:  # appended with weight 0: the prediction is unchanged
                c = np.concatenate([c, refl.lobe_materials(n_b)[0][[b - 1 for b in chosen]]])
                beta = np.concatenate([beta, np.zeros((n_v, len(chosen)))], axis=1)
                ridge, free = specular_structure()
            log.info(
                "iteration %d: pure specular materials for basis BRDFs %s (share of the "
                "radiance at least %g)",
                iteration,
                chosen or "none",
                opts.vertex_specular_share,
            )

        # ---- objective ------------------------------------------------------------------
        objective, sq = robust(w)

        rmse = math.sqrt(sq / (3 * int(used.sum()))) * y_scale
        for key, value in step_seconds.items():
            seconds[key] += value
        entry = {
            "iteration": iteration,
            "objective": objective,
            "rmse": rmse,
            "extrapolated": taken,
            "seconds": {k: round(v, 3) for k, v in step_seconds.items()},
            "total_seconds": round(time.perf_counter() - t_it, 3),
        }
        if shared:  # each basis BRDF's share of the predicted radiance (0 for dropped ones)
            entry["lobe_share"] = share.tolist()
        history.append(entry)
        log.info(
            "iteration %d: robust objective %.6g, RMSE %.4g, %.1f s (%s)",
            iteration,
            objective,
            rmse,
            entry["total_seconds"],
            ", ".join(f"{k} {v:.1f}" for k, v in step_seconds.items()),
        )
        if progress is not None:
            progress(entry)
        if math.isfinite(previous) and previous > 0:
            decrease = (previous - objective) / previous
            if 0 <= decrease < opts.tol:
                converged = True
                break
            if decrease < 0 and kept is not None and kept.same_structure(c, active):
                # The rule is met by a rise: the fit ends with the previous iteration's
                # lights and reflectance (Stopping, docs/conventions.md).
                light, a, c, beta, total_scale, below, diagnostics = kept.restore()
                entry["discarded"] = True
                log.warning(
                    "iteration %d: the robust objective rose by %.2g %%: the fit ends with "
                    "iteration %d's lights and reflectance (robust objective %.6g)",
                    iteration,
                    -100 * decrease,
                    kept.iteration,
                    previous,
                )
                converged = True
                break
            if decrease < 0:
                log.warning(
                    "iteration %d: the robust objective rose by %.2g %% (IRLS reweighting, "
                    "with the materials or lobes in use changed)",
                    iteration,
                    -100 * decrease,
                )
        previous = objective
        kept = _Kept(iteration, light, a, c, beta, total_scale, below, diagnostics, active)

    # ---- the unresolved lobes' blending step (options.unresolved_error) -------------------
    unresolved_step: dict[str, Any] = {}
    final_factor: npt.NDArray[np.float32] | None = None
    in_use = np.intersect1d(np.array(opts.unresolved_lobes, dtype=np.intp), active)
    if final_step and opts.unresolved_error > 0 and in_use.size:
        t0 = time.perf_counter()
        w = refl.vertex_weights(beta, c)
        factor = model_error_factor(w, in_use)  # fixed for the step's IRLS rounds
        final_factor = factor
        objective_before, _ = robust(w)
        for _ in range(opts.material_iterations):
            reweight(w)
            beta = blending_step(weights_pc * factor).beta
            w = refl.vertex_weights(beta, c)
        objective_after, _ = robust(w)
        elapsed = time.perf_counter() - t0
        seconds["blending"] += elapsed
        unresolved_step = {
            "alpha": opts.unresolved_error,
            "lobes": [int(b) for b in in_use],
            "objective_before": objective_before,
            "objective_after": objective_after,
            "seconds": round(elapsed, 3),
        }
        log.info(
            "inverse: blending step for the unresolved lobes %s (alpha %g): robust objective "
            "%.6g -> %.6g, %.1f s",
            unresolved_step["lobes"],
            opts.unresolved_error,
            objective_before,
            objective_after,
            elapsed,
        )

    # The final gauge over the vertices that end up fitted (the loop's set can be larger: a
    # vertex whose blending weights all went to 0 is no longer observed).
    fitted = observed & (beta > 0).any(axis=1)
    observed = _plausible(refl.vertex_weights(beta, c)[:, 0], fitted, opts.max_albedo_ratio)
    if (fitted & ~observed).any():
        log.warning(
            "inverse: %d vertices fitted albedos over %g x the median (they see only texels "
            "the fit left dark); they count as unobserved and take their neighbours' values",
            int((fitted & ~observed).sum()),
            opts.max_albedo_ratio,
        )
    c, beta, scale = refl.fix_gauge(c, beta, reference_albedo=opts.reference_albedo, valid=observed)
    c, beta = refl.renormalise(c, beta)
    light /= scale[None, None, None, :]
    a /= scale[None, None, :].astype(np.float32)
    total_scale *= scale
    w = refl.vertex_weights(beta, c)
    albedo_step: dict[str, Any] = {}

    def free_albedo_step(w_: Float64Array) -> tuple[Float64Array, Float64Array, int]:
        """Each observed vertex's Lambert weight by weighted least squares (options.free_albedo).

        Returns the new weights and materials and the number of vertices freed. The gauge is
        met on the new albedo: every weight and material over its mean ``s`` (per channel),
        the lights, ``a`` and the total scale times it (in place).
        """
        reweight(w_)
        k_ = weights_pc if final_factor is None else weights_pc * final_factor
        k_ = np.where(used[:, None], k_, 0.0)
        a0 = a[:, 0].astype(np.float64)
        rest = y - np.einsum("pbc,pbc->pc", a[:, 1:], w_[vertex][:, 1:])
        num = np.stack(
            [np.bincount(vertex, k_[:, ch] * a0[:, ch] * rest[:, ch], n_v) for ch in range(3)], 1
        )
        den = np.stack([np.bincount(vertex, k_[:, ch] * a0[:, ch] ** 2, n_v) for ch in range(3)], 1)
        tiny = np.finfo(np.float64).tiny
        albedo = np.maximum(num / np.maximum(den, tiny), 0.0)
        # the blend's bound on a runaway albedo (max_albedo_ratio)
        free_v = _plausible(albedo, observed & (den > tiny).all(axis=1), opts.max_albedo_ratio)
        out = w_.copy()
        out[free_v, 0] = albedo[free_v]
        out, c_ = meet_gauge(out)
        return out, c_, int(free_v.sum())

    def meet_gauge(out: Float64Array) -> tuple[Float64Array, Float64Array]:
        """The gauge on a new albedo: every weight and material over s, the lights times s."""
        s_ = out[observed, 0].mean(axis=0) / opts.reference_albedo
        s_ = np.where(s_ > 0, s_, 1.0)
        out = out / s_[None, None, :]
        light[...] *= s_[None, None, None, :]
        a[...] *= s_[None, None, :].astype(np.float32)
        total_scale[...] /= s_
        return out, c / s_[None, None, :]

    def deblur_step(w_: Float64Array) -> tuple[Float64Array, Float64Array, dict[str, Any]]:
        """The footprint's blur taken out of the free albedo (options.albedo_deblur)."""
        from relight.deblur import deblur_albedo, footprint_blur

        assert samples.footprint_px is not None and faces is not None
        # The samples' own weights, not the IRLS ones: those of a vertex that the free albedo
        # fits exactly (a vertex seen once) grow without bound and would claim no noise.
        k_ = np.repeat(kappa[:, None], 3, axis=1)
        k_ = k_ if final_factor is None else k_ * final_factor
        k_ = np.where(used[:, None], k_, 0.0)
        a0 = a[:, 0].astype(np.float64)
        den = np.stack([np.bincount(vertex, k_[:, ch] * a0[:, ch] ** 2, n_v) for ch in range(3)], 1)
        r_ = np.concatenate([residual(sl_, w_) for sl_ in ranges])
        s2 = (k_ * r_**2).sum(axis=0) / np.maximum(k_.sum(axis=0), np.finfo(np.float64).tiny)
        members = observed & (den > 0).all(axis=1)
        variance = np.where(members[:, None], s2[None, :] / np.where(den > 0, den, 1.0), 1.0)
        variance = np.maximum(variance, np.finfo(np.float64).tiny)
        fp = np.asarray(samples.footprint_px, dtype=np.float64)
        blur = footprint_blur(
            fp[used],
            vertex[used],
            n_v,
            footprint_scale=opts.footprint_scale,
            psf_px=opts.psf_px,
        )
        new, info = deblur_albedo(w_[:, 0], variance, np.minimum(blur, 0.49), faces, members)
        out = w_.copy()
        out[:, 0] = new
        out, c_ = meet_gauge(out)
        return out, c_, {**info, "vertices": int(members.sum())}

    if final_step and opts.free_albedo and observed.any():
        t0 = time.perf_counter()
        objective_before, _ = robust(w)
        w, c, n_free = free_albedo_step(w)
        objective_after, _ = robust(w)
        elapsed = time.perf_counter() - t0
        seconds["blending"] += elapsed
        albedo_step = {
            "vertices": n_free,
            "objective_before": objective_before,
            "objective_after": objective_after,
            "seconds": round(elapsed, 3),
        }
        log.info(
            "inverse: free albedo of %d vertices: robust objective %.6g -> %.6g, %.1f s",
            n_free,
            objective_before,
            objective_after,
            elapsed,
        )
        # ---- rounds of lighting and the free albedo (options.free_albedo_iterations) ------
        rounds: list[dict[str, Any]] = []
        last = objective_after
        rounds_converged = False
        for round_ in range(1, opts.free_albedo_iterations + 1):
            t_r = time.perf_counter()
            before = (light.copy(), a.copy(), c.copy(), w, total_scale.copy(), list(diagnostics))
            t0 = time.perf_counter()
            lighting_step(w, False)
            seconds["lighting"] += time.perf_counter() - t0
            t0 = time.perf_counter()
            basis_step()
            objective_lights, _ = robust(w)
            seconds["basis"] += time.perf_counter() - t0
            t0 = time.perf_counter()
            w, c, n_free = free_albedo_step(w)
            objective, sq = robust(w)
            seconds["blending"] += time.perf_counter() - t0
            entry = {
                "round": round_,
                "objective_lights": objective_lights,
                "objective": objective,
                "rmse": math.sqrt(sq / (3 * int(used.sum()))) * y_scale,
                "vertices": n_free,
                "total_seconds": round(time.perf_counter() - t_r, 3),
            }
            rounds.append(entry)
            log.info(
                "free albedo round %d: robust objective %.6g after the lights, %.6g after the "
                "albedo, RMSE %.4g, %.1f s",
                round_,
                objective_lights,
                objective,
                entry["rmse"],
                entry["total_seconds"],
            )
            decrease = (last - objective) / last if last > 0 else 0.0
            if decrease < 0:
                light, a, c, w, total_scale, diagnostics = before
                entry["discarded"] = True
                log.warning(
                    "free albedo round %d: the robust objective rose by %.2g %%: the fit ends "
                    "with the round before",
                    round_,
                    -100 * decrease,
                )
                rounds_converged = True
                break
            last = objective
            if decrease < opts.tol:
                rounds_converged = True
                break
        if opts.free_albedo_iterations:
            albedo_step["rounds"] = rounds
            albedo_step["converged"] = rounds_converged
            albedo_step["objective_final"] = last
        # ---- the footprint's blur out of the free albedo (options.albedo_deblur) ----------
        if opts.albedo_deblur and (samples.footprint_px is None or faces is None):
            albedo_step["deblur"] = {"skipped": "no sample footprints or mesh faces given"}
            log.warning("inverse: albedo_deblur skipped: no sample footprints or mesh faces")
        elif opts.albedo_deblur:
            t0 = time.perf_counter()
            objective_before, _ = robust(w)
            w, c, info = deblur_step(w)
            objective_after, _ = robust(w)
            elapsed = time.perf_counter() - t0
            seconds["blending"] += elapsed
            albedo_step["deblur"] = {
                **info,
                "objective_before": objective_before,
                "objective_after": objective_after,
                "seconds": round(elapsed, 3),
            }
            log.info(
                "inverse: footprint deblur of %d vertices (median blur %.3g, detail variance "
                "%s): robust objective %.6g -> %.6g, %.1f s",
                info["vertices"],
                info["median_blur"] if info["median_blur"] is not None else float("nan"),
                ", ".join("-" if t is None else f"{t:.3g}" for t in info["tau2"]),
                objective_before,
                objective_after,
                elapsed,
            )
    if observed.any():
        mean_albedo = w[observed, 0].mean(axis=0)
        unmet = [
            "RGB"[ch]
            for ch in range(3)
            if not math.isclose(float(mean_albedo[ch]), opts.reference_albedo, rel_tol=1e-6)
        ]
        if unmet:
            log.warning(
                "inverse: the gauge (mean albedo %g) is not met in channel(s) %s: mean %s; "
                "such a channel carries (almost) no signal, and its lights are undetermined",
                opts.reference_albedo,
                ", ".join(unmet),
                np.array2string(mean_albedo, precision=3),
            )
            gauge_unmet = unmet
        else:
            gauge_unmet = []
    else:
        gauge_unmet = ["R", "G", "B"]
    photo_rmse = np.zeros((n_i, 3))
    for i, sl in enumerate(ranges):
        r = residual(sl, w)
        photo_rmse[i] = np.sqrt(np.mean(r[used[sl]] ** 2, axis=0)) * y_scale
    seconds["total"] = time.perf_counter() - t_start
    if resume is not None:
        seconds["total"] += resume.seconds["total"]
    gauge = {
        "convention": (
            "mean diffuse albedo (Lambert weight) over the observed vertices equals "
            f"{opts.reference_albedo} in every channel; lighting carries the rest"
        ),
        "reference_albedo": opts.reference_albedo,
        "light_scale_applied": total_scale.tolist(),
        "observation_scale": y_scale,
        "unmet_channels": gauge_unmet,
    }
    return InverseResult(
        light=light * y_scale,
        c=c,
        beta=beta,
        weights=w,
        observed=observed,
        labels=labels,
        photo_rmse=photo_rmse,
        photo_rows=np.array([len(s) for s in subsets]),
        iterations=iteration,
        converged=converged,
        history=history,
        lighting=diagnostics,
        gauge=gauge,
        seconds=seconds,
        lobes_dropped=lobes_dropped,
        lobes_below=below,
        extrapolation_step=step,
        unresolved=unresolved_step,
        vertex_specular=specular,
        free_albedo=albedo_step,
    )


def with_unresolved_lobes(options: InverseOptions, basis: BRDFBasis, n: int) -> InverseOptions:
    """``options`` with ``unresolved_lobes`` filled in from the basis and the map side n.

    With ``unresolved_error > 0`` and no lobes given, they are the basis BRDFs sharper than
    the texels at n (:func:`relight.mapres.unresolved_lobes`; logged); otherwise ``options``
    is returned as it is.
    """
    if options.unresolved_error <= 0 or options.unresolved_lobes:
        return options
    lobes = unresolved_lobes(basis, n)
    log.info(
        "inverse: unresolved_error %g applies to %s (sharper than the texels at n = %d)",
        options.unresolved_error,
        ", ".join(basis.names[b] for b in lobes) or "no basis BRDF",
        n,
    )
    return replace(options, unresolved_lobes=lobes)


def run_relight(
    *,
    mesh: str | Path,
    samples: str | Path,
    transport: str | Path,
    basis: BRDFBasis,
    options: InverseOptions,
    model_out: str | Path,
    materials_out: str | Path,
    metrics_out: str | Path,
) -> InverseResult:
    """The ``relight`` stage: read the inputs, :func:`invert`, write the model and metrics.

    Writes ``model.npz`` (:class:`relight.model.RelightModel`), ``materials.ply`` (the mesh
    with per-vertex linear diffuse albedo ``albedo_r/g/b``, basis weights ``w_<lobe>_<c>``,
    blending weights ``beta_<m>``, ``observed``, and sRGB colours of the albedo for viewers;
    unobserved vertices are filled from their neighbours) and ``metrics.json`` (per-photo
    RMSE, iterations, history, timings, the scale convention), each atomically.
    """
    from relight.imageio import atomic_path
    from relight.linearise import linear_to_srgb
    from relight.mesh import load_mesh, save_mesh_ply
    from relight.model import RelightModel, fill_unobserved
    from relight.samples import load_samples

    mesh_ = load_mesh(mesh)
    data = load_samples(samples)
    rows = Transport.load(transport)
    if rows.n_lobes != len(basis):
        raise ValueError(
            f"{transport} has {rows.n_lobes} basis BRDFs but the scene's basis has "
            f"{len(basis)} ({', '.join(basis.names)}): rerun the transport rule"
        )
    index = rows.sample_index
    if index is None:
        raise ValueError(f"{transport}: no sample_index (not written by the transport rule)")
    names = [str(x) for x in data["photo_names"]]
    photo = data["photo"][index].astype(np.int64)
    present = np.unique(photo)
    remap = np.full(len(names), -1, dtype=np.int64)
    remap[present] = np.arange(len(present))
    dropped = [names[i] for i in range(len(names)) if remap[i] < 0]
    if dropped:
        log.warning("photos without a usable sample are left out: %s", dropped)
    sample_set = SampleSet(
        vertex=data["vertex"][index].astype(np.int64),
        photo=remap[photo],
        rgb=data["rgb"][index].astype(np.float64),
        confidence=data["confidence"][index].astype(np.float64),
        n_vertices=mesh_.n_vertices,
        n_photos=len(present),
        footprint_px=(
            data["footprint_px"][index].astype(np.float64) if "footprint_px" in data else None
        ),
    )
    # metrics.json records the lobes that unresolved_error applied to
    options = with_unresolved_lobes(options, basis, rows.resolution)
    result = invert(rows, sample_set, options, faces=mesh_.faces)
    kept = [names[i] for i in present]
    model = RelightModel(
        light=result.light,
        photo_names=kept,
        weights=result.weights,
        c=result.c,
        beta=result.beta,
        observed=result.observed,
        basis=basis,
        gauge=result.gauge,
    )
    model.save(model_out)

    filled = fill_unobserved(mesh_.faces, result.weights, result.observed)
    extra: dict[str, np.ndarray] = {}
    for ch, key in enumerate("rgb"):
        extra[f"albedo_{key}"] = filled[:, 0, ch]
    for b, lobe in enumerate(basis.names):
        for ch, key in enumerate("rgb"):
            extra[f"w_{lobe}_{key}"] = filled[:, b, ch]
    for m in range(result.beta.shape[1]):
        extra[f"beta_{m}"] = result.beta[:, m]
    extra["observed"] = result.observed.astype(np.float32)
    colours = linear_to_srgb(np.clip(filled[:, 0, :], 0.0, 1.0).astype(np.float32))
    save_mesh_ply(materials_out, mesh_, colors=colours, extra=extra)

    metrics = {
        "photos": {
            name: {
                "rmse": result.photo_rmse[k].tolist(),
                "rmse_mean": float(result.photo_rmse[k].mean()),
                "lighting_rows": int(result.photo_rows[k]),
                "lighting": result.lighting[k],
            }
            for k, name in enumerate(kept)
        },
        "photos_left_out": dropped,
        "rmse_mean": float(result.photo_rmse.mean()),
        "rmse_units": "linear radiance of the input photos (after linearisation)",
        "iterations": result.iterations,
        "converged": result.converged,
        "history": result.history,
        "n_samples": len(index),
        "n_vertices": mesh_.n_vertices,
        "n_observed_vertices": int(result.observed.sum()),
        "n_materials": int(result.c.shape[0]),
        "basis": list(basis.names),
        "materials": result.c.tolist(),
        "resolution": rows.resolution,
        "keep": rows.keep,
        "gauge": result.gauge,
        "lobes_dropped": [
            {**d, "names": [basis.names[b] for b in d["lobes"]]} for d in result.lobes_dropped
        ],
        "start": result.start,
        "unresolved_step": result.unresolved,
        "free_albedo_step": result.free_albedo,
        "vertex_specular": result.vertex_specular,
        "seconds": {k: round(v, 3) for k, v in result.seconds.items()},
        "options": _options_dict(options),
    }
    with atomic_path(metrics_out) as tmp:
        Path(tmp).write_text(json.dumps(metrics, indent=2) + "\n")
    return result


def _options_dict(options: InverseOptions) -> dict[str, Any]:
    from dataclasses import asdict

    out = asdict(options)
    out["lighting"] = {
        k: str(v) if isinstance(v, enum.Enum) else v for k, v in out["lighting"].items()
    }
    return out
