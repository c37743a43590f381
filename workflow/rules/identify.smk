# Human-driver model: driver-mean profiles, transfer-function fit (eq. 1), ARX (eq. 2),
# free-running ARX RMSE on the test logs.


rule identify_driver_model:
    input:
        data=dataset_files(),
        code=module_files("identify"),
    output:
        tf=table_output(V.tf_json, "1. Identification"),
        arx=table_output(V.arx_json, "1. Identification"),
        rmse=table_output(V.arx_rmse_csv, "1. Identification"),
        manifest=V.manifest("identify"),
        figures=figure_outputs(["identify_profiles", "identify_arx_test_logs"], "1. Identification"),
    log:
        rule_log("identify"),
    benchmark:
        rule_benchmark("identify")
    resources:
        mem_mb=500,  # MB, at least twice the peak measured in benchmarks/
        runtime=10,  # minutes
    params:
        json=stage_params_json("identify"),
        dataset=folder_of("data", "input"),
        out_dir=folder_of("manifest"),
        fig_dir=folder_of("figures"),
    shell:
        "python -m mixedplatoon.models.identify --dataset {params.dataset} --params {params.json:q}"
        " --out-dir {params.out_dir} --fig-dir {params.fig_dir} 2>&1 | tee {log}"


FINAL_TARGETS += expand(rules.identify_driver_model.output, variant=VARIANTS)
