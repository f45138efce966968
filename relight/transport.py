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
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import scipy.sparse as sp

from relight import sphere
from relight.brdf import BRDFBasis, tabulate_slice, world_slices
from relight.haar import Selection, haar2d, truncate
from relight.logs import Progress

__all__ = [
    "Method",
    "Transport",
    "TransportOptions",
    "assemble_transport",
    "dense_rows",
    "transport_for_samples",
]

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


_FORMAT = "relight-transport-1"


@dataclass
class Transport:
    """Sparse Haar-domain rows of all samples and basis BRDFs.

    Attributes
    ----------
    resolution : int
        Side n of the world octahedral map.
    keep : int
        Coefficients kept per row (K).
    n_lobes : int
        Basis BRDFs (B).
    matrix : scipy.sparse.csr_matrix of shape (k * B, n^2), float32
        Row ``p * B + b`` is sample ``p``'s row for basis BRDF ``b``: the B rows of a sample
        are adjacent, so a sample's combined row ``sum_b w_b r_pb`` is one slice of the CSR
        arrays with its data scaled (:meth:`combined`).
    seconds : dict of str to float
        Assembly timings.
    sample_index : ndarray of shape (k,), optional
        Which samples of a samples file the rows belong to (kept through save/load).
    """

    resolution: int
    keep: int
    n_lobes: int
    matrix: sp.csr_matrix
    seconds: dict[str, float] = field(default_factory=dict)
    sample_index: np.ndarray | None = None

    def __post_init__(self) -> None:
        n2 = self.resolution * self.resolution
        if self.n_lobes < 1 or self.matrix.shape[1] != n2 or self.matrix.shape[0] % self.n_lobes:
            raise ValueError(
                f"matrix.shape={self.matrix.shape} but expected (k * {self.n_lobes}, {n2})"
            )

    @property
    def n_samples(self) -> int:
        return int(self.matrix.shape[0] // self.n_lobes)

    @property
    def rows(self) -> list[sp.csr_matrix]:
        """One CSR matrix (k, n^2) per basis BRDF (copies)."""
        return [sp.csr_matrix(self.matrix[b :: self.n_lobes]) for b in range(self.n_lobes)]

    def subset(self, samples: np.ndarray | slice) -> Transport:
        """The rows of the given samples (indices, or a slice: shares the arrays)."""
        if isinstance(samples, slice):
            start, stop, step = samples.indices(self.n_samples)
            if step != 1:
                raise ValueError(f"{samples=} but expected a slice with step 1")
            # A view of the CSR arrays, not a copy (a photo's samples are contiguous).
            m = self.matrix
            r0, r1 = start * self.n_lobes, max(start, stop) * self.n_lobes
            p0, p1 = int(m.indptr[r0]), int(m.indptr[r1])
            view = sp.csr_matrix(
                (m.data[p0:p1], m.indices[p0:p1], m.indptr[r0 : r1 + 1] - p0),
                shape=(r1 - r0, m.shape[1]),
                copy=False,
            )
            return Transport(self.resolution, self.keep, self.n_lobes, view)
        else:
            idx = np.asarray(samples, dtype=np.int64)
            rows = (idx[:, None] * self.n_lobes + np.arange(self.n_lobes)).ravel()
            sub = self.matrix[rows]
        return Transport(self.resolution, self.keep, self.n_lobes, sp.csr_matrix(sub))

    def lobes(self, keep: npt.ArrayLike) -> Transport:
        """The rows of the basis BRDFs ``keep`` (indices, in the order given; copies).

        Raises
        ------
        ValueError
            If ``keep`` is empty or holds an index outside ``[0, n_lobes)`` or a repeat.
        """
        idx = np.asarray(keep, dtype=np.int64).ravel()
        if idx.size == 0 or idx.min() < 0 or idx.max() >= self.n_lobes:
            raise ValueError(f"keep={idx.tolist()} but expected indices in [0, {self.n_lobes})")
        if np.unique(idx).size != idx.size:
            raise ValueError(f"keep={idx.tolist()} holds a repeated lobe")
        rows = (np.arange(self.n_samples)[:, None] * self.n_lobes + idx).ravel()
        sub = sp.csr_matrix(self.matrix[rows])
        return Transport(
            self.resolution, self.keep, int(idx.size), sub, dict(self.seconds), self.sample_index
        )

    def basis_radiance(self, light_hat: np.ndarray) -> np.ndarray:
        """Radiance (k, B, 3) of every basis BRDF with unit weight under Haar lighting (n, n, 3)."""
        flat = np.asarray(light_hat, dtype=np.float64).reshape(-1, 3)
        if flat.shape[0] != self.matrix.shape[1]:
            raise ValueError(f"{light_hat.shape=} but expected ({self.resolution},) * 2 + (3,)")
        out = self.matrix @ flat
        return np.asarray(out).reshape(self.n_samples, self.n_lobes, 3)

    def radiance(self, light_hat: np.ndarray, weights: np.ndarray) -> np.ndarray:
        """Predicted radiance (k, 3) for Haar lighting (n, n, 3) and weights (k, B, 3)."""
        w = np.asarray(weights)
        if w.shape != (self.n_samples, self.n_lobes, 3):
            raise ValueError(f"{w.shape=} but expected ({self.n_samples}, {self.n_lobes}, 3)")
        return np.einsum("pbc,pbc->pc", self.basis_radiance(light_hat), w)

    def combined(self, row_weights: np.ndarray) -> sp.csr_matrix:
        """Rows ``sum_b w[p, b] r_pb`` (k, n^2) for per-sample basis weights ``w`` (k, B).

        The result keeps each sample's ``B K`` entries with repeated column indices (scipy
        sums duplicates when densifying or multiplying, so no merge is paid for).
        """
        w = np.asarray(row_weights, dtype=np.float32)
        if w.shape != (self.n_samples, self.n_lobes):
            raise ValueError(f"{w.shape=} but expected ({self.n_samples}, {self.n_lobes})")
        m = self.matrix
        factor = np.repeat(w.ravel(), np.diff(m.indptr))
        data = m.data * factor
        return sp.csr_matrix(
            (data, m.indices, m.indptr[:: self.n_lobes]),
            shape=(self.n_samples, m.shape[1]),
        )

    def save(self, path: str | Path) -> None:
        """Write to an uncompressed ``.npz`` (int16 column indices), atomically."""
        from relight.imageio import atomic_path

        m = self.matrix
        with atomic_path(path) as tmp, open(tmp, "wb") as fh:
            np.savez(
                fh,
                format=np.array(_FORMAT),
                resolution=np.int64(self.resolution),
                keep=np.int64(self.keep),
                n_lobes=np.int64(self.n_lobes),
                shape=np.asarray(m.shape, dtype=np.int64),
                data=m.data.astype(np.float32),
                indices=m.indices.astype(np.int16),
                indptr=m.indptr.astype(np.int64),
                sample_index=(
                    np.zeros(0, np.int64) if self.sample_index is None else self.sample_index
                ),
            )

    @classmethod
    def load(cls, path: str | Path) -> Transport:
        """Read a file written by :meth:`save`."""
        with np.load(path) as f:
            if "format" not in f.files or str(f["format"]) != _FORMAT:
                raise ValueError(f"{path}: not a transport file (expected format {_FORMAT})")
            shape = tuple(int(v) for v in f["shape"])
            matrix = sp.csr_matrix(
                (f["data"], f["indices"].astype(np.int32), f["indptr"]), shape=shape
            )
            index = f["sample_index"] if f["sample_index"].size else None
            return cls(
                int(f["resolution"]),
                int(f["keep"]),
                int(f["n_lobes"]),
                matrix,
                sample_index=index,
            )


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
    parts: list[sp.csr_matrix] = []
    seconds = {"slices": 0.0, "haar": 0.0, "truncate": 0.0}
    counter = Progress(k, "transport", unit="samples", logger=log)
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
        parts.append(sp.csr_matrix(csr, dtype=np.float32))
        counter.advance(len(sel))
    counter.close()
    matrix = (
        sp.csr_matrix(sp.vstack(parts, format="csr"), dtype=np.float32)
        if parts
        else sp.csr_matrix((0, n * n), dtype=np.float32)
    )
    log.info(
        "transport: %d samples x %d lobes, n = %d, K = %d: %s",
        k,
        n_lobes,
        n,
        options.keep,
        {key: round(v, 2) for key, v in seconds.items()},
    )
    return Transport(
        resolution=n, keep=options.keep, n_lobes=n_lobes, matrix=matrix, seconds=seconds
    )


def transport_for_samples(
    mesh_path: str | Path,
    samples_path: str | Path,
    visibility_path: str | Path,
    basis: BRDFBasis,
    options: TransportOptions,
) -> Transport:
    """The transport of every sample of positive confidence in a samples file.

    Parameters
    ----------
    mesh_path, samples_path, visibility_path : path
        The mesh (its normals are used), ``samples.npz`` (:func:`relight.samples.gather`) and
        ``visibility.npz`` (:class:`relight.visibility.Visibility`).
    basis : BRDFBasis
    options : TransportOptions
        ``resolution`` is taken from the visibility file.

    Returns
    -------
    Transport
        With ``sample_index`` the samples' positions in the file (photo order is kept).
    """
    from dataclasses import replace

    from relight.mesh import load_mesh
    from relight.samples import load_samples
    from relight.visibility import Visibility

    mesh = load_mesh(mesh_path)
    samples = load_samples(samples_path)
    vis = Visibility.load(visibility_path)
    index = np.flatnonzero(samples["confidence"] > 0)
    if index.size == 0:
        raise ValueError(f"{samples_path}: no sample has positive confidence")
    if np.any(np.diff(samples["photo"][index]) < 0):
        raise ValueError(f"{samples_path}: samples are not sorted by photo")
    vertex = samples["vertex"][index].astype(np.int64)
    if vertex.max() >= mesh.n_vertices or vis.data.shape[0] != mesh.n_vertices:
        raise ValueError(
            f"{samples_path} / {visibility_path} do not match the mesh {mesh_path} "
            f"({mesh.n_vertices} vertices, visibility of {vis.data.shape[0]})"
        )
    # K is capped at n^2 together with the resolution (the options refuse K > n^2).
    opts = replace(options, resolution=vis.resolution, keep=min(options.keep, vis.resolution**2))
    views = samples["view_world"][index].astype(np.float64)
    table = None
    if opts.method is Method.ROTATION:
        from relight.rotation import build_rotation_table

        table = build_rotation_table(
            opts.local_resolution,
            vis.resolution,
            opts.rotation_grid,
            ss=4,
            domain="pixel",
            threshold=0.0,
        )
    transport = assemble_transport(
        basis,
        mesh.normals[vertex],
        views,
        lambda sel: vis.fraction(vertex[sel]),
        opts,
        table=table,
    )
    return Transport(
        transport.resolution,
        transport.keep,
        transport.n_lobes,
        transport.matrix,
        seconds=transport.seconds,
        sample_index=index,
    )
