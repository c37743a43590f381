"""Controllers (mixedplatoon.control.mpc): formulation, GP terms, slack, fallbacks; synthetic GPs
only."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from mixedplatoon.control import mpc
from mixedplatoon.control.mpc import (
    RETRY_SOLVER_OPTIONS,
    GpTerms,
    Measurement,
    MpcController,
    MpcSettings,
    StepStatus,
    braking_accelerations,
    gp_terms,
)
from mixedplatoon.control.mpc_records import FALLBACK_STATUSES
from mixedplatoon.core.config import load_config, stage_params
from mixedplatoon.models.arx import ArxModel
from mixedplatoon.models.gp_predict import GPPredictor, check_gp_batch, gp_batch_function

#: The published 0.1-s ARX (REFERENCE.md section 2), rounded as the published code has it.
ARX = ArxModel(0.1, (-3.0227, 3.3543, -1.6329, 0.3014), (0.0063, -0.0303, 0.0495, -0.0254))

CONTROL = {
    "dt_s": 0.25, "horizon": 6, "q_ref": 5.0, "q_follow": 5.0, "r_acc": 20.0, "q_dv": 0.0,
    "r_da": 0.0, "a_min_mps2": -5.0, "a_max_mps2": 5.0, "v_min_mps": -35.0, "v_max_mps": 35.0,
    "gap_m": 20.0, "p_def": 0.95, "slack_l1_weight": 1.0e5, "slack_l2_weight": 1.0,
    "gp_spread": "variance", "gp_include_noise": False, "gp_plan_shift_steps": 1,
    "hv_velocity_delay_steps": 0, "reference_preview": False, "plant_v_hv_min_mps": 0.0,
    "arx_round_decimals": None, "timing_repeats": 2,
    "feasibility_tol": 1.0e-6, "warm_start": True, "jit_plan_function": False,
    "formulation": "condensed", "solver": "daqp",
    "solver_options": {"qpoases": {"printLevel": "none"}, "daqp": {},
                       "ipopt": {"print_time": False,
                                 "ipopt": {"print_level": 0, "sb": "yes", "tol": 1e-10}}},
}


def _kernel(a, b, lengthscales, outputscale):
    d = (a[:, None, :] - b[None, :, :]) / lengthscales
    return outputscale * np.exp(-0.5 * np.sum(d * d, axis=-1))


def synthetic_gp(kind: str = "sparse", n: int = 120, seed: int = 0, noise: float = 0.01,
                 n_inducing: int = 12) -> GPPredictor:
    """A GP fitted in closed form to a smooth synthetic residual g(v_hv, v_last).

    ``exact``: eq. (7). ``sparse``: a DTC model on evenly chosen inducing points, exported in
    the predictor's convention (var_minus = Luu^-1, var_plus^T var_plus = posterior covariance
    term).
    """
    rng = np.random.default_rng(seed)
    x = rng.uniform(0.0, 30.0, size=(n, 2))
    y = 0.4 * np.sin(x[:, 0] / 5.0) + 0.03 * (x[:, 1] - x[:, 0]) + 0.05 * rng.standard_normal(n)
    ls, sf2 = np.array([6.0, 8.0]), 0.2
    if kind == "exact":
        K = _kernel(x, x, ls, sf2) + noise * np.eye(n)
        L = np.linalg.cholesky(K)
        return GPPredictor("exact", x, ls, sf2, noise, np.linalg.solve(K, y), np.linalg.inv(L),
                           np.zeros((0, n)))
    z = x[np.linspace(0, n - 1, n_inducing).astype(int)]
    kuu = _kernel(z, z, ls, sf2) + 1e-8 * np.eye(n_inducing)
    kuf = _kernel(z, x, ls, sf2)
    a = kuu + kuf @ kuf.T / noise
    alpha = np.linalg.solve(a, kuf @ y) / noise
    var_plus = np.linalg.cholesky(np.linalg.inv(a)).T
    return GPPredictor("sparse", z, ls, sf2, noise, alpha,
                       np.linalg.inv(np.linalg.cholesky(kuu)), var_plus)


def settings(**overrides) -> MpcSettings:
    return MpcSettings.from_params({**CONTROL, **overrides})


def controller(s: MpcSettings, n_av: int, gp=None) -> MpcController:
    """The GP-MPC with sparse GP ``gp``, or the nominal MPC without one."""
    return MpcController.for_predictor(s, ARX, n_av, gp)


def step(c: MpcController, meas: Measurement, previous):
    """The closed-loop step: the GP terms from the previous plan."""
    return c.solve(meas, None if previous is None else previous.gp_next, previous)


def measurement(n_av: int, *, v=15.0, gap=25.0, hv_gap=None, v_ref=20.0, seed=None,
                horizon=6) -> Measurement:
    rng = np.random.default_rng(seed)
    jitter = (lambda k: rng.uniform(-2, 2, k)) if seed is not None else (lambda k: np.zeros(k))
    p_av = -gap * np.arange(n_av) + jitter(n_av) * 0.5
    v_av = v + jitter(n_av)
    hv_gap = gap if hv_gap is None else hv_gap
    return Measurement(p_av, v_av, float(p_av[-1] - hv_gap), float(v + jitter(1)[0]),
                       v + jitter(4), v + jitter(4), np.full(horizon + 1, v_ref))


@pytest.fixture(scope="module")
def sparse_gp():
    return synthetic_gp("sparse")


@pytest.fixture(scope="module")
def exact_gp():
    return synthetic_gp("exact")


# --- the independent reference of the formulation --------------------------------------------

def rollout_reference(a, meas: Measurement, gp: GpTerms, s: MpcSettings, arx: ArxModel):
    """The module docstring's recursions, written out with explicit loops."""
    M, N, T = a.shape[0], a.shape[1], s.dt_s
    v = np.zeros((M, N + 1))
    p = np.zeros((M, N + 1))
    v[:, 0], p[:, 0] = meas.v_av_mps, meas.p_av_m
    for j in range(N):
        v[:, j + 1] = v[:, j] + T * a[:, j]
        p[:, j + 1] = p[:, j] + T * v[:, j]
    vh = np.zeros(N + 1)
    vh[0] = meas.v_hv_mps
    hist_h, hist_u = list(meas.v_hv_hist_mps), list(meas.v_last_hist_mps)
    for j in range(1, N + 1):
        past_h = [vh[j - i] if j - i >= 0 else hist_h[i - j - 1] for i in range(1, 5)]
        past_u = [v[-1, j - i] if j - i >= 0 else hist_u[i - j - 1] for i in range(1, 5)]
        vh[j] = -np.dot(arx.c, past_h) + np.dot(arx.b, past_u)
    shift = s.gp_plan_shift_steps
    mu = np.array([0.0] + [gp.mean_mps[j - 1 + shift] for j in range(1, N + 1)])
    sd = np.array([0.0] + [gp.spread[j - 1 + shift] for j in range(1, N + 1)])
    vh_gp = vh + mu
    ph, var = np.zeros(N + 1), np.zeros(N + 1)
    ph[0] = meas.p_hv_m
    for j in range(1, N + 1):
        ph[j] = ph[j - 1] + T * vh_gp[j - 1]
        var[j] = var[j - 1] + T**2 * sd[j - 1]
    return v, p, vh, vh_gp, ph, var, s.z_score * np.sqrt(var)


def assert_plan_consistent(plan, meas, gp, s, arx, tol=1e-6):
    """Dynamics and constraints to ``tol``, or the reported slack covers the gap shortfall."""
    v, p, vh, vh_gp, ph, var, tight = rollout_reference(plan.a_av_mps2, meas, gp, s, arx)
    for name, got, want in [("v_av", plan.v_av_mps, v), ("p_av", plan.p_av_m, p),
                            ("v_hv_arx", plan.v_hv_arx_mps, vh), ("v_hv_gp", plan.v_hv_gp_mps,
                                                                   vh_gp),
                            ("p_hv", plan.p_hv_m, ph), ("var_p_hv", plan.var_p_hv_m2, var),
                            ("tightening", plan.tightening_m, tight)]:
        np.testing.assert_allclose(got, want, atol=tol, rtol=0, err_msg=name)
    assert np.all(plan.a_av_mps2 >= s.a_min_mps2 - tol)
    assert np.all(plan.a_av_mps2 <= s.a_max_mps2 + tol)
    assert np.all(plan.v_av_mps[:, 1:] >= s.v_min_mps - tol)
    assert np.all(plan.v_av_mps[:, 1:] <= s.v_max_mps + tol)
    hv_gap = p[-1, 1:] - ph[1:]
    assert np.all(hv_gap + plan.slack_m >= s.gap_m + tight[1:] - tol)
    if p.shape[0] > 1:
        assert np.all(p[:-1, 1:] - p[1:, 1:] + plan.slack_m >= s.gap_m - tol)
    shortfall = max(0.0, np.max(s.gap_m + tight[1:] - hv_gap),
                    np.max(s.gap_m - (p[:-1, 1:] - p[1:, 1:])) if p.shape[0] > 1 else 0.0)
    assert plan.slack_m == pytest.approx(shortfall, abs=tol)
    assert (plan.status == StepStatus.SLACK) == (shortfall > s.feasibility_tol) or plan.failed


# --- tests -----------------------------------------------------------------------------------

@pytest.mark.parametrize("n_av", [1, 2, 3, 5])
def test_zero_gp_terms_give_the_nominal_plan(n_av, sparse_gp):
    s = settings()
    nominal = controller(s, n_av)
    gpmpc = controller(s, n_av, sparse_gp)
    for seed in range(3):
        meas = measurement(n_av, seed=seed)
        a = nominal.solve(meas, None, None)
        b = gpmpc.solve(meas, GpTerms.zeros(s.horizon_steps), None)
        assert a.status == b.status and not a.failed
        np.testing.assert_allclose(b.a_av_mps2, a.a_av_mps2, atol=1e-9)
        assert b.slack_m == pytest.approx(a.slack_m, abs=1e-9)
        np.testing.assert_array_equal(b.tightening_m, 0.0)


#: Phi^-1(0.95) and Phi^-1(0.99) from a table of the standard normal, not from the code.
Z_095, Z_099 = 1.6448536, 2.3263479


def test_z_score_is_the_normal_quantile_of_p_def():
    assert settings(p_def=0.95).z_score == pytest.approx(Z_095, abs=1e-6)
    assert settings(p_def=0.99).z_score == pytest.approx(Z_099, abs=1e-6)
    assert settings(p_def=0.5).z_score == pytest.approx(0.0, abs=1e-12)


def test_chance_constraint_is_active_and_met_on_a_feasible_problem(sparse_gp):
    """Eq. (17g) binding: the lead brakes (reference 5 m/s) with the HV 22 m behind the last
    AV, both at 15 m/s, and a GP spread of 4 (m/s)^2. The nominal MPC closes the gap towards
    plain Delta; the GP-MPC must keep Delta + Phi^-1(0.95) sqrt(Sigma), and can (no slack).
    Every quantity checked is computed here: the states by the explicit recursions of
    :func:`rollout_reference`, Sigma from the GP terms, the quantile from a table."""
    s = settings()
    meas = measurement(2, v=15.0, gap=25.0, hv_gap=22.0, v_ref=5.0)
    spread = 4.0
    gp = GpTerms.of(np.zeros(s.horizon_steps + 1), np.full(s.horizon_steps + 1, spread))
    nominal = controller(s, 2).solve(meas, None, None)
    gpmpc = controller(s, 2, sparse_gp).solve(meas, gp, None)
    assert gpmpc.status == StepStatus.OK and gpmpc.slack_m <= 1e-9, gpmpc.solver_status
    # Sigma[j] = Sigma[j-1] + T^2 s[j-1], s[0] = 0 (shift 1: the GP's point j at index j).
    T, N = s.dt_s, s.horizon_steps
    sigma = np.concatenate([[0.0, 0.0], T**2 * spread * np.arange(1, N)])
    bound = s.gap_m + Z_095 * np.sqrt(sigma[1:])

    def hv_gaps(plan):
        _, p, _, _, ph, _, _ = rollout_reference(plan.a_av_mps2, meas, gp, s, ARX)
        return p[-1, 1:] - ph[1:]

    margin = hv_gaps(gpmpc) - bound
    assert np.all(margin >= -1e-6), f"gap below Delta + z sqrt(Sigma) by {-margin.min():.3g} m"
    assert margin.min() <= 1e-4, "the tightened constraint should be active somewhere"
    assert np.any(hv_gaps(nominal) < bound - 0.1), "the nominal plan should violate the bound"
    assert np.max(np.abs(gpmpc.a_av_mps2 - nominal.a_av_mps2)) > 0.05
    np.testing.assert_allclose(gpmpc.tightening_m, Z_095 * np.sqrt(sigma), atol=1e-9)


@pytest.mark.parametrize("shift, spread, noise", [(0, "std", True), (1, "variance", False)])
@pytest.mark.parametrize("n_av", [1, 3])
def test_planned_trajectory_satisfies_dynamics_and_constraints(shift, spread, noise, n_av,
                                                               sparse_gp):
    s = settings(gp_plan_shift_steps=shift, gp_spread=spread, gp_include_noise=noise,
                 q_dv=5.0, r_da=20.0)
    c = controller(s, n_av, sparse_gp)
    rng = np.random.default_rng(1)
    previous = None
    for seed in range(6):
        meas = measurement(n_av, seed=seed, gap=float(rng.uniform(21, 30)),
                           v_ref=float(rng.uniform(5, 30)))
        gp = GpTerms.of(rng.normal(0.0, 0.3, s.horizon_steps + 1),
                     rng.uniform(0.0, 0.6, s.horizon_steps + 1))
        plan = c.solve(meas, gp, previous)
        assert not plan.failed, plan.solver_status
        assert_plan_consistent(plan, meas, gp, s, ARX)
        previous = plan


def test_published_indices_of_the_hv_position_and_variance(sparse_gp):
    """shift 0: ph[i] = ph[i-1] + T vh[i-1] + T mu[i-2], Sigma[i] = Sigma[i-1] + T^2 s[i-2]
    (1-based, i >= 3), ph[2] = ph[1] + T vh[1]; shift 1 uses mu[i-1], s[i-1]."""
    n1, T = 7, 0.25
    mean, spread = np.arange(1.0, n1 + 1) / 10, np.arange(1.0, n1 + 1) / 100
    for shift in (0, 1):
        s = settings(gp_plan_shift_steps=shift)
        c = controller(s, 2, sparse_gp)
        plan = c.evaluate(np.zeros((2, 6)), measurement(2), GpTerms.of(mean, spread))
        vh, ph, var = plan.v_hv_arx_mps, plan.p_hv_m, plan.var_p_hv_m2
        assert ph[1] == pytest.approx(ph[0] + T * vh[0])
        assert var[0] == var[1] == 0.0
        for i in range(2, n1):            # 0-based horizon index
            assert ph[i] == pytest.approx(ph[i - 1] + T * vh[i - 1] + T * mean[i - 2 + shift])
            assert var[i] == pytest.approx(var[i - 1] + T**2 * spread[i - 2 + shift])
        np.testing.assert_allclose(plan.tightening_m, s.z_score * np.sqrt(var))


@pytest.mark.parametrize("kind", ["exact", "sparse"])
@pytest.mark.parametrize("spread, noise", [("variance", False), ("std", True)])
def test_batched_gp_matches_the_predictor(kind, spread, noise):
    gp = synthetic_gp(kind)
    s = settings(gp_spread=spread, gp_include_noise=noise)
    f = gp_batch_function(gp, s.horizon_steps + 1, spread, noise)
    assert check_gp_batch(f, gp, spread, noise) < 1e-8
    x = np.random.default_rng(3).uniform(0, 30, (7, 2))
    out = np.asarray(f(x[:, 0], x[:, 1])).ravel()
    mean, var = gp.predict(x, include_noise=noise)
    np.testing.assert_allclose(out[:7], mean, atol=1e-10)
    np.testing.assert_allclose(out[7:], var if spread == "variance" else np.sqrt(var),
                               atol=1e-10)


def test_step_takes_its_gp_terms_from_the_previous_plan(sparse_gp):
    s = settings(gp_spread="std", gp_include_noise=True)
    c = controller(s, 2, sparse_gp)
    meas = measurement(2, seed=4)
    first = step(c, meas, None)                      # no previous plan: zero GP terms
    np.testing.assert_array_equal(first.tightening_m, 0.0)
    expected = gp_terms(sparse_gp, first, s)        # numpy predict at the plan's N+1 points
    np.testing.assert_allclose(first.gp_next.mean_mps, expected.mean_mps, atol=1e-10)
    np.testing.assert_allclose(first.gp_next.spread, expected.spread, atol=1e-10)
    second = step(c, meas, first)
    again = c.solve(meas, expected, first)
    np.testing.assert_allclose(second.a_av_mps2, again.a_av_mps2, atol=1e-8)
    assert second.tightening_m[-1] > 0.0


def test_solvers_agree_on_the_plan(sparse_gp):
    meas = measurement(3, seed=7)
    gp = GpTerms.of(np.full(7, 0.2), np.full(7, 0.3))
    plans = {name: controller(settings(solver=name), 3, sparse_gp)
             .solve(meas, gp, None) for name in ("qpoases", "daqp", "ipopt")}
    for name, plan in plans.items():
        assert plan.status == StepStatus.OK, (name, plan.solver_status)
        np.testing.assert_allclose(plan.a_av_mps2, plans["qpoases"].a_av_mps2, atol=1e-5,
                                   err_msg=name)


def test_smoothing_terms_change_the_plan():
    meas = measurement(2, v=5.0, v_ref=25.0)
    plain = controller(settings(), 2).solve(meas, None, None)
    smooth = controller(settings(r_da=200.0), 2).solve(meas, None, None)
    roughness = [float(np.sum(np.diff(p.a_av_mps2, axis=1) ** 2)) for p in (plain, smooth)]
    assert roughness[1] < roughness[0]


def test_infeasible_start_is_solved_with_reported_slack(sparse_gp):
    s = settings()
    c = controller(s, 2, sparse_gp)
    meas = measurement(2, v=10.0, hv_gap=12.0)      # HV 8 m inside Delta
    gp = GpTerms.of(np.full(7, 0.1), np.full(7, 0.2))
    plan = c.solve(meas, gp, None)
    assert plan.status == StepStatus.SLACK and not plan.failed
    assert plan.slack_m > 1.0
    assert_plan_consistent(plan, meas, gp, s, ARX)
    assert plan.first_acceleration[-1] > 0.0        # the last AV pulls away from the HV


def test_forced_solver_failure_falls_back_shifted_then_braking(sparse_gp):
    s = settings()
    good = controller(s, 2, sparse_gp)
    failing = controller(                           # DAQP allowed one iteration: every solve fails
        settings(solver_options={"daqp": {"daqp": {"iter_limit": 1}}}), 2, sparse_gp)
    meas = measurement(2, seed=2, v_ref=30.0)
    previous = step(good, meas, None)
    assert previous.status == StepStatus.OK
    statuses = []
    plan = previous
    for _ in range(s.horizon_steps + 1):
        new = step(failing, meas, plan)
        assert "DAQP exit flag -4 (iteration limit)" in new.solver_status, "a failure says why"
        statuses.append(new.status)
        if new.status == StepStatus.FALLBACK_SHIFT:
            np.testing.assert_allclose(new.a_av_mps2[:, :-1], plan.a_av_mps2[:, 1:])
        plan = new
    assert statuses == [StepStatus.FALLBACK_SHIFT] * (s.horizon_steps - 1) + \
        [StepStatus.FALLBACK_BRAKE, StepStatus.FALLBACK_SHIFT]
    no_plan = step(failing, meas, None)
    assert no_plan.status == StepStatus.FALLBACK_BRAKE
    np.testing.assert_allclose(no_plan.a_av_mps2, braking_accelerations(meas.v_av_mps, s))


def sparse_settings(**active_set) -> MpcSettings:
    """The sparse QP with the dual active-set method (``active_set``: its options) and PIQP's
    configured options."""
    options = {**CONTROL["solver_options"], "dual_active_set": {"tol": 1e-9, **active_set},
               "piqp_native": RETRY_SOLVER_OPTIONS["piqp_native"]}
    return settings(formulation="sparse", sparse_solver="dual_active_set", solver_options=options)


def test_a_failed_active_set_solve_is_answered_by_piqp(sparse_gp):
    """The dual active-set method allowed one step (it cannot finish): PIQP, the retry, solves
    the same problem; the step is not a failed one, its status names the retry and why, and
    its plan is PIQP's own. The retry solver, set up at the first failure, serves the next."""
    capped = controller(sparse_settings(max_iter=1), 3, sparse_gp)
    reference = controller(dataclasses.replace(sparse_settings(), sparse_solver="piqp_native",
                                               sparse_solver_options=RETRY_SOLVER_OPTIONS[
                                                   "piqp_native"]), 3, sparse_gp)
    assert capped.settings.solver == "dual_active_set"
    assert reference.settings.solver == "piqp_native"
    gp = GpTerms.of(np.full(7, 0.3), np.full(7, 0.4))
    retry = None
    for seed in (3, 4):
        meas = measurement(3, v=12.0, gap=21.0, hv_gap=19.0, v_ref=30.0, seed=seed)
        plan, expected = capped.solve(meas, gp, None), reference.solve(meas, gp, None)
        assert not plan.failed and not expected.failed
        assert plan.solver_status == "piqp_native retry: dual_active_set: iteration limit"
        np.testing.assert_allclose(plan.a_av_mps2, expected.a_av_mps2, atol=1e-9)
        np.testing.assert_allclose(plan.lam_g, expected.lam_g, atol=1e-9)
        retry = retry or capped._retry_solver
        assert capped._retry_solver is retry


def test_a_failed_retry_falls_back_naming_both_failures(sparse_gp, monkeypatch):
    monkeypatch.setitem(RETRY_SOLVER_OPTIONS, "piqp_native", {"max_iter": 1, "retry": []})
    capped = controller(sparse_settings(max_iter=1), 3, sparse_gp)
    plan = capped.solve(measurement(3, seed=3), None, None)
    assert plan.status == StepStatus.FALLBACK_BRAKE
    assert plan.solver_status == ("dual_active_set: iteration limit; piqp_native retry: "
                                  "PIQP_MAX_ITER_REACHED")


def test_no_retry_for_a_solver_that_has_none(sparse_gp, monkeypatch):
    """Only the solvers of RETRY_SOLVERS are retried with another: without an entry, a failed
    dual active-set solve is repeated by a reset solver and falls back."""
    monkeypatch.delitem(mpc.RETRY_SOLVERS, "dual_active_set")
    plan = controller(sparse_settings(max_iter=1), 3, sparse_gp).solve(measurement(3, seed=3),
                                                                       None, None)
    assert plan.failed
    assert plan.solver_status == "iteration limit; after reset: iteration limit"


@pytest.mark.parametrize("variant", sorted(load_config()["variants"]))
def test_the_retry_solver_options_are_the_configured_ones(variant):
    """RETRY_SOLVER_OPTIONS repeats control.solver_options (MpcSettings keeps only the chosen
    solver's options): they must not drift apart."""
    configured = stage_params(load_config(), variant, "control")["solver_options"]
    for solver, options in RETRY_SOLVER_OPTIONS.items():
        assert options == configured[solver]


def test_ipopt_hitting_its_iteration_limit_is_a_failure(sparse_gp):
    opts = {"ipopt": {"print_time": False, "ipopt": {"print_level": 0, "sb": "yes",
                                                      "max_iter": 1}}}
    c = controller(settings(solver="ipopt", solver_options=opts), 2, sparse_gp)
    plan = step(c, measurement(2, seed=1), None)
    assert plan.status in FALLBACK_STATUSES
    assert "Maximum_Iterations_Exceeded" in plan.solver_status


def test_braking_stops_without_reversing():
    s = settings()
    a = braking_accelerations(np.array([3.0, 0.0, 12.0]), s)
    v = np.array([3.0, 0.0, 12.0])[:, None] + s.dt_s * np.cumsum(a, axis=1)
    assert np.all(a >= s.a_min_mps2) and np.all(a <= 0.0)
    assert np.all(v >= -1e-12)
    assert a[2, 0] == s.a_min_mps2 and a[1, 0] == 0.0


def test_settings_refuse_bad_parameters():
    with pytest.raises(ValueError, match=r"missing keys.*'horizon'"):
        MpcSettings.from_params({k: v for k, v in CONTROL.items() if k != "horizon"})
    with pytest.raises(ValueError, match="'gp_spread'"):
        settings(gp_spread="sd")
    with pytest.raises(ValueError, match="'solver'"):
        settings(solver="cplex")
    with pytest.raises(ValueError, match="'p_def'"):
        settings(p_def=1.2)
    with pytest.raises(ValueError, match="'formulation'"):
        settings(formulation="banded")


def test_measurement_size_is_checked():
    c = controller(settings(), 2)
    with pytest.raises(ValueError):
        c.solve(measurement(3), None, None)


def test_solver_recovers_after_a_failure_breaks_its_state(sparse_gp):
    """A failed qpOASES solve leaves its hot start unusable; the controller rebuilds the solver
    and retries, so the next good problem is solved instead of failing forever."""
    c = controller(settings(), 2, sparse_gp)
    good = measurement(2, seed=3)
    first = step(c, good, None)
    assert first.status == StepStatus.OK
    bad = Measurement(good.p_av_m, good.v_av_mps, good.p_hv_m, np.nan, good.v_hv_hist_mps,
                      good.v_last_hist_mps, good.v_ref_mps)
    failed = step(c, bad, first)
    assert failed.status == StepStatus.FALLBACK_SHIFT and "after reset" in failed.solver_status
    recovered = step(c, good, failed)
    assert not recovered.failed
    np.testing.assert_allclose(recovered.a_av_mps2, c.solve(good, first.gp_next, first).a_av_mps2,
                               atol=1e-6)


def test_jit_plan_function_gives_the_same_plan_or_falls_back(sparse_gp, monkeypatch, tmp_path):
    meas, gp = measurement(2, seed=5), GpTerms.of(np.full(7, 0.2), np.full(7, 0.3))
    plain = controller(settings(), 2, sparse_gp)
    jit = controller(settings(jit_plan_function=True), 2, sparse_gp)
    assert plain.plan_function_kind == "interpreted"
    a, b = plain.solve(meas, gp, None), jit.solve(meas, gp, None)
    if jit.plan_function_kind == "jit":                 # a C compiler is present
        np.testing.assert_allclose(b.p_hv_m, a.p_hv_m, atol=1e-9)
        np.testing.assert_allclose(b.gp_next.values, a.gp_next.values, atol=1e-9)
    import mixedplatoon.core.casadi_util as cu

    # no compiler, and no library compiled before (an empty cache)
    monkeypatch.setattr(cu, "JIT_COMPILER", "no-such-compiler-on-this-machine")
    monkeypatch.setattr(cu, "jit_cache_dir", lambda: str(tmp_path))
    fallback = controller(settings(jit_plan_function=True), 2, sparse_gp)
    assert fallback.plan_function_kind.startswith("interpreted (JIT unavailable")
    np.testing.assert_allclose(fallback.solve(meas, gp, None).a_av_mps2, a.a_av_mps2, atol=1e-9)
