"""Image I/O at the edge of the package: decoding photos and masks, writing EXR and PNG.

Every reader raises :class:`ImageError` (a :class:`ValueError`) whose message starts with the
file's path and says what is wrong with it; every writer replaces its target atomically, so a
crashed or interrupted job never leaves a half-written file under the final name.

Formats read by :func:`read_photo` and :func:`read_mask`:

=============  ===========================  ===============================================
extension      decoder                      values
=============  ===========================  ===============================================
.jpg .jpeg     OpenCV (IMREAD_UNCHANGED)    8-bit code values / 255
.png           OpenCV (IMREAD_UNCHANGED)    8- or 16-bit code values / 255 or / 65535
.tif .tiff     OpenCV (IMREAD_UNCHANGED)    8-/16-bit code values, or 32-bit float as is
.exr           OpenEXR 3.x                  half or float, linear radiance
.hdr .pic      OpenCV (Radiance RGBE)       float, linear radiance
=============  ===========================  ===============================================

Orientation: the EXIF orientation tag (0x0112) of JPEG and PNG files is read with Pillow and
applied here, because OpenCV's ``IMREAD_UNCHANGED`` ignores it for those formats. OpenCV's TIFF
decoder applies the TIFF orientation tag (274, the same tag) itself, whatever the flags, so it is
not applied a second time. Either way the pixels come out as Pillow's
``ImageOps.exif_transpose`` shows them.

Damaged data: libjpeg decodes a JPEG whose scan is damaged by inventing the missing pixels and
only warns on stderr. The readers capture what the C decoders print while decoding and refuse a
photo whose decoder reports lost data; other decoder messages are logged as warnings naming
the file.
"""

from __future__ import annotations

import contextlib
import io
import logging
import os
import re
import secrets
import sys
import tempfile
import threading
import warnings
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Final, TypeAlias

import cv2
import numpy as np
import numpy.typing as npt
import OpenEXR
from PIL import Image

__all__ = [
    "DEFAULT_MAX_PIXELS",
    "MIN_SIZE",
    "ImageError",
    "Photo",
    "atomic_path",
    "atomic_savez",
    "atomic_write_bytes",
    "read_exr",
    "read_mask",
    "read_photo",
    "write_exr",
    "write_mask",
    "write_png",
]

PathLike: TypeAlias = str | os.PathLike[str]

DEFAULT_MAX_PIXELS: Final[int] = 100_000_000
"""Default upper bound on width x height accepted by the readers."""

MIN_SIZE: Final[int] = 8
"""Smallest accepted width and height, in pixels."""

_JPEG_EXTS: Final = frozenset({".jpg", ".jpeg"})
_PNG_EXTS: Final = frozenset({".png"})
_TIFF_EXTS: Final = frozenset({".tif", ".tiff"})
_EXR_EXTS: Final = frozenset({".exr"})
_HDR_EXTS: Final = frozenset({".hdr", ".pic"})
_OPENCV_EXTS: Final = _JPEG_EXTS | _PNG_EXTS | _TIFF_EXTS
SUPPORTED_EXTENSIONS: Final = tuple(sorted(_OPENCV_EXTS | _EXR_EXTS | _HDR_EXTS))

# Pillow's names for the contents it finds; MPO is a multi-picture JPEG (many cameras).
_PIL_FORMATS: Final = {"JPEG": "JPEG", "MPO": "JPEG", "PNG": "PNG", "TIFF": "TIFF"}
_EXIF_ORIENTATION: Final[int] = 0x0112
_HDR_RESOLUTION: Final = re.compile(rb"([-+][XY]) (\d+) ([-+][XY]) (\d+)")
_HDR_HEADER_BYTES: Final[int] = 1 << 16

log = logging.getLogger(__name__)


class ImageError(ValueError):
    """A file that cannot be used as an image; the message names the file and the problem."""


@dataclass(frozen=True)
class Photo:
    """A decoded photograph.

    Parameters
    ----------
    pixels : ndarray of shape (H, W, 3), float32
        RGB values. For integer formats (``is_float`` False) the encoded code values divided by
        255 or 65535, in [0, 1]; for float formats (EXR, Radiance HDR, float TIFF) the stored
        values, linear radiance, which may hold NaN, Inf or negative numbers.
    is_float : bool
        True for formats that store floating-point linear values.
    bit_depth : int
        Bits per sample in the file: 8 or 16 for integer formats, 16 (half) or 32 for float
        formats (Radiance RGBE decodes to 32-bit float and is reported as 32).
    path : Path
        The file the photo was read from (used in messages).
    """

    pixels: npt.NDArray[np.float32]
    is_float: bool
    bit_depth: int
    path: Path

    def __post_init__(self) -> None:
        if not isinstance(self.path, Path):
            object.__setattr__(self, "path", Path(self.path))
        if not isinstance(self.pixels, np.ndarray):
            raise TypeError(f"pixels is {type(self.pixels).__name__} but expected numpy.ndarray")
        if self.pixels.dtype != np.float32:
            raise TypeError(f"{self.pixels.dtype=} but expected float32")
        if self.pixels.ndim != 3 or self.pixels.shape[2] != 3:
            raise ValueError(f"{self.pixels.shape=} but expected (H, W, 3)")
        allowed = (16, 32) if self.is_float else (8, 16)
        if self.bit_depth not in allowed:
            raise ValueError(
                f"bit_depth={self.bit_depth!r} with is_float={self.is_float} "
                f"but expected one of {allowed}"
            )

    @property
    def shape(self) -> tuple[int, int]:
        """(H, W) of the photo."""
        return (int(self.pixels.shape[0]), int(self.pixels.shape[1]))


@dataclass(frozen=True)
class _Decoded:
    """Decoded samples before conversion, oriented, channels in RGB order."""

    colour: np.ndarray  # (H, W, 1) or (H, W, 3), uint8 / uint16 / float16 / float32
    alpha: np.ndarray | None  # (H, W) or None
    is_float: bool
    bit_depth: int
    lossy: bool


# --------------------------------------------------------------------------------------------
# readers


def read_photo(path: PathLike, *, max_pixels: int = DEFAULT_MAX_PIXELS) -> Photo:
    """Decode a photograph into RGB float32.

    Parameters
    ----------
    path : str or PathLike
        A JPEG, PNG (8/16-bit), TIFF (8/16-bit or 32-bit float), OpenEXR (half/float) or
        Radiance HDR (.hdr, .pic) file.
    max_pixels : int, default 100_000_000
        Largest accepted width x height; larger images are refused before their pixels are
        decoded.

    Returns
    -------
    Photo
        ``pixels`` of shape (H, W, 3), float32, in RGB order. Grayscale (or a lone EXR ``Y``
        channel) is replicated into three channels, alpha is dropped, CMYK JPEGs come out RGB
        and the EXIF orientation is applied.

    Raises
    ------
    ImageError
        If the file is missing, empty, truncated, corrupt, of an unknown extension or an
        unsupported sample type, smaller than 8 x 8 or larger than ``max_pixels``. The message
        starts with the path.
    """
    file = Path(path)
    decoded = _decode(file, max_pixels=_check_max_pixels(max_pixels))
    colour = decoded.colour
    if decoded.is_float:
        pixels = colour.astype(np.float32)
    else:
        scale = np.float32(255 if decoded.bit_depth == 8 else 65535)
        pixels = colour.astype(np.float32) / scale
    if pixels.shape[2] == 1:
        pixels = np.repeat(pixels, 3, axis=2)
    return Photo(
        pixels=np.ascontiguousarray(pixels),
        is_float=decoded.is_float,
        bit_depth=decoded.bit_depth,
        path=file,
    )


def read_mask(
    path: PathLike,
    shape: tuple[int, int] | None = None,
    *,
    max_pixels: int = DEFAULT_MAX_PIXELS,
) -> npt.NDArray[np.bool_]:
    """Read an object mask from any image file that :func:`read_photo` accepts.

    Parameters
    ----------
    path : str or PathLike
        The mask image. The EXIF orientation is applied, as for photos.
    shape : tuple of int (H, W), optional
        Expected size (that of the photo the mask belongs to).
    max_pixels : int, default 100_000_000
        As for :func:`read_photo`.

    Returns
    -------
    ndarray of shape (H, W), bool
        True on the object.

    Raises
    ------
    ImageError
        For everything :func:`read_photo` refuses, and if ``shape`` is given and differs from
        the mask's size.
    ValueError
        If ``shape`` is not a pair of positive integers.

    Notes
    -----
    A pixel is on the object when any colour channel is nonzero (for JPEG, whose ringing leaves
    small nonzero values around edges: at least half the code range, 128 of 255). When the
    file has an alpha channel that is not fully opaque the alpha carries the mask instead
    (a cut-out: alpha nonzero is object), whatever the colour is. NaN counts as background.
    """
    file = Path(path)
    expected = None if shape is None else _check_shape(shape)
    decoded = _decode(file, max_pixels=_check_max_pixels(max_pixels))
    alpha = decoded.alpha
    if alpha is not None and not decoded.is_float and alpha.min() < np.iinfo(alpha.dtype).max:
        mask = alpha != 0
    else:
        values = decoded.colour
        if decoded.lossy:
            mask = np.any(values >= (1 << (decoded.bit_depth - 1)), axis=2)
        elif decoded.is_float:
            mask = np.any((values != 0) & ~np.isnan(values), axis=2)
        else:
            mask = np.any(values != 0, axis=2)
    if expected is not None and mask.shape != expected:
        raise ImageError(
            f"{file}: mask is {mask.shape[1]} x {mask.shape[0]} (W x H) but the photo is "
            f"{expected[1]} x {expected[0]}; expected shape {expected}, got {mask.shape}"
        )
    return np.ascontiguousarray(mask)


def read_exr(path: PathLike, channels: Sequence[str] = ("R", "G", "B")) -> npt.NDArray[np.float32]:
    """Read named channels of the first part of an OpenEXR file.

    Parameters
    ----------
    path : str or PathLike
        The .exr file.
    channels : sequence of str, default ("R", "G", "B")
        Channel names, in the order wanted along the last axis.

    Returns
    -------
    ndarray of shape (H, W, C), float32
        C = len(channels); half channels are widened to float32.

    Raises
    ------
    ImageError
        If the file cannot be decoded or a channel is missing, subsampled or not half/float.
    ValueError
        If ``channels`` is empty or repeats a name.
    """
    file = Path(path)
    names = _check_channel_names(channels)
    _check_file(file)
    planes, _ = _exr_planes(file, _open_exr(file), names)
    return np.stack([p.astype(np.float32) for p in planes], axis=2)


# --------------------------------------------------------------------------------------------
# writers


@contextlib.contextmanager
def atomic_path(path: PathLike) -> Iterator[Path]:
    """Yield a temporary path next to ``path`` and move it into place on success.

    Parameters
    ----------
    path : str or PathLike
        The final file. Its folder is created if missing.

    Yields
    ------
    Path
        A fresh, empty file in the same folder, named ``.<name>.<random>.tmp<suffix>`` so that
        writers that choose the format from the extension still work. Write it by name.

    Notes
    -----
    On normal exit the temporary file is fsynced and renamed over ``path`` with
    :func:`os.replace` (atomic on POSIX and Windows), then the folder is fsynced. If the body
    raises, the temporary file is removed and ``path`` is left as it was. The temporary file is
    created with mode 0o666 filtered by the umask, like an ordinary new file. A process killed
    outright (SIGKILL, power loss) cannot remove its temporary file; the next write of the same
    target removes such leftovers first, so a rerun leaves no stray ``.tmp`` files.
    """
    target = Path(path)
    target.parent.mkdir(parents=True, exist_ok=True)
    _remove_stale_temps(target)
    tmp = _reserve_temp(target)
    try:
        yield tmp
        _fsync_path(tmp)
        os.replace(tmp, target)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()
        raise
    _fsync_dir(target.parent)


def atomic_write_bytes(path: PathLike, data: bytes | bytearray | memoryview) -> None:
    """Write ``data`` to ``path`` atomically (see :func:`atomic_path`).

    Parameters
    ----------
    path : str or PathLike
        The final file; its folder is created if missing.
    data : bytes
        The complete contents (bytes, bytearray or memoryview).
    """
    if not isinstance(data, bytes | bytearray | memoryview):
        raise TypeError(f"data is {type(data).__name__} but expected bytes")
    with atomic_path(path) as tmp, open(tmp, "wb") as fh:
        fh.write(data)


def atomic_savez(path: PathLike, **arrays: Any) -> None:
    """``np.savez_compressed`` of ``arrays`` to ``path``, atomically (see :func:`atomic_path`).

    The path is used as given (no ``.npz`` is appended).
    """
    with atomic_path(path) as tmp, open(tmp, "wb") as fh:
        np.savez_compressed(fh, **arrays)


def write_exr(
    path: PathLike, rgb: npt.NDArray[np.floating], *, channels: Sequence[str] = ("R", "G", "B")
) -> None:
    """Write a float image to OpenEXR (32-bit float, ZIP compression), atomically.

    Parameters
    ----------
    path : str or PathLike
        Target ``.exr`` file; its folder is created if missing.
    rgb : ndarray of shape (H, W, C), floating
        Values, stored as float32. With a single channel name an (H, W) array is accepted.
    channels : sequence of str, default ("R", "G", "B")
        One name per channel (``rgb.shape[2]`` of them).

    Raises
    ------
    TypeError
        If ``rgb`` is not a floating-point ndarray.
    ValueError
        If the shape does not match the channel names, the names are empty or repeated, or
        the suffix is not ``.exr``.
    """
    target = Path(path)
    _check_suffix(target, ".exr")
    names = _check_channel_names(channels)
    if not isinstance(rgb, np.ndarray):
        raise TypeError(f"rgb is {type(rgb).__name__} but expected numpy.ndarray")
    if not np.issubdtype(rgb.dtype, np.floating):
        raise TypeError(f"{rgb.dtype=} but expected a floating dtype (float32)")
    values = rgb[..., np.newaxis] if rgb.ndim == 2 and len(names) == 1 else rgb
    if values.ndim != 3 or values.shape[2] != len(names) or 0 in values.shape:
        raise ValueError(f"{rgb.shape=} but expected (H, W, {len(names)}) for channels {names}")
    planes = {
        name: np.ascontiguousarray(values[..., i], dtype=np.float32) for i, name in enumerate(names)
    }
    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    with atomic_path(target) as tmp:
        OpenEXR.File(header, planes).write(str(tmp))


def write_png(path: PathLike, img: npt.NDArray[np.uint8] | npt.NDArray[np.uint16]) -> None:
    """Write an 8- or 16-bit grayscale or RGB PNG, atomically.

    Parameters
    ----------
    path : str or PathLike
        Target ``.png`` file; its folder is created if missing.
    img : ndarray of shape (H, W) or (H, W, 3), uint8 or uint16
        Gray or RGB (not BGR) code values.

    Raises
    ------
    TypeError
        If ``img`` is not a uint8/uint16 ndarray.
    ValueError
        If the shape is not (H, W) or (H, W, 3) or the suffix is not ``.png``.
    """
    target = Path(path)
    _check_suffix(target, ".png")
    if not isinstance(img, np.ndarray):
        raise TypeError(f"img is {type(img).__name__} but expected numpy.ndarray")
    if img.dtype not in (np.uint8, np.uint16):
        raise TypeError(f"{img.dtype=} but expected uint8 or uint16")
    if not (img.ndim == 2 or (img.ndim == 3 and img.shape[2] == 3)) or 0 in img.shape:
        raise ValueError(f"{img.shape=} but expected (H, W) or (H, W, 3)")
    bgr: npt.NDArray[np.unsignedinteger] = np.ascontiguousarray(
        img[..., ::-1] if img.ndim == 3 else img
    )
    ok, buf = cv2.imencode(".png", bgr)
    if not ok:
        raise OSError(f"{target}: OpenCV could not encode a {img.dtype} {img.shape} PNG")
    atomic_write_bytes(target, buf.tobytes())


def write_mask(path: PathLike, mask: npt.NDArray[np.bool_]) -> None:
    """Write a boolean mask as an 8-bit grayscale PNG (0 background, 255 object), atomically.

    Parameters
    ----------
    path : str or PathLike
        Target ``.png`` file.
    mask : ndarray of shape (H, W), bool

    Raises
    ------
    TypeError
        If ``mask`` is not a bool ndarray.
    ValueError
        If ``mask`` is not 2-D.
    """
    if not isinstance(mask, np.ndarray) or mask.dtype != np.bool_:
        got = mask.dtype if isinstance(mask, np.ndarray) else type(mask).__name__
        raise TypeError(f"mask is {got} but expected a bool ndarray")
    if mask.ndim != 2:
        raise ValueError(f"{mask.shape=} but expected (H, W)")
    write_png(path, mask.astype(np.uint8) * np.uint8(255))


# --------------------------------------------------------------------------------------------
# decoding helpers


def _decode(file: Path, *, max_pixels: int) -> _Decoded:
    suffix = file.suffix.lower()
    if suffix not in SUPPORTED_EXTENSIONS:
        raise ImageError(
            f"{file}: unknown extension {file.suffix!r}; expected one of "
            f"{', '.join(SUPPORTED_EXTENSIONS)}"
        )
    _check_file(file)
    if suffix in _EXR_EXTS:
        return _decode_exr(file, max_pixels)
    if suffix in _HDR_EXTS:
        return _decode_hdr(file, max_pixels)
    return _decode_opencv(file, max_pixels)


def _decode_opencv(file: Path, max_pixels: int) -> _Decoded:
    data = _read_bytes(file)
    fmt, orientation = _inspect_with_pillow(file, data, max_pixels)
    with _native_stderr() as notes:
        try:
            arr = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_UNCHANGED)
        except cv2.error as exc:
            raise ImageError(f"{file}: cannot decode {fmt}: {exc}") from exc
    said = f" ({'; '.join(notes)})" if notes else ""
    if arr is None:
        raise ImageError(f"{file}: cannot decode {fmt}: truncated or corrupt data{said}")
    damage = [note for note in notes if _reports_lost_data(note)]
    if damage:
        raise ImageError(
            f"{file}: cannot decode {fmt}: corrupt data, the decoder had to make up pixels "
            f"({'; '.join(damage)})"
        )
    for note in notes:
        log.warning("%s: decoder says: %s", file, note)
    if arr.dtype == np.uint8:
        is_float, bit_depth = False, 8
    elif arr.dtype == np.uint16:
        is_float, bit_depth = False, 16
    elif arr.dtype in (np.float16, np.float32) and fmt == "TIFF":
        is_float, bit_depth = True, 8 * arr.dtype.itemsize
    else:
        raise ImageError(
            f"{file}: unsupported {fmt} sample type {arr.dtype}; expected 8- or 16-bit "
            "unsigned integers (or 16/32-bit float TIFF)"
        )
    if arr.ndim == 2:
        arr = arr[:, :, np.newaxis]
    n = arr.shape[2]
    alpha: np.ndarray | None
    if n == 1:
        colour, alpha = arr, None
    elif n == 2:
        colour, alpha = arr[:, :, :1], arr[:, :, 1]
    elif n in (3, 4):
        colour, alpha = arr[:, :, 2::-1], (arr[:, :, 3] if n == 4 else None)
    else:
        raise ImageError(f"{file}: {n} channels; expected 1 (gray), 2, 3 (RGB) or 4 (RGBA)")
    colour = _orient(colour, orientation)
    alpha = None if alpha is None else _orient(alpha, orientation)
    _check_size(file, colour.shape[1], colour.shape[0], max_pixels)
    return _Decoded(
        colour=colour, alpha=alpha, is_float=is_float, bit_depth=bit_depth, lossy=fmt == "JPEG"
    )


def _inspect_with_pillow(file: Path, data: bytes, max_pixels: int) -> tuple[str, int]:
    """Identify the format, check the size from the header and find the orientation to apply.

    Returns the format name ("JPEG", "PNG" or "TIFF") and the EXIF orientation (1-8) that this
    module must still apply (1 for TIFF, whose orientation OpenCV applies itself). Only the
    header is parsed; the pixels are left to OpenCV.
    """
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", Image.DecompressionBombWarning)
            im = Image.open(io.BytesIO(data))
    except Image.DecompressionBombError as exc:
        claimed = re.search(r"\((\d+) pixels\)", str(exc))
        size = f"{claimed[1]} pixels" if claimed else "too many pixels"
        raise ImageError(
            f"{file}: the header claims {size}, more than max_pixels={max_pixels}; refused "
            "before decoding (a corrupt header or a decompression bomb)"
        ) from exc
    except (OSError, SyntaxError, ValueError) as exc:
        reason = "unknown content" if "cannot identify" in str(exc) else str(exc)
        raise ImageError(
            f"{file}: cannot decode: not a readable JPEG, PNG or TIFF ({reason})"
        ) from exc
    with im:
        found = im.format or "unknown"
        fmt = _PIL_FORMATS.get(found)
        if fmt is None:
            raise ImageError(f"{file}: content is {found}, not JPEG, PNG or TIFF; cannot decode it")
        width, height = im.size
        _check_size(file, width, height, max_pixels)
        if fmt == "TIFF":
            return fmt, 1
        # Pillow decodes a whole PNG to look for EXIF behind the pixel data; skip that when no
        # EXIF chunk (eXIf, or ImageMagick's text profile) can be there.
        if fmt == "PNG" and b"eXIf" not in data and b"Raw profile type exif" not in data:
            return fmt, 1
        return fmt, _exif_orientation(file, im)


def _exif_orientation(file: Path, im: Image.Image) -> int:
    try:
        value = im.getexif().get(_EXIF_ORIENTATION, 1)
    except Exception as exc:  # Pillow raises many types on malformed EXIF blocks
        warnings.warn(f"{file}: unreadable EXIF ({exc}); assuming orientation 1", stacklevel=6)
        return 1
    try:
        orientation = int(value)
    except (TypeError, ValueError):
        return 1
    return orientation if 1 <= orientation <= 8 else 1


def _orient(arr: np.ndarray, orientation: int) -> np.ndarray:
    """Apply EXIF orientation 1-8 to an (H, W, ...) array, as ``ImageOps.exif_transpose``."""
    swap = (1, 0, *range(2, arr.ndim))
    if orientation == 2:
        out = arr[:, ::-1]
    elif orientation == 3:
        out = arr[::-1, ::-1]
    elif orientation == 4:
        out = arr[::-1]
    elif orientation == 5:
        out = arr.transpose(swap)
    elif orientation == 6:
        out = arr[::-1].transpose(swap)
    elif orientation == 7:
        out = arr[::-1, ::-1].transpose(swap)
    elif orientation == 8:
        out = arr[:, ::-1].transpose(swap)
    else:
        out = arr
    return np.ascontiguousarray(out)


def _decode_hdr(file: Path, max_pixels: int) -> _Decoded:
    try:
        with open(file, "rb") as fh:
            head = fh.read(_HDR_HEADER_BYTES)
    except OSError as exc:
        raise ImageError(f"{file}: cannot read: {exc.strerror or exc}") from exc
    width, height = _hdr_size(file, head)
    _check_size(file, width, height, max_pixels)
    # IMREAD_UNCHANGED is -1, all bits set: OR-ing IMREAD_ANYDEPTH into it changes nothing.
    # imread, not imdecode: OpenCV's RGBE decoder cannot read from memory and would spill the
    # buffer to a temporary file.
    try:
        arr = cv2.imread(str(file), cv2.IMREAD_UNCHANGED | cv2.IMREAD_ANYDEPTH)
    except cv2.error as exc:
        raise ImageError(f"{file}: cannot decode Radiance HDR: {exc}") from exc
    if arr is None:
        raise ImageError(f"{file}: cannot decode Radiance HDR: truncated or corrupt data")
    if arr.dtype != np.float32 or arr.ndim != 3 or arr.shape[2] != 3:
        raise ImageError(f"{file}: Radiance HDR decoded to {arr.dtype} {arr.shape}; expected RGB")
    if arr.shape[:2] != (height, width):
        raise ImageError(
            f"{file}: header says {width} x {height} but {arr.shape[1]} x {arr.shape[0]} decoded"
        )
    return _Decoded(colour=arr[:, :, ::-1], alpha=None, is_float=True, bit_depth=32, lossy=False)


def _hdr_size(file: Path, head: bytes) -> tuple[int, int]:
    """(width, height) from a Radiance header, which must use the standard -Y H +X W layout."""
    if not head.startswith(b"#?"):
        raise ImageError(f"{file}: cannot decode: not a Radiance HDR file (no '#?' signature)")
    end = head.find(b"\n\n")
    if end < 0:
        raise ImageError(f"{file}: cannot decode: Radiance header not terminated (truncated?)")
    line = head[end + 2 :].split(b"\n", 1)[0].strip()
    match = _HDR_RESOLUTION.fullmatch(line)
    if match is None:
        raise ImageError(f"{file}: cannot decode: bad Radiance resolution line {line!r}")
    if (match[1], match[3]) != (b"-Y", b"+X"):
        raise ImageError(
            f"{file}: Radiance resolution line {line.decode()!r} uses an orientation that is "
            "not supported; expected '-Y <height> +X <width>'"
        )
    return int(match[4]), int(match[2])


def _decode_exr(file: Path, max_pixels: int) -> _Decoded:
    header = _open_exr(file, header_only=True).header()
    lo, hi = header["dataWindow"]
    _check_size(file, int(hi[0] - lo[0] + 1), int(hi[1] - lo[1] + 1), max_pixels)
    exr = _open_exr(file)
    present = set(exr.channels())
    grey = "Y" in present and not present & {"R", "G", "B"}
    names = ("Y",) if grey else ("R", "G", "B")
    planes, bit_depth = _exr_planes(file, exr, names)
    colour = np.stack(planes, axis=2)
    return _Decoded(colour=colour, alpha=None, is_float=True, bit_depth=bit_depth, lossy=False)


def _open_exr(file: Path, *, header_only: bool = False) -> OpenEXR.File:
    try:
        exr = OpenEXR.File(str(file), separate_channels=True, header_only=header_only)
    except (RuntimeError, ValueError, OSError) as exc:
        raise ImageError(f"{file}: cannot decode OpenEXR: {exc}") from exc
    # A truncated file opens without error but with its damaged part dropped.
    if not exr.parts:
        raise ImageError(f"{file}: cannot decode OpenEXR: no readable part (truncated or corrupt)")
    return exr


def _exr_planes(
    file: Path, exr: OpenEXR.File, names: Sequence[str]
) -> tuple[list[np.ndarray], int]:
    """The named channels' 2-D arrays (float16 or float32) and the widest bit depth."""
    chans = exr.channels()
    planes = []
    bit_depth = 16
    for name in names:
        if name not in chans:
            raise ImageError(f"{file}: channel {name} missing (has: {', '.join(sorted(chans))})")
        chan = chans[name]
        if (chan.xSampling, chan.ySampling) != (1, 1):
            raise ImageError(
                f"{file}: channel {name} is subsampled (xSampling={chan.xSampling}, "
                f"ySampling={chan.ySampling}); expected full resolution"
            )
        pixels = chan.pixels
        if pixels.dtype not in (np.float16, np.float32) or pixels.ndim != 2:
            raise ImageError(
                f"{file}: channel {name} holds {pixels.dtype} {pixels.shape}; "
                "expected a 2-D half or float channel"
            )
        bit_depth = max(bit_depth, 8 * pixels.dtype.itemsize)
        planes.append(pixels)
    return planes, bit_depth


# --------------------------------------------------------------------------------------------
# small checks and file helpers


# libjpeg warnings after which the decoder has filled in pixels it could not read. Others (such
# as "N extraneous bytes before marker", common in camera files) leave the image intact.
_LOST_DATA: Final = (
    "premature end of data segment",
    "bad huffman code",
    "bad arithmetic code",
    "instead of rst",
    "premature end of jpeg file",
)
_NATIVE_STDERR_LOCK: Final = threading.Lock()


def _reports_lost_data(note: str) -> bool:
    text = note.lower()
    return any(key in text for key in _LOST_DATA)


@contextlib.contextmanager
def _native_stderr() -> Iterator[list[str]]:
    """Collect what C decoders (libjpeg, libpng) print on file descriptor 2 while in the block.

    OpenCV reports a damaged JPEG scan only as a libjpeg warning on stderr and returns an image
    with made-up pixels; capturing the descriptor is the one way to see it. The yielded list is
    filled with the non-empty lines on exit. Where descriptor 2 cannot be duplicated (no stderr)
    nothing is captured.
    """
    notes: list[str] = []
    with _NATIVE_STDERR_LOCK, tempfile.TemporaryFile() as sink:
        try:
            sys.stderr.flush()
            saved = os.dup(2)
        except (OSError, ValueError, AttributeError):
            saved = -1
        if saved >= 0:
            os.dup2(sink.fileno(), 2)
        try:
            yield notes
        finally:
            if saved >= 0:
                os.dup2(saved, 2)
                os.close(saved)
                sink.seek(0)
                text = sink.read().decode("utf-8", errors="replace")
                notes.extend(line.strip() for line in text.splitlines() if line.strip())


def _check_file(file: Path) -> None:
    try:
        size = file.stat().st_size
    except OSError as exc:
        raise ImageError(f"{file}: cannot read: {exc.strerror or exc}") from exc
    if not file.is_file():
        raise ImageError(f"{file}: not a regular file")
    if size == 0:
        raise ImageError(f"{file}: empty file (0 bytes)")


def _read_bytes(file: Path) -> bytes:
    try:
        return file.read_bytes()
    except OSError as exc:
        raise ImageError(f"{file}: cannot read: {exc.strerror or exc}") from exc


def _check_size(file: Path, width: int, height: int, max_pixels: int) -> None:
    if width * height > max_pixels:
        raise ImageError(
            f"{file}: {width} x {height} = {width * height} pixels exceeds max_pixels={max_pixels}"
        )
    if width < MIN_SIZE or height < MIN_SIZE:
        raise ImageError(
            f"{file}: {width} x {height} pixels is smaller than the minimum {MIN_SIZE} x {MIN_SIZE}"
        )


def _check_max_pixels(max_pixels: int) -> int:
    if isinstance(max_pixels, bool) or not isinstance(max_pixels, int | float):
        raise TypeError(f"max_pixels is {type(max_pixels).__name__} but expected int")
    if not max_pixels >= MIN_SIZE * MIN_SIZE:
        raise ValueError(f"{max_pixels=} but expected at least {MIN_SIZE * MIN_SIZE}")
    return int(max_pixels)


def _check_shape(shape: tuple[int, int]) -> tuple[int, int]:
    try:
        h, w = (int(s) for s in shape)
        ok = all(int(s) == s for s in shape) and h > 0 and w > 0
    except (TypeError, ValueError):
        ok = False
    if not ok:
        raise ValueError(f"shape={shape!r} but expected (H, W), two positive integers")
    return h, w


def _check_channel_names(channels: Sequence[str]) -> tuple[str, ...]:
    if isinstance(channels, str):
        raise TypeError(f"channels={channels!r} but expected a sequence of names, e.g. ('R',)")
    names = tuple(channels)
    if not names or not all(isinstance(n, str) and n for n in names):
        raise ValueError(f"channels={channels!r} but expected non-empty channel names")
    if len(set(names)) != len(names):
        raise ValueError(f"channels={channels!r} repeats a name")
    return names


def _check_suffix(file: Path, suffix: str) -> None:
    if file.suffix.lower() != suffix:
        raise ValueError(f"{file}: suffix {file.suffix!r} but expected {suffix!r}")


def _remove_stale_temps(target: Path) -> None:
    """Remove temporary files of ``target`` (named as :func:`_reserve_temp` does) left behind."""
    pattern = re.compile(
        rf"\.{re.escape(target.name)}\.[0-9a-f]{{8}}\.tmp{re.escape(target.suffix)}"
    )
    prefix = f".{target.name}."
    with contextlib.suppress(OSError):
        for entry in os.scandir(target.parent):
            if entry.name.startswith(prefix) and pattern.fullmatch(entry.name):
                with contextlib.suppress(OSError):
                    os.unlink(entry.path)


def _reserve_temp(target: Path) -> Path:
    for _ in range(100):
        tmp = target.with_name(f".{target.name}.{secrets.token_hex(4)}.tmp{target.suffix}")
        try:
            fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)
        except FileExistsError:
            continue
        os.close(fd)
        return tmp
    raise FileExistsError(f"{target}: could not create a temporary file beside it")


def _fsync_path(file: Path) -> None:
    fd = os.open(file, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _fsync_dir(folder: Path) -> None:
    """Make the rename durable; not possible on every platform (Windows), hence best effort."""
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        with contextlib.suppress(OSError):
            os.fsync(fd)
    finally:
        os.close(fd)
