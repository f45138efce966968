"""The inverse renderer's lighting step: one photo's lighting from its samples, one channel.

Pure numpy/scipy kernels, no I/O (ALGORITHMS.md sections 5.3-5.5, 7.1-7.3 and 8.4). For one
photo ``i`` and one colour channel the unknown is the texel-mean lighting ``L`` on the
``n x n`` full-sphere octahedral map of :mod:`relight.sphere` (world frame, layout ``m[j, i]``,
flat index ``j * n + i``), and with reflectance fixed the model is linear,
``I_p ~ a_p . L``, one pixel-domain row ``a_p`` of length ``n^2`` per sample ``p``. The step
minimises

    E(L) = sum_p kappa_p omega_p (I_p - a_p . L)^2 + lambda L^T Q L   subject to L >= 0,

with ``kappa`` the samples' confidences, ``omega`` the IRLS weights of a robust data term
(restarted from 1 at every call), ``Q`` the graph Laplacian of the texel grid with the
octahedral border wrap and ``lambda = smoothness * max_k H_kk`` relative to the data Gram
``H = A^T diag(kappa omega) A``.

* **Rows** are accepted as a dense ``(m, n^2)`` array (float32 or float64), a scipy.sparse
  matrix or array in the pixel domain, or a stream of dense row chunks (an iterable of
  ``(m_c, n^2)`` arrays, or a callable returning one), so that 1e5-1e6 rows never need to be in
  memory at once. Haar-domain rows must be taken back to the pixel domain first
  (``relight.haar``): positivity is a simple bound only on pixel unknowns (ALGORITHMS.md 5.5).
* **Numerics.** The Gram is accumulated in float64 by streaming chunks (``C.T @ C`` on the
  scaled chunk, which numpy hands to BLAS SYRK; with ``gram_precision="float32"`` each
  chunk's product is made in float32 and the last pass's map is then checked against the
  exact float64 objective, see :class:`LightingOptions`); the non-negative QP is solved
  exactly in Gram form by an active-set method (block principal pivoting) with Cholesky
  factors of the free block, Jacobi scaling and warm starts. Every solve is checked against
  the KKT conditions and fails loudly (ALGORITHMS.md 8.4).
"""

from __future__ import annotations

import enum
import math
import time
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from typing import Any, TypeAlias

import numpy as np
import numpy.typing as npt
import scipy.linalg
import scipy.sparse as sp

from relight import sphere
from relight.haar import haar2d, ihaar2d

__all__ = [
    "IRLS",
    "GramStats",
    "LaplacianKind",
    "LightingOptions",
    "LightingResult",
    "QPResult",
    "ReweightedSmoothness",
    "edge_weights",
    "gram",
    "irls_weights",
    "kkt_residual",
    "laplacian",
    "robust_loss",
    "solve_lighting",
    "solve_nonneg_qp",
]

FloatArray = npt.NDArray[np.floating[Any]]
Float64Array = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.intp]
BoolArray = npt.NDArray[np.bool_]

#: Rows of the linear system: dense, sparse, or a (re-)iterable stream of dense chunks.
Rows: TypeAlias = (
    "npt.ArrayLike | sp.spmatrix | sp.sparray | Iterable[npt.ArrayLike]"
    " | Callable[[], Iterable[npt.ArrayLike]]"
)

# Block principal pivoting: full exchanges allowed without a drop in the number of
# infeasible variables before the single-exchange backup rule (Kim & Park 2011 use 3), and
# iterative-refinement steps when the signs are right but the solve is not accurate enough.
_BACKUP_TRIES = 3
_REFINEMENTS = 2
# Largest relative asymmetry max|H - H^T| / max|H| accepted by solve_nonneg_qp.
_SYMMETRY_TOL = 1e-10
# The 1.4826 * MAD scale estimate and Huber's 95 %-efficiency constant (ALGORITHMS.md 5.3).
_MAD_TO_SIGMA = 1.4826
# Smoothness selection (LightingOptions.smoothness_grid): the hold-out rows are a fixed random
# subset (seeded, so a call is reproducible); with fewer hold-out or training rows than this the
# fixed smoothness is used.
_HOLDOUT_SEED = 20090620
_MIN_HOLDOUT_ROWS = 32
# Mixed precision (LightingOptions.gram_precision="float32"): the largest KKT residual of the
# last pass's map against the exact float64 objective before that pass is solved again with a
# float64 Gram. Measured 4e-8 to 4.3e-7 on the 100K benchmark's rows at smoothness 1e-3.
_MIXED_KKT_TOL = 1e-5
# Rows per float32 product, each summed into float64: 1024 rather than 4096 rows halves to
# quarters the maps' distance from float64 (7e-4 -> 3.7e-4, 2.8e-4 -> 7e-5 on the 100K
# benchmark's rows) for about 10 % more time per product.
_SINGLE_ROWS = 1024


class LaplacianKind(enum.StrEnum):
    """Smoothness prior of :func:`laplacian`.

    ``MEMBRANE`` is the graph Laplacian ``Delta = D^T W D`` (first-order smoothing,
    ``L^T Delta L = sum over edges w_e (L_a - L_b)^2``); ``BENDING`` is ``Delta^T Delta``
    (second-order, ``||Delta L||^2``).
    """

    MEMBRANE = "membrane"
    BENDING = "bending"


class IRLS(enum.StrEnum):
    """Robust reweighting of the data term in :func:`solve_lighting` (ALGORITHMS.md 5.3).

    ``L1`` is smoothed L1, ``omega = 1 / sqrt(r^2 + eps^2)``; ``HUBER`` is Huber's weight
    ``omega = min(1, delta / |r|)``; ``NONE`` is plain weighted least squares (one solve).
    """

    L1 = "l1"
    HUBER = "huber"
    NONE = "none"


class ReweightedSmoothness(enum.StrEnum):
    """How the Laplacian weight is set in the reweighted IRLS passes (:class:`LightingOptions`)."""

    FIRST_PASS = "first_pass"
    EACH_PASS = "each_pass"


class GramPrecision(enum.StrEnum):
    """Arithmetic of the data Gram's products in :func:`solve_lighting` (LightingOptions)."""

    FLOAT64 = "float64"
    FLOAT32 = "float32"


def _enum_value(enum_type: type[enum.StrEnum], value: Any, name: str) -> Any:
    try:
        return enum_type(value)
    except ValueError:
        allowed = ", ".join(repr(v.value) for v in enum_type)
        raise ValueError(f"{name}={value!r} but expected one of {allowed}") from None


def _check_map_side(n: object) -> int:
    if isinstance(n, bool) or not isinstance(n, int | np.integer) or n <= 0 or n % 2 != 0:
        raise ValueError(f"n={n!r} but expected a positive even integer (a power of two)")
    return int(n)


# --------------------------------------------------------------------------------------------
# Smoothness prior
# --------------------------------------------------------------------------------------------


def _texel_edges(n: int) -> tuple[IntArray, IntArray]:
    """Flat texel indices ``(a, b)``, ``a < b``, of every texel side shared by two texels.

    Each of the ``4 n^2`` (texel, direction) slots names one side; the border wrap glues the
    sides in pairs, so every side is seen once from each of its two texels and is kept from the
    texel with the smaller index: ``2 n^2`` edges.
    """
    i, j = np.meshgrid(np.arange(n), np.arange(n), indexing="xy")
    flat = (j * n + i).ravel()
    tails = []
    for di, dj in ((1, 0), (-1, 0), (0, 1), (0, -1)):
        ii, jj = sphere.oct_wrap_index(i + di, j + dj, n)
        tails.append((jj * n + ii).ravel())
    a = np.tile(flat, 4)
    b = np.concatenate(tails)
    keep = a < b  # a == b (a side glued to its own texel) never happens for even n
    return a[keep].astype(np.intp), b[keep].astype(np.intp)


def _membrane_edges(n: int, angle_weighted: bool) -> tuple[IntArray, IntArray, Float64Array]:
    """The membrane Laplacian's edges ``(a, b)`` (:func:`_texel_edges`) and their weights."""
    a, b = _texel_edges(n)
    if angle_weighted:
        dirs = sphere.oct_texel_directions(n).reshape(-1, 3)
        chord = np.linalg.norm(dirs[a] - dirs[b], axis=1)
        theta = 2.0 * np.arcsin(np.clip(0.5 * chord, 0.0, 1.0))
        weights = 1.0 / theta**2
        weights /= weights.mean()
    else:
        weights = np.ones(a.size)
    return a, b, np.asarray(weights, dtype=np.float64)


def _weighted_membrane(a: IntArray, b: IntArray, w: Float64Array, n_var: int) -> sp.csr_matrix:
    """``D^T diag(w) D`` for the difference operator ``D`` with one row ``e_a - e_b`` per edge."""
    n_edges = a.size
    edge = np.arange(n_edges)
    d = sp.csr_matrix(
        (
            np.concatenate([np.ones(n_edges), -np.ones(n_edges)]),
            (np.concatenate([edge, edge]), np.concatenate([a, b])),
        ),
        shape=(n_edges, n_var),
    )
    delta = sp.csr_matrix(d.T @ sp.diags_array(w) @ d)
    delta.sum_duplicates()
    delta.eliminate_zeros()
    delta.sort_indices()
    return delta


def edge_weights(x: npt.ArrayLike, n: int, huber: float) -> Float64Array:
    """Huber weights of the membrane prior's edges for the map ``x`` (edge-preserving prior).

    Parameters
    ----------
    x : array_like of shape (n, n) or (n^2,)
        A non-negative texel map (flat index ``j * n + i``).
    n : int
        Map side, a positive even integer.
    huber : float
        ``c > 0``: the Huber threshold is ``delta = c * mean(x)``.

    Returns
    -------
    w : ndarray of shape (2 n^2,), dtype float64
        ``min(1, delta / |x_a - x_b|)`` per edge of :func:`laplacian` (in its edge order); all
        1 where ``x`` is 0 everywhere.

    Raises
    ------
    ValueError
        If ``x`` is not of ``n^2`` texels or ``huber`` is not a finite number > 0.

    Notes
    -----
    With these weights, ``lambda/2 x'^T (D^T diag(w) D) x'`` majorises ``lambda * sum_e
    h_delta(x'_a - x'_b)`` (``h_delta`` Huber's function: ``d^2 / 2`` up to ``delta``, linear
    beyond) up to a constant, touching it at ``x' = x``: an IRLS pass with them descends the
    Huber-smoothed objective. A small bright source (a sun, a lamp: one texel with half of the
    map's power) then costs its prior in proportion to its contrast instead of its square, so
    the prior no longer spreads it over its neighbours.
    """
    n_ = _check_map_side(n)
    v = np.asarray(x, dtype=np.float64).reshape(-1)
    if v.size != n_ * n_:
        raise ValueError(f"x has {v.size} texels but expected n^2 = {n_ * n_}")
    if isinstance(huber, bool) or not (math.isfinite(huber) and huber > 0):
        raise ValueError(f"huber={huber!r} but expected a finite number > 0")
    a, b = _texel_edges(n_)
    return _huber_edge_weights(v, a, b, huber)


def _huber_edge_weights(v: Float64Array, a: IntArray, b: IntArray, huber: float) -> Float64Array:
    """``min(1, delta / |v_a - v_b|)`` per edge, ``delta = huber * mean(max(v, 0))``."""
    delta = huber * float(np.mean(np.maximum(v, 0.0)))
    diff = np.abs(v[a] - v[b])
    w = np.ones(a.size)
    if delta > 0:
        big = diff > delta
        w[big] = delta / diff[big]
    return w


def laplacian(
    n: int, *, kind: LaplacianKind | str = LaplacianKind.MEMBRANE, angle_weighted: bool = False
) -> sp.csr_matrix:
    """Graph Laplacian of the 4-neighbour texel grid of the full-sphere octahedral map.

    Parameters
    ----------
    n : int
        Map side, a positive even integer (a power of two in practice).
    kind : {"membrane", "bending"}, default "membrane"
        ``"membrane"`` returns ``Delta = D^T W D``; ``"bending"`` returns ``Delta^T Delta``.
    angle_weighted : bool, default False
        Weight each edge by ``1 / theta_e^2``, ``theta_e`` the angle between the two texel
        centres, normalised so that the mean edge weight is 1 (so that the unweighted and the
        weighted prior have the same overall scale). Otherwise every edge weighs 1.

    Returns
    -------
    Q : scipy.sparse.csr_matrix of shape (n^2, n^2), dtype float64
        Symmetric positive semi-definite, indexed by the flat texel index ``j * n + i``. Its
        null space is exactly the constant maps (the glued grid is connected). Unweighted, the
        membrane Laplacian has 4 on the diagonal of every texel, border texels included.

    Raises
    ------
    ValueError
        If ``n`` is not a positive even integer or ``kind`` is not one of the allowed values.

    Notes
    -----
    ``D`` has one row ``e_a - e_b`` per *texel side* shared by texels ``a`` and ``b``, so
    ``L^T Delta L = sum_e w_e (L_a - L_b)^2``. Neighbours across the square's border are found
    with :func:`relight.sphere.oct_wrap_index` (the border is glued to itself, ALGORITHMS.md
    1.2). Every texel has four sides, each glued to exactly one other side, so there are
    exactly ``2 n^2`` edges and every texel has degree 4 counting the wrap. Two consequences of
    the gluing, both handled deliberately:

    * **Duplicate pairs.** At the four edge midpoints (the directions +-X, +-Y, cone points of
      the map) the two texels ``(n-1, n/2-1)`` and ``(n-1, n/2)`` (and their rotations) share
      two sides on the sphere: the interior one and the glued border one. Both edges are kept,
      so their off-diagonal entry is ``-2`` (``-w_1 - w_2`` weighted): the Dirichlet energy
      counts both shared boundaries. For ``n = 2`` every pair of neighbours is such a pair.
    * **Self pairs.** A border side is glued to the mirrored side ``(n-1, n-1-j)``, which is a
      different texel for even ``n``; a side glued to its own texel (a zero row of ``D``)
      cannot occur, and is dropped if it did.

    The four corner texels surround the south pole -Z and are joined in a 4-cycle by the wrap.

    References
    ----------
    .. [1] T. Haber, C. Fuchs, P. Bekaert, H.-P. Seidel, M. Goesele, H. P. A. Lensch,
       "Relighting objects from image collections", CVPR 2009 (Laplacian smoothness prior).
    .. [2] E. Praun, H. Hoppe, "Spherical parametrization and remeshing", SIGGRAPH 2003 (the
       border wrap of the octahedral map).
    """
    n_ = _check_map_side(n)
    kind_ = _enum_value(LaplacianKind, kind, "kind")
    a, b, weights = _membrane_edges(n_, angle_weighted)
    delta = _weighted_membrane(a, b, weights, n_ * n_)
    if kind_ is LaplacianKind.BENDING:
        delta = sp.csr_matrix(delta.T @ delta)
        delta.sum_duplicates()
        delta.eliminate_zeros()
        delta.sort_indices()
    return delta


# --------------------------------------------------------------------------------------------
# Streaming rows and the Gram
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True, kw_only=True)
class _RowSource:
    """Normalised access to the rows: ``chunks()`` yields dense (k, n_cols) blocks in order."""

    chunks: Callable[[], Iterator[FloatArray]]
    n_rows: int | None
    n_cols: int | None
    reiterable: bool


def _as_real_block(block: Any, name: str) -> FloatArray:
    arr = np.asarray(block)
    if arr.dtype not in (np.float32, np.float64):
        if not (np.issubdtype(arr.dtype, np.integer) or np.issubdtype(arr.dtype, np.floating)):
            raise ValueError(f"{name}.dtype={arr.dtype} but expected a real (float) dtype")
        arr = arr.astype(np.float64)
    return arr


def _row_source(rows: Any, chunk: int) -> _RowSource:
    """Wrap dense, sparse or streamed rows (see :func:`gram`) as chunked dense blocks."""
    if sp.issparse(rows):
        csr = sp.csr_matrix(rows)
        if csr.ndim != 2:
            raise ValueError(f"rows.shape={csr.shape} but expected (m, n^2)")
        m_sp = csr.shape[0]

        def sparse_chunks() -> Iterator[FloatArray]:
            for s in range(0, m_sp, chunk):
                yield _as_real_block(csr[s : s + chunk].toarray(), "rows")

        return _RowSource(chunks=sparse_chunks, n_rows=m_sp, n_cols=csr.shape[1], reiterable=True)
    nested_numbers = isinstance(rows, list | tuple) and len(rows) > 0 and np.ndim(rows[0]) < 2
    if (
        isinstance(rows, np.ndarray)
        or nested_numbers
        or not (callable(rows) or isinstance(rows, Iterable))
    ):
        dense = _as_real_block(rows, "rows")
        if dense.ndim != 2:
            raise ValueError(f"rows.shape={dense.shape} but expected (m, n^2)")
        m_d = dense.shape[0]

        def dense_chunks() -> Iterator[FloatArray]:
            for s in range(0, m_d, chunk):
                yield dense[s : s + chunk]

        return _RowSource(chunks=dense_chunks, n_rows=m_d, n_cols=dense.shape[1], reiterable=True)

    if callable(rows):
        factory: Callable[[], Iterable[Any]] = rows
        reiterable = True
    else:
        iterable: Iterable[Any] = rows
        reiterable = iter(iterable) is not iterable

        def factory() -> Iterable[Any]:
            return iterable

    def stream_chunks() -> Iterator[FloatArray]:
        for block in factory():
            arr = _as_real_block(block, "row chunk")
            if arr.ndim != 2:
                raise ValueError(f"row chunk of shape {arr.shape} but expected (m_c, n^2)")
            for s in range(0, arr.shape[0], chunk):
                yield arr[s : s + chunk]

    return _RowSource(chunks=stream_chunks, n_rows=None, n_cols=None, reiterable=reiterable)


def _as_vector(values: npt.ArrayLike, name: str, m: int | None = None) -> Float64Array:
    arr = np.asarray(values)
    if not (np.issubdtype(arr.dtype, np.floating) or np.issubdtype(arr.dtype, np.integer)):
        raise ValueError(f"{name}.dtype={arr.dtype} but expected a real dtype")
    arr = arr.astype(np.float64, copy=False)
    if arr.ndim != 1 or (m is not None and arr.shape[0] != m):
        expected = "(m,)" if m is None else f"({m},)"
        raise ValueError(f"{name}.shape={arr.shape} but expected {expected}")
    return arr


def _check_weights(weights: Float64Array, name: str) -> None:
    bad = int(np.count_nonzero(~np.isfinite(weights)))
    if bad:
        raise ValueError(f"{name} holds {bad} NaN/Inf value(s) but expected finite values")
    neg = int(np.count_nonzero(weights < 0))
    if neg:
        raise ValueError(f"{name} holds {neg} negative value(s) but expected values >= 0")


@dataclass(frozen=True, kw_only=True)
class GramStats:
    """Summary of one Gram assembly by :func:`gram`.

    Attributes
    ----------
    n_rows : int
        Rows used (weight > 0).
    n_rows_total : int
        Rows read, zero-weight rows included.
    max_diag, min_diag : float
        Largest and smallest diagonal entry of ``H``.
    n_unobserved : int
        Unknowns whose column no used row touches (``H_kk == 0``): directions that only the
        regulariser can fill (ALGORITHMS.md 8.1).
    weighted_sum_sq : float
        ``y^T W y``, so that the weighted residual is ``y^T W y - 2 g^T x + x^T H x``.
    seconds : float
        Wall time of the assembly.
    """

    n_rows: int
    n_rows_total: int
    max_diag: float
    min_diag: float
    n_unobserved: int
    weighted_sum_sq: float
    seconds: float


def gram(
    rows: Rows,
    targets: npt.ArrayLike,
    weights: npt.ArrayLike | None = None,
    chunk: int = 4096,
) -> tuple[Float64Array, Float64Array, GramStats]:
    """Weighted normal equations ``H = A^T W A`` and ``g = A^T W y``, streamed in float64.

    Parameters
    ----------
    rows : ndarray of shape (m, N), scipy.sparse matrix of shape (m, N), or iterable of ndarray
        The design matrix ``A``: a dense array (float32 is fine, it is never copied whole), a
        sparse matrix or array, or an iterable (or a zero-argument callable returning one) of
        dense chunks of shape ``(m_c, N)`` that together hold the ``m`` rows in order. A
        one-shot iterator is fine here; it is read once.
    targets : array_like of shape (m,)
        The right-hand side ``y``.
    weights : array_like of shape (m,), optional
        Non-negative row weights ``w`` (``W = diag(w)``); all ones if omitted. Rows of zero
        weight are skipped: they cost nothing and their values (NaN included) are never used.
    chunk : int, default 4096
        Rows per block; memory is about ``chunk * N * 8`` bytes plus ``H``.

    Returns
    -------
    H : ndarray of shape (N, N), dtype float64
        ``A^T diag(w) A``, symmetric positive semi-definite.
    g : ndarray of shape (N,), dtype float64
        ``A^T diag(w) y``.
    stats : GramStats
        Rows used, the extreme diagonal entries, unobserved unknowns, ``y^T W y`` and timing.

    Raises
    ------
    ValueError
        If the shapes disagree (rows ``(m, N)`` against targets ``(m,)`` and weights
        ``(m,)``), weights are negative or not finite, ``rows`` or ``targets`` hold NaN/Inf in
        rows of positive weight (the count is given), or ``chunk`` is not a positive integer.

    Notes
    -----
    With ``C = diag(sqrt(w_c)) A_c`` the scaled float64 copy of one chunk,
    ``H = sum_c C^T C`` and ``g = sum_c C^T (sqrt(w_c) y_c)``. ``C.T @ C`` on the same buffer
    is dispatched by numpy to BLAS SYRK, about 1.8 times faster than a general product; the
    cost is ``m N^2`` multiply-adds (about 1 s for 1e5 rows and ``N = 1024``). Accumulating in
    float64 matters: ``cond(A^T A)`` reaches 1e9-1e11 for lighting rows (ALGORITHMS.md 5.5,
    8.4). Sparse (e.g. Haar-domain) rows are densified chunk by chunk, since their Gram is dense
    anyway (ALGORITHMS.md 7.3).
    """
    if isinstance(chunk, bool) or not isinstance(chunk, int | np.integer) or chunk < 1:
        raise ValueError(f"chunk={chunk!r} but expected a positive integer")
    source = _row_source(rows, int(chunk))
    y = _as_vector(targets, "targets")
    m = y.shape[0]
    if source.n_rows is not None and source.n_rows != m:
        raise ValueError(
            f"rows.shape[0]={source.n_rows} but targets.shape={y.shape}: expected the same m"
        )
    w = np.ones(m) if weights is None else _as_vector(weights, "weights", m)
    _check_weights(w, "weights")
    return _gram(source, y, w, int(chunk))


ChunkWeights: TypeAlias = "Callable[[slice, FloatArray], Float64Array]"


def _gram(
    source: _RowSource,
    y: Float64Array,
    w: Float64Array | ChunkWeights,
    chunk: int,
    single: bool = False,
) -> tuple[Float64Array, Float64Array, GramStats]:
    """Streamed ``A^T W A`` and ``A^T W y``.

    ``w`` is the weight vector, or a callable ``w(rows_slice, block)`` returning the weights of
    one block, given as float64 (used to fuse an IRLS reweighting into the pass that reads the
    rows anyway); the caller then checks the targets.

    ``single``: each chunk's products are made in float32 (BLAS SSYRK, 1.7-2.5 x faster than
    DSYRK on one core) and summed in float64; a chunk whose float32 products overflow is
    made in float64 instead. The caller checks the solution against the exact objective.
    """
    t0 = time.perf_counter()
    m = y.shape[0]
    if not callable(w):
        bad_targets = int(np.count_nonzero(~np.isfinite(y[w > 0])))
        if bad_targets:
            raise ValueError(
                f"targets hold {bad_targets} NaN/Inf value(s) in rows of positive weight "
                "but expected finite values"
            )
    n_cols = source.n_cols
    h: Float64Array | None = None
    g: Float64Array | None = None
    buf: Float64Array | None = None
    buf32: npt.NDArray[np.float32] | None = None
    start = 0
    bad_rows = 0
    n_used = 0
    weighted_sum_sq = 0.0
    for block in source.chunks():
        k = block.shape[0]
        if n_cols is None:
            n_cols = block.shape[1]
        if block.shape[1] != n_cols:
            raise ValueError(f"row chunk of shape {block.shape} but expected (m_c, {n_cols})")
        if start + k > m:
            raise ValueError(f"rows yield more than {m} rows but targets.shape=({m},)")
        if h is None or g is None or buf is None:
            h = np.zeros((n_cols, n_cols))
            g = np.zeros(n_cols)
            buf = np.empty((chunk, n_cols))
            if single:
                buf32 = np.empty((chunk, n_cols), dtype=np.float32)
        sl = slice(start, start + k)
        start += k
        dense: FloatArray
        if callable(w):
            dense = buf[:k]
            np.copyto(dense, block)  # the one float64 conversion, shared with the callable
            wk = w(sl, dense)
        else:
            dense = block
            wk = w[sl]
        use = wk > 0
        if not use.any():
            continue
        yk = y[sl]
        if not use.all():
            dense, wk, yk = dense[use], wk[use], yk[use]
        kk = dense.shape[0]
        n_used += kk
        sw = np.sqrt(wk)
        if buf32 is not None and not bad_rows:
            scaled32 = buf32[:kk]
            swy32 = (sw * yk).astype(np.float32)
            h_k = np.zeros_like(h)
            g_k = np.zeros_like(g)
            with np.errstate(over="ignore", invalid="ignore"):
                np.multiply(dense, sw.astype(np.float32)[:, None], out=scaled32, casting="unsafe")
                for b0 in range(0, kk, _SINGLE_ROWS):  # float32 sums over at most that many rows
                    sub = scaled32[b0 : b0 + _SINGLE_ROWS]
                    h_k += sub.T @ sub  # same buffer on both sides: BLAS SSYRK
                    g_k += sub.T @ swy32[b0 : b0 + _SINGLE_ROWS]
            if np.isfinite(h_k).all() and np.isfinite(g_k).all():
                h += h_k
                g += g_k
                weighted_sum_sq += float(np.sum(wk * yk * yk))
                continue
            # NaN/Inf rows (counted below) or a float32 overflow: this chunk in float64.
        scaled = buf[:kk]
        with np.errstate(over="ignore", invalid="ignore"):
            np.multiply(dense, sw[:, None], out=scaled)
        if not np.isfinite(scaled).all():
            n_bad = int(np.count_nonzero(~np.isfinite(dense)))
            bad_rows += n_bad or int(np.count_nonzero(~np.isfinite(scaled)))  # or overflow
            continue
        if bad_rows:
            continue  # an error is coming; only keep counting
        h += scaled.T @ scaled  # same buffer on both sides: BLAS SYRK
        g += scaled.T @ (sw * yk)
        weighted_sum_sq += float(np.sum(wk * yk * yk))
    if start != m:
        raise ValueError(f"rows yield {start} rows but targets.shape=({m},): expected the same m")
    if n_cols is None or h is None or g is None:
        raise ValueError("rows hold no rows (m = 0) but expected at least one")
    if bad_rows:
        raise ValueError(
            f"rows hold {bad_rows} NaN/Inf value(s) in rows of positive weight "
            "but expected finite values"
        )
    diag = np.diag(h)
    stats = GramStats(
        n_rows=n_used,
        n_rows_total=m,
        max_diag=float(diag.max()),
        min_diag=float(diag.min()),
        n_unobserved=int(np.count_nonzero(diag == 0)),
        weighted_sum_sq=weighted_sum_sq,
        seconds=time.perf_counter() - t0,
    )
    return h, g, stats


def _check_reread_chunk(shape: tuple[int, ...], start: int, m: int, n_cols: int) -> None:
    """A chunk read again must fit the ``(m, n_cols)`` rows that the first read found."""
    if start + shape[0] > m or shape[1] != n_cols:
        raise ValueError(
            f"row chunk of shape {shape} at row {start} but expected (m_c, {n_cols}) and {m} "
            "rows in all: the rows changed between passes"
        )


def _predict(source: _RowSource, x: Float64Array, m: int) -> Float64Array:
    """``A @ x`` streamed over the chunks, in float64."""
    out = np.empty(m)
    start = 0
    for block in source.chunks():
        k = block.shape[0]
        _check_reread_chunk(block.shape, start, m, x.shape[0])
        with np.errstate(invalid="ignore", over="ignore"):
            out[start : start + k] = block.astype(np.float64, copy=False) @ x
        start += k
    if start != m:
        raise ValueError(f"rows yield {start} rows but expected {m}: the rows changed")
    return out


def _residual_products(
    source: _RowSource, x: Float64Array, y: Float64Array, w: Float64Array
) -> tuple[Float64Array, Float64Array, Float64Array]:
    """``r = A x - y``, ``A^T W r`` and ``A^T W y`` in one float64 read of the rows.

    Only rows with ``w > 0`` enter the two products (the others may hold NaN).
    """
    m = y.shape[0]
    r = np.empty(m)
    atwr = np.zeros(x.shape[0])
    atwy = np.zeros(x.shape[0])
    buf = np.empty((0, x.shape[0]))
    start = 0
    for block in source.chunks():
        k = block.shape[0]
        _check_reread_chunk(block.shape, start, m, x.shape[0])
        sl = slice(start, start + k)
        start += k
        if buf.shape[0] < k:
            buf = np.empty((k, x.shape[0]))
        dense = buf[:k]
        np.copyto(dense, block)
        with np.errstate(invalid="ignore", over="ignore"):
            r[sl] = dense @ x - y[sl]
        wk = w[sl]
        use = wk > 0
        if not use.any():
            continue
        rk, yk = r[sl], y[sl]
        if not use.all():
            dense, wk, rk, yk = dense[use], wk[use], rk[use], yk[use]
        atwr += dense.T @ (wk * rk)
        atwy += dense.T @ (wk * yk)
    if start != m:
        raise ValueError(f"rows yield {start} rows but expected {m}: the rows changed")
    return r, atwr, atwy


# --------------------------------------------------------------------------------------------
# Non-negative QP in Gram form
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True, kw_only=True)
class QPResult:
    """Solution of :func:`solve_nonneg_qp`.

    Attributes
    ----------
    x : ndarray of shape (N,), dtype float64
        The minimiser, ``x >= 0`` exactly.
    iterations : int
        Active-set iterations, i.e. Cholesky factorisations of a free block (0 only when the
        free set stayed empty, ``x = 0``).
    kkt : float
        ``max|min(x, H x - g)| / max|g|`` at ``x`` (:func:`kkt_residual`).
    objective : float
        ``1/2 x^T H x - g^T x``.
    converged : bool
        Whether ``kkt <= tol`` was reached within ``max_iter`` factorisations.
    message : str
        How the solve ended.
    """

    x: Float64Array
    iterations: int
    kkt: float
    objective: float
    converged: bool
    message: str = ""


def kkt_residual(h: npt.ArrayLike, g: npt.ArrayLike, x: npt.ArrayLike) -> float:
    """Relative KKT residual of ``min 1/2 x^T H x - g^T x`` subject to ``x >= 0``.

    Parameters
    ----------
    h : array_like of shape (N, N)
    g, x : array_like of shape (N,)

    Returns
    -------
    kkt : float
        ``max_k |min(x_k, (H x - g)_k)| / max_k |g_k|`` (0 when ``g = 0`` and ``x = 0``).

    Notes
    -----
    The KKT conditions of the bound-constrained QP are ``x >= 0``, ``H x - g >= 0`` and
    ``x_k (H x - g)_k = 0``; ``min(x, grad)`` vanishes exactly when all three hold (for
    ``x >= 0``). ALGORITHMS.md 8.4 asks for at most 1e-8 after every solve.
    """
    hm = np.asarray(h, dtype=np.float64)
    gv = np.asarray(g, dtype=np.float64)
    xv = np.asarray(x, dtype=np.float64)
    return _kkt_from_gradient(xv, hm @ xv - gv, gv)


def _kkt_from_gradient(x: Float64Array, grad: Float64Array, g: Float64Array) -> float:
    """:func:`kkt_residual` from the gradient ``H x - g`` and ``g`` (computed elsewhere)."""
    num = float(np.max(np.abs(np.minimum(x, grad)), initial=0.0))
    den = float(np.max(np.abs(g), initial=0.0))
    if den == 0.0:
        return 0.0 if num == 0.0 else math.inf
    return num / den


class _FreeBlockFactor:
    """Cholesky factor of the scaled Gram restricted to a free set."""

    def __init__(self, hs: Float64Array, free: BoolArray) -> None:
        self.free = free
        self.all_free = bool(free.all())
        if self.all_free:
            block = hs.copy()
        else:
            idx = np.flatnonzero(free)
            block = hs[np.ix_(idx, idx)]
        try:
            self.factor = scipy.linalg.cho_factor(
                block, lower=False, overwrite_a=True, check_finite=False
            )
        except np.linalg.LinAlgError:
            raise ValueError(
                f"h restricted to {int(free.sum())} free variables is not positive definite "
                "(Cholesky failed) but expected h positive definite: add regularisation "
                "(smoothness > 0) or drop unobserved unknowns"
            ) from None

    def solve(self, rhs: Float64Array) -> Float64Array:
        """``H_FF^{-1} rhs_F`` scattered into a full-length vector (0 off the free set)."""
        if self.all_free:
            return np.asarray(scipy.linalg.cho_solve(self.factor, rhs, check_finite=False))
        out = np.zeros_like(rhs)
        out[self.free] = scipy.linalg.cho_solve(self.factor, rhs[self.free], check_finite=False)
        return out


def _block_pivoting(
    hs: Float64Array,
    gs: Float64Array,
    s: Float64Array,
    free: BoolArray,
    gmax: float,
    tol: float,
    max_iter: int,
) -> tuple[Float64Array, int, float, str]:
    """Core loop of :func:`solve_nonneg_qp` on the Jacobi-scaled problem (unit diagonal).

    Returns ``(u, factorisations, kkt, status)`` with ``u`` in scaled units (``x = s * u``)
    and ``status`` one of "converged", "max_iter", "stalled"; the KKT test is made in the
    original units.
    """
    n_var = gs.shape[0]
    budget, best = _BACKUP_TRIES, n_var + 1
    factorisations = 0
    while True:
        u = np.zeros(n_var)
        factor = None
        if free.any():
            factor = _FreeBlockFactor(hs, free)
            u = factor.solve(gs)
            factorisations += 1
        grad = hs @ u - gs
        refinements = 0
        while True:
            up = np.maximum(u, 0.0)
            grad_p = hs @ up - gs if np.any(u < 0) else grad
            kkt = float(np.max(np.abs(np.minimum(s * up, grad_p / s)), initial=0.0)) / gmax
            infeasible = (free & (u < 0)) | (~free & (grad < 0))
            if kkt <= tol or infeasible.any() or factor is None or refinements == _REFINEMENTS:
                break
            # Signs right but the solve not accurate enough: refine with the same factor.
            u = u - factor.solve(np.where(free, grad, 0.0))
            grad = hs @ u - gs
            refinements += 1
        if kkt <= tol:
            return up, factorisations, kkt, "converged"
        n_bad = int(infeasible.sum())
        if n_bad == 0:
            return up, factorisations, kkt, "stalled"
        if factorisations >= max_iter:
            return up, factorisations, kkt, "max_iter"
        # Block principal pivoting with Murty's single-exchange backup (Kim & Park 2011).
        if n_bad < best:
            best, budget = n_bad, _BACKUP_TRIES
            exchange = infeasible
        elif budget > 0:
            budget -= 1
            exchange = infeasible
        else:
            exchange = np.zeros(n_var, dtype=bool)
            exchange[np.flatnonzero(infeasible)[-1]] = True
        free = free ^ exchange


def solve_nonneg_qp(
    h: npt.ArrayLike,
    g: npt.ArrayLike,
    *,
    x0: npt.ArrayLike | None = None,
    tol: float = 1e-10,
    max_iter: int = 200,
    raise_on_failure: bool = True,
) -> QPResult:
    """Minimise ``1/2 x^T H x - g^T x`` subject to ``x >= 0``, exactly, in Gram form.

    Parameters
    ----------
    h : array_like of shape (N, N)
        Symmetric positive definite (positive semi-definite with zero rows is allowed, see
        Notes), e.g. the regularised Gram of :func:`gram`. Converted to float64.
    g : array_like of shape (N,)
        Linear term.
    x0 : array_like of shape (N,), optional
        Warm start: its support ``{x0_k > 0}`` is the first guess of the free set (the values
        themselves are not needed). Defaults to the empty free set, ``x = 0``.
    tol : float, default 1e-10
        Stop when :func:`kkt_residual` ``<= tol``.
    max_iter : int, default 200
        Most Cholesky factorisations (active-set iterations).
    raise_on_failure : bool, default True
        Raise ``RuntimeError`` if ``tol`` is not reached; if False, return the last iterate
        (clipped to ``x >= 0``) with ``converged=False`` and the reason in ``message``.

    Returns
    -------
    QPResult
        ``x``, factorisations used, the KKT residual, the objective and whether it converged.

    Raises
    ------
    ValueError
        If the shapes disagree, the inputs hold NaN/Inf (the count is given), ``H`` is not
        symmetric, has a negative diagonal entry, is not positive definite on a free set
        (Cholesky fails), or the problem is unbounded (``H_kk = 0`` with ``g_k > 0``); or if
        ``tol``/``max_iter`` are out of range.
    RuntimeError
        If ``raise_on_failure`` and the KKT residual is still above ``tol``, after
        ``max_iter`` factorisations or because ``H`` is too ill-conditioned for the
        tolerance (the message quotes the residual and which).

    Notes
    -----
    Jacobi scaling first: with ``S = diag(H)^{-1/2}``, solve for ``u = S^{-1} x`` the problem
    with ``S H S`` (unit diagonal) and ``S g``; the bound ``u >= 0`` and the signs that drive
    the method are unchanged, and the Cholesky factors are better conditioned.

    Then an active-set method on the Gram, block principal pivoting (Judice & Pires 1994;
    Kim & Park 2011). For a free set ``F`` (bound set ``G``, ``x_G = 0``):

    1. ``x_F = H_FF^{-1} g_F`` by Cholesky of the free block (``scipy.linalg.cho_factor``),
       the exact minimiser on that face; ``y = H x - g`` (``y_F = 0``).
    2. Stop if ``max|min(max(x, 0), H max(x, 0) - g)| <= tol max|g|``. If the signs are all
       right (``x_F >= 0``, ``y_G >= 0``) but the residual is not small enough, refine
       ``x_F`` with the same factor (at most twice).
    3. Otherwise exchange all infeasible variables (``x_k < 0`` in ``F`` leave, ``y_k < 0`` in
       ``G`` enter). If their number has not fallen for 3 exchanges, exchange only the one of
       largest index (Murty's rule), which makes the method finite for positive definite
       ``H``.

    The first guess of ``F`` is the support of the warm start, so a warm start from the
    solution costs one factorisation, and one from a nearby solution (the previous outer
    iteration's lighting, the previous IRLS pass) a few. Each iteration costs one
    ``|F|^3 / 3`` Cholesky plus two ``N^2`` products: on lighting problems with
    ``N = 1024`` and about half the texels at the bound, 8 factorisations (0.3 s) from a cold
    start. The KKT residual ends at rounding level (1e-15 to 1e-12 depending on
    ``cond(H)``).

    The projected-Newton variant of ALGORITHMS.md 7.3 (free set ``{x > 0 or grad < 0}``,
    Newton point, projected backtracking; Bertsekas 1982) reaches the same solution but was
    measured to need 60 iterations (1 s) on the same problem and hundreds on random problems
    with ``cond(H) = 1e8``, where block pivoting needs about 20: the line search lets few
    variables change their status per step.

    Unknowns with ``H_kk = 0`` (columns no data touches and no regulariser couples) must have
    a zero row in a PSD matrix; they are fixed at 0 if ``g_k <= 0`` and the problem is
    unbounded otherwise.

    References
    ----------
    .. [1] J. J. Judice, F. M. Pires, "A block principal pivoting algorithm for large-scale
       strictly monotone linear complementarity problems", Comput. Oper. Res. 21(5), 1994.
    .. [2] J. Kim, H. Park, "Fast nonnegative matrix factorization: an active-set-like method
       and comparisons", SIAM J. Sci. Comput. 33(6), 2011.
    .. [3] D. P. Bertsekas, "Projected Newton methods for optimization problems with simple
       constraints", SIAM J. Control Optim. 20(2), 1982.
    .. [4] C. L. Lawson, R. J. Hanson, "Solving least squares problems", Prentice-Hall, 1974
       (the active-set NNLS that ``scipy.optimize.nnls`` implements).
    """
    hm = np.asarray(h)
    gv = np.asarray(g)
    if hm.ndim != 2 or hm.shape[0] != hm.shape[1]:
        raise ValueError(f"h.shape={hm.shape} but expected (N, N)")
    n_var = hm.shape[0]
    if gv.shape != (n_var,):
        raise ValueError(f"g.shape={gv.shape} but expected ({n_var},) to match h")
    hm = hm.astype(np.float64, copy=False)
    gv = gv.astype(np.float64, copy=False)
    if not (isinstance(tol, float | int) and 0 < tol < 1):
        raise ValueError(f"tol={tol!r} but expected a number in (0, 1)")
    if isinstance(max_iter, bool) or not isinstance(max_iter, int | np.integer) or max_iter < 1:
        raise ValueError(f"max_iter={max_iter!r} but expected a positive integer")
    bad = int(np.count_nonzero(~np.isfinite(hm))) + int(np.count_nonzero(~np.isfinite(gv)))
    if bad:
        raise ValueError(f"h and g hold {bad} NaN/Inf value(s) but expected finite values")
    scale = float(np.max(np.abs(hm), initial=0.0))
    asym = float(np.max(np.abs(hm - hm.T), initial=0.0))
    if asym > _SYMMETRY_TOL * scale:
        raise ValueError(f"max|h - h.T|={asym:.3g} but expected h symmetric (max|h|={scale:.3g})")
    diag = np.diag(hm).copy()
    if np.any(diag < 0):
        raise ValueError(
            f"h has {int(np.count_nonzero(diag < 0))} negative diagonal entries "
            "but expected a positive semi-definite matrix"
        )
    if x0 is None:
        start = np.zeros(n_var)
    else:
        start = np.asarray(x0, dtype=np.float64)
        if start.shape != (n_var,):
            raise ValueError(f"x0.shape={start.shape} but expected ({n_var},)")
        bad_x0 = int(np.count_nonzero(~np.isfinite(start)))
        if bad_x0:
            raise ValueError(f"x0 holds {bad_x0} NaN/Inf value(s) but expected finite values")
        start = np.maximum(start, 0.0)

    gmax = float(np.max(np.abs(gv), initial=0.0))
    if gmax == 0.0:
        x = np.zeros(n_var)
        return QPResult(x=x, iterations=0, kkt=0.0, objective=0.0, converged=True, message="g = 0")
    dead = diag == 0
    if np.any(dead):
        if np.any(hm[dead] != 0):
            raise ValueError(
                "h has a zero diagonal entry with a non-zero off-diagonal entry in its row "
                "but expected a positive semi-definite matrix"
            )
        unbounded = int(np.count_nonzero(dead & (gv > 0)))
        if unbounded:
            raise ValueError(
                f"{unbounded} unknown(s) have h[k, k] = 0 and g[k] > 0: the objective is "
                "unbounded below; expected g[k] <= 0 wherever h[k, k] = 0"
            )
    live = np.flatnonzero(~dead)
    s = 1.0 / np.sqrt(diag[live])
    if live.size == n_var:
        hs = hm * s[:, None]
    else:
        hs = hm[np.ix_(live, live)] * s[:, None]
    hs *= s[None, :]
    gs = gv[live] * s
    u, iterations, _, status = _block_pivoting(hs, gs, s, start[live] > 0, gmax, tol, max_iter)
    converged = status == "converged"
    x = np.zeros(n_var)
    x[live] = s * u
    kkt = kkt_residual(hm, gv, x)
    objective = 0.5 * float(x @ (hm @ x)) - float(gv @ x)
    if converged:
        message = f"converged in {iterations} factorisation(s), KKT {kkt:.3g} <= tol {tol:.3g}"
    elif status == "max_iter":
        message = f"KKT {kkt:.3g} > tol {tol:.3g} after max_iter={max_iter} factorisations"
    else:
        message = (
            f"KKT {kkt:.3g} > tol {tol:.3g} with every sign condition met after {iterations} "
            "factorisation(s): h is too ill-conditioned for float64 at this tol"
        )
    if not converged:
        if raise_on_failure:
            raise RuntimeError(f"solve_nonneg_qp did not converge: {message}")
    return QPResult(
        x=x,
        iterations=iterations,
        kkt=kkt,
        objective=objective,
        converged=converged,
        message=message,
    )


def _condition_estimate(h: Float64Array) -> float:
    """1-norm condition number estimate of an SPD matrix (LAPACK dpotrf + dpocon)."""
    lapack = scipy.linalg.lapack
    anorm = float(np.max(np.sum(np.abs(h), axis=0), initial=0.0))
    c, info = lapack.dpotrf(h, lower=0, clean=0)
    if info != 0:
        return math.inf
    rcond, info = lapack.dpocon(c, anorm)
    if info != 0 or rcond <= 0:
        return math.inf
    return float(1.0 / rcond)


# --------------------------------------------------------------------------------------------
# The lighting step
# --------------------------------------------------------------------------------------------


@dataclass(kw_only=True)
class LightingOptions:
    """Options of the lighting step (:func:`solve_lighting`).

    Attributes
    ----------
    smoothness : float
        Relative Laplacian weight: ``lambda = smoothness * max_k H_kk`` of the first pass's
        data Gram (ALGORITHMS.md 5.3; the paper's "about 0.1 % of the max"), carried to the
        reweighted passes as ``reweighted_smoothness`` says. ``>= 0``.
    laplacian : LaplacianKind
        ``"membrane"`` or ``"bending"`` (:func:`laplacian`).
    angle_weighted : bool
        Edge weights ``1 / theta^2`` in the Laplacian.
    irls : IRLS
        ``"l1"`` (smoothed L1), ``"huber"`` or ``"none"``.
    irls_iterations : int
        Reweighted solves per call (ignored, i.e. one solve, for ``irls="none"``). ``>= 1``.
    l1_epsilon : float
        Smoothed-L1 ``eps`` relative to ``median |y|`` over the used rows.
    huber_k : float
        Huber ``delta = huber_k * 1.4826 * MAD(r)``.
    tol : float
        KKT tolerance of every QP solve, in (0, 1e-8] (ALGORITHMS.md 8.4 asks for 1e-8).
    max_iter : int
        Most active-set iterations (Cholesky factorisations) per QP solve.
    chunk : int
        Rows per streamed block.
    smoothness_grid : tuple of float
        Candidate relative Laplacian weights. Empty (the default): every call uses
        ``smoothness``. Otherwise each call picks its weight by hold-out validation: the first
        pass is solved on the rows outside a fixed random ``holdout_fraction`` of them for every
        candidate, the candidate whose lighting predicts the held-out rows with the least robust
        loss wins, and every pass then uses it on all rows
        (:func:`solve_lighting`, Notes).
    holdout_fraction : float
        Fraction of the rows of positive confidence held out for the selection, in (0, 0.5].
    reweighted_smoothness : ReweightedSmoothness
        How ``lambda`` is set in the reweighted passes (the second on).
        ``"first_pass"`` (the default): once, as ``lambda_1 * median(omega)`` over the used
        rows, with the first pass's ``lambda_1`` and the first reweighting's ``omega``. Every
        reweighted pass then minimises the same regularised robust objective, and IRLS
        descends it. ``"each_pass"`` (before 2026-12-20): ``smoothness * max_k H_kk`` of each
        pass's reweighted Gram, whose largest diagonal entry belongs to the rows that happen
        to fit best (smoothed-L1 weights reach ``1 / eps``), so ``lambda`` changed from pass to
        pass (:func:`solve_lighting`, Notes).
    gram_precision : GramPrecision
        Arithmetic of the data Gram's products. ``"float64"`` (the default). ``"float32"``:
        each chunk's products in float32 (BLAS SSYRK, 1.7-2.5 x faster than DSYRK on one core
        at 8192 x 1024) over at most 1024 rows at a time, summed in float64; the QP is then
        solved exactly for that rounded Gram,
        and the last pass's map is checked against the exact objective (one float64 read of
        the rows: ``A^T W (A x - y)``). A KKT residual above 1e-5 there, or a failed solve,
        redoes that pass with a float64 Gram (``LightingResult.gram_refits``). Measured on
        seven photo-channel solves of the 100K benchmark (8192 rows, n = 32, two passes): maps
        within 8.5e-6 to 3.7e-4 (relative 2-norm) of float64's, KKT 4e-8 to 4.3e-7 against
        the exact objective, the same residual RMS to 6 digits, but final IRLS weights up to
        0.4-0.8 % of the largest apart (weights ``1 / sqrt(r^2 + eps^2)`` magnify small
        changes of well-fit rows); 0.1 % noise on the targets moves the map by 7e-3 to 6e-2.
        ALGORITHMS.md 5.5 calls float32 Grams unusable: that holds for ``cond(A^T A)`` (7e8
        at n = 32) without the regulariser. On noise-free rows float32 bounds the fit: on
        exact rows with ``cond(H)`` 1e13 the residual stays at 5.5e-5 where float64 reaches
        1.5e-10; use float64 there.
    smoothness_huber : float
        ``0`` (the default): the quadratic membrane prior. ``c > 0``: an edge-preserving
        (Huber) prior on the texel differences, ``delta = c * mean(L)``: each pass's Laplacian
        has the edge weights :func:`edge_weights` of the map the pass starts from (the warm
        start ``x0`` in the first pass, when given; the previous pass's map after it), so a
        sharp light source is not spread over its neighbours. Membrane only.
    """

    smoothness: float = 1e-3
    laplacian: LaplacianKind = LaplacianKind.MEMBRANE
    angle_weighted: bool = False
    irls: IRLS = IRLS.L1
    irls_iterations: int = 3
    l1_epsilon: float = 1e-3
    huber_k: float = 1.345
    tol: float = 1e-10
    max_iter: int = 200
    chunk: int = 4096
    smoothness_grid: tuple[float, ...] = ()
    holdout_fraction: float = 0.2
    reweighted_smoothness: ReweightedSmoothness = ReweightedSmoothness.FIRST_PASS
    gram_precision: GramPrecision = GramPrecision.FLOAT64
    smoothness_huber: float = 0.0

    def __post_init__(self) -> None:
        self.gram_precision = _enum_value(GramPrecision, self.gram_precision, "gram_precision")
        self.laplacian = _enum_value(LaplacianKind, self.laplacian, "laplacian")
        self.reweighted_smoothness = _enum_value(
            ReweightedSmoothness, self.reweighted_smoothness, "reweighted_smoothness"
        )
        grid = self.smoothness_grid
        if isinstance(grid, str) or not isinstance(grid, tuple | list):
            raise ValueError(f"smoothness_grid={grid!r} but expected a sequence of numbers")
        for value in grid:
            if (
                isinstance(value, bool)
                or not isinstance(value, float | int)
                or not (math.isfinite(value) and value > 0)
            ):
                raise ValueError(
                    f"smoothness_grid={grid!r} but expected finite numbers > 0 (got {value!r})"
                )
        self.smoothness_grid = tuple(sorted((float(v) for v in grid), reverse=True))
        h = self.holdout_fraction
        if isinstance(h, bool) or not isinstance(h, float | int) or not 0 < h <= 0.5:
            raise ValueError(f"holdout_fraction={h!r} but expected a number in (0, 0.5]")
        self.irls = _enum_value(IRLS, self.irls, "irls")
        for name in ("smoothness", "l1_epsilon", "huber_k", "tol"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, float | int):
                raise ValueError(f"{name}={value!r} but expected a number")
        if not (math.isfinite(self.smoothness) and self.smoothness >= 0):
            raise ValueError(f"{self.smoothness=} but expected a finite number >= 0")
        if not (math.isfinite(self.l1_epsilon) and self.l1_epsilon > 0):
            raise ValueError(f"{self.l1_epsilon=} but expected a finite number > 0")
        if not (math.isfinite(self.huber_k) and self.huber_k > 0):
            raise ValueError(f"{self.huber_k=} but expected a finite number > 0")
        if not 0 < self.tol <= 1e-8:
            raise ValueError(f"{self.tol=} but expected in (0, 1e-8]")
        for name in ("irls_iterations", "max_iter", "chunk"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"{name}={value!r} but expected an integer >= 1")
        if not isinstance(self.angle_weighted, bool):
            raise ValueError(f"{self.angle_weighted=} but expected a bool")
        c = self.smoothness_huber
        finite = not isinstance(c, bool) and isinstance(c, float | int) and math.isfinite(c)
        if not (finite and c >= 0):
            raise ValueError(f"smoothness_huber={c!r} but expected a finite number >= 0")
        if c > 0 and self.laplacian is LaplacianKind.BENDING:
            raise ValueError(
                "smoothness_huber > 0 reweighs the membrane prior's edges but laplacian='bending'"
            )


@dataclass(frozen=True, kw_only=True)
class LightingResult:
    """Result of :func:`solve_lighting` for one photo and one channel.

    Attributes
    ----------
    light : ndarray of shape (n, n), dtype float64
        Texel-mean lighting ``light[j, i] >= 0`` on the world octahedral map.
    weights : ndarray of shape (m,), dtype float64
        IRLS weights ``omega`` from the residuals of the final solution (what the material
        step should use with ``kappa``); 0 for rows of zero confidence; all 1 for
        ``irls="none"``.
    residual_rms : float
        ``sqrt(mean r^2)`` of ``r = A L - y`` over the rows of positive confidence.
    kkt : float
        KKT residual of the returned map (the last pass's QP): against its float64 Gram, or,
        with ``gram_precision="float32"``, against the exact objective (the rounded Gram's
        own residual is below ``tol``).
    iterations : tuple of int
        Active-set iterations (factorisations) of each IRLS pass's QP.
    lambda_ : float
        Smoothness weight ``lambda`` of the last pass.
    condition : float
        1-norm condition estimate of the last pass's ``H`` (LAPACK ``dpocon``).
    n_rows : int
        Rows used (confidence > 0).
    seconds : dict of str to float
        Total wall time of ``gram``, ``solve``, ``residual``, ``condition`` and ``select``.
    smoothness : float
        The relative Laplacian weight used (``options.smoothness``, or the one selected from
        ``options.smoothness_grid``).
    holdout_loss : tuple of float
        With a grid: the robust loss on the held-out rows of each candidate, in the grid's
        (descending) order, divided by the held-out confidence; NaN for a candidate whose
        solve failed. Empty otherwise.
    gram_refits : int
        Passes solved again with a float64 Gram after the float32 one failed its check
        (``gram_precision="float32"``); 0 otherwise.
    """

    light: Float64Array
    weights: Float64Array
    residual_rms: float
    kkt: float
    iterations: tuple[int, ...]
    lambda_: float
    condition: float
    n_rows: int
    seconds: dict[str, float] = field(default_factory=dict)
    smoothness: float = math.nan
    holdout_loss: tuple[float, ...] = ()
    gram_refits: int = 0


def _huber_delta(ru: Float64Array, options: LightingOptions, eps: float) -> float:
    mad = float(np.median(np.abs(ru - np.median(ru)))) if ru.size else 0.0
    return max(options.huber_k * _MAD_TO_SIGMA * mad, eps)


def irls_weights(
    r: Float64Array, used: BoolArray, options: LightingOptions, eps: float
) -> Float64Array:
    """IRLS weights of residuals (ALGORITHMS.md 5.3), as :func:`solve_lighting` uses them.

    Parameters
    ----------
    r : ndarray of shape (m,)
        Residuals ``A x - y``.
    used : ndarray of shape (m,), bool
        Rows of positive confidence; the others get weight 0.
    options : LightingOptions
        ``irls`` picks the loss: smoothed L1 ``1 / sqrt(r^2 + eps^2)``, Huber
        ``min(1, delta / |r|)`` with ``delta = huber_k * 1.4826 * MAD(r[used])`` (not below
        ``eps``), or 1.
    eps : float
        Smoothing of the L1 loss (absolute, in the units of ``r``).

    Returns
    -------
    omega : ndarray of shape (m,), float64
    """
    omega = np.zeros_like(r)
    ru = r[used]
    if options.irls is IRLS.L1:
        omega[used] = 1.0 / np.sqrt(ru * ru + eps * eps)
    elif options.irls is IRLS.HUBER:
        delta = _huber_delta(ru, options, eps)
        abs_r = np.abs(ru)
        omega[used] = np.where(abs_r <= delta, 1.0, delta / np.maximum(abs_r, delta))
    else:
        omega[used] = 1.0
    return omega


def robust_loss(
    r: Float64Array, used: BoolArray, options: LightingOptions, eps: float
) -> Float64Array:
    """The loss whose IRLS weights :func:`irls_weights` gives, per row (0 on rows not used).

    Smoothed L1 ``sqrt(r^2 + eps^2) - eps``, Huber ``r^2 / 2`` inside ``delta`` and
    ``delta (|r| - delta / 2)`` outside, or ``r^2 / 2``; the objective an outer iteration
    should decrease (ALGORITHMS.md 5.4: monitor the robust objective, not the reweighted
    least-squares value).

    Parameters
    ----------
    r, used, options, eps
        As in :func:`irls_weights`.

    Returns
    -------
    loss : ndarray of shape (m,), float64
    """
    loss = np.zeros_like(r)
    ru = r[used]
    if options.irls is IRLS.L1:
        loss[used] = np.sqrt(ru * ru + eps * eps) - eps
    elif options.irls is IRLS.HUBER:
        delta = _huber_delta(ru, options, eps)
        abs_r = np.abs(ru)
        loss[used] = np.where(abs_r <= delta, 0.5 * ru * ru, delta * (abs_r - 0.5 * delta))
    else:
        loss[used] = 0.5 * ru * ru
    return loss


def solve_lighting(
    rows: Rows,
    targets: npt.ArrayLike,
    confidence: npt.ArrayLike,
    n: int,
    options: LightingOptions | None = None,
    *,
    x0: npt.ArrayLike | None = None,
    transform: npt.ArrayLike | str | None = None,
    estimate_condition: bool = True,
) -> LightingResult:
    """One photo's lighting in one channel: robust, smooth, non-negative least squares.

    Parameters
    ----------
    rows : ndarray of shape (m, n^2), scipy.sparse matrix, or re-iterable of ndarray
        Pixel-domain rows ``a_p`` over the world octahedral map (flat texel index
        ``j * n + i``), e.g. ``sum_b w_xb tau_b(x, w_o) * V_x``. As in :func:`gram`, but a
        stream must be readable more than once (a list of chunks, an object whose
        ``__iter__`` starts afresh, or a zero-argument callable returning an iterator): the
        rows are read ``irls_iterations + 1`` times for ``"l1"`` (the reweighting is fused
        into the next pass's Gram), twice per pass for ``"huber"`` and twice for ``"none"``.
    targets : array_like of shape (m,)
        Observed radiance ``I_p`` of that channel (scaled to O(1), ALGORITHMS.md 8.4).
    confidence : array_like of shape (m,)
        ``kappa_p >= 0``; rows with ``kappa_p = 0`` are left out (their rows and targets are
        never used and may be NaN).
    n : int
        Map side; ``rows`` must have ``n^2`` columns.
    options : LightingOptions, optional
        Defaults to ``LightingOptions()``.
    x0 : array_like of shape (n, n) or (n^2,), optional
        Warm start (e.g. the previous outer iteration's lighting). The IRLS weights are always
        restarted from 1.
    transform : array_like of shape (n^2, n^2) or "haar", optional
        The rows are given in a coefficient domain (e.g. Haar, as the transport stores them):
        the pixel-domain design matrix is ``rows @ transform``. Then the Gram is carried to
        the pixel domain once per pass, ``T^T H T`` and ``T^T g``, and predictions are
        ``rows @ (T x)``. For orthonormal Haar coefficients ``c = H x`` of a pixel row,
        ``transform = H``, or ``"haar"``, which does the same with the fast transforms
        (:func:`relight.haar.haar2d` / ``ihaar2d`` over the Gram's rows, ``O(n^4 log n)``
        instead of two ``n^6`` products).
    estimate_condition : bool, default True
        Estimate ``cond(H)`` of the last pass (one more Cholesky factorisation); NaN if not.

    Returns
    -------
    LightingResult
        The lighting map, final IRLS weights, residual, KKT residual, active-set iterations
        per pass, ``lambda``, condition estimate and timings.

    Raises
    ------
    ValueError
        If the shapes disagree (rows ``(m, n^2)``, targets and confidence ``(m,)``, ``x0``),
        confidences are negative or not finite, rows or targets of positive confidence hold
        NaN/Inf (the count is given), no row has positive confidence, or a one-shot iterator is
        passed; any error of :func:`solve_nonneg_qp`.
    RuntimeError
        If a QP solve misses its KKT tolerance within ``options.max_iter`` factorisations.

    Notes
    -----
    ALGORITHMS.md 5.3-5.4, step (A). With ``omega = 1`` and ``x`` the warm start, each of the
    ``irls_iterations`` passes

    1. builds ``H_d = A^T diag(kappa omega) A`` and ``g = A^T diag(kappa omega) y`` (:func:`gram`),
    2. sets ``lambda = smoothness * max_k (H_d)_kk`` in the first pass, and in the second
       ``lambda * median(omega)`` over the used rows, kept for the later passes
       (``reweighted_smoothness="first_pass"``; ``"each_pass"`` re-measures
       ``smoothness * max_k (H_d)_kk`` in every pass), and ``H = H_d + lambda Q``,
    3. solves ``min 1/2 x^T H x - g^T x``, ``x >= 0`` warm-started from ``x``
       (:func:`solve_nonneg_qp`, KKT-checked),
    4. updates ``omega`` from ``r = A x - y``: smoothed L1 ``1 / sqrt(r^2 + eps^2)`` with
       ``eps = l1_epsilon * median|y|``, or Huber ``min(1, delta / |r|)`` with
       ``delta = huber_k * 1.4826 * MAD(r)`` (not below ``eps``).

    The returned ``weights`` are step 4's after the last solve, i.e. the outlier decisions under
    the returned lighting, for the material step (ALGORITHMS.md 5.4 (B)).

    With ``"first_pass"`` the reweighted passes are a majorise-minimise sequence for the one
    objective ``sum kappa rho(r) + lambda / 2 x^T Q x`` (``rho`` the smoothed L1 or Huber
    loss), so each pass lowers it (tests/test_lighting.py). The median weight turns the
    first pass's least-squares scale into the robust loss's: for smoothed L1 it is about
    ``1 / |r|`` of a typical row. ``"each_pass"`` lets the few rows that fit best, whose
    weights reach ``1 / eps``, set ``lambda`` anew in each pass. Measured on three photos of
    the 100K benchmark (bench/inverse.py; 8192 rows, one channel, the true reflectance, 1 %
    noise), the second pass's ``lambda`` is 0.051, 0.325 and 0.323 with ``"first_pass"``
    against 0.165, 0.326 and 0.684, and the prediction error against the noise-free rows
    after two passes 0.020, 0.036 and 1.73 against 0.033, 0.036 and 1.81.

    Each reweighted pass moves the fit towards the smoothed-L1 solution, which on such
    Gaussian-noise rows predicts worse than least squares whatever the rule: 0.011 after the
    first pass, 0.036, 0.070 and 0.090 after 2, 3 and 4 on the second photo; 0.19 and 1.73
    after 1 and 2 on the third. The likely reason (not checked on the maps): the data term
    then grows only linearly with the residual while the smoothness term grows quadratically,
    so a sharp peak of the light is flattened. The robust loss is there for outliers
    (5 % of the rows x3: prediction error 0.10 with ``"none"``, 0.012 with ``"l1"``, below),
    and the workflow makes 2 passes.

    Setting ``lambda`` relative to the Gram makes it invariant to the scale of the rows, the
    targets and ``omega`` (and hence to the gauge of ALGORITHMS.md 5.8); for ``smoothness > 0``
    it also keeps ``H`` positive definite whenever ``A 1 != 0`` on the used rows (``Q``'s null
    space is the constants), e.g. for any non-zero non-negative row. For realistic rows
    (cosine lobe x occluding cap x solid angle, 1e5 rows, ``smoothness = 1e-3``) ``cond(H)``
    is about 2e4 at ``n = 16`` and 2e5 at ``n = 32``, against 2e5 and 3e6 for ``A^T A``.

    Inverse lighting is a deconvolution: on realistic rows the map error stays at tens of per
    cent even with an exact solve (ALGORITHMS.md 8.1), and with a sun IRLS may even raise it
    while it cuts the error of the predicted radiance (measured: 5 % outliers x3 at
    ``n = 32``, prediction error 0.10 with ``"none"``, 0.012 with ``"l1"``). Judge the
    lighting by what it predicts, not by the map.

    With ``options.smoothness_grid`` the weight is chosen per call by hold-out validation
    before the passes: a fixed random ``holdout_fraction`` of the used rows is set aside, the
    first pass's QP is solved on the others for each candidate (smoothest first, each
    warm-started from the last; one extra Gram), and the held-out rows' confidence-weighted
    robust loss scores each lighting; the least wins and serves every pass on all rows. (The
    "one standard error" rule, the smoothest candidate within one standard error of the
    least, was tried and rejected: on 3000 rows of a sun-lit sky at n = 8 with 20 % noise it
    chose 1e-3, whose prediction error is 2.6 x that of the least loss's 1e-4.) Hold-out rows
    share the photo's model error, so this guards against noise, not against a wrong model.
    A fixed weight suits one kind of data only: the right weight for exact synthetic rows
    under a sun (1e-5: a 1e-3 weight blurs the sun and predicts with 17 x the error) overfits
    Mitsuba's photos (there 1e-3 to 1e-2 relight best; docs/benchmarks.md).

    References
    ----------
    .. [1] T. Haber, C. Fuchs, P. Bekaert, H.-P. Seidel, M. Goesele, H. P. A. Lensch,
       "Relighting objects from image collections", CVPR 2009.
    .. [2] P. W. Holland, R. E. Welsch, "Robust regression using iteratively reweighted
       least-squares", Commun. Stat. Theory Methods 6(9), 1977.
    .. [3] P. J. Huber, "Robust estimation of a location parameter", Ann. Math. Stat. 35(1),
       1964.
    .. [4] R. Ramamoorthi, P. Hanrahan, "A signal-processing framework for inverse
       rendering", SIGGRAPH 2001.
    """
    opts = LightingOptions() if options is None else options
    if not isinstance(opts, LightingOptions):
        raise ValueError(f"options={opts!r} but expected a LightingOptions")
    n_ = _check_map_side(n)
    n_var = n_ * n_
    source = _row_source(rows, opts.chunk)
    if not source.reiterable:
        raise ValueError(
            "rows is a one-shot iterator but expected arrays, a list of chunks or a callable "
            "returning a fresh iterator: every IRLS pass reads the rows twice"
        )
    y = _as_vector(targets, "targets")
    m = y.shape[0]
    if source.n_rows is not None and (source.n_rows, source.n_cols) != (m, n_var):
        raise ValueError(
            f"rows.shape=({source.n_rows}, {source.n_cols}) but expected ({m}, {n_var}) "
            f"for targets.shape=({m},) and n={n_}"
        )
    kappa = _as_vector(confidence, "confidence", m)
    _check_weights(kappa, "confidence")
    used = kappa > 0
    n_used = int(np.count_nonzero(used))
    if n_used == 0:
        raise ValueError("confidence is 0 on every row but expected some rows with kappa > 0")
    bad = int(np.count_nonzero(~np.isfinite(y[used])))
    if bad:
        raise ValueError(
            f"targets hold {bad} NaN/Inf value(s) in rows of positive confidence "
            "but expected finite values"
        )
    if x0 is None:
        x = np.zeros(n_var)
    else:
        x = np.asarray(x0, dtype=np.float64)
        if x.shape not in ((n_, n_), (n_var,)):
            raise ValueError(f"x0.shape={x.shape} but expected ({n_}, {n_}) or ({n_var},)")
        x = np.maximum(x.reshape(n_var), 0.0)

    t_mat: Float64Array | None = None
    fast_haar = isinstance(transform, str)
    if fast_haar:
        if transform != "haar":
            raise ValueError(f"transform={transform!r} but expected 'haar' or a matrix")
    elif transform is not None:
        t_mat = np.asarray(transform, dtype=np.float64)
        if t_mat.shape != (n_var, n_var):
            raise ValueError(f"transform.shape={t_mat.shape} but expected ({n_var}, {n_var})")

    def coefficients(v: Float64Array) -> Float64Array:
        if fast_haar:
            return np.asarray(haar2d(v.reshape(1, n_, n_)), dtype=np.float64).reshape(n_var)
        return v if t_mat is None else np.asarray(t_mat @ v)

    def vector_to_pixels(v: Float64Array) -> Float64Array:
        """``T^T v``."""
        if fast_haar:
            return np.asarray(ihaar2d(v.reshape(1, n_, n_)), dtype=np.float64).reshape(n_var)
        return v if t_mat is None else np.asarray(t_mat.T @ v)

    def to_pixels(h_: Float64Array, g_: Float64Array) -> tuple[Float64Array, Float64Array]:
        """``T^T H T`` and ``T^T g``."""
        if fast_haar:
            # Rows of a symmetric H are its columns: synthesise the rows, transpose, repeat.
            r1 = np.asarray(ihaar2d(h_.reshape(n_var, n_, n_)), dtype=np.float64)
            r1 = r1.reshape(n_var, n_var).T.copy()
            r2 = np.asarray(ihaar2d(r1.reshape(n_var, n_, n_)), dtype=np.float64)
            return r2.reshape(n_var, n_var), vector_to_pixels(g_)
        assert t_mat is not None
        return t_mat.T @ h_ @ t_mat, vector_to_pixels(g_)

    def assemble(
        weights_: Float64Array | ChunkWeights, single: bool
    ) -> tuple[Float64Array, Float64Array, float]:
        """The pass's pixel-domain data Gram, linear term and largest diagonal entry."""
        h_, g_, stats_ = _gram(source, y, weights_, opts.chunk, single=single)
        if h_.shape != (n_var, n_var):
            raise ValueError(f"rows have {h_.shape[0]} columns but expected n^2 = {n_var}")
        max_d = stats_.max_diag
        if t_mat is not None or fast_haar:
            t0_ = time.perf_counter()
            h_, g_ = to_pixels(h_, g_)
            h_ = 0.5 * (h_ + h_.T)
            max_d = float(np.diag(h_).max())
            seconds["gram"] += time.perf_counter() - t0_
        seconds["gram"] += stats_.seconds
        return h_, g_, max_d

    q = laplacian(n_, kind=opts.laplacian, angle_weighted=opts.angle_weighted).tocoo()
    abs_y = np.abs(y[used])
    typical = float(np.median(abs_y)) or float(abs_y.max()) or 1.0
    eps = opts.l1_epsilon * typical
    passes = 1 if opts.irls is IRLS.NONE else opts.irls_iterations

    # Smoothed-L1 weights need only the row's own residual, so reweighting is fused into the
    # next pass's Gram (one read of the rows per pass); Huber's delta needs all residuals first.
    fuse = opts.irls is IRLS.L1
    seconds = {
        "gram": 0.0,
        "solve": 0.0,
        "residual": 0.0,
        "check": 0.0,
        "condition": 0.0,
        "select": 0.0,
    }

    def select(x_start: Float64Array) -> tuple[float, tuple[float, ...], Float64Array]:
        """Hold-out choice of the relative smoothness (Notes); falls back to the fixed one."""
        rng = np.random.default_rng(_HOLDOUT_SEED)
        hold = used & (rng.random(m) < opts.holdout_fraction)
        train = used & ~hold
        if min(int(hold.sum()), int(train.sum())) < _MIN_HOLDOUT_ROWS:
            return opts.smoothness, (), x_start
        h_t, g_t, st = _gram(
            source,
            y,
            np.where(train, kappa, 0.0),
            opts.chunk,
            single=opts.gram_precision is GramPrecision.FLOAT32,
        )
        max_d = st.max_diag
        if t_mat is not None or fast_haar:
            h_t, g_t = to_pixels(h_t, g_t)
            h_t = 0.5 * (h_t + h_t.T)
            max_d = float(np.diag(h_t).max())
        w_hold = kappa[hold] / float(kappa[hold].sum())
        losses: list[float] = []
        lights: list[Float64Array] = []
        x_w = x_start
        for s_ in opts.smoothness_grid:  # descending: the smoothest first
            h_s = h_t.copy()
            h_s[q.row, q.col] += s_ * max_d * q.data
            try:
                qp_s = solve_nonneg_qp(h_s, g_t, x0=x_w, tol=opts.tol, max_iter=opts.max_iter)
            except RuntimeError:  # missed its KKT tolerance: not a candidate
                losses.append(math.nan)
                lights.append(x_w)
                continue
            x_w = qp_s.x
            r_s = _predict(source, coefficients(x_w), m) - y
            losses.append(float(w_hold @ robust_loss(r_s, hold, opts, eps)[hold]))
            lights.append(x_w)
        if all(math.isnan(v) for v in losses):
            return opts.smoothness, tuple(losses), x_start
        # The least loss; nanargmin keeps the first (smoothest) of equal ones.
        best = int(np.nanargmin(losses))
        return opts.smoothness_grid[best], tuple(losses), lights[best]

    smoothness = opts.smoothness
    holdout_loss: tuple[float, ...] = ()
    if opts.smoothness_grid:
        t0 = time.perf_counter()
        smoothness, holdout_loss, x = select(x)
        seconds["select"] = time.perf_counter() - t0
    omega = used.astype(np.float64)
    iterations: list[int] = []
    r = np.zeros(m)
    h = np.zeros((0, 0))
    lam = 0.0
    kkt = math.nan
    refits = 0
    mixed = opts.gram_precision is GramPrecision.FLOAT32
    q_csr = q.tocsr()
    huber_edges = opts.smoothness_huber > 0
    if huber_edges:
        edge_a, edge_b, edge_base = _membrane_edges(n_, opts.angle_weighted)
    warm = x0 is not None
    qp: QPResult | None = None
    for k in range(passes):
        if huber_edges and (k > 0 or warm):
            # The edge-preserving prior: Huber weights of the map this pass starts from.
            w_edges = edge_base * _huber_edge_weights(x, edge_a, edge_b, opts.smoothness_huber)
            q_csr = _weighted_membrane(edge_a, edge_b, w_edges, n_var)
            q = q_csr.tocoo()
        weights: Float64Array | ChunkWeights
        if fuse and k > 0:
            x_coef = coefficients(x)

            def weights(
                sl: slice,
                block: FloatArray,
                x_prev: Float64Array = x_coef,
                omega_out: Float64Array = omega,
            ) -> Float64Array:
                with np.errstate(invalid="ignore", over="ignore"):
                    rk = block @ x_prev - y[sl]
                omega_out[sl] = irls_weights(rk, used[sl], opts, eps)
                return np.asarray(kappa[sl] * omega_out[sl])

        else:
            weights = kappa * omega
        last = k == passes - 1
        h, g, max_diag = assemble(weights, mixed)
        if k == 0 or opts.reweighted_smoothness is ReweightedSmoothness.EACH_PASS:
            lam = smoothness * max_diag
        elif k == 1:  # the first reweighting sets lambda for every reweighted pass
            lam = lam * float(np.median(omega[used]))
        if lam > 0:
            h[q.row, q.col] += lam * q.data
        t0 = time.perf_counter()
        qp_k: QPResult | None
        try:
            qp_k = solve_nonneg_qp(h, g, x0=x, tol=opts.tol, max_iter=opts.max_iter)
        except (ValueError, RuntimeError):
            if not mixed:
                raise
            qp_k = None  # the float32 Gram's rounding broke the solve: float64 below
        seconds["solve"] += time.perf_counter() - t0
        r_checked: Float64Array | None = None
        if mixed and (last or qp_k is None):
            kkt_exact = math.inf
            if qp_k is not None:
                # The last pass's map against the exact objective, in one float64 read.
                t0 = time.perf_counter()
                w_pass = kappa * omega if callable(weights) else weights
                r_checked, atwr, atwy = _residual_products(source, coefficients(qp_k.x), y, w_pass)
                grad = vector_to_pixels(atwr) + lam * (q_csr @ qp_k.x)
                kkt_exact = _kkt_from_gradient(qp_k.x, grad, vector_to_pixels(atwy))
                seconds["check"] += time.perf_counter() - t0
            if kkt_exact > _MIXED_KKT_TOL:  # this pass again, with a float64 Gram
                refits += 1
                r_checked = None
                h, g, _ = assemble(weights, False)
                if lam > 0:
                    h[q.row, q.col] += lam * q.data
                t0 = time.perf_counter()
                qp_k = solve_nonneg_qp(h, g, x0=x, tol=opts.tol, max_iter=opts.max_iter)
                seconds["solve"] += time.perf_counter() - t0
                kkt_exact = qp_k.kkt
            kkt = kkt_exact
        assert qp_k is not None  # the float64 solve raises instead
        qp = qp_k
        if not mixed:
            kkt = qp.kkt
        iterations.append(qp.iterations)
        x = qp.x
        if not fuse or last:
            t0 = time.perf_counter()
            r = _predict(source, coefficients(x), m) - y if r_checked is None else r_checked
            seconds["residual"] += time.perf_counter() - t0
            omega = irls_weights(r, used, opts, eps)
    if qp is None:  # unreachable: passes >= 1
        raise RuntimeError("no IRLS pass ran")
    t0 = time.perf_counter()
    condition = _condition_estimate(h) if estimate_condition else math.nan
    seconds["condition"] = time.perf_counter() - t0
    residual_rms = float(np.sqrt(np.mean(r[used] ** 2)))
    return LightingResult(
        light=x.reshape(n_, n_),
        weights=omega,
        residual_rms=residual_rms,
        kkt=kkt,
        iterations=tuple(iterations),
        lambda_=lam,
        condition=condition,
        n_rows=n_used,
        seconds=seconds,
        smoothness=smoothness,
        holdout_loss=holdout_loss,
        gram_refits=refits,
    )
