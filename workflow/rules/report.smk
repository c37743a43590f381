# Report: artifact checks against the contract and the bands of workflow/expected.yaml, then
# results/summary.md beside the paper's numbers. Included last: it reads every other stage's
# final targets. The HTML report: snakemake --report results/report.html

STAGE_TARGETS = list(FINAL_TARGETS)


def checked_config_json(wildcards):
    """The configuration the checks and the summary read; where G1.mat came from is left out
    (its checksum is pinned), so passing raw_mat or not reruns nothing."""
    return json.dumps({k: v for k, v in config.items() if k != "raw_mat"}, sort_keys=True)


rule check_artifacts:
    output:
        "results/checks.json",
    input:
        targets=STAGE_TARGETS,
        expected="workflow/expected.yaml",
        code=module_files("checks"),
    params:
        config=checked_config_json,
    log:
        "results/logs/check_artifacts.log",
    benchmark:
        "results/benchmarks/check_artifacts.tsv"
    shell:
        "python -m mixedplatoon.checks --results results --config-json {params.config:q}"
        " --expected {input.expected} --out {output} 2>&1 | tee {log}"


rule write_summary:
    output:
        report(
            "results/summary.md",
            caption="../report/summary.rst",
            category="Summary",
        ),
    input:
        targets=STAGE_TARGETS,
        checks="results/checks.json",
        expected="workflow/expected.yaml",
        code=module_files("report"),
    params:
        config=checked_config_json,
    log:
        "results/logs/write_summary.log",
    benchmark:
        "results/benchmarks/write_summary.tsv"
    shell:
        "python -m mixedplatoon.report --results results --config-json {params.config:q}"
        " --expected {input.expected} --checks {input.checks} --out {output} 2>&1 | tee {log}"


FINAL_TARGETS += ["results/checks.json", "results/summary.md"]
