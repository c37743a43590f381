# The whole pipeline: raw driver logs -> human-driver model -> GP correction -> evaluation
# -> closed-loop platoon control -> report. Rules live in workflow/rules/*.smk; the config is
# workflow/config.yaml, validated against workflow/schemas/config.schema.yaml at start.
#
#   snakemake --cores 2 --config raw_mat=../shared/data/G1.mat     # everything, every variant
#   snakemake --cores 2 results/reference/identify/arx.json        # one stage of one variant

from snakemake.utils import min_version

min_version("9.14.8")


configfile: "workflow/config.yaml"


report: "workflow/report/workflow.rst"


include: "workflow/rules/common.smk"
include: "workflow/rules/ingest.smk"
include: "workflow/rules/identify.smk"
include: "workflow/rules/gp.smk"
include: "workflow/rules/evaluate.smk"
include: "workflow/rules/conformal.smk"
include: "workflow/rules/control.smk"
include: "workflow/rules/generalisation.smk"
include: "workflow/rules/car_following.smk"
include: "workflow/rules/published.smk"
include: "workflow/rules/scaling.smk"
include: "workflow/rules/monte_carlo.smk"
include: "workflow/rules/sumo.smk"
# Stage rule files go above this line; report.smk reads their targets and stays last.
include: "workflow/rules/report.smk"


rule all:
    default_target: True
    input:
        FINAL_TARGETS,
