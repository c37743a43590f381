"""The conformal quantiles (conformal, conformal_calibration): the rank on a hand-made sample,
the window scores, and the calibration set: the split's training logs, never a test log or a
log the Monte Carlo replays."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from mixedplatoon.core.layout import VariantLayout
from mixedplatoon.data.logs import (
    COLUMNS,
    DatasetDescription,
    DriverLog,
    write_description,
    write_log,
)
from mixedplatoon.models.conformal import ConformalTightening, conformal_quantile, conformal_rank
from mixedplatoon.studies.conformal_calibration import (
    CalibrationError,
    calibrate,
    calibration_logs,
    conformal_levels,
    main,
)
from mixedplatoon.studies.prediction_errors import window_scores
from test_mpc import synthetic_gp

CONTROL = {"dt_s": 0.25, "horizon": 3, "gp_plan_shift_steps": 1, "hv_velocity_delay_steps": 0,
           "gp_spread": "variance", "gp_include_noise": False, "arx_round_decimals": None,
           "conformal": {"predictor": "paper", "window_steps": 8, "gamma": 0.0}}
ARX_JSON = {"dt": 0.25, "c": [-1.2, 0.3, 0.0, 0.0], "b": [0.05, 0.05, 0.0, 0.0]}


def test_rank_and_quantile_on_a_hand_made_sample():
    scores = [3.0, 1.0, 2.0, 5.0, 4.0]             # sorted: 1 2 3 4 5 (n = 5)
    assert conformal_rank(5, 0.5) == 3              # ceil(6 * 0.5)
    assert conformal_quantile(scores, 0.5) == 3.0
    assert conformal_rank(5, 0.8) == 5              # ceil(4.8)
    assert conformal_quantile(scores, 0.8) == 5.0
    assert conformal_quantile(scores, 0.9) == math.inf   # ceil(5.4) = 6 > n
    assert conformal_rank(19, 0.95) == 19           # (19 + 1) 0.95 = 19, not 20


def test_window_scores_take_each_windows_first_error():
    errors = np.arange(45.0 * 2).reshape(45, 2)
    np.testing.assert_array_equal(window_scores(errors, 20), errors[[0, 20, 40]])
    with pytest.raises(ValueError, match="window_steps"):
        window_scores(errors, 0)


def test_levels_hold_the_controllers_p_def_and_the_sweep():
    assert conformal_levels(0.95, [0.5, 0.8, 0.9, 0.95, 0.99]) == [0.5, 0.8, 0.9, 0.95, 0.99]
    assert conformal_levels(0.97, []) == [0.8, 0.9, 0.95, 0.97, 0.99]


def test_a_test_log_or_a_replayed_log_is_refused():
    assert calibration_logs(["1_A", "2_A"], ["1_B"], ["2_B"]) == ["1_A", "2_A"]
    with pytest.raises(CalibrationError, match="1_B is a test log"):
        calibration_logs(["1_A", "1_B"], ["1_B"])
    with pytest.raises(CalibrationError, match="2_A is replayed by the Monte Carlo"):
        calibration_logs(["1_A", "2_A"], ["1_B"], ["2_A"])


def _log(log_id: str, seed: int) -> DriverLog:
    """A plausible drive from rest: 60 s at 10 Hz, the HV following AV 2 with a lag."""
    t = np.arange(0.0, 60.0, 0.1)
    rng = np.random.default_rng(seed)
    v2 = np.clip(15 * (1 - np.exp(-t / 8)) + np.sin(t / (3 + seed)) * 2, 0, None)
    vh = np.concatenate([[0.0] * 8, v2[:-8]]) + 0.3 * rng.standard_normal(t.size).cumsum() / 10
    vh = np.clip(vh, 0, None)
    cols = {"t_s": t, "v_av1": v2, "v_av2": v2, "v_hv": vh}
    for name in ("av1", "av2", "hv"):
        v = cols[f"v_{name}"]
        cols[f"a_{name}"] = np.gradient(v, t)
        cols[f"p_{name}"] = np.cumsum(v) * 0.1
    cols["aux"] = np.zeros(t.size)
    return DriverLog(log_id, {c: cols[c] for c in COLUMNS})


@pytest.fixture
def dataset(tmp_path):
    folder = tmp_path / "data"
    folder.mkdir()
    ids = ["1_A", "2_A", "1_B", "2_B"]
    for seed, log_id in enumerate(ids):
        write_log(_log(log_id, seed), folder / f"{log_id}.csv")
    write_description(DatasetDescription("toy", ("1_A", "2_A"), ("1_B", "2_B")), folder)
    (tmp_path / "arx.json").write_text(json.dumps(ARX_JSON))
    synthetic_gp("sparse").to_npz(tmp_path / "sparse.npz")
    return tmp_path


def _calibrate(dataset, replayed=(), description=None):
    return calibrate(dataset / "data", description, "paper", dataset / "arx.json",
                     dataset / "sparse.npz", CONTROL, [0.8, 0.95], list(replayed))


def test_the_calibration_reads_the_training_logs_only(dataset):
    record = _calibrate(dataset)
    assert record.logs == ["1_A", "2_A"]
    # 600 samples at 0.1 s -> 240 at 0.25 s, 237 with a whole horizon: 30 windows of 8 a log
    assert record.n_scores == [60, 60, 60]
    assert record.predictor == "paper" and record.horizon_steps == 3
    # a test log's data do not move the quantiles: it is never read
    write_log(_log("1_B", 99), dataset / "data/1_B.csv")
    assert _calibrate(dataset).quantiles_m == record.quantiles_m
    # a training log's do
    write_log(_log("1_A", 99), dataset / "data/1_A.csv")
    assert _calibrate(dataset).quantiles_m != record.quantiles_m


def test_a_split_whose_training_logs_hold_a_test_or_replayed_log_is_refused(dataset):
    with pytest.raises(CalibrationError, match="2_A is replayed"):
        _calibrate(dataset, replayed=["2_A"])
    bad = dataset / "bad.json"
    bad.write_text(json.dumps({"name": "toy", "train": ["1_A", "1_B"], "test": ["1_B"]}))
    with pytest.raises(CalibrationError, match="1_B is a test log"):
        _calibrate(dataset, description=bad)


def test_the_command_writes_the_record_and_refuses_a_replayed_log(dataset, capsys):
    out = dataset / "control/conformal.json"
    args = ["--dataset", str(dataset / "data"), "--split", "paper", "--arx",
            str(dataset / "arx.json"), "--gp-sparse", str(dataset / "sparse.npz"),
            "--control", json.dumps(CONTROL), "--levels", "[0.5, 0.95]", "--out", str(out)]
    assert main([*args, "--replayed-logs", '["1_A"]']) == 2
    assert "1_A is replayed" in capsys.readouterr().err
    assert not out.exists()
    assert main(args) == 0
    record = ConformalTightening.from_json(out)
    assert sorted(record.quantiles_m) == ["0.5", "0.95"]
    assert (out.parent / "manifest.json").is_file()


def test_the_artifact_checks_name_a_leaked_test_log_and_a_missing_row(tmp_path):
    import pandas as pd

    from mixedplatoon.control.hv_predictor import HV_PREDICTORS
    from mixedplatoon.core.config import load_config
    from mixedplatoon.core.contract import PREDICTION_COVERAGE_COLUMNS
    from mixedplatoon.report.checks_prediction import check_prediction_coverage
    from mixedplatoon.studies.conformal_calibration import BASE_LEVELS, tightening
    from mixedplatoon.studies.prediction_coverage import LOG_SETS, coverage_rows

    config = load_config()
    control = config["defaults"]["control"]
    N, rng = control["horizon"], np.random.default_rng(0)
    vdir = tmp_path / "consistent"
    rows = [row for p in HV_PREDICTORS for s in LOG_SETS
            for row in coverage_rows(p, s, rng.normal(size=(50, N)), np.ones((50, N)),
                                     rng.normal(size=(30, N)), BASE_LEVELS)]
    (vdir / "tables").mkdir(parents=True)
    pd.DataFrame(rows, columns=list(PREDICTION_COVERAGE_COLUMNS)).to_csv(
        vdir / "tables/prediction_coverage.csv", index=False)
    levels = conformal_levels(control["p_def"], config["monte_carlo"]["p_def_sweep"])
    split_dir = vdir / "generalisation/lodo_YN"
    for run_dir, logs in ((vdir, list(config["dataset"]["train"])),
                          (split_dir, ["1_RZ", "1_YN"])):     # 1_YN: a lodo_YN test log
        (run_dir / "control").mkdir(parents=True)
        tightening(rng.normal(size=(40, N)), levels, control["conformal"]["predictor"],
                   10, logs, "x", 0.0).to_json(run_dir / "control/conformal.json")
    problems: list[str] = []
    check_prediction_coverage(VariantLayout(vdir), "consistent", config, problems)
    assert problems == [f"{split_dir}/control/conformal.json: calibration logs ['1_YN'] are "
                        "test logs"]
    frame = pd.read_csv(vdir / "tables/prediction_coverage.csv")
    frame.iloc[1:].to_csv(vdir / "tables/prediction_coverage.csv", index=False)
    problems = []
    check_prediction_coverage(VariantLayout(vdir), "consistent", config, problems)
    assert any("missing (predictor, log_set, bound, p_def, j) rows" in p for p in problems)


def test_adaptive_bounds_by_hand():
    """ACI with the delayed feedback: scores 1..4 (n = 4), p_def 0.5 (rank ceil(5 * 0.5) = 3),
    gamma 0.5. Step j = 1: miss at k = 0 -> alpha 0.25, level 0.75, rank 4 -> q 4; miss at
    k = 1 -> alpha 0, level 1 -> +inf; cover at k = 2 -> alpha 0.25 -> q 4. Step j = 2 learns
    of each miss one step later."""
    from mixedplatoon.studies.conformal_adaptive import adaptive_bounds

    scores = np.tile(np.arange(1.0, 5.0)[:, None], (1, 2))
    errors = np.tile(np.array([10.0, 10.0, 0.0, 0.0])[:, None], (1, 2))
    bounds, covered = adaptive_bounds(errors, scores, 0.5, 0.5)
    np.testing.assert_array_equal(bounds[:, 0], [3.0, 4.0, math.inf, 4.0])
    np.testing.assert_array_equal(bounds[:, 1], [3.0, 3.0, 4.0, math.inf])
    np.testing.assert_array_equal(covered[:, 0], [False, False, True, True])
    static, _ = adaptive_bounds(errors, scores, 0.5, 0.0)
    np.testing.assert_array_equal(static, 3.0)
