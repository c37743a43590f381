# GP evaluation: RMSE of ARX, ARX + exact GP and ARX + sparse GP on the test logs, seconds per
# call of the exported predictors, and the figures. The timing takes every core, so nothing
# runs beside it.


rule evaluate_models:
    input:
        data=dataset_files(),
        arx=RESULTS + "/{variant}/identify/arx.json",
        arx_rmse=RESULTS + "/{variant}/identify/arx_rmse.csv",
        gp_exact=RESULTS + "/{variant}/gp/exact.npz",
        gp_sparse=RESULTS + "/{variant}/gp/sparse.npz",
        car_following=RESULTS + "/{variant}/identify/car_following.json",
        idm_gp=RESULTS + "/{variant}/gp/idm_exact.npz",
        code=module_files("evaluate"),
    output:
        rmse=table_output(RESULTS + "/{variant}/tables/rmse.csv", "3. GP evaluation"),
        timing=table_output(RESULTS + "/{variant}/tables/gp_timing.csv", "3. GP evaluation"),
        spacing=table_output(RESULTS + "/{variant}/tables/spacing_rmse.csv", "3. GP evaluation"),
        manifest=RESULTS + "/{variant}/evaluate/manifest.json",
        figures=figure_outputs(
            [f"gp_arx_{log}" for log in DATASET["test"]]
            + ["gp_sparse_vs_exact", "car_following_test_logs"],
            "3. GP evaluation",
        ),
    log:
        rule_log("evaluate"),
    benchmark:
        rule_benchmark("evaluate")
    threads: ALL_CORES
    resources:
        mem_mb=1000,  # MB, at least twice the peak measured in benchmarks/
        runtime=15,  # minutes
    params:
        json=stage_params_json("evaluate"),
    shell:
        "python -m mixedplatoon.evaluate --dataset " + DATASET_DIR + " --arx {input.arx}"
        " --arx-rmse {input.arx_rmse} --gp-exact {input.gp_exact} --gp-sparse {input.gp_sparse}"
        " --car-following {input.car_following} --idm-gp {input.idm_gp}"
        " --params {params.json:q} --tables-dir " + RESULTS + "/{wildcards.variant}/tables"
        " --fig-dir " + RESULTS + "/{wildcards.variant}/figures"
        " --manifest-dir " + RESULTS + "/{wildcards.variant}/evaluate 2>&1 | tee {log}"


FINAL_TARGETS += expand(rules.evaluate_models.output, variant=VARIANTS)
