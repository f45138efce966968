"""Inventory of a scene's photos: which are decodable, their masks, their cameras.

The inventory is the one place where a folder of photos is checked as a whole: photos that
cannot be decoded are skipped with a warning naming them (or fail the run), a mask folder whose
files do not match the photos is an error naming the first mismatch, and with given cameras only
photos present in the camera model are used.

Photos that add no new information are skipped too, with a warning naming both files: a file
byte-identical to an earlier one (SHA-256), and a near-duplicate, a photo of the same view under
the same light as an earlier one (a copy re-encoded at another JPEG quality, or resized). Near
duplicates are found on thumbnails of the linearised photos (:func:`thumbnail`,
:func:`thumbnail_difference`); the earlier photo in name order is kept.
"""

from __future__ import annotations

import hashlib
import json
import logging
import math
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import numpy.typing as npt

from relight.cameras import read_colmap_model
from relight.imageio import ImageError, Photo, atomic_path, read_mask, read_photo
from relight.linearise import srgb_to_linear
from relight.scene import SceneError, find_mask, list_photos

__all__ = [
    "DUPLICATE_THRESHOLD",
    "THUMBNAIL_SIDE",
    "InventoryError",
    "build_inventory",
    "check_photo_folder",
    "geometry_note",
    "thumbnail",
    "thumbnail_difference",
    "write_inventory",
]

log = logging.getLogger(__name__)

#: Longest side, pixels, of the thumbnails near-duplicates are found on.
THUMBNAIL_SIDE = 64
#: Relative thumbnail difference (:func:`thumbnail_difference`) below which a photo is a near
#: duplicate of an earlier one. Measured on the 135 Liberty photos: a photo re-encoded at JPEG
#: quality 30 to 95, or halved in size, differs by 0.0008-0.022 (quality 10: 0.04-0.08); the
#: closest two different photos (video frames two apart) by 0.126, 99.9 % of the pairs by more
#: than 0.19, the synthetic demo's photos by more than 0.53.
DUPLICATE_THRESHOLD = 0.03
# Photos are area-averaged to this side before sRGB decoding (decoding a full photo costs
# 10x more; decoding 4x-averaged codes biases the thumbnail by well under the threshold).
_DECODE_SIDE = 4 * THUMBNAIL_SIDE


class InventoryError(ValueError):
    """The photo set cannot be used; the message names the file."""


def build_inventory(
    photos_dir: str | Path,
    *,
    masks_dir: str | Path | None = None,
    cameras_dir: str | Path | None = None,
    on_unreadable: str = "skip",
    encoding: str = "srgb",
    duplicate_threshold: float | None = DUPLICATE_THRESHOLD,
) -> dict[str, Any]:
    """Check every photo of a folder and list those usable.

    Parameters
    ----------
    photos_dir : path
    masks_dir : path, optional
        One mask per photo with the same stem; every photo must have one and every mask file
        must belong to a photo.
    cameras_dir : path, optional
        COLMAP model; photos it does not hold are skipped (and listed).
    on_unreadable : {"skip", "fail"}
    encoding : {"srgb", "linear"}
        An EXR/HDR photo in an ``srgb`` scene is an error.
    duplicate_threshold : float or None, default DUPLICATE_THRESHOLD
        A photo whose thumbnail differs from an earlier photo's by less than this
        (:func:`thumbnail_difference`) is skipped as a near-duplicate; None: only
        byte-identical files are.

    Returns
    -------
    dict
        ``photos`` (list of name, stem, path, mask, width, height, sha256), ``skipped``
        (path, reason; duplicates also ``duplicate_of``, the kept photo's path, and
        ``difference``, 0.0 for identical bytes).
    """
    if on_unreadable not in ("skip", "fail"):
        raise ValueError(f"{on_unreadable=} but expected 'skip' or 'fail'")
    if duplicate_threshold is not None and not (
        isinstance(duplicate_threshold, int | float)
        and not isinstance(duplicate_threshold, bool)
        and math.isfinite(duplicate_threshold)
        and duplicate_threshold >= 0
    ):
        raise ValueError(f"{duplicate_threshold=} but expected a finite number >= 0 or None")
    photos_dir = Path(photos_dir)
    files = check_photo_folder(photos_dir, masks_dir)
    masks = Path(masks_dir) if masks_dir else None
    cameras = None
    if cameras_dir:
        cameras = {Path(v.name).name for v in read_colmap_model(cameras_dir)}
    photos: list[dict[str, Any]] = []
    skipped: list[dict[str, Any]] = []
    by_hash: dict[str, Path] = {}
    thumbs = _Thumbnails()
    for f in files:
        if cameras is not None and f.name not in cameras:
            log.warning("%s: not in the camera model %s; skipped", f, cameras_dir)
            skipped.append({"path": str(f), "reason": "not in the camera model"})
            continue
        digest = hashlib.sha256(f.read_bytes()).hexdigest()
        if digest in by_hash:
            _skip_duplicate(skipped, f, by_hash[digest], 0.0)
            continue
        try:
            photo = read_photo(f)
        except ImageError as err:
            if on_unreadable == "fail":
                raise
            log.warning("skipped unreadable photo: %s", err)
            skipped.append({"path": str(f), "reason": str(err)})
            continue
        if photo.is_float and encoding == "srgb":
            raise InventoryError(
                f"{f}: an HDR/EXR photo is linear, but the scene says "
                "encoding: srgb (set encoding: linear)"
            )
        h, w = photo.pixels.shape[:2]
        mask_path = find_mask(masks, f) if masks is not None else None
        if mask_path is not None:
            read_mask(mask_path, (h, w))  # raises naming the file on a size mismatch
        by_hash[digest] = f
        if duplicate_threshold is not None:
            thumb = thumbnail(photo, encoding)
            twin = thumbs.nearest(thumb)
            if twin is not None and twin[1] < duplicate_threshold:
                _skip_duplicate(skipped, f, twin[0], max(twin[1], 1e-12))
                continue
            thumbs.add(f, thumb)
        photos.append(
            {
                "name": f.name,
                "stem": f.stem,
                "path": str(f.resolve()),
                "mask": str(mask_path.resolve()) if mask_path else None,
                "width": w,
                "height": h,
                "sha256": digest,
            }
        )
    if cameras is not None:
        missing = sorted(cameras - {f.name for f in files})
        for name in missing:
            log.warning("camera %s has no photo in %s", name, photos_dir)
    if not photos:
        raise InventoryError(
            f"{photos_dir}: none of the {len(files)} photos is usable "
            f"(first problem: {skipped[0]['reason'] if skipped else '?'})"
        )
    n_dup = sum("duplicate_of" in entry for entry in skipped)
    log.info(
        "%d photos usable, %d skipped (%d as duplicates: identical bytes, or the same view and "
        "light, thumbnail difference < %s)",
        len(photos),
        len(skipped),
        n_dup,
        duplicate_threshold,
    )
    return {"photos": photos, "skipped": skipped, "photos_dir": str(photos_dir.resolve())}


def thumbnail(
    photo: Photo, encoding: str = "srgb", side: int = THUMBNAIL_SIDE
) -> npt.NDArray[np.float32]:
    """A small linear-RGB copy of a photo, for finding near-duplicates.

    Parameters
    ----------
    photo : Photo
        A decoded photo (:func:`relight.imageio.read_photo`).
    encoding : {"srgb", "linear"}
        How the 8/16-bit code values relate to radiance (float photos are linear).
    side : int
        Longest side of the thumbnail, pixels (the other keeps the aspect ratio, at least 1).

    Returns
    -------
    ndarray of shape (h, w, 3), float32
        Area-averaged linear RGB; non-finite and negative values count as 0.

    Raises
    ------
    ValueError
        If ``encoding`` is not "srgb" or "linear", or ``side`` < 1.
    """
    if encoding not in ("srgb", "linear"):
        raise ValueError(f"{encoding=} but expected 'srgb' or 'linear'")
    if isinstance(side, bool) or not isinstance(side, int) or side < 1:
        raise ValueError(f"{side=} but expected an int >= 1")
    pixels = np.nan_to_num(photo.pixels, nan=0.0, posinf=0.0, neginf=0.0)
    pixels = np.maximum(pixels, 0.0, dtype=np.float32)
    if encoding == "srgb" and not photo.is_float:
        pixels = srgb_to_linear(_area_resize(pixels, max(side, _DECODE_SIDE)))
    return _area_resize(pixels, side)


def thumbnail_difference(a: npt.NDArray[np.floating], b: npt.NDArray[np.floating]) -> float:
    """Relative mean absolute difference of two thumbnails (:func:`thumbnail`).

    Parameters
    ----------
    a, b : ndarray of shape (h, w, 3)

    Returns
    -------
    float
        ``mean|a - b| / mean((a + b) / 2)``: 0 for equal thumbnails, about ``|1 - k|`` for
        ``b = k a``, +inf when the shapes differ (another aspect ratio is another view), 0 for
        two black thumbnails.
    """
    if a.shape != b.shape:
        return math.inf
    a64, b64 = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    scale = float(np.mean(a64 + b64)) / 2.0
    diff = float(np.mean(np.abs(a64 - b64)))
    if scale <= 0.0:
        return 0.0 if diff == 0.0 else math.inf
    return diff / scale


def _area_resize(pixels: npt.NDArray[np.float32], side: int) -> npt.NDArray[np.float32]:
    h, w = pixels.shape[:2]
    scale = side / max(h, w)
    if scale >= 1.0:
        return np.ascontiguousarray(pixels, dtype=np.float32)
    size = (max(1, round(w * scale)), max(1, round(h * scale)))
    small = cv2.resize(np.ascontiguousarray(pixels), size, interpolation=cv2.INTER_AREA)
    return np.asarray(small, dtype=np.float32).reshape(size[1], size[0], -1)


class _Thumbnails:
    """The kept photos' thumbnails, by shape, in growing arrays (one vectorised comparison
    per new photo instead of one call per pair)."""

    def __init__(self) -> None:
        self._groups: dict[tuple[int, ...], tuple[list[Path], list[npt.NDArray[np.float64]]]] = {}

    def nearest(self, thumb: npt.NDArray[np.float32]) -> tuple[Path, float] | None:
        """The kept photo with the smallest :func:`thumbnail_difference` to ``thumb``."""
        group = self._groups.get(thumb.shape)
        if group is None:
            return None
        paths, buffers = group
        stack = buffers[0][: len(paths)]
        t = thumb.astype(np.float64).reshape(-1)
        diff = np.abs(stack - t).mean(axis=1)
        scale = (stack.mean(axis=1) + t.mean()) / 2.0
        with np.errstate(divide="ignore", invalid="ignore"):
            rel = np.where(scale > 0, diff / scale, np.where(diff == 0, 0.0, np.inf))
        k = int(np.argmin(rel))
        return paths[k], float(rel[k])

    def add(self, path: Path, thumb: npt.NDArray[np.float32]) -> None:
        paths, buffers = self._groups.setdefault(thumb.shape, ([], []))
        if not buffers or len(paths) == len(buffers[0]):
            grown = np.zeros((max(8, 2 * len(paths)), thumb.size))
            if buffers:
                grown[: len(paths)] = buffers[0][: len(paths)]
                buffers[0] = grown
            else:
                buffers.append(grown)
        buffers[0][len(paths)] = thumb.reshape(-1)
        paths.append(path)


def _skip_duplicate(
    skipped: list[dict[str, Any]], path: Path, kept: Path, difference: float
) -> None:
    if difference == 0.0:
        reason = f"byte-identical to {kept.name} (kept)"
    else:
        reason = (
            f"the same view and light as {kept.name} (kept): thumbnails differ by {difference:.4f}"
        )
    log.warning("%s: %s; skipped, it adds no new information", path, reason)
    skipped.append(
        {
            "path": str(path),
            "reason": reason,
            "duplicate_of": str(kept),
            "difference": round(float(difference), 6),
        }
    )


def check_photo_folder(
    photos_dir: str | Path, masks_dir: str | Path | None = None, *, min_photos: int = 1
) -> list[Path]:
    """The checks of a photo folder that need only file names (cheap enough to plan with).

    Parameters
    ----------
    photos_dir : path
        The folder of photos.
    masks_dir : path, optional
        The folder of masks: every photo must have a mask of the same stem and every mask
        file (not hidden) must belong to a photo.
    min_photos : int, default 1
        Fewest photos accepted.

    Returns
    -------
    list of Path
        The photo files, sorted by name (:func:`relight.scene.list_photos`).

    Raises
    ------
    InventoryError
        If a folder does not exist, there are fewer than ``min_photos`` photos, two photos
        share a stem, or a mask and the photos do not pair up; the message names the file.
    """
    photos_dir = Path(photos_dir)
    if not photos_dir.is_dir():
        raise InventoryError(f"{photos_dir}: photo folder does not exist")
    if masks_dir is not None and not Path(masks_dir).is_dir():
        raise InventoryError(f"{masks_dir}: mask folder does not exist")
    try:
        files = list_photos(photos_dir)
    except SceneError as err:
        raise InventoryError(str(err)) from err
    if not files:
        raise InventoryError(f"{photos_dir}: no photos (looked for JPEG, PNG, TIFF, EXR, HDR)")
    if len(files) < min_photos:
        raise InventoryError(
            f"{photos_dir}: {len(files)} photos but at least {min_photos} are needed"
        )
    if masks_dir is not None:
        masks = Path(masks_dir)
        stems = {f.stem for f in files}
        for m in sorted(p for p in masks.iterdir() if p.is_file() and not p.name.startswith(".")):
            if m.stem not in stems:
                raise InventoryError(
                    f"{m}: mask matches no photo in {photos_dir} "
                    "(masks must have the photos' names)"
                )
        for f in files:
            if find_mask(masks, f) is None:
                raise InventoryError(f"{f}: no mask named {f.stem}.* in {masks}")
    return files


def geometry_note(source: str, cameras_dir: str | Path | None = None) -> str:
    """One line for the inventory's log: where the geometry comes from, and what that skips.

    Parameters
    ----------
    source : {"given", "synthetic", "reconstruct"}
        The scene's geometry source (a synthetic scene's geometry is given by its generator).
    cameras_dir : path, optional
        The given camera model.

    Raises
    ------
    ValueError
        If ``source`` is not one of the three.
    """
    if source in ("given", "synthetic"):
        what = "geometry given" if source == "given" else "geometry synthetic (given)"
        return (
            f"{what}, cameras from {cameras_dir}: SfM, MVS and mesh reconstruction skipped "
            "(rule geometry_given validates the mesh instead)"
        )
    if source == "reconstruct":
        return "geometry reconstruct: SfM, MVS and mesh reconstruction run on the usable photos"
    raise ValueError(f"{source=} but expected 'given', 'synthetic' or 'reconstruct'")


def write_inventory(path: str | Path, inventory: dict[str, Any]) -> None:
    with atomic_path(Path(path)) as tmp:
        Path(tmp).write_text(json.dumps(inventory, indent=2) + "\n")
