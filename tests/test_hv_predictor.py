"""The HV predictor (mixedplatoon.control.hv_predictor, prediction_errors): hand-computed cases, the
free-run ARX against the simulated human's, and the numpy rollout against the QP's."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from mixedplatoon.control.hv_predictor import FreeArx, free_run_from_rest, rollout
from mixedplatoon.control.mpc import GpTerms, MpcController, MpcSettings
from mixedplatoon.data.logs import COLUMNS, DriverLog
from mixedplatoon.models.arx import ArxModel, free_run
from mixedplatoon.sim.human import ArxLanes
from mixedplatoon.studies.prediction_errors import PredictorSetup, open_loop_errors
from test_mpc import ARX, CONTROL, measurement, synthetic_gp

#: v[k] = 0.5 v[k-1] + 0.5 u[k-1]: steady-state gain 1.
HALF = ArxModel(1.0, (-0.5, 0.0, 0.0, 0.0), (0.5, 0.0, 0.0, 0.0))


def test_rollout_by_hand():
    # vh = [2, 0.5*2 + 0.5*4, 0.5*3 + 0.5*4] = [2, 3, 3.5]; mu[j] = mean[j] (shift 1);
    # v_gp = [2 (measured), 3.1, 3.7]; p = [0, 2, 5.1]; Sigma = [0, 0, T^2 spread[1]] = [0, 0, 1]
    pred = rollout(HALF, 1.0, 1, 0.0, 2.0, 2.0, np.zeros(4), np.zeros(4), np.full(3, 4.0),
                   np.array([0.0, 0.1, 0.2]), np.array([0.0, 1.0, 4.0]))
    np.testing.assert_allclose(pred.v_arx_mps, [2.0, 3.0, 3.5])
    np.testing.assert_allclose(pred.v_gp_mps, [2.0, 3.1, 3.7])
    np.testing.assert_allclose(pred.p_m, [0.0, 2.0, 5.1])
    np.testing.assert_allclose(pred.var_m2, [0.0, 0.0, 1.0])


def test_free_arx_update_by_hand():
    arx = ArxModel(0.25, (0.1, 0.2, 0.0, 0.0), (1.0, 0.5, 0.0, 0.0))
    free = FreeArx(arx, 1)
    free.start(0.0, 0.0)
    u = [1.0, 2.0, 0.0]
    # v1 = -0.1*0 - 0.2*0 + 1*1 = 1; v2 = -0.1*1 + 1*2 + 0.5*1 = 2.4;
    # v3 = -0.1*2.4 - 0.2*1 + 1*0 + 0.5*2 = 0.56
    expected = [1.0, 2.4, 0.56]
    for k, v in enumerate(expected):
        free.advance(np.array([u[k]]))
        assert free.v_arx_mps[0] == pytest.approx(v, abs=1e-12)
    np.testing.assert_allclose(free.hist_mps[0], [2.4, 1.0, 0.0, 0.0])
    # along a drive from rest (u[0] = 0 held before t = 0): the same run, one sample later,
    # and the eq. (4) free run from a zero history (the GP's training targets) to the bit
    drive = np.array([0.0, *u, 0.0])
    np.testing.assert_allclose(free_run_from_rest(arx, drive, 0.0), [0.0, 0.0, *expected],
                               atol=1e-12)
    np.testing.assert_allclose(free_run_from_rest(arx, drive, 0.0), free_run(arx, drive),
                               atol=1e-14)


def test_free_arx_is_the_simulated_humans_arx():
    rng = np.random.default_rng(3)
    u = 15 + rng.uniform(-3, 3, 40)
    free, human = FreeArx(ARX, 1), ArxLanes(ARX, 1, 14.0, 15.0)
    free.start(14.0, 15.0)
    for k in range(40):
        free.advance(u[k:k + 1])
        assert free.v_arx_mps[0] == human.arx_step(u[k:k + 1])[0]


class ConstantGp:
    """A stub GP: mean 0.5 m/s and variance 0 everywhere."""

    def predict(self, x, include_noise=False):
        return np.full(len(x), 0.5), np.zeros(len(x))


def test_open_loop_errors_by_hand():
    # both vehicles at 10 m/s throughout; the ARX (gain 1) predicts 10 m/s; the stub GP adds
    # 0.5 m/s from the second sample on (no previous plan at k = 0), so with T = 1 s the
    # predicted position runs ahead by 0.5 (j - 1) m: e_j = -0.5 (j - 1) (paper, free_arx);
    # arx_measured adds no mean: e_j = 0.
    n = 12
    log = DriverLog("1_XX", {c: (np.arange(n, dtype=float) if c == "t_s"
                                 else np.full(n, 10.0)) for c in COLUMNS})
    setup = PredictorSetup(1.0, 3, 1, 0, "variance", False)
    expected = -0.5 * np.arange(3)
    for predictor in ("paper", "free_arx"):
        run = open_loop_errors(log, HALF, ConstantGp(), setup, predictor)
        assert run.error_m.shape == (n - 3, 3)
        np.testing.assert_allclose(run.error_m[0], 0.0, atol=1e-12)
        np.testing.assert_allclose(run.error_m[1:], np.tile(expected, (n - 4, 1)), atol=1e-12)
        np.testing.assert_allclose(run.std_m, 0.0)
    run = open_loop_errors(log, HALF, ConstantGp(), setup, "arx_measured")
    np.testing.assert_allclose(run.error_m, 0.0, atol=1e-12)


@pytest.mark.parametrize("formulation", ["condensed", "sparse"])
@pytest.mark.parametrize("predictor", ["paper", "free_arx", "arx_measured"])
def test_rollout_is_the_qps(predictor, formulation):
    """The numpy rollout equals the controller's (MpcController.evaluate) on one state."""
    gp = synthetic_gp("sparse")
    s = MpcSettings.from_params({**CONTROL, "hv_predictor": predictor,
                                 "formulation": formulation,
                                 "sparse_solver": "dual_active_set"})
    c = MpcController.for_predictor(s, ARX, 2, gp)
    meas = measurement(2, seed=4)
    if predictor == "free_arx":
        meas = meas._replace(v_hv_arx_mps=13.7, v_hv_hist_mps=np.array([13.1, 12.8, 12.0,
                                                                        11.5]))
    rng = np.random.default_rng(5)
    N = s.horizon_steps
    terms = GpTerms.of(rng.uniform(-0.5, 0.5, N + 1), rng.uniform(0.01, 0.2, N + 1))
    a = rng.uniform(-2, 2, (2, N))
    plan = c.evaluate(a, meas, terms)
    start = meas.v_hv_arx_mps if predictor == "free_arx" else meas.v_hv_mps
    pred = rollout(ARX, s.dt_s, s.gp_plan_shift_steps, meas.p_hv_m, meas.v_hv_mps, start,
                   meas.v_hv_hist_mps, meas.v_last_hist_mps, plan.v_av_mps[-1],
                   None if predictor == "arx_measured" else terms.mean_mps, terms.spread)
    np.testing.assert_allclose(pred.v_arx_mps, plan.v_hv_arx_mps, rtol=0, atol=1e-10)
    np.testing.assert_allclose(pred.v_gp_mps, plan.v_hv_gp_mps, rtol=0, atol=1e-10)
    np.testing.assert_allclose(pred.p_m, plan.p_hv_m, rtol=0, atol=1e-10)
    np.testing.assert_allclose(pred.var_m2, plan.var_p_hv_m2, rtol=0, atol=1e-12)


def test_sparse_and_condensed_plans_agree_with_free_arx():
    """The stage-wise QP's free_arx dynamics are the condensed QP's: the same optimum."""
    gp = synthetic_gp("sparse")
    meas = measurement(2, seed=6, hv_gap=21.0)._replace(
        v_hv_arx_mps=16.5, v_hv_hist_mps=np.array([16.0, 15.5, 15.0, 14.5]))
    plans = []
    for formulation in ("condensed", "sparse"):
        s = MpcSettings.from_params({**CONTROL, "hv_predictor": "free_arx",
                                     "formulation": formulation,
                                     "sparse_solver": "dual_active_set"})
        s = dataclasses.replace(s, solver_options={})
        c = MpcController.for_predictor(s, ARX, 2, gp)
        plans.append(c.solve(meas, None, None))
    np.testing.assert_allclose(plans[0].a_av_mps2, plans[1].a_av_mps2, atol=1e-6)
    np.testing.assert_allclose(plans[0].p_hv_m, plans[1].p_hv_m, atol=1e-6)


def test_the_loop_carries_the_free_run_the_measurements_hand_over():
    """PlatoonLanes with free_arx: at every step, lane by lane, the measurement's ARX start and
    history are the free run from rest on the last AV's velocities (the views the Monte Carlo's
    lanes read equal them); without the controller's ARX the loop refuses to start."""
    from mixedplatoon.sim.human import ArxGpHuman, start_lanes
    from mixedplatoon.sim.platoon import Scenario
    from mixedplatoon.sim.simulation import LoopSettings, PlatoonLanes

    s = MpcSettings.from_params({**CONTROL, "hv_predictor": "free_arx"})
    sc = Scenario.from_config("m", {"n_av": 2, "duration_s": 5.0,
                                    "reference_mps": [[0.0, 20.0]],
                                    "initial_positions_m": [0.0, -24.0, -48.0],
                                    "initial_velocities_mps": [3.0, 4.0, 5.0]})
    loop = LoopSettings(1, False, 0.0)
    with pytest.raises(ValueError, match="pass the controller's ARX"):
        PlatoonLanes(sc, s, loop, 2)
    state = PlatoonLanes(sc, s, loop, 2, ARX)
    state.start()
    plants = start_lanes(ArxGpHuman(ARX, None, 0.0), sc.v0_hv_mps, sc.v0_av_mps[-1], [None] * 2)
    rng = np.random.default_rng(7)
    for k in range(state.K):
        state.advance(k, rng.uniform(-2.0, 2.0, (2, 2)), plants)
    for lane in range(2):
        v_last = state.lane("v_av", lane)[:, -1]
        free = free_run_from_rest(ARX, v_last, sc.v0_hv_mps)   # held v0 before t = 0
        for k in range(state.K):
            meas, measured = state.measurement(k, lane), state.measured(k)
            hist = [free[k - i] if k - i >= 0 else sc.v0_hv_mps for i in range(1, 5)]
            assert meas.v_hv_arx_mps == pytest.approx(free[k], abs=1e-12)
            np.testing.assert_allclose(meas.v_hv_hist_mps, hist, atol=1e-12)
            assert measured[7][lane, 0] == meas.v_hv_arx_mps
            np.testing.assert_array_equal(measured[4][lane], meas.v_hv_hist_mps)


def test_jstep_pairs_by_hand():
    """The j-step GP's data: on the constant drive the ARX from the measured history predicts
    10 m/s exactly, so every target is 0 and every input (10, 10); (K - 1) (N - 1) pairs."""
    from mixedplatoon.studies.jstep_gp import exact_predictor, jstep_pairs

    n = 12
    log = DriverLog("1_XX", {c: (np.arange(n, dtype=float) if c == "t_s"
                                 else np.full(n, 10.0)) for c in COLUMNS})
    setup = PredictorSetup(1.0, 3, 1, 0, "variance", False)
    inputs, targets = jstep_pairs(log, HALF, ConstantGp(), setup)
    assert inputs.shape == ((n - 3 - 1) * 2, 2)
    np.testing.assert_allclose(inputs, 10.0)
    np.testing.assert_allclose(targets, 0.0, atol=1e-12)
    # an ARX that holds the velocity (v[k] = v[k-1]) on an HV ramp v_HV[k] = k (T = 1 s), AV 2
    # at 100 + k: v_pred[k, j] = k, so the target of step j is (k + j) - k = j, its input the
    # previous prediction's point i = j (shift 1): (k - 1, 100 + k - 1 + j)
    hold = ArxModel(1.0, (-1.0, 0.0, 0.0, 0.0), (0.0, 0.0, 0.0, 0.0))
    ramp = {c: np.arange(n, dtype=float) for c in COLUMNS}
    ramp["v_av2"] = 100.0 + np.arange(n)
    inputs, targets = jstep_pairs(DriverLog("1_XX", ramp), hold, ConstantGp(), setup)
    k = np.repeat(np.arange(1, n - 3), 2)
    j = np.tile([1, 2], n - 4)
    np.testing.assert_allclose(targets, j, atol=1e-12)
    np.testing.assert_allclose(inputs, np.column_stack([k - 1, 100 + k - 1 + j]), atol=1e-12)
    # the export: the posterior of eq. (7) at a training point of a two-point GP, by hand
    gp = exact_predictor(np.array([[0.0, 0.0], [10.0, 10.0]]), np.array([1.0, -1.0]),
                         [1.0, 1.0], 2.0, 0.5)
    mean, var = gp.predict(np.array([[0.0, 0.0]]))
    # K = diag(2.5, 2.5) (the points are far apart): mean = 2 / 2.5, var = 2 - 4 / 2.5
    assert mean[0] == pytest.approx(0.8, abs=1e-9)
    assert var[0] == pytest.approx(0.4, abs=1e-9)
