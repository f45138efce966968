"""Haar triple products: tripling coefficients, exact O(n^2) and sparse evaluation, transport.

Pure numpy/scipy kernels, no I/O. Everything is in the discrete orthonormal nonstandard Haar
basis of :mod:`relight.haar` (its layout, levels, types and squares). The maths is in
ALGORITHMS.md sections 3.1-3.5 and 5.1:

* For maps ``a, b, c`` of shape ``(n, n)`` with coefficients ``a^, b^, c^`` (all kept),
  ``sum(a * b * c) == sum_{i,j,m} D[i, j, m] a^_i b^_j c^_m`` with the tripling tensor
  ``D[i, j, m] = sum_k H[i, k] H[j, k] H[m, k]`` (``H`` = :func:`relight.haar.haar_matrix`).
  Fold the texel solid angle into exactly one factor (e.g. the transport), so that the
  pixel-domain sum *is* the integral.
* ``D`` is symmetric in its three indices and has only three kinds of non-zero entries
  (Ng et al.; discrete version ``D = C / n``, ``C`` the continuous coefficient):

  1. all three the scaling function: ``1 / n``;
  2. three wavelets of three different types on the same square of level ``l``:
     ``2^l / n``;
  3. two equal wavelets (level ``l``, square ``S``) and a third that is the scaling
     function (``1 / n``) or a wavelet of a strictly coarser level ``l_c`` whose square
     contains ``S``: ``+-2^l_c / n``, the sign being the value sign of the coarse wavelet on
     ``S`` (with ``(q_i, q_j)`` the child quadrant of the coarse square that holds ``S``:
     ``psi^(j)`` is ``+`` iff ``q_j = 0``, ``psi^(i)`` iff ``q_i = 0``, ``psi^(ij)`` iff
     ``q_i = q_j``).

* The sum of the case-3 entries over all admissible thirds is the *mean* of the third
  function over ``S``, so a mean pyramid turns the triple product into an exact O(n^2) sum
  (:func:`triple_product`), and into a sum over the stored entries when two factors are
  sparse (:func:`triple_product_sparse`).

Mean pyramids are returned in the *coefficient layout*: an array of the same shape as the
coefficients whose entry at a coefficient position is the mean of the function over that
coefficient's support square (the whole map for the scaling coefficient).
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from typing import Any, Literal, overload

import numpy as np
import numpy.typing as npt
import scipy.sparse

from relight.haar import (
    SparseCoeffs,
    _as_float_maps,
    _layout,
    _map_blocks,
    _synthesis_step,
    check_map_side,
    haar_matrix,
)

__all__ = [
    "CoeffPyramid",
    "TriplingEntries",
    "brute_force_tripling",
    "mean_pyramid",
    "mean_pyramid_from_map",
    "transport_matrix",
    "triple_product",
    "triple_product_sparse",
    "tripling_entries",
    "tripling_tensor",
]

FloatArray = npt.NDArray[np.floating[Any]]
Float64Array = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.intp]
Int32Array = npt.NDArray[np.int32]

# Dense (n^2)^3 tensors: n = 16 is 16.7M float64 entries (128 MiB); above that use the entries.
_MAX_DENSE_TENSOR_SIDE = 16
# Brute force costs n^8 multiply-adds; n = 8 is 1.7e7.
_MAX_BRUTE_FORCE_SIDE = 8
# Values per input block of triple_product (cache-sized temporaries).
_TRIPLE_BLOCK_ELEMENTS = 2**18
# Bytes per scratch buffer in triple_product_sparse (cache-sized blocks of rows).
_SPARSE_BLOCK_BYTES = 2 * 2**20


# --------------------------------------------------------------------------------------------
# Index tables
# --------------------------------------------------------------------------------------------


def _flat_index(n: int, level: IntArray, ctype: IntArray, p: IntArray, q: IntArray) -> IntArray:
    """Flat coefficient index of wavelet (level, type, p, q) in the (n, n) layout."""
    h = np.left_shift(1, level)
    row = np.where(ctype == 1, p, h + p)
    col = np.where(ctype == 2, q, h + q)
    return (row * n + col).astype(np.intp)


@functools.lru_cache(maxsize=8)
def _square_tables(n: int) -> tuple[IntArray, IntArray, Float64Array]:
    """For every flat index k: the other two wavelets on its square and the case-2 weight.

    Returns ``(o1, o2, w2)`` of shape (n^2,): for a wavelet ``k`` of level ``l`` the flat
    indices of the two other types on the same square (in increasing type order) and
    ``2^l / n``; for the scaling coefficient ``(0, 0, 0.0)``.
    """
    level, ctype, p, q = (a.ravel() for a in _layout(n))
    wav = level >= 0
    lv = np.maximum(level, 0)
    t1 = np.where(ctype == 1, 2, 1)
    t2 = np.where(ctype == 3, 2, 3)
    o1 = np.where(wav, _flat_index(n, lv, t1, p, q), 0)
    o2 = np.where(wav, _flat_index(n, lv, t2, p, q), 0)
    w2 = np.where(wav, np.ldexp(1.0, lv) / n, 0.0)
    for a in (o1, o2, w2):
        a.setflags(write=False)
    return o1, o2, w2


@dataclass(frozen=True)
class TriplingEntries:
    """The non-zero entries of the discrete Haar tripling tensor ``D``, in COO form.

    Attributes
    ----------
    n : int
        Map side.
    i, j, m : ndarray of shape (nnz,), dtype int32
        Flat coefficient indices, sorted lexicographically by ``(i, j, m)``; every
        permutation of an entry is present (``D`` is symmetric).
    values : ndarray of shape (nnz,), dtype float64
        ``D[i, j, m]``, each of magnitude ``2^l / n`` for some ``l >= 0``.
    """

    n: int
    i: Int32Array
    j: Int32Array
    m: Int32Array
    values: Float64Array

    @property
    def nnz(self) -> int:
        """Number of non-zero entries."""
        return int(self.values.size)


_TYPE_ORDERS = ((0, 1, 2), (0, 2, 1), (1, 0, 2), (1, 2, 0), (2, 0, 1), (2, 1, 0))


@functools.lru_cache(maxsize=8)
def _tripling_entries(n: int) -> TriplingEntries:
    level, _, p, q = (a.ravel() for a in _layout(n))
    n_levels = n.bit_length() - 1
    i_parts: list[IntArray] = [np.zeros(1, np.intp)]
    j_parts: list[IntArray] = [np.zeros(1, np.intp)]
    m_parts: list[IntArray] = [np.zeros(1, np.intp)]
    v_parts: list[Float64Array] = [np.full(1, 1.0 / n)]  # case 1: (phi, phi, phi)

    def add(i: IntArray, j: IntArray, m: IntArray, v: Float64Array) -> None:
        i_parts.append(i)
        j_parts.append(j)
        m_parts.append(m)
        v_parts.append(v)

    # Case 2: the three types on each square of a level, in all 6 orders, 2^l / n.
    for lev in range(n_levels):
        h = 1 << lev
        sp, sq = (a.ravel() for a in np.meshgrid(np.arange(h), np.arange(h), indexing="ij"))
        lv = np.full(sp.shape, lev, np.intp)
        by_type = [_flat_index(n, lv, np.full_like(lv, t), sp, sq) for t in (1, 2, 3)]
        w = np.full(sp.shape, np.ldexp(1.0, lev) / n)
        for o in _TYPE_ORDERS:
            add(by_type[o[0]], by_type[o[1]], by_type[o[2]], w)

    # Case 3: a wavelet k twice with a third that is phi (1 / n) or a coarser wavelet on
    # an enclosing square (+-2^lc / n, the coarse wavelet's sign on k's square).
    wav = np.flatnonzero(level >= 0)
    kl, kp, kq = level[wav], p[wav], q[wav]
    pairs: list[tuple[IntArray, IntArray, Float64Array]] = [
        (wav, np.zeros_like(wav), np.full(wav.shape, 1.0 / n))
    ]
    for lc in range(n_levels - 1):
        sel = kl > lc
        shift = kl[sel] - lc
        cp, cq = kp[sel] >> shift, kq[sel] >> shift
        qi = (kp[sel] >> (shift - 1)) & 1  # child quadrant of the coarse square
        qj = (kq[sel] >> (shift - 1)) & 1
        mag = np.ldexp(1.0, lc) / n
        lcs = np.full(cp.shape, lc, np.intp)
        for t, negative in ((1, qj == 1), (2, qi == 1), (3, qi != qj)):
            coarse = _flat_index(n, lcs, np.full_like(lcs, t), cp, cq)
            pairs.append((wav[sel], coarse, np.where(negative, -mag, mag)))
    for k, third, v in pairs:
        add(k, k, third, v)
        add(k, third, k, v)
        add(third, k, k, v)

    ci = np.concatenate(i_parts)
    cj = np.concatenate(j_parts)
    cm = np.concatenate(m_parts)
    order = np.lexsort((cm, cj, ci))
    out_i, out_j, out_m = (x[order].astype(np.int32) for x in (ci, cj, cm))
    values = np.concatenate(v_parts)[order]
    for arr in (out_i, out_j, out_m, values):
        arr.setflags(write=False)
    return TriplingEntries(n=n, i=out_i, j=out_j, m=out_m, values=values)


def tripling_entries(n: int) -> TriplingEntries:
    """All non-zero tripling coefficients of the ``n x n`` Haar basis, from the rules.

    Parameters
    ----------
    n : int
        Map side, a power of two.

    Returns
    -------
    TriplingEntries
        COO arrays ``(i, j, m, values)`` (read-only, cached per ``n``).

    Raises
    ------
    ValueError
        If ``n`` is not a power of two.

    Notes
    -----
    Generated from the three rules of the module docstring (ALGORITHMS.md 3.2) in the
    discrete orthonormal normalisation ``D = C / n``; never from ``H``. The count is
    ``1 + 2 (n^2 - 1) + 3 sum_{wavelets k} (1 + 3 l_k)``: 1288 at ``n = 8``, 38920 at
    ``n = 32``.

    References
    ----------
    .. [1] R. Ng, R. Ramamoorthi, P. Hanrahan, "Triple product wavelet integrals for
       all-frequency relighting", SIGGRAPH 2004.
    """
    return _tripling_entries(check_map_side(n))


@overload
def tripling_tensor(n: int, *, sparse: Literal[False] = ...) -> Float64Array: ...
@overload
def tripling_tensor(n: int, *, sparse: Literal[True]) -> scipy.sparse.csr_matrix: ...
def tripling_tensor(n: int, *, sparse: bool = False) -> Float64Array | scipy.sparse.csr_matrix:
    """The tripling tensor ``D[i, j, m]`` of the ``n x n`` Haar basis, built from the rules.

    Parameters
    ----------
    n : int
        Map side, a power of two; at most 16 when ``sparse`` is False.
    sparse : bool, optional
        If True, return the mode-1 unfolding as a ``scipy.sparse.csr_matrix`` of shape
        ``(n^2, n^4)``, entry ``[i, j * n^2 + m]`` (any ``n``).

    Returns
    -------
    D : ndarray of shape (n^2, n^2, n^2), dtype float64, or csr_matrix of shape (n^2, n^4)

    Raises
    ------
    ValueError
        If ``n`` is not a power of two, or ``n > 16`` for the dense form.

    See Also
    --------
    tripling_entries : the non-zeros as COO arrays.
    brute_force_tripling : the same tensor from the transform matrix (tests only).

    Notes
    -----
    ``sum_k a_k b_k c_k = sum_{i,j,m} D[i,j,m] a^_i b^_j c^_m`` for all-kept coefficients.
    ``D`` is symmetric under any permutation of its indices and very sparse (1288 of
    262144 entries at ``n = 8``).
    """
    n = check_map_side(n)
    e = _tripling_entries(n)
    nn = n * n
    if sparse:
        cols = e.j.astype(np.int64) * nn + e.m
        return scipy.sparse.csr_matrix((e.values, (e.i, cols)), shape=(nn, nn * nn))
    if n > _MAX_DENSE_TENSOR_SIDE:
        raise ValueError(
            f"n={n} but expected n <= {_MAX_DENSE_TENSOR_SIDE} for the dense tensor "
            "(use sparse=True or tripling_entries)"
        )
    d = np.zeros((nn, nn, nn), dtype=np.float64)
    d[e.i, e.j, e.m] = e.values
    return d


def brute_force_tripling(n: int) -> Float64Array:
    """``D[i, j, m] = sum_k H[i, k] H[j, k] H[m, k]`` from :func:`relight.haar.haar_matrix`.

    For tests only: O(n^8).

    Parameters
    ----------
    n : int
        Map side, a power of two, at most 8.

    Returns
    -------
    D : ndarray of shape (n^2, n^2, n^2), dtype float64

    Raises
    ------
    ValueError
        If ``n`` is not a power of two or exceeds 8.
    """
    n = check_map_side(n)
    if n > _MAX_BRUTE_FORCE_SIDE:
        raise ValueError(f"n={n} but expected n <= {_MAX_BRUTE_FORCE_SIDE} (cost grows as n^8)")
    h = haar_matrix(n)
    return np.einsum("ik,jk,mk->ijm", h, h, h, optimize=True)


# --------------------------------------------------------------------------------------------
# Mean pyramids
# --------------------------------------------------------------------------------------------


def _mean_pyramid(x: FloatArray) -> FloatArray:
    """Mean pyramid in the coefficient layout of validated coefficients ``x`` (..., n, n)."""
    return _map_blocks(_pyramid_kernel, x)


def _fill_level(out: FloatArray, means: FloatArray, h: int) -> None:
    """Write the level's square means into its three bands of the coefficient layout."""
    out[..., :h, h : 2 * h] = means
    out[..., h : 2 * h, :h] = means
    out[..., h : 2 * h, h : 2 * h] = means


def _pyramid_kernel(x: FloatArray, out: FloatArray) -> None:
    n = x.shape[-1]
    out[..., 0, 0] = x[..., 0, 0] / n
    cur = x[..., 0:1, 0:1]
    h = 1
    while h < n:
        # ``cur`` holds the level-l averages, (n / 2^l) times the square means (h = 2^l).
        _fill_level(out, cur * (h / n), h)
        if 2 * h < n:
            cur = _synthesis_step(cur, x, h)
        h *= 2


def _pyramid_from_map_kernel(x: FloatArray, out: FloatArray) -> None:
    n = x.shape[-1]
    cur = x
    h = n // 2
    while h >= 1:
        cur = 0.25 * (
            (cur[..., 0::2, 0::2] + cur[..., 0::2, 1::2])
            + (cur[..., 1::2, 0::2] + cur[..., 1::2, 1::2])
        )
        _fill_level(out, cur, h)
        h //= 2
    out[..., 0:1, 0:1] = cur


def mean_pyramid(coeffs: npt.ArrayLike) -> FloatArray:
    """Means of a function over the support square of every coefficient, from its coefficients.

    Parameters
    ----------
    coeffs : array_like of shape (..., n, n)
        Haar coefficients (:func:`relight.haar.haar2d`). float32 stays float32; other real
        dtypes become float64.

    Returns
    -------
    means : ndarray of shape (..., n, n)
        In the coefficient layout: ``means[..., r, c]`` is the mean of the map's pixels over
        the dyadic square of coefficient ``(r, c)``; ``means[..., 0, 0]`` is the mean of the
        whole map. The three wavelets of a square share one value.

    Raises
    ------
    ValueError
        If ``coeffs`` is not (..., n, n) with ``n`` a power of two.

    See Also
    --------
    mean_pyramid_from_map : the same from the pixels.

    Notes
    -----
    The mean over a square ``S`` of level ``l`` is
    ``(c^_phi + sum_{coarser wavelets w containing S} +-2^l_w c^_w) / n`` (the case-3 sum of
    the tripling rules). It is computed top-down by the inverse butterflies of
    :func:`relight.haar.ihaar2d`, whose level-``l`` averages are ``n / 2^l`` times the
    square means, O(n^2) per map. Used by :func:`triple_product`.

    References
    ----------
    .. [1] R. Ng, R. Ramamoorthi, P. Hanrahan, "Triple product wavelet integrals for
       all-frequency relighting", SIGGRAPH 2004 (the "parent sum").
    """
    return _mean_pyramid(_as_float_maps(coeffs, "coeffs"))


def mean_pyramid_from_map(maps: npt.ArrayLike) -> FloatArray:
    """Means over the support square of every coefficient, computed from the pixels.

    Parameters
    ----------
    maps : array_like of shape (..., n, n)
        Maps, ``n`` a power of two. float32 stays float32; other real dtypes become float64.

    Returns
    -------
    means : ndarray of shape (..., n, n)
        Equal to ``mean_pyramid(haar2d(maps))`` up to rounding.

    Raises
    ------
    ValueError
        If ``maps`` is not (..., n, n) with ``n`` a power of two.

    Notes
    -----
    Repeated 2x2 averaging: the level-``L-1`` means are the 2x2 block means of the pixels,
    each coarser level the 2x2 block means of the next finer one.
    """
    return _map_blocks(_pyramid_from_map_kernel, _as_float_maps(maps, "maps"))


@dataclass(frozen=True, kw_only=True)
class CoeffPyramid:
    """Dense coefficients together with their mean pyramid, for repeated sparse products.

    Build it once per dense factor (e.g. the lighting of one image) with
    :meth:`from_coeffs` and pass it to :func:`triple_product_sparse`.

    Attributes
    ----------
    coeffs : ndarray of shape (n, n) or (m, n, n)
        Haar coefficients, float32 or float64.
    means : ndarray of the same shape
        :func:`mean_pyramid` of ``coeffs``.
    """

    coeffs: FloatArray
    means: FloatArray

    def __post_init__(self) -> None:
        c = _as_float_maps(self.coeffs, "coeffs")
        p = _as_float_maps(self.means, "means")
        if c.ndim not in (2, 3):
            raise ValueError(f"coeffs.shape={c.shape} but expected (n, n) or (m, n, n)")
        if p.shape != c.shape:
            raise ValueError(f"means.shape={p.shape} but expected coeffs.shape={c.shape}")
        object.__setattr__(self, "coeffs", c)
        object.__setattr__(self, "means", p)

    @classmethod
    def from_coeffs(cls, coeffs: npt.ArrayLike) -> CoeffPyramid:
        """Wrap ``coeffs`` (shape (n, n) or (m, n, n)) with its :func:`mean_pyramid`."""
        c = _as_float_maps(coeffs, "coeffs")
        return cls(coeffs=c, means=_mean_pyramid(c))

    @property
    def n(self) -> int:
        """Map side."""
        return int(self.coeffs.shape[-1])


# --------------------------------------------------------------------------------------------
# Triple products
# --------------------------------------------------------------------------------------------


def _bands(x: FloatArray, h: int) -> tuple[FloatArray, FloatArray, FloatArray]:
    """The ``psi^(j)``, ``psi^(i)``, ``psi^(ij)`` bands of the level with band size ``h``."""
    return x[..., :h, h : 2 * h], x[..., h : 2 * h, :h], x[..., h : 2 * h, h : 2 * h]


def triple_product(a_hat: npt.ArrayLike, b_hat: npt.ArrayLike, c_hat: npt.ArrayLike) -> FloatArray:
    """Exact triple product ``sum_k a_k b_k c_k`` from three sets of Haar coefficients, O(n^2).

    Parameters
    ----------
    a_hat, b_hat, c_hat : array_like of shape (..., n, n)
        Haar coefficients (:func:`relight.haar.haar2d`) of the three factors, all kept; the
        leading axes broadcast against each other. float32 inputs give a float32 result, any
        float64 (or other real) input a float64 one.

    Returns
    -------
    value : ndarray of the broadcast leading shape
        ``sum(a * b * c)`` over the pixels of the maps ``a, b, c`` (0-d for single maps).

    Raises
    ------
    ValueError
        If an input is not (..., n, n) with ``n`` a power of two, the three ``n`` differ or
        the leading shapes do not broadcast.

    See Also
    --------
    triple_product_sparse : the same with two truncated factors.

    Notes
    -----
    ``sum_{i,j,m} D[i,j,m] a^_i b^_j c^_m`` with the three rules of the tripling tensor
    (ALGORITHMS.md 3.3), with all coefficients taken at the same ``(l, p, q)``::

        a^_phi b^_phi c^_phi / n
        + sum_l (2^l / n) sum_{p,q} sum_{6 orders s of the types} a^s1 b^s2 c^s3     (case 2)
        + sum_{wavelets} (a^ b^ P^c + a^ c^ P^b + b^ c^ P^a)                         (case 3)

    where ``P^f`` is the :func:`mean_pyramid` of ``f`` (the case-3 sum over all coarser
    thirds of a square is the third's mean on it). Writing the case-3 sum over *all*
    positions includes ``3 a^_phi b^_phi c^_phi / n``, so twice that is subtracted. Exact up
    to rounding: it equals the pixel sum to ~1e-16 relative in float64.

    References
    ----------
    .. [1] R. Ng, R. Ramamoorthi, P. Hanrahan, "Triple product wavelet integrals for
       all-frequency relighting", SIGGRAPH 2004.
    """
    a = _as_float_maps(a_hat, "a_hat")
    b = _as_float_maps(b_hat, "b_hat")
    c = _as_float_maps(c_hat, "c_hat")
    if not a.shape[-1] == b.shape[-1] == c.shape[-1]:
        raise ValueError(
            f"{a.shape=}, {b.shape=}, {c.shape=} but expected the same (n, n) in the last axes"
        )
    try:
        lead = np.broadcast_shapes(a.shape[:-2], b.shape[:-2], c.shape[:-2])
    except ValueError:
        raise ValueError(
            f"{a.shape=}, {b.shape=}, {c.shape=} but expected leading shapes that broadcast"
        ) from None
    size = math.prod(lead)
    n = a.shape[-1]
    step = max(1, _TRIPLE_BLOCK_ELEMENTS // (n * n))
    full_or_single = all(x.shape[:-2] == lead or x.size == n * n for x in (a, b, c))
    if size <= step or not full_or_single:
        return np.asarray(_triple_kernel(a, b, c))
    # Large batches in cache-sized blocks of rows (inputs of one map are shared).
    flat = [x.reshape(-1, n, n) for x in (a, b, c)]
    out = np.empty(size, dtype=np.result_type(a, b, c))
    for s in range(0, size, step):
        blk = [x[s : s + step] if x.shape[0] == size else x for x in flat]
        out[s : s + step] = _triple_kernel(blk[0], blk[1], blk[2])
    return out.reshape(lead)


def _triple_kernel(a: FloatArray, b: FloatArray, c: FloatArray) -> FloatArray:
    """The triple product of validated, broadcastable coefficient arrays."""
    n = a.shape[-1]
    # Case 1.
    total = np.asarray(a[..., 0, 0] * b[..., 0, 0] * c[..., 0, 0] / n)
    # Level by level: the square means (from the running averages of the top-down
    # butterflies) and the three bands of each factor.
    avg_a, avg_b, avg_c = a[..., 0:1, 0:1], b[..., 0:1, 0:1], c[..., 0:1, 0:1]
    h = 1
    while h < n:
        scale = h / n
        pa, pb, pc = avg_a * scale, avg_b * scale, avg_c * scale
        ba, bb, bc = _bands(a, h), _bands(b, h), _bands(c, h)
        # Case 3: a pair on the same wavelet times the mean of the third on its square.
        for x, y, mean in ((ba, bb, pc), (ba, bc, pb), (bb, bc, pa)):
            for t in range(3):
                total = total + _dot3(x[t], y[t], mean)
        # Case 2: the three types on one square, in all six orders.
        case2 = sum(_dot3(ba[o[0]], bb[o[1]], bc[o[2]]) for o in _TYPE_ORDERS)
        total = total + scale * case2
        if 2 * h < n:
            avg_a = _synthesis_step(avg_a, a, h)
            avg_b = _synthesis_step(avg_b, b, h)
            avg_c = _synthesis_step(avg_c, c, h)
        h *= 2
    return total


def _dot3(x: FloatArray, y: FloatArray, z: FloatArray) -> FloatArray:
    """``sum(x * y * z)`` over the last two axes, broadcasting the leading ones."""
    return np.asarray(np.einsum("...pq,...pq,...pq->...", x, y, z))


# --------------------------------------------------------------------------------------------
# Sparse evaluation
# --------------------------------------------------------------------------------------------


@functools.lru_cache(maxsize=8)
def _square_offsets(n: int) -> IntArray:
    """For every flat index k, the position of its square in the flat square-mean array.

    Squares of level ``l`` occupy ``[(4^l - 1) / 3, (4^(l+1) - 1) / 3)``, row-major in
    ``(p, q)``; the scaling coefficient maps to 0 (the whole map).
    """
    level, _, p, q = (a.ravel() for a in _layout(n))
    lv = np.maximum(level, 0)
    off = ((np.left_shift(1, 2 * lv) - 1) // 3 + p * np.left_shift(1, lv) + q).astype(np.intp)
    off = np.where(level >= 0, off, 0)
    off.setflags(write=False)
    return off


def _square_means(coarse: FloatArray, n: int) -> FloatArray:
    """Flat square means (rows, (n^2 - 1) / 3) of levels 0 .. L-1 from the coarse block.

    ``coarse`` is the (n/2, n/2, rows) top-left block of the coefficients (levels
    <= L-2), which is all the means of levels <= L-1 depend on, with the rows last (so that
    numpy's inner loops stay long at the coarse levels). Returns (n_squares, rows).
    """
    rows = coarse.shape[-1]
    x = coarse
    out = np.empty(((n * n - 1) // 3, rows), dtype=coarse.dtype)
    cur = x[0:1, 0:1]
    h, off = 1, 0
    while h < n:
        np.multiply(cur, h / n, out=out[off : off + h * h].reshape(h, h, rows))
        off += h * h
        if 2 * h < n:
            m = 2 * h
            dj, di, dij = x[:h, h:m], x[h:m, :h], x[h:m, h:m]
            u, v, w, z = cur + dj, cur - dj, di + dij, di - dij
            nxt = np.empty((m, m, rows), dtype=x.dtype)
            np.add(u, w, out=nxt[0::2, 0::2])
            np.subtract(u, w, out=nxt[1::2, 0::2])
            np.add(v, z, out=nxt[0::2, 1::2])
            np.subtract(v, z, out=nxt[1::2, 1::2])
            nxt *= 0.5
            cur = nxt
        h *= 2
    return out


def _dense_tables(c: FloatArray, means: FloatArray) -> tuple[FloatArray, ...]:
    """Per-index tables of the dense factor, shape (..., n^2): c, its means, case-2 weights.

    ``cw1[k] = 2^l / n * c[o2[k]]`` pairs with ``b`` at ``o1[k]``, ``cw2[k]`` likewise with
    ``b`` at ``o2[k]`` (``o1, o2`` the other two wavelets on ``k``'s square).
    """
    n = c.shape[-1]
    o1, o2, w2 = _square_tables(n)
    cf = c.reshape(*c.shape[:-2], n * n)
    return cf, means.reshape(cf.shape), w2 * cf[..., o2], w2 * cf[..., o1]


def triple_product_sparse(
    a: SparseCoeffs, b: SparseCoeffs, c: CoeffPyramid | npt.ArrayLike
) -> FloatArray:
    """Triple products of two sparse factors with a dense one, row by row.

    Parameters
    ----------
    a, b : SparseCoeffs
        ``m`` rows each (e.g. truncated BRDF-slice rows and truncated visibilities), same
        ``n``; row ``r`` of ``a`` multiplies row ``r`` of ``b``.
    c : CoeffPyramid or array_like of shape (n, n) or (m, n, n)
        The dense third factor (e.g. one image's lighting), shared by all rows or one per
        row. Pass a :class:`CoeffPyramid` to reuse its mean pyramid across calls; an array
        of coefficients gets its pyramid computed here.

    Returns
    -------
    value : ndarray of shape (m,)
        ``triple_product(a.dense(), b.dense(), c)`` row by row; the dtype is the result type
        of ``a.values``, ``b.values`` and ``c``.

    Raises
    ------
    TypeError
        If ``a`` or ``b`` is not a :class:`relight.haar.SparseCoeffs`.
    ValueError
        If the ``n`` differ, ``a`` and ``b`` have different row counts, or ``c`` is not
        ``(n, n)`` or ``(m, n, n)``.

    Notes
    -----
    The three rules of the tripling tensor (ALGORITHMS.md 3.3) summed over the stored
    entries only:

    * pairs ``(a, b)`` at the same index, times the mean of ``c`` on its square (looked up in
      the precomputed pyramid); at the scaling index this is case 1;
    * pairs ``(a, c)`` at each wavelet index of ``a``, times the mean of ``b`` on its square,
      and likewise ``(b, c)`` at each wavelet of ``b`` with the mean of ``a``;
    * case 2: each wavelet of ``a`` with the other two types of ``b`` and ``c`` on its
      square, weight ``2^l / n``.

    Rows are processed in blocks; each block scatters ``a`` and ``b`` into reused scratch
    buffers (reset entry by entry), so the look-ups "is this index present" are O(1). The
    means of the sparse factors on all squares are computed from their coarse
    coefficients (levels ``<= L-2``) by the top-down butterflies, ``(n^2 - 1) / 3`` values
    per row; in numpy that is faster than walking the ``3 (L-1)`` possible ancestors of
    every stored entry. Everything else is O(k_a + k_b) gathers per row.

    References
    ----------
    .. [1] R. Ng, R. Ramamoorthi, P. Hanrahan, "Triple product wavelet integrals for
       all-frequency relighting", SIGGRAPH 2004.
    """
    if not isinstance(a, SparseCoeffs) or not isinstance(b, SparseCoeffs):
        raise TypeError(
            f"type(a)={type(a).__name__}, type(b)={type(b).__name__} but expected SparseCoeffs"
        )
    if a.n != b.n:
        raise ValueError(f"a.n={a.n}, b.n={b.n} but expected the same map side")
    if a.m != b.m:
        raise ValueError(f"a.m={a.m}, b.m={b.m} but expected the same number of rows")
    n, m = a.n, a.m
    pyr = c if isinstance(c, CoeffPyramid) else CoeffPyramid.from_coeffs(c)
    if pyr.coeffs.shape not in ((n, n), (m, n, n)):
        raise ValueError(f"c.shape={pyr.coeffs.shape} but expected ({n}, {n}) or ({m}, {n}, {n})")
    dtype = np.result_type(a.values, b.values, pyr.coeffs)
    out = np.empty(m, dtype=dtype)
    if m == 0:
        return out
    nn = n * n
    per_row = pyr.coeffs.ndim == 3
    cf, pcf, cw1, cw2 = (t.astype(dtype, copy=False) for t in _dense_tables(pyr.coeffs, pyr.means))
    o1, o2, _ = _square_tables(n)
    sq_off = _square_offsets(n)
    half = max(n // 2, 1)

    block = int(max(1, min(m, _SPARSE_BLOCK_BYTES // (nn * dtype.itemsize))))
    # Scratch buffers in index-major layout: entry (row, k) of a block lives at k * block + row.
    buf_a = np.zeros(nn * block, dtype=dtype)
    buf_b = np.zeros(nn * block, dtype=dtype)
    for r0 in range(0, m, block):
        r1 = min(m, r0 + block)
        ia = a.indices[r0:r1].astype(np.intp)
        ib = b.indices[r0:r1].astype(np.intp)
        va = a.values[r0:r1].astype(dtype, copy=False)
        vb = b.values[r0:r1].astype(dtype, copy=False)
        row = np.arange(r1 - r0, dtype=np.intp)[:, None]
        fa = ia * block + row
        fb = ib * block + row
        buf_a[fa] = va
        buf_b[fb] = vb

        def lookup(table: FloatArray, idx: IntArray, r0: int = r0, r1: int = r1) -> FloatArray:
            # ``table`` is (n^2,) shared by all rows or (m, n^2) one per row.
            if per_row:
                return np.take_along_axis(table[r0:r1], idx, axis=1)
            return table[idx]

        # Pairs (a, b) at the same index with the mean of c (case 1 at the scaling index).
        total = (vb * buf_a[fb] * lookup(pcf, ib)).sum(axis=1)
        if n > 1:
            # Pairs (a, c) and (b, c) at the wavelets, times the mean of the sparse third.
            grid_a = buf_a.reshape(n, n, block)[:half, :half]
            grid_b = buf_b.reshape(n, n, block)[:half, :half]
            mean_a = _square_means(grid_a, n).reshape(-1)
            mean_b = _square_means(grid_b, n).reshape(-1)
            wa = np.where(ia > 0, va, 0) * lookup(cf, ia)
            wb = np.where(ib > 0, vb, 0) * lookup(cf, ib)
            total += (wa * mean_b[sq_off[ia] * block + row]).sum(axis=1)
            total += (wb * mean_a[sq_off[ib] * block + row]).sum(axis=1)
            # Case 2: a's wavelet with b and c at the other two types of its square.
            b1 = buf_b[o1[ia] * block + row]
            b2 = buf_b[o2[ia] * block + row]
            total += (va * (b1 * lookup(cw1, ia) + b2 * lookup(cw2, ia))).sum(axis=1)
        out[r0:r1] = total
        buf_a[fa] = 0
        buf_b[fb] = 0
    return out


# --------------------------------------------------------------------------------------------
# Transport (visibility folded into the tripling coefficients)
# --------------------------------------------------------------------------------------------


@functools.lru_cache(maxsize=8)
def _transport_assembly(n: int) -> tuple[scipy.sparse.csc_matrix, Int32Array, Int32Array]:
    """The CSR pattern of ``T`` for a generic ``v`` and the map ``v -> T.data``.

    Returns ``(G, indptr, indices)`` with ``G`` of shape (nnz_T, n^2) such that
    ``T.data = G @ v_hat.ravel()`` for the pattern ``(indptr, indices)``; ``G`` holds the
    tripling entries ``D[k, j, m]`` at ``(position of (j, m), k)``.
    """
    e = _tripling_entries(n)
    nn = n * n
    key = e.j.astype(np.int64) * nn + e.m
    uniq, pos = np.unique(key, return_inverse=True)
    g = scipy.sparse.csc_matrix((e.values, (pos.ravel(), e.i)), shape=(uniq.size, nn))
    rows = uniq // nn
    indptr = np.searchsorted(rows, np.arange(nn + 1)).astype(np.int32)
    indices = (uniq % nn).astype(np.int32)
    for a in (indptr, indices):
        a.setflags(write=False)
    return g, indptr, indices


def transport_matrix(v_hat: SparseCoeffs | npt.ArrayLike) -> scipy.sparse.csr_matrix:
    """The per-vertex transport ``T[j, m] = sum_k D[k, j, m] v^_k`` as a sparse matrix.

    Parameters
    ----------
    v_hat : array_like of shape (n, n), or SparseCoeffs with one row
        Haar coefficients of the vertex's transport map (visibility, possibly times cosine
        and texel solid angle), dense or truncated.

    Returns
    -------
    T : scipy.sparse.csr_matrix of shape (n^2, n^2)
        Symmetric; explicit zeros removed. float32 for float32 input, else float64.

    Raises
    ------
    ValueError
        If ``v_hat`` is not (n, n) with ``n`` a power of two, or a SparseCoeffs with other
        than one row.

    Notes
    -----
    With ``T`` built from ``v``, ``f^ @ T @ L^`` is the triple product of ``v``, ``f`` and
    ``L`` (:func:`triple_product`), i.e. ``sum(v * f * L)`` over pixels, for any ``f``
    (e.g. a BRDF slice) and ``L`` (the lighting): the bilinear form ``rho^T T_x L_i`` of
    Haber et al. (ALGORITHMS.md 5.1). From the tripling rules, ``T`` has

    * on its diagonal the mean of ``v`` over each coefficient's square (case 3 with ``v``
      the coarse third, and case 1 at ``[0, 0]``);
    * at ``(j, m)``, ``j != m`` two wavelets of different types on one square of level
      ``l``, ``2^l / n`` times ``v^`` of the third type (case 2);
    * at ``(j, m)`` and ``(m, j)`` with ``m`` the scaling function or a wavelet coarser than
      ``j`` whose square contains ``j``'s, ``v^_j`` times ``D[j, j, m]`` (case 3 with ``v``
      in the pair).

    So a constant map ``v = c`` gives ``T = c I``. The pattern and the linear map from
    ``v^`` to the values are cached per ``n`` (built from :func:`tripling_entries`, never
    from a dense tensor); a call costs O(nnz(D)) = O(n^2 log n), or less for a truncated
    ``v^``.

    References
    ----------
    .. [1] T. Haber, C. Fuchs, P. Bekaert, H.-P. Seidel, M. Goesele, H. P. A. Lensch,
       "Relighting objects from image collections", CVPR 2009.
    .. [2] R. Ng, R. Ramamoorthi, P. Hanrahan, "Triple product wavelet integrals for
       all-frequency relighting", SIGGRAPH 2004.
    """
    if isinstance(v_hat, SparseCoeffs):
        if v_hat.m != 1:
            raise ValueError(
                f"v_hat.m={v_hat.m} but expected a SparseCoeffs with one row (one vertex)"
            )
        n = v_hat.n
        dtype = v_hat.values.dtype
        g, indptr, indices = _transport_assembly(n)
        data = g[:, v_hat.indices[0].astype(np.intp)] @ v_hat.values[0].astype(np.float64)
    else:
        v = _as_float_maps(v_hat, "v_hat")
        if v.ndim != 2:
            raise ValueError(f"v_hat.shape={v.shape} but expected (n, n) (one vertex)")
        n = v.shape[-1]
        dtype = v.dtype
        g, indptr, indices = _transport_assembly(n)
        data = g @ v.ravel().astype(np.float64)
    nn = n * n
    t = scipy.sparse.csr_matrix(
        (np.asarray(data, dtype=dtype), indices.copy(), indptr.copy()), shape=(nn, nn)
    )
    t.eliminate_zeros()
    return t
