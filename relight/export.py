"""The relit asset for other tools: a glTF binary, a PLY and the environment maps as images.

``export/`` (written by the ``export`` and ``export_envmap`` rules) holds

* ``model.glb``: the mesh (world frame, +Z up, under a node that turns it to glTF's +Y up),
  vertex normals, ``COLOR_0`` = the linear diffuse albedo clipped to [0, 1] (glTF vertex
  colours are linear), a diffuse material (metallic 0, roughness 1), and every per-vertex
  number of the model as application-specific attributes (``_ALBEDO``, ``_W_<LOBE>``,
  ``_BETA_<m>``, ``_OBSERVED``) described in the mesh's ``extras["relight"]`` with the basis,
  the materials and the gauge;
* ``model.ply``: the mesh with 8-bit sRGB ``red/green/blue`` of the albedo (what viewers such
  as MeshLab show as they are), float ``albedo_r/g/b`` (linear), ``observed`` and
  ``quality`` (= ``observed``, which MeshLab can colour by);
* ``envmaps/<stem>.exr`` (a copy of ``relight/<stem>.exr``), ``envmaps/<stem>.png`` (the
  same map tone-mapped by :func:`tonemap_envmap`) and ``envmaps/<stem>.json`` (the tone map's
  exposure);
* ``manifest.json``: what each file holds, the conventions and counts.

Unobserved vertices take their neighbours' values (:func:`relight.model.fill_unobserved`),
as in ``materials.ply``; ``_OBSERVED`` / ``observed`` says which ones were fitted.
"""

from __future__ import annotations

import json
import logging
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Final

import numpy as np
import numpy.typing as npt

from relight.imageio import atomic_path, atomic_write_bytes

__all__ = [
    "EXPORT_FORMAT",
    "GLTF_FROM_WORLD",
    "TONEMAP_PERCENTILE",
    "VertexExport",
    "check_model_arrays",
    "export_envmap",
    "export_model",
    "glb_attributes",
    "glb_bytes",
    "tonemap_envmap",
    "vertex_export",
]

log = logging.getLogger(__name__)

EXPORT_FORMAT: Final = "relight-export-1"

GLTF_FROM_WORLD: Final = np.array(
    [[1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0], [0.0, -1.0, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0]]
)
"""Rotation of the glb's node: world (+Z up) to glTF (+Y up), (x, y, z) -> (x, z, -y).

It is the turn Blender's glTF exporter applies, so a Blender import gives back the world
coordinates; the vertex data themselves stay in the world frame."""

TONEMAP_PERCENTILE: Final = 99.0
"""Percentile of the lat-long map's pixel luminance that :func:`tonemap_envmap` maps to 1."""

LUMINANCE: Final = np.array([0.2126, 0.7152, 0.0722])
"""Rec. 709 / sRGB luminance weights of linear RGB."""

MODEL_ARRAYS: Final = ("light", "photo_names", "weights", "c", "beta", "observed", "basis", "gauge")
"""The arrays of ``model.npz`` an export reads (:mod:`relight.model`)."""

_COLOR_KEY: Final = "_RELIGHT_COLOR_0"  # renamed to COLOR_0 in the glTF tree


@dataclass(frozen=True, kw_only=True)
class VertexExport:
    """Per-vertex values of an export, unobserved vertices filled from their neighbours.

    Attributes
    ----------
    weights : ndarray of shape (V, B, 3), float32
        Basis weights (``weights[:, 0]`` is the linear diffuse albedo), filled.
    beta : ndarray of shape (V, M), float32
        Blending weights of the materials, filled the same way.
    observed : ndarray of shape (V,), bool
        Vertices fitted from data.
    reached : ndarray of shape (V,), bool
        Vertices that hold a value: observed, or joined to an observed one by edges. The
        others (parts of the mesh with no observed vertex) are 0.
    colour_linear : ndarray of shape (V, 3), float32
        The albedo clipped to [0, 1]: glTF ``COLOR_0``.
    colour_srgb : ndarray of shape (V, 3), uint8
        ``round(255 linear_to_srgb(colour_linear))``: the PLY's colours.
    """

    weights: npt.NDArray[np.float32]
    beta: npt.NDArray[np.float32]
    observed: npt.NDArray[np.bool_]
    reached: npt.NDArray[np.bool_]
    colour_linear: npt.NDArray[np.float32]
    colour_srgb: npt.NDArray[np.uint8]

    @property
    def albedo(self) -> npt.NDArray[np.float32]:
        """(V, 3) linear diffuse albedo, filled, not clipped."""
        return self.weights[:, 0, :]

    @property
    def n_clipped(self) -> int:
        """Vertices whose albedo leaves [0, 1] in some channel (clipped in the colours)."""
        return int(np.any((self.albedo < 0.0) | (self.albedo > 1.0), axis=1).sum())


def vertex_export(
    faces: npt.ArrayLike,
    weights: npt.ArrayLike,
    beta: npt.ArrayLike,
    observed: npt.ArrayLike,
) -> VertexExport:
    """Fill the unobserved vertices and encode the albedo as colours.

    Parameters
    ----------
    faces : array_like of shape (F, 3), int
        Triangles indexing the V vertices.
    weights : array_like of shape (V, B, 3)
        Per-vertex RGB basis weights; ``weights[:, 0]`` is the Lambert weight, the albedo.
    beta : array_like of shape (V, M)
        Per-vertex blending weights of the M materials.
    observed : array_like of shape (V,), bool
        Vertices fitted from data; the others take the mean of their filled neighbours, ring
        by ring (:func:`relight.model.fill_unobserved`).

    Returns
    -------
    VertexExport

    Raises
    ------
    ValueError
        If a shape does not match or a face index is out of range.
    TypeError
        If ``observed`` is not boolean.

    Notes
    -----
    The weights and the blending weights are filled separately. Filling is a mean and the
    model's weights are linear in the blending weights (``weights = beta @ c``), so the two
    stay consistent.
    """
    w = np.asarray(weights)
    b = np.asarray(beta)
    obs = np.asarray(observed)
    f = np.asarray(faces)
    if w.ndim != 3 or w.shape[2] != 3 or w.shape[1] < 1:
        raise ValueError(f"weights.shape={w.shape} but expected (V, B, 3) with B >= 1")
    n_v = w.shape[0]
    if b.ndim != 2 or b.shape[0] != n_v:
        raise ValueError(f"beta.shape={b.shape} but expected ({n_v}, M)")
    if obs.shape != (n_v,):
        raise ValueError(f"observed.shape={obs.shape} but expected ({n_v},)")
    if obs.dtype != np.bool_:
        raise TypeError(f"observed.dtype={obs.dtype} but expected bool")
    if f.ndim != 2 or f.shape[1] != 3 or not np.issubdtype(f.dtype, np.integer):
        raise ValueError(f"faces.shape={f.shape}, dtype {f.dtype}, but expected (F, 3) integers")
    if f.size and (f.min() < 0 or f.max() >= n_v):
        raise ValueError(f"faces index [{f.min()}, {f.max()}] but there are {n_v} vertices")
    from relight.linearise import linear_to_srgb
    from relight.model import fill_unobserved

    filled_w = fill_unobserved(f, w.astype(np.float64), obs).astype(np.float32)
    filled_b = fill_unobserved(f, b.astype(np.float64), obs).astype(np.float32)
    reached = fill_unobserved(f, np.ones(n_v), obs) > 0.5
    linear = np.clip(filled_w[:, 0, :], 0.0, 1.0).astype(np.float32)
    srgb = np.round(255.0 * linear_to_srgb(linear)).astype(np.uint8)
    return VertexExport(
        weights=filled_w,
        beta=filled_b,
        observed=obs.copy(),
        reached=reached,
        colour_linear=linear,
        colour_srgb=srgb,
    )


def _attribute_name(text: str) -> str:
    """An application-specific glTF attribute name: ``_`` + upper case letters, digits, ``_``."""
    clean = "".join(ch if ch.isalnum() else "_" for ch in text.upper())
    return "_" + clean


def glb_attributes(lobe_names: Sequence[str], n_materials: int) -> dict[str, str]:
    """The glb's custom vertex attributes and what each holds, in file order."""
    lobe_keys = [_attribute_name(f"w_{lobe}") for lobe in lobe_names]
    if len(set(lobe_keys)) != len(lobe_keys):
        raise ValueError(f"basis names {list(lobe_names)} give clashing attribute names")
    out = {"_ALBEDO": "VEC3 float: linear diffuse albedo (Lambert weight), not clipped"}
    for b, (key, lobe) in enumerate(zip(lobe_keys, lobe_names, strict=True)):
        out[key] = f"VEC3 float: RGB weight of basis BRDF {b} ({lobe})"
    for m in range(n_materials):
        out[f"_BETA_{m}"] = f"SCALAR float: blending weight of material {m}"
    out["_OBSERVED"] = "SCALAR float: 1 = fitted from data, 0 = filled from neighbours"
    return out


def glb_bytes(
    vertices: npt.ArrayLike,
    faces: npt.ArrayLike,
    normals: npt.ArrayLike,
    data: VertexExport,
    lobe_names: Sequence[str],
    extras: Mapping[str, Any] | None = None,
) -> bytes:
    """The binary glTF 2.0 file of the relit mesh.

    Parameters
    ----------
    vertices : array_like of shape (V, 3)
        Positions in the world frame (+Z up); stored as they are, float32.
    faces : array_like of shape (F, 3), int
    normals : array_like of shape (V, 3)
        Unit vertex normals; zero rows (vertices on no face) are written as +Z, since glTF
        requires unit normals.
    data : VertexExport
        From :func:`vertex_export`.
    lobe_names : sequence of str
        Names of the B basis BRDFs (``BRDFBasis.names``), for the ``_W_<LOBE>`` attributes.
    extras : mapping, optional
        JSON-able values stored in the mesh's ``extras["relight"]`` (basis, materials, gauge,
        ...); the attribute descriptions are added to it as ``attributes``.

    Returns
    -------
    bytes
        The ``.glb`` file: one scene, one node (matrix :data:`GLTF_FROM_WORLD`), one mesh with
        one triangle primitive and one material.

    Raises
    ------
    ValueError
        If the shapes of the arrays do not agree.

    Notes
    -----
    glTF defines ``COLOR_0`` as linear (KhronosGroup/glTF#1638, clarified by #1729), a
    multiplier of the base colour; it is written as float32 VEC3, so dark albedos keep their
    precision. The material is the glTF metallic-roughness model with metallic 0 and
    roughness 1, the nearest it has to a Lambertian surface; without a material a viewer would
    use glTF's default, which is metallic.
    """
    import trimesh
    from trimesh.exchange.gltf import export_glb

    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    nrm = np.asarray(normals, dtype=np.float64)
    n_v = len(v)
    if v.ndim != 2 or v.shape[1] != 3:
        raise ValueError(f"vertices.shape={v.shape} but expected (V, 3)")
    if nrm.shape != (n_v, 3):
        raise ValueError(f"normals.shape={nrm.shape} but expected ({n_v}, 3)")
    if data.weights.shape[0] != n_v:
        raise ValueError(f"the export data have {data.weights.shape[0]} vertices but {n_v=}")
    if len(lobe_names) != data.weights.shape[1]:
        raise ValueError(
            f"{len(lobe_names)} lobe names but the weights have {data.weights.shape[1]} lobes"
        )
    length = np.linalg.norm(nrm, axis=1)
    nrm = np.where(length[:, None] > 1e-12, nrm / np.maximum(length, 1e-300)[:, None], 0.0)
    nrm[length <= 1e-12] = (0.0, 0.0, 1.0)

    described = glb_attributes(lobe_names, data.beta.shape[1])
    columns: list[np.ndarray] = [data.albedo]
    columns += [data.weights[:, b, :] for b in range(data.weights.shape[1])]
    columns += [data.beta[:, m] for m in range(data.beta.shape[1])]
    columns.append(data.observed.astype(np.float32))
    attributes: dict[str, Any] = {
        key: np.ascontiguousarray(col, dtype=np.float32)
        for key, col in zip(described, columns, strict=True)
    }
    attributes[_COLOR_KEY] = np.ascontiguousarray(data.colour_linear, dtype=np.float32)

    mesh = trimesh.Trimesh(
        vertices=v, faces=f, vertex_normals=nrm, vertex_attributes=attributes, process=False
    )
    mesh.metadata = {}
    scene = trimesh.Scene()
    scene.add_geometry(mesh, geom_name="relight", node_name="relight", transform=GLTF_FROM_WORLD)
    info = {"format": EXPORT_FORMAT, **dict(extras or {}), "attributes": described}

    def finish(tree: dict[str, Any]) -> None:
        (gltf_mesh,) = tree["meshes"]
        (primitive,) = gltf_mesh["primitives"]
        primitive["attributes"]["COLOR_0"] = primitive["attributes"].pop(_COLOR_KEY)
        materials = tree.setdefault("materials", [])
        materials.append(
            {
                "name": "relight_diffuse",
                "pbrMetallicRoughness": {
                    "baseColorFactor": [1.0, 1.0, 1.0, 1.0],
                    "metallicFactor": 0.0,
                    "roughnessFactor": 1.0,
                },
            }
        )
        primitive["material"] = len(materials) - 1
        gltf_mesh["extras"] = {"relight": info}
        tree["asset"]["generator"] = f"relight ({EXPORT_FORMAT}) via trimesh"

    out = export_glb(scene, include_normals=True, unitize_normals=False, tree_postprocessor=finish)
    return bytes(out)


def tonemap_envmap(
    latlong: npt.ArrayLike, percentile: float = TONEMAP_PERCENTILE
) -> tuple[npt.NDArray[np.uint8], dict[str, float]]:
    """An 8-bit sRGB picture of a linear environment map.

    Parameters
    ----------
    latlong : array_like of shape (H, W, 3)
        Linear RGB radiance.
    percentile : float, default 99
        The pixel luminance at this percentile is mapped to 1.

    Returns
    -------
    image : ndarray of shape (H, W, 3), uint8
        ``round(255 srgb(clip(exposure L, 0, 1)))`` per channel.
    info : dict
        ``exposure`` (the factor applied), ``reference_luminance`` (the luminance mapped to 1),
        ``percentile`` and ``clipped_fraction`` (pixels with some channel above 1 after the
        exposure).

    Raises
    ------
    ValueError
        If the map is not (H, W, 3) or ``percentile`` is not in (0, 100].

    Notes
    -----
    Luminance is ``0.2126 R + 0.7152 G + 0.0722 B`` (Rec. 709) over the pixels, each pixel
    counted once (not weighted by solid angle), after NaN, Inf and negative values are set
    to 0. When the percentile is 0 (a map dark but for a few pixels) the maximum is used
    instead; a black map stays black (exposure 1). The encoding is the sRGB OETF
    (:func:`relight.linearise.linear_to_srgb`).
    """
    from relight.linearise import linear_to_srgb

    img = np.asarray(latlong, dtype=np.float64)
    if img.ndim != 3 or img.shape[2] != 3 or 0 in img.shape:
        raise ValueError(f"latlong.shape={img.shape} but expected (H, W, 3)")
    if not 0.0 < float(percentile) <= 100.0:
        raise ValueError(f"{percentile=} but expected a value in (0, 100]")
    clean = np.where(np.isfinite(img), np.maximum(img, 0.0), 0.0)
    lum = clean @ LUMINANCE
    ref = float(np.percentile(lum, percentile))
    if ref <= 0.0:
        ref = float(lum.max())
    exposure = 1.0 / ref if ref > 0.0 else 1.0
    scaled = clean * exposure
    encoded = linear_to_srgb(np.clip(scaled, 0.0, 1.0).astype(np.float32))
    image = np.round(255.0 * encoded).astype(np.uint8)
    info = {
        "exposure": exposure,
        "reference_luminance": ref,
        "percentile": float(percentile),
        "clipped_fraction": float(np.mean(np.any(scaled > 1.0, axis=2))),
    }
    return image, info


# --------------------------------------------------------------------------------------------
# stages (file I/O)


def check_model_arrays(path: str | Path) -> None:
    """Fail with a message naming the file when ``model.npz`` lacks an array the export reads.

    Raises
    ------
    ValueError
        If the file cannot be opened as an ``.npz`` or an array of :data:`MODEL_ARRAYS` is
        missing.
    """
    try:
        with np.load(path) as archive:
            present = set(archive.files)
    except (OSError, ValueError) as err:
        raise ValueError(f"{path}: cannot read the relight model ({err})") from err
    missing = [key for key in MODEL_ARRAYS if key not in present]
    if missing:
        raise ValueError(
            f"{path}: the relight model lacks {', '.join(missing)} "
            f"(has {', '.join(sorted(present))}); rerun the relight rule"
        )


def _check_shapes(model: Any, n_vertices: int, model_path: Path, mesh_path: Path) -> None:
    """Fail with every mismatch between the model's arrays and the mesh, naming the files."""
    weights, beta, light = model.weights, model.beta, model.light
    problems = []
    if weights.ndim != 3 or weights.shape[2] != 3:
        problems.append(f"weights has shape {weights.shape} but expected (V, B, 3)")
    else:
        if weights.shape[0] != n_vertices:
            problems.append(
                f"weights has {weights.shape[0]} vertices but {mesh_path} has {n_vertices}"
            )
        if weights.shape[1] != len(model.basis):
            problems.append(
                f"weights has {weights.shape[1]} lobes but the basis has {len(model.basis)}"
            )
    if model.observed.shape != (n_vertices,):
        problems.append(f"observed has shape {model.observed.shape} but expected ({n_vertices},)")
    if beta.ndim != 2 or beta.shape[0] != n_vertices:
        problems.append(f"beta has shape {beta.shape} but expected ({n_vertices}, M)")
    if light.ndim != 4 or light.shape[0] != len(model.photo_names):
        problems.append(
            f"light has shape {light.shape} but expected ({len(model.photo_names)}, n, n, 3) "
            "for its photo_names"
        )
    if problems:
        raise ValueError(f"{model_path}: {'; '.join(problems)}")


def export_model(
    *,
    model: str | Path,
    mesh: str | Path,
    glb_out: str | Path,
    ply_out: str | Path,
    manifest_out: str | Path,
    scene: str | None = None,
) -> dict[str, Any]:
    """The ``export`` stage: write ``model.glb``, ``model.ply`` and ``manifest.json``.

    Parameters
    ----------
    model : path
        ``relight/model.npz``.
    mesh : path
        The mesh the model was fitted on (its vertex order).
    glb_out, ply_out, manifest_out : path
        The files written, each atomically.
    scene : str, optional
        The scene's name, recorded in the manifest.

    Returns
    -------
    dict
        The manifest. It lists, for each photo of the model, the files the ``export_envmap``
        rule writes beside it (``envmaps/<stem>.exr``, ``.png``, ``.json``).

    Raises
    ------
    ValueError
        If the model lacks arrays or does not match the mesh (the message names the file).
    """
    from relight.mesh import load_mesh, save_mesh_ply
    from relight.model import RelightModel, basis_to_spec

    model_path, mesh_path = Path(model), Path(mesh)
    check_model_arrays(model_path)
    fit = RelightModel.load(model_path)
    geometry = load_mesh(mesh_path)
    _check_shapes(fit, geometry.n_vertices, model_path, mesh_path)
    data = vertex_export(geometry.faces, fit.weights, fit.beta, fit.observed)
    lobes = list(fit.basis.names)
    extras = {
        "basis": basis_to_spec(fit.basis),
        "lobes": lobes,
        "materials": np.asarray(fit.c).tolist(),
        "gauge": fit.gauge,
        "photo_names": list(fit.photo_names),
    }
    glb = glb_bytes(geometry.vertices, geometry.faces, geometry.normals, data, lobes, extras)
    atomic_write_bytes(glb_out, glb)

    albedo = data.albedo
    observed = data.observed.astype(np.float32)
    ply_props = {
        "albedo_r": albedo[:, 0],
        "albedo_g": albedo[:, 1],
        "albedo_b": albedo[:, 2],
        "observed": observed,
        "quality": observed,
    }
    save_mesh_ply(ply_out, geometry, colors=data.colour_srgb, extra=ply_props)

    folder = Path(manifest_out).parent
    maps = {
        stem: {ext: f"envmaps/{stem}.{ext}" for ext in ("exr", "png", "json")}
        for stem in sorted(Path(name).stem for name in fit.photo_names)
    }
    manifest = {
        "format": EXPORT_FORMAT,
        "scene": scene,
        "source": {"model": str(model_path), "mesh": str(mesh_path)},
        "n_vertices": geometry.n_vertices,
        "n_faces": len(geometry.faces),
        "n_observed": int(data.observed.sum()),
        "n_filled": int((data.reached & ~data.observed).sum()),
        "n_unreached": int((~data.reached).sum()),
        "n_colour_clipped": data.n_clipped,
        "glb": {
            "file": _relative(glb_out, folder),
            "bytes": len(glb),
            "frame": "vertex data in the world frame (+Z up); the node's matrix turns it to "
            "glTF's +Y up: (x, y, z) -> (x, z, -y)",
            "COLOR_0": "float VEC3, linear diffuse albedo clipped to [0, 1] (glTF: linear)",
            "material": "metallic 0, roughness 1, base colour 1 (times COLOR_0)",
            "attributes": glb_attributes(lobes, data.beta.shape[1]),
            "extras": "meshes[0].extras.relight: basis, lobes, materials, gauge, photo_names",
        },
        "ply": {
            "file": _relative(ply_out, folder),
            "red/green/blue": "uchar, round(255 sRGB(clip(albedo, 0, 1)))",
            "albedo_r/g/b": "float, linear diffuse albedo, not clipped",
            "observed": "float, 1 = fitted from data, 0 = filled from neighbours",
            "quality": "float, = observed (MeshLab's per-vertex quality)",
        },
        "envmaps": maps,
        "tone_map": _tone_map(TONEMAP_PERCENTILE),
        "basis": extras["basis"],
        "lobes": lobes,
        "gauge": fit.gauge,
    }
    with atomic_path(manifest_out) as tmp:
        Path(tmp).write_text(json.dumps(manifest, indent=2) + "\n")
    log.info(
        "exported %d vertices (%d observed, %d filled, %d unreached) to %s and %s",
        manifest["n_vertices"],
        manifest["n_observed"],
        manifest["n_filled"],
        manifest["n_unreached"],
        glb_out,
        ply_out,
    )
    return manifest


def export_envmap(
    envmap: str | Path,
    exr_out: str | Path,
    png_out: str | Path,
    info_out: str | Path,
    percentile: float = TONEMAP_PERCENTILE,
) -> dict[str, Any]:
    """The ``export_envmap`` stage: copy a photo's lat-long EXR, write its tone-mapped PNG.

    Parameters
    ----------
    envmap : path
        ``relight/<stem>.exr``, a linear lat-long map (H, 2H, 3).
    exr_out : path
        Its copy (the same bytes), written atomically.
    png_out : path
        The 8-bit sRGB picture of :func:`tonemap_envmap`, written atomically.
    info_out : path
        JSON of the tone map's ``info`` (``exposure``: PNG = sRGB(exposure EXR)) and the
        tone map's description, written atomically.
    percentile : float, default 99

    Returns
    -------
    dict
        What ``info_out`` holds.

    Raises
    ------
    relight.imageio.ImageError
        If ``envmap`` is not a readable EXR.
    ValueError
        If it is not an (H, 2H, 3) map.
    """
    from relight.imageio import read_exr, write_png

    source = Path(envmap)
    latlong = read_exr(source)
    h, w = latlong.shape[:2]
    if w != 2 * h:
        raise ValueError(f"{source}: {w} x {h} pixels but a lat-long map is 2 H x H")
    image, info = tonemap_envmap(latlong, percentile)
    atomic_write_bytes(exr_out, source.read_bytes())
    write_png(png_out, image)
    record = {"source": str(source), **info, "tone_map": _tone_map(percentile)}
    with atomic_path(info_out) as tmp:
        Path(tmp).write_text(json.dumps(record, indent=2) + "\n")
    log.info(
        "%s: exposure %.4g (%.2f %% of pixels clip)",
        png_out,
        info["exposure"],
        100 * info["clipped_fraction"],
    )
    return record


def _tone_map(percentile: float) -> str:
    """How the PNGs are made, as the manifest and the sidecars state it."""
    return (
        f"exposure = 1 / (the {percentile:g}th percentile of pixel luminance "
        "0.2126 R + 0.7152 G + 0.0722 B, or the maximum where that is 0), then the sRGB OETF, "
        "clipped to [0, 1], 8 bits"
    )


def _relative(path: str | Path, folder: Path) -> str:
    try:
        return str(Path(path).resolve().relative_to(folder.resolve()))
    except ValueError:
        return str(path)
