# relight: photos of one object under unknown lighting -> relightable model.
# Wiring only: configuration, validation, one include per stage, the targets.
from snakemake.utils import min_version, validate

min_version("9.20")


configfile: f"{workflow.basedir}/config/config.yaml"


validate(config, f"{workflow.basedir}/workflow/schemas/config.schema.yaml")


include: "workflow/rules/common.smk"
include: "workflow/rules/synthetic.smk"
include: "workflow/rules/inventory.smk"
include: "workflow/rules/linearise.smk"
include: "workflow/rules/geometry.smk"
include: "workflow/rules/sfm.smk"
include: "workflow/rules/mvs.smk"
include: "workflow/rules/mesh.smk"
include: "workflow/rules/visibility.smk"
include: "workflow/rules/samples.smk"
include: "workflow/rules/relight.smk"
include: "workflow/rules/evaluate.smk"
include: "workflow/rules/export.smk"
include: "workflow/rules/report.smk"


rule all:
    input:
        default_scene_outputs,
    default_target: True


# `snakemake --cores 2 scene=NAME` (no --config) is read by Snakemake as a target file
# named "scene=NAME"; this rule makes that target run the scene.
rule scene_target:
    input:
        scene_target_inputs,
    output:
        touch("scene={scene}"),
