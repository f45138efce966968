"""Per-vertex visibility over the sphere of directions (rule visibility)."""

import json
import time
from pathlib import Path

from relight.imageio import atomic_path
from relight.logs import configure
from relight.mesh import load_mesh
from relight.visibility import VisibilityOptions, compute_visibility

log = configure(snakemake.log[0])
choice = snakemake.params.choice
log.info("%s", choice["reason"])
mesh = load_mesh(snakemake.input.mesh)
options = VisibilityOptions(threads=snakemake.threads, **snakemake.params.options)
t0 = time.perf_counter()
vis = compute_visibility(mesh.vertices, mesh.faces, mesh.normals, mesh.valid, options)
seconds = time.perf_counter() - t0
vis.save(snakemake.output.visibility)
summary = {
    **choice,
    "supersample": vis.supersample,
    "offset": vis.offset,
    "n_vertices": vis.n_vertices,
    "n_valid": int(mesh.valid.sum()),
    "seconds": round(seconds, 3),
}
with atomic_path(Path(snakemake.output.summary)) as tmp:
    Path(tmp).write_text(json.dumps(summary, indent=2) + "\n")
