# GP evaluation: RMSE of ARX, ARX + exact GP and ARX + sparse GP on the test logs, seconds per
# call of the exported predictors, and the figures. The timing takes every core, so nothing
# runs beside it.


rule evaluate_models:
    input:
        data=dataset_files(),
        arx=V.arx_json,
        arx_rmse=V.arx_rmse_csv,
        gp_exact=V.gp_npz("exact"),
        gp_sparse=V.gp_npz("sparse"),
        car_following=V.car_following_json,
        idm_gp=V.gp_npz("idm_exact"),
        code=module_files("evaluate"),
    output:
        rmse=table_output(V.rmse_csv, "3. GP evaluation"),
        timing=table_output(V.gp_timing_csv, "3. GP evaluation"),
        spacing=table_output(V.spacing_rmse_csv, "3. GP evaluation"),
        manifest=V.manifest("evaluate"),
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
        dataset=folder_of("data", "input"),
        tables_dir=folder_of("rmse"),
        fig_dir=folder_of("figures"),
        manifest_dir=folder_of("manifest"),
    shell:
        "python -m mixedplatoon.models.evaluate --dataset {params.dataset} --arx {input.arx}"
        " --arx-rmse {input.arx_rmse} --gp-exact {input.gp_exact} --gp-sparse {input.gp_sparse}"
        " --car-following {input.car_following} --idm-gp {input.idm_gp}"
        " --params {params.json:q} --tables-dir {params.tables_dir} --fig-dir {params.fig_dir}"
        " --manifest-dir {params.manifest_dir} 2>&1 | tee {log}"


FINAL_TARGETS += expand(rules.evaluate_models.output, variant=VARIANTS)
