"""Gather the per-photo samples into one file (rule samples)."""

import logging

from relight.logs import configure
from relight.samples import gather

configure(snakemake.log[0])
counts = gather(list(snakemake.input), snakemake.output.samples)
logging.getLogger("relight").info("samples per photo: %s", counts)
