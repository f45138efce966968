"""Validate and copy a given mesh and camera model (rule geometry_given)."""

from relight.geometry import import_given_geometry
from relight.logs import configure

configure(snakemake.log[0])
import_given_geometry(
    snakemake.input.mesh,
    snakemake.params.cameras_dir,
    snakemake.output.mesh,
    snakemake.output.cameras,
    snakemake.output.report,
)
