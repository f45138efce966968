"""Render a synthetic scene with ground truth (rule synthesize)."""

from pathlib import Path

from relight.logs import configure
from relight.synthetic import SyntheticOptions, generate_scene

configure(snakemake.log[0])
options = SyntheticOptions(**snakemake.params.options)
generate_scene(options, Path(snakemake.output.manifest).parent, base_dir=snakemake.params.base_dir)
