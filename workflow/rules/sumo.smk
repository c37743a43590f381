# SUMO as the simulated human (issue 23; docs/sumo.md): the cross-check of SUMO's IDM against
# this project's own IDM plant on the same trajectory of the last AV (a closed-loop trace), both
# with the pooled IDM fit of identify/car_following.json and SUMO's ballistic scheme. The SUMO
# humans' Monte Carlo cells are in monte_carlo.smk (humans sumo_idm, sumo_krauss).

SUMO_CHECK = config["sumo"]["check"]


rule check_sumo_idm:
    input:
        trace=V.closed_loop_trace(SUMO_CHECK["scenario"], SUMO_CHECK["controller"]),
        car_following=V.car_following_json,
        code=module_files("sumo_check"),
    output:
        check=V.sumo_check_json,
        manifest=V.manifest("sumo"),
    log:
        rule_log("check_sumo_idm"),
    benchmark:
        rule_benchmark("check_sumo_idm")
    params:
        control=lambda wildcards: json.dumps(
            {"dt_s": stage_params(config, wildcards.variant, "control")["dt_s"]}
        ),
        sumo=json.dumps(config["sumo"], sort_keys=True),
    shell:
        "python -m mixedplatoon.studies.sumo_check --trace {input.trace}"
        " --car-following {input.car_following} --params {params.control:q}"
        " --sumo {params.sumo:q} --out {output.check} 2>&1 | tee {log}"


FINAL_TARGETS += expand(rules.check_sumo_idm.output, variant=VARIANTS)
