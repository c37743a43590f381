"""Artifact checks: every artifact against the contract, every metric against its band.

This module holds the contract checks (every variant's artifacts: paths, columns, types,
ranges) and the command that runs them with the bands (:mod:`mixedplatoon.report.bands`).

Command line (Snakemake rule ``check_artifacts``)::

    python -m mixedplatoon.report.checks --results results --config workflow/config.yaml \
        --expected workflow/expected.yaml --out results/checks.json

The contract is DESIGN.md section 3 (paths, columns, types, ranges); the bands are in
``workflow/expected.yaml``. A miss prints the metric, the value and the band. In the pipeline
the command always exits 0: a missed band never withholds the summary, which opens with the
verdict. The gate is ``python -m mixedplatoon.checks --strict`` (run from the project root,
on the artifacts present): it exits 1 when any contract problem or any band of severity ``fail``
is missed.
"""

from __future__ import annotations

import dataclasses
import itertools
import json
import math
import zipfile
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import yaml

from mixedplatoon.core.cli import stage_parser
from mixedplatoon.core.config import load_config, stage_params
from mixedplatoon.core.contract import (
    CONTROLLERS,
    PLANT_CALIBRATION_KEYS,
    PUBLISHED_COMPARISON_COLUMNS,
    PUBLISHED_CONTROLLERS,
    RMSE_MODELS,
    SCALING_COLUMNS,
    TRACE_TEXT_COLUMNS,
    RowStatus,
    closed_loop_columns,
    scaling_case_covers,
    trace_columns,
)
from mixedplatoon.core.layout import VariantLayout
from mixedplatoon.core.provenance import write_json_atomic
from mixedplatoon.report.bands import BandResult, band_status, check_bands, format_outcome
from mixedplatoon.report.checks_baselines import check_car_following, check_sumo
from mixedplatoon.report.checks_io import (
    read_record,
    read_table,
    require_columns,
    require_finite,
    require_rows,
)

TF_KEYS = ("K", "Tz", "Tw", "gamma", "Td")


def check_identify(run: VariantLayout, test_logs: list[str], problems: list[str]) -> None:
    tf = read_record(run.tf_json, problems)
    if tf is not None:
        for key in (*TF_KEYS, "fit_rmse", "reference_fit_rmse"):
            if not isinstance(tf.get(key), (int, float)) or not math.isfinite(tf[key]):
                problems.append(f"{run.tf_json}: key {key!r} must be a finite number,"
                                f" got {tf.get(key)!r}")
        if tf.get("source") not in ("fitted", "reference"):
            problems.append(f"{run.tf_json}: key 'source' must be 'fitted' or "
                            f"'reference', got {tf.get('source')!r}")
    arx = read_record(run.arx_json, problems)
    if arx is not None:
        if not isinstance(arx.get("dt"), (int, float)) or not arx["dt"] > 0:
            problems.append(f"{run.arx_json}: key 'dt' must be a positive number")
        for key in ("c", "b"):
            values = arx.get(key)
            if not (isinstance(values, list) and len(values) == 4
                    and all(isinstance(x, (int, float)) and math.isfinite(x) for x in values)):
                problems.append(f"{run.arx_json}: key {key!r} must be 4 finite numbers,"
                                f" got {values!r}")
    path = run.arx_rmse_csv
    frame = read_table(path, problems)
    if frame is not None and require_columns(path, frame, ("dataset", "rmse"), problems):
        require_finite(path, frame, ("rmse",), problems, minimum=0.0)
        expected = set(test_logs) | {"mean"}
        if set(frame["dataset"]) != expected:
            problems.append(f"{path}: datasets {sorted(frame['dataset'])}, expected "
                            f"{sorted(expected)}")


def check_gp(run: VariantLayout, test_logs: list[str], horizon: int | None,
             problems: list[str]) -> None:
    from mixedplatoon.models.gp_predict import GPPredictor

    for name, kind in (("exact", "exact"), ("sparse", "sparse"), ("idm_exact", "exact")):
        path = run.gp_npz(name)
        if not path.is_file():
            problems.append(f"{path}: missing")
            continue
        try:
            predictor = GPPredictor.from_npz(path)
        except (ValueError, KeyError, OSError, zipfile.BadZipFile) as err:
            problems.append(f"{path}: not a valid exported predictor ({err})")
            continue
        if predictor.kind != kind:
            problems.append(f"{path}: kind {predictor.kind!r}, expected {kind!r}")
    path = run.rmse_csv
    frame = read_table(path, problems)
    if frame is not None and require_columns(path, frame, ("model", "dataset", "rmse"), problems):
        require_finite(path, frame, ("rmse",), problems, minimum=0.0)
        expected = set(itertools.product(RMSE_MODELS, [*test_logs, "mean"]))
        found = set(zip(frame["model"], frame["dataset"]))
        if found != expected:
            problems.append(f"{path}: (model, dataset) rows {sorted(found)}, expected "
                            f"{sorted(expected)}")
    path = run.gp_timing_csv
    frame = read_table(path, problems)
    columns = ("model", "points", "seconds_per_call")
    if frame is not None and require_columns(path, frame, columns, problems):
        require_finite(path, frame, ("points", "seconds_per_call"), problems, minimum=0.0)
        points = {1, horizon + 1} if horizon else {1}
        for kind in ("exact", "sparse"):
            have = set(frame.loc[frame["model"] == kind, "points"].astype(int))
            if not points <= have:
                problems.append(f"{path}: model {kind!r} has points {sorted(have)}, "
                                f"expected {sorted(points)}")


def check_closed_loop(run: VariantLayout, scenarios: Mapping[str, Mapping],
                      problems: list[str]) -> None:
    for name, scenario in scenarios.items():
        n_av = int(scenario["n_av"])
        for controller in CONTROLLERS:
            path = run.closed_loop_trace(name, controller)
            frame = read_table(path, problems)
            columns = trace_columns(n_av)
            if frame is None or not require_columns(path, frame, columns, problems):
                continue
            require_finite(path, frame, [c for c in columns if c not in TRACE_TEXT_COLUMNS],
                            problems)
            require_finite(path, frame, ("step_s", "tightening"), problems, minimum=0.0)
            gap = frame[f"p_av{n_av}"] - frame["p_hv"] - frame["gap_hv"]
            if len(frame) and np.nanmax(np.abs(gap.to_numpy(dtype=float))) > 1e-6:
                problems.append(f"{path}: gap_hv differs from p_av{n_av} - p_hv")
            if "duration_s" in scenario and len(frame) < 2:
                problems.append(f"{path}: {len(frame)} row(s); expected one per step")
    path = run.closed_loop_csv
    frame = read_table(path, problems)
    max_av = max(int(s["n_av"]) for s in scenarios.values())
    if frame is None or not require_columns(path, frame, closed_loop_columns(max_av), problems):
        return
    expected = set(itertools.product(scenarios, CONTROLLERS))
    found = set(zip(frame["scenario"], frame["controller"]))
    if found != expected:
        problems.append(f"{path}: (scenario, controller) rows {sorted(found)}, expected "
                        f"{sorted(expected)}")
    require_finite(path, frame, ("final_p_hv", "min_gap_hv", "mean_step_s", "control_cost",
                                  "failed_steps"), problems)


def check_scaling(run: VariantLayout, scaling: Mapping[str, Any], problems: list[str]) -> None:
    """``tables/scaling.csv``: the columns; exactly one row per configured (n_av, N, case)
    (:func:`~mixedplatoon.core.contract.scaling_case_covers`), each
    ``ran`` with finite step times (an ``error`` row, a solver that refused the problem, is a
    problem too: no configured cell goes untimed); the manifest with its speed index."""
    path = run.scaling_csv
    frame = read_table(path, problems)
    if frame is None or not require_columns(path, frame, SCALING_COLUMNS, problems):
        return
    expected = {(int(m), int(n), c["formulation"], c["solver"]) for m in scaling["n_av"]
                for n in scaling["horizons"] for c in scaling["cases"]
                if scaling_case_covers(c, m, n)}
    found = list(zip(frame["n_av"].astype(int), frame["horizon"].astype(int),
                     frame["formulation"], frame["solver"]))
    require_rows(path, expected, found, "(n_av, horizon, formulation, solver)", problems)
    for row in frame[frame["status"] != RowStatus.RAN].itertuples():
        problems.append(f"{path}: n_av {row.n_av} N {row.horizon} {row.formulation}/"
                        f"{row.solver}: status {row.status!r} ({row.error}); expected 'ran'")
    require_finite(path, frame[frame["status"] == RowStatus.RAN],
                    ("median_step_s", "max_step_s", "median_step_kernels", "build_s", "steps",
                     "failed_steps"), problems, minimum=0.0)
    manifest = read_record(run.manifest("scaling"), problems)
    for key in ("params", "speed_index"):
        if manifest is not None and key not in manifest:
            problems.append(f"{run.manifest('scaling')}: missing key {key!r}")


def check_figures(run: VariantLayout, problems: list[str]) -> None:
    pngs = sorted((run.figures_dir).glob("*.png"))
    if not pngs:
        problems.append(f"{run.figures_dir}: no figures")
    for png in pngs:
        if not png.with_suffix(".pdf").is_file():
            problems.append(f"{png}: no PDF beside it")
        elif png.stat().st_size == 0:
            problems.append(f"{png}: empty file")


#: Folders (under a variant's results) that hold one rule's manifest each; every closed-loop
#: scenario's job writes its own too, ``closed_loop/<scenario>/manifest.json``.
MANIFEST_STAGES = ("identify", "gp", "evaluate", "closed_loop", "solver_benchmark", "sensitivity")


def check_manifests(run: VariantLayout, scenarios, problems: list[str]) -> None:
    for stage in [*MANIFEST_STAGES, *(f"closed_loop/{name}" for name in scenarios)]:
        path = run.manifest(stage)
        manifest = read_record(path, problems)
        if manifest is not None:
            for key in ("inputs", "outputs", "params", "versions", "git_commit"):
                if key not in manifest:
                    problems.append(f"{path}: missing key {key!r}")


def check_generalisation(run: VariantLayout, config: Mapping[str, Any],
                         problems: list[str]) -> None:
    """``tables/generalisation.csv`` (DESIGN.md section 5): one finite RMSE per split of the run,
    model and test log (and ``mean``); the paper split's rows equal the main run's
    ``tables/rmse.csv``; every split job's and the collection's manifest; the findings."""
    from mixedplatoon.data.splits import PAPER, SplitError, configured_splits
    from mixedplatoon.studies.generalisation import GENERALISATION_COLUMNS

    try:
        splits = configured_splits(config)
    except SplitError as err:
        problems.append(str(err))
        return
    path = run.generalisation_csv
    frame = read_table(path, problems)
    if frame is None or not require_columns(path, frame, GENERALISATION_COLUMNS, problems):
        return
    frame = frame.astype({"split": str, "dataset": str})
    require_finite(path, frame, ("rmse",), problems, minimum=0.0)
    expected = {(s.name, m, d) for s in splits for m in RMSE_MODELS for d in [*s.test, "mean"]}
    found = list(zip(frame["split"], frame["model"], frame["dataset"]))
    require_rows(path, expected, found, "(split, model, dataset)", problems)
    for split in splits:
        held = set(frame.loc[frame["split"] == split.name, "held_out"].astype(str))
        if held and held != {split.held_out}:
            problems.append(f"{path}: split {split.name!r}: held_out {sorted(held)}, expected "
                            f"{split.held_out!r}")
    main = run.rmse_csv
    if main.is_file():
        ours = frame[frame["split"] == PAPER].set_index(["model", "dataset"])["rmse"]
        theirs = pd.read_csv(main, dtype={"dataset": str}).set_index(["model", "dataset"])["rmse"]
        common = ours.index.intersection(theirs.index)
        if len(common) and np.nanmax(np.abs(ours[common] - theirs[common])) > 1e-6:
            problems.append(f"{path}: the {PAPER!r} split's rows differ from {main}")
    stages = [f"generalisation/{s.name}/{stage}" for s in splits if s.name != PAPER
              for stage in ("identify", "gp", "evaluate")]
    for stage in ["generalisation", *stages]:
        manifest = read_record(run.manifest(stage), problems)
        if manifest is not None and "outputs" not in manifest:
            problems.append(f"{run.manifest(stage)}: missing key 'outputs'")
    if not run.generalisation_findings_json.is_file():
        problems.append(f"{run.generalisation_findings_json}: missing")


def check_published(run: VariantLayout, problems: list[str]) -> None:
    """The published stage's artifacts: the plant calibration, the comparison table and its
    figures and manifests."""
    path = run.plant_calibration_json
    record = read_record(path, problems)
    if record is not None:
        missing = [k for k in PLANT_CALIBRATION_KEYS if k not in record]
        if missing:
            problems.append(f"{path}: missing key(s) {missing}")
    path = run.published_comparison_csv
    frame = read_table(path, problems)
    columns = PUBLISHED_COMPARISON_COLUMNS
    if frame is not None and require_columns(path, frame, columns, problems):
        if sorted(frame["controller"]) != sorted(PUBLISHED_CONTROLLERS):
            problems.append(f"{path}: controllers {list(frame['controller'])}, expected "
                            f"{list(PUBLISHED_CONTROLLERS)}")
        require_finite(path, frame, [c for c in columns if c not in ("controller",
                                                                      "first_parting_t_s")],
                        problems)
    for controller in PUBLISHED_CONTROLLERS:
        png = run.figure(f"published_vs_pipeline_{controller}")
        if not png.is_file() or png.stat().st_size == 0:
            problems.append(f"{png}: missing or empty")
    for stage in ("published", "published_comparison"):
        if not run.manifest(stage).is_file():
            problems.append(f"{run.manifest(stage)}: missing")


def check_safety(run: VariantLayout, config: Mapping[str, Any], problems: list[str]) -> None:
    """The Monte Carlo's artifacts (DESIGN.md section 5): ``tables/safety.csv`` with one row per
    configured cell and its configured runs, rates and Clopper-Pearson intervals in [0, 1]
    around them; every cell's run file with those seeds; the figures, throughput, findings
    and manifest."""
    from mixedplatoon.core.contract import (
        SAFETY_COLUMNS,
        SAFETY_FEASIBLE_COLUMNS,
        SAFETY_RUN_COLUMNS,
    )
    from mixedplatoon.studies.mc_cells import configured_cells

    cells = configured_cells(config)
    base_seed = int(config["monte_carlo"]["base_seed"])
    path = run.safety_csv
    frame = read_table(path, problems)
    if frame is not None and require_columns(path, frame, SAFETY_COLUMNS, problems):
        frame = frame.astype({"p_def": str})
        found = {(r.scenario, r.controller, r.human, r.p_def): r for r in frame.itertuples()}
        expected = {(c.scenario, c.controller, c.human, c.p_def): c for c in cells}
        for what, keys in (("missing", expected.keys() - found.keys()),
                           ("unexpected", found.keys() - expected.keys())):
            if keys:
                problems.append(f"{path}: {what} (scenario, controller, human, p_def) rows "
                                f"{sorted(keys)}")
        # the feasible-only rates are NaN in a cell where no run stayed feasible
        nan_ok = [c for c in SAFETY_FEASIBLE_COLUMNS if c.startswith("feasible_")
                  and c != "feasible_runs"]
        require_finite(path, frame, [c for c in SAFETY_COLUMNS if c not in
                                      ("scenario", "controller", "human", "p_def", "role",
                                       "min_min_gap_av", *nan_ok)], problems)
        for key in expected.keys() & found.keys():
            row = found[key]
            if int(row.runs) != expected[key].runs:
                problems.append(f"{path}: cell {key}: {row.runs} runs, the config asks for "
                                f"{expected[key].runs}")
            if not 0 <= int(row.feasible_runs) <= int(row.runs):
                problems.append(f"{path}: cell {key}: feasible_runs {row.feasible_runs} not in "
                                f"0 .. runs = {row.runs}")
            for rate, low, high in (("p_any_violation", "ci_low", "ci_high"),
                                    ("max_step_violation_rate", "max_step_ci_low",
                                     "max_step_ci_high"),
                                    ("p_infeasible", "infeasible_ci_low", "infeasible_ci_high"),
                                    ("feasible_p_any_violation", "feasible_ci_low",
                                     "feasible_ci_high"),
                                    ("feasible_max_step_violation_rate",
                                     "feasible_max_step_ci_low", "feasible_max_step_ci_high")):
                values = [getattr(row, c) for c in (low, rate, high)]
                if rate.startswith("feasible_") and int(row.feasible_runs) == 0:
                    continue          # no feasible run: NaN
                if not 0.0 <= values[0] <= values[1] <= values[2] <= 1.0:
                    problems.append(f"{path}: cell {key}: {low} <= {rate} <= {high} in [0, 1] "
                                    f"does not hold ({values})")
    for cell in cells:
        path = run.safety.cell_csv(cell.scenario, cell.name)
        runs = read_table(path, problems)
        if runs is None or not require_columns(path, runs, SAFETY_RUN_COLUMNS, problems):
            continue
        require_finite(path, runs, ("seed", "min_gap_hv", "violation_steps", "any_violation",
                                     "final_p_hv", "control_cost", "failed_steps",
                                     "hv_slack_steps", "infeasible", "overran"), problems)
        if runs["seed"].tolist() != list(range(base_seed, base_seed + cell.runs)):
            problems.append(f"{path}: seeds are not {base_seed} .. {base_seed + cell.runs - 1}")
    for scenario in config["monte_carlo"]["scenarios"]:
        for kind in ("min_gap", "calibration", "cost_tradeoff"):
            png = run.figure(f"safety_{kind}_{scenario}")
            if not png.is_file() or png.stat().st_size == 0:
                problems.append(f"{png}: missing or empty")
    for path in (run.safety.throughput_json, run.safety.findings_json, run.safety.manifest):
        if not path.is_file():
            problems.append(f"{path}: missing")


def variant_checks(run: VariantLayout, variant: str, config: Mapping[str, Any]) -> list[tuple]:
    """The contract checks of one variant, as (name, function, arguments) in report order."""
    test_logs = list(config["dataset"]["test"])
    scenarios = config.get("scenarios", {})
    control = ("control" in config["defaults"]
               and stage_params(config, variant, "control")) or {}
    horizon = int(control["horizon"]) if control else None
    checks = [("identify", check_identify, (run, test_logs)),
              ("gp", check_gp, (run, test_logs, horizon)),
              ("car_following", check_car_following, (run, test_logs))]
    if scenarios:
        checks.append(("closed_loop", check_closed_loop, (run, scenarios)))
    if "scaling" in control:
        checks.append(("scaling", check_scaling, (run, control["scaling"])))
    checks += [("figures", check_figures, (run,)),
               ("manifests", check_manifests, (run, scenarios))]
    if "splits" in config:  # the generalisation stage's config block (schema: required)
        checks.append(("generalisation", check_generalisation, (run, config)))
    if "published" in config["defaults"] and stage_params(config, variant,
                                                          "published")["enabled"]:
        checks.append(("published", check_published, (run,)))
    if "monte_carlo" in config:
        checks.append(("safety", check_safety, (run, config)))
    if "sumo" in config:
        checks.append(("sumo", check_sumo, (run,)))
    if "conformal" in control:
        from mixedplatoon.report.checks_prediction import check_prediction_coverage

        checks.append(("prediction_coverage", check_prediction_coverage,
                       (run, variant, config)))
    return checks


def check_contract(results: Path, config: Mapping[str, Any]) -> list[str]:
    """Every contract problem of every variant's artifacts, one line each.

    A check that fails on an artifact it cannot parse (a truncated file, a wrong type) is one
    problem naming the check and the error, and the other checks still run: the verdict is
    always complete.
    """
    problems: list[str] = []
    for variant in config["run_variants"]:
        run = VariantLayout(results / variant)
        for name, check, args in variant_checks(run, variant, config):
            try:
                check(*args, problems)
            except Exception as err:  # any unreadable artifact is a problem, never a crash
                problems.append(f"{run.root}: the {name} check could not read its artifacts "
                                f"({type(err).__name__}: {err})")
    return problems


def verdict_line(problems: list[str], outcomes: list[BandResult]) -> str:
    """The checks' verdict in one line (the last line the command prints)."""
    misses = sum(band_status(o) == "MISS" for o in outcomes)
    warnings = sum(band_status(o) == "warn" for o in outcomes)
    return (f"checks: {len(problems)} contract problem(s); {len(outcomes)} bands, "
            f"{misses} missed, {warnings} warning(s)")


def run(results: Path, config: Mapping[str, Any], expected_path: Path, out: Path | None,
        strict: bool = False) -> int:
    """Check the contract and every band, print one line each, write ``out``.

    Returns the exit code: with ``strict`` (the gate) 1 when any contract problem or any band of
    severity ``fail`` is missed, else 0; without it always 0, so the pipeline goes on to write
    the summary, which opens with this verdict.
    """
    expected = yaml.safe_load(expected_path.read_text())
    problems = check_contract(results, config)
    outcomes = check_bands(results, config, expected)
    for line in problems:
        print(f"CONTRACT  {line}")
    for o in outcomes:
        print(format_outcome(o))
    passed = not problems and not any(band_status(o) == "MISS" for o in outcomes)
    print(verdict_line(problems, outcomes))
    if out is not None:
        write_json_atomic(out, {
            "contract_problems": problems,
            "bands": [dataclasses.asdict(o) | {"status": band_status(o)} for o in outcomes],
            "passed": passed,
        })
    return 1 if strict and not passed else 0


def main(argv: list[str] | None = None) -> int:
    parser = stage_parser(__spec__.name, __doc__)
    parser.add_argument("--results", type=Path, default=Path("results"))
    parser.add_argument("--config", type=Path, default=Path("workflow/config.yaml"))
    parser.add_argument("--config-json", default=None,
                        help="the effective configuration as JSON (Snakemake passes its own); "
                             "overrides --config")
    parser.add_argument("--expected", type=Path, default=Path("workflow/expected.yaml"))
    parser.add_argument("--out", type=Path, default=None, help="write the outcome as JSON here")
    parser.add_argument("--strict", action="store_true",
                        help="the gate: exit 1 on any contract problem or missed band")
    args = parser.parse_args(argv)
    config = json.loads(args.config_json) if args.config_json else load_config(args.config)
    return run(args.results, config, args.expected, args.out, strict=args.strict)


if __name__ == "__main__":
    raise SystemExit(main())
