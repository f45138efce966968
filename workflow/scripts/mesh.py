"""Crop, clean, simplify and orient the reconstructed surface (rule mesh)."""

from relight.logs import configure
from relight.reconstruct import mesh_stage

configure(snakemake.log[0])
mesh_stage(
    snakemake.input.meshed,
    snakemake.input.model,
    snakemake.output.mesh,
    snakemake.output.report,
    snakemake.params.options,
    sfm_report=snakemake.input.sfm_report,
    mvs_report=snakemake.input.mvs_report,
)
