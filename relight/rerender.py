"""Re-renders of the input photos under their estimated lighting, and their errors.

Each photo's camera is rendered with the fitted reflectance under that photo's fitted
lighting (:func:`relight.render.render_image`) and compared with the linearised photo inside
its validity mask (object, not overexposed) and the render's coverage. This is the paper's
check of a fit on real photos, where no ground truth exists.
"""

from __future__ import annotations

import json
import logging
import math
import time
from pathlib import Path
from typing import Any

import numpy as np

from relight.cameras import read_colmap_model
from relight.imageio import atomic_path, read_exr, read_mask, write_exr, write_png
from relight.linearise import linear_to_srgb
from relight.mesh import load_mesh
from relight.metrics import psnr_hdr
from relight.model import RelightModel, fill_unobserved
from relight.render import render_image
from relight.visibility import Visibility

__all__ = ["image_errors", "rerender_photo", "side_by_side", "summarise"]

log = logging.getLogger(__name__)


def image_errors(render: np.ndarray, photo: np.ndarray, mask: np.ndarray) -> dict[str, Any]:
    """RMSE of a render against a photo inside a mask, linear and sRGB-encoded.

    Parameters
    ----------
    render, photo : ndarray of shape (h, w, 3)
        Linear RGB.
    mask : ndarray of shape (h, w), bool

    Returns
    -------
    dict
        ``pixels``; ``rmse_linear``; ``rmse_srgb`` (both clipped to [0, 1] and sRGB-encoded,
        so on the 0-1 scale of the 8-bit photo); ``psnr_h`` (no scale: the lighting was fitted
        to this photo).
    """
    if render.shape != photo.shape or render.shape[-1] != 3 or mask.shape != render.shape[:2]:
        raise ValueError(
            f"render {render.shape}, photo {photo.shape}, mask {mask.shape} but expected "
            "(h, w, 3), (h, w, 3), (h, w)"
        )
    n = int(mask.sum())
    if n == 0:
        return {"pixels": 0, "rmse_linear": math.nan, "rmse_srgb": math.nan, "psnr_h": math.nan}
    p = render[mask].astype(np.float64)
    r = photo[mask].astype(np.float64)
    enc_p = linear_to_srgb(np.clip(p, 0.0, 1.0).astype(np.float32)).astype(np.float64)
    enc_r = linear_to_srgb(np.clip(r, 0.0, 1.0).astype(np.float32)).astype(np.float64)
    return {
        "pixels": n,
        "rmse_linear": float(np.sqrt(np.mean((p - r) ** 2))),
        "rmse_srgb": float(np.sqrt(np.mean((enc_p - enc_r) ** 2))),
        "psnr_h": psnr_hdr(p, r),
    }


def side_by_side(*images: np.ndarray, gap: int = 4) -> np.ndarray:
    """Linear images (h, w, 3) of one height, sRGB-encoded, left to right, as uint8."""
    h = images[0].shape[0]
    parts = []
    for k, img in enumerate(images):
        if img.shape[0] != h:
            raise ValueError(f"images[{k}].shape={img.shape} but expected height {h}")
        enc = linear_to_srgb(np.clip(img, 0.0, 1.0).astype(np.float32))
        parts.append(np.round(enc * 255.0).astype(np.uint8))
        if k < len(images) - 1:
            parts.append(np.full((h, gap, 3), 255, np.uint8))
    return np.concatenate(parts, axis=1)


def rerender_photo(
    *,
    model: str | Path,
    mesh: str | Path,
    cameras: str | Path,
    visibility: str | Path,
    image: str | Path,
    mask: str | Path,
    photo: str,
    figure_out: str | Path,
    render_out: str | Path,
    metrics_out: str | Path,
) -> dict[str, Any]:
    """Render photo ``photo`` (a stem) under its estimated light; write the figure and errors.

    The figure is the photo, the re-render and their absolute difference (x4) side by side,
    sRGB. Unobserved vertices take their neighbours' reflectance for display only; the errors
    count only pixels of the photo's validity mask that the render covers.
    """
    t0 = time.perf_counter()
    relit = RelightModel.load(model)
    mesh_ = load_mesh(mesh)
    views = [v for v in read_colmap_model(cameras) if Path(v.name).stem == photo]
    if len(views) != 1:
        raise ValueError(f"{cameras}: expected one camera for photo {photo}, found {len(views)}")
    pixels = read_exr(image)[..., :3]
    valid = read_mask(mask, pixels.shape[:2])
    vis = Visibility.load(visibility)
    weights = fill_unobserved(mesh_.faces, relit.weights, relit.observed)
    log.info("%s: inputs read in %.1f s", photo, time.perf_counter() - t0)
    metrics: dict[str, Any] = {"photo": views[0].name}
    try:
        light = relit.light_of(photo)
    except KeyError:
        light = None
    if light is None:
        log.warning("photo %s has no fitted lighting (no usable sample); no re-render", photo)
        render = np.zeros_like(pixels)
        metrics.update(image_errors(render, pixels, np.zeros(valid.shape, bool)))
        metrics["fitted"] = False
    else:
        t1 = time.perf_counter()
        render, coverage, _ = render_image(
            mesh_,
            views[0],
            weights,
            relit.basis,
            light=light,
            visibility=vis,
            resolution=relit.resolution,
        )
        log.info("%s: rendered in %.1f s", photo, time.perf_counter() - t1)
        compare = valid & (coverage > 0.5)
        metrics.update(image_errors(render, pixels, compare))
        metrics["fitted"] = True
        log.info(
            "%s: RMSE %.4f linear, %.4f sRGB over %d pixels",
            photo,
            metrics["rmse_linear"],
            metrics["rmse_srgb"],
            metrics["pixels"],
        )
    write_exr(render_out, render.astype(np.float32))
    diff = np.abs(render - pixels) * 4.0 * valid[..., None]
    write_png(figure_out, side_by_side(pixels, render, diff))
    with atomic_path(metrics_out) as tmp:
        Path(tmp).write_text(json.dumps(metrics, indent=2) + "\n")
    return metrics


def summarise(paths: list[str | Path], out: str | Path) -> dict[str, Any]:
    """Gather per-photo re-render metrics into one JSON with means and medians."""
    photos = {}
    for p in paths:
        data = json.loads(Path(p).read_text())
        photos[data["photo"]] = data
    fitted = [d for d in photos.values() if d.get("fitted") and d["pixels"] > 0]
    summary: dict[str, Any] = {"photos": photos, "n_photos": len(photos), "n_fitted": len(fitted)}
    for key in ("rmse_linear", "rmse_srgb", "psnr_h"):
        values = np.array([d[key] for d in fitted], dtype=np.float64)
        summary[f"{key}_mean"] = float(values.mean()) if values.size else math.nan
        summary[f"{key}_median"] = float(np.median(values)) if values.size else math.nan
    with atomic_path(out) as tmp:
        Path(tmp).write_text(json.dumps(summary, indent=2) + "\n")
    log.info(
        "re-render RMSE over %d photos: mean %.4f linear, %.4f sRGB",
        len(fitted),
        summary["rmse_linear_mean"],
        summary["rmse_srgb_mean"],
    )
    return summary
