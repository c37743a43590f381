# Report: artifact checks against the contract and the bands of workflow/expected.yaml, then
# results/summary.md beside the paper's numbers. Included last: it reads every other stage's
# final targets. The HTML report: snakemake --report results/report.html

STAGE_TARGETS = list(FINAL_TARGETS)


def checked_config_json(wildcards):
    """The configuration the checks and the summary read; where G1.mat and the published runs
    came from is left out (their checksums are pinned), so passing raw_mat or published_dir
    or not reruns nothing."""
    return json.dumps({k: v for k, v in config.items() if k not in ("raw_mat", "published_dir")},
                      sort_keys=True)


rule check_artifacts:
    output:
        RESULTS + "/checks.json",
    input:
        targets=STAGE_TARGETS,
        expected="workflow/expected.yaml",
        code=module_files("checks"),
    params:
        config=checked_config_json,
    resources:
        mem_mb=1000,  # MB, at least twice the peak measured in benchmarks/
        runtime=10,  # minutes
    log:
        RESULTS + "/logs/check_artifacts.log",
    benchmark:
        RESULTS + "/benchmarks/check_artifacts.tsv"
    shell:
        "python -m mixedplatoon.checks --results " + RESULTS + " --config-json {params.config:q}"
        " --expected {input.expected} --out {output} 2>&1 | tee {log}"


rule write_summary:
    output:
        report(
            RESULTS + "/summary.md",
            caption="../report/summary.rst",
            category="Summary",
        ),
    input:
        targets=STAGE_TARGETS,
        checks=RESULTS + "/checks.json",
        expected="workflow/expected.yaml",
        code=module_files("report"),
    params:
        config=checked_config_json,
    resources:
        mem_mb=1000,  # MB, at least twice the peak measured in benchmarks/
        runtime=10,  # minutes
    log:
        RESULTS + "/logs/write_summary.log",
    benchmark:
        RESULTS + "/benchmarks/write_summary.tsv"
    shell:
        "python -m mixedplatoon.report --results " + RESULTS + " --config-json {params.config:q}"
        " --expected {input.expected} --checks {input.checks} --out {output} 2>&1 | tee {log}"


FINAL_TARGETS += [RESULTS + "/checks.json", RESULTS + "/summary.md"]
