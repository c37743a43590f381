"""The Monte Carlo's collection (mixedplatoon.studies.safety): intervals, cell rows, the stage."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest

from mixedplatoon.core.contract import SAFETY_COLUMNS, SAFETY_RUN_COLUMNS
from mixedplatoon.sim.mc_loop import step_ranges
from mixedplatoon.studies import safety, safety_findings
from mixedplatoon.studies.mc_cells import Cell
from mixedplatoon.studies.safety import cell_summary, clopper_pearson, step_counts


@pytest.mark.parametrize(("k", "n", "low", "high"), [
    # k = 0 and k = n in closed form: 1 - (a/2)^(1/n) and (a/2)^(1/n)
    (0, 10, 0.0, 1 - 0.025 ** 0.1),
    (10, 10, 0.025 ** 0.1, 1.0),
    (0, 1000, 0.0, 1 - 0.025 ** 0.001),
    # R: binom.test(5, 10)$conf.int, binom.test(7, 20)$conf.int, binom.test(1, 100)$conf.int
    (5, 10, 0.1870860, 0.8129140),
    (7, 20, 0.1539092, 0.5921885),
    (1, 100, 0.0002531460, 0.0544593854),
])
def test_clopper_pearson_against_known_values(k, n, low, high):
    lo, hi = clopper_pearson(k, n)
    assert lo == pytest.approx(low, abs=2e-7)
    assert hi == pytest.approx(high, abs=2e-7)


def test_clopper_pearson_is_vectorised_and_refuses_nonsense():
    lo, hi = clopper_pearson(np.array([0, 5]), np.array([10, 10]))
    assert lo[0] == 0.0 and hi[1] == pytest.approx(0.8129140, abs=2e-7)
    for k, n in ((3, 2), (-1, 5), (0, 0)):
        with pytest.raises(ValueError, match="successes"):
            clopper_pearson(k, n)


def rows_of(gaps, steps, costs=None, infeasible=None, overran=None):
    n = len(gaps)
    costs = np.arange(n, dtype=float) + 100.0 if costs is None else costs
    infeasible = np.zeros(n, int) if infeasible is None else np.asarray(infeasible, int)
    overran = np.zeros(n, int) if overran is None else np.asarray(overran, int)
    return pd.DataFrame({
        "hv_slack_steps": 3 * infeasible, "infeasible": infeasible, "overran": overran,
        "seed": np.arange(n), "min_gap_hv": gaps,
        "violation_steps": [len(s) for s in steps], "any_violation": [int(bool(s)) for s in steps],
        "final_p_hv": np.zeros(n), "control_cost": costs, "failed_steps": np.zeros(n, int),
        "min_gap_av": np.full(n, 20.5), "violated_steps": [step_ranges(np.array(s, int))
                                                           for s in steps]},
        columns=list(SAFETY_RUN_COLUMNS))


def test_a_cell_row_takes_the_worst_step_over_the_runs():
    """Runs 0 and 2 are below Delta at step 5 (run 2 also at 6-7), run 3 at step 7: 2 of 4
    at the worst steps (5 and 7, the first counts), 3 of 4 ever."""
    rows = rows_of([19.0, 21.0, 18.0, 19.5], [[5], [], [5, 6, 7], [7]])
    cell = Cell("s", "gpmpc", "gp_sample", "0.95", 4, "headline")
    row = cell_summary(cell, rows)
    assert row["runs"] == 4 and row["p_any_violation"] == 0.75
    assert (row["ci_low"], row["ci_high"]) == clopper_pearson(3, 4)
    assert row["max_step_violation_rate"] == 0.5 and row["worst_step"] == 5
    assert (row["max_step_ci_low"], row["max_step_ci_high"]) == clopper_pearson(2, 4)
    assert row["mean_min_gap_hv"] == pytest.approx(19.375)
    assert row["q05_min_gap_hv"] == pytest.approx(np.quantile([19.0, 21.0, 18.0, 19.5], 0.05))
    assert row["mean_control_cost"] == pytest.approx(101.5)
    assert row["mean_control_cost_ci_low"] < 101.5 < row["mean_control_cost_ci_high"]
    np.testing.assert_array_equal(step_counts(rows["violated_steps"]), [0, 0, 0, 0, 0, 2, 1, 2])
    assert set(row) == set(SAFETY_COLUMNS)


def test_a_cell_without_violations_has_zero_rates_and_an_upper_bound():
    row = cell_summary(Cell("s", "nominal", "gp_sample", "0.95", 3, "headline"),
                       rows_of([21.0, 22.0, 23.0], [[], [], []]))
    assert row["p_any_violation"] == 0 and row["max_step_violation_rate"] == 0
    assert row["worst_step"] == -1 and row["ci_high"] == pytest.approx(1 - 0.025 ** (1 / 3))


def test_the_violation_rate_among_the_runs_that_stayed_feasible():
    """Six runs: 0-2 below Delta, of which 1 and 2 needed HV-gap slack, as did run 5 (not
    below); run 2 also overran. Feasible: runs 0, 3, 4, one of three below Delta (step 4)."""
    rows = rows_of([19.0, 18.0, 15.0, 21.0, 22.0, 20.5], [[4], [4, 5], [3, 4, 5], [], [], []],
                   infeasible=[0, 1, 1, 0, 0, 1], overran=[0, 0, 1, 0, 0, 0])
    row = cell_summary(Cell("s", "gpmpc_conformal", "residual_replay", "0.95", 6, "humans"),
                       rows)
    assert row["p_any_violation"] == 0.5 and row["max_step_violation_rate"] == 0.5
    assert row["feasible_runs"] == 3
    assert row["feasible_p_any_violation"] == pytest.approx(1 / 3)
    assert (row["feasible_ci_low"], row["feasible_ci_high"]) == clopper_pearson(1, 3)
    assert row["feasible_max_step_violation_rate"] == pytest.approx(1 / 3)
    assert (row["feasible_max_step_ci_low"],
            row["feasible_max_step_ci_high"]) == clopper_pearson(1, 3)
    assert row["p_infeasible"] == 0.5 and row["p_overran"] == pytest.approx(1 / 6)
    assert (row["infeasible_ci_low"], row["infeasible_ci_high"]) == clopper_pearson(3, 6)
    # no run stayed feasible: the feasible-only rates are NaN, the rest as before
    none = cell_summary(Cell("s", "nominal", "h", "0.95", 2, "humans"),
                        rows_of([19.0, 21.0], [[1], []], infeasible=[1, 1]))
    assert none["feasible_runs"] == 0 and np.isnan(none["feasible_p_any_violation"])
    assert none["p_infeasible"] == 1.0 and none["p_any_violation"] == 0.5


def write_batches(root, cell, batch_size, base_seed, rng):
    for index, first, count in cell.batches(batch_size, base_seed):
        folder = safety.batch_dir(root, cell, index)
        folder.mkdir(parents=True)
        gaps = 20.0 + rng.normal(0.0, 1.0, count)
        steps = [[int(rng.integers(0, 5))] if g < 20.0 else [] for g in gaps]
        frame = rows_of(gaps, steps)
        frame["seed"] = np.arange(first, first + count)
        frame.to_csv(folder / "rows.csv", index=False)
        (folder / "run.json").write_text(json.dumps({"timing": {
            "runs": count, "run_s": count / 40.0, "runs_per_s": 40.0, "n_av": 2,
            "steps_per_run": 240}}))


def test_the_stage_writes_the_cells_the_table_throughput_and_figures(tmp_path):
    rng = np.random.default_rng(0)
    cells = [Cell("s", "nominal", "gp_sample", "0.95", 25, "headline"),
             Cell("s", "gpmpc", "gp_sample", "0.95", 25, "headline"),
             Cell("s", "gpmpc", "gp_sample", "0.5", 12, "p_def_sweep"),
             Cell("s", "gpmpc", "residual_replay", "0.95", 12, "humans")]
    for cell in cells:
        write_batches(tmp_path / "safety", cell, 10, 0, rng)
    args = ["--cells", json.dumps([c.__dict__ for c in cells]),
            "--headline", json.dumps({"scenario": "s", "human": "gp_sample", "p_def": 0.95}),
            "--batch-size", "10", "--base-seed", "0", "--safety-dir", str(tmp_path / "safety"),
            "--gap-m", "20", "--out", str(tmp_path / "safety.csv"),
            "--fig-dir", str(tmp_path / "figures")]
    assert safety.main(args) == 0
    table = pd.read_csv(tmp_path / "safety.csv", dtype={"p_def": str})
    assert list(table.columns) == list(SAFETY_COLUMNS)
    assert table["runs"].tolist() == [25, 25, 12, 12]
    assert table["p_def"].tolist() == ["0.95", "0.95", "0.5", "0.95"]
    cell_rows = pd.read_csv(tmp_path / "safety/s/gpmpc_gp_sample_p0.95.csv")
    assert cell_rows["seed"].tolist() == list(range(25))
    speed = json.loads((tmp_path / "safety/throughput.json").read_text())
    assert speed["headline"]["gpmpc"]["runs_per_s"] == pytest.approx(40.0)
    assert speed["headline"]["min_runs_per_s"] == pytest.approx(40.0)
    for kind in ("min_gap", "calibration", "cost_tradeoff"):
        assert (tmp_path / f"figures/safety_{kind}_s.png").stat().st_size > 0
    found = json.loads((tmp_path / "safety/findings.json").read_text())
    headline = {"scenario": "s", "human": "gp_sample", "p_def": "0.95"}
    expected = json.loads(json.dumps(safety_findings.findings(table, headline)))
    assert {k: v for k, v in found.items() if k != "cells"} == {
        k: v for k, v in expected.items() if k != "cells"}
    nominal = found["cells"][0]["controllers"]["nominal"]["cost_ratio_to_gpmpc"]
    assert nominal["pairs"] == 25 and nominal["ratio"] == pytest.approx(1.0)   # same costs
    assert found["sweep"]["p_defs"] == ["0.5", "0.95"]
    assert [(f["scenario"], f["human"]) for f in found["others"]] == []  # no nominal replay
    manifest = json.loads((tmp_path / "safety/manifest.json").read_text())
    assert str(tmp_path / "safety/findings.json") in manifest["outputs"]
    # a batch that lost a seed stops the stage, naming the file
    path = safety.batch_dir(tmp_path / "safety", cells[0], 1) / "rows.csv"
    frame = pd.read_csv(path)
    frame.iloc[:-1].to_csv(path, index=False)
    assert safety.main(args) == 2
