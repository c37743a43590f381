# The authors' published closed-loop runs (REFERENCE.md sections 3-4): place them (copied from
# config published_dir, else downloaded; sha256 verified), recover the plant GP from them
# (calibrate_plant_gp: the reference variant's exact GP is this model), and compare the
# pipeline's run of the same scenario with them step by step. Only for the variants whose
# `published.enabled` is true.

from mixedplatoon.core.contract import PUBLISHED_CONTROLLERS

PUBLISHED_RUNS = config["published_runs"]
# The runs are the project's, whatever the preset or dataset: their logs under results/ itself.
PUBLISHED_LOGS = ResultsLayout("results")
PUBLISHED_VARIANTS = [v for v in VARIANTS if stage_params(config, v, "published")["enabled"]]


wildcard_constraints:
    published_run="|".join(PUBLISHED_RUNS),


def published_run_files():
    return {name: f"data/raw/published/{name}.mat" for name in PUBLISHED_RUNS}


# As for G1.mat, where a file came from does not change it (its sha256 is pinned): the source
# is read at run time in a run: block, so passing published_dir or not reruns nothing.
rule fetch_published_run:
    input:
        module_files("ingest"),
    output:
        "data/raw/published/{published_run}.mat",
    log:
        PUBLISHED_LOGS.log("fetch_published_run_{published_run}"),
    benchmark:
        PUBLISHED_LOGS.benchmark("fetch_published_run_{published_run}")
    resources:
        mem_mb=500,  # MB, at least twice the peak measured in benchmarks/
        runtime=5,  # minutes
    params:
        url=lambda wildcards: PUBLISHED_RUNS[wildcards.published_run]["url"],
        sha256=lambda wildcards: PUBLISHED_RUNS[wildcards.published_run]["sha256"],
    run:
        entry = PUBLISHED_RUNS[wildcards.published_run]
        folder = config.get("published_dir")
        source = f"--source {str(Path(folder) / entry['file'])!r}" if folder else ""
        shell(
            "python -m mixedplatoon.data.ingest fetch --out {output} --sha256 {params.sha256}"
            " {source} --url {params.url} 2>&1 | tee {log}"
        )


def published_params_json(wildcards):
    return json.dumps(stage_params(config, wildcards.variant, "published"), sort_keys=True)


rule calibrate_plant_gp:
    input:
        **published_run_files(),
        data=dataset_files(),
        arx=V.arx_json,
        code=module_files("calibrate_plant"),
    output:
        calibration=table_output(V.plant_calibration_json, "5. Published runs"),
        manifest=V.manifest("published"),
    log:
        rule_log("calibrate_plant_gp"),
    benchmark:
        rule_benchmark("calibrate_plant_gp")
    resources:
        mem_mb=1500,  # MB, at least twice the peak measured in benchmarks/
        runtime=15,  # minutes
    params:
        json=published_params_json,
        gp=stage_params_json("gp"),
        runs=lambda wildcards, input: " ".join(input[name] for name in PUBLISHED_RUNS),
        sha256=" ".join(run["sha256"] for run in PUBLISHED_RUNS.values()),
        dataset=folder_of("data", "input"),
    shell:
        "python -m mixedplatoon.studies.calibrate_plant --runs {params.runs} --sha256 {params.sha256}"
        " --dataset {params.dataset} --arx {input.arx} --gp-params {params.gp:q}"
        " --params {params.json:q} --out {output.calibration} 2>&1 | tee {log}"


def published_scenario_runs(wildcards):
    scenario = stage_params(config, wildcards.variant, "published")["scenario"]
    if scenario not in config["scenarios"]:
        raise ValueError(
            f"config published.scenario: {scenario!r} is not a scenario " f"(defined: {SCENARIOS})"
        )
    runs = RES.variant(wildcards.variant)
    return {
        f"{c}_{kind}": runs.closed_loop_trace(scenario, c, kind)
        for c in PUBLISHED_CONTROLLERS
        for kind in ("csv", "json")
    }


rule compare_published_runs:
    input:
        unpack(published_scenario_runs),
        **published_run_files(),
        code=module_files("published_comparison"),
    output:
        table=table_output(V.published_comparison_csv, "5. Published runs"),
        manifest=V.manifest("published_comparison"),
        figures=figure_outputs(
            [f"published_vs_pipeline_{c}" for c in PUBLISHED_CONTROLLERS], "5. Published runs"
        ),
    log:
        rule_log("compare_published_runs"),
    benchmark:
        rule_benchmark("compare_published_runs")
    resources:
        mem_mb=500,  # MB, at least twice the peak measured in benchmarks/
        runtime=10,  # minutes
    params:
        json=published_params_json,
        gap_m=lambda wildcards: stage_params(config, wildcards.variant, "control")["gap_m"],
        runs=lambda wildcards, input: " ".join(f"{c}={input[c]}" for c in PUBLISHED_CONTROLLERS),
        sha256=" ".join(f"{c}={PUBLISHED_RUNS[c]['sha256']}" for c in PUBLISHED_CONTROLLERS),
        run_dir=lambda wildcards, input: str(Path(input["nominal_csv"]).parent),
        fig_dir=folder_of("figures"),
        manifest_dir=folder_of("manifest"),
    shell:
        "python -m mixedplatoon.studies.published_comparison --run-dir {params.run_dir}"
        " --published {params.runs} --sha256 {params.sha256} --params {params.json:q}"
        " --gap-m {params.gap_m} --out {output.table} --fig-dir {params.fig_dir}"
        " --manifest-dir {params.manifest_dir} 2>&1 | tee {log}"


FINAL_TARGETS += expand(rules.calibrate_plant_gp.output, variant=PUBLISHED_VARIANTS)
FINAL_TARGETS += expand(rules.compare_published_runs.output, variant=PUBLISHED_VARIANTS)
