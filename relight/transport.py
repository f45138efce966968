"""Transport assembly: every sample's row of the bilinear system, sparse, in the Haar domain.

For sample p (vertex x seen in photo i from w_o) and basis BRDF b, the row is the world-frame
octahedral map

    r_pb[k] = V_x[k] * integral over texel k of f_b(w, w_o) max(0, n_x . w) dw,

so that the model's radiance is B_p = sum_b w_xb <r_pb, L_i> for the texel-mean lighting L_i.
Rows are Haar-transformed (orthonormal, so <r, L> = <r_hat, L_hat>) and truncated to their K
largest coefficients (``relight.haar.truncate``): the sparse rows that the inverse renderer
solves with.

Two ways of getting the BRDF factor into the world frame are offered:

- ``direct``: evaluate the analytic lobes at the world texel directions, rotating the
  directions into each vertex's local frame (``relight.brdf.world_slices``); exact up to
  quadrature (ALGORITHMS.md 4.6).
- ``rotation``: tabulate each slice in the local frame (``relight.brdf.tabulate_slice``) and
  carry it to the world frame with the precomputed resampling matrices of the sampled normals,
  blended bilinearly between the four nearest (Wang et al. 2006, the paper's section 4.2).
"""

from __future__ import annotations

import enum
import logging
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import scipy.sparse as sp

from relight import sphere
from relight.brdf import BRDFBasis, tabulate_slice, world_slices
from relight.haar import Selection, haar2d, truncate

__all__ = ["Method", "Transport", "TransportOptions", "assemble_transport", "dense_rows"]

log = logging.getLogger(__name__)


class Method(enum.StrEnum):
    DIRECT = "direct"
    ROTATION = "rotation"


@dataclass(kw_only=True)
class TransportOptions:
    """Options of the transport assembly.

    Attributes
    ----------
    resolution : int
        Side n of the world octahedral map (must match the visibility's).
    keep : int
        Haar coefficients kept per row (K); n^2 keeps everything.
    selection : Selection
        How the kept coefficients are chosen.
    method : Method
    supersample : int
        Sub-texels per texel side when evaluating the BRDF slices.
    local_resolution : int
        Side of the local (hemi-octahedral) slice maps for ``rotation``.
    rotation_grid : int
        Side m of the m x m grid of sampled normals for ``rotation``.
    chunk : int
        Samples per batch (memory ~ chunk x n_lobes x n^2 x 4 bytes, several times).
    """

    resolution: int = 32
    keep: int = 128
    selection: Selection = Selection.MAGNITUDE
    method: Method = Method.DIRECT
    supersample: int = 2
    local_resolution: int = 32
    rotation_grid: int = 32
    chunk: int = 4096

    def __post_init__(self) -> None:
        self.method = Method(self.method)
        self.selection = Selection(self.selection)
        n2 = self.resolution * self.resolution
        if not 1 <= self.keep <= n2:
            raise ValueError(f"{self.keep=} but expected in [1, {n2}] for n = {self.resolution}")
        if self.chunk < 1 or self.supersample < 1:
            raise ValueError(f"{self.chunk=} and {self.supersample=} must be >= 1")


@dataclass
class Transport:
    """Sparse Haar-domain rows, one CSR matrix (n_samples, n^2) per basis BRDF."""

    resolution: int
    keep: int
    rows: list[sp.csr_matrix]
    seconds: dict[str, float] = field(default_factory=dict)

    def radiance(self, light_hat: np.ndarray, weights: np.ndarray) -> np.ndarray:
        """Predicted radiance (n_samples, 3) for Haar lighting (n, n, 3) and weights (k, B, 3)."""
        flat = np.asarray(light_hat, dtype=np.float64).reshape(-1, 3)
        out = np.zeros((self.rows[0].shape[0], 3))
        for b, rows in enumerate(self.rows):
            out += (rows @ flat) * weights[:, b, :]
        return out


def _rotation_slices(
    basis: BRDFBasis, normals: np.ndarray, views: np.ndarray, options: TransportOptions, table: Any
) -> np.ndarray:
    """World-frame slices via local tabulation and the sampled normals' resampling matrices."""
    from relight.rotation import rotate_to_world

    frames, _ = sphere.local_frames(normals)
    wo_local = np.einsum("kij,kj->ki", frames, views)
    local = tabulate_slice(basis, wo_local, options.local_resolution, ss=options.supersample)
    k, n_lobes = local.shape[:2]
    n = options.resolution
    world = rotate_to_world(table, normals, local.reshape(k, n_lobes, -1))
    return np.asarray(world, dtype=np.float32).reshape(k, n_lobes, n, n)


def dense_rows(
    basis: BRDFBasis,
    normals: np.ndarray,
    views: np.ndarray,
    visibility: np.ndarray,
    options: TransportOptions,
    table: Any = None,
) -> np.ndarray:
    """Pixel-domain rows (k, n_lobes, n, n) of a batch of samples (before Haar and truncation)."""
    n = options.resolution
    if visibility.shape != (len(normals), n, n):
        raise ValueError(f"{visibility.shape=} but expected ({len(normals)}, {n}, {n})")
    if options.method is Method.DIRECT:
        tau = world_slices(basis, normals, views, n, ss=options.supersample)
    else:
        tau = _rotation_slices(basis, normals, views, options, table)
    return np.asarray(tau * np.asarray(visibility, dtype=np.float32)[:, None])


def assemble_transport(
    basis: BRDFBasis,
    normals: np.ndarray,
    views: np.ndarray,
    visibility_of: Any,
    options: TransportOptions,
    *,
    table: Any = None,
) -> Transport:
    """Assemble the truncated Haar rows of all samples.

    Parameters
    ----------
    basis : BRDFBasis
    normals : ndarray of shape (k, 3)
        The sampled vertex's normal, per sample (world frame).
    views : ndarray of shape (k, 3)
        Unit direction towards the camera, per sample (world frame).
    visibility_of : callable
        ``visibility_of(sample_indices) -> (len, n, n)`` visible fractions of those samples'
        vertices (e.g. ``lambda s: vis.fraction(vertex[s])``), so that no more than a chunk of
        visibility maps is unpacked at a time.
    options : TransportOptions
    table : RotationTable, optional
        For ``method="rotation"``.

    Returns
    -------
    Transport
    """
    normals = np.asarray(normals, dtype=np.float64)
    views = np.asarray(views, dtype=np.float64)
    k = len(normals)
    if normals.shape != (k, 3) or views.shape != (k, 3):
        raise ValueError(f"{normals.shape=} and {views.shape=} but expected (k, 3) each")
    if options.method is Method.ROTATION and table is None:
        raise ValueError("method 'rotation' needs a rotation table")
    n_lobes = len(basis.lobes)
    n = options.resolution
    parts: list[list[sp.csr_matrix]] = [[] for _ in range(n_lobes)]
    seconds = {"slices": 0.0, "haar": 0.0, "truncate": 0.0}
    for start in range(0, k, options.chunk):
        sel = np.arange(start, min(k, start + options.chunk))
        t0 = time.perf_counter()
        rows = dense_rows(basis, normals[sel], views[sel], visibility_of(sel), options, table)
        t1 = time.perf_counter()
        coeffs = haar2d(rows.reshape(-1, n, n))
        t2 = time.perf_counter()
        if options.keep < n * n:
            csr = truncate(coeffs, options.keep, options.selection).to_csr()
        else:
            csr = sp.csr_matrix(coeffs.reshape(len(coeffs), -1))
        t3 = time.perf_counter()
        seconds["slices"] += t1 - t0
        seconds["haar"] += t2 - t1
        seconds["truncate"] += t3 - t2
        for b in range(n_lobes):
            parts[b].append(csr[b::n_lobes])
    rows_per_lobe = [sp.vstack(p, format="csr") if p else sp.csr_matrix((0, n * n)) for p in parts]
    log.info(
        "transport: %d samples x %d lobes, n = %d, K = %d: %s",
        k,
        n_lobes,
        n,
        options.keep,
        {key: round(v, 2) for key, v in seconds.items()},
    )
    return Transport(resolution=n, keep=options.keep, rows=rows_per_lobe, seconds=seconds)
