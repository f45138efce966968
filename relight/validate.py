"""The forward model against Mitsuba 3: the same mesh, materials, camera and light.

Used by ``tests/test_render.py`` (one resolution per material) and ``bench/forward_model.py``
(the sweep over resolutions). Mitsuba renders direct light with shadows (no interreflection)
with the project's Lafortune BSDF plugin; ours integrates the same environment map on the
octahedral map with per-vertex visibility.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from relight import sphere
from relight.brdf import BRDFBasis, Lambert, Phong
from relight.cameras import View
from relight.mesh import Mesh, make_mesh
from relight.metrics import psnr_hdr, psnr_ldr
from relight.raycast import RayCaster
from relight.render import RenderOptions, envmap_radiance, rasterize
from relight.synthetic import (
    _cameras,
    _normalise_geometry,
    mitsuba_scene,
    procedural_mesh,
    render,
    trace_hits,
    trace_radiance,
    vertex_targets,
)
from relight.visibility import VisibilityOptions, compute_visibility

__all__ = ["MATERIALS", "ComparisonResult", "compare_with_mitsuba", "validation_object"]

#: name -> (albedo, lobe weights for exponents (50, 500))
MATERIALS: dict[str, tuple[float, tuple[float, float]]] = {
    "diffuse": (0.6, (0.0, 0.0)),
    "glossy": (0.25, (0.5, 0.0)),
    "specular": (0.25, (0.0, 0.5)),
}
EXPONENTS = (50.0, 500.0)


@dataclass
class ComparisonResult:
    material: str
    resolution: int
    n_vertices: int
    psnr_h_vertices: float
    psnr_l_vertices: float
    psnr_h_image: float
    reference_noise: float
    seconds: dict[str, float] = field(default_factory=dict)


def validation_object(subdivisions: int = 5, seed: int = 0) -> Mesh:
    """The procedural test object (a displaced sphere that shadows itself), unit radius."""
    v, f = procedural_mesh(subdivisions, seed)
    return make_mesh(_normalise_geometry(v, "z"), f, source="test object")


def _basis() -> BRDFBasis:
    return BRDFBasis(lobes=(Lambert(), Phong(EXPONENTS[0]), Phong(EXPONENTS[1])))


def compare_with_mitsuba(
    mesh: Mesh,
    view: View,
    envmap: np.ndarray,
    material: str,
    resolution: int,
    *,
    visibility_supersample: int = 2,
    slice_supersample: int = 2,
    reference_spp: int = 512,
    image_spp: int = 256,
    seed: int = 0,
) -> ComparisonResult:
    """Radiance of the visible vertices, ours against Mitsuba's, and the same for the image.

    Vertices count as visible when they face the camera and Mitsuba's ray from the camera hits
    the surface at them (not something in front).
    """
    if material not in MATERIALS:
        raise ValueError(f"{material=} but expected one of {sorted(MATERIALS)}")
    albedo_value, lobes = MATERIALS[material]
    n = mesh.n_vertices
    albedo = np.full((n, 3), albedo_value)
    lobe_weights = np.tile(np.asarray(lobes), (n, 1))
    seconds: dict[str, float] = {}
    scene = mitsuba_scene(mesh, albedo, lobe_weights, EXPONENTS, envmap, view, spp=image_spp)

    ids = np.nonzero(mesh.valid)[0]
    to_cam = view.centre - mesh.vertices[ids]
    facing = np.einsum("ij,ij->i", to_cam, mesh.normals[ids]) > 0
    ids = ids[facing]
    targets = vertex_targets(mesh, ids)
    origins = np.broadcast_to(view.centre, targets.shape)
    t = trace_hits(scene, origins, targets)
    dist = np.linalg.norm(targets - view.centre, axis=1)
    ids = ids[np.abs(t - dist) < 1e-3 * mesh.diagonal]
    t0 = time.perf_counter()
    ref, ref_err = trace_radiance(
        scene,
        np.broadcast_to(view.centre, (len(ids), 3)),
        vertex_targets(mesh, ids),
        spp=reference_spp,
        seed=seed,
    )
    seconds["mitsuba_vertices"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    vis = compute_visibility(
        mesh.vertices,
        mesh.faces,
        mesh.normals,
        mesh.valid,
        VisibilityOptions(resolution=resolution, supersample=visibility_supersample),
    )
    seconds["visibility"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    light = sphere.latlong_to_oct(envmap, resolution, ss=4)
    views = view.centre - mesh.vertices[ids]
    views /= np.linalg.norm(views, axis=1, keepdims=True)
    weights = np.zeros((len(ids), 3, 3), np.float32)
    weights[:, 0, :] = albedo_value
    weights[:, 1, :] = lobes[0]
    weights[:, 2, :] = lobes[1]
    ours = envmap_radiance(
        mesh.normals[ids],
        views,
        vis.fraction(ids),
        weights,
        light,
        _basis(),
        RenderOptions(supersample=slice_supersample),
    )
    seconds["ours_vertices"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    image_ref = render(scene, seed=seed + 1)
    seconds["mitsuba_image"] = time.perf_counter() - t0
    all_views = view.centre - mesh.vertices
    all_views /= np.linalg.norm(all_views, axis=1, keepdims=True)
    facing_all = np.nonzero(mesh.valid & (np.einsum("ij,ij->i", all_views, mesh.normals) > 0))[0]
    w_all = np.zeros((len(facing_all), 3, 3), np.float32)
    w_all[:, 0, :], w_all[:, 1, :], w_all[:, 2, :] = albedo_value, lobes[0], lobes[1]
    per_vertex = np.zeros((n, 3))
    per_vertex[facing_all] = envmap_radiance(
        mesh.normals[facing_all],
        all_views[facing_all],
        vis.fraction(facing_all),
        w_all,
        light,
        _basis(),
        RenderOptions(supersample=slice_supersample),
    )
    image, coverage = rasterize(mesh, view, per_vertex, RayCaster(mesh.vertices, mesh.faces))
    inside = coverage >= 1.0  # pixels fully on the object
    return ComparisonResult(
        material=material,
        resolution=resolution,
        n_vertices=len(ids),
        psnr_h_vertices=psnr_hdr(ours, ref),
        psnr_l_vertices=psnr_ldr(ours, ref),
        psnr_h_image=psnr_hdr(image, image_ref, inside),
        reference_noise=float(np.median(ref_err / np.maximum(ref, 1e-6))),
        seconds=seconds,
    )


def default_view(width: int = 256, height: int = 256, seed: int = 0) -> View:
    """A camera of the synthetic generator looking at the unit-radius test object."""
    from relight.synthetic import SyntheticOptions

    rng: Any = np.random.default_rng(seed)
    return _cameras(SyntheticOptions(n_photos=1, width=width, height=height), rng)[0]
