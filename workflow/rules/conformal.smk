# Issue 24: the controller's HV predictor scored open-loop along the logs. Per variant, the
# coverage of its Gaussian and conformal bounds (tables/prediction_coverage.csv and figures);
# per run directory (the main run, and the split whose models the Monte Carlo's other_driver
# controller runs), the conformal quantiles control/conformal.json of the predictor
# control.conformal.predictor, from the split's training logs only (rule calibrate_conformal).
# Included before control.smk and monte_carlo.smk, so their rules can ask for conformal_json.

from mixedplatoon.studies.conformal_calibration import conformal_levels
from mixedplatoon.studies.mc_cells import CONTROLLER_SPLIT, other_driver
from mixedplatoon.studies.prediction_errors import CONTROL_KEYS as PREDICTOR_CONTROL_KEYS
from mixedplatoon.data.splits import PAPER, configured_splits

# The splits that get a conformal.json of their own: the other_driver controller's (lodo_<D>).
CONFORMAL_SPLITS = [
    CONTROLLER_SPLIT.format(driver=d)
    for d in [other_driver(config)]
    if d and CONTROLLER_SPLIT.format(driver=d) in {s.name for s in configured_splits(config)}
]
CONFORMAL_SPLIT = V.split("{split}")


def conformal_json(wildcards):
    """The conformal quantiles of a job's run (:func:`run_layout`: the main run's, or the
    split's for a job with a ``split`` wildcard)."""
    return run_layout(wildcards).conformal_json


def conformal_control_json(wildcards):
    """The control keys the open-loop predictor reads (prediction_errors.CONTROL_KEYS) only,
    so editing a cost weight or a study reruns no calibration."""
    control = stage_params(config, wildcards.variant, "control")
    return json.dumps({key: control[key] for key in PREDICTOR_CONTROL_KEYS}, sort_keys=True)


def conformal_levels_json(wildcards):
    """The record's levels: 0.8, 0.9, 0.95, 0.99, control.p_def and the Monte Carlo's sweep."""
    p_def = stage_params(config, wildcards.variant, "control")["p_def"]
    return json.dumps(conformal_levels(p_def, config["monte_carlo"]["p_def_sweep"]))


# The Monte Carlo's residual_replay human replays the dataset's test logs: the main run's
# calibration refuses them (they are its test logs as well).
CONFORMAL_REPLAYED = json.dumps(list(DATASET["test"]))


rule calibrate_conformal:
    input:
        data=dataset_files(),
        arx=V.arx_json,
        gp_sparse=V.gp_npz("sparse"),
        code=module_files("conformal_calibration"),
    output:
        conformal=V.conformal_json,
        manifest=V.manifest("control"),
    log:
        rule_log("calibrate_conformal"),
    benchmark:
        rule_benchmark("calibrate_conformal")
    resources:
        mem_mb=600,  # MB, at least twice the peak measured in benchmarks/
        runtime=10,  # minutes
    params:
        control=conformal_control_json,
        levels=conformal_levels_json,
        replayed=CONFORMAL_REPLAYED,
        split=PAPER,
        description="",
        dataset=folder_of("data", "input"),
    shell:
        "python -m mixedplatoon.studies.conformal_calibration --dataset {params.dataset} --split"
        " {params.split} {params.description} --arx {input.arx} --gp-sparse {input.gp_sparse}"
        " --control {params.control:q} --levels {params.levels:q}"
        " --replayed-logs {params.replayed:q} --out {output.conformal} 2>&1 | tee {log}"


use rule calibrate_conformal as calibrate_split_conformal with:
    input:
        data=dataset_files(),
        description=RES.split_description("{split}"),
        arx=CONFORMAL_SPLIT.arx_json,
        gp_sparse=CONFORMAL_SPLIT.gp_npz("sparse"),
        code=module_files("conformal_calibration"),
    output:
        conformal=CONFORMAL_SPLIT.conformal_json,
        manifest=CONFORMAL_SPLIT.manifest("control"),
    log:
        V.log("calibrate_conformal_split_{split}"),
    benchmark:
        V.benchmark("calibrate_conformal_split_{split}")
    params:
        control=conformal_control_json,
        levels=conformal_levels_json,
        replayed="[]",
        split=lambda wildcards: wildcards.split,
        description=lambda wildcards, input: f"--description {input.description}",
        dataset=folder_of("data", "input"),


rule tabulate_prediction_coverage:
    input:
        data=dataset_files(),
        arx=V.arx_json,
        gp_sparse=V.gp_npz("sparse"),
        code=module_files("prediction_coverage"),
    output:
        table=table_output(V.prediction_coverage_csv, "4. Closed loop"),
        manifest=V.manifest("prediction_coverage"),
        figures=figure_outputs(
            ["prediction_coverage", "prediction_coverage_by_step"], "4. Closed loop"
        ),
    log:
        rule_log("tabulate_prediction_coverage"),
    benchmark:
        rule_benchmark("tabulate_prediction_coverage")
    resources:
        mem_mb=800,  # MB, at least twice the peak measured in benchmarks/
        runtime=10,  # minutes
    params:
        control=conformal_control_json,
        replayed=CONFORMAL_REPLAYED,
        dataset=folder_of("data", "input"),
        fig_dir=folder_of("figures"),
        manifest_dir=folder_of("manifest"),
    shell:
        "python -m mixedplatoon.studies.prediction_coverage --dataset {params.dataset} --arx"
        " {input.arx} --gp-sparse {input.gp_sparse} --control {params.control:q}"
        " --replayed-logs {params.replayed:q} --out {output.table}"
        " --fig-dir {params.fig_dir} --manifest-dir {params.manifest_dir} 2>&1 | tee {log}"


FINAL_TARGETS += expand(rules.calibrate_conformal.output, variant=VARIANTS)
FINAL_TARGETS += expand(
    rules.calibrate_split_conformal.output, variant=VARIANTS, split=CONFORMAL_SPLITS
)
FINAL_TARGETS += expand(rules.tabulate_prediction_coverage.output, variant=VARIANTS)
