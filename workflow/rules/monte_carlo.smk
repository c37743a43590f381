# Monte Carlo safety (issue 10): does the GP-MPC's chance constraint (eq. 17g) deliver what it
# promises when the human is random? Per variant: each random human's data once (the plant
# GP's std table, or the test logs' residual sequences), then per cell (scenario, controller,
# human, p_def; mixedplatoon.studies.monte_carlo.configured_cells) its seeds in batches, one job each
# (single-threaded, so the DAG fans out over cores or cluster nodes), and one collection:
# tables/safety.csv, the per-cell run files, safety/throughput.json, safety/findings.json (what
# the summary says of the table) and the figures. The config block `monte_carlo` is checked
# here, at parse time, beyond what the schema checks (the block length against the residual
# logs' length, the other_driver human's splits).

import dataclasses

from mixedplatoon.core.layout import BATCH_FILES, HUMAN_DATA, HUMAN_INFO, MANIFEST
from mixedplatoon.studies.mc_cells import (
    CELL_NAME,
    CONTROLLER_SPLIT,
    GP_HUMANS,
    PLANT_SPLIT,
    SUMO_HUMANS,
    active_humans,
    check_config,
    configured_cells,
    human_entry,
    other_driver,
    run_preset,
)
from mixedplatoon.core.contract import CONFORMAL_CONTROLLERS
from mixedplatoon.sim.simulation import LOOP_KEYS

MC = config["monte_carlo"]
check_config(config, DATASET_DIR, SPLIT_NAMES)
MC_CELLS = configured_cells(config)
MC_BATCH_SIZE = run_preset(MC)["batch_size"]
MC_CELL = {(c.scenario, c.name): c for c in MC_CELLS}
MC_HUMANS = active_humans(config)
SAFETY = V.safety
# A cell's name as wildcards, in a rule's paths.
MC_CELL_WILDCARDS = CELL_NAME.format(
    controller="{mc_controller}", human="{mc_human}", p_def="{mc_p_def}"
)
SAFETY_FIGURES = [
    f"safety_{kind}_{s}"
    for s in MC["scenarios"]
    for kind in ("min_gap", "calibration", "cost_tradeoff")
]


wildcard_constraints:
    mc_controller="|".join(CONTROLLERS),
    mc_human="|".join(MC_HUMANS),
    mc_p_def=r"0\.\d+",
    mc_batch=r"\d+",


def mc_human_json(wildcards):
    """The human's entry as this variant runs it (include_noise resolved)."""
    return json.dumps(human_entry(config, wildcards.variant, wildcards.mc_human), sort_keys=True)


def mc_split_runs(wildcards):
    """(the controller's, the plant's) model runs (layouts) of a human: the main run's, or for
    other_driver the splits lodo_<D> (controller) and only_<D> (plant)."""
    variant = RES.variant(wildcards.variant)
    if wildcards.mc_human != "other_driver":
        return variant, variant
    driver = other_driver(config)
    return (
        variant.split(CONTROLLER_SPLIT.format(driver=driver)),
        variant.split(PLANT_SPLIT.format(driver=driver)),
    )


def mc_human_inputs(wildcards):
    """A human's prepare inputs: the plant's exact GP (GP humans), or the ARX and the test
    logs (residual_replay)."""
    if wildcards.mc_human in GP_HUMANS:
        return {"gp_exact": mc_split_runs(wildcards)[1].gp_npz("exact")}
    if wildcards.mc_human == "sumo_idm":
        return {"car_following": RES.variant(wildcards.variant).car_following_json}
    if wildcards.mc_human in SUMO_HUMANS:
        return {}
    return {
        "arx": RES.variant(wildcards.variant).arx_json,
        "logs": [str(log_path(DATASET_DIR, i)) for i in DATASET["test"]],
    }


def mc_prepare_options(wildcards, input):
    if wildcards.mc_human in GP_HUMANS:
        return f"--gp-exact {input.gp_exact}"
    if wildcards.mc_human in SUMO_HUMANS:
        dt = {"dt_s": stage_params(config, wildcards.variant, "control")["dt_s"]}
        cf = f" --car-following {input.car_following}" if "car_following" in input.keys() else ""
        return f"--params '{json.dumps(dt)}'" + cf
    loop = {k: stage_params(config, wildcards.variant, "control")[k] for k in LOOP_KEYS}
    scoring = stage_params(config, wildcards.variant, "gp")["scoring"]
    return (
        f"--arx {input.arx} --params '{json.dumps(loop, sort_keys=True)}'"
        f" --dataset {DATASET_DIR} --logs {' '.join(DATASET['test'])} --scoring {scoring}"
    )


rule prepare_safety_human:
    input:
        unpack(mc_human_inputs),
        code=module_files("monte_carlo"),
    output:
        data=SAFETY.human_file("{mc_human}", HUMAN_DATA),
        info=SAFETY.human_file("{mc_human}", HUMAN_INFO),
        manifest=SAFETY.human_file("{mc_human}", MANIFEST),
    log:
        rule_log("prepare_safety_human_{mc_human}"),
    benchmark:
        rule_benchmark("prepare_safety_human_{mc_human}")
    params:
        human=mc_human_json,
        options=mc_prepare_options,
        out_dir=folder_of("manifest"),
    shell:
        "OMP_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1 python -m mixedplatoon.studies.monte_carlo prepare"
        " --human {params.human:q} {params.options} --out-dir {params.out_dir} 2>&1 | tee {log}"


def mc_cell(wildcards):
    key = (
        wildcards.scenario,
        f"{wildcards.mc_controller}_{wildcards.mc_human}_p{wildcards.mc_p_def}",
    )
    if key not in MC_CELL:
        raise ValueError(f"no Monte Carlo cell {key[0]}/{key[1]} in the config")
    return MC_CELL[key]


def mc_batch_inputs(wildcards):
    controller_run, plant_run = mc_split_runs(wildcards)
    safety = RES.variant(wildcards.variant).safety
    inputs = {
        "arx": controller_run.arx_json,
        "plant_arx": plant_run.arx_json,
        "human_data": safety.human_file(wildcards.mc_human, HUMAN_DATA),
    }
    if wildcards.mc_controller != "nominal":
        inputs["gp_sparse"] = controller_run.gp_npz("sparse")
    if wildcards.mc_controller in CONFORMAL_CONTROLLERS:
        inputs["conformal"] = controller_run.conformal_json
    if wildcards.mc_human in GP_HUMANS:
        inputs["plant_gp"] = plant_run.gp_npz("exact")
    inputs["profile"] = scenario_files(wildcards.scenario)
    return inputs


def mc_batch_options(wildcards, input):
    options = [
        f"--{key.replace('_', '-')} {input[key]}"
        for key in ("gp_sparse", "conformal", "plant_gp")
        if key in input.keys()
    ]
    for index, first, count in mc_cell(wildcards).batches(MC_BATCH_SIZE, MC["base_seed"]):
        if index == int(wildcards.mc_batch):
            return " ".join([*options, f"--first-seed {first} --count {count}"])
    raise ValueError(
        f"Monte Carlo cell {wildcards.scenario}/{mc_cell(wildcards).name} has no "
        f"batch {wildcards.mc_batch}"
    )


def mc_control_json(wildcards):
    """The control keys without the study blocks and without p_def (the batch's own is
    --p-def), so editing control.p_def reruns no Monte Carlo batch."""
    control = json.loads(control_params_json()(wildcards))
    control.pop("p_def")
    return json.dumps(control, sort_keys=True)


# One batch of a cell's seeds; single-threaded (OMP/BLAS too), so its runs per second are per
# core. Its log and benchmark go to a folder of their own (there are many).
rule simulate_safety_batch:
    input:
        unpack(mc_batch_inputs),
        code=module_files("monte_carlo"),
    output:
        **{
            name.split(".")[0]: SAFETY.batch_file(
                "{scenario}", MC_CELL_WILDCARDS, "{mc_batch}", name
            )
            for name in BATCH_FILES
        },
    log:
        V.batch_log("{scenario}", MC_CELL_WILDCARDS, "{mc_batch}"),
    benchmark:
        V.batch_benchmark("{scenario}", MC_CELL_WILDCARDS, "{mc_batch}")
    threads: 1
    params:
        control=mc_control_json,
        human=mc_human_json,
        scenario=lambda wildcards: scenario_json(wildcards.scenario),
        options=mc_batch_options,
        out_dir=folder_of("manifest"),
    shell:
        "OMP_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1 python -m mixedplatoon.studies.monte_carlo batch"
        " --controller {wildcards.mc_controller} --p-def {wildcards.mc_p_def}"
        " --arx {input.arx} --plant-arx {input.plant_arx} --human-data {input.human_data}"
        " {params.options} --params {params.control:q} --human {params.human:q}"
        " --scenario {params.scenario:q} --out-dir {params.out_dir} 2>&1 | tee {log}"


def mc_batch_files():
    """Every output of every batch of the configured cells (`{variant}` left open)."""
    return [
        path.format(
            variant="{variant}",
            scenario=cell.scenario,
            mc_controller=cell.controller,
            mc_human=cell.human,
            mc_p_def=cell.p_def,
            mc_batch=index,
        )
        for cell in MC_CELLS
        for index, _, _ in cell.batches(MC_BATCH_SIZE, MC["base_seed"])
        for path in rules.simulate_safety_batch.output
    ]


rule tabulate_safety:
    input:
        batches=mc_batch_files(),
        humans=[SAFETY.human_file(h, HUMAN_INFO) for h in MC_HUMANS],
        code=module_files("safety"),
    output:
        table=table_output(V.safety_csv, "6. Monte Carlo safety"),
        cells=[SAFETY.cell_csv(c.scenario, c.name) for c in MC_CELLS],
        throughput=SAFETY.throughput_json,
        findings=SAFETY.findings_json,
        manifest=SAFETY.manifest,
        figures=figure_outputs(SAFETY_FIGURES, "6. Monte Carlo safety"),
    log:
        rule_log("tabulate_safety"),
    benchmark:
        rule_benchmark("tabulate_safety")
    params:
        cells=json.dumps([dataclasses.asdict(c) for c in MC_CELLS], sort_keys=True),
        headline=json.dumps(MC["headline"], sort_keys=True),
        gap_m=lambda wildcards: stage_params(config, wildcards.variant, "control")["gap_m"],
        batch_size=MC_BATCH_SIZE,
        base_seed=MC["base_seed"],
        safety_dir=folder_of("manifest"),
        fig_dir=folder_of("figures"),
    shell:
        "python -m mixedplatoon.studies.safety --cells {params.cells:q} --headline {params.headline:q}"
        " --batch-size {params.batch_size} --base-seed {params.base_seed}"
        " --safety-dir {params.safety_dir} --gap-m {params.gap_m} --out {output.table}"
        " --fig-dir {params.fig_dir} --inputs {input.humans} 2>&1 | tee {log}"


# The batches too: a deleted batch folder is planned again (`snakemake -n` shows it), so its
# seeds can always be rerun.
FINAL_TARGETS += expand(rules.tabulate_safety.output, variant=VARIANTS)
FINAL_TARGETS += expand(mc_batch_files(), variant=VARIANTS)
