"""Triangle meshes: loading, validation, vertex normals and areas, PLY output.

Vertex order is sacred here: per-vertex results (samples, visibility, reflectance, ground truth)
are indexed by vertex, so nothing in this module merges, reorders or removes vertices. Faces that
are degenerate are dropped (and counted); vertices that no valid face uses are flagged invalid.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import scipy.sparse as sp

from relight.imageio import atomic_path

if TYPE_CHECKING:
    import trimesh

__all__ = [
    "Mesh",
    "MeshError",
    "load_mesh",
    "save_mesh_ply",
    "vertex_adjacency",
    "vertex_areas",
    "vertex_normals",
]

log = logging.getLogger(__name__)


class MeshError(ValueError):
    """A mesh file that cannot be used; the message names the file."""


@dataclass
class Mesh:
    """An indexed triangle mesh with per-vertex normals.

    Attributes
    ----------
    vertices : ndarray of shape (n, 3), float64
    faces : ndarray of shape (m, 3), int64
    normals : ndarray of shape (n, 3), float64
        Unit outward normals (zero where ``valid`` is False).
    valid : ndarray of shape (n,), bool
        Vertices with a usable normal, i.e. used by at least one non-degenerate face.
    attributes : dict of str to ndarray of shape (n, ...)
        Extra per-vertex data carried along (e.g. ground-truth albedo).
    """

    vertices: np.ndarray
    faces: np.ndarray
    normals: np.ndarray
    valid: np.ndarray
    attributes: dict[str, np.ndarray] = field(default_factory=dict)

    @property
    def n_vertices(self) -> int:
        return len(self.vertices)

    @property
    def diagonal(self) -> float:
        """Length of the bounding-box diagonal."""
        return float(np.linalg.norm(self.vertices.max(0) - self.vertices.min(0)))


def _face_cross(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    v0, v1, v2 = (vertices[faces[:, k]] for k in range(3))
    return np.cross(v1 - v0, v2 - v0)


def vertex_adjacency(faces: np.ndarray, n_vertices: int) -> sp.csr_matrix:
    """Symmetric vertex adjacency from the triangles' edges.

    Parameters
    ----------
    faces : ndarray of shape (F, 3), int
    n_vertices : int

    Returns
    -------
    scipy.sparse.csr_matrix of shape (n_vertices, n_vertices), float64
        1 where two vertices share an edge (once, however many faces share it), else 0.

    Raises
    ------
    ValueError
        If ``faces`` is not (F, 3).
    """
    f = np.asarray(faces, dtype=np.int64)
    if f.ndim != 2 or f.shape[1] != 3:
        raise ValueError(f"faces.shape={f.shape} but expected (F, 3)")
    rows = np.concatenate([f[:, 0], f[:, 1], f[:, 2], f[:, 1], f[:, 2], f[:, 0]])
    cols = np.concatenate([f[:, 1], f[:, 2], f[:, 0], f[:, 0], f[:, 1], f[:, 2]])
    adjacency = sp.csr_matrix((np.ones(len(rows)), (rows, cols)), shape=(n_vertices, n_vertices))
    adjacency.data[:] = 1.0  # an edge shared by two faces counts once
    return adjacency


def vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Area-weighted vertex normals.

    Parameters
    ----------
    vertices : ndarray of shape (n, 3)
    faces : ndarray of shape (m, 3), int
        Counter-clockwise faces seen from outside.

    Returns
    -------
    normals : ndarray of shape (n, 3), float64
        Unit normals; zero where invalid.
    valid : ndarray of shape (n,), bool
        False for vertices on no face of non-zero area.
    """
    vertices = np.asarray(vertices, dtype=np.float64)
    faces = np.asarray(faces)
    if vertices.ndim != 2 or vertices.shape[1] != 3:
        raise ValueError(f"{vertices.shape=} but expected (n, 3)")
    if faces.ndim != 2 or faces.shape[1] != 3:
        raise ValueError(f"{faces.shape=} but expected (m, 3)")
    cross = _face_cross(vertices, faces)  # length = 2 x area: area weighting for free
    acc = np.zeros_like(vertices)
    for k in range(3):
        np.add.at(acc, faces[:, k], cross)
    norm = np.linalg.norm(acc, axis=1)
    scale = np.maximum(norm, 1e-300)
    valid = norm > 1e-12 * max(1.0, float(np.abs(vertices).max(initial=0.0))) ** 2
    normals = np.where(valid[:, None], acc / scale[:, None], 0.0)
    return normals, valid


def vertex_areas(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """One third of the area of the faces around each vertex, shape (n,)."""
    area = 0.5 * np.linalg.norm(_face_cross(np.asarray(vertices, np.float64), faces), axis=1)
    out = np.zeros(len(vertices))
    for k in range(3):
        np.add.at(out, faces[:, k], area / 3.0)
    return out


def _clean_faces(vertices: np.ndarray, faces: np.ndarray, source: str) -> np.ndarray:
    if faces.ndim != 2 or faces.shape[1] != 3:
        raise MeshError(f"{source}: faces have shape {faces.shape} but expected (m, 3) triangles")
    if len(faces) == 0:
        raise MeshError(f"{source}: the mesh has no faces; expected a triangle mesh")
    if faces.min() < 0 or faces.max() >= len(vertices):
        raise MeshError(
            f"{source}: face indices span [{faces.min()}, {faces.max()}] "
            f"but the mesh has {len(vertices)} vertices"
        )
    repeated = (faces[:, 0] == faces[:, 1]) | (faces[:, 1] == faces[:, 2])
    repeated |= faces[:, 0] == faces[:, 2]
    area2 = np.linalg.norm(_face_cross(vertices, faces), axis=1)
    tiny = area2 <= 1e-14 * max(float(np.ptp(vertices, axis=0).max()), 1e-300) ** 2
    degenerate = repeated | tiny
    if degenerate.all():
        raise MeshError(f"{source}: all {len(faces)} faces are degenerate (zero area)")
    if degenerate.any():
        log.warning(
            "%s: dropped %d degenerate faces (repeated vertex or zero area) of %d",
            source,
            degenerate.sum(),
            len(faces),
        )
    return faces[~degenerate]


def make_mesh(
    vertices: np.ndarray,
    faces: np.ndarray,
    normals: np.ndarray | None = None,
    *,
    source: str = "mesh",
    attributes: dict[str, np.ndarray] | None = None,
) -> Mesh:
    """Validate arrays and build a :class:`Mesh`, computing normals unless given."""
    vertices = np.asarray(vertices, dtype=np.float64)
    if vertices.ndim != 2 or vertices.shape[1] != 3 or len(vertices) < 3:
        raise MeshError(f"{source}: vertices have shape {vertices.shape} but expected (n >= 3, 3)")
    if not np.isfinite(vertices).all():
        raise MeshError(
            f"{source}: {int((~np.isfinite(vertices)).any(1).sum())} vertices "
            "have NaN or infinite coordinates"
        )
    faces = _clean_faces(vertices, np.asarray(faces, dtype=np.int64), source)
    computed, valid = vertex_normals(vertices, faces)
    if normals is not None:
        normals = np.asarray(normals, dtype=np.float64)
        if normals.shape != vertices.shape:
            raise MeshError(
                f"{source}: normals have shape {normals.shape}, vertices {vertices.shape}"
            )
        length = np.linalg.norm(normals, axis=1)
        good = np.isfinite(length) & (length > 1e-6)
        normals = np.where(good[:, None], normals / np.where(good, length, 1)[:, None], computed)
        normals = np.where(valid[:, None], normals, 0.0)
    else:
        normals = computed
    used = np.zeros(len(vertices), dtype=bool)
    used[faces.ravel()] = True
    if (~used).any():
        log.warning("%s: %d vertices are on no face and will get no result", source, (~used).sum())
    return Mesh(vertices, faces, normals, valid & used, dict(attributes or {}))


def _read_obj(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """Positions (``v``) in file order and faces (``f``, fan-triangulated) of an OBJ file.

    trimesh's OBJ loader splits vertices at texture seams and drops unused ones even with
    ``process=False``, which would break per-vertex correspondence; this reader keeps the
    file's vertex list as it is. Texture coordinates, normals and groups are ignored.
    """
    vertices: list[list[float]] = []
    faces: list[list[int]] = []
    with open(path, encoding="utf-8", errors="replace") as fh:
        for lineno, line in enumerate(fh, start=1):
            parts = line.split()
            if not parts:
                continue
            try:
                if parts[0] == "v":
                    vertices.append([float(x) for x in parts[1:4]])
                    if len(vertices[-1]) != 3:
                        raise ValueError("a vertex needs x, y and z")
                elif parts[0] == "f":
                    idx = [int(p.split("/")[0]) for p in parts[1:]]
                    if len(idx) < 3:
                        raise ValueError("a face needs at least 3 vertices")
                    idx = [i - 1 if i > 0 else len(vertices) + i for i in idx]
                    faces.extend([idx[0], idx[k], idx[k + 1]] for k in range(1, len(idx) - 1))
            except ValueError as err:
                raise MeshError(f"{path}: line {lineno}: {err}: {line.strip()!r}") from err
    if not vertices:
        raise MeshError(f"{path}: no vertices (v lines) found")
    return np.array(vertices, dtype=np.float64), np.array(faces, dtype=np.int64).reshape(-1, 3)


# Scalar property types of the PLY format (both spellings) as little-endian NumPy types.
_PLY_SCALARS = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1",
    "short": "<i2", "int16": "<i2", "ushort": "<u2", "uint16": "<u2",
    "int": "<i4", "int32": "<i4", "uint": "<u4", "uint32": "<u4",
    "float": "<f4", "float32": "<f4", "double": "<f8", "float64": "<f8",
}  # fmt: skip
_PLY_HEADER_LIMIT = 1 << 16


def _read_binary_ply(path: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray | None] | None:
    """Vertices, triangles and stored normals of the PLY layout :func:`save_mesh_ply` writes.

    That layout is binary little-endian with exactly two elements: ``vertex`` with scalar
    properties (``x``, ``y``, ``z`` among them), then ``face`` with one ``list uchar int``
    (or ``uint``) property ``vertex_indices`` / ``vertex_index``, every face a triangle, and
    nothing after the faces. Read with NumPy in a few milliseconds, so the per-photo jobs
    that only read the workflow's own meshes need not import trimesh (about 0.4 s each).
    Returns None for any other file, which :func:`load_mesh` hands to trimesh.
    """
    with open(path, "rb") as fh:
        head = fh.read(_PLY_HEADER_LIMIT)
        end = head.find(b"end_header\n")
        if not head.startswith(b"ply\n") or end < 0:
            return None
        offset = end + len(b"end_header\n")
        lines = head[:end].decode("ascii", errors="replace").splitlines()[1:]
        vertex_props: list[tuple[str, str]] = []
        n_vertices = n_faces = -1
        element = None
        index_type = "<i4"
        for line in lines:
            words = line.split()
            if not words or words[0] in ("comment", "obj_info"):
                continue
            if words[0] == "format":
                if words[1:] != ["binary_little_endian", "1.0"]:
                    return None
            elif words[0] == "element" and len(words) == 3 and words[2].isdigit():
                element = words[1]
                if element == "vertex" and n_vertices < 0 and n_faces < 0:
                    n_vertices = int(words[2])
                elif element == "face" and n_vertices >= 0 and n_faces < 0:
                    n_faces = int(words[2])
                else:
                    return None
            elif words[0] == "property" and element == "vertex" and len(words) == 3:
                if words[1] not in _PLY_SCALARS:
                    return None
                vertex_props.append((words[2], _PLY_SCALARS[words[1]]))
            elif words[0] == "property" and element == "face" and len(words) == 5:
                if words[1:4] not in (["list", "uchar", "int"], ["list", "uchar", "uint"]):
                    return None
                index_type = "<u4" if words[3] == "uint" else "<i4"
                if words[4] not in ("vertex_indices", "vertex_index"):
                    return None
                element = "face-done"
            else:
                return None
        names = [k for k, _ in vertex_props]
        if element != "face-done" or not {"x", "y", "z"} <= set(names):
            return None
        if len(set(names)) != len(names):
            return None
        vertex_dtype = np.dtype(vertex_props)
        face_dtype = np.dtype([("n", "u1"), ("i", index_type, (3,))])
        size = offset + n_vertices * vertex_dtype.itemsize + n_faces * face_dtype.itemsize
        if path.stat().st_size != size:  # other face sizes, trailing data, truncation
            return None
        fh.seek(offset)
        vert = np.fromfile(fh, dtype=vertex_dtype, count=n_vertices)
        face = np.fromfile(fh, dtype=face_dtype, count=n_faces)
    if np.any(face["n"] != 3):
        return None
    vertices = np.stack([vert["x"], vert["y"], vert["z"]], axis=1).astype(np.float64)
    normals = None
    if {"nx", "ny", "nz"} <= set(names):
        normals = np.stack([vert["nx"], vert["ny"], vert["nz"]], axis=1).astype(np.float64)
    return vertices, face["i"].astype(np.int64), normals


def _ply_normals(loaded: trimesh.Trimesh) -> np.ndarray | None:
    """Normals stored in a PLY file (binary: structured array; ASCII: dict of columns)."""
    raw = loaded.metadata.get("_ply_raw", {}).get("vertex", {}).get("data")
    if raw is None:
        return None
    if isinstance(raw, dict):
        names = set(raw)
        columns = {k: np.asarray(raw[k]).ravel() for k in ("nx", "ny", "nz") if k in names}
    else:
        names = set(raw.dtype.names or ())
        columns = {k: raw[k].ravel() for k in ("nx", "ny", "nz") if k in names}
    if len(columns) != 3:
        return None
    return np.stack([columns["nx"], columns["ny"], columns["nz"]], axis=1).astype(np.float64)


def load_mesh(path: str | Path) -> Mesh:
    """Load a PLY/OBJ/OFF/STL mesh without touching its vertex order.

    Normals stored in a PLY file are kept; otherwise area-weighted normals are computed.

    Raises
    ------
    MeshError
        If the file is missing, unreadable, not a triangle mesh, or has no usable face.
    """
    path = Path(path)
    if not path.is_file():
        raise MeshError(f"{path}: mesh file does not exist")
    if path.stat().st_size == 0:
        raise MeshError(f"{path}: mesh file is empty")
    if path.suffix.lower() == ".obj":
        vertices, faces = _read_obj(path)
        return make_mesh(vertices, faces, source=str(path))
    if path.suffix.lower() == ".ply":
        fast = _read_binary_ply(path)
        if fast is not None:
            return make_mesh(fast[0], fast[1], fast[2], source=str(path))
    import trimesh  # only for other formats and layouts: importing it costs about 0.4 s

    try:
        loaded = trimesh.load(path, process=False, force="mesh")
    except Exception as err:  # trimesh raises many kinds
        raise MeshError(f"{path}: cannot read mesh: {err}") from err
    if not isinstance(loaded, trimesh.Trimesh) or len(loaded.vertices) == 0:
        raise MeshError(
            f"{path}: no triangle faces found; expected a triangle mesh (a point cloud or a "
            "file without faces cannot be used)"
        )
    normals = _ply_normals(loaded) if path.suffix.lower() == ".ply" else None
    return make_mesh(loaded.vertices, loaded.faces, normals, source=str(path))


def save_mesh_ply(
    path: str | Path,
    mesh: Mesh,
    colors: np.ndarray | None = None,
    extra: dict[str, np.ndarray] | None = None,
) -> None:
    """Write a binary little-endian PLY with positions, normals and optional RGB colours.

    ``colors`` is (n, 3) float in [0, 1] (stored as uint8) or uint8. ``extra`` adds float32
    vertex properties, one (n,) array per name. Written atomically.
    """
    path = Path(path)
    n = mesh.n_vertices
    names = [("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("nx", "<f4"), ("ny", "<f4"), ("nz", "<f4")]
    if colors is not None:
        names += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
    extra = extra or {}
    for key, values in extra.items():
        if np.shape(values) != (n,):
            raise ValueError(f"extra[{key!r}].shape={np.shape(values)} but expected ({n},)")
        names.append((key, "<f4"))
    vert = np.empty(n, dtype=names)
    for key, values in extra.items():
        vert[key] = values
    for k, key in enumerate("xyz"):
        vert[key] = mesh.vertices[:, k]
        vert["n" + key] = mesh.normals[:, k]
    if colors is not None:
        col = np.asarray(colors)
        if col.shape != (n, 3):
            raise ValueError(f"{col.shape=} but expected ({n}, 3)")
        if col.dtype != np.uint8:
            col = np.clip(np.round(col * 255.0), 0, 255).astype(np.uint8)
        vert["red"], vert["green"], vert["blue"] = col[:, 0], col[:, 1], col[:, 2]
    face = np.empty(len(mesh.faces), dtype=[("n", "u1"), ("i", "<i4", (3,))])
    face["n"] = 3
    face["i"] = mesh.faces
    header = ["ply", "format binary_little_endian 1.0", f"element vertex {n}"]
    ply_type = {"<f4": "float", "u1": "uchar"}
    header += [f"property {ply_type[t]} {k}" for k, t in names]
    header += [
        f"element face {len(mesh.faces)}",
        "property list uchar int vertex_indices",
        "end_header",
    ]
    with atomic_path(path) as tmp, open(tmp, "wb") as fh:
        fh.write(("\n".join(header) + "\n").encode("ascii"))
        fh.write(vert.tobytes())
        fh.write(face.tobytes())
