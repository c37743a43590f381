"""The sparse (stage-wise) QP (mixedplatoon.control.qp_sparse): the same problem as the condensed
QP, its layout, the warm start, and the ``auto`` choice of formulation. Synthetic GPs only."""

from __future__ import annotations

import numpy as np
import pytest

from mixedplatoon.control.mpc import GpTerms, MpcController, MpcSettings, StepStatus
from mixedplatoon.control.qp_sparse import StageLayout, build_sparse_qp
from mixedplatoon.core.config import load_config, stage_params
from test_mpc import ARX, CONTROL, assert_plan_consistent, measurement, synthetic_gp

#: The solver options as configured (PIQP's defaults stop at 1e-6 or so, DAQP's default primal
#: tolerance leaves plans 1e-5 off).
_CONFIGURED = stage_params(load_config(), "consistent", "control")["solver_options"]
SOLVER_OPTIONS = {**CONTROL["solver_options"],
                  **{name: _CONFIGURED[name]
                     for name in ("daqp", "piqp", "piqp_native", "dual_active_set")}}
#: The sparse QP's solvers: the dual active-set method, PIQP through its own package, and
#: CasADi's bundled PIQP.
SPARSE_SOLVERS = ("dual_active_set", "piqp_native", "piqp")


def settings(formulation: str, **overrides) -> MpcSettings:
    return MpcSettings.from_params({**CONTROL, "formulation": formulation,
                                    "sparse_solver": "dual_active_set",
                                    "solver_options": SOLVER_OPTIONS, **overrides})


@pytest.fixture(scope="module")
def sparse_gp():
    return synthetic_gp("sparse")


def random_gp_terms(rng, horizon: int) -> GpTerms:
    return GpTerms.of(rng.normal(0.0, 0.3, horizon + 1), rng.uniform(0.0, 0.6, horizon + 1))


@pytest.mark.parametrize("solver", SPARSE_SOLVERS)
@pytest.mark.parametrize("n_av", [1, 2, 4])
@pytest.mark.parametrize("overrides", [
    {},                                                           # eq. (17a), shift 1, variance
    {"gp_plan_shift_steps": 0, "gp_spread": "std", "gp_include_noise": True,
     "q_dv": 5.0, "r_da": 20.0},                                  # the published cost and GP use
])
def test_both_formulations_give_the_same_plan(solver, n_av, overrides, sparse_gp):
    """Random feasible problems with GP terms: the sparse QP's plan (PIQP, the banded form) is
    the condensed QP's (DAQP, an active-set solver, at its configured primal tolerance)."""
    condensed = MpcController.for_predictor(settings("condensed", **overrides), ARX, n_av,
                                            sparse_gp)
    sparse = MpcController.for_predictor(settings("sparse", sparse_solver=solver, **overrides),
                                         ARX, n_av, sparse_gp)
    assert sparse.settings.solver == solver and condensed.settings.solver == "daqp"
    rng = np.random.default_rng(n_av)
    previous = None
    for seed in range(5):
        meas = measurement(n_av, seed=seed, gap=float(rng.uniform(21, 30)),
                           v_ref=float(rng.uniform(5, 30)))
        gp = random_gp_terms(rng, condensed.settings.horizon_steps)
        a = condensed.solve(meas, gp, None)
        b = sparse.solve(meas, gp, previous)
        assert not a.failed and not b.failed, (a.solver_status, b.solver_status)
        np.testing.assert_allclose(b.a_av_mps2, a.a_av_mps2, atol=1e-6, rtol=0)
        assert b.status == a.status
        assert_plan_consistent(b, meas, gp, sparse.settings, ARX)
        previous = b


@pytest.mark.parametrize("solver", SPARSE_SOLVERS)
def test_infeasible_start_is_handled_with_slacks_in_both(solver, sparse_gp):
    """The HV 8 m inside Delta: neither QP can meet the gap at j = 1, both report the same
    slack and the same plan, and the last AV pulls away."""
    meas = measurement(2, v=10.0, hv_gap=12.0)
    gp = GpTerms.of(np.full(7, 0.1), np.full(7, 0.2))
    plans = {}
    for formulation in ("condensed", "sparse"):
        c = MpcController.for_predictor(settings(formulation, sparse_solver=solver), ARX, 2,
                                        sparse_gp)
        plans[formulation] = plan = c.solve(meas, gp, None)
        assert plan.status == StepStatus.SLACK and not plan.failed, plan.solver_status
        assert plan.slack_m > 1.0
        assert plan.first_acceleration[-1] > 0.0
        assert_plan_consistent(plan, meas, gp, c.settings, ARX)
    np.testing.assert_allclose(plans["sparse"].a_av_mps2, plans["condensed"].a_av_mps2,
                               atol=1e-6, rtol=0)
    assert plans["sparse"].slack_m == pytest.approx(plans["condensed"].slack_m, abs=1e-6)


@pytest.mark.parametrize("overrides", [{}, {"q_dv": 5.0, "r_da": 20.0}])
def test_hpipm_solves_the_stage_wise_layout(overrides, sparse_gp):
    """HPIPM reads the OCP structure (N, nx, nu, ng) the builder states; its plan (the Markov
    form, with the previous accelerations as states under the r_da term) is the condensed
    QP's, so the layout is the one HPIPM prescribes."""
    opts = {**SOLVER_OPTIONS,
            "hpipm": {"inf": 1e5, "hpipm": {"mode": "robust", "res_g_max": 1e-10,
                                            "res_b_max": 1e-10, "res_d_max": 1e-10,
                                            "res_m_max": 1e-10}}}
    meas = measurement(3, seed=7)
    gp = GpTerms.of(np.full(7, 0.2), np.full(7, 0.3))
    hpipm = MpcController.for_predictor(
        settings("sparse", sparse_solver="hpipm", solver_options=opts, **overrides), ARX, 3,
        sparse_gp)
    assert hpipm.problem.stages.markov
    condensed = MpcController.for_predictor(settings("condensed", **overrides), ARX, 3,
                                            sparse_gp)
    a, b = condensed.solve(meas, gp, None), hpipm.solve(meas, gp, None)
    assert not b.failed, b.solver_status
    np.testing.assert_allclose(b.a_av_mps2, a.a_av_mps2, atol=1e-6, rtol=0)


def test_stage_layout_orders_inputs_and_states_stage_wise():
    layout = StageLayout(n_av=2, horizon_steps=3, smoothing=False)
    nx, nu = layout.nx, layout.nu
    assert (nx, nu) == (2 * 2 + 8, 4)
    assert [layout.u_offset(k) for k in range(3)] == [0, nu + nx, 2 * (nu + nx)]
    assert [layout.x_offset(j) for j in (1, 2, 3)] == [nu, 2 * nu + nx, 3 * nu + 2 * nx]
    assert layout.size == 3 * (nx + nu)
    stride = nu + nx
    np.testing.assert_array_equal(layout.acceleration_index,
                                  [[0, stride, 2 * stride], [1, stride + 1, 2 * stride + 1]])
    assert layout.solver_structure() == {"N": 3, "nx": [0, nx, nx, nx], "nu": [nu, nu, nu, 0],
                                         "ng": [2, 2, 2, 0]}
    assert StageLayout(2, 3, smoothing=True).nx == nx + 2
    # the banded form: p, v, the HV's ARX velocity and position; no lags, no smoothing states
    assert StageLayout(2, 3, smoothing=True, markov=False).nx == 2 * 2 + 2


def test_the_form_follows_the_solver():
    """OCP solvers get the Markov form, a general sparse solver the smaller banded one."""
    published = {"q_dv": 5.0, "r_da": 20.0}
    banded = build_sparse_qp(settings("sparse", **published).for_platoon(3), ARX, 3, True)
    markov = build_sparse_qp(settings("sparse", sparse_solver="hpipm", **published)
                             .for_platoon(3), ARX, 3, True)
    assert not banded.stages.markov and markov.stages.markov
    assert (markov.n_x - banded.n_x) == banded.stages.horizon_steps * (6 + 3)


def test_warm_start_takes_every_stage_from_the_next_one():
    problem = build_sparse_qp(settings("sparse"), ARX, 2, True)
    layout = problem.stages
    previous = np.arange(problem.n_x, dtype=float)
    x0 = np.zeros(problem.n_x)
    a = problem.accelerations(previous)
    problem.write_warm_start(previous, a, x0)
    guess = problem.accelerations(x0)
    np.testing.assert_array_equal(guess[:, :-1], a[:, 1:])
    np.testing.assert_array_equal(guess[:, -1], a[:, -1])
    N, nx = layout.horizon_steps, layout.nx
    for j in range(1, N):
        np.testing.assert_array_equal(x0[layout.x_offset(j): layout.x_offset(j) + nx],
                                      previous[layout.x_offset(j + 1): layout.x_offset(j + 1) + nx])
    np.testing.assert_array_equal(problem.decision_vector(a)[layout.acceleration_index], a)


def test_auto_picks_the_formulation_by_platoon_size():
    s = settings("auto", auto_sparse_min_accelerations=30)
    small, large = s.for_platoon(4), s.for_platoon(5)      # 24 and 30 accelerations (N = 6)
    assert (small.formulation, small.solver) == ("condensed", "daqp")
    assert (large.formulation, large.solver) == ("sparse", "dual_active_set")
    assert large.for_platoon(5) == large                    # resolving twice changes nothing
    explicit = settings("sparse").for_platoon(1)
    assert (explicit.formulation, explicit.solver) == ("sparse", "dual_active_set")


def test_configured_auto_keeps_the_papers_case_condensed():
    """The paper's 2 AVs at N = 6 stay on the condensed QP with DAQP, in every variant."""
    config = load_config()
    for variant in config["run_variants"]:
        params = stage_params(config, variant, "control")
        resolved = MpcSettings.from_params(params).for_platoon(2)
        assert (resolved.formulation, resolved.solver) == ("condensed", "daqp"), variant
