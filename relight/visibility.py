"""Per-vertex visibility V_x over the sphere of directions, on the world-frame octahedral map.

For every vertex x and every texel k of the ``n x n`` full-sphere octahedral map (world frame,
layout ``m[j, i]`` of :mod:`relight.sphere`), ``V_x[k]`` is the fraction of the texel's
``ss x ss`` sub-directions w along which a ray from x escapes the mesh (ALGORITHMS.md section
5.1). Directions below the vertex's tangent plane (``n_x . w <= 0``) count as blocked and are
not traced; vertices flagged invalid get all-blocked maps.

Storage is compact (:class:`Visibility`): packed bits with one sub-direction per texel
(128 bytes per vertex at n = 32), the visible fraction quantised to uint8 otherwise.
"""

from __future__ import annotations

import logging
import math
import os
import threading
import zipfile
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from relight.imageio import atomic_savez
from relight.logs import Progress
from relight.raycast import RayCaster
from relight.sphere import oct_supersample

__all__ = ["Visibility", "VisibilityOptions", "compute_visibility"]

log = logging.getLogger(__name__)

_FORMAT = "relight.visibility"
_VERSION = 1
# Sub-directions per chunk when ``VisibilityOptions.chunk_vertices`` is None.
_AUTO_CHUNK_DIRECTIONS = 1 << 20


def _is_int(value: object) -> bool:
    return isinstance(value, int | np.integer) and not isinstance(value, bool)


def _check_resolution(resolution: object) -> int:
    if isinstance(resolution, int | np.integer) and not isinstance(resolution, bool):
        n = int(resolution)
        if n >= 2 and (n & (n - 1)) == 0:
            return n
    raise ValueError(f"{resolution=} but expected a power of two >= 2 (2, 4, 8, 16, 32, ...)")


def _check_supersample(supersample: object) -> int:
    if isinstance(supersample, int | np.integer) and not isinstance(supersample, bool):
        if supersample >= 1:
            return int(supersample)
    raise ValueError(f"{supersample=} but expected an int >= 1")


@dataclass(kw_only=True)
class VisibilityOptions:
    """Options of :func:`compute_visibility`.

    Attributes
    ----------
    resolution : int
        Side n of the world-frame octahedral map, a power of two >= 2; default 32 (1024
        texels, about 6.3 degrees each).
    supersample : int
        Sub-directions per texel along each axis: ``ss x ss`` rays per texel; default 1.
    offset : float
        Ray origins are moved off the surface by ``offset`` times the mesh's bounding-box
        diagonal along the vertex normal, against self-intersection; default 1e-4, >= 0.
    threads : int
        Worker threads, each tracing its own vertex chunks; default 2.
    chunk_vertices : int or None
        Vertices per chunk. Working memory is about 60 bytes per sub-direction of a chunk,
        per thread. None (default) picks ``max(1, 2**20 // (n^2 ss^2))`` (1024 vertices at
        n = 32, ss = 1; about 60 MB per thread).
    """

    resolution: int = 32
    supersample: int = 1
    offset: float = 1e-4
    threads: int = 2
    chunk_vertices: int | None = None

    def __post_init__(self) -> None:
        self.resolution = _check_resolution(self.resolution)
        self.supersample = _check_supersample(self.supersample)
        if (
            not isinstance(self.offset, int | float | np.floating)
            or isinstance(self.offset, bool)
            or not math.isfinite(self.offset)
            or self.offset < 0
        ):
            raise ValueError(f"offset={self.offset!r} but expected a finite float >= 0")
        self.offset = float(self.offset)
        if not _is_int(self.threads) or self.threads < 1:
            raise ValueError(f"threads={self.threads!r} but expected an int >= 1")
        self.threads = int(self.threads)
        if self.chunk_vertices is not None:
            if not _is_int(self.chunk_vertices) or self.chunk_vertices < 1:
                raise ValueError(
                    f"chunk_vertices={self.chunk_vertices!r} but expected an int >= 1 or None"
                )
            self.chunk_vertices = int(self.chunk_vertices)

    @property
    def vertices_per_chunk(self) -> int:
        """The chunk size in use: ``chunk_vertices``, or the automatic choice."""
        if self.chunk_vertices is not None:
            return self.chunk_vertices
        return max(1, _AUTO_CHUNK_DIRECTIONS // (self.resolution * self.supersample) ** 2)


@dataclass(eq=False)
class Visibility:
    """Per-vertex visibility maps, stored compactly.

    Attributes
    ----------
    resolution : int
        Side n of the world-frame octahedral map (layout ``m[j, i]``, :mod:`relight.sphere`).
    supersample : int
        Sub-directions per texel along each axis (``ss``).
    data : ndarray of uint8
        With ``supersample == 1``: packed bits, shape (n_vertices, ceil(n^2 / 8)), row ``v``
        is ``np.packbits(visible[v].reshape(-1))`` with ``visible[v]`` of shape (n, n), True
        for an unblocked texel. With ``supersample > 1``: the visible fraction quantised to
        0..255, shape (n_vertices, n^2), ``round(255 * fraction)``.
    offset : float or None
        The :attr:`VisibilityOptions.offset` used, for the record; None if unknown.

    Raises
    ------
    ValueError
        If ``resolution`` or ``supersample`` is out of range, or ``data`` has the wrong shape.
    TypeError
        If ``data`` is not a uint8 array.
    """

    resolution: int
    supersample: int
    data: np.ndarray
    offset: float | None = None

    def __post_init__(self) -> None:
        self.resolution = _check_resolution(self.resolution)
        self.supersample = _check_supersample(self.supersample)
        if not isinstance(self.data, np.ndarray) or self.data.dtype != np.uint8:
            dtype = getattr(self.data, "dtype", type(self.data).__name__)
            raise TypeError(f"data.dtype={dtype} but expected uint8")
        cols = self._columns(self.resolution, self.supersample)
        if self.data.ndim != 2 or self.data.shape[1] != cols:
            raise ValueError(f"{self.data.shape=} but expected (n_vertices, {cols})")
        if self.offset is not None:
            self.offset = float(self.offset)

    @staticmethod
    def _columns(resolution: int, supersample: int) -> int:
        texels = resolution * resolution
        return (texels + 7) // 8 if supersample == 1 else texels

    @property
    def n_vertices(self) -> int:
        """Number of vertices (rows of :attr:`data`)."""
        return int(self.data.shape[0])

    def fraction(self, vertex_indices: np.ndarray | None = None) -> np.ndarray:
        """Visible fraction of each texel, unpacked.

        Parameters
        ----------
        vertex_indices : ndarray of shape (k,), int, optional
            Vertices to unpack; default all (mind the memory: 4 n^2 bytes per vertex).

        Returns
        -------
        fraction : ndarray of shape (k, n, n), float32
            In [0, 1], layout ``m[j, i]``. With ``supersample == 1`` it is 0 or 1; with
            ``2 <= supersample <= 15`` exactly ``count / ss^2`` (the uint8 code is snapped back
            to the nearest multiple of 1 / ss^2, which recovers the count of visible sub-rays
            exactly); with larger ``supersample`` the code divided by 255.

        Raises
        ------
        ValueError
            If an index is out of range or ``vertex_indices`` is not one-dimensional.
        """
        if vertex_indices is None:
            rows = self.data
        else:
            idx = np.asarray(vertex_indices)
            if idx.ndim != 1 or not (np.issubdtype(idx.dtype, np.integer) or idx.size == 0):
                raise ValueError(
                    f"vertex_indices has shape {idx.shape} and dtype {idx.dtype} "
                    "but expected a 1-D integer array"
                )
            if idx.size and (idx.min() < 0 or idx.max() >= self.n_vertices):
                raise ValueError(
                    f"vertex_indices in [{idx.min()}, {idx.max()}] "
                    f"but expected [0, {self.n_vertices - 1}]"
                )
            rows = self.data[idx.astype(np.intp)]
        n = self.resolution
        k = rows.shape[0]
        if self.supersample == 1:
            bits = np.unpackbits(rows, axis=1, count=n * n)
            return bits.astype(np.float32).reshape(k, n, n)
        s2 = self.supersample**2
        if s2 < 255:
            counts = np.rint(rows * np.float32(s2 / 255.0))
            return (counts / np.float32(s2)).astype(np.float32).reshape(k, n, n)
        return (rows / np.float32(255.0)).astype(np.float32).reshape(k, n, n)

    def save(self, path: str | os.PathLike[str]) -> None:
        """Write to ``path`` (``np.savez_compressed``), atomically.

        The file holds ``data``, ``resolution``, ``supersample``, ``offset`` (NaN if unknown)
        and a format tag. It is written to a temporary file in the same folder, then renamed
        over ``path``, so a reader never sees half a file. The name is used as given (no
        ``.npz`` is appended).
        """
        offset = math.nan if self.offset is None else self.offset
        atomic_savez(
            Path(path),
            format=np.array(_FORMAT),
            version=np.array(_VERSION),
            resolution=np.array(self.resolution),
            supersample=np.array(self.supersample),
            offset=np.array(offset, dtype=np.float64),
            data=self.data,
        )

    @classmethod
    def load(cls, path: str | os.PathLike[str]) -> Visibility:
        """Read a file written by :meth:`save`.

        Raises
        ------
        FileNotFoundError
            If there is no such file.
        ValueError
            If the file is not a readable visibility file (corrupt, truncated, another kind of
            ``.npz``, or inconsistent contents); the message names the file.
        """
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"{path}: no such visibility file")
        try:
            with np.load(path, allow_pickle=False) as npz:
                names = set(npz.files)
                fmt = str(npz["format"]) if "format" in names else None
                if fmt != _FORMAT:
                    raise ValueError(f"format tag is {fmt!r} but expected {_FORMAT!r}")
                version = int(npz["version"])
                if version != _VERSION:
                    raise ValueError(f"{version=} but expected {_VERSION}")
                missing = {"resolution", "supersample", "offset", "data"} - names
                if missing:
                    raise ValueError(f"missing arrays {sorted(missing)}")
                resolution = int(npz["resolution"])
                supersample = int(npz["supersample"])
                offset = float(npz["offset"])
                data = np.ascontiguousarray(npz["data"])
            return cls(
                resolution=resolution,
                supersample=supersample,
                data=data,
                offset=None if math.isnan(offset) else offset,
            )
        except (ValueError, TypeError, OSError, EOFError, KeyError, zipfile.BadZipFile) as err:
            raise ValueError(f"{path}: not a readable visibility file ({err})") from err


def _as_array(name: str, array: np.ndarray, shape: str, n: int | None) -> np.ndarray:
    array = np.asarray(array)
    cols = 3 if shape == "(n, 3)" else None
    ok = array.ndim == (2 if cols else 1) and (cols is None or array.shape[1] == cols)
    if n is not None:
        ok = ok and array.shape[0] == n
    if not ok:
        expected = shape if n is None else shape.replace("n", str(n), 1)
        raise ValueError(f"{name}.shape={array.shape} but expected {expected}")
    return array


def compute_visibility(
    vertices: np.ndarray,
    faces: np.ndarray,
    normals: np.ndarray,
    valid: np.ndarray,
    options: VisibilityOptions | None = None,
) -> Visibility:
    """Visibility of every vertex over the world-frame octahedral map.

    Parameters
    ----------
    vertices : ndarray of shape (n_vertices, 3), float
        Vertex positions (world frame); finite.
    faces : ndarray of shape (m, 3), int
        Triangles, the occluders.
    normals : ndarray of shape (n_vertices, 3), float
        Outward vertex normals, any non-zero length where ``valid`` (they are normalised);
        ignored where not ``valid``.
    valid : ndarray of shape (n_vertices,), bool
        Vertices to compute; the others get all-blocked maps.
    options : VisibilityOptions, optional
        Resolution, supersampling, ray offset, threads, chunking; default
        ``VisibilityOptions()``.

    Returns
    -------
    Visibility
        ``fraction()[v, j, i]`` is the fraction of the ``ss^2`` sub-directions w of texel
        ``(i, j)`` with ``n_v . w > 0`` whose ray from vertex v escapes the mesh (sub-directions
        with ``n_v . w <= 0`` count as blocked).

    Raises
    ------
    ValueError
        For arrays of the wrong shape, non-finite vertices, out-of-range faces, or a valid
        vertex whose normal is zero or not finite.
    TypeError
        If ``valid`` is not boolean or ``options`` is not a :class:`VisibilityOptions`.

    Notes
    -----
    Each ray starts at ``x + offset * diag * n_x`` (``diag``: the bounding-box diagonal of
    ``vertices``) and is traced to infinity with :meth:`RayCaster.occluded`; the offset keeps
    rays from hitting the faces around their own vertex. Sub-directions are the texel centres
    of the ``(n ss) x (n ss)`` map (:func:`relight.sphere.oct_supersample`) and are counted
    with equal weight, so the fraction takes the values ``c / ss^2``.

    Work is split into chunks of :attr:`VisibilityOptions.vertices_per_chunk` vertices that
    ``threads`` workers process in parallel (Embree releases the GIL), so memory stays bounded
    by the chunk size, not the mesh size. Progress is logged at INFO level about every 10 %.

    References
    ----------
    Haber et al., "Relighting Objects from Image Collections", CVPR 2009, sections 3-4.1;
    ALGORITHMS.md section 5.1.
    """
    if options is None:
        options = VisibilityOptions()
    if not isinstance(options, VisibilityOptions):
        raise TypeError(f"options is {type(options).__name__} but expected VisibilityOptions")
    vertices = _as_array("vertices", vertices, "(n, 3)", None)
    n_vertices = vertices.shape[0]
    normals = _as_array("normals", normals, "(n, 3)", n_vertices)
    valid = _as_array("valid", valid, "(n,)", n_vertices)
    if valid.dtype != np.bool_:
        raise TypeError(f"{valid.dtype=} but expected bool")
    caster = RayCaster(vertices, faces, threads=1)
    vertices = np.asarray(vertices, dtype=np.float64)

    index = np.flatnonzero(valid)
    unit = np.zeros((n_vertices, 3))
    if index.size:
        nrm = np.asarray(normals[index], dtype=np.float64)
        length = np.linalg.norm(nrm, axis=1)
        bad = ~(np.isfinite(length) & (length > 0))
        if bad.any():
            first = int(index[np.flatnonzero(bad)[0]])
            raise ValueError(
                f"{int(bad.sum())} valid vertices have a zero or non-finite normal "
                f"(first: vertex {first}, normals[{first}]={normals[first]}) "
                "but expected non-zero finite normals where valid is True"
            )
        unit[index] = nrm / length[:, None]

    n, ss = options.resolution, options.supersample
    texels, per_texel = n * n, ss * ss
    sub_dirs, _ = oct_supersample(n, ss)
    directions = np.ascontiguousarray(sub_dirs.reshape(texels * per_texel, 3))
    directions32 = directions.astype(np.float32)
    diag = float(np.linalg.norm(vertices.max(axis=0) - vertices.min(axis=0)))
    shift = options.offset * diag

    cols = Visibility._columns(n, ss)
    data = np.zeros((n_vertices, cols), dtype=np.uint8)
    chunk = options.vertices_per_chunk
    chunks = [index[a : a + chunk] for a in range(0, index.size, chunk)]

    def work(ids: np.ndarray) -> int:
        nrm = unit[ids]
        origins = (vertices[ids] + shift * nrm).astype(np.float32)
        visible = (nrm @ directions.T) > 0  # (c, texels * per_texel), the upper hemispheres
        # Rays in vertex-major order (coherent origins), built with repeat/take in float32:
        # this per-ray bookkeeping would otherwise cost as much as the tracing itself.
        flat = np.flatnonzero(visible)
        ray_origins = np.repeat(origins, visible.sum(axis=1), axis=0)
        ray_directions = np.take(directions32, flat % directions.shape[0], axis=0)
        blocked = caster.occluded(ray_origins, ray_directions)
        visible.reshape(-1)[flat[blocked]] = False
        if per_texel == 1:
            data[ids] = np.packbits(visible, axis=1)
        else:
            counts = visible.reshape(len(ids), texels, per_texel).sum(axis=2, dtype=np.int32)
            data[ids] = np.rint(counts * (255.0 / per_texel)).astype(np.uint8)
        return int(flat.size)

    log.info(
        "visibility: %d of %d vertices valid, %dx%d map, %dx%d sub-rays per texel, "
        "%d chunks on %d threads",
        index.size,
        n_vertices,
        n,
        n,
        ss,
        ss,
        len(chunks),
        options.threads,
    )
    rays_traced = [0]
    lock = threading.Lock()
    counter = Progress(int(index.size), "visibility", unit="vertices", logger=log)

    def run(ids: np.ndarray) -> None:
        rays = work(ids)
        with lock:
            rays_traced[0] += rays
            traced = rays_traced[0]
        counter.advance(len(ids), detail=f"{traced} rays")

    with counter:
        if options.threads == 1 or len(chunks) <= 1:
            for ids in chunks:
                run(ids)
        else:
            with ThreadPoolExecutor(max_workers=options.threads) as pool:
                for _ in pool.map(run, chunks):
                    pass
    return Visibility(resolution=n, supersample=ss, data=data, offset=options.offset)
