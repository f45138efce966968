"""Ray casting against a triangle mesh with Embree (through ``embreex``).

:class:`RayCaster` wraps one committed Embree scene and answers two queries on batches of rays:
whether anything lies on a ray between ``tnear`` and ``tfar`` (:meth:`RayCaster.occluded`), and
where the ray first hits the mesh (:meth:`RayCaster.first_hit`). Batches are cut into chunks
that run on a small pool of threads; ``embreex`` releases the GIL while it traces, so the
threads use separate cores.

Self-intersection
-----------------
A ray that starts exactly on the surface hits the triangle it starts on (or a neighbour) at
t ~ 0: Embree's interval is closed at t = 0 and it works in float32 (with no offset, every ray
from a vertex of a plane counts as blocked, see ``tests/test_visibility.py``). Callers that cast
rays *from* the surface (visibility, shadow tests) must move the origin off the surface, by
``offset`` along the surface normal, with ``offset`` a small fraction of the scene size (the
visibility stage uses 1e-4 of the bounding-box diagonal). A positive ``tnear`` alone is not
enough for grazing rays, which stay close to the surface for a long stretch.

Notes
-----
Embree's scenes are built in float32; inputs in float64 are converted, so positions and
distances carry a relative error of about 1e-7 of the scene's coordinates. The scene is built
in Embree's robust (watertight) mode by default: in the fast mode about 8 % of the rays aimed
exactly at a shared edge of a closed mesh, and 16 % of those aimed at a vertex, pass through it
(measured on an icosphere); in robust mode none and 0.3 % do, at about 20 % more time per ray.
Rays in generic directions leak in neither mode.
"""

from __future__ import annotations

import math
import os
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from typing import TypeVar

import numpy as np
from embreex import rtcore_scene as rtcs
from embreex.mesh_construction import TriangleMesh

__all__ = ["RayCaster", "default_threads"]

_T = TypeVar("_T")
_FLOAT32_MAX = float(np.finfo(np.float32).max)


def default_threads() -> int:
    """Default number of tracing threads: ``min(2, os.cpu_count())``."""
    return max(1, min(2, os.cpu_count() or 1))


def _as_points(name: str, array: np.ndarray, rows: int | None = None) -> np.ndarray:
    """Validate a (k, 3) array of finite reals; return it as float32 if it is, else float64."""
    array = np.asarray(array)
    if array.ndim != 2 or array.shape[1] != 3 or (rows is not None and array.shape[0] != rows):
        expected = "(k, 3)" if rows is None else f"({rows}, 3)"
        raise ValueError(f"{name}.shape={array.shape} but expected {expected}")
    if not (np.issubdtype(array.dtype, np.floating) or np.issubdtype(array.dtype, np.integer)):
        raise TypeError(f"{name}.dtype={array.dtype} but expected a real (float or int) dtype")
    if array.dtype != np.float32:
        array = np.asarray(array, dtype=np.float64)
    if not np.isfinite(array).all():
        bad = int(np.flatnonzero(~np.isfinite(array).all(axis=1))[0])
        raise ValueError(f"{name} holds non-finite values (first in row {bad})")
    return array


def _as_bound(name: str, value: float | np.ndarray, k: int) -> np.ndarray:
    """Validate a scalar or (k,) ray bound; return it as float64 of shape () or (k,)."""
    array = np.asarray(value, dtype=np.float64)
    if array.ndim != 0 and array.shape != (k,):
        raise ValueError(f"{name}.shape={array.shape} but expected a scalar or ({k},)")
    if np.isnan(array).any():
        raise ValueError(f"{name} holds NaN")
    return array


def _part(bound: np.ndarray, s: slice) -> np.ndarray:
    """The rays ``s`` of a bound of shape () (shared by all rays) or (k,)."""
    return bound if bound.ndim == 0 else bound[s]


class RayCaster:
    """Occlusion and first-hit queries against a triangle mesh.

    Parameters
    ----------
    vertices : ndarray of shape (n, 3), float
        Vertex positions; finite.
    faces : ndarray of shape (m, 3), int
        Vertex indices of each triangle, 0 <= index < n, with m >= 1. Degenerate (zero-area)
        triangles are allowed; they are never hit.
    threads : int, optional
        Tracing threads; default :func:`default_threads` (``min(2, os.cpu_count())``).
    chunk_size : int, optional
        Rays per chunk handed to one thread, default 2**18. It bounds the float32 copies made
        per chunk (about 40 bytes per ray per thread in flight).
    robust : bool, optional
        Build the scene in Embree's robust (watertight) mode, default True.

    Raises
    ------
    ValueError
        For arrays of the wrong shape, non-finite vertices, out-of-range indices, no faces, or
        an option out of range.
    TypeError
        For faces that are not integers.

    Notes
    -----
    The object is safe to use from several threads at once: the scene is committed in the
    constructor and Embree queries on a committed scene are thread-safe.

    Examples
    --------
    >>> import numpy as np
    >>> caster = RayCaster(np.array([[0, 0, 2.0], [1, 0, 2], [0, 1, 2]]), np.array([[0, 1, 2]]))
    >>> caster.occluded(np.array([[0.2, 0.2, 0.0]]), np.array([[0, 0, 1.0]]))
    array([ True])
    """

    def __init__(
        self,
        vertices: np.ndarray,
        faces: np.ndarray,
        *,
        threads: int | None = None,
        chunk_size: int = 1 << 18,
        robust: bool = True,
    ) -> None:
        vertices = _as_points("vertices", vertices)
        faces = np.asarray(faces)
        if faces.ndim != 2 or faces.shape[1] != 3:
            raise ValueError(f"{faces.shape=} but expected (m, 3)")
        if faces.shape[0] < 1:
            raise ValueError(f"{faces.shape=} but expected at least one face (m >= 1)")
        if not np.issubdtype(faces.dtype, np.integer):
            raise TypeError(f"{faces.dtype=} but expected an integer dtype")
        n = vertices.shape[0]
        lo, hi = int(faces.min()), int(faces.max())
        if lo < 0 or hi >= n:
            raise ValueError(
                f"faces hold indices in [{lo}, {hi}] but expected [0, {n - 1}] "
                f"for {vertices.shape=}"
            )
        if n > np.iinfo(np.int32).max:
            raise ValueError(f"{vertices.shape=} but Embree indexes at most 2**31 - 1 vertices")
        if threads is None:
            threads = default_threads()
        if isinstance(threads, bool) or not isinstance(threads, int | np.integer) or threads < 1:
            raise ValueError(f"{threads=} but expected an int >= 1")
        if (
            isinstance(chunk_size, bool)
            or not isinstance(chunk_size, int | np.integer)
            or chunk_size < 1
        ):
            raise ValueError(f"{chunk_size=} but expected an int >= 1")

        self.n_vertices: int = n
        self.n_faces: int = int(faces.shape[0])
        self.threads: int = int(threads)
        self.chunk_size: int = int(chunk_size)
        self.robust: bool = bool(robust)
        self._scene = rtcs.EmbreeScene(robust=self.robust)
        # embreex copies the buffers into Embree's own; the geometry object is kept anyway.
        self._mesh = TriangleMesh(
            self._scene,
            np.ascontiguousarray(vertices, dtype=np.float32),
            np.ascontiguousarray(faces, dtype=np.int32),
        )
        # embreex commits lazily on the first query, without a lock: commit here, once, so
        # that concurrent queries from several threads never race on it.
        self._scene.run(
            np.zeros((1, 3), np.float32), np.array([[0, 0, 1]], np.float32), query="OCCLUDED"
        )

    # ------------------------------------------------------------------ helpers
    def _prepare(
        self,
        origins: np.ndarray,
        directions: np.ndarray,
        tnear: float | np.ndarray,
        tfar: float | np.ndarray,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        origins = _as_points("origins", origins)
        directions = _as_points("directions", directions, rows=origins.shape[0])
        k = origins.shape[0]
        near = _as_bound("tnear", tnear, k)
        far = _as_bound("tfar", tfar, k)
        if not np.isfinite(near).all():
            raise ValueError("tnear holds non-finite values but expected finite values")
        return origins, directions, near, far

    def _map_chunks(self, k: int, work: Callable[[slice], _T]) -> list[_T]:
        """Run ``work`` on consecutive slices of ``range(k)``, on ``self.threads`` threads."""
        slices = [slice(a, min(a + self.chunk_size, k)) for a in range(0, k, self.chunk_size)]
        if self.threads == 1 or len(slices) <= 1:
            return [work(s) for s in slices]
        with ThreadPoolExecutor(max_workers=min(self.threads, len(slices))) as pool:
            return list(pool.map(work, slices))

    @staticmethod
    def _embree_rays(
        origins: np.ndarray, directions: np.ndarray, near: np.ndarray, far: np.ndarray, start: int
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Embree's input for one chunk of rays.

        Returns float32 origins moved to ``tnear``, float32 unit directions, float32 distances
        ``max(tfar - tnear, 0)`` and a bool mask of the rays whose interval is not empty (of
        shape (k,), or () when the bounds are shared). ``near`` and ``far`` have shape () or
        (k,); ``start`` is the index of the first ray, for error messages.
        """
        k = origins.shape[0]
        # Normalised in the input's precision (float32 input stays float32: it is what Embree
        # gets anyway, and it halves the memory traffic of this per-ray work).
        norm = np.sqrt(np.einsum("ij,ij->i", directions, directions))
        if not (norm > 0).all():
            bad = start + int(np.flatnonzero(~(norm > 0))[0])
            raise ValueError(f"directions[{bad}] has zero length but expected a non-zero vector")
        unit = directions / norm[:, None]
        if near.ndim or near != 0:
            shift = (near[..., None] * unit).astype(origins.dtype, copy=False)
            origins = origins + shift
        length = far - near
        # Beyond float32's range is as good as infinity (the cast would warn of overflow).
        clipped = np.where(length > _FLOAT32_MAX, np.inf, np.maximum(length, 0.0))
        if length.ndim == 0:
            dists = np.full(k, float(clipped), dtype=np.float32)
        else:
            dists = clipped.astype(np.float32)
        return (
            np.ascontiguousarray(origins, dtype=np.float32),
            np.ascontiguousarray(unit, dtype=np.float32),
            dists,
            length > 0,
        )

    # ------------------------------------------------------------------ queries
    def occluded(
        self,
        origins: np.ndarray,
        directions: np.ndarray,
        tnear: float | np.ndarray = 0.0,
        tfar: float | np.ndarray = math.inf,
    ) -> np.ndarray:
        """Whether each ray hits the mesh between ``tnear`` and ``tfar``.

        Parameters
        ----------
        origins : ndarray of shape (k, 3), float
            Ray origins; finite. float32 input is used as is (no float64 copy), which is the
            fast path for large batches; other dtypes are read as float64.
        directions : ndarray of shape (k, 3), float
            Ray directions, any non-zero length; they are normalised (in float32 for float32
            input), so ``t`` is a distance.
        tnear : float or ndarray of shape (k,), optional
            Start of the interval (finite, may be negative), default 0.
        tfar : float or ndarray of shape (k,), optional
            End of the interval (may be ``inf``), default ``inf``.

        Returns
        -------
        hit : ndarray of shape (k,), bool
            True where some triangle is hit at ``tnear < t < tfar`` (up to float32 rounding;
            an empty interval, ``tfar <= tnear``, is never occluded).

        Raises
        ------
        ValueError
            For shapes other than (k, 3) / scalar or (k,), non-finite origins or directions,
            zero-length directions, a non-finite ``tnear`` or NaN in ``tfar``.

        Notes
        -----
        Embree's rays start at t = 0 (``embreex`` has no tnear argument), so a positive or
        negative ``tnear`` moves the origin along the unit direction and shortens ``tfar`` by
        the same amount.
        """
        origins, directions, near, far = self._prepare(origins, directions, tnear, tfar)
        k = origins.shape[0]

        def work(s: slice) -> np.ndarray:
            org, unit, dists, nonempty = self._embree_rays(
                origins[s], directions[s], _part(near, s), _part(far, s), s.start
            )
            ids = self._scene.run(org, unit, dists=dists, query="OCCLUDED")
            # embreex returns 0 for an occluded ray and -1 otherwise.
            return (np.asarray(ids) == 0) & nonempty

        parts = self._map_chunks(k, work)
        return np.concatenate(parts) if parts else np.zeros(0, dtype=bool)

    def first_hit(
        self,
        origins: np.ndarray,
        directions: np.ndarray,
        tnear: float | np.ndarray = 0.0,
        tfar: float | np.ndarray = math.inf,
    ) -> tuple[np.ndarray, np.ndarray]:
        """The nearest hit of each ray in ``tnear < t < tfar``.

        Parameters
        ----------
        origins : ndarray of shape (k, 3), float
            Ray origins; finite.
        directions : ndarray of shape (k, 3), float
            Ray directions, any non-zero length; they are normalised, so ``t`` is a distance.
        tnear, tfar : float or ndarray of shape (k,), optional
            The interval searched, default ``[0, inf)``; see :meth:`occluded`.

        Returns
        -------
        t : ndarray of shape (k,), float64
            Distance from the origin to the hit along the unit direction, ``inf`` for a miss.
        face : ndarray of shape (k,), int64
            Index of the face hit, -1 for a miss.

        Raises
        ------
        ValueError
            As :meth:`occluded`.
        """
        origins, directions, near, far = self._prepare(origins, directions, tnear, tfar)
        k = origins.shape[0]

        def work(s: slice) -> tuple[np.ndarray, np.ndarray]:
            org, unit, dists, nonempty = self._embree_rays(
                origins[s], directions[s], _part(near, s), _part(far, s), s.start
            )
            out = self._scene.run(org, unit, dists=dists, query="INTERSECT", output=True)
            face = np.asarray(out["primID"], dtype=np.int64)
            face[~nonempty] = -1
            miss = face < 0
            face[miss] = -1
            t = np.asarray(out["tfar"], dtype=np.float64) + _part(near, s)
            t[miss] = np.inf
            return t, face

        parts = self._map_chunks(k, work)
        if not parts:
            return np.zeros(0, dtype=np.float64), np.zeros(0, dtype=np.int64)
        return np.concatenate([p[0] for p in parts]), np.concatenate([p[1] for p in parts])
