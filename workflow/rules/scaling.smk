# Controller scaling (issue 14): the GP-MPC's step time against platoon size and horizon, both
# QP formulations and their solvers, on recorded closed-loop problems of a scenario with that
# many AVs. Timed, so it takes every core; it sees the control keys and its own `scaling`
# block only (control_params_json), so editing another study reruns nothing here.


rule analyse_controller_scaling:
    input:
        **CONTROL_INPUTS,
        code=module_files("scaling"),
    output:
        table=table_output(V.scaling_csv, "4. Closed loop"),
        figures=figure_outputs(["scaling_step_time"], "4. Closed loop"),
        manifest=V.manifest("scaling"),
    log:
        rule_log("analyse_controller_scaling"),
    benchmark:
        rule_benchmark("analyse_controller_scaling")
    threads: ALL_CORES
    params:
        json=control_params_json("scaling"),
        fig_dir=folder_of("figures"),
        manifest_dir=folder_of("manifest"),
    shell:
        "python -m mixedplatoon.studies.scaling --arx {input.arx} --gp-exact {input.gp_exact}"
        " --gp-sparse {input.gp_sparse} --params {params.json:q} --out {output.table}"
        " --fig-dir {params.fig_dir} --manifest-dir {params.manifest_dir} 2>&1 | tee {log}"


FINAL_TARGETS += expand(rules.analyse_controller_scaling.output, variant=VARIANTS)
