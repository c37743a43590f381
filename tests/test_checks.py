"""Artifact checks and the summary: a complete results tree passes; a doctored copy fails with
the metric, the value and the band; a broken contract is named."""

from __future__ import annotations

import dataclasses
import json
import math
import shutil
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import yaml

from mixedplatoon.core.contract import CAR_FOLLOWING_KEYS, SPACING_RMSE_COLUMNS, SPACING_RMSE_MODELS
from mixedplatoon.core.layout import VariantLayout
from mixedplatoon.core.provenance import verify_manifests, write_manifest
from mixedplatoon.models.gp_predict import GPPredictor
from mixedplatoon.report import bands, checks, report_control
from mixedplatoon.report import summary as report

ROOT = Path(__file__).resolve().parents[1]
TEST_LOGS = ["1_RZ", "2_YN", "3_YN"]
SCENARIOS = {"brake": {"n_av": 2}, "solo": {"n_av": 1}}


def small_config() -> dict:
    return {
        "dataset": {"name": "g1", "source": "g1_mat", "train": ["1_YN"], "test": TEST_LOGS},
        "run_variants": ["v"],
        "defaults": {"control": {"horizon": 6}},
        "variants": {"v": {}},
        "scenarios": SCENARIOS,
    }


def small_expected() -> dict:
    return {
        "paper": {"rmse": {"arx": {"1_RZ": 2.0}}},
        "bands": [
            {"name": "gp beats arx on {log}", "for_each": {"log": "@test_logs"},
             "metric": "tables/rmse.csv[model=gp_arx,dataset={log}]:rmse",
             "max_metric": "tables/rmse.csv[model=arx,dataset={log}]:rmse"},
            {"name": "arx near the paper", "metric": "identify/arx_rmse.csv[dataset=1_RZ]:rmse",
             "target": "@paper.rmse.arx.1_RZ", "rel_tol": 0.05},
            {"name": "HV gap in {scenario}", "for_each": {"scenario": "@scenarios"},
             "metric": "tables/closed_loop.csv[scenario={scenario},controller=gpmpc]:min_gap_hv",
             "min": 19.95},
            {"name": "dt", "metric": "identify/arx.json:dt", "eq": 0.25},
            {"name": "fast", "max": 1e-9, "severity": "warn",
             "metric": "tables/gp_timing.csv[model=sparse,points=1]:seconds_per_call"},
        ],
    }


def write_car_following(vdir: Path) -> None:
    """The car-following stage's record and the evaluation's spacing table (issue 23)."""
    idm = {"v0_mps": 30.0, "time_headway_s": 1.0, "s0_m": 2.0, "a_max_mps2": 1.0,
           "b_comf_mps2": 1.5, "delta": 4.0}
    gipps = {"a_max_mps2": 2.0, "b_mps2": 3.0, "b_lead_mps2": 3.0, "v_desired_mps": 30.0,
             "s0_m": 2.0}
    record = {key: {} for key in CAR_FOLLOWING_KEYS} | {"pooled": {"idm": idm, "gipps": gipps}}
    (vdir / "identify/car_following.json").write_text(json.dumps(record))
    pd.DataFrame([(m, d, 10.0) for m in SPACING_RMSE_MODELS for d in TEST_LOGS + ["mean"]],
                 columns=list(SPACING_RMSE_COLUMNS)).to_csv(vdir / "tables/spacing_rmse.csv",
                                                            index=False)


def write_results(root: Path) -> Path:
    """A results tree for variant ``v`` that meets the contract and the small bands."""
    vdir = root / "v"
    for sub in ("identify", "gp", "tables", "figures"):
        (vdir / sub).mkdir(parents=True)
    (vdir / "identify/tf.json").write_text(json.dumps(
        {"K": 1.0, "Tz": 5.0, "Tw": 4.0, "gamma": 0.6, "Td": 0.5, "source": "fitted",
         "fit_rmse": 1.6, "reference_fit_rmse": 1.7}))
    (vdir / "identify/arx.json").write_text(json.dumps(
        {"dt": 0.25, "c": [-2.2, 1.5, -0.4, 0.05], "b": [-0.01, 0.04, 0.005, -0.03]}))
    pd.DataFrame({"dataset": TEST_LOGS + ["mean"], "rmse": [2.01, 1.5, 2.2, 1.9]}).to_csv(
        vdir / "identify/arx_rmse.csv", index=False)
    rng = np.random.default_rng(0)
    for kind in ("exact", "sparse"):
        m = 5
        GPPredictor(kind, rng.normal(size=(m, 2)), np.ones(2), 1.0, 0.1, rng.normal(size=m),
                    np.eye(m), np.zeros((0, m))).to_npz(vdir / f"gp/{kind}.npz")
    GPPredictor("exact", rng.normal(size=(5, 2)), np.ones(2), 1.0, 0.1, rng.normal(size=5),
                np.eye(5), np.zeros((0, 5))).to_npz(vdir / "gp/idm_exact.npz")
    rows = [(model, d, r) for model, base in (("arx", 2.0), ("gp_arx", 1.2), ("sparse_gp_arx", 1.4),
                                              ("idm", 1.8), ("gipps", 1.9), ("idm_gp", 1.1))
            for d, r in zip(TEST_LOGS + ["mean"], [base + 0.01 * i for i in range(4)])]
    write_car_following(vdir)
    pd.DataFrame(rows, columns=["model", "dataset", "rmse"]).to_csv(vdir / "tables/rmse.csv",
                                                                   index=False)
    pd.DataFrame({"model": ["exact", "exact", "sparse", "sparse"], "points": [1, 7, 1, 7],
                  "seconds_per_call": [1e-3, 2e-3, 1e-5, 2e-5], "path": "numpy"}).to_csv(
        vdir / "tables/gp_timing.csv", index=False)
    table = []
    for name, scenario in SCENARIOS.items():
        n_av = scenario["n_av"]
        for controller in checks.CONTROLLERS:
            steps = 4
            trace = {"t": 0.25 * np.arange(steps), "v_ref": np.full(steps, 20.0)}
            for i in range(1, n_av + 1):
                trace |= {f"p_av{i}": 100.0 - 25 * i + np.arange(steps), f"v_av{i}": np.ones(steps),
                          f"a_av{i}": np.zeros(steps)}
            trace |= {"p_hv": trace[f"p_av{n_av}"] - 22.0, "v_hv": np.ones(steps),
                      "gap_hv": np.full(steps, 22.0), "tightening": np.zeros(steps),
                      "step_s": np.full(steps, 1e-4), "status": ["ok"] * steps,
                      "slack_m": np.zeros(steps), "solver_status": [""] * steps}
            path = vdir / f"closed_loop/{name}/{controller}.csv"
            path.parent.mkdir(parents=True, exist_ok=True)
            pd.DataFrame(trace).to_csv(path, index=False)
            table.append({"scenario": name, "controller": controller, "n_av": n_av,
                          "final_p_av1": 100.0, "final_p_av2": 80.0 if n_av > 1 else None,
                          "final_p_hv": 50.0, "min_gap_av": 25.0 if n_av > 1 else None,
                          "min_gap_hv": 22.0, "mean_step_s": 1e-4, "median_step_s": 1e-4,
                          "max_step_s": 2e-4, "std_step_s": 1e-5, "control_cost": 5e4,
                          "failed_steps": 0, "slack_steps": 0, "max_slack_m": 0.0,
                          "max_tightening_m": 0.0, "steps": 4, "timing_repeats": 1,
                          "max_step_any_repeat_s": 2e-4, "retried_steps": 0})
    pd.DataFrame(table).to_csv(vdir / "tables/closed_loop.csv", index=False)
    for stem in ("a", "b"):
        (vdir / f"figures/{stem}.png").write_bytes(b"png")
        (vdir / f"figures/{stem}.pdf").write_bytes(b"pdf")
    for stage in [*checks.MANIFEST_STAGES, *(f"closed_loop/{name}" for name in SCENARIOS)]:
        write_manifest(vdir / stage, stage, [], [], {})
    return vdir


@pytest.fixture
def results(tmp_path) -> Path:
    write_results(tmp_path / "results")
    return tmp_path / "results"


def run_checks(results: Path, tmp_path: Path, expected: dict | None = None,
               strict: bool = True) -> tuple[int, dict]:
    """The checks' exit code (the gate's, ``--strict``, unless told) and checks.json."""
    expected_path = tmp_path / "expected.yaml"
    expected_path.write_text(yaml.safe_dump(expected or small_expected()))
    out = tmp_path / "checks.json"
    code = checks.run(results, small_config(), expected_path, out, strict=strict)
    return code, json.loads(out.read_text())


def not_met(bands) -> dict[str, str]:
    """{band name: status} of the bands (checks.json dicts or BandResults) that were not met."""
    rows = [b if isinstance(b, dict) else {**dataclasses.asdict(b), "status": bands.band_status(b)}
            for b in bands]
    return {b["name"]: b["status"] for b in rows if b["status"] != "ok"}


def test_complete_tree_passes(results, tmp_path, capsys):
    code, outcome = run_checks(results, tmp_path)
    assert outcome["contract_problems"] == []
    assert code == 0 and outcome["passed"]
    names = [b["name"] for b in outcome["bands"]]
    assert names == ["gp beats arx on 1_RZ", "gp beats arx on 2_YN", "gp beats arx on 3_YN",
                     "arx near the paper", "HV gap in brake", "HV gap in solo", "dt", "fast"]
    assert not_met(outcome["bands"]) == {"fast": "warn"}  # missed, reported, not fatal
    lines = capsys.readouterr().out.splitlines()
    (fast,) = [line for line in lines if "] fast:" in line]
    assert fast.startswith("warn  [v] fast: ") and fast.endswith("= 1e-05, band <= 1e-09")
    assert sum(line.startswith("ok    [v] ") for line in lines) == 7
    assert lines[-1] == "checks: 0 contract problem(s); 8 bands, 0 missed, 1 warning(s)"


def test_car_following_artifacts_are_contract_items(results, tmp_path):
    """The new rows of rmse.csv, the record's keys and the spacing table (issue 23)."""
    rmse = pd.read_csv(results / "v/tables/rmse.csv")
    rmse[rmse["model"] != "idm_gp"].to_csv(results / "v/tables/rmse.csv", index=False)
    record = json.loads((results / "v/identify/car_following.json").read_text())
    del record["spacing"]
    record["pooled"]["idm"]["s0_m"] = float("nan")
    (results / "v/identify/car_following.json").write_text(json.dumps(record))
    (results / "v/tables/spacing_rmse.csv").unlink()
    _, outcome = run_checks(results, tmp_path)
    problems = "\n".join(outcome["contract_problems"])
    assert "tables/rmse.csv: (model, dataset) rows" in problems and "idm_gp" in problems
    assert "car_following.json: missing key 'spacing'" in problems
    assert "car_following.json: pooled.idm: a value is not finite" in problems
    assert "spacing_rmse.csv" in problems


def test_a_miss_fails_only_the_strict_gate(results, tmp_path, capsys):
    """In the pipeline (not strict) a missed band is written and reported, and the command
    exits 0 so the summary is still written; the gate (``--strict``) exits 1 on the same."""
    set_cell(results, "tables/closed_loop.csv", {"scenario": "brake", "controller": "gpmpc"},
             "min_gap_hv", "19.0")
    code, outcome = run_checks(results, tmp_path, strict=False)
    assert code == 0 and not outcome["passed"]
    assert not_met(outcome["bands"])["HV gap in brake"] == "MISS"
    assert capsys.readouterr().out.splitlines()[-1].endswith("1 missed, 1 warning(s)")
    assert run_checks(results, tmp_path, strict=True)[0] == 1


def test_an_unreadable_artifact_is_a_problem_not_a_crash(results, tmp_path):
    """A truncated predictor (not a zip file) is one contract problem naming the file; every
    other check and band still runs."""
    (results / "v/gp/sparse.npz").write_bytes(b"PK\x03\x04 truncated")
    code, outcome = run_checks(results, tmp_path)
    assert code == 1
    (problem,) = outcome["contract_problems"]
    assert problem.startswith(f"{results}/v/gp/sparse.npz: not a valid exported predictor")
    assert len(outcome["bands"]) == 8 and not_met(outcome["bands"]) == {"fast": "warn"}


def test_doctored_value_misses_its_band(results, tmp_path, capsys):
    doctored = tmp_path / "doctored"
    shutil.copytree(results, doctored)
    path = doctored / "v/tables/closed_loop.csv"
    table = pd.read_csv(path)
    table.loc[(table.scenario == "brake") & (table.controller == "gpmpc"), "min_gap_hv"] = 19.0
    table.to_csv(path, index=False)
    code, outcome = run_checks(doctored, tmp_path)
    assert code == 1 and not outcome["passed"]
    out = capsys.readouterr().out
    assert "MISS  [v] HV gap in brake" in out
    assert "min_gap_hv = 19" in out and ">= 19.95" in out
    missed = [b["name"] for b in outcome["bands"] if not b["ok"]]
    assert "HV gap in brake" in missed and "HV gap in solo" not in missed


def test_paper_target_band(results, tmp_path):
    path = results / "v/identify/arx_rmse.csv"
    table = pd.read_csv(path)
    table.loc[table.dataset == "1_RZ", "rmse"] = 2.5  # 25 % off the paper's 2.0
    table.to_csv(path, index=False)
    code, outcome = run_checks(results, tmp_path)
    (band,) = [b for b in outcome["bands"] if b["name"] == "arx near the paper"]
    assert code == 1 and not band["ok"] and band["value"] == 2.5


def test_contract_problem_is_named(results, tmp_path):
    path = results / "v/closed_loop/brake/nominal.csv"
    pd.read_csv(path).drop(columns=["tightening"]).to_csv(path, index=False)
    (results / "v/gp/sparse.npz").unlink()
    (results / "v/evaluate/manifest.json").unlink()
    code, outcome = run_checks(results, tmp_path)
    problems = "\n".join(outcome["contract_problems"])
    assert code == 1
    assert "brake/nominal.csv: missing column(s) ['tightening']" in problems
    assert "gp/sparse.npz: missing" in problems
    assert "evaluate/manifest.json: missing" in problems


def test_unreadable_metric_is_a_miss(results, tmp_path):
    expected = small_expected()
    expected["bands"] = [{"name": "typo", "metric": "tables/rmse.csv[model=nope]:rmse", "max": 1}]
    code, outcome = run_checks(results, tmp_path, expected)
    assert code == 1 and "no row matches" in outcome["bands"][0]["band"]


# --- band evaluation, one band kind at a time ----------------------------------------------

def judge(band: dict, results: Path, paper: dict | None = None) -> bands.BandResult:
    """``band`` (already expanded) evaluated in variant ``v`` of ``results``."""
    (outcome,) = bands.judge_spec(band, ["v"], results, paper or {})
    return outcome


def set_cell(results: Path, table: str, where: dict, column: str, value) -> None:
    """Overwrite ``column`` of the rows of ``results/v/<table>`` that match ``where``."""
    path = results / "v" / table
    frame = pd.read_csv(path)
    rows = np.logical_and.reduce([frame[k] == v for k, v in where.items()])
    frame[column] = frame[column].astype(object)
    frame.loc[rows, column] = value
    frame.to_csv(path, index=False)


TIMING = "tables/gp_timing.csv[model={model},points=1]:seconds_per_call"


def test_min_metric_factor_scales_the_reference(results):
    """exact 1e-3 s vs sparse 1e-5 s: a ratio of 100 meets 18x and misses 200x."""
    band = {"name": "ratio", "metric": TIMING.format(model="exact"),
            "min_metric": TIMING.format(model="sparse")}
    met = judge(band | {"factor": 18}, results)
    missed = judge(band | {"factor": 200}, results)
    assert (met.name, bands.band_status(met)) == ("ratio", "ok")
    assert (missed.name, bands.band_status(missed), missed.severity) == ("ratio", "MISS", "fail")
    assert missed.value == 1e-3
    assert missed.band == f">= 200 x {TIMING.format(model='sparse')} = 0.002"


def test_max_metric_factor_scales_the_reference(results):
    """sparse 1.43 vs exact 1.23 m/s: within 1.2x of the exact GP's, not within 1.1x."""
    band = {"name": "sparse near exact", "severity": "warn",
            "metric": "tables/rmse.csv[model=sparse_gp_arx,dataset=mean]:rmse",
            "max_metric": "tables/rmse.csv[model=gp_arx,dataset=mean]:rmse"}
    assert bands.band_status(judge(band | {"factor": 1.2}, results)) == "ok"
    missed = judge(band | {"factor": 1.1}, results)
    assert (missed.name, bands.band_status(missed), missed.severity) == (
        "sparse near exact", "warn", "warn")
    assert missed.band.endswith("= 1.353")


def test_factor_outside_a_metric_band_is_an_invalid_band(results):
    """A factor on a plain max would be silently ignored: the band is rejected instead, as a
    fail even though the band says warn."""
    outcome = judge({"name": "scaled max", "metric": "identify/arx.json:dt", "max": 0.2,
                     "factor": 2, "severity": "warn"}, results)
    assert (outcome.name, bands.band_status(outcome), outcome.severity) == (
        "scaled max", "MISS", "fail")
    assert outcome.band == ("invalid band: band 'scaled max': factor applies only to "
                            "max_metric / min_metric, not to max")


def test_min_metric_compares_against_the_other_metric(results):
    """GP-MPC's smallest HV gap against the nominal MPC's (both 22 m in the fixture)."""
    band = {"name": "gpmpc gap above nominal",
            "metric": "tables/closed_loop.csv[scenario=brake,controller=gpmpc]:min_gap_hv",
            "min_metric": "tables/closed_loop.csv[scenario=brake,controller=nominal]:min_gap_hv"}
    assert bands.band_status(judge(band, results)) == "ok"  # equal meets ">="
    set_cell(results, "tables/closed_loop.csv", {"scenario": "brake", "controller": "gpmpc"},
             "min_gap_hv", 21.5)
    missed = judge(band, results)
    assert (missed.name, bands.band_status(missed), missed.value) == (
        "gpmpc gap above nominal", "MISS", 21.5)
    assert missed.band.startswith(">= 1 x tables/closed_loop.csv[scenario=brake,")


def test_min_metric_needs_one_reference_value(results):
    outcome = judge({"name": "vs all arx", "metric": "identify/arx.json:dt",
                     "min_metric": "tables/rmse.csv[model=arx]:rmse"}, results)
    assert (outcome.name, bands.band_status(outcome)) == ("vs all arx", "MISS")
    assert "max_metric" not in outcome.band and "names 4 values, expected one" in outcome.band


def test_abs_tol_is_absolute(results):
    """dt = 0.25 against 0.2: 0.06 is an absolute half-width (as a relative one it would be
    0.012 and miss); 0.04 misses."""
    band = {"name": "dt near 0.2", "metric": "identify/arx.json:dt", "target": 0.2}
    met = judge(band | {"abs_tol": 0.06}, results)
    missed = judge(band | {"abs_tol": 0.04}, results)
    assert (met.name, bands.band_status(met), met.band) == ("dt near 0.2", "ok", "0.2 +- 0.06")
    assert (missed.name, bands.band_status(missed), missed.value) == ("dt near 0.2", "MISS", 0.25)


def test_abs_tol_against_a_paper_value(results):
    paper = {"arx": {"c": [-2.2379, 1.5795]}}
    band = {"name": "c1", "metric": "identify/arx.json:c.1", "target": "@paper.arx.c.1"}
    assert bands.band_status(judge(band | {"abs_tol": 0.08}, results, paper)) == "ok"
    missed = judge(band | {"abs_tol": 0.07}, results, paper)  # 1.5 is 0.0795 off
    assert (missed.name, bands.band_status(missed), missed.band) == ("c1", "MISS",
                                                                      "1.5795 +- 0.07")
    typo = judge(band | {"target": "@paper.arx.b.1", "abs_tol": 1}, results, paper)
    assert bands.band_status(typo) == "MISS"
    assert typo.band == "unreadable: @paper.arx.b.1: no such value in expected.yaml's paper section"


@pytest.mark.parametrize(("extra", "message"), [
    ({"max": 1, "min": 0.3}, "needs exactly one of max, min, eq, target, max_metric, "
                             "min_metric; has ['max', 'min']"),
    ({}, "needs exactly one of max, min, eq, target, max_metric, min_metric; has none"),
    ({"target": 0.25}, "target needs exactly one of rel_tol, abs_tol; has none"),
    ({"target": 0.2, "rel_tol": 0.5, "abs_tol": 0.0},
     "target needs exactly one of rel_tol, abs_tol; has ['rel_tol', 'abs_tol']"),
    ({"max": 1, "abs_tol": 0.1}, "abs_tol applies only to a target band, not to max"),
    ({"max": 1, "severity": "error"}, "severity 'error', expected one of fail, warn"),
    ({"max": "1.2 m"}, "max: '1.2 m' is not a number"),
    ({"target": 0.2, "rel_tol": "5 %"}, "rel_tol: '5 %' is not a number"),
])
def test_malformed_band_is_a_fail_miss_naming_the_band(results, extra, message):
    """A band whose keys do not make one band never passes on the part that was read."""
    outcome = judge({"name": "odd", "metric": "identify/arx.json:dt"} | extra, results)
    assert (outcome.name, bands.band_status(outcome), outcome.severity) == ("odd", "MISS", "fail")
    assert outcome.band == f"invalid band: band 'odd': {message}"


# --- NaN and other non-finite metrics -------------------------------------------------------

GP_MEAN = "tables/rmse.csv[model=gp_arx,dataset=mean]:rmse"


@pytest.mark.parametrize("band", [{"max": 5}, {"min": 0}, {"eq": 1.23},
                                  {"target": 1.23, "abs_tol": 1},
                                  {"max_metric": "tables/rmse.csv[model=arx,dataset=mean]:rmse"}])
def test_nan_metric_is_a_miss_saying_nan(results, band):
    set_cell(results, "tables/rmse.csv", {"model": "gp_arx", "dataset": "mean"}, "rmse", "")
    outcome = judge({"name": "gp mean", "metric": GP_MEAN} | band, results)
    assert (outcome.name, bands.band_status(outcome)) == ("gp mean", "MISS")
    assert math.isnan(outcome.value)
    assert outcome.band.endswith(f"; {GP_MEAN} is NaN")


def test_nan_in_one_row_is_reported_not_hidden_behind_the_others(results):
    """The reported value of a several-row metric is the NaN, not the largest finite value."""
    set_cell(results, "tables/rmse.csv", {"model": "gp_arx", "dataset": "2_YN"}, "rmse", "nan")
    metric = "tables/rmse.csv[model=gp_arx]:rmse"
    outcome = judge({"name": "every gp row", "metric": metric, "max": 5}, results)
    assert (outcome.name, bands.band_status(outcome)) == ("every gp row", "MISS")
    assert math.isnan(outcome.value)
    assert outcome.band == f"<= 5; {metric} is NaN in 1 of 4 rows"


def test_nan_reference_metric_is_a_miss_naming_it(results):
    set_cell(results, "tables/rmse.csv", {"model": "arx", "dataset": "mean"}, "rmse", "")
    reference = "tables/rmse.csv[model=arx,dataset=mean]:rmse"
    outcome = judge({"name": "gp beats arx", "metric": GP_MEAN, "max_metric": reference},
                    results)
    assert (outcome.name, bands.band_status(outcome), outcome.value) == ("gp beats arx", "MISS",
                                                                          1.23)
    assert outcome.band.endswith(f"= nan; the limit ({reference}) is NaN")


def test_nan_in_json_is_a_miss_and_null_is_unreadable(results):
    path = results / "v/identify/tf.json"
    tf = json.loads(path.read_text())
    path.write_text(json.dumps(tf | {"fit_rmse": math.nan, "reference_fit_rmse": None}))
    nan = judge({"name": "fit", "metric": "identify/tf.json:fit_rmse", "max": 5}, results)
    assert (nan.name, bands.band_status(nan)) == ("fit", "MISS")
    assert nan.band == "<= 5; identify/tf.json:fit_rmse is NaN"
    null = judge({"name": "ref fit", "metric": "identify/tf.json:reference_fit_rmse", "max": 5},
                 results)
    assert (null.name, bands.band_status(null), null.value) == ("ref fit", "MISS", None)
    assert null.band.endswith("identify/tf.json: key 'reference_fit_rmse': None is not a number")


def test_text_in_a_csv_metric_is_unreadable(results):
    set_cell(results, "identify/arx_rmse.csv", {"dataset": "1_RZ"}, "rmse", "oops")
    outcome = judge({"name": "arx 1_RZ", "metric": "identify/arx_rmse.csv[dataset=1_RZ]:rmse",
                     "max": 5}, results)
    assert (outcome.name, bands.band_status(outcome)) == ("arx 1_RZ", "MISS")
    assert outcome.band.endswith("arx_rmse.csv: column 'rmse': 'oops' is not a number")


def test_infinite_metric_does_not_meet_a_min_band(results):
    set_cell(results, "tables/closed_loop.csv", {"scenario": "brake", "controller": "gpmpc"},
             "min_gap_av", "inf")
    metric = "tables/closed_loop.csv[scenario=brake,controller=gpmpc]:min_gap_av"
    outcome = judge({"name": "AV gap", "metric": metric, "min": 19.95}, results)
    assert (outcome.name, bands.band_status(outcome), outcome.value) == ("AV gap", "MISS",
                                                                          math.inf)
    assert outcome.band == f">= 19.95; {metric} is inf, not finite"


def test_nan_metric_fails_the_gate_by_name(results, tmp_path, capsys):
    set_cell(results, "tables/rmse.csv", {"model": "gp_arx", "dataset": "2_YN"}, "rmse", "")
    code, outcome = run_checks(results, tmp_path)
    assert code == 1 and not outcome["passed"]
    assert not_met(outcome["bands"]) == {"gp beats arx on 2_YN": "MISS", "fast": "warn"}
    out = capsys.readouterr().out
    assert ("MISS  [v] gp beats arx on 2_YN: tables/rmse.csv[model=gp_arx,dataset=2_YN]:rmse "
            "= nan, band <= 1 x tables/rmse.csv[model=arx,dataset=2_YN]:rmse = 2.01; "
            "tables/rmse.csv[model=gp_arx,dataset=2_YN]:rmse is NaN") in out


# --- severity: warn is reported as warn, never as ok or as a miss --------------------------

def test_missed_warn_band_prints_warn_and_does_not_fail(results, tmp_path, capsys):
    expected = small_expected()
    expected["bands"] = [
        {"name": "slow warn", "metric": TIMING.format(model="exact"), "max": 1e-4,
         "severity": "warn"},
        {"name": "quick warn", "metric": TIMING.format(model="exact"), "max": 1e-2,
         "severity": "warn"},
    ]
    code, outcome = run_checks(results, tmp_path, expected)
    assert code == 0 and outcome["passed"]
    assert [(b["name"], b["ok"], b["severity"], b["status"]) for b in outcome["bands"]] == [
        ("slow warn", False, "warn", "warn"), ("quick warn", True, "warn", "ok")]
    lines = capsys.readouterr().out.splitlines()
    assert lines[0].startswith("warn  [v] slow warn: ")
    assert lines[1].startswith("ok    [v] quick warn: ")
    assert lines[2] == "checks: 0 contract problem(s); 2 bands, 0 missed, 1 warning(s)"


def test_misspelt_severity_stays_fatal(results, tmp_path, capsys):
    """``severity: error`` is not a known severity: a fail miss, not a quiet warning."""
    expected = small_expected()
    expected["bands"] = [{"name": "typo", "metric": TIMING.format(model="exact"), "max": 1e-4,
                          "severity": "error"}]
    code, outcome = run_checks(results, tmp_path, expected)
    assert code == 1 and not_met(outcome["bands"]) == {"typo": "MISS"}
    assert capsys.readouterr().out.startswith("MISS  [v] typo: ")


# --- the per-band variants filter -----------------------------------------------------------

def test_variants_filter_picks_the_run_variants_a_band_names(results):
    """Run ``v``; ``w`` and ``vw`` are defined, not run; ``typo`` is not defined."""
    config = small_config() | {"variants": {"v": {}, "w": {}, "vw": {}}}
    dt = {"metric": "identify/arx.json:dt", "eq": 0.25}
    expected = {"paper": {}, "bands": [
        {"name": "every variant"} | dt,
        {"name": "only v", "variants": ["v"]} | dt,
        {"name": "only w", "variants": ["w"]} | dt,
        {"name": "w or v", "variants": ["w", "v"]} | dt,
        {"name": "one name, not its letters", "variants": "vw"} | dt,
        {"name": "v and a typo", "variants": ["v", "typo"]} | dt,
    ]}
    outcomes = bands.check_bands(results, config, expected)
    assert [(o.name, o.variant, bands.band_status(o)) for o in outcomes] == [
        ("every variant", "v", "ok"), ("only v", "v", "ok"), ("w or v", "v", "ok"),
        ("v and a typo", "typo", "MISS"), ("v and a typo", "v", "ok")]
    (typo,) = [o for o in outcomes if o.variant == "typo"]
    assert typo.severity == "fail"
    assert typo.band == ("invalid band: variants names 'typo', which the config does not define "
                         "(defined: ['v', 'vw', 'w'])")


def test_variants_filter_applies_to_every_expanded_band(results):
    config = small_config() | {"run_variants": ["v"], "variants": {"v": {}, "w": {}}}
    raw = {"name": "HV gap in {scenario}", "for_each": {"scenario": "@scenarios"},
           "metric": "tables/closed_loop.csv[scenario={scenario},controller=gpmpc]:min_gap_hv",
           "min": 19.95}
    assert [o.name for o in bands.check_bands(results, config, {
        "paper": {}, "bands": [raw | {"variants": ["w"]}, raw | {"variants": ["v"]}]})] == [
        "HV gap in brake", "HV gap in solo"]


def test_except_leaves_a_for_each_value_out(results):
    raw = {"name": "HV gap in {scenario}", "for_each": {"scenario": "@scenarios"},
           "except": {"scenario": ["brake"]},
           "metric": "tables/closed_loop.csv[scenario={scenario},controller=gpmpc]:min_gap_hv",
           "min": 19.95}
    (band,) = bands.expand_band(raw, small_config())
    assert band["name"] == "HV gap in solo" and "except" not in band


def test_repository_bands_are_well_formed():
    """Every band in workflow/expected.yaml has a kind and expands against the real config."""
    expected = yaml.safe_load((ROOT / "workflow/expected.yaml").read_text())
    config = yaml.safe_load((ROOT / "workflow/config.yaml").read_text())
    for raw in expected["bands"]:
        for band in bands.expand_band(raw, config):
            assert bands.parse_band(band).kind in bands.BAND_KINDS, band["name"]
            assert bands.band_variants(band, config)[1] == [], band["name"]
            assert "{" not in band["metric"], band["metric"]
            if str(band.get("target", "")).startswith("@paper."):
                bands.paper_value(expected["paper"], band["target"])


def test_the_papers_improvements_agree_with_its_mean_rmse():
    """The published percentages (typed once, in expected.yaml) are the published means'."""
    paper = yaml.safe_load((ROOT / "workflow/expected.yaml").read_text())["paper"]
    mean = {model: rows["mean"] for model, rows in paper["rmse"].items()}
    for model, gain in paper["mean_rmse_improvement_over_arx"].items():
        assert gain == pytest.approx(1 - mean[model] / mean["arx"], abs=5e-5), model


def test_summary_shows_pipeline_beside_paper(results, tmp_path):
    expected = yaml.safe_load((ROOT / "workflow/expected.yaml").read_text())
    text = report.summary_markdown(results, small_config(), expected, None)
    assert "## Variant `v`" in text
    assert "| arx | 1_RZ | 2.0000 | 1.9025 | +5.1 % |" in text
    assert "Scenario `brake`" in text


def test_verify_names_an_altered_result(results, tmp_path):
    output = results / "v/tables/rmse.csv"
    write_manifest(results / "v/evaluate", "evaluate", [], [output], {})
    assert verify_manifests(results) == []  # the other stages' manifests list no outputs
    output.write_text(output.read_text().replace("1.2", "1.1", 1))
    (problem,) = verify_manifests(results)
    assert "rmse.csv" in problem and "altered" in problem


def test_sensitivity_section_says_how_far_the_configured_run_is_from_the_paper():
    lines = report_control.paper_distance_lines({"nominal": 0.0526, "gpmpc": 0.1})
    assert lines == ["- nominal: the configured run's final positions are at most 5.3 % from "
                     "the paper's.",
                     "- gpmpc: the configured run's final positions are at most 10.0 % from "
                     "the paper's."]


def test_check_scaling_expects_a_row_per_cell_within_each_case_s_max_accelerations(tmp_path):
    """A case with ``max_accelerations`` has no row beyond it: a missing row within it and a
    row beyond it are each a problem."""
    from mixedplatoon.core.contract import SCALING_COLUMNS

    cases = [{"formulation": "condensed", "solver": "daqp", "max_accelerations": 10},
             {"formulation": "sparse", "solver": "dual_active_set"}]
    scaling = {"n_av": [1, 5], "horizons": [2, 6], "cases": cases}
    rows = [{"n_av": m, "horizon": n, "formulation": c["formulation"], "solver": c["solver"],
             "status": "ran", "error": "", "median_step_s": 1e-3, "max_step_s": 2e-3,
             "median_step_kernels": 0.02, "build_s": 0.1, "steps": 6, "failed_steps": 0}
            for m in (1, 5) for n in (2, 6) for c in cases if c["solver"] != "daqp" or m * n <= 10]
    (tmp_path / "tables").mkdir()
    (tmp_path / "scaling").mkdir()
    (tmp_path / "scaling/manifest.json").write_text('{"params": {}, "speed_index": {}}')

    def problems_of(frame_rows):
        pd.DataFrame(frame_rows).reindex(columns=list(SCALING_COLUMNS)).to_csv(
            tmp_path / "tables/scaling.csv", index=False)
        found = []
        checks.check_scaling(VariantLayout(tmp_path), scaling, found)
        return found

    assert len(rows) == 4 + 3 and problems_of(rows) == []
    beyond = {**rows[0], "n_av": 5, "horizon": 6, "solver": "daqp", "formulation": "condensed"}
    (problem,) = problems_of(rows + [beyond])
    assert "unexpected (n_av, horizon, formulation, solver) rows [(5, 6, 'condensed', 'daqp')]" \
        in problem
    within = [r for r in rows if not (r["solver"] == "daqp" and r["n_av"] == 5)]
    (problem,) = problems_of(within)
    assert "missing (n_av, horizon, formulation, solver) rows [(5, 2, 'condensed', 'daqp')]" \
        in problem
