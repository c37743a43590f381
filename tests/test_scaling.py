"""The scaling stage (mixedplatoon.scaling): its table on tiny cells, the skipping by budget,
the growth exponents and the CLI's outputs. Synthetic GPs; no timing is asserted."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest

from mixedplatoon import scaling
from mixedplatoon.contract import SCALING_COLUMNS
from test_mpc import ARX, CONTROL, synthetic_gp
from test_qp_sparse import SOLVER_OPTIONS

SCALING = {
    "n_av": [1, 2], "horizons": [3, 4],
    "scenario": {"duration_s": 1.5, "reference_mps": [[0.0, 20.0], [0.5, 10.0]],
                 "initial_gaps_m": 24.0, "initial_velocities_mps": 20.0},
    "record_with": {"formulation": "sparse", "solver": "dual_active_set"},
    "cases": [{"formulation": "condensed", "solver": "daqp"},
              {"formulation": "sparse", "solver": "dual_active_set"},
              {"formulation": "sparse", "solver": "piqp_native"}],
    "jit_plan_function": False, "max_case_s": 60.0, "budget_s": 600.0,
    "reference_sample_steps": 2,
}


def params(**overrides) -> dict:
    return {**CONTROL, "solver_options": SOLVER_OPTIONS, "sparse_solver": "dual_active_set",
            "scaling": {**SCALING, **overrides}}


@pytest.fixture(scope="module")
def gps():
    return synthetic_gp("exact", n=150, seed=1), synthetic_gp("sparse", n=150, seed=1)


@pytest.fixture(scope="module")
def table(gps):
    return scaling.scaling_table(params(), ARX, *gps, log=lambda _: None)


def test_every_cell_and_case_has_a_row_and_the_formulations_agree(table):
    assert list(table.columns) == list(SCALING_COLUMNS)
    assert len(table) == 4 * len(SCALING["cases"])
    assert set(zip(table["n_av"], table["horizon"])) == {(1, 3), (1, 4), (2, 3), (2, 4)}
    assert (table["status"] == "ran").all()
    assert (table["steps"] == 6).all() and (table["failed_steps"] == 0).all()
    assert (table["reference"] == "condensed/daqp").all()
    assert (table["compared_steps"] == 6).all()
    assert table["max_accel_diff"].max() <= 1e-6
    assert (table.loc[table["formulation"] == "condensed", "max_accel_diff"] == 0.0).all()
    assert (table["median_step_s"] > 0).all()
    assert (table["max_step_s"] >= table["median_step_s"]).all()


def test_cells_over_budget_are_skipped_with_the_reason(gps):
    """max_case_s far below any projected case: after the first cell of each case has been
    measured, every later case is skipped, and the row says why."""
    table = scaling.scaling_table(params(max_case_s=1e-6), ARX, *gps, log=lambda _: None)
    first = table[(table["n_av"] == 1) & (table["horizon"] == 3)]
    later = table.drop(first.index)
    assert (first["status"] == "ran").all()
    assert (later["status"] == "skipped").all() and (later["steps"] == 0).all()
    assert later["skipped_reason"].str.contains(r"projected .* > max_case_s").all()
    assert later["median_step_s"].isna().all()


def test_a_reference_too_slow_to_time_still_compares_a_sample(gps, monkeypatch):
    """The reference case projected at 1 s a problem (6 s for a cell, over max_case_s 3 s):
    skipped for timing, it still solves reference_sample_steps = 2 problems, and the sparse
    case is compared on those two."""

    class SlowReference(scaling.Projection):
        def __call__(self, key, n_acc, steps):
            if key == "condensed/daqp":
                return float(steps), f"projected {steps} s"
            return super().__call__(key, n_acc, steps)

    monkeypatch.setattr(scaling, "Projection", SlowReference)
    table = scaling.scaling_table(params(max_case_s=3.0, n_av=[2], horizons=[3]), ARX, *gps,
                                  log=lambda _: None)
    reference, sparse = table.iloc[0], table.iloc[1]
    assert reference["status"] == "skipped" and "projected 6 s" in reference["skipped_reason"]
    assert sparse["status"] == "ran" and sparse["steps"] == 6
    assert sparse["compared_steps"] == 2 and sparse["reference"] == "condensed/daqp"
    assert sparse["max_accel_diff"] <= 1e-6
    # no sample at all when even the sample would take too long
    none = scaling.scaling_table(params(max_case_s=1.5, n_av=[2], horizons=[3]), ARX, *gps,
                                 log=lambda _: None).iloc[1]
    assert none["compared_steps"] == 0 and none["reference"] == "none"
    assert np.isnan(none["max_accel_diff"])


def test_growth_exponents_are_log_log_slopes():
    rows = [{"n_av": m, "horizon": n, "formulation": "sparse", "solver": "piqp_native",
             "status": "ran", "median_step_s": 1e-4 * n**1.5 * m**2}
            for m in (1, 2, 5, 10) for n in (6, 10, 20)]
    rows.append({"n_av": 50, "horizon": 6, "formulation": "sparse", "solver": "piqp_native",
                 "status": "skipped", "median_step_s": np.nan})
    fits = scaling.growth_exponents(pd.DataFrame(rows)).iloc[0]
    assert fits["exponent_N"] == pytest.approx(1.5)
    assert fits["N_fit_at"] == "n_av = 10" and fits["N_range"] == "6..20"
    assert fits["exponent_n_av"] == pytest.approx(2.0)
    assert fits["n_av_fit_at"] == "horizon = 20"


def test_cli_writes_table_figure_and_manifest(gps, tmp_path):
    exact, sparse = gps
    exact.to_npz(tmp_path / "exact.npz")
    sparse.to_npz(tmp_path / "sparse.npz")
    arx = tmp_path / "arx.json"
    arx.write_text(json.dumps({"dt": ARX.dt_s, "c": list(ARX.c), "b": list(ARX.b)}))
    small = params(n_av=[1], horizons=[3])
    code = scaling.main(["--arx", str(arx), "--gp-exact", str(tmp_path / "exact.npz"),
                         "--gp-sparse", str(tmp_path / "sparse.npz"),
                         "--params", json.dumps(small), "--out", str(tmp_path / "scaling.csv"),
                         "--fig-dir", str(tmp_path / "figures"),
                         "--manifest-dir", str(tmp_path / "scaling")])
    assert code == 0
    written = pd.read_csv(tmp_path / "scaling.csv")
    assert list(written.columns) == list(SCALING_COLUMNS) and len(written) == len(SCALING["cases"])
    for suffix in ("png", "pdf"):
        assert (tmp_path / f"figures/scaling_step_time.{suffix}").stat().st_size > 0
    manifest = json.loads((tmp_path / "scaling/manifest.json").read_text())
    assert manifest["params"]["control"]["scaling"]["n_av"] == [1]


def test_missing_scaling_keys_are_named(gps):
    broken = params()
    del broken["scaling"]["budget_s"]
    with pytest.raises(ValueError, match="budget_s"):
        scaling.scaling_table(broken, ARX, *gps)
