"""Write the relit mesh as glTF binary and PLY, and the manifest (rule export)."""

from relight.export import export_model
from relight.logs import configure

configure(snakemake.log[0])
export_model(
    model=snakemake.input.model,
    mesh=snakemake.input.mesh,
    glb_out=snakemake.output.glb,
    ply_out=snakemake.output.ply,
    manifest_out=snakemake.output.manifest,
    scene=snakemake.wildcards.scene,
)
