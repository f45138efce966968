"""The stress corpus's base scene, its perturbations and its error measures.

The base scene is cheap and has a known truth: a bumpy sphere (:func:`relight.synthetic.
procedural_mesh`, 642 vertices, concavities that shadow themselves) seen by 8 cameras on a
ring, 3 materials of the default basis (Lambert + Phong 50 + Phong 500) with a brightness
texture, and one sky with a sun per photo (:func:`relight.synthetic.sky_envmap` on the
world octahedral map, n = 8). The observations are the model's own predictions through the
transport rows, so that every error below is the inverse problem's, not the forward model's;
each stress case perturbs them (or the geometry the transport is built from).

Error measures are the project's own (DESIGN.md section 6): the albedo PSNR after a
per-channel scale (:func:`relight.evaluation.albedo_psnr`), the scale-invariant irradiance
error and the dominant-direction error of each light (:func:`relight.evaluation.light_errors`),
the fit RMSE against the noise RMS, and the condition estimate of the first iteration's
lighting systems (``InverseResult.lighting[i]["condition"]``).

Run as a script (``.venv/bin/python -m tests.stability.scene``) it builds the scene and
prints its size and the time taken.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from relight import sphere
from relight.brdf import BRDFBasis, default_basis
from relight.cameras import pinhole_view
from relight.evaluation import albedo_psnr, light_errors
from relight.haar import haar2d
from relight.inverse import InverseOptions, InverseResult, SampleSet, invert, photo_ranges
from relight.mesh import Mesh, make_mesh, vertex_areas
from relight.raycast import RayCaster
from relight.samples import SampleOptions, sample_photo
from relight.synthetic import _look_at, procedural_mesh, sky_envmap
from relight.transport import Transport, TransportOptions, assemble_transport
from relight.visibility import VisibilityOptions, compute_visibility

__all__ = [
    "Fit",
    "Scene",
    "build_scene",
    "fit",
    "predict",
    "rebuild_transport",
    "sun_lights",
]

#: Material colours (diffuse RGB) and lobe weights (Phong 50, Phong 500) of the truth.
MATERIALS = (
    ((0.80, 0.30, 0.15), (0.0, 0.0)),
    ((0.20, 0.40, 0.80), (0.25, 0.0)),
    ((0.55, 0.75, 0.25), (0.0, 0.15)),
)


#: The sun of the true lights: a broad disc (a texel of the n = 8 map is about 25 degrees
#: across), so that the lights are about as smooth as the map resolves.
SUN_RADIUS_DEG = 20.0
SUN_RADIANCE = 5.0


@dataclass(frozen=True, kw_only=True)
class Scene:
    """A synthetic scene with its truth, transport and clean observations.

    Attributes
    ----------
    mesh : Mesh
        The true geometry.
    centres : ndarray of shape (I, 3)
        Camera centres, world frame.
    vertex, photo : ndarray of shape (P,), int
        Each sample's vertex and photo (sorted by photo).
    views : ndarray of shape (P, 3), float64
        Unit direction from the vertex towards the camera.
    basis : BRDFBasis
    transport : Transport
        Rows of the true geometry, n = ``resolution``, nothing truncated.
    material : ndarray of shape (V,), int
    w_true : ndarray of shape (V, B, 3)
        True per-vertex basis weights; ``w_true[:, 0]`` is the diffuse albedo.
    lights : ndarray of shape (I, n, n, 3)
        True texel-mean world octahedral maps (each of mean 1).
    sun : ndarray of shape (I, 3)
        The sun direction of each light.
    clean : ndarray of shape (P, 3), float64
        The model's prediction of every sample: the noiseless observations.
    """

    mesh: Mesh
    centres: np.ndarray
    vertex: np.ndarray
    photo: np.ndarray
    views: np.ndarray
    basis: BRDFBasis
    transport: Transport
    material: np.ndarray
    w_true: np.ndarray
    lights: np.ndarray
    sun: np.ndarray
    clean: np.ndarray

    @property
    def resolution(self) -> int:
        return self.transport.resolution

    @property
    def n_photos(self) -> int:
        return len(self.centres)

    @property
    def n_vertices(self) -> int:
        return self.mesh.n_vertices

    def samples(self, rgb: np.ndarray, confidence: np.ndarray | None = None) -> SampleSet:
        """The scene's samples with observations ``rgb`` (P, 3) and confidences (P,)."""
        return SampleSet(
            vertex=self.vertex,
            photo=self.photo,
            rgb=rgb,
            confidence=np.ones(len(self.vertex)) if confidence is None else confidence,
            n_vertices=self.n_vertices,
            n_photos=self.n_photos,
        )

    def photos(self, keep: list[int]) -> Scene:
        """The scene reduced to the photos ``keep`` (renumbered in that order)."""
        ranges = photo_ranges(self.photo, self.n_photos)
        idx = np.concatenate([np.arange(ranges[i].start, ranges[i].stop) for i in keep])
        photo = np.concatenate(
            [np.full(ranges[i].stop - ranges[i].start, k) for k, i in enumerate(keep)]
        )
        return replace(
            self,
            centres=self.centres[keep],
            vertex=self.vertex[idx],
            photo=photo,
            views=self.views[idx],
            transport=self.transport.subset(idx),
            lights=self.lights[keep],
            sun=self.sun[keep],
            clean=self.clean[idx],
        )


def sun_lights(
    n: int, suns: np.ndarray, *, radius_deg: float = SUN_RADIUS_DEG, radiance: float = SUN_RADIANCE
) -> np.ndarray:
    """Skies with a sun (:func:`relight.synthetic.sky_envmap`) on the octahedral map, mean 1.

    Parameters
    ----------
    n : int
        Side of the world octahedral map.
    suns : ndarray of shape (I, 3)
        Sun directions.

    Returns
    -------
    lights : ndarray of shape (I, n, n, 3), float64
    """
    out = []
    for sun in suns:
        env = sky_envmap(32, sun, sun_radius_deg=radius_deg, sun_radiance=radiance)
        oct_map = sphere.latlong_to_oct(env, n, ss=4)
        out.append(oct_map / oct_map.mean())
    return np.stack(out)


def predict(
    transport: Transport, photo: np.ndarray, lights: np.ndarray, weights: np.ndarray
) -> np.ndarray:
    """The model's radiance (P, 3): per-sample weights (P, B, 3), maps (I, n, n, 3)."""
    rgb = np.zeros((transport.n_samples, 3))
    for i, sl in enumerate(photo_ranges(photo, len(lights))):
        hat = haar2d(lights[i].transpose(2, 0, 1)).transpose(1, 2, 0)
        rgb[sl] = transport.subset(sl).radiance(hat, weights[sl])
    return rgb


def rebuild_transport(
    scene: Scene, vertices: np.ndarray | None = None, normals: np.ndarray | None = None
) -> Transport:
    """The transport of the scene's samples for other geometry (same vertices, same samples).

    Parameters
    ----------
    scene : Scene
    vertices : ndarray of shape (V, 3), optional
        Moved vertex positions (normals recomputed from the faces unless ``normals`` is given).
    normals : ndarray of shape (V, 3), optional
        Other unit normals.

    Returns
    -------
    Transport
        Visibility and rows recomputed; the view directions follow the moved vertices.
    """
    v = scene.mesh.vertices if vertices is None else vertices
    mesh = make_mesh(v, scene.mesh.faces)
    nrm = mesh.normals if normals is None else normals
    n = scene.resolution
    options = VisibilityOptions(resolution=n)
    vis = compute_visibility(mesh.vertices, mesh.faces, nrm, mesh.valid, options)
    to_cam = scene.centres[scene.photo] - mesh.vertices[scene.vertex]
    views = to_cam / np.linalg.norm(to_cam, axis=1, keepdims=True)
    return assemble_transport(
        scene.basis,
        nrm[scene.vertex],
        views,
        lambda s: vis.fraction(scene.vertex[s]),
        TransportOptions(resolution=n, keep=n * n),
    )


def build_scene(
    *,
    subdivisions: int = 3,
    n_photos: int = 8,
    resolution: int = 8,
    seed: int = 0,
    same_light: bool = False,
    rare_vertices: int = 0,
) -> Scene:
    """Build the base scene (see the module docstring).

    Parameters
    ----------
    subdivisions : int
        Icosphere subdivisions of the mesh (3: 642 vertices, 4: 2562).
    n_photos : int
        Cameras on a ring at elevations 10-50 degrees, 256 x 192 pixels.
    resolution : int
        Side n of the octahedral maps; the transport keeps all n^2 coefficients.
    seed : int
    same_light : bool
        Every photo under the first photo's light.
    rare_vertices : int
        If > 0, the materials are the first two only, except the ``rare_vertices`` vertices
        nearest one point of the surface, which take the third: a material seen by few
        vertices.

    Returns
    -------
    Scene
    """
    rng = np.random.default_rng(seed)
    v, f = procedural_mesh(subdivisions, seed)
    mesh = make_mesh(v / np.linalg.norm(v, axis=1).max(), f)
    caster = RayCaster(mesh.vertices, mesh.faces, threads=1)
    areas = vertex_areas(mesh.vertices, mesh.faces)
    width, height, focal = 256, 192, 300.0
    centres, vertex, views, photo = [], [], [], []
    for k in range(n_photos):
        az = 2 * math.pi * (k + rng.uniform(-0.2, 0.2)) / n_photos
        el = math.radians(10 + 40 * ((k * 0.618034) % 1.0))
        centre = 4.0 * np.array([math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), 0.0])
        centre[2] = 4.0 * math.sin(el)
        view = pinhole_view(
            f"p{k}.png",
            width=width,
            height=height,
            focal=focal,
            cam_from_world=_look_at(centre, np.zeros(3)),
        )
        image = np.zeros((height, width, 3), np.float32)  # only the geometry is used
        s = sample_photo(
            mesh, view, image, np.ones((height, width), bool), caster, SampleOptions(), areas
        )
        keep = s.confidence > 0
        centres.append(centre)
        vertex.append(s.vertex[keep].astype(np.int64))
        views.append(s.view_world[keep].astype(np.float64))
        photo.append(np.full(int(keep.sum()), k))
    vertex_a, views_a = np.concatenate(vertex), np.concatenate(views)
    photo_a = np.concatenate(photo)
    views_a /= np.linalg.norm(views_a, axis=1, keepdims=True)

    basis = default_basis()
    n = resolution
    vis = compute_visibility(
        mesh.vertices, mesh.faces, mesh.normals, mesh.valid, VisibilityOptions(resolution=n)
    )
    transport = assemble_transport(
        basis,
        mesh.normals[vertex_a],
        views_a,
        lambda s: vis.fraction(vertex_a[s]),
        TransportOptions(resolution=n, keep=n * n),
    )

    # Materials: sectors of azimuth (or two halves and a small patch), brightness texture.
    angle = np.arctan2(mesh.vertices[:, 1], mesh.vertices[:, 0])
    if rare_vertices:
        material = (angle > 0).astype(int)
        # nearest the point most cameras see (seen by most photos): a well-lit patch
        counts = np.bincount(vertex_a, minlength=mesh.n_vertices)
        anchor = mesh.vertices[int(np.argmax(counts))]
        near = np.argsort(np.linalg.norm(mesh.vertices - anchor, axis=1))[:rare_vertices]
        material[near] = 2
    else:
        material = ((angle + math.pi) / (2 * math.pi) * 3).astype(int) % 3
    c = np.zeros((3, len(basis), 3))
    for m, (rgb, lobes) in enumerate(MATERIALS):
        c[m, 0] = rgb
        c[m, 1:] = np.asarray(lobes)[:, None]
    texture = 0.8 + 0.4 * rng.uniform(size=mesh.n_vertices)
    w_true = c[material] * texture[:, None, None]

    sun_az = rng.uniform(0, 2 * math.pi, size=n_photos)
    sun_el = rng.uniform(math.radians(20), math.radians(70), size=n_photos)
    if same_light:
        sun_az[:], sun_el[:] = sun_az[0], sun_el[0]
    suns = np.stack(
        [np.cos(sun_el) * np.cos(sun_az), np.cos(sun_el) * np.sin(sun_az), np.sin(sun_el)], axis=1
    )
    lights = sun_lights(n, suns)
    clean = predict(transport, photo_a, lights, w_true[vertex_a])
    return Scene(
        mesh=mesh,
        centres=np.stack(centres),
        vertex=vertex_a,
        photo=photo_a,
        views=views_a,
        basis=basis,
        transport=transport,
        material=material,
        w_true=w_true,
        lights=lights,
        sun=suns,
        clean=clean,
    )


@dataclass(frozen=True, kw_only=True)
class Fit:
    """One inversion and its error measures against the truth.

    Attributes
    ----------
    result : InverseResult
    albedo_psnr : float
        dB, observed vertices, per-channel scale (:func:`relight.evaluation.albedo_psnr`).
    light_error : float
        Mean over photos of the scale-invariant irradiance error (luminance); photos whose
        estimated map is all 0 are left out (NaN if every one is).
    direction_error_deg : float
        Median over photos of the dominant-direction error (same photos).
    rmse : float
        Final fit RMSE (``history[-1]["rmse"]``) in radiance units.
    noise_rms : float
        RMS of observations minus the clean predictions over samples of positive confidence.
    condition : float
        Largest condition estimate of the first iteration's lighting systems.
    seconds : float
        Wall time of :func:`relight.inverse.invert`.
    """

    result: InverseResult
    albedo_psnr: float
    light_error: float
    direction_error_deg: float
    rmse: float
    noise_rms: float
    condition: float
    seconds: float
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def rmse_over_noise(self) -> float:
        """Fit RMSE over the noise RMS (NaN when there is no noise)."""
        return self.rmse / self.noise_rms if self.noise_rms > 0 else math.nan

    def row(self, case: str, level: str) -> str:
        """One Markdown row: case, level, albedo PSNR, light error, RMSE / noise, cond, s."""
        ratio = self.rmse_over_noise
        r = f"{ratio:.2f}" if math.isfinite(ratio) else f"(RMSE {self.rmse:.2e})"
        return (
            f"| {case} | {level} | {self.albedo_psnr:.2f} | {self.light_error:.3f} "
            f"| {self.direction_error_deg:.1f} | {r} | {self.condition:.3g} | {self.seconds:.2f} |"
        )


TABLE_HEADER = (
    "| case | level | albedo PSNR (dB) | irradiance error | direction error (deg) "
    "| fit RMSE / noise | condition | seconds |\n|---|---|---|---|---|---|---|---|"
)


def default_options(**changes: Any) -> InverseOptions:
    """The corpus's inverse options: the defaults, 3 materials, single-threaded."""
    base: dict[str, Any] = {"n_materials": 3, "threads": 1}
    base.update(changes)
    return InverseOptions(**base)


def fit(
    scene: Scene,
    rgb: np.ndarray,
    confidence: np.ndarray | None = None,
    *,
    transport: Transport | None = None,
    options: InverseOptions | None = None,
    lights: np.ndarray | None = None,
    mask: np.ndarray | None = None,
    reference: np.ndarray | None = None,
) -> Fit:
    """Invert ``rgb`` on the scene's samples and measure the result against the truth.

    Parameters
    ----------
    scene : Scene
    rgb : ndarray of shape (P, 3)
        Observations.
    confidence : ndarray of shape (P,), optional
        Default 1.
    transport : Transport, optional
        Rows to invert with (default the scene's own, true geometry).
    options : InverseOptions, optional
        Default :func:`default_options`.
    lights : ndarray of shape (I, n, n, 3), optional
        The true lights to compare with (default the scene's).
    mask : ndarray of shape (V,), bool, optional
        Vertices whose albedo is compared (default all observed).
    reference : ndarray of shape (P, 3), optional
        The noiseless observations the noise is measured against (default ``scene.clean``).

    Returns
    -------
    Fit
    """
    kappa = np.ones(len(rgb)) if confidence is None else confidence
    t0 = time.perf_counter()
    res = invert(
        scene.transport if transport is None else transport,
        scene.samples(rgb, kappa),
        default_options() if options is None else options,
    )
    seconds = time.perf_counter() - t0
    sel = res.observed if mask is None else res.observed & mask
    psnr = albedo_psnr(res.weights[:, 0], scene.w_true[:, 0], sel)["psnr"]
    truth = scene.lights if lights is None else lights
    irr, direction = [], []
    for est, true in zip(res.light, truth, strict=True):
        if np.all(np.isfinite(est)) and est.max() > 0:
            e = light_errors(est, true)
            irr.append(e["irradiance_error"])
            direction.append(e["direction_error_deg"])
        else:
            irr.append(math.nan)
            direction.append(math.nan)
    used = kappa > 0
    ref = scene.clean if reference is None else reference
    noise = float(np.sqrt(np.mean((rgb[used] - ref[used]) ** 2)))
    cond = [c for d in res.lighting for c in (d.get("condition") or [])]
    return Fit(
        result=res,
        albedo_psnr=float(psnr),
        light_error=_nan_stat(np.mean, irr),
        direction_error_deg=_nan_stat(np.median, direction),
        rmse=float(res.history[-1]["rmse"]),
        noise_rms=noise,
        condition=float(max(cond)) if cond else math.nan,
        seconds=seconds,
    )


def _nan_stat(stat: Any, values: list[float]) -> float:
    """``stat`` of the finite values (NaN if none)."""
    a = np.asarray(values, dtype=np.float64)
    a = a[np.isfinite(a)]
    return float(stat(a)) if a.size else math.nan


def nonfinite(result: InverseResult) -> list[str]:
    """Names of the result's arrays that hold NaN or Inf (empty when all are finite)."""
    arrays = {
        "light": result.light,
        "weights": result.weights,
        "c": result.c,
        "beta": result.beta,
        "photo_rmse": result.photo_rmse,
        "history rmse": np.array([h["rmse"] for h in result.history]),
        "history objective": np.array([h["objective"] for h in result.history]),
    }
    return [name for name, a in arrays.items() if not np.all(np.isfinite(a))]


def multiplicative_noise(clean: np.ndarray, sigma: float, seed: int) -> np.ndarray:
    """``clean * (1 + sigma N(0, 1))``, clipped at 0 (as bench/inverse.py)."""
    rng = np.random.default_rng(seed)
    return np.maximum(clean * (1.0 + sigma * rng.normal(size=clean.shape)), 0.0)


def outliers(clean: np.ndarray, fraction: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Replace ``fraction`` of the samples by outliers: half shadows (x 0-0.2), half
    highlights (x 3-5), all channels alike; 0.5 % multiplicative noise on every sample.

    Returns
    -------
    rgb : ndarray of shape (P, 3)
    hit : ndarray of shape (P,), bool
        The outlier samples.
    """
    rng = np.random.default_rng(seed)
    rgb = multiplicative_noise(clean, 0.005, seed + 1)
    p = len(clean)
    hit = rng.uniform(size=p) < fraction
    shadow = rng.uniform(size=p) < 0.5
    factor = np.where(shadow, rng.uniform(0.0, 0.2, p), rng.uniform(3.0, 5.0, p))
    rgb[hit] *= factor[hit, None]
    return rgb, hit


def interreflection(scene: Scene, alpha: float) -> np.ndarray:
    """Observations with a one-bounce indirect term the model lacks.

    ``y = clean + alpha * albedo_x * (1 - U_x) * Lbar_i``: the directions a vertex's own
    geometry blocks (``1 - U_x``, with ``U_x`` its cosine-weighted unblocked fraction, the
    Lambert row's response to a unit light) see the object instead of the sky, radiating
    ``Lbar_i``, the mean observed radiance of photo i; a Lambertian surface reflects
    ``albedo x (blocked fraction) x Lbar`` of it. ``alpha = 1`` is that estimate.
    """
    n = scene.resolution
    ones = haar2d(np.ones((1, n, n)))[0]
    unit = np.repeat(ones[:, :, None], 3, axis=2)
    open_fraction = scene.transport.basis_radiance(unit)[:, 0, 0]  # Lambert f = 1 / pi
    blocked = np.clip(1.0 - open_fraction, 0.0, 1.0)
    rgb = scene.clean.copy()
    for sl in photo_ranges(scene.photo, scene.n_photos):
        mean = scene.clean[sl].mean(axis=0)
        albedo = scene.w_true[scene.vertex[sl], 0]
        rgb[sl] += alpha * albedo * blocked[sl, None] * mean[None, :]
    return rgb


def rotate_normals(normals: np.ndarray, degrees: float, seed: int) -> np.ndarray:
    """Each unit normal tilted by exactly ``degrees`` about a random perpendicular axis."""
    rng = np.random.default_rng(seed)
    t = rng.normal(size=normals.shape)
    t -= np.einsum("ij,ij->i", t, normals)[:, None] * normals
    t /= np.linalg.norm(t, axis=1, keepdims=True)
    a = math.radians(degrees)
    out = math.cos(a) * normals + math.sin(a) * t
    return np.asarray(out / np.linalg.norm(out, axis=1, keepdims=True))


def quantise(rgb: np.ndarray, white: float, bits: int = 8) -> np.ndarray:
    """Round to ``2^bits - 1`` levels of [0, white], clipping above ``white``."""
    levels = 2**bits - 1
    return np.asarray(np.round(np.clip(rgb / white, 0.0, 1.0) * levels) / levels * white)


if __name__ == "__main__":
    t = time.perf_counter()
    s = build_scene()
    print(
        f"{s.n_vertices} vertices, {len(s.vertex)} samples, {s.n_photos} photos, "
        f"n = {s.resolution}: {time.perf_counter() - t:.2f} s"
    )
    t = time.perf_counter()
    f0 = fit(s, s.clean)
    print(TABLE_HEADER)
    print(f0.row("clean", "0"))
    print(f"invert {time.perf_counter() - t:.2f} s, iterations {f0.result.iterations}")
