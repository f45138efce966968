"""Multi-view stereo on the CPU: dense depth maps, COLMAP's dense workspace, fusion, surface.

The stage turns calibrated photos (an undistorted pinhole COLMAP model with 3D points) into a
fused point cloud with normals (``fused.ply``) and, optionally, a Poisson surface. Depth maps
come from a plane sweep of our own built on OpenCV kernels (``warpPerspective``,
``boxFilter``): every reference photo is swept against its best source photos over planes of
several orientations, scored by windowed normalised cross-correlation (NCC) averaged over the
best ``k`` sources. The maps are filtered photometrically (NCC threshold, object mask) and
geometrically (forward-backward reprojection into the source views), given normals from a
local plane fit, written in COLMAP's dense format and fused by ``pycolmap.stereo_fusion``.
Where pycolmap was built with CUDA, :func:`run_patch_match_cuda` runs COLMAP's own
PatchMatch stereo on the same workspace instead.

Conventions
-----------
COLMAP's MVS (PatchMatch, fusion) puts pixel *centres* at integer coordinates: pixel (row r,
column c) back-projects through ``K^-1 (c, r, 1)``. The project's cameras put the centre at
(c + 0.5, r + 0.5) (``docs/conventions.md``). The workspace written here therefore stores
each camera with its principal point moved by -0.5 px (after scaling), so that COLMAP's
integer positions land on the true pixel centres; :class:`DenseView` holds that matrix
(``K``) and every kernel of this module uses integer pixel centres, like OpenCV's remap and
warp functions. Depth is z in the camera frame, 0 where invalid; normals are unit vectors in
the camera frame that face the camera.

Workspace layout (COLMAP's ``COLMAP`` workspace format)::

    <workspace>/images/<name>                       photos at the MVS scale (8-bit)
    <workspace>/masks/<name>.png                    object masks at the MVS scale (255 object)
    <workspace>/sparse/{cameras,images,points3D}.txt  PINHOLE cameras, poses, 3D points + tracks
    <workspace>/stereo/depth_maps/<name>.geometric.bin
    <workspace>/stereo/normal_maps/<name>.geometric.bin
    <workspace>/stereo/patch-match.cfg              reference name, then its source names
    <workspace>/stereo/fusion.cfg                   the names fusion reads, one a line
    <workspace>/fused.ply                           fused points with normals and colours

References
----------
.. [1] R. T. Collins, "A space-sweep approach to true multi-image matching", CVPR 1996.
.. [2] D. Gallup, J.-M. Frahm, P. Mordohai, Q. Yang, M. Pollefeys, "Real-time plane-sweeping
   stereo with multiple sweeping directions", CVPR 2007.
.. [3] J. L. Schönberger, E. Zheng, M. Pollefeys, J.-M. Frahm, "Pixelwise view selection for
   unstructured multi-view stereo", ECCV 2016 (COLMAP's MVS and fusion).
.. [4] Y. Yao, Z. Luo, S. Li, T. Fang, L. Quan, "MVSNet", ECCV 2018 (view-selection score).
.. [5] A. Knapitsch, J. Park, Q.-Y. Zhou, V. Koltun, "Tanks and Temples", SIGGRAPH 2017
   (precision, recall and F-score at a distance threshold).
"""

from __future__ import annotations

import logging
import math
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, NamedTuple

import cv2
import numpy as np
import pycolmap

from relight.cameras import View, read_colmap_model
from relight.imageio import atomic_path, atomic_write_bytes, read_mask, read_photo, write_mask
from relight.logs import Progress, progress

__all__ = [
    "DenseView",
    "FScore",
    "MvsOptions",
    "MvsReport",
    "SparsePoints",
    "f_score",
    "filter_geometric",
    "has_cuda",
    "normals_from_depth",
    "plane_sweep_depth",
    "read_dense_map",
    "read_fused_ply",
    "read_sparse_points",
    "run_mvs",
    "run_patch_match_cuda",
    "sample_surface",
    "select_neighbours",
    "surface_from_points",
    "visible_surface_points",
    "write_dense_map",
    "write_workspace",
]

log = logging.getLogger(__name__)

_PINHOLE_MODELS = ("PINHOLE", "SIMPLE_PINHOLE")


# --------------------------------------------------------------------------------------------
# Options and results
# --------------------------------------------------------------------------------------------


@dataclass(kw_only=True)
class MvsOptions:
    """Parameters of the CPU multi-view stereo stage.

    Attributes
    ----------
    num_sources : int
        Source views per reference view, chosen from the sparse model (:func:`select_neighbours`).
    best_k : int
        Sources whose NCC is averaged per pixel and hypothesis (the best ``best_k`` of them), so
        that a source in which the point is occluded or out of frame does not count.
    min_triangulation_deg : float
        Shared sparse points seen under a smaller angle do not count towards a neighbour's score.
    target_triangulation_deg : float
        Triangulation angle of the highest per-point score.
    depth_percentiles : tuple of float
        Percentiles of the depths of the sparse points seen by the reference that bound its
        depth range, before the margin.
    depth_margin : float
        Relative widening of the depth range on each side (0.1: 10 % of its length).
    image_scale : float
        Downsampling of the photos for stereo, in (0, 1]; the workspace holds the scaled photos.
    window_radius : int
        Half size of the NCC window ((2 r + 1)^2 pixels).
    num_depths : int
        Plane hypotheses per orientation, uniform in inverse depth.
    normal_tilt_deg : float
        Tilt of the slanted sweep planes from fronto-parallel; 0 sweeps fronto-parallel planes
        only.
    num_tilted : int
        Number of slanted orientations, spread evenly in azimuth (0, or 3 to 8). Each costs
        as much as the fronto-parallel sweep or more; the refinement handles slant for less.
    refine_iterations : int
        Rounds of the local refinement after the sweep (see :func:`plane_sweep_depth`).
    min_ncc : float
        Pixels whose best aggregated NCC is lower are invalid.
    min_texture : float
        Pixels whose reference window has a standard deviation below this (in grey levels in
        [0, 1]) are invalid: NCC is meaningless there.
    mask_erosion_px : int
        Erosion of the object mask before use, in pixels at the MVS scale (windows straddling
        the silhouette see the background move differently).
    min_consistent : int
        Geometric filter: sources that must agree with a pixel's depth.
    max_reprojection_px : float
        Geometric filter: largest forward-backward reprojection error, in pixels.
    max_relative_depth_error : float
        Geometric filter: largest relative difference between a depth and its round trip.
    normal_window_radius : int
        Half size of the window of the local plane fit that gives the normals.
    fusion_min_pixels, fusion_max_reprojection_px, fusion_max_relative_depth_error,
    fusion_max_normal_error_deg :
        ``pycolmap.StereoFusionOptions`` ``min_num_pixels``, ``max_reproj_error``,
        ``max_depth_error`` and ``max_normal_error``.
    num_threads : int
        Reference views processed at once (OpenCV and numpy release the GIL), >= 1.
    """

    num_sources: int = 6
    best_k: int = 3
    min_triangulation_deg: float = 3.0
    target_triangulation_deg: float = 15.0
    depth_percentiles: tuple[float, float] = (1.0, 99.0)
    depth_margin: float = 0.1
    image_scale: float = 1.0
    window_radius: int = 4
    num_depths: int = 64
    normal_tilt_deg: float = 35.0
    num_tilted: int = 0
    refine_iterations: int = 4
    min_ncc: float = 0.3
    min_texture: float = 0.005
    mask_erosion_px: int = 1
    min_consistent: int = 1
    max_reprojection_px: float = 2.0
    max_relative_depth_error: float = 0.01
    normal_window_radius: int = 2
    fusion_min_pixels: int = 2
    fusion_max_reprojection_px: float = 2.0
    fusion_max_relative_depth_error: float = 0.01
    fusion_max_normal_error_deg: float = 45.0
    num_threads: int = 2

    def __post_init__(self) -> None:
        ints = {
            "num_sources": (1, None),
            "best_k": (1, None),
            "window_radius": (1, 15),
            "num_depths": (2, None),
            "num_tilted": (0, 8),
            "refine_iterations": (0, 20),
            "mask_erosion_px": (0, None),
            "min_consistent": (0, None),
            "normal_window_radius": (1, 10),
            "fusion_min_pixels": (1, None),
            "num_threads": (1, None),
        }
        for name, (lo, hi) in ints.items():
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int | np.integer):
                raise TypeError(f"{name}={value!r} but expected an int")
            if value < lo or (hi is not None and value > hi):
                bound = f">= {lo}" if hi is None else f"in [{lo}, {hi}]"
                raise ValueError(f"{name}={value} but expected {bound}")
        if self.best_k > self.num_sources:
            raise ValueError(f"{self.best_k=} but expected <= num_sources={self.num_sources}")
        if self.min_consistent > self.num_sources:
            raise ValueError(
                f"{self.min_consistent=} but expected <= num_sources={self.num_sources}"
            )
        if self.num_tilted in (1, 2):
            raise ValueError(f"{self.num_tilted=} but expected 0 or 3 to 8")
        if not 0 < self.image_scale <= 1:
            raise ValueError(f"{self.image_scale=} but expected in (0, 1]")
        if not 0 <= self.min_triangulation_deg < self.target_triangulation_deg < 90:
            raise ValueError(
                f"{self.min_triangulation_deg=}, {self.target_triangulation_deg=} but expected "
                "0 <= min < target < 90"
            )
        lo_p, hi_p = (float(p) for p in self.depth_percentiles)
        if not 0 <= lo_p < hi_p <= 100:
            raise ValueError(f"{self.depth_percentiles=} but expected 0 <= lo < hi <= 100")
        self.depth_percentiles = (lo_p, hi_p)
        if not 0 <= self.depth_margin < 1:
            raise ValueError(f"{self.depth_margin=} but expected in [0, 1)")
        if not 0 <= self.normal_tilt_deg < 80:
            raise ValueError(f"{self.normal_tilt_deg=} but expected in [0, 80)")
        if not -1 <= self.min_ncc < 1:
            raise ValueError(f"{self.min_ncc=} but expected in [-1, 1)")
        for name in (
            "min_texture",
            "max_reprojection_px",
            "max_relative_depth_error",
            "fusion_max_reprojection_px",
            "fusion_max_relative_depth_error",
            "fusion_max_normal_error_deg",
        ):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name}={getattr(self, name)} but expected > 0")

    def plane_normals(self) -> np.ndarray:
        """Unit normals (n, 3) of the sweep planes in the reference camera frame.

        The first is fronto-parallel, (0, 0, 1); the others are tilted by
        ``normal_tilt_deg`` at evenly spaced azimuths. All point away from the camera (+z), the
        side the plane equation ``n . X = c`` with ``c > 0`` expects.
        """
        normals = [np.array([0.0, 0.0, 1.0])]
        tilt = math.radians(self.normal_tilt_deg)
        for k in range(self.num_tilted if self.normal_tilt_deg > 0 else 0):
            phi = 2 * math.pi * k / self.num_tilted
            normals.append(
                np.array([math.sin(tilt) * math.cos(phi), math.sin(tilt) * math.sin(phi), 0.0])
                + np.array([0.0, 0.0, math.cos(tilt)])
            )
        return np.array(normals)


@dataclass
class DenseView:
    """One photo ready for stereo: grey image, mask and camera at the MVS scale.

    Attributes
    ----------
    name : str
        Image name in the COLMAP model.
    K : ndarray of shape (3, 3)
        Intrinsics with pixel centres at integer coordinates (COLMAP's MVS convention).
    cam_from_world : ndarray of shape (3, 4)
    gray : ndarray of shape (h, w), float32
        Grey levels in [0, 1].
    mask : ndarray of shape (h, w), bool
        Object pixels (all True without a mask).
    """

    name: str
    K: np.ndarray
    cam_from_world: np.ndarray
    gray: np.ndarray
    mask: np.ndarray

    @property
    def shape(self) -> tuple[int, int]:
        return (int(self.gray.shape[0]), int(self.gray.shape[1]))

    @property
    def centre(self) -> np.ndarray:
        rot, t = self.cam_from_world[:, :3], self.cam_from_world[:, 3]
        return np.asarray(-rot.T @ t)


@dataclass
class SparsePoints:
    """Sparse 3D points and the views that observe them.

    Attributes
    ----------
    xyz : ndarray of shape (n, 3), float64
        World positions.
    observed : ndarray of shape (n, n_views), bool
        ``observed[i, j]``: point i is in the track of view j (views in the order given
        alongside).
    """

    xyz: np.ndarray
    observed: np.ndarray

    def __post_init__(self) -> None:
        self.xyz = np.asarray(self.xyz, dtype=np.float64)
        self.observed = np.asarray(self.observed, dtype=bool)
        if self.xyz.ndim != 2 or self.xyz.shape[1] != 3:
            raise ValueError(f"{self.xyz.shape=} but expected (n, 3)")
        if self.observed.ndim != 2 or self.observed.shape[0] != self.xyz.shape[0]:
            raise ValueError(f"{self.observed.shape=} but expected ({self.xyz.shape[0]}, n_views)")


class FScore(NamedTuple):
    """Precision, recall and their harmonic mean at one distance threshold."""

    f_score: float
    precision: float
    recall: float


@dataclass
class MvsReport:
    """What :func:`run_mvs` did: counts, timings (seconds) and output paths."""

    workspace: str
    fused_ply: str
    n_views: int
    n_fused_points: int
    depth_ranges: dict[str, tuple[float, float]]
    neighbours: dict[str, list[str]]
    valid_pixels_photometric: dict[str, int]
    valid_pixels_geometric: dict[str, int]
    seconds: dict[str, float] = field(default_factory=dict)
    seconds_per_depth_map: float = 0.0
    image_size: tuple[int, int] = (0, 0)

    def to_dict(self) -> dict[str, Any]:
        """A JSON-serialisable copy."""
        return {
            "workspace": self.workspace,
            "fused_ply": self.fused_ply,
            "n_views": self.n_views,
            "n_fused_points": self.n_fused_points,
            "image_size": list(self.image_size),
            "seconds": self.seconds,
            "seconds_per_depth_map": self.seconds_per_depth_map,
            "depth_ranges": {k: list(v) for k, v in self.depth_ranges.items()},
            "neighbours": self.neighbours,
            "valid_pixels_photometric": self.valid_pixels_photometric,
            "valid_pixels_geometric": self.valid_pixels_geometric,
        }


# --------------------------------------------------------------------------------------------
# COLMAP dense maps
# --------------------------------------------------------------------------------------------


def write_dense_map(path: str | Path, array: np.ndarray) -> None:
    """Write a depth map (h, w) or normal map (h, w, c) in COLMAP's dense format, atomically.

    Parameters
    ----------
    path : path
        Target file, e.g. ``stereo/depth_maps/<name>.geometric.bin``.
    array : ndarray of shape (h, w) or (h, w, c), float
        Stored as float32.

    Notes
    -----
    The format is the ASCII header ``"{w}&{h}&{c}&"`` followed by little-endian float32 in
    planar order, element ``data[ch * w * h + row * w + col]``. (pycolmap's ``NormalMap``
    writer interleaves the channels, which its own fusion then misreads.)
    """
    arr = np.asarray(array, dtype=np.float32)
    if arr.ndim == 2:
        arr = arr[:, :, None]
    if arr.ndim != 3 or 0 in arr.shape:
        raise ValueError(f"{np.shape(array)=} but expected (h, w) or (h, w, c), non-empty")
    h, w, c = arr.shape
    header = f"{w}&{h}&{c}&".encode("ascii")
    planar = np.ascontiguousarray(arr.transpose(2, 0, 1)).astype("<f4")
    atomic_write_bytes(path, header + planar.tobytes())


def read_dense_map(path: str | Path) -> np.ndarray:
    """Read a COLMAP dense map (see :func:`write_dense_map`).

    Returns
    -------
    ndarray of shape (h, w) (one channel) or (h, w, c), float32

    Raises
    ------
    ValueError
        If the header is malformed or the data size does not match it; the message names the
        file.
    """
    path = Path(path)
    data = path.read_bytes()
    fields = data.split(b"&", 3)
    if len(fields) != 4:
        raise ValueError(f"{path}: no 'w&h&c&' header")
    try:
        w, h, c = (int(x) for x in fields[:3])
    except ValueError as err:
        raise ValueError(f"{path}: bad header {data[:32]!r}") from err
    body = fields[3]
    if min(w, h, c) < 1 or len(body) != 4 * w * h * c:
        raise ValueError(
            f"{path}: header says {w} x {h} x {c} floats ({4 * w * h * c} bytes) "
            f"but the file holds {len(body)} bytes of data"
        )
    arr = np.frombuffer(body, dtype="<f4").reshape(c, h, w).transpose(1, 2, 0)
    arr = np.ascontiguousarray(arr, dtype=np.float32)
    return arr[:, :, 0] if c == 1 else arr


# --------------------------------------------------------------------------------------------
# Sparse points and neighbour selection
# --------------------------------------------------------------------------------------------


def read_sparse_points(sparse_dir: str | Path, names: list[str]) -> SparsePoints:
    """The 3D points of a COLMAP model, with tracks as a visibility matrix over ``names``.

    Parameters
    ----------
    sparse_dir : path
        A COLMAP model (text or binary).
    names : list of str
        Image names in the order of the columns of ``observed``; images of the model not named
        are ignored.
    """
    rec = pycolmap.Reconstruction(str(sparse_dir))
    column = {name: k for k, name in enumerate(names)}
    image_column = {image_id: column.get(image.name, -1) for image_id, image in rec.images.items()}
    xyz = np.zeros((rec.num_points3D(), 3))
    observed = np.zeros((rec.num_points3D(), len(names)), dtype=bool)
    for row, point in enumerate(rec.points3D.values()):
        xyz[row] = point.xyz
        for element in point.track.elements:
            col = image_column.get(element.image_id, -1)
            if col >= 0:
                observed[row, col] = True
    return SparsePoints(xyz=xyz, observed=observed)


def _view_score(angle_deg: np.ndarray, minimum: float, target: float) -> np.ndarray:
    """Per-point pair score: a Gaussian of the triangulation angle peaking at ``target``.

    Narrower below the target than above it (small angles give poor depth, large ones poor
    matching); zero below ``minimum``. After MVSNet's view selection [4].
    """
    sigma = np.where(angle_deg < target, 0.5 * (target - minimum) + 1e-6, target)
    score = np.exp(-0.5 * ((angle_deg - target) / sigma) ** 2)
    return np.asarray(np.where(angle_deg >= minimum, score, 0.0))


def select_neighbours(
    centres: np.ndarray,
    points: SparsePoints,
    *,
    num_sources: int,
    min_triangulation_deg: float = 3.0,
    target_triangulation_deg: float = 15.0,
) -> list[np.ndarray]:
    """Choose the source views of every view from the sparse points they share.

    Parameters
    ----------
    centres : ndarray of shape (n_views, 3)
        Camera centres in world coordinates.
    points : SparsePoints
        Sparse points with ``observed`` of shape (n_points, n_views).
    num_sources : int
        Sources per view (fewer where fewer views share a point with it).
    min_triangulation_deg, target_triangulation_deg : float
        See :class:`MvsOptions`.

    Returns
    -------
    list of ndarray of int
        For each view, its sources, best first. A view never lists itself, and only views
        with a positive score are listed.

    Notes
    -----
    The score of the pair (i, j) is the sum over the points seen by both of
    g(angle between the rays from the point to the two centres), g from :func:`_view_score`.
    """
    centres = np.asarray(centres, dtype=np.float64)
    n_views = len(centres)
    if centres.ndim != 2 or centres.shape[1] != 3:
        raise ValueError(f"{centres.shape=} but expected (n_views, 3)")
    if points.observed.shape[1] != n_views:
        raise ValueError(
            f"{points.observed.shape=} but expected (n_points, {n_views}) for {n_views} views"
        )
    if num_sources < 1:
        raise ValueError(f"{num_sources=} but expected >= 1")
    out = []
    for i in range(n_views):
        seen = points.observed[:, i]
        xyz = points.xyz[seen]
        shared = points.observed[seen]  # (k, n_views)
        ray_i = centres[i] - xyz
        ray_i /= np.linalg.norm(ray_i, axis=1, keepdims=True)
        rays = centres[None, :, :] - xyz[:, None, :]  # (k, n_views, 3)
        rays /= np.linalg.norm(rays, axis=2, keepdims=True)
        cos = np.clip(np.einsum("kc,kvc->kv", ray_i, rays), -1.0, 1.0)
        angle = np.degrees(np.arccos(cos))
        score = (_view_score(angle, min_triangulation_deg, target_triangulation_deg) * shared).sum(
            0
        )
        score[i] = 0.0
        order = np.argsort(-score, kind="stable")
        order = order[score[order] > 0][:num_sources]
        out.append(order.astype(np.int64))
    return out


def _depth_range(
    view: DenseView, points: SparsePoints, column: int, options: MvsOptions
) -> tuple[float, float]:
    """Depth range of a view from the sparse points it observes (percentiles, margin)."""
    xyz = points.xyz[points.observed[:, column]]
    depth = xyz @ view.cam_from_world[2, :3] + view.cam_from_world[2, 3]
    depth = depth[depth > 0]
    if depth.size < 3:
        raise ValueError(
            f"view {view.name!r} observes {depth.size} sparse points in front of it but at "
            "least 3 are needed for its depth range"
        )
    lo, hi = np.percentile(depth, options.depth_percentiles)
    pad = options.depth_margin * (hi - lo) + 1e-6 * hi
    return float(max(lo - pad, 1e-6 * hi)), float(hi + pad)


def visible_surface_points(
    vertices: np.ndarray,
    faces: np.ndarray,
    views: list[View],
    n_points: int,
    *,
    min_views: int = 2,
    seed: int = 0,
) -> SparsePoints:
    """Sparse points sampled on a known mesh, with the views that see them as tracks.

    For scenes whose geometry is given (synthetic scenes, scans): it stands in for the
    triangulated SfM points that neighbour selection, the depth ranges and COLMAP's fusion
    need.

    Parameters
    ----------
    vertices : ndarray of shape (n, 3)
    faces : ndarray of shape (m, 3), int
    views : list of View
        The cameras (project convention); a point is observed by a view where it projects
        inside the image, lies in front of the camera and is not occluded.
    n_points : int
        Area-uniform samples drawn before the visibility test.
    min_views : int
        Points seen by fewer views are dropped.
    seed : int

    Returns
    -------
    SparsePoints
        ``observed`` has one column per view, in the order of ``views``.
    """
    from relight.raycast import RayCaster

    vertices = np.asarray(vertices, dtype=np.float64)
    faces = np.asarray(faces, dtype=np.int64)
    rng = np.random.default_rng(seed)
    points = sample_surface(vertices, faces, n_points, rng)
    caster = RayCaster(vertices, faces)
    observed = np.zeros((len(points), len(views)), dtype=bool)
    for j, view in enumerate(views):
        uv, depth = view.project(points)
        inside = (
            (depth > 0)
            & (uv[:, 0] >= 0)
            & (uv[:, 0] < view.width)
            & (uv[:, 1] >= 0)
            & (uv[:, 1] < view.height)
        )
        idx = np.flatnonzero(inside)
        to_cam = view.centre - points[idx]
        dist = np.linalg.norm(to_cam, axis=1)
        eps = 1e-4 * float(np.linalg.norm(vertices.max(0) - vertices.min(0)))
        blocked = caster.occluded(points[idx], to_cam, tnear=eps, tfar=dist - eps)
        observed[idx[~blocked], j] = True
    keep = observed.sum(1) >= min_views
    return SparsePoints(xyz=points[keep], observed=observed[keep])


def sample_surface(
    vertices: np.ndarray, faces: np.ndarray, n: int, rng: np.random.Generator
) -> np.ndarray:
    """Area-uniform random points on a triangle mesh.

    Parameters
    ----------
    vertices : ndarray of shape (n_vertices, 3)
    faces : ndarray of shape (m, 3), int
    n : int
        Number of points.
    rng : numpy.random.Generator

    Returns
    -------
    ndarray of shape (n, 3)
    """
    tri = vertices[faces]
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    if not area.sum() > 0:
        raise ValueError(f"the mesh ({len(faces)} faces) has zero total area")
    face = rng.choice(len(faces), size=n, p=area / area.sum())
    r1, r2 = rng.random(n), rng.random(n)
    s = np.sqrt(r1)
    a, b, c = 1 - s, s * (1 - r2), s * r2
    t = tri[face]
    return np.asarray(a[:, None] * t[:, 0] + b[:, None] * t[:, 1] + c[:, None] * t[:, 2])


# --------------------------------------------------------------------------------------------
# Plane sweep
# --------------------------------------------------------------------------------------------


def _box(image: np.ndarray, radius: int) -> np.ndarray:
    """Mean over a (2 radius + 1)^2 window, edges replicated (any number of channels)."""
    size = 2 * radius + 1
    return np.asarray(
        cv2.boxFilter(image, -1, (size, size), normalize=True, borderType=cv2.BORDER_REPLICATE)
    )


def _relative_pose(ref: DenseView, src: DenseView) -> tuple[np.ndarray, np.ndarray]:
    """(R, t) with X_src = R X_ref + t for points in the two camera frames."""
    r_ref, t_ref = ref.cam_from_world[:, :3], ref.cam_from_world[:, 3]
    r_src, t_src = src.cam_from_world[:, :3], src.cam_from_world[:, 3]
    rot = r_src @ r_ref.T
    return rot, t_src - rot @ t_ref


class _Matcher:
    """The reference's window statistics and the sources, for best-k NCC of warped sources."""

    def __init__(
        self, ref: DenseView, sources: list[DenseView], active: np.ndarray, options: MvsOptions
    ):
        rows, cols = np.nonzero(active)
        pad = options.window_radius + 1
        h, w = ref.shape
        self.r0, self.r1 = max(int(rows.min()) - pad, 0), min(int(rows.max()) + pad + 1, h)
        self.c0, self.c1 = max(int(cols.min()) - pad, 0), min(int(cols.max()) + pad + 1, w)
        self.shape = (self.r1 - self.r0, self.c1 - self.c0)
        self.K = ref.K.copy()  # intrinsics of the crop
        self.K[0, 2] -= self.c0
        self.K[1, 2] -= self.r0
        self.K_inv = np.linalg.inv(self.K)
        self.radius = options.window_radius
        self.best_k = options.best_k
        self.img = np.ascontiguousarray(ref.gray[self.r0 : self.r1, self.c0 : self.c1], np.float32)
        self.mean = _box(self.img, self.radius)
        self.var = np.maximum(_box(self.img * self.img, self.radius) - self.mean**2, 0.0)
        self.active = active[self.r0 : self.r1, self.c0 : self.c1]
        hh, ww = self.shape
        cols_c, rows_c = np.meshgrid(
            np.arange(ww, dtype=np.float64), np.arange(hh, dtype=np.float64)
        )
        pix = np.stack([cols_c, rows_c, np.ones_like(cols_c)], axis=-1)
        self.rays = pix @ self.K_inv.T  # (hh, ww, 3), z = 1
        self.sources = sources
        self.poses = [_relative_pose(ref, src) for src in sources]
        self.stacks = [
            np.dstack([s.gray.astype(np.float32), np.ones(s.shape, np.float32)]) for s in sources
        ]
        # per source: K_s R ray (hh, ww, 3) and K_s t, for per-pixel projections
        self.proj_rays = [
            (self.rays @ (src.K @ rot).T).astype(np.float32)
            for src, (rot, _) in zip(sources, self.poses, strict=True)
        ]
        self.proj_t = [
            (src.K @ t).astype(np.float32) for src, (_, t) in zip(sources, self.poses, strict=True)
        ]

    def _ncc(self, warped: np.ndarray) -> np.ndarray:
        val = warped[:, :, 0]
        inside = warped[:, :, 1] > 0.999
        stats = _box(np.dstack([val, val * val, val * self.img]), self.radius)
        mean_w = stats[:, :, 0]
        var_w = np.maximum(stats[:, :, 1] - mean_w * mean_w, 0.0)
        cov = stats[:, :, 2] - mean_w * self.mean
        ncc = cov / np.sqrt(self.var * var_w + np.float32(1e-8))
        ncc[~inside] = -1.0
        return ncc

    def _aggregate(self, nccs: np.ndarray) -> np.ndarray:
        n = len(nccs)
        if self.best_k == n:
            return np.asarray(nccs.mean(0))
        return np.asarray(np.partition(nccs, n - self.best_k, axis=0)[n - self.best_k :].mean(0))

    def score_plane(self, normal: np.ndarray, inv_c: float) -> np.ndarray:
        """Best-k NCC (hh, ww) of the plane n . X = 1 / inv_c (reference frame)."""
        hh, ww = self.shape
        nccs = np.empty((len(self.sources), hh, ww), dtype=np.float32)
        for s, (src, (rot, t)) in enumerate(zip(self.sources, self.poses, strict=True)):
            hom = src.K @ (rot + inv_c * np.outer(t, normal)) @ self.K_inv
            warped = cv2.warpPerspective(
                self.stacks[s],
                hom,
                (ww, hh),
                flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                borderMode=cv2.BORDER_CONSTANT,
                borderValue=0,
            )
            nccs[s] = self._ncc(warped)
        return self._aggregate(nccs)

    def score_depth(self, depth: np.ndarray) -> np.ndarray:
        """Best-k NCC (hh, ww) when every pixel lies at its own depth (hh, ww), z > 0."""
        hh, ww = self.shape
        nccs = np.empty((len(self.sources), hh, ww), dtype=np.float32)
        z = depth.astype(np.float32)[:, :, None]
        for s in range(len(self.sources)):
            p = z * self.proj_rays[s] + self.proj_t[s]
            front = p[:, :, 2] > 1e-6
            inv = np.where(front, 1.0 / np.where(front, p[:, :, 2], 1.0), 0.0).astype(np.float32)
            map_x = np.where(front, p[:, :, 0] * inv, -1e4).astype(np.float32)
            map_y = np.where(front, p[:, :, 1] * inv, -1e4).astype(np.float32)
            warped = cv2.remap(
                self.stacks[s],
                map_x,
                map_y,
                cv2.INTER_LINEAR,
                borderMode=cv2.BORDER_CONSTANT,
                borderValue=0,
            )
            nccs[s] = self._ncc(warped)
        return self._aggregate(nccs)


def _active_pixels(ref: DenseView, options: MvsOptions) -> np.ndarray:
    """The eroded mask where the reference window has texture."""
    mask = ref.mask
    if options.mask_erosion_px > 0:
        size = 2 * options.mask_erosion_px + 1
        mask = cv2.erode(mask.astype(np.uint8), np.ones((size, size), np.uint8)) > 0
    img = ref.gray.astype(np.float32)
    mean = _box(img, options.window_radius)
    var = _box(img * img, options.window_radius) - mean**2
    return np.asarray(mask & (var > options.min_texture**2))


def plane_sweep_depth(
    ref: DenseView,
    sources: list[DenseView],
    depth_range: tuple[float, float],
    options: MvsOptions,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Depth of every reference pixel: a multi-orientation plane sweep, then a local refinement.

    Parameters
    ----------
    ref : DenseView
        The reference view.
    sources : list of DenseView
        Its source views (at least ``options.best_k``).
    depth_range : tuple of float
        (near, far) z-depths, 0 < near < far.
    options : MvsOptions
        ``num_depths``, ``window_radius``, ``best_k``, the plane orientations
        (:meth:`MvsOptions.plane_normals`), ``refine_iterations``, ``min_ncc``,
        ``min_texture``, ``mask_erosion_px``.

    Returns
    -------
    depth : ndarray of shape (h, w), float32
        z-depth, 0 where invalid (outside the mask, low texture, NCC below ``min_ncc`` or
        outside the depth range).
    score : ndarray of shape (h, w), float32
        Best aggregated NCC (-1 where not evaluated).
    normal_index : ndarray of shape (h, w), int8
        Row of :meth:`MvsOptions.plane_normals` of the winning sweep plane.

    Notes
    -----
    *Sweep.* A plane n . X = c in the reference frame maps a reference pixel p to the source
    pixel H p with H = K_s (R + t n^T / c) K_r^-1, where X_s = R X_r + t [1]_. The source is
    warped by H (bilinear) and the NCC of every (2 r + 1)^2 window follows from box filters of
    the warped image, its square and its product with the reference. Per hypothesis the NCCs
    of the best ``best_k`` sources are averaged, so that sources in which the point is
    occluded or out of frame do not count. The c of each orientation are uniform in 1 / c and
    span the depth range at every pixel; slanted planes [2]_ keep windows matched on surfaces
    seen obliquely. The winner is refined to sub-sample precision by a parabola through its
    neighbours in 1 / c.

    *Refinement* (``refine_iterations`` rounds). Candidate depth maps (the current one
    moved by +-delta in 1 / z, and its 5 x 5 median) are scored with every pixel warped at its
    own candidate depth (``cv2.remap``), so a window follows the current surface, slanted or
    not; each pixel keeps its best candidate; delta halves every round. It is PatchMatch's
    propagation and refinement [3]_ in a form that vectorises.
    """
    near, far = (float(d) for d in depth_range)
    if not 0 < near < far:
        raise ValueError(f"{depth_range=} but expected 0 < near < far")
    if len(sources) < options.best_k:
        raise ValueError(f"{len(sources)} sources but expected at least {options.best_k=}")
    for src in sources:
        if src.gray.ndim != 2:
            raise ValueError(f"{src.name}: {src.gray.shape=} but expected (h, w)")
    h, w = ref.shape
    best_full = np.full((h, w), -1.0, dtype=np.float32)
    depth_full = np.zeros((h, w), dtype=np.float32)
    normal_full = np.zeros((h, w), dtype=np.int8)
    active_full = _active_pixels(ref, options)
    if not active_full.any():
        return depth_full, best_full, normal_full
    match = _Matcher(ref, sources, active_full, options)
    active = match.active
    hh, ww = match.shape
    best = np.full((hh, ww), -1.0, dtype=np.float32)
    best_depth = np.full((hh, ww), math.sqrt(near * far), dtype=np.float32)
    best_normal = np.zeros((hh, ww), dtype=np.int8)
    for n_idx, normal in enumerate(options.plane_normals()):
        dot = match.rays @ normal  # n . ray, > 0 for planes facing away from the camera
        dot_active = dot[active]
        if not (dot_active > 0.05).all():
            continue
        c_lo, c_hi = near * float(dot_active.min()), far * float(dot_active.max())
        # uniform in 1/c, with the density per pixel's own depth range that num_depths gives
        density = options.num_depths / (1 / near - 1 / far)
        n_c = int(
            min(
                max(math.ceil(density * (1 / c_lo - 1 / c_hi)), options.num_depths),
                3 * options.num_depths,
            )
        )
        inv_c = np.linspace(1.0 / c_lo, 1.0 / c_hi, n_c)
        n_best = np.full((hh, ww), -1.0, dtype=np.float32)
        n_best_k = np.zeros((hh, ww), dtype=np.int32)
        n_prev = np.full((hh, ww), -1.0, dtype=np.float32)  # score at best - 1
        n_next = np.full((hh, ww), -1.0, dtype=np.float32)  # score at best + 1
        prev = np.full((hh, ww), -1.0, dtype=np.float32)
        for step, ic in enumerate(inv_c):
            score = match.score_plane(normal, float(ic))
            was_best = n_best_k == step - 1  # these get their "next" score now
            n_next[was_best] = score[was_best]
            better = score > n_best
            n_best[better] = score[better]
            n_best_k[better] = step
            n_prev[better] = prev[better]
            n_next[better] = -1.0
            prev = score
        denom = n_prev - 2 * n_best + n_next
        interior = (n_best_k > 0) & (n_best_k < n_c - 1) & (denom < 0)
        offset = np.where(interior, 0.5 * (n_prev - n_next) / np.where(interior, denom, 1), 0)
        offset = np.clip(offset, -0.5, 0.5)
        step_c = (inv_c[-1] - inv_c[0]) / (n_c - 1)
        depth_n = 1.0 / ((inv_c[0] + (n_best_k + offset) * step_c) * np.maximum(dot, 1e-6))
        take = active & (n_best > best)
        best[take] = n_best[take]
        best_depth[take] = depth_n[take]
        best_normal[take] = n_idx
    best_depth = np.clip(best_depth, near, far).astype(np.float32)

    delta = 2.0 * (1 / near - 1 / far) / options.num_depths  # in 1/z
    for _ in range(options.refine_iterations):
        best = match.score_depth(best_depth)  # neighbours may have moved since last round
        inv_z = 1.0 / best_depth
        candidates = [
            1.0 / np.clip(inv_z + delta, 1 / far, 1 / near),
            1.0 / np.clip(inv_z - delta, 1 / far, 1 / near),
            cv2.medianBlur(best_depth, 5),
        ]
        for cand in candidates:
            cand = cand.astype(np.float32)
            score = match.score_depth(cand)
            better = active & (score > best)
            best[better] = score[better]
            best_depth[better] = cand[better]
        delta *= 0.5
    valid = active & (best >= options.min_ncc) & (best_depth >= near) & (best_depth <= far)
    best_depth[~valid] = 0.0
    best[~active] = -1.0
    window = (slice(match.r0, match.r1), slice(match.c0, match.c1))
    depth_full[window] = best_depth
    best_full[window] = best
    normal_full[window] = best_normal
    return depth_full, best_full, normal_full


# --------------------------------------------------------------------------------------------
# Normals and geometric filtering
# --------------------------------------------------------------------------------------------


def _backproject(depth: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Camera-frame points (h, w, 3) of a depth map (integer pixel centres)."""
    h, w = depth.shape
    cols, rows = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    rays = np.stack([cols, rows, np.ones_like(cols)], axis=-1) @ np.linalg.inv(K).T
    return np.asarray(rays * depth[:, :, None])


def normals_from_depth(depth: np.ndarray, K: np.ndarray, radius: int = 2) -> np.ndarray:
    """Normals of a depth map by a least-squares plane fit over each pixel's window.

    Parameters
    ----------
    depth : ndarray of shape (h, w)
        z-depth, 0 where invalid.
    K : ndarray of shape (3, 3)
        Intrinsics (integer pixel centres).
    radius : int
        Half size of the window.

    Returns
    -------
    normals : ndarray of shape (h, w, 3), float32
        Unit normals in the camera frame facing the camera (n . X < 0); zero where the depth is
        invalid or the window holds fewer than 3 valid pixels or is degenerate.

    Notes
    -----
    The window's valid points X_q give the covariance sum_q (X_q - m)(X_q - m)^T, from box
    filters of X and X X^T weighted by validity; the normal is its eigenvector of the least
    eigenvalue.
    """
    depth = np.asarray(depth, dtype=np.float64)
    if depth.ndim != 2:
        raise ValueError(f"{depth.shape=} but expected (h, w)")
    points = _backproject(depth, np.asarray(K, dtype=np.float64))
    valid = (depth > 0).astype(np.float64)
    pts = points * valid[:, :, None]
    weight = _box(valid, radius)
    safe = np.maximum(weight, 1e-12)[:, :, None]
    mean = _box(pts, radius) / safe
    pairs = [(0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2)]
    second = _box(np.dstack([pts[:, :, a] * pts[:, :, b] for a, b in pairs]), radius) / safe
    cov = np.empty((*depth.shape, 3, 3))
    for k, (a, b) in enumerate(pairs):
        cov[:, :, a, b] = cov[:, :, b, a] = second[:, :, k] - mean[:, :, a] * mean[:, :, b]
    n_win = (2 * radius + 1) ** 2
    ok = (depth > 0) & (weight * n_win >= 3 - 1e-6)
    normals = np.zeros((*depth.shape, 3), dtype=np.float64)
    if ok.any():
        evals, evecs = np.linalg.eigh(cov[ok])
        nrm = evecs[:, :, 0]
        good = evals[:, 1] > 1e-12 * np.maximum(evals[:, 2], 1e-300)
        flip = np.einsum("ij,ij->i", nrm, points[ok]) > 0
        nrm[flip] *= -1
        nrm[~good] = 0.0
        normals[ok] = nrm
    return normals.astype(np.float32)


def filter_geometric(
    views: list[DenseView],
    depths: list[np.ndarray],
    neighbours: list[np.ndarray],
    options: MvsOptions,
) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """Keep the depths that enough source views confirm (forward-backward reprojection).

    Parameters
    ----------
    views : list of DenseView
    depths : list of ndarray of shape (h_i, w_i)
        One depth map per view, 0 where invalid.
    neighbours : list of ndarray of int
        The sources of each view (indices into ``views``).
    options : MvsOptions
        ``min_consistent``, ``max_reprojection_px``, ``max_relative_depth_error``.

    Returns
    -------
    filtered : list of ndarray of shape (h_i, w_i), float32
        The depths with inconsistent pixels set to 0.
    counts : list of ndarray of shape (h_i, w_i), uint8
        Number of consistent sources per pixel.

    Notes
    -----
    A reference pixel p with depth z gives the world point X. X projects into a source at q
    with depth z_q; the source's own depth at the nearest pixel of q lifts q back to a world
    point Y, which projects into the reference at p' with depth z'. The source agrees when
    |p' - p| <= ``max_reprojection_px`` and |z' - z| / z <= ``max_relative_depth_error``.
    """
    if not len(views) == len(depths) == len(neighbours):
        raise ValueError(
            f"{len(views)} views, {len(depths)} depth maps and {len(neighbours)} neighbour "
            "lists but expected equal lengths"
        )
    filtered, counts = [], []
    for i, ref in enumerate(progress(views, what="mvs filter", unit="views", logger=log)):
        depth = np.asarray(depths[i], dtype=np.float64)
        if depth.shape != ref.shape:
            raise ValueError(f"depths[{i}].shape={depth.shape} but expected {ref.shape}")
        rows, cols = np.nonzero(depth > 0)
        z = depth[rows, cols]
        pix = np.stack([cols, rows, np.ones_like(cols)], axis=1).astype(np.float64)
        x_ref = (pix @ np.linalg.inv(ref.K).T) * z[:, None]
        rot_r, t_r = ref.cam_from_world[:, :3], ref.cam_from_world[:, 3]
        world = (x_ref - t_r) @ rot_r  # R^T (x - t)
        count = np.zeros(len(z), dtype=np.int32)
        for j in neighbours[i]:
            src = views[int(j)]
            src_depth = np.asarray(depths[int(j)], dtype=np.float64)
            rot_s, t_s = src.cam_from_world[:, :3], src.cam_from_world[:, 3]
            x_src = world @ rot_s.T + t_s
            front = x_src[:, 2] > 1e-9
            proj = x_src @ src.K.T
            q = proj[:, :2] / np.where(front, proj[:, 2], 1.0)[:, None]
            qc = np.rint(q[:, 0]).astype(np.int64)
            qr = np.rint(q[:, 1]).astype(np.int64)
            sh, sw = src.shape
            inside = front & (qc >= 0) & (qc < sw) & (qr >= 0) & (qr < sh)
            zq = np.zeros(len(z))
            zq[inside] = src_depth[qr[inside], qc[inside]]
            ok = inside & (zq > 0)
            q_h = np.stack([q[:, 0], q[:, 1], np.ones(len(z))], axis=1)
            y_src = (q_h @ np.linalg.inv(src.K).T) * zq[:, None]
            y_world = (y_src - t_s) @ rot_s
            y_ref = y_world @ rot_r.T + t_r
            back = y_ref @ ref.K.T
            zb = back[:, 2]
            good = ok & (zb > 1e-9)
            uv = back[:, :2] / np.where(good, zb, 1.0)[:, None]
            err = np.hypot(uv[:, 0] - cols, uv[:, 1] - rows)
            rel = np.abs(zb - z) / z
            count += (
                good
                & (err <= options.max_reprojection_px)
                & (rel <= options.max_relative_depth_error)
            )
        keep = count >= options.min_consistent
        out = np.zeros(ref.shape, dtype=np.float32)
        out[rows[keep], cols[keep]] = z[keep]
        cnt = np.zeros(ref.shape, dtype=np.uint8)
        cnt[rows, cols] = np.minimum(count, 255)
        filtered.append(out)
        counts.append(cnt)
    return filtered, counts


# --------------------------------------------------------------------------------------------
# Workspace
# --------------------------------------------------------------------------------------------


def _scaled_intrinsics(view: View, size: tuple[int, int]) -> np.ndarray:
    """K at the MVS size (w, h), pixel centres at integer coordinates (see module notes)."""
    cam = view.camera
    model = cam.model.name
    params = np.asarray(cam.params, dtype=np.float64)
    if model == "SIMPLE_PINHOLE":
        fx = fy = params[0]
        cx, cy = params[1], params[2]
    elif model == "PINHOLE":
        fx, fy, cx, cy = params
    else:
        raise ValueError(
            f"image {view.name!r} has a {model} camera but expected one of {_PINHOLE_MODELS}: "
            "undistort first (pycolmap.undistort_images)"
        )
    sx, sy = size[0] / view.width, size[1] / view.height
    return np.array([[fx * sx, 0.0, cx * sx - 0.5], [0.0, fy * sy, cy * sy - 0.5], [0.0, 0.0, 1.0]])


def _load_dense_views(
    views: list[View],
    photos_dir: Path,
    masks_dir: Path | None,
    scale: float,
) -> tuple[list[DenseView], list[np.ndarray]]:
    """Read, scale and grey the photos; read the masks (<stem>.png), if any."""
    dense, colours = [], []
    for view in views:
        path = photos_dir / view.name
        photo = read_photo(path)
        if photo.shape != (view.height, view.width):
            raise ValueError(
                f"{path}: photo is {photo.shape} (h, w) but its camera says "
                f"({view.height}, {view.width})"
            )
        rgb = photo.pixels
        if photo.is_float:  # linear HDR: a crude tone map for matching and display
            scaled = np.clip(rgb / max(float(np.percentile(rgb, 99.5)), 1e-12), 0, 1)
            rgb = np.asarray(scaled ** (1 / 2.2), dtype=np.float32)
        size = (max(8, round(view.width * scale)), max(8, round(view.height * scale)))
        if scale < 1:
            rgb = np.asarray(cv2.resize(rgb, size, interpolation=cv2.INTER_AREA), np.float32)
        mask = np.ones((size[1], size[0]), dtype=bool)
        if masks_dir is not None:
            mask_path = masks_dir / f"{Path(view.name).stem}.png"
            if mask_path.exists():
                full = read_mask(mask_path, (view.height, view.width))
                mask = cv2.resize(full.astype(np.float32), size, interpolation=cv2.INTER_AREA) > 0.5
        gray = cv2.cvtColor(np.ascontiguousarray(rgb, dtype=np.float32), cv2.COLOR_RGB2GRAY)
        dense.append(
            DenseView(
                name=view.name,
                K=_scaled_intrinsics(view, size),
                cam_from_world=np.asarray(view.cam_from_world, dtype=np.float64),
                gray=gray,
                mask=mask,
            )
        )
        colours.append(np.clip(np.round(rgb * 255), 0, 255).astype(np.uint8))
    return dense, colours


def _quaternion(rot: np.ndarray) -> np.ndarray:
    """Unit quaternion (w, x, y, z) of a rotation matrix."""
    quat = np.asarray(pycolmap.Rotation3d(rot).quat, dtype=np.float64)  # (x, y, z, w)
    wxyz = np.array([quat[3], quat[0], quat[1], quat[2]])
    return wxyz if wxyz[0] >= 0 else -wxyz


def write_workspace(
    workspace: str | Path,
    views: list[DenseView],
    colours: list[np.ndarray],
    points: SparsePoints,
    neighbours: list[np.ndarray],
) -> None:
    """Write the images, masks, sparse model and stereo configuration of a dense workspace.

    Parameters
    ----------
    workspace : path
    views : list of DenseView
        The views at the MVS scale.
    colours : list of ndarray of shape (h_i, w_i, 3), uint8
        The photos at the MVS scale (RGB), written to ``images/<name>`` (PNG or JPEG by the
        name's suffix; other suffixes get PNG data under the same name).
    points : SparsePoints
        Written with tracks to ``sparse/points3D.txt``; fusion uses them to find overlapping
        images and fuses nothing without them.
    neighbours : list of ndarray of int
        Sources of each view, for ``stereo/patch-match.cfg``.

    Notes
    -----
    The cameras are PINHOLE at the MVS size with the principal point moved by -0.5 px, so that
    COLMAP's integer pixel centres are the true ones (module notes). ``fusion.cfg`` lists all
    views.
    """
    ws = Path(workspace)
    if not len(views) == len(colours) == len(neighbours) == points.observed.shape[1]:
        raise ValueError(
            f"{len(views)} views, {len(colours)} images, {len(neighbours)} neighbour lists and "
            f"{points.observed.shape[1]} point-track columns but expected equal counts"
        )
    for view, rgb in zip(views, colours, strict=True):
        if rgb.shape != (*view.shape, 3) or rgb.dtype != np.uint8:
            raise ValueError(
                f"{view.name}: image {rgb.shape} {rgb.dtype} but expected {(*view.shape, 3)} uint8"
            )
        suffix = Path(view.name).suffix.lower()
        ext = suffix if suffix in (".png", ".jpg", ".jpeg") else ".png"
        ok, buf = cv2.imencode(ext, np.ascontiguousarray(rgb[:, :, ::-1]))
        if not ok:
            raise OSError(f"{ws / 'images' / view.name}: OpenCV could not encode the image")
        atomic_write_bytes(ws / "images" / view.name, buf.tobytes())
        write_mask(ws / "masks" / f"{view.name}.png", view.mask)
    cam_lines = ["# Camera list: CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]"]
    img_lines = ["# Image list: IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME, POINTS2D"]
    pt_lines = ["# 3D point list: POINT3D_ID, X, Y, Z, R, G, B, ERROR, TRACK[] (IMAGE_ID, IDX)"]
    tracks: list[list[str]] = [[] for _ in range(len(points.xyz))]
    for idx, view in enumerate(views):
        h, w = view.shape
        k = view.K
        cam_lines.append(
            f"{idx + 1} PINHOLE {w} {h} "
            + " ".join(repr(float(x)) for x in (k[0, 0], k[1, 1], k[0, 2], k[1, 2]))
        )
        quat = _quaternion(view.cam_from_world[:, :3])
        pose = " ".join(repr(float(x)) for x in (*quat, *view.cam_from_world[:, 3]))
        img_lines.append(f"{idx + 1} {pose} {idx + 1} {view.name}")
        seen = np.flatnonzero(points.observed[:, idx])
        x_cam = points.xyz[seen] @ view.cam_from_world[:, :3].T + view.cam_from_world[:, 3]
        uv = (x_cam @ k.T)[:, :2] / np.maximum(x_cam[:, 2:3], 1e-12)
        entries = []
        for p2d, (seen_id, (u, v)) in enumerate(zip(seen.tolist(), uv, strict=True)):
            entries.append(f"{u + 0.5:.3f} {v + 0.5:.3f} {seen_id + 1}")
            tracks[seen_id].append(f"{idx + 1} {p2d}")
        img_lines.append(" ".join(entries))
    for pid, (xyz, track) in enumerate(zip(points.xyz, tracks, strict=True)):
        if track:
            pt_lines.append(
                f"{pid + 1} {float(xyz[0])!r} {float(xyz[1])!r} {float(xyz[2])!r} 128 128 128 0.5 "
                + " ".join(track)
            )
    for name, lines in (
        ("cameras.txt", cam_lines),
        ("images.txt", img_lines),
        ("points3D.txt", pt_lines),
    ):
        with atomic_path(ws / "sparse" / name) as tmp:
            Path(tmp).write_text("\n".join(lines) + "\n")
    pm_lines = []
    for view, nbrs in zip(views, neighbours, strict=True):
        pm_lines += [view.name, ", ".join(views[int(j)].name for j in nbrs) or "__auto__, 20"]
    with atomic_path(ws / "stereo" / "patch-match.cfg") as tmp:
        Path(tmp).write_text("\n".join(pm_lines) + "\n")
    with atomic_path(ws / "stereo" / "fusion.cfg") as tmp:
        Path(tmp).write_text("\n".join(v.name for v in views) + "\n")


def read_fused_ply(path: str | Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Read COLMAP's fused point cloud (binary little-endian PLY).

    Returns
    -------
    points : ndarray of shape (n, 3), float64
    normals : ndarray of shape (n, 3), float64
        Zero when the file has none.
    colours : ndarray of shape (n, 3), uint8
        Zero when the file has none.
    """
    path = Path(path)
    data = path.read_bytes()
    end = data.find(b"end_header\n")
    if not data.startswith(b"ply") or end < 0:
        raise ValueError(f"{path}: not a PLY file")
    header = data[:end].decode("ascii").splitlines()
    if "format binary_little_endian 1.0" not in header:
        raise ValueError(f"{path}: expected a binary little-endian PLY")
    types = {"float": "<f4", "double": "<f8", "uchar": "u1", "int": "<i4", "uint": "<u4"}
    n, fields, in_vertex = 0, [], False
    for line in header:
        parts = line.split()
        if parts[:2] == ["element", "vertex"]:
            n, in_vertex = int(parts[2]), True
        elif parts[:1] == ["element"]:
            in_vertex = False
        elif parts[:1] == ["property"] and in_vertex:
            if parts[1] not in types:
                raise ValueError(f"{path}: unsupported vertex property {line!r}")
            fields.append((parts[2], types[parts[1]]))
    vert = np.frombuffer(data, dtype=np.dtype(fields), count=n, offset=end + len(b"end_header\n"))
    names = vert.dtype.names or ()

    def stack(keys: tuple[str, str, str], dtype: Any) -> np.ndarray:
        if all(k in names for k in keys):
            return np.stack([vert[k] for k in keys], axis=1).astype(dtype)
        return np.zeros((n, 3), dtype=dtype)

    return (
        stack(("x", "y", "z"), np.float64),
        stack(("nx", "ny", "nz"), np.float64),
        stack(("red", "green", "blue"), np.uint8),
    )


# --------------------------------------------------------------------------------------------
# The stage
# --------------------------------------------------------------------------------------------


def _fusion_options(options: MvsOptions) -> Any:
    fusion = pycolmap.StereoFusionOptions()
    fusion.min_num_pixels = options.fusion_min_pixels
    fusion.max_reproj_error = options.fusion_max_reprojection_px
    fusion.max_depth_error = options.fusion_max_relative_depth_error
    fusion.max_normal_error = options.fusion_max_normal_error_deg
    fusion.num_threads = options.num_threads
    return fusion


def run_mvs(
    sparse_dir: str | Path,
    photos_dir: str | Path,
    workspace: str | Path,
    *,
    masks_dir: str | Path | None = None,
    points: SparsePoints | None = None,
    options: MvsOptions | None = None,
) -> MvsReport:
    """Dense depth maps for every photo, then COLMAP fusion into ``<workspace>/fused.ply``.

    Parameters
    ----------
    sparse_dir : path
        An undistorted COLMAP model (PINHOLE or SIMPLE_PINHOLE cameras), text or binary.
    photos_dir : path
        The photos, named as in the model.
    workspace : path
        Output folder (see the module notes for its layout).
    masks_dir : path, optional
        Object masks ``<photo stem>.png`` (nonzero = object); a missing mask means all object.
    points : SparsePoints, optional
        Sparse points with tracks over the model's images sorted by name; by default the
        model's own 3D points. Neighbour selection, depth ranges and fusion need them.
    options : MvsOptions, optional

    Returns
    -------
    MvsReport

    Raises
    ------
    ValueError
        For non-pinhole cameras, too few sparse points, or a view without enough sources.
    """
    options = options or MvsOptions()
    timings: dict[str, float] = {}
    t0 = time.perf_counter()
    ws = Path(workspace)
    views = read_colmap_model(sparse_dir)
    names = [v.name for v in views]
    if points is None:
        points = read_sparse_points(sparse_dir, names)
    if points.observed.shape[1] != len(views):
        raise ValueError(
            f"{points.observed.shape=} but the model in {sparse_dir} has {len(views)} images"
        )
    if len(points.xyz) < 3:
        raise ValueError(
            f"{sparse_dir}: {len(points.xyz)} sparse 3D points but expected at least 3 "
            "(triangulate, or pass points=)"
        )
    dense, colours = _load_dense_views(
        views, Path(photos_dir), None if masks_dir is None else Path(masks_dir), options.image_scale
    )
    timings["load"] = time.perf_counter() - t0

    t1 = time.perf_counter()
    centres = np.array([v.centre for v in dense])
    neighbours = select_neighbours(
        centres,
        points,
        num_sources=options.num_sources,
        min_triangulation_deg=options.min_triangulation_deg,
        target_triangulation_deg=options.target_triangulation_deg,
    )
    for view, nbrs in zip(dense, neighbours, strict=True):
        if len(nbrs) < options.best_k:
            raise ValueError(
                f"view {view.name!r} shares points with {len(nbrs)} views at a usable angle "
                f"but expected at least best_k={options.best_k}"
            )
    ranges = [_depth_range(v, points, j, options) for j, v in enumerate(dense)]
    write_workspace(ws, dense, colours, points, neighbours)
    timings["setup"] = time.perf_counter() - t1

    t2 = time.perf_counter()
    cv2_threads = cv2.getNumThreads()
    cv2.setNumThreads(1)
    counter = Progress(len(dense), "mvs depth maps", unit="views", logger=log)
    try:

        def one(i: int) -> tuple[np.ndarray, np.ndarray]:
            start = time.perf_counter()
            depth, score, _ = plane_sweep_depth(
                dense[i], [dense[int(j)] for j in neighbours[i]], ranges[i], options
            )
            log.info(
                "depth map %s: %d valid pixels in %.1f s",
                dense[i].name,
                int((depth > 0).sum()),
                time.perf_counter() - start,
            )
            counter.advance(detail=dense[i].name)
            return depth, score

        if options.num_threads > 1:
            with ThreadPoolExecutor(max_workers=options.num_threads) as pool:
                results = list(pool.map(one, range(len(dense))))
        else:
            results = [one(i) for i in range(len(dense))]
    finally:
        cv2.setNumThreads(cv2_threads)
        counter.close()
    photometric = [r[0] for r in results]
    timings["depth_maps"] = time.perf_counter() - t2

    t3 = time.perf_counter()
    filtered, _ = filter_geometric(dense, photometric, neighbours, options)
    written = progress(
        zip(dense, filtered, strict=True), len(dense), "mvs normals", unit="views", logger=log
    )
    for view, depth in written:
        normals = normals_from_depth(depth, view.K, options.normal_window_radius)
        depth = np.where(np.any(normals != 0, axis=2), depth, 0.0).astype(np.float32)
        write_dense_map(ws / "stereo" / "depth_maps" / f"{view.name}.geometric.bin", depth)
        write_dense_map(ws / "stereo" / "normal_maps" / f"{view.name}.geometric.bin", normals)
    timings["filter_normals_write"] = time.perf_counter() - t3

    t4 = time.perf_counter()
    fused = ws / "fused.ply"
    pycolmap.stereo_fusion(
        str(fused),
        str(ws),
        input_type="geometric",
        options=_fusion_options(options),
        output_type="PLY",
    )
    n_fused = len(read_fused_ply(fused)[0]) if fused.exists() else 0
    timings["fusion"] = time.perf_counter() - t4
    timings["total"] = time.perf_counter() - t0
    report = MvsReport(
        workspace=str(ws),
        fused_ply=str(fused),
        n_views=len(dense),
        n_fused_points=n_fused,
        depth_ranges={v.name: r for v, r in zip(dense, ranges, strict=True)},
        neighbours={
            v.name: [dense[int(j)].name for j in nbrs]
            for v, nbrs in zip(dense, neighbours, strict=True)
        },
        valid_pixels_photometric={
            v.name: int((d > 0).sum()) for v, d in zip(dense, photometric, strict=True)
        },
        valid_pixels_geometric={
            v.name: int((d > 0).sum()) for v, d in zip(dense, filtered, strict=True)
        },
        seconds={k: round(v, 3) for k, v in timings.items()},
        seconds_per_depth_map=round(timings["depth_maps"] / len(dense), 3),
        image_size=(dense[0].shape[1], dense[0].shape[0]),
    )
    log.info(
        "mvs: %d views, %d fused points, %.2f s per depth map, %.1f s in all",
        report.n_views,
        n_fused,
        report.seconds_per_depth_map,
        timings["total"],
    )
    return report


# --------------------------------------------------------------------------------------------
# CUDA PatchMatch (only where pycolmap has CUDA), surface, evaluation
# --------------------------------------------------------------------------------------------


def has_cuda() -> bool:
    """Whether this pycolmap was built with CUDA (so that ``patch_match_stereo`` runs)."""
    return bool(getattr(pycolmap, "has_cuda", False))


def run_patch_match_cuda(
    workspace: str | Path, options: MvsOptions | None = None, *, gpu_index: str = "0"
) -> None:
    """COLMAP's PatchMatch stereo on a workspace written by :func:`write_workspace` (CUDA only).

    Only used when :func:`has_cuda` is True: pycolmap's CPU builds raise "Dense stereo
    reconstruction requires CUDA or HIP". It writes ``stereo/{depth,normal}_maps/
    <name>.{photometric,geometric}.bin`` with its own view selection from
    ``stereo/patch-match.cfg``; fuse them with ``pycolmap.stereo_fusion`` afterwards. Untested
    here (no GPU on the development machine).

    Raises
    ------
    RuntimeError
        If pycolmap has no CUDA.
    """
    if not has_cuda():
        raise RuntimeError(
            "pycolmap was built without CUDA: patch_match_stereo is unavailable; use run_mvs"
        )
    options = options or MvsOptions()
    pm = pycolmap.PatchMatchOptions()
    pm.gpu_index = gpu_index
    pm.window_radius = max(options.window_radius, 5)
    pm.num_iterations = 5
    pm.geom_consistency = True
    pm.filter = True
    pm.filter_min_ncc = 0.1
    pm.filter_min_num_consistent = max(options.min_consistent, 1)
    pm.filter_geom_consistency_max_cost = options.max_reprojection_px
    pm.num_threads = options.num_threads
    pycolmap.patch_match_stereo(str(workspace), options=pm)


def surface_from_points(
    fused_ply: str | Path,
    out_mesh: str | Path,
    *,
    depth: int = 8,
    trim: float = 4.0,
    point_weight: float = 1.0,
) -> int:
    """Screened Poisson surface of a fused point cloud (``pycolmap.poisson_meshing``).

    Parameters
    ----------
    fused_ply : path
        Points with normals (COLMAP's fused.ply).
    out_mesh : path
        Output PLY mesh.
    depth : int
        Octree depth (8 to 10 for an object of ~1e5 points).
    trim : float
        Density trimming: faces whose vertices have a lower point density are removed
        (COLMAP's default 10 empties clouds of ~5e4 points; 7 works).
    point_weight : float
        Weight of the interpolation of the points (screening).

    Returns
    -------
    int
        Number of vertices of the mesh.

    Raises
    ------
    ValueError
        If the point cloud is empty (Poisson would kill the process) or no mesh was written.

    Notes
    -----
    Runs with one thread: with 2 or more it sometimes takes 20x longer on the same input.
    """
    points = read_fused_ply(fused_ply)[0]
    if len(points) < 10:
        raise ValueError(f"{fused_ply}: {len(points)} points but expected at least 10")
    out = Path(out_mesh)
    out.parent.mkdir(parents=True, exist_ok=True)
    opts = pycolmap.PoissonMeshingOptions(
        point_weight=point_weight, depth=depth, color=True, trim=trim, num_threads=1
    )
    with atomic_path(out) as tmp:
        pycolmap.poisson_meshing(str(fused_ply), str(tmp), opts)
        if not Path(tmp).exists() or Path(tmp).stat().st_size == 0:
            raise ValueError(f"{fused_ply}: Poisson meshing wrote no mesh")
    import trimesh

    mesh: Any = trimesh.load(out, process=False)
    return len(mesh.vertices)


def f_score(points_pred: np.ndarray, points_true: np.ndarray, threshold: float) -> FScore:
    """Precision, recall and F-score of a reconstruction at a distance threshold [5]_.

    Parameters
    ----------
    points_pred : ndarray of shape (n, 3)
        Reconstructed points (or samples of a reconstructed surface).
    points_true : ndarray of shape (m, 3)
        Samples of the true surface.
    threshold : float
        Distance under which a point counts as matched, > 0.

    Returns
    -------
    FScore
        precision: fraction of predicted points within ``threshold`` of a true point; recall:
        fraction of true points within ``threshold`` of a predicted point; F = 2 P R / (P + R)
        (0 when both are 0).
    """
    from scipy.spatial import cKDTree

    pred = np.asarray(points_pred, dtype=np.float64)
    true = np.asarray(points_true, dtype=np.float64)
    for name, arr in (("points_pred", pred), ("points_true", true)):
        if arr.ndim != 2 or arr.shape[1] != 3:
            raise ValueError(f"{name}.shape={arr.shape} but expected (n, 3)")
    if not threshold > 0:
        raise ValueError(f"{threshold=} but expected > 0")
    if len(pred) == 0 or len(true) == 0:
        return FScore(0.0, 0.0, 0.0)
    d_pred = cKDTree(true).query(pred, k=1)[0]
    d_true = cKDTree(pred).query(true, k=1)[0]
    precision = float(np.mean(d_pred <= threshold))
    recall = float(np.mean(d_true <= threshold))
    total = precision + recall
    return FScore(2 * precision * recall / total if total > 0 else 0.0, precision, recall)
