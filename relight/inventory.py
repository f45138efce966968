"""Inventory of a scene's photos: which are decodable, their masks, their cameras.

The inventory is the one place where a folder of photos is checked as a whole: photos that
cannot be decoded are skipped with a warning naming them (or fail the run), a mask folder whose
files do not match the photos is an error naming the first mismatch, and with given cameras only
photos present in the camera model are used.
"""

from __future__ import annotations

import json
import logging
from pathlib import Path
from typing import Any

from relight.cameras import read_colmap_model
from relight.imageio import ImageError, atomic_path, read_mask, read_photo
from relight.scene import SceneError, find_mask, list_photos

__all__ = ["InventoryError", "build_inventory", "check_photo_folder", "write_inventory"]

log = logging.getLogger(__name__)


class InventoryError(ValueError):
    """The photo set cannot be used; the message names the file."""


def build_inventory(
    photos_dir: str | Path,
    *,
    masks_dir: str | Path | None = None,
    cameras_dir: str | Path | None = None,
    on_unreadable: str = "skip",
    encoding: str = "srgb",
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

    Returns
    -------
    dict
        ``photos`` (list of name, stem, path, mask, width, height), ``skipped`` (path, reason).
    """
    if on_unreadable not in ("skip", "fail"):
        raise ValueError(f"{on_unreadable=} but expected 'skip' or 'fail'")
    photos_dir = Path(photos_dir)
    files = check_photo_folder(photos_dir, masks_dir)
    masks = Path(masks_dir) if masks_dir else None
    cameras = None
    if cameras_dir:
        cameras = {Path(v.name).name for v in read_colmap_model(cameras_dir)}
    photos: list[dict[str, Any]] = []
    skipped: list[dict[str, str]] = []
    for f in files:
        if cameras is not None and f.name not in cameras:
            log.warning("%s: not in the camera model %s; skipped", f, cameras_dir)
            skipped.append({"path": str(f), "reason": "not in the camera model"})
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
        photos.append(
            {
                "name": f.name,
                "stem": f.stem,
                "path": str(f.resolve()),
                "mask": str(mask_path.resolve()) if mask_path else None,
                "width": w,
                "height": h,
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
    log.info("%d photos usable, %d skipped", len(photos), len(skipped))
    return {"photos": photos, "skipped": skipped, "photos_dir": str(photos_dir.resolve())}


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


def write_inventory(path: str | Path, inventory: dict[str, Any]) -> None:
    with atomic_path(Path(path)) as tmp:
        Path(tmp).write_text(json.dumps(inventory, indent=2) + "\n")
