"""Calibration of the authors' plant GP from their published closed-loop runs (REFERENCE.md 4)."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest
import scipy.io
from scipy.stats import multivariate_normal

from conftest import ROOT, synthetic_log
from mixedplatoon.core.config import load_config
from mixedplatoon.core.kernels import se_kernel, squared_distances
from mixedplatoon.core.provenance import sha256_of
from mixedplatoon.models import constant_mean_gp as cmgp
from mixedplatoon.models.arx import TransferFunction, discretise, free_run
from mixedplatoon.models.scoring import residual_data
from mixedplatoon.studies import calibration as cal

#: The published runs' files and pinned checksums, as the pipeline reads them.
PUBLISHED_RUNS = load_config(ROOT / "workflow/config.yaml")["published_runs"]

#: The authors' identified transfer function (REFERENCE.md sec. 2): an input, not a result.
AUTHORS_TF = TransferFunction(K=1.0, Tz=6.96, Tw=4.76, gamma=0.65, Td=0.512)
def unit_kernel(a, b, lengthscale):
    """The unit-variance isotropic SE kernel ``exp(-0.5 |a_i - b_j|^2 / l^2)``, (n, m)."""
    return se_kernel(squared_distances(a, b) / lengthscale**2)


@pytest.fixture(autouse=True, scope="module")
def one_blas_thread():
    """One BLAS thread if threadpoolctl is there: on a shared 2-core machine two OpenBLAS
    threads make the Cholesky factorisations several times slower and erratic."""
    try:
        from threadpoolctl import threadpool_limits
    except ImportError:
        yield
        return
    with threadpool_limits(limits=1, user_api="blas"):
        yield


#: The known GP of the synthetic runs.
TRUE_LENGTHSCALE_MPS = 2.5
TRUE_NOISE_TO_SIGNAL = 0.3


def _training_data(n: int = 150, seed: int = 0):
    rng = np.random.default_rng(seed)
    X = rng.uniform(0.0, 20.0, size=(n, 2))
    y = 0.6 + np.sin(X[:, 0] / 3.0) - 0.4 * np.cos(X[:, 1] / 2.0) + 0.2 * rng.standard_normal(n)
    return X, y


def _synthetic_run_arrays(X, y, lengthscale, noise_to_signal) -> dict[str, np.ndarray]:
    """A published-run-shaped closed loop whose plant is the constant-mean GP on (X, y)."""
    k = np.arange(cal.STATE_ROWS)
    av_velocities = np.column_stack([12.0 + 6.0 * np.sin(k / 20.0), 11.0 + 6.0 * np.sin(k / 23.0)])
    h_arx = 8.0 + 9.0 * np.sin(np.arange(cal.STEP_ROWS) / 15.0)     # negative stretches
    h_gp = np.zeros(cal.STEP_ROWS)
    beta, alpha = cmgp.constant_mean_gp_weights(X, y, lengthscale, noise_to_signal)
    for step in range(1, cal.STEP_ROWS):
        query = np.array([[h_gp[step - 1], av_velocities[step - 1, 1]]])
        mu = beta + unit_kernel(query, X, lengthscale) @ alpha
        h_gp[step] = max(0.0, h_arx[step] + mu[0])
    return {
        "AV_positions": np.cumsum(0.25 * av_velocities, axis=0),
        "AV_velocities": av_velocities,
        "AV_accelerations": np.diff(av_velocities, axis=0) / 0.25,
        "H_positions_gp": np.concatenate([[0.0], np.cumsum(0.25 * h_gp)])[:, None],
        "H_velocities_gp": h_gp[:, None],
        "H_velocities": h_arx[:, None],
        "mpc_cost": np.ones((cal.STEP_ROWS, 1)),
        "v_reference": np.full((cal.STATE_ROWS, 1), 20, dtype=np.uint8),   # as in the files
        "ET": np.full((cal.STEP_ROWS, 1), 0.2),
    }


def _write_run(path: Path, arrays: dict) -> str:
    scipy.io.savemat(path, arrays)
    return sha256_of(path)


# --- the GP algebra ---------------------------------------------------------------------------

def test_gls_weights_equal_a_dense_computation():
    X, y = _training_data(60, seed=3)
    lengthscale, ratio = 1.7, 0.05
    diff = X[:, None, :] - X[None, :, :]
    kernel = np.exp(-0.5 * (diff**2).sum(-1) / lengthscale**2)
    inverse = np.linalg.inv(kernel + ratio * np.eye(len(y)))
    ones = np.ones(len(y))
    beta_dense = ones @ inverse @ y / (ones @ inverse @ ones)
    alpha_dense = inverse @ (y - beta_dense)

    beta, alpha = cmgp.constant_mean_gp_weights(X, y, lengthscale, ratio)
    assert beta == pytest.approx(beta_dense, rel=1e-10)
    np.testing.assert_allclose(alpha, alpha_dense, rtol=1e-8, atol=1e-10)
    query = np.array([[0.0, 0.0], [5.0, 7.5], [19.0, 1.0]])
    qdiff = query[:, None, :] - X[None, :, :]
    mean_dense = beta_dense + np.exp(-0.5 * (qdiff**2).sum(-1) / lengthscale**2) @ alpha_dense
    np.testing.assert_allclose(cmgp.constant_mean_gp_mean(X, y, lengthscale, ratio, query),
                               mean_dense, rtol=1e-9, atol=1e-12)
    # sigma_f^2 profiled: (y - beta)' A^-1 (y - beta) / n.
    assert cmgp.profiled_outputscale(X, y, lengthscale, ratio) == pytest.approx(
        (y - beta_dense) @ inverse @ (y - beta_dense) / len(y), rel=1e-10)


def test_analytic_derivatives_match_finite_differences():
    X, y = _training_data(80, seed=4)
    query = _training_data(30, seed=5)[0]
    gp = cmgp.ConstantMeanGP(X, y)
    residuals = cal._MeanResiduals(gp, query, np.zeros(len(query)))
    theta, h = np.log([1.9, 0.2]), 1e-6
    central = np.column_stack([(residuals.residuals(theta + h * e)
                                - residuals.residuals(theta - h * e)) / (2 * h)
                               for e in np.eye(2)])
    np.testing.assert_allclose(residuals.jacobian(theta), central, rtol=1e-5, atol=1e-8)
    _, grad = cmgp._profiled_nlml(gp, theta)
    central = [(cmgp._profiled_nlml(gp, theta + h * e)[0]
                - cmgp._profiled_nlml(gp, theta - h * e)[0]) / (2 * h) for e in np.eye(2)]
    np.testing.assert_allclose(grad, central, rtol=1e-5, atol=1e-6)


def test_ml2_maximises_the_full_marginal_likelihood():
    """The profiled objective is the Gaussian likelihood at (beta, sigma_f^2) profiled, and
    the fit is a maximum of it."""
    X, y = _training_data(120, seed=6)
    fit = cmgp.fit_ml2(X, y, starts=[(1.0, 0.1), (5.0, 1.0)])
    diff = X[:, None, :] - X[None, :, :]

    def log_likelihood(lengthscale, outputscale, noise, beta):
        cov = outputscale * np.exp(-0.5 * (diff**2).sum(-1) / lengthscale**2)
        return multivariate_normal(np.full(len(y), beta), cov + noise * np.eye(len(y))).logpdf(y)

    best = log_likelihood(fit.lengthscale, fit.outputscale, fit.noise_variance, fit.beta)
    assert -fit.nlml == pytest.approx(best, rel=1e-9)
    assert fit.noise_variance == pytest.approx(fit.noise_to_signal * fit.outputscale)
    assert fit.outputscale == pytest.approx(
        cmgp.profiled_outputscale(X, y, fit.lengthscale, fit.noise_to_signal), rel=1e-10)
    for factors in ([1.05, 1, 1, 0], [0.95, 1, 1, 0], [1, 1.05, 1, 0], [1, 1, 0.95, 0],
                    [1, 1, 1.05, 0], [1, 1, 1, 0.02]):
        moved = log_likelihood(fit.lengthscale * factors[0], fit.outputscale * factors[1],
                               fit.noise_variance * factors[2], fit.beta + factors[3])
        assert moved < best


# --- calibration on a synthetic published run -------------------------------------------------

def test_calibration_recovers_a_known_plant_gp(tmp_path):
    X, y = _training_data()
    arrays = _synthetic_run_arrays(X, y, TRUE_LENGTHSCALE_MPS, TRUE_NOISE_TO_SIGNAL)
    path = tmp_path / "synthetic_run.mat"
    run = cal.read_published_run(path, _write_run(path, arrays))
    assert run.v_reference_mps.dtype == np.float64 and run.hv_velocities_gp_mps.shape == (240,)

    inputs, means = cal.implied_gp_means(run)
    h_gp = arrays["H_velocities_gp"][:, 0]
    positive = np.flatnonzero(h_gp[1:] > 0) + 1
    assert 0 < len(means) == len(positive) < cal.STEP_ROWS - 1   # floored steps left out
    fit = cal.fit_to_implied_means(X, y, inputs, means)          # starts away from the truth
    assert fit.n_samples == len(means) and fit.n_training_points == len(y)
    assert fit.lengthscale == pytest.approx(TRUE_LENGTHSCALE_MPS, rel=1e-6)
    assert fit.noise_to_signal == pytest.approx(TRUE_NOISE_TO_SIGNAL, rel=1e-6)
    assert fit.beta == pytest.approx(
        cmgp.constant_mean_gp_weights(X, y, TRUE_LENGTHSCALE_MPS, TRUE_NOISE_TO_SIGNAL)[0],
        rel=1e-8)
    assert fit.rms_mean_error_mps < 1e-9

    ml2 = cmgp.fit_ml2(X, y, starts=[(1.0, 0.1)])
    record = cal.calibration_record(
        fit, ml2, outputscale=cmgp.profiled_outputscale(X, y, fit.lengthscale,
                                                       fit.noise_to_signal),
        sources=[run])
    record = json.loads(json.dumps(record))
    assert record["kernel"] == "isotropic_se_constant_mean"
    for key in ("lengthscale", "noise_to_signal", "beta", "n_samples", "rms_mean_error_mps"):
        assert record[key] == getattr(fit, key)
    assert record["ml2"]["lengthscale"] == ml2.lengthscale
    assert record["sources"] == [{"path": str(path), "sha256": run.sha256}]


# --- refused files ----------------------------------------------------------------------------

def test_doctored_published_files_are_refused(tmp_path):
    arrays = _synthetic_run_arrays(*_training_data(40), 3.0, 0.5)

    path = tmp_path / "good.mat"
    actual = _write_run(path, arrays)
    wrong = "0" * 64
    with pytest.raises(ValueError, match=r"good\.mat") as err:
        cal.read_published_run(path, wrong)
    assert wrong in str(err.value) and actual in str(err.value)

    path = tmp_path / "missing.mat"
    sha = _write_run(path, {k: v for k, v in arrays.items() if k != "ET"})
    with pytest.raises(ValueError, match=r"missing\.mat.*'ET'.*missing.*\(240, 1\)"):
        cal.read_published_run(path, sha)

    path = tmp_path / "short.mat"
    sha = _write_run(path, arrays | {"H_velocities": arrays["H_velocities"][:239]})
    with pytest.raises(ValueError,
                       match=r"short\.mat.*'H_velocities'.*\(239, 1\).*\(240, 1\).*240 rows"):
        cal.read_published_run(path, sha)

    with pytest.raises(FileNotFoundError, match=r"absent\.mat"):
        cal.read_published_run(tmp_path / "absent.mat", sha)


# --- the authors' ARX and training set --------------------------------------------------------

#: The training logs of the authors' GP_training.m, in their concatenation order (REFERENCE.md 3).
AUTHORS_TRAIN_LOGS = ("1_YN", "1_ZH", "2_ZH", "2_RZ", "3_ZH", "3_RZ")


def test_authors_arx_holds_its_first_four_outputs_at_zero():
    model = discretise(AUTHORS_TF, 0.1)
    u = np.linspace(0.0, 20.0, 200) + np.sin(np.arange(200) / 7.0)
    held = free_run(model, u, held_outputs=4)
    assert np.all(held[:4] == 0.0)
    assert np.abs(held - free_run(model, u)).max() > 1e-3      # u[0..2] != 0: they differ
    for k in (4, 5, 150):                                      # the recursion from k = 4
        assert held[k] == pytest.approx(-np.dot(model.c, held[k - 4:k][::-1])
                                        + np.dot(model.b, u[k - 4:k][::-1]), abs=1e-12)
    u[:3] = 0.0                                                # ... and agree when they are 0
    np.testing.assert_allclose(free_run(model, u, held_outputs=4), free_run(model, u),
                               rtol=1e-12, atol=1e-12)


def test_published_training_set_indexing():
    """scoring 'published': the logs at their own samples, k = 1 .. N-2, every 5th row."""
    model = discretise(AUTHORS_TF, 0.1)
    rng = np.random.default_rng(7)
    lengths = dict(zip(AUTHORS_TRAIN_LOGS, (23, 19, 31, 17, 26, 22)))
    logs = [synthetic_log(i, np.abs(rng.normal(10, 3, n)), np.abs(rng.normal(9, 3, n)))
            for i, n in lengths.items()]
    data = residual_data(model, logs, 5, "published")
    X, y = data.inputs, data.targets_mps
    assert len(y) == -(-sum(n - 2 for n in lengths.values()) // 5)
    first = logs[0]
    arx = free_run(model, first["v_av2"], held_outputs=4)
    np.testing.assert_array_equal(X[0], [first["v_hv"][0], first["v_av2"][0]])
    assert y[0] == first["v_hv"][1] - arx[1]
    assert y[1] == first["v_hv"][6] - arx[6]
    np.testing.assert_array_equal(X[1], [first["v_hv"][5], first["v_av2"][5]])


# --- the real published runs ------------------------------------------------------------------

def _published_dir() -> Path:
    candidates = ([Path(os.environ["MIXEDPLATOON_PUBLISHED_DIR"])]
                  if os.environ.get("MIXEDPLATOON_PUBLISHED_DIR") else [])
    candidates.append(ROOT.parent / "shared" / "data" / "published")
    for folder in candidates:
        if all((folder / run["file"]).is_file() for run in PUBLISHED_RUNS.values()):
            return folder
    message = ("published runs not found (set MIXEDPLATOON_PUBLISHED_DIR or place "
               "../shared/data/published)")
    if os.environ.get("CI"):
        pytest.fail(message)
    pytest.skip(message)


def test_real_published_runs_are_reproduced(g1_mat):
    from mixedplatoon.data.ingest import logs_from_mat

    folder = _published_dir()
    runs = [cal.read_published_run(folder / run["file"], run["sha256"])
            for run in PUBLISHED_RUNS.values()]
    parts = [cal.implied_gp_means(run) for run in runs]
    inputs = np.concatenate([p[0] for p in parts])
    means = np.concatenate([p[1] for p in parts])
    assert len(means) == 452

    logs = {log.log_id: log for log in logs_from_mat(g1_mat)}
    model = discretise(AUTHORS_TF, 0.1)
    data = residual_data(model, [logs[i] for i in AUTHORS_TRAIN_LOGS], 5, "published")
    X, y = data.inputs, data.targets_mps
    assert X.shape == (2152, 2)
    fit = cal.fit_to_implied_means(X, y, inputs, means, starts=[(1.0, 0.1)])
    assert fit.n_samples == 452
    assert fit.rms_mean_error_mps <= 1e-6


# --- the calibrated GP as the pipeline exports it ---------------------------------------------

def test_export_with_a_mean_offset_equals_a_direct_gp_computation(tmp_path):
    """gp_export.export_calibrated: mean beta + k A^-1 (y - beta), variance sf2 (1 - k_u A^-1 k_u')
    (A = K_u + r I, unit kernel), in numpy, one point and CasADi alike."""
    from mixedplatoon.models.gp_export import export_calibrated
    from mixedplatoon.models.gp_predict import GPPredictor, gp_batch_function
    from mixedplatoon.models.scoring import GPTrainingError

    X, y = _training_data(80, seed=3)
    ls, ratio = 2.5, 0.3
    beta, _ = cmgp.constant_mean_gp_weights(X, y, ls, ratio)
    sf2 = cmgp.profiled_outputscale(X, y, ls, ratio)
    record = {"lengthscale": ls, "noise_to_signal": ratio, "outputscale": sf2, "beta": beta,
              "training_logs": ["a"]}
    predictor = export_calibrated(X, y, record, ["a"])
    assert predictor.mean_offset == pytest.approx(beta, abs=1e-12) and abs(beta) > 0.1
    q = np.random.default_rng(4).uniform(-5.0, 25.0, size=(7, 2))
    a = unit_kernel(X, X, ls) + ratio * np.eye(len(y))
    k = unit_kernel(q, X, ls)
    direct_mean = beta + k @ np.linalg.solve(a, y - beta)
    direct_var = sf2 * (1.0 - np.einsum("ij,ji->i", k, np.linalg.solve(a, k.T)))
    mean, var = predictor.predict(q)
    np.testing.assert_allclose(mean, direct_mean, atol=1e-9)
    np.testing.assert_allclose(var, direct_var, atol=1e-9)
    assert predictor.mean_one(*q[0]) == pytest.approx(direct_mean[0], abs=1e-9)
    out = np.asarray(gp_batch_function(predictor, 7)(q[:, 0], q[:, 1])).ravel()
    np.testing.assert_allclose(out[:7], direct_mean, atol=1e-9)
    # The offset survives the file format.
    predictor.to_npz(tmp_path / "p.npz")
    with np.load(tmp_path / "p.npz") as data:
        assert float(data["mean_offset"]) == predictor.mean_offset
    loaded = GPPredictor.from_npz(tmp_path / "p.npz")
    np.testing.assert_allclose(loaded.predict(q)[0], direct_mean, atol=1e-9)
    # The calibration's own training logs must give its beta; other logs (a split) refit it.
    with pytest.raises(GPTrainingError, match="beta"):
        export_calibrated(X, y, {**record, "beta": beta + 0.01}, ["a"])
    assert export_calibrated(X, y, {**record, "beta": beta + 0.01}, ["b"]).mean_offset == \
        pytest.approx(beta, abs=1e-12)


def test_calibrated_export_and_its_check_share_one_factorisation(monkeypatch):
    """gp_stage.calibrated_exact factorises K + r I once for the export and its check, and
    gives what the export and the check give apart."""
    from mixedplatoon.models import gp_export
    from mixedplatoon.models.gp_data import check_points
    from mixedplatoon.models.gp_stage import calibrated_exact

    X, y = _training_data(60, seed=5)
    ls, ratio = 2.0, 0.2
    record = {"lengthscale": ls, "noise_to_signal": ratio, "beta": 0.0, "training_logs": ["a"],
              "outputscale": cmgp.profiled_outputscale(X, y, ls, ratio)}
    points = check_points(X, 30, 0)
    alone = gp_export.export_calibrated(X, y, record, ["b"])
    error = gp_export.calibrated_export_error(alone, X, y, record, points)
    calls = []
    weights = cmgp.constant_mean_gp_weights
    for module in (gp_export, cmgp):
        monkeypatch.setattr(module, "constant_mean_gp_weights",
                            lambda *a: calls.append(a) or weights(*a))
    predictor, summary = calibrated_exact(X, y, record, ["b"], points)
    assert len(calls) == 1
    assert summary["export_error"] == error
    for key in ("alpha", "var_minus", "points"):
        assert np.array_equal(getattr(predictor, key), getattr(alone, key))
    assert predictor.mean_offset == alone.mean_offset


def test_the_calibration_stage_loads_no_torch():
    """It builds the gp stage's training set (mixedplatoon.models.scoring.residual_data) without the
    gp stage's torch, which takes seconds to load."""
    import subprocess
    import sys

    code = ("import sys, mixedplatoon.studies.calibrate_plant; "
            "sys.exit('torch' in sys.modules or 'gpytorch' in sys.modules)")
    assert subprocess.run([sys.executable, "-c", code], check=False).returncode == 0
