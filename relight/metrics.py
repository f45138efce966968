"""Error measures (DESIGN.md section 6, after Stanford-ORB).

Images and per-vertex radiance are compared in HDR (PSNR-H) and after tone mapping (PSNR-L),
inside a mask, optionally after a per-channel least-squares scale that removes the light/albedo
scale ambiguity (for inverse-rendering results; a forward model is compared without it).
"""

from __future__ import annotations

import math

import numpy as np

from relight.linearise import linear_to_srgb

__all__ = ["channel_scale", "psnr_hdr", "psnr_ldr"]


def _flatten(
    pred: np.ndarray, ref: np.ndarray, mask: np.ndarray | None
) -> tuple[np.ndarray, np.ndarray]:
    pred = np.asarray(pred, dtype=np.float64)
    ref = np.asarray(ref, dtype=np.float64)
    if pred.shape != ref.shape or pred.shape[-1] != 3:
        raise ValueError(f"{pred.shape=} and {ref.shape=} but expected equal shapes (..., 3)")
    if mask is not None:
        mask = np.asarray(mask, dtype=bool)
        if mask.shape != pred.shape[:-1]:
            raise ValueError(f"{mask.shape=} but expected {pred.shape[:-1]}")
        return pred[mask], ref[mask]
    return pred.reshape(-1, 3), ref.reshape(-1, 3)


def channel_scale(pred: np.ndarray, ref: np.ndarray, mask: np.ndarray | None = None) -> np.ndarray:
    """Per-channel least-squares scale s (3,) minimising sum (s_c pred_c - ref_c)^2."""
    p, r = _flatten(pred, ref, mask)
    den = (p * p).sum(0)
    return np.where(den > 0, (p * r).sum(0) / np.maximum(den, 1e-300), 1.0)


def _psnr(p: np.ndarray, r: np.ndarray, peak: float) -> float:
    mse = float(np.mean((p - r) ** 2))
    if mse == 0:
        return math.inf
    return 10.0 * math.log10(peak**2 / mse)


def psnr_hdr(
    pred: np.ndarray, ref: np.ndarray, mask: np.ndarray | None = None, *, scale: bool = False
) -> float:
    """PSNR-H: PSNR of linear values, the peak being the reference's maximum in the mask.

    Parameters
    ----------
    pred, ref : ndarray of shape (..., 3)
    mask : ndarray of shape (...), bool, optional
    scale : bool
        Apply :func:`channel_scale` to ``pred`` first.
    """
    p, r = _flatten(pred, ref, mask)
    if scale:
        p = p * channel_scale(p, r)
    return _psnr(p, r, float(r.max()))


def psnr_ldr(
    pred: np.ndarray, ref: np.ndarray, mask: np.ndarray | None = None, *, scale: bool = False
) -> float:
    """PSNR-L: PSNR after tone mapping both to sRGB, white at the reference's maximum.

    The tone map is x -> sRGB(clip(x / white, 0, 1)); the peak is 1.
    """
    p, r = _flatten(pred, ref, mask)
    if scale:
        p = p * channel_scale(p, r)
    white = max(float(r.max()), 1e-300)
    tp = linear_to_srgb(np.clip(p / white, 0, 1).astype(np.float32))
    tr = linear_to_srgb(np.clip(r / white, 0, 1).astype(np.float32))
    return _psnr(tp.astype(np.float64), tr.astype(np.float64), 1.0)
