"""Per-vertex visibility over the sphere of directions (rule visibility)."""

from relight.logs import configure
from relight.mesh import load_mesh
from relight.visibility import VisibilityOptions, compute_visibility

configure(snakemake.log[0])
mesh = load_mesh(snakemake.input.mesh)
options = VisibilityOptions(threads=snakemake.threads, **snakemake.params.options)
vis = compute_visibility(mesh.vertices, mesh.faces, mesh.normals, mesh.valid, options)
vis.save(snakemake.output.visibility)
