"""Artifact checks: every artifact against the contract, every metric against its band.

Command line (Snakemake rule ``check_artifacts``)::

    python -m mixedplatoon.checks --results results --config workflow/config.yaml \
        --expected workflow/expected.yaml --out results/checks.json

The contract is DESIGN.md section 3 (paths, columns, types, ranges); the bands are in
``workflow/expected.yaml``. A miss prints the metric, the value and the band; the command exits
non-zero when any contract problem or any band of severity ``fail`` is missed.
"""

from __future__ import annotations

import argparse
import dataclasses
import itertools
import json
import math
import re
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import yaml

from mixedplatoon.config import load_config, stage_params
from mixedplatoon.provenance import write_json_atomic

CONTROLLERS = ("nominal", "gpmpc")
RMSE_MODELS = ("arx", "gp_arx", "sparse_gp_arx")
TF_KEYS = ("K", "Tz", "Tw", "gamma", "Td")
METRIC = re.compile(r"^(?P<path>[^\[:]+)(\[(?P<filters>[^\]]*)\])?:(?P<field>.+)$")


class CheckError(ValueError):
    """A metric that cannot be read (missing file, key or row)."""


@dataclasses.dataclass(frozen=True)
class BandResult:
    name: str
    variant: str
    metric: str
    value: float | None
    band: str
    ok: bool
    severity: str


# --- contract ------------------------------------------------------------------------------

def _require_columns(path: Path, frame: pd.DataFrame, columns, problems: list[str]) -> bool:
    missing = [c for c in columns if c not in frame.columns]
    if missing:
        problems.append(f"{path}: missing column(s) {missing}; has {list(frame.columns)}")
        return False
    return True


def _require_finite(path: Path, frame: pd.DataFrame, columns, problems: list[str],
                    minimum: float | None = None) -> None:
    for column in columns:
        values = pd.to_numeric(frame[column], errors="coerce").to_numpy(dtype=float)
        bad = ~np.isfinite(values)
        if bad.any():
            row = int(np.flatnonzero(bad)[0]) + 1
            problems.append(f"{path}: row {row}, column {column!r}: {frame[column].iloc[row - 1]!r}"
                            " is not a finite number")
        elif minimum is not None and (values < minimum).any():
            row = int(np.flatnonzero(values < minimum)[0]) + 1
            problems.append(f"{path}: row {row}, column {column!r}: {values[row - 1]} "
                            f"below {minimum}")


def _read_csv(path: Path, problems: list[str]) -> pd.DataFrame | None:
    if not path.is_file():
        problems.append(f"{path}: missing")
        return None
    try:
        return pd.read_csv(path)
    except (pd.errors.ParserError, pd.errors.EmptyDataError) as err:
        problems.append(f"{path}: not a readable CSV ({err})")
        return None


def _read_json(path: Path, problems: list[str]) -> dict | None:
    if not path.is_file():
        problems.append(f"{path}: missing")
        return None
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as err:
        problems.append(f"{path}: not valid JSON ({err})")
        return None


def check_identify(vdir: Path, test_logs: list[str], problems: list[str]) -> None:
    tf = _read_json(vdir / "identify/tf.json", problems)
    if tf is not None:
        for key in (*TF_KEYS, "fit_rmse", "reference_fit_rmse"):
            if not isinstance(tf.get(key), (int, float)) or not math.isfinite(tf[key]):
                problems.append(f"{vdir}/identify/tf.json: key {key!r} must be a finite number,"
                                f" got {tf.get(key)!r}")
        if tf.get("source") not in ("fitted", "reference"):
            problems.append(f"{vdir}/identify/tf.json: key 'source' must be 'fitted' or "
                            f"'reference', got {tf.get('source')!r}")
    arx = _read_json(vdir / "identify/arx.json", problems)
    if arx is not None:
        if not isinstance(arx.get("dt"), (int, float)) or not arx["dt"] > 0:
            problems.append(f"{vdir}/identify/arx.json: key 'dt' must be a positive number")
        for key in ("c", "b"):
            values = arx.get(key)
            if not (isinstance(values, list) and len(values) == 4
                    and all(isinstance(x, (int, float)) and math.isfinite(x) for x in values)):
                problems.append(f"{vdir}/identify/arx.json: key {key!r} must be 4 finite numbers,"
                                f" got {values!r}")
    path = vdir / "identify/arx_rmse.csv"
    frame = _read_csv(path, problems)
    if frame is not None and _require_columns(path, frame, ("dataset", "rmse"), problems):
        _require_finite(path, frame, ("rmse",), problems, minimum=0.0)
        expected = set(test_logs) | {"mean"}
        if set(frame["dataset"]) != expected:
            problems.append(f"{path}: datasets {sorted(frame['dataset'])}, expected "
                            f"{sorted(expected)}")


def check_gp(vdir: Path, test_logs: list[str], horizon: int | None, problems: list[str]) -> None:
    from mixedplatoon.gp_predict import GPPredictor

    for kind in ("exact", "sparse"):
        path = vdir / f"gp/{kind}.npz"
        if not path.is_file():
            problems.append(f"{path}: missing")
            continue
        try:
            predictor = GPPredictor.from_npz(path)
        except (ValueError, KeyError, OSError) as err:
            problems.append(f"{path}: not a valid exported predictor ({err})")
            continue
        if predictor.kind != kind:
            problems.append(f"{path}: kind {predictor.kind!r}, expected {kind!r}")
    path = vdir / "tables/rmse.csv"
    frame = _read_csv(path, problems)
    if frame is not None and _require_columns(path, frame, ("model", "dataset", "rmse"), problems):
        _require_finite(path, frame, ("rmse",), problems, minimum=0.0)
        expected = set(itertools.product(RMSE_MODELS, [*test_logs, "mean"]))
        found = set(zip(frame["model"], frame["dataset"]))
        if found != expected:
            problems.append(f"{path}: (model, dataset) rows {sorted(found)}, expected "
                            f"{sorted(expected)}")
    path = vdir / "tables/gp_timing.csv"
    frame = _read_csv(path, problems)
    columns = ("model", "points", "seconds_per_call")
    if frame is not None and _require_columns(path, frame, columns, problems):
        _require_finite(path, frame, ("points", "seconds_per_call"), problems, minimum=0.0)
        points = {1, horizon + 1} if horizon else {1}
        for kind in ("exact", "sparse"):
            have = set(frame.loc[frame["model"] == kind, "points"].astype(int))
            if not points <= have:
                problems.append(f"{path}: model {kind!r} has points {sorted(have)}, "
                                f"expected {sorted(points)}")


def trace_columns(n_av: int) -> list[str]:
    """The closed-loop trace columns of DESIGN.md section 3 for ``n_av`` AVs."""
    vehicles = [f"{q}_av{i}" for i in range(1, n_av + 1) for q in ("p", "v", "a")]
    return ["t", "v_ref", *vehicles, "p_hv", "v_hv", "gap_hv", "tightening", "step_s", "status"]


def check_closed_loop(vdir: Path, scenarios: Mapping[str, Mapping], problems: list[str]) -> None:
    for name, scenario in scenarios.items():
        n_av = int(scenario["n_av"])
        for controller in CONTROLLERS:
            path = vdir / f"closed_loop/{name}/{controller}.csv"
            frame = _read_csv(path, problems)
            columns = trace_columns(n_av)
            if frame is None or not _require_columns(path, frame, columns, problems):
                continue
            _require_finite(path, frame, [c for c in columns if c != "status"], problems)
            _require_finite(path, frame, ("step_s", "tightening"), problems, minimum=0.0)
            gap = frame[f"p_av{n_av}"] - frame["p_hv"] - frame["gap_hv"]
            if len(frame) and np.nanmax(np.abs(gap.to_numpy(dtype=float))) > 1e-6:
                problems.append(f"{path}: gap_hv differs from p_av{n_av} - p_hv")
            if "duration_s" in scenario and len(frame) < 2:
                problems.append(f"{path}: {len(frame)} row(s); expected one per step")
    path = vdir / "tables/closed_loop.csv"
    frame = _read_csv(path, problems)
    base = ["scenario", "controller", "n_av", "final_p_hv", "min_gap_av", "min_gap_hv",
            "mean_step_s", "median_step_s", "max_step_s", "std_step_s", "control_cost",
            "failed_steps"]
    if frame is None or not _require_columns(path, frame, base, problems):
        return
    max_av = max(int(s["n_av"]) for s in scenarios.values())
    _require_columns(path, frame, [f"final_p_av{i}" for i in range(1, max_av + 1)], problems)
    expected = set(itertools.product(scenarios, CONTROLLERS))
    found = set(zip(frame["scenario"], frame["controller"]))
    if found != expected:
        problems.append(f"{path}: (scenario, controller) rows {sorted(found)}, expected "
                        f"{sorted(expected)}")
    _require_finite(path, frame, ("final_p_hv", "min_gap_hv", "mean_step_s", "control_cost",
                                  "failed_steps"), problems)


def check_figures(vdir: Path, problems: list[str]) -> None:
    pngs = sorted((vdir / "figures").glob("*.png"))
    if not pngs:
        problems.append(f"{vdir}/figures: no figures")
    for png in pngs:
        if not png.with_suffix(".pdf").is_file():
            problems.append(f"{png}: no PDF beside it")
        elif png.stat().st_size == 0:
            problems.append(f"{png}: empty file")


MANIFEST_STAGES = ("identify", "gp", "evaluate", "closed_loop")


def check_manifests(vdir: Path, problems: list[str]) -> None:
    for stage in MANIFEST_STAGES:
        path = vdir / stage / "manifest.json"
        manifest = _read_json(path, problems)
        if manifest is not None:
            for key in ("inputs", "outputs", "params", "versions", "git_commit"):
                if key not in manifest:
                    problems.append(f"{path}: missing key {key!r}")


def check_contract(results: Path, config: Mapping[str, Any]) -> list[str]:
    """Every contract problem of every variant's artifacts, one line each."""
    problems: list[str] = []
    test_logs = list(config["dataset"]["test"])
    scenarios = config.get("scenarios", {})
    for variant in config["run_variants"]:
        vdir = results / variant
        horizon = None
        if "control" in config["defaults"]:
            horizon = int(stage_params(config, variant, "control")["horizon"])
        check_identify(vdir, test_logs, problems)
        check_gp(vdir, test_logs, horizon, problems)
        if scenarios:
            check_closed_loop(vdir, scenarios, problems)
        check_figures(vdir, problems)
        check_manifests(vdir, problems)
    return problems


# --- bands ---------------------------------------------------------------------------------

def resolve_metric(vdir: Path, metric: str) -> list[float]:
    """The value(s) a metric names in one variant's results (one per matching CSV row)."""
    match = METRIC.match(metric)
    if not match:
        raise CheckError(f"metric {metric!r}: expected '<path>[col=value,...]:<field>'")
    path = vdir / match["path"]
    if not path.is_file():
        raise CheckError(f"{path}: missing")
    field = match["field"]
    if path.suffix == ".json":
        node: Any = json.loads(path.read_text())
        for part in field.split("."):
            try:
                node = node[int(part)] if isinstance(node, list) else node[part]
            except (KeyError, IndexError, ValueError):
                raise CheckError(f"{path}: no key {field!r}") from None
        return [float(node)]
    frame = pd.read_csv(path, dtype=str)
    for condition in filter(None, (match["filters"] or "").split(",")):
        column, _, value = condition.partition("=")
        if column not in frame.columns:
            raise CheckError(f"{path}: no column {column!r} (metric {metric!r})")
        frame = frame[frame[column] == value]
    if field not in frame.columns:
        raise CheckError(f"{path}: no column {field!r} (metric {metric!r})")
    if frame.empty:
        raise CheckError(f"{path}: no row matches {match['filters']!r}")
    return [float(x) if x not in (None, "") else math.nan for x in frame[field]]


def paper_value(paper: Mapping[str, Any], reference: str) -> float:
    """``@paper.a.b.0`` -> the number at that path of the ``paper`` section."""
    node: Any = paper
    for part in reference.removeprefix("@paper.").split("."):
        node = node[int(part)] if isinstance(node, list) else node[part]
    return float(node)


def expand_band(band: Mapping[str, Any], config: Mapping[str, Any]) -> list[dict[str, Any]]:
    """One band per combination of its ``for_each`` values, placeholders filled in."""
    lists = {}
    for key, values in band.get("for_each", {}).items():
        if values == "@test_logs":
            values = list(config["dataset"]["test"])
        elif values == "@scenarios":
            values = list(config.get("scenarios", {}))
        lists[key] = values
    expanded = []
    for combo in itertools.product(*lists.values()):
        fill = dict(zip(lists, (str(v) for v in combo)))
        expanded.append({key: value.format(**fill) if isinstance(value, str) else value
                         for key, value in band.items() if key != "for_each"})
    return expanded


def evaluate_band(band: Mapping[str, Any], vdir: Path, paper: Mapping[str, Any]):
    """(values, description of the band, ok) for one expanded band in one variant."""
    values = resolve_metric(vdir, band["metric"])
    factor = float(band.get("factor", 1.0))
    if "max" in band:
        limit, text = float(band["max"]), f"<= {band['max']}"
        ok = [v <= limit for v in values]
    elif "min" in band:
        limit, text = float(band["min"]), f">= {band['min']}"
        ok = [v >= limit for v in values]
    elif "eq" in band:
        limit, text = float(band["eq"]), f"== {band['eq']}"
        ok = [v == limit for v in values]
    elif "target" in band:
        target = band["target"]
        target = paper_value(paper, target) if str(target).startswith("@paper.") else float(target)
        if "rel_tol" in band:
            tol = float(band["rel_tol"]) * abs(target)
            text = f"{target} +- {100 * float(band['rel_tol']):g} %"
        else:
            tol = float(band["abs_tol"])
            text = f"{target} +- {tol:g}"
        ok = [abs(v - target) <= tol for v in values]
    elif "max_metric" in band or "min_metric" in band:
        other_metric = band.get("max_metric") or band.get("min_metric")
        (other,) = resolve_metric(vdir, other_metric)
        bound = factor * other
        sign = "<=" if "max_metric" in band else ">="
        text = f"{sign} {factor:g} x {other_metric} = {bound:.6g}"
        ok = [(v <= bound) if sign == "<=" else (v >= bound) for v in values]
    else:
        raise CheckError(f"band {band['name']!r}: no band kind (max, min, eq, target, "
                         "max_metric, min_metric)")
    ok = [bool(o) and not math.isnan(v) for o, v in zip(ok, values)]
    return values, text, all(ok)


def check_bands(results: Path, config: Mapping[str, Any], expected: Mapping[str, Any]):
    """Evaluate every band for every variant it names that runs; a list of BandResult."""
    outcomes = []
    for raw in expected["bands"]:
        for band in expand_band(raw, config):
            variants = band.get("variants", config["run_variants"])
            for variant in (v for v in variants if v in config["run_variants"]):
                severity = band.get("severity", "fail")
                try:
                    values, text, ok = evaluate_band(band, results / variant, expected["paper"])
                    value = values[0] if len(values) == 1 else max(values, key=abs)
                except CheckError as err:
                    value, text, ok = None, f"unreadable: {err}", False
                outcomes.append(BandResult(band["name"], variant, band["metric"], value, text,
                                           ok, severity))
    return outcomes


def run(results: Path, config: Mapping[str, Any], expected_path: Path, out: Path | None) -> int:
    expected = yaml.safe_load(expected_path.read_text())
    problems = check_contract(results, config)
    outcomes = check_bands(results, config, expected)
    for line in problems:
        print(f"CONTRACT  {line}")
    for o in outcomes:
        status = "ok  " if o.ok else ("MISS" if o.severity == "fail" else "warn")
        value = "n/a" if o.value is None else f"{o.value:.6g}"
        print(f"{status}  [{o.variant}] {o.name}: {o.metric} = {value}, band {o.band}")
    misses = [o for o in outcomes if not o.ok and o.severity == "fail"]
    warnings = [o for o in outcomes if not o.ok and o.severity != "fail"]
    print(f"checks: {len(problems)} contract problem(s); {len(outcomes)} bands, "
          f"{len(misses)} missed, {len(warnings)} warning(s)")
    if out is not None:
        write_json_atomic(out, {
            "contract_problems": problems,
            "bands": [dataclasses.asdict(o) for o in outcomes],
            "passed": not problems and not misses,
        })
    return 1 if problems or misses else 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m mixedplatoon.checks",
                                     description=__doc__.splitlines()[0])
    parser.add_argument("--results", type=Path, default=Path("results"))
    parser.add_argument("--config", type=Path, default=Path("workflow/config.yaml"))
    parser.add_argument("--config-json", default=None,
                        help="the effective configuration as JSON (Snakemake passes its own); "
                             "overrides --config")
    parser.add_argument("--expected", type=Path, default=Path("workflow/expected.yaml"))
    parser.add_argument("--out", type=Path, default=None, help="write the outcome as JSON here")
    args = parser.parse_args(argv)
    config = json.loads(args.config_json) if args.config_json else load_config(args.config)
    return run(args.results, config, args.expected, args.out)


if __name__ == "__main__":
    raise SystemExit(main())
