"""Re-render one input photo under its estimated lighting, beside the photo (rule rerender)."""

from relight.logs import configure
from relight.rerender import rerender_photo

configure(snakemake.log[0])
rerender_photo(
    model=snakemake.input.model,
    mesh=snakemake.input.mesh,
    cameras=snakemake.input.cameras,
    visibility=snakemake.input.visibility,
    image=snakemake.input.image,
    mask=snakemake.input.mask,
    photo=snakemake.wildcards.photo,
    figure_out=snakemake.output.figure,
    render_out=snakemake.output.render,
    metrics_out=snakemake.output.metrics,
)
