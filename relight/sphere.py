"""Parameterisations of the sphere of directions: octahedral, hemi-octahedral and lat-long maps.

Pure numpy kernels, no I/O. The conventions are stated once, here and in ``docs/`` (DESIGN.md
section 2, ALGORITHMS.md sections 1.1-1.3):

* A direction is a vector ``(x, y, z)``; in the world frame +Z is up, in a local frame +Z is the
  surface normal. Functions that take directions normalise them; they need not be unit.
* Signed square coordinates ``(s, t)`` lie in ``[-1, 1]^2``; ``sgn+(a)`` is +1 for ``a >= 0``
  (including ``-0.0``) and -1 otherwise, never 0.
* **Array layout.** An ``n x n`` map is an array ``m[j, i]`` (optionally ``m[j, i, c]``): row
  ``j`` indexes ``t``, column ``i`` indexes ``s``. Texel ``(i, j)`` covers
  ``s in [-1 + 2i/n, -1 + 2(i+1)/n]`` and ``t in [-1 + 2j/n, -1 + 2(j+1)/n]``; its centre is
  ``(s_i, t_j) = (-1 + (2i+1)/n, -1 + (2j+1)/n)``. ``n`` must be a positive even integer (a
  power of two in practice), so that every octahedron face edge runs along texel edges or
  texel diagonals and each texel is exactly a geodesic quadrilateral.
* Full-sphere octahedral map (Praun & Hoppe; Engelhardt & Dachsbacher): ``p = d / |d|_1``;
  ``(s, t) = (p_x, p_y)`` if ``p_z >= 0``, else
  ``((1 - |p_y|) sgn+(p_x), (1 - |p_x|) sgn+(p_y))``. The square's border is glued to itself:
  ``(1, t) == (1, -t)`` and likewise on the other edges; the four corners are -Z.
* Hemi-octahedral map (upper hemisphere ``z >= 0``): ``p = d / (|x| + |y| + z)``,
  ``(s, t) = (p_x + p_y, p_x - p_y)``. The centre is +Z, the border is the horizon, the corners
  ``(1, 1), (-1, -1), (1, -1), (-1, 1)`` are +X, -X, +Y, -Y. No wrapping.
* Lat-long (equirectangular) maps, the on-disk format: ``img[r, c]`` of shape ``(H, W)`` or
  ``(H, W, C)`` with ``W == 2 H``. A direction maps to the continuous pixel coordinates
  ``u = W * (atan2(y, x) / (2 pi) mod 1)`` (column) and ``v = H * acos(z) / pi`` (row; row 0 is
  +Z); pixel ``(r, c)`` has its centre at ``(u, v) = (c + 0.5, r + 0.5)``.
* Local frames are ``local_from_world`` rotations whose rows are tangent, bitangent, normal.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import numpy.typing as npt

__all__ = [
    "direction_to_latlong",
    "hemioct_decode",
    "hemioct_encode",
    "hemioct_solid_angles",
    "hemioct_supersample",
    "hemioct_texel_directions",
    "latlong_bilinear",
    "latlong_directions",
    "latlong_solid_angles",
    "latlong_to_oct",
    "local_frames",
    "oct_bilinear",
    "oct_decode",
    "oct_encode",
    "oct_solid_angles",
    "oct_supersample",
    "oct_texel_directions",
    "oct_to_latlong",
    "oct_wrap_index",
    "st_to_texel",
    "texel_centres_st",
    "to_local",
    "to_world",
]

FloatArray = npt.NDArray[np.floating[Any]]
Float64Array = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.intp]
BoolArray = npt.NDArray[np.bool_]

# Below this Euclidean norm a normal is treated as missing (``local_frames``).
_MIN_NORMAL_NORM = 1e-12


# --------------------------------------------------------------------------------------------
# Validation and small helpers
# --------------------------------------------------------------------------------------------


def _check_positive_int(value: object, name: str) -> int:
    """Return ``value`` as an int if it is a positive integer (bools excluded)."""
    if isinstance(value, bool) or not isinstance(value, int | np.integer) or value <= 0:
        raise ValueError(f"{name}={value!r} but expected a positive integer")
    return int(value)


def _check_map_size(n: object, name: str = "n") -> int:
    """Return ``n`` as an int if it is a positive even integer."""
    if isinstance(n, bool) or not isinstance(n, int | np.integer) or n <= 0 or n % 2 != 0:
        raise ValueError(
            f"{name}={n!r} but expected a positive even integer (a power of two in practice)"
        )
    return int(n)


def _check_latlong_size(h: object, w: object) -> tuple[int, int]:
    """Return ``(h, w)`` as ints if both are positive and ``w == 2 h``."""
    h_ = _check_positive_int(h, "h")
    w_ = _check_positive_int(w, "w")
    if w_ != 2 * h_:
        raise ValueError(f"h={h_}, w={w_} but expected w == 2 * h for a lat-long map")
    return h_, w_


def _as_float(x: npt.ArrayLike) -> FloatArray:
    """``x`` as a float32 or float64 array; any other dtype becomes float64."""
    arr = np.asarray(x)
    if arr.dtype not in (np.float32, np.float64):
        arr = arr.astype(np.float64)
    return arr


def _as_dirs(dirs: npt.ArrayLike, name: str = "dirs") -> FloatArray:
    arr = _as_float(dirs)
    if arr.ndim == 0 or arr.shape[-1] != 3:
        raise ValueError(f"{name}.shape={arr.shape} but expected (..., 3)")
    return arr


def _as_st(st: npt.ArrayLike) -> FloatArray:
    arr = _as_float(st)
    if arr.ndim == 0 or arr.shape[-1] != 2:
        raise ValueError(f"st.shape={arr.shape} but expected (..., 2)")
    return arr


def _check_finite_nonzero(dirs: FloatArray, name: str = "dirs") -> None:
    """Raise if any direction is zero-length or not finite (look-ups cannot place it)."""
    bad = ~np.all(np.isfinite(dirs), axis=-1) | np.all(dirs == 0, axis=-1)
    if np.any(bad):
        raise ValueError(
            f"{name} holds {int(np.count_nonzero(bad))} zero-length or non-finite direction(s) "
            "but expected finite non-zero vectors"
        )


def _sgn_plus(a: FloatArray) -> FloatArray:
    """+1 where ``a >= 0`` (``-0.0`` included), -1 elsewhere; never 0."""
    return np.where(a >= 0, 1.0, -1.0).astype(a.dtype, copy=False)


def _centres_1d(n: int) -> Float64Array:
    return -1.0 + (2.0 * np.arange(n) + 1.0) / n


def _edges_grid(n: int) -> Float64Array:
    """Texel corner coordinates, shape (n + 1, n + 1, 2), ``[j, i] = (s_i, t_j)``."""
    e = -1.0 + 2.0 * np.arange(n + 1) / n
    s, t = np.meshgrid(e, e, indexing="xy")
    return np.stack([s, t], axis=-1)


# --------------------------------------------------------------------------------------------
# Octahedral and hemi-octahedral maps
# --------------------------------------------------------------------------------------------


def oct_encode(dirs: npt.ArrayLike) -> FloatArray:
    """Map directions to full-sphere octahedral square coordinates.

    Parameters
    ----------
    dirs : array_like of shape (..., 3)
        Directions, not necessarily unit. float32 stays float32; other dtypes become float64.

    Returns
    -------
    st : ndarray of shape (..., 2)
        ``(s, t)`` in ``[-1, 1]^2``. Zero-length or non-finite directions (or ones whose L1
        norm overflows) give NaN.

    Raises
    ------
    ValueError
        If the last axis of ``dirs`` is not of length 3.

    Notes
    -----
    With ``p = d / (|x| + |y| + |z|)`` (a point on the octahedron ``|x| + |y| + |z| = 1``):
    ``(s, t) = (p_x, p_y)`` if ``p_z >= 0`` (the upper half fills the diamond
    ``|s| + |t| <= 1``), else ``(s, t) = ((1 - |p_y|) sgn+(p_x), (1 - |p_x|) sgn+(p_y))`` (the
    lower half is folded out over the diamond edges into the four corner triangles). ``sgn+`` is
    +1 at 0 so that directions with ``x = 0`` or ``y = 0`` below the equator land on one
    definite side; the border is glued (``(1, t)`` and ``(1, -t)`` are the same direction), so
    either side would decode to the same direction.

    References
    ----------
    .. [1] E. Praun, H. Hoppe, "Spherical parametrization and remeshing", SIGGRAPH 2003.
    .. [2] T. Engelhardt, C. Dachsbacher, "Octahedron environment maps", VMV 2008.
    """
    d = _as_dirs(dirs)
    with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
        l1 = np.sum(np.abs(d), axis=-1, keepdims=True)
        p = d / l1
    px, py, pz = p[..., 0], p[..., 1], p[..., 2]
    lower = pz < 0
    s = np.where(lower, (1.0 - np.abs(py)) * _sgn_plus(px), px)
    t = np.where(lower, (1.0 - np.abs(px)) * _sgn_plus(py), py)
    st = np.stack([s, t], axis=-1)
    ok = np.isfinite(l1) & (l1 > 0)
    return np.where(ok, st, np.nan).astype(d.dtype, copy=False)


def _oct_lift(st: FloatArray) -> FloatArray:
    """Un-normalised octahedron point ``q`` of square coordinates (no domain check)."""
    s, t = st[..., 0], st[..., 1]
    z = 1.0 - np.abs(s) - np.abs(t)
    lower = z < 0
    x = np.where(lower, (1.0 - np.abs(t)) * _sgn_plus(s), s)
    y = np.where(lower, (1.0 - np.abs(s)) * _sgn_plus(t), t)
    return np.stack([x, y, z], axis=-1).astype(st.dtype, copy=False)


def _normalise(q: FloatArray) -> FloatArray:
    with np.errstate(invalid="ignore", divide="ignore"):
        return q / np.linalg.norm(q, axis=-1, keepdims=True)


def _nan_outside_square(w: FloatArray, st: FloatArray) -> FloatArray:
    inside = np.all(np.abs(st) <= 1.0, axis=-1)
    return np.where(inside[..., None], w, np.nan).astype(w.dtype, copy=False)


def oct_decode(st: npt.ArrayLike) -> FloatArray:
    """Map full-sphere octahedral square coordinates to unit directions.

    Parameters
    ----------
    st : array_like of shape (..., 2)
        ``(s, t)`` in ``[-1, 1]^2``. float32 stays float32; other dtypes become float64.

    Returns
    -------
    dirs : ndarray of shape (..., 3)
        Unit directions. Points outside ``[-1, 1]^2`` (or non-finite) give NaN; wrap them with
        the border rule first if you need them.

    Raises
    ------
    ValueError
        If the last axis of ``st`` is not of length 2.

    Notes
    -----
    ``z' = 1 - |s| - |t|``; ``q = (s, t, z')`` if ``z' >= 0``, else
    ``q = ((1 - |t|) sgn+(s), (1 - |s|) sgn+(t), z')``; ``w = q / ||q||``. Within one octahedron
    face ``w`` is a gnomonic projection, so ``d omega = ds dt / ||q||^3`` (ALGORITHMS.md 1.2).

    References
    ----------
    .. [1] T. Engelhardt, C. Dachsbacher, "Octahedron environment maps", VMV 2008.
    """
    st_ = _as_st(st)
    return _nan_outside_square(_normalise(_oct_lift(st_)), st_)


def hemioct_encode(dirs: npt.ArrayLike) -> FloatArray:
    """Map upper-hemisphere directions to hemi-octahedral square coordinates.

    Parameters
    ----------
    dirs : array_like of shape (..., 3)
        Directions with ``z >= 0`` (``-0.0`` included), not necessarily unit. float32 stays
        float32; other dtypes become float64.

    Returns
    -------
    st : ndarray of shape (..., 2)
        ``(s, t)`` in ``[-1, 1]^2``. Directions with ``z < 0`` are outside the domain and give
        NaN (they are not clamped to the horizon); so do zero-length and non-finite ones.

    Raises
    ------
    ValueError
        If the last axis of ``dirs`` is not of length 3.

    Notes
    -----
    ``p = d / (|x| + |y| + z)``, ``(s, t) = (p_x + p_y, p_x - p_y)``: the diamond
    ``|p_x| + |p_y| <= 1`` rotated by 45 degrees and scaled to fill the square. The pole +Z is
    the centre, the horizon the border, and +X, -X, +Y, -Y the corners (1, 1), (-1, -1),
    (1, -1), (-1, 1).

    References
    ----------
    .. [1] T. Engelhardt, C. Dachsbacher, "Octahedron environment maps", VMV 2008.
    """
    d = _as_dirs(dirs)
    z = d[..., 2]
    with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
        l1 = np.abs(d[..., 0]) + np.abs(d[..., 1]) + z
        px, py = d[..., 0] / l1, d[..., 1] / l1
    st = np.stack([px + py, px - py], axis=-1)
    ok = (z >= 0) & np.isfinite(l1) & (l1 > 0)
    return np.where(ok[..., None], st, np.nan).astype(d.dtype, copy=False)


def _hemioct_lift(st: FloatArray) -> FloatArray:
    """Un-normalised hemi-octahedron point ``q`` of square coordinates (no domain check)."""
    px = 0.5 * (st[..., 0] + st[..., 1])
    py = 0.5 * (st[..., 0] - st[..., 1])
    z = np.maximum(1.0 - np.abs(px) - np.abs(py), 0.0)
    return np.stack([px, py, z], axis=-1).astype(st.dtype, copy=False)


def hemioct_decode(st: npt.ArrayLike) -> FloatArray:
    """Map hemi-octahedral square coordinates to unit upper-hemisphere directions.

    Parameters
    ----------
    st : array_like of shape (..., 2)
        ``(s, t)`` in ``[-1, 1]^2``. float32 stays float32; other dtypes become float64.

    Returns
    -------
    dirs : ndarray of shape (..., 3)
        Unit directions with ``z >= 0``. Points outside ``[-1, 1]^2`` (or non-finite) give NaN.

    Raises
    ------
    ValueError
        If the last axis of ``st`` is not of length 2.

    Notes
    -----
    ``p_x = (s + t) / 2``, ``p_y = (s - t) / 2``, ``z' = 1 - |p_x| - |p_y|``,
    ``w = (p_x, p_y, z') / ||.||``. Inside the square ``z' >= 0``; it is clamped at 0 only to
    remove rounding of order 1e-17 on the border. ``d omega = ds dt / (2 ||q||^3)``.

    References
    ----------
    .. [1] T. Engelhardt, C. Dachsbacher, "Octahedron environment maps", VMV 2008.
    """
    st_ = _as_st(st)
    return _nan_outside_square(_normalise(_hemioct_lift(st_)), st_)


def st_to_texel(st: npt.ArrayLike, n: int) -> tuple[IntArray, IntArray]:
    """Texel indices ``(i, j)`` of the texels that contain square coordinates.

    Parameters
    ----------
    st : array_like of shape (..., 2)
        ``(s, t)`` square coordinates, finite.
    n : int
        Map size, a positive even integer.

    Returns
    -------
    i, j : ndarray of shape (...,), dtype intp
        Column (``s``) and row (``t``) indices, ``i = floor((s + 1) n / 2)`` clipped to
        ``[0, n - 1]`` (so ``s = 1`` belongs to the last texel); index a map as ``m[j, i]``.

    Raises
    ------
    ValueError
        If ``n`` is not a positive even integer, ``st`` is not of shape (..., 2), or it holds
        non-finite values.
    """
    n_ = _check_map_size(n)
    st_ = _as_st(st)
    if not np.all(np.isfinite(st_)):
        raise ValueError("st holds non-finite values but expected finite square coordinates")
    idx = np.clip(np.floor((st_.astype(np.float64) + 1.0) * (0.5 * n_)), 0, n_ - 1)
    idx = idx.astype(np.intp)
    return idx[..., 0], idx[..., 1]


def texel_centres_st(n: int) -> Float64Array:
    """Square coordinates of the texel centres in the ``m[j, i]`` layout.

    Parameters
    ----------
    n : int
        Map size, a positive even integer.

    Returns
    -------
    st : ndarray of shape (n, n, 2), dtype float64
        ``st[j, i] = (s_i, t_j)`` with ``s_i = -1 + (2i + 1) / n``.

    Raises
    ------
    ValueError
        If ``n`` is not a positive even integer.
    """
    n_ = _check_map_size(n)
    c = _centres_1d(n_)
    s, t = np.meshgrid(c, c, indexing="xy")
    return np.stack([s, t], axis=-1)


def oct_texel_directions(n: int) -> Float64Array:
    """Unit directions of the texel centres of an ``n x n`` full-sphere octahedral map.

    Parameters
    ----------
    n : int
        Map size, a positive even integer.

    Returns
    -------
    dirs : ndarray of shape (n, n, 3), dtype float64
        ``dirs[j, i] = oct_decode(texel_centres_st(n)[j, i])``.

    Raises
    ------
    ValueError
        If ``n`` is not a positive even integer.
    """
    return oct_decode(texel_centres_st(n)).astype(np.float64, copy=False)


def hemioct_texel_directions(n: int) -> Float64Array:
    """Unit directions of the texel centres of an ``n x n`` hemi-octahedral map.

    Parameters
    ----------
    n : int
        Map size, a positive even integer.

    Returns
    -------
    dirs : ndarray of shape (n, n, 3), dtype float64
        ``dirs[j, i] = hemioct_decode(texel_centres_st(n)[j, i])``, all with ``z > 0``.

    Raises
    ------
    ValueError
        If ``n`` is not a positive even integer.
    """
    return hemioct_decode(texel_centres_st(n)).astype(np.float64, copy=False)


# --------------------------------------------------------------------------------------------
# Exact texel solid angles
# --------------------------------------------------------------------------------------------


def _triangle_solid_angle(a: FloatArray, b: FloatArray, c: FloatArray) -> FloatArray:
    """Solid angle of geodesic triangles with unit vertices (Van Oosterom & Strackee)."""
    # a . (b x c) == a . ((b - a) x (c - a)); the differences keep it accurate for small ones.
    num = np.abs(np.sum(a * np.cross(b - a, c - a), axis=-1))
    den = 1.0 + np.sum(a * b, axis=-1) + np.sum(a * c, axis=-1) + np.sum(b * c, axis=-1)
    return 2.0 * np.arctan2(num, den)


def _quad_solid_angles(corners: FloatArray, anti_diagonal: BoolArray) -> Float64Array:
    """Solid angles of geodesic quadrilaterals from unit corners of shape (n + 1, n + 1, 3).

    ``anti_diagonal[j, i]`` selects the split along corners (i + 1, j)-(i, j + 1); otherwise the
    split is along (i, j)-(i + 1, j + 1).
    """
    c00, c10 = corners[:-1, :-1], corners[:-1, 1:]
    c01, c11 = corners[1:, :-1], corners[1:, 1:]
    anti = _triangle_solid_angle(c00, c10, c01) + _triangle_solid_angle(c11, c01, c10)
    main = _triangle_solid_angle(c00, c10, c11) + _triangle_solid_angle(c00, c11, c01)
    return np.where(anti_diagonal, anti, main)


def _quadrant_sign(n: int) -> BoolArray:
    """True for texels in the quadrants where ``s t > 0`` (shape (n, n), ``[j, i]``)."""
    c = _centres_1d(n)
    return np.asarray(np.outer(c, c) > 0)


def oct_solid_angles(n: int) -> Float64Array:
    """Exact solid angle of every texel of an ``n x n`` full-sphere octahedral map.

    Parameters
    ----------
    n : int
        Map size, a positive even integer.

    Returns
    -------
    omega : ndarray of shape (n, n), dtype float64
        Solid angle in steradians of texel ``(i, j)`` at ``omega[j, i]``; the sum is 4 pi to
        rounding (about 1e-15 relative).

    Raises
    ------
    ValueError
        If ``n`` is not a positive even integer.

    Notes
    -----
    For even ``n`` every octahedron face edge lies on texel edges (the axes and the border) or
    on texel diagonals (the fold lines ``|s| + |t| = 1``), and each face is mapped gnomonically,
    so every texel is exactly a geodesic quadrilateral with its four lifted corners as vertices.
    It is split into two geodesic triangles along the diagonal parallel to the fold line of its
    quadrant (``s + t = +-1`` where ``s t > 0``, ``s - t = +-1`` elsewhere), and each triangle's
    solid angle is taken from the Van Oosterom-Strackee formula for unit vertices ``a, b, c``:

    ``tan(Omega / 2) = |a . (b x c)| / (1 + a . b + a . c + b . c)``, evaluated with ``atan2``.

    The texel solid angles range from about ``(2/n)^2`` at the axes to ``3 sqrt(3) (2/n)^2`` at
    the face centres (the Jacobian ``1 / ||q||^3``). The midpoint rule is off by up to 19 % at
    ``n = 8`` and 1.5 % at ``n = 128`` on the fold lines, which is why it is not used.

    References
    ----------
    .. [1] A. Van Oosterom, J. Strackee, "The solid angle of a plane triangle", IEEE Trans.
       Biomed. Eng. 30(2), 1983.
    .. [2] T. Engelhardt, C. Dachsbacher, "Octahedron environment maps", VMV 2008.
    """
    n_ = _check_map_size(n)
    corners = _normalise(_oct_lift(_edges_grid(n_)))
    return _quad_solid_angles(corners, _quadrant_sign(n_))


def hemioct_solid_angles(n: int) -> Float64Array:
    """Exact solid angle of every texel of an ``n x n`` hemi-octahedral map.

    Parameters
    ----------
    n : int
        Map size, a positive even integer.

    Returns
    -------
    omega : ndarray of shape (n, n), dtype float64
        Solid angle in steradians of texel ``(i, j)`` at ``omega[j, i]``; the sum is 2 pi to
        rounding.

    Raises
    ------
    ValueError
        If ``n`` is not a positive even integer.

    Notes
    -----
    The face edges of the upper hemi-octahedron are the square's diagonals ``s = +-t``, which
    run along texel diagonals, so every texel is again a geodesic quadrilateral. It is split
    along the diagonal parallel to the face edge of its quadrant (``s = t`` where ``s t > 0``,
    ``s = -t`` elsewhere) and the two Van Oosterom-Strackee triangles are summed, as in
    :func:`oct_solid_angles`.

    References
    ----------
    .. [1] A. Van Oosterom, J. Strackee, "The solid angle of a plane triangle", IEEE Trans.
       Biomed. Eng. 30(2), 1983.
    """
    n_ = _check_map_size(n)
    corners = _normalise(_hemioct_lift(_edges_grid(n_)))
    return _quad_solid_angles(corners, ~_quadrant_sign(n_))


def _regroup(fine: Float64Array, n: int, ss: int) -> Float64Array:
    """(n ss, n ss, ...) texels of the fine map -> (n, n, ss * ss, ...) per coarse texel."""
    rest = fine.shape[2:]
    blocks = fine.reshape(n, ss, n, ss, *rest).swapaxes(1, 2)
    return blocks.reshape(n, n, ss * ss, *rest)


def oct_supersample(n: int, ss: int) -> tuple[Float64Array, Float64Array]:
    """Sub-texel directions and exact solid angles of an ``n x n`` octahedral map.

    Parameters
    ----------
    n : int
        Map size, a positive even integer.
    ss : int
        Sub-samples per texel along each axis, a positive integer.

    Returns
    -------
    dirs : ndarray of shape (n, n, ss * ss, 3), dtype float64
        ``dirs[j, i, b * ss + a]`` is the centre direction of sub-texel ``(a, b)`` of texel
        ``(i, j)`` (``a`` along ``s``, ``b`` along ``t``).
    weights : ndarray of shape (n, n, ss * ss), dtype float64
        Their exact solid angles; ``weights.sum(-1) == oct_solid_angles(n)`` to rounding.

    Raises
    ------
    ValueError
        If ``n`` is not a positive even integer or ``ss`` not a positive integer.

    Notes
    -----
    The sub-texels are the texels of the ``(n ss) x (n ss)`` map (even because ``n`` is), so
    this is :func:`oct_texel_directions` and :func:`oct_solid_angles` at ``n ss``, regrouped.
    """
    n_ = _check_map_size(n)
    ss_ = _check_positive_int(ss, "ss")
    fine = n_ * ss_
    return (
        _regroup(oct_texel_directions(fine), n_, ss_),
        _regroup(oct_solid_angles(fine), n_, ss_),
    )


def hemioct_supersample(n: int, ss: int) -> tuple[Float64Array, Float64Array]:
    """Sub-texel directions and exact solid angles of an ``n x n`` hemi-octahedral map.

    Parameters
    ----------
    n : int
        Map size, a positive even integer.
    ss : int
        Sub-samples per texel along each axis, a positive integer.

    Returns
    -------
    dirs : ndarray of shape (n, n, ss * ss, 3), dtype float64
        ``dirs[j, i, b * ss + a]`` is the centre direction of sub-texel ``(a, b)`` of texel
        ``(i, j)``.
    weights : ndarray of shape (n, n, ss * ss), dtype float64
        Their exact solid angles; ``weights.sum(-1) == hemioct_solid_angles(n)`` to rounding.

    Raises
    ------
    ValueError
        If ``n`` is not a positive even integer or ``ss`` not a positive integer.
    """
    n_ = _check_map_size(n)
    ss_ = _check_positive_int(ss, "ss")
    fine = n_ * ss_
    return (
        _regroup(hemioct_texel_directions(fine), n_, ss_),
        _regroup(hemioct_solid_angles(fine), n_, ss_),
    )


# --------------------------------------------------------------------------------------------
# Border wrapping and bilinear look-ups on the octahedral map
# --------------------------------------------------------------------------------------------


def oct_wrap_index(i: npt.ArrayLike, j: npt.ArrayLike, n: int) -> tuple[IntArray, IntArray]:
    """Map texel indices just outside an octahedral map to the texels they denote.

    Parameters
    ----------
    i, j : array_like of int
        Column and row indices, broadcastable against each other, each in ``[-n, 2n)``.
    n : int
        Map size, a positive even integer.

    Returns
    -------
    i, j : ndarray of dtype intp
        Indices in ``[0, n)``; in-range pairs are returned unchanged.

    Raises
    ------
    ValueError
        If ``n`` is not a positive even integer, the indices are not integers, or any lies
        outside ``[-n, 2n)``.

    Notes
    -----
    The square's border is glued to itself: ``(s, t)`` with ``s > 1`` is ``(2 - s, -t)``, with
    ``s < -1`` it is ``(-2 - s, -t)``, and the same with ``s`` and ``t`` swapped. On indices: an
    offending index is mirrored (``i -> -1 - i`` if ``i < 0``, ``i -> 2n - 1 - i`` if
    ``i >= n``) and the other one flipped (``j -> n - 1 - j``); if both are out of range both
    rules apply, so the corner ``(n, n)`` maps to ``(0, 0)``. The plane is tiled by 180-degree
    rotations of the square about its edge midpoints (Praun & Hoppe 2003).
    """
    n_ = _check_map_size(n)
    ii, jj = np.broadcast_arrays(np.asarray(i), np.asarray(j))
    if not (np.issubdtype(ii.dtype, np.integer) and np.issubdtype(jj.dtype, np.integer)):
        raise ValueError(f"i.dtype={ii.dtype}, j.dtype={jj.dtype} but expected integer indices")
    ii, jj = ii.astype(np.intp), jj.astype(np.intp)
    if np.any((ii < -n_) | (ii >= 2 * n_) | (jj < -n_) | (jj >= 2 * n_)):
        raise ValueError(f"indices outside [{-n_}, {2 * n_}) but expected neighbours of the map")
    i_out = (ii < 0) | (ii >= n_)
    j_out = (jj < 0) | (jj >= n_)
    i_m = np.where(ii < 0, -1 - ii, np.where(ii >= n_, 2 * n_ - 1 - ii, ii))
    j_m = np.where(jj < 0, -1 - jj, np.where(jj >= n_, 2 * n_ - 1 - jj, jj))
    i_new = np.where(j_out, n_ - 1 - i_m, i_m)
    j_new = np.where(i_out, n_ - 1 - j_m, j_m)
    return i_new.astype(np.intp), j_new.astype(np.intp)


def _check_square_map(map_: npt.ArrayLike, name: str) -> tuple[FloatArray, int]:
    arr = _as_float(map_)
    if arr.ndim not in (2, 3) or arr.shape[0] != arr.shape[1]:
        raise ValueError(f"{name}.shape={arr.shape} but expected (n, n) or (n, n, C)")
    return arr, _check_map_size(arr.shape[0], f"{name}.shape[0]")


def oct_bilinear(map_: npt.ArrayLike, dirs: npt.ArrayLike) -> Float64Array:
    """Bilinear look-up of an octahedral map, seamless across its glued border.

    Parameters
    ----------
    map_ : array_like of shape (n, n) or (n, n, C)
        Values at the texel centres, ``map_[j, i]``; ``n`` a positive even integer.
    dirs : array_like of shape (..., 3)
        Look-up directions, finite and non-zero, not necessarily unit.

    Returns
    -------
    values : ndarray of shape (...,) or (..., C), dtype float64

    Raises
    ------
    ValueError
        If ``map_`` is not square with even size, ``dirs`` is not of shape (..., 3), or it holds
        zero-length or non-finite directions.

    Notes
    -----
    The direction is encoded to ``(s, t)``, taken to continuous texel coordinates
    ``x = (s + 1) n / 2 - 1/2`` (texel centres at integers), and the four taps
    ``(floor(x) + {0, 1}, floor(y) + {0, 1})`` are weighted bilinearly. Taps outside the map
    (at most one texel out) are mapped by :func:`oct_wrap_index`, so the interpolant is
    continuous across the border and around the -Z corners. It reproduces the texel values at
    the texel centres.
    """
    m, n = _check_square_map(map_, "map_")
    d = _as_dirs(dirs)
    _check_finite_nonzero(d)
    st = oct_encode(d).astype(np.float64)
    x = (st[..., 0] + 1.0) * (0.5 * n) - 0.5
    y = (st[..., 1] + 1.0) * (0.5 * n) - 0.5
    x0, y0 = np.floor(x), np.floor(y)
    fx, fy = x - x0, y - y0
    i0, j0 = x0.astype(np.intp), y0.astype(np.intp)
    mf = m.astype(np.float64, copy=False)
    if m.ndim == 3:
        fx, fy = fx[..., None], fy[..., None]

    def tap(di: int, dj: int) -> Float64Array:
        ii, jj = oct_wrap_index(i0 + di, j0 + dj, n)
        return np.asarray(mf[jj, ii])

    top = tap(0, 0) * (1.0 - fx) + tap(1, 0) * fx
    bottom = tap(0, 1) * (1.0 - fx) + tap(1, 1) * fx
    return np.asarray(top * (1.0 - fy) + bottom * fy)


# --------------------------------------------------------------------------------------------
# Lat-long (equirectangular) maps
# --------------------------------------------------------------------------------------------


def latlong_directions(h: int, w: int) -> Float64Array:
    """Unit directions of the pixel centres of an ``h x w`` lat-long map.

    Parameters
    ----------
    h, w : int
        Height and width in pixels, ``w == 2 h``.

    Returns
    -------
    dirs : ndarray of shape (h, w, 3), dtype float64
        ``dirs[r, c] = (sin th cos ph, sin th sin ph, cos th)`` with ``th = pi (r + 0.5) / h``
        and ``ph = 2 pi (c + 0.5) / w``.

    Raises
    ------
    ValueError
        If ``h`` or ``w`` is not a positive integer or ``w != 2 h``.
    """
    h_, w_ = _check_latlong_size(h, w)
    theta = np.pi * (np.arange(h_) + 0.5) / h_
    phi = 2.0 * np.pi * (np.arange(w_) + 0.5) / w_
    st, ct = np.sin(theta)[:, None], np.cos(theta)[:, None]
    x = st * np.cos(phi)[None, :]
    y = st * np.sin(phi)[None, :]
    z = np.broadcast_to(ct, (h_, w_))
    return np.stack([x, y, z], axis=-1)


def direction_to_latlong(dirs: npt.ArrayLike, h: int, w: int) -> tuple[Float64Array, Float64Array]:
    """Continuous lat-long pixel coordinates of directions.

    Parameters
    ----------
    dirs : array_like of shape (..., 3)
        Directions, not necessarily unit.
    h, w : int
        Height and width of the lat-long map, ``w == 2 h``.

    Returns
    -------
    u : ndarray of shape (...,), dtype float64
        Column coordinate in ``[0, w)``; pixel ``c`` spans ``[c, c + 1)``.
    v : ndarray of shape (...,), dtype float64
        Row coordinate in ``[0, h]``; row 0 is +Z. Zero-length or non-finite directions give
        NaN in both.

    Raises
    ------
    ValueError
        If ``dirs`` is not of shape (..., 3), or ``h, w`` are not positive with ``w == 2 h``.

    Notes
    -----
    ``u = w (atan2(y, x) / (2 pi) mod 1)``, ``v = h acos(z / |d|) / pi``; the polar angle is
    evaluated as ``atan2(hypot(x, y), z)``, which equals ``acos(z / |d|)`` but keeps full
    precision near the poles.
    """
    h_, w_ = _check_latlong_size(h, w)
    d = _as_dirs(dirs).astype(np.float64, copy=False)
    x, y, z = d[..., 0], d[..., 1], d[..., 2]
    u = w_ * np.mod(np.arctan2(y, x) / (2.0 * np.pi), 1.0)
    u = np.where(u >= w_, 0.0, u)  # mod of a tiny negative number can round up to 1
    v = h_ * np.arctan2(np.hypot(x, y), z) / np.pi
    bad = ~np.all(np.isfinite(d), axis=-1) | np.all(d == 0, axis=-1)
    return np.where(bad, np.nan, u), np.where(bad, np.nan, v)


def latlong_solid_angles(h: int, w: int) -> Float64Array:
    """Exact solid angle of every pixel of an ``h x w`` lat-long map.

    Parameters
    ----------
    h, w : int
        Height and width in pixels, ``w == 2 h``.

    Returns
    -------
    omega : ndarray of shape (h, w), dtype float64
        Solid angle of pixel ``(r, c)``; the sum is 4 pi to rounding.

    Raises
    ------
    ValueError
        If ``h`` or ``w`` is not a positive integer or ``w != 2 h``.

    Notes
    -----
    ``omega_r = 2 pi / w (cos th_r - cos th_{r+1})`` with ``th_r = pi r / h``, evaluated as
    ``2 sin((th_r + th_{r+1}) / 2) sin(pi / (2 h))`` to avoid cancellation.
    """
    h_, w_ = _check_latlong_size(h, w)
    mid = np.pi * (np.arange(h_) + 0.5) / h_
    band = 2.0 * np.sin(mid) * np.sin(0.5 * np.pi / h_)
    return np.broadcast_to((2.0 * np.pi / w_) * band[:, None], (h_, w_)).copy()


def _check_latlong_image(img: npt.ArrayLike) -> FloatArray:
    arr = _as_float(img)
    if arr.ndim not in (2, 3):
        raise ValueError(f"img.shape={arr.shape} but expected (H, W) or (H, W, C)")
    _check_latlong_size(arr.shape[0], arr.shape[1])
    return arr


def latlong_bilinear(img: npt.ArrayLike, dirs: npt.ArrayLike) -> Float64Array:
    """Bilinear look-up of a lat-long map, wrapping in ``u`` and clamping in ``v``.

    Parameters
    ----------
    img : array_like of shape (H, W) or (H, W, C)
        Lat-long map with ``W == 2 H``, values at the pixel centres.
    dirs : array_like of shape (..., 3)
        Look-up directions, finite and non-zero, not necessarily unit.

    Returns
    -------
    values : ndarray of shape (...,) or (..., C), dtype float64

    Raises
    ------
    ValueError
        If ``img`` does not have the shape of a lat-long map, ``dirs`` is not of shape
        (..., 3), or it holds zero-length or non-finite directions.

    Notes
    -----
    With ``(u, v)`` from :func:`direction_to_latlong`, the taps are the pixels around
    ``(u - 1/2, v - 1/2)``; columns wrap modulo ``W`` (the seam at ``u = 0`` is continuous) and
    rows are clamped to ``[0, H - 1]`` (within half a pixel of a pole the nearest row is used).
    """
    im = _check_latlong_image(img)
    h, w = im.shape[0], im.shape[1]
    d = _as_dirs(dirs)
    _check_finite_nonzero(d)
    u, v = direction_to_latlong(d, h, w)
    x, y = u - 0.5, v - 0.5
    x0, y0 = np.floor(x), np.floor(y)
    fx, fy = x - x0, y - y0
    c0 = np.mod(x0.astype(np.intp), w)
    c1 = np.mod(c0 + 1, w)
    r0 = np.clip(y0.astype(np.intp), 0, h - 1)
    r1 = np.clip(y0.astype(np.intp) + 1, 0, h - 1)
    imf = im.astype(np.float64, copy=False)
    if im.ndim == 3:
        fx, fy = fx[..., None], fy[..., None]
    top = imf[r0, c0] * (1.0 - fx) + imf[r0, c1] * fx
    bottom = imf[r1, c0] * (1.0 - fx) + imf[r1, c1] * fx
    return np.asarray(top * (1.0 - fy) + bottom * fy)


# latlong_to_oct: the finest sub-texel grid it builds, and the sub-texels evaluated at a time.
_MAX_FINE = 4096
_BAND_SAMPLES = 1 << 20


def _latlong_block_mean(im: FloatArray, f: int) -> Float64Array:
    """Solid-angle-weighted means of the ``f x f`` pixel blocks of a lat-long map."""
    h, w = im.shape[0], im.shape[1]
    omega = latlong_solid_angles(h, w)
    rest = im.shape[2:]
    weighted = (im.astype(np.float64) * omega.reshape(h, w, *(1,) * len(rest))).reshape(
        h // f, f, w // f, f, *rest
    )
    total = omega.reshape(h // f, f, w // f, f).sum(axis=(1, 3))
    return np.asarray(weighted.sum(axis=(1, 3)) / total.reshape(*total.shape, *(1,) * len(rest)))


def latlong_to_oct(img: npt.ArrayLike, n: int, ss: int = 4) -> Float64Array:
    """Resample a lat-long map to texel-mean radiance on an octahedral map.

    Parameters
    ----------
    img : array_like of shape (H, W, C) or (H, W)
        Lat-long map with ``W == 2 H`` (linear radiance, world frame).
    n : int
        Octahedral map size, a positive even integer.
    ss : int, default 4
        Least sub-samples per texel along each axis (more where the lat-long map is finer).

    Returns
    -------
    m : ndarray of shape (n, n, C) or (n, n), dtype float64
        ``m[j, i]`` is the solid-angle-weighted mean of :func:`latlong_bilinear` over the
        sub-texels of texel ``(i, j)`` (:func:`oct_supersample`), i.e. an estimate of the mean
        radiance over the texel. A constant map stays that constant.

    Raises
    ------
    ValueError
        If ``img`` is not a lat-long map, ``n`` not a positive even integer or ``ss`` not a
        positive integer.

    Notes
    -----
    The sub-texels must be finer than the map's pixels, or a small bright source (a sun or a
    lamp in one pixel) is counted by however many sub-texel centres happen to fall near it:
    with a fixed 4 x 4 the power of a 128 x 256 probe whose brightest pixel holds most of it
    came out 11.6 % high at ``n = 32`` (grace, docs/benchmarks.md, "Eighteenth session"). So a
    map much finer than ``4 n`` rows is first averaged over ``f x f`` pixel blocks (the largest
    ``f`` dividing ``H`` that leaves at least ``4 n`` rows; solid-angle weighted, so the power
    is kept exactly), and then each texel takes ``max(ss, ceil(8 H' / n))`` sub-samples a side
    (``H'`` the rows left), about 32 per pixel, capped at ``4096 / n``: a single bright pixel's
    power is then kept to 0.3 % (tests/test_sphere.py), where 3 H' / n kept it to 3.3 %.
    """
    im = _check_latlong_image(img)
    n_ = _check_map_size(n)
    ss_ = _check_positive_int(ss, "ss")
    h = im.shape[0]
    f = max(d for d in range(1, h // (4 * n_) + 1) if h % d == 0) if h >= 8 * n_ else 1
    if f > 1:
        im = _latlong_block_mean(im, f)
    rows = im.shape[0]
    ss_eff = max(ss_, min(math.ceil(8 * rows / n_), max(1, _MAX_FINE // n_)))
    fine = n_ * ss_eff
    omega = oct_solid_angles(fine)
    centres = _centres_1d(fine)
    channels = im.shape[2:]
    out = np.zeros((n_, n_, *channels))
    band = ss_eff * max(1, _BAND_SAMPLES // (fine * ss_eff))  # whole texel rows per band
    for r0 in range(0, fine, band):
        r1 = min(fine, r0 + band)
        s_, t_ = np.meshgrid(centres, centres[r0:r1], indexing="xy")
        dirs = oct_decode(np.stack([s_, t_], axis=-1))
        weighted = latlong_bilinear(im, dirs) * omega[r0:r1].reshape(
            r1 - r0, fine, *(1,) * len(channels)
        )
        k = (r1 - r0) // ss_eff
        blocks = weighted.reshape(k, ss_eff, n_, ss_eff, *channels).sum(axis=(1, 3))
        out[r0 // ss_eff : r0 // ss_eff + k] = blocks
    total = _regroup(omega, n_, ss_eff).sum(axis=-1)
    return np.asarray(out / total.reshape(n_, n_, *(1,) * len(channels)))


def oct_to_latlong(m: npt.ArrayLike, h: int, w: int, ss: int = 2) -> Float64Array:
    """Resample an octahedral map to pixel-mean values on a lat-long map.

    Parameters
    ----------
    m : array_like of shape (n, n, C) or (n, n)
        Octahedral map (texel-centre values, world frame), ``n`` a positive even integer.
    h, w : int
        Height and width of the lat-long map, ``w == 2 h``.
    ss : int, default 2
        Sub-samples per pixel along each axis.

    Returns
    -------
    img : ndarray of shape (h, w, C) or (h, w), dtype float64
        ``img[r, c]`` is the mean of :func:`oct_bilinear` over the centres of the ``ss x ss``
        sub-pixels of pixel ``(r, c)`` (the pixels of the ``(h ss) x (w ss)`` lat-long map),
        weighted by their exact solid angles so that it estimates the pixel's mean radiance.

    Raises
    ------
    ValueError
        If ``m`` is not a square map of even size, ``h, w`` not positive with ``w == 2 h``, or
        ``ss`` not a positive integer.
    """
    mm, _ = _check_square_map(m, "m")
    h_, w_ = _check_latlong_size(h, w)
    ss_ = _check_positive_int(ss, "ss")
    dirs = latlong_directions(h_ * ss_, w_ * ss_)
    weights = latlong_solid_angles(h_ * ss_, w_ * ss_)
    dirs = dirs.reshape(h_, ss_, w_, ss_, 3).swapaxes(1, 2).reshape(h_, w_, ss_ * ss_, 3)
    weights = weights.reshape(h_, ss_, w_, ss_).swapaxes(1, 2).reshape(h_, w_, ss_ * ss_)
    values = oct_bilinear(mm, dirs)
    wsum = weights.sum(axis=-1)
    if mm.ndim == 3:
        return np.einsum("rwk,rwkc->rwc", weights, values) / wsum[..., None]
    return np.einsum("rwk,rwk->rw", weights, values) / wsum


# --------------------------------------------------------------------------------------------
# Local shading frames
# --------------------------------------------------------------------------------------------


def local_frames(normals: npt.ArrayLike) -> tuple[Float64Array, BoolArray]:
    """Orthonormal ``local_from_world`` frames whose third axis is the normal.

    Parameters
    ----------
    normals : array_like of shape (n, 3)
        Surface normals in the world frame, not necessarily unit.

    Returns
    -------
    frames : ndarray of shape (n, 3, 3), dtype float64
        Rows ``tangent, bitangent, normal`` of a right-handed orthonormal basis (determinant
        +1), so that ``vec_in_local = frames[k] @ vec_in_world``. Identity where not valid.
    valid : ndarray of shape (n,), dtype bool
        False where the normal is not finite or its norm is below 1e-12.

    Raises
    ------
    ValueError
        If ``normals`` is not of shape (n, 3).

    Notes
    -----
    After normalising ``n``, with ``sigma = copysign(1, n_z)``, ``a = -1 / (sigma + n_z)`` and
    ``b = n_x n_y a``, the tangent is ``(1 + sigma n_x^2 a, sigma b, -sigma n_x)`` and the
    bitangent ``(b, sigma + n_y^2 a, -n_y)``: branchless and continuous except across
    ``n_z = 0``, with no loss of precision near ``n_z = -1``.

    References
    ----------
    .. [1] T. Duff, J. Burgess, P. Christensen, C. Hery, A. Kensler, M. Liani, R. Villemin,
       "Building an orthonormal basis, revisited", JCGT 6(1), 2017.
    """
    nrm = np.asarray(normals, dtype=np.float64)
    if nrm.ndim != 2 or nrm.shape[1] != 3:
        raise ValueError(f"normals.shape={nrm.shape} but expected (n, 3)")
    with np.errstate(invalid="ignore", over="ignore"):
        length = np.linalg.norm(nrm, axis=1)
        valid = np.all(np.isfinite(nrm), axis=1) & np.isfinite(length)
        valid &= length >= _MIN_NORMAL_NORM
    unit = np.where(valid[:, None], nrm / np.where(valid, length, 1.0)[:, None], 0.0)
    unit[~valid] = (0.0, 0.0, 1.0)
    x, y, z = unit[:, 0], unit[:, 1], unit[:, 2]
    sigma = np.copysign(1.0, z)
    a = -1.0 / (sigma + z)
    b = x * y * a
    tangent = np.stack([1.0 + sigma * x * x * a, sigma * b, -sigma * x], axis=-1)
    bitangent = np.stack([b, sigma + y * y * a, -y], axis=-1)
    frames = np.stack([tangent, bitangent, unit], axis=1)
    return frames, valid


def _check_frames_vecs(
    frames: npt.ArrayLike, vecs: npt.ArrayLike
) -> tuple[Float64Array, Float64Array]:
    f = np.asarray(frames, dtype=np.float64)
    v = np.asarray(vecs, dtype=np.float64)
    if f.ndim != 3 or f.shape[1:] != (3, 3):
        raise ValueError(f"frames.shape={f.shape} but expected (n, 3, 3)")
    if v.shape != (f.shape[0], 3):
        raise ValueError(f"vecs.shape={v.shape} but expected ({f.shape[0]}, 3)")
    return f, v


def to_local(frames: npt.ArrayLike, vecs: npt.ArrayLike) -> Float64Array:
    """Rotate world-frame vectors into the local frames: ``frames[k] @ vecs[k]``.

    Parameters
    ----------
    frames : array_like of shape (n, 3, 3)
        ``local_from_world`` frames from :func:`local_frames`.
    vecs : array_like of shape (n, 3)
        One world-frame vector per frame.

    Returns
    -------
    vecs_in_local : ndarray of shape (n, 3), dtype float64

    Raises
    ------
    ValueError
        If the shapes are not (n, 3, 3) and (n, 3) with the same ``n``.
    """
    f, v = _check_frames_vecs(frames, vecs)
    return np.asarray(np.einsum("kij,kj->ki", f, v))


def to_world(frames: npt.ArrayLike, vecs: npt.ArrayLike) -> Float64Array:
    """Rotate local-frame vectors back to the world frame: ``frames[k].T @ vecs[k]``.

    Parameters
    ----------
    frames : array_like of shape (n, 3, 3)
        ``local_from_world`` frames from :func:`local_frames` (orthonormal).
    vecs : array_like of shape (n, 3)
        One local-frame vector per frame.

    Returns
    -------
    vecs_in_world : ndarray of shape (n, 3), dtype float64

    Raises
    ------
    ValueError
        If the shapes are not (n, 3, 3) and (n, 3) with the same ``n``.
    """
    f, v = _check_frames_vecs(frames, vecs)
    return np.asarray(np.einsum("kji,kj->ki", f, v))
