"""Artifact checks and the summary: a complete results tree passes; a doctored copy fails with
the metric, the value and the band; a broken contract is named."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import yaml

from mixedplatoon import checks, report
from mixedplatoon.gp_predict import GPPredictor
from mixedplatoon.provenance import verify_manifests, write_manifest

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
    rows = [(model, d, r) for model, base in (("arx", 2.0), ("gp_arx", 1.2), ("sparse_gp_arx", 1.4))
            for d, r in zip(TEST_LOGS + ["mean"], [base + 0.01 * i for i in range(4)])]
    pd.DataFrame(rows, columns=["model", "dataset", "rmse"]).to_csv(vdir / "tables/rmse.csv",
                                                                   index=False)
    pd.DataFrame({"model": ["exact", "exact", "sparse", "sparse"], "points": [1, 7, 1, 7],
                  "seconds_per_call": [1e-3, 2e-3, 1e-5, 2e-5]}).to_csv(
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
                      "step_s": np.full(steps, 1e-4), "status": ["ok"] * steps}
            path = vdir / f"closed_loop/{name}/{controller}.csv"
            path.parent.mkdir(parents=True, exist_ok=True)
            pd.DataFrame(trace).to_csv(path, index=False)
            table.append({"scenario": name, "controller": controller, "n_av": n_av,
                          "final_p_av1": 100.0, "final_p_av2": 80.0 if n_av > 1 else None,
                          "final_p_hv": 50.0, "min_gap_av": 25.0 if n_av > 1 else None,
                          "min_gap_hv": 22.0, "mean_step_s": 1e-4, "median_step_s": 1e-4,
                          "max_step_s": 2e-4, "std_step_s": 1e-5, "control_cost": 5e4,
                          "failed_steps": 0})
    pd.DataFrame(table).to_csv(vdir / "tables/closed_loop.csv", index=False)
    for stem in ("a", "b"):
        (vdir / f"figures/{stem}.png").write_bytes(b"png")
        (vdir / f"figures/{stem}.pdf").write_bytes(b"pdf")
    for stage in checks.MANIFEST_STAGES:
        write_manifest(vdir / stage, stage, [], [], {})
    return vdir


@pytest.fixture
def results(tmp_path) -> Path:
    write_results(tmp_path / "results")
    return tmp_path / "results"


def run_checks(results: Path, tmp_path: Path, expected: dict | None = None) -> tuple[int, dict]:
    expected_path = tmp_path / "expected.yaml"
    expected_path.write_text(yaml.safe_dump(expected or small_expected()))
    out = tmp_path / "checks.json"
    code = checks.run(results, small_config(), expected_path, out)
    return code, json.loads(out.read_text())


def test_complete_tree_passes(results, tmp_path, capsys):
    code, outcome = run_checks(results, tmp_path)
    assert outcome["contract_problems"] == []
    assert code == 0 and outcome["passed"]
    names = [b["name"] for b in outcome["bands"]]
    assert "gp beats arx on 2_YN" in names and "HV gap in solo" in names
    assert "warn" in capsys.readouterr().out  # the warn-severity band is reported, not fatal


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


def test_repository_bands_are_well_formed():
    """Every band in workflow/expected.yaml has a kind and expands against the real config."""
    expected = yaml.safe_load((ROOT / "workflow/expected.yaml").read_text())
    config = yaml.safe_load((ROOT / "workflow/config.yaml").read_text())
    kinds = {"max", "min", "eq", "target", "max_metric", "min_metric"}
    for raw in expected["bands"]:
        for band in checks.expand_band(raw, config):
            assert kinds & set(band), band["name"]
            assert "{" not in band["metric"], band["metric"]
            if str(band.get("target", "")).startswith("@paper."):
                checks.paper_value(expected["paper"], band["target"])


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


def test_sensitivity_section_measures_each_case_against_the_configured_run():
    table = pd.DataFrame({
        "case": ["as configured", "as configured", "slower plant", "slower plant"],
        "controller": ["nominal", "gpmpc", "nominal", "gpmpc"],
        "final_p_av1": [100.0, 200.0, 110.0, 201.0], "final_p_av2": [90.0, 190.0, 90.0, 190.0],
        "final_p_hv": [80.0, 180.0, 80.0, 171.0]})
    np.testing.assert_allclose(report.position_change(table), [0.0, 0.0, 0.10, 0.05])
    paper = {"nominal": {"final_p_av1": 95.0, "final_p_av2": 90.0, "final_p_hv": 80.0}}
    (line,) = report.paper_distance(table, paper)
    assert line == ("- nominal: the configured run's final positions are at most 5.3 % from "
                    "the paper's.")
