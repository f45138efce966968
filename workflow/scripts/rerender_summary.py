"""Gather the per-photo re-render errors (rule rerender_summary)."""

from relight.logs import configure
from relight.rerender import summarise

configure(snakemake.log[0])
summarise(list(snakemake.input), snakemake.output.summary)
