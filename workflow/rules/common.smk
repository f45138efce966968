# Input functions and helpers shared by the stage rules. No rules here.
import json
from pathlib import Path
from types import SimpleNamespace

import yaml
from snakemake.exceptions import WorkflowError

from relight.scene import SceneError, load_scene, resolve_scene

RESULTS = str(Path(config["results"]))
SCENES_DIR = Path(workflow.basedir) / "config" / "scenes"
with open(Path(workflow.basedir) / "workflow" / "schemas" / "scene.schema.yaml") as _fh:
    SCENE_SCHEMA = yaml.safe_load(_fh)

_SCENE_CACHE = {}


def _load(spec):
    if spec not in _SCENE_CACHE:
        try:
            scene = load_scene(resolve_scene(spec, SCENES_DIR), SCENE_SCHEMA)
        except SceneError as err:
            raise WorkflowError(str(err)) from None
        _SCENE_CACHE[spec] = scene
        _SCENE_CACHE.setdefault(scene.name, scene)
    return _SCENE_CACHE[spec]


# The configured scene may be a path; register it under its name so that wildcards find it.
DEFAULT_SCENE = _load(config["scene"]).name


def get_scene(name):
    """The Scene for a results-folder name (a wildcard value)."""
    return _load(name)


def sdir(name):
    return f"{RESULTS}/{name}"


def scene_outputs(name):
    """Final outputs of a scene: what `rule all` and `scene=NAME` build."""
    scene = get_scene(name)
    if is_reconstructed(scene.name):
        check_reconstructable(scene)
    base = sdir(scene.name)
    outputs = [
        f"{base}/relight/model.npz",
        f"{base}/relight/materials.ply",
        f"{base}/relight/metrics.json",
        f"{base}/relight/rerender.json",
    ]
    if scene.is_synthetic:
        outputs.append(f"{base}/evaluation/evaluation.json")
    outputs.append(f"{base}/report/report.html")
    stems = photo_stems(SimpleNamespace(scene=scene.name))
    outputs += [f"{base}/export/{name}" for name in ("model.glb", "model.ply", "manifest.json")]
    exports = [f"envmaps/{stem}.{ext}" for stem in stems for ext in ("exr", "png", "json")]
    outputs += [f"{base}/export/{name}" for name in exports]
    return outputs + [f"{base}/relight/{stem}.exr" for stem in stems]


def default_scene_outputs(wildcards):
    return scene_outputs(DEFAULT_SCENE)


def scene_target_inputs(wildcards):
    return scene_outputs(wildcards.scene)


def scene_encoding(wildcards):
    return get_scene(wildcards.scene).encoding


# A scene is a safe folder name (relight.scene.resolve_scene); a photo is a file's stem, never
# hidden (list_photos skips those), so neither can climb out of the results folder with '..'.
wildcard_constraints:
    scene=r"(?![^/]*\.\.)[A-Za-z0-9][A-Za-z0-9_.\-]*",
    photo=r"(?!\.)[^/\\]+",


# ---- photos, masks and cameras of a scene ---------------------------------------------------


def synthetic_dir(wildcards):
    return f"{sdir(wildcards.scene)}/synthetic"


def inventory_inputs(wildcards):
    """What the inventory reads: the photo and mask files (or the synthetic manifest) and cameras."""
    scene = get_scene(wildcards.scene)
    if scene.is_synthetic:
        return {"manifest": f"{synthetic_dir(wildcards)}/manifest.json"}
    if scene.geometry_source == "reconstruct":
        check_reconstructable(scene)
    photos_dir = scene.resolve(scene.data["photos"])
    masks_dir = scene.resolve(scene.data.get("masks"))
    files = {"photos": [str(p) for p in check_photo_names(scene, photos_dir, masks_dir)]}
    if masks_dir is not None:
        files["masks"] = sorted(str(p) for p in masks_dir.iterdir() if p.is_file())
    return files


def check_photo_names(scene, photos_dir, masks_dir):
    """The photo files, after the checks that need only their names (at planning time)."""
    from relight.inventory import InventoryError, check_photo_folder

    try:
        return check_photo_folder(photos_dir, masks_dir)
    except InventoryError as err:
        raise WorkflowError(f"scene {scene.path}: {err}") from None


def inventory_params(wildcards):
    scene = get_scene(wildcards.scene)
    base = synthetic_dir(wildcards)
    if scene.is_synthetic:
        return {"photos": f"{base}/photos", "masks": f"{base}/masks",
                "cameras": f"{base}/sparse", "encoding": scene.encoding,
                "geometry": "synthetic"}
    geometry = scene.data["geometry"]
    cameras = scene.resolve(geometry.get("cameras")) if geometry["source"] == "given" else None
    return {
        "photos": str(scene.resolve(scene.data["photos"])),
        "masks": str(scene.resolve(scene.data.get("masks"))) if scene.data.get("masks") else None,
        "cameras": str(cameras) if cameras else None,
        "encoding": scene.encoding,
        "geometry": geometry["source"],
    }


def inventory(wildcards):
    """The inventory (a checkpoint): photos accepted for this scene."""
    path = checkpoints.inventory.get(scene=wildcards.scene).output.inventory
    with open(path) as fh:
        return json.load(fh)


def photo_entry(wildcards):
    for entry in inventory(wildcards)["photos"]:
        if entry["stem"] == wildcards.photo:
            return entry
    raise WorkflowError(f"scene {wildcards.scene}: no usable photo named {wildcards.photo}")


def linearise_inputs(wildcards):
    entry = photo_entry(wildcards)
    files = {"photo": entry["path"]}
    if entry.get("mask"):
        files["mask"] = entry["mask"]
    return files


def photo_stems(wildcards):
    """Stems of the photos every per-photo stage runs on: the inventory's usable photos, and
    for reconstructed geometry only those that structure from motion registered."""
    stems = [entry["stem"] for entry in inventory(wildcards)["photos"]]
    if is_reconstructed(wildcards.scene):
        with open(sfm_outputs(wildcards).report) as fh:
            registered = {Path(name).stem for name in json.load(fh)["registered"]}
        stems = [stem for stem in stems if stem in registered]
    return stems


# ---- geometry ------------------------------------------------------------------------------


def given_geometry_inputs(wildcards):
    scene = get_scene(wildcards.scene)
    if scene.is_synthetic:
        base = synthetic_dir(wildcards)
        return {"mesh": f"{base}/mesh.ply", "manifest": f"{base}/manifest.json"}
    geometry = scene.data["geometry"]
    cameras = scene.resolve(geometry["cameras"])
    return {
        "mesh": str(scene.resolve(geometry["mesh"])),
        "cameras": [str(p) for p in sorted(cameras.iterdir()) if p.suffix in (".txt", ".bin")],
    }


def given_cameras_dir(wildcards):
    scene = get_scene(wildcards.scene)
    if scene.is_synthetic:
        return f"{synthetic_dir(wildcards)}/sparse"
    return str(scene.resolve(scene.data["geometry"]["cameras"]))


def is_reconstructed(name):
    """Whether the scene's mesh and cameras come from the sfm/mvs/mesh stages."""
    return get_scene(name).geometry_source == "reconstruct"


def check_reconstructable(scene):
    """Fail at planning time when a reconstruct scene cannot have enough photos for SfM."""
    from relight.scene import list_photos

    photos_dir = scene.resolve(scene.data["photos"])
    if not photos_dir.is_dir():
        raise WorkflowError(f"{scene.path}: photo folder {photos_dir} does not exist")
    n = len(list_photos(photos_dir))
    if n < 3:
        raise WorkflowError(
            f"{scene.path}: geometry source 'reconstruct' needs at least 3 photos for structure "
            f"from motion (about 10 or more that overlap work well) but {photos_dir} has {n}; "
            "add photos or give the geometry (geometry: {source: given, mesh: ..., cameras: ...})"
        )


def sfm_outputs(wildcards):
    """The sfm checkpoint's outputs (runs it first): model, cameras, report."""
    return checkpoints.sfm.get(scene=wildcards.scene).output


def geometry_files(wildcards):
    """Mesh and camera model every downstream stage reads.

    Given geometry: the validated copies in geometry/. Reconstructed geometry: the cleaned
    mesh (mesh/mesh.ply) and the registered photos' cameras (sfm/cameras, the distorted
    cameras of the original photos, named by the photos' file names).
    """
    base = sdir(wildcards.scene)
    if is_reconstructed(wildcards.scene):
        return {"mesh": f"{base}/mesh/mesh.ply", "cameras": f"{base}/sfm/cameras"}
    return {"mesh": f"{base}/geometry/mesh.ply", "cameras": f"{base}/geometry/cameras"}


def geometry_mesh(wildcards):
    return geometry_files(wildcards)["mesh"]


def per_photo_samples(wildcards):
    base = sdir(wildcards.scene)
    return [f"{base}/samples/per_photo/{stem}.npz" for stem in photo_stems(wildcards)]


def synthetic_options(wildcards):
    return dict(get_scene(wildcards.scene).data["synthetic"])


def scene_dir(wildcards):
    return str(get_scene(wildcards.scene).path.parent)


def per_photo_rerender_metrics(wildcards):
    base = sdir(wildcards.scene)
    return [f"{base}/relight/rerender/{stem}.json" for stem in photo_stems(wildcards)]


def scene_reflectance(wildcards):
    return dict(get_scene(wildcards.scene).data["reflectance"])


_RESOLUTION_CACHE = {}


def visibility_choice(wildcards):
    """The map resolution of a scene (relight.mapres): visibility.resolution, or for 'auto'
    the one the sharpest lobe of the scene's basis needs; a dict, logged by the visibility job."""
    from relight.mapres import AUTO, resolve_resolution
    from relight.model import basis_from_config

    requested = config["visibility"]["resolution"]
    key = (wildcards.scene, requested, config["visibility"].get("max_resolution", 32))
    if key not in _RESOLUTION_CACHE:
        scene = get_scene(wildcards.scene)
        try:
            basis = None
            if requested == AUTO:
                basis = basis_from_config(dict(scene.data["reflectance"]), scene.path.parent)
            cap = config["visibility"].get("max_resolution", 32)
            _RESOLUTION_CACHE[key] = resolve_resolution(
                requested, basis, max_resolution=cap
            ).as_dict()
        except ValueError as err:
            raise WorkflowError(f"scene {scene.path}: {err}") from None
    return _RESOLUTION_CACHE[key]


def visibility_options(wildcards):
    """config['visibility'] with the resolution resolved (an int, whatever was asked)."""
    options = {k: v for k, v in config["visibility"].items() if k != "max_resolution"}
    return {**options, "resolution": visibility_choice(wildcards)["resolution"]}


# ---- the report -------------------------------------------------------------------------


def report_inputs(wildcards):
    """Everything the report reads (the report rule's input function), the outputs of a finished
    run and the user's light probes (config report.probes)."""
    base = sdir(wildcards.scene)
    stems = photo_stems(wildcards)
    files = {
        **geometry_files(wildcards),
        "inventory": f"{base}/inventory.json",
        "model": f"{base}/relight/model.npz",
        "visibility": f"{base}/visibility/visibility.npz",
        "metrics": f"{base}/relight/metrics.json",
        "rerender": f"{base}/relight/rerender.json",
        "masks": [f"{base}/images/{stem}.mask.png" for stem in stems],
        "envmaps": [f"{base}/relight/{stem}.exr" for stem in stems],
        "rerenders": [f"{base}/relight/rerender/{stem}.png" for stem in stems],
        "probes": list(config["report"]["probes"]),
    }
    if is_reconstructed(wildcards.scene):
        files["sfm_report"] = f"{base}/sfm/report.json"
        files["mesh_report"] = f"{base}/mesh/report.json"
    if get_scene(wildcards.scene).is_synthetic:
        files["evaluation"] = f"{base}/evaluation/evaluation.json"
    return files


def report_geometry(wildcards):
    """Where the scene's mesh and cameras came from: synthetic, given or reconstruct."""
    scene = get_scene(wildcards.scene)
    return "synthetic" if scene.is_synthetic else scene.geometry_source
