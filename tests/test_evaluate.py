"""Stage evaluate: the RMSE table (eq. 8), the predictor timing table, the stage's command line."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from conftest import ROOT, synthetic_log
from mixedplatoon.core.config import load_config, stage_params
from mixedplatoon.core.contract import RMSE_MODELS, SPACING_RMSE_COLUMNS, SPACING_RMSE_MODELS
from mixedplatoon.data.logs import DatasetDescription, write_description, write_log
from mixedplatoon.models import evaluate
from mixedplatoon.models.arx import TransferFunction, discretise, free_run, rmse
from mixedplatoon.models.car_following import GippsParameters, IdmParameters
from mixedplatoon.models.car_following_fit import CarFollowingSettings
from mixedplatoon.models.evaluate_following import FollowingModels, spacing_table
from mixedplatoon.models.gp_predict import GPPredictor
from mixedplatoon.models.identify import test_log_rmse as identify_rmse_table

MODEL = discretise(TransferFunction(1.0, 2.0, 3.0, 0.7, 0.3), 0.25)
TEST_LOGS = ("1_BB", "2_BB")


def constant_predictor(kind: str, value: float, noise_variance: float = 0.25) -> GPPredictor:
    """A GP whose mean is ``value`` everywhere its single point's kernel is ~1 (huge length
    scale), and whose latent variance is zero: ``var_minus`` cancels the outputscale."""
    return GPPredictor(
        kind=kind, points=np.zeros((1, 2)), lengthscales=np.array([1e6, 1e6]), outputscale=1.0,
        noise_variance=noise_variance, alpha=np.array([value]), var_minus=np.ones((1, 1)),
        var_plus=np.zeros((0, 1)),
    )


def hv_log(log_id: str, seed: int, offset: float = 0.4) -> object:
    """A log whose HV velocity is the free-running ARX plus ``offset`` plus noise."""
    rng = np.random.default_rng(seed)
    t = MODEL.dt_s * np.arange(200)
    v_av2 = 10.0 + 4.0 * np.sin(t / 6.0)
    v_hv = free_run(MODEL, v_av2) + offset + 0.05 * rng.standard_normal(len(t))
    return synthetic_log(log_id, v_av2, v_hv, dt_s=MODEL.dt_s)


@pytest.fixture(scope="module")
def predictors():
    return {"exact": constant_predictor("exact", 0.4), "sparse": constant_predictor("sparse", 0.3)}


@pytest.fixture(scope="module")
def evaluate_params():
    return stage_params(load_config(ROOT / "workflow" / "config.yaml"), "reference", "evaluate")


# --- RMSE ------------------------------------------------------------------------------------

def test_predictions_add_the_gp_mean_at_the_previous_measured_sample(predictors):
    log = hv_log("1_BB", 0)
    prediction = evaluate.predict_log(MODEL, predictors, log)
    np.testing.assert_allclose(prediction.arx_mps, free_run(MODEL, log["v_av2"]))
    np.testing.assert_allclose(prediction.prediction("gp_arx"), prediction.arx_mps + 0.4)
    np.testing.assert_allclose(prediction.prediction("sparse_gp_arx"), prediction.arx_mps + 0.3)
    np.testing.assert_array_equal(prediction.inputs[1:, 0], log["v_hv"][:-1])
    np.testing.assert_array_equal(prediction.inputs[1:, 1], log["v_av2"][:-1])
    np.testing.assert_array_equal(prediction.inputs[0], [0.0, 0.0])
    # the band's variance is that of a new observation: latent (0 here) plus noise
    np.testing.assert_allclose(prediction.gp_var_m2ps2["exact"], 0.25, atol=1e-9)


def test_rmse_table_rows_and_mean(predictors):
    predictions = [evaluate.predict_log(MODEL, predictors, hv_log(i, s))
                   for s, i in enumerate(TEST_LOGS)]
    table = evaluate.rmse_table(predictions)
    assert list(table.columns) == ["model", "dataset", "rmse"]
    assert list(zip(table["model"], table["dataset"])) == [
        (m, d) for m in ("arx", "gp_arx", "sparse_gp_arx") for d in (*TEST_LOGS, "mean")]
    values = table.set_index(["model", "dataset"])["rmse"]
    for p in predictions:
        assert values["gp_arx", p.log_id] == pytest.approx(
            rmse(p.arx_mps + 0.4, p.v_hv_mps), rel=1e-6)
    for model in ("arx", "gp_arx", "sparse_gp_arx"):
        per_log = [values[model, i] for i in TEST_LOGS]
        assert values[model, "mean"] == pytest.approx(np.mean(per_log))
    # the HV is ARX + 0.4 + noise: the exact correction is right, the sparse one nearly so
    assert values["gp_arx", "mean"] < values["sparse_gp_arx", "mean"] < values["arx", "mean"]


def following_models() -> FollowingModels:
    """The pooled car-following models as the evaluation reads them; the IDM's GP adds 0.2."""
    params = stage_params(load_config(ROOT / "workflow" / "config.yaml"), "reference",
                          "car_following")
    return FollowingModels(
        CarFollowingSettings.from_params(params),
        {"idm": IdmParameters(25.0, 1.2, 3.0, 1.5, 2.0),
         "gipps": GippsParameters(2.0, 3.0, 3.0, 25.0, 2.0)},
        constant_predictor("exact", 0.2))


@pytest.mark.parametrize("scoring", ["pipeline", "published"])
def test_car_following_rows_follow_the_arx_rows_which_stay_as_they_were(predictors, scoring):
    logs = [hv_log(i, s) for s, i in enumerate(TEST_LOGS)]
    alone = evaluate.rmse_table([evaluate.predict_log(MODEL, predictors, log, scoring)
                                 for log in logs])
    predictions = [evaluate.predict_log(MODEL, predictors, log, scoring, following_models())
                   for log in logs]
    table = evaluate.rmse_table(predictions)
    assert list(zip(table["model"], table["dataset"])) == [
        (m, d) for m in RMSE_MODELS for d in (*TEST_LOGS, "mean")]
    pd.testing.assert_frame_equal(table.iloc[:len(alone)], alone)
    for p in predictions:       # the same samples, the IDM's GP added at each
        assert len(p.prediction("idm")) == len(p.v_hv_mps) == len(p.prediction("gipps"))
        np.testing.assert_allclose(p.prediction("idm_gp"), p.prediction("idm") + 0.2)
    spacing = spacing_table(list(TEST_LOGS), [p.following for p in predictions])
    assert list(spacing.columns) == list(SPACING_RMSE_COLUMNS)
    assert list(zip(spacing["model"], spacing["dataset"])) == [
        (m, d) for m in SPACING_RMSE_MODELS for d in (*TEST_LOGS, "mean")]
    assert (spacing["rmse_m"] >= 0).all()


def test_arx_rows_equal_the_identification_stage(predictors):
    logs = [hv_log(i, s) for s, i in enumerate(TEST_LOGS)]
    table = evaluate.rmse_table([evaluate.predict_log(MODEL, predictors, log) for log in logs])
    identified = identify_rmse_table(MODEL, logs)
    evaluate.check_arx_rows(table, identified, "arx_rmse.csv")
    stale = identified.assign(rmse=identified["rmse"] + 1e-3)
    with pytest.raises(evaluate.EvaluationError, match=r"arx_rmse\.csv: ARX RMSE differs"):
        evaluate.check_arx_rows(table, stale, "arx_rmse.csv")
    with pytest.raises(evaluate.EvaluationError, match="datasets"):
        evaluate.check_arx_rows(table, identified.iloc[1:], "arx_rmse.csv")


def test_improvement_over_arx_is_one_minus_the_mean_rmse_ratio():
    rmse = pd.DataFrame({"model": ["arx", "arx", "gp_arx", "gp_arx", "sparse_gp_arx"],
                         "dataset": ["1_BB", "mean", "1_BB", "mean", "mean"],
                         "rmse": [9.0, 2.0, 9.0, 1.5, 2.2]})
    gain = evaluate.improvement_over_arx(rmse)
    assert gain == pytest.approx({"gp_arx": 0.25, "sparse_gp_arx": -0.1})
    assert evaluate.improvement_over_arx(rmse[rmse["model"] != "sparse_gp_arx"]) is None


# --- timing ----------------------------------------------------------------------------------

def test_timing_table_has_every_model_and_size(predictors):
    inputs = np.random.default_rng(0).uniform(0, 20, size=(50, 2))
    timing = {"points": [1, 7], "calls": 150, "warmup_calls": 5, "rounds": 3, "seed": 0,
              "paths": ["numpy", "controller"]}
    table = evaluate.timing_table(predictors, inputs, timing)
    assert list(table.columns) == ["model", "points", "seconds_per_call", "path"]
    assert list(zip(table["model"], table["points"], table["path"])) == [
        ("exact", 1, "numpy"), ("exact", 7, "numpy"), ("sparse", 1, "numpy"),
        ("sparse", 1, "controller"), ("sparse", 7, "numpy"), ("sparse", 7, "controller")]
    assert (table["seconds_per_call"] > 0).all()


def test_exact_sparse_time_ratio_per_point_count_on_the_numpy_path():
    timing = pd.DataFrame(
        [("exact", 7, 6e-3, "numpy"), ("sparse", 7, 2e-3, "numpy"), ("exact", 1, 4e-4, "numpy"),
         ("sparse", 1, 1e-4, "numpy"), ("sparse", 1, 1e-6, "controller"),
         ("exact", 30, 1e-2, "numpy")],
        columns=["model", "points", "seconds_per_call", "path"])
    ratios = evaluate.exact_sparse_time_ratios(timing)
    assert list(ratios) == [1, 7]  # increasing points; 30 has no sparse row
    assert ratios == pytest.approx({1: 4.0, 7: 3.0})


def test_controller_path_computes_what_the_predictor_does(predictors):
    """The timed controller path evaluates the same GP (it is not a stand-in)."""
    sparse = predictors["sparse"]
    x = np.random.default_rng(1).uniform(0, 20, size=(7, 2))
    function = evaluate.gp_batch_function(sparse, 7)
    out = np.asarray(function(x[:, 0], x[:, 1])).ravel()
    mean, var = sparse.predict(x)
    np.testing.assert_allclose(out, np.concatenate([mean, var]), atol=1e-10)
    evaluate.controller_gp_call(sparse, 7)(x)          # runs on a (points, 2) query


def test_timing_makes_the_configured_number_of_calls_whatever_the_clock(predictors,
                                                                         monkeypatch):
    """The clock measures the calls but never decides how many run (no time budget), so the
    table's rows are the same on every machine: here each call seems to take an hour."""
    pool = evaluate.query_pool(np.zeros((10, 2)), 7, 4, 0)
    assert [x.shape for x in pool] == [(7, 2)] * 4
    clock = iter(np.arange(0.0, 1e7, 3600.0))
    monkeypatch.setattr(evaluate.time, "perf_counter", lambda: float(next(clock)))
    times = evaluate.call_times(predictors["exact"].predict, pool, 300, 2)
    assert len(times) == 300 and (times == 3600.0).all()


def test_numpy_path_alone_compiles_nothing(predictors, monkeypatch, capsys):
    """A split's smoke timing (paths: numpy) builds no CasADi function; each case makes
    ``calls`` calls, rounded up to whole rounds."""
    def no_casadi(*args):
        raise AssertionError("the controller path was built")

    monkeypatch.setattr(evaluate, "controller_gp_call", no_casadi)
    timing = {"points": [1, 7], "calls": 10, "warmup_calls": 0, "rounds": 3, "seed": 0,
              "paths": ["numpy"]}
    table = evaluate.timing_table(predictors, np.zeros((5, 2)), timing)
    assert list(zip(table["model"], table["points"], table["path"])) == [
        ("exact", 1, "numpy"), ("exact", 7, "numpy"), ("sparse", 1, "numpy"),
        ("sparse", 7, "numpy")]
    assert capsys.readouterr().out.count("over 12 calls in 3 round(s)") == 4
    with pytest.raises(evaluate.EvaluationError, match=r"'timing\.paths'"):
        evaluate.timing_cases(predictors, [1], ("numba",))


def test_the_stage_loads_casadi_only_to_time_the_controller_path():
    """A split's evaluation times the numpy path only: importing the stage loads no CasADi
    (nor torch: only the exported predictors are used)."""
    import subprocess
    import sys

    code = ("import sys, mixedplatoon.models.evaluate; "
            "sys.exit(any(m in sys.modules for m in ('casadi', 'torch')))")
    assert subprocess.run([sys.executable, "-c", code], check=False).returncode == 0


# --- figures ---------------------------------------------------------------------------------

def test_figures_are_cropped_as_savefig_tight_crops_them(tmp_path, predictors, monkeypatch):
    """save_figure finds the tight box once for both files; the PNG is byte for byte what
    savefig(bbox_inches="tight") writes, and the PDF has the same page size to a point."""
    import matplotlib.pyplot as plt

    from mixedplatoon.core import plotting

    p = evaluate.predict_log(MODEL, predictors, hv_log("1_BB", 0))
    figures = []
    with monkeypatch.context() as patched:
        patched.setattr(plotting, "save_figure", lambda fig, stem: figures.append(fig) or [])
        evaluate.plot_log(p, evaluate.rmse_table([p]), 2.0, tmp_path / "unused")
    fig = figures[0]
    for ext in ("png", "pdf"):
        fig.savefig(tmp_path / f"tight.{ext}", dpi=plotting.PNG_DPI, bbox_inches="tight")
    plotting.save_figure(fig, tmp_path / "ours")
    assert (tmp_path / "ours.png").read_bytes() == (tmp_path / "tight.png").read_bytes()
    assert not plt.fignum_exists(fig.number)
    sizes = []
    for name in ("tight.pdf", "ours.pdf"):
        box = (tmp_path / name).read_bytes().split(b"/MediaBox [")[1].split(b"]")[0]
        sizes.append([float(v) for v in box.split()])
    np.testing.assert_allclose(sizes[0], sizes[1], atol=1.0)


# --- command line ----------------------------------------------------------------------------

@pytest.fixture
def stage_inputs(tmp_path, predictors, evaluate_params):
    """A dataset folder, arx.json, identify's arx_rmse.csv (scored as the evaluation scores)
    and two exported predictors."""
    data = tmp_path / "data"
    data.mkdir()
    logs = {log_id: hv_log(log_id, s) for s, log_id in enumerate(("1_AA", *TEST_LOGS))}
    for log in logs.values():
        write_log(log, data / f"{log.log_id}.csv")
    write_description(DatasetDescription("synthetic", ("1_AA",), TEST_LOGS), data)
    (tmp_path / "arx.json").write_text(json.dumps(MODEL.to_json()))
    identify_rmse_table(MODEL, [logs[i] for i in TEST_LOGS], evaluate_params["scoring"]).to_csv(
        tmp_path / "arx_rmse.csv", index=False, float_format="%.6f")
    for kind, predictor in predictors.items():
        predictor.to_npz(tmp_path / f"{kind}.npz")
    return tmp_path


def run_cli(work: Path, params: dict) -> int:
    return evaluate.main([
        "--dataset", str(work / "data"), "--arx", str(work / "arx.json"),
        "--arx-rmse", str(work / "arx_rmse.csv"), "--gp-exact", str(work / "exact.npz"),
        "--gp-sparse", str(work / "sparse.npz"), "--params", json.dumps(params),
        "--tables-dir", str(work / "tables"), "--fig-dir", str(work / "figures"),
        "--manifest-dir", str(work / "evaluate"),
    ])


def quick(params: dict, **changes) -> dict:
    params = json.loads(json.dumps(params))
    params["timing"].update(calls=120, warmup_calls=5, rounds=2)
    params.update(changes)
    return params


def test_cli_writes_tables_figures_and_manifest(stage_inputs, evaluate_params):
    assert run_cli(stage_inputs, quick(evaluate_params, comparison_log="2_BB")) == 0
    table = pd.read_csv(stage_inputs / "tables/rmse.csv")
    identified = pd.read_csv(stage_inputs / "arx_rmse.csv")
    arx_rows = table[table["model"] == "arx"]
    assert list(arx_rows["dataset"]) == list(identified["dataset"])
    assert list(arx_rows["rmse"]) == list(identified["rmse"])          # same 6-decimal values
    timing = pd.read_csv(stage_inputs / "tables/gp_timing.csv")
    assert list(timing.columns) == ["model", "points", "seconds_per_call", "path"]
    assert set(zip(timing["model"], timing["points"])) == {
        (m, p) for m in ("exact", "sparse") for p in evaluate_params["timing"]["points"]}
    names = [f"gp_arx_{i}" for i in TEST_LOGS] + ["gp_sparse_vs_exact"]
    for name in names:
        for ext in ("png", "pdf"):
            assert (stage_inputs / "figures" / f"{name}.{ext}").stat().st_size > 0
    manifest = json.loads((stage_inputs / "evaluate/manifest.json").read_text())
    assert manifest["stage"] == "evaluate"
    assert str(stage_inputs / "tables/gp_timing.csv") in manifest["outputs"]


def test_cli_refuses_a_comparison_log_that_is_not_a_test_log(stage_inputs, evaluate_params,
                                                            capsys):
    assert run_cli(stage_inputs, quick(evaluate_params, comparison_log="1_AA")) == 2
    assert "'comparison_log': '1_AA' is not a test log" in capsys.readouterr().err
    assert not (stage_inputs / "tables").exists()


def test_cli_refuses_a_predictor_of_the_wrong_kind(stage_inputs, evaluate_params, capsys):
    constant_predictor("exact", 0.3).to_npz(stage_inputs / "sparse.npz")
    assert run_cli(stage_inputs, quick(evaluate_params, comparison_log="2_BB")) == 2
    assert "kind 'exact', expected 'sparse'" in capsys.readouterr().err


def test_cli_refuses_stale_identify_rmse(stage_inputs, evaluate_params, capsys):
    table = pd.read_csv(stage_inputs / "arx_rmse.csv")
    table.assign(rmse=table["rmse"] * 1.01).to_csv(stage_inputs / "arx_rmse.csv", index=False)
    assert run_cli(stage_inputs, quick(evaluate_params, comparison_log="2_BB")) == 2
    assert "ARX RMSE differs" in capsys.readouterr().err
    assert not (stage_inputs / "tables").exists()
