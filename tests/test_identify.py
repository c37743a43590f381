"""Stage identify: eq. (1) response, driver-mean profiles, the TF fit, the ARX test-log RMSE."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
from scipy import signal

from conftest import ROOT, synthetic_log
from mixedplatoon.core.config import load_config, stage_params
from mixedplatoon.data.ingest import logs_from_mat
from mixedplatoon.models.arx import TransferFunction, discretise, free_run
from mixedplatoon.models.identify import (
    MeanProfile,
    fit_transfer_function,
    mean_profiles,
    profile_rmse,
    tf_response,
)
from mixedplatoon.models.identify import test_log_rmse as log_rmse

AUTHORS_TF = TransferFunction(K=1.0, Tz=6.96, Tw=4.76, gamma=0.65, Td=0.512)
#: Paper, Table "RMSE results", ARX row.
PUBLISHED_ARX_RMSE = {"1_RZ": 1.9025, "2_YN": 1.5327, "3_YN": 2.2054}
#: REFERENCE.md sec. 2: a least-squares fit of eq. (1) to the driver-mean profiles lands near these.
REFERENCE_FIT = TransferFunction(K=1.03, Tz=4.8, Tw=4.0, gamma=0.65, Td=0.46)



@pytest.fixture(scope="module")
def consistent_params():
    return stage_params(load_config(ROOT / "workflow" / "config.yaml"), "consistent", "identify")


def exact_response(tf, t, u, substeps=50):
    """Eq. (1) to the piecewise-linear input ``u``, delayed exactly, by lsim on a fine grid.

    Independent of ``tf_response``: the delayed input is evaluated on a grid ``substeps`` times
    finer (``Td`` must be a multiple of that grid step), where lsim's linear interpolation is exact.
    """
    dt = t[1] - t[0]
    fine = t[0] + dt / substeps * np.arange((len(t) - 1) * substeps + 1)
    u0 = u[0]
    u_fine = np.interp(fine - tf.Td, t, u - u0, left=0.0)
    num = [tf.K * tf.Tz, tf.K]
    den = [tf.Tw**2, 2 * tf.gamma * tf.Tw, 1.0]
    _, y, _ = signal.lsim((num, den), u_fine, fine, interp=True)
    return tf.K * u0 + y[::substeps]


def chirp_profile(dt, seed, duration=150.0):
    """A lead-velocity profile like the simulator's: constant, a chirp, constant (m/s)."""
    rng = np.random.default_rng(seed)
    t = dt * np.arange(round(duration / dt) + 1)
    level = rng.uniform(15.0, 25.0)
    amplitude = rng.uniform(4.0, 7.0)
    start, stop = 20.0, 120.0
    chirp = (t >= start) & (t < stop)
    freq = 0.01 + 0.1 * np.clip(t - start, 0.0, None) / (stop - start)
    phase = 2 * np.pi * np.cumsum(freq) * dt
    u = level + np.where(chirp, amplitude * np.sin(phase), 0.0) + 2.0 * (t >= stop)
    return t, u


# --- eq. (1) with exact delay ------------------------------------------------------------------

@pytest.mark.parametrize("tf,dt,tolerance", [
    (AUTHORS_TF.__class__(1.0, 6.96, 4.76, 0.65, 0.5), 0.1, 1e-8),   # delay = 5 samples
    (TransferFunction(1.2, 3.0, 2.0, 0.4, 0.75), 0.25, 1e-8),         # delay = 3 samples
    (TransferFunction(1.0, 5.0, 4.0, 0.65, 0.6), 0.25, 0.1),          # fractional delay
])
def test_tf_response_matches_an_exact_simulation(tf, dt, tolerance):
    t, u = chirp_profile(dt, seed=1)
    np.testing.assert_allclose(tf_response(tf, t, u), exact_response(tf, t, u),
                               rtol=0, atol=tolerance)


def test_tf_response_starts_at_rest_and_holds_a_constant():
    tf = TransferFunction(1.1, 5.0, 4.0, 0.65, 0.46)
    t = 0.25 * np.arange(100)
    np.testing.assert_allclose(tf_response(tf, t, np.full(100, 18.0)), 1.1 * 18.0, atol=1e-10)


def test_tf_response_delays_a_step_by_td():
    tf = TransferFunction(1.0, 0.0, 1.0, 0.7, 1.0)
    t = 0.1 * np.arange(200)
    u = np.where(t >= 2.0, 5.0, 0.0)
    y = tf_response(tf, t, u)
    # nothing moves before the input step (t = 1.9 -> 2.0) has passed the delay of 1 s
    np.testing.assert_allclose(y[:30], 0.0, atol=1e-12)  # t = 0 .. 2.9 s
    assert y[31] > 1e-3  # t = 3.1 s
    assert y[-1] == pytest.approx(5.0, abs=1e-3)


@pytest.mark.parametrize("tf", [AUTHORS_TF, TransferFunction(1.0, 0.0, 1.0, 0.7, 1.0),
                                TransferFunction(0.0, 3.0, 2.0, 0.5, 0.2),
                                TransferFunction(1.3, 1e-300, 0.1, 2.0, 0.0)])
def test_rational_coefficients_are_python_controls(tf):
    """The response's coefficients without building the python-control object are exactly the
    object's (leading zeros dropped, a zero numerator over 1), so the fit's numbers are the
    same to the last bit."""
    rational = tf.rational_part()
    num, den = tf.rational_coefficients()
    for ours, theirs in ((num, rational.num[0][0]), (den, rational.den[0][0])):
        assert ours.dtype == theirs.dtype and np.array_equal(ours, theirs)


@pytest.mark.parametrize("seed", range(5))
def test_free_run_is_lfilter_to_the_last_bit_without_loading_scipy_signal(seed):
    """The ARX from a zero history is scipy.signal.lfilter's result, bit for bit (every stage
    scores with it), and running it loads no scipy.signal (a second of start-up)."""
    import subprocess
    import sys

    rng = np.random.default_rng(seed)
    tf = TransferFunction(*rng.uniform([0.5, 0.0, 0.1, 0.05, 0.0], [1.5, 20.0, 20.0, 2.0, 2.0]))
    model = discretise(tf, rng.choice([0.1, 0.25]))
    u = 15.0 + 5.0 * rng.standard_normal(400)
    expected = signal.lfilter(np.concatenate([[0.0], model.b]), np.concatenate([[1.0], model.c]),
                              u)
    assert free_run(model, u).tobytes() == expected.tobytes()
    code = ("import sys, numpy as np; from mixedplatoon.models.arx import ArxModel, free_run; "
            "free_run(ArxModel(0.25, (0.1, 0.0, 0.0, 0.0), (1.0, 0.0, 0.0, 0.0)), np.ones(9)); "
            "sys.exit('scipy.signal' in sys.modules)")
    assert subprocess.run([sys.executable, "-c", code], check=False).returncode == 0


# --- driver-mean profiles ----------------------------------------------------------------------

def test_mean_profiles_average_per_scenario_and_end_with_the_shortest_log():
    t = 0.1 * np.arange(101)
    logs = [
        synthetic_log("1_A", 10 + 0 * t, 8 + 0 * t),
        synthetic_log("1_B", 14 + 0 * t[:81], 12 + 0 * t[:81]),
        synthetic_log("2_A", 20 + 0.1 * t, 18 + 0 * t),
    ]
    profiles = mean_profiles(logs, 0.25)
    assert [p.scenario for p in profiles] == ["1", "2"]
    one, two = profiles
    assert one.n_logs == 2 and two.n_logs == 1
    assert len(one.t_s) == 33  # 8.0 s at 0.25 s, the shorter log
    assert len(two.t_s) == 41
    np.testing.assert_allclose(one.t_s, 0.25 * np.arange(33), atol=1e-12)
    np.testing.assert_allclose(one.v_av2_mps, 12.0)
    np.testing.assert_allclose(one.v_hv_mps, 10.0)
    np.testing.assert_allclose(two.v_av2_mps, 20 + 0.1 * two.t_s, atol=1e-12)


# --- the transfer-function fit -----------------------------------------------------------------

@pytest.mark.parametrize("truth", [
    TransferFunction(K=1.05, Tz=5.0, Tw=4.0, gamma=0.65, Td=0.6),
    TransferFunction(K=0.95, Tz=3.0, Tw=2.5, gamma=0.9, Td=0.35),
], ids=["like-fit", "faster"])
def test_fit_recovers_known_parameters(consistent_params, truth):
    """Profiles made by a known TF with delay (simulated independently) plus seeded noise."""
    dt = consistent_params["model_dt_s"]
    rng = np.random.default_rng(2024)
    profiles = []
    for scenario in range(3):
        t, u = chirp_profile(dt, seed=scenario)
        v = exact_response(truth, t, u) + 0.1 * rng.standard_normal(len(t))
        profiles.append(MeanProfile(str(scenario + 1), t, u, v, 3))
    fit = fit_transfer_function(profiles, consistent_params["fit"]["bounds"],
                                consistent_params["fit"]["starts"])
    np.testing.assert_allclose(fit.tf.as_array(), truth.as_array(), rtol=0.05)
    assert fit.rmse_mps == pytest.approx(0.1, rel=0.15)  # down to the noise
    assert fit.rmse_mps == pytest.approx(profile_rmse(fit.tf, profiles), rel=1e-9)


def test_fit_keeps_the_best_start(consistent_params):
    truth = TransferFunction(K=1.05, Tz=5.0, Tw=4.0, gamma=0.65, Td=0.5)
    t, u = chirp_profile(0.25, seed=5)
    profiles = [MeanProfile("1", t, u, tf_response(truth, t, u), 1)]
    bounds = consistent_params["fit"]["bounds"]
    starts = consistent_params["fit"]["starts"]
    each = [fit_transfer_function(profiles, bounds, [s]).rmse_mps for s in starts]
    best = fit_transfer_function(profiles, bounds, starts)
    assert best.rmse_mps == pytest.approx(min(each), rel=1e-12)


def test_fit_refuses_a_start_outside_the_bounds(consistent_params):
    t, u = chirp_profile(0.25, seed=0, duration=20.0)
    profiles = [MeanProfile("1", t, u, u, 1)]
    start = dict(consistent_params["fit"]["starts"][0], Td=5.0)
    with pytest.raises(ValueError, match="outside the bounds"):
        fit_transfer_function(profiles, consistent_params["fit"]["bounds"], [start])
    with pytest.raises(ValueError, match="no start"):
        fit_transfer_function(profiles, consistent_params["fit"]["bounds"], [])


# --- ARX RMSE on test logs ---------------------------------------------------------------------

def test_test_log_rmse_table():
    model = discretise(AUTHORS_TF, 0.1)
    _, u = chirp_profile(0.1, seed=3, duration=60.0)
    exact = synthetic_log("1_A", u, free_run(model, u))
    offset = synthetic_log("2_B", u, free_run(model, u) + 0.5)
    table = log_rmse(model, [exact, offset])
    assert list(table.columns) == ["dataset", "rmse"]
    assert list(table["dataset"]) == ["1_A", "2_B", "mean"]
    np.testing.assert_allclose(table["rmse"], [0.0, 0.5, 0.25], atol=1e-9)


# --- the real data (G1.mat) --------------------------------------------------------------------

@pytest.fixture(scope="module")
def g1_logs(g1_mat: Path):
    return {log.log_id: log for log in logs_from_mat(g1_mat)}


def test_authors_arx_reproduces_the_published_rmse(g1_logs):
    model = discretise(AUTHORS_TF, 0.1)
    table = log_rmse(model, [g1_logs[i] for i in PUBLISHED_ARX_RMSE])
    got = dict(zip(table["dataset"], table["rmse"]))
    for log_id, published in PUBLISHED_ARX_RMSE.items():
        assert got[log_id] == pytest.approx(published, rel=0.03), log_id
    assert got["mean"] == pytest.approx(1.88, rel=0.03)


def test_fitted_tf_beats_the_authors_values_on_the_mean_profiles(g1_logs, consistent_params):
    assert consistent_params["model_dt_s"] == 0.25
    profiles = mean_profiles(list(g1_logs.values()), consistent_params["model_dt_s"])
    assert [p.n_logs for p in profiles] == [3, 3, 3]
    fit = fit_transfer_function(profiles, consistent_params["fit"]["bounds"],
                                consistent_params["fit"]["starts"])
    authors = profile_rmse(AUTHORS_TF, profiles)
    assert profile_rmse(fit.tf, profiles) <= authors
    assert fit.rmse_mps <= authors
    # the same family as REFERENCE.md's least-squares fit (K 1.03, Tz 4.8, Tw 4.0, gamma 0.65,
    # Td 0.46), which was made with a different fitter and sample time: loose agreement only
    np.testing.assert_allclose(
        dataclasses.astuple(fit.tf), dataclasses.astuple(REFERENCE_FIT), rtol=0.15)
