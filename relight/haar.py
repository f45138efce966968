"""2D Haar wavelets on ``n x n`` maps: the nonstandard, discrete orthonormal transform.

Pure numpy kernels, no I/O. The conventions are stated once, here and in ``docs/``
(ALGORITHMS.md sections 2 and 3.5):

* **Maps.** A batch of maps is an array ``(..., n, n)`` with ``n = 2^L`` a power of two
  (``n = 1`` is allowed; its transform is the identity). The transform acts on the last two
  axes only; axis -2 is the "first index" ``i`` and axis -1 the "second index" ``j`` of
  ALGORITHMS.md 2.1. With the sphere-map layout ``m[j, i]`` of :mod:`relight.sphere` this
  means the first Haar index follows the map row ``t`` and the second the column ``s``; the
  transform does not care, it only needs a consistent choice.
* **Basis.** Nonstandard decomposition: every wavelet lives on a dyadic *square*. Level
  ``l = 0 .. L-1`` (0 is the coarsest, one square covering the map), square ``(p, q)`` in
  ``[0, 2^l)^2`` covering rows ``[p n / 2^l, (p + 1) n / 2^l)`` and columns
  ``[q n / 2^l, (q + 1) n / 2^l)``. Three types per square: ``psi^(j)`` (sign change along
  the second index), ``psi^(i)`` (along the first) and ``psi^(ij)`` (checkerboard); ``+`` on
  the half with the smaller index.
* **Normalisation.** Discrete orthonormal: a basis function of level ``l`` takes the values
  ``+-2^l / n`` on its square, the scaling function ``1 / n`` everywhere, so
  ``sum(map**2) == sum(coeffs**2)`` (Parseval). A discrete coefficient is ``n`` times the
  continuous coefficient of the piecewise-constant function on the unit square.
* **Layout** (identical to ``pywt.wavedec2(x, "haar", mode="periodization")`` followed by
  ``pywt.coeffs_to_array``): ``X[0, 0]`` is the scaling coefficient; level ``l`` holds
  ``psi^(j)`` at ``X[0:2^l, 2^l:2^(l+1)]``, ``psi^(i)`` at ``X[2^l:2^(l+1), 0:2^l]`` and
  ``psi^(ij)`` at ``X[2^l:2^(l+1), 2^l:2^(l+1)]``, square ``(p, q)`` at offset ``(p, q)``
  inside its band. A flat coefficient index is ``X.ravel()``'s, ``r * n + c``.
"""

from __future__ import annotations

import enum
import functools
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt
import scipy.sparse

__all__ = [
    "CoefficientType",
    "Selection",
    "SparseCoeffs",
    "approximation_error",
    "check_map_side",
    "coefficient_levels",
    "coefficient_squares",
    "coefficient_types",
    "haar2d",
    "haar_matrix",
    "ihaar2d",
    "truncate",
]

FloatArray = npt.NDArray[np.floating[Any]]
Float64Array = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.intp]
Int32Array = npt.NDArray[np.int32]

# Values per block of maps in the transforms and truncation: 2^18 (2 MiB in float64) keeps
# the temporaries in cache, about twice as fast as one pass over a large batch.
_BLOCK_ELEMENTS = 2**18
# haar_matrix builds an (n^2, n^2) dense matrix; above this side it would exceed 128 MiB.
_MAX_MATRIX_SIDE = 64


class CoefficientType(enum.IntEnum):
    """Type of a Haar coefficient, as returned by :func:`coefficient_types`."""

    SCALING = 0
    PSI_J = 1
    PSI_I = 2
    PSI_IJ = 3


class Selection(enum.StrEnum):
    """How :func:`truncate` ranks coefficients (the scaling coefficient is always kept).

    ``MAGNITUDE`` ranks by ``|c|`` (the best L2 approximation of the factor itself);
    ``AREA_WEIGHTED`` ranks by ``|c| * 4^-level``, i.e. by ``|c|`` times the area of the
    wavelet's support, which Ng et al. found better for HDR lighting.
    """

    MAGNITUDE = "magnitude"
    AREA_WEIGHTED = "area_weighted"


# --------------------------------------------------------------------------------------------
# Validation
# --------------------------------------------------------------------------------------------


def check_map_side(n: object, name: str = "n") -> int:
    """Return ``n`` as an int if it is a power of two ``>= 1``, else raise ``ValueError``."""
    if (
        isinstance(n, bool)
        or not isinstance(n, int | np.integer)
        or n < 1
        or (int(n) & (int(n) - 1)) != 0
    ):
        raise ValueError(f"{name}={n!r} but expected a power of two >= 1")
    return int(n)


def _as_float_maps(x: npt.ArrayLike, name: str) -> FloatArray:
    """``x`` as float32 (kept) or float64 (anything else real), shape-checked ``(..., n, n)``."""
    arr = np.asarray(x)
    if arr.dtype.kind not in "biuf":
        raise TypeError(f"{name}.dtype={arr.dtype} but expected a real (float or integer) dtype")
    if arr.dtype != np.float32:
        arr = arr.astype(np.float64, copy=False)
    if arr.ndim < 2 or arr.shape[-1] != arr.shape[-2]:
        raise ValueError(f"{name}.shape={arr.shape} but expected (..., n, n)")
    n = arr.shape[-1]
    if n < 1 or (n & (n - 1)) != 0:
        raise ValueError(
            f"{name}.shape={arr.shape} but expected (..., n, n) with n a power of two >= 1"
        )
    return arr


# --------------------------------------------------------------------------------------------
# The transform
# --------------------------------------------------------------------------------------------


def haar2d(maps: npt.ArrayLike) -> FloatArray:
    """Nonstandard 2D Haar transform (discrete orthonormal) of a batch of square maps.

    Parameters
    ----------
    maps : array_like of shape (..., n, n)
        Maps with ``n`` a power of two (``n = 1`` is the identity). float32 stays float32;
        every other real dtype becomes float64.

    Returns
    -------
    coeffs : ndarray of shape (..., n, n)
        Haar coefficients in the layout of the module docstring (``coeffs[..., 0, 0]`` is the
        scaling coefficient, ``sum(maps) / n``).

    Raises
    ------
    ValueError
        If the last two axes are not square or ``n`` is not a power of two.
    TypeError
        If ``maps`` is not of a real dtype.

    See Also
    --------
    ihaar2d : the inverse.
    haar_matrix : the same transform as an ``(n^2, n^2)`` matrix.

    Notes
    -----
    For ``m = n, n/2, ..., 2``, every 2x2 group of the current ``m x m`` block of averages,
    ``a = x[2i', 2j']``, ``b = x[2i', 2j'+1]``, ``c = x[2i'+1, 2j']``, ``d = x[2i'+1, 2j'+1]``,
    is replaced by ``(a+b+c+d)/2`` (average, to ``[0:m/2, 0:m/2]``), ``(a-b+c-d)/2``
    (``psi^(j)``, to ``[0:m/2, m/2:m]``), ``(a+b-c-d)/2`` (``psi^(i)``, to ``[m/2:m, 0:m/2]``)
    and ``(a-b-c+d)/2`` (``psi^(ij)``, to ``[m/2:m, m/2:m]``). The 4x4 butterfly is symmetric
    and orthogonal, so the transform is orthonormal: ``sum(maps**2) == sum(coeffs**2)``.
    Each level is computed separably (a sum/difference along the first index, then along
    the second) with strided slices over cache-sized blocks of the batch, O(n^2) per map.

    References
    ----------
    .. [1] E. J. Stollnitz, T. D. DeRose, D. H. Salesin, "Wavelets for computer graphics: a
       primer, part 1", IEEE CG&A 15(3), 1995 (the nonstandard decomposition).
    .. [2] R. Ng, R. Ramamoorthi, P. Hanrahan, "Triple product wavelet integrals for
       all-frequency relighting", SIGGRAPH 2004.
    """
    x = _as_float_maps(maps, "maps")
    return _map_blocks(_analysis, x)


def _map_blocks(kernel: Callable[[FloatArray, FloatArray], None], x: FloatArray) -> FloatArray:
    """Apply ``kernel(src, dst)`` to cache-sized blocks of the maps of ``x`` (..., n, n)."""
    n = x.shape[-1]
    flat = x.reshape(-1, n, n)
    out = np.empty_like(flat)
    step = max(1, _BLOCK_ELEMENTS // (n * n))
    for s in range(0, flat.shape[0], step):
        kernel(flat[s : s + step], out[s : s + step])
    return out.reshape(x.shape)


def _analysis(x: FloatArray, out: FloatArray) -> None:
    """Forward transform of the maps ``x`` (b, n, n) into ``out`` (b, n, n)."""
    n = x.shape[-1]
    cur = x
    m = n
    while m >= 2:
        h = m // 2
        # Along the first index: rows 2i' and 2i'+1 (a, b | c, d), pre-scaled by 1/2.
        s = cur[..., 0::2, :] + cur[..., 1::2, :]  # even columns a + c, odd b + d
        t = cur[..., 0::2, :] - cur[..., 1::2, :]  # even columns a - c, odd b - d
        s *= 0.5
        t *= 0.5
        np.subtract(s[..., 0::2], s[..., 1::2], out=out[..., :h, h:m])  # psi^(j)
        np.add(t[..., 0::2], t[..., 1::2], out=out[..., h:m, :h])  # psi^(i)
        np.subtract(t[..., 0::2], t[..., 1::2], out=out[..., h:m, h:m])  # psi^(ij)
        cur = s[..., 0::2] + s[..., 1::2]
        m = h
    out[..., 0:1, 0:1] = cur


def ihaar2d(coeffs: npt.ArrayLike) -> FloatArray:
    """Inverse of :func:`haar2d`: maps from nonstandard Haar coefficients.

    Parameters
    ----------
    coeffs : array_like of shape (..., n, n)
        Coefficients in the layout of the module docstring, ``n`` a power of two. float32
        stays float32; every other real dtype becomes float64.

    Returns
    -------
    maps : ndarray of shape (..., n, n)

    Raises
    ------
    ValueError
        If the last two axes are not square or ``n`` is not a power of two.
    TypeError
        If ``coeffs`` is not of a real dtype.

    Notes
    -----
    The butterflies of :func:`haar2d` run in reverse order (coarse to fine) with the same
    ``+-1/2`` weights, because the 4x4 butterfly matrix is its own inverse:
    ``a = (avg + dj + di + dij)/2``, ``b = (avg - dj + di - dij)/2``,
    ``c = (avg + dj - di - dij)/2``, ``d = (avg - dj - di + dij)/2``. Exact up to rounding.

    References
    ----------
    .. [1] E. J. Stollnitz, T. D. DeRose, D. H. Salesin, "Wavelets for computer graphics: a
       primer, part 1", IEEE CG&A 15(3), 1995.
    """
    x = _as_float_maps(coeffs, "coeffs")
    return _map_blocks(_synthesis, x)


def _synthesis(x: FloatArray, out: FloatArray) -> None:
    """Inverse transform of the coefficients ``x`` (b, n, n) into ``out`` (b, n, n)."""
    n = x.shape[-1]
    cur = x[..., 0:1, 0:1]
    h = 1
    while h < n:
        cur = _synthesis_step(cur, x, h)
        h *= 2
    out[...] = cur


def _synthesis_step(cur: FloatArray, coeffs: FloatArray, h: int) -> FloatArray:
    """One inverse butterfly: the (..., 2h, 2h) averages from the (..., h, h) ones.

    ``cur`` holds the level-``log2(h)`` averages (the scaling coefficients of the ``h x h``
    squares); the details are read from ``coeffs``' level ``log2(h)`` bands.
    """
    m = 2 * h
    dj = coeffs[..., :h, h:m]
    di = coeffs[..., h:m, :h]
    dij = coeffs[..., h:m, h:m]
    u = cur + dj  # a + c (even columns of the row sums)
    v = cur - dj  # b + d
    w = di + dij  # a - c
    z = di - dij  # b - d
    shape = np.broadcast_shapes(cur.shape[:-2], coeffs.shape[:-2])
    nxt = np.empty((*shape, m, m), dtype=np.result_type(cur, coeffs))
    np.add(u, w, out=nxt[..., 0::2, 0::2])
    np.subtract(u, w, out=nxt[..., 1::2, 0::2])
    np.add(v, z, out=nxt[..., 0::2, 1::2])
    np.subtract(v, z, out=nxt[..., 1::2, 1::2])
    nxt *= 0.5
    return nxt


# --------------------------------------------------------------------------------------------
# Layout helpers
# --------------------------------------------------------------------------------------------


@functools.lru_cache(maxsize=16)
def _layout(n: int) -> tuple[IntArray, IntArray, IntArray, IntArray]:
    """Cached (level, type, p, q) arrays of shape (n, n); read-only."""
    r, c = np.meshgrid(np.arange(n), np.arange(n), indexing="ij")
    big = np.maximum(r, c)
    nz = big > 0
    # floor(log2(big)) exactly: frexp gives big = mantissa * 2^e with mantissa in [0.5, 1).
    level = np.where(nz, np.frexp(big.astype(np.float64))[1] - 1, -1).astype(np.intp)
    size = np.left_shift(1, np.maximum(level, 0))
    row_hi = r >= size
    col_hi = c >= size
    ctype = np.where(
        ~nz,
        CoefficientType.SCALING,
        np.where(
            row_hi & col_hi,
            CoefficientType.PSI_IJ,
            np.where(row_hi, CoefficientType.PSI_I, CoefficientType.PSI_J),
        ),
    ).astype(np.intp)
    p = np.where(nz, r % size, 0).astype(np.intp)
    q = np.where(nz, c % size, 0).astype(np.intp)
    for a in (level, ctype, p, q):
        a.setflags(write=False)
    return level, ctype, p, q


def coefficient_levels(n: int) -> IntArray:
    """Level of every coefficient position of an ``n x n`` coefficient array.

    Parameters
    ----------
    n : int
        Map side, a power of two.

    Returns
    -------
    level : ndarray of shape (n, n), dtype intp
        ``l`` in ``0 .. log2(n) - 1`` for wavelets (0 the coarsest), -1 for the scaling
        coefficient at ``[0, 0]``.

    Raises
    ------
    ValueError
        If ``n`` is not a power of two.

    Notes
    -----
    Position ``(r, c)`` with ``max(r, c) >= 1`` is of level ``floor(log2(max(r, c)))``.
    """
    return _layout(check_map_side(n))[0].copy()


def coefficient_types(n: int) -> IntArray:
    """Type of every coefficient position: 0 scaling, 1 ``psi^(j)``, 2 ``psi^(i)``, 3 ``psi^(ij)``.

    Parameters
    ----------
    n : int
        Map side, a power of two.

    Returns
    -------
    ctype : ndarray of shape (n, n), dtype intp
        Values of :class:`CoefficientType`.

    Raises
    ------
    ValueError
        If ``n`` is not a power of two.

    Notes
    -----
    At level ``l`` (band size ``h = 2^l``): ``r < h <= c`` is ``psi^(j)``, ``c < h <= r`` is
    ``psi^(i)`` and ``r, c >= h`` is ``psi^(ij)``.
    """
    return _layout(check_map_side(n))[1].copy()


def coefficient_squares(n: int) -> tuple[IntArray, IntArray]:
    """Dyadic square ``(p, q)`` of every coefficient position.

    Parameters
    ----------
    n : int
        Map side, a power of two.

    Returns
    -------
    p, q : ndarray of shape (n, n), dtype intp
        Square indices in ``[0, 2^level)``: the support of the basis function is rows
        ``[p n / 2^l, (p + 1) n / 2^l)`` and columns ``[q n / 2^l, (q + 1) n / 2^l)``. The
        scaling coefficient gets ``(0, 0)`` (its support is the whole map).

    Raises
    ------
    ValueError
        If ``n`` is not a power of two.

    Notes
    -----
    ``(p, q) = (r mod 2^l, c mod 2^l)``: the offset of ``(r, c)`` inside its band.
    """
    _, _, p, q = _layout(check_map_side(n))
    return p.copy(), q.copy()


def haar_matrix(n: int) -> Float64Array:
    """The orthonormal transform as a dense matrix ``H`` with ``coeffs.ravel() = H @ map.ravel()``.

    For tests and small ``n`` only (its size is ``n^4`` floats).

    Parameters
    ----------
    n : int
        Map side, a power of two, at most 64.

    Returns
    -------
    H : ndarray of shape (n * n, n * n), dtype float64
        Orthogonal: ``H @ H.T == I``. Row ``k`` is basis function ``k`` (flat coefficient
        index) sampled on the pixels in the ``map.ravel()`` order.

    Raises
    ------
    ValueError
        If ``n`` is not a power of two or is larger than 64.

    Notes
    -----
    Built by transforming the ``n^2`` unit maps with :func:`haar2d`: column ``k`` of ``H``
    is the transform of the map that is 1 at flat pixel ``k``.
    """
    n = check_map_side(n)
    if n > _MAX_MATRIX_SIDE:
        raise ValueError(
            f"n={n} but expected n <= {_MAX_MATRIX_SIDE} (haar_matrix is dense, n^4 floats)"
        )
    eye = np.eye(n * n, dtype=np.float64).reshape(n * n, n, n)
    return np.ascontiguousarray(haar2d(eye).reshape(n * n, n * n).T)


# --------------------------------------------------------------------------------------------
# Non-linear approximation
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True, kw_only=True)
class SparseCoeffs:
    """A batch of ``m`` coefficient arrays with ``k`` coefficients kept per row.

    Attributes
    ----------
    n : int
        Map side (a power of two); flat indices run over ``n * n``.
    indices : ndarray of shape (m, k), dtype int32
        Flat coefficient indices (``r * n + c`` of the ``(n, n)`` layout), strictly
        increasing along each row.
    values : ndarray of shape (m, k), dtype float32 or float64
        The kept coefficients, ``values[r, t]`` at ``indices[r, t]``.

    Raises
    ------
    ValueError
        On construction, if ``n`` is not a power of two, the shapes disagree, an index is
        out of range or a row's indices are not strictly increasing.
    TypeError
        On construction, if ``indices`` is not of an integer or ``values`` of a float dtype.
    """

    n: int
    indices: Int32Array
    values: FloatArray

    def __post_init__(self) -> None:
        n = check_map_side(self.n, "n")
        idx = np.asarray(self.indices)
        val = np.asarray(self.values)
        if idx.ndim != 2:
            raise ValueError(f"indices.shape={idx.shape} but expected (m, k)")
        if val.shape != idx.shape:
            raise ValueError(f"values.shape={val.shape} but expected indices.shape={idx.shape}")
        if idx.dtype.kind not in "iu":
            raise TypeError(f"indices.dtype={idx.dtype} but expected an integer dtype")
        if val.dtype.kind != "f":
            raise TypeError(f"values.dtype={val.dtype} but expected float32 or float64")
        if idx.size and (idx.min() < 0 or idx.max() >= n * n):
            raise ValueError(
                f"indices span [{idx.min()}, {idx.max()}] but expected [0, {n * n}) for n={n}"
            )
        if idx.shape[1] > 1 and np.any(np.diff(idx, axis=1) <= 0):
            raise ValueError("indices are not strictly increasing along each row")
        object.__setattr__(self, "n", n)
        object.__setattr__(self, "indices", idx.astype(np.int32, copy=False))
        if val.dtype not in (np.float32, np.float64):
            val = val.astype(np.float64)
        object.__setattr__(self, "values", val)

    @property
    def m(self) -> int:
        """Number of rows."""
        return int(self.indices.shape[0])

    @property
    def k(self) -> int:
        """Number of coefficients kept per row."""
        return int(self.indices.shape[1])

    def dense(self) -> FloatArray:
        """The coefficients as a dense array of shape (m, n, n), zeros where dropped."""
        out = np.zeros((self.m, self.n * self.n), dtype=self.values.dtype)
        np.put_along_axis(out, self.indices.astype(np.intp), self.values, axis=1)
        return out.reshape(self.m, self.n, self.n)

    def to_csr(self) -> scipy.sparse.csr_matrix:
        """The coefficients as a ``scipy.sparse.csr_matrix`` of shape (m, n * n).

        Explicit zeros among the kept values are stored as such (the pattern is exactly
        ``indices``).
        """
        m, k = self.indices.shape
        indptr = np.arange(0, m * k + 1, k, dtype=np.int64 if m * k >= 2**31 else np.int32)
        return scipy.sparse.csr_matrix(
            (self.values.ravel(), self.indices.ravel(), indptr), shape=(m, self.n * self.n)
        )


def _check_truncation(
    coeffs: npt.ArrayLike, k: object, selection: object
) -> tuple[FloatArray, int, Selection]:
    """Validated ``(coeffs (m, n, n), k, selection)`` for truncate / approximation_error."""
    x = _as_float_maps(coeffs, "coeffs")
    if x.ndim != 3:
        raise ValueError(f"coeffs.shape={x.shape} but expected (m, n, n)")
    n = x.shape[-1]
    if isinstance(k, bool) or not isinstance(k, int | np.integer) or not 1 <= k <= n * n:
        raise ValueError(f"k={k!r} but expected an integer in [1, n * n = {n * n}]")
    if not (isinstance(selection, str) and selection in Selection._value2member_map_):
        allowed = ", ".join(repr(s.value) for s in Selection)
        raise ValueError(f"selection={selection!r} but expected one of {allowed}")
    if not np.all(np.isfinite(x)):
        bad = int(np.count_nonzero(~np.isfinite(x)))
        raise ValueError(f"coeffs holds {bad} non-finite value(s) but expected finite values")
    return x, int(k), Selection(selection)


def _kept_indices(x: FloatArray, k: int, selection: Selection) -> IntArray:
    """Flat indices (m, k), sorted ascending, of the k coefficients kept per row."""
    m, n, _ = x.shape
    nn = n * n
    if k == nn:
        return np.broadcast_to(np.arange(nn), (m, nn)).copy()
    weight = np.ones(nn)
    if selection is Selection.AREA_WEIGHTED:
        weight = np.ldexp(1.0, -2 * np.maximum(_layout(n)[0].ravel(), 0))
    out = np.empty((m, k), dtype=np.intp)
    step = max(1, _BLOCK_ELEMENTS // nn)
    for s in range(0, m, step):
        score = np.abs(x[s : s + step].reshape(-1, nn)) * weight
        score[:, 0] = np.inf  # the scaling coefficient is always kept
        # The k largest scores (argpartition of the negated scores), then ascending indices.
        part = np.argpartition(-score, k - 1, axis=1)[:, :k]
        out[s : s + step] = np.sort(part, axis=1)
    return out


def truncate(
    coeffs: npt.ArrayLike, k: int, selection: Selection | str = Selection.MAGNITUDE
) -> SparseCoeffs:
    """Non-linear approximation: keep the ``k`` highest-ranked coefficients of each map.

    Parameters
    ----------
    coeffs : array_like of shape (m, n, n)
        Haar coefficients (:func:`haar2d`) of ``m`` maps. float32 stays float32; other real
        dtypes become float64. Must be finite.
    k : int
        Coefficients kept per map, ``1 <= k <= n * n``.
    selection : Selection or str, optional
        ``"magnitude"`` (default) or ``"area_weighted"``, see :class:`Selection`.

    Returns
    -------
    SparseCoeffs
        ``indices`` of shape (m, k), int32, ascending per row (so index 0, the scaling
        coefficient, comes first), and the matching ``values`` of the input dtype.

    Raises
    ------
    ValueError
        If ``coeffs`` is not (m, n, n) with ``n`` a power of two, is not finite, if ``k`` is
        out of range or ``selection`` is not one of the allowed values.

    Notes
    -----
    The scaling coefficient is always kept (it carries the mean, which every integral
    needs); the other ``k - 1`` are the largest by ``|c|`` (``MAGNITUDE``) or by
    ``|c| 4^-l`` for a coefficient of level ``l`` (``AREA_WEIGHTED``, proportional to
    ``|c|`` times the area of its support). Ties are broken arbitrarily but
    deterministically. Since the basis is orthonormal, the L2 error of the approximation is
    the norm of the dropped coefficients (:func:`approximation_error`).

    References
    ----------
    .. [1] R. Ng, R. Ramamoorthi, P. Hanrahan, "All-frequency shadows using non-linear
       wavelet lighting approximation", SIGGRAPH 2003 (area-weighted selection).
    """
    x, k, sel = _check_truncation(coeffs, k, selection)
    n = x.shape[-1]
    idx = _kept_indices(x, k, sel)
    vals = np.take_along_axis(x.reshape(x.shape[0], n * n), idx, axis=1)
    return SparseCoeffs(n=n, indices=idx.astype(np.int32), values=vals)


def approximation_error(
    coeffs: npt.ArrayLike, k: int, selection: Selection | str = Selection.MAGNITUDE
) -> Float64Array:
    """Relative L2 error of :func:`truncate` for each map, from the dropped coefficients.

    Parameters
    ----------
    coeffs : array_like of shape (m, n, n)
        Haar coefficients of ``m`` maps, finite.
    k : int
        Coefficients kept per map, ``1 <= k <= n * n``.
    selection : Selection or str, optional
        As for :func:`truncate`.

    Returns
    -------
    error : ndarray of shape (m,), dtype float64
        ``||map - map_k||_2 / ||map||_2`` in ``[0, 1]``; 0 for an all-zero map.

    Raises
    ------
    ValueError
        As for :func:`truncate`.

    Notes
    -----
    By Parseval (the transform is orthonormal), ``||map - map_k||_2^2`` is the sum of the
    squares of the dropped coefficients and ``||map||_2^2`` the sum of all squares, so no
    inverse transform is needed. Accumulated in float64.
    """
    x, k, sel = _check_truncation(coeffs, k, selection)
    n = x.shape[-1]
    m, nn = x.shape[0], n * n
    idx = _kept_indices(x, k, sel)
    total = np.empty(m)
    dropped = np.empty(m)
    step = max(1, _BLOCK_ELEMENTS // nn)
    for s in range(0, m, step):
        sq = np.square(x[s : s + step].reshape(-1, nn), dtype=np.float64)
        total[s : s + step] = sq.sum(axis=1)
        # Sum the dropped squares directly (not total - kept, which cancels when the error
        # is tiny).
        np.put_along_axis(sq, idx[s : s + step], 0.0, axis=1)
        dropped[s : s + step] = sq.sum(axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        err = np.sqrt(dropped / total)
    return np.where(total > 0, err, 0.0)
