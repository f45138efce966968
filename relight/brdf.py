"""Basis BRDFs and their slices on the (hemi-)octahedral maps.

Pure numpy kernels, no I/O apart from :func:`basis_from_merl` reading a small CSV table
(ALGORITHMS.md sections 4.6, 5.1, 5.2 and 6).

Conventions, stated once here:

* **Local frame** z = surface normal; ``wo`` is the view (outgoing) direction and ``wi`` the
  light (incoming) direction, both pointing away from the surface. Every BRDF is 0 when
  ``wi.z <= 0`` or ``wo.z <= 0``. Values are BRDF values (per steradian), without the cosine.
* **Lobes** are frozen dataclasses that share the :class:`Lobe` protocol: ``name``,
  ``eval(wi, wo)``, ``eval_cosines(cos_i, cos_o, cos_io)``, ``directional_albedo(wo)`` and
  ``support(cut)``. All lobes here are isotropic, so the value depends only on the three
  cosines ``cos_i = n . wi``, ``cos_o = n . wo`` and ``cos_io = wi . wo``: this is what lets
  :func:`world_slices` evaluate them in the world frame without rotating directions.
* **Slices** ``tau_b[k]`` are integrals over texel ``k`` of ``f_b(w, wo) max(0, n . w) dw``
  (cosine included, exact sub-texel solid angles folded in), so a product with lighting and
  visibility is a plain sum over texels (ALGORITHMS.md 3.1, 5.1, 6.4). Map layout
  ``m[j, i]`` as in :mod:`relight.sphere`.
* **Basis weights** of the normalised lobes are "specular albedos": Lambert is ``1 / pi``
  (its weight is the diffuse albedo), Phong and Lafortune lobes have a directional albedo of
  at most 1 that reaches 1 at their peak view, and Cook-Torrance carries ``F`` (so its
  overall scale, the basis weight, is ``k_s``).
"""

from __future__ import annotations

import csv
import enum
import functools
import math
import os
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

import numpy as np
import numpy.typing as npt
from numpy.polynomial.legendre import leggauss

from relight import sphere

__all__ = [
    "BRDFBasis",
    "CookTorrance",
    "Lafortune",
    "Lambert",
    "Lobe",
    "LobeSupport",
    "MerlClusters",
    "MerlShape",
    "Phong",
    "SliceOptions",
    "basis_from_merl",
    "beckmann_distribution",
    "cosine_lobe_integral",
    "default_basis",
    "fresnel_dielectric",
    "fresnel_schlick",
    "read_merl_lafortune",
    "tabulate_slice",
    "vcavity_geometry",
    "world_slices",
]

FloatArray = npt.NDArray[np.floating[Any]]
Float64Array = npt.NDArray[np.float64]
Float32Array = npt.NDArray[np.float32]
IntArray = npt.NDArray[np.intp]
BoolArray = npt.NDArray[np.bool_]

# Worst-case energy error of a lobe of angular width sigma sampled at sub-texel centres with
# angular spacing h is about _ERROR_CONSTANT h^2 / sigma (measured; it peaks where the lobe sits
# on a kink of the map's Jacobian: the pole of the hemi-octahedral map, the axis meridians
# and the equator of the octahedral map).
_ERROR_CONSTANT = 0.07
# Within this many lobe widths of the axis (plus a texel) a windowed lobe gets its fine
# sub-sampling; beyond, where a cosine lobe holds exp(-CORE^2 / 2) ~ 1 % of its energy, the
# base one.
_CORE_SIGMAS = 3.0
# Power lobes sharper than this are windowed in float64 even by the float32 engine.
_F32_EXPONENT = 2000.0
# A lobe whose cut-off cone covers more than this fraction of the map is evaluated densely.
_MAX_WINDOW_FRACTION = 0.5
# Elements (samples x sub-directions x rows) per chunk of the slice engine.
_CHUNK_ELEMENTS = 1 << 21
# Threads of the slice engine when ``SliceOptions.workers`` is None.
_MAX_WORKERS = 8
# Grid of view angles for the numerical maximum of a Lafortune lobe's albedo.
_NORMALISER_GRID = 257
# Half-vector quadrature of the Cook-Torrance albedo: (u, phi) midpoints.
_CT_ALBEDO_NU = 256
_CT_ALBEDO_NPHI = 128
# Gauss-Legendre nodes per piece of the 1D cosine-lobe integral.
_GL_NODES = 64
_GL_X, _GL_W = leggauss(_GL_NODES)
# The 1D cosine-lobe integral runs over s = -(N + 1) ln(u) in [0, _S_MAX] (e^-60 ~ 1e-26).
_S_MAX = 60.0


# --------------------------------------------------------------------------------------------
# Validation helpers
# --------------------------------------------------------------------------------------------


def _check_real(value: object, name: str, *, low: float, strict: bool = True) -> float:
    """``value`` as a finite float ``> low`` (or ``>= low`` when not strict)."""
    if isinstance(value, bool) or not isinstance(value, int | float | np.integer | np.floating):
        raise TypeError(f"{name}={value!r} but expected a real number")
    v = float(value)
    ok = math.isfinite(v) and (v > low if strict else v >= low)
    if not ok:
        rel = ">" if strict else ">="
        raise ValueError(f"{name}={value!r} but expected a finite number {rel} {low:g}")
    return v


def _check_int(value: object, name: str, *, low: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < low:
        raise ValueError(f"{name}={value!r} but expected an integer >= {low}")
    return int(value)


def _as_float_array(x: npt.ArrayLike) -> FloatArray:
    arr = np.asarray(x)
    if arr.dtype not in (np.float32, np.float64):
        arr = arr.astype(np.float64)
    return arr


def _as_dirs(dirs: npt.ArrayLike, name: str) -> FloatArray:
    arr = _as_float_array(dirs)
    if arr.ndim == 0 or arr.shape[-1] != 3:
        raise ValueError(f"{name}.shape={arr.shape} but expected (..., 3)")
    return arr


def _unit(d: FloatArray) -> tuple[FloatArray, BoolArray]:
    """Unit vectors and a mask of the finite, non-zero input vectors (others become +z)."""
    with np.errstate(invalid="ignore", over="ignore"):
        length = np.linalg.norm(d, axis=-1)
        ok = np.all(np.isfinite(d), axis=-1) & np.isfinite(length) & (length > 0)
    safe = np.where(ok, length, 1.0)
    u = np.where(ok[..., None], d / safe[..., None], np.array([0.0, 0.0, 1.0], dtype=d.dtype))
    return u.astype(d.dtype, copy=False), ok


def _cosines(
    wi: npt.ArrayLike, wo: npt.ArrayLike
) -> tuple[FloatArray, FloatArray, FloatArray, BoolArray]:
    """``cos_i, cos_o, cos_io`` of broadcast unit directions, and the validity mask."""
    a = _as_dirs(wi, "wi")
    b = _as_dirs(wo, "wo")
    try:
        shape = np.broadcast_shapes(a.shape, b.shape)
    except ValueError:
        raise ValueError(
            f"wi.shape={a.shape} and wo.shape={b.shape} but expected shapes that broadcast"
        ) from None
    dtype = np.result_type(a.dtype, b.dtype)
    ua, oka = _unit(np.broadcast_to(a, shape).astype(dtype, copy=False))
    ub, okb = _unit(np.broadcast_to(b, shape).astype(dtype, copy=False))
    cos_io = np.asarray(np.einsum("...d,...d->...", ua, ub))
    return ua[..., 2], ub[..., 2], cos_io, oka & okb


# --------------------------------------------------------------------------------------------
# Micro-facet terms and the cosine-lobe integral
# --------------------------------------------------------------------------------------------


def beckmann_distribution(cos_h: npt.ArrayLike, roughness: float) -> FloatArray:
    """Beckmann micro-facet distribution ``D(h)``, normalised with the ``n . h`` factor.

    Parameters
    ----------
    cos_h : array_like of shape (...)
        ``n . h``, the cosine between the half vector and the normal.
    roughness : float
        Beckmann roughness ``m > 0`` (the RMS slope of the micro-facets).

    Returns
    -------
    d : ndarray of shape (...)
        ``D(h)`` per steradian; 0 where ``cos_h <= 0``. float32 stays float32, anything else
        becomes float64.

    Raises
    ------
    ValueError
        If ``roughness`` is not a finite positive number.

    Notes
    -----
    ``D(h) = exp(-tan^2 theta_h / m^2) / (pi m^2 cos^4 theta_h)``. With ``t = tan^2 theta_h /
    m^2`` one has ``D(h) (n . h) d omega_h = exp(-t) dt dphi / (2 pi)``, so
    ``int D(h) (n . h) d omega_h = 1`` over the hemisphere (ALGORITHMS.md 6.3).

    References
    ----------
    .. [1] P. Beckmann, A. Spizzichino, "The scattering of electromagnetic waves from rough
       surfaces", Pergamon, 1963.
    .. [2] R. L. Cook, K. E. Torrance, "A reflectance model for computer graphics", ACM TOG
       1(1), 1982.
    """
    m = _check_real(roughness, "roughness", low=0.0)
    c = _as_float_array(cos_h)
    return _beckmann(c, m)


def _beckmann(c: FloatArray, m: float) -> FloatArray:
    dt = c.dtype
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        c2 = c * c
        tan2 = (1.0 - c2) / c2
        d = np.exp(-tan2 / (m * m)) / (np.pi * m * m * c2 * c2)
    return np.where(c > 0, d, 0.0).astype(dt, copy=False)


def fresnel_dielectric(cos_theta: npt.ArrayLike, eta: float) -> FloatArray:
    """Exact unpolarised Fresnel reflectance of a dielectric interface.

    Parameters
    ----------
    cos_theta : array_like of shape (...)
        Cosine of the angle of incidence, in ``[0, 1]`` (values are clipped to it).
    eta : float
        Relative index of refraction ``eta = n_inside / n_outside > 0``.

    Returns
    -------
    f : ndarray of shape (...)
        Reflectance in ``[0, 1]``; 1 under total internal reflection (``eta < 1``). float32
        stays float32, anything else becomes float64.

    Raises
    ------
    ValueError
        If ``eta`` is not a finite positive number.

    Notes
    -----
    With ``c = cos theta`` and ``g = sqrt(eta^2 - 1 + c^2)`` (ALGORITHMS.md 6.3)::

        F = 1/2 (g - c)^2 / (g + c)^2 [1 + ((c (g + c) - 1) / (c (g - c) + 1))^2]

    ``F(1) = ((eta - 1) / (eta + 1))^2`` and ``F(0) = 1``.

    References
    ----------
    .. [1] R. L. Cook, K. E. Torrance, "A reflectance model for computer graphics", ACM TOG
       1(1), 1982.
    """
    e = _check_real(eta, "eta", low=0.0)
    c = _as_float_array(cos_theta)
    return _fresnel(c, e)


def _fresnel(c: FloatArray, eta: float) -> FloatArray:
    dt = c.dtype
    c = np.clip(c, 0.0, 1.0)
    g2 = eta * eta - 1.0 + c * c
    tir = g2 <= 0
    g = np.sqrt(np.maximum(g2, 0.0))
    with np.errstate(divide="ignore", invalid="ignore"):
        a = (g - c) / (g + c)
        b = (c * (g + c) - 1.0) / (c * (g - c) + 1.0)
        f = 0.5 * a * a * (1.0 + b * b)
    f = np.where(tir | ~np.isfinite(f), 1.0, np.clip(f, 0.0, 1.0))
    return f.astype(dt, copy=False)


def fresnel_schlick(cos_theta: npt.ArrayLike, eta: float) -> FloatArray:
    """Schlick's approximation to :func:`fresnel_dielectric`.

    Parameters
    ----------
    cos_theta : array_like of shape (...)
        Cosine of the angle of incidence, clipped to ``[0, 1]``.
    eta : float
        Relative index of refraction, finite and positive.

    Returns
    -------
    f : ndarray of shape (...)
        ``F0 + (1 - F0) (1 - c)^5`` with ``F0 = ((eta - 1) / (eta + 1))^2``.

    Raises
    ------
    ValueError
        If ``eta`` is not a finite positive number.

    References
    ----------
    .. [1] C. Schlick, "An inexpensive BRDF model for physically-based rendering", Computer
       Graphics Forum 13(3), 1994.
    """
    e = _check_real(eta, "eta", low=0.0)
    c = np.clip(_as_float_array(cos_theta), 0.0, 1.0)
    f0 = ((e - 1.0) / (e + 1.0)) ** 2
    return (f0 + (1.0 - f0) * (1.0 - c) ** 5).astype(c.dtype, copy=False)


def vcavity_geometry(
    cos_i: npt.ArrayLike, cos_o: npt.ArrayLike, cos_h: npt.ArrayLike, cos_oh: npt.ArrayLike
) -> FloatArray:
    """Torrance-Sparrow V-cavity shadowing and masking term ``G``.

    Parameters
    ----------
    cos_i, cos_o, cos_h, cos_oh : array_like, broadcastable
        ``n . wi``, ``n . wo``, ``n . h`` and ``wo . h`` (``= wi . h``).

    Returns
    -------
    g : ndarray
        ``min(1, 2 (n.h)(n.wo) / (wo.h), 2 (n.h)(n.wi) / (wo.h))``, clipped to ``[0, 1]``;
        0 where ``wo . h <= 0``.

    Notes
    -----
    Symmetric in ``wi`` and ``wo``, so the Cook-Torrance BRDF is reciprocal.

    References
    ----------
    .. [1] K. E. Torrance, E. M. Sparrow, "Theory for off-specular reflection from roughened
       surfaces", JOSA 57(9), 1967.
    """
    ci, co, ch, coh = (_as_float_array(x) for x in (cos_i, cos_o, cos_h, cos_oh))
    return _vcavity(ci, co, ch, coh)


def _vcavity(ci: FloatArray, co: FloatArray, ch: FloatArray, coh: FloatArray) -> FloatArray:
    with np.errstate(divide="ignore", invalid="ignore"):
        g = np.minimum(2.0 * ch * np.minimum(ci, co) / coh, 1.0)
    return np.where(coh > 0, np.clip(g, 0.0, 1.0), 0.0)


def cosine_lobe_integral(exponent: float, cos_axis: npt.ArrayLike) -> Float64Array:
    """Cosine-weighted integral of a clipped cosine-power lobe over the upper hemisphere.

    Parameters
    ----------
    exponent : float
        Lobe exponent ``N > 0``.
    cos_axis : array_like of shape (...)
        ``z`` component of the unit lobe axis ``a`` (the cosine of its angle to the normal);
        any value in ``[-1, 1]``.

    Returns
    -------
    integral : ndarray of shape (...), dtype float64
        ``I(N, a) = int_{z > 0} max(0, w . a)^N max(0, w . z) d omega``. ``I = 2 pi / (N + 2)``
        for ``a = z``.

    Raises
    ------
    ValueError
        If ``exponent`` is not a finite positive number.

    Notes
    -----
    In the lobe's own frame ``w = (sin alpha cos phi, sin alpha sin phi, cos alpha)``, with
    ``u = cos alpha``, ``A = u cos theta_a`` and ``B = sqrt(1 - u^2) sin theta_a``, the azimuthal
    integral of ``max(0, A + B cos phi)`` is closed-form: ``2 pi A`` if ``A >= B``, 0 if
    ``A <= -B``, else ``2 (A phi_0 + B sin phi_0)`` with ``phi_0 = arccos(-A / B)``. The
    remaining ``int_0^1 u^N P(u) du`` is taken in ``s = -(N + 1) ln u`` (so that
    ``u^N du = exp(-s) ds / (N + 1)``), split at the kink ``u = sin theta_a`` and with
    ``s = s_0 + q^2`` on each piece to remove the square-root end-point behaviour, by
    64-point Gauss-Legendre per piece. It agrees with a 1024 x 1024 hemi-octahedral quadrature
    to 1e-5 for N = 1 ... 500 (the accuracy of that reference) and costs O(128) per axis.
    This is the directional albedo of a normalised Phong lobe up to the factor
    ``(N + 2) / (2 pi)`` (ALGORITHMS.md 6.2).
    """
    n_ = _check_real(exponent, "exponent", low=0.0)
    return _cosine_lobe_integral(n_, np.asarray(cos_axis, dtype=np.float64))


def _cosine_lobe_integral(n_: float, cos_axis: Float64Array) -> Float64Array:
    c = np.clip(cos_axis, -1.0, 1.0)
    sin_a = np.sqrt(np.maximum(1.0 - c * c, 0.0))
    with np.errstate(divide="ignore"):
        s_kink = np.where(sin_a > 0, -(n_ + 1.0) * np.log(np.maximum(sin_a, 1e-300)), np.inf)
    s_kink = np.minimum(s_kink, _S_MAX)
    total = np.zeros_like(c)
    for start, length in ((np.zeros_like(s_kink), s_kink), (s_kink, _S_MAX - s_kink)):
        qmax = np.sqrt(length)[..., None]
        q = 0.5 * qmax * (_GL_X + 1.0)
        wq = 0.5 * qmax * _GL_W
        s = start[..., None] + q * q
        u = np.exp(-s / (n_ + 1.0))
        a = u * c[..., None]
        b = np.sqrt(np.maximum(1.0 - u * u, 0.0)) * sin_a[..., None]
        with np.errstate(divide="ignore", invalid="ignore"):
            ratio = np.where(b > 0, -a / np.where(b > 0, b, 1.0), 0.0)
        phi0 = np.arccos(np.clip(ratio, -1.0, 1.0))
        partial = 2.0 * (a * phi0 + b * np.sin(phi0))
        p = np.where(a >= b, 2.0 * np.pi * a, np.where(a <= -b, 0.0, partial))
        total += np.sum(wq * 2.0 * q * np.exp(-s) * p, axis=-1)
    return np.asarray(total / (n_ + 1.0))


def _view_cosine(wo: npt.ArrayLike) -> tuple[Float64Array, BoolArray]:
    """``wo.z`` of unit view directions (float64) and the finite/non-zero mask."""
    d = _as_dirs(wo, "wo").astype(np.float64, copy=False)
    u, ok = _unit(d)
    return np.asarray(u[..., 2]), ok


# --------------------------------------------------------------------------------------------
# Lobes
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True, kw_only=True)
class LobeSupport:
    """Where a lobe is non-negligible, for adaptive tabulation.

    Attributes
    ----------
    sigma : float
        Angular standard deviation of the lobe in ``wi`` (radians; the narrowest direction);
        sets the sub-sampling.
    core_angle : float
        Angle (radians) from the axis within which the lobe holds all but about 1 % of its
        energy; texels beyond it (up to ``cut_angle``) get only the base sub-sampling.
    cut_angle : float
        Angle (radians) from the lobe axis beyond which the lobe is below the requested
        fraction ``cut`` of its peak for that view; window evaluation treats it as 0 there.
    view_coef, normal_coef : float
        The lobe axis (not necessarily unit) is ``view_coef * wo + normal_coef * (n . wo) n``,
        in any frame: the mirror direction is ``(-1, 2)``.
    """

    sigma: float
    core_angle: float
    cut_angle: float
    view_coef: float
    normal_coef: float


@runtime_checkable
class Lobe(Protocol):
    """Common protocol of the basis BRDF lobes (isotropic, local frame z = normal)."""

    @property
    def name(self) -> str:
        """Short identifier, e.g. ``"phong_n50"``."""
        ...

    def eval(self, wi: npt.ArrayLike, wo: npt.ArrayLike) -> FloatArray:
        """BRDF value (no cosine) of directions ``(..., 3)`` in the local frame."""
        ...

    def eval_cosines(self, cos_i: FloatArray, cos_o: FloatArray, cos_io: FloatArray) -> FloatArray:
        """BRDF value from ``n . wi``, ``n . wo`` and ``wi . wo`` of unit vectors."""
        ...

    def directional_albedo(self, wo: npt.ArrayLike) -> Float64Array:
        """``int f(wi, wo) max(0, wi.z) d wi`` for views ``(..., 3)``."""
        ...

    def support(self, cut: float) -> LobeSupport | None:
        """Axis and extent (where the lobe exceeds ``cut`` times its peak) for adaptive
        sampling; None for lobes spread over the hemisphere."""
        ...


def _eval_via_cosines(lobe: Lobe, wi: npt.ArrayLike, wo: npt.ArrayLike) -> FloatArray:
    ci, co, cio, ok = _cosines(wi, wo)
    f = lobe.eval_cosines(ci, co, cio)
    return np.where(ok, f, 0.0).astype(ci.dtype, copy=False)


@dataclass(frozen=True)
class Lambert:
    """Lambertian basis lobe ``f = 1 / pi``, so that its weight is the diffuse albedo.

    Notes
    -----
    The directional albedo ``int (1 / pi) cos theta_i d omega_i`` is exactly 1 for every view
    above the horizon (ALGORITHMS.md 6.1).
    """

    @property
    def name(self) -> str:
        return "lambert"

    def eval(self, wi: npt.ArrayLike, wo: npt.ArrayLike) -> FloatArray:
        """BRDF value.

        Parameters
        ----------
        wi, wo : array_like of shape (..., 3)
            Light and view directions in the local frame (normalised here), broadcastable.

        Returns
        -------
        f : ndarray of shape (...)
            ``1 / pi`` where both lie above the horizon, else 0 (also for zero-length or
            non-finite directions). float32 if both inputs are float32, else float64.

        Raises
        ------
        ValueError
            If the last axis is not of length 3 or the shapes do not broadcast.
        """
        return _eval_via_cosines(self, wi, wo)

    def eval_cosines(self, cos_i: FloatArray, cos_o: FloatArray, cos_io: FloatArray) -> FloatArray:
        """BRDF value from the cosines of unit vectors (broadcast); see :class:`Lobe`."""
        dt = np.result_type(cos_i, cos_o)
        return np.where((cos_i > 0) & (cos_o > 0), 1.0 / np.pi, 0.0).astype(dt, copy=False)

    def directional_albedo(self, wo: npt.ArrayLike) -> Float64Array:
        """Directional albedo: 1 above the horizon, 0 at or below it (closed form).

        Parameters
        ----------
        wo : array_like of shape (..., 3)
            View directions in the local frame.

        Returns
        -------
        albedo : ndarray of shape (...), dtype float64
        """
        co, ok = _view_cosine(wo)
        return np.where(ok & (co > 0), 1.0, 0.0)

    def support(self, cut: float) -> LobeSupport | None:
        """None: the lobe covers the whole hemisphere."""
        return None


@dataclass(frozen=True)
class Lafortune:
    """Isotropic one-lobe Lafortune BRDF, normalised to a peak directional albedo of 1.

    Parameters
    ----------
    cxy : float
        ``C_x = C_y`` coefficient (negative for a forward, mirror-like lobe).
    cz : float
        ``C_z`` coefficient.
    exponent : float
        Lobe exponent ``N > 0``.

    Raises
    ------
    ValueError
        If a parameter is not finite, ``exponent <= 0`` or ``cxy = cz = 0``.

    Notes
    -----
    ``f(wi, wo) = k max(0, C_xy (wi_x wo_x + wi_y wo_y) + C_z wi_z wo_z)^N`` for
    ``wi_z, wo_z > 0``. For a fixed view the bracket is ``wi . c`` with
    ``c = (C_xy wo_x, C_xy wo_y, C_z wo_z)``, a cosine lobe of exponent ``N`` about ``c / |c|``
    scaled by ``|c|^N``, so the directional albedo is
    ``k |c|^N I(N, c_z / |c|)`` with :func:`cosine_lobe_integral` ``I``.

    The overall scale of ``(C_xy, C_z)`` only rescales ``f`` by a power, so the coefficients
    are first divided by ``max(|C_xy|, |C_z|)`` (the fitted magnitude of published fits is an
    unknown normalisation folded into ``k_s``; only the lobe shape is used). The normaliser
    ``k`` is then computed numerically once, at construction:
    ``1 / k = max_{theta_o in [0, pi/2]} |c(theta_o)|^N I(N, theta_c(theta_o))`` (a 257-point
    grid refined by bounded Brent search; the 1D integral is exact to ~1e-8). So the
    directional albedo is at most 1, and equals 1 at the lobe's peak view. When
    ``C_z >= |C_xy|`` the peak is at normal incidence and ``k = (N + 2) / (2 pi)`` after
    scaling: ``Lafortune(-1, 1, N)`` is :class:`Phong` ``(N)``. Lobes with ``|C_xy| > C_z``
    brighten towards grazing views (a Fresnel-like rise) and peak there; lobes with
    ``C_z ~ 0`` (fabrics) are pure grazing lobes whose albedo at normal incidence is 0, which
    is why the normaliser is the peak over views rather than the value at normal incidence.

    References
    ----------
    .. [1] E. P. F. Lafortune, S.-C. Foo, K. E. Torrance, D. P. Greenberg, "Non-linear
       approximation of reflectance functions", SIGGRAPH 1997.
    .. [2] A. Ngan, F. Durand, W. Matusik, "Experimental analysis of BRDF models", EGSR 2005.
    """

    cxy: float
    cz: float
    exponent: float
    _sxy: float = field(init=False, repr=False, compare=False)
    _sz: float = field(init=False, repr=False, compare=False)
    _k: float = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        cxy = _check_real(self.cxy, "cxy", low=-math.inf)
        cz = _check_real(self.cz, "cz", low=-math.inf)
        n_ = _check_real(self.exponent, "exponent", low=0.0)
        scale = max(abs(cxy), abs(cz))
        if scale == 0.0:
            raise ValueError(f"cxy={self.cxy!r}, cz={self.cz!r} but expected not both zero")
        object.__setattr__(self, "_sxy", cxy / scale)
        object.__setattr__(self, "_sz", cz / scale)
        object.__setattr__(self, "_k", 1.0 / self._peak_raw_albedo(n_))

    # Raw (k = 1) directional albedo as a function of the view angle.
    def _raw_albedo_theta(self, theta: Float64Array, n_: float) -> Float64Array:
        cx = self._sxy * np.sin(theta)
        cz = self._sz * np.cos(theta)
        norm = np.hypot(cx, cz)
        with np.errstate(divide="ignore", invalid="ignore"):
            cos_axis = np.where(norm > 0, cz / np.where(norm > 0, norm, 1.0), 1.0)
            scale = np.where(norm > 0, np.exp(n_ * np.log(np.where(norm > 0, norm, 1.0))), 0.0)
        return np.asarray(scale * _cosine_lobe_integral(n_, cos_axis))

    def _peak_raw_albedo(self, n_: float) -> float:
        theta = np.linspace(0.0, 0.5 * np.pi, _NORMALISER_GRID)
        values = self._raw_albedo_theta(theta, n_)
        best = int(np.argmax(values))
        peak = float(values[best])
        lo = theta[max(best - 1, 0)]
        hi = theta[min(best + 1, theta.size - 1)]
        # Imported here: scipy.optimize takes about 0.25 s, and only Lafortune lobes need it.
        from scipy.optimize import minimize_scalar

        res = minimize_scalar(
            lambda t: -float(self._raw_albedo_theta(np.array([t]), n_)[0]),
            bounds=(float(lo), float(hi)),
            method="bounded",
            options={"xatol": 1e-10},
        )
        peak = max(peak, -float(res.fun))
        if not peak > 0.0 or not math.isfinite(peak):
            raise ValueError(
                f"Lafortune(cxy={self.cxy!r}, cz={self.cz!r}, exponent={self.exponent!r}) "
                "has no reflectance above the horizon; expected a lobe with positive albedo"
            )
        return peak

    @property
    def name(self) -> str:
        return f"lafortune_cxy{self.cxy:g}_cz{self.cz:g}_n{self.exponent:g}"

    @property
    def normaliser(self) -> float:
        """``k`` for the scaled coefficients ``(C_xy, C_z) / max(|C_xy|, |C_z|)``."""
        return self._k

    def eval(self, wi: npt.ArrayLike, wo: npt.ArrayLike) -> FloatArray:
        """BRDF value.

        Parameters
        ----------
        wi, wo : array_like of shape (..., 3)
            Light and view directions in the local frame (normalised here), broadcastable.

        Returns
        -------
        f : ndarray of shape (...)
            0 where either lies at or below the horizon or is zero-length / non-finite.
            float32 if both inputs are float32, else float64.

        Raises
        ------
        ValueError
            If the last axis is not of length 3 or the shapes do not broadcast.
        """
        return _eval_via_cosines(self, wi, wo)

    def eval_cosines(self, cos_i: FloatArray, cos_o: FloatArray, cos_io: FloatArray) -> FloatArray:
        """BRDF value from the cosines of unit vectors (broadcast); see :class:`Lobe`."""
        dt = np.result_type(cos_i, cos_o, cos_io)
        bracket = self._sxy * cos_io + (self._sz - self._sxy) * cos_i * cos_o
        return _power_lobe(bracket, self._k, float(self.exponent), cos_i, cos_o, dt)

    def directional_albedo(self, wo: npt.ArrayLike) -> Float64Array:
        """Directional albedo (1D quadrature, exact to ~1e-8).

        Parameters
        ----------
        wo : array_like of shape (..., 3)
            View directions in the local frame.

        Returns
        -------
        albedo : ndarray of shape (...), dtype float64
            In ``[0, 1]``; 0 at or below the horizon.
        """
        co, ok = _view_cosine(wo)
        theta = np.arccos(np.clip(co, 0.0, 1.0))
        a = self._k * self._raw_albedo_theta(theta, float(self.exponent))
        return np.where(ok & (co > 0), a, 0.0)

    def support(self, cut: float) -> LobeSupport | None:
        """Cosine-power lobe about ``c = C_xy wo + (C_z - C_xy)(n . wo) n``."""
        return _power_support(float(self.exponent), self._sxy, self._sz - self._sxy, cut)


def _power_lobe(
    bracket: FloatArray,
    k: float,
    n_: float,
    cos_i: FloatArray,
    cos_o: FloatArray,
    dt: np.dtype[Any],
) -> FloatArray:
    """``k max(0, bracket)^N`` where ``cos_i, cos_o > 0``, else 0."""
    x = np.maximum(bracket, 0.0)
    with np.errstate(divide="ignore", under="ignore"):
        f = k * np.exp(n_ * np.log(x))
    f = np.where((cos_i > 0) & (cos_o > 0) & (x > 0), f, 0.0)
    return f.astype(dt, copy=False)


def _power_support(n_: float, view_coef: float, normal_coef: float, cut: float) -> LobeSupport:
    eps = _check_real(cut, "cut", low=0.0)
    angle = min(math.acos(min(eps, 1.0) ** (1.0 / n_)), 0.5 * math.pi)
    sigma = 1.0 / math.sqrt(n_)
    return LobeSupport(
        sigma=sigma,
        core_angle=min(_CORE_SIGMAS * sigma, angle),
        cut_angle=angle,
        view_coef=view_coef,
        normal_coef=normal_coef,
    )


@dataclass(frozen=True)
class Phong:
    """Normalised Phong lobe ``f_N = (N + 2) / (2 pi) max(0, wi . r)^N``.

    Parameters
    ----------
    exponent : float
        Phong exponent ``N > 0`` (the paper's glossy / specular lobes are N = 50 / 500).

    Raises
    ------
    ValueError
        If ``exponent`` is not a finite positive number.

    Notes
    -----
    ``r = (-wo_x, -wo_y, wo_z)`` is the mirror direction of the view; this is the Lafortune lobe
    with ``C_xy = -1, C_z = 1``. The directional albedo is
    ``(N + 2) / (2 pi) I(N, cos theta_o)`` (:func:`cosine_lobe_integral`): exactly 1 at normal
    incidence, about ``cos theta_o`` for narrow lobes, at most 1 (ALGORITHMS.md 6.2). The lobe
    width is ``sigma ~ 1 / sqrt(N)`` (8.1 degrees for N = 50, 2.6 degrees for N = 500).

    References
    ----------
    .. [1] E. P. F. Lafortune, Y. D. Willems, "Using the modified Phong reflectance model for
       physically based rendering", Tech. Rep. CW197, KU Leuven, 1994.
    """

    exponent: float

    def __post_init__(self) -> None:
        _check_real(self.exponent, "exponent", low=0.0)

    @property
    def name(self) -> str:
        return f"phong_n{self.exponent:g}"

    @property
    def normaliser(self) -> float:
        """``(N + 2) / (2 pi)``."""
        return (float(self.exponent) + 2.0) / (2.0 * math.pi)

    def eval(self, wi: npt.ArrayLike, wo: npt.ArrayLike) -> FloatArray:
        """BRDF value.

        Parameters
        ----------
        wi, wo : array_like of shape (..., 3)
            Light and view directions in the local frame (normalised here), broadcastable.

        Returns
        -------
        f : ndarray of shape (...)
            0 where either lies at or below the horizon or is zero-length / non-finite.
            float32 if both inputs are float32, else float64.

        Raises
        ------
        ValueError
            If the last axis is not of length 3 or the shapes do not broadcast.
        """
        return _eval_via_cosines(self, wi, wo)

    def eval_cosines(self, cos_i: FloatArray, cos_o: FloatArray, cos_io: FloatArray) -> FloatArray:
        """BRDF value from the cosines of unit vectors (broadcast); see :class:`Lobe`."""
        dt = np.result_type(cos_i, cos_o, cos_io)
        bracket = 2.0 * cos_i * cos_o - cos_io
        return _power_lobe(bracket, self.normaliser, float(self.exponent), cos_i, cos_o, dt)

    def directional_albedo(self, wo: npt.ArrayLike) -> Float64Array:
        """Directional albedo (1D quadrature, exact to ~1e-8).

        Parameters
        ----------
        wo : array_like of shape (..., 3)
            View directions in the local frame.

        Returns
        -------
        albedo : ndarray of shape (...), dtype float64
            In ``[0, 1]``; exactly 1 at normal incidence, 0 at or below the horizon.
        """
        co, ok = _view_cosine(wo)
        a = self.normaliser * _cosine_lobe_integral(float(self.exponent), np.clip(co, 0.0, 1.0))
        return np.where(ok & (co > 0), a, 0.0)

    def support(self, cut: float) -> LobeSupport | None:
        """Cosine-power lobe about the mirror direction."""
        return _power_support(float(self.exponent), -1.0, 2.0, cut)


@dataclass(frozen=True)
class CookTorrance:
    """Cook-Torrance specular lobe: Beckmann ``D``, exact dielectric ``F``, V-cavity ``G``.

    Parameters
    ----------
    roughness : float
        Beckmann roughness ``m > 0`` (e.g. 0.05, 0.15, 0.3 span the glossy range).
    eta : float, default 1.5
        Relative index of refraction, kept fixed so that the model is linear in ``k_s``.

    Raises
    ------
    ValueError
        If a parameter is not a finite positive number.

    Notes
    -----
    ``f = D(h) F(wi . h) G(wi, wo) / (4 (n . wi)(n . wo))`` with ``h = (wi + wo) / |wi + wo|``
    (:func:`beckmann_distribution`, :func:`fresnel_dielectric`, :func:`vcavity_geometry`).
    From the cosines: ``n . h = (cos_i + cos_o) / sqrt(2 + 2 cos_io)`` and
    ``wo . h = sqrt((1 + cos_io) / 2)``. The overall scale (``k_s``) is the basis weight; with
    ``F`` included the albedo is about ``F0 = 0.04`` at normal incidence for ``eta = 1.5``.
    The directional albedo is computed by a half-vector quadrature that is exact for the
    distribution: ``D (n . h) d omega_h = du dphi / (2 pi)`` with
    ``tan^2 theta_h = -m^2 ln(1 - u)``, so ``albedo = E[F G (wo . h) / ((n . wo)(n . h))]``
    over ``256 x 128`` ``(u, phi)`` midpoints (the integrand is continuous; error ~2e-4).

    References
    ----------
    .. [1] R. L. Cook, K. E. Torrance, "A reflectance model for computer graphics", ACM TOG
       1(1), 1982.
    """

    roughness: float
    eta: float = 1.5

    def __post_init__(self) -> None:
        _check_real(self.roughness, "roughness", low=0.0)
        _check_real(self.eta, "eta", low=0.0)

    @property
    def name(self) -> str:
        return f"cook_torrance_m{self.roughness:g}_eta{self.eta:g}"

    def eval(self, wi: npt.ArrayLike, wo: npt.ArrayLike) -> FloatArray:
        """BRDF value.

        Parameters
        ----------
        wi, wo : array_like of shape (..., 3)
            Light and view directions in the local frame (normalised here), broadcastable.

        Returns
        -------
        f : ndarray of shape (...)
            0 where either lies at or below the horizon or is zero-length / non-finite.
            float32 if both inputs are float32, else float64.

        Raises
        ------
        ValueError
            If the last axis is not of length 3 or the shapes do not broadcast.
        """
        return _eval_via_cosines(self, wi, wo)

    def eval_cosines(self, cos_i: FloatArray, cos_o: FloatArray, cos_io: FloatArray) -> FloatArray:
        """BRDF value from the cosines of unit vectors (broadcast); see :class:`Lobe`."""
        dt = np.result_type(cos_i, cos_o, cos_io)
        m = float(self.roughness)
        one_plus = np.maximum(1.0 + cos_io, 0.0)
        valid = (cos_i > 0) & (cos_o > 0) & (one_plus > 0)
        with np.errstate(divide="ignore", invalid="ignore"):
            inv_len = 1.0 / np.sqrt(2.0 * one_plus)
            ch = (cos_i + cos_o) * inv_len
            coh = one_plus * inv_len
            d = _beckmann(np.asarray(ch, dtype=dt), m)
            fr = _fresnel(np.asarray(coh, dtype=dt), float(self.eta))
            g = _vcavity(cos_i, cos_o, ch, coh)
            f = d * fr * g / (4.0 * cos_i * cos_o)
        return np.where(valid & np.isfinite(f), f, 0.0).astype(dt, copy=False)

    def directional_albedo(self, wo: npt.ArrayLike) -> Float64Array:
        """Directional albedo by an exact-measure half-vector quadrature (error ~2e-4).

        Parameters
        ----------
        wo : array_like of shape (..., 3)
            View directions in the local frame.

        Returns
        -------
        albedo : ndarray of shape (...), dtype float64
            0 at or below the horizon.
        """
        co, ok = _view_cosine(wo)
        flat = np.clip(co.reshape(-1), 0.0, 1.0)
        m = float(self.roughness)
        u = (np.arange(_CT_ALBEDO_NU) + 0.5) / _CT_ALBEDO_NU
        phi = (np.arange(_CT_ALBEDO_NPHI) + 0.5) * (np.pi / _CT_ALBEDO_NPHI)
        tan_h = m * np.sqrt(-np.log1p(-u))
        cos_h = 1.0 / np.sqrt(1.0 + tan_h * tan_h)
        sin_h = tan_h * cos_h
        hx = sin_h[:, None] * np.cos(phi)[None, :]
        hz = np.broadcast_to(cos_h[:, None], hx.shape)
        out = np.zeros(flat.shape)
        for idx, c in enumerate(flat):
            if c <= 0:
                continue
            s = math.sqrt(max(1.0 - c * c, 0.0))
            coh = s * hx + c * hz  # wo = (s, 0, c)
            ci = 2.0 * coh * hz - c
            ok_h = (coh > 0) & (ci > 0)
            fr = _fresnel(np.where(ok_h, coh, 1.0), float(self.eta))
            g = _vcavity(ci, np.full_like(ci, c), hz, np.where(ok_h, coh, 1.0))
            val = np.where(ok_h, fr * g * coh / (c * hz), 0.0)
            out[idx] = float(val.mean())
        return np.where(ok & (co > 0), out.reshape(co.shape), 0.0)

    def support(self, cut: float) -> LobeSupport | None:
        """Lobe about the mirror direction; None (dense) for very rough surfaces."""
        eps = _check_real(cut, "cut", low=0.0)
        m = float(self.roughness)
        if m * m >= 0.5 or eps >= 1.0:
            return None
        # D(theta)/D(0) = exp(-tan^2/m^2) / cos^4 decreases for m^2 < 1/2; find where it is
        # ``cut`` of the peak (with a margin of 1e-2 for the Fresnel rise and 1/cos_i). A
        # deviation theta_h of h from n moves wi by at most 2 theta_h from the mirror.
        target = math.log(eps * 1e-2)
        lo, hi = 0.0, 0.5 * math.pi - 1e-9
        for _ in range(80):
            mid = 0.5 * (lo + hi)
            val = -(math.tan(mid) ** 2) / (m * m) - 4.0 * math.log(math.cos(mid))
            lo, hi = (mid, hi) if val > target else (lo, mid)
        cut = min(2.0 * hi, math.pi)
        # D ~ exp(-theta_h^2 / m^2): sigma_h = m / sqrt(2), and wi moves by up to 2 theta_h
        # (in the plane of incidence; less across it at grazing views, hence sigma = m).
        core = min(_CORE_SIGMAS * math.sqrt(2.0) * m, cut)
        return LobeSupport(sigma=m, core_angle=core, cut_angle=cut, view_coef=-1.0, normal_coef=2.0)


# --------------------------------------------------------------------------------------------
# Bases
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class BRDFBasis:
    """An ordered set of basis lobes ``f_b``; a material is ``sum_b c_b f_b`` (ALGORITHMS 5.2).

    Parameters
    ----------
    lobes : tuple of Lobe
        The basis lobes (a list is converted to a tuple).

    Raises
    ------
    TypeError
        If an element does not implement :class:`Lobe`.
    ValueError
        If ``lobes`` is empty or two lobes share a name.
    """

    lobes: tuple[Lobe, ...]

    def __post_init__(self) -> None:
        lobes = tuple(self.lobes)
        if not lobes:
            raise ValueError("lobes=() but expected at least one lobe")
        for i, lobe in enumerate(lobes):
            if not isinstance(lobe, Lobe):
                raise TypeError(f"lobes[{i}]={lobe!r} but expected a Lobe (Lambert, Phong, ...)")
        names = [lobe.name for lobe in lobes]
        if len(set(names)) != len(names):
            raise ValueError(f"lobe names {names} but expected distinct names")
        object.__setattr__(self, "lobes", lobes)

    def __len__(self) -> int:
        return len(self.lobes)

    @property
    def names(self) -> tuple[str, ...]:
        """Lobe names in basis order."""
        return tuple(lobe.name for lobe in self.lobes)

    def eval(self, wi: npt.ArrayLike, wo: npt.ArrayLike) -> FloatArray:
        """All lobes at once.

        Parameters
        ----------
        wi, wo : array_like of shape (..., 3)
            Light and view directions in the local frame, broadcastable.

        Returns
        -------
        f : ndarray of shape (..., n_lobes)
            ``f[..., b] = lobes[b].eval(wi, wo)``.

        Raises
        ------
        ValueError
            If the last axis is not of length 3 or the shapes do not broadcast.
        """
        ci, co, cio, ok = _cosines(wi, wo)
        vals = [np.where(ok, lobe.eval_cosines(ci, co, cio), 0.0) for lobe in self.lobes]
        return np.stack(vals, axis=-1).astype(ci.dtype, copy=False)

    def directional_albedo(self, wo: npt.ArrayLike) -> Float64Array:
        """Directional albedo of every lobe.

        Parameters
        ----------
        wo : array_like of shape (..., 3)
            View directions in the local frame.

        Returns
        -------
        albedo : ndarray of shape (..., n_lobes), dtype float64
        """
        return np.stack([lobe.directional_albedo(wo) for lobe in self.lobes], axis=-1)


def default_basis() -> BRDFBasis:
    """Lambert + Phong(50) + Phong(500), the paper's synthetic diffuse / glossy / specular set.

    Returns
    -------
    basis : BRDFBasis
        Names ``("lambert", "phong_n50", "phong_n500")``.

    References
    ----------
    .. [1] T. Haber, C. Fuchs, P. Bekaert, H.-P. Seidel, M. Goesele, H. P. A. Lensch,
       "Relighting objects from image collections", CVPR 2009, section 6.1.
    """
    return BRDFBasis((Lambert(), Phong(50.0), Phong(500.0)))


# --------------------------------------------------------------------------------------------
# MERL clusters
# --------------------------------------------------------------------------------------------


class MerlShape(enum.StrEnum):
    """Shape of the representative lobes of :func:`basis_from_merl`."""

    FITTED = "fitted"  # Lafortune lobe with the cluster's median C_xy / C_z ratio
    PHONG = "phong"  # Phong lobe with the cluster's median exponent only


@dataclass(frozen=True, kw_only=True)
class MerlClusters:
    """k-means clusters of one-lobe Lafortune fits of measured materials.

    Attributes
    ----------
    materials : tuple of str
        Material names, in table order (``row_<i>`` when the input was an array).
    labels : ndarray of shape (n_materials,), dtype intp
        Cluster of each material; clusters are numbered by decreasing size (0 = largest).
    sizes : ndarray of shape (n_clusters,), dtype intp
        Members per cluster, non-increasing; sums to ``n_materials``.
    lobes : tuple of Lobe
        One representative lobe per cluster, in cluster order (:class:`Lafortune`, or
        :class:`Phong` for ``shape="phong"``).
    medoids : tuple of str
        The member of each cluster nearest to its representative in feature space.
    features : ndarray of shape (n_materials, 2), dtype float64
        ``(ln N, psi)`` with ``psi = atan2(C_z, -C_xy)`` (radians) of every material.
    inertia : float
        Sum of squared standardised feature distances to the cluster centres.
    """

    materials: tuple[str, ...]
    labels: IntArray
    sizes: IntArray
    lobes: tuple[Lobe, ...]
    medoids: tuple[str, ...]
    features: Float64Array
    inertia: float


def read_merl_lafortune(path: str | Path) -> tuple[tuple[str, ...], Float64Array]:
    """Read a table of one-lobe Lafortune fits (columns ``material, ..., cxy, cz, n``).

    Parameters
    ----------
    path : str or Path
        CSV file with a header row that has at least the columns ``cxy``, ``cz`` and ``n``
        (``material`` is optional; other columns such as ``kd_r`` or ``ks_r`` are ignored).

    Returns
    -------
    materials : tuple of str
        Names from the ``material`` column, else ``row_<i>``.
    params : ndarray of shape (n_materials, 3), dtype float64
        ``(cxy, cz, n)`` per material.

    Raises
    ------
    FileNotFoundError
        If ``path`` does not exist.
    ValueError
        If the header lacks a required column, a value is not a number, or the table is
        empty; the message names the file, the column and the line.
    """
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"MERL Lafortune table {str(p)!r} does not exist or is not a file")
    with p.open(newline="", encoding="utf-8") as fh:
        reader = csv.DictReader(fh)
        header = [h.strip() for h in (reader.fieldnames or [])]
        reader.fieldnames = header
        missing = [c for c in ("cxy", "cz", "n") if c not in header]
        if missing:
            raise ValueError(
                f"{str(p)!r} has columns {header} but expected the column(s) {missing} "
                "(material, cxy, cz, n)"
            )
        names: list[str] = []
        rows: list[tuple[float, float, float]] = []
        for row in reader:
            line = reader.line_num
            vals = []
            for col in ("cxy", "cz", "n"):
                raw = row.get(col)
                try:
                    v = float(raw) if raw is not None else math.nan
                except ValueError:
                    v = math.nan
                if not math.isfinite(v):
                    raise ValueError(
                        f"{str(p)!r} line {line}: column {col!r} is {raw!r} but expected a "
                        "finite number"
                    )
                vals.append(v)
            name = (row.get("material") or "").strip() or f"row_{len(rows)}"
            names.append(name)
            rows.append((vals[0], vals[1], vals[2]))
    if not rows:
        raise ValueError(f"{str(p)!r} has no data rows but expected at least one material")
    return tuple(names), np.asarray(rows, dtype=np.float64)


def _kmeans(
    x: Float64Array, k: int, rng: np.random.Generator, n_init: int, max_iter: int = 300
) -> tuple[IntArray, Float64Array, float]:
    """Lloyd's k-means with k-means++ seeding; the best of ``n_init`` restarts."""
    best: tuple[IntArray, Float64Array, float] | None = None
    for _ in range(n_init):
        centres = np.empty((k, x.shape[1]))
        centres[0] = x[rng.integers(x.shape[0])]
        d2 = np.sum((x - centres[0]) ** 2, axis=1)
        for c in range(1, k):
            total = d2.sum()
            pick = rng.choice(x.shape[0], p=d2 / total) if total > 0 else rng.integers(x.shape[0])
            centres[c] = x[pick]
            d2 = np.minimum(d2, np.sum((x - centres[c]) ** 2, axis=1))
        labels = np.full(x.shape[0], -1, dtype=np.intp)
        for _ in range(max_iter):
            dist = np.sum((x[:, None, :] - centres[None, :, :]) ** 2, axis=2)
            new = np.argmin(dist, axis=1).astype(np.intp)
            for c in range(k):  # re-seed an empty cluster with the worst-served point
                if not np.any(new == c):
                    far = int(np.argmax(dist[np.arange(x.shape[0]), new]))
                    new[far] = c
                    dist[far] = 0.0
            if np.array_equal(new, labels):
                break
            labels = new
            centres = np.stack([x[labels == c].mean(axis=0) for c in range(k)])
        inertia = float(np.sum((x - centres[labels]) ** 2))
        if best is None or inertia < best[2] - 1e-12:
            best = (labels, centres, inertia)
    assert best is not None  # n_init >= 1 is checked by the caller
    return best


def basis_from_merl(
    source: str | Path | npt.ArrayLike,
    n_clusters: int = 10,
    n_lobes: int = 6,
    seed: int = 0,
    *,
    shape: MerlShape | str = "fitted",
    n_init: int = 10,
) -> tuple[BRDFBasis, MerlClusters]:
    """A Lambert + Lafortune basis from k-means clusters of measured-material lobe fits.

    Parameters
    ----------
    source : str, Path or array_like of shape (n_materials, 3)
        A CSV of one-lobe Lafortune fits (:func:`read_merl_lafortune`, e.g. the 100 MERL
        materials of Ngan et al. 2005) or an array of ``(cxy, cz, n)`` rows.
    n_clusters : int, default 10
        Number of k-means clusters (the paper keeps the ten largest).
    n_lobes : int, default 6
        Lobes kept, one per cluster, from the largest clusters down (``<= n_clusters``). The
        default gives 7 BRDFs with Lambert, the size of the paper's Minerva basis.
    seed : int, default 0
        Seed of the k-means++ initialisation; the result is deterministic for a seed.
    shape : MerlShape or str, default "fitted"
        ``"fitted"``: representatives keep the fitted ``C_xy / C_z`` ratio (a
        :class:`Lafortune` lobe); ``"phong"``: only the exponent (a :class:`Phong` lobe).
        See Notes for why the choice matters.
    n_init : int, default 10
        k-means restarts; the one with the lowest inertia is kept.

    Returns
    -------
    basis : BRDFBasis
        ``Lambert()`` followed by the representative lobes of the ``n_lobes`` largest
        clusters, in order of decreasing cluster size.
    clusters : MerlClusters
        Sizes, membership and representatives of all clusters.

    Raises
    ------
    FileNotFoundError
        If ``source`` is a path that does not exist.
    ValueError
        For a malformed table (naming the file and column), exponents ``<= 0``,
        ``cxy = cz = 0``, or ``n_clusters`` / ``n_lobes`` out of range.

    Notes
    -----
    The fitted specular magnitudes ``k_s`` carry an unknown normalisation, so only the lobe
    shapes are clustered. Features per material: ``ln N`` (the lobe width,
    ``sigma ~ 1 / sqrt(N)``) and the shape angle ``psi = atan2(C_z, -C_xy)`` (45 degrees for
    a Phong lobe, 0 for a grazing forward lobe, 180 for a grazing retro-reflective one, above
    45 degrees for lobes pulled towards the normal), each standardised to unit variance over
    the table. Clusters are renumbered by decreasing size (ties by increasing median
    ``ln N``). The representative lobe of a cluster is ``Lafortune(-cos psi~, sin psi~,
    exp(ln N~))`` from the member-wise medians ``~`` of the two raw features: the median
    keeps a cluster of Phong-shaped fits exactly Phong-shaped, where a centroid of rounded
    coefficients (three significant digits in the MERL table) would bias ``C_xy / C_z`` and
    with it, raised to exponents of several thousand, the lobe's rise towards grazing views.
    Haber et al. clustered Cook-Torrance fits of MERL; only Lafortune fits are at hand here,
    so the kept lobes are Lafortune lobes.

    Taken literally, a fitted ratio ``|C_xy| / C_z = r > 1`` makes the lobe's peak grow as
    ``r^N`` from normal incidence to grazing. In the MERL table most glossy fits have
    ``r = 1.01 ... 1.5`` with ``N = 20 ... 1500``, so the representatives of the second to
    fifth largest clusters reach their peak albedo near 75 degrees and have 1e-4 ... 5e-3 of
    it at normal incidence: lobes for grazing highlights only. Whether the published fits mean
    that (an extreme Fresnel-like rise) or fold a per-view normalisation into ``k_s`` is not
    known; ``shape="phong"`` keeps only the exponents, for a basis of ordinary mirror lobes.

    References
    ----------
    .. [1] T. Haber et al., "Relighting objects from image collections", CVPR 2009, section
       5.2.
    .. [2] A. Ngan, F. Durand, W. Matusik, "Experimental analysis of BRDF models", EGSR 2005.
    .. [3] W. Matusik, H. Pfister, M. Brand, L. McMillan, "A data-driven reflectance model",
       SIGGRAPH 2003.
    """
    if isinstance(source, str | Path):
        materials, params = read_merl_lafortune(source)
    else:
        params = np.asarray(source, dtype=np.float64)
        if params.ndim != 2 or params.shape[1] != 3 or params.shape[0] == 0:
            raise ValueError(f"source.shape={params.shape} but expected (n_materials, 3)")
        if not np.all(np.isfinite(params)):
            raise ValueError("source holds non-finite values but expected finite (cxy, cz, n)")
        materials = tuple(f"row_{i}" for i in range(params.shape[0]))
    n_mat = params.shape[0]
    k = _check_int(n_clusters, "n_clusters", low=1)
    if k > n_mat:
        raise ValueError(f"n_clusters={k} but expected at most the {n_mat} materials given")
    kept = _check_int(n_lobes, "n_lobes", low=0)
    if kept > k:
        raise ValueError(f"n_lobes={kept} but expected at most n_clusters={k}")
    restarts = _check_int(n_init, "n_init", low=1)
    try:
        shape_ = MerlShape(shape)
    except ValueError:
        allowed = [m.value for m in MerlShape]
        raise ValueError(f"shape={shape!r} but expected one of {allowed}") from None
    seed_ = _check_int(seed, "seed", low=0)
    cxy, cz, expo = params[:, 0], params[:, 1], params[:, 2]
    bad = np.flatnonzero((expo <= 0) | ((cxy == 0) & (cz == 0)))
    if bad.size:
        i = int(bad[0])
        raise ValueError(
            f"material {materials[i]!r} has (cxy, cz, n)={tuple(params[i])} but expected n > 0 "
            "and (cxy, cz) not both 0"
        )
    feats = np.stack([np.log(expo), np.arctan2(cz, -cxy)], axis=1)
    std = feats.std(axis=0)
    z = (feats - feats.mean(axis=0)) / np.where(std > 0, std, 1.0)
    labels, _, inertia = _kmeans(z, k, np.random.default_rng(seed_), restarts)
    sizes = np.bincount(labels, minlength=k)
    med_logn = np.array([np.median(feats[labels == c, 0]) for c in range(k)])
    order = sorted(range(k), key=lambda c: (-int(sizes[c]), float(med_logn[c])))
    remap = np.empty(k, dtype=np.intp)
    remap[order] = np.arange(k)
    labels = remap[labels]
    sizes = np.bincount(labels, minlength=k).astype(np.intp)
    lobes: list[Lobe] = []
    medoids: list[str] = []
    for c in range(k):
        members = np.flatnonzero(labels == c)
        med = np.median(feats[members], axis=0)
        psi = float(med[1])
        exponent = float(np.exp(med[0]))
        if shape_ is MerlShape.PHONG:
            lobes.append(Phong(exponent))
        else:
            lobes.append(Lafortune(-math.cos(psi), math.sin(psi), exponent))
        zmed = (med - feats.mean(axis=0)) / np.where(std > 0, std, 1.0)
        nearest = members[int(np.argmin(np.sum((z[members] - zmed) ** 2, axis=1)))]
        medoids.append(materials[int(nearest)])
    basis = BRDFBasis((Lambert(), *lobes[:kept]))
    clusters = MerlClusters(
        materials=materials,
        labels=labels,
        sizes=sizes,
        lobes=tuple(lobes),
        medoids=tuple(medoids),
        features=feats,
        inertia=inertia,
    )
    return basis, clusters


# --------------------------------------------------------------------------------------------
# Slices: the shared engine
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True, kw_only=True)
class SliceOptions:
    """Numerical options of :func:`tabulate_slice` and :func:`world_slices`.

    Parameters
    ----------
    rtol : float, default 5e-4
        Target worst-case relative energy error of the adaptive refinement of narrow lobes.
        The sub-sampling of a lobe of width ``sigma`` is chosen so that the sub-sample spacing
        is ``h = sqrt(rtol sigma / 0.07)`` (see Notes).
    cut : float, default 1e-5
        A narrow lobe is evaluated only on the texels within the cone where it exceeds
        ``cut`` times its peak; the energy left out is about ``cut`` for a cosine lobe.
    max_refine : int, default 16
        Most sub-samples per texel axis of the refinement (the lobe's sub-sampling is
        ``min(max(ss, ceil(texel / h)), max(max_refine, ss))``).
    workers : int or None, default 1
        Threads over chunks of samples (numpy releases the GIL); None uses the CPU count, at
        most 8. More than one pays only when BLAS runs single-threaded
        (``OPENBLAS_NUM_THREADS=1``): the small matrix products here are multi-threaded by
        OpenBLAS otherwise, and the two kinds of threads then compete for the cores.

    Raises
    ------
    ValueError
        If ``rtol`` or ``cut`` is not in ``(0, 1)``, ``max_refine < 1`` or ``workers < 1``.

    Notes
    -----
    Sampling at sub-texel centres with exact sub-texel solid angles has a worst-case energy
    error of about ``0.07 h^2 / sigma`` for a lobe of angular width ``sigma`` (measured; it
    peaks where a lobe sits on a kink of the map's Jacobian: the pole and diagonals of the
    hemi-octahedral map, the axis meridians and the equator of the octahedral map).
    """

    rtol: float = 5e-4
    cut: float = 1e-5
    max_refine: int = 16
    workers: int | None = 1

    def __post_init__(self) -> None:
        for name in ("rtol", "cut"):
            value = _check_real(getattr(self, name), name, low=0.0)
            if value >= 1.0:
                raise ValueError(f"{name}={value!r} but expected a number in (0, 1)")
        _check_int(self.max_refine, "max_refine", low=1)
        if self.workers is not None:
            _check_int(self.workers, "workers", low=1)

    def resolved_workers(self) -> int:
        """``workers``, or the CPU count (at most 8) when it is None."""
        if self.workers is None:
            return max(1, min(os.cpu_count() or 1, _MAX_WORKERS))
        return int(self.workers)


@dataclass(frozen=True)
class _Level:
    """Sub-texel directions and exact solid angles of one map at one sub-sampling."""

    dirs: FloatArray  # (P, ss*ss, 3), texel-major: gathered by texel for windows
    weights: FloatArray  # (P, ss*ss)
    dirs_t: FloatArray  # (3, ss*ss * P), sub-sample-major: dense products and fast sums
    weights_t: FloatArray  # (ss*ss * P,)
    moment: FloatArray  # (P, 3): sum_s d omega_s w_s per texel (Lambert above the horizon)
    key: tuple[str, int, int]  # (kind, n, ss)


@dataclass(frozen=True)
class _MapInfo:
    """Texel centres and circumradii of a map (for choosing the texels near a lobe)."""

    centres: FloatArray  # (P, 3)
    radius: Float64Array  # (P,) angle from centre to the farthest texel corner
    texel_size: float  # sqrt of the largest texel solid angle
    total: float  # 4 pi or 2 pi


@functools.lru_cache(maxsize=32)
def _level(kind: str, n: int, ss: int, dtype: str) -> _Level:
    if kind == "oct":
        d, w = sphere.oct_supersample(n, ss)
    else:
        d, w = sphere.hemioct_supersample(n, ss)
    dirs = np.ascontiguousarray(d.reshape(n * n, ss * ss, 3), dtype=dtype)
    weights = np.ascontiguousarray(w.reshape(n * n, ss * ss), dtype=dtype)
    dirs_t = np.ascontiguousarray(dirs.transpose(2, 1, 0).reshape(3, -1))
    weights_t = np.ascontiguousarray(weights.T.reshape(-1))
    moment = np.ascontiguousarray(
        np.einsum("ps,psd->pd", w.reshape(n * n, -1), d.reshape(n * n, -1, 3)), dtype=dtype
    )
    for arr in (dirs, weights, dirs_t, weights_t, moment):
        arr.flags.writeable = False
    return _Level(dirs, weights, dirs_t, weights_t, moment, (kind, n, ss))


def _angle(a: FloatArray, b: FloatArray) -> Float64Array:
    return np.asarray(2.0 * np.arcsin(np.clip(0.5 * np.linalg.norm(a - b, axis=-1), 0.0, 1.0)))


@functools.lru_cache(maxsize=32)
def _map_info(kind: str, n: int, dtype: str) -> _MapInfo:
    st = sphere.texel_centres_st(n)
    h = 1.0 / n
    if kind == "oct":
        centres = sphere.oct_texel_directions(n)
        omega = sphere.oct_solid_angles(n)
        decode = sphere.oct_decode
        total = 4.0 * math.pi
    else:
        centres = sphere.hemioct_texel_directions(n)
        omega = sphere.hemioct_solid_angles(n)
        decode = sphere.hemioct_decode
        total = 2.0 * math.pi
    radius = np.zeros((n, n))
    for ds in (-h, h):
        for dt in (-h, h):
            corner = decode(np.clip(st + np.array([ds, dt]), -1.0, 1.0))
            radius = np.maximum(radius, _angle(centres, corner))
    c = np.ascontiguousarray(centres.reshape(n * n, 3), dtype=dtype)
    c.flags.writeable = False
    return _MapInfo(c, radius.reshape(-1), float(np.sqrt(omega.max())), total)


@dataclass(frozen=True)
class _Plan:
    """How one lobe of the basis is tabulated."""

    index: int
    lobe: Lobe
    ss: int  # sub-samples per axis
    window: LobeSupport | None  # None: dense over all texels
    texels: int  # texels evaluated per sample (an estimate for windows)


def _plan(
    lobes: Sequence[Lobe], info: _MapInfo, ss: int, adaptive: bool, options: SliceOptions
) -> list[_Plan]:
    plans = []
    for b, lobe in enumerate(lobes):
        sup = lobe.support(options.cut) if adaptive else None
        p = info.radius.size
        if sup is None:
            plans.append(_Plan(b, lobe, ss, None, p))
            continue
        h_max = math.sqrt(options.rtol * max(sup.sigma, 1e-12) / _ERROR_CONSTANT)
        r = math.ceil(info.texel_size / h_max)
        r = int(min(max(r, ss), max(options.max_refine, ss)))
        reach = min(sup.cut_angle + float(info.radius.mean()), math.pi)
        fraction = 2.0 * math.pi * (1.0 - math.cos(reach)) / info.total
        if fraction < _MAX_WINDOW_FRACTION:
            plans.append(_Plan(b, lobe, r, sup, min(p, math.ceil(2.0 * fraction * p) + 4)))
        else:
            plans.append(_Plan(b, lobe, r, None, p))
    return plans


def _lobe_rows(
    lobe: Lobe, normals: FloatArray, views: FloatArray, cos_o: FloatArray
) -> tuple[FloatArray, bool]:
    """Vectors whose dot products with a direction the lobe needs, and whether it is a power
    lobe (rows: normal, c) rather than a general one (rows: normal, view)."""
    if isinstance(lobe, Phong):
        view_coef, normal_coef = -1.0, 2.0
    elif isinstance(lobe, Lafortune):
        view_coef, normal_coef = lobe._sxy, lobe._sz - lobe._sxy
    else:
        return np.stack([normals, views], axis=1), False
    c = view_coef * views + (normal_coef * cos_o)[:, None] * normals
    return np.stack([normals, c], axis=1), True


def _lobe_times(
    lobe: Lobe,
    is_power: bool,
    cos_i: FloatArray,
    second: FloatArray,
    cos_o: FloatArray,
    wcos: FloatArray,
) -> FloatArray:
    """``f * wcos`` from ``cos_i`` and the second dot product of :func:`_lobe_rows`.

    ``wcos`` is ``max(0, cos_i)`` times the sub-sample solid angles; all arrays are
    ``(k, m)`` and ``cos_o`` is ``(k,)``."""
    if is_power:
        assert isinstance(lobe, Phong | Lafortune)
        x = np.maximum(second, 0.0)
        with np.errstate(divide="ignore", under="ignore"):
            np.log(x, out=x)
            x *= lobe.exponent
            x += math.log(lobe.normaliser)
            np.exp(x, out=x)
        x *= wcos
        return x
    f = lobe.eval_cosines(cos_i, cos_o[:, None], second)
    return np.asarray(f * wcos)


def _dense(
    plans: list[_Plan],
    level: _Level,
    normals: FloatArray,
    views: FloatArray,
    cos_o: FloatArray,
    out: FloatArray,
) -> None:
    """Evaluate lobes on every sub-sample of every texel of one sub-sampling level."""
    p, s2, _ = level.dirs.shape
    kc = normals.shape[0]
    ci = normals @ level.dirs_t  # (kc, s2 * p), sub-sample-major
    wcos = np.maximum(ci, 0.0)
    wcos *= level.weights_t
    for plan in plans:
        rows, is_power = _lobe_rows(plan.lobe, normals, views, cos_o)
        second = rows[:, 1] @ level.dirs_t
        vals = _lobe_times(plan.lobe, is_power, ci, second, cos_o, wcos)
        out[:, plan.index] = vals.reshape(kc, s2, p).sum(axis=1)


def _lambert(
    index: int, level: _Level, info: _MapInfo, normals: FloatArray, out: FloatArray
) -> None:
    """Lambert slices: ``(1 / pi) sum_s max(0, n . w_s) d omega_s`` per texel.

    Where every sub-sample of a texel lies above the tangent plane the sum is exactly
    ``n . M / pi`` with the texel's moment ``M = sum_s d omega_s w_s``; only the texels that
    straddle the plane are summed sub-sample by sub-sample, and those below it are 0."""
    cos_centre = normals @ info.centres.T  # (kc, p)
    margin = np.sin(np.minimum(info.radius, 0.5 * math.pi)).astype(cos_centre.dtype)
    tau = normals @ level.moment.T
    tau *= 1.0 / np.pi
    tau[cos_centre <= margin[None, :]] = 0.0
    straddle = np.abs(cos_centre) <= margin[None, :]
    idx = _pack(straddle)
    if idx is not None:
        kc = idx.shape[0]
        g = level.dirs[idx].reshape(kc, -1, 3)  # (kc, m * s2, 3)
        ci = np.matmul(g, normals[:, :, None])[..., 0]
        wcos = np.maximum(ci, 0.0)
        wcos *= level.weights[idx].reshape(kc, -1)
        part = np.einsum("kts->kt", wcos.reshape(kc, idx.shape[1], -1))
        part *= 1.0 / np.pi
        np.put_along_axis(tau, idx, part, axis=1)
    out[:, index] = tau


def _pack(mask: BoolArray) -> IntArray | None:
    """Column indices of the True entries of each row, packed left, padded with the row's
    first index (a duplicate index later writes the same value twice); None if all False."""
    kc, p = mask.shape
    counts = np.count_nonzero(mask, axis=1)
    m = int(counts.max(initial=0))
    if m == 0:
        return None
    if m >= p:
        return np.broadcast_to(np.arange(p), (kc, p))
    rows_nz, cols_nz = np.nonzero(mask)
    start = np.zeros(kc, dtype=np.intp)
    np.cumsum(counts[:-1], out=start[1:])
    first = np.where(counts > 0, cols_nz[np.minimum(start, cols_nz.size - 1)], 0)
    idx = np.repeat(first[:, None], m, axis=1)
    idx[rows_nz, np.arange(rows_nz.size) - start[rows_nz]] = cols_nz
    return idx


def _texel_sums(
    lobe: Lobe,
    level: _Level,
    idx: IntArray,
    normals: FloatArray,
    views: FloatArray,
    cos_o: FloatArray,
) -> FloatArray:
    """``sum_s f max(0, cos_i) d omega_s`` over the sub-samples of the texels ``idx`` (k, m)."""
    kc = idx.shape[0]
    s2 = level.dirs.shape[1]
    dtype = level.dirs.dtype
    if dtype == np.float32 and float(getattr(lobe, "exponent", 0.0)) > _F32_EXPONENT:
        # x^N from float32 vectors has a relative error of ~N * 1e-7, systematic per sample
        # through the rounded norms of n and v: use float64 for very sharp lobes (their
        # windows hold few texels, so this costs little).
        normals, _ = _unit(normals.astype(np.float64))
        views, _ = _unit(views.astype(np.float64))
        cos_o = np.einsum("kd,kd->k", normals, views)
        level = _level(*level.key, "float64")
    rows, is_power = _lobe_rows(lobe, normals, views, cos_o)
    g = level.dirs[idx].reshape(kc, -1, 3)  # (kc, m * s2, 3)
    w = level.weights[idx].reshape(kc, -1)
    dots = np.matmul(rows, g.transpose(0, 2, 1))  # (kc, 2, m * s2)
    ci = dots[:, 0]
    wcos = np.maximum(ci, 0.0)
    wcos *= w
    vals = _lobe_times(lobe, is_power, ci, dots[:, 1], cos_o, wcos)
    tau = np.einsum("kts->kt", vals.reshape(kc, -1, s2))  # much faster than sum(-1) here
    return tau.astype(dtype, copy=False)


def _windowed(
    plan: _Plan,
    fine: _Level,
    base: _Level,
    info: _MapInfo,
    normals: FloatArray,
    views: FloatArray,
    cos_o: FloatArray,
    out: FloatArray,
) -> None:
    """Evaluate one lobe on the texels within its cut-off cone only: at the lobe's fine
    sub-sampling within its core angle (plus a texel), at the base sub-sampling beyond."""
    sup = plan.window
    assert sup is not None
    axis = sup.view_coef * views + (sup.normal_coef * cos_o)[:, None] * normals
    norm = np.linalg.norm(axis, axis=1, keepdims=True)
    axis = axis / np.where(norm > 0, norm, 1.0)
    cos_axis = axis @ info.centres.T
    reach = np.cos(np.minimum(sup.cut_angle + info.radius, math.pi)).astype(axis.dtype)
    window = cos_axis >= reach[None, :]
    parts = [(window, fine)]
    if fine is not base and sup.core_angle < sup.cut_angle:
        core_reach = np.cos(np.minimum(sup.core_angle + info.radius, math.pi))
        core_reach = core_reach.astype(axis.dtype)
        core = cos_axis >= core_reach[None, :]
        parts = [(core, fine), (window & ~core, base)]
    target = out[:, plan.index]
    target[...] = 0.0
    for mask, level in parts:
        idx = _pack(mask)
        if idx is not None:
            tau = _texel_sums(plan.lobe, level, idx, normals, views, cos_o)
            np.put_along_axis(target, idx, tau, axis=1)


def _slices(
    kind: str,
    basis: BRDFBasis,
    normals: FloatArray,
    views: FloatArray,
    n: int,
    ss: int,
    adaptive: bool,
    dtype: str,
    options: SliceOptions,
) -> FloatArray:
    """Engine: ``(k, n_lobes, n * n)`` slices for unit normals / views in one common frame.

    Chunks of samples are independent and write disjoint rows of the output, so they run in a
    thread pool (numpy releases the GIL in its loops)."""
    k = normals.shape[0]
    p = n * n
    info = _map_info(kind, n, dtype)
    plans = _plan(basis.lobes, info, ss, adaptive, options)
    workers = options.resolved_workers()
    out = np.zeros((k, len(plans), p), dtype=dtype)
    cos_o = np.einsum("kd,kd->k", normals, views)
    dense_levels = sorted({pl.ss for pl in plans if pl.window is None})
    per_sample = max(pl.texels * pl.ss * pl.ss * 2 for pl in plans)
    chunk = max(1, _CHUNK_ELEMENTS // per_sample)

    def run(start: int) -> None:
        sl = slice(start, min(start + chunk, k))
        nrm, vw, co = normals[sl], views[sl], cos_o[sl]
        block = out[sl]
        for r in dense_levels:
            group = [pl for pl in plans if pl.window is None and pl.ss == r]
            level = _level(kind, n, r, dtype)
            for pl in group:
                if isinstance(pl.lobe, Lambert):
                    _lambert(pl.index, level, info, nrm, block)
            group = [pl for pl in group if not isinstance(pl.lobe, Lambert)]
            if group:
                _dense(group, level, nrm, vw, co, block)
        for pl in plans:
            if pl.window is not None:
                fine, base = _level(kind, n, pl.ss, dtype), _level(kind, n, ss, dtype)
                _windowed(pl, fine, base, info, nrm, vw, co, block)
        block[co <= 0] = 0.0

    starts = range(0, k, chunk)
    if workers <= 1 or len(starts) <= 1:
        for start in starts:
            run(start)
    else:
        for level_ss in {pl.ss for pl in plans} | {ss}:
            _level(kind, n, level_ss, dtype)  # build the caches before the threads start
        with ThreadPoolExecutor(max_workers=min(workers, len(starts))) as pool:
            for _ in pool.map(run, starts):
                pass
    return out


def _check_basis(basis: object) -> BRDFBasis:
    if not isinstance(basis, BRDFBasis):
        raise TypeError(f"basis={basis!r} but expected a BRDFBasis (e.g. default_basis())")
    return basis


def _check_options(options: object) -> SliceOptions:
    if options is None:
        return SliceOptions()
    if not isinstance(options, SliceOptions):
        raise TypeError(f"options={options!r} but expected a SliceOptions or None")
    return options


def _check_map_size(n: object) -> int:
    if isinstance(n, bool) or not isinstance(n, int | np.integer) or n <= 0 or n % 2 != 0:
        raise ValueError(f"n={n!r} but expected a positive even integer (a power of two)")
    return int(n)


def tabulate_slice(
    basis: BRDFBasis,
    wo: npt.ArrayLike,
    n: int,
    ss: int = 4,
    adaptive: bool = True,
    *,
    options: SliceOptions | None = None,
) -> Float64Array:
    """BRDF slices ``tau_b`` on the hemi-octahedral map of the local frame, cosine included.

    Parameters
    ----------
    basis : BRDFBasis
        The lobes ``f_b``.
    wo : array_like of shape (3,) or (k, 3)
        View directions in the local frame (normalised here).
    n : int
        Map size, a positive even integer.
    ss : int, default 4
        Sub-samples per texel along each axis everywhere (1: point sampling at the texel
        centre, with the exact texel solid angle).
    adaptive : bool, default True
        Refine narrow lobes (those with a :meth:`Lobe.support`): evaluate them only on the
        texels within their cut-off cone (values below ``options.cut`` = 1e-5 of the peak are
        dropped), sub-sampled finely enough for ``options.rtol`` (at least ``ss`` per axis).
        False: every lobe on every texel with ``ss x ss`` sub-samples.
    options : SliceOptions, optional
        Refinement tolerance, lobe cut-off and threads (defaults: :class:`SliceOptions`).

    Returns
    -------
    tau : ndarray of shape (k, n_lobes, n, n) or (n_lobes, n, n), dtype float64
        ``tau[..., b, j, i] = sum_s f_b(w_s, wo) max(0, w_s.z) d omega_s`` over the sub-texels
        ``s`` of texel ``(i, j)``; the leading axis follows ``wo``. Views at or below the
        horizon (or zero-length) give zero slices.

    Raises
    ------
    TypeError
        If ``basis`` is not a BRDFBasis.
    ValueError
        If ``wo`` is not of shape (3,) or (k, 3) or holds non-finite values, ``n`` is not a
        positive even integer or ``ss`` not a positive integer.

    Notes
    -----
    ALGORITHMS.md 6.4: storing the integral over each texel folds the solid angle into the
    slice, so ``sum_k tau_b[k]`` is the directional albedo and products with lighting are
    plain sums. Sub-texel directions and exact solid angles come from
    :func:`relight.sphere.hemioct_supersample`. Measured energy errors against the exact
    albedo for Phong(500) at ``n = 32`` and views 0-60 degrees: point sampling
    (``ss=1, adaptive=False``) from -15 % to +10 % depending on the view's azimuth, 4 x 4
    everywhere up to 0.09 %, the default (``ss=4``, adaptive) up to 0.04 %.
    """
    b = _check_basis(basis)
    n_ = _check_map_size(n)
    ss_ = _check_int(ss, "ss", low=1)
    w = np.asarray(wo, dtype=np.float64)
    if w.shape != (3,) and (w.ndim != 2 or w.shape[1] != 3):
        raise ValueError(f"wo.shape={w.shape} but expected (3,) or (k, 3)")
    if not np.all(np.isfinite(w)):
        raise ValueError("wo holds non-finite values but expected finite view directions")
    views, ok = _unit(np.atleast_2d(w))
    normals = np.broadcast_to(np.array([0.0, 0.0, 1.0]), views.shape).copy()
    out = _slices(
        "hemi",
        b,
        normals,
        np.ascontiguousarray(views),
        n_,
        ss_,
        bool(adaptive),
        "float64",
        _check_options(options),
    )
    out[~ok] = 0.0
    out = out.reshape(views.shape[0], len(b), n_, n_)
    return np.asarray(out[0] if w.ndim == 1 else out)


def world_slices(
    basis: BRDFBasis,
    normals: npt.ArrayLike,
    views: npt.ArrayLike,
    n: int,
    ss: int = 2,
    adaptive: bool = True,
    *,
    options: SliceOptions | None = None,
) -> Float32Array:
    """BRDF slices of many samples on the world-frame full-sphere octahedral map.

    Parameters
    ----------
    basis : BRDFBasis
        The lobes ``f_b``.
    normals : array_like of shape (k, 3)
        Surface normals in the world frame (normalised here).
    views : array_like of shape (k, 3)
        View directions (towards the camera) in the world frame (normalised here).
    n : int
        Size of the octahedral map, a positive even integer.
    ss : int, default 2
        Sub-samples per texel along each axis for the wide lobes (and Lambert).
    adaptive : bool, default True
        Narrow lobes are evaluated only near their axis (the mirror direction for Phong),
        with finer sub-sampling there; see :func:`tabulate_slice`.
    options : SliceOptions, optional
        Refinement tolerance, lobe cut-off and threads (defaults: :class:`SliceOptions`).

    Returns
    -------
    tau : ndarray of shape (k, n_lobes, n, n), dtype float32
        ``tau[k, b, j, i] = sum_s f_b(Q_k w_s, Q_k v_k) max(0, n_k . w_s) d omega_s`` over the
        sub-texels ``s`` of texel ``(i, j)`` (:func:`relight.sphere.oct_supersample`), with
        ``Q_k`` the ``local_from_world`` frame of :func:`relight.sphere.local_frames`. Zero for
        directions below the tangent plane, for views at or below it, and for samples whose
        normal or view is zero-length or not finite.

    Raises
    ------
    TypeError
        If ``basis`` is not a BRDFBasis.
    ValueError
        If ``normals`` and ``views`` are not both of shape (k, 3), ``n`` is not a positive
        even integer or ``ss`` not a positive integer.

    Notes
    -----
    The direct world-frame evaluation of ALGORITHMS.md 4.6 (no wavelet rotation). Every lobe
    here is isotropic, so ``f_b(Q w, Q v)`` depends on ``Q`` only through the normal: it is a
    function of ``n . w``, ``n . v`` and ``w . v``, and a Phong or Lafortune lobe is
    ``k max(0, w . c)^N`` with the world-frame axis ``c = C_xy v + (C_z - C_xy)(n . v) n``.
    So each texel costs one or two small matrix products per sample instead of a rotation.
    Lambert (and wide lobes) are evaluated on every sub-texel; a narrow lobe only on the
    texels of its cut-off cone, finely sub-sampled within its core (``SliceOptions``).
    Computed in float32, in chunks of about 2e6 sub-direction evaluations, so memory stays
    bounded whatever ``k`` (the output itself is ``k n_lobes n^2`` floats: 12 KiB per sample
    at ``n = 32`` for three lobes). A ``cos^N`` lobe computed from float32 unit vectors has a
    relative error of about ``N * 1e-7`` that is systematic per sample (through the rounded
    norms of ``n`` and ``v``), so lobes with ``N > 2000`` are windowed in float64.

    Measured (numpy + OpenBLAS, ``default_basis()``, ``ss = 2``, calls of 1e4 samples): about
    6 s of one core per 1e5 samples at ``n = 32`` and 4.5 s at ``n = 16``; about 3.5 s wall
    with ``SliceOptions(workers=2)`` on an idle 2-core machine. Energy errors against the
    directional albedo stay below 0.11 % (``n = 16``) and 0.05 % (``n = 32``) for views up to
    80 degrees.
    """
    b = _check_basis(basis)
    n_ = _check_map_size(n)
    ss_ = _check_int(ss, "ss", low=1)
    nrm = np.asarray(normals, dtype=np.float64)
    vw = np.asarray(views, dtype=np.float64)
    if nrm.ndim != 2 or nrm.shape[1] != 3:
        raise ValueError(f"normals.shape={nrm.shape} but expected (k, 3)")
    if vw.shape != nrm.shape:
        raise ValueError(f"views.shape={vw.shape} but expected {nrm.shape} like normals")
    frames, valid = sphere.local_frames(nrm)
    unit_n = frames[:, 2, :]
    unit_v, ok_v = _unit(vw)
    good = valid & ok_v
    out = _slices(
        "oct",
        b,
        np.ascontiguousarray(unit_n, dtype=np.float32),
        np.ascontiguousarray(unit_v, dtype=np.float32),
        n_,
        ss_,
        bool(adaptive),
        "float32",
        _check_options(options),
    )
    out[~good] = 0.0
    return np.asarray(out.reshape(nrm.shape[0], len(b), n_, n_), dtype=np.float32)
