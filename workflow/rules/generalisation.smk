# Generalisation across drivers: per variant and data split, the identification on the split's
# training logs (the TF fitted on their driver-mean profiles only), the GP models and their RMSE
# on the split's test logs; every split's RMSE collected into tables/generalisation.csv with its
# figure and generalisation/findings.json (where the GP correction transfers). The splits
# (config `splits.<dataset>`, `run_splits`) are checked here, when the workflow is parsed, so a
# bad split is refused before any job runs. The `paper` split is the dataset's own train/test:
# its rows are the main run's tables/rmse.csv, nothing recomputed.

from mixedplatoon.data.splits import PAPER, configured_splits, split_stage_params

SPLITS = {split.name: split for split in configured_splits(config)}
# The splits that run jobs of their own (all but the paper's).
SPLIT_NAMES = [name for name in SPLITS if name != PAPER]
# A split's description (shared by the variants) and a split job's stage folders.
SPLIT_DESCRIPTION = RES.split_description("{split}")
SPLIT = V.split("{split}")


wildcard_constraints:
    split="|".join(SPLIT_NAMES) or "(?!)",


def split_json(wildcards):
    return json.dumps(SPLITS[wildcards.split].to_json(), sort_keys=True)


def split_params_json(stage):
    """A params function: the variant's stage parameters as the split's job runs them
    (`mixedplatoon.data.splits.split_stage_params`: profiles from the training logs, the comparison
    figure on a test log of the split, a smoke-sized predictor timing)."""

    def params(wildcards):
        merged = split_stage_params(
            stage_params(config, wildcards.variant, stage), stage, SPLITS[wildcards.split]
        )
        return json.dumps(merged, sort_keys=True)

    return params


def split_gp_options(wildcards, input):
    """The gp stage's inputs beside its ARX (`gp_extra_inputs`) as command-line options,
    `--<key> <path>`."""
    return " ".join(f"--{key.replace('_', '-')} {input[key]}" for key in gp_extra_inputs(wildcards))


def split_log(stage):
    return V.log(f"{stage}_split_{{split}}")


def split_benchmark(stage):
    return V.benchmark(f"{stage}_split_{{split}}")


rule write_split_description:
    input:
        description=str(description_file(DATASET_DIR)),
        code=module_files("splits"),
    output:
        description=SPLIT_DESCRIPTION,
        manifest=RES.split_description_manifest("{split}"),
    log:
        RES.log("write_split_description_{split}"),
    benchmark:
        RES.benchmark("write_split_description_{split}")
    resources:
        mem_mb=500,  # MB, at least twice the peak measured in benchmarks/
        runtime=5,  # minutes
    params:
        split=split_json,
        dataset=folder_of("description", "input"),
    shell:
        "python -m mixedplatoon.data.splits write --dataset {params.dataset} --split {params.split:q}"
        " --out {output.description} 2>&1 | tee {log}"


# One job per variant and split identifies its ARX and trains its GP models in one process
# (`python -m mixedplatoon.models.gp --identify-params ...`): a split's work is seconds, and two
# processes would each pay the start-up of Python and its libraries. Each stage still writes its
# own folder and manifest, as the main run's stages do.
rule fit_split_models:
    input:
        unpack(gp_extra_inputs),
        description=SPLIT_DESCRIPTION,
        data=dataset_files(),
        code=module_files("gp"),
    output:
        tf=SPLIT.tf_json,
        arx=SPLIT.arx_json,
        rmse=SPLIT.arx_rmse_csv,
        identify_manifest=SPLIT.manifest("identify"),
        figures=[
            SPLIT.figure(name, ext)
            for ext in ("png", "pdf")
            for name in ("identify_profiles", "identify_arx_test_logs")
        ],
        exact=SPLIT.gp_npz("exact"),
        sparse=SPLIT.gp_npz("sparse"),
        residuals=SPLIT.gp_npz("residuals"),
        training=SPLIT.gp_training_json,
        gp_manifest=SPLIT.manifest("gp"),
    log:
        split_log("fit"),
    benchmark:
        split_benchmark("fit")
    resources:
        mem_mb=1500,  # MB, at least twice the peak measured in benchmarks/
        runtime=20,  # minutes
    params:
        identify=split_params_json("identify"),
        gp=split_params_json("gp"),
        gp_inputs=split_gp_options,
        dataset=folder_of("data", "input"),
        fig_dir=folder_of("figures"),
        out_dir=folder_of("gp_manifest"),
    shell:
        "python -m mixedplatoon.models.gp --dataset {params.dataset} --description {input.description}"
        " --identify-params {params.identify:q} --fig-dir {params.fig_dir}"
        " --arx {output.arx} --params {params.gp:q} {params.gp_inputs}"
        " --out-dir {params.out_dir} 2>&1 | tee {log}"


# The evaluation is a job of its own, so a change of it reruns no model that other stages read
# (the Monte Carlo's other_driver human reads split models); it loads neither torch nor, timing
# the numpy path only (split_stage_params), CasADi, so it need not take every core. Its figures
# go to a folder of their own, emptied first: the comparison figure is an output; the one per
# test log (gp_arx_<log>) is named by the split's logs, which a static DAG cannot name per
# split, so it is recorded (with its sha256) in the stage manifest only.
rule evaluate_split_models:
    input:
        description=SPLIT_DESCRIPTION,
        data=dataset_files(),
        arx=SPLIT.arx_json,
        arx_rmse=SPLIT.arx_rmse_csv,
        gp_exact=SPLIT.gp_npz("exact"),
        gp_sparse=SPLIT.gp_npz("sparse"),
        car_following=SPLIT.car_following_json,
        idm_gp=SPLIT.gp_npz("idm_exact"),
        code=module_files("evaluate"),
    output:
        rmse=SPLIT.rmse_csv,
        timing=SPLIT.gp_timing_csv,
        spacing=SPLIT.spacing_rmse_csv,
        manifest=SPLIT.manifest("evaluate"),
        figures=[
            SPLIT.evaluate_figure(name, ext)
            for ext in ("png", "pdf")
            for name in ("gp_sparse_vs_exact", "car_following_test_logs")
        ],
    log:
        split_log("evaluate"),
    benchmark:
        split_benchmark("evaluate")
    resources:
        mem_mb=1000,  # MB, at least twice the peak measured in benchmarks/
        runtime=15,  # minutes
    params:
        json=split_params_json("evaluate"),
        dataset=folder_of("data", "input"),
        tables_dir=folder_of("rmse"),
        fig_dir=folder_of("figures"),
        manifest_dir=folder_of("manifest"),
    shell:
        "rm -rf {params.fig_dir} && python -m mixedplatoon.models.evaluate --dataset {params.dataset}"
        " --description {input.description} --arx {input.arx} --arx-rmse {input.arx_rmse}"
        " --gp-exact {input.gp_exact} --gp-sparse {input.gp_sparse} --params {params.json:q}"
        " --car-following {input.car_following} --idm-gp {input.idm_gp}"
        " --tables-dir {params.tables_dir} --fig-dir {params.fig_dir}"
        " --manifest-dir {params.manifest_dir} 2>&1 | tee {log}"


rule tabulate_generalisation:
    input:
        paper=V.rmse_csv,
        splits=[V.split(s).rmse_csv for s in SPLIT_NAMES],
        code=module_files("generalisation"),
    output:
        table=table_output(V.generalisation_csv, "5. Generalisation"),
        manifest=V.manifest("generalisation"),
        findings=V.generalisation_findings_json,
        figures=figure_outputs(["generalisation_rmse"], "5. Generalisation"),
    log:
        rule_log("tabulate_generalisation"),
    benchmark:
        rule_benchmark("tabulate_generalisation")
    resources:
        mem_mb=500,  # MB, at least twice the peak measured in benchmarks/
        runtime=10,  # minutes
    params:
        splits=json.dumps([split.to_json() for split in SPLITS.values()], sort_keys=True),
        profiles_from=lambda wildcards: stage_params(config, wildcards.variant, "identify")[
            "profiles_from"
        ],
        dataset=DATASET["name"],
        split_dir=folder_of("manifest"),
        fig_dir=folder_of("figures"),
    shell:
        "python -m mixedplatoon.studies.generalisation --splits {params.splits:q}"
        " --dataset {params.dataset} --paper-rmse {input.paper}"
        " --paper-profiles-from {params.profiles_from} --split-dir {params.split_dir}"
        " --out {output.table} --fig-dir {params.fig_dir} 2>&1 | tee {log}"


FINAL_TARGETS += expand(rules.tabulate_generalisation.output, variant=VARIANTS)
