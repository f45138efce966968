"""The mesh stage: crop, clean, simplify and orient a reconstructed surface.

:func:`clean_mesh` takes the raw surface of the MVS stage (Poisson or TSDF output: floaters,
duplicate vertices, non-manifold bits, holes, spikes, millions of triangles) to the mesh every
later stage reads: one consistently oriented, outward-facing surface within a vertex budget,
with area-weighted vertex normals (:func:`relight.mesh.vertex_normals`).
:func:`trim_by_density` removes the low-density skirt of a Poisson surface and
:func:`poisson_surface` runs pymeshlab's screened Poisson reconstruction on CPU.

Unlike :mod:`relight.mesh`, this module *does* merge, drop and reorder vertices: it runs before
any per-vertex data exists.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from typing import Any

import fast_simplification
import numpy as np
import numpy.typing as npt
import pymeshlab
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components

from relight.mesh import vertex_adjacency, vertex_normals

__all__ = [
    "CleanReport",
    "MeshCleanOptions",
    "clean_mesh",
    "crop_box_from_points",
    "poisson_surface",
    "signed_volume",
    "trim_by_density",
]

log = logging.getLogger(__name__)

CropSpec = npt.ArrayLike | Callable[[np.ndarray], np.ndarray] | None


@dataclass(kw_only=True)
class MeshCleanOptions:
    """Settings of :func:`clean_mesh` (the ``mesh:`` block of a scene file).

    Attributes
    ----------
    vertex_budget : int
        Most vertices of the result; larger meshes are simplified (quadric edge collapse).
    min_component_fraction : float
        Connected components with fewer faces than this fraction of the largest component
        are removed (floaters, isolated pieces).
    max_hole_edges : int
        Holes bounded by at most this many edges are closed; larger openings (the cut at the
        base of a statue) are left open.
    spike_factor : float
        A vertex is a spike when its distance to the centroid of its one-ring exceeds
        ``spike_factor`` times the ring's radius; it is moved to that centroid. 0 disables.
    spike_iterations : int
        Passes of the spike test.
    crop_margin : float
        Margin added on every side of a crop box computed from points, as a fraction of the
        box's diagonal.
    crop_percentile : float
        The box computed from points spans the ``crop_percentile`` to
        ``100 - crop_percentile`` percentiles of each coordinate (robust to stray points).
    simplify_aggressiveness : float
        fast-simplification's ``agg`` (0 keeps shape best and may miss the target, 10 is
        fastest).
    """

    vertex_budget: int = 100_000
    min_component_fraction: float = 0.01
    max_hole_edges: int = 100
    spike_factor: float = 4.0
    spike_iterations: int = 2
    crop_margin: float = 0.05
    crop_percentile: float = 1.0
    simplify_aggressiveness: float = 7.0

    def __post_init__(self) -> None:
        if not isinstance(self.vertex_budget, int) or self.vertex_budget < 4:
            raise ValueError(f"vertex_budget={self.vertex_budget!r} but expected an integer >= 4")
        if not 0.0 <= self.min_component_fraction <= 1.0:
            raise ValueError(f"{self.min_component_fraction=} but expected in [0, 1]")
        if not isinstance(self.max_hole_edges, int) or self.max_hole_edges < 0:
            raise ValueError(f"max_hole_edges={self.max_hole_edges!r} but expected >= 0")
        if not self.spike_factor >= 0.0:
            raise ValueError(f"{self.spike_factor=} but expected >= 0 (0 disables)")
        if not isinstance(self.spike_iterations, int) or self.spike_iterations < 0:
            raise ValueError(f"spike_iterations={self.spike_iterations!r} but expected >= 0")
        if not self.crop_margin >= 0.0:
            raise ValueError(f"{self.crop_margin=} but expected >= 0")
        if not 0.0 <= self.crop_percentile < 50.0:
            raise ValueError(f"{self.crop_percentile=} but expected in [0, 50)")
        if not 0.0 <= self.simplify_aggressiveness <= 10.0:
            raise ValueError(f"{self.simplify_aggressiveness=} but expected in [0, 10]")


@dataclass
class CleanReport:
    """What :func:`clean_mesh` did.

    Attributes
    ----------
    steps : list of dict
        One entry per step, in order: ``step``, ``vertices`` and ``faces`` after it,
        ``seconds``, and step-specific counts (``removed_faces``, ``spikes``, ``holes_closed``,
        ``flipped_components``...).
    input_vertices, input_faces, output_vertices, output_faces : int
    topology : dict
        pymeshlab's topological measures of the result (holes, components, manifoldness).
    signed_volume : float
        Of the result; positive when the faces point outward.
    seconds : float
        Total.
    """

    input_vertices: int
    input_faces: int
    output_vertices: int = 0
    output_faces: int = 0
    steps: list[dict[str, Any]] = field(default_factory=list)
    topology: dict[str, Any] = field(default_factory=dict)
    signed_volume: float = 0.0
    seconds: float = 0.0

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


# --------------------------------------------------------------------------------------------
# Validation and small kernels
# --------------------------------------------------------------------------------------------


def _check_mesh(vertices: npt.ArrayLike, faces: npt.ArrayLike) -> tuple[np.ndarray, np.ndarray]:
    v = np.asarray(vertices)
    f = np.asarray(faces)
    if v.ndim != 2 or v.shape[1] != 3 or len(v) == 0:
        raise ValueError(f"vertices.shape={v.shape} but expected (n, 3) with n >= 1")
    if not np.issubdtype(v.dtype, np.number):
        raise TypeError(f"vertices.dtype={v.dtype} but expected a numeric dtype")
    v = v.astype(np.float64)
    bad = ~np.isfinite(v).all(axis=1)
    if bad.any():
        raise ValueError(
            f"vertices (shape {v.shape}) hold {int(bad.sum())} rows with NaN or Inf, "
            f"the first at index {int(np.flatnonzero(bad)[0])}"
        )
    if f.ndim != 2 or f.shape[1] != 3 or len(f) == 0:
        raise ValueError(f"faces.shape={f.shape} but expected (m, 3) with m >= 1 triangles")
    if not np.issubdtype(f.dtype, np.integer):
        raise TypeError(f"faces.dtype={f.dtype} but expected an integer dtype")
    if f.min() < 0 or f.max() >= len(v):
        raise ValueError(
            f"faces (shape {f.shape}) index vertices {int(f.min())}..{int(f.max())} but "
            f"vertices.shape={v.shape} allows 0..{len(v) - 1}"
        )
    return v, f.astype(np.int64)


def signed_volume(vertices: npt.ArrayLike, faces: npt.ArrayLike) -> float:
    """Signed volume enclosed by a triangle mesh (divergence theorem).

    Parameters
    ----------
    vertices : array_like of shape (n, 3)
    faces : array_like of shape (m, 3), int

    Returns
    -------
    float
        Positive when a closed surface's faces are counter-clockwise seen from outside.
        For an open surface it is the volume of the cone from the origin, still a usable
        sign test when the opening is small.
    """
    v, f = _check_mesh(vertices, faces)
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    centre = v[np.unique(f)].mean(0)  # translation invariance for open surfaces
    a, b, c = a - centre, b - centre, c - centre
    return float(np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6.0)


def crop_box_from_points(
    points: npt.ArrayLike, *, percentile: float = 1.0, margin: float = 0.05
) -> np.ndarray:
    """A robust axis-aligned box around points (e.g. the sparse SfM points of the object).

    Parameters
    ----------
    points : array_like of shape (n, 3)
    percentile : float
        The box spans the ``percentile`` to ``100 - percentile`` percentiles per axis.
    margin : float
        Added on every side, as a fraction of the box's diagonal.

    Returns
    -------
    ndarray of shape (2, 3)
        ``[min, max]`` corners.
    """
    p = np.asarray(points, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3 or len(p) < 1:
        raise ValueError(f"points.shape={p.shape} but expected (n, 3) with n >= 1")
    p = p[np.isfinite(p).all(axis=1)]
    if len(p) == 0:
        raise ValueError("points hold no finite row")
    if not 0.0 <= percentile < 50.0:
        raise ValueError(f"{percentile=} but expected in [0, 50)")
    lo = np.percentile(p, percentile, axis=0)
    hi = np.percentile(p, 100.0 - percentile, axis=0)
    pad = margin * float(np.linalg.norm(hi - lo))
    return np.stack([lo - pad, hi + pad])


def _keep_vertices(v: np.ndarray, f: np.ndarray, keep: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Faces whose three vertices are kept; vertices renumbered, unreferenced ones dropped."""
    faces = f[keep[f].all(axis=1)]
    used = np.zeros(len(v), dtype=bool)
    used[faces.ravel()] = True
    remap = np.cumsum(used) - 1
    return v[used], remap[faces]


def _drop_degenerate(v: np.ndarray, f: np.ndarray, rel_area: float = 1e-9) -> np.ndarray:
    """Faces with three distinct vertices and an area above ``rel_area`` x the median area."""
    distinct = (f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 0] != f[:, 2])
    area = 0.5 * np.linalg.norm(np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]]), axis=1)
    median = float(np.median(area[distinct])) if distinct.any() else 0.0
    return np.asarray(f[distinct & (area > rel_area * median)])


def _crop(v: np.ndarray, f: np.ndarray, crop: CropSpec) -> tuple[np.ndarray, np.ndarray]:
    if callable(crop):
        keep = np.asarray(crop(v), dtype=bool)
        if keep.shape != (len(v),):
            raise ValueError(
                f"the crop function returned shape {keep.shape} but expected ({len(v)},)"
            )
    else:
        box = np.asarray(crop, dtype=np.float64)
        if box.shape != (2, 3) or not np.isfinite(box).all() or (box[0] > box[1]).any():
            raise ValueError(
                f"crop_box of shape {box.shape} but expected (2, 3) [min, max] corners"
            )
        keep = ((v >= box[0]) & (v <= box[1])).all(axis=1)
    return _keep_vertices(v, f, keep)


def _vertex_rings(n: int, f: np.ndarray) -> sp.csr_matrix:
    """Symmetric vertex adjacency (n, n) from the face edges."""
    return vertex_adjacency(f, n)


def _fix_spikes(
    v: np.ndarray, f: np.ndarray, factor: float, iterations: int
) -> tuple[np.ndarray, int]:
    """Move spike vertices to the centroid of their one-ring; returns (vertices, count)."""
    if factor <= 0 or iterations <= 0:
        return v, 0
    v = v.copy()
    adj = _vertex_rings(len(v), f)
    degree = np.asarray(adj.sum(axis=1)).ravel()
    has_ring = degree >= 3
    total = 0
    for _ in range(iterations):
        centroid = np.zeros_like(v)
        centroid[has_ring] = (adj @ v)[has_ring] / degree[has_ring, None]
        offset = np.linalg.norm(v - centroid, axis=1)
        # ring radius: mean distance of the neighbours to their centroid
        sq = adj @ (v**2).sum(1)
        mean_sq = np.zeros(len(v))
        mean_sq[has_ring] = sq[has_ring] / degree[has_ring]
        radius = np.sqrt(np.maximum(mean_sq - (centroid**2).sum(1), 0.0))
        spikes = has_ring & (offset > factor * np.maximum(radius, 1e-300))
        if not spikes.any():
            break
        v[spikes] = centroid[spikes]
        total += int(spikes.sum())
    return v, total


def _orient_outward(v: np.ndarray, f: np.ndarray) -> tuple[np.ndarray, int]:
    """Flip every connected component whose signed volume is negative."""
    n_comp, labels = connected_components(_vertex_rings(len(v), f), directed=False)
    face_label = labels[f[:, 0]]
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    flipped = 0
    out = f.copy()
    for comp in range(n_comp):
        sel = face_label == comp
        if not sel.any():
            continue
        centre = v[np.unique(f[sel])].mean(0)
        vol = np.einsum(
            "ij,ij->i", a[sel] - centre, np.cross(b[sel] - centre, c[sel] - centre)
        ).sum()
        if vol < 0:
            out[sel] = out[sel][:, ::-1]
            flipped += 1
    return out, flipped


# --------------------------------------------------------------------------------------------
# pymeshlab plumbing
# --------------------------------------------------------------------------------------------


def _meshset(v: np.ndarray, f: np.ndarray) -> pymeshlab.MeshSet:
    ms = pymeshlab.MeshSet()
    ms.add_mesh(pymeshlab.Mesh(vertex_matrix=v, face_matrix=f.astype(np.int32)))
    return ms


def _arrays(ms: pymeshlab.MeshSet) -> tuple[np.ndarray, np.ndarray]:
    m = ms.current_mesh()
    return (
        np.asarray(m.vertex_matrix(), dtype=np.float64),
        np.asarray(m.face_matrix(), dtype=np.int64).reshape(-1, 3),
    )


class _Steps:
    """Records vertex and face counts and seconds after each step."""

    def __init__(self, report: CleanReport) -> None:
        self.report = report
        self.t = time.perf_counter()
        self.prefix = ""

    def done(self, name: str, n_vertices: int, n_faces: int, **extra: Any) -> None:
        now = time.perf_counter()
        entry = {
            "step": name,
            "vertices": int(n_vertices),
            "faces": int(n_faces),
            "seconds": round(now - self.t, 4),
            **extra,
        }
        self.report.steps.append(entry)
        log.debug("mesh clean: %s", entry)
        self.t = now

    def ms(self, name: str, ms: pymeshlab.MeshSet, **extra: Any) -> None:
        m = ms.current_mesh()
        self.done(self.prefix + name, m.vertex_number(), m.face_number(), **extra)


def _pymeshlab_clean(
    ms: pymeshlab.MeshSet, steps: _Steps, options: MeshCleanOptions, prefix: str = ""
) -> None:
    def faces() -> int:
        return int(ms.current_mesh().face_number())

    def vertices() -> int:
        return int(ms.current_mesh().vertex_number())

    steps.prefix = prefix
    nv = vertices()
    ms.meshing_remove_duplicate_vertices()
    steps.ms("remove_duplicate_vertices", ms, removed_vertices=nv - vertices())
    nf = faces()
    ms.meshing_remove_duplicate_faces()
    steps.ms("remove_duplicate_faces", ms, removed_faces=nf - faces())
    nf = faces()
    ms.meshing_remove_null_faces()
    steps.ms("remove_zero_area_faces", ms, removed_faces=nf - faces())
    nf = faces()
    ms.meshing_repair_non_manifold_edges(method="Remove Faces")
    steps.ms("repair_non_manifold_edges", ms, removed_faces=nf - faces())
    nv = vertices()
    ms.meshing_repair_non_manifold_vertices()
    steps.ms("repair_non_manifold_vertices", ms, added_vertices=vertices() - nv)
    nv = vertices()
    ms.meshing_remove_unreferenced_vertices()
    steps.ms("remove_unreferenced_vertices", ms, removed_vertices=nv - vertices())
    if options.min_component_fraction > 0:
        v, f = _arrays(ms)
        n_comp, labels = connected_components(_vertex_rings(len(v), f), directed=False)
        sizes = np.bincount(labels[f[:, 0]], minlength=n_comp)
        keep_comp = sizes >= options.min_component_fraction * sizes.max()
        if not keep_comp.all():
            v, f = _keep_vertices(v, f, keep_comp[labels])
            ms.clear()
            ms.add_mesh(pymeshlab.Mesh(vertex_matrix=v, face_matrix=f.astype(np.int32)))
        steps.ms(
            "remove_small_components",
            ms,
            components=int((sizes > 0).sum()),
            removed_components=int((~keep_comp & (sizes > 0)).sum()),
        )
    steps.prefix = ""


def _close_holes(ms: pymeshlab.MeshSet, steps: _Steps, max_hole_edges: int) -> None:
    before = int(ms.get_topological_measures()["number_holes"])
    nf = int(ms.current_mesh().face_number())
    error = None
    if before == 0:
        steps.ms("close_holes", ms, holes_before=0, holes_closed=0, added_faces=0)
        return
    try:
        ms.meshing_close_holes(maxholesize=max_hole_edges, selfintersection=False)
    except pymeshlab.PyMeshLabException as err:  # needs a 2-manifold mesh
        error = str(err)
        log.warning("mesh clean: closing holes failed: %s", err)
    after = int(ms.get_topological_measures()["number_holes"])
    steps.ms(
        "close_holes",
        ms,
        holes_before=before,
        holes_closed=before - after,
        added_faces=int(ms.current_mesh().face_number()) - nf,
        **({"error": error} if error else {}),
    )


# --------------------------------------------------------------------------------------------
# Public kernels
# --------------------------------------------------------------------------------------------


def clean_mesh(
    vertices: npt.ArrayLike,
    faces: npt.ArrayLike,
    *,
    crop_box: CropSpec = None,
    crop_points: npt.ArrayLike | None = None,
    options: MeshCleanOptions | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, CleanReport]:
    """Crop, clean, simplify and orient a raw reconstructed surface.

    Parameters
    ----------
    vertices : array_like of shape (n, 3)
    faces : array_like of shape (m, 3), int
    crop_box : array_like of shape (2, 3) or callable, optional
        ``[min, max]`` corners of an axis-aligned box, or a function of the vertices
        (n, 3) returning a bool mask (n,) of the vertices to keep. Faces with a vertex outside
        are removed.
    crop_points : array_like of shape (k, 3), optional
        Points on the object (the sparse SfM points); used when ``crop_box`` is None to build
        the box with :func:`crop_box_from_points` and the options' percentile and margin.
    options : MeshCleanOptions, optional

    Returns
    -------
    vertices : ndarray of shape (n', 3), float64
    faces : ndarray of shape (m', 3), int64
        Consistently oriented, counter-clockwise seen from outside.
    normals : ndarray of shape (n', 3), float64
        Area-weighted unit vertex normals (:func:`relight.mesh.vertex_normals`).
    report : CleanReport

    Raises
    ------
    ValueError
        For arrays of the wrong shape, NaN/Inf vertices, face indices out of range, no faces,
        or nothing left after cropping or cleaning.
    TypeError
        For non-numeric vertices or non-integer faces.

    Notes
    -----
    Order: crop; remove degenerate faces (a repeated vertex, or an area below 1e-9 of the
    median); remove duplicate vertices and faces, zero-area faces, non-manifold edges
    (their faces) and vertices (split), unreferenced vertices; drop components smaller than
    ``min_component_fraction`` of the largest; move spike vertices onto their one-ring
    centroid; close holes up to ``max_hole_edges``; simplify to ``vertex_budget`` vertices
    (fast-simplification, quadric error metrics, Garland & Heckbert 1997); repeat the cleanup
    (simplification can fold or pinch); orient faces coherently (pymeshlab) and flip each
    component whose signed volume is negative.
    """
    opts = options if options is not None else MeshCleanOptions()
    start = time.perf_counter()
    v, f = _check_mesh(vertices, faces)
    report = CleanReport(input_vertices=len(v), input_faces=len(f))
    steps = _Steps(report)
    steps.done("input", len(v), len(f))

    box = crop_box
    if box is None and crop_points is not None:
        box = crop_box_from_points(
            crop_points, percentile=opts.crop_percentile, margin=opts.crop_margin
        )
    if box is not None:
        v, f = _crop(v, f, box)
        steps.done("crop", len(v), len(f))
        if len(f) == 0:
            raise ValueError(
                f"no face is left after cropping ({report.input_faces} faces in, box "
                f"{np.asarray(box).tolist() if not callable(box) else 'from a function'})"
            )

    n_faces = len(f)
    f = _drop_degenerate(v, f)
    steps.done("remove_degenerate_faces", len(v), len(f), removed_faces=n_faces - len(f))
    if len(f) == 0:
        raise ValueError(f"every face is degenerate ({report.input_faces} faces in)")
    ms = _meshset(v, f)
    _pymeshlab_clean(ms, steps, opts)
    v, f = _arrays(ms)
    if len(f) == 0:
        raise ValueError(f"no face is left after cleaning ({report.input_faces} faces in)")
    v, n_spikes = _fix_spikes(v, f, opts.spike_factor, opts.spike_iterations)
    steps.done("fix_spikes", len(v), len(f), spikes=n_spikes)
    ms = _meshset(v, f)
    if opts.max_hole_edges > 0:
        _close_holes(ms, steps, opts.max_hole_edges)

    v, f = _arrays(ms)
    if len(v) > opts.vertex_budget:
        # fast-simplification counts triangles; a closed mesh has about 2 faces per vertex.
        target = 1.0 - opts.vertex_budget / len(v)
        v2, f2 = fast_simplification.simplify(
            v, f.astype(np.int32), target_reduction=target, agg=opts.simplify_aggressiveness
        )
        v, f = np.asarray(v2, dtype=np.float64), np.asarray(f2, dtype=np.int64)
        # the collapse may overshoot or undershoot a little: tighten until within budget
        for _ in range(3):
            used = np.unique(f)
            if len(used) <= opts.vertex_budget:
                break
            v2, f2 = fast_simplification.simplify(
                v,
                f.astype(np.int32),
                target_reduction=1.0 - 0.98 * opts.vertex_budget / len(used),
                agg=opts.simplify_aggressiveness,
            )
            v, f = np.asarray(v2, dtype=np.float64), np.asarray(f2, dtype=np.int64)
        steps.done("simplify", len(v), len(f), budget=opts.vertex_budget)
        ms = _meshset(v, f)
        _pymeshlab_clean(ms, steps, opts, prefix="after_simplify:")

    ms.meshing_re_orient_faces_coherently()
    v, f = _arrays(ms)
    f, flipped = _orient_outward(v, f)
    steps.done("orient_outward", len(v), len(f), flipped_components=flipped)
    if len(f) == 0:
        raise ValueError(f"no face is left after cleaning ({report.input_faces} faces in)")

    normals, _valid = vertex_normals(v, f)
    report.output_vertices, report.output_faces = len(v), len(f)
    topo = _meshset(v, f).get_topological_measures()
    report.topology = {k: (bool(x) if isinstance(x, bool) else int(x)) for k, x in topo.items()}
    report.signed_volume = signed_volume(v, f)
    report.seconds = round(time.perf_counter() - start, 4)
    log.info(
        "mesh clean: %d -> %d vertices, %d -> %d faces, %d holes, %d components in %.1f s",
        report.input_vertices,
        report.output_vertices,
        report.input_faces,
        report.output_faces,
        report.topology.get("number_holes", -1),
        report.topology.get("connected_components_number", -1),
        report.seconds,
    )
    return v, f, normals, report


def trim_by_density(
    vertices: npt.ArrayLike, faces: npt.ArrayLike, densities: npt.ArrayLike, quantile: float
) -> tuple[np.ndarray, np.ndarray]:
    """Remove the low-density vertices of a Poisson surface (its hallucinated skirt).

    Parameters
    ----------
    vertices : array_like of shape (n, 3)
    faces : array_like of shape (m, 3), int
    densities : array_like of shape (n,)
        Per-vertex sample density (screened Poisson's depth/density attribute).
    quantile : float in [0, 1)
        Vertices below this quantile of the densities are removed, with their faces.

    Returns
    -------
    vertices : ndarray of shape (n', 3)
    faces : ndarray of shape (m', 3), int64
        Renumbered; unreferenced vertices dropped.
    """
    v, f = _check_mesh(vertices, faces)
    d = np.asarray(densities, dtype=np.float64)
    if d.shape != (len(v),):
        raise ValueError(f"densities.shape={d.shape} but expected ({len(v)},) like vertices")
    if not 0.0 <= quantile < 1.0:
        raise ValueError(f"{quantile=} but expected in [0, 1)")
    finite = np.isfinite(d)
    level = np.quantile(d[finite], quantile) if finite.any() else -np.inf
    return _keep_vertices(v, f, finite & (d >= level))


def poisson_surface(
    points: npt.ArrayLike,
    normals: npt.ArrayLike,
    *,
    depth: int = 10,
    samples_per_node: float = 1.5,
    point_weight: float = 4.0,
    threads: int = 2,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Screened Poisson surface reconstruction (Kazhdan & Hoppe 2013) through pymeshlab, on CPU.

    Parameters
    ----------
    points : array_like of shape (n, 3)
    normals : array_like of shape (n, 3)
        Oriented (outward) normals of the points.
    depth : int
        Octree depth (resolution 2^depth over the bounding cube).
    samples_per_node : float
        Minimum points per octree node (larger is smoother, for noisy points).
    point_weight : float
        Screening weight: how strongly the surface interpolates the points.
    threads : int

    Returns
    -------
    vertices : ndarray of shape (k, 3)
    faces : ndarray of shape (l, 3), int64
    densities : ndarray of shape (k,)
        Per-vertex density (pymeshlab's vertex quality), for :func:`trim_by_density`.

    Notes
    -----
    Slow on this kind of machine: 300K points at depth 8 took 342 s wall (127 s CPU) on a
    shared 2-core machine. ``pycolmap.poisson_meshing`` (num_threads=1) is the faster CPU path
    for the workflow; this function is for small clouds and tests.
    """
    p = np.asarray(points, dtype=np.float64)
    n = np.asarray(normals, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3 or len(p) < 10 or n.shape != p.shape:
        raise ValueError(
            f"points.shape={p.shape} and normals.shape={n.shape} but expected equal (n, 3), n >= 10"
        )
    if not (np.isfinite(p).all() and np.isfinite(n).all()):
        raise ValueError("points or normals hold NaN or Inf")
    if not 1 <= depth <= 16:
        raise ValueError(f"{depth=} but expected in [1, 16]")
    ms = pymeshlab.MeshSet()
    ms.add_mesh(pymeshlab.Mesh(vertex_matrix=p, v_normals_matrix=n))
    ms.generate_surface_reconstruction_screened_poisson(
        depth=depth,
        samplespernode=samples_per_node,
        pointweight=point_weight,
        threads=threads,
        preclean=True,
    )
    m = ms.current_mesh()
    v = np.asarray(m.vertex_matrix(), dtype=np.float64)
    f = np.asarray(m.face_matrix(), dtype=np.int64).reshape(-1, 3)
    dens = (
        np.asarray(m.vertex_scalar_array(), dtype=np.float64)
        if m.has_vertex_scalar()
        else np.ones(len(v))
    )
    return v, f, dens
