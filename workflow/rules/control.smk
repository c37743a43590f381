# Closed loop (eq. 17): nominal MPC, GP-MPC and conformal GP-MPC on every scenario of the config, the simulated
# HV being ARX + the exact GP; the closed-loop table, its figures and the stage manifest; the
# MPC solver benchmark; a sensitivity table (what moves the closed-loop numbers). The
# controllers of a scenario run in one job, in lockstep, so their step times are measured side
# by side; timed jobs take every core, so nothing runs beside them. Each rule gets only the
# config it reads and writes its own manifest.

from mixedplatoon.contract import CONTROLLERS

SCENARIOS = list(config["scenarios"])


# STAND-IN until rule calibrate_conformal (workflow/rules/conformal.smk, issue 24 item 3) is
# merged: the same name and signature, the same path; nothing here writes the file (a
# development fixture is placed there by hand). Main swaps in the real function at merge.
def conformal_json(wildcards):
    """``{run_dir}/control/conformal.json`` of a job: the variant's, or for the Monte Carlo's
    other_driver human the controller split's (``generalisation/lodo_<D>``)."""
    if getattr(wildcards, "mc_human", None) == "other_driver":
        return f"{mc_split_dirs(wildcards)[0]}/control/conformal.json"
    return f"{RESULTS}/{wildcards.variant}/control/conformal.json"


wildcard_constraints:
    scenario="|".join(SCENARIOS),


def control_params_json(*blocks):
    """A params function: the control keys, with only the named study blocks (``benchmark``,
    ``sensitivity``, ``scaling``) of the control config kept, so editing one study reruns no
    other."""

    def params(wildcards):
        control = stage_params(config, wildcards.variant, "control")
        for block in {"benchmark", "sensitivity", "scaling"} - set(blocks):
            control.pop(block)
        return json.dumps(control, sort_keys=True)

    return params


def sensitivity_json(wildcards):
    return json.dumps(
        stage_params(config, wildcards.variant, "control")["sensitivity"], sort_keys=True
    )


def scenario_json(name):
    """One scenario's config entry, with its name, as canonical JSON."""
    return json.dumps({"name": name, **config["scenarios"][name]}, sort_keys=True)


def named_scenario_json(block):
    """A params function: the scenario that ``control.<block>.scenario`` names, as JSON."""

    def params(wildcards):
        name = stage_params(config, wildcards.variant, "control")[block]["scenario"]
        if name not in config["scenarios"]:
            raise ValueError(
                f"config control.{block}.scenario: {name!r} is not a scenario "
                f"(defined: {SCENARIOS})"
            )
        return scenario_json(name)

    return params


CONTROL_INPUTS = {
    "arx": RESULTS + "/{variant}/identify/arx.json",
    "gp_exact": RESULTS + "/{variant}/gp/exact.npz",
    "gp_sparse": RESULTS + "/{variant}/gp/sparse.npz",
}


rule simulate_platoon:
    input:
        **CONTROL_INPUTS,
        conformal=conformal_json,
        code=module_files("closed_loop"),
    output:
        traces=expand(
            RESULTS + "/{{variant}}/closed_loop/{{scenario}}/{controller}.csv",
            controller=CONTROLLERS,
        ),
        runs=expand(
            RESULTS + "/{{variant}}/closed_loop/{{scenario}}/{controller}.json",
            controller=CONTROLLERS,
        ),
        manifest=RESULTS + "/{variant}/closed_loop/{scenario}/manifest.json",
    log:
        rule_log("simulate_{scenario}"),
    benchmark:
        rule_benchmark("simulate_{scenario}")
    threads: ALL_CORES
    resources:
        mem_mb=1000,  # MB, at least twice the peak measured in benchmarks/
        runtime=30,  # minutes
    params:
        json=control_params_json(),
        scenario=lambda wildcards: scenario_json(wildcards.scenario),
    shell:
        "python -m mixedplatoon.closed_loop --arx {input.arx}"
        " --gp-exact {input.gp_exact} --gp-sparse {input.gp_sparse}"
        " --conformal {input.conformal}"
        " --params {params.json:q} --scenario {params.scenario:q}"
        " --out-dir " + RESULTS + "/{wildcards.variant}/closed_loop/{wildcards.scenario} 2>&1"
        " | tee {log}"


rule benchmark_mpc_solvers:
    input:
        **CONTROL_INPUTS,
        code=module_files("bench_mpc"),
    output:
        table=table_output(RESULTS + "/{variant}/tables/mpc_solver_benchmark.csv", "4. Closed loop"),
        manifest=RESULTS + "/{variant}/solver_benchmark/manifest.json",
    log:
        rule_log("benchmark_mpc_solvers"),
    benchmark:
        rule_benchmark("benchmark_mpc_solvers")
    threads: ALL_CORES
    resources:
        mem_mb=1000,  # MB, at least twice the peak measured in benchmarks/
        runtime=20,  # minutes
    params:
        json=control_params_json("benchmark"),
        scenario=named_scenario_json("benchmark"),
    shell:
        "python -m mixedplatoon.bench_mpc --arx {input.arx} --gp-exact {input.gp_exact}"
        " --gp-sparse {input.gp_sparse} --params {params.json:q} --scenario {params.scenario:q}"
        " --out {output.table} --manifest-dir " + RESULTS + "/{wildcards.variant}/solver_benchmark"
        " 2>&1 | tee {log}"


rule analyse_closed_loop_sensitivity:
    input:
        **CONTROL_INPUTS,
        residuals=RESULTS + "/{variant}/gp/residuals.npz",
        code=module_files("sensitivity"),
    output:
        table=table_output(
            RESULTS + "/{variant}/tables/closed_loop_sensitivity.csv", "4. Closed loop"
        ),
        manifest=RESULTS + "/{variant}/sensitivity/manifest.json",
    log:
        rule_log("analyse_closed_loop_sensitivity"),
    benchmark:
        rule_benchmark("analyse_closed_loop_sensitivity")
    resources:
        mem_mb=1000,  # MB, at least twice the peak measured in benchmarks/
        runtime=30,  # minutes
    params:
        json=control_params_json(),
        sensitivity=sensitivity_json,
        scenario=named_scenario_json("sensitivity"),
    shell:
        "python -m mixedplatoon.sensitivity --arx {input.arx}"
        " --gp-exact {input.gp_exact} --gp-sparse {input.gp_sparse} --residuals {input.residuals}"
        " --params {params.json:q} --sensitivity {params.sensitivity:q}"
        " --scenario {params.scenario:q} --out {output.table}"
        " --manifest-dir " + RESULTS + "/{wildcards.variant}/sensitivity 2>&1 | tee {log}"


rule tabulate_closed_loop:
    input:
        **CONTROL_INPUTS,
        runs=expand(rules.simulate_platoon.output, scenario=SCENARIOS, allow_missing=True),
        code=module_files("closed_loop_tables"),
    output:
        table=table_output(RESULTS + "/{variant}/tables/closed_loop.csv", "4. Closed loop"),
        manifest=RESULTS + "/{variant}/closed_loop/manifest.json",
        figures=figure_outputs(
            [f"closed_loop_{s}_{c}" for s in SCENARIOS for c in CONTROLLERS]
            + [f"closed_loop_{s}_gap_overlay" for s in SCENARIOS],
            "4. Closed loop",
        ),
    log:
        rule_log("tabulate_closed_loop"),
    benchmark:
        rule_benchmark("tabulate_closed_loop")
    resources:
        mem_mb=500,  # MB, at least twice the peak measured in benchmarks/
        runtime=10,  # minutes
    params:
        json=control_params_json(),
        scenarios=lambda wildcards: json.dumps(config["scenarios"], sort_keys=True),
    shell:
        "python -m mixedplatoon.closed_loop_tables --params {params.json:q}"
        " --scenarios {params.scenarios:q}"
        " --run-dir " + RESULTS + "/{wildcards.variant}/closed_loop"
        " --out {output.table} --fig-dir " + RESULTS + "/{wildcards.variant}/figures"
        " --inputs {input.arx} {input.gp_exact} {input.gp_sparse} 2>&1 | tee {log}"


FINAL_TARGETS += expand(rules.tabulate_closed_loop.output, variant=VARIANTS)
FINAL_TARGETS += expand(rules.benchmark_mpc_solvers.output, variant=VARIANTS)
FINAL_TARGETS += expand(rules.analyse_closed_loop_sensitivity.output, variant=VARIANTS)
