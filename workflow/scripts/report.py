"""Build the scene's self-contained HTML report (rule report)."""

from relight.logs import configure
from relight.report import ReportInputs, ReportOptions, write_report

configure(snakemake.log[0])
inp = snakemake.input
stems = snakemake.params.stems


def as_list(files):
    """A named input as a list (Snakemake gives a single file as a string)."""
    if files is None:
        return []
    return [files] if isinstance(files, str) else list(files)


def per_photo(files):
    return dict(zip(stems, as_list(files), strict=True))


write_report(
    ReportInputs(
        scene=snakemake.wildcards.scene,
        geometry=snakemake.params.geometry,
        inventory=inp.inventory,
        mesh=inp.mesh,
        cameras=inp.cameras,
        model=inp.model,
        visibility=inp.visibility,
        metrics=inp.metrics,
        rerender=inp.rerender,
        masks=per_photo(inp.masks),
        envmaps=per_photo(inp.envmaps),
        rerenders=per_photo(inp.rerenders),
        sfm_report=inp.get("sfm_report"),
        mesh_report=inp.get("mesh_report"),
        evaluation=inp.get("evaluation"),
        benchmarks=snakemake.params.benchmarks,
    ),
    snakemake.output.report,
    ReportOptions(size=snakemake.params.size, probes=as_list(inp.get("probes"))),
)
