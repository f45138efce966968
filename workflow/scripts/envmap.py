"""One photo's estimated lighting as a lat-long EXR (rule envmap)."""

from relight.logs import configure
from relight.model import write_latlong

configure(snakemake.log[0])
write_latlong(
    snakemake.input.model,
    snakemake.wildcards.photo,
    snakemake.output.envmap,
    snakemake.params.height,
)
