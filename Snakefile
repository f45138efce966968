# relight: photos of one object under unknown lighting -> relightable model.
# Wiring only: configuration, validation, one include per stage, the targets.
import yaml
from snakemake.exceptions import WorkflowError
from snakemake.utils import min_version, validate

from relight.scene import SceneError, check_numbers_not_text

min_version("9.20")


configfile: f"{workflow.basedir}/config/config.yaml"


CONFIG_SCHEMA = f"{workflow.basedir}/workflow/schemas/config.schema.yaml"
# YAML reads 1e-2 as text: say so before the schema's bare "is not of type 'number'".
try:
    with open(CONFIG_SCHEMA) as _fh:
        check_numbers_not_text(config, yaml.safe_load(_fh), "the workflow's config")
except SceneError as _err:
    raise WorkflowError(str(_err)) from None
validate(config, CONFIG_SCHEMA)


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
