"""Fit per-photo lighting and per-vertex reflectance (rule relight)."""

from dataclasses import replace

from relight.inverse import options_from_config, run_relight
from relight.logs import configure
from relight.model import basis_from_config

configure(snakemake.log[0])
reflectance = snakemake.params.reflectance
run_relight(
    mesh=snakemake.input.mesh,
    samples=snakemake.input.samples,
    transport=snakemake.input.transport,
    basis=basis_from_config(reflectance, snakemake.params.base_dir),
    options=replace(
        options_from_config(snakemake.params.options, reflectance["n_materials"]),
        threads=snakemake.threads,
        footprint_scale=snakemake.params.footprint_scale,
    ),
    model_out=snakemake.output.model,
    materials_out=snakemake.output.materials,
    metrics_out=snakemake.output.metrics,
)
