"""Stage ``report``: ``results/summary.md``, every table beside the paper's numbers.

Command line (Snakemake rule ``write_summary``)::

    python -m mixedplatoon.report.summary --results results --config-json '<json>' \
        --expected workflow/expected.yaml --checks results/checks.json --out results/summary.md

Everything in the summary is read from the artifacts on disk and the paper's numbers in
``workflow/expected.yaml``; nothing is typed in. The relative difference is
``(pipeline - paper) / paper``.

This module assembles the summary and runs the command line; the sections render, grouped by
the stages they read: :mod:`~mixedplatoon.report.report_models` (identify, GP),
:mod:`~mixedplatoon.report.report_control` (closed loop, sensitivity, solvers, scaling),
:mod:`~mixedplatoon.report.report_published` (the authors' runs),
:mod:`~mixedplatoon.report.report_findings` (generalisation, Monte Carlo safety),
:mod:`~mixedplatoon.report.report_sumo` (the SUMO cross-check),
:mod:`~mixedplatoon.report.report_variants` (where the variants differ) and
:mod:`~mixedplatoon.report.report_timing` (the jobs' cost); numbers and tables are written by
:mod:`~mixedplatoon.report.report_format`.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import yaml

from mixedplatoon.core.cli import stage_parser
from mixedplatoon.core.layout import MANIFEST, ResultsLayout, VariantLayout
from mixedplatoon.core.provenance import write_manifest, write_text_atomic
from mixedplatoon.report.report_control import (
    closed_loop_section,
    scaling_section,
    sensitivity_section,
    solver_benchmark_section,
)
from mixedplatoon.report.report_findings import generalisation_section, safety_section
from mixedplatoon.report.report_format import fmt
from mixedplatoon.report.report_models import car_following_section, gp_section, identify_section
from mixedplatoon.report.report_published import published_section
from mixedplatoon.report.report_sumo import sumo_section
from mixedplatoon.report.report_timing import timing_section
from mixedplatoon.report.report_variants import differences_section


def checks_section(checks: Mapping[str, Any] | None) -> str:
    """The checks' verdict: one line of counts, then every missed and warned band with its
    value and every contract problem. The gate on it is ``python -m mixedplatoon.report.checks
    --strict``."""
    if checks is None:
        return "_Artifact checks have not run._"
    bands = checks["bands"]
    missed = [b for b in bands if not b["ok"] and b["severity"] == "fail"]
    warned = [b for b in bands if not b["ok"] and b["severity"] != "fail"]
    verdict = "**passed**" if checks["passed"] else "**FAILED**"
    lines = [f"Verdict: {verdict}. {len(bands)} bands checked: "
             f"{len(bands) - len(missed) - len(warned)} met, {len(missed)} missed, "
             f"{len(warned)} warnings; {len(checks['contract_problems'])} contract problems "
             "(bands and tolerances: `workflow/expected.yaml`; the gate: "
             "`python -m mixedplatoon.checks --strict`).", ""]
    for b in missed + warned:
        value = "n/a" if b["value"] is None else fmt(b["value"])
        lines.append(f"- {'MISSED' if b in missed else 'warning'} [{b['variant']}] {b['name']}: "
                     f"`{b['metric']}` = {value}, band {b['band']}")
    lines += [f"- contract: {p}" for p in checks["contract_problems"]]
    return "\n".join(lines)


def rendered(section, *args) -> str:
    """``section(*args)``, or a note naming the error where its artifacts cannot be read: one
    broken artifact never withholds the rest of the summary."""
    try:
        return section(*args)
    except Exception as err:  # any unreadable artifact; the checks name it too
        return (f"_This section could not be rendered from the artifacts: "
                f"{type(err).__name__}: {err}_")


def variant_sections(run: VariantLayout, config: Mapping[str, Any], paper: Mapping[str, Any]
                     ) -> list[tuple[str, Any, tuple]]:
    """(heading, section function, arguments) of one variant's part of the summary."""
    test_logs = list(config["dataset"]["test"])
    return [
        ("### Human-driver model: transfer function and ARX", identify_section,
         (run, paper, test_logs)),
        ("### GP correction: RMSE and prediction time", gp_section, (run, paper)),
        ("### Car-following baselines: IDM and Gipps", car_following_section, (run,)),
        ("### Closed loop", closed_loop_section, (run, paper)),
        ("#### Sensitivity", sensitivity_section, (run, paper)),
        ("#### MPC solvers", solver_benchmark_section, (run,)),
        ("#### Controller scaling", scaling_section, (run,)),
        ("### The authors' published runs", published_section, (run,)),
        ("### Generalisation across drivers", generalisation_section, (run,)),
        ("### Monte Carlo safety", safety_section, (run, config)),
        ("### SUMO as the simulated human", sumo_section, (run,)),
    ]


def summary_markdown(results: Path, config: Mapping[str, Any], expected: Mapping[str, Any],
                     checks: Mapping[str, Any] | None) -> str:
    """The whole summary: the checks' verdict first, then each variant's sections, the
    variants' differences and the pipeline's timing."""
    paper = expected["paper"]
    parts = [
        "# Summary: the pipeline's results beside the paper's",
        "",
        "Generated by `python -m mixedplatoon.report.summary` (rule `write_summary`) from the "
        "artifacts under `results/`; do not edit. Relative difference = (pipeline - paper) / "
        "paper. The paper's timings are MATLAB on a laptop; ours are this machine's.",
        "",
        "## Artifact checks",
        "",
        checks_section(checks),
    ]
    for variant in config["run_variants"]:
        parts += ["", f"## Variant `{variant}`"]
        run = VariantLayout(results / variant)
        for heading, section, args in variant_sections(run, config, paper):
            parts += ["", heading, "", rendered(section, *args)]
    parts += ["", "## Where the variants differ", "",
              rendered(differences_section, results, config)]
    parts += ["", "## Pipeline timing", "",
              "Wall time and peak resident memory of each job (Snakemake `benchmark:`).", "",
              rendered(timing_section, results, list(config["run_variants"])), ""]
    return "\n".join(parts)


def main(argv: list[str] | None = None) -> int:
    parser = stage_parser(__spec__.name, __doc__)
    parser.add_argument("--results", type=Path, default=Path("results"))
    parser.add_argument("--config-json", required=True, help="the effective configuration")
    parser.add_argument("--expected", type=Path, default=Path("workflow/expected.yaml"))
    parser.add_argument("--checks", type=Path, default=None)
    parser.add_argument("--out", type=Path, default=None, help="default: in --results")
    args = parser.parse_args(argv)
    args.out = args.out or ResultsLayout(args.results).summary_md
    config = json.loads(args.config_json)
    expected = yaml.safe_load(args.expected.read_text())
    checks = json.loads(args.checks.read_text()) if args.checks and args.checks.is_file() else None
    write_text_atomic(args.out, summary_markdown(args.results, config, expected, checks))
    inputs = [args.expected] + ([args.checks] if args.checks else [])
    inputs += sorted(p for v in config["run_variants"]
                     for sub in ("identify", "gp", "tables", "safety", "generalisation")
                     for p in (args.results / v / sub).glob("*.[cj]s[vo]*")
                     if p.name != MANIFEST)
    write_manifest(args.out.parent / "report", "report", inputs, [args.out],
                   {"run_variants": config["run_variants"]})
    print(f"report: wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
