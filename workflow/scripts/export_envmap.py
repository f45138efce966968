"""One photo's environment map as EXR and tone-mapped sRGB PNG (rule export_envmap)."""

from relight.export import export_envmap
from relight.logs import configure

configure(snakemake.log[0])
export_envmap(
    snakemake.input.envmap, snakemake.output.exr, snakemake.output.png, snakemake.output.info
)
