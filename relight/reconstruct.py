"""The workflow's reconstruction stages: photos -> SfM model -> fused points -> clean mesh.

Each function is what one rule of ``workflow/rules/{sfm,mvs,mesh}.smk`` runs: it unpacks the
stage's options, calls the kernels (:mod:`relight.sfm`, :mod:`relight.mvs`,
:mod:`relight.meshclean`) and writes the stage's files and report.

Cameras of a reconstructed scene
--------------------------------
The camera model every later stage reads (``sfm/cameras``) holds the *distorted* cameras of
the upright SfM model (``SIMPLE_RADIAL`` by default), one per registered photo, named by the
photo's file name. They describe the original photos' pixels, so the linearise stage reads the
photos themselves (no resampling, no second JPEG compression, HDR photos keep their linear
values) and the samples stage projects through the distortion (every projection in the
package goes through ``pycolmap.Camera``, any camera model). The undistorted PINHOLE model of
the same reconstruction (same poses, same world frame) is used only by dense matching.
"""

from __future__ import annotations

import json
import logging
import shutil
import tempfile
import time
from dataclasses import fields
from pathlib import Path
from typing import Any

import numpy as np
import pycolmap

from relight.cameras import read_colmap_model, write_colmap_text
from relight.imageio import atomic_path
from relight.mesh import make_mesh, save_mesh_ply
from relight.meshclean import MeshCleanOptions, clean_mesh
from relight.mvs import (
    MvsOptions,
    has_cuda,
    read_fused_ply,
    read_sparse_points,
    run_mvs,
    run_patch_match_cuda,
    select_neighbours,
    surface_from_points,
)
from relight.sfm import SfmError, SfmOptions, run_sfm

__all__ = [
    "SfmError",
    "dense_view_ranking",
    "mesh_stage",
    "mvs_stage",
    "sfm_stage",
]

log = logging.getLogger(__name__)

#: Keys of the ``mvs:`` config block that are not :class:`relight.mvs.MvsOptions` fields.
_MVS_STAGE_KEYS = ("max_views", "poisson_depth", "poisson_trim", "patch_match")


def _write_json(path: str | Path, data: dict[str, Any]) -> None:
    with atomic_path(Path(path)) as tmp:
        Path(tmp).write_text(json.dumps(data, indent=2) + "\n")


def _split(options: dict[str, Any], cls: type, extra: tuple[str, ...]) -> tuple[Any, dict]:
    known = {f.name for f in fields(cls)}
    unknown = set(options) - known - set(extra)
    if unknown:
        raise ValueError(
            f"unknown options {sorted(unknown)}; expected {sorted(known | set(extra))}"
        )
    return cls(**{k: v for k, v in options.items() if k in known}), {
        k: options[k] for k in extra if k in options
    }


# --------------------------------------------------------------------------------------------
# sfm
# --------------------------------------------------------------------------------------------


def sfm_stage(
    inventory_path: str | Path,
    model_dir: str | Path,
    cameras_dir: str | Path,
    report_path: str | Path,
    options: dict[str, Any],
) -> dict[str, Any]:
    """Structure from motion on the inventory's photos (checkpoint ``sfm``).

    Parameters
    ----------
    inventory_path : path
        ``inventory.json``: the usable photos (names, paths, masks).
    model_dir : path
        :func:`relight.sfm.run_sfm`'s output folder (``sparse/``, ``undistorted/``). Its
        scratch folder (database, image links) is made beside it and removed afterwards.
    cameras_dir : path
        The cameras every later stage reads: the distorted upright model of the registered
        photos as COLMAP text, without points (see the module notes).
    report_path : path
        JSON: photos given and registered (names), reprojection error, points, seconds.
    options : dict
        :class:`relight.sfm.SfmOptions` fields (the ``sfm:`` config block).

    Raises
    ------
    SfmError
        Too few photos, or too few of them register; the message says how many and what to try.
    """
    inventory = json.loads(Path(inventory_path).read_text())
    photos = inventory["photos"]
    names = [p["name"] for p in photos]
    masks = {Path(p["mask"]).parent for p in photos if p.get("mask")}
    if len(masks) > 1:
        raise SfmError(f"the photos' masks lie in {len(masks)} folders but expected one")
    if masks and len(masks) == 1 and any(not p.get("mask") for p in photos):
        raise SfmError("some photos have a mask and some do not; give every photo a mask")
    if len(names) < 3:
        raise SfmError(
            f"{len(names)} usable photos in {inventory['photos_dir']} but structure from motion "
            "needs at least 3 (and works well from about 10 overlapping photos); add photos or "
            "give the geometry (geometry: {source: given, mesh: ..., cameras: ...})"
        )
    opts = SfmOptions(**options)
    start = time.perf_counter()
    Path(model_dir).parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix=".sfm-work-", dir=Path(model_dir).parent) as work:
        report = run_sfm(
            inventory["photos_dir"],
            names,
            next(iter(masks)) if masks else None,
            work,
            model_dir,
            opts,
        )
    views = read_colmap_model(Path(model_dir) / "sparse")
    write_colmap_text(cameras_dir, views)
    out = report.to_dict()
    out["seconds"]["total"] = round(time.perf_counter() - start, 3)
    out["n_photos_given"] = len(names)
    if report.unregistered:
        log.warning(
            "sfm: %d of %d photos did not register and are left out of every later stage: %s",
            len(report.unregistered),
            len(names),
            ", ".join(report.unregistered[:10]) + (" ..." if len(report.unregistered) > 10 else ""),
        )
    _write_json(report_path, out)
    return out


# --------------------------------------------------------------------------------------------
# mvs
# --------------------------------------------------------------------------------------------


def dense_view_ranking(rec: pycolmap.Reconstruction) -> list[tuple[str, int]]:
    """Registered images by the number of their keypoints with a 3D point, most first.

    Returns
    -------
    list of (name, count)
        Ties broken by name.
    """
    counts = [(rec.image(i).name, int(rec.image(i).num_points3D)) for i in rec.reg_image_ids()]
    return sorted(counts, key=lambda nc: (-nc[1], nc[0]))


def _deregister(rec: pycolmap.Reconstruction, names: set[str]) -> None:
    """Remove the named images' poses (and their observations) from ``rec``."""
    for image_id in list(rec.reg_image_ids()):
        image = rec.image(image_id)
        if image.name in names:
            rec.deregister_frame(image.frame_id)


def _dense_subset(sparse_dir: Path, out_dir: Path, max_views: int) -> tuple[list[str], int]:
    """Write the undistorted model restricted to the ``max_views`` best-tracked images."""
    rec = pycolmap.Reconstruction(str(sparse_dir))
    ranking = dense_view_ranking(rec)
    keep = {name for name, _ in ranking[: max_views if max_views > 0 else len(ranking)]}
    _deregister(rec, {name for name, _ in ranking} - keep)
    out_dir.mkdir(parents=True, exist_ok=True)
    rec.write_text(str(out_dir))
    return sorted(keep), len(ranking)


def _drop_isolated(sparse_dir: Path, options: MvsOptions) -> list[str]:
    """Deregister images with fewer than ``best_k`` usable sources; returns their names."""
    dropped: list[str] = []
    for _ in range(3):
        views = read_colmap_model(sparse_dir)
        names = [v.name for v in views]
        points = read_sparse_points(sparse_dir, names)
        neighbours = select_neighbours(
            np.array([v.centre for v in views]),
            points,
            num_sources=options.num_sources,
            min_triangulation_deg=options.min_triangulation_deg,
            target_triangulation_deg=options.target_triangulation_deg,
        )
        lonely = {n for n, nb in zip(names, neighbours, strict=True) if len(nb) < options.best_k}
        if not lonely:
            break
        rec = pycolmap.Reconstruction(str(sparse_dir))
        _deregister(rec, lonely)
        rec.write_text(str(sparse_dir))
        dropped += sorted(lonely)
    return dropped


def mvs_stage(
    sfm_model: str | Path,
    workspace: str | Path,
    fused_out: str | Path,
    meshed_out: str | Path,
    report_out: str | Path,
    options: dict[str, Any],
) -> dict[str, Any]:
    """Dense matching, fusion and a Poisson surface (rule ``mvs``).

    Parameters
    ----------
    sfm_model : path
        :func:`sfm_stage`'s ``model_dir`` (its ``undistorted/`` workspace is read).
    workspace : path
        Dense workspace (scratch: scaled photos, depth and normal maps).
    fused_out, meshed_out : path
        The fused points with normals and the Poisson surface (PLY).
    report_out : path
    options : dict
        :class:`relight.mvs.MvsOptions` fields plus ``max_views`` (dense matching uses the
        ``max_views`` registered photos with the most triangulated keypoints; 0: all),
        ``poisson_depth``, ``poisson_trim`` and ``patch_match`` (``auto``: COLMAP's CUDA
        PatchMatch where pycolmap has CUDA, else the CPU plane sweep; ``cpu``; ``cuda``).
    """
    opts, stage = _split(options, MvsOptions, _MVS_STAGE_KEYS)
    start = time.perf_counter()
    undistorted = Path(sfm_model) / "undistorted"
    ws = Path(workspace)
    shutil.rmtree(ws, ignore_errors=True)
    subset = ws / "sparse_input"
    chosen, n_registered = _dense_subset(
        undistorted / "sparse", subset, int(stage.get("max_views", 0))
    )
    dropped = _drop_isolated(subset, opts)
    if dropped:
        log.warning("mvs: %d views share too little with the others: %s", len(dropped), dropped)
    log.info(
        "mvs: dense matching on %d of %d registered photos",
        len(chosen) - len(dropped),
        n_registered,
    )
    masks = undistorted / "masks"
    mode = stage.get("patch_match", "auto")
    use_cuda = mode == "cuda" or (mode == "auto" and has_cuda())
    if mode == "cuda" and not has_cuda():
        raise RuntimeError("mvs: patch_match is 'cuda' but pycolmap was built without CUDA")
    if use_cuda:
        report = _mvs_cuda(subset, undistorted / "images", ws, masks, opts)
    else:
        report = run_mvs(
            subset,
            undistorted / "images",
            ws,
            masks_dir=masks if masks.is_dir() else None,
            options=opts,
        ).to_dict()
    fused_ws = ws / "fused.ply"
    Path(fused_out).parent.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(fused_ws, fused_out)
    t_surface = time.perf_counter()
    n_meshed = surface_from_points(
        fused_out,
        meshed_out,
        depth=int(stage.get("poisson_depth", 8)),
        trim=float(stage.get("poisson_trim", 4.0)),
    )
    seconds = dict(report.get("seconds", {}))
    seconds["poisson"] = round(time.perf_counter() - t_surface, 3)
    seconds["total"] = round(time.perf_counter() - start, 3)
    out = {
        "backend": "cuda_patch_match" if use_cuda else "cpu_plane_sweep",
        "n_registered": n_registered,
        "dense_views": [n for n in chosen if n not in dropped],
        "dropped_views": dropped,
        "n_fused_points": report["n_fused_points"],
        "n_meshed_vertices": n_meshed,
        **{k: v for k, v in report.items() if k not in ("n_fused_points", "seconds")},
        "seconds": seconds,
        "options": {**{f.name: getattr(opts, f.name) for f in fields(opts)}, **stage},
    }
    _write_json(report_out, out)
    return out


def _mvs_cuda(
    sparse: Path, images: Path, ws: Path, masks: Path, options: MvsOptions
) -> dict[str, Any]:
    """COLMAP's PatchMatch (CUDA) on the workspace :func:`relight.mvs.run_mvs` would write."""
    from relight.mvs import _fusion_options, _load_dense_views, write_workspace

    t0 = time.perf_counter()
    views = read_colmap_model(sparse)
    points = read_sparse_points(sparse, [v.name for v in views])
    dense, colours = _load_dense_views(
        views, images, masks if masks.is_dir() else None, options.image_scale
    )
    neighbours = select_neighbours(
        np.array([v.centre for v in dense]),
        points,
        num_sources=options.num_sources,
        min_triangulation_deg=options.min_triangulation_deg,
        target_triangulation_deg=options.target_triangulation_deg,
    )
    write_workspace(ws, dense, colours, points, neighbours)
    t1 = time.perf_counter()
    run_patch_match_cuda(ws, options)
    t2 = time.perf_counter()
    pycolmap.stereo_fusion(
        str(ws / "fused.ply"),
        str(ws),
        input_type="geometric",
        options=_fusion_options(options),
        output_type="PLY",
    )
    t3 = time.perf_counter()
    return {
        "n_views": len(dense),
        "n_fused_points": len(read_fused_ply(ws / "fused.ply")[0]),
        "seconds": {
            "setup": round(t1 - t0, 3),
            "depth_maps": round(t2 - t1, 3),
            "fusion": round(t3 - t2, 3),
        },
    }


# --------------------------------------------------------------------------------------------
# mesh
# --------------------------------------------------------------------------------------------


def mesh_stage(
    meshed: str | Path,
    sfm_model: str | Path,
    mesh_out: str | Path,
    report_out: str | Path,
    options: dict[str, Any],
    *,
    sfm_report: str | Path | None = None,
    mvs_report: str | Path | None = None,
) -> dict[str, Any]:
    """Crop (to the sparse points' box), clean, simplify and orient the surface (rule ``mesh``).

    The result is the mesh of every later stage: its vertex order is fixed from here on, faces
    are counter-clockwise seen from outside and the PLY stores area-weighted outward normals.
    The report holds the cleaning steps and, when the other reports are given, a summary of
    the whole reconstruction (photos registered, reprojection error, points, vertex counts,
    seconds per stage).
    """
    import trimesh

    opts = MeshCleanOptions(**options)
    raw: Any = trimesh.load(meshed, process=False, force="mesh")
    points = read_sparse_points(Path(sfm_model) / "sparse", []).xyz
    vertices, faces, normals, clean = clean_mesh(
        np.asarray(raw.vertices), np.asarray(raw.faces), crop_points=points, options=opts
    )
    save_mesh_ply(mesh_out, make_mesh(vertices, faces, normals, source=str(mesh_out)))
    out: dict[str, Any] = {"mesh": clean.to_dict()}
    if sfm_report is not None and mvs_report is not None:
        sfm = json.loads(Path(sfm_report).read_text())
        mvs = json.loads(Path(mvs_report).read_text())
        out["summary"] = {
            "photos_given": sfm["n_photos_given"],
            "photos_registered": sfm["n_registered"],
            "unregistered": sfm["unregistered"],
            "mean_reprojection_error_px": sfm["mean_reprojection_error"],
            "sparse_points": sfm["n_points"],
            "dense_views": len(mvs["dense_views"]),
            "fused_points": mvs["n_fused_points"],
            "poisson_vertices": mvs["n_meshed_vertices"],
            "mesh_vertices_before": clean.input_vertices,
            "mesh_vertices_after": clean.output_vertices,
            "mesh_faces_after": clean.output_faces,
            "seconds": {
                "sfm": sfm["seconds"].get("total"),
                "mvs": mvs["seconds"].get("total"),
                "mesh": clean.seconds,
            },
        }
    _write_json(report_out, out)
    return out
