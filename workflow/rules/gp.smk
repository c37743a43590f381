# GP correction (eq. 3b-7): residual data (eq. 4) from the training logs, the exact GP and the
# sparse (inducing-point) GP, exported as closed-form predictors and checked against GPyTorch.


def gp_extra_inputs(wildcards):
    """The gp stage's inputs beside the data, the code and the ARX, for `train_gp_models` and
    the data splits' `fit_split_models` alike (each rule unpacks it; a new input of the stage
    is added here, once): today the plant calibration, when the exact GP is the published
    plant's."""
    inputs = {}
    if stage_params(config, wildcards.variant, "gp")["exact"]["hyperparameters"] == "calibrated":
        # The published plant's hyperparameters, recovered from the authors' runs (published.smk)
        inputs["calibration"] = RES.variant(wildcards.variant).plant_calibration_json
    return inputs


def gp_stage_inputs(wildcards):
    """The main run's gp stage inputs beside the data and the code: the ARX the residuals are
    taken from (the identify stage's of the same run, `run_layout`) and `gp_extra_inputs`. A data
    split's job identifies its own ARX (generalisation.smk)."""
    return {"arx": run_layout(wildcards).arx_json, **gp_extra_inputs(wildcards)}


def gp_calibration_option(wildcards, input):
    """The gp CLI's --calibration option when the stage has a calibration input."""
    return f"--calibration {input.calibration}" if "calibration" in input.keys() else ""


rule train_gp_models:
    input:
        unpack(gp_stage_inputs),
        data=dataset_files(),
        code=module_files("gp"),
    output:
        exact=V.gp_npz("exact"),
        sparse=V.gp_npz("sparse"),
        residuals=V.gp_npz("residuals"),
        training=table_output(V.gp_training_json, "2. GP models"),
        manifest=V.manifest("gp"),
    log:
        rule_log("gp"),
    benchmark:
        rule_benchmark("gp")
    resources:
        mem_mb=1500,  # MB, at least twice the peak measured in benchmarks/
        runtime=20,  # minutes
    params:
        json=stage_params_json("gp"),
        calibration=gp_calibration_option,
        dataset=folder_of("data", "input"),
        out_dir=folder_of("manifest"),
    shell:
        "python -m mixedplatoon.models.gp --dataset {params.dataset} --arx {input.arx}"
        " --params {params.json:q} {params.calibration} --out-dir {params.out_dir}"
        " 2>&1 | tee {log}"


FINAL_TARGETS += expand(rules.train_gp_models.output, variant=VARIANTS)
