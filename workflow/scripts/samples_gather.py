"""Gather the per-photo samples into one file (rule samples)."""

import logging

from relight.logs import configure
from relight.samples import gather

snakemake = snakemake  # type: ignore[name-defined]  # noqa: F821, PLW0127

configure(snakemake.log[0])
counts = gather(list(snakemake.input), snakemake.output.samples)
logging.getLogger("relight").info("samples per photo: %s", counts)
