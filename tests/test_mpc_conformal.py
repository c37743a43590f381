"""The conformally tightened GP-MPC (issue 24, ``gpmpc_conformal``): the same QP as the
GP-MPC with the HV gap constraint tightened by the conformal q_j, in both formulations, in the
controller and in the Monte Carlo's lanes; conformal records it cannot use are refused."""

from __future__ import annotations

import dataclasses

import casadi as ca
import numpy as np
import pytest

from mixedplatoon.control.mpc import MpcController
from mixedplatoon.control.mpc_lanes import MpcLanes
from mixedplatoon.control.mpc_problem import MpcSettings
from mixedplatoon.control.qp_condensed import build_condensed_qp
from mixedplatoon.control.qp_sparse import build_sparse_qp
from mixedplatoon.models.conformal import ConformalTightening
from mixedplatoon.sim.mc_loop import LeanLoop
from mixedplatoon.sim.platoon import Scenario
from mixedplatoon.sim.simulation import LoopSettings, simulate
from mixedplatoon.sim.timing import build_controller
from test_mpc import ARX, CONTROL, measurement, synthetic_gp

Q_M = (0.3, 0.9, 1.4, 2.2, 2.9, 3.7)       # q_j, j = 1..6 (m)


def record(**overrides) -> ConformalTightening:
    values = {"predictor": "paper", "horizon_steps": 6, "window_steps": 24,
              "quantiles_m": {"0.9": [q / 2 for q in Q_M], "0.95": list(Q_M)},
              "n_scores": [100] * 6, "logs": ["1_ZH"], "split": "paper", "gamma": 0.0}
    return ConformalTightening(**{**values, **overrides})


def gaussian(**overrides) -> MpcSettings:
    return MpcSettings.from_params({**CONTROL, **overrides})


def conformal(**overrides) -> MpcSettings:
    return gaussian(**overrides).with_conformal(record(), "paper")


def hv_rows(problem, n_av: int) -> np.ndarray:
    """Indices of the HV gap rows (j = 1..N) in ``problem.g``."""
    N = problem.layout.horizon_steps
    if hasattr(problem, "stages"):         # sparse: [dyn_k, gaps_k], the HV gap last of gaps_k
        nx, rows, start = problem.stages.nx, [], 0
        for _ in range(N):
            start += nx + n_av
            rows.append(start - 1)
        return np.array(rows)
    return np.arange(problem.n_g - N, problem.n_g)   # condensed: the last N rows


@pytest.mark.parametrize("builder", [build_condensed_qp, build_sparse_qp])
@pytest.mark.parametrize("n_av", [1, 2])
def test_hv_row_is_the_gpmpc_row_with_q_in_place_of_the_gaussian_tightening(builder, n_av):
    """Every constraint row of gpmpc_conformal equals the GP-MPC's, except the HV gap rows,
    which differ by exactly Phi^-1(p_def) sqrt(Sigma_j) - q_j; the cost is the same."""
    g_qp, c_qp = builder(gaussian(), ARX, n_av, True), builder(conformal(), ARX, n_av, True)
    assert c_qp.layout.size == g_qp.layout.size + 6
    rng = np.random.default_rng(3)
    x = rng.normal(size=g_qp.n_x)
    theta = rng.uniform(0.5, 2.0, size=g_qp.layout.size)      # positive GP spreads
    theta_c = np.concatenate([theta, Q_M])
    g_gauss = np.array(ca.Function("g", [g_qp.x, g_qp.p], [g_qp.g])(x, theta)).ravel()
    g_conf = np.array(ca.Function("g", [c_qp.x, c_qp.p], [c_qp.g])(x, theta_c)).ravel()
    f = [float(ca.Function("f", [q.x, q.p], [q.f])(x, t)) for q, t in ((g_qp, theta),
                                                                       (c_qp, theta_c))]
    assert f[0] == pytest.approx(f[1], rel=1e-12)
    a = g_qp.accelerations(x).ravel()
    tight = np.array(g_qp.rollout(a, theta)[6]).ravel()[1:]   # ROLLOUT_OUTPUTS "tightening"
    assert tight[0] == 0.0 and np.all(tight[1:] > 0.1)     # Sigma_1 = 0 (shift 1)
    rows = hv_rows(g_qp, n_av)
    other = np.setdiff1d(np.arange(g_qp.n_g), rows)
    np.testing.assert_allclose(g_conf[other], g_gauss[other], rtol=0, atol=1e-9)
    np.testing.assert_allclose(g_conf[rows], g_gauss[rows] + tight - np.array(Q_M), atol=1e-9)
    # the rollout (plan checks, the reported tightening) uses the same q_j
    tight_c = np.array(c_qp.rollout(a, theta_c)[6]).ravel()
    np.testing.assert_allclose(tight_c, [0.0, *Q_M], atol=0)


@pytest.fixture(scope="module")
def sparse_gp():
    return synthetic_gp("sparse")


@pytest.mark.parametrize("formulation", ["condensed", "sparse"])
def test_controller_plans_with_q_and_keeps_it_over_steps(sparse_gp, formulation):
    extra = {"formulation": formulation, "sparse_solver": "piqp_native",
             "solver_options": {**CONTROL["solver_options"], "piqp_native": {}}}
    c = MpcController.for_predictor(conformal(**extra), ARX, 2, sparse_gp)
    assert c.name == "gpmpc_conformal" and c.settings.formulation == formulation
    g = MpcController.for_predictor(gaussian(**extra), ARX, 2, sparse_gp)
    assert g.name == "gpmpc"
    previous = None
    for seed in range(3):
        plan = c.solve(measurement(2, seed=seed, hv_gap=24.0), None if previous is None
                       else previous.gp_next, previous)
        np.testing.assert_array_equal(plan.tightening_m, [0.0, *Q_M])
        previous = plan
    # a tighter HV constraint: the last AV plans at least as far ahead of the HV
    meas = measurement(2, hv_gap=21.0)
    gap_c = c.solve(meas, None, None)
    gap_g = g.solve(meas, None, None)
    assert (gap_c.p_av_m[-1, -1] - gap_c.p_hv_m[-1]) > (gap_g.p_av_m[-1, -1] - gap_g.p_hv_m[-1])


def scenario(hv_gap_m: float) -> Scenario:
    return Scenario.from_config("t", {"n_av": 2, "duration_s": 6.0,
                                      "reference_mps": [[0.0, 15.0], [1.0, 0.0]],
                                      "initial_gaps_m": [22.0, hv_gap_m],
                                      "initial_velocities_mps": [15.0, 15.0, 16.0]})


def test_lanes_carry_q_and_the_lean_loop_is_the_closed_loop(sparse_gp):
    from mixedplatoon.sim.human import ArxGpHuman

    c = MpcController.for_predictor(conformal(), ARX, 2, sparse_gp)
    lanes = MpcLanes(c, 3)
    np.testing.assert_array_equal(lanes.theta[:, c.problem.layout.slices["tightening_q"]],
                                  np.tile(Q_M, (3, 1)))
    loop, human = LoopSettings.from_params(CONTROL), ArxGpHuman(ARX, None, 0.0)
    sc = scenario(26.0)
    trace = simulate(sc, c, human, loop, seed=1)
    lean = LeanLoop(sc, c, loop)
    row = lean.run_many(human, [1, 2])[0]
    np.testing.assert_array_equal(lean.last("p_av", 0), trace.p_av_m)
    np.testing.assert_array_equal(trace.tightening_m[:-1], Q_M[-1])   # the step's largest
    assert row["infeasible"] == 0 and row["hv_slack_steps"] == 0 and row["overran"] == 0


def test_rows_say_when_the_hv_constraint_was_infeasible_and_when_the_hv_overran(sparse_gp):
    """A run starting 15 m behind (Delta 20 m) needs HV-gap slack; one starting ahead of the
    last AV has overrun it; neither under a comfortable start."""
    from mixedplatoon.sim.human import ArxGpHuman

    loop, human = LoopSettings.from_params(CONTROL), ArxGpHuman(ARX, None, 0.0)
    for c in (MpcController.for_predictor(gaussian(), ARX, 2),
              MpcController.for_predictor(conformal(), ARX, 2, sparse_gp)):
        close = LeanLoop(scenario(15.0), c, loop).run(human, 0)
        assert close["infeasible"] == 1 and close["hv_slack_steps"] >= 1
        assert close["overran"] == 0
        ahead = LeanLoop(scenario(-1.0), c, loop).run(human, 0)
        assert ahead["overran"] == 1 and ahead["infeasible"] == 1


@pytest.mark.parametrize(("edit", "message"), [
    ({"predictor": "oracle"}, "HV predictor 'oracle' is not one the controller knows"),
    ({"gamma": 0.01}, r"gamma = 0.01: adaptive conformal inference"),
    ({"horizon_steps": 5, "quantiles_m": {"0.95": [1.0] * 5}, "n_scores": [9] * 5},
     "horizon_steps 5, the controller's horizon is 6"),
    ({"quantiles_m": {"0.95": [1.0] * 5 + [float("inf")]}},
     r"quantiles at level 0.95 .* too few scores"),
])
def test_unusable_conformal_records_are_refused_with_the_reason(edit, message):
    with pytest.raises(ValueError, match=message):
        gaussian().with_conformal(record(**edit), "paper")
    with pytest.raises(KeyError, match=r"no conformal quantiles at level 0.8"):
        gaussian(p_def=0.8).with_conformal(record(), "paper")
    with pytest.raises(ValueError, match="predicts with 'free_arx'"):
        gaussian().with_conformal(record(), hv_predictor="free_arx")


def test_build_controller_reads_the_record_and_names_the_file(tmp_path, sparse_gp):
    path = tmp_path / "conformal.json"
    record().to_json(path)
    control = {**CONTROL, "conformal": {"predictor": "paper"}}
    c = build_controller(control, "gpmpc_conformal", 2, ARX, sparse_gp, path)
    assert c.settings.conformal_q_m == Q_M and c.settings.hv_predictor == "paper"
    with pytest.raises(ValueError, match="needs the conformal quantiles"):
        build_controller(control, "gpmpc_conformal", 2, ARX, sparse_gp)
    with pytest.raises(ValueError, match=r"control\.conformal\.predictor is not set"):
        build_controller(CONTROL, "gpmpc_conformal", 2, ARX, sparse_gp, path)
    dataclasses.replace(record(), predictor="oracle").to_json(path)
    with pytest.raises(ValueError, match=f"{path}: conformal record: HV predictor 'oracle'"):
        build_controller(control, "gpmpc_conformal", 2, ARX, sparse_gp, path)
    dataclasses.replace(record(), predictor="arx_measured").to_json(path)
    c = build_controller({**CONTROL, "conformal": {"predictor": "arx_measured"}},
                         "gpmpc_conformal", 2, ARX, sparse_gp, path)
    assert c.settings.hv_predictor == "arx_measured"     # the record's predictor, not paper
