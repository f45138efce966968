"""Cameras in COLMAP's convention: reading and writing models, projecting points.

Convention (stated once, here and in ``docs/conventions.md``): ``cam_from_world`` maps world
points to camera coordinates, ``point_in_cam = R @ point_in_world + t``; the camera looks down
+z with x to the right and y down; pixel coordinates have (0, 0) at the top-left *corner* of the
top-left pixel, so that pixel (row r, column c) has its centre at (c + 0.5, r + 0.5).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pycolmap

from relight.imageio import atomic_path

__all__ = [
    "CameraError",
    "View",
    "distortion_folds",
    "pinhole_view",
    "read_colmap_model",
    "write_colmap_text",
]


# Camera models without distortion: their projection needs no round-trip check.
_UNDISTORTED_MODELS = frozenset({"SIMPLE_PINHOLE", "PINHOLE"})
# Largest normalised-coordinate gap between a point's direction and the inverse of its
# projection that still counts as the same ray (View.project).
_ROUND_TRIP_TOL = 1e-6


class CameraError(ValueError):
    """A camera model that cannot be read or is unusable; the message names the file."""


@dataclass(frozen=True)
class View:
    """One registered photo: its camera (intrinsics) and pose.

    Attributes
    ----------
    name : str
        The image name as stored in the COLMAP model (usually the photo's file name).
    camera : pycolmap.Camera
        Intrinsics and distortion, any COLMAP camera model.
    cam_from_world : ndarray of shape (3, 4)
        ``[R | t]`` taking world points to camera coordinates.
    """

    name: str
    camera: pycolmap.Camera
    cam_from_world: np.ndarray

    @property
    def width(self) -> int:
        return int(self.camera.width)

    @property
    def height(self) -> int:
        return int(self.camera.height)

    @property
    def centre(self) -> np.ndarray:
        """Camera centre in world coordinates, shape (3,)."""
        rot, t = self.cam_from_world[:, :3], self.cam_from_world[:, 3]
        return np.asarray(-rot.T @ t)

    def points_in_cam(self, points_in_world: np.ndarray) -> np.ndarray:
        """Transform world points (k, 3) to camera coordinates (k, 3)."""
        points_in_world = np.asarray(points_in_world, dtype=np.float64)
        if points_in_world.ndim != 2 or points_in_world.shape[1] != 3:
            raise ValueError(f"{points_in_world.shape=} but expected (k, 3)")
        return points_in_world @ self.cam_from_world[:, :3].T + self.cam_from_world[:, 3]

    def pixel_rays(self, uv: np.ndarray) -> np.ndarray:
        """Unit world-frame directions of the camera rays through pixel positions.

        Parameters
        ----------
        uv : ndarray of shape (k, 2)
            Pixel coordinates (column, row), COLMAP's convention; any camera model.

        Returns
        -------
        dirs : ndarray of shape (k, 3)
            From the camera centre (:attr:`centre`) through each position; NaN where the
            camera model has no ray (a radial distortion that folds over, such as
            SIMPLE_RADIAL with ``k < 0``, reaches only a disc of the image: the corners
            beyond it are NaN).
        """
        uv = np.asarray(uv, dtype=np.float64)
        if uv.ndim != 2 or uv.shape[1] != 2:
            raise ValueError(f"{uv.shape=} but expected (k, 2)")
        in_cam = np.asarray(self.camera.cam_from_img(uv))
        dirs = np.concatenate([in_cam, np.ones((len(in_cam), 1))], 1) @ self.cam_from_world[:, :3]
        return np.asarray(dirs / np.linalg.norm(dirs, axis=1, keepdims=True))

    def project(self, points_in_world: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Project world points into the image.

        Parameters
        ----------
        points_in_world : ndarray of shape (k, 3)

        Returns
        -------
        uv : ndarray of shape (k, 2)
            Pixel coordinates (column, row), COLMAP's convention. NaN behind the camera, and
            NaN beyond the fold of a radial distortion: there the distortion polynomial turns
            back, so such a point would land on the pixel of a point nearer the axis. A point
            counts as beyond it when the model's own inverse (``cam_from_img``) does not give
            its direction back within ``1e-6`` (about 1e-3 px at a focal length of 1000 px).
        depth : ndarray of shape (k,)
            z in camera coordinates (positive in front of the camera).
        """
        point_in_cam = self.points_in_cam(points_in_world)
        depth = point_in_cam[:, 2]
        uv = np.full((len(depth), 2), np.nan)
        front = depth > 1e-12
        if front.any():
            uv[front] = self.camera.img_from_cam(point_in_cam[front], check_cheirality=False)
            if self.camera.model.name not in _UNDISTORTED_MODELS:
                idx = np.flatnonzero(front)
                back = np.asarray(self.camera.cam_from_img(uv[idx]))
                ray = point_in_cam[idx, :2] / point_in_cam[idx, 2:3]
                with np.errstate(invalid="ignore"):
                    off = np.max(np.abs(back - ray), axis=1) / np.maximum(
                        1.0, np.max(np.abs(ray), axis=1)
                    )
                folded = ~(off <= _ROUND_TRIP_TOL)
                uv[idx[folded]] = np.nan
        return uv, depth


def distortion_folds(camera: pycolmap.Camera, samples: int = 16) -> bool:
    """Whether the camera's distortion folds over inside its frame (no ray for some pixels).

    Parameters
    ----------
    camera : pycolmap.Camera
        Any COLMAP camera model, with its width and height.
    samples : int
        Pixels tested per image edge (the four corners are always among them).

    Returns
    -------
    bool
        True if some pixel on the frame's border has no ray (``cam_from_img`` gives NaN) or
        the model does not map that ray back to the pixel (within 1e-3 px).

    See Also
    --------
    View.project : sends points beyond such a fold to NaN.

    Notes
    -----
    A radial polynomial such as SIMPLE_RADIAL's ``1 + k r^2`` with ``k < 0`` turns back at
    ``r = 1 / sqrt(-3 k)``: points further out land on pixels nearer the axis, and pixels
    beyond the turn have no ray. No lens does that inside its own frame, so such a camera is
    a mapping failure. The border is enough: the distorted radius of a radial model grows
    until the fold, so a fold inside the frame shows at the corners first.
    """
    w, h = float(camera.width), float(camera.height)
    t = np.linspace(0.0, 1.0, max(int(samples), 2))
    uv = np.concatenate(
        [
            np.stack([t * w, np.zeros_like(t)], 1),
            np.stack([t * w, np.full_like(t, h)], 1),
            np.stack([np.zeros_like(t), t * h], 1),
            np.stack([np.full_like(t, w), t * h], 1),
        ]
    )
    rays = np.asarray(camera.cam_from_img(uv), dtype=np.float64)
    if not np.all(np.isfinite(rays)):
        return True
    back = np.asarray(
        camera.img_from_cam(np.concatenate([rays, np.ones((len(rays), 1))], 1)),
        dtype=np.float64,
    )
    return not bool(np.all(np.abs(back - uv) <= 1e-3))


def pinhole_view(
    name: str, *, width: int, height: int, focal: float, cam_from_world: np.ndarray
) -> View:
    """Build a PINHOLE view with square pixels and the principal point at the image centre."""
    camera = pycolmap.Camera(
        model="PINHOLE",
        width=width,
        height=height,
        params=[focal, focal, width / 2.0, height / 2.0],
    )
    cam_from_world = np.asarray(cam_from_world, dtype=np.float64)
    if cam_from_world.shape != (3, 4):
        raise ValueError(f"{cam_from_world.shape=} but expected (3, 4)")
    return View(name=name, camera=camera, cam_from_world=cam_from_world)


def read_colmap_model(path: str | Path) -> list[View]:
    """Read a COLMAP sparse model (text or binary) into views sorted by image name.

    Raises
    ------
    CameraError
        If the folder holds no readable model or the model has no registered image.
    """
    path = Path(path)
    if not path.is_dir():
        raise CameraError(f"{path}: camera model folder does not exist")
    has_text = (path / "images.txt").exists() and (path / "cameras.txt").exists()
    has_bin = (path / "images.bin").exists() and (path / "cameras.bin").exists()
    if not (has_text or has_bin):
        raise CameraError(
            f"{path}: no COLMAP model (expected cameras.txt + images.txt or the .bin files)"
        )
    try:
        rec = pycolmap.Reconstruction(str(path))
    except Exception as err:  # pycolmap raises plain RuntimeError/ValueError
        raise CameraError(f"{path}: cannot read the COLMAP model: {err}") from err
    views = []
    for image in rec.images.values():
        if not image.has_pose:
            continue
        matrix = np.asarray(image.cam_from_world().matrix(), dtype=np.float64)
        cam = image.camera  # owned by ``rec``: copy it so it outlives the reconstruction
        camera = pycolmap.Camera(
            model=cam.model,
            width=cam.width,
            height=cam.height,
            params=np.array(cam.params, dtype=np.float64).tolist(),
        )
        views.append(View(name=image.name, camera=camera, cam_from_world=matrix))
    if not views:
        raise CameraError(f"{path}: the COLMAP model has no registered image")
    names = [v.name for v in views]
    if len(set(names)) != len(names):
        raise CameraError(f"{path}: duplicate image names in the model")
    return sorted(views, key=lambda v: v.name)


def _quaternion_from_rotation(rot: np.ndarray) -> np.ndarray:
    """Unit quaternion (w, x, y, z), w >= 0, of a rotation matrix (Shepperd's method)."""
    m = rot
    tr = np.trace(m)
    if tr > 0:
        s = 2.0 * math.sqrt(tr + 1.0)
        q = [0.25 * s, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s]
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = 2.0 * math.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2])
        q = [(m[2, 1] - m[1, 2]) / s, 0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s]
    elif m[1, 1] > m[2, 2]:
        s = 2.0 * math.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2])
        q = [(m[0, 2] - m[2, 0]) / s, (m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s]
    else:
        s = 2.0 * math.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1])
        q = [(m[1, 0] - m[0, 1]) / s, (m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s]
    quat = np.array(q)
    quat /= np.linalg.norm(quat)
    return quat if quat[0] >= 0 else -quat


def write_colmap_text(path: str | Path, views: list[View]) -> None:
    """Write views as a COLMAP text model (``cameras.txt``, ``images.txt``, ``points3D.txt``).

    One camera per view; no 3D points. Each file is written atomically.
    """
    path = Path(path)
    path.mkdir(parents=True, exist_ok=True)
    cam_lines = ["# Camera list: CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]"]
    img_lines = [
        "# Image list: IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME, then POINTS2D"
    ]
    for idx, view in enumerate(views, start=1):
        cam = view.camera
        params = " ".join(repr(float(p)) for p in cam.params)
        cam_lines.append(f"{idx} {cam.model.name} {cam.width} {cam.height} {params}")
        quat = _quaternion_from_rotation(view.cam_from_world[:, :3])
        tvec = view.cam_from_world[:, 3]
        pose = " ".join(repr(float(x)) for x in (*quat, *tvec))
        img_lines.append(f"{idx} {pose} {idx} {view.name}")
        img_lines.append("")
    for name, lines in (
        ("cameras.txt", cam_lines),
        ("images.txt", img_lines),
        ("points3D.txt", ["# 3D point list: empty (cameras only)"]),
    ):
        with atomic_path(path / name) as tmp:
            Path(tmp).write_text("\n".join(lines) + "\n")
