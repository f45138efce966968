"""A corpus of bad inputs, generated on demand into a folder (seeded, never stored in the repo).

Each photo case is a function ``(path_without_suffix, rng) -> Path`` that writes one file and
returns its path; :data:`PHOTO_CASES` maps a case name to it. :func:`given_scene` writes a small
scene folder with given geometry (photos, masks, a COLMAP model, a mesh and the scene file) that
the workflow's front stages run on in seconds; the workflow tests break one part of it.
"""

from __future__ import annotations

import io
import struct
import zlib
from collections.abc import Callable
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import OpenEXR
import yaml
from PIL import Image

from relight.cameras import pinhole_view, write_colmap_text

SIZE = 32
"""Side of the generated photos, in pixels."""


def smooth_rgb(rng: np.random.Generator, h: int = SIZE, w: int = SIZE) -> np.ndarray:
    """A smooth random uint8 RGB image (compresses like a photo, unlike white noise)."""
    noise = rng.random((h // 4 + 2, w // 4 + 2, 3)).astype(np.float32)
    up = cv2.resize(noise, (w, h), interpolation=cv2.INTER_CUBIC)
    return np.clip(np.rint(up * 255), 0, 255).astype(np.uint8)


def jpeg_bytes(rgb: np.ndarray, *, mode: str = "RGB", quality: int = 90) -> bytes:
    buf = io.BytesIO()
    Image.fromarray(rgb).convert(mode).save(buf, format="JPEG", quality=quality)
    return buf.getvalue()


def png_bytes(arr: np.ndarray) -> bytes:
    """PNG of an (H, W) gray or (H, W, 3) RGB uint8/uint16 array (OpenCV writes 16-bit)."""
    bgr = arr[..., ::-1] if arr.ndim == 3 else arr
    ok, buf = cv2.imencode(".png", np.ascontiguousarray(bgr))
    assert ok
    return buf.tobytes()


def _png_chunk(kind: bytes, data: bytes) -> bytes:
    crc = zlib.crc32(kind + data) & 0xFFFFFFFF
    return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", crc)


def _scan_start(jpeg: bytes) -> int:
    """Offset of the first entropy-coded byte (just after the SOS segment)."""
    sos = jpeg.index(b"\xff\xda")
    (length,) = struct.unpack(">H", jpeg[sos + 2 : sos + 4])
    return sos + 2 + length


# ---- photo cases ---------------------------------------------------------------------------


def corrupt_jpeg(stem: Path, rng: np.random.Generator) -> Path:
    """A JPEG whose scan data holds a stray RST marker: libjpeg warns and invents pixels."""
    data = bytearray(jpeg_bytes(smooth_rgb(rng, 64, 64)))
    start = _scan_start(bytes(data))
    mid = (start + len(data) - 2) // 2
    data[mid : mid + 2] = b"\xff\xd5"
    path = stem.with_suffix(".jpg")
    path.write_bytes(bytes(data))
    return path


def corrupt_jpeg_header(stem: Path, rng: np.random.Generator) -> Path:
    """A JPEG signature followed by random bytes."""
    path = stem.with_suffix(".jpg")
    path.write_bytes(b"\xff\xd8\xff" + rng.bytes(2000))
    return path


def truncated_jpeg(stem: Path, rng: np.random.Generator) -> Path:
    data = jpeg_bytes(smooth_rgb(rng, 64, 64))
    path = stem.with_suffix(".jpg")
    path.write_bytes(data[: len(data) * 2 // 3])
    return path


def truncated_png(stem: Path, rng: np.random.Generator) -> Path:
    data = png_bytes(smooth_rgb(rng, 64, 64))
    path = stem.with_suffix(".png")
    path.write_bytes(data[: len(data) * 2 // 3])
    return path


def zero_byte(stem: Path, rng: np.random.Generator) -> Path:
    path = stem.with_suffix(".jpg")
    path.write_bytes(b"")
    return path


def huge_png(stem: Path, rng: np.random.Generator) -> Path:
    """A PNG whose header claims 100000 x 100000 pixels (a decompression bomb)."""
    ihdr = struct.pack(">IIBBBBB", 100_000, 100_000, 8, 2, 0, 0, 0)
    idat = zlib.compress(b"\0" * 4096)
    data = b"\x89PNG\r\n\x1a\n" + _png_chunk(b"IHDR", ihdr) + _png_chunk(b"IDAT", idat)
    path = stem.with_suffix(".png")
    path.write_bytes(data + _png_chunk(b"IEND", b""))
    return path


def tiny_png(stem: Path, rng: np.random.Generator) -> Path:
    path = stem.with_suffix(".png")
    path.write_bytes(png_bytes(smooth_rgb(rng, 4, 4)))
    return path


def cmyk_jpeg(stem: Path, rng: np.random.Generator) -> Path:
    path = stem.with_suffix(".jpg")
    path.write_bytes(jpeg_bytes(smooth_rgb(rng), mode="CMYK", quality=95))
    return path


def png16(stem: Path, rng: np.random.Generator) -> Path:
    path = stem.with_suffix(".png")
    path.write_bytes(png_bytes(rng.integers(0, 65536, size=(SIZE, SIZE, 3), dtype=np.uint16)))
    return path


def gray_png(stem: Path, rng: np.random.Generator) -> Path:
    path = stem.with_suffix(".png")
    path.write_bytes(png_bytes(smooth_rgb(rng)[..., 0]))
    return path


def nan_exr(stem: Path, rng: np.random.Generator) -> Path:
    """A linear EXR with a NaN, a +Inf, a -Inf and a negative pixel among finite ones."""
    rgb = rng.random((SIZE, SIZE, 3)).astype(np.float32)
    rgb[1, 2, 0] = np.nan
    rgb[3, 4, 1] = np.inf
    rgb[5, 6, 2] = -np.inf
    rgb[7, 8, :] = -0.5
    planes = {c: np.ascontiguousarray(rgb[..., i]) for i, c in enumerate("RGB")}
    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    path = stem.with_suffix(".exr")
    OpenEXR.File(header, planes).write(str(path))
    return path


PhotoCase = Callable[[Path, np.random.Generator], Path]

#: Photos that must be refused with an error naming the file.
REFUSED: dict[str, PhotoCase] = {
    "corrupt_jpeg": corrupt_jpeg,
    "corrupt_jpeg_header": corrupt_jpeg_header,
    "truncated_jpeg": truncated_jpeg,
    "truncated_png": truncated_png,
    "zero_byte": zero_byte,
    "huge_png": huge_png,
    "tiny_png": tiny_png,
}
#: Photos that are unusual but accepted.
ACCEPTED: dict[str, PhotoCase] = {
    "cmyk_jpeg": cmyk_jpeg,
    "png16": png16,
    "gray_png": gray_png,
    "nan_exr": nan_exr,
}
PHOTO_CASES: dict[str, PhotoCase] = {**REFUSED, **ACCEPTED}


def write_case(name: str, folder: Path, *, seed: int = 0, stem: str | None = None) -> Path:
    """Write photo case ``name`` into ``folder`` as ``<stem or name>.<ext>``."""
    folder.mkdir(parents=True, exist_ok=True)
    return PHOTO_CASES[name](folder / (stem or name), np.random.default_rng(seed))


# ---- a scene folder with given geometry ----------------------------------------------------


def icosphere(subdivisions: int = 2) -> tuple[np.ndarray, np.ndarray]:
    """Vertices (n, 3) and faces (m, 3) of a unit icosphere, counter-clockwise from outside."""
    import trimesh

    sphere = trimesh.creation.icosphere(subdivisions=subdivisions)
    return np.asarray(sphere.vertices), np.asarray(sphere.faces)


def write_ply(path: Path, vertices: np.ndarray, faces: np.ndarray) -> Path:
    """An ASCII PLY (written by hand, so that degenerate faces go in as they are)."""
    lines = [
        "ply",
        "format ascii 1.0",
        f"element vertex {len(vertices)}",
        "property float x",
        "property float y",
        "property float z",
        f"element face {len(faces)}",
        "property list uchar int vertex_indices",
        "end_header",
    ]
    lines += [" ".join(repr(float(x)) for x in v) for v in vertices]
    lines += ["3 " + " ".join(str(int(i)) for i in f) for f in faces]
    path.write_text("\n".join(lines) + "\n")
    return path


def _look_at(centre: np.ndarray) -> np.ndarray:
    """cam_from_world (3, 4) of a camera at ``centre`` looking at the origin, +z up."""
    forward = -centre / np.linalg.norm(centre)
    right = np.cross(forward, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    rot = np.stack([right, down, forward])
    return np.column_stack([rot, -rot @ centre])


#: Workflow settings that make the given scene's whole run take seconds per stage.
FAST_CONFIG: dict[str, dict[str, Any]] = {
    "visibility": {"resolution": 8},
    "transport": {"keep": 32},
    "inverse": {"max_iterations": 2, "irls_iterations": 1, "material_iterations": 1},
    "relight": {"envmap_height": 16},
}


def write_fast_config(path: Path) -> Path:
    path.write_text(yaml.safe_dump(FAST_CONFIG))
    return path


def given_scene(
    root: Path,
    *,
    n_photos: int = 3,
    seed: int = 0,
    masks: bool = True,
    extra: tuple[str, ...] = (),
    scene: dict[str, Any] | None = None,
    name: str = "given",
) -> Path:
    """Write a scene folder with given geometry under ``root``; return the scene file.

    ``root/photos/view_<k>.png`` (SIZE x SIZE, smooth noise), ``root/masks/`` (one disc per
    photo), ``root/sparse/`` (cameras on a circle looking at the origin), ``root/mesh.ply`` (a
    unit icosphere) and ``root/<name>.yaml``, whose keys ``scene`` updates. ``extra`` names
    photo cases (:data:`PHOTO_CASES`) written beside the good photos, each with a camera (and
    a mask when ``masks``), so that only their content is wrong.
    """
    rng = np.random.default_rng(seed)
    photos, mask_dir = root / "photos", root / "masks"
    photos.mkdir(parents=True, exist_ok=True)
    yy, xx = np.mgrid[:SIZE, :SIZE]
    disc = (yy - SIZE / 2 + 0.5) ** 2 + (xx - SIZE / 2 + 0.5) ** 2 <= (0.4 * SIZE) ** 2
    views = []
    for k in range(n_photos):
        stem = f"view_{k:03d}"
        (photos / f"{stem}.png").write_bytes(png_bytes(smooth_rgb(rng)))
        if masks:
            mask_dir.mkdir(exist_ok=True)
            (mask_dir / f"{stem}.png").write_bytes(png_bytes(disc.astype(np.uint8) * 255))
        angle = 2 * np.pi * k / max(n_photos, 1)
        centre = 4.0 * np.array([np.cos(angle), np.sin(angle), 0.3])
        views.append(
            pinhole_view(
                f"{stem}.png",
                width=SIZE,
                height=SIZE,
                focal=1.2 * SIZE,
                cam_from_world=_look_at(centre),
            )
        )
    for k, case in enumerate(extra, start=n_photos):
        path = write_case(case, photos, seed=seed + k)
        if masks:
            (mask_dir / f"{case}.png").write_bytes(png_bytes(disc.astype(np.uint8) * 255))
        views.append(
            pinhole_view(
                path.name,
                width=SIZE,
                height=SIZE,
                focal=1.2 * SIZE,
                cam_from_world=views[0].cam_from_world,
            )
        )
    write_colmap_text(root / "sparse", views)
    write_ply(root / "mesh.ply", *icosphere())
    data: dict[str, Any] = {
        "photos": "photos",
        "encoding": "srgb",
        "geometry": {"source": "given", "mesh": "mesh.ply", "cameras": "sparse"},
    }
    if masks:
        data["masks"] = "masks"
    data.update(scene or {})
    path = root / f"{name}.yaml"
    path.write_text(yaml.safe_dump(data))
    return path
