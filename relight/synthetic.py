"""Synthetic scenes with ground truth, rendered by Mitsuba 3.

A synthetic scene is a mesh carrying per-vertex reflectance of exactly the kind the inverse
renderer models (a Lambertian albedo plus normalised Phong/Lafortune lobes of known weights),
photographed from N cameras, each photo under its own environment map, with direct lighting and
shadows. Mitsuba is an independent light-transport code, so errors in our own projection,
sampling or rendering kernels do not cancel against the ground truth.

Everything is deterministic for a given seed (Mitsuba's sampler is seeded per photo).
"""

from __future__ import annotations

import json
import logging
import math
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from relight import sphere
from relight.cameras import View, pinhole_view, write_colmap_text
from relight.imageio import atomic_path, atomic_savez, read_photo, write_exr, write_mask, write_png
from relight.linearise import linear_to_srgb
from relight.logs import Progress
from relight.mesh import Mesh, load_mesh, make_mesh, save_mesh_ply
from relight.raycast import RayCaster

__all__ = [
    "BSDF_NAME",
    "MaterialSpec",
    "SyntheticOptions",
    "footprint_radiance",
    "generate_scene",
    "mitsuba_envmap_bitmap",
    "mitsuba_mesh",
    "mitsuba_scene",
    "procedural_mesh",
    "sky_envmap",
    "trace_hits",
    "trace_radiance",
    "vertex_targets",
]

log = logging.getLogger(__name__)

BSDF_NAME = "relight_lafortune"
_MITSUBA_VARIANT = "llvm_ad_rgb"


@dataclass(kw_only=True)
class MaterialSpec:
    """One material region: base diffuse colour and the weights of the specular lobes."""

    colour: tuple[float, float, float]
    lobes: tuple[float, ...] = ()


def _default_materials() -> list[MaterialSpec]:
    return [
        MaterialSpec(colour=(0.70, 0.32, 0.20), lobes=(0.0, 0.0)),
        MaterialSpec(colour=(0.20, 0.45, 0.70), lobes=(0.25, 0.0)),
        MaterialSpec(colour=(0.75, 0.72, 0.50), lobes=(0.0, 0.15)),
    ]


@dataclass(kw_only=True)
class SyntheticOptions:
    """Parameters of a synthetic scene (the ``synthetic:`` block of a scene file).

    Attributes
    ----------
    mesh : str
        ``"procedural"`` (a displaced sphere with concavities) or a mesh file.
    up_axis : str
        Up axis of the mesh file (``"y"`` or ``"z"``); the scene's world frame is +Z up.
    subdivisions : int
        Icosphere subdivisions of the procedural mesh (5 gives 10242 vertices).
    n_photos, width, height : int
        Number and size of the photos.
    n_test_photos : int
        Held-out photos from other viewpoints under other lights, always linear EXR, written to
        ``test/`` and never fitted (the evaluation's test set). Drawn from their own random
        stream, so the training photos do not depend on this number.
    fov_deg : float
        Horizontal field of view.
    elevation_deg : tuple of float
        Range of camera elevations above the horizon.
    spp : int
        Mitsuba samples per pixel of the training photos.
    test_spp : int or None
        Samples per pixel of the held-out photos, which are the references of the relit
        error measures: Monte Carlo noise in a reference lowers every PSNR measured against
        it, whatever the model. None: ``spp``.
    max_depth : int
        Mitsuba path depth; 2 is direct lighting only (with shadows), which is what the
        model represents.
    envmaps : list of str
        Light probes (lat-long .hdr/.exr); photo k uses probe k mod len, rotated about +Z by a
        random azimuth. Empty: a procedural sky with a sun in a random direction per photo.
    same_light : bool
        Every training photo under one and the same light (the first probe at one random
        azimuth, or one sky with one sun) instead of a light per photo. The held-out photos
        keep their own lights, so the evaluation still relights under other lights.
    envmap_height : int
        Height of the lat-long maps rendered and written as truth (width = 2 x height).
    format : str
        ``"png"`` (8-bit sRGB, clipped: overexposure really occurs) or ``"exr"`` (linear).
    clip_fraction : float
        Fraction of object pixels whose brightest channel reaches 1.0 after exposure.
    materials : list of MaterialSpec
    lobe_exponents : list of float
        Phong exponents of the specular lobes (50 glossy, 500 specular in the paper).
    texture_wavelength : float
        Wavelength of the albedo texture, as a fraction of the object's bounding radius.
    texture_contrast : float
        Albedo modulation depth in [0, 1).
    noise : float
        Relative Gaussian noise added to every pixel and channel of the (training) photos
        after exposure, e.g. 0.01 for 1 %.
    outlier_fraction : float
        Fraction of each training photo's object pixels replaced by uniform random colours in
        [0, 1] after exposure (gross outliers the model cannot explain).
    seed : int
    """

    mesh: str = "procedural"
    up_axis: str = "z"
    subdivisions: int = 5
    n_photos: int = 12
    n_test_photos: int = 0
    width: int = 256
    height: int = 256
    fov_deg: float = 40.0
    elevation_deg: tuple[float, float] = (-10.0, 55.0)
    spp: int = 64
    test_spp: int | None = None
    max_depth: int = 2
    envmaps: list[str] = field(default_factory=list)
    same_light: bool = False
    envmap_height: int = 128
    format: str = "png"
    clip_fraction: float = 0.01
    materials: list[MaterialSpec] = field(default_factory=_default_materials)
    lobe_exponents: list[float] = field(default_factory=lambda: [50.0, 500.0])
    texture_wavelength: float = 0.25
    texture_contrast: float = 0.6
    noise: float = 0.0
    outlier_fraction: float = 0.0
    seed: int = 0

    def __post_init__(self) -> None:
        self.materials = [
            m if isinstance(m, MaterialSpec) else MaterialSpec(**m) for m in self.materials
        ]
        self.elevation_deg = (float(self.elevation_deg[0]), float(self.elevation_deg[1]))
        if self.format not in ("png", "exr"):
            raise ValueError(f"{self.format=} but expected one of 'png', 'exr'")
        if self.up_axis not in ("y", "z"):
            raise ValueError(f"{self.up_axis=} but expected 'y' or 'z'")
        for name in ("n_photos", "width", "height", "spp", "envmap_height", "max_depth"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"{name}={getattr(self, name)} but expected >= 1")
        if self.test_spp is not None and int(self.test_spp) < 1:
            raise ValueError(f"{self.test_spp=} but expected >= 1 or None")
        if int(self.n_test_photos) < 0:
            raise ValueError(f"{self.n_test_photos=} but expected >= 0")
        if min(self.width, self.height) < 16:
            raise ValueError(f"{self.width=}, {self.height=} but expected at least 16 px")
        if not 0 < self.fov_deg < 170:
            raise ValueError(f"{self.fov_deg=} but expected in (0, 170)")
        if not 0 <= self.noise < 1:
            raise ValueError(f"{self.noise=} but expected in [0, 1)")
        if not 0 <= self.outlier_fraction < 1:
            raise ValueError(f"{self.outlier_fraction=} but expected in [0, 1)")
        if not 0 <= self.clip_fraction < 0.5:
            raise ValueError(f"{self.clip_fraction=} but expected in [0, 0.5)")
        if not self.materials:
            raise ValueError("materials is empty but expected at least one material")
        n_lobes = len(self.lobe_exponents)
        for k, mat in enumerate(self.materials):
            if len(mat.lobes) != n_lobes:
                raise ValueError(
                    f"materials[{k}].lobes has {len(mat.lobes)} weights "
                    f"but lobe_exponents has {n_lobes}"
                )
            if min(mat.colour) < 0 or max(mat.colour) > 1 or min(mat.lobes, default=0) < 0:
                raise ValueError(f"materials[{k}] has a colour outside [0, 1] or a negative lobe")
        if not 0 <= self.texture_contrast < 1:
            raise ValueError(f"{self.texture_contrast=} but expected in [0, 1)")
        if not isinstance(self.same_light, bool):
            raise ValueError(f"{self.same_light=} but expected a bool")

    @property
    def photo_suffix(self) -> str:
        return ".png" if self.format == "png" else ".exr"

    def photo_names(self) -> list[str]:
        """File names of the photos, known before rendering."""
        return [f"view_{k:03d}{self.photo_suffix}" for k in range(self.n_photos)]

    def test_photo_names(self) -> list[str]:
        """File names of the held-out photos (always linear EXR)."""
        return [f"test_{k:03d}.exr" for k in range(self.n_test_photos)]


# --------------------------------------------------------------------------------------------
# Geometry and materials
# --------------------------------------------------------------------------------------------


def _icosphere(subdivisions: int) -> tuple[np.ndarray, np.ndarray]:
    import trimesh

    ico = trimesh.creation.icosphere(subdivisions=subdivisions, radius=1.0)
    return np.asarray(ico.vertices, dtype=np.float64), np.asarray(ico.faces, dtype=np.int64)


def _cosine_noise(
    points: np.ndarray, wavelength: float, rng: np.random.Generator, n_waves: int = 24
) -> np.ndarray:
    """Band-limited smooth noise in roughly [-1, 1]: a sum of random plane waves."""
    dirs = rng.normal(size=(n_waves, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    freq = rng.uniform(0.7, 1.4, size=n_waves) / wavelength
    phase = rng.uniform(0, 2 * np.pi, size=n_waves)
    value = np.cos(2 * np.pi * (points @ (dirs * freq[:, None]).T) + phase).sum(1)
    return np.asarray(value / math.sqrt(n_waves / 2.0))


def procedural_mesh(subdivisions: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """A sphere displaced by low-frequency noise: concavities that cast shadows on themselves.

    Returns
    -------
    vertices : ndarray of shape (n, 3)
    faces : ndarray of shape (m, 3)
    """
    rng = np.random.default_rng(seed + 1)
    vertices, faces = _icosphere(subdivisions)
    bumps = _cosine_noise(vertices, 0.9, rng, n_waves=12)
    radius = 1.0 + 0.22 * np.tanh(bumps)
    return vertices * radius[:, None], faces


def _normalise_geometry(vertices: np.ndarray, up_axis: str) -> np.ndarray:
    """Centre on the bounding box, scale to unit bounding radius, make +Z up."""
    v = np.asarray(vertices, dtype=np.float64)
    if up_axis == "y":  # (x, y, z) -> (x, -z, y): a right-handed rotation taking +Y to +Z
        v = np.stack([v[:, 0], -v[:, 2], v[:, 1]], axis=1)
    v = v - 0.5 * (v.min(0) + v.max(0))
    return np.asarray(v / np.linalg.norm(v, axis=1).max())


def _materials(
    vertices: np.ndarray, options: SyntheticOptions, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per-vertex material index, albedo (n, 3) and lobe weights (n, n_lobes)."""
    n_mat = len(options.materials)
    if n_mat == 1:
        material = np.zeros(len(vertices), dtype=np.int32)
    else:
        fields = np.stack([_cosine_noise(vertices, 1.2, rng) for _ in range(n_mat)], axis=1)
        material = np.argmax(fields, axis=1).astype(np.int32)
    colours = np.array([m.colour for m in options.materials], dtype=np.float64)
    lobes = np.array([m.lobes for m in options.materials], dtype=np.float64).reshape(n_mat, -1)
    texture = np.stack(
        [np.tanh(_cosine_noise(vertices, options.texture_wavelength, rng)) for _ in range(2)], 1
    )
    # Brightness varies strongly, hue a little: texture SIFT can lock onto.
    shade = 1.0 + options.texture_contrast * texture[:, :1]
    tint = 1.0 + 0.25 * options.texture_contrast * texture[:, 1:2] * np.array([[1.0, -0.5, -0.5]])
    albedo = np.clip(colours[material] * shade * tint, 0.02, 0.95)
    return material, albedo, lobes[material]


# --------------------------------------------------------------------------------------------
# Cameras and lighting
# --------------------------------------------------------------------------------------------


def _look_at(centre: np.ndarray, target: np.ndarray) -> np.ndarray:
    """cam_from_world (3, 4) of a camera at ``centre`` looking at ``target``, +Z world up."""
    forward = target - centre
    forward /= np.linalg.norm(forward)
    right = np.cross(forward, [0.0, 0.0, 1.0])
    if np.linalg.norm(right) < 1e-6:  # looking straight up or down
        right = np.cross(forward, [0.0, 1.0, 0.0])
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    rot = np.stack([right, down, forward])
    return np.concatenate([rot, (-rot @ centre)[:, None]], axis=1)


def _cameras(
    options: SyntheticOptions,
    rng: np.random.Generator,
    names: Sequence[str] | None = None,
    phase: float = 0.0,
) -> list[View]:
    """Cameras on a ring around the object, one per name (default: the training photos).

    ``phase`` (in strata) shifts both the azimuth and the elevation strata; the held-out
    cameras use 0.5.
    """
    names = options.photo_names() if names is None else list(names)
    focal = 0.5 * options.width / math.tan(math.radians(options.fov_deg) / 2)
    half_fov = math.atan(0.5 * min(options.width, options.height) / focal)
    distance = 1.15 / math.sin(half_fov)  # unit bounding sphere fits with a margin
    lo, hi = (math.radians(a) for a in options.elevation_deg)
    views = []
    for k, name in enumerate(names):
        azimuth = 2 * math.pi * (k + phase + rng.uniform(-0.3, 0.3)) / len(names)
        # stratified elevations, shuffled by the golden ratio so neighbours differ
        frac = ((k * 0.618034 + phase) % 1.0 + rng.uniform(-0.1, 0.1)) % 1.0
        elevation = lo + (hi - lo) * frac
        centre = distance * np.array(
            [
                math.cos(elevation) * math.cos(azimuth),
                math.cos(elevation) * math.sin(azimuth),
                math.sin(elevation),
            ]
        )
        target = rng.normal(scale=0.05, size=3)
        views.append(
            pinhole_view(
                name,
                width=options.width,
                height=options.height,
                focal=focal,
                cam_from_world=_look_at(centre, target),
            )
        )
    return views


def sky_envmap(
    height: int,
    sun_direction: np.ndarray,
    *,
    sun_radius_deg: float = 3.0,
    sun_radiance: float = 400.0,
) -> np.ndarray:
    """A simple sky with a sun, lat-long (height, 2 height, 3) in the project's convention.

    Blue sky brightening towards the horizon, a grey-brown ground, and a sun disc with a
    narrow glow. Only meant to give varied, shadow-casting lighting for synthetic scenes.
    """
    dirs = sphere.latlong_directions(height, 2 * height)
    z = dirs[..., 2:3]
    sky = np.array([0.25, 0.45, 0.9]) * (0.35 + 0.65 * (1 - np.clip(z, 0, 1)) ** 2)
    ground = np.array([0.20, 0.17, 0.13]) * (0.6 + 0.4 * np.clip(-z, 0, 1))
    env = np.where(z >= 0, sky, ground)
    sun = np.asarray(sun_direction, dtype=np.float64)
    sun /= np.linalg.norm(sun)
    cos_angle = np.clip(dirs @ sun, -1, 1)
    angle = np.degrees(np.arccos(cos_angle))[..., None]
    disc = np.clip((sun_radius_deg - angle) / (0.5 * sun_radius_deg) + 0.5, 0, 1)
    glow = np.exp(-((angle / (4 * sun_radius_deg)) ** 2))
    env = env + sun_radiance * disc * np.array([1.0, 0.95, 0.85]) + 2.0 * glow
    return env.astype(np.float32)


def _rotate_envmap_z(env: np.ndarray, azimuth: float, height: int) -> np.ndarray:
    """Resample a lat-long map to (height, 2 height), rotated by ``azimuth`` about +Z."""
    import cv2

    h = height
    resized = cv2.resize(env.astype(np.float32), (2 * h * 4, h * 4), interpolation=cv2.INTER_AREA)
    dirs = sphere.latlong_directions(4 * h, 8 * h)
    c, s = math.cos(-azimuth), math.sin(-azimuth)  # rotated(d) = original(R^-1 d)
    rot_inv = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])
    looked_up = sphere.latlong_bilinear(resized, dirs @ rot_inv.T)
    return cv2.resize(looked_up.astype(np.float32), (2 * h, h), interpolation=cv2.INTER_AREA)


def _envmaps(
    options: SyntheticOptions,
    base: Path,
    rng: np.random.Generator,
    count: int | None = None,
    *,
    same: bool = False,
) -> list[tuple[np.ndarray, dict[str, Any]]]:
    """``count`` lights (default one per training photo): rotated probes or skies with a sun.

    ``same``: one light drawn once (the first probe, or one sky) and repeated ``count`` times.
    """
    count = options.n_photos if count is None else count
    if same and count > 0:
        (one,) = _envmaps(options, base, rng, count=1)
        return [one] * count
    probes = []
    for entry in options.envmaps:
        path = Path(entry) if Path(entry).is_absolute() else base / entry
        photo = read_photo(path)
        if not photo.is_float:
            raise ValueError(f"{path}: a light probe must be linear HDR (.hdr or .exr)")
        probes.append((path, photo.pixels))
    out = []
    for k in range(count):
        azimuth = float(rng.uniform(0, 2 * math.pi))
        if probes:
            path, pixels = probes[k % len(probes)]
            env = _rotate_envmap_z(pixels, azimuth, options.envmap_height)
            info: dict[str, Any] = {"probe": path.name, "azimuth_rad": azimuth}
        else:
            elevation = float(rng.uniform(math.radians(15), math.radians(70)))
            sun = np.array(
                [
                    math.cos(elevation) * math.cos(azimuth),
                    math.cos(elevation) * math.sin(azimuth),
                    math.sin(elevation),
                ]
            )
            env = sky_envmap(options.envmap_height, sun)
            info = {"probe": "sky", "sun_direction": sun.tolist()}
        out.append((env, info))
    return out


# --------------------------------------------------------------------------------------------
# Mitsuba
# --------------------------------------------------------------------------------------------


def _mitsuba() -> Any:
    """Import Mitsuba with the LLVM variant and register the project's BSDF (idempotent)."""
    try:
        import mitsuba as mi

        if mi.variant() != _MITSUBA_VARIANT:
            mi.set_variant(_MITSUBA_VARIANT)
    except Exception as err:  # ImportError, or drjit failing to find LLVM
        raise RuntimeError(
            f"Mitsuba's {_MITSUBA_VARIANT} variant is not usable ({err}); it needs LLVM >= 19 "
            "(Debian: apt-get install libllvm19, which `make setup` does)"
        ) from err
    _register_bsdf(mi)
    return mi


_REGISTERED = False


def _register_bsdf(mi: Any) -> None:
    """Register the Lambert + normalised-Phong BSDF reading per-vertex attributes."""
    global _REGISTERED
    if _REGISTERED:
        return
    import drjit as dr

    class LafortuneBSDF(mi.BSDF):
        """f = albedo / pi + sum_b w_b (N_b + 2) / (2 pi) max(0, wi . r)^N_b.

        r is the mirror direction of the view. Albedo and weights are mesh attributes
        ``vertex_albedo`` (3) and ``vertex_lobe{b}`` (1), interpolated barycentrically.
        """

        def __init__(self, props: Any) -> None:
            mi.BSDF.__init__(self, props)
            text = props["exponents"] if "exponents" in props else ""
            self.exps = [float(x) for x in str(text).split(",") if x.strip()]
            flags = mi.BSDFFlags.DiffuseReflection | mi.BSDFFlags.FrontSide
            if self.exps:
                flags = flags | mi.BSDFFlags.GlossyReflection
            self.m_flags = flags
            self.m_components = [flags]

        def _params(self, si: Any, active: Any) -> tuple[Any, list[Any]]:
            albedo = si.shape.eval_attribute_3("vertex_albedo", si, active)
            weights = [
                si.shape.eval_attribute_1(f"vertex_lobe{b}", si, active)
                for b in range(len(self.exps))
            ]
            return albedo, weights

        @staticmethod
        def _probs(albedo: Any, weights: list[Any]) -> tuple[Any, list[Any]]:
            p_diffuse = dr.maximum(dr.mean(albedo), 0.05)
            total = p_diffuse + sum(weights)
            return p_diffuse / total, [w / total for w in weights]

        def eval_pdf(self, ctx: Any, si: Any, wo: Any, active: Any = True) -> Any:
            albedo, weights = self._params(si, active)
            cos_i = mi.Frame3f.cos_theta(si.wi)
            cos_o = mi.Frame3f.cos_theta(wo)
            ok = active & (cos_i > 0) & (cos_o > 0)
            mirror = mi.Vector3f(-si.wi.x, -si.wi.y, si.wi.z)
            cos_a = dr.maximum(dr.dot(wo, mirror), 0.0)
            p_diffuse, p_lobes = self._probs(albedo, weights)
            spec = mi.Float(0.0)
            pdf = p_diffuse * cos_o * dr.inv_pi
            for b, n in enumerate(self.exps):
                lobe = dr.power(cos_a, n)
                spec += weights[b] * ((n + 2) / (2 * math.pi)) * lobe
                pdf += p_lobes[b] * ((n + 1) / (2 * math.pi)) * lobe
            value = (albedo * dr.inv_pi + spec) * cos_o
            return dr.select(ok, value, 0.0), dr.select(ok, pdf, 0.0)

        def eval(self, ctx: Any, si: Any, wo: Any, active: Any = True) -> Any:
            return self.eval_pdf(ctx, si, wo, active)[0]

        def pdf(self, ctx: Any, si: Any, wo: Any, active: Any = True) -> Any:
            return self.eval_pdf(ctx, si, wo, active)[1]

        def sample(self, ctx: Any, si: Any, sample1: Any, sample2: Any, active: Any = True) -> Any:
            albedo, weights = self._params(si, active)
            p_diffuse, p_lobes = self._probs(albedo, weights)
            wo = mi.warp.square_to_cosine_hemisphere(sample2)
            mirror = mi.Vector3f(-si.wi.x, -si.wi.y, si.wi.z)
            frame = mi.Frame3f(mirror)
            edge = p_diffuse
            for b, n in enumerate(self.exps):
                cos_t = dr.power(sample2.x, 1.0 / (n + 1))
                sin_t = dr.safe_sqrt(1 - cos_t * cos_t)
                phi = 2 * math.pi * sample2.y
                lobe_dir = frame.to_world(
                    mi.Vector3f(sin_t * dr.cos(phi), sin_t * dr.sin(phi), cos_t)
                )
                pick = (sample1 >= edge) & (sample1 < edge + p_lobes[b])
                wo = dr.select(pick, lobe_dir, wo)
                edge = edge + p_lobes[b]
            value, pdf = self.eval_pdf(ctx, si, wo, active)
            bs = mi.BSDFSample3f()
            bs.wo = wo
            bs.pdf = pdf
            bs.eta = 1.0
            bs.sampled_type = mi.UInt32(+mi.BSDFFlags.GlossyReflection)
            bs.sampled_component = 0
            ok = active & (pdf > 0)
            return bs, dr.select(ok, value / dr.maximum(pdf, 1e-20), 0.0)

        def to_string(self) -> str:
            return f"LafortuneBSDF[exponents={self.exps}]"

    mi.register_bsdf(BSDF_NAME, lambda props: LafortuneBSDF(props))
    _REGISTERED = True


def mitsuba_to_world(view: View) -> np.ndarray:
    """Mitsuba sensor ``to_world`` (4, 4) for a COLMAP view.

    Mitsuba's camera frame has x left and y up (z forward), COLMAP's x right and y down, so
    world_from_mitsuba = world_from_cam @ diag(-1, -1, 1).
    """
    world_from_cam = np.eye(4)
    rot, t = view.cam_from_world[:, :3], view.cam_from_world[:, 3]
    world_from_cam[:3, :3] = rot.T
    world_from_cam[:3, 3] = -rot.T @ t
    return world_from_cam @ np.diag([-1.0, -1.0, 1.0, 1.0])


def mitsuba_envmap_to_world() -> np.ndarray:
    """``to_world`` of a Mitsuba ``envmap`` that reads a map in the project's convention.

    Mitsuba looks a direction up at u = atan2(x', -z') / 2 pi, v = acos(y') / pi in the
    emitter frame; ours is u = atan2(y, x) / 2 pi, v = acos(z) / pi. Hence
    (x', y', z') = (y, z, -x), i.e. local_from_world below, and to_world is its transpose.
    """
    local_from_world = np.array([[0, 1, 0, 0], [0, 0, 1, 0], [-1, 0, 0, 0], [0, 0, 0, 1.0]])
    return local_from_world.T


def mitsuba_envmap_bitmap(envmap: np.ndarray, upsample: int = 4) -> np.ndarray:
    """Resample a lat-long map of ours into the layout Mitsuba's ``envmap`` interpolates.

    Mitsuba puts column i at azimuth 2 pi (i + 0.5) / W (pixel centres, like us) but row j at
    polar angle pi j / (H - 1) (rows from pole to pole inclusive), where ours are at
    pi (j + 0.5) / H. Handing it our pixels unchanged shifts the map by up to half a row
    (measured on a random map in [0.5, 2]: errors up to 0.53). So we evaluate our map, bilinearly,
    at Mitsuba's sample directions, ``upsample`` times finer so that its bilinear look-up then
    reproduces ours to second order.
    """
    h = envmap.shape[0] * upsample
    w = 2 * h
    theta = np.pi * np.arange(h) / (h - 1)
    phi = 2 * np.pi * (np.arange(w) + 0.5) / w
    st, ct = np.sin(theta)[:, None], np.cos(theta)[:, None]
    dirs = np.stack(
        [st * np.cos(phi)[None, :], st * np.sin(phi)[None, :], np.broadcast_to(ct, (h, w))], axis=-1
    )
    return np.asarray(sphere.latlong_bilinear(envmap, dirs), dtype=np.float32)


def mitsuba_mesh(mesh: Mesh, bsdf: dict[str, Any]) -> Any:
    """A Mitsuba mesh named ``object`` with the mesh's vertices, normals and faces.

    Parameters
    ----------
    mesh : Mesh
    bsdf : dict
        The BSDF, as a ``mi.load_dict`` dictionary.

    Returns
    -------
    mitsuba.Mesh
        Per-vertex attributes are the caller's to add (``add_attribute``).
    """
    mi = _mitsuba()
    props = mi.Properties()
    props["bsdf"] = mi.load_dict(bsdf)
    shape = mi.Mesh("object", mesh.n_vertices, len(mesh.faces), props, has_vertex_normals=True)
    params = mi.traverse(shape)
    params["vertex_positions"] = mi.Float(mesh.vertices.astype(np.float32).ravel())
    params["vertex_normals"] = mi.Float(mesh.normals.astype(np.float32).ravel())
    params["faces"] = mi.UInt32(mesh.faces.astype(np.uint32).ravel())
    params.update()
    return shape


def mitsuba_scene(
    mesh: Mesh,
    albedo: np.ndarray,
    lobe_weights: np.ndarray,
    lobe_exponents: Sequence[float],
    envmap: np.ndarray,
    view: View | None = None,
    *,
    spp: int = 64,
    max_depth: int = 2,
) -> Any:
    """Build a Mitsuba scene: the mesh with its per-vertex BSDF, an environment map, a camera.

    Parameters
    ----------
    mesh : Mesh
        Vertices, faces and the shading normals Mitsuba interpolates.
    albedo : ndarray of shape (n, 3)
    lobe_weights : ndarray of shape (n, n_lobes)
    lobe_exponents : sequence of float of length n_lobes
    envmap : ndarray of shape (h, 2 h, 3)
        Linear lat-long map in the project's convention.
    view : View, optional
        Camera; a small default one when None (for ray queries only).
    """
    mi = _mitsuba()
    n = mesh.n_vertices
    if albedo.shape != (n, 3):
        raise ValueError(f"{albedo.shape=} but expected ({n}, 3)")
    if lobe_weights.shape != (n, len(lobe_exponents)):
        raise ValueError(f"{lobe_weights.shape=} but expected ({n}, {len(lobe_exponents)})")
    if envmap.ndim != 3 or envmap.shape[1] != 2 * envmap.shape[0] or envmap.shape[2] != 3:
        raise ValueError(f"{envmap.shape=} but expected (h, 2h, 3)")
    shape = mitsuba_mesh(
        mesh,
        {"type": BSDF_NAME, "exponents": ",".join(repr(float(e)) for e in lobe_exponents)},
    )
    shape.add_attribute("vertex_albedo", 3, mi.Float(albedo.astype(np.float32).ravel()))
    for b in range(len(lobe_exponents)):
        shape.add_attribute(
            f"vertex_lobe{b}", 1, mi.Float(lobe_weights[:, b].astype(np.float32).ravel())
        )
    if view is None:
        view = pinhole_view(
            "probe",
            width=16,
            height=16,
            focal=16.0,
            cam_from_world=_look_at(np.array([0, -4.0, 0]), np.zeros(3)),
        )
    focal = float(view.camera.params[0])
    cx, cy = float(view.camera.params[2]), float(view.camera.params[3])
    sensor = {
        "type": "perspective",
        "fov": math.degrees(2 * math.atan(0.5 * view.width / focal)),
        "fov_axis": "x",
        "principal_point_offset_x": (cx - 0.5 * view.width) / view.width,
        "principal_point_offset_y": (cy - 0.5 * view.height) / view.height,
        "to_world": mi.ScalarTransform4f(mitsuba_to_world(view)),
        "film": {
            "type": "hdrfilm",
            "width": view.width,
            "height": view.height,
            "pixel_format": "rgb",
            "rfilter": {"type": "box"},
        },
        "sampler": {"type": "independent", "sample_count": spp},
    }
    return mi.load_dict(
        {
            "type": "scene",
            "integrator": {"type": "path", "max_depth": max_depth, "hide_emitters": False},
            "object": shape,
            "light": {
                "type": "envmap",
                "bitmap": mi.Bitmap(mitsuba_envmap_bitmap(envmap)),
                "to_world": mi.ScalarTransform4f(mitsuba_envmap_to_world()),
            },
            "sensor": sensor,
        }
    )


def render(scene: Any, seed: int) -> np.ndarray:
    """Render a Mitsuba scene to a linear RGB array (h, w, 3) float32."""
    mi = _mitsuba()
    return np.asarray(mi.render(scene, seed=seed), dtype=np.float32)[..., :3]


def trace_radiance(
    scene: Any, origins: np.ndarray, targets: np.ndarray, *, spp: int = 256, seed: int = 0
) -> tuple[np.ndarray, np.ndarray]:
    """Radiance arriving at ``origins`` from the surface points along rays towards ``targets``.

    This is the "true rendered value" of a surface point seen from a camera centre: Mitsuba's
    path integrator evaluated along that one ray, averaged over ``spp`` samples.

    Returns
    -------
    mean : ndarray of shape (k, 3)
    stderr : ndarray of shape (k, 3)
        Standard error of the mean (the renderer's noise).
    """
    mi = _mitsuba()
    import drjit as dr

    origins = np.asarray(origins, dtype=np.float64)
    dirs = np.asarray(targets, dtype=np.float64) - origins
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    k = len(dirs)
    sampler = mi.load_dict({"type": "independent"})
    integrator = scene.integrator()
    total = np.zeros((k, 3))
    total_sq = np.zeros((k, 3))
    ray = mi.RayDifferential3f(
        o=mi.Point3f(*(origins.T.astype(np.float32))), d=mi.Vector3f(*(dirs.T.astype(np.float32)))
    )
    for s in range(spp):
        sampler.seed(seed * 100003 + s, k)
        value, _, _ = integrator.sample(scene, sampler, ray)
        arr = np.asarray(dr.detach(value), dtype=np.float64)
        if arr.shape == (3, k):
            arr = arr.T
        total += arr
        total_sq += arr**2
    mean = total / spp
    var = np.maximum(total_sq / spp - mean**2, 0.0)
    return mean, np.sqrt(var / max(spp - 1, 1))


def vertex_targets(mesh: Mesh, vertex_ids: np.ndarray, nudge: float = 1e-3) -> np.ndarray:
    """Points a hair inside a face next to each vertex, shape (k, 3).

    A ray aimed exactly at a mesh vertex can slip between the triangles that share it (float32,
    non-watertight intersection tests); aiming ``nudge`` of the way towards the centroid of one
    adjacent face hits the surface where its attributes equal the vertex's to O(nudge).
    """
    first_face = np.full(mesh.n_vertices, -1, dtype=np.int64)
    for k in range(3):
        first_face[mesh.faces[::-1, k]] = np.arange(len(mesh.faces))[::-1]
    faces = first_face[vertex_ids]
    if (faces < 0).any():
        raise ValueError("some vertices are on no face")
    centroids = mesh.vertices[mesh.faces[faces]].mean(axis=1)
    points = mesh.vertices[vertex_ids]
    return np.asarray(points + nudge * (centroids - points))


def footprint_radiance(
    scene: Any, view: View, uv: np.ndarray, side_px: np.ndarray, *, spp: int = 256, seed: int = 0
) -> tuple[np.ndarray, np.ndarray]:
    """Mean radiance the camera sees over a square of ``side_px`` around each ``uv``.

    The reference for a footprint-filtered sample: camera rays through a centred
    sqrt(spp) x sqrt(spp) grid over the square, each traced by Mitsuba with one path sample.

    Returns
    -------
    mean, stderr : ndarray of shape (k, 3)
        The stderr is the spread of the ray values over sqrt(spp): an upper bound on the noise
        (it includes the radiance's variation across the square).
    """
    k = len(uv)
    m = max(1, round(math.sqrt(spp)))
    grid = (np.arange(m) + 0.5) / m - 0.5
    gx, gy = np.meshgrid(grid, grid)
    offsets = np.stack([gx.ravel(), gy.ravel()], axis=1)
    pix = uv[:, None, :] + offsets[None, :, :] * np.asarray(side_px)[:, None, None]
    dirs = view.pixel_rays(pix.reshape(-1, 2))
    origins = np.broadcast_to(view.centre, dirs.shape)
    value, _ = trace_radiance(scene, origins, origins + dirs, spp=1, seed=seed)
    value = value.reshape(k, m * m, 3)
    return value.mean(axis=1), value.std(axis=1) / math.sqrt(max(m * m - 1, 1))


def trace_hits(scene: Any, origins: np.ndarray, targets: np.ndarray) -> np.ndarray:
    """Distance along each ray from ``origins`` towards ``targets`` to the first hit (inf: none)."""
    mi = _mitsuba()
    dirs = np.asarray(targets, dtype=np.float64) - origins
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    ray = mi.Ray3f(
        o=mi.Point3f(*(np.asarray(origins, np.float32).T)),
        d=mi.Vector3f(*(dirs.astype(np.float32).T)),
    )
    si = scene.ray_intersect(ray)
    t = np.asarray(si.t, dtype=np.float64)
    return np.where(np.asarray(si.is_valid()), t, np.inf)


# --------------------------------------------------------------------------------------------
# The generator
# --------------------------------------------------------------------------------------------


def _coverage_masks(mesh: Mesh, view: View, caster: RayCaster, supersample: int = 4) -> np.ndarray:
    """Fraction of sub-pixel camera rays hitting the mesh, (h, w) float32."""
    w, h = view.width, view.height
    offs = (np.arange(supersample) + 0.5) / supersample
    cols = (np.arange(w)[:, None] + offs[None, :]).ravel()
    rows = (np.arange(h)[:, None] + offs[None, :]).ravel()
    uu, vv = np.meshgrid(cols, rows)
    dirs_world = view.pixel_rays(np.stack([uu.ravel(), vv.ravel()], 1))
    origins = np.broadcast_to(view.centre, dirs_world.shape)
    hit = caster.occluded(origins, dirs_world)
    hit = hit.reshape(h, supersample, w, supersample)
    return np.asarray(hit.mean(axis=(1, 3)), dtype=np.float32)


def _corrupt(
    image: np.ndarray, mask: np.ndarray, options: SyntheticOptions, rng: np.random.Generator
) -> np.ndarray:
    """Relative Gaussian noise on every pixel, then uniform random colours on some object pixels."""
    out = image * (1.0 + options.noise * rng.standard_normal(image.shape)).astype(np.float32)
    out = np.maximum(out, 0.0)
    if options.outlier_fraction > 0:
        ys, xs = np.nonzero(mask)
        pick = rng.random(len(ys)) < options.outlier_fraction
        out[ys[pick], xs[pick]] = rng.random((int(pick.sum()), 3)).astype(np.float32)
    return out.astype(np.float32)


def _render_photos(
    mesh: Mesh,
    albedo: np.ndarray,
    lobe_weights: np.ndarray,
    views: Sequence[View],
    lights: Sequence[tuple[np.ndarray, dict[str, Any]]],
    options: SyntheticOptions,
    out: Path,
    *,
    photo_format: str,
    seed_offset: int,
    spp: int,
    corrupt: bool = False,
) -> list[dict[str, Any]]:
    """Render, expose and write one photo per view; return their manifest entries.

    Writes ``out/photos/<name>``, ``out/masks/<stem>.png`` and ``out/envmaps/<stem>.exr``.
    Photo k is rendered with ``spp`` samples per pixel and Mitsuba seed
    ``options.seed * 1000 + seed_offset + k``. Entry paths are relative to ``out``.
    """
    caster = RayCaster(mesh.vertices, mesh.faces)
    (out / "photos").mkdir(parents=True, exist_ok=True)
    photos = []
    counter = Progress(len(views), f"render {out.name}/photos", unit="photos", logger=log)
    for k, (view, (env, info)) in enumerate(zip(views, lights, strict=True)):
        t0 = time.perf_counter()
        scene = mitsuba_scene(
            mesh,
            albedo,
            lobe_weights,
            options.lobe_exponents,
            env,
            view,
            spp=spp,
            max_depth=options.max_depth,
        )
        image = render(scene, seed=options.seed * 1000 + seed_offset + k)
        coverage = _coverage_masks(mesh, view, caster)
        mask = coverage >= 0.5
        peak = image.max(axis=2)[mask]
        level = float(np.quantile(peak, 1.0 - options.clip_fraction)) if peak.size else 1.0
        exposure = 1.0 / max(level, 1e-12)
        image *= exposure
        if corrupt and (options.noise > 0 or options.outlier_fraction > 0):
            image = _corrupt(image, mask, options, np.random.default_rng((options.seed, 2, k)))
        stem = Path(view.name).stem
        if photo_format == "png":
            encoded = linear_to_srgb(np.clip(image, 0.0, 1.0))
            write_png(out / "photos" / view.name, np.round(encoded * 255.0).astype(np.uint8))
        else:
            write_exr(out / "photos" / view.name, image)
        write_mask(out / "masks" / f"{stem}.png", mask)
        write_exr(out / "envmaps" / f"{stem}.exr", env * np.float32(exposure))
        clipped = float((image.max(axis=2)[mask] >= 1.0).mean()) if mask.any() else 0.0
        photos.append(
            {
                "name": view.name,
                "envmap": f"envmaps/{stem}.exr",
                "exposure": exposure,
                "object_pixels": int(mask.sum()),
                "clipped_fraction": clipped,
                "seconds": round(time.perf_counter() - t0, 3),
                "spp": spp,
                **info,
            }
        )
        log.info(
            "rendered %s (%d/%d) in %.1f s", view.name, k + 1, len(views), time.perf_counter() - t0
        )
        counter.advance()
    counter.close()
    return photos


def generate_scene(
    options: SyntheticOptions, out_dir: str | Path, *, base_dir: str | Path = "."
) -> dict[str, Any]:
    """Render a synthetic scene with ground truth into ``out_dir``.

    Writes ``photos/``, ``masks/``, ``sparse/`` (COLMAP text model of the true cameras),
    ``envmaps/<photo stem>.exr`` (true lat-long maps, exposure included), ``mesh.ply``,
    ``truth.npz`` (albedo, lobe weights and exponents, material index per vertex) and
    ``manifest.json``, each file atomically. The held-out set goes to ``test/`` with the same
    layout (``test/photos/test_XXX.exr`` linear, ``test/masks/``, ``test/envmaps/``,
    ``test/sparse/``); its folders exist, empty, when ``n_test_photos`` is 0.

    Parameters
    ----------
    options : SyntheticOptions
    out_dir : path
    base_dir : path
        Folder that relative mesh and probe paths are resolved against.

    Returns
    -------
    dict
        The manifest; ``"test_photos"`` lists the held-out photos (paths relative to
        ``out_dir``).

    Notes
    -----
    The held-out cameras and lights come from their own random stream, seeded by
    ``(seed, 1)``: the training photos are the same whatever ``n_test_photos`` is. Their
    cameras form a ring of their own (``n_test_photos`` azimuth strata turned by half a stratum,
    the elevation strata shifted by half, their own jitter), and their lights are new draws
    (other probe azimuths, other sun directions).
    """
    start = time.perf_counter()
    out = Path(out_dir)
    base = Path(base_dir)
    rng = np.random.default_rng(options.seed)
    if options.mesh == "procedural":
        raw_v, raw_f = procedural_mesh(options.subdivisions, options.seed)
        vertices = _normalise_geometry(raw_v, "z")
    else:
        path = Path(options.mesh) if Path(options.mesh).is_absolute() else base / options.mesh
        loaded = load_mesh(path)
        raw_f = loaded.faces
        vertices = _normalise_geometry(loaded.vertices, options.up_axis)
    mesh = make_mesh(vertices, raw_f, source="synthetic mesh")
    material, albedo, lobe_weights = _materials(mesh.vertices, options, rng)
    views = _cameras(options, rng)
    lights = _envmaps(options, base, rng, same=options.same_light)
    test_rng = np.random.default_rng((options.seed, 1))
    test_views = _cameras(options, test_rng, options.test_photo_names(), phase=0.5)
    test_lights = _envmaps(options, base, test_rng, count=options.n_test_photos)

    photos = _render_photos(
        mesh,
        albedo,
        lobe_weights,
        views,
        lights,
        options,
        out,
        photo_format=options.format,
        seed_offset=0,
        spp=options.spp,
        corrupt=True,
    )
    test_dir = out / "test"
    for sub in ("photos", "masks", "envmaps", "sparse"):
        (test_dir / sub).mkdir(parents=True, exist_ok=True)
    test_photos = _render_photos(
        mesh,
        albedo,
        lobe_weights,
        test_views,
        test_lights,
        options,
        test_dir,
        photo_format="exr",
        seed_offset=options.n_photos,
        spp=options.spp if options.test_spp is None else options.test_spp,
    )
    for entry in test_photos:
        stem = Path(entry["name"]).stem
        entry["photo"] = f"test/photos/{entry['name']}"
        entry["mask"] = f"test/masks/{stem}.png"
        entry["envmap"] = f"test/envmaps/{stem}.exr"
    if test_views:
        write_colmap_text(test_dir / "sparse", test_views)
    write_colmap_text(out / "sparse", views)
    save_mesh_ply(out / "mesh.ply", mesh, colors=linear_to_srgb(albedo))
    atomic_savez(
        out / "truth.npz",
        albedo=albedo.astype(np.float32),
        lobe_weights=lobe_weights.astype(np.float32),
        lobe_exponents=np.asarray(options.lobe_exponents, dtype=np.float64),
        material=material,
    )
    import mitsuba

    manifest = {
        "generator": "relight.synthetic",
        "mitsuba": mitsuba.__version__,
        "variant": _MITSUBA_VARIANT,
        "options": asdict(options),
        "n_vertices": mesh.n_vertices,
        "n_faces": len(mesh.faces),
        "model": "f = albedo/pi + sum_b w_b (N_b+2)/(2 pi) max(0, wi . mirror(wo))^N_b",
        "photos": photos,
        "test_photos": test_photos,
        "seconds": round(time.perf_counter() - start, 3),
    }
    with atomic_path(out / "manifest.json") as tmp:
        Path(tmp).write_text(json.dumps(manifest, indent=2) + "\n")
    return manifest
