# Closed loop (eq. 17): nominal MPC and GP-MPC on every scenario of the config, the simulated
# HV being ARX + the exact GP; the closed-loop table, the HV-gap overlays and the stage manifest;
# the MPC solver benchmark; a sensitivity table (what moves the closed-loop numbers). Both
# controllers of a scenario run in one job, in lockstep, so their step times are measured side
# by side; timed jobs take every core, so nothing runs beside them.

SCENARIOS = list(config["scenarios"])
CONTROLLERS = ["nominal", "gpmpc"]


wildcard_constraints:
    scenario="|".join(SCENARIOS),


def control_params_json(wildcards):
    """The control keys the closed loop uses (the benchmark and sensitivity blocks left out)."""
    params = stage_params(config, wildcards.variant, "control")
    params.pop("benchmark")
    params.pop("sensitivity")
    return json.dumps(params, sort_keys=True)


def sensitivity_json(wildcards):
    return json.dumps(stage_params(config, wildcards.variant, "control")["sensitivity"],
                      sort_keys=True)


def scenario_json(name):
    """One scenario's config entry, with its name, as canonical JSON."""
    return json.dumps({"name": name, **config["scenarios"][name]}, sort_keys=True)


def named_scenario_json(block):
    """A params function: the scenario that ``control.<block>.scenario`` names, as JSON."""

    def params(wildcards):
        name = stage_params(config, wildcards.variant, "control")[block]["scenario"]
        if name not in config["scenarios"]:
            raise ValueError(f"config control.{block}.scenario: {name!r} is not a scenario "
                             f"(defined: {SCENARIOS})")
        return scenario_json(name)

    return params


CONTROL_INPUTS = {
    "arx": "results/{variant}/identify/arx.json",
    "gp_exact": "results/{variant}/gp/exact.npz",
    "gp_sparse": "results/{variant}/gp/sparse.npz",
}
CONTROL_CODE = module_files("closed_loop", "mpc", "arx", "gp_predict", "plotting")


rule simulate_platoon:
    output:
        traces=expand("results/{{variant}}/closed_loop/{{scenario}}/{controller}.csv",
                      controller=CONTROLLERS),
        runs=expand("results/{{variant}}/closed_loop/{{scenario}}/{controller}.json",
                    controller=CONTROLLERS),
        figures=figure_outputs([f"closed_loop_{{scenario}}_{c}" for c in CONTROLLERS],
                               "4. Closed loop"),
    input:
        **CONTROL_INPUTS,
        code=CONTROL_CODE,
    params:
        json=control_params_json,
        scenario=lambda wildcards: scenario_json(wildcards.scenario),
    threads: ALL_CORES
    log:
        rule_log("simulate_{scenario}"),
    benchmark:
        rule_benchmark("simulate_{scenario}")
    shell:
        "python -m mixedplatoon.closed_loop simulate --arx {input.arx}"
        " --gp-exact {input.gp_exact} --gp-sparse {input.gp_sparse}"
        " --params {params.json:q} --scenario {params.scenario:q}"
        " --out-dir results/{wildcards.variant}/closed_loop/{wildcards.scenario}"
        " --fig-dir results/{wildcards.variant}/figures 2>&1 | tee {log}"


rule benchmark_mpc_solvers:
    output:
        table_output("results/{variant}/tables/mpc_solver_benchmark.csv", "4. Closed loop"),
    input:
        **CONTROL_INPUTS,
        code=module_files("bench_mpc", "closed_loop", "mpc", "arx", "gp_predict", "plotting"),
    params:
        json=stage_params_json("control"),
        scenario=named_scenario_json("benchmark"),
    threads: ALL_CORES
    log:
        rule_log("benchmark_mpc_solvers"),
    benchmark:
        rule_benchmark("benchmark_mpc_solvers")
    shell:
        "python -m mixedplatoon.bench_mpc --arx {input.arx} --gp-exact {input.gp_exact}"
        " --gp-sparse {input.gp_sparse} --params {params.json:q} --scenario {params.scenario:q}"
        " --out {output} 2>&1 | tee {log}"


rule analyse_closed_loop_sensitivity:
    output:
        table_output("results/{variant}/tables/closed_loop_sensitivity.csv", "4. Closed loop"),
    input:
        **CONTROL_INPUTS,
        residuals="results/{variant}/gp/residuals.npz",
        code=CONTROL_CODE,
    params:
        json=control_params_json,
        sensitivity=sensitivity_json,
        scenario=named_scenario_json("sensitivity"),
    log:
        rule_log("analyse_closed_loop_sensitivity"),
    benchmark:
        rule_benchmark("analyse_closed_loop_sensitivity")
    shell:
        "python -m mixedplatoon.closed_loop sensitivity --arx {input.arx}"
        " --gp-exact {input.gp_exact} --gp-sparse {input.gp_sparse} --residuals {input.residuals}"
        " --params {params.json:q} --sensitivity {params.sensitivity:q}"
        " --scenario {params.scenario:q} --out {output} 2>&1 | tee {log}"


rule tabulate_closed_loop:
    output:
        table=table_output("results/{variant}/tables/closed_loop.csv", "4. Closed loop"),
        manifest="results/{variant}/closed_loop/manifest.json",
        figures=figure_outputs([f"closed_loop_{s}_gap_overlay" for s in SCENARIOS],
                               "4. Closed loop"),
    input:
        **CONTROL_INPUTS,
        runs=expand(rules.simulate_platoon.output, scenario=SCENARIOS, allow_missing=True),
        solver_benchmark=rules.benchmark_mpc_solvers.output,
        sensitivity=rules.analyse_closed_loop_sensitivity.output,
        code=CONTROL_CODE,
    params:
        json=control_params_json,
        scenarios=lambda wildcards: json.dumps(config["scenarios"], sort_keys=True),
    log:
        rule_log("tabulate_closed_loop"),
    benchmark:
        rule_benchmark("tabulate_closed_loop")
    shell:
        "python -m mixedplatoon.closed_loop tabulate --params {params.json:q}"
        " --scenarios {params.scenarios:q} --run-dir results/{wildcards.variant}/closed_loop"
        " --out {output.table} --fig-dir results/{wildcards.variant}/figures"
        " --inputs {input.arx} {input.gp_exact} {input.gp_sparse}"
        " --extra-outputs {input.solver_benchmark} {input.sensitivity} 2>&1 | tee {log}"


FINAL_TARGETS += expand(rules.tabulate_closed_loop.output, variant=VARIANTS)
FINAL_TARGETS += expand(rules.benchmark_mpc_solvers.output, variant=VARIANTS)
FINAL_TARGETS += expand(rules.analyse_closed_loop_sensitivity.output, variant=VARIANTS)
