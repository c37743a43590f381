# Report: artifact checks against the contract and the bands of workflow/expected.yaml, then
# results/summary.md beside the paper's numbers. Included last: it reads every other stage's
# final targets. The checks never stop the run (the summary opens with their verdict, and the
# run ends with it: onsuccess below); the gate is `python -m mixedplatoon.checks --strict`.
# The HTML report: snakemake --report results/report.html

STAGE_TARGETS = list(FINAL_TARGETS)


def checked_config_json(wildcards):
    """The configuration the checks and the summary read; where G1.mat and the published runs
    came from is left out (their checksums are pinned), so passing raw_mat or published_dir
    or not reruns nothing."""
    return json.dumps(
        {k: v for k, v in config.items() if k not in ("raw_mat", "published_dir", "presets")},
        sort_keys=True,
    )


rule check_artifacts:
    input:
        targets=STAGE_TARGETS,
        expected="workflow/expected.yaml",
        code=module_files("checks"),
    output:
        RES.checks_json,
    log:
        RES.log("check_artifacts"),
    benchmark:
        RES.benchmark("check_artifacts")
    resources:
        mem_mb=1000,  # MB, at least twice the peak measured in benchmarks/
        runtime=10,  # minutes
    params:
        config=checked_config_json,
        results=folder_of(0),
    shell:
        "python -m mixedplatoon.report.checks --results {params.results} --config-json {params.config:q}"
        " --expected {input.expected} --out {output} 2>&1 | tee {log}"


rule write_summary:
    input:
        targets=STAGE_TARGETS,
        checks=RES.checks_json,
        expected="workflow/expected.yaml",
        code=module_files("summary"),
    output:
        report(
            RES.summary_md,
            caption="../report/summary.rst",
            category="Summary",
        ),
    log:
        RES.log("write_summary"),
    benchmark:
        RES.benchmark("write_summary")
    resources:
        mem_mb=1000,  # MB, at least twice the peak measured in benchmarks/
        runtime=10,  # minutes
    params:
        config=checked_config_json,
        results=folder_of(0),
    shell:
        "python -m mixedplatoon.report.summary --results {params.results} --config-json {params.config:q}"
        " --expected {input.expected} --checks {input.checks} --out {output} 2>&1 | tee {log}"


SUMMARY_TARGETS = [RES.checks_json, RES.summary_md]


# What the DAG builds, for `python -m mixedplatoon.core.provenance verify`: a deleted result that no
# remaining manifest mentions (a whole Monte Carlo batch folder, say) is then still found.
rule list_expected_outputs:
    output:
        RES.outputs_json,
    log:
        RES.log("list_expected_outputs"),
    resources:
        mem_mb=200,  # MB
        runtime=1,  # minutes
    params:
        outputs=lambda wildcards: sorted(map(str, STAGE_TARGETS + SUMMARY_TARGETS)),
    run:
        from mixedplatoon.core.provenance import write_expected_outputs

        write_expected_outputs(output[0], params.outputs + [output[0]])
        Path(log[0]).write_text(f"{len(params.outputs) + 1} expected outputs\n")


FINAL_TARGETS += SUMMARY_TARGETS + [RES.outputs_json]


def print_checks_verdict(path):
    """The checks' verdict as the run's last lines: every missed and warned band with its
    value (results/summary.md opens with the same). The gate is a separate command."""
    try:
        checks = json.loads(Path(path).read_text())
    except (OSError, ValueError):
        print(
            f"\nArtifact checks: {path} is missing or unreadable; run "
            "python -m mixedplatoon.checks --strict"
        )
        return
    bands = checks["bands"]
    missed = [b for b in bands if b["status"] == "MISS"]
    warned = [b for b in bands if b["status"] == "warn"]
    print(
        f"\nArtifact checks ({path}): {'passed' if checks['passed'] else 'FAILED'}: "
        f"{len(bands)} bands, {len(missed)} missed, {len(warned)} warnings, "
        f"{len(checks['contract_problems'])} contract problems"
    )
    for b in missed + warned:
        print(
            f"  {'MISSED' if b in missed else 'warning'} [{b['variant']}] {b['name']}: "
            f"{b['metric']} = {b['value']}, band {b['band']}"
        )
    for problem in checks["contract_problems"]:
        print(f"  contract: {problem}")
    print(
        f"Summary: {Path(path).parent}/summary.md; the gate: python -m mixedplatoon.report.checks "
        "--strict"
    )


onsuccess:
    print_checks_verdict(RES.checks_json)
