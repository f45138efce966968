"""Given geometry: a mesh and a COLMAP camera model supplied by the user (or the generator)."""

from __future__ import annotations

import json
import logging
from pathlib import Path
from typing import Any

import numpy as np

from relight.cameras import read_colmap_model, write_colmap_text
from relight.imageio import atomic_path
from relight.mesh import load_mesh, save_mesh_ply

__all__ = ["import_given_geometry"]

log = logging.getLogger(__name__)


def import_given_geometry(
    mesh_path: str | Path,
    cameras_dir: str | Path,
    out_mesh: str | Path,
    out_cameras: str | Path,
    out_report: str | Path,
) -> dict[str, Any]:
    """Validate a mesh and a camera model and write the copies every later stage reads.

    The mesh keeps its vertex order; degenerate faces are dropped; normals are taken from the
    file or computed (area-weighted). The camera model is rewritten as COLMAP text.
    """
    mesh = load_mesh(mesh_path)
    views = read_colmap_model(cameras_dir)
    centres = np.array([v.centre for v in views])
    lo, hi = mesh.vertices.min(0), mesh.vertices.max(0)
    inside = np.all((centres > lo) & (centres < hi), axis=1)
    if inside.any():
        log.warning(
            "%d camera centres lie inside the mesh's bounding box; check that mesh and "
            "cameras share a world frame",
            inside.sum(),
        )
    save_mesh_ply(out_mesh, mesh)
    write_colmap_text(out_cameras, views)
    report = {
        "mesh": str(mesh_path),
        "cameras": str(cameras_dir),
        "vertices": mesh.n_vertices,
        "faces": len(mesh.faces),
        "vertices_without_normal": int((~mesh.valid).sum()),
        "bounding_box": [lo.tolist(), hi.tolist()],
        "views": len(views),
    }
    with atomic_path(Path(out_report)) as tmp:
        Path(tmp).write_text(json.dumps(report, indent=2) + "\n")
    log.info(
        "geometry: %d vertices, %d faces, %d cameras", mesh.n_vertices, len(mesh.faces), len(views)
    )
    return report
