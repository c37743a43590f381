# Closed loop (eq. 17): nominal MPC, GP-MPC and conformal GP-MPC on every scenario of the
# config, the simulated HV being ARX + the exact GP (or a SUMO human); the closed-loop table, its figures and the stage manifest; the
# MPC solver benchmark; a sensitivity table (what moves the closed-loop numbers). The
# controllers of a scenario run in one job, in lockstep, so their step times are measured side
# by side; timed jobs take every core, so nothing runs beside them. Each rule gets only the
# config it reads and writes its own manifest.

from mixedplatoon.core.contract import CONTROLLERS
from mixedplatoon.studies.mc_cells import human_entry

SCENARIOS = list(config["scenarios"])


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


def scenario_files(*names):
    """The data files the named scenarios read (a ``reference_profile``'s file), as inputs:
    editing one reruns the jobs that read it."""
    entries = [config["scenarios"][name] for name in names if name in config["scenarios"]]
    return [e["reference_profile"]["file"] for e in entries if "reference_profile" in e]


def named_scenario_files(block):
    """An input function: the data files of the scenario that ``control.<block>.scenario``
    names."""

    def files(wildcards):
        return scenario_files(stage_params(config, wildcards.variant, "control")[block]["scenario"])

    return files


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
    "arx": V.arx_json,
    "gp_exact": V.gp_npz("exact"),
    "gp_sparse": V.gp_npz("sparse"),
}


def closed_loop_human(wildcards):
    """A scenario's SUMO human (its `human` key), or None: ARX + the exact GP's mean."""
    return config["scenarios"][wildcards.scenario].get("human")


def closed_loop_human_inputs(wildcards):
    if closed_loop_human(wildcards) == "sumo_idm":
        return {"car_following": RES.variant(wildcards.variant).car_following_json}
    return {}


def closed_loop_human_options(wildcards, input):
    """--human (and --car-following) of a scenario with a SUMO human."""
    name = closed_loop_human(wildcards)
    if name is None:
        return ""
    entry = json.dumps(human_entry(config, wildcards.variant, name), sort_keys=True)
    options = f"--human '{entry}'"
    if "car_following" in input.keys():
        options += f" --car-following {input.car_following}"
    return options


rule simulate_platoon:
    input:
        unpack(closed_loop_human_inputs),
        **CONTROL_INPUTS,
        profile=lambda wildcards: scenario_files(wildcards.scenario),
        conformal=conformal_json,
        code=module_files("closed_loop"),
    output:
        traces=[V.closed_loop_trace("{scenario}", c, "csv") for c in CONTROLLERS],
        runs=[V.closed_loop_trace("{scenario}", c, "json") for c in CONTROLLERS],
        manifest=V.manifest("closed_loop/{scenario}"),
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
        out_dir=folder_of("manifest"),
        human=closed_loop_human_options,
    shell:
        "python -m mixedplatoon.studies.closed_loop --arx {input.arx}"
        " --gp-exact {input.gp_exact} --gp-sparse {input.gp_sparse}"
        " --conformal {input.conformal}"
        " --params {params.json:q} --scenario {params.scenario:q} {params.human}"
        " --out-dir {params.out_dir} 2>&1 | tee {log}"


rule benchmark_mpc_solvers:
    input:
        **CONTROL_INPUTS,
        profile=named_scenario_files("benchmark"),
        code=module_files("bench_mpc"),
    output:
        table=table_output(V.solver_benchmark_csv, "4. Closed loop"),
        manifest=V.manifest("solver_benchmark"),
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
        manifest_dir=folder_of("manifest"),
    shell:
        "python -m mixedplatoon.studies.bench_mpc --arx {input.arx} --gp-exact {input.gp_exact}"
        " --gp-sparse {input.gp_sparse} --params {params.json:q} --scenario {params.scenario:q}"
        " --out {output.table} --manifest-dir {params.manifest_dir} 2>&1 | tee {log}"


rule analyse_closed_loop_sensitivity:
    input:
        **CONTROL_INPUTS,
        residuals=V.gp_npz("residuals"),
        profile=named_scenario_files("sensitivity"),
        code=module_files("sensitivity"),
    output:
        table=table_output(V.sensitivity_csv, "4. Closed loop"),
        manifest=V.manifest("sensitivity"),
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
        manifest_dir=folder_of("manifest"),
    shell:
        "python -m mixedplatoon.studies.sensitivity --arx {input.arx}"
        " --gp-exact {input.gp_exact} --gp-sparse {input.gp_sparse} --residuals {input.residuals}"
        " --params {params.json:q} --sensitivity {params.sensitivity:q}"
        " --scenario {params.scenario:q} --out {output.table}"
        " --manifest-dir {params.manifest_dir} 2>&1 | tee {log}"


rule tabulate_closed_loop:
    input:
        **CONTROL_INPUTS,
        runs=expand(rules.simulate_platoon.output, scenario=SCENARIOS, allow_missing=True),
        profile=scenario_files(*SCENARIOS),
        code=module_files("closed_loop_tables"),
    output:
        table=table_output(V.closed_loop_csv, "4. Closed loop"),
        manifest=V.manifest("closed_loop"),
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
        run_dir=folder_of("manifest"),
        fig_dir=folder_of("figures"),
    shell:
        "python -m mixedplatoon.studies.closed_loop_tables --params {params.json:q}"
        " --scenarios {params.scenarios:q} --run-dir {params.run_dir} --out {output.table}"
        " --fig-dir {params.fig_dir} --inputs {input.arx} {input.gp_exact} {input.gp_sparse}"
        " 2>&1 | tee {log}"


FINAL_TARGETS += expand(rules.tabulate_closed_loop.output, variant=VARIANTS)
FINAL_TARGETS += expand(rules.benchmark_mpc_solvers.output, variant=VARIANTS)
FINAL_TARGETS += expand(rules.analyse_closed_loop_sensitivity.output, variant=VARIANTS)
