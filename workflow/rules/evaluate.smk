# GP evaluation: RMSE of ARX, ARX + exact GP and ARX + sparse GP on the test logs, seconds per
# call of the exported predictors, and the figures. The timing takes every core, so nothing
# runs beside it.


rule evaluate_models:
    output:
        rmse=table_output("results/{variant}/tables/rmse.csv", "3. GP evaluation"),
        timing=table_output("results/{variant}/tables/gp_timing.csv", "3. GP evaluation"),
        manifest="results/{variant}/evaluate/manifest.json",
        figures=figure_outputs([f"gp_arx_{log}" for log in DATASET["test"]]
                               + ["gp_sparse_vs_exact"], "3. GP evaluation"),
    input:
        data=dataset_files(),
        arx="results/{variant}/identify/arx.json",
        arx_rmse="results/{variant}/identify/arx_rmse.csv",
        gp_exact="results/{variant}/gp/exact.npz",
        gp_sparse="results/{variant}/gp/sparse.npz",
        code=module_files("evaluate"),
    params:
        json=stage_params_json("evaluate"),
    threads: ALL_CORES
    log:
        rule_log("evaluate"),
    benchmark:
        rule_benchmark("evaluate")
    shell:
        "python -m mixedplatoon.evaluate --dataset " + DATASET_DIR + " --arx {input.arx}"
        " --arx-rmse {input.arx_rmse} --gp-exact {input.gp_exact} --gp-sparse {input.gp_sparse}"
        " --params {params.json:q} --tables-dir results/{wildcards.variant}/tables"
        " --fig-dir results/{wildcards.variant}/figures"
        " --manifest-dir results/{wildcards.variant}/evaluate 2>&1 | tee {log}"


FINAL_TARGETS += expand(rules.evaluate_models.output, variant=VARIANTS)
