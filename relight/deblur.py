"""The footprint's blur of a per-vertex albedo, and its regularised inverse.

A sample averages its photo over a footprint (``samples.footprint_scale``), and between
vertices the rendered surface is the barycentric blend of theirs, so a vertex's samples see
``(1 - b) a_u + b (N a)_u``: its own albedo and, with weight ``b``, the mean of its 1-ring
``N a``. A per-vertex albedo fitted to the samples is that blur of the true one.

:func:`footprint_blur` gives ``b`` per vertex from its samples' footprints, on a model of a
regular mesh: the footprint's square (side ``f`` px), the pixel's box and a Gaussian point
spread, averaged against the vertex's hat function of spacing ``h``. ``h`` follows from the
footprint's definition: a disc of ``footprint_scale`` times the radius of the vertex's area,
whose area on a regular mesh is ``sqrt(3) / 2 h^2``, drawn as the square of the same area.

:func:`deblur_albedo` inverts the blur per channel with a Gaussian prior that pulls each
vertex towards the blurred value by the detail the blur takes away: it minimises
``sum_u (f_u - (B a)_u)^2 / s_u + sum_u (a_u - f_u)^2 / t``, where ``s_u`` is the vertex's
own least-squares variance and ``t = mean(b)^2 tau^2``. ``tau^2`` is the variance of the
true albedo's 1-ring detail, estimated from the data: the precision-weighted mean of
``(L f)_u^2`` less its noise, ``s_u (1 + 1 / deg_u)``, over ``(1 - mean(b))^2``. Where the
noise explains all the detail (``tau^2 <= 0``) the channel is left as it is. There is no
tuned constant: the blur comes from the footprints and the prior from the data.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import numpy.typing as npt
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from relight.mesh import vertex_adjacency

__all__ = ["deblur_albedo", "footprint_blur", "ring_mean"]

# The side of the footprint's square over the vertex spacing, per unit footprint_scale, on a
# regular mesh: sqrt(pi) r / h with r = sqrt(sqrt(3) / 2 h^2 / pi).
_SIDE_PER_SCALE = math.sqrt(math.pi) * math.sqrt(math.sqrt(3.0) / (2.0 * math.pi))


def footprint_blur(
    footprint_px: npt.ArrayLike,
    vertex: npt.ArrayLike,
    n_vertices: int,
    *,
    footprint_scale: float = 0.5,
    psf_px: float = 0.5,
) -> np.ndarray:
    """The share ``b`` of a vertex's samples that its 1-ring contributes.

    Parameters
    ----------
    footprint_px : array_like of shape (P,)
        Each used sample's footprint side in pixels (``samples.npz``'s ``footprint_px``).
    vertex : array_like of shape (P,), int
        Each sample's vertex.
    n_vertices : int
    footprint_scale : float
        The samples stage's ``footprint_scale`` the footprints were drawn with.
    psf_px : float
        Standard deviation of the photos' Gaussian point spread, in pixels.

    Returns
    -------
    ndarray of shape (n_vertices,)
        ``b`` in ``[0, 1)``, the mean over the vertex's samples of ``1 - share``, with
        ``share = (1 - sqrt(2 / pi) sd / h)^2`` (a tensor product of the 1D hat's mean under a
        Gaussian of the kernel's ``sd``, ``sd^2 = f^2 / 12 + 1 / 12 + psf_px^2``), and ``h =
        f / (footprint_scale * 0.93)``; 0 where a vertex has no sample.

    Raises
    ------
    ValueError
        If the shapes disagree, a footprint is not positive and finite, a vertex index is out
        of range, or ``footprint_scale`` or ``psf_px`` is out of range.
    """
    f = np.asarray(footprint_px, dtype=np.float64)
    v = np.asarray(vertex)
    if f.ndim != 1 or v.shape != f.shape:
        raise ValueError(f"{f.shape=} and {v.shape=} but expected (P,) and (P,)")
    if not footprint_scale > 0 or not psf_px >= 0:
        raise ValueError(f"{footprint_scale=} must be > 0 and {psf_px=} >= 0")
    if f.size and (not np.all(np.isfinite(f)) or f.min() <= 0):
        raise ValueError("footprint_px holds values that are not positive and finite")
    if v.size and (v.min() < 0 or v.max() >= n_vertices):
        raise ValueError(f"vertex indices outside [0, {n_vertices})")
    h = f / (footprint_scale * _SIDE_PER_SCALE)
    sd = np.sqrt(f**2 / 12.0 + 1.0 / 12.0 + psf_px**2)
    share = np.clip(1.0 - math.sqrt(2.0 / math.pi) * sd / h, 0.0, 1.0) ** 2
    count = np.bincount(v, minlength=n_vertices)
    total = np.bincount(v, weights=1.0 - share, minlength=n_vertices)
    return np.asarray(np.where(count > 0, total / np.maximum(count, 1), 0.0))


def ring_mean(faces: npt.ArrayLike, members: npt.ArrayLike) -> tuple[sp.csr_matrix, np.ndarray]:
    """The 1-ring mean among a subset of a mesh's vertices.

    Parameters
    ----------
    faces : array_like of shape (F, 3), int
    members : array_like of shape (V,), bool
        The vertices kept; edges to the others are dropped.

    Returns
    -------
    mean : scipy.sparse.csr_matrix of shape (k, k)
        Row ``u`` averages the kept neighbours of the ``u``-th kept vertex (a zero row for one
        without any).
    degree : ndarray of shape (k,)
        Their number.
    """
    keep = np.asarray(members, dtype=bool)
    adjacency = vertex_adjacency(np.asarray(faces), keep.shape[0])[keep][:, keep]
    degree = np.asarray(adjacency.sum(axis=1)).ravel()
    mean = sp.diags(1.0 / np.maximum(degree, 1.0)) @ adjacency
    return sp.csr_matrix(mean), degree


def deblur_albedo(
    albedo: npt.ArrayLike,
    variance: npt.ArrayLike,
    blur: npt.ArrayLike,
    faces: npt.ArrayLike,
    observed: npt.ArrayLike,
    *,
    rtol: float = 1e-8,
    max_iter: int = 1000,
) -> tuple[np.ndarray, dict[str, Any]]:
    """Invert the footprint's blur of a per-vertex albedo, regularised by its noise.

    Parameters
    ----------
    albedo : array_like of shape (V, 3)
        The blurred albedo ``f`` (the free albedo).
    variance : array_like of shape (V, 3)
        Each vertex's least-squares variance ``s_u`` of ``f`` (positive where observed).
    blur : array_like of shape (V,)
        ``b`` per vertex (:func:`footprint_blur`), in ``[0, 0.5)``.
    faces : array_like of shape (F, 3), int
    observed : array_like of shape (V,), bool
        The vertices solved; the others keep ``albedo`` and are not neighbours.
    rtol, max_iter : float, int
        Conjugate gradients' relative tolerance and iteration cap.

    Returns
    -------
    albedo : ndarray of shape (V, 3)
        The deblurred albedo, at least 0.
    info : dict
        Per channel ``tau2`` (the estimated detail variance; ``None`` where the channel was left
        as it is), ``cg_iterations`` and ``cg_converged``; ``median_blur`` over the observed
        vertices.

    Raises
    ------
    ValueError
        If the shapes disagree, ``blur`` is outside ``[0, 0.5)`` or an observed vertex's
        variance is not positive and finite.
    """
    f = np.asarray(albedo, dtype=np.float64)
    s = np.asarray(variance, dtype=np.float64)
    b_all = np.asarray(blur, dtype=np.float64)
    obs = np.asarray(observed, dtype=bool)
    n_v = f.shape[0]
    if f.shape != (n_v, 3) or s.shape != f.shape or b_all.shape != (n_v,) or obs.shape != (n_v,):
        raise ValueError(
            f"{f.shape=}, {s.shape=}, {b_all.shape=}, {obs.shape=} but expected "
            "(V, 3), (V, 3), (V,), (V,)"
        )
    if np.any(b_all < 0) or np.any(b_all >= 0.5) or not np.all(np.isfinite(b_all)):
        raise ValueError("blur holds values outside [0, 0.5)")
    if not np.all(np.isfinite(s[obs])) or np.any(s[obs] <= 0):
        raise ValueError("variance holds values that are not positive and finite where observed")
    out = f.copy()
    info: dict[str, Any] = {"tau2": [], "cg_iterations": [], "cg_converged": []}
    k = int(obs.sum())
    if k == 0:
        info["median_blur"] = None
        return out, info
    mean, degree = ring_mean(faces, obs)
    b = np.where(degree > 0, b_all[obs], 0.0)
    info["median_blur"] = float(np.median(b))
    eye = sp.identity(k, format="csr")
    blur_op = sp.csr_matrix(sp.diags(1.0 - b) + sp.diags(b) @ mean)
    laplacian = eye - mean
    for ch in range(3):
        fc, sc = f[obs, ch], s[obs, ch]
        detail = laplacian @ fc
        noise = sc * (1.0 + 1.0 / np.maximum(degree, 1.0))
        weight = 1.0 / noise
        excess = float(np.sum(weight * (detail**2 - noise)) / np.sum(weight))
        if not excess > 0 or not float(np.mean(b)) > 0:
            info["tau2"].append(None)
            info["cg_iterations"].append(0)
            info["cg_converged"].append(True)
            continue
        tau2 = excess / float(np.mean(1.0 - b)) ** 2
        prior = 1.0 / (tau2 * float(np.mean(b)) ** 2)
        precision = sp.diags(1.0 / sc)
        system = blur_op.T @ precision @ blur_op + prior * eye
        rhs = blur_op.T @ (fc / sc) + prior * fc
        count = [0]

        def step(_: np.ndarray, counter: list[int] = count) -> None:
            counter[0] += 1

        x, status = spla.cg(system, rhs, x0=fc, rtol=rtol, maxiter=max_iter, callback=step)
        out[obs, ch] = np.maximum(x, 0.0)
        info["tau2"].append(tau2)
        info["cg_iterations"].append(count[0])
        info["cg_converged"].append(status == 0)
    return out, info
