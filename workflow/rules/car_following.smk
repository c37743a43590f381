# Car-following baselines (issue 23): the IDM and Gipps calibrated on the training logs' spacing
# (pooled and per driver), and the exact GP trained on the pooled IDM's residuals (idm_gp),
# per variant for the main run and for each data split (after generalisation.smk, whose split
# folders and parameters these jobs share). The evaluate jobs score them beside the ARX.


def car_following_shell(extra):
    """The stage's command; `extra` adds a split job's --description."""
    return (
        "python -m mixedplatoon.models.car_following_stage --dataset {params.dataset}"
        f"{extra} --arx {{input.arx}} --params {{params.json:q}} --gp-params {{params.gp:q}}"
        " {params.calibration} --out {output.record} --gp-out {output.gp}"
        " --manifest-dir {params.manifest_dir} 2>&1 | tee {log}"
    )


rule fit_car_following_models:
    input:
        unpack(gp_extra_inputs),
        data=dataset_files(),
        arx=V.arx_json,
        code=module_files("car_following_stage"),
    output:
        record=table_output(V.car_following_json, "1. Identification"),
        gp=V.gp_npz("idm_exact"),
        manifest=V.manifest("car_following"),
    log:
        rule_log("car_following"),
    benchmark:
        rule_benchmark("car_following")
    resources:
        mem_mb=1500,  # MB, at least twice the peak measured in benchmarks/
        runtime=20,  # minutes
    params:
        json=stage_params_json("car_following"),
        gp=stage_params_json("gp"),
        calibration=gp_calibration_option,
        dataset=folder_of("data", "input"),
        manifest_dir=folder_of("manifest"),
    shell:
        car_following_shell("")


rule fit_split_car_following:
    input:
        unpack(gp_extra_inputs),
        description=SPLIT_DESCRIPTION,
        data=dataset_files(),
        arx=SPLIT.arx_json,
        code=module_files("car_following_stage"),
    output:
        record=SPLIT.car_following_json,
        gp=SPLIT.gp_npz("idm_exact"),
        manifest=SPLIT.manifest("car_following"),
    log:
        split_log("car_following"),
    benchmark:
        split_benchmark("car_following")
    resources:
        mem_mb=1500,  # MB, at least twice the peak measured in benchmarks/
        runtime=20,  # minutes
    params:
        json=split_params_json("car_following"),
        gp=split_params_json("gp"),
        calibration=gp_calibration_option,
        dataset=folder_of("data", "input"),
        manifest_dir=folder_of("manifest"),
    shell:
        car_following_shell(" --description {input.description}")


FINAL_TARGETS += expand(rules.fit_car_following_models.output, variant=VARIANTS)
