# GP correction (eq. 3b-7): residual data (eq. 4) from the training logs, the exact GP and the
# sparse (inducing-point) GP, exported as closed-form predictors and checked against GPyTorch.


rule train_gp_models:
    output:
        exact="results/{variant}/gp/exact.npz",
        sparse="results/{variant}/gp/sparse.npz",
        residuals="results/{variant}/gp/residuals.npz",
        training=table_output("results/{variant}/gp/training.json", "2. GP models"),
        manifest="results/{variant}/gp/manifest.json",
    input:
        data=dataset_files(),
        arx="results/{variant}/identify/arx.json",
        code=module_files("gp"),
    params:
        json=stage_params_json("gp"),
    log:
        rule_log("gp"),
    benchmark:
        rule_benchmark("gp")
    shell:
        "python -m mixedplatoon.gp --dataset " + DATASET_DIR + " --arx {input.arx}"
        " --params {params.json:q} --out-dir results/{wildcards.variant}/gp 2>&1 | tee {log}"


FINAL_TARGETS += expand(rules.train_gp_models.output, variant=VARIANTS)
