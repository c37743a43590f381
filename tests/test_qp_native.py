"""The natively called solvers (mixedplatoon.control.qp_native: PIQP through its own package, the
dual active-set method): the QP's constant matrices, CasADi's conventions for the multipliers, the
set-up-once solver, clear refusals. Synthetic GPs only."""

from __future__ import annotations

import types

import casadi as ca
import numpy as np
import piqp
import pytest

from mixedplatoon.control.mpc import GpTerms, MpcController
from mixedplatoon.control.mpc_problem import ParameterLayout
from mixedplatoon.control.qp_native import NativeActiveSet, NativePiqp, affine_parts
from test_mpc import ARX, measurement, synthetic_gp
from test_qp_sparse import SOLVER_OPTIONS, settings


@pytest.fixture(scope="module")
def sparse_gp():
    return synthetic_gp("sparse")


#: The natively called solvers.
NATIVE = ("piqp_native", "dual_active_set")


def controllers(sparse_gp, n_av=3, native="piqp_native", **overrides):
    """The sparse GP-MPC with the native solver ``native`` and with CasADi's PIQP plugin."""
    return [MpcController.for_predictor(settings("sparse", sparse_solver=solver, **overrides),
                                        ARX, n_av, sparse_gp)
            for solver in (native, "piqp")]


def test_affine_parts_rebuild_the_cost_and_constraints(sparse_gp):
    """1/2 w'Hw + c'w and J w + g0 equal the QP's own cost (up to its constant) and
    constraints at random points and parameters."""
    problem = controllers(sparse_gp)[0].problem
    H, J, linear = affine_parts(problem)
    f = ca.Function("f", [problem.x, problem.p], [problem.f])
    g = ca.Function("g", [problem.x, problem.p], [problem.g])
    rng = np.random.default_rng(0)
    theta = rng.normal(size=problem.layout.size)
    c, g0 = (np.asarray(v).ravel() for v in linear(theta))
    f0 = float(f(np.zeros(problem.n_x), theta))
    for _ in range(3):
        w = rng.normal(size=problem.n_x)
        np.testing.assert_allclose(0.5 * w @ (H @ w) + c @ w + f0, float(f(w, theta)),
                                   rtol=1e-9)
        np.testing.assert_allclose(J @ w + g0, np.asarray(g(w, theta)).ravel(), atol=1e-9)


@pytest.mark.parametrize("solver", NATIVE)
def test_native_and_casadi_piqp_give_the_same_solution_and_multipliers(solver, sparse_gp):
    """Same plan, and multipliers in CasADi's convention (sign and order) on a problem with
    active gap, velocity and acceleration constraints."""
    native, plugin = controllers(sparse_gp, native=solver, q_dv=5.0, r_da=20.0)
    meas = measurement(3, v=12.0, gap=21.0, hv_gap=19.0, v_ref=30.0, seed=3)
    gp = GpTerms.of(np.full(7, 0.3), np.full(7, 0.4))
    a, b = native.solve(meas, gp, None), plugin.solve(meas, gp, None)
    assert not a.failed and not b.failed, (a.solver_status, b.solver_status)
    np.testing.assert_allclose(a.x, b.x, atol=1e-6)
    assert np.max(np.abs(b.lam_g)) > 1.0                    # some constraint is active
    np.testing.assert_allclose(a.lam_g, b.lam_g, atol=1e-4 * np.max(np.abs(b.lam_g)))
    np.testing.assert_allclose(a.lam_x, b.lam_x, atol=1e-4 * max(np.max(np.abs(b.lam_x)), 1))
    stats = native.solver.stats()
    assert stats["success"] and stats["iter_count"] > 0
    assert stats["return_status"] == {"piqp_native": "PIQP_SOLVED",
                                      "dual_active_set": "solved"}[solver]


def set_up_solver(controller):
    """The object a native solver set up at its first solve."""
    native = controller.solver
    return native._attempts[0][1] if isinstance(native, NativePiqp) else native._solver


@pytest.mark.parametrize("solver", NATIVE)
def test_set_up_once_then_updated(solver, sparse_gp):
    """Later problems reuse the set-up solver (the same object) and still match a fresh
    solver on each problem (to the 1e-6 the formulations agree to; the two paths round
    differently): the update carries every changed vector."""
    native = controllers(sparse_gp, native=solver)[0]
    rng = np.random.default_rng(5)
    first_solver = None
    for seed in range(4):
        meas = measurement(3, seed=seed, gap=float(rng.uniform(21, 30)),
                           v_ref=float(rng.uniform(5, 30)))
        gp = GpTerms.of(rng.normal(0, 0.3, 7), rng.uniform(0, 0.6, 7))
        plan = native.solve(meas, gp, None)
        first_solver = first_solver or set_up_solver(native)
        assert set_up_solver(native) is first_solver
        fresh = controllers(sparse_gp, native=solver)[0].solve(meas, gp, None)
        np.testing.assert_allclose(plan.a_av_mps2, fresh.a_av_mps2, atol=1e-6)


@pytest.mark.parametrize("retry, statuses", [
    ({"max_iter": 200}, ["PIQP_MAX_ITER_REACHED", "PIQP_SOLVED"]),
    ([{"max_iter": 3}, {"max_iter": 200}],
     ["PIQP_MAX_ITER_REACHED", "PIQP_MAX_ITER_REACHED", "PIQP_SOLVED"]),
])
def test_a_failed_attempt_is_retried_with_the_retry_settings(retry, statuses, sparse_gp):
    """First attempt capped at 2 iterations (it cannot converge), then the retries in turn:
    the step succeeds with the plan of the attempt that solved it, and the status names every
    attempt made."""
    options = {**SOLVER_OPTIONS["piqp_native"], "max_iter": 2, "retry": retry}
    solver_options = {**SOLVER_OPTIONS, "piqp_native": options}
    retried = MpcController.for_predictor(
        settings("sparse", sparse_solver="piqp_native", solver_options=solver_options), ARX, 3,
        sparse_gp)
    plain = controllers(sparse_gp)[0]
    meas = measurement(3, seed=11)
    gp = GpTerms.of(np.full(7, 0.2), np.full(7, 0.3))
    a, b = retried.solve(meas, gp, None), plain.solve(meas, gp, None)
    stats = retried.solver.stats()
    assert not a.failed and stats["attempts"] == len(statuses)
    assert stats["return_status"] == "; retry: ".join(statuses)
    np.testing.assert_allclose(a.a_av_mps2, b.a_av_mps2, atol=1e-6)


def test_without_a_retry_a_failed_attempt_falls_back(sparse_gp):
    capped = {**SOLVER_OPTIONS, "piqp_native": {**SOLVER_OPTIONS["piqp_native"], "max_iter": 2,
                                                "retry": []}}
    plan = MpcController.for_predictor(
        settings("sparse", sparse_solver="piqp_native", solver_options=capped), ARX, 3,
        sparse_gp).solve(measurement(3, seed=11), GpTerms.of(np.full(7, 0.2), np.full(7, 0.3)),
                         None)
    assert plan.failed and "PIQP_MAX_ITER_REACHED" in plan.solver_status


def test_parameter_dependent_hessian_is_refused():
    """A QP whose Hessian depends on theta cannot be set up once: a clear error."""
    w, theta = ca.SX.sym("w", 2), ca.SX.sym("theta", 1)
    problem = types.SimpleNamespace(x=w, p=theta, f=theta[0] * ca.sumsqr(w), g=w[0] + w[1])
    with pytest.raises(ValueError, match="Hessian depends on its parameters"):
        affine_parts(problem)


def test_unknown_setting_is_refused_by_name(sparse_gp):
    problem = controllers(sparse_gp)[0].problem
    solver = NativePiqp(problem, {"eps_absolute": 1e-9},
                        args={"lbg": problem.lbg.copy(), "ubg": problem.ubg.copy()})
    with pytest.raises(ValueError, match="unknown PIQP setting 'eps_absolute'"):
        solver()


def test_unknown_active_set_option_is_refused_by_name(sparse_gp):
    problem = controllers(sparse_gp)[0].problem
    with pytest.raises(ValueError, match=r"unknown option\(s\) \['tolerance'\]"):
        NativeActiveSet(problem, {"tolerance": 1e-9})


def test_active_set_failure_is_reported_and_keeps_the_last_solution(sparse_gp):
    """A solve stopped by its iteration limit reports the failure by its status, and ``res``
    keeps the previous solution (the controller then retries with PIQP: tests/test_mpc.py).
    The capped solver is a sibling of the controller's: the same arrays and matrices."""
    controller = controllers(sparse_gp, native="dual_active_set")[0]
    controller.solve(measurement(3, v=12.0, gap=21.0, hv_gap=19.0, v_ref=30.0, seed=3),
                     GpTerms.of(np.full(7, 0.3), np.full(7, 0.4)), None)
    capped = controller.solver.sibling("dual_active_set", {"tol": 1e-9, "max_iter": 1})
    assert capped._parts is controller.solver._parts
    for arrays in ("args", "res"):
        mine, theirs = getattr(capped, arrays), getattr(controller.solver, arrays)
        assert all(np.shares_memory(mine[name], theirs[name]) for name in theirs)
    capped.res["x"][:] = 7.0
    capped()
    stats = capped.stats()
    assert not stats["success"] and stats["return_status"] == "iteration limit"
    assert np.all(capped.res["x"] == 7.0)


def test_qp_gives_the_solvers_problem(sparse_gp):
    """The QP of the current arguments, solved by PIQP directly, is the controller's plan."""
    controller = controllers(sparse_gp)[0]
    plan = controller.solve(measurement(3, seed=4), GpTerms.of(np.full(7, 0.2),
                                                               np.full(7, 0.3)), None)
    qp = controller.solver.qp()
    solver = piqp.SparseSolver()
    solver.settings.eps_abs, solver.settings.eps_rel = 1e-10, 1e-11
    solver.setup(qp["H"], qp["c"], qp["A"], qp["b"], qp["G"], qp["h_l"], qp["h_u"], qp["x_l"],
                 qp["x_u"])
    assert solver.solve() == piqp.PIQP_SOLVED
    np.testing.assert_allclose(solver.result.x, plan.x, atol=1e-6)


def test_wrong_array_is_refused(sparse_gp):
    problem = controllers(sparse_gp)[0].problem
    with pytest.raises(ValueError, match="'p': expected a contiguous float64 array"):
        NativePiqp(problem, {}, args={"p": np.zeros(ParameterLayout(1, 6, True).size)})
