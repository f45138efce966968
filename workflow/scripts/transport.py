"""Transport rows of every sample of positive confidence (rule transport)."""

from relight.logs import configure
from relight.model import basis_from_config
from relight.transport import TransportOptions, transport_for_samples

configure(snakemake.log[0])
basis = basis_from_config(snakemake.params.reflectance, snakemake.params.base_dir)
transport = transport_for_samples(
    snakemake.input.mesh,
    snakemake.input.samples,
    snakemake.input.visibility,
    basis,
    TransportOptions(**snakemake.params.options),
)
transport.save(snakemake.output.transport)
