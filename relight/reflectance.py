"""The inverse renderer's reflectance step: materials and per-vertex blending weights.

Pure numpy/scipy kernels, no I/O (ALGORITHMS.md sections 5.2-5.8 and 7.4; Haber et al. 2009,
section 5.2). The reflectance of vertex ``x`` in channel ``c`` is a non-negative combination of
``B`` basis BRDFs with weights ``w[x, b, c]``, and those come from a two-level model of ``M``
materials,

    w[x, b, c] = sum_m beta[x, m] c[m, b, c],      beta >= 0,  c >= 0.

The caller computes, from the transport and the current lighting, for every sample ``p``
(vertex ``vertex[p]``, one photo) and channel ``c`` the radiance ``a[p, b, c]`` that basis BRDF
``b`` with unit weight would give, ``a[p, b, c] = sum_k tau_b[k] V_x[k] L_{i,c}[k]``; the model
is ``y[p, c] ~ sum_b w[vertex[p], b, c] a[p, b, c]`` with per-sample weights ``weights[p, c]``
(confidence times IRLS weight). With the lighting fixed the step minimises

    E(beta, c) = 1/2 sum_{p,c} weights[p, c] (y[p, c] - sum_b w[x_p, b, c] a[p, b, c])^2
                 + lambda sum_{x,m} beta[x, m]

by alternation (ALGORITHMS.md 5.4):

* **B1** :func:`solve_blending`: per vertex an NNLS + L1 problem in ``M`` unknowns, all
  vertices at once (per-vertex Grams by bincount accumulation, a batched exact active-set
  solver vectorised across vertices);
* **B2** :func:`solve_materials`: per channel one NNLS in the ``M B`` coefficients ``c``;
* **B3** :func:`fix_gauge` then :func:`renormalise`: remove the per-channel light/albedo scale
  (the lighting must be divided by the returned factor) and the per-material beta/c scale,
  neither of which changes the predictions (:func:`predict`).

:func:`vertex_mean_colours`, :func:`hsv_kmeans_init` and :func:`initial_materials` give the
paper's starting point (ALGORITHMS.md 5.7). The basis index 0 is the Lambert BRDF ``1 / pi``,
so ``c[m, 0, :]`` is material ``m``'s diffuse albedo. All results are float64; inputs may be
float32 (``a`` in particular), every sum is accumulated in float64.
"""

from __future__ import annotations

import enum
import math
import time
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

from relight.threads import map_threads

__all__ = [
    "BlendMethod",
    "BlendResult",
    "ColourStatistic",
    "blending_gram",
    "data_term",
    "fix_gauge",
    "hsv_kmeans_init",
    "initial_materials",
    "lobe_materials",
    "nnls_gram",
    "predict",
    "renormalise",
    "rgb_to_hsv",
    "solve_blending",
    "solve_materials",
    "vertex_mean_colours",
    "vertex_weights",
]

FloatArray = npt.NDArray[np.floating[Any]]
Float64Array = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.intp]
BoolArray = npt.NDArray[np.bool_]

# Rows per block of the Gram accumulation (one bincount per Gram entry and block, so a block
# should hold many rows per vertex) and per sub-block of the row products (cache-sized).
_BLOCK_ROWS = 1 << 19
_SUB_ROWS = 1 << 14
# Fewest vertices per thread in the batched B1 solve (smaller batches are solved in one).
_MIN_PART_VERTICES = 4096
# Rows per chunk of the material Gram (C.T @ C on the scaled chunk) and of predict().
_CHUNK_ROWS = 1 << 15
# Most unknowns the active-set enumeration accepts (2^M - 1 faces per problem).
_MAX_ENUMERATE = 10
# Feature vectors closer than this (per coordinate) count as one colour in hsv_kmeans_init.
_DISTINCT_FEATURE = 1e-9
# Relative tolerance of the weighted median's "half the weight" test.
_MEDIAN_RTOL = 1e-9


class BlendMethod(enum.StrEnum):
    """Batched solver of the per-vertex problems in :func:`nnls_gram` / :func:`solve_blending`.

    ``ACTIVE_SET`` is Lawson-Hanson run in lock-step on all problems (exact, finite);
    ``ENUMERATE`` solves every face of the orthant (``2^M - 1`` linear systems per problem,
    exact, ``M <= 10``); ``COORDINATE`` is cyclic coordinate descent (exact only in the limit).
    """

    ACTIVE_SET = "active_set"
    ENUMERATE = "enumerate"
    COORDINATE = "coordinate"


class ColourStatistic(enum.StrEnum):
    """Per-vertex statistic of :func:`vertex_mean_colours`: weighted median or weighted mean."""

    MEDIAN = "median"
    MEAN = "mean"


# --------------------------------------------------------------------------------------------
# Validation helpers
# --------------------------------------------------------------------------------------------


def _enum_value(enum_type: type[enum.StrEnum], value: object, name: str) -> Any:
    if isinstance(value, str):
        try:
            return enum_type(value)
        except ValueError:
            pass
    allowed = ", ".join(repr(v.value) for v in enum_type)
    raise ValueError(f"{name}={value!r} but expected one of {allowed}")


def _check_int(value: object, name: str, *, low: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int | np.integer):
        raise TypeError(f"{name}={value!r} but expected an integer")
    if value < low:
        raise ValueError(f"{name}={value!r} but expected an integer >= {low}")
    return int(value)


def _check_real(value: object, name: str, *, low: float, high: float = math.inf) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float | np.integer | np.floating):
        raise TypeError(f"{name}={value!r} but expected a real number")
    v = float(value)
    if not (math.isfinite(v) and low <= v <= high):
        raise ValueError(f"{name}={value!r} but expected a finite number in [{low:g}, {high:g}]")
    return v


def _as_float(values: npt.ArrayLike, name: str) -> FloatArray:
    """``values`` as a float32/float64 array (other dtypes become float64), all finite."""
    arr = np.asarray(values)
    if arr.dtype not in (np.float32, np.float64):
        if not (np.issubdtype(arr.dtype, np.number) or arr.dtype == np.bool_):
            raise TypeError(f"{name}.dtype={arr.dtype} but expected a real numeric dtype")
        arr = arr.astype(np.float64)
    bad = int(arr.size - np.count_nonzero(np.isfinite(arr)))
    if bad:
        raise ValueError(f"{name} holds {bad} NaN/Inf value(s) but expected finite values")
    return arr


def _check_index(vertex: npt.ArrayLike, n_rows: int, n_vertices: int) -> IntArray:
    v = np.asarray(vertex)
    if v.shape != (n_rows,):
        raise ValueError(f"vertex.shape={v.shape} but expected ({n_rows},)")
    if n_rows and not np.issubdtype(v.dtype, np.integer):
        raise TypeError(f"vertex.dtype={v.dtype} but expected an integer dtype")
    v = v.astype(np.intp, copy=False)
    if n_rows and (v.min() < 0 or v.max() >= n_vertices):
        raise ValueError(
            f"vertex holds indices in [{v.min()}, {v.max()}] but expected [0, {n_vertices})"
        )
    return v


def _check_weights(weights: npt.ArrayLike, n_rows: int) -> FloatArray:
    """Weights of shape (P,) or (P, 3) as (P, 1) or (P, 3), non-negative and finite."""
    w = _as_float(weights, "weights")
    if w.shape == (n_rows,):
        w = w[:, None]
    elif w.shape != (n_rows, 3):
        raise ValueError(f"weights.shape={w.shape} but expected ({n_rows},) or ({n_rows}, 3)")
    if w.size and w.min() < 0:
        raise ValueError(
            f"weights holds {int(np.count_nonzero(w < 0))} negative value(s) "
            "but expected weights >= 0"
        )
    return w


def _check_rows(
    a: npt.ArrayLike,
    y: npt.ArrayLike,
    weights: npt.ArrayLike,
    vertex: npt.ArrayLike,
    n_vertices: int,
) -> tuple[FloatArray, FloatArray, FloatArray, IntArray]:
    """The sample rows ``(a (P, B, 3), y (P, 3), weights (P, 1|3), vertex (P,))`` checked."""
    a_ = _as_float(a, "a")
    if a_.ndim != 3 or a_.shape[2] != 3 or a_.shape[1] < 1:
        raise ValueError(f"a.shape={a_.shape} but expected (P, B, 3) with B >= 1")
    n_rows = a_.shape[0]
    y_ = _as_float(y, "y")
    if y_.shape != (n_rows, 3):
        raise ValueError(f"y.shape={y_.shape} but expected ({n_rows}, 3) to match a")
    w_ = _check_weights(weights, n_rows)
    v_ = _check_index(vertex, n_rows, n_vertices)
    return a_, y_, w_, v_


def _check_materials(c: npt.ArrayLike, basis_size: int | None = None) -> Float64Array:
    c_ = _as_float(c, "c").astype(np.float64, copy=False)
    if c_.ndim != 3 or c_.shape[2] != 3:
        raise ValueError(f"c.shape={c_.shape} but expected (M, B, 3)")
    if basis_size is not None and c_.shape[1] != basis_size:
        raise ValueError(f"c.shape={c_.shape} but expected (M, {basis_size}, 3) to match a")
    if c_.size and c_.min() < 0:
        raise ValueError(
            f"c holds {int(np.count_nonzero(c_ < 0))} negative value(s) but expected c >= 0"
        )
    return c_


def _check_beta(beta: npt.ArrayLike, n_vertices: int | None = None) -> Float64Array:
    b_ = _as_float(beta, "beta").astype(np.float64, copy=False)
    if b_.ndim != 2:
        raise ValueError(f"beta.shape={b_.shape} but expected (V, M)")
    if n_vertices is not None and b_.shape[0] != n_vertices:
        raise ValueError(f"beta.shape={b_.shape} but expected ({n_vertices}, M)")
    if b_.size and b_.min() < 0:
        raise ValueError(
            f"beta holds {int(np.count_nonzero(b_ < 0))} negative value(s) but expected beta >= 0"
        )
    return b_


# --------------------------------------------------------------------------------------------
# Colours and the HSV k-means initialisation
# --------------------------------------------------------------------------------------------


def rgb_to_hsv(rgb: npt.ArrayLike) -> Float64Array:
    """HSV of RGB triples, hue in [0, 1).

    Parameters
    ----------
    rgb : array_like of shape (..., 3)
        Non-negative RGB (linear here; any scale: only ``V`` depends on it).

    Returns
    -------
    hsv : ndarray of shape (..., 3), float64
        ``H`` in [0, 1) (0 for grey), ``S = (max - min) / max`` in [0, 1] (0 for black) and
        ``V = max``.

    Notes
    -----
    The hexcone model (Smith 1978), as ``colour.RGB_to_HSV``: with ``C = max - min``,
    ``H = ((g - b) / C mod 6) / 6`` if ``max = r``, ``((b - r) / C + 2) / 6`` if ``max = g``,
    ``((r - g) / C + 4) / 6`` if ``max = b``. ``H`` and ``S`` are invariant to scaling all three
    channels by one positive factor, which is what makes them insensitive to shading on
    *linear* RGB (on gamma-encoded RGB only approximately).

    References
    ----------
    .. [1] A. R. Smith, "Color gamut transform pairs", SIGGRAPH 1978.
    """
    x = np.asarray(rgb, dtype=np.float64)
    if x.shape[-1:] != (3,):
        raise ValueError(f"rgb.shape={x.shape} but expected (..., 3)")
    r, g, b = x[..., 0], x[..., 1], x[..., 2]
    vmax = x.max(axis=-1)
    chroma = vmax - x.min(axis=-1)
    safe = np.where(chroma > 0, chroma, 1.0)
    h = np.where(
        vmax == r,
        np.mod((g - b) / safe, 6.0),
        np.where(vmax == g, (b - r) / safe + 2.0, (r - g) / safe + 4.0),
    )
    h = np.where(chroma > 0, h / 6.0, 0.0)
    h = np.where(h >= 1.0, h - 1.0, h)
    s = np.where(vmax > 0, chroma / np.where(vmax > 0, vmax, 1.0), 0.0)
    return np.stack([h, s, vmax], axis=-1)


def vertex_mean_colours(
    vertex: npt.ArrayLike,
    y: npt.ArrayLike,
    weights: npt.ArrayLike,
    n_vertices: int,
    *,
    statistic: ColourStatistic | str = ColourStatistic.MEDIAN,
) -> tuple[Float64Array, BoolArray]:
    """Per-vertex colour: the weighted median (default) or mean of its observed linear RGB.

    Parameters
    ----------
    vertex : array_like of shape (P,), int
        Vertex index of each sample, in ``[0, n_vertices)``.
    y : array_like of shape (P, 3)
        Observed linear RGB of each sample.
    weights : array_like of shape (P,) or (P, 3)
        Non-negative weights (confidence, times IRLS weights); samples of weight 0 are left
        out.
    n_vertices : int
        ``V``.
    statistic : ColourStatistic or str, default "median"
        ``"median"``: per channel the weighted median, robust to highlights and shadows;
        ``"mean"``: per channel the weighted mean.

    Returns
    -------
    colour : ndarray of shape (V, 3), float64
        0 where not valid.
    valid : ndarray of shape (V,), bool
        Vertices with positive total weight in every channel.

    Raises
    ------
    ValueError, TypeError
        On mismatched shapes, non-finite values, negative weights, indices out of range or an
        unknown ``statistic`` (the allowed values are listed).

    Notes
    -----
    The weighted median of values ``v_1 <= ... <= v_n`` with weights ``w_k > 0`` and total
    ``W`` is ``v_k`` for the first ``k`` whose cumulative weight reaches ``W / 2``, and
    ``(v_k + v_{k+1}) / 2`` when it equals ``W / 2`` exactly (to ``1e-9 W``), so that equal
    weights give ``np.median``. All vertices are done at once: one ``lexsort`` by
    (vertex, value) per channel and cumulative sums within each vertex's run.
    """
    stat = _enum_value(ColourStatistic, statistic, "statistic")
    n_v = _check_int(n_vertices, "n_vertices", low=0)
    y_ = _as_float(y, "y").astype(np.float64, copy=False)
    if y_.ndim != 2 or y_.shape[1] != 3:
        raise ValueError(f"y.shape={y_.shape} but expected (P, 3)")
    n_rows = y_.shape[0]
    v_ = _check_index(vertex, n_rows, n_v)
    w_ = np.broadcast_to(_check_weights(weights, n_rows), (n_rows, 3)).astype(np.float64)
    colour = np.zeros((n_v, 3))
    valid = np.ones(n_v, dtype=bool)
    for ch in range(3):
        keep = w_[:, ch] > 0
        vk, yk, wk = v_[keep], y_[keep, ch], w_[keep, ch]
        total = np.bincount(vk, weights=wk, minlength=n_v)
        seen = total > 0
        valid &= seen
        if stat is ColourStatistic.MEAN:
            num = np.bincount(vk, weights=wk * yk, minlength=n_v)
            colour[:, ch] = np.where(seen, num / np.where(seen, total, 1.0), 0.0)
            continue
        if vk.size == 0:
            continue
        order = np.lexsort((yk, vk))
        vk, yk, wk = vk[order], yk[order], wk[order]
        start = np.searchsorted(vk, np.arange(n_v), side="left")
        cum = np.cumsum(wk)
        before = np.concatenate([[0.0], cum])[start]  # cumulative weight before each run
        rel = cum - before[vk]  # cumulative weight within the vertex's run
        half = 0.5 * total[vk]
        tol = _MEDIAN_RTOL * total[vk]
        below = np.bincount(vk, weights=(rel < half - tol).astype(np.float64), minlength=n_v)
        idx = np.minimum(start + below.astype(np.intp), vk.size - 1)
        value = yk[idx]
        tie = seen & (np.abs(rel[idx] - half[idx]) <= tol[idx])
        nxt = np.minimum(idx + 1, vk.size - 1)
        tie &= vk[nxt] == np.arange(n_v)
        value = np.where(tie, 0.5 * (value + yk[nxt]), value)
        colour[:, ch] = np.where(seen, value, 0.0)
    colour[~valid] = 0.0
    return colour, valid


def _sq_dist(x: Float64Array, centres: Float64Array) -> Float64Array:
    """Squared distances (n, k) between points (n, d) and centres (k, d)."""
    return np.asarray(((x[:, None, :] - centres[None, :, :]) ** 2).sum(axis=2))


def _kmeans_once(
    x: Float64Array, k: int, rng: np.random.Generator, max_iter: int
) -> tuple[IntArray, Float64Array, float]:
    """One k-means++ seeding and Lloyd iterations to a fixed point; ``x`` has >= k distinct rows."""
    n = x.shape[0]
    centres = np.empty((k, x.shape[1]))
    centres[0] = x[rng.integers(n)]
    d2 = ((x - centres[0]) ** 2).sum(axis=1)
    for j in range(1, k):
        total = d2.sum()
        # total > 0: fewer than k distinct rows are centres so far.
        pick = int(np.searchsorted(np.cumsum(d2), rng.random() * total, side="right"))
        pick = min(pick, n - 1)
        while d2[pick] == 0:  # rounding at the ends of the cumulative sum
            pick = (pick + 1) % n
        centres[j] = x[pick]
        d2 = np.minimum(d2, ((x - centres[j]) ** 2).sum(axis=1))
    labels = np.full(n, -1, dtype=np.intp)
    for _ in range(max_iter):
        dist = _sq_dist(x, centres)
        new = np.argmin(dist, axis=1)
        counts = np.bincount(new, minlength=k)
        for empty in np.flatnonzero(counts == 0):
            # Re-seed an empty cluster at the point farthest from its centre.
            far = int(np.argmax(dist[np.arange(n), new]))
            new[far] = empty
            dist[far] = 0.0
            counts = np.bincount(new, minlength=k)
        if np.array_equal(new, labels):
            break
        labels = new
        for d in range(x.shape[1]):
            centres[:, d] = np.bincount(labels, weights=x[:, d], minlength=k) / counts
    inertia = float(_sq_dist(x, centres)[np.arange(n), labels].sum())
    return labels, centres, inertia


def hsv_kmeans_init(
    mean_rgb: npt.ArrayLike,
    valid: npt.ArrayLike,
    n_materials: int,
    seed: int = 0,
    *,
    chroma_weighted: bool = True,
    n_init: int = 8,
    max_iter: int = 300,
) -> tuple[IntArray, Float64Array, Float64Array]:
    """The paper's initial segmentation: k-means of the vertices' hue and saturation.

    Parameters
    ----------
    mean_rgb : array_like of shape (V, 3)
        Per-vertex linear RGB (:func:`vertex_mean_colours`); negative values count as 0.
    valid : array_like of shape (V,), bool
        Vertices that were observed; the others are left out and labelled -1.
    n_materials : int
        ``M``, the number of clusters wanted (>= 1).
    seed : int, default 0
        Seed of the k-means++ seeding; the result is a deterministic function of it.
    chroma_weighted : bool, default True
        Features ``(S cos 2 pi H, S sin 2 pi H, S)`` instead of the paper's
        ``(cos 2 pi H, sin 2 pi H, S)``, so that nearly grey vertices, whose hue is noise, sit
        near the origin whatever their hue.
    n_init : int, default 8
        k-means restarts; the one with the lowest within-cluster sum of squares is kept.
    max_iter : int, default 300
        Most Lloyd iterations per restart (each stops at a fixed point of its labels).

    Returns
    -------
    labels : ndarray of shape (V,), intp
        Cluster of each vertex in ``[0, M')``, -1 where not valid.
    centres : ndarray of shape (M', 3), float64
        Cluster centres in feature space.
    colours : ndarray of shape (M', 3), float64
        Per cluster the per-channel median of ``mean_rgb`` over its vertices.

    Raises
    ------
    ValueError, TypeError
        On mismatched shapes, non-finite colours or out-of-range options.

    Notes
    -----
    ``M' <= n_materials``: when there are no more than ``n_materials`` distinct feature
    vectors among the valid vertices (distinct to ``1e-9``, so that rounding in the HSV of
    shaded copies of one colour does not count), each distinct vector is its own cluster (so
    ``M'`` is their number, 0 without valid vertices), and a cluster k-means leaves empty is
    dropped.
    Clusters are ordered by decreasing size, ties by their centre, so the labels do not depend
    on the seeding's order. Brightness ``V`` is dropped: it is dominated by shading, and ``H``
    and ``S`` of linear RGB are exactly invariant to it (:func:`rgb_to_hsv`). The circle
    embedding of ``H`` removes the wrap-around at 0/1. Lloyd's iterations follow k-means++
    seeding (Arthur and Vassilvitskii 2007); an empty cluster is re-seeded at the point farthest
    from its centre.

    References
    ----------
    .. [1] T. Haber et al., "Relighting objects from image collections", CVPR 2009, section 5.2.
    .. [2] D. Arthur, S. Vassilvitskii, "k-means++: the advantages of careful seeding",
       SODA 2007.
    """
    rgb = _as_float(mean_rgb, "mean_rgb").astype(np.float64, copy=False)
    if rgb.ndim != 2 or rgb.shape[1] != 3:
        raise ValueError(f"mean_rgb.shape={rgb.shape} but expected (V, 3)")
    n_v = rgb.shape[0]
    ok = np.asarray(valid)
    if ok.shape != (n_v,) or ok.dtype != np.bool_:
        raise ValueError(f"valid.shape={ok.shape}, dtype={ok.dtype} but expected ({n_v},) bool")
    k_max = _check_int(n_materials, "n_materials", low=1)
    seed_ = _check_int(seed, "seed", low=0)
    n_init_ = _check_int(n_init, "n_init", low=1)
    max_iter_ = _check_int(max_iter, "max_iter", low=1)

    labels = np.full(n_v, -1, dtype=np.intp)
    idx = np.flatnonzero(ok)
    if idx.size == 0:
        return labels, np.zeros((0, 3)), np.zeros((0, 3))
    hsv = rgb_to_hsv(np.maximum(rgb[idx], 0.0))
    angle = 2.0 * np.pi * hsv[:, 0]
    radius = hsv[:, 1] if chroma_weighted else np.ones(idx.size)
    feats = np.stack([radius * np.cos(angle), radius * np.sin(angle), hsv[:, 1]], axis=1)

    distinct, inverse = np.unique(np.round(feats / _DISTINCT_FEATURE), axis=0, return_inverse=True)
    inverse = inverse.reshape(-1).astype(np.intp)
    if distinct.shape[0] <= k_max:
        sub_labels = inverse
        counts = np.bincount(inverse, minlength=distinct.shape[0])
        centres = (
            np.stack(
                [
                    np.bincount(inverse, weights=feats[:, d], minlength=counts.size)
                    for d in range(3)
                ],
                axis=1,
            )
            / counts[:, None]
        )
    else:
        rng = np.random.default_rng(seed_)
        best = _kmeans_once(feats, k_max, rng, max_iter_)
        for _ in range(n_init_ - 1):
            run = _kmeans_once(feats, k_max, rng, max_iter_)
            if run[2] < best[2]:
                best = run
        sub_labels, centres = best[0], best[1]
    # Drop empty clusters; order by decreasing size, ties by centre.
    counts = np.bincount(sub_labels, minlength=centres.shape[0])
    keys = (*(centres[:, d] for d in reversed(range(3))), -counts)
    order = np.array([j for j in np.lexsort(keys) if counts[j] > 0], dtype=np.intp)
    remap = np.full(centres.shape[0], -1, dtype=np.intp)
    remap[order] = np.arange(order.size)
    labels[idx] = remap[sub_labels]
    centres = centres[order]
    colours = np.stack([np.median(rgb[labels == m], axis=0) for m in range(order.size)])
    return labels, centres, colours


def initial_materials(
    labels: npt.ArrayLike,
    median_colours: npt.ArrayLike,
    irradiance: npt.ArrayLike | None = None,
    *,
    basis_size: int,
    specular_fraction: float = 0.05,
) -> tuple[Float64Array, Float64Array]:
    """Initial materials and one-hot blending weights from a segmentation (ALGORITHMS.md 5.7).

    Parameters
    ----------
    labels : array_like of shape (V,), int
        Cluster of each vertex in ``[0, M)``, -1 for none (:func:`hsv_kmeans_init`).
    median_colours : array_like of shape (M, 3)
        Observed linear RGB per cluster.
    irradiance : array_like of shape (V,) or (V, 3), optional
        Per-vertex irradiance ``E_x = int max(0, n . w) V_x(w) L(w) dw`` under the lighting the
        colours were observed under (for a unit constant light, ``pi`` times the
        cosine-weighted unoccluded fraction). Defaults to ``pi`` (unoccluded, unit light).
    basis_size : int
        ``B`` (>= 1); basis 0 is the Lambert BRDF ``1 / pi``.
    specular_fraction : float, default 0.05
        Weight of every other basis BRDF, as a fraction of the material's mean diffuse albedo
        (grey: dielectric highlights have the light's colour). 0 gives the paper's choice.

    Returns
    -------
    c : ndarray of shape (M, B, 3), float64
        ``c[m, 0, :] = pi * colour_m / mean_{x in m} E_x`` (diffuse albedo), and
        ``c[m, b, :] = specular_fraction * mean_c c[m, 0, c]`` for ``b >= 1``.
    beta : ndarray of shape (V, M), float64
        One-hot cluster membership (all zero where ``labels == -1``).

    Raises
    ------
    ValueError, TypeError
        On mismatched shapes, labels out of range, non-finite or negative values.

    Notes
    -----
    A Lambertian surface of albedo ``rho`` has radiance ``rho E / pi``, hence the albedo. A
    cluster without vertices, or whose mean irradiance is 0, gets ``E = pi``. The overall
    scale is arbitrary (light/albedo gauge, :func:`fix_gauge`). The paper derives blending
    weights from the distances to the centroids; one-hot weights follow ALGORITHMS.md 5.4 and
    are refined by the first :func:`solve_blending` anyway.
    """
    lab = np.asarray(labels)
    if lab.ndim != 1 or not np.issubdtype(lab.dtype, np.integer):
        raise ValueError(f"labels.shape={lab.shape}, dtype={lab.dtype} but expected (V,) int")
    col = _as_float(median_colours, "median_colours").astype(np.float64, copy=False)
    if col.ndim != 2 or col.shape[1] != 3:
        raise ValueError(f"median_colours.shape={col.shape} but expected (M, 3)")
    n_v, n_m = lab.shape[0], col.shape[0]
    if lab.size and (lab.min() < -1 or lab.max() >= n_m):
        raise ValueError(
            f"labels hold values in [{lab.min()}, {lab.max()}] but expected [-1, {n_m})"
        )
    if col.size and col.min() < 0:
        raise ValueError("median_colours holds negative values but expected linear RGB >= 0")
    n_b = _check_int(basis_size, "basis_size", low=1)
    frac = _check_real(specular_fraction, "specular_fraction", low=0.0)
    if irradiance is None:
        irr = np.full((n_v, 3), np.pi)
    else:
        irr = _as_float(irradiance, "irradiance").astype(np.float64, copy=False)
        if irr.shape == (n_v,):
            irr = np.repeat(irr[:, None], 3, axis=1)
        elif irr.shape != (n_v, 3):
            raise ValueError(f"irradiance.shape={irr.shape} but expected ({n_v},) or ({n_v}, 3)")
        if irr.size and irr.min() < 0:
            raise ValueError("irradiance holds negative values but expected E >= 0")
    member = lab >= 0
    counts = np.bincount(lab[member], minlength=n_m).astype(np.float64)
    mean_e = (
        np.stack(
            [np.bincount(lab[member], weights=irr[member, ch], minlength=n_m) for ch in range(3)],
            axis=1,
        )
        / np.maximum(counts, 1.0)[:, None]
    )
    mean_e = np.where(mean_e > 0, mean_e, np.pi)
    c = np.zeros((n_m, n_b, 3))
    c[:, 0, :] = np.pi * col / mean_e
    if n_b > 1:
        c[:, 1:, :] = frac * c[:, 0, :].mean(axis=1)[:, None, None]
    beta = np.zeros((n_v, n_m))
    beta[np.flatnonzero(member), lab[member]] = 1.0
    return c, beta


def lobe_materials(basis_size: int) -> tuple[Float64Array, BoolArray]:
    """One pure specular material per non-Lambert basis BRDF, to be blended per vertex.

    The paper's materials tie a vertex's specular weights to its diffuse albedo: blending
    weights scale a material's whole BRDF, so a texture in the albedo alone (paint on a glossy
    surface) cannot be fitted without dimming the highlights with it. Appended to the
    k-means materials, these let each vertex add its own amount of each lobe.

    Parameters
    ----------
    basis_size : int
        ``B`` (>= 1); basis 0 is the Lambert BRDF.

    Returns
    -------
    c : ndarray of shape (B - 1, B, 3), float64
        ``c[j, j + 1, :] = 1`` (grey, the light's colour), every other coefficient 0.
    free : ndarray of shape (B - 1, B), bool
        The one coefficient of each that :func:`solve_materials` may change (its colour).
    """
    n_b = _check_int(basis_size, "basis_size", low=1)
    c = np.zeros((n_b - 1, n_b, 3))
    free = np.zeros((n_b - 1, n_b), dtype=bool)
    for j in range(n_b - 1):
        c[j, j + 1, :] = 1.0
        free[j, j + 1] = True
    return c, free


# --------------------------------------------------------------------------------------------
# Batched non-negative least squares in Gram form
# --------------------------------------------------------------------------------------------


def _gram_kkt(g: Float64Array, h: Float64Array, x: Float64Array) -> Float64Array:
    """Per-problem ``max_k |min(G_kk x_k, (G x - h)_k)| / max_k |h_k|`` (0 if h = 0 = x)."""
    grad = np.einsum("nij,nj->ni", g, x) - h
    diag = np.diagonal(g, axis1=1, axis2=2)
    num = np.abs(np.minimum(diag * x, grad)).max(axis=1, initial=0.0)
    den = np.abs(h).max(axis=1, initial=0.0)
    return np.where(den > 0, num / np.where(den > 0, den, 1.0), np.where(num > 0, np.inf, 0.0))


def _face_solve(g: Float64Array, h: Float64Array, free: BoolArray) -> Float64Array:
    """Minimisers ``z`` (n, M) of ``1/2 z^T G z - h^T z`` on the faces ``z_k = 0, k not free``."""
    both = free[:, :, None] & free[:, None, :]
    lhs = np.where(both, g, 0.0)
    diag_idx = np.arange(g.shape[1])
    lhs[:, diag_idx, diag_idx] = np.where(free, lhs[:, diag_idx, diag_idx], 1.0)
    rhs = np.where(free, h, 0.0)[:, :, None]
    try:
        z = np.linalg.solve(lhs, rhs)
    except np.linalg.LinAlgError:
        # A singular face (exactly dependent columns): the minimum-norm least-squares point.
        z = np.linalg.pinv(lhs) @ rhs
    return np.where(free, z[:, :, 0], 0.0)


def _active_set(
    g: Float64Array,
    h: Float64Array,
    u: Float64Array,
    usable: BoolArray,
    tol: Float64Array,
    max_iter: int,
) -> tuple[Float64Array, int]:
    """Lawson-Hanson on the Jacobi-scaled problems (unit diagonal), in lock-step."""
    n = h.shape[0]
    free: BoolArray = u > 0
    inner: BoolArray = np.asarray(free.any(axis=1))  # warm start: solve on the support of u
    done = np.zeros(n, dtype=bool)
    iterations = 0
    while iterations < max_iter:
        act = np.flatnonzero(~done)
        if act.size == 0:
            break
        iterations += 1
        ga, ha, ua, fa, ia = g[act], h[act], u[act], free[act], inner[act]
        # Outer step: add the most violated bound, or stop at a KKT point.
        dual = ha - np.einsum("nij,nj->ni", ga, ua)
        cand = ~ia[:, None] & ~fa & usable[act] & (dual > tol[act, None])
        has = cand.any(axis=1)
        stop = ~ia & ~has
        entering = np.argmax(np.where(cand, dual, -np.inf), axis=1)
        rows_has = np.flatnonzero(has)
        fa[rows_has, entering[rows_has]] = True
        work = np.flatnonzero(~stop)
        done[act[stop]] = True
        if work.size == 0:
            continue
        gw, hw, uw, fw = ga[work], ha[work], ua[work], fa[work]
        z = _face_solve(gw, hw, fw)
        bad = fw & (z <= 0)
        infeasible = bad.any(axis=1)
        # Rounding stall: the variable just added came out non-positive; keep u, stop.
        added = has[work]
        ent = entering[work]
        stall = infeasible & added & bad[np.arange(work.size), ent]
        fw[np.flatnonzero(stall), ent[stall]] = False
        ok = ~infeasible
        uw[ok] = z[ok]
        step = infeasible & ~stall
        if step.any():
            us, zs, bs = uw[step], z[step], bad[step]
            ratio = np.divide(us, us - zs, out=np.full_like(us, np.inf), where=bs)
            alpha = ratio.min(axis=1)
            leave = np.argmin(ratio, axis=1)
            us = us + alpha[:, None] * (zs - us)
            us[np.arange(us.shape[0]), leave] = 0.0
            fs = fw[step] & (us > 0)
            us[~fs] = 0.0
            uw[step], fw[step] = us, fs
        u[act[work]] = uw
        free[act[work]] = fw
        inner[act[work]] = step
        done[act[work[stall]]] = True
    return u, iterations


def _enumerate(g: Float64Array, h: Float64Array) -> tuple[Float64Array, int]:
    """Best feasible face minimiser over all ``2^M - 1`` non-empty faces, batched."""
    n, m = h.shape
    best = np.zeros((n, m))
    best_f = np.zeros(n)  # the face {} (x = 0) has objective 0
    for mask in range(1, 1 << m):
        idx = np.array([k for k in range(m) if mask >> k & 1], dtype=np.intp)
        gs = g[:, idx[:, None], idx[None, :]]
        hs = h[:, idx]
        try:
            zs = np.linalg.solve(gs, hs[:, :, None])[:, :, 0]
        except np.linalg.LinAlgError:
            zs = (np.linalg.pinv(gs) @ hs[:, :, None])[:, :, 0]
        feasible = (zs > 0).all(axis=1)
        f = 0.5 * np.einsum("ni,nij,nj->n", zs, gs, zs) - np.einsum("ni,ni->n", hs, zs)
        better = feasible & (f < best_f)
        if better.any():
            rows = np.flatnonzero(better)
            best[rows] = 0.0
            best[rows[:, None], idx[None, :]] = zs[rows]
            best_f[rows] = f[rows]
    return best, (1 << m) - 1


def _coordinate(
    g: Float64Array,
    h: Float64Array,
    u: Float64Array,
    usable: BoolArray,
    tol: Float64Array,
    max_sweeps: int,
) -> tuple[Float64Array, int]:
    """Cyclic coordinate descent on the Jacobi-scaled problems, all problems per coordinate."""
    n, m = h.shape
    grad = np.einsum("nij,nj->ni", g, u) - h
    act = np.arange(n)
    sweeps = 0
    while sweeps < max_sweeps and act.size:
        sweeps += 1
        change = np.zeros(act.size)
        ga, ua, gr, us = g[act], u[act], grad[act], usable[act]
        for k in range(m):
            new = np.where(us[:, k], np.maximum(ua[:, k] - gr[:, k], 0.0), 0.0)
            delta = new - ua[:, k]
            ua[:, k] = new
            gr += delta[:, None] * ga[:, :, k]
            change = np.maximum(change, np.abs(delta))
        u[act], grad[act] = ua, gr
        act = act[change > tol[act]]
    return u, sweeps


def nnls_gram(
    g: npt.ArrayLike,
    h: npt.ArrayLike,
    *,
    method: BlendMethod | str = BlendMethod.ACTIVE_SET,
    x0: npt.ArrayLike | None = None,
    tol: float = 1e-12,
    max_iter: int | None = None,
) -> tuple[Float64Array, Float64Array, int]:
    """Solve many small ``min 1/2 x^T G x - h^T x`` subject to ``x >= 0`` at once.

    Parameters
    ----------
    g : array_like of shape (N, M, M)
        Symmetric positive semi-definite Grams (per vertex in B1, per channel in B2).
    h : array_like of shape (N, M)
        Linear terms (``M^T W y`` minus the L1 weight).
    method : BlendMethod or str, default "active_set"
        ``"active_set"``, ``"enumerate"`` (``M <= 10``) or ``"coordinate"``.
    x0 : array_like of shape (N, M), optional
        Warm start (clipped to ``x >= 0``) for ``"active_set"`` and ``"coordinate"``.
    tol : float, default 1e-12
        Relative tolerance: a bound enters the active-set solver when its negative gradient
        exceeds ``tol max|h|`` (scaled units); coordinate descent stops when no scaled
        coordinate moves by more than ``tol max|h|`` in a sweep.
    max_iter : int, optional
        Most lock-step iterations (active set; default ``10 M + 10``) or sweeps (coordinate
        descent; default 2000).

    Returns
    -------
    x : ndarray of shape (N, M), float64
        The minimisers, ``x >= 0`` exactly.
    kkt : ndarray of shape (N,), float64
        ``max_k |min(G_kk x_k, (G x - h)_k)| / max_k |h_k|`` per problem (0 for ``h = 0``).
    iterations : int
        Lock-step iterations, sweeps, or faces solved (``2^M - 1``).

    Raises
    ------
    ValueError, TypeError
        On mismatched shapes, non-finite values, a negative diagonal entry, an unbounded
        problem (``G_kk = 0`` with ``h_k > 0``), an unknown method (the allowed values are
        listed) or ``M > 10`` with ``"enumerate"``.

    Notes
    -----
    Every problem is first Jacobi scaled, ``u = D^{-1/2} x`` with ``D = diag(G)``; unknowns with
    ``G_kk = 0`` (no data) are held at 0. Then, vectorised across problems:

    * **Active set**: Lawson-Hanson (1974, ch. 23) in Gram form (as Bro and de Jong's FNNLS):
      add the bound with the largest negative gradient to the free set ``F``, solve
      ``G_FF z_F = h_F`` (one batched ``numpy.linalg.solve`` on the systems with the bound rows
      replaced by identity rows), and while ``z`` leaves the orthant step from ``x`` towards it
      up to the first bound and drop that bound. All problems advance together; those that
      stop (no violated bound) leave the batch. Finite, exact to rounding.
    * **Enumerate**: the minimiser lies on the face of its support, so it is the face
      minimiser ``G_SS^{-1} h_S >= 0`` with the lowest objective over the ``2^M`` faces.
    * **Coordinate**: ``u_k <- max(0, u_k - (G u - h)_k)`` for ``k = 1..M`` per sweep (unit
      diagonal), the gradient updated by rank one; converges to the minimiser (Luo and Tseng
      1992) but linearly, slowly when the columns are nearly collinear.

    The KKT measure is the projected gradient of the Jacobi-scaled problem in the units of
    ``h``: 0 exactly when ``x >= 0``, ``G x - h >= 0`` and ``x (G x - h) = 0``.

    References
    ----------
    .. [1] C. L. Lawson, R. J. Hanson, "Solving least squares problems", Prentice-Hall, 1974.
    .. [2] R. Bro, S. de Jong, "A fast non-negativity-constrained least squares algorithm",
       J. Chemometrics 11, 1997.
    .. [3] Z.-Q. Luo, P. Tseng, "On the convergence of the coordinate descent method for convex
       differentiable minimization", J. Optim. Theory Appl. 72, 1992.
    """
    meth = _enum_value(BlendMethod, method, "method")
    gm = _as_float(g, "g").astype(np.float64, copy=False)
    hv = _as_float(h, "h").astype(np.float64, copy=False)
    if gm.ndim != 3 or gm.shape[1] != gm.shape[2]:
        raise ValueError(f"g.shape={gm.shape} but expected (N, M, M)")
    n, m = gm.shape[0], gm.shape[1]
    if hv.shape != (n, m):
        raise ValueError(f"h.shape={hv.shape} but expected ({n}, {m}) to match g")
    tol_ = _check_real(tol, "tol", low=0.0, high=1.0)
    if meth is BlendMethod.ENUMERATE and m > _MAX_ENUMERATE:
        raise ValueError(f"M={m} but expected M <= {_MAX_ENUMERATE} for method='enumerate'")
    cap = (
        (10 * m + 10 if meth is BlendMethod.ACTIVE_SET else 2000)
        if max_iter is None
        else (_check_int(max_iter, "max_iter", low=1))
    )
    diag = np.einsum("nii->ni", gm)
    if diag.size and diag.min() < 0:
        raise ValueError(
            f"g has {int(np.count_nonzero(diag < 0))} negative diagonal entries "
            "but expected positive semi-definite matrices"
        )
    dead = diag <= 0
    unbounded = int(np.count_nonzero(dead & (hv > 0)))
    if unbounded:
        raise ValueError(
            f"{unbounded} unknown(s) have g[n, k, k] = 0 and h[n, k] > 0 (unbounded "
            "below) but expected h <= 0 wherever the diagonal is 0"
        )
    s = np.where(dead, 0.0, 1.0 / np.sqrt(np.where(dead, 1.0, diag)))
    gs = gm * s[:, :, None] * s[:, None, :]
    # Unit diagonal everywhere: a dead unknown (zero row, h_k <= 0) then solves to h_k <= 0.
    diag_idx = np.arange(m)
    gs[:, diag_idx, diag_idx] = 1.0
    hs = hv * s
    if x0 is None:
        u0 = np.zeros((n, m))
    else:
        x0_ = _as_float(x0, "x0").astype(np.float64)
        if x0_.shape != (n, m):
            raise ValueError(f"x0.shape={x0_.shape} but expected ({n}, {m})")
        u0 = np.where(dead, 0.0, np.maximum(x0_, 0.0) / np.where(dead, 1.0, s))
    scale = np.abs(hs).max(axis=1, initial=0.0)
    tol_abs = tol_ * np.where(scale > 0, scale, 1.0)
    if meth is BlendMethod.ACTIVE_SET:
        u, iterations = _active_set(gs, hs, u0, ~dead, tol_abs, cap)
    elif meth is BlendMethod.ENUMERATE:
        u, iterations = _enumerate(gs, hs)
    else:
        u, iterations = _coordinate(gs, hs, u0, ~dead, tol_abs, cap)
    x = np.maximum(u * s, 0.0)
    return x, _gram_kkt(gm, hv, x), iterations


# --------------------------------------------------------------------------------------------
# B1: blending weights
# --------------------------------------------------------------------------------------------


@dataclass(kw_only=True)
class BlendResult:
    """Per-vertex blending weights from :func:`solve_blending`.

    Attributes
    ----------
    beta : ndarray of shape (V, M), float64
        ``beta >= 0``; 0 where not ``valid``.
    valid : ndarray of shape (V,), bool
        Vertices with at least one sample of positive weight and a non-zero Gram.
    kkt : ndarray of shape (V,), float64
        KKT residual of each vertex's problem (:func:`nnls_gram`); 0 where not valid.
    iterations : int
        Lock-step iterations, sweeps or faces of the batched solver.
    l1_absolute : float
        The L1 weight ``lambda`` actually used (in the units of ``h``).
    seconds : dict of str to float
        Wall time of the Gram accumulation (``"gram"``) and of the solve (``"solve"``).
    """

    beta: Float64Array
    valid: BoolArray
    kkt: Float64Array
    iterations: int
    l1_absolute: float
    seconds: dict[str, float]


def _blending_gram(
    a: FloatArray,
    y: FloatArray,
    w: FloatArray,
    vertex: IntArray,
    c: Float64Array,
    n_v: int,
    workers: int = 1,
) -> tuple[Float64Array, Float64Array, Float64Array]:
    """Per-vertex ``G_x`` (V, M, M), ``h_x`` (V, M) and the count of weighted rows (V,).

    The per-row products of each block's sub-blocks run on ``workers`` threads (each writes
    its own columns of ``q``); the per-vertex sums stay serial, so the result does not depend
    on ``workers``.
    """
    n_rows, n_m = a.shape[0], c.shape[0]
    iu, ju = np.triu_indices(n_m)
    n_q = iu.size + n_m
    acc = np.zeros((n_q, n_v))
    cm = np.ascontiguousarray(c.transpose(2, 0, 1))  # (3, M, B)
    q = np.empty((n_q, min(_BLOCK_ROWS, max(n_rows, 1))))

    def products(bounds: tuple[int, int, int]) -> None:
        b0, s0, s1 = bounds
        o0, o1 = s0 - b0, s1 - b0
        at = np.ascontiguousarray(a[s0:s1].transpose(2, 1, 0), dtype=np.float64)  # (3,B,n)
        rows = np.matmul(cm, at)  # (3, M, n): M_x[(p, c), m]
        wt = np.ascontiguousarray(np.broadcast_to(w[s0:s1], (s1 - s0, 3)).T, np.float64)
        wrows = rows * wt[:, None, :]
        for k in range(iu.size):
            np.einsum("cp,cp->p", wrows[:, iu[k]], rows[:, ju[k]], out=q[k, o0:o1])
        yt = np.ascontiguousarray(y[s0:s1].T, dtype=np.float64)
        for k in range(n_m):
            np.einsum("cp,cp->p", wrows[:, k], yt, out=q[iu.size + k, o0:o1])

    for b0 in range(0, n_rows, _BLOCK_ROWS):
        b1 = min(n_rows, b0 + _BLOCK_ROWS)
        subs = [(b0, s0, min(b1, s0 + _SUB_ROWS)) for s0 in range(b0, b1, _SUB_ROWS)]
        map_threads(products, subs, workers)
        v = vertex[b0:b1]
        for k in range(n_q):
            acc[k] += np.bincount(v, weights=q[k, : b1 - b0], minlength=n_v)
    g = np.empty((n_v, n_m, n_m))
    g[:, iu, ju] = acc[: iu.size].T
    g[:, ju, iu] = acc[: iu.size].T
    h = np.ascontiguousarray(acc[iu.size :].T)
    weighted = (w > 0).any(axis=1).astype(np.float64)
    counts = np.bincount(vertex, weights=weighted, minlength=n_v).astype(np.float64)
    return g, h.astype(np.float64, copy=False), counts


def blending_gram(
    a: npt.ArrayLike,
    y: npt.ArrayLike,
    weights: npt.ArrayLike,
    vertex: npt.ArrayLike,
    c: npt.ArrayLike,
    n_vertices: int,
) -> tuple[Float64Array, Float64Array, Float64Array]:
    """Per-vertex Grams of step B1, all vertices at once.

    Parameters
    ----------
    a : array_like of shape (P, B, 3), float32 or float64
    y : array_like of shape (P, 3)
    weights : array_like of shape (P,) or (P, 3)
    vertex : array_like of shape (P,), int
    c : array_like of shape (M, B, 3)
    n_vertices : int

    Returns
    -------
    gram : ndarray of shape (V, M, M), float64
        ``G_x = M_x^T W M_x`` with ``M_x[(p, c), m] = sum_b c[m, b, c] a[p, b, c]``.
    h : ndarray of shape (V, M), float64
        ``h_x = M_x^T W y`` (without the L1 term).
    counts : ndarray of shape (V,), float64
        Samples of vertex ``x`` with a positive weight in some channel.

    Notes
    -----
    Blocks of ``2^19`` rows; per block the row products are formed in cache-sized sub-blocks
    (``rows = c @ a`` per channel by BLAS, then the ``M (M + 1) / 2 + M`` weighted products
    summed over channels), and each entry is accumulated over vertices by one ``bincount``.
    No loop over vertices; memory ``O(M^2 (V + 2^19))``.
    """
    n_v = _check_int(n_vertices, "n_vertices", low=0)
    a_, y_, w_, v_ = _check_rows(a, y, weights, vertex, n_v)
    c_ = _check_materials(c, a_.shape[1])
    return _blending_gram(a_, y_, w_, v_, c_, n_v)


def solve_blending(
    a: npt.ArrayLike,
    y: npt.ArrayLike,
    weights: npt.ArrayLike,
    vertex: npt.ArrayLike,
    c: npt.ArrayLike,
    n_vertices: int,
    *,
    l1: float = 1e-3,
    method: BlendMethod | str = BlendMethod.ACTIVE_SET,
    beta0: npt.ArrayLike | None = None,
    sweeps: int | None = None,
    tol: float = 1e-12,
    workers: int = 1,
    ridge: npt.ArrayLike | None = None,
) -> BlendResult:
    """Step B1: per-vertex blending weights for fixed materials, all vertices at once.

    Parameters
    ----------
    a : array_like of shape (P, B, 3), float32 or float64
        Radiance of basis BRDF ``b`` with unit weight, per sample and channel.
    y : array_like of shape (P, 3)
        Observed radiance.
    weights : array_like of shape (P,) or (P, 3)
        ``kappa[p] * omega[p, c]`` (>= 0).
    vertex : array_like of shape (P,), int
        Vertex of each sample, in ``[0, n_vertices)``.
    c : array_like of shape (M, B, 3)
        Material coefficients (>= 0).
    n_vertices : int
        ``V``.
    l1 : float, default 1e-3
        Relative L1 weight: ``lambda = l1 * median over valid vertices of mean(diag G_x)``.
    method : BlendMethod or str, default "active_set"
        Batched solver (:func:`nnls_gram`).
    beta0 : array_like of shape (V, M), optional
        Warm start (the previous weights).
    sweeps : int, optional
        Iteration cap of the solver (:func:`nnls_gram`'s ``max_iter``).
    tol : float, default 1e-12
        Solver tolerance (:func:`nnls_gram`).
    workers : int, default 1
        Threads for the Grams' per-row products and for the solves (the valid vertices in
        ``workers`` parts of at least 4096). The per-vertex problems are independent, so the
        result does not depend on ``workers``.
    ridge : array_like of shape (M,), optional
        Relative ridge weight of each material's blending weight (>= 0; default none):
        ``rho_m = ridge[m] * median of G_x[m, m]`` over the valid vertices where it is
        positive, added to every ``G_x[m, m]``. It bounds a weight that a vertex's samples
        barely constrain (a pure specular material whose highlight none of the vertex's
        samples catches) by pulling it towards 0.

    Returns
    -------
    BlendResult
        ``beta``, ``valid``, per-vertex ``kkt``, ``iterations``, the absolute L1 weight and
        timings.

    Raises
    ------
    ValueError, TypeError
        On mismatched shapes, non-finite values, negative weights or coefficients, indices out
        of range or options out of range (quoted).

    Notes
    -----
    For vertex ``x`` with samples ``p`` the problem is

        min_{beta_x >= 0}  1/2 sum_{p,c} weights[p, c] (y[p, c] - (M_x beta_x)[p, c])^2
                           + lambda sum_m beta_{x,m} + 1/2 sum_m rho_m beta_{x,m}^2,
        M_x[(p, c), m] = sum_b c[m, b, c] a[p, b, c],

    i.e. ``min 1/2 beta^T G_x beta - (h_x - lambda 1)^T beta`` with ``G_x = M_x^T W M_x`` and
    ``h_x = M_x^T W y``, accumulated in float64 for all vertices together
    (:func:`blending_gram`). On ``beta >= 0``
    the L1 norm is the linear term ``lambda 1^T beta``; ``lambda`` is set relative to the data
    (ALGORITHMS.md 5.3), so ``l1`` is comparable across scenes and exposures: a material
    enters a vertex only where it lowers the data term by more than ``lambda`` per unit of
    ``beta``. Vertices without a weighted sample (or with ``G_x = 0``) keep ``beta = 0`` and
    are not valid.

    Measured on 2 cores (1e5 vertices, M = 6, B = 3, 60 samples each, 6e6 rows; the test
    module's benchmark): Grams about 1.5 s; solve 0.8 s with the lock-step active set (about 12
    iterations, KKT 1e-15), 2.7 s with enumeration (63 faces, KKT up to 3e-9 on
    ill-conditioned faces), and coordinate descent still far from converged after 200 sweeps
    (8 s) on these nearly collinear columns. Hence the default.
    """
    n_v = _check_int(n_vertices, "n_vertices", low=0)
    a_, y_, w_, v_ = _check_rows(a, y, weights, vertex, n_v)
    c_ = _check_materials(c, a_.shape[1])
    n_m = c_.shape[0]
    lam_rel = _check_real(l1, "l1", low=0.0)
    meth = _enum_value(BlendMethod, method, "method")
    rho_rel = None
    if ridge is not None:
        rho_rel = _as_float(ridge, "ridge").astype(np.float64, copy=False)
        if rho_rel.shape != (n_m,):
            raise ValueError(f"ridge.shape={rho_rel.shape} but expected ({n_m},), one per material")
        if rho_rel.size and rho_rel.min() < 0:
            raise ValueError("ridge holds negative values but expected weights >= 0")
    x0 = None
    if beta0 is not None:
        x0 = _check_beta(beta0, n_v)
        if x0.shape[1] != n_m:
            raise ValueError(f"beta0.shape={x0.shape} but expected ({n_v}, {n_m})")

    t0 = time.perf_counter()
    g, h, counts = _blending_gram(a_, y_, w_, v_, c_, n_v, workers)
    t1 = time.perf_counter()
    trace = np.einsum("vii->v", g)
    valid = (counts > 0) & (trace > 0)
    beta = np.zeros((n_v, n_m))
    kkt = np.zeros(n_v)
    lam = 0.0
    iterations = 0
    idx = np.flatnonzero(valid)
    if rho_rel is not None and idx.size:
        for m in np.flatnonzero(rho_rel > 0):
            diag = g[idx, m, m]
            if (diag > 0).any():
                g[:, m, m] += rho_rel[m] * float(np.median(diag[diag > 0]))
    if idx.size and n_m:
        lam = lam_rel * float(np.median(trace[idx] / n_m))

        def solve_part(part: IntArray) -> tuple[Float64Array, Float64Array, int]:
            return nnls_gram(
                g[part],
                h[part] - lam,
                method=meth,
                x0=None if x0 is None else x0[part],
                tol=tol,
                max_iter=sweeps,
            )

        # Independent problems: a part's answers do not depend on the others in the batch.
        n_parts = max(1, min(workers, idx.size // _MIN_PART_VERTICES))
        parts = np.array_split(idx, n_parts)
        for part, (bx, kx, it) in zip(parts, map_threads(solve_part, parts, workers), strict=True):
            beta[part], kkt[part] = bx, kx
            iterations = max(iterations, it)
    t2 = time.perf_counter()
    return BlendResult(
        beta=beta,
        valid=valid,
        kkt=kkt,
        iterations=iterations,
        l1_absolute=lam,
        seconds={"gram": t1 - t0, "solve": t2 - t1},
    )


# --------------------------------------------------------------------------------------------
# B2: material coefficients
# --------------------------------------------------------------------------------------------


def solve_materials(
    a: npt.ArrayLike,
    y: npt.ArrayLike,
    weights: npt.ArrayLike,
    vertex: npt.ArrayLike,
    beta: npt.ArrayLike,
    *,
    n_materials: int | None = None,
    tol: float = 1e-12,
    workers: int = 1,
    free: npt.ArrayLike | None = None,
) -> tuple[Float64Array, Float64Array]:
    """Step B2: the material coefficients for fixed blending weights, one NNLS per channel.

    Parameters
    ----------
    a : array_like of shape (P, B, 3), float32 or float64
        Radiance of basis BRDF ``b`` with unit weight, per sample and channel.
    y : array_like of shape (P, 3)
        Observed radiance.
    weights : array_like of shape (P,) or (P, 3)
        ``kappa[p] * omega[p, c]`` (>= 0).
    vertex : array_like of shape (P,), int
        Vertex of each sample, in ``[0, V)``.
    beta : array_like of shape (V, M)
        Blending weights (>= 0).
    n_materials : int, optional
        ``M``, checked against ``beta`` when given.
    tol : float, default 1e-12
        Tolerance of the active-set solver (:func:`nnls_gram`).
    workers : int, default 1
        Threads for the chunks' Grams; they are summed in chunk order, so the result does not
        depend on ``workers``.
    free : array_like of shape (M, B), bool, optional
        Which coefficients are solved for (every channel); the others are held at 0 (a pure
        specular material, :func:`lobe_materials`, has one free lobe). Default all.

    Returns
    -------
    c : ndarray of shape (M, B, 3), float64
        ``c >= 0``; coefficients that no sample constrains (a material with ``beta = 0``
        wherever there is data, a basis that is 0 on all its samples) are 0.
    kkt : ndarray of shape (3,), float64
        KKT residual of each channel's problem.

    Raises
    ------
    ValueError, TypeError
        On mismatched shapes, non-finite or negative values, or indices out of range.

    Notes
    -----
    Per channel ``c`` the unknowns are the ``M B`` coefficients ``c[m, b, c]`` and the rows
    ``X[p, (m, b)] = beta[x_p, m] a[p, b, c]``, so

        min_{c >= 0} 1/2 || W^{1/2} (y - X c) ||^2 = 1/2 c^T H c - g^T c + const,
        H = X^T W X,  g = X^T W y.

    ``H`` and ``g`` are accumulated in float64 over chunks of rows (``C.T @ C`` on the scaled
    chunk ``C = W^{1/2} X``, BLAS SYRK) and the three problems are solved together by the
    exact active-set method of :func:`nnls_gram`. The KKT residual is recomputed from ``H`` and
    ``g`` (ALGORITHMS.md 7.3 warns against trusting a solver's own report).
    """
    a_ = _as_float(a, "a")
    if a_.ndim != 3 or a_.shape[2] != 3 or a_.shape[1] < 1:
        raise ValueError(f"a.shape={a_.shape} but expected (P, B, 3) with B >= 1")
    b_ = _check_beta(beta)
    n_v, n_m = b_.shape
    if n_materials is not None and _check_int(n_materials, "n_materials", low=0) != n_m:
        raise ValueError(f"n_materials={n_materials} but beta.shape={b_.shape} has M={n_m}")
    a_, y_, w_, v_ = _check_rows(a_, y, weights, vertex, n_v)
    n_rows, n_b = a_.shape[0], a_.shape[1]
    n_u = n_m * n_b
    if free is None:
        held = np.zeros(n_u, dtype=bool)
    else:
        free_ = np.asarray(free)
        if free_.shape != (n_m, n_b) or free_.dtype != np.bool_:
            raise ValueError(
                f"free.shape={free_.shape}, dtype={free_.dtype} but expected ({n_m}, {n_b}) bool"
            )
        held = ~free_.reshape(-1)

    def chunk_gram(s0: int) -> tuple[Float64Array, Float64Array]:
        s1 = min(n_rows, s0 + _CHUNK_ROWS)
        bv = b_[v_[s0:s1]]  # (n, M)
        sw = np.sqrt(np.broadcast_to(w_[s0:s1], (s1 - s0, 3)).astype(np.float64))
        ach = a_[s0:s1].astype(np.float64, copy=False)
        h_k = np.empty((3, n_u, n_u))
        g_k = np.empty((3, n_u))
        for ch in range(3):
            x = (bv[:, :, None] * ach[:, None, :, ch]).reshape(s1 - s0, n_u)
            cx = x * sw[:, ch, None]
            h_k[ch] = cx.T @ cx
            g_k[ch] = cx.T @ (sw[:, ch] * y_[s0:s1, ch])
        return h_k, g_k

    hess = np.zeros((3, n_u, n_u))
    grad = np.zeros((3, n_u))
    starts = range(0, n_rows, _CHUNK_ROWS)
    step = 2 * max(workers, 1)  # chunks in flight at once
    for b0 in range(0, len(starts), step):
        # Summed in chunk order: the serial sum, bit for bit, whatever ``workers`` is.
        for h_k, g_k in map_threads(chunk_gram, starts[b0 : b0 + step], workers):
            hess += h_k
            grad += g_k
    if held.any():  # decoupled unknowns with a zero gradient: the solution holds them at 0
        hess[:, held, :] = 0.0
        hess[:, :, held] = 0.0
        hess[:, held, held] = 1.0
        grad[:, held] = 0.0
    coef, kkt, _ = nnls_gram(hess, grad, tol=tol)
    return np.ascontiguousarray(coef.reshape(3, n_m, n_b).transpose(1, 2, 0)), kkt


# --------------------------------------------------------------------------------------------
# B3: scale ambiguities
# --------------------------------------------------------------------------------------------


def vertex_weights(beta: npt.ArrayLike, c: npt.ArrayLike) -> Float64Array:
    """Per-vertex basis weights ``w[x, b, c] = sum_m beta[x, m] c[m, b, c]``.

    Parameters
    ----------
    beta : array_like of shape (V, M)
    c : array_like of shape (M, B, 3)

    Returns
    -------
    w : ndarray of shape (V, B, 3), float64
    """
    b_ = _check_beta(beta)
    c_ = _check_materials(c)
    if c_.shape[0] != b_.shape[1]:
        raise ValueError(
            f"beta.shape={b_.shape} and c.shape={c_.shape} but expected "
            "beta (V, M) and c (M, B, 3) with the same M"
        )
    return np.asarray(np.einsum("vm,mbc->vbc", b_, c_))


def predict(a: npt.ArrayLike, vertex: npt.ArrayLike, w: npt.ArrayLike) -> Float64Array:
    """Predicted radiance ``sum_b w[vertex[p], b, c] a[p, b, c]`` of every sample.

    Parameters
    ----------
    a : array_like of shape (P, B, 3)
    vertex : array_like of shape (P,), int
    w : array_like of shape (V, B, 3)
        Per-vertex basis weights (:func:`vertex_weights`).

    Returns
    -------
    radiance : ndarray of shape (P, 3), float64
    """
    a_ = _as_float(a, "a")
    w_ = _as_float(w, "w").astype(np.float64, copy=False)
    if a_.ndim != 3 or a_.shape[2] != 3:
        raise ValueError(f"a.shape={a_.shape} but expected (P, B, 3)")
    if w_.ndim != 3 or w_.shape[1:] != a_.shape[1:]:
        raise ValueError(f"w.shape={w_.shape} but expected (V, {a_.shape[1]}, 3) to match a")
    v_ = _check_index(vertex, a_.shape[0], w_.shape[0])
    out = np.empty((a_.shape[0], 3))
    for s0 in range(0, a_.shape[0], _CHUNK_ROWS):
        s1 = min(a_.shape[0], s0 + _CHUNK_ROWS)
        out[s0:s1] = np.einsum("pbc,pbc->pc", a_[s0:s1], w_[v_[s0:s1]])
    return out


def data_term(
    a: npt.ArrayLike,
    y: npt.ArrayLike,
    weights: npt.ArrayLike,
    vertex: npt.ArrayLike,
    w: npt.ArrayLike,
) -> float:
    """Weighted residual ``sum_{p,c} weights[p, c] (y[p, c] - predict(a, vertex, w)[p, c])^2``.

    Parameters
    ----------
    a : array_like of shape (P, B, 3)
    y : array_like of shape (P, 3)
    weights : array_like of shape (P,) or (P, 3)
    vertex : array_like of shape (P,), int
    w : array_like of shape (V, B, 3)

    Returns
    -------
    value : float
        Twice the data part of the objective minimised by B1 and B2.
    """
    w_ = _as_float(w, "w")
    if w_.ndim != 3:
        raise ValueError(f"w.shape={w_.shape} but expected (V, B, 3)")
    a_, y_, wt, v_ = _check_rows(a, y, weights, vertex, w_.shape[0])
    r = y_.astype(np.float64) - predict(a_, v_, w_)
    return float(np.sum(wt * r * r))


def renormalise(c: npt.ArrayLike, beta: npt.ArrayLike) -> tuple[Float64Array, Float64Array]:
    """Remove the per-material scale between ``beta`` and ``c`` (ALGORITHMS.md 5.6, required).

    Parameters
    ----------
    c : array_like of shape (M, B, 3)
    beta : array_like of shape (V, M)

    Returns
    -------
    c : ndarray of shape (M, B, 3), float64
        Every material with a non-zero coefficient has ``max_{b,c} c[m, b, c] = 1``.
    beta : ndarray of shape (V, M), float64
        ``beta[:, m]`` times the same factor, so :func:`vertex_weights` is unchanged.

    Notes
    -----
    ``beta[:, m] -> t_m beta[:, m]``, ``c[m] -> c[m] / t_m`` leaves the data term unchanged,
    while the L1 term ``lambda sum beta`` would drive ``beta -> 0`` and ``c -> inf`` over the
    iterations; fixing ``t_m = max_{b,c} c[m, b, c]`` after every B2 removes that freedom.
    All-zero materials are left as they are.
    """
    c_ = _check_materials(c).copy()
    b_ = _check_beta(beta).copy()
    if c_.shape[0] != b_.shape[1]:
        raise ValueError(f"beta.shape={b_.shape} and c.shape={c_.shape} but expected the same M")
    t = c_.reshape(c_.shape[0], -1).max(axis=1, initial=0.0)
    t = np.where(t > 0, t, 1.0)
    return c_ / t[:, None, None], b_ * t[None, :]


def fix_gauge(
    c: npt.ArrayLike,
    beta: npt.ArrayLike,
    *,
    reference_albedo: float = 0.5,
    valid: npt.ArrayLike | None = None,
    lambert_index: int = 0,
) -> tuple[Float64Array, Float64Array, Float64Array]:
    """Fix the per-channel light/albedo scale: mean Lambert weight ``reference_albedo``.

    Parameters
    ----------
    c : array_like of shape (M, B, 3)
    beta : array_like of shape (V, M)
    reference_albedo : float, default 0.5
        Target of the mean over valid vertices of ``w[x, lambert_index, c]``, every channel.
    valid : array_like of shape (V,), bool, optional
        Vertices to average over; default those with some ``beta > 0``.
    lambert_index : int, default 0
        Index of the Lambert basis BRDF.

    Returns
    -------
    c : ndarray of shape (M, B, 3), float64
        ``c[:, :, ch] * light_scale[ch]``.
    beta : ndarray of shape (V, M), float64
        Unchanged (a copy).
    light_scale : ndarray of shape (3,), float64
        ``s_c``: divide every lighting ``L_{i,c}`` (hence every ``a[..., c]``) by it, so that the
        predicted radiance is unchanged. 1 in a channel whose mean Lambert weight is 0.

    Notes
    -----
    ``L_{i,c} -> L_{i,c} / s_c`` for all images with ``c_{m,b,c} -> s_c c_{m,b,c}`` leaves the
    data term unchanged: three gauge degrees of freedom (brightness and white balance,
    ALGORITHMS.md 5.8), fixed here by ``s_c = reference_albedo / mean_x w[x, 0, c]``. The
    condition depends on ``w = beta c`` only, so :func:`renormalise` afterwards keeps it: call
    this first, then :func:`renormalise`, and both normalisations hold. Applying it twice
    gives ``light_scale = 1`` the second time.
    """
    c_ = _check_materials(c)
    b_ = _check_beta(beta).copy()
    if c_.shape[0] != b_.shape[1]:
        raise ValueError(f"beta.shape={b_.shape} and c.shape={c_.shape} but expected the same M")
    target = _check_real(reference_albedo, "reference_albedo", low=0.0)
    if target <= 0:
        raise ValueError(f"reference_albedo={reference_albedo!r} but expected a number > 0")
    n_b = c_.shape[1]
    lam_idx = _check_int(lambert_index, "lambert_index", low=0)
    if lam_idx >= n_b:
        raise ValueError(f"lambert_index={lambert_index} but expected in [0, {n_b})")
    if valid is None:
        mask = (b_ > 0).any(axis=1)
    else:
        mask = np.asarray(valid)
        if mask.shape != (b_.shape[0],) or mask.dtype != np.bool_:
            raise ValueError(
                f"valid.shape={mask.shape}, dtype={mask.dtype} but expected ({b_.shape[0]},) bool"
            )
    mean = (b_[mask] @ c_[:, lam_idx, :]).mean(axis=0) if mask.any() else np.zeros(3)
    scale = np.where(mean > 0, target / np.where(mean > 0, mean, 1.0), 1.0)
    return c_ * scale[None, None, :], b_, scale
