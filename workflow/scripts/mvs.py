"""Dense matching, fusion and a Poisson surface (rule mvs)."""

from relight.logs import configure
from relight.reconstruct import mvs_stage

configure(snakemake.log[0])
mvs_stage(
    snakemake.input.model,
    snakemake.output.workspace,
    snakemake.output.fused,
    snakemake.output.meshed,
    snakemake.output.report,
    {**snakemake.params.options, "num_threads": snakemake.threads},
)
