"""The scaling stage (mixedplatoon.studies.scaling): its table on tiny cells, the sampling fixed by
the config (never by the clock), the growth exponents and the CLI's outputs. Synthetic GPs; no
timing is asserted."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest

from mixedplatoon.core.contract import SCALING_COLUMNS
from mixedplatoon.studies import scaling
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
    "jit_plan_function": False, "sample_steps": 2,
}
#: The speed-index kernel time the tests pass (any positive number: no timing is asserted).
KERNEL_S = 0.05


def params(**overrides) -> dict:
    return {**CONTROL, "solver_options": SOLVER_OPTIONS, "sparse_solver": "dual_active_set",
            "scaling": {**SCALING, **overrides}}


@pytest.fixture(scope="module")
def gps():
    return synthetic_gp("exact", n=150, seed=1), synthetic_gp("sparse", n=150, seed=1)


@pytest.fixture(scope="module")
def table(gps):
    return scaling.scaling_table(params(), ARX, *gps, KERNEL_S, log=lambda _: None)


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


def test_a_case_samples_the_cells_its_config_names_and_is_compared_there(gps):
    """condensed/daqp with sample_above_accelerations 6: the 2 x 4 cell (8 accelerations) is
    timed on sample_steps = 2 evenly spaced problems, every smaller cell on all 6; the sparse
    cases are compared with it on those 2."""
    cases = [{**SCALING["cases"][0], "sample_above_accelerations": 6}, *SCALING["cases"][1:]]
    table = scaling.scaling_table(params(cases=cases), ARX, *gps, KERNEL_S, log=lambda _: None)
    in_big = (table["n_av"] == 2) & (table["horizon"] == 4)
    big, small = table[in_big].set_index("solver"), table[~in_big]
    assert (table["status"] == "ran").all()
    assert big.loc["daqp", "steps"] == 2 and bool(big.loc["daqp", "sampled"])
    assert (big.loc[["dual_active_set", "piqp_native"], "steps"] == 6).all()
    assert (big.loc[["dual_active_set", "piqp_native"], "compared_steps"] == 2).all()
    assert (big["max_accel_diff"] <= 1e-6).all()
    assert (small["steps"] == 6).all() and not small["sampled"].astype(bool).any()
    assert (table["median_step_kernels"] == table["median_step_s"] / KERNEL_S).all()


def test_a_case_beyond_its_max_accelerations_has_no_row_and_no_reference_there(gps):
    """condensed/daqp with max_accelerations 6: no row in the 2 x 4 cell (8 accelerations), and
    the sparse cases there are compared with nothing (``reference`` none); elsewhere as usual."""
    cases = [{**SCALING["cases"][0], "max_accelerations": 6}, *SCALING["cases"][1:]]
    table = scaling.scaling_table(params(cases=cases), ARX, *gps, KERNEL_S, log=lambda _: None)
    in_big = (table["n_av"] == 2) & (table["horizon"] == 4)
    assert sorted(table.loc[in_big, "solver"]) == ["dual_active_set", "piqp_native"]
    assert (table.loc[in_big, "reference"] == "none").all()
    assert (table.loc[in_big, "compared_steps"] == 0).all()
    assert len(table[~in_big]) == 3 * 3 and (table["status"] == "ran").all()
    assert (table.loc[~in_big, "reference"] == "condensed/daqp").all()


def test_sample_index_is_fixed_and_evenly_spaced():
    assert scaling.sample_index(61, 3) == [10, 30, 50]
    assert scaling.sample_index(61, 1) == [30]
    assert scaling.sample_index(4, 10) == [0, 1, 2, 3]
    case = {"formulation": "condensed", "solver": "daqp", "sample_above_accelerations": 200}
    assert scaling.timed_problems(case, 200, 61, 3) == list(range(61))
    assert scaling.timed_problems(case, 201, 61, 3) == [10, 30, 50]
    assert scaling.timed_problems({"formulation": "sparse"}, 10**6, 5, 3) == list(range(5))
    assert scaling.timed_problems({**case, "sample_steps": 1}, 201, 61, 3) == [30]


def test_the_clock_decides_nothing(gps, monkeypatch):
    """A machine 1000x slower (every perf_counter reading scaled) gives the same rows apart
    from the timing columns."""
    fast = scaling.scaling_table(params(n_av=[2], horizons=[3]), ARX, *gps, KERNEL_S,
                                 log=lambda _: None)
    clock = scaling.time.perf_counter
    monkeypatch.setattr(scaling.time, "perf_counter", lambda: 1000.0 * clock())
    slow = scaling.scaling_table(params(n_av=[2], horizons=[3]), ARX, *gps, KERNEL_S,
                                 log=lambda _: None)
    timing = ["median_step_s", "max_step_s", "build_s", "median_step_kernels"]
    pd.testing.assert_frame_equal(fast.drop(columns=timing), slow.drop(columns=timing))


def test_the_timed_cases_run_with_the_start_up_objects_frozen_and_unfrozen_after(gps,
                                                                                monkeypatch):
    """scaling_table freezes what exists before the cells (so each case's full collection is
    cheap) and unfreezes it at the end, also when a cell raises."""
    import gc

    seen, time_case = [], scaling.time_case

    def recording(*args, **kwargs):
        seen.append(gc.get_freeze_count())
        return time_case(*args, **kwargs)

    monkeypatch.setattr(scaling, "time_case", recording)
    scaling.scaling_table(params(n_av=[1], horizons=[3]), ARX, *gps, KERNEL_S,
                          log=lambda _: None)
    assert seen and min(seen) > 0
    assert gc.get_freeze_count() == 0
    monkeypatch.setattr(scaling, "record_problems", lambda *a: 1 / 0)
    with pytest.raises(ZeroDivisionError):
        scaling.scaling_table(params(n_av=[1], horizons=[3]), ARX, *gps, KERNEL_S,
                              log=lambda _: None)
    assert gc.get_freeze_count() == 0


def test_growth_exponents_are_log_log_slopes():
    rows = [{"n_av": m, "horizon": n, "formulation": "sparse", "solver": "piqp_native",
             "status": "ran", "median_step_s": 1e-4 * n**1.5 * m**2}
            for m in (1, 2, 5, 10) for n in (6, 10, 20)]
    rows.append({"n_av": 50, "horizon": 6, "formulation": "sparse", "solver": "piqp_native",
                 "status": "error", "median_step_s": np.nan})
    fits = scaling.growth_exponents(pd.DataFrame(rows)).iloc[0]
    assert fits["exponent_N"] == pytest.approx(1.5)
    assert fits["N_fit_at"] == "n_av = 10" and fits["N_range"] == "6..20"
    assert fits["exponent_n_av"] == pytest.approx(2.0)
    assert fits["n_av_fit_at"] == "horizon = 20"


def test_formulation_agreement_names_the_largest_differences_and_counts_errors():
    columns = ["formulation", "solver", "n_av", "horizon", "status", "reference",
               "max_accel_diff", "max_plan_diff", "compared_steps"]
    rows = [("condensed", "daqp", 1, 6, "ran", "condensed/daqp", 0.0, 0.0, 10),
            ("sparse", "piqp_native", 1, 6, "ran", "condensed/daqp", 2e-6, 5e-5, 10),
            ("sparse", "piqp_native", 2, 6, "ran", "condensed/daqp", 7e-6, 1e-5, 10),
            ("sparse", "dual_active_set", 1, 6, "ran", "condensed/daqp", 3e-6, 9e-5, 10),
            ("sparse", "dual_active_set", 2, 6, "error", "condensed/daqp", np.nan, np.nan, 0),
            ("sparse", "piqp_native", 50, 6, "ran", "none", 1.0, 1.0, 0)]
    agreement = scaling.formulation_agreement(pd.DataFrame(rows, columns=columns))
    assert agreement == {
        "worst": {"solver": "piqp_native", "n_av": 2, "horizon": 6, "max_accel_diff": 7e-6},
        "max_plan_diff": 9e-5, "per_solver": {"piqp_native": 7e-6, "dual_active_set": 3e-6},
        "compared_steps": 30, "error_rows": 1, "rows": 6}
    no_reference = pd.DataFrame(rows[-1:], columns=columns)
    assert scaling.formulation_agreement(no_reference) is None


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
    assert manifest["speed_index"]["kernel_s"] > 0


def test_missing_scaling_keys_are_named(gps):
    broken = params()
    del broken["scaling"]["sample_steps"]
    with pytest.raises(ValueError, match="sample_steps"):
        scaling.scaling_table(broken, ARX, *gps, KERNEL_S)


def test_a_reference_that_solves_nothing_compares_nothing(gps, monkeypatch):
    """Where the reference case fell back on every problem it timed (DAQP at 50 AVs, N = 30),
    the other cases' rows name no reference and carry no difference to band."""
    real = scaling.time_case

    def failing_reference(params, *args):
        result = real(params, *args)
        if params["formulation"] == "condensed":
            result["failed"] = np.ones_like(result["failed"])
        return result

    monkeypatch.setattr(scaling, "time_case", failing_reference)
    table = scaling.scaling_table(params(n_av=[2], horizons=[3]), ARX, *gps, KERNEL_S,
                                  log=lambda _: None)
    assert (table["reference"] == "none").all() and (table["compared_steps"] == 0).all()
    assert table["max_accel_diff"].isna().all()
