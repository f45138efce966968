"""Samples: every vertex projected into every photo.

For a vertex x and a photo with camera centre C, the sample is kept when x projects inside the
image (``border_px`` away from its edges), faces the camera, and the segment from x to C is not
blocked by the mesh (embree, origin offset along the normal). Its colour is the photo's linear
RGB averaged over the vertex's footprint: the vertex's area (one third of its faces' areas) as
a disc in its tangent plane, its radius scaled by ``footprint_scale`` (0.5 by default: a
quarter of the area, so that material edges blur less), projected into the image, and averaged
over the square of the same area around the projection, exactly (summed-area tables), never
less than one pixel. Pixels outside the photo's validity mask (overexposed, invalid, or
outside the user's mask) are left out of that average, and a sample whose footprint is less than
``min_valid_fraction`` valid gets zero confidence. Otherwise the confidence is cos(view angle),
and zero when that is below ``min_cos_view`` (grazing views).

Occlusion is tested twice, and either ray blocked hides the vertex: from the vertex (origin
offset along the normal, against self-hits) to the camera, and from the camera to within two
offsets of the vertex, which is what the camera sees and catches occluders that the offset
origin slips past at silhouettes.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from relight.cameras import View
from relight.imageio import atomic_savez
from relight.logs import progress
from relight.mesh import Mesh, vertex_areas
from relight.raycast import RayCaster
from relight.sphere import local_frames

__all__ = [
    "FLAG_GRAZING",
    "FLAG_INVALID_PIXELS",
    "PhotoSamples",
    "SampleOptions",
    "box_means",
    "gather",
    "load_samples",
    "sample_photo",
    "summed_area_table",
]

log = logging.getLogger(__name__)

#: Sample flags (bits of ``flags``).
FLAG_INVALID_PIXELS = 1  # the footprint touches a masked, overexposed or invalid pixel
FLAG_GRAZING = 2  # cos(view angle) below min_cos_view


@dataclass(kw_only=True)
class SampleOptions:
    """Options of the samples stage (the ``samples:`` block of the config)."""

    min_cos_view: float = 0.1
    occlusion_offset: float = 1e-4
    footprint_scale: float = 0.5
    border_px: float = 2.0
    min_valid_fraction: float = 0.98

    def __post_init__(self) -> None:
        if not 0 < self.min_valid_fraction <= 1:
            raise ValueError(f"{self.min_valid_fraction=} but expected in (0, 1]")
        if not 0 <= self.min_cos_view <= 1:
            raise ValueError(f"{self.min_cos_view=} but expected in [0, 1]")
        if self.occlusion_offset <= 0 or self.footprint_scale <= 0 or self.border_px < 0:
            raise ValueError(
                f"{self.occlusion_offset=}, {self.footprint_scale=} must be > 0 and "
                f"{self.border_px=} >= 0"
            )


@dataclass
class PhotoSamples:
    """The samples of one photo, one row per vertex seen.

    Attributes
    ----------
    vertex : ndarray of shape (k,), int32
    rgb : ndarray of shape (k, 3), float32
        Linear RGB, footprint-filtered over the valid pixels.
    confidence : ndarray of shape (k,), float32
        In [0, 1]; zero for grazing views and footprints touching invalid pixels.
    flags : ndarray of shape (k,), uint8
        Bits FLAG_INVALID_PIXELS, FLAG_GRAZING.
    view_world : ndarray of shape (k, 3), float32
        Unit direction from the vertex towards the camera, world frame.
    view_local : ndarray of shape (k, 3), float32
        The same in the vertex's local frame (z = normal), see ``sphere.local_frames``.
    uv : ndarray of shape (k, 2), float32
        Projection in pixels (COLMAP convention).
    footprint_px : ndarray of shape (k,), float32
        Side of the square footprint in pixels (at least 1).
    valid_fraction : ndarray of shape (k,), float32
        Fraction of the footprint's pixels that are valid (the colour averages those only).
    """

    vertex: np.ndarray
    rgb: np.ndarray
    confidence: np.ndarray
    flags: np.ndarray
    view_world: np.ndarray
    view_local: np.ndarray
    uv: np.ndarray
    footprint_px: np.ndarray
    valid_fraction: np.ndarray

    def save(self, path: str | Path, *, photo: str) -> None:
        """Write as a compressed npz, atomically."""
        atomic_savez(path, photo=np.array(photo), **self.__dict__)

    @classmethod
    def load(cls, path: str | Path) -> tuple[str, PhotoSamples]:
        with np.load(path) as data:
            fields = {k: data[k] for k in cls.__dataclass_fields__}
            return str(data["photo"]), cls(**fields)


def summed_area_table(image: np.ndarray) -> np.ndarray:
    """Summed-area table with a zero first row and column, float64.

    Parameters
    ----------
    image : ndarray of shape (h, w) or (h, w, c)

    Returns
    -------
    table : ndarray of shape (h + 1, w + 1) or (h + 1, w + 1, c)
        ``table[r, c]`` is the sum of ``image[:r, :c]``.
    """
    img = np.asarray(image, dtype=np.float64)
    if img.ndim not in (2, 3):
        raise ValueError(f"{img.shape=} but expected (h, w) or (h, w, c)")
    pad = ((1, 0), (1, 0)) + (((0, 0),) if img.ndim == 3 else ())
    return np.asarray(np.pad(img, pad).cumsum(axis=0).cumsum(axis=1))


def _integral(table: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Integral of the piecewise-constant image over [0, x] x [0, y]: bilinear in the table."""
    h, w = table.shape[0] - 1, table.shape[1] - 1
    x = np.clip(x, 0, w)
    y = np.clip(y, 0, h)
    x0 = np.minimum(np.floor(x).astype(np.int64), w - 1)
    y0 = np.minimum(np.floor(y).astype(np.int64), h - 1)
    fx, fy = x - x0, y - y0
    if table.ndim == 3:
        fx, fy = fx[:, None], fy[:, None]
    return np.asarray(
        table[y0, x0] * (1 - fx) * (1 - fy)
        + table[y0, x0 + 1] * fx * (1 - fy)
        + table[y0 + 1, x0] * (1 - fx) * fy
        + table[y0 + 1, x0 + 1] * fx * fy
    )


def box_means(
    weighted_table: np.ndarray, weight_table: np.ndarray, uv: np.ndarray, side_px: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Mean of the valid pixels over axis-aligned squares, exactly, from summed-area tables.

    Parameters
    ----------
    weighted_table : ndarray of shape (h + 1, w + 1, c)
        :func:`summed_area_table` of ``image * valid``.
    weight_table : ndarray of shape (h + 1, w + 1)
        :func:`summed_area_table` of ``valid``.
    uv : ndarray of shape (k, 2)
        Square centres in pixels (COLMAP convention: pixel (r, c) covers [c, c+1] x [r, r+1]).
    side_px : ndarray of shape (k,)
        Side of each square (at least one pixel is used).

    Returns
    -------
    mean : ndarray of shape (k, c), float32
        Mean over the valid part of the square (0 where nothing is valid).
    valid_fraction : ndarray of shape (k,), float32
        Valid fraction of the square's area (the part outside the image counts as invalid).

    Notes
    -----
    The integral of a piecewise-constant image over [0, x] x [0, y] is the bilinear
    interpolation of its summed-area table, so a square with fractional corners is integrated
    exactly in four look-ups, whatever its size.
    """
    uv = np.asarray(uv, dtype=np.float64)
    if uv.ndim != 2 or uv.shape[1] != 2:
        raise ValueError(f"{uv.shape=} but expected (k, 2)")
    half = 0.5 * np.maximum(np.asarray(side_px, dtype=np.float64), 1.0)
    x0, x1 = uv[:, 0] - half, uv[:, 0] + half
    y0, y1 = uv[:, 1] - half, uv[:, 1] + half

    def box(table: np.ndarray) -> np.ndarray:
        return (
            _integral(table, x1, y1)
            - _integral(table, x0, y1)
            - _integral(table, x1, y0)
            + _integral(table, x0, y0)
        )

    colour = box(weighted_table)
    count = box(weight_table)
    area = (2 * half) ** 2
    mean = np.where(count[:, None] > 1e-9, colour / np.maximum(count, 1e-9)[:, None], 0.0)
    return mean.astype(np.float32), np.clip(count / area, 0.0, 1.0).astype(np.float32)


def _footprint_px(
    view: View, points: np.ndarray, tangents: np.ndarray, radius: np.ndarray
) -> np.ndarray:
    """Projected diameter of discs of ``radius`` lying in the surface, any camera model.

    The disc's two radii along ``tangents`` (k, 2, 3), orthonormal vectors of each vertex's
    tangent plane, are projected; the disc's image is, to first order, the ellipse they span,
    of area ``pi |d1 x d2|``. The diameter returned is that of the circle of the same area, so
    a surface seen at a grazing angle gets a footprint that shrinks with cos(view angle) in
    area, as its own pixels do.
    """
    uv0, _ = view.project(points)
    uv1, _ = view.project(points + tangents[:, 0] * radius[:, None])
    uv2, _ = view.project(points + tangents[:, 1] * radius[:, None])
    d1, d2 = uv1 - uv0, uv2 - uv0
    area = np.abs(d1[:, 0] * d2[:, 1] - d1[:, 1] * d2[:, 0])
    return np.asarray(2.0 * np.sqrt(area))


def sample_photo(
    mesh: Mesh,
    view: View,
    image: np.ndarray,
    valid: np.ndarray,
    caster: RayCaster,
    options: SampleOptions,
    areas: np.ndarray | None = None,
) -> PhotoSamples:
    """Sample one photo at every vertex that sees it.

    Parameters
    ----------
    mesh : Mesh
    view : View
        The photo's camera; the image must be ``view.height x view.width``.
    image : ndarray of shape (h, w, 3), float32
        Linear RGB.
    valid : ndarray of shape (h, w), bool
        Pixels usable as data.
    caster : RayCaster
        Built on ``mesh``.
    options : SampleOptions
    areas : ndarray of shape (n,), optional
        Vertex areas (computed when omitted).

    Returns
    -------
    PhotoSamples
    """
    h, w = view.height, view.width
    if image.shape != (h, w, 3):
        raise ValueError(f"{image.shape=} but the camera of {view.name} expects ({h}, {w}, 3)")
    if valid.shape != (h, w):
        raise ValueError(f"{valid.shape=} but expected ({h}, {w})")
    if areas is None:
        areas = vertex_areas(mesh.vertices, mesh.faces)
    idx = np.nonzero(mesh.valid)[0]
    points = mesh.vertices[idx]
    normals = mesh.normals[idx]
    uv, depth = view.project(points)
    b = options.border_px
    inside = (depth > 0) & np.isfinite(uv).all(1)
    inside &= (uv[:, 0] >= b) & (uv[:, 0] <= w - b) & (uv[:, 1] >= b) & (uv[:, 1] <= h - b)
    to_cam = view.centre[None, :] - points
    dist = np.linalg.norm(to_cam, axis=1)
    dirs = to_cam / np.maximum(dist, 1e-300)[:, None]
    cos_view = np.einsum("ij,ij->i", dirs, normals)
    keep = inside & (cos_view > 0)
    sel = np.nonzero(keep)[0]
    # Two rays per vertex (see the module's docstring); either one blocked hides it.
    offset = options.occlusion_offset * mesh.diagonal
    origins = points[sel] + offset * normals[sel]
    seg = view.centre[None, :] - origins
    seg_len = np.linalg.norm(seg, axis=1)
    blocked = caster.occluded(origins, seg / seg_len[:, None], tfar=seg_len)
    cam_origins = np.broadcast_to(view.centre, (len(sel), 3))
    blocked |= caster.occluded(cam_origins, -dirs[sel], tfar=np.maximum(dist[sel] - 2 * offset, 0))
    sel = sel[~blocked]
    log.info(
        "%s: %d vertices in frame and facing, %d of them occluded, %d sampled",
        view.name,
        keep.sum(),
        blocked.sum(),
        len(sel),
    )

    frames, _ = local_frames(normals[sel])
    radius = options.footprint_scale * np.sqrt(areas[idx[sel]] / np.pi)
    side = np.sqrt(np.pi) / 2 * _footprint_px(view, points[sel], frames[:, :2], radius)
    vmask = valid.astype(np.float64)
    # np.where, not a product: an invalid pixel may hold NaN or Inf (NaN * 0 is NaN)
    data = np.where(valid[..., None], image, 0.0)
    rgb, valid_fraction = box_means(
        summed_area_table(data), summed_area_table(vmask), uv[sel], side
    )

    cos_sel = cos_view[sel]
    grazing = cos_sel < options.min_cos_view
    clean = valid_fraction >= options.min_valid_fraction
    flags = np.where(clean, 0, FLAG_INVALID_PIXELS) | np.where(grazing, FLAG_GRAZING, 0)
    confidence = np.where(flags == 0, cos_sel, 0.0)
    view_local = np.einsum("kij,kj->ki", frames, dirs[sel])
    return PhotoSamples(
        vertex=idx[sel].astype(np.int32),
        rgb=rgb,
        confidence=confidence.astype(np.float32),
        flags=flags.astype(np.uint8),
        view_world=dirs[sel].astype(np.float32),
        view_local=view_local.astype(np.float32),
        uv=uv[sel].astype(np.float32),
        footprint_px=np.maximum(side, 1.0).astype(np.float32),
        valid_fraction=valid_fraction.astype(np.float32),
    )


def gather(paths: list[str | Path], out: str | Path) -> dict[str, int]:
    """Concatenate per-photo sample files into one ``samples.npz`` with a ``photo`` index.

    Returns the number of samples per photo.
    """
    names: list[str] = []
    parts: list[PhotoSamples] = []
    for p in progress(paths, what="samples gather", unit="photos", logger=log):
        name, s = PhotoSamples.load(p)
        names.append(name)
        parts.append(s)
    fields = PhotoSamples.__dataclass_fields__
    if not parts:
        raise ValueError("gather needs at least one per-photo sample file")
    merged = {k: np.concatenate([getattr(s, k) for s in parts]) for k in fields}
    photo = np.concatenate([np.full(len(s.vertex), i, dtype=np.int16) for i, s in enumerate(parts)])
    arrays: dict[str, Any] = {"photo_names": np.array(names), "photo": photo, **merged}
    atomic_savez(out, **arrays)
    return {n: len(s.vertex) for n, s in zip(names, parts, strict=True)}


def load_samples(path: str | Path) -> dict[str, np.ndarray]:
    """Read ``samples.npz`` into a dict of arrays (``photo_names``, ``photo``, ``vertex``, ...)."""
    with np.load(path) as data:
        return {k: data[k] for k in data.files}
