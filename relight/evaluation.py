"""Evaluation of a relit model against a synthetic scene's ground truth (DESIGN.md section 6).

The protocol follows Stanford-ORB [1]_:

* **Relighting.** The model is rendered from the held-out cameras under the held-out lights
  (``synthetic/test/``) and compared with Mitsuba's photos inside the object mask, in HDR
  (PSNR-H) and after tone mapping (PSNR-L), after a per-channel least-squares scale that removes
  the light/albedo scale no inverse renderer can recover. The true reflectance is rendered the
  same way by our forward model: its score is the ceiling the forward model allows, so that the
  report separates the inverse problem's error from the forward model's.
* **Albedo.** The diffuse weights against the true albedo, PSNR after the same per-channel
  scale, two ways: over the observed vertices, each counted once, and, as Stanford-ORB does,
  in images: both albedos rendered through the held-out cameras (barycentric, as the photos
  see the surface) and compared inside the object masks, so that a vertex counts by the area
  it covers.
* **Lighting.** Per training photo, the angular error of the dominant light direction and the
  scale-invariant error of the irradiance (the map convolved with the clamped cosine), since a
  diffuse object reveals no more of the light than that [2]_.

The kernels are pure numpy; :func:`evaluate_scene` is the I/O edge used by the ``evaluate`` rule.

References
----------
.. [1] Z. Kuang et al., "Stanford-ORB: A Real-World 3D Object Inverse Rendering Benchmark",
   NeurIPS 2023 Datasets and Benchmarks.
.. [2] R. Ramamoorthi, P. Hanrahan, "A signal-processing framework for inverse rendering",
   SIGGRAPH 2001.
"""

from __future__ import annotations

import json
import logging
import math
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from relight import sphere
from relight.brdf import Lambert
from relight.cameras import read_colmap_model
from relight.imageio import atomic_path, read_exr, read_mask, write_png
from relight.linearise import linear_to_srgb
from relight.metrics import channel_scale, psnr_hdr, psnr_ldr

__all__ = [
    "LUMINANCE",
    "albedo_pixels_in_view",
    "albedo_psnr",
    "angular_error_deg",
    "dominant_direction",
    "evaluate_scene",
    "held_out_photos",
    "irradiance_map",
    "light_errors",
    "relit_metrics",
    "scale_invariant_error",
]

log = logging.getLogger(__name__)

#: Rec. 709 luminance weights of linear RGB.
LUMINANCE = np.array([0.2126, 0.7152, 0.0722])

# Direction-pairs evaluated at once by the dense sphere convolutions (memory: 8 bytes each).
_CHUNK_PAIRS = 1 << 22


# --------------------------------------------------------------------------------------------
# Sphere maps
# --------------------------------------------------------------------------------------------


def _map_kind(light: np.ndarray, name: str = "light") -> str:
    """``"oct"`` for (n, n, 3) or (n, n), ``"latlong"`` for (h, 2h, 3) or (h, 2h)."""
    if light.ndim in (2, 3) and (light.ndim == 2 or light.shape[2] in (1, 3)):
        h, w = light.shape[:2]
        if h == w and h > 0 and h % 2 == 0:
            return "oct"
        if w == 2 * h and h > 0:
            return "latlong"
    raise ValueError(
        f"{name}.shape={light.shape} but expected an octahedral map (n, n, 3) with n even or a "
        "lat-long map (h, 2h, 3)"
    )


def _luminance(light: np.ndarray) -> np.ndarray:
    if light.ndim == 3 and light.shape[2] == 3:
        return np.asarray(light @ LUMINANCE)
    return np.asarray(light.reshape(light.shape[:2]), dtype=np.float64)


def _samples(light: np.ndarray, name: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Texel directions (k, 3), solid angles (k,) and luminance (k,) of a sphere map."""
    light = np.asarray(light, dtype=np.float64)
    if _map_kind(light, name) == "oct":
        n = light.shape[0]
        dirs = sphere.oct_texel_directions(n)
        omega = sphere.oct_solid_angles(n)
    else:
        h, w = light.shape[:2]
        dirs = sphere.latlong_directions(h, w)
        omega = sphere.latlong_solid_angles(h, w)
    if not np.all(np.isfinite(light)):
        raise ValueError(f"{name} has non-finite values")
    return dirs.reshape(-1, 3), omega.reshape(-1), _luminance(light).reshape(-1)


def dominant_direction(
    light: npt.ArrayLike, exponent: float = 64.0, *, candidates: int = 32, iterations: int = 100
) -> np.ndarray:
    """Direction of the strongest light: the maximum of the luminance smoothed by a cosine lobe.

    Parameters
    ----------
    light : array_like of shape (n, n, 3) or (h, 2h, 3)
        A world-frame octahedral map (texel-mean radiance, :mod:`relight.sphere`) or a lat-long
        map in the project's convention; linear RGB (a single channel is taken as luminance).
    exponent : float
        Exponent e of the smoothing lobe ``(e + 1) / (2 pi) max(0, d . w)^e``; 64 (the
        default) is about 8.5 degrees to half maximum, so a sun or a compact bright source
        wins and a single noisy texel does not.
    candidates : int
        Side of the octahedral grid of starting directions (even); its spacing must be finer
        than the lobe.
    iterations : int
        Most fixed-point steps of the refinement.

    Returns
    -------
    direction : ndarray of shape (3,)
        Unit vector, world frame.

    Raises
    ------
    ValueError
        If ``light`` is not a sphere map, has non-finite values or no positive luminance, or
        ``exponent`` is not >= 1.

    Notes
    -----
    The smoothed luminance is ``C(d) = sum_j Y_j Omega_j (e + 1) / (2 pi) max(0, d . w_j)^e``
    over the texels j (directions w_j, exact solid angles Omega_j). It is evaluated on the
    ``candidates x candidates`` octahedral texel directions, and the best one is refined to the
    local maximum by the fixed-point iteration ``d <- normalise(sum_j a_j (d . w_j)^(e-1) w_j)``
    (``a_j = Y_j Omega_j``), whose fixed points are exactly the stationary points of ``C`` on
    the sphere (a mean shift with the lobe as kernel).
    """
    arr = np.asarray(light, dtype=np.float64)
    if not (isinstance(exponent, int | float) and math.isfinite(exponent) and exponent >= 1):
        raise ValueError(f"{exponent=} but expected a finite float >= 1")
    dirs, omega, lum = _samples(arr, "light")
    amount = np.maximum(lum, 0.0) * omega
    keep = amount > 0
    if not keep.any():
        raise ValueError("light has no positive luminance: no dominant direction")
    dirs, amount = dirs[keep], amount[keep]
    starts = sphere.oct_texel_directions(candidates).reshape(-1, 3)
    step = max(1, _CHUNK_PAIRS // len(dirs))
    score = np.empty(len(starts))
    for a in range(0, len(starts), step):
        cos = np.maximum(starts[a : a + step] @ dirs.T, 0.0)
        score[a : a + step] = (cos**exponent) @ amount
    d = starts[int(np.argmax(score))]
    for _ in range(iterations):
        cos = dirs @ d
        pull = np.where(cos > 0, np.maximum(cos, 0.0) ** (exponent - 1.0), 0.0)
        moved = (amount * pull) @ dirs
        norm = float(np.linalg.norm(moved))
        if norm == 0.0:
            break
        moved /= norm
        done = float(np.linalg.norm(moved - d)) < 1e-12
        d = moved
        if done:
            break
    return np.asarray(d)


def angular_error_deg(a: npt.ArrayLike, b: npt.ArrayLike) -> np.ndarray | float:
    """Angle in degrees between directions (need not be unit).

    Parameters
    ----------
    a, b : array_like of shape (..., 3)
        Broadcast against each other.

    Returns
    -------
    float or ndarray of shape (...)

    Raises
    ------
    ValueError
        If the last axis is not 3 or a vector is zero.
    """
    a_, b_ = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    if a_.shape[-1:] != (3,) or b_.shape[-1:] != (3,):
        raise ValueError(f"{a_.shape=} and {b_.shape=} but expected (..., 3)")
    na, nb = np.linalg.norm(a_, axis=-1), np.linalg.norm(b_, axis=-1)
    if np.any(na == 0) or np.any(nb == 0):
        raise ValueError("a zero vector has no direction")
    # atan2 of |a x b| and a . b: accurate at small and large angles alike
    angle = np.degrees(np.arctan2(np.linalg.norm(np.cross(a_, b_), axis=-1), np.sum(a_ * b_, -1)))
    return float(angle) if np.ndim(angle) == 0 else np.asarray(angle)


def _irradiance(light: np.ndarray, ss: int) -> np.ndarray:
    """E (n, n, C) at the texel directions of an octahedral map (n, n, C)."""
    n = light.shape[0]
    normals = sphere.oct_texel_directions(n).reshape(-1, 3)
    sub_dirs, sub_omega = sphere.oct_supersample(n, ss)  # (n, n, ss^2, 3), (n, n, ss^2)
    flat = light.reshape(n * n, -1)
    # radiance of each sub-direction times its solid angle: (n^2 ss^2, C)
    weighted = (sub_omega.reshape(n * n, -1, 1) * flat[:, None, :]).reshape(-1, flat.shape[1])
    sub = sub_dirs.reshape(-1, 3)
    out = np.empty((n * n, flat.shape[1]))
    step = max(1, _CHUNK_PAIRS // len(sub))
    for a in range(0, len(normals), step):
        out[a : a + step] = np.maximum(normals[a : a + step] @ sub.T, 0.0) @ weighted
    return out.reshape(n, n, -1)


def irradiance_map(light: npt.ArrayLike, *, rgb: bool = False, ss: int = 2) -> np.ndarray:
    """Irradiance of a world octahedral map for a surface normal at every texel direction.

    Parameters
    ----------
    light : array_like of shape (n, n, 3) or (n, n)
        Texel-mean radiance on the world octahedral map (a lat-long map: convert it with
        :func:`relight.sphere.latlong_to_oct` first).
    rgb : bool
        Return the irradiance per channel (n, n, 3) rather than its luminance (n, n).
    ss : int
        Sub-directions per texel side of the cosine quadrature.

    Returns
    -------
    irradiance : ndarray of shape (n, n) or (n, n, 3), float64
        ``E[j, i]`` for the normal ``oct_texel_directions(n)[j, i]``.

    Raises
    ------
    ValueError
        If ``light`` is not an octahedral map or has non-finite values.

    Notes
    -----
    ``E(n) = integral L(w) max(0, n . w) dw = sum_j L_j sum_s Omega_js max(0, n . w_js)``: the
    radiance is constant over each texel j (it is a texel mean), and the clamped cosine is
    integrated over the texel by its ``ss x ss`` sub-texels with their exact solid angles
    (:func:`relight.sphere.oct_supersample`). A constant map L gives ``pi L`` for every normal
    to the quadrature's accuracy (about 1e-4 at n = 32, ss = 2).
    """
    arr = np.asarray(light, dtype=np.float64)
    if _map_kind(arr) != "oct":
        raise ValueError(
            f"light.shape={arr.shape} is a lat-long map but expected an octahedral map (n, n, 3)"
            ": convert it with relight.sphere.latlong_to_oct"
        )
    if not np.all(np.isfinite(arr)):
        raise ValueError("light has non-finite values")
    if arr.ndim == 2:
        return _irradiance(arr[..., None], ss)[..., 0]
    if arr.shape[2] == 1:
        return _irradiance(arr, ss)[..., 0]
    irr = _irradiance(arr, ss)
    return irr if rgb else np.asarray(irr @ LUMINANCE)


def scale_invariant_error(
    est: npt.ArrayLike, ref: npt.ArrayLike, weights: npt.ArrayLike | None = None
) -> float:
    """Relative error after the best scale: min_s ||s est - ref|| / ||ref||.

    Parameters
    ----------
    est, ref : array_like, same shape
    weights : array_like, optional
        Non-negative weights of the squared residuals (e.g. texel solid angles), broadcast to
        the shape of ``est``.

    Returns
    -------
    float
        In [0, 1]: 0 when ``est`` is a positive or negative multiple of ``ref``, 1 when it is
        orthogonal to it (or zero). NaN when ``ref`` is zero.

    Raises
    ------
    ValueError
        If the shapes differ or a weight is negative.

    Notes
    -----
    With ``<x, y> = sum w x y``, the best scale is ``s = <est, ref> / <est, est>`` and the error
    is ``sqrt(1 - <est, ref>^2 / (<est, est> <ref, ref>))``, i.e. the sine of the angle between
    the two as vectors.
    """
    e = np.asarray(est, dtype=np.float64)
    r = np.asarray(ref, dtype=np.float64)
    if e.shape != r.shape:
        raise ValueError(f"{e.shape=} and {r.shape=} but expected equal shapes")
    w = np.ones_like(e) if weights is None else np.broadcast_to(np.asarray(weights, float), e.shape)
    if np.any(w < 0):
        raise ValueError("weights has negative values but expected >= 0")
    ee, rr, er = float((w * e * e).sum()), float((w * r * r).sum()), float((w * e * r).sum())
    if rr == 0:
        return math.nan
    s = er / ee if ee > 0 else 0.0
    resid = float((w * (s * e - r) ** 2).sum())
    return math.sqrt(max(resid, 0.0) / rr)


def light_errors(est: npt.ArrayLike, true: npt.ArrayLike, *, exponent: float = 64.0) -> dict:
    """Errors of an estimated light against the true one.

    Parameters
    ----------
    est : array_like of shape (n, n, 3)
        Estimated world octahedral map.
    true : array_like of shape (h, 2h, 3) or (n, n, 3)
        The true map, lat-long (resampled to the estimate's octahedral map for the irradiance)
        or octahedral of the same size.
    exponent : float
        Lobe of :func:`dominant_direction`.

    Returns
    -------
    dict
        ``direction_error_deg``: angle between the dominant directions (the true one found on
        the true map as given); ``direction_est``, ``direction_true``: the two directions;
        ``irradiance_error``: :func:`scale_invariant_error` of the luminance irradiance over the
        sphere of normals, weighted by the texel solid angles; ``irradiance_error_rgb``: the
        same per channel (each with its own scale).

    Raises
    ------
    ValueError
        If ``est`` is not an (n, n, 3) map or ``true`` neither a lat-long map nor an (n, n, 3)
        map.
    """
    e = np.asarray(est, dtype=np.float64)
    t = np.asarray(true, dtype=np.float64)
    if e.ndim != 3 or e.shape[2] != 3 or _map_kind(e, "est") != "oct":
        raise ValueError(f"{e.shape=} but expected an octahedral map (n, n, 3)")
    n = e.shape[0]
    if t.ndim != 3 or t.shape[2] != 3:
        raise ValueError(f"true.shape={t.shape} but expected (h, 2h, 3) or ({n}, {n}, 3)")
    if _map_kind(t, "true") == "latlong":
        t_oct = sphere.latlong_to_oct(t, n, ss=4)
    elif t.shape == e.shape:
        t_oct = t
    else:
        raise ValueError(f"true.shape={t.shape} but expected (h, 2h, 3) or ({n}, {n}, 3)")
    d_est = dominant_direction(e, exponent)
    d_true = dominant_direction(t, exponent)
    if not (np.all(np.isfinite(e)) and np.all(np.isfinite(t_oct))):
        raise ValueError("est or true has non-finite values")
    both = _irradiance(np.concatenate([e, t_oct], axis=2), ss=2)  # (n, n, 6)
    irr_e, irr_t = both[..., :3], both[..., 3:]
    omega = sphere.oct_solid_angles(n)
    return {
        "direction_error_deg": float(angular_error_deg(d_est, d_true)),
        "direction_est": d_est.tolist(),
        "direction_true": d_true.tolist(),
        "irradiance_error": scale_invariant_error(irr_e @ LUMINANCE, irr_t @ LUMINANCE, omega),
        "irradiance_error_rgb": [
            scale_invariant_error(irr_e[..., c], irr_t[..., c], omega) for c in range(3)
        ],
    }


# --------------------------------------------------------------------------------------------
# Reflectance and images
# --------------------------------------------------------------------------------------------


def albedo_psnr(est: npt.ArrayLike, true: npt.ArrayLike, mask: npt.ArrayLike) -> dict:
    """PSNR of an estimated albedo after a per-channel least-squares scale.

    Parameters
    ----------
    est, true : array_like of shape (V, 3)
        Linear albedo per vertex.
    mask : array_like of shape (V,), bool
        Vertices compared (e.g. those observed).

    Returns
    -------
    dict
        ``psnr`` (dB, :func:`relight.metrics.psnr_hdr` with ``scale=True``; inf for a perfect
        match, NaN when the mask is empty), ``scale`` (the 3 per-channel scales applied to
        ``est``), ``n_vertices`` (compared).

    Raises
    ------
    ValueError
        If the shapes do not match.
    """
    e = np.asarray(est, dtype=np.float64)
    t = np.asarray(true, dtype=np.float64)
    m = np.asarray(mask)
    if e.ndim != 2 or e.shape[1] != 3 or e.shape != t.shape or m.shape != e.shape[:1]:
        raise ValueError(f"{e.shape=}, {t.shape=} and {m.shape=} but expected (V, 3), (V, 3), (V,)")
    m = m.astype(bool)
    if not m.any():
        return {"psnr": math.nan, "scale": [math.nan] * 3, "n_vertices": 0}
    return {
        "psnr": psnr_hdr(e, t, m, scale=True),
        "scale": channel_scale(e, t, m).tolist(),
        "n_vertices": int(m.sum()),
    }


def albedo_pixels_in_view(
    mesh: Any,
    view: Any,
    mask: npt.ArrayLike,
    est: npt.ArrayLike,
    true: npt.ArrayLike,
    caster: Any,
) -> np.ndarray:
    """An estimated and the true per-vertex albedo through one camera, inside its mask.

    Parameters
    ----------
    mesh : relight.mesh.Mesh
    view : relight.cameras.View
    mask : array_like of shape (h, w), bool
        The object's pixels in that view.
    est, true : array_like of shape (V, 3)
        Per-vertex albedo (every vertex set: fill the unobserved ones first).
    caster : relight.raycast.RayCaster
        Built on ``mesh``.

    Returns
    -------
    pixels : ndarray of shape (k, 6)
        The estimate's 3 channels, then the truth's, at the k pixels inside the mask that the
        mesh covers by more than half (:func:`relight.render.rasterize`); what
        :func:`albedo_psnr` scores in images.

    Raises
    ------
    ValueError
        If ``est`` and ``true`` are not both (V, 3) for the mesh's V vertices, or the mask is
        not the view's (h, w).
    """
    from relight.render import rasterize

    e = np.asarray(est, dtype=np.float64)
    t = np.asarray(true, dtype=np.float64)
    m = np.asarray(mask, dtype=bool)
    n_v = mesh.n_vertices
    if e.shape != (n_v, 3) or t.shape != (n_v, 3):
        raise ValueError(f"{e.shape=} and {t.shape=} but expected ({n_v}, 3) for the mesh")
    if m.shape != (view.height, view.width):
        raise ValueError(f"{m.shape=} but expected ({view.height}, {view.width}) for {view.name}")
    both, cover = rasterize(mesh, view, np.concatenate([e, t], 1), caster)
    return np.asarray(both[m & (cover > 0.5)], dtype=np.float64)


def _pixel_albedo_psnr(pixels: np.ndarray) -> dict:
    """:func:`albedo_psnr` of pixels (k, 6): the estimate's 3 channels, then the truth's."""
    score = albedo_psnr(pixels[:, :3], pixels[:, 3:], np.ones(len(pixels), bool))
    score["n_pixels"] = score.pop("n_vertices")
    return score


def relit_metrics(
    rendered: npt.ArrayLike,
    coverage: npt.ArrayLike,
    photo: npt.ArrayLike,
    mask: npt.ArrayLike,
    *,
    min_coverage: float = 0.5,
) -> dict:
    """PSNR-H and PSNR-L of a render against a photo inside the object, after a channel scale.

    Parameters
    ----------
    rendered : array_like of shape (h, w, 3)
        Linear render.
    coverage : array_like of shape (h, w)
        Fraction of each pixel the render's mesh covers.
    photo : array_like of shape (h, w, 3)
        Linear reference photo.
    mask : array_like of shape (h, w), bool
        The photo's object mask.
    min_coverage : float
        Pixels compared: ``mask & (coverage > min_coverage)``.

    Returns
    -------
    dict
        ``psnr_h``, ``psnr_l`` (dB, :func:`relight.metrics.psnr_hdr` and
        :func:`relight.metrics.psnr_ldr` with ``scale=True``; NaN when no pixel is compared),
        ``scale`` (the 3 per-channel least-squares scales applied to the render),
        ``n_pixels``.

    Raises
    ------
    ValueError
        If the shapes do not match.
    """
    r = np.asarray(rendered, dtype=np.float64)
    p = np.asarray(photo, dtype=np.float64)
    c = np.asarray(coverage, dtype=np.float64)
    m = np.asarray(mask)
    if r.ndim != 3 or r.shape[2] != 3 or r.shape != p.shape or c.shape != r.shape[:2]:
        raise ValueError(
            f"{r.shape=}, {c.shape=}, {p.shape=} but expected (h, w, 3), (h, w), (h, w, 3)"
        )
    if m.shape != c.shape:
        raise ValueError(f"mask.shape={m.shape} but expected {c.shape}")
    region = m.astype(bool) & (c > min_coverage)
    n = int(region.sum())
    if n == 0:
        return {"psnr_h": math.nan, "psnr_l": math.nan, "scale": [math.nan] * 3, "n_pixels": 0}
    return {
        "psnr_h": psnr_hdr(r, p, region, scale=True),
        "psnr_l": psnr_ldr(r, p, region, scale=True),
        "scale": channel_scale(r, p, region).tolist(),
        "n_pixels": n,
    }


# --------------------------------------------------------------------------------------------
# The scene evaluation (I/O)
# --------------------------------------------------------------------------------------------


def _summary(values: Sequence[float], worst: str) -> dict[str, Any]:
    """Median, mean and worst (``"min"`` or ``"max"``) of the finite-or-inf values."""
    v = np.array([x for x in values if not math.isnan(x)], dtype=np.float64)
    if v.size == 0:
        return {"n": 0, "median": math.nan, "mean": math.nan, "worst": math.nan}
    return {
        "n": int(v.size),
        "median": float(np.median(v)),
        "mean": float(np.mean(v)),
        "worst": float(v.min() if worst == "min" else v.max()),
    }


def _encode(image: np.ndarray) -> np.ndarray:
    srgb = linear_to_srgb(np.clip(np.nan_to_num(image), 0.0, 1.0).astype(np.float32))
    return np.round(srgb * 255.0).astype(np.uint8)


def held_out_photos(
    synthetic_dir: str | Path, manifest: dict | None = None
) -> list[dict[str, Any]]:
    """The held-out photos of a synthetic scene, each manifest entry with its camera.

    Parameters
    ----------
    synthetic_dir : path
        The ``synthetic/`` folder (``manifest.json``, ``test/sparse``).
    manifest : dict, optional
        Its manifest, if already read.

    Returns
    -------
    list of dict
        The manifest's ``test_photos`` entries (``photo``, ``mask``, ``envmap`` relative to
        ``synthetic_dir``), each with ``view``: its :class:`relight.cameras.View`. Empty if
        the scene has none.

    Raises
    ------
    ValueError
        If ``test/sparse`` has no camera for an entry.
    """
    synthetic_dir = Path(synthetic_dir)
    if manifest is None:
        manifest = json.loads((synthetic_dir / "manifest.json").read_text())
    entries = list(manifest.get("test_photos", []))
    if not entries:
        return []
    views = {v.name: v for v in read_colmap_model(synthetic_dir / "test" / "sparse")}
    out = []
    for entry in entries:
        name = entry["name"]
        if name not in views:
            raise ValueError(f"{synthetic_dir}/test/sparse has no camera for {name}")
        out.append({**entry, "view": views[name]})
    return out


def evaluate_scene(
    model_path: str | Path,
    mesh_path: str | Path,
    visibility_path: str | Path,
    synthetic_dir: str | Path,
    evaluation_path: str | Path,
    figures_dir: str | Path,
    *,
    exponent: float = 64.0,
) -> dict[str, Any]:
    """Score a relit model against the ground truth of the synthetic scene it was fitted to.

    Parameters
    ----------
    model_path : path
        ``model.npz`` (:class:`relight.model.RelightModel`).
    mesh_path : path
        The mesh the model's weights live on (``geometry/mesh.ply``).
    visibility_path : path
        ``visibility/visibility.npz`` of that mesh; its resolution is the one renders use.
    synthetic_dir : path
        The ``synthetic/`` folder: ``manifest.json``, ``truth.npz``, ``envmaps/``, ``test/``.
    evaluation_path : path
        The JSON report written (atomically).
    figures_dir : path
        Folder receiving ``<test stem>.png`` per held-out photo: Mitsuba's photo | the model
        relit | the true reflectance relit by our forward model, sRGB, each render scaled by
        its per-channel least-squares scale (the one the metrics use) so all three share the
        photo's exposure.
    exponent : float
        Lobe of :func:`dominant_direction`.

    Returns
    -------
    dict
        The report: ``test_photos`` (per held-out photo, ``model`` and ``truth``
        :func:`relit_metrics`, and ``albedo_image``: :func:`albedo_psnr` of the albedo
        rendered through the photo's camera, inside its mask, with its own channel scale),
        ``relit`` (their summaries: median, mean, worst), ``albedo`` (:func:`albedo_psnr` over
        the observed vertices, each counted once, and in ``images`` over the held-out photos'
        pixels pooled, one channel scale for all: Stanford-ORB's image-space measure, which
        weighs a vertex by the area it covers in those views), ``lights`` (per training photo,
        :func:`light_errors`) and ``light`` (their summaries). Parts that cannot be computed
        (no held-out photos, a mesh other than the synthetic one, no true map) are reported in
        ``skipped``. Infinite and NaN values are written as JSON's ``Infinity`` and ``NaN``.

    Raises
    ------
    ValueError
        If the model, mesh and visibility disagree on the number of vertices.
    """
    from relight.cli import load_materials
    from relight.mesh import load_mesh
    from relight.model import RelightModel, fill_unobserved
    from relight.raycast import RayCaster
    from relight.render import render_image
    from relight.visibility import Visibility

    start = time.perf_counter()
    synthetic = Path(synthetic_dir)
    figures = Path(figures_dir)
    figures.mkdir(parents=True, exist_ok=True)
    model = RelightModel.load(model_path)
    mesh = load_mesh(mesh_path)
    vis = Visibility.load(visibility_path)
    n_v = mesh.n_vertices
    if model.weights.shape[0] != n_v or vis.n_vertices != n_v:
        raise ValueError(
            f"the model has {model.weights.shape[0]} vertices, the visibility {vis.n_vertices} "
            f"but the mesh {n_v}"
        )
    manifest = json.loads((synthetic / "manifest.json").read_text())
    skipped: list[str] = []
    try:
        truth_basis, truth_weights = load_materials(synthetic / "truth.npz", n_v)
        truth_albedo = truth_weights[:, 0, :]
    except ValueError as err:
        truth_basis, truth_weights, truth_albedo = None, None, None
        skipped.append(f"true reflectance: {err}")
    caster = RayCaster(mesh.vertices, mesh.faces)
    # Vertices no training photo saw take their neighbours' reflectance, as in every render
    # of the product (relight-render, the re-renders).
    model_weights = fill_unobserved(mesh.faces, model.weights, model.observed)

    # (a) relighting of the held-out photos, and (b) their albedo images
    per_test: list[dict[str, Any]] = []
    albedo_pixels: list[np.ndarray] = []
    is_lambert = isinstance(model.basis.lobes[0], Lambert)
    image_albedo = truth_albedo if is_lambert else None
    tests = held_out_photos(synthetic, manifest)
    if not tests:
        skipped.append("relighting: the scene has no held-out photos (synthetic.n_test_photos)")
    for entry in tests:
        t0 = time.perf_counter()
        view = entry["view"]
        photo = read_exr(synthetic / entry["photo"])
        mask = read_mask(synthetic / entry["mask"], shape=photo.shape[:2])
        env = read_exr(synthetic / entry["envmap"])
        row: dict[str, Any] = {"name": view.name, "model": None, "truth": None}
        panels = [photo]
        for who, weights, basis in (
            ("model", model_weights, model.basis),
            ("truth", truth_weights, truth_basis),
        ):
            if weights is None or basis is None:
                continue
            image, coverage, _ = render_image(
                mesh,
                view,
                weights,
                basis,
                envmap=env,
                visibility=vis,
                resolution=vis.resolution,
                caster=caster,
            )
            row[who] = relit_metrics(image, coverage, photo, mask)
            panels.append(image * np.asarray(row[who]["scale"], dtype=np.float32))
        write_png(figures / f"{Path(view.name).stem}.png", _encode(np.concatenate(panels, 1)))
        if image_albedo is not None:
            pixels = albedo_pixels_in_view(
                mesh, view, mask, model_weights[:, 0, :], image_albedo, caster
            )
            row["albedo_image"] = _pixel_albedo_psnr(pixels)
            albedo_pixels.append(pixels)
        row["seconds"] = round(time.perf_counter() - t0, 3)
        per_test.append(row)
        log.info(
            "%s: model PSNR-H %.2f dB, PSNR-L %.2f dB; truth PSNR-H %s",
            view.name,
            row["model"]["psnr_h"],
            row["model"]["psnr_l"],
            "-" if row["truth"] is None else f"{row['truth']['psnr_h']:.2f} dB",
        )
    relit: dict[str, Any] = {}
    for who in ("model", "truth"):
        rows = [r[who] for r in per_test if r[who] is not None]
        if rows:
            relit[who] = {
                key: _summary([r[key] for r in rows], "min") for key in ("psnr_h", "psnr_l")
            }

    # (b) albedo over the observed vertices
    albedo: dict[str, Any] | None = None
    if truth_albedo is None:
        pass
    elif not is_lambert:
        skipped.append(f"albedo: the model's first lobe is {model.basis.names[0]}, not Lambert")
    else:
        albedo = albedo_psnr(model.weights[:, 0, :], truth_albedo, model.observed)
        if albedo_pixels:
            albedo["images"] = _pixel_albedo_psnr(np.concatenate(albedo_pixels))

    # (c) the light of every training photo
    lights: list[dict[str, Any]] = []
    for k, name in enumerate(model.photo_names):
        path = synthetic / "envmaps" / f"{Path(name).stem}.exr"
        if not path.is_file():
            skipped.append(f"light of {name}: no true map {path}")
            continue
        lights.append(
            {"name": name, **light_errors(model.light[k], read_exr(path), exponent=exponent)}
        )
    light = {
        "direction_error_deg": _summary([r["direction_error_deg"] for r in lights], "max"),
        "irradiance_error": _summary([r["irradiance_error"] for r in lights], "max"),
    }

    report: dict[str, Any] = {
        "model": str(model_path),
        "synthetic": str(synthetic),
        "n_vertices": n_v,
        "visibility_resolution": vis.resolution,
        "relit": relit,
        "albedo": albedo,
        "light": light,
        "test_photos": per_test,
        "lights": lights,
        "skipped": skipped,
        "seconds": round(time.perf_counter() - start, 3),
    }
    with atomic_path(evaluation_path) as tmp:
        Path(tmp).write_text(json.dumps(report, indent=2) + "\n")
    log.info(
        "evaluation: relit PSNR-H median %s, albedo PSNR %s (in images %s), light direction "
        "error median %s",
        relit.get("model", {}).get("psnr_h", {}).get("median"),
        None if albedo is None else albedo["psnr"],
        None if albedo is None else albedo.get("images", {}).get("psnr"),
        light["direction_error_deg"]["median"],
    )
    return report
