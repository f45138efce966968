"""Structure from motion through pycolmap: photos (+ masks) to an upright, undistorted model.

One call, :func:`run_sfm`, runs the whole stage: SIFT extraction inside the user's masks,
matching (exhaustive, or a vocabulary-free retrieval for large collections), incremental
mapping, keeping the largest model, a similarity that puts it upright (+Z up) at a unit scale,
undistortion to PINHOLE cameras, and a report. :func:`similarity_align` (Umeyama 1991) is the
alignment used to compare a reconstruction with ground truth.

The output folder is built next to its final place and renamed into place at the end, so an
interrupted run leaves no half-written model.
"""

from __future__ import annotations

import enum
import json
import logging
import math
import os
import shutil
import tempfile
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import numpy.typing as npt
import pycolmap
from PIL import Image

from relight.cameras import distortion_folds
from relight.imageio import ImageError, atomic_path, read_mask, read_photo, write_exr, write_mask
from relight.linearise import linear_to_srgb
from relight.scene import find_mask

__all__ = [
    "CameraMode",
    "Matcher",
    "SfmError",
    "SfmOptions",
    "SfmReport",
    "Similarity",
    "retrieval_pairs",
    "run_sfm",
    "similarity_align",
    "upright_similarity",
]

log = logging.getLogger(__name__)

#: Formats COLMAP reads whose pixel values are display-encoded; other photos get a copy.
_DIRECT_SUFFIXES = (".jpg", ".jpeg", ".png", ".tif", ".tiff")


class SfmError(ValueError):
    """Structure from motion failed or cannot start; the message says what to try."""


class Matcher(enum.StrEnum):
    """Which image pairs are matched.

    ``exhaustive`` matches all n (n - 1) / 2 pairs; ``retrieval`` matches each photo with its
    ``retrieval_neighbours`` most similar photos by a bag of visual words built from the
    collection's own SIFT descriptors (no pretrained vocabulary tree, which COLMAP would
    download); ``sequential`` matches photos within ``sequential_overlap`` of each other in
    name order (video, turntables); ``auto`` is exhaustive up to ``exhaustive_max_photos``
    photos and retrieval beyond.
    """

    AUTO = "auto"
    EXHAUSTIVE = "exhaustive"
    RETRIEVAL = "retrieval"
    SEQUENTIAL = "sequential"


class CameraMode(enum.StrEnum):
    """How photos share intrinsics: ``per_image`` for Internet photos, ``single`` when one
    camera took all of them, ``auto`` for COLMAP's grouping by size and EXIF focal length."""

    PER_IMAGE = "per_image"
    SINGLE = "single"
    AUTO = "auto"


_COLMAP_CAMERA_MODE = {
    CameraMode.PER_IMAGE: pycolmap.CameraMode.PER_IMAGE,
    CameraMode.SINGLE: pycolmap.CameraMode.SINGLE,
    CameraMode.AUTO: pycolmap.CameraMode.AUTO,
}


@dataclass(kw_only=True)
class SfmOptions:
    """Settings of :func:`run_sfm` (the ``sfm:`` block of a scene file).

    Attributes
    ----------
    max_image_size : int
        Longest side, in pixels, that SIFT sees (photos are downscaled, not upscaled).
    max_num_features : int
        SIFT keypoints kept per photo (the strongest).
    matcher : str
        One of :class:`Matcher`.
    exhaustive_max_photos : int
        Largest collection that ``auto`` matches exhaustively.
    retrieval_neighbours : int
        Photos matched with each photo by the ``retrieval`` matcher.
    sequential_overlap : int
        Neighbours in name order matched by the ``sequential`` matcher.
    camera_mode : str
        One of :class:`CameraMode`.
    camera_model : str
        COLMAP camera model of the distorted cameras (``SIMPLE_RADIAL``, ``RADIAL``, ...).
    default_focal_length_factor : float
        Focal-length prior, as a multiple of the longest side, for photos without EXIF focal
        length (COLMAP's ``default_focal_length_factor``; 1.2 is about a 45 deg field of view).
    min_num_inliers : int
        Verified matches a pair needs to count.
    abs_pose_min_num_inliers : int
        2D-3D inliers a photo needs to be registered. COLMAP's default is 30; 15 registered
        52 -> 70 of the 135 Liberty photos and every synthetic view, at 0.56 px reprojection
        error (a small risk of a wrong pose, which bundle adjustment then reports).
    triangulate_two_view_tracks : bool
        Also keep points seen by only two photos (more points for small collections).
    upright : bool
        Rotate, centre and scale the model (:func:`upright_similarity`).
    undistort : bool
        Write PINHOLE cameras and undistorted images (``undistorted/``).
    num_threads : int
        Threads for every sub-step (-1: all cores).
    min_registered : int
        Fewest registered photos accepted (at least 3).
    seed : int
        Seed of COLMAP's random number generators and of the retrieval vocabulary.
    """

    max_image_size: int = 1600
    max_num_features: int = 4096
    matcher: str = Matcher.AUTO
    exhaustive_max_photos: int = 60
    retrieval_neighbours: int = 40
    sequential_overlap: int = 10
    camera_mode: str = CameraMode.PER_IMAGE
    camera_model: str = "SIMPLE_RADIAL"
    default_focal_length_factor: float = 1.2
    min_num_inliers: int = 15
    abs_pose_min_num_inliers: int = 15
    triangulate_two_view_tracks: bool = False
    upright: bool = True
    undistort: bool = True
    num_threads: int = 2
    min_registered: int = 3
    seed: int = 0

    def __post_init__(self) -> None:
        try:
            self.matcher = Matcher(self.matcher)
        except ValueError:
            raise ValueError(
                f"{self.matcher=} but expected one of {[m.value for m in Matcher]}"
            ) from None
        try:
            self.camera_mode = CameraMode(self.camera_mode)
        except ValueError:
            raise ValueError(
                f"{self.camera_mode=} but expected one of {[m.value for m in CameraMode]}"
            ) from None
        models = [m.name for m in pycolmap.CameraModelId.__members__.values()]
        if self.camera_model not in models or self.camera_model == "INVALID":
            raise ValueError(f"{self.camera_model=} but expected a COLMAP model, one of {models}")
        for name, low in (
            ("max_image_size", 64),
            ("max_num_features", 64),
            ("exhaustive_max_photos", 2),
            ("retrieval_neighbours", 1),
            ("sequential_overlap", 1),
            ("min_num_inliers", 5),
            ("abs_pose_min_num_inliers", 6),
            ("min_registered", 3),
        ):
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value < low:
                raise ValueError(f"{name}={value!r} but expected an integer >= {low}")
        if not isinstance(self.num_threads, int) or not (
            self.num_threads == -1 or self.num_threads >= 1
        ):
            raise ValueError(f"num_threads={self.num_threads!r} but expected -1 or >= 1")
        if not (
            isinstance(self.default_focal_length_factor, int | float)
            and 0.1 <= self.default_focal_length_factor <= 10
        ):
            raise ValueError(
                f"{self.default_focal_length_factor=} but expected a number in [0.1, 10]"
            )
        if not isinstance(self.seed, int) or self.seed < 0:
            raise ValueError(f"seed={self.seed!r} but expected an integer >= 0")

    def resolved_matcher(self, n_photos: int) -> Matcher:
        """The matcher used for ``n_photos`` photos (``auto`` resolved)."""
        if self.matcher != Matcher.AUTO:
            return Matcher(self.matcher)
        return Matcher.EXHAUSTIVE if n_photos <= self.exhaustive_max_photos else Matcher.RETRIEVAL


@dataclass
class SfmReport:
    """What :func:`run_sfm` did (written as ``report.json``).

    Attributes
    ----------
    n_photos : int
        Photos given.
    registered : list of str
        Names of the photos in the kept model.
    unregistered : list of str
        Names of the photos left out.
    n_models : int
        Models the mapper produced (the largest is kept).
    n_points : int
        3D points of the kept model.
    mean_reprojection_error : float
        Pixels, at the resolution SIFT saw.
    mean_track_length : float
        Observations per 3D point.
    matcher : str
        The matcher used.
    n_pairs : int
        Image pairs matched; ``n_verified_pairs`` passed geometric verification.
    n_verified_pairs : int
    world_from_sfm : list of list of float
        The 3 x 4 similarity ``[s R | t]`` applied to the mapper's model.
    folded : list of str
        Photos the mapper registered but whose fitted distortion folds over inside the frame
        (:func:`relight.cameras.distortion_folds`): left out, and counted in ``unregistered`` too.
    seconds : dict of str to float
        Wall time per sub-step.
    cpu_seconds : dict of str to float
        CPU time of this process (all threads) per sub-step; on a shared machine the ratio
        to ``seconds`` shows how much of the wall time was spent waiting.
    options : dict
    """

    n_photos: int
    registered: list[str]
    unregistered: list[str]
    n_models: int
    n_points: int
    mean_reprojection_error: float
    mean_track_length: float
    matcher: str
    n_pairs: int
    n_verified_pairs: int
    world_from_sfm: list[list[float]]
    folded: list[str] = field(default_factory=list)
    seconds: dict[str, float] = field(default_factory=dict)
    cpu_seconds: dict[str, float] = field(default_factory=dict)
    options: dict[str, Any] = field(default_factory=dict)

    @property
    def n_registered(self) -> int:
        return len(self.registered)

    def to_dict(self) -> dict[str, Any]:
        out = asdict(self)
        out["n_registered"] = self.n_registered
        return out

    def write(self, path: str | Path) -> None:
        """Write the report as JSON, atomically."""
        with atomic_path(path) as tmp:
            Path(tmp).write_text(json.dumps(self.to_dict(), indent=2) + "\n")


def _drop_folded(rec: pycolmap.Reconstruction) -> list[str]:
    """Deregister the registered images whose camera folds over (their names, sorted)."""
    folded = []
    for image_id in sorted(rec.reg_image_ids()):
        image = rec.image(image_id)
        if image.camera is not None and distortion_folds(image.camera):
            folded.append((image.name, image.frame_id))
    for _, frame_id in folded:
        rec.deregister_frame(frame_id)
    return sorted(name for name, _ in folded)


# --------------------------------------------------------------------------------------------
# Similarity transforms
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Similarity:
    """``x_dst = scale * rotation @ x_src + translation``.

    Attributes
    ----------
    scale : float
    rotation : ndarray of shape (3, 3)
        Proper rotation (determinant +1).
    translation : ndarray of shape (3,)
    """

    scale: float
    rotation: np.ndarray
    translation: np.ndarray

    @property
    def matrix(self) -> np.ndarray:
        """The 3 x 4 matrix ``[s R | t]``."""
        return np.concatenate([self.scale * self.rotation, self.translation[:, None]], axis=1)

    def apply(self, points: npt.ArrayLike) -> np.ndarray:
        """Transform points of shape (n, 3)."""
        p = np.asarray(points, dtype=np.float64)
        return np.asarray(self.scale * p @ self.rotation.T + self.translation)

    def to_pycolmap(self) -> pycolmap.Sim3d:
        return pycolmap.Sim3d(self.scale, pycolmap.Rotation3d(self.rotation), self.translation)


def similarity_align(src: npt.ArrayLike, dst: npt.ArrayLike) -> Similarity:
    """The similarity that best maps ``src`` onto ``dst`` in least squares (Umeyama).

    Parameters
    ----------
    src, dst : array_like of shape (n, 3)
        Corresponding points, n >= 3, not all collinear.

    Returns
    -------
    Similarity
        ``dst_from_src``, minimising sum_i ||dst_i - (s R src_i + t)||^2 with det R = +1.

    Raises
    ------
    ValueError
        If the shapes differ or are not (n, 3) with n >= 3, if a value is not finite, or if
        ``src`` is degenerate (all points equal or collinear).

    Notes
    -----
    With centred points X (src) and Y (dst) and the SVD X^T Y / n = U D V^T... written here
    as Sigma = Y^T X / n = U D V^T, R = U S V^T with S = diag(1, 1, det(U V^T)),
    s = tr(D S) / var(X), t = mean(Y) - s R mean(X).

    References
    ----------
    S. Umeyama, "Least-squares estimation of transformation parameters between two point
    patterns", IEEE TPAMI 13(4), 1991.
    """
    a = np.asarray(src, dtype=np.float64)
    b = np.asarray(dst, dtype=np.float64)
    if a.ndim != 2 or a.shape[1] != 3 or a.shape != b.shape or len(a) < 3:
        raise ValueError(f"{a.shape=} and {b.shape=} but expected equal shapes (n, 3), n >= 3")
    if not (np.isfinite(a).all() and np.isfinite(b).all()):
        raise ValueError("src or dst holds NaN or Inf")
    mu_a, mu_b = a.mean(0), b.mean(0)
    xa, xb = a - mu_a, b - mu_b
    var_a = float((xa**2).sum() / len(a))
    sigma = xb.T @ xa / len(a)
    u, d, vt = np.linalg.svd(sigma)
    if var_a <= 1e-300 or d[1] <= 1e-12 * max(d[0], 1e-300):
        raise ValueError(
            f"src ({len(a)} points) is degenerate (all equal or collinear): no unique similarity"
        )
    s_diag = np.ones(3)
    if np.linalg.det(u) * np.linalg.det(vt) < 0:
        s_diag[2] = -1.0
    rotation = u @ np.diag(s_diag) @ vt
    scale = float((d * s_diag).sum() / var_a)
    translation = mu_b - scale * rotation @ mu_a
    return Similarity(scale=scale, rotation=rotation, translation=translation)


def _frames(rec: pycolmap.Reconstruction) -> tuple[list[str], np.ndarray, np.ndarray]:
    """Names, centres (n, 3) and world-from-camera rotations (n, 3, 3) of registered images."""
    names, centres, rots = [], [], []
    for image_id in sorted(rec.reg_image_ids()):
        image = rec.image(image_id)
        matrix = np.asarray(image.cam_from_world().matrix(), dtype=np.float64)
        rot = matrix[:, :3]
        names.append(image.name)
        rots.append(rot.T)
        centres.append(-rot.T @ matrix[:, 3])
    return names, np.array(centres).reshape(-1, 3), np.array(rots).reshape(-1, 3, 3)


def upright_similarity(
    cam_centres: npt.ArrayLike, world_from_cams: npt.ArrayLike, points: npt.ArrayLike
) -> Similarity:
    """A similarity that puts a reconstruction upright, centred and at unit scale.

    Parameters
    ----------
    cam_centres : array_like of shape (n, 3)
        Camera centres in the mapper's frame.
    world_from_cams : array_like of shape (n, 3, 3)
        Camera-to-world rotations (the transposes of the ``cam_from_world`` rotations).
    points : array_like of shape (m, 3)
        The 3D points (the object, when the photos were masked).

    Returns
    -------
    Similarity
        ``world_from_sfm``.

    Notes
    -----
    Photos are mostly taken upright, so the mean of the cameras' up directions (minus their
    y axes, COLMAP's y points down) is the world's +Z. +X is the horizontal direction from the
    object towards the mean camera centre (the side most photos see). The origin is the
    per-axis median of the points, and the scale puts the 95th percentile of the points'
    distances from it at 1, matching the unit bounding radius of the synthetic scenes.
    """
    centres = np.asarray(cam_centres, dtype=np.float64).reshape(-1, 3)
    rots = np.asarray(world_from_cams, dtype=np.float64).reshape(-1, 3, 3)
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    if len(centres) == 0 or len(rots) != len(centres):
        raise ValueError(f"{centres.shape=} and {rots.shape=} but expected (n, 3) and (n, 3, 3)")
    up = -rots[:, :, 1].mean(0)
    if np.linalg.norm(up) < 1e-6:
        raise ValueError("the cameras' up directions cancel out: cannot tell which way is up")
    z = up / np.linalg.norm(up)
    centre = np.median(pts, axis=0) if len(pts) else centres.mean(0)
    toward = centres.mean(0) - centre
    toward -= z * (toward @ z)
    if np.linalg.norm(toward) < 1e-9 * (1.0 + np.linalg.norm(centres - centre, axis=1).max()):
        toward = np.eye(3)[int(np.argmin(np.abs(z)))]  # any horizontal direction
        toward -= z * (toward @ z)
    x = toward / np.linalg.norm(toward)
    y = np.cross(z, x)
    rotation = np.stack([x, y, z])  # rows: the new axes in the old frame
    if len(pts) >= 3:
        radius = float(np.quantile(np.linalg.norm(pts - centre, axis=1), 0.95))
    else:
        radius = float(np.median(np.linalg.norm(centres - centre, axis=1))) / 4.0
    scale = 1.0 / max(radius, 1e-12)
    return Similarity(scale=scale, rotation=rotation, translation=-scale * rotation @ centre)


# --------------------------------------------------------------------------------------------
# Pair selection
# --------------------------------------------------------------------------------------------


def retrieval_pairs(
    descriptors: list[np.ndarray],
    n_neighbours: int,
    *,
    n_words: int = 512,
    n_train: int = 40_000,
    seed: int = 0,
) -> list[tuple[int, int]]:
    """Pairs of similar images by a bag of visual words learned from the images themselves.

    Parameters
    ----------
    descriptors : list of ndarray of shape (k_i, d)
        Local descriptors of each image (SIFT: d = 128, uint8 or float).
    n_neighbours : int
        Most similar images paired with each image.
    n_words : int
        Vocabulary size (k-means centres).
    n_train : int
        Descriptors sampled (evenly over the images) to learn the vocabulary.
    seed : int

    Returns
    -------
    list of (int, int)
        Sorted unique pairs (i, j), i < j, of image indices.

    Notes
    -----
    Each descriptor is assigned to its nearest word; an image is the tf-idf weighted,
    L2-normalised histogram of its words, and similarity is the cosine (Sivic & Zisserman
    2003). Every image gets its ``n_neighbours`` best partners, so the pair graph is connected
    unless the images truly share nothing.
    """
    n = len(descriptors)
    if n_neighbours < 1:
        raise ValueError(f"{n_neighbours=} but expected >= 1")
    if n < 2:
        return []
    rng = np.random.default_rng(seed)
    per_image = max(1, n_train // n)
    sample = [
        d[rng.choice(len(d), size=min(per_image, len(d)), replace=False)]
        for d in descriptors
        if len(d)
    ]
    if not sample:
        return []
    train = np.concatenate(sample).astype(np.float32)
    k = int(min(n_words, max(2, len(train) // 8)))
    centres = _kmeans(train, k, rng, iterations=8)
    hist = np.zeros((n, k), dtype=np.float64)
    for i, d in enumerate(descriptors):
        if len(d):
            words = _nearest(d.astype(np.float32), centres)
            hist[i] = np.bincount(words, minlength=k)
    idf = np.log(n / np.maximum((hist > 0).sum(0), 1))
    tfidf = hist / np.maximum(hist.sum(1, keepdims=True), 1) * idf
    tfidf /= np.maximum(np.linalg.norm(tfidf, axis=1, keepdims=True), 1e-12)
    sim = tfidf @ tfidf.T
    np.fill_diagonal(sim, -np.inf)
    m = min(n_neighbours, n - 1)
    best = np.argsort(-sim, axis=1, kind="stable")[:, :m]
    pairs = {(min(i, int(j)), max(i, int(j))) for i in range(n) for j in best[i]}
    return sorted(pairs)


def _nearest(x: np.ndarray, centres: np.ndarray, chunk: int = 8192) -> np.ndarray:
    c2 = (centres**2).sum(1)
    out = np.empty(len(x), dtype=np.int64)
    for start in range(0, len(x), chunk):
        block = x[start : start + chunk]
        out[start : start + chunk] = np.argmin(c2[None, :] - 2.0 * block @ centres.T, axis=1)
    return out


def _kmeans(x: np.ndarray, k: int, rng: np.random.Generator, iterations: int) -> np.ndarray:
    centres = x[rng.choice(len(x), size=k, replace=False)].copy()
    for _ in range(iterations):
        labels = _nearest(x, centres)
        counts = np.bincount(labels, minlength=k)
        sums = np.zeros_like(centres)
        np.add.at(sums, labels, x)
        empty = counts == 0
        centres[~empty] = sums[~empty] / counts[~empty, None]
        if empty.any():
            centres[empty] = x[rng.choice(len(x), size=int(empty.sum()), replace=False)]
    return centres


# --------------------------------------------------------------------------------------------
# The stage
# --------------------------------------------------------------------------------------------


def _exif_orientation(path: Path) -> tuple[int, tuple[int, int]]:
    """EXIF orientation (1 when absent) and the (H, W) of the photo once oriented."""
    try:
        with Image.open(path) as im:
            orientation = int(im.getexif().get(0x0112, 1))
            w, h = im.size
    except Exception:  # not a format Pillow reads (EXR, HDR): decode it
        shape = read_photo(path).shape
        return 1, shape
    if orientation in (5, 6, 7, 8):
        w, h = h, w
    return orientation, (h, w)


def _prepare_images(
    image_dir: Path, names: list[str], mask_dir: Path | None, work: Path
) -> tuple[Path, Path | None, int]:
    """Folders COLMAP reads: images (links or display-encoded, oriented copies) and masks.

    Returns the image folder, the mask folder (or None) and the number of photos converted.
    """
    images = work / "images"
    masks = work / "masks" if mask_dir is not None else None
    for folder in (images, masks):
        if folder is not None:
            shutil.rmtree(folder, ignore_errors=True)
            folder.mkdir(parents=True)
    converted = 0
    for name in names:
        src = image_dir / name
        dst = images / name
        dst.parent.mkdir(parents=True, exist_ok=True)
        orientation, shape = _exif_orientation(src)
        if src.suffix.lower() in _DIRECT_SUFFIXES and orientation == 1:
            os.symlink(src.resolve(), dst)
        else:
            photo = read_photo(src)
            pixels = photo.pixels
            if photo.is_float:
                finite = np.nan_to_num(pixels, nan=0.0, posinf=0.0, neginf=0.0)
                level = float(np.quantile(finite.max(axis=2), 0.99))
                pixels = linear_to_srgb(np.clip(finite / max(level, 1e-12), 0.0, 1.0))
            if src.suffix.lower() == ".exr":
                write_exr(dst, np.ascontiguousarray(pixels, dtype=np.float32))
            else:
                code = np.round(np.clip(pixels, 0, 1) * 255).astype(np.uint8)
                if not cv2.imwrite(str(dst), cv2.cvtColor(code, cv2.COLOR_RGB2BGR)):
                    raise SfmError(f"{dst}: cannot write the oriented copy of {src}")
            converted += 1
        if mask_dir is not None and masks is not None:
            mask_file = find_mask(mask_dir, src)
            if mask_file is None:
                raise SfmError(f"{src}: no mask named {src.stem}.* in {mask_dir}")
            try:
                mask = read_mask(mask_file, shape)
            except ImageError as err:
                raise SfmError(str(err)) from err
            if not mask.any():
                log.warning("%s: the mask is empty; the photo will get no features", mask_file)
            # COLMAP's convention: <image name>.png, zero where no feature may be detected.
            write_mask(masks / f"{name}.png", mask)
    return images, masks, converted


class _Clock:
    """Wall and process CPU time per named sub-step."""

    def __init__(self) -> None:
        self.wall: dict[str, float] = {}
        self.cpu: dict[str, float] = {}
        self._t = (time.perf_counter(), time.process_time())

    def start(self) -> None:
        self._t = (time.perf_counter(), time.process_time())

    def stop(self, name: str) -> None:
        self.wall[name] = time.perf_counter() - self._t[0]
        self.cpu[name] = time.process_time() - self._t[1]


def _seed_all(seed: int) -> None:
    pycolmap.set_random_seed(seed)


def _verification_options(options: SfmOptions) -> pycolmap.TwoViewGeometryOptions:
    verify = pycolmap.TwoViewGeometryOptions()
    verify.min_num_inliers = options.min_num_inliers
    verify.ransac.random_seed = options.seed
    verify.ransac.num_threads = 1
    return verify


def _match(
    database: Path, names: list[str], work: Path, matcher: Matcher, options: SfmOptions
) -> int:
    """Match the image pairs the matcher selects; returns the number of pairs."""
    matching = pycolmap.FeatureMatchingOptions()
    matching.num_threads = options.num_threads
    matching.use_gpu = False
    verify = _verification_options(options)
    n = len(names)
    if matcher == Matcher.EXHAUSTIVE:
        pycolmap.match_exhaustive(
            database,
            matching_options=matching,
            pairing_options=pycolmap.ExhaustivePairingOptions(),
            verification_options=verify,
            device=pycolmap.Device.cpu,
        )
        return n * (n - 1) // 2
    if matcher == Matcher.SEQUENTIAL:
        pairing = pycolmap.SequentialPairingOptions()
        pairing.overlap = options.sequential_overlap
        pairing.quadratic_overlap = False
        pairing.num_threads = options.num_threads
        pycolmap.match_sequential(
            database,
            matching_options=matching,
            pairing_options=pairing,
            verification_options=verify,
            device=pycolmap.Device.cpu,
        )
        return sum(min(options.sequential_overlap, n - 1 - i) for i in range(n))
    # retrieval: pairs from a bag of words over the collection's own descriptors
    db = pycolmap.Database.open(database)
    try:
        by_name = {image.name: image.image_id for image in db.read_all_images()}
        descriptors = [np.asarray(db.read_descriptors(by_name[name]).data) for name in names]
    finally:
        db.close()
    pairs = retrieval_pairs(descriptors, options.retrieval_neighbours, seed=options.seed)
    pair_file = work / "pairs.txt"
    pair_file.write_text("".join(f"{names[i]} {names[j]}\n" for i, j in pairs))
    imported = pycolmap.ImportedPairingOptions()
    imported.match_list_path = pair_file
    pycolmap.match_image_pairs(
        database,
        matching_options=matching,
        pairing_options=imported,
        verification_options=verify,
        device=pycolmap.Device.cpu,
    )
    return len(pairs)


def _advice(n_photos: int, options: SfmOptions) -> str:
    tips = [
        "photos that overlap more (each part of the object seen in >= 3 photos)",
        f"a larger max_image_size (now {options.max_image_size})",
        f"more features (max_num_features now {options.max_num_features})",
    ]
    if options.resolved_matcher(n_photos) != Matcher.EXHAUSTIVE:
        tips.append("matcher: exhaustive")
    tips.append("masks that do not hide the object's texture")
    return "try " + "; ".join(tips)


def _replace_dir(tmp: Path, target: Path) -> None:
    """Move the finished folder ``tmp`` to ``target``, replacing what was there."""
    old = None
    if target.exists():
        old = target.parent / f".{target.name}.old-{os.getpid()}-{time.time_ns()}"
        os.replace(target, old)
    os.replace(tmp, target)
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)


def _undistort_masks(
    distorted: pycolmap.Reconstruction,
    undistorted: pycolmap.Reconstruction,
    mask_dir: Path,
    out: Path,
) -> None:
    """Resample the COLMAP masks (``<name>.png``) into the undistorted cameras (nearest)."""
    out.mkdir(parents=True, exist_ok=True)
    by_name = {im.name: im for im in distorted.images.values()}
    for image in undistorted.images.values():
        src_image = by_name[image.name]
        cam_u, cam_d = image.camera, src_image.camera
        mask_file = mask_dir / f"{image.name}.png"
        code = cv2.imread(str(mask_file), cv2.IMREAD_GRAYSCALE)
        if code is None:
            raise SfmError(f"{mask_file}: cannot read the converted mask")
        mask = np.asarray(code > 0)
        w, h = int(cam_u.width), int(cam_u.height)
        cols, rows = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
        uv = np.stack([cols.ravel(), rows.ravel()], axis=1)
        xy = cam_u.cam_from_img(uv)
        xyz = np.concatenate([xy, np.ones((len(xy), 1))], axis=1)
        src = cam_d.img_from_cam(xyz, check_cheirality=False)
        ci, ri = np.floor(src[:, 0]).astype(np.int64), np.floor(src[:, 1]).astype(np.int64)
        inside = (ci >= 0) & (ri >= 0) & (ci < mask.shape[1]) & (ri < mask.shape[0])
        values = np.zeros(len(uv), dtype=bool)
        values[inside] = mask[ri[inside], ci[inside]]
        write_mask(out / f"{Path(image.name).stem}.png", values.reshape(h, w))


def run_sfm(
    image_dir: str | Path,
    image_names: list[str] | None,
    mask_dir: str | Path | None,
    work_dir: str | Path,
    out_dir: str | Path,
    options: SfmOptions | None = None,
) -> SfmReport:
    """Photos to an upright, undistorted COLMAP model.

    Parameters
    ----------
    image_dir : path
        Folder of the photos.
    image_names : list of str, optional
        File names (relative to ``image_dir``) of the photos to use; None: every file of a
        photo suffix in ``image_dir``, sorted.
    mask_dir : path, optional
        One mask per photo named ``<photo stem>.<image suffix>``, nonzero on the object.
        Features are detected only inside the masks. The masks are converted into
        ``work_dir`` (COLMAP wants ``<image name>.png``); the inputs are never modified.
    work_dir : path
        Scratch folder (database, converted masks and images, raw models); reused and
        overwritten by a rerun.
    out_dir : path
        Written atomically (built beside it, then renamed). Holds ``sparse/`` (the upright
        model as COLMAP text plus ``points3D.ply``, original camera models, the photos'
        names), ``undistorted/`` (COLMAP's undistorter workspace: ``images/``, ``sparse/``
        with PINHOLE cameras, ``stereo/``, and ``masks/<stem>.png`` when masks were given)
        and ``report.json``.
    options : SfmOptions, optional

    Returns
    -------
    SfmReport

    Raises
    ------
    SfmError
        If fewer than 3 photos are given, a photo or mask is missing or unreadable, or fewer
        than ``options.min_registered`` photos register; the message gives the counts and
        what to try.
    """
    opts = options if options is not None else SfmOptions()
    image_root = Path(image_dir)
    if not image_root.is_dir():
        raise SfmError(f"{image_root}: image folder does not exist")
    if image_names is None:
        from relight.scene import PHOTO_SUFFIXES

        names = sorted(
            p.name
            for p in image_root.iterdir()
            if p.is_file() and p.suffix.lower() in PHOTO_SUFFIXES and not p.name.startswith(".")
        )
    else:
        names = [str(n) for n in image_names]
    if len(set(names)) != len(names):
        raise SfmError(
            f"image_names has duplicates: {sorted(n for n in names if names.count(n) > 1)}"
        )
    missing = [n for n in names if not (image_root / n).is_file()]
    if missing:
        raise SfmError(f"{len(missing)} photos not found in {image_root}: {missing[:5]}")
    if len(names) < 3:
        raise SfmError(
            f"{len(names)} photos given in {image_root} but structure from motion needs at "
            "least 3 (and works well from about 10 overlapping photos)"
        )
    masks_root = Path(mask_dir) if mask_dir is not None else None
    if masks_root is not None and not masks_root.is_dir():
        raise SfmError(f"{masks_root}: mask folder does not exist")
    work = Path(work_dir)
    work.mkdir(parents=True, exist_ok=True)
    out = Path(out_dir)
    clock = _Clock()
    seconds = clock.wall
    _seed_all(opts.seed)

    clock.start()
    colmap_images, colmap_masks, converted = _prepare_images(image_root, names, masks_root, work)
    clock.stop("prepare")
    log.info(
        "prepared %d photos (%d converted) in %.1f s", len(names), converted, seconds["prepare"]
    )

    database = work / "database.db"
    database.unlink(missing_ok=True)
    clock.start()
    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = opts.camera_model
    reader.default_focal_length_factor = float(opts.default_focal_length_factor)
    if colmap_masks is not None:
        reader.mask_path = colmap_masks
    extraction = pycolmap.FeatureExtractionOptions()
    extraction.max_image_size = opts.max_image_size
    extraction.num_threads = opts.num_threads
    extraction.use_gpu = False
    extraction.sift.max_num_features = opts.max_num_features
    pycolmap.extract_features(
        database,
        colmap_images,
        image_names=names,
        camera_mode=_COLMAP_CAMERA_MODE[CameraMode(opts.camera_mode)],
        reader_options=reader,
        extraction_options=extraction,
        device=pycolmap.Device.cpu,
    )
    clock.stop("extract")

    matcher = opts.resolved_matcher(len(names))
    clock.start()
    n_pairs = _match(database, names, work, matcher, opts)
    clock.stop("match")
    db = pycolmap.Database.open(database)
    try:
        _, inliers = db.read_two_view_geometry_num_inliers()
        n_verified = int(sum(n >= opts.min_num_inliers for n in inliers))
        n_keypoints = int(db.num_keypoints())
    finally:
        db.close()
    log.info(
        "%s matching: %d pairs, %d verified, %d keypoints (%.1f s)",
        matcher.value,
        n_pairs,
        n_verified,
        n_keypoints,
        seconds["match"],
    )

    clock.start()
    mapping = pycolmap.IncrementalPipelineOptions()
    mapping.num_threads = opts.num_threads
    mapping.min_model_size = opts.min_registered
    mapping.random_seed = opts.seed
    mapping.mapper.random_seed = opts.seed
    mapping.triangulation.random_seed = opts.seed
    mapping.mapper.abs_pose_min_num_inliers = opts.abs_pose_min_num_inliers
    mapping.triangulation.ignore_two_view_tracks = not opts.triangulate_two_view_tracks
    raw = work / "sparse"
    shutil.rmtree(raw, ignore_errors=True)
    raw.mkdir(parents=True)
    models = pycolmap.incremental_mapping(database, colmap_images, raw, options=mapping)
    clock.stop("map")
    best = max(models.values(), key=lambda r: r.num_reg_images(), default=None)
    folded = [] if best is None else _drop_folded(best)
    if folded:
        log.warning(
            "sfm: %d registered photo(s) left out: their fitted distortion folds over inside "
            "the frame, so some pixels have no ray and the camera is likely wrong: %s",
            len(folded),
            ", ".join(folded),
        )
    n_reg = 0 if best is None else int(best.num_reg_images())
    if best is None or n_reg < opts.min_registered:
        raise SfmError(
            f"structure from motion registered {n_reg} of {len(names)} photos in its largest "
            f"model ({len(models)} models, {n_verified} of {n_pairs} pairs verified, "
            f"{n_keypoints} keypoints"
            + (f", {len(folded)} left out for a folding distortion" if folded else "")
            + f") but at least {opts.min_registered} are needed; "
            + _advice(len(names), opts)
        )

    clock.start()
    reg_names, centres, rots = _frames(best)
    points = np.array([p.xyz for p in best.points3D.values()], dtype=np.float64).reshape(-1, 3)
    world_from_sfm = (
        upright_similarity(centres, rots, points)
        if opts.upright
        else Similarity(1.0, np.eye(3), np.zeros(3))
    )
    best.transform(world_from_sfm.to_pycolmap())
    clock.stop("align")

    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.tmp-", dir=out.parent))
    try:
        sparse = tmp / "sparse"
        sparse.mkdir()
        best.write_text(sparse)
        best.export_PLY(sparse / "points3D.ply")
        clock.start()
        if opts.undistort:
            undistorted = tmp / "undistorted"
            pycolmap.undistort_images(
                undistorted,
                sparse,
                colmap_images,
                output_type="COLMAP",
                copy_policy=pycolmap.FileCopyType.copy,
                num_threads=opts.num_threads,
            )
            if colmap_masks is not None:
                _undistort_masks(
                    best,
                    pycolmap.Reconstruction(undistorted / "sparse"),
                    colmap_masks,
                    undistorted / "masks",
                )
        clock.stop("undistort")
        report = SfmReport(
            n_photos=len(names),
            registered=sorted(reg_names),
            unregistered=sorted(set(names) - set(reg_names)),
            n_models=len(models),
            n_points=int(best.num_points3D()),
            mean_reprojection_error=float(best.compute_mean_reprojection_error()),
            mean_track_length=float(best.compute_mean_track_length()),
            matcher=matcher.value,
            n_pairs=int(n_pairs),
            n_verified_pairs=n_verified,
            world_from_sfm=world_from_sfm.matrix.tolist(),
            folded=folded,
            seconds={k: round(v, 3) for k, v in seconds.items()},
            cpu_seconds={k: round(v, 3) for k, v in clock.cpu.items()},
            options={
                k: (str(v) if isinstance(v, enum.Enum) else v) for k, v in asdict(opts).items()
            },
        )
        report.write(tmp / "report.json")
        _replace_dir(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    log.info(
        "sfm: %d/%d registered, %d points, %.2f px, %s",
        report.n_registered,
        report.n_photos,
        report.n_points,
        report.mean_reprojection_error,
        {k: round(v, 1) for k, v in seconds.items()},
    )
    if not math.isfinite(report.mean_reprojection_error):
        log.warning("sfm: the model has no 3D points with a reprojection error")
    return report
