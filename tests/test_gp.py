"""Stage gp: residual data (eq. 4), exact and sparse GP training, the exported predictors."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from scipy.stats import multivariate_normal

from conftest import ROOT, synthetic_log
from mixedplatoon.core.config import load_config, stage_params
from mixedplatoon.data.logs import DatasetDescription, read_dataset, write_description, write_log
from mixedplatoon.models import gp
from mixedplatoon.models.arx import ArxModel, TransferFunction, discretise, free_run
from mixedplatoon.models.gp_data import Hyperparameters, check_training_data, log_box
from mixedplatoon.models.gp_exact import _ExactObjective, exact_nlml, fit_exact
from mixedplatoon.models.gp_export import export_exact, export_sparse
from mixedplatoon.models.gp_predict import (
    GPPredictor,
    check_gp_batch,
    gp_batch_function,
    lagged_inputs,
)
from mixedplatoon.models.gp_reference import (
    exact_gpytorch_model,
    gpytorch_nlml,
    gpytorch_posterior,
    model_hyperparameters,
    sparse_gpytorch_model,
)
from mixedplatoon.models.gp_settings import ExactSettings, SparseSettings
from mixedplatoon.models.gp_sparse import fit_sparse, initial_inducing_points, sparse_objective
from mixedplatoon.models.scoring import GPTrainingError, residual_data, scored_log

HYPER = Hyperparameters(lengthscales=(2.5, 4.0), outputscale=1.7, noise_variance=0.04)
#: Relative agreement of the exported predictors with GPyTorch (the issue's 1e-8).
RTOL = 1e-8


def exact_settings(params: dict) -> ExactSettings:
    """The record of the stage parameters' ``exact`` part."""
    return ExactSettings.from_params(params["exact"])


def sparse_settings(params: dict) -> SparseSettings:
    """The record of the stage parameters' ``sparse`` part."""
    return SparseSettings.from_params(params["sparse"])


def smooth_function(a: np.ndarray) -> np.ndarray:
    """A known smooth g(v_H, v_AV2) for the recovery tests."""
    return np.sin(a[:, 0] / 3.0) + 0.5 * np.cos(a[:, 1] / 4.0)


def synthetic_residuals(n: int, seed: int = 0, noise_std: float = 0.1):
    rng = np.random.default_rng(seed)
    inputs = rng.uniform(0.0, 20.0, size=(n, 2))
    return inputs, smooth_function(inputs) + noise_std * rng.standard_normal(n)


@pytest.fixture(autouse=True, scope="module")
def one_torch_thread():
    """As the stage runs (params key 'threads'): small torch ops are much slower with more
    threads on a shared machine."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture(scope="module")
def gp_params():
    """The consistent variant's gp parameters: the ML-II GPs of eq. (5)-(7) (the reference
    variant's calibrated plant GP is tested in :func:`test_cli_exports_the_calibrated_plant`)."""
    return stage_params(load_config(ROOT / "workflow" / "config.yaml"), "consistent", "gp")


@pytest.fixture(scope="module")
def small_params(gp_params):
    """The configured settings with fewer restarts and iterations: quick, same code paths."""
    params = json.loads(json.dumps(gp_params))
    params["exact"]["screen_stride"] = 2
    params["sparse"].update(restarts=2, max_iterations=150, n_inducing=12)
    return params


@pytest.fixture(scope="module")
def data():
    return synthetic_residuals(200)


def random_points(n=60, seed=1):
    return np.random.default_rng(seed).uniform(-3.0, 23.0, size=(n, 2))


def assert_matches(predicted, reference):
    """Mean and variance agree to RTOL relative (absolute floor far below it)."""
    for got, ref in zip(predicted, reference):
        np.testing.assert_allclose(got, ref, rtol=RTOL, atol=1e-12 * np.max(np.abs(ref)))


# --- residual data ---------------------------------------------------------------------------

def test_lagged_inputs_are_the_previous_samples_with_a_zero_history():
    inputs = lagged_inputs(np.array([1.0, 2.0, 3.0]), np.array([4.0, 5.0, 6.0]))
    np.testing.assert_array_equal(inputs, [[0.0, 0.0], [1.0, 4.0], [2.0, 5.0]])


def test_residuals_are_what_the_free_running_arx_misses():
    model = discretise(TransferFunction(1.0, 2.0, 3.0, 0.7, 0.3), 0.1)
    t = 0.1 * np.arange(300)
    v_av2 = 10.0 + 5.0 * np.sin(t / 4.0)
    arx = free_run(model, v_av2)
    offset = 0.3 * np.cos(t)
    inputs, targets = scored_log(model, synthetic_log("1_AA", v_av2, arx + offset),
                                 "pipeline").residuals()
    np.testing.assert_allclose(targets, offset[1:], atol=1e-9)
    np.testing.assert_allclose(inputs[:, 0], (arx + offset)[:-1], atol=1e-9)
    np.testing.assert_allclose(inputs[:, 1], v_av2[:-1], atol=1e-9)


def test_residual_data_concatenates_the_logs_then_takes_every_stride_th_point():
    model = ArxModel(0.1, (0.0, 0.0, 0.0, 0.0), (1.0, 0.0, 0.0, 0.0))   # v[k] = u[k-1]
    logs = [synthetic_log(f"{s}_AA", np.full(41, float(s)), np.arange(41.0)) for s in (1, 2)]
    data = residual_data(model, logs, 5)
    parts = [scored_log(model, log, "pipeline").residuals() for log in logs]
    every = np.concatenate([p[1] for p in parts])
    assert data.n_points == len(range(0, 80, 5))
    np.testing.assert_array_equal(data.targets_mps, every[::5])
    assert data.log_ids == ("1_AA", "2_AA")
    with pytest.raises(GPTrainingError, match="stride"):
        residual_data(model, logs, 0)


def test_training_set_with_a_nan_is_refused_naming_row_and_column(data, small_params):
    inputs, targets = data[0].copy(), data[1].copy()
    inputs[3, 1] = np.nan
    with pytest.raises(GPTrainingError, match=r"row 3, column 'v_av2_prev_mps'.*finite"):
        check_training_data(inputs, targets, 10)
    with pytest.raises(GPTrainingError, match="finite"):
        fit_exact(inputs, targets, exact_settings(small_params))
    targets[7] = np.inf
    with pytest.raises(GPTrainingError, match=r"row 7, column 'target'"):
        check_training_data(data[0], targets, 10)


def test_too_few_training_points_are_refused(data, small_params):
    with pytest.raises(GPTrainingError, match=r"5 point\(s\); expected at least 50.*min_points"):
        check_training_data(data[0][:5], data[1][:5], 50)
    with pytest.raises(GPTrainingError, match="at least 13"):
        fit_sparse(data[0][:12], data[1][:12], HYPER, sparse_settings(small_params), 0)


def test_malformed_training_set_is_refused(data):
    with pytest.raises(GPTrainingError, match="same n"):
        check_training_data(data[0], data[1][:-1], 10)


# --- objectives ------------------------------------------------------------------------------

def test_exact_objective_is_gpytorch_marginal_likelihood_with_its_gradient(data):
    inputs, targets = data
    model = exact_gpytorch_model(inputs, targets, HYPER)
    assert exact_nlml(inputs, targets, HYPER) == pytest.approx(gpytorch_nlml(model),
                                                                   rel=1e-10)
    objective = _ExactObjective(inputs, targets)
    theta = HYPER.to_log()
    _, grad = objective(theta)
    for j in range(len(theta)):
        step = np.zeros_like(theta)
        step[j] = 1e-6
        numeric = (objective(theta + step)[0] - objective(theta - step)[0]) / 2e-6
        assert grad[j] == pytest.approx(numeric, rel=1e-5, abs=1e-6), j


def test_vfe_objective_is_gpytorch_sgpr_objective(data):
    inputs, targets = data
    inducing = inputs[::20] + 0.1
    model = sparse_gpytorch_model(inputs, targets, HYPER, inducing)
    value = sparse_objective(inputs, targets, inducing, HYPER, "vfe")
    assert value == pytest.approx(gpytorch_nlml(model), rel=1e-10)


def test_fitc_objective_is_the_fitc_log_likelihood(data):
    inputs, targets = data
    inducing = inputs[::20] + 0.1

    def kernel(a, b):
        diff = (a[:, None, :] - b[None, :, :]) / np.array(HYPER.lengthscales)
        return HYPER.outputscale * np.exp(-0.5 * (diff**2).sum(-1))

    kuf = kernel(inducing, inputs)
    q = kuf.T @ np.linalg.solve(kernel(inducing, inducing), kuf)
    cov = q + np.diag(HYPER.outputscale - np.diag(q) + HYPER.noise_variance)
    expected = -multivariate_normal(np.zeros(len(targets)), cov).logpdf(targets)
    value = sparse_objective(inputs, targets, inducing, HYPER, "fitc")
    assert value == pytest.approx(expected, rel=1e-9)
    with pytest.raises(GPTrainingError, match=r"sparse\.method"):
        sparse_objective(inputs, targets, inducing, HYPER, "dtc")


# --- exported predictors ---------------------------------------------------------------------

def test_exported_exact_predictor_matches_the_gpytorch_posterior(data):
    inputs, targets = data
    model = exact_gpytorch_model(inputs, targets, HYPER)
    predictor = export_exact(inputs, targets, model_hyperparameters(model))
    points = random_points()
    assert_matches(predictor.predict(points), gpytorch_posterior(model, points))
    assert predictor.kind == "exact" and predictor.n_points == len(targets)


def test_exported_sparse_predictor_matches_the_gpytorch_posterior(data, small_params):
    inputs, targets = data
    fit = fit_sparse(inputs, targets, HYPER, sparse_settings(small_params), 0)
    model = sparse_gpytorch_model(inputs, targets, fit.hyper, fit.inducing_points)
    predictor = export_sparse(inputs, targets, model_hyperparameters(model),
                                 fit.inducing_points)
    points = random_points()
    assert_matches(predictor.predict(points), gpytorch_posterior(model, points))
    assert predictor.kind == "sparse" and predictor.n_points == 12


def test_predictor_survives_npz_and_one_point_calls_equal_batch_calls(data, tmp_path):
    predictor = export_sparse(*data, HYPER, data[0][::25])
    predictor.to_npz(tmp_path / "sparse.npz")
    loaded = GPPredictor.from_npz(tmp_path / "sparse.npz")
    points = random_points(7)
    batch = loaded.predict(points, include_noise=True)
    np.testing.assert_array_equal(batch[0], predictor.predict(points, include_noise=True)[0])
    for i, point in enumerate(points):
        for x in (point, point[None, :]):
            mean, var = loaded.predict(x, include_noise=True)
            assert mean.shape == var.shape == (1,)
            np.testing.assert_allclose([mean[0], var[0]], [batch[0][i], batch[1][i]], rtol=1e-12)
    latent = loaded.predict(points)[1]
    np.testing.assert_allclose(batch[1] - latent, HYPER.noise_variance, rtol=1e-9)
    with pytest.raises(ValueError, match="shape"):
        loaded.predict(np.zeros((2, 3)))


@pytest.mark.parametrize("kind", ["exact", "sparse"])
@pytest.mark.parametrize("include_noise", [False, True])
def test_numpy_and_casadi_predictors_agree(data, kind, include_noise):
    inputs, targets = data
    predictor = (export_exact(inputs, targets, HYPER) if kind == "exact"
                 else export_sparse(inputs, targets, HYPER, inputs[::20] + 0.1))
    points = random_points(20)
    function = gp_batch_function(predictor, len(points), "variance", include_noise)
    mean, var = predictor.predict(points, include_noise=include_noise)
    out = np.asarray(function(points[:, 0], points[:, 1])).ravel()
    np.testing.assert_allclose(out[:20], mean, rtol=1e-10, atol=1e-13)
    np.testing.assert_allclose(out[20:], var, rtol=1e-10, atol=1e-13)
    assert check_gp_batch(function, predictor, "variance", include_noise) < 1e-8


# --- training --------------------------------------------------------------------------------

def test_training_recovers_a_known_smooth_function(small_params):
    noise_std = 0.1
    inputs, targets = synthetic_residuals(300, seed=2, noise_std=noise_std)
    exact = fit_exact(inputs, targets, exact_settings(small_params))
    assert exact.hyper.noise_variance == pytest.approx(noise_std**2, rel=0.5)
    sparse = fit_sparse(inputs, targets, exact.hyper, sparse_settings(small_params), 0,
                           log_box(inputs, targets, small_params["exact"]["bounds"]))
    grid = np.random.default_rng(3).uniform(1.0, 19.0, size=(400, 2))
    truth = smooth_function(grid)
    for predictor in (export_exact(inputs, targets, exact.hyper),
                      export_sparse(inputs, targets, sparse.hyper, sparse.inducing_points)):
        mean, var = predictor.predict(grid)
        error = mean - truth
        assert np.sqrt(np.mean(error**2)) < noise_std, predictor.kind
        # the truth lies within the 3-sigma band of the latent posterior almost everywhere
        assert np.mean(np.abs(error) < 3 * np.sqrt(var)) > 0.95, predictor.kind


def test_training_with_one_seed_is_repeatable(data, small_params):
    inputs, targets = data
    first = fit_exact(inputs, targets, exact_settings(small_params))
    second = fit_exact(inputs, targets, exact_settings(small_params))
    assert first.hyper == second.hyper and first.nlml == second.nlml
    sparse = [fit_sparse(inputs, targets, first.hyper, sparse_settings(small_params), 7)
              for _ in range(2)]
    assert sparse[0].hyper == sparse[1].hyper
    np.testing.assert_array_equal(sparse[0].inducing_points, sparse[1].inducing_points)
    other = fit_sparse(inputs, targets, first.hyper, sparse_settings(small_params), 8)
    assert not np.array_equal(other.inducing_points, sparse[0].inducing_points)


def test_exact_training_keeps_the_best_start(data, small_params):
    inputs, targets = data
    fit = fit_exact(inputs, targets, exact_settings(small_params))
    assert len(fit.starts) == len(small_params["exact"]["starts"])
    assert fit.nlml <= exact_nlml(inputs, targets, HYPER)
    assert fit.nlml == pytest.approx(exact_nlml(inputs, targets, fit.hyper), rel=1e-12)


def test_sparse_without_refit_keeps_the_given_hyperparameters(data, small_params):
    params = dict(small_params["sparse"], method="fitc", refit_hyperparameters=False,
                  restarts=1, max_iterations=30)
    fit = fit_sparse(*data, HYPER, SparseSettings.from_params(params), 0)
    assert fit.hyper == HYPER and fit.method == "fitc"
    assert fit.objective == pytest.approx(
        sparse_objective(*data, fit.inducing_points, HYPER, "fitc"), rel=1e-12)


def test_initial_inducing_points_are_distinct_training_inputs(data):
    points = np.unique(data[0], axis=0)
    chosen = initial_inducing_points(points, 20, np.random.default_rng(0))
    assert len(np.unique(chosen, axis=0)) == 20
    assert all((points == row).all(axis=1).any() for row in chosen)
    with pytest.raises(GPTrainingError, match="distinct"):
        initial_inducing_points(np.zeros((30, 2)), 3, np.random.default_rng(0))


# --- command line ----------------------------------------------------------------------------

def synthetic_dataset(folder: Path, model: ArxModel, n_samples: int = 400) -> Path:
    """Two train logs and one test log: the HV is the ARX plus a smooth function of a_{k-1}
    plus noise."""
    folder.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(5)
    for s, log_id in enumerate(("1_AA", "2_AA", "1_BB")):
        t = model.dt_s * np.arange(n_samples)
        v_av2 = 12.0 + 6.0 * np.sin(t / (5.0 + s)) + 2.0 * np.sin(t / 1.7)
        arx = free_run(model, v_av2)
        v_hv = arx.copy()
        for k in range(1, n_samples):
            v_hv[k] = arx[k] + 0.5 * np.sin(v_hv[k - 1] / 3.0) + 0.1 * rng.standard_normal()
        write_log(synthetic_log(log_id, v_av2, v_hv, dt_s=model.dt_s), folder / f"{log_id}.csv")
    write_description(DatasetDescription("synthetic", ("1_AA", "2_AA"), ("1_BB",)), folder)
    return folder


@pytest.fixture(scope="module")
def arx_file(tmp_path_factory):
    folder = tmp_path_factory.mktemp("arx")
    model = discretise(TransferFunction(1.0, 2.0, 3.0, 0.7, 0.3), 0.25)
    (folder / "arx.json").write_text(json.dumps(model.to_json()))
    return folder / "arx.json", model


def test_cli_trains_exports_and_records(tmp_path, arx_file, small_params):
    arx_path, model = arx_file
    dataset = synthetic_dataset(tmp_path / "data", model)
    params = dict(small_params, stride=2, check_points=50)
    out = tmp_path / "gp"
    assert gp.main(["--dataset", str(dataset), "--arx", str(arx_path),
                    "--params", json.dumps(params), "--out-dir", str(out)]) == 0
    summary = json.loads((out / "training.json").read_text())
    assert summary["n_points"] == (2 * 399 + 1) // 2
    for kind in ("exact", "sparse"):
        assert set(summary[kind]) >= {"hyperparameters", "nlml", "n_points", "training_seconds"}
        assert GPPredictor.from_npz(out / f"{kind}.npz").kind == kind
        assert max(summary["export_check"]["max_relative_error"][kind].values()) < 1e-8
    assert summary["exact"]["nlml"] == pytest.approx(summary["exact"]["nlml_gpytorch"], rel=1e-6)
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["stage"] == "gp" and str(out / "exact.npz") in manifest["outputs"]
    residuals = np.load(out / "residuals.npz")
    assert residuals["inputs"].shape == (summary["n_points"], 2)


def test_cli_exports_the_calibrated_plant(tmp_path, arx_file, small_params):
    """exact.hyperparameters 'calibrated': the exact export is the constant-mean isotropic GP of
    the calibration record, the sparse GP approximates it (same offset); without the record
    the stage refuses to run."""
    from mixedplatoon.models import constant_mean_gp as cmgp

    arx_path, model = arx_file
    dataset = synthetic_dataset(tmp_path / "data", model)
    params = json.loads(json.dumps(dict(small_params, stride=2, check_points=50,
                                        scoring="published")))
    params["exact"]["hyperparameters"] = "calibrated"
    params["sparse"].update(method="fitc", refit_hyperparameters=False)
    _, logs = read_dataset(dataset)
    description = json.loads((dataset / "dataset.json").read_text())
    data = residual_data(model, [logs[i] for i in description["train"]], 2, "published")
    ls, ratio = 3.0, 0.4
    beta, _ = cmgp.constant_mean_gp_weights(data.inputs, data.targets_mps, ls, ratio)
    record = {"lengthscale": ls, "noise_to_signal": ratio, "beta": beta,
              "outputscale": cmgp.profiled_outputscale(data.inputs, data.targets_mps, ls, ratio),
              "training_logs": description["train"]}
    (tmp_path / "cal.json").write_text(json.dumps(record))
    out = tmp_path / "gp"
    args = ["--dataset", str(dataset), "--arx", str(arx_path), "--params", json.dumps(params),
            "--out-dir", str(out)]
    assert gp.main(args) == 2 and not out.exists()
    assert gp.main([*args, "--calibration", str(tmp_path / "cal.json")]) == 0
    exact = GPPredictor.from_npz(out / "exact.npz")
    sparse = GPPredictor.from_npz(out / "sparse.npz")
    assert exact.mean_offset == pytest.approx(beta) == sparse.mean_offset
    np.testing.assert_allclose(exact.lengthscales, [ls, ls])
    q = data.inputs[::40]
    np.testing.assert_allclose(exact.predict(q)[0], cmgp.constant_mean_gp_mean(
        data.inputs, data.targets_mps, ls, ratio, q), atol=1e-9)
    np.testing.assert_allclose(sparse.lengthscales, [ls, ls])       # hyperparameters kept
    summary = json.loads((out / "training.json").read_text())
    assert "calibrated" in summary["exact"]["model"]
    assert str(tmp_path / "cal.json") in json.loads((out / "manifest.json").read_text())["inputs"]


def test_cli_refuses_too_few_points_and_writes_nothing(tmp_path, arx_file, small_params,
                                                      capsys):
    arx_path, model = arx_file
    dataset = synthetic_dataset(tmp_path / "data", model, n_samples=40)
    params = dict(small_params, stride=5, min_points=50)
    out = tmp_path / "gp"
    assert gp.main(["--dataset", str(dataset), "--arx", str(arx_path),
                    "--params", json.dumps(params), "--out-dir", str(out)]) == 2
    assert "expected at least 50" in capsys.readouterr().err
    assert not out.exists() or not any(out.iterdir())


def test_cli_refuses_a_missing_arx_model(tmp_path, small_params, capsys):
    assert gp.main(["--dataset", str(tmp_path), "--arx", str(tmp_path / "arx.json"),
                    "--params", json.dumps(small_params), "--out-dir", str(tmp_path / "o")]) == 2
    assert "ARX model not found" in capsys.readouterr().err


# --- the real data (G1.mat) ------------------------------------------------------------------

@pytest.fixture(scope="module")
def g1_logs(g1_mat: Path):
    from mixedplatoon.data.ingest import logs_from_mat

    return {log.log_id: log for log in logs_from_mat(g1_mat)}


def test_reference_residual_data_has_the_authors_2150_points(g1_logs, gp_params):
    config = load_config(ROOT / "workflow" / "config.yaml")
    train = config["dataset"]["train"]
    model = discretise(TransferFunction(1.0, 6.96, 4.76, 0.65, 0.512), 0.1)
    data = residual_data(model, [g1_logs[i] for i in train], gp_params["stride"])
    assert data.n_points == pytest.approx(2150, abs=10)
    check_training_data(data.inputs, data.targets_mps, gp_params["min_points"])


def test_gp_on_the_consistent_variant_beats_the_arx_on_every_test_log(g1_logs):
    config = load_config(ROOT / "workflow" / "config.yaml")
    params = stage_params(config, "consistent", "gp")
    torch.manual_seed(params["seed"])
    model = discretise(TransferFunction(1.03, 4.8, 4.0, 0.65, 0.46), 0.25)
    data = residual_data(model, [g1_logs[i] for i in config["dataset"]["train"]],
                            params["stride"])
    exact = fit_exact(data.inputs, data.targets_mps, exact_settings(params))
    predictor = export_exact(data.inputs, data.targets_mps, exact.hyper)
    from mixedplatoon.models.evaluate import predict_log, rmse_table

    table = rmse_table([predict_log(model, {"exact": predictor, "sparse": predictor},
                                    g1_logs[i]) for i in config["dataset"]["test"]])
    rmse = table.set_index(["model", "dataset"])["rmse"]
    for log_id in [*config["dataset"]["test"], "mean"]:
        assert rmse["gp_arx", log_id] < rmse["arx", log_id], log_id
