# Generalisation across drivers: per variant and data split, the identification on the split's
# training logs (the TF fitted on their driver-mean profiles only), the GP models and their RMSE
# on the split's test logs; every split's RMSE collected into tables/generalisation.csv with its
# figure and generalisation/findings.json (where the GP correction transfers). The splits
# (config `splits.<dataset>`, `run_splits`) are checked here, when the workflow is parsed, so a
# bad split is refused before any job runs. The `paper` split is the dataset's own train/test:
# its rows are the main run's tables/rmse.csv, nothing recomputed.

from mixedplatoon.splits import PAPER, configured_splits, split_stage_params

SPLITS = {split.name: split for split in configured_splits(config)}
# The splits that run jobs of their own (all but the paper's).
SPLIT_NAMES = [name for name in SPLITS if name != PAPER]
# A split's description (shared by the variants) and a split job's stage folders.
SPLIT_DESCRIPTION = RESULTS + "/generalisation/{split}/dataset.json"
SPLIT_DIR = RESULTS + "/{variant}/generalisation/{split}"
SPLIT_DIR_SHELL = RESULTS + "/{wildcards.variant}/generalisation/{wildcards.split}"


wildcard_constraints:
    split="|".join(SPLIT_NAMES) or "(?!)",


def split_json(wildcards):
    return json.dumps(SPLITS[wildcards.split].to_json(), sort_keys=True)


def split_params_json(stage):
    """A params function: the variant's stage parameters as the split's job runs them
    (`mixedplatoon.splits.split_stage_params`: profiles from the training logs, the comparison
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
    return RESULTS + f"/{{variant}}/logs/{stage}_split_{{split}}.log"


def split_benchmark(stage):
    return RESULTS + f"/{{variant}}/benchmarks/{stage}_split_{{split}}.tsv"


rule write_split_description:
    input:
        description=f"{DATASET_DIR}/dataset.json",
        code=module_files("splits"),
    output:
        description=SPLIT_DESCRIPTION,
        manifest=RESULTS + "/generalisation/{split}/manifest.json",
    log:
        RESULTS + "/logs/write_split_description_{split}.log",
    benchmark:
        RESULTS + "/benchmarks/write_split_description_{split}.tsv"
    resources:
        mem_mb=500,  # MB, at least twice the peak measured in benchmarks/
        runtime=5,  # minutes
    params:
        split=split_json,
    shell:
        "python -m mixedplatoon.splits write --dataset "
        + DATASET_DIR
        + " --split {params.split:q}"
        " --out {output.description} 2>&1 | tee {log}"


# One job per variant and split identifies its ARX and trains its GP models in one process
# (`python -m mixedplatoon.gp --identify-params ...`): a split's work is seconds, and two
# processes would each pay the start-up of Python and its libraries. Each stage still writes its
# own folder and manifest, as the main run's stages do.
rule fit_split_models:
    input:
        unpack(gp_extra_inputs),
        description=SPLIT_DESCRIPTION,
        data=dataset_files(),
        code=module_files("gp"),
    output:
        tf=SPLIT_DIR + "/identify/tf.json",
        arx=SPLIT_DIR + "/identify/arx.json",
        rmse=SPLIT_DIR + "/identify/arx_rmse.csv",
        identify_manifest=SPLIT_DIR + "/identify/manifest.json",
        figures=expand(
            SPLIT_DIR + "/figures/{name}.{ext}",
            ext=("png", "pdf"),
            name=("identify_profiles", "identify_arx_test_logs"),
            allow_missing=True,
        ),
        exact=SPLIT_DIR + "/gp/exact.npz",
        sparse=SPLIT_DIR + "/gp/sparse.npz",
        residuals=SPLIT_DIR + "/gp/residuals.npz",
        training=SPLIT_DIR + "/gp/training.json",
        gp_manifest=SPLIT_DIR + "/gp/manifest.json",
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
    shell:
        "python -m mixedplatoon.gp --dataset " + DATASET_DIR + " --description {input.description}"
        " --identify-params {params.identify:q} --fig-dir " + SPLIT_DIR_SHELL + "/figures"
        " --arx {output.arx} --params {params.gp:q} {params.gp_inputs}"
        " --out-dir " + SPLIT_DIR_SHELL + "/gp 2>&1 | tee {log}"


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
        arx=SPLIT_DIR + "/identify/arx.json",
        arx_rmse=SPLIT_DIR + "/identify/arx_rmse.csv",
        gp_exact=SPLIT_DIR + "/gp/exact.npz",
        gp_sparse=SPLIT_DIR + "/gp/sparse.npz",
        car_following=SPLIT_DIR + "/identify/car_following.json",
        idm_gp=SPLIT_DIR + "/gp/idm_exact.npz",
        code=module_files("evaluate"),
    output:
        rmse=SPLIT_DIR + "/tables/rmse.csv",
        timing=SPLIT_DIR + "/tables/gp_timing.csv",
        spacing=SPLIT_DIR + "/tables/spacing_rmse.csv",
        manifest=SPLIT_DIR + "/evaluate/manifest.json",
        figures=expand(
            SPLIT_DIR + "/figures/evaluate/{name}.{ext}",
            ext=("png", "pdf"),
            name=("gp_sparse_vs_exact", "car_following_test_logs"),
            allow_missing=True,
        ),
    log:
        split_log("evaluate"),
    benchmark:
        split_benchmark("evaluate")
    resources:
        mem_mb=1000,  # MB, at least twice the peak measured in benchmarks/
        runtime=15,  # minutes
    params:
        json=split_params_json("evaluate"),
    shell:
        "rm -rf " + SPLIT_DIR_SHELL + "/figures/evaluate && "
        "python -m mixedplatoon.evaluate --dataset "
        + DATASET_DIR
        + " --description {input.description} --arx {input.arx} --arx-rmse {input.arx_rmse}"
        " --gp-exact {input.gp_exact} --gp-sparse {input.gp_sparse} --params {params.json:q}"
        " --car-following {input.car_following} --idm-gp {input.idm_gp}"
        " --tables-dir " + SPLIT_DIR_SHELL + "/tables"
        " --fig-dir " + SPLIT_DIR_SHELL + "/figures/evaluate"
        " --manifest-dir " + SPLIT_DIR_SHELL + "/evaluate 2>&1 | tee {log}"


rule tabulate_generalisation:
    input:
        paper=RESULTS + "/{variant}/tables/rmse.csv",
        splits=expand(SPLIT_DIR + "/tables/rmse.csv", split=SPLIT_NAMES, allow_missing=True),
        code=module_files("generalisation"),
    output:
        table=table_output(RESULTS + "/{variant}/tables/generalisation.csv", "5. Generalisation"),
        manifest=RESULTS + "/{variant}/generalisation/manifest.json",
        findings=RESULTS + "/{variant}/generalisation/findings.json",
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
    shell:
        "python -m mixedplatoon.generalisation --splits {params.splits:q}"
        " --dataset " + DATASET["name"] + " --paper-rmse {input.paper}"
        " --paper-profiles-from {params.profiles_from}"
        " --split-dir " + RESULTS + "/{wildcards.variant}/generalisation"
        " --out {output.table} --fig-dir " + RESULTS + "/{wildcards.variant}/figures"
        " 2>&1 | tee {log}"


FINAL_TARGETS += expand(rules.tabulate_generalisation.output, variant=VARIANTS)
