"""Linearisation: photo code values to linear RGB, plus the mask of pixels fit to be measured.

The kernels (:func:`srgb_to_linear`, :func:`linear_to_srgb`, :func:`overexposure_mask`,
:func:`invalid_mask`) take and return arrays; :func:`linearise` combines them for one decoded
:class:`~relight.imageio.Photo` and an optional user mask.

A pixel is *valid* (used as an observation later) when it lies on the object (user mask), is not
overexposed in any channel (nor within ``dilate_px`` of such a pixel: blooming and JPEG ringing
spread clipping around a highlight) and holds a finite, non-negative value in every channel.
"""

from __future__ import annotations

import enum
import functools
import math
import warnings
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np
import numpy.typing as npt

from relight.imageio import Photo


@functools.cache
def _colour() -> Any:
    """colour-science, imported on first use: ``import colour`` takes about 1.1 s (it loads
    its plotting package too), most of a per-photo job's start-up, and linear photos (EXR/HDR)
    never need it."""
    with warnings.catch_warnings():
        # colour-science announces at import that its plotting needs matplotlib; we plot nothing.
        warnings.filterwarnings("ignore", message='"Matplotlib" related API features')
        import colour

    return colour


__all__ = [
    "Encoding",
    "LinearImage",
    "LineariseOptions",
    "decoding_summary",
    "invalid_mask",
    "linear_to_srgb",
    "linearise",
    "overexposure_mask",
    "srgb_to_linear",
]

# colour-science works in float64; converting in slices bounds the temporaries it allocates
# (several per call) to a few tens of MB whatever the photo's size.
_CHUNK = 1 << 21


class Encoding(enum.StrEnum):
    """How the code values of 8/16-bit photos relate to linear radiance."""

    SRGB = "srgb"
    """IEC 61966-2-1 sRGB transfer function (JPEGs and most PNG/TIFF from cameras)."""
    LINEAR = "linear"
    """Code values are proportional to radiance (linear TIFF/PNG from a raw converter)."""


@dataclass(kw_only=True)
class LineariseOptions:
    """Options of :func:`linearise`.

    Parameters
    ----------
    encoding : Encoding or str, default "srgb"
        Transfer function of 8/16-bit photos: "srgb" or "linear". Float photos (EXR, HDR) are
        linear by definition and need "linear".
    overexposure_level : float, default 0.98
        In encoded units, (0, 1]: a pixel of an 8/16-bit photo with any channel at or above
        this level is overexposed.
    float_saturation : float or None, default None
        For float photos: linear level at or above which a pixel counts as saturated
        (overexposed); positive and finite. None: never.
    dilate_px : int, default 2
        Radius in pixels of the disc by which overexposed pixels are dilated; 0 disables.
    """

    encoding: Encoding = Encoding.SRGB
    overexposure_level: float = 0.98
    float_saturation: float | None = None
    dilate_px: int = 2

    def __post_init__(self) -> None:
        try:
            self.encoding = Encoding(self.encoding)
        except ValueError:
            allowed = ", ".join(repr(e.value) for e in Encoding)
            raise ValueError(f"encoding={self.encoding!r} but expected one of {allowed}") from None
        level = _real(self.overexposure_level, "overexposure_level")
        if not 0.0 < level <= 1.0:
            raise ValueError(f"overexposure_level={level!r} but expected a value in (0, 1]")
        self.overexposure_level = level
        if self.float_saturation is not None:
            sat = _real(self.float_saturation, "float_saturation")
            if not (sat > 0.0 and math.isfinite(sat)):
                raise ValueError(
                    f"float_saturation={sat!r} but expected a positive finite level or None"
                )
            self.float_saturation = sat
        self.dilate_px = _check_radius(self.dilate_px)


@dataclass
class LinearImage:
    """Result of :func:`linearise`.

    Parameters
    ----------
    rgb : ndarray of shape (H, W, 3), float32
        Linear RGB; invalid pixels (NaN, Inf, negative) are set to 0, overexposed ones keep
        their (clipped) value.
    valid : ndarray of shape (H, W), bool
        ``user_mask & ~overexposed & ~invalid``.
    stats : dict of str to int
        ``pixels`` (H x W), ``object_pixels`` (in the user mask), ``overexposed`` and
        ``invalid`` (object pixels flagged so; a pixel can be both), ``valid``.
    """

    rgb: npt.NDArray[np.float32]
    valid: npt.NDArray[np.bool_]
    stats: dict[str, int] = field(default_factory=dict)


# --------------------------------------------------------------------------------------------
# kernels


def srgb_to_linear(x: npt.ArrayLike) -> npt.NDArray[np.float32]:
    """Decode sRGB-encoded values to linear (the sRGB EOTF).

    Parameters
    ----------
    x : array_like of any shape, floating
        Encoded values, nominally in [0, 1] (code value / 255 or / 65535). Values outside are
        extended: the linear segment below 0, the power law above 1.

    Returns
    -------
    ndarray of the same shape, float32
        Linear values.

    Raises
    ------
    TypeError
        If ``x`` is not floating point (divide integer code values by 255 or 65535 first).

    Notes
    -----
    IEC 61966-2-1, as ``colour.cctf_decoding(x, function="sRGB")``:

    .. math:: L = V / 12.92 \\quad (V \\le 0.04045), \\qquad
              L = ((V + 0.055) / 1.055)^{2.4} \\quad \\text{otherwise.}

    References
    ----------
    IEC 61966-2-1:1999, Multimedia systems and equipment - Colour measurement and management -
    Part 2-1: Default RGB colour space - sRGB.
    """
    return _apply_cctf(x, _colour().cctf_decoding, "srgb_to_linear")


def linear_to_srgb(x: npt.ArrayLike) -> npt.NDArray[np.float32]:
    """Encode linear values with the sRGB transfer function (inverse of :func:`srgb_to_linear`).

    Parameters
    ----------
    x : array_like of any shape, floating
        Linear values, nominally in [0, 1].

    Returns
    -------
    ndarray of the same shape, float32
        Encoded values.

    Raises
    ------
    TypeError
        If ``x`` is not floating point.

    Notes
    -----
    As ``colour.cctf_encoding(x, function="sRGB")`` (the tests hold the two to 1e-7), but in
    NumPy: encoding serves only outputs for display (figures, PLY colours, the sRGB error
    measures), and importing colour-science for it cost every relight and re-render job
    about 1.2 s; decoding photos, the linearisation itself, stays with colour-science.

    .. math:: V = 12.92 L \\quad (L \\le 0.0031308), \\qquad
              V = 1.055 L^{1/2.4} - 0.055 \\quad \\text{otherwise.}
    """
    return _apply_cctf(x, _encode_srgb, "linear_to_srgb")


def _encode_srgb(v: npt.NDArray[np.floating], function: str) -> npt.NDArray[np.float64]:
    """The sRGB encoding (IEC 61966-2-1) in float64, with colour-science's signature."""
    del function  # always "sRGB"
    lin = np.asarray(v, dtype=np.float64)
    with np.errstate(invalid="ignore"):
        curve = 1.055 * np.power(np.maximum(lin, 0.0031308), 1.0 / 2.4) - 0.055
    return np.where(lin <= 0.0031308, 12.92 * lin, curve)


def overexposure_mask(
    encoded: npt.NDArray[np.floating], level: float, dilate_px: int
) -> npt.NDArray[np.bool_]:
    """Pixels with any channel at or above ``level``, dilated by a disc of radius ``dilate_px``.

    Parameters
    ----------
    encoded : ndarray of shape (H, W, C) or (H, W), floating
        Values in the units of ``level`` (encoded units for 8/16-bit photos, linear units for
        float photos). NaN never counts as overexposed.
    level : float
        Threshold, inclusive.
    dilate_px : int
        Radius of the dilation disc, >= 0: a pixel is flagged when it lies within Euclidean
        distance ``dilate_px`` of a pixel at or above ``level``.

    Returns
    -------
    ndarray of shape (H, W), bool

    Raises
    ------
    TypeError
        If ``encoded`` is not a floating-point ndarray, or ``dilate_px`` not an int.
    ValueError
        If ``encoded`` is not 2-D or 3-D, ``level`` is not finite or ``dilate_px`` < 0.
    """
    values = _check_image(encoded, "encoded")
    if not np.issubdtype(values.dtype, np.floating):
        raise TypeError(f"{values.dtype=} but expected a floating dtype (code values / 255)")
    threshold = _real(level, "level")
    if not math.isfinite(threshold):
        raise ValueError(f"level={level!r} but expected a finite number")
    radius = _check_radius(dilate_px)
    mask = values[:, :, 0] >= threshold
    for c in range(1, values.shape[2]):  # faster than np.any(axis=2) over a short last axis
        mask |= values[:, :, c] >= threshold
    if radius == 0 or not mask.any():
        return mask
    grown = cv2.dilate(mask.view(np.uint8), _disc(radius))
    return grown.astype(bool)


def invalid_mask(pixels: npt.NDArray[np.number]) -> npt.NDArray[np.bool_]:
    """Pixels with any channel NaN, +Inf, -Inf or negative.

    Parameters
    ----------
    pixels : ndarray of shape (H, W, C) or (H, W), numeric
        Values (linear radiance for float photos). Negative zero is valid.

    Returns
    -------
    ndarray of shape (H, W), bool

    Raises
    ------
    TypeError
        If ``pixels`` is not a numeric ndarray.
    ValueError
        If ``pixels`` is not 2-D or 3-D.
    """
    values = _check_image(pixels, "pixels")
    if not np.issubdtype(values.dtype, np.number) or np.issubdtype(
        values.dtype, np.complexfloating
    ):
        raise TypeError(f"{values.dtype=} but expected a real numeric dtype")
    if not np.issubdtype(values.dtype, np.floating):
        return np.any(values < 0, axis=2)
    # valid <=> 0 <= v < inf; NaN fails both comparisons, -0.0 passes
    ok = np.ones(values.shape[:2], dtype=bool)
    for c in range(values.shape[2]):
        channel = values[:, :, c]
        ok &= channel >= 0
        ok &= channel < np.inf
    return ~ok


# --------------------------------------------------------------------------------------------
# driver


def linearise(
    photo: Photo,
    user_mask: npt.NDArray[np.bool_] | None = None,
    options: LineariseOptions | None = None,
) -> LinearImage:
    """Linear RGB and the mask of usable pixels for one photo.

    Parameters
    ----------
    photo : Photo
        A decoded photo (:func:`relight.imageio.read_photo`); not modified.
    user_mask : ndarray of shape (H, W), bool, optional
        The object (True) in this photo, e.g. from :func:`relight.imageio.read_mask`; None
        means the whole image. Not modified.
    options : LineariseOptions, optional
        Defaults to ``LineariseOptions()``.

    Returns
    -------
    LinearImage
        ``rgb`` (H, W, 3) float32 linear with invalid pixels zeroed, ``valid`` (H, W) bool,
        ``stats`` counts.

    Raises
    ------
    TypeError
        If ``photo`` is not a Photo, ``user_mask`` not a bool ndarray or ``options`` not
        LineariseOptions.
    ValueError
        If ``user_mask`` does not have the photo's shape, or a float photo (EXR/HDR, linear
        by definition) is given with ``encoding="srgb"``.

    Notes
    -----
    8/16-bit photos: overexposure is tested on the encoded values against
    ``overexposure_level``; the values are then decoded with :func:`srgb_to_linear`
    (``encoding="srgb"``) or taken as linear code values, ``code / (2**bits - 1)``
    (``encoding="linear"``). Float photos pass through unchanged and are overexposed only at
    or above ``float_saturation``, when it is set. In both cases overexposed pixels are dilated
    by ``dilate_px``.
    """
    if not isinstance(photo, Photo):
        raise TypeError(f"photo is {type(photo).__name__} but expected relight.imageio.Photo")
    opts = LineariseOptions() if options is None else options
    if not isinstance(opts, LineariseOptions):
        raise TypeError(f"options is {type(opts).__name__} but expected LineariseOptions")
    pixels = photo.pixels
    shape = photo.shape
    if user_mask is None:
        on_object = np.ones(shape, dtype=bool)
    else:
        if not isinstance(user_mask, np.ndarray) or user_mask.dtype != np.bool_:
            got = user_mask.dtype if isinstance(user_mask, np.ndarray) else type(user_mask)
            raise TypeError(f"user_mask is {got} but expected a bool ndarray (read_mask)")
        if user_mask.shape != shape:
            raise ValueError(
                f"{photo.path}: {user_mask.shape=} but the photo's shape is {shape}; "
                "expected equal (H, W)"
            )
        on_object = user_mask

    invalid = invalid_mask(pixels)
    if photo.is_float:
        if opts.encoding is Encoding.SRGB:
            raise ValueError(
                f"{photo.path}: a float image ({photo.bit_depth}-bit, linear radiance) cannot "
                "be sRGB-decoded; encoding='srgb' applies to 8/16-bit photos only, use "
                "encoding='linear'"
            )
        if opts.float_saturation is None:
            overexposed = np.zeros(shape, dtype=bool)
        else:
            overexposed = overexposure_mask(pixels, opts.float_saturation, opts.dilate_px)
        rgb = pixels.copy()
    else:
        overexposed = overexposure_mask(pixels, opts.overexposure_level, opts.dilate_px)
        if opts.encoding is Encoding.SRGB:
            decoded = _srgb_decode_codes(pixels, photo.bit_depth)
            rgb = srgb_to_linear(pixels) if decoded is None else decoded
        else:
            rgb = pixels.copy()
    rgb[invalid] = 0.0
    valid = on_object & ~overexposed & ~invalid
    stats = {
        "pixels": int(shape[0] * shape[1]),
        "object_pixels": int(np.count_nonzero(on_object)),
        "overexposed": int(np.count_nonzero(on_object & overexposed)),
        "invalid": int(np.count_nonzero(on_object & invalid)),
        "valid": int(np.count_nonzero(valid)),
    }
    return LinearImage(rgb=rgb, valid=valid, stats=stats)


def decoding_summary(photo: Photo, options: LineariseOptions | None = None) -> str:
    """One line saying how :func:`linearise` treats a photo: decoded, or passed through.

    Parameters
    ----------
    photo : Photo
    options : LineariseOptions, optional

    Returns
    -------
    str
        For example ``"8-bit sRGB: decoded to linear, overexposed at code >= 0.98"`` or
        ``"32-bit float (EXR/HDR, linear): sRGB decoding skipped, pixels passed through; saturation
        mask only (>= 20)"``; the job log prints it, so a skipped decoding is visible.
    """
    opts = LineariseOptions() if options is None else options
    if photo.is_float:
        level = (
            "none (float_saturation not set)"
            if opts.float_saturation is None
            else f">= {opts.float_saturation:g}"
        )
        return (
            f"{photo.bit_depth}-bit float (EXR/HDR, linear): sRGB decoding skipped, pixels "
            f"passed through; saturation mask only ({level})"
        )
    level = f"overexposed at code >= {opts.overexposure_level:g}"
    if opts.encoding is Encoding.LINEAR:
        return (
            f"{photo.bit_depth}-bit, encoding linear: sRGB decoding skipped, code values taken "
            f"as linear; {level}"
        )
    return f"{photo.bit_depth}-bit sRGB: decoded to linear; {level}"


# --------------------------------------------------------------------------------------------
# helpers


def _apply_cctf(
    x: npt.ArrayLike, function: Callable[..., npt.ArrayLike], name: str
) -> npt.NDArray[np.float32]:
    values = np.asarray(x)
    if not np.issubdtype(values.dtype, np.floating):
        raise TypeError(
            f"{name} expects floating-point values but got dtype={values.dtype}; divide "
            "integer code values by 255 or 65535 first"
        )
    out = np.empty(values.shape, dtype=np.float32)
    flat_in = values.reshape(-1)
    flat_out = out.reshape(-1)
    for start in range(0, flat_in.size, _CHUNK):
        part = slice(start, start + _CHUNK)
        flat_out[part] = function(flat_in[part], function="sRGB")
    return out


def _srgb_decode_codes(
    pixels: npt.NDArray[np.float32], bit_depth: int
) -> npt.NDArray[np.float32] | None:
    """:func:`srgb_to_linear` by table look-up for values that are all ``code / (2**bits - 1)``.

    Bit-identical to ``srgb_to_linear(pixels)`` (the table is made with it) and about four times
    faster on a photo; None when some value is not such a code (a hand-made Photo).
    """
    levels = np.float32((1 << bit_depth) - 1)
    with np.errstate(invalid="ignore"):
        codes = np.rint(pixels * levels)
    if not (codes.min() >= 0 and codes.max() <= levels):  # also False for NaN
        return None
    index = codes.astype(np.uint8 if bit_depth == 8 else np.uint16)
    if not np.array_equal(index.astype(np.float32) / levels, pixels):
        return None
    table = srgb_to_linear(np.arange(int(levels) + 1, dtype=np.float32) / levels)
    if bit_depth == 8:
        return np.asarray(cv2.LUT(index, table), dtype=np.float32)  # 3x faster than indexing
    return table[index]


def _check_image(arr: np.ndarray, name: str) -> np.ndarray:
    """(H, W, C) view of an (H, W) or (H, W, C) ndarray."""
    if not isinstance(arr, np.ndarray):
        raise TypeError(f"{name} is {type(arr).__name__} but expected numpy.ndarray")
    if arr.ndim == 2:
        return arr[:, :, np.newaxis]
    if arr.ndim != 3:
        raise ValueError(f"{name}.shape={arr.shape} but expected (H, W) or (H, W, C)")
    return arr


def _real(value: object, name: str) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float | np.integer | np.floating):
        raise TypeError(f"{name}={value!r} but expected a real number")
    return float(value)


def _check_radius(dilate_px: object) -> int:
    if isinstance(dilate_px, bool) or not isinstance(dilate_px, int | np.integer):
        raise TypeError(f"dilate_px={dilate_px!r} but expected an int >= 0")
    if dilate_px < 0:
        raise ValueError(f"dilate_px={dilate_px!r} but expected an int >= 0")
    return int(dilate_px)


def _disc(radius: int) -> npt.NDArray[np.uint8]:
    """(2r+1, 2r+1) structuring element, 1 where x^2 + y^2 <= r^2.

    Built by hand: ``cv2.getStructuringElement(MORPH_ELLIPSE)`` is not this disc (for r = 2 it
    also holds (+-1, +-2)).
    """
    yy, xx = np.mgrid[-radius : radius + 1, -radius : radius + 1]
    return (xx * xx + yy * yy <= radius * radius).astype(np.uint8)
