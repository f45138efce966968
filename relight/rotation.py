"""Rotation of world-frame spherical maps into the local frames of surface normals.

The lighting lives on the world-frame ``n_s x n_s`` full-sphere octahedral map; BRDF slices
times the cosine live on the ``n_t x n_t`` hemi-octahedral map of a vertex's local frame
(upper hemisphere, local +Z is the normal). This module resamples the one into the other, in
the pixel domain (the area-weighted resampling matrix ``S``) or in the Haar domain
(``R = H_t S H_s^T``), and tabulates either for a grid of sampled normals, in the manner of
Wang, Ng, Luebke and Humphreys (EGSR 2006); ALGORITHMS.md section 4.

Conventions (stated once, here):

* Maps use the layout of :mod:`relight.sphere`: ``m[j, i]``, row ``j`` indexes ``t``, column
  ``i`` indexes ``s``. A map is flattened row-major, texel ``(i, j)`` at ``j n + i``, so
  ``local.ravel() = S @ world.ravel()``.
* The local frame of a normal is :func:`relight.sphere.local_frames` (Duff et al. 2017): its
  rows are tangent, bitangent, normal, so ``dir_in_local = frames @ dir_in_world``. The
  matrices depend on this frame and are meaningless in any other.
* Haar coefficients are those of :func:`relight.haar.haar2d` (orthonormal, nonstandard), laid
  out as an ``(n, n)`` array and flattened row-major, so ``coefs.ravel() = H @ m.ravel()``
  with ``H = haar_matrix(n)``.
* The sampled normals of a :class:`RotationTable` are the texel centres of an ``m x m``
  full-sphere octahedral map, sampled normal ``k = j m + i`` at texel ``(i, j)``.

Kernels are pure; :meth:`RotationTable.save`, :meth:`RotationTable.load` and
:func:`cached_rotation_table` are the I/O edge.
"""

from __future__ import annotations

import enum
import logging
import math
import os
import time
import zipfile
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import scipy.sparse as sp

from relight import sphere
from relight.haar import haar2d
from relight.imageio import atomic_path

__all__ = [
    "Blend",
    "Domain",
    "RotationTable",
    "build_rotation_table",
    "cached_rotation_table",
    "resampling_matrix",
    "rotate",
    "rotate_exact",
    "rotate_to_world",
    "rotation_table_filename",
    "wavelet_rotation_matrix",
]

log = logging.getLogger(__name__)

Float64Array = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.intp]

_FORMAT = "relight.rotation"
_VERSION = 1
# Sub-directions handled at once when rotating or binning (about 25 MB of temporaries; larger
# chunks measured slower, from cache misses).
_CHUNK_SUBSAMPLES = 1 << 18
_DTYPES: dict[str, type[np.floating[Any]]] = {"float32": np.float32, "float64": np.float64}
_DEFAULT_DTYPE = "float32"


class Domain(enum.StrEnum):
    """Which coefficients a rotation matrix maps: texel values or Haar coefficients."""

    PIXEL = "pixel"
    WAVELET = "wavelet"


class Blend(enum.StrEnum):
    """How :func:`rotate` combines the matrices of the sampled normals around a normal."""

    BILINEAR = "bilinear"
    NEAREST = "nearest"


# --------------------------------------------------------------------------------------------
# Validation
# --------------------------------------------------------------------------------------------


def _is_int(value: object) -> bool:
    return isinstance(value, int | np.integer) and not isinstance(value, bool)


def _check_pow2(value: object, name: str) -> int:
    if _is_int(value):
        n = int(value)  # type: ignore[call-overload]
        if n >= 2 and (n & (n - 1)) == 0:
            return n
    raise ValueError(f"{name}={value!r} but expected a power of two >= 2 (2, 4, 8, 16, 32, ...)")


def _check_ss(ss: object) -> int:
    if _is_int(ss) and int(ss) >= 1:  # type: ignore[call-overload]
        return int(ss)  # type: ignore[call-overload]
    raise ValueError(f"ss={ss!r} but expected an integer >= 1")


def _check_threshold(threshold: object) -> float:
    if (
        isinstance(threshold, int | float | np.floating | np.integer)
        and not isinstance(threshold, bool)
        and math.isfinite(float(threshold))
        and float(threshold) >= 0.0
    ):
        return float(threshold)
    raise ValueError(f"threshold={threshold!r} but expected a finite float >= 0")


def _check_domain(domain: object) -> Domain:
    try:
        return Domain(str(domain))
    except ValueError:
        allowed = ", ".join(repr(d.value) for d in Domain)
        raise ValueError(f"domain={domain!r} but expected one of {allowed}") from None


def _check_blend(blend: object) -> Blend:
    try:
        return Blend(str(blend))
    except ValueError:
        allowed = ", ".join(repr(b.value) for b in Blend)
        raise ValueError(f"blend={blend!r} but expected one of {allowed}") from None


def _check_dtype(dtype: object) -> str:
    try:
        name = np.dtype(dtype).name  # type: ignore[call-overload]
    except TypeError:
        name = repr(dtype)
    if name not in _DTYPES:
        raise ValueError(f"dtype={dtype!r} but expected one of {sorted(_DTYPES)}")
    return name


def _check_normals(normals: npt.ArrayLike, name: str = "normals") -> Float64Array:
    """``normals`` as float64 of shape (k, 3), finite and non-zero."""
    arr = np.asarray(normals, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise ValueError(f"{name}.shape={arr.shape} but expected (k, 3)")
    bad = ~np.all(np.isfinite(arr), axis=1) | (np.linalg.norm(arr, axis=1) < 1e-12)
    if np.any(bad):
        raise ValueError(
            f"{name} holds {int(np.count_nonzero(bad))} zero-length or non-finite normal(s) "
            "but expected finite non-zero vectors"
        )
    return arr


def _check_normal(normal: npt.ArrayLike) -> Float64Array:
    arr = np.asarray(normal, dtype=np.float64)
    if arr.shape != (3,):
        raise ValueError(f"normal.shape={arr.shape} but expected (3,)")
    return _check_normals(arr[None, :], "normal")


def _check_world(world: npt.ArrayLike, n_s: int, k: int, name: str) -> tuple[Float64Array, bool]:
    """``world`` as float64 (n_s, n_s) or (k, n_s, n_s); returns (array, batched)."""
    arr = np.asarray(world, dtype=np.float64)
    if arr.shape == (n_s, n_s):
        return arr, False
    if arr.shape == (k, n_s, n_s):
        return arr, True
    raise ValueError(f"{name}.shape={arr.shape} but expected ({n_s}, {n_s}) or ({k}, {n_s}, {n_s})")


# --------------------------------------------------------------------------------------------
# Pixel domain: the area-weighted resampling matrix
# --------------------------------------------------------------------------------------------


@lru_cache(maxsize=8)
def _target_subsamples(n_t: int, ss: int) -> tuple[Float64Array, Float64Array]:
    """Local sub-texel directions (n_t^2, ss^2, 3) and their fractions of the texel's area.

    The fractions ``w_sub / w_texel`` (exact solid angles) sum to 1 over each texel. Cached and
    read-only.
    """
    dirs, weights = sphere.hemioct_supersample(n_t, ss)
    dirs = np.ascontiguousarray(dirs.reshape(n_t * n_t, ss * ss, 3))
    weights = weights.reshape(n_t * n_t, ss * ss)
    frac = weights / weights.sum(axis=1, keepdims=True)
    dirs.flags.writeable = False
    frac.flags.writeable = False
    return dirs, frac


def _source_columns(world_dirs: Float64Array, n_s: int) -> IntArray:
    """Flat index ``j n_s + i`` of the source texel containing each world direction."""
    i, j = sphere.st_to_texel(sphere.oct_encode(world_dirs), n_s)
    return (j * n_s + i).astype(np.intp)


def _subsample_columns(frames: Float64Array, n_s: int, n_t: int, ss: int) -> IntArray:
    """Source texel of every target sub-texel for every frame, shape (K, n_t^2, ss^2).

    ``frames`` are ``local_from_world`` (rows t, b, n), so a local direction ``d`` lies along
    the world direction ``frames.T @ d``, i.e. the row vector ``d @ frames``.
    """
    dirs, _ = _target_subsamples(n_t, ss)
    world = np.matmul(dirs.reshape(-1, 3), frames)  # (K, n_t^2 ss^2, 3)
    return _source_columns(world, n_s).reshape(frames.shape[0], *dirs.shape[:2])


def _frames(normals: Float64Array) -> Float64Array:
    frames, _ = sphere.local_frames(normals)  # normals were checked: all valid
    return frames


def _chunks(total: int, size: int) -> list[slice]:
    size = max(1, size)
    return [slice(a, min(a + size, total)) for a in range(0, total, size)]


def _resampling_block(frames: Float64Array, n_s: int, n_t: int, ss: int) -> sp.csr_matrix:
    """The matrices ``S_k`` of a few frames stacked by rows, shape (K n_t^2, n_s^2), float64."""
    k = frames.shape[0]
    t_count, p_count = n_t * n_t, ss * ss
    _, frac = _target_subsamples(n_t, ss)
    cols = _subsample_columns(frames, n_s, n_t, ss).reshape(-1)
    rows = np.repeat(np.arange(k * t_count, dtype=np.intp), p_count)
    vals = np.broadcast_to(frac, (k, t_count, p_count)).reshape(-1)
    block = sp.csr_matrix(
        sp.coo_matrix((vals, (rows, cols)), shape=(k * t_count, n_s * n_s)).tocsr()
    )
    block.sum_duplicates()
    return block


def _matrix_stack(
    normals: Float64Array,
    n_s: int,
    n_t: int,
    ss: int,
    domain: Domain,
    threshold: float,
    dtype: type[np.floating[Any]] = np.float64,
) -> sp.csr_matrix:
    """``S_k`` or ``R_k`` of every normal, thresholded, stacked by rows: (K n_t^2, n_s^2).

    Works through chunks of normals (about 2.6e5 sub-directions each), so that the peak memory
    is the result plus one chunk's unthresholded matrices.
    """
    t_count = n_t * n_t
    frames = _frames(normals)
    if domain is Domain.WAVELET:
        h_s_t = sp.csr_matrix(_haar_csr(n_s).T)
        h_t = _haar_csr(n_t)
    blocks = []
    for chunk in _chunks(normals.shape[0], _CHUNK_SUBSAMPLES // (t_count * ss * ss)):
        block = _resampling_block(frames[chunk], n_s, n_t, ss)
        if domain is Domain.WAVELET:
            left = sp.kron(sp.identity(chunk.stop - chunk.start, format="csr"), h_t, "csr")
            block = sp.csr_matrix(left @ sp.csr_matrix(block @ h_s_t))
        block = _threshold_blocks(block, t_count, threshold)
        blocks.append(sp.csr_matrix(block.astype(dtype)))
    out = blocks[0] if len(blocks) == 1 else sp.vstack(blocks, format="csr")
    return sp.csr_matrix(out)


def _threshold_blocks(mat: sp.csr_matrix, rows_per_block: int, threshold: float) -> sp.csr_matrix:
    """Drop entries below ``threshold * max|block|``, block by block of ``rows_per_block`` rows.

    Exact zeros are always dropped. The result is a new CSR matrix of the same shape.
    """
    mat = sp.csr_matrix(mat)
    mat.eliminate_zeros()
    if threshold == 0.0 or mat.nnz == 0:
        return mat
    n_rows = mat.shape[0]
    n_blocks = n_rows // rows_per_block
    absd = np.abs(mat.data)
    starts = mat.indptr[:-1:rows_per_block]
    ends = mat.indptr[rows_per_block::rows_per_block]
    nonempty = ends > starts
    block_max = np.zeros(n_blocks)
    block_max[nonempty] = np.maximum.reduceat(absd, starts[nonempty])
    row_of = np.repeat(np.arange(n_rows), np.diff(mat.indptr))
    keep = absd >= threshold * block_max[row_of // rows_per_block]
    indptr = np.zeros(n_rows + 1, dtype=mat.indptr.dtype)
    np.cumsum(np.bincount(row_of[keep], minlength=n_rows), out=indptr[1:])
    return sp.csr_matrix((mat.data[keep], mat.indices[keep], indptr), shape=mat.shape)


def resampling_matrix(
    normal: npt.ArrayLike, n_source: int, n_target: int, ss: int = 4
) -> sp.csr_matrix:
    """Area-weighted resampling of a world octahedral map into a normal's local hemisphere.

    Parameters
    ----------
    normal : array_like of shape (3,)
        Surface normal in the world frame, finite and non-zero, not necessarily unit.
    n_source : int
        Side ``n_s`` of the world-frame full-sphere octahedral map, a power of two >= 2.
    n_target : int
        Side ``n_t`` of the local-frame hemi-octahedral map, a power of two >= 2.
    ss : int, default 4
        Sub-texels per target texel along each axis (``ss x ss`` per texel).

    Returns
    -------
    S : scipy.sparse.csr_matrix of shape (n_t^2, n_s^2), float64
        ``S[j_t n_t + i_t, j_s n_s + i_s]`` is the fraction of the solid angle of target texel
        ``(i_t, j_t)`` that lands in source texel ``(i_s, j_s)``. Every row sums to 1 and all
        entries are in ``(0, 1]``, so ``local.ravel() = S @ world.ravel()`` maps texel means to
        texel means.

    Raises
    ------
    ValueError
        If ``normal`` is not a finite non-zero vector of shape (3,), ``n_source`` or
        ``n_target`` is not a power of two >= 2, or ``ss`` is not a positive integer.

    Notes
    -----
    With ``Q = frames.T`` the ``world_from_local`` rotation of
    :func:`relight.sphere.local_frames` and ``f_local(w) = f_world(Q w)``,

    ``S[t, s] = (1 / Omega_t) * integral over texel t of [Q w in texel s] dw``
    ``~= sum_{sub-texels p of t} Omega_p [Q w_p in texel s] / sum_p Omega_p``,

    where ``w_p`` and ``Omega_p`` are the centre directions and exact solid angles of the
    ``ss x ss`` sub-texels (:func:`relight.sphere.hemioct_supersample`). The binning error is
    confined to target texels cut by a source texel edge and falls as ``1 / ss``. Measured at
    ``ss = 4``: about 2.7 non-zeros per row for ``n_t = n_s`` (2.76k in all at 32, 11.0k at
    64) and 4.6 for ``n_t = n_s / 2``.

    References
    ----------
    .. [1] R. Wang, R. Ng, D. Luebke, G. Humphreys, "Efficient wavelet rotation for
       environment map rendering", EGSR 2006.
    .. [2] T. Duff et al., "Building an orthonormal basis, revisited", JCGT 6(1), 2017.
    """
    nrm = _check_normal(normal)
    n_s = _check_pow2(n_source, "n_source")
    n_t = _check_pow2(n_target, "n_target")
    ss_ = _check_ss(ss)
    return _matrix_stack(nrm, n_s, n_t, ss_, Domain.PIXEL, 0.0)


# --------------------------------------------------------------------------------------------
# Wavelet domain
# --------------------------------------------------------------------------------------------


@lru_cache(maxsize=8)
def _haar_csr(n: int) -> sp.csr_matrix:
    """The orthonormal Haar matrix ``H`` (``haar2d(x).ravel() = H @ x.ravel()``) as CSR.

    Built column by column from :func:`relight.haar.haar2d` of unit maps, in chunks, so that
    it works beyond the dense :func:`relight.haar.haar_matrix` (n <= 64). Exact zeros are
    left out: a pixel lies in the support of ``1 + 3 log2 n`` basis functions.
    """
    size = n * n
    cols = []
    for chunk in _chunks(size, max(1, (1 << 22) // size)):
        unit = np.zeros((chunk.stop - chunk.start, size))
        unit[np.arange(unit.shape[0]), np.arange(chunk.start, chunk.stop)] = 1.0
        coefs = np.asarray(haar2d(unit.reshape(-1, n, n)), dtype=np.float64)
        cols.append(sp.csr_matrix(coefs.reshape(-1, size)))  # rows: pixels, columns: coefs
    mat = sp.csr_matrix(sp.vstack(cols, format="csr").T)
    mat.eliminate_zeros()
    return mat


def wavelet_rotation_matrix(
    normal: npt.ArrayLike,
    n_source: int,
    n_target: int,
    ss: int = 4,
    threshold: float = 1e-3,
) -> sp.csr_matrix:
    """Haar-domain rotation of world coefficients into a normal's local hemisphere.

    Parameters
    ----------
    normal : array_like of shape (3,)
        Surface normal in the world frame, finite and non-zero, not necessarily unit.
    n_source : int
        Side ``n_s`` of the world-frame full-sphere octahedral map, a power of two >= 2.
    n_target : int
        Side ``n_t`` of the local-frame hemi-octahedral map, a power of two >= 2.
    ss : int, default 4
        Sub-texels per target texel along each axis, as in :func:`resampling_matrix`.
    threshold : float, default 1e-3
        Relative threshold: entries with ``|R| < threshold * max|R|`` are dropped. 0 keeps every
        non-zero entry.

    Returns
    -------
    R : scipy.sparse.csr_matrix of shape (n_t^2, n_s^2), float64
        ``haar2d(local).ravel() = R @ haar2d(world).ravel()`` (up to the threshold).

    Raises
    ------
    ValueError
        As :func:`resampling_matrix`, or if ``threshold`` is not a finite float >= 0.

    Notes
    -----
    ``R = H_t S H_s^T`` with ``S`` from :func:`resampling_matrix` and the orthonormal
    nonstandard Haar matrices ``H`` of :func:`relight.haar.haar_matrix`. Equivalently
    ``R[a, b] = sum_t sum_s H_t[a, t] S[t, s] H_s[b, s]``, the world basis function ``b``
    resampled into the local frame and projected on the local basis function ``a``. ``H_s``
    and ``H_t`` are orthonormal, so dropping entries of Frobenius norm ``e`` changes
    ``H_t^T R H_s`` by exactly ``e`` in Frobenius norm, and the rotated coefficients of a map
    ``x`` by at most ``e ||x||``. With 4x4 supersampling and ``n_s = n_t = 32`` about 3 % of
    the entries are kept at ``threshold = 1e-3`` (ALGORITHMS.md 4.4).

    References
    ----------
    .. [1] R. Wang, R. Ng, D. Luebke, G. Humphreys, "Efficient wavelet rotation for
       environment map rendering", EGSR 2006.
    """
    nrm = _check_normal(normal)
    n_s = _check_pow2(n_source, "n_source")
    n_t = _check_pow2(n_target, "n_target")
    ss_ = _check_ss(ss)
    th = _check_threshold(threshold)
    return _matrix_stack(nrm, n_s, n_t, ss_, Domain.WAVELET, th)


# --------------------------------------------------------------------------------------------
# Tables of sampled normals
# --------------------------------------------------------------------------------------------


def _sampled_normals(m: int) -> Float64Array:
    """Texel-centre directions of the ``m x m`` octahedral map, (m^2, 3), ``k = j m + i``."""
    return np.ascontiguousarray(sphere.oct_texel_directions(m).reshape(m * m, 3))


def _equator_indices(m: int) -> IntArray:
    """Grid indices of the sampled normals on the equator (``|s| + |t| = 1``, ``n_z = +0.0``).

    For ``m`` a power of two the fold line runs through ``2 m`` texel centres, whose
    coordinates are exact binary fractions, so their decoded ``z`` is exactly +0.0.
    """
    return np.flatnonzero(_sampled_normals(m)[:, 2] == 0.0).astype(np.intp)


def _frame_normals(m: int) -> Float64Array:
    """The normals of all matrices of a table: the grid, then its equator with ``n_z = -0.0``."""
    grid = _sampled_normals(m)
    twins = grid[_equator_indices(m)].copy()
    twins[:, 2] = -0.0
    return np.concatenate([grid, twins])


@dataclass(kw_only=True, eq=False)
class RotationTable:
    """Rotation matrices for a grid of sampled normals covering the sphere.

    Attributes
    ----------
    n_source : int
        Side ``n_s`` of the world-frame full-sphere octahedral map (a power of two >= 2).
    n_target : int
        Side ``n_t`` of the local-frame hemi-octahedral map (a power of two >= 2).
    m : int
        Side of the normal grid (a power of two >= 2): the ``m^2`` sampled normals are the
        texel centres of an ``m x m`` full-sphere octahedral map, :attr:`normals`, sampled
        normal ``k = j m + i`` at texel ``(i, j)``. The ``2 m`` of them on the equator
        (``n_z = 0``) have a second matrix each, see :attr:`matrices`.
    ss : int
        Supersampling used for :func:`resampling_matrix`.
    threshold : float
        Relative drop threshold applied to each sampled normal's matrix (both domains).
    domain : Domain
        ``"pixel"``: the matrices are ``S_k`` and map texel values; ``"wavelet"``: they are
        ``R_k = H_t S_k H_s^T`` and map Haar coefficients (:func:`relight.haar.haar2d`).
    matrices : scipy.sparse.csr_matrix of shape ((m^2 + 2 m) n_t^2, n_s^2), float32 or float64
        All matrices stacked by rows: rows ``[k n_t^2, (k + 1) n_t^2)`` are matrix ``k``
        (:meth:`matrix`), the matrix of :attr:`frame_normals` ``[k]``. Matrices ``0 .. m^2 - 1``
        are those of the sampled normals; matrices ``m^2 + e`` those of the equator normals
        in grid order, with ``n_z = -0.0``, i.e. in the lower-hemisphere branch of
        :func:`relight.sphere.local_frames`, whose tangent frame differs from the upper one's
        by a turn about the normal (180 degrees at +-X, none at +-Y). One CSR keeps it to three
        arrays: about 8 bytes per non-zero in float32 with int32 indices, plus 4 bytes per row.

    Raises
    ------
    ValueError
        If a size, ``threshold`` or ``domain`` is out of range, or ``matrices`` does not have
        the shape above or a float32/float64 dtype.
    TypeError
        If ``matrices`` is not a scipy sparse matrix.
    """

    n_source: int
    n_target: int
    m: int
    ss: int
    threshold: float
    domain: Domain
    matrices: sp.csr_matrix

    def __post_init__(self) -> None:
        self.n_source = _check_pow2(self.n_source, "n_source")
        self.n_target = _check_pow2(self.n_target, "n_target")
        self.m = _check_pow2(self.m, "m")
        self.ss = _check_ss(self.ss)
        self.threshold = _check_threshold(self.threshold)
        self.domain = _check_domain(self.domain)
        if not sp.issparse(self.matrices):
            raise TypeError(
                f"matrices is {type(self.matrices).__name__} but expected a scipy sparse matrix"
            )
        self.matrices = sp.csr_matrix(self.matrices)
        expected = (self.n_matrices * self.n_target**2, self.n_source**2)
        if self.matrices.shape != expected:
            raise ValueError(f"matrices.shape={self.matrices.shape} but expected {expected}")
        if self.matrices.dtype.name not in _DTYPES:
            raise ValueError(
                f"matrices.dtype={self.matrices.dtype} but expected one of {sorted(_DTYPES)}"
            )

    @property
    def n_normals(self) -> int:
        """Number of sampled normals, ``m^2``."""
        return self.m * self.m

    @property
    def n_matrices(self) -> int:
        """Number of stored matrices, ``m^2 + 2 m`` (the equator twice, once per frame branch)."""
        return self.m * self.m + 2 * self.m

    @property
    def normals(self) -> Float64Array:
        """Sampled normals, shape (m^2, 3), float64 unit vectors; ``k = j m + i``."""
        return _sampled_normals(self.m)

    @property
    def frame_normals(self) -> Float64Array:
        """Normal of each stored matrix, shape (m^2 + 2 m, 3): :attr:`normals`, then the
        equator normals again with ``n_z = -0.0`` (their lower-branch frames)."""
        return _frame_normals(self.m)

    @property
    def dtype(self) -> np.dtype[Any]:
        """dtype of the stored matrix entries."""
        return np.dtype(self.matrices.dtype)

    @property
    def nbytes(self) -> int:
        """Memory held by the matrices (data, indices and row pointers), in bytes."""
        mat = self.matrices
        return int(mat.data.nbytes + mat.indices.nbytes + mat.indptr.nbytes)

    def matrix(self, k: int) -> sp.csr_matrix:
        """Matrix ``k`` (that of :attr:`frame_normals` ``[k]``), shape (n_t^2, n_s^2).

        Raises
        ------
        ValueError
            If ``k`` is not an integer in ``[0, m^2 + 2 m)``.
        """
        if not _is_int(k) or not 0 <= int(k) < self.n_matrices:
            raise ValueError(f"k={k!r} but expected an integer in [0, {self.n_matrices})")
        t_count = self.n_target**2
        k_ = int(k)
        return sp.csr_matrix(self.matrices[k_ * t_count : (k_ + 1) * t_count])

    def save(self, path: str | os.PathLike[str]) -> None:
        """Write to ``path`` as an uncompressed ``.npz``, atomically.

        The file holds the CSR arrays ``data``, ``indices``, ``indptr``, ``shape``, the
        parameters, and a format tag and version. It is written to a temporary file in the same
        folder and renamed over ``path`` (:func:`relight.imageio.atomic_path`), so a reader
        never sees half a file. The name is used as given (no ``.npz`` is appended).
        """
        mat = self.matrices
        arrays = {
            "format": np.array(_FORMAT),
            "version": np.array(_VERSION),
            "n_source": np.array(self.n_source),
            "n_target": np.array(self.n_target),
            "m": np.array(self.m),
            "ss": np.array(self.ss),
            "threshold": np.array(self.threshold, dtype=np.float64),
            "domain": np.array(str(self.domain.value)),
            "shape": np.array(mat.shape, dtype=np.int64),
            "data": mat.data,
            "indices": mat.indices,
            "indptr": mat.indptr,
        }
        with atomic_path(path) as tmp, open(tmp, "wb") as fh:
            np.savez(fh, **arrays)

    @classmethod
    def load(cls, path: str | os.PathLike[str]) -> RotationTable:
        """Read a file written by :meth:`save`.

        Raises
        ------
        FileNotFoundError
            If there is no such file.
        ValueError
            If the file is not a readable rotation table (corrupt, truncated, another kind of
            ``.npz``, or inconsistent contents such as column indices out of range); the
            message names the file.
        """
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"{path}: no such rotation table file")
        try:
            with np.load(path, allow_pickle=False) as npz:
                names = set(npz.files)
                fmt = str(npz["format"]) if "format" in names else None
                if fmt != _FORMAT:
                    raise ValueError(f"format tag is {fmt!r} but expected {_FORMAT!r}")
                version = int(npz["version"])
                if version != _VERSION:
                    raise ValueError(f"{version=} but expected {_VERSION}")
                wanted = {"n_source", "n_target", "m", "ss", "threshold", "domain", "shape"}
                wanted |= {"data", "indices", "indptr"}
                missing = wanted - names
                if missing:
                    raise ValueError(f"missing arrays {sorted(missing)}")
                shape = tuple(int(v) for v in npz["shape"])
                if len(shape) != 2:
                    raise ValueError(f"shape={shape} but expected two dimensions")
                mat = sp.csr_matrix((npz["data"], npz["indices"], npz["indptr"]), shape=shape)
                mat.check_format(full_check=True)
                table = cls(
                    n_source=int(npz["n_source"]),
                    n_target=int(npz["n_target"]),
                    m=int(npz["m"]),
                    ss=int(npz["ss"]),
                    threshold=float(npz["threshold"]),
                    domain=str(npz["domain"]),  # type: ignore[arg-type]
                    matrices=mat,
                )
            if not np.all(np.isfinite(table.matrices.data)):
                raise ValueError("non-finite matrix entries")
            return table
        except (ValueError, TypeError, OSError, EOFError, KeyError, zipfile.BadZipFile) as err:
            raise ValueError(f"{path}: not a readable rotation table ({err})") from err


def build_rotation_table(
    n_source: int,
    n_target: int,
    m: int,
    ss: int = 4,
    domain: Domain | str = "wavelet",
    threshold: float = 1e-3,
    *,
    dtype: npt.DTypeLike = _DEFAULT_DTYPE,
) -> RotationTable:
    """Rotation matrices for the ``m x m`` octahedral grid of sampled normals.

    Parameters
    ----------
    n_source : int
        Side ``n_s`` of the world-frame full-sphere octahedral map, a power of two >= 2.
    n_target : int
        Side ``n_t`` of the local-frame hemi-octahedral map, a power of two >= 2.
    m : int
        Side of the normal grid, a power of two >= 2; ``m = 32`` gives the 1024 sampled
        normals of Wang et al. (plus 64 equator twins, see :class:`RotationTable`).
    ss : int, default 4
        Supersampling of :func:`resampling_matrix`.
    domain : {"pixel", "wavelet"}, default "wavelet"
        Store ``S_k`` (:func:`resampling_matrix`) or ``R_k`` (:func:`wavelet_rotation_matrix`).
    threshold : float, default 1e-3
        Relative drop threshold per sampled normal, in either domain. In the pixel domain every
        entry is at least about ``1 / (5.2 ss^2)`` of its row, so 1e-3 drops nothing for
        ``ss <= 8``.
    dtype : {"float32", "float64"}, default "float32"
        dtype of the stored entries (thresholding is done in float64 first).

    Returns
    -------
    table : RotationTable
        Matrix ``k`` equals ``resampling_matrix(table.frame_normals[k], ...)`` or
        ``wavelet_rotation_matrix(table.frame_normals[k], ...)`` (rounded to ``dtype``), for
        the ``m^2`` sampled normals and the ``2 m`` lower-branch twins of the equator ones.

    Raises
    ------
    ValueError
        If a size, ``ss``, ``domain``, ``threshold`` or ``dtype`` is out of range.

    Notes
    -----
    The work is vectorised over chunks of normals (about 2.6e5 sub-directions at a time): the
    sub-directions of all their target texels are rotated and binned at once, and in the
    wavelet domain the chunk's stacked ``S`` is multiplied by ``H_s^T`` on the right and by the
    block-diagonal ``I (x) H_t`` on the left, then thresholded, before the next chunk. The
    build time is logged at INFO level.
    """
    n_s = _check_pow2(n_source, "n_source")
    n_t = _check_pow2(n_target, "n_target")
    m_ = _check_pow2(m, "m")
    ss_ = _check_ss(ss)
    dom = _check_domain(domain)
    th = _check_threshold(threshold)
    dt = _DTYPES[_check_dtype(dtype)]
    start = time.perf_counter()
    normals = _frame_normals(m_)
    mat = _matrix_stack(normals, n_s, n_t, ss_, dom, th, dt)
    table = RotationTable(
        n_source=n_s, n_target=n_t, m=m_, ss=ss_, threshold=th, domain=dom, matrices=mat
    )
    log.info(
        "rotation table %s n_s=%d n_t=%d m=%d ss=%d threshold=%g: %d non-zeros, %.1f MB, %.2f s",
        dom.value,
        n_s,
        n_t,
        m_,
        ss_,
        th,
        mat.nnz,
        table.nbytes / 1e6,
        time.perf_counter() - start,
    )
    return table


def rotation_table_filename(
    n_source: int,
    n_target: int,
    m: int,
    ss: int = 4,
    domain: Domain | str = "wavelet",
    threshold: float = 1e-3,
    *,
    dtype: npt.DTypeLike = _DEFAULT_DTYPE,
) -> str:
    """File name of a cached table: ``rotation_<domain>_s{n_s}_t{n_t}_m{m}_ss{ss}_th{th}.npz``.

    The threshold is written as Python prints the float (``0.001``, ``0.0001``, ``1e-05``).
    A table stored in float64 (not the default) gets ``_float64`` before ``.npz``.

    Raises
    ------
    ValueError
        If an argument is out of range, as in :func:`build_rotation_table`.
    """
    n_s = _check_pow2(n_source, "n_source")
    n_t = _check_pow2(n_target, "n_target")
    m_ = _check_pow2(m, "m")
    ss_ = _check_ss(ss)
    dom = _check_domain(domain)
    th = _check_threshold(threshold)
    dt = _check_dtype(dtype)
    suffix = "" if dt == _DEFAULT_DTYPE else f"_{dt}"
    return f"rotation_{dom.value}_s{n_s}_t{n_t}_m{m_}_ss{ss_}_th{th}{suffix}.npz"


def cached_rotation_table(
    cache_dir: str | os.PathLike[str],
    n_source: int,
    n_target: int,
    m: int,
    ss: int = 4,
    domain: Domain | str = "wavelet",
    threshold: float = 1e-3,
    *,
    dtype: npt.DTypeLike = _DEFAULT_DTYPE,
) -> RotationTable:
    """Load a table from ``cache_dir`` if a valid one is there, else build and save it.

    Parameters
    ----------
    cache_dir : str or PathLike
        Folder of the cache (created if missing). The file is
        ``cache_dir / rotation_table_filename(...)``.
    n_source, n_target, m, ss, domain, threshold, dtype
        As in :func:`build_rotation_table`.

    Returns
    -------
    table : RotationTable

    Raises
    ------
    ValueError
        If an argument is out of range.

    Notes
    -----
    A cache file that cannot be read (corrupt, truncated, not a rotation table) or whose
    parameters differ from the requested ones is **rebuilt and overwritten**, with a warning
    in the log that names the file and the reason; the cache is never the only copy of
    anything. Writes are atomic, so concurrent builders at worst both build.
    """
    name = rotation_table_filename(
        n_source, n_target, m, ss, domain, threshold, dtype=dtype
    )  # validates
    path = Path(cache_dir) / name
    want = {
        "n_source": int(n_source),
        "n_target": int(n_target),
        "m": int(m),
        "ss": int(ss),
        "threshold": float(threshold),
        "domain": _check_domain(domain),
        "dtype": _check_dtype(dtype),
    }
    if path.is_file():
        try:
            table = RotationTable.load(path)
            got = {
                "n_source": table.n_source,
                "n_target": table.n_target,
                "m": table.m,
                "ss": table.ss,
                "threshold": table.threshold,
                "domain": table.domain,
                "dtype": table.dtype.name,
            }
            if got != want:
                diff = {k: got[k] for k in want if got[k] != want[k]}
                raise ValueError(f"{path}: holds {diff} but expected {want}")
            log.info("rotation table loaded from %s", path)
            return table
        except ValueError as err:
            log.warning("rotation table cache %s is unusable (%s); rebuilding it", path, err)
    table = build_rotation_table(n_source, n_target, m, ss, domain, threshold, dtype=dtype)
    table.save(path)
    log.info("rotation table saved to %s", path)
    return table


# --------------------------------------------------------------------------------------------
# Applying rotations
# --------------------------------------------------------------------------------------------


def _upper_branch(normals: Float64Array) -> npt.NDArray[np.bool_]:
    """Which branch of the Duff et al. frame a normal uses: ``copysign(1, n_z) > 0``."""
    return np.asarray(np.copysign(1.0, normals[:, 2]) > 0)


def _blend_taps(normals: Float64Array, m: int, blend: Blend) -> tuple[IntArray, Float64Array]:
    """Sampled-normal indices (k, 4) and blending weights (k, 4), rows summing to 1."""
    st = sphere.oct_encode(normals).astype(np.float64)
    x = (st[:, 0] + 1.0) * (0.5 * m) - 0.5
    y = (st[:, 1] + 1.0) * (0.5 * m) - 0.5
    x0, y0 = np.floor(x), np.floor(y)
    fx, fy = x - x0, y - y0
    i0, j0 = x0.astype(np.intp), y0.astype(np.intp)
    di = np.array([0, 1, 0, 1])
    dj = np.array([0, 0, 1, 1])
    ii, jj = sphere.oct_wrap_index(i0[:, None] + di, j0[:, None] + dj, m)
    idx = (jj * m + ii).astype(np.intp)
    wx = np.where(di == 1, fx[:, None], 1.0 - fx[:, None])
    wy = np.where(dj == 1, fy[:, None], 1.0 - fy[:, None])
    bilinear = wx * wy
    # The frame of local_frames turns about the normal across n_z = 0. A lower-branch normal
    # uses the lower-branch twin of an equator tap; other taps on the other branch are left out.
    upper_q = _upper_branch(normals)[:, None]
    equator = _equator_indices(m)
    twin = np.full(m * m, -1, dtype=np.intp)
    twin[equator] = m * m + np.arange(equator.size)
    use_twin = ~upper_q & (twin[idx] >= 0)
    same = use_twin | (_upper_branch(_sampled_normals(m))[idx] == upper_q)
    idx = np.where(use_twin, twin[idx], idx)
    w = np.where(same, bilinear, 0.0)
    none = ~np.any(w > 0, axis=1)
    w[none] = bilinear[none]  # not expected (a tap on the normal's side always exists)
    rows = np.arange(w.shape[0])
    best = np.argmax(w, axis=1)
    if blend is Blend.NEAREST:
        w = np.zeros_like(w)
        w[rows, best] = 1.0
    # Taps of weight 0 point at the row's main tap, so that every index is one in use.
    idx = np.where(w > 0, idx, idx[rows, best][:, None])
    return idx, w / w.sum(axis=1, keepdims=True)


def rotate(
    table: RotationTable,
    normals: npt.ArrayLike,
    world: npt.ArrayLike,
    blend: Blend | str = "bilinear",
) -> Float64Array:
    """Express a world map (or one per normal) in the local frames of normals, from a table.

    Parameters
    ----------
    table : RotationTable
        From :func:`build_rotation_table` or :func:`cached_rotation_table`.
    normals : array_like of shape (k, 3)
        World-frame normals, finite and non-zero, not necessarily unit.
    world : array_like of shape (n_s, n_s) or (k, n_s, n_s)
        One world map for all normals, or one per normal (e.g. transport rows). For a
        ``"pixel"`` table these are texel values on the full-sphere octahedral map; for a
        ``"wavelet"`` table their Haar coefficients (:func:`relight.haar.haar2d`).
    blend : {"bilinear", "nearest"}, default "bilinear"
        Combine the matrices of the 4 sampled normals around each normal with bilinear weights,
        or use the nearest one.

    Returns
    -------
    local : ndarray of shape (k, n_t, n_t), float64
        The map in each normal's local frame (:func:`relight.sphere.local_frames`) on the
        hemi-octahedral map: texel values for a ``"pixel"`` table, Haar coefficients for a
        ``"wavelet"`` one (:func:`relight.haar.ihaar2d` turns them into texels).

    Raises
    ------
    ValueError
        If ``normals`` is not a (k, 3) array of finite non-zero vectors, ``world`` does not
        have one of the shapes above, or ``blend`` is not an allowed value.
    TypeError
        If ``table`` is not a :class:`RotationTable`.

    Notes
    -----
    The normal is placed on the ``m x m`` octahedral grid of the table at the continuous texel
    coordinates ``x = (s + 1) m / 2 - 1/2``, ``y = (t + 1) m / 2 - 1/2`` (sampled normals at
    integers). The four taps ``(floor(x) + {0, 1}, floor(y) + {0, 1})`` are wrapped across the
    glued border with :func:`relight.sphere.oct_wrap_index` and weighted bilinearly; rotation
    is linear, so blending the rotated maps is blending the matrices. ``"nearest"`` takes the
    tap of largest bilinear weight.

    The frame of :func:`relight.sphere.local_frames` is smooth within each of ``n_z >= 0``
    (``copysign(1, n_z) > 0``) and ``n_z < 0`` but jumps across the equator by a turn about
    the normal that depends on the azimuth (180 degrees at +-X, none at +-Y). So a normal
    uses only taps in its own branch: a lower-branch normal uses the lower-branch twin of an
    equator tap (stored in the table), and taps of the other hemisphere get weight 0, the
    others being renormalised (a tap on the normal's side always exists). Without this a
    normal near the equator would blend maps turned against each other; with it, it blends
    over at most a slightly larger neighbourhood. At a sampled normal (or a twin: the equator
    normal with ``n_z = -0.0``) the result is that normal's matrix applied to ``world``, i.e.
    :func:`rotate_exact` for a pixel table.

    References
    ----------
    .. [1] R. Wang, R. Ng, D. Luebke, G. Humphreys, "Efficient wavelet rotation for
       environment map rendering", EGSR 2006.
    """
    if not isinstance(table, RotationTable):
        raise TypeError(f"table is {type(table).__name__} but expected RotationTable")
    nrm = _check_normals(normals)
    bl = _check_blend(blend)
    k = nrm.shape[0]
    n_s, n_t = table.n_source, table.n_target
    t_count = n_t * n_t
    w_arr, batched = _check_world(world, n_s, k, "world")
    idx, weights = _blend_taps(nrm, table.m, bl)
    out = np.zeros((k, t_count))
    if k == 0:
        return out.reshape(0, n_t, n_t)
    mats = table.matrices
    used = np.unique(idx)
    if not batched:
        vec = w_arr.reshape(-1)
        if used.size * 4 >= table.n_matrices:
            rotated = (mats @ vec).reshape(table.n_matrices, t_count)
            pos = idx
        else:
            rows = (used[:, None] * t_count + np.arange(t_count)).reshape(-1)
            rotated = (mats[rows] @ vec).reshape(used.size, t_count)
            pos = np.searchsorted(used, idx)
        for q in range(idx.shape[1]):
            out += weights[:, q, None] * rotated[pos[:, q]]
    else:
        flat = w_arr.reshape(k, -1)
        for u in used:
            ks, qs = np.nonzero((idx == u) & (weights > 0))
            block = mats[u * t_count : (u + 1) * t_count]
            rotated = np.asarray(block @ flat[ks].T).T  # (len(ks), n_t^2)
            np.add.at(out, ks, weights[ks, qs, None] * rotated)
    return out.reshape(k, n_t, n_t)


def rotate_exact(
    normals: npt.ArrayLike,
    world_map: npt.ArrayLike,
    n_target: int,
    ss: int = 4,
) -> Float64Array:
    """Resample a world map into the local frame of each normal with its own exact frame.

    Parameters
    ----------
    normals : array_like of shape (k, 3)
        World-frame normals, finite and non-zero, not necessarily unit.
    world_map : array_like of shape (n_s, n_s) or (k, n_s, n_s)
        Texel values on the world-frame full-sphere octahedral map (``n_s`` a power of two
        >= 2), one for all normals or one per normal.
    n_target : int
        Side ``n_t`` of the local hemi-octahedral map, a power of two >= 2.
    ss : int, default 4
        Sub-texels per target texel along each axis.

    Returns
    -------
    local : ndarray of shape (k, n_t, n_t), float64
        ``local[k].ravel() = resampling_matrix(normals[k], n_s, n_t, ss) @ world.ravel()``:
        the reference that :func:`rotate` approximates with a table.

    Raises
    ------
    ValueError
        If ``normals`` is not a (k, 3) array of finite non-zero vectors, ``world_map`` is not
        square with a power-of-two side (or batched with the wrong count), or ``n_target``
        or ``ss`` is out of range.

    Notes
    -----
    No matrix is formed: each sub-texel direction is rotated to the world frame and looks up
    its source texel, and the values are averaged with the sub-texels' exact solid angles, in
    chunks of about 2.6e5 sub-directions.
    """
    nrm = _check_normals(normals)
    n_t = _check_pow2(n_target, "n_target")
    ss_ = _check_ss(ss)
    arr = np.asarray(world_map, dtype=np.float64)
    if arr.ndim not in (2, 3) or arr.shape[-1] != arr.shape[-2]:
        raise ValueError(f"world_map.shape={arr.shape} but expected (n_s, n_s) or (k, n_s, n_s)")
    n_s = _check_pow2(arr.shape[-1], "world_map.shape[-1]")
    k = nrm.shape[0]
    w_arr, batched = _check_world(arr, n_s, k, "world_map")
    _, frac = _target_subsamples(n_t, ss_)
    frames = _frames(nrm)
    t_count, p_count = n_t * n_t, ss_ * ss_
    out = np.empty((k, t_count))
    flat = w_arr.reshape(k, -1) if batched else w_arr.reshape(-1)
    for chunk in _chunks(k, _CHUNK_SUBSAMPLES // (t_count * p_count)):
        cols = _subsample_columns(frames[chunk], n_s, n_t, ss_)
        if batched:
            kc = chunk.stop - chunk.start
            vals = np.take_along_axis(flat[chunk], cols.reshape(kc, -1), axis=1)
            vals = vals.reshape(cols.shape)
        else:
            vals = flat[cols]
        out[chunk] = np.einsum("ktp,tp->kt", vals, frac)
    return out.reshape(k, n_t, n_t)


def rotate_to_world(
    table: RotationTable,
    normals: npt.ArrayLike,
    local: npt.ArrayLike,
    blend: Blend | str = "bilinear",
) -> Float64Array:
    """Carry per-normal local-frame integrals back to the world map: the transposed rotation.

    For maps that hold *integrals over texels* (a BRDF slice with the solid angle folded in),
    the world texel i receives from local texel j the share of j that lands in i, which is
    ``S[j, i]``: ``world = S^T local``. This is what the transport assembly needs to bring a
    tabulated local slice into the world frame of the lighting and the visibility.

    Parameters
    ----------
    table : RotationTable
        A ``"pixel"`` table.
    normals : array_like of shape (k, 3)
    local : array_like of shape (k, c, n_t * n_t) or (k, c, n_t, n_t)
        ``c`` maps per normal (e.g. one per basis BRDF), hemi-octahedral, local frame.
    blend : {"bilinear", "nearest"}

    Returns
    -------
    world : ndarray of shape (k, c, n_s * n_s), float64
    """
    if not isinstance(table, RotationTable):
        raise TypeError(f"table is {type(table).__name__} but expected RotationTable")
    if Domain(table.domain) is not Domain.PIXEL:
        raise ValueError(f"{table.domain=} but rotate_to_world needs a 'pixel' table")
    nrm = _check_normals(normals)
    k = nrm.shape[0]
    n_s, n_t = table.n_source, table.n_target
    t_count = n_t * n_t
    arr = np.asarray(local, dtype=np.float64)
    if arr.ndim == 4:
        arr = arr.reshape(arr.shape[0], arr.shape[1], -1)
    if arr.ndim != 3 or arr.shape[0] != k or arr.shape[2] != t_count:
        raise ValueError(f"{arr.shape=} but expected ({k}, c, {t_count}) local maps")
    c = arr.shape[1]
    idx, weights = _blend_taps(nrm, table.m, _check_blend(blend))
    out = np.zeros((k, c, n_s * n_s))
    mats = table.matrices
    for u in np.unique(idx):
        ks, qs = np.nonzero((idx == u) & (weights > 0))
        if ks.size == 0:
            continue
        block_t = mats[u * t_count : (u + 1) * t_count].T.tocsr()  # (n_s^2, n_t^2)
        sub = arr[ks].transpose(2, 0, 1).reshape(t_count, -1)  # (n_t^2, len * c)
        moved = np.asarray(block_t @ sub).reshape(n_s * n_s, ks.size, c).transpose(1, 2, 0)
        np.add.at(out, ks, weights[ks, qs, None, None] * moved)
    return out
