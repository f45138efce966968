"""The forward model: per-vertex radiance under an environment map or a point light, and images.

For a vertex x seen from direction w_o, with reflectance sum_b w_b f_b (a basis of BRDFs with
per-vertex RGB weights), the model's radiance under a distant environment map L is

    B = sum_b w_b sum_k tau_b[k] V_x[k] L[k],

summed over the texels k of an n x n world-frame octahedral map, where
tau_b[k] = integral over texel k of f_b(w, w_o) max(0, n_x . w) dw (evaluated directly in the
world frame by :func:`relight.brdf.world_slices`, solid angle folded in), V_x the vertex's
fractional visibility (:mod:`relight.visibility`) and L the texel-mean radiance of the map
(:func:`relight.sphere.latlong_to_oct`). Under a point or directional light the integral
collapses to one direction, and visibility is one shadow ray.

Images are made by ray casting the mesh through every pixel (supersampled) and interpolating the
per-vertex radiance barycentrically, the way the photos' pixels average the surface.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from relight import sphere
from relight.brdf import BRDFBasis, world_slices
from relight.cameras import View
from relight.mesh import Mesh
from relight.raycast import RayCaster
from relight.visibility import Visibility

__all__ = [
    "RenderOptions",
    "envmap_radiance",
    "point_light_radiance",
    "rasterize",
    "render_image",
    "write_render",
]

log = logging.getLogger(__name__)


@dataclass(kw_only=True)
class RenderOptions:
    """Quadrature of the forward model.

    Attributes
    ----------
    supersample : int
        Sub-texels per texel side for the BRDF slices (narrow lobes are refined further around
        their peak by ``world_slices``).
    chunk : int
        Samples evaluated at once (memory: chunk x n_lobes x n^2 float32).
    """

    supersample: int = 2
    chunk: int = 2048

    def __post_init__(self) -> None:
        if self.supersample < 1 or self.chunk < 1:
            raise ValueError(f"{self.supersample=} and {self.chunk=} must be >= 1")


def _check_weights(weights: np.ndarray, k: int, n_lobes: int) -> np.ndarray:
    weights = np.asarray(weights, dtype=np.float32)
    if weights.shape != (k, n_lobes, 3):
        raise ValueError(
            f"{weights.shape=} but expected ({k}, {n_lobes}, 3): "
            "RGB weight of every basis BRDF for every sample"
        )
    return weights


def envmap_radiance(
    normals: np.ndarray,
    views: np.ndarray,
    visibility: np.ndarray,
    weights: np.ndarray,
    light: np.ndarray,
    basis: BRDFBasis,
    options: RenderOptions | None = None,
) -> np.ndarray:
    """Radiance towards ``views`` under a distant environment map.

    Parameters
    ----------
    normals : ndarray of shape (k, 3)
        Unit normals (world frame).
    views : ndarray of shape (k, 3)
        Unit directions from the surface towards the viewer (world frame).
    visibility : ndarray of shape (k, n, n)
        Visible fraction of each texel of the world octahedral map.
    weights : ndarray of shape (k, n_lobes, 3)
        RGB weight of each basis BRDF.
    light : ndarray of shape (n, n, 3)
        Texel-mean radiance of the environment on the world octahedral map.
    basis : BRDFBasis
    options : RenderOptions, optional

    Returns
    -------
    radiance : ndarray of shape (k, 3), float64
    """
    options = options or RenderOptions()
    normals = np.asarray(normals, dtype=np.float64)
    views = np.asarray(views, dtype=np.float64)
    k = len(normals)
    if normals.shape != (k, 3) or views.shape != (k, 3):
        raise ValueError(f"{normals.shape=} and {views.shape=} but expected (k, 3) each")
    light = np.asarray(light, dtype=np.float32)
    if light.ndim != 3 or light.shape[0] != light.shape[1] or light.shape[2] != 3:
        raise ValueError(f"{light.shape=} but expected (n, n, 3)")
    n = light.shape[0]
    if visibility.shape != (k, n, n):
        raise ValueError(f"{visibility.shape=} but expected ({k}, {n}, {n}) to match the light")
    n_lobes = len(basis.lobes)
    weights = _check_weights(weights, k, n_lobes)
    out = np.zeros((k, 3))
    flat_light = light.reshape(n * n, 3)
    for start in range(0, k, options.chunk):
        sl = slice(start, min(k, start + options.chunk))
        tau = world_slices(basis, normals[sl], views[sl], n, ss=options.supersample)
        rows = tau * np.asarray(visibility[sl], dtype=np.float32)[:, None]  # (c, B, n, n)
        per_lobe = rows.reshape(len(rows), n_lobes, n * n) @ flat_light  # (c, B, 3)
        out[sl] = np.einsum("cbl,cbl->cl", per_lobe, weights[sl])
    return out


def point_light_radiance(
    points: np.ndarray,
    normals: np.ndarray,
    views: np.ndarray,
    weights: np.ndarray,
    basis: BRDFBasis,
    caster: RayCaster,
    *,
    position: np.ndarray | None = None,
    direction: np.ndarray | None = None,
    intensity: np.ndarray | float = 1.0,
    offset: float = 1e-4,
) -> np.ndarray:
    """Radiance towards ``views`` under one point light or one distant (directional) light.

    Exactly one of ``position`` (a point light of ``intensity`` W/sr, falling off as 1/r^2) or
    ``direction`` (towards a distant light of irradiance ``intensity`` at normal incidence) is
    given. Shadows are one ray per point, from ``offset`` along the normal.

    Returns
    -------
    radiance : ndarray of shape (k, 3)
    """
    if (position is None) == (direction is None):
        raise ValueError("give exactly one of position (point light) or direction (distant)")
    points = np.asarray(points, dtype=np.float64)
    normals = np.asarray(normals, dtype=np.float64)
    views = np.asarray(views, dtype=np.float64)
    k = len(points)
    weights = _check_weights(weights, k, len(basis.lobes))
    if position is not None:
        to_light = np.asarray(position, dtype=np.float64)[None, :] - points
        dist = np.linalg.norm(to_light, axis=1)
        wi = to_light / np.maximum(dist, 1e-300)[:, None]
        falloff = 1.0 / np.maximum(dist, 1e-300) ** 2
    else:
        d = np.asarray(direction, dtype=np.float64)
        wi = np.broadcast_to(d / np.linalg.norm(d), points.shape)
        dist = np.full(k, np.inf)
        falloff = np.ones(k)
    cos_i = np.einsum("ij,ij->i", wi, normals)
    lit = cos_i > 0
    origins = points + offset * normals
    blocked = np.zeros(k, dtype=bool)
    if lit.any():
        blocked[lit] = caster.occluded(origins[lit], wi[lit], tfar=dist[lit])
    frames, _ = sphere.local_frames(normals)
    wi_local = np.einsum("kij,kj->ki", frames, wi)
    wo_local = np.einsum("kij,kj->ki", frames, views)
    f = basis.eval(wi_local, wo_local)  # (k, n_lobes)
    value = np.einsum("kb,kbc->kc", f, weights)
    scale = np.where(lit & ~blocked, np.maximum(cos_i, 0.0) * falloff, 0.0)
    return np.asarray(value * scale[:, None] * np.asarray(intensity, dtype=np.float64))


def rasterize(
    mesh: Mesh, view: View, values: np.ndarray, caster: RayCaster, supersample: int = 2
) -> tuple[np.ndarray, np.ndarray]:
    """Per-vertex values seen through a camera: barycentric interpolation at the ray hits.

    Parameters
    ----------
    mesh : Mesh
    view : View
    values : ndarray of shape (n_vertices, c)
    caster : RayCaster
        Built on ``mesh``.
    supersample : int
        ss x ss rays per pixel, averaged (the mesh's coverage of the pixel weights the result).

    Returns
    -------
    image : ndarray of shape (h, w, c), float32
        Mean over the pixel's rays that hit the mesh (0 where none does). A position the
        camera model has no ray through (beyond a radial distortion's fold,
        :meth:`View.pixel_rays`) hits nothing.
    coverage : ndarray of shape (h, w), float32
        Fraction of the pixel's rays that hit the mesh.
    """
    values = np.asarray(values, dtype=np.float64)
    if values.ndim != 2 or len(values) != mesh.n_vertices:
        raise ValueError(f"{values.shape=} but expected ({mesh.n_vertices}, c)")
    w, h = view.width, view.height
    offs = (np.arange(supersample) + 0.5) / supersample
    uu, vv = np.meshgrid(
        (np.arange(w)[:, None] + offs).ravel(), (np.arange(h)[:, None] + offs).ravel()
    )
    dirs = view.pixel_rays(np.stack([uu.ravel(), vv.ravel()], 1))
    origins = np.broadcast_to(view.centre, dirs.shape)
    # Positions the camera model has no ray through (beyond a distortion's fold) see nothing.
    has_ray = np.isfinite(dirs).all(axis=1)
    t = np.full(len(dirs), np.inf)
    face = np.full(len(dirs), -1, dtype=np.int64)
    if has_ray.all():
        t, face = caster.first_hit(origins, dirs)
    elif has_ray.any():
        t[has_ray], face[has_ray] = caster.first_hit(origins[has_ray], dirs[has_ray])
    hit = face >= 0
    acc = np.zeros((len(dirs), values.shape[1]))
    if hit.any():
        p = origins[hit] + t[hit, None] * dirs[hit]
        tri = mesh.faces[face[hit]]
        a, b, c = (mesh.vertices[tri[:, i]] for i in range(3))
        n = np.cross(b - a, c - a)
        area = np.einsum("ij,ij->i", n, n)
        wb = np.einsum("ij,ij->i", np.cross(p - a, c - a), n) / area
        wc = np.einsum("ij,ij->i", np.cross(b - a, p - a), n) / area
        wa = 1.0 - wb - wc
        bary = np.clip(np.stack([wa, wb, wc], 1), 0.0, 1.0)
        bary /= bary.sum(1, keepdims=True)
        acc[hit] = np.einsum("kt,ktc->kc", bary, values[tri])
    ss2 = supersample * supersample
    acc = acc.reshape(h, supersample, w, supersample, -1).sum(axis=(1, 3))
    count = hit.reshape(h, supersample, w, supersample).sum(axis=(1, 3)).astype(np.float64)
    image = np.where(count[..., None] > 0, acc / np.maximum(count, 1)[..., None], 0.0)
    return image.astype(np.float32), (count / ss2).astype(np.float32)


def render_image(
    mesh: Mesh,
    view: View,
    weights: np.ndarray,
    basis: BRDFBasis,
    *,
    envmap: np.ndarray | None = None,
    light: np.ndarray | None = None,
    visibility: Visibility | None = None,
    resolution: int = 32,
    point_light: np.ndarray | None = None,
    light_direction: np.ndarray | None = None,
    intensity: float = 1.0,
    options: RenderOptions | None = None,
    caster: RayCaster | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Render the mesh with per-vertex reflectance from a camera.

    Parameters
    ----------
    mesh : Mesh
    view : View
    weights : ndarray of shape (n_vertices, n_lobes, 3)
        Per-vertex RGB weights of the basis BRDFs.
    basis : BRDFBasis
    envmap : ndarray of shape (h, 2h, 3), optional
        Linear lat-long environment map (project convention); with ``visibility``.
    light : ndarray of shape (resolution, resolution, 3), optional
        The environment as a world-frame octahedral map of texel means instead (e.g. a
        photo's estimated lighting); with ``visibility``.
    visibility : Visibility, optional
        Per-vertex visibility at ``resolution`` (required with ``envmap``).
    resolution : int
        Side of the octahedral map the environment is integrated on.
    point_light, light_direction : ndarray of shape (3,), optional
        A point light's position, or the direction towards a distant light.
    intensity : float
    options : RenderOptions, optional
    caster : RayCaster, optional

    Returns
    -------
    image : ndarray of shape (h, w, 3), float32
        Linear radiance.
    coverage : ndarray of shape (h, w), float32
    vertex_radiance : ndarray of shape (n_vertices, 3)
        Radiance of every vertex towards the camera (0 for those facing away).
    """
    caster = caster or RayCaster(mesh.vertices, mesh.faces)
    to_cam = view.centre[None, :] - mesh.vertices
    views = to_cam / np.linalg.norm(to_cam, axis=1, keepdims=True)
    facing = mesh.valid & (np.einsum("ij,ij->i", views, mesh.normals) > 0)
    idx = np.nonzero(facing)[0]
    radiance = np.zeros((mesh.n_vertices, 3))
    if envmap is not None or light is not None:
        if visibility is None or visibility.resolution != resolution:
            raise ValueError(f"an environment map needs visibility at resolution {resolution}")
        if light is None:
            assert envmap is not None
            light = sphere.latlong_to_oct(envmap, resolution, ss=4)
        elif light.shape != (resolution, resolution, 3):
            raise ValueError(f"{light.shape=} but expected ({resolution}, {resolution}, 3)")
        radiance[idx] = envmap_radiance(
            mesh.normals[idx],
            views[idx],
            visibility.fraction(idx),
            weights[idx],
            light,
            basis,
            options,
        )
    elif point_light is not None or light_direction is not None:
        radiance[idx] = point_light_radiance(
            mesh.vertices[idx],
            mesh.normals[idx],
            views[idx],
            weights[idx],
            basis,
            caster,
            position=point_light,
            direction=light_direction,
            intensity=intensity,
            offset=1e-4 * mesh.diagonal,
        )
    else:
        raise ValueError("give an environment map, a point light or a light direction")
    image, coverage = rasterize(mesh, view, radiance, caster)
    return image, coverage, radiance


def write_render(
    path_exr: str | Path, path_png: str | Path, image: np.ndarray, exposure: float = 1.0
) -> None:
    """Write a render as linear EXR and as an sRGB PNG (``exposure`` applied, clipped)."""
    from relight.imageio import write_exr, write_png
    from relight.linearise import linear_to_srgb

    write_exr(path_exr, image.astype(np.float32))
    encoded = linear_to_srgb(np.clip(image * exposure, 0.0, 1.0))
    write_png(path_png, np.round(encoded * 255.0).astype(np.uint8))
