"""Score the relit model against the synthetic ground truth (rule evaluate)."""

from pathlib import Path

from relight.evaluation import evaluate_scene
from relight.logs import configure

configure(snakemake.log[0])
evaluate_scene(
    snakemake.input.model,
    snakemake.input.mesh,
    snakemake.input.visibility,
    Path(snakemake.input.synthetic).parent,
    snakemake.output.evaluation,
    snakemake.output.figures,
)
