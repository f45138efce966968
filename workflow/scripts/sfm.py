"""Structure from motion on the usable photos (checkpoint sfm)."""

from relight.logs import configure
from relight.reconstruct import sfm_stage

configure(snakemake.log[0])
sfm_stage(
    snakemake.input.inventory,
    snakemake.output.model,
    snakemake.output.cameras,
    snakemake.output.report,
    {**snakemake.params.options, "num_threads": snakemake.threads},
)
