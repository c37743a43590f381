"""Nominal MPC and chance-constrained GP-MPC of a platoon of ``n_av`` AVs and one HV (eq. 17).

The controller is built once per run: a QP formulation (:mod:`mixedplatoon.control.mpc_problem`
names them; :mod:`mixedplatoon.control.qp_condensed` and :mod:`mixedplatoon.control.qp_sparse` build
them) gives the parametric problem, CasADi ``qpsol`` (or, as a config option, ``nlpsol`` with IPOPT)
or a solver set up once and called natively (:mod:`mixedplatoon.control.qp_native`: PIQP, or the
dual active-set method of :mod:`mixedplatoon.control.qp_active_set`) solves it, and every step feeds
it one parameter vector ``theta``: AV states, the HV's measured velocity and position, the 4-step
histories the ARX needs, the velocity reference and, for the GP-MPC, the GP means and spreads of
the dynamic GP prediction. With those fixed the problem is a convex QP.

Dynamic GP prediction (Sec. "Dynamic sparse GP prediction"): right after each solve the sparse
GP is evaluated in one batched call at the new plan's N+1 points (its GP-corrected HV velocity
and last-AV velocity), inside the same CasADi call that rolls the plan out
(:func:`plan_function`); its mean and spread are the GP parameters of the next step's problem
(:attr:`Plan.gp_next`). The first step has no previous plan and zero GP terms, as in the
published code.

Every solution is checked before it is returned: solver success (``stats()["success"]``),
bounds within ``feasibility_tol``, the states rolled out from the accelerations (so the dynamics
hold exactly), and the gap shortfall, reported as the plan's slack. A failed solve is retried
once: the dual active-set method's with PIQP (:data:`RETRY_SOLVERS`; the step's solver status
then starts ``piqp_native retry:``), another solver's with a freshly built one (a failed
qpOASES hot start otherwise breaks every later solve); if that fails too, or the check fails,
the step gets the fallback plan
(:func:`fallback_plan`): the previous plan shifted by one step, or full braking when none is
left. The solver and the plan Function are evaluated in place on preallocated
arrays (:class:`~mixedplatoon.core.casadi_util.Bound`), so a step converts nothing between numpy and
CasADi.
"""

from __future__ import annotations

import math
import time
from collections.abc import Mapping

import casadi as ca
import numpy as np

from mixedplatoon.control.mpc_problem import (
    NATIVE_SOLVERS,
    NLP_SOLVERS,
    QP_SOLVERS,
    ROLLOUT_OUTPUTS,
    SOLVER_TABLE,
    SOLVERS,
    MpcSettings,
    QpProblem,
    solvers_where,
)
from mixedplatoon.control.mpc_records import (  # the step's records, re-exported
    GpTerms,
    Measurement,
    Plan,
    StepStatus,
    measured_views,
)
from mixedplatoon.control.qp_condensed import build_condensed_qp
from mixedplatoon.control.qp_native import NATIVE_QP_SOLVERS, NativeQp
from mixedplatoon.control.qp_sparse import build_sparse_qp
from mixedplatoon.core.casadi_util import Bound, jit_compiled
from mixedplatoon.models.arx import ArxModel
from mixedplatoon.models.gp_predict import check_gp_batch, gp_batch_function, spread_of

#: The problem builder of each formulation (``control.formulation``; ``auto`` is resolved to
#: one of them by :meth:`MpcSettings.for_platoon` before a problem is built).
PROBLEM_BUILDERS = {"condensed": build_condensed_qp, "sparse": build_sparse_qp}

#: Solvers the controller prepares no warm start for, and those whose one instance can take
#: independent loops' problems in turn (:class:`~mixedplatoon.control.mpc_lanes.MpcLanes`): see
#: :class:`~mixedplatoon.control.mpc_problem.Solver`.
COLD_START_SOLVERS = solvers_where(cold_start=True)
STATELESS_SOLVERS = solvers_where(stateless=True)


#: The solver a failed solve is retried with, by failed solver, before the fallback
#: (:attr:`~.mpc_problem.Solver.retry`). A step it answers has a solver status that starts
#: with :func:`retry_prefix` of it.
RETRY_SOLVERS = {name: s.retry for name, s in SOLVER_TABLE.items() if s.retry}
#: The retry solvers' options: ``control.solver_options`` of the configuration, written here
#: because :class:`MpcSettings` keeps only its own solver's options (tests/test_mpc.py checks
#: them against every variant of workflow/config.yaml).
RETRY_SOLVER_OPTIONS = {
    "piqp_native": {
        "preconditioner_scale_cost": True, "eps_abs": 1.0e-10, "eps_rel": 1.0e-11,
        "eps_duality_gap_abs": 1.0e-10, "eps_duality_gap_rel": 1.0e-11, "max_iter": 200,
        "kkt_solver": "sparse_ldlt",
        "retry": [{"reg_finetune_lower_limit": 1.0e-10, "eps_abs": 1.0e-9, "eps_rel": 1.0e-10,
                   "eps_duality_gap_abs": 1.0e-9, "eps_duality_gap_rel": 1.0e-10},
                  {"eps_duality_gap_rel": 1.0e-10}]},
}


def retry_prefix(solver: str) -> str:
    """The start of the solver status of a step that the retry solver ``solver`` answered."""
    return f"{solver} retry: "


#: The solver statuses' starts of steps answered by a retry (:data:`RETRY_SOLVERS`).
RETRY_PREFIXES = tuple(sorted({retry_prefix(s) for s in RETRY_SOLVERS.values()}))


def make_solver(problem: QpProblem, solver: str, options: Mapping[str, object],
                args: Mapping[str, np.ndarray] | None = None,
                res: Mapping[str, np.ndarray] | None = None) -> Bound | NativeQp:
    """A solver for ``problem`` bound to the arrays ``args``/``res`` (zeros where not given):
    CasADi ``qpsol`` for the QP plugins, ``nlpsol`` for IPOPT, or a native solver
    (:mod:`mixedplatoon.control.qp_native`), all with the interface of :class:`Bound`.

    ``error_on_fail`` is off: the controller reads ``stats()["success"]`` after every solve and
    turns a failure (or a hit limit) into a recorded fallback.
    """
    if solver in NATIVE_SOLVERS:
        return NATIVE_QP_SOLVERS[solver](problem, options, args, res)
    spec = {"x": problem.x, "p": problem.p, "f": problem.f, "g": problem.g}
    opts = {**problem.solver_structure(solver), **dict(options), "error_on_fail": False}
    if solver in NLP_SOLVERS:
        # No parameter multipliers: d sqrt(Sigma)/dp is infinite where Sigma = 0.
        function = ca.nlpsol("mpc", solver, spec, {"calc_lam_p": False, **opts})
    elif solver in QP_SOLVERS:
        function = ca.qpsol("mpc", solver, spec, opts)
    else:
        raise ValueError(f"control parameter 'solver' = {solver!r}: expected one of {SOLVERS}")
    return Bound.bind(function, args, res)



def plan_function(problem: QpProblem, gp: ca.Function | None) -> ca.Function:
    """``(a, theta) ->`` the rollout and, with ``gp``, the GP at the rolled-out plan's points.

    The GP output (``gp`` = ``[mean; spread]``) gives the next step's GP terms: evaluating them
    here, right after the solve, is the dynamic GP prediction on the previous plan in the
    same CasADi call that rolls the plan out.
    """
    a = ca.MX.sym("a", problem.n_acc)
    theta = ca.MX.sym("theta", problem.layout.size)
    outs = problem.rollout(a, theta)
    names = list(ROLLOUT_OUTPUTS)
    if gp is not None:
        v_av, v_hv_gp = outs[ROLLOUT_OUTPUTS.index("v_av")], outs[ROLLOUT_OUTPUTS.index("v_hv_gp")]
        gp_next = gp(v_hv_gp, v_av[:, -1])
        outs = [*outs, gp_next, ca.sum1(gp_next)]   # the sum is finite iff every term is
        names += ["gp", "gp_sum"]
    return ca.Function("plan", [a, theta], outs, ["a", "theta"], names)


class MpcController:
    """A controller built once: problem, solver, plan function and the checks of every plan.

    State, all of it explicit: ``theta``, the parameter vector of the current step, which the
    solver and the plan function both read (one array, so a step copies nothing between them),
    and ``solver``, replaced by :meth:`reset_solver`. Two entry points:
    :meth:`solve` (one step's problem with given GP terms; the closed loop passes the previous
    plan's ``gp_next``) and :meth:`evaluate` (roll out and check a given acceleration plan).
    Plans returned own copies of their arrays. Not thread-safe: one controller, one loop.
    """

    def __init__(self, settings: MpcSettings, arx: ArxModel, n_av: int,
                 gp_function: ca.Function | None = None):
        """Build once; ``gp_function`` (a :func:`~mixedplatoon.models.gp_predict.gp_batch_function`
        of ``N + 1`` points, checked) makes it the GP-MPC, ``None`` the nominal MPC.
        ``settings.formulation`` ``auto`` is resolved here, by the platoon's size
        (:meth:`MpcSettings.for_platoon`); :attr:`settings` are the resolved ones."""
        started = time.perf_counter()
        settings = settings.for_platoon(n_av)
        self.settings, self.arx, self.n_av = settings, arx, n_av
        self.use_gp = gp_function is not None
        self.problem: QpProblem = PROBLEM_BUILDERS[settings.formulation](
            settings, arx, n_av, self.use_gp)
        self.theta = np.zeros(self.problem.layout.size)
        # The solution and its multipliers in one block [x; lam_x; lam_g] (a reset solver
        # keeps the arrays), so one copy takes a solve's result (MpcLanes).
        n_x = self.problem.n_x
        self.solution = np.zeros(2 * n_x + self.problem.n_g)
        self.solver = self._make_solver(args={
            "p": self.theta, "lbx": self.problem.lbx.copy(), "ubx": self.problem.ubx.copy(),
            "lbg": self.problem.lbg.copy(), "ubg": self.problem.ubg.copy()}, res={
            "x": self.solution[:n_x], "lam_x": self.solution[n_x:2 * n_x],
            "lam_g": self.solution[2 * n_x:]})
        function, self.plan_function_kind = plan_function(self.problem, gp_function), \
            "interpreted"
        if settings.jit_plan_function:
            function, self.plan_function_kind = jit_compiled(function)
        # The AVs' states bound as (M, N+1) arrays (CasADi's column-major (N+1, M) matrices
        # hold them AV-major), so a plan copies them out without reshaping.
        shape = (n_av, settings.horizon_steps + 1)
        self.plan_fn = Bound.bind(function, args={"theta": self.theta},
                                  res={"v_av": np.zeros(shape), "p_av": np.zeros(shape)})
        slices = self.problem.layout.slices
        # Views of theta, one per field of a Measurement (in its order), written in place.
        self._measured_views = measured_views(self.theta, slices)
        self._gp_view = (self.theta[slices["gp_mean"].start: slices["gp_spread"].stop]
                         if self.use_gp else None)
        if self.problem.layout.conformal:     # static q_j: written once, kept by every step
            self.theta[slices["tightening_q"]] = settings.conformal_q_m
        self._cold_start = settings.solver in COLD_START_SOLVERS
        self.build_s = time.perf_counter() - started

    @classmethod
    def for_predictor(cls, settings: MpcSettings, arx: ArxModel, n_av: int,
                      sparse_gp=None) -> MpcController:
        """The GP-MPC with the batched form of ``sparse_gp`` (checked against its numpy
        predictions), or the nominal MPC when ``sparse_gp`` is None."""
        return cls(settings, arx, n_av, None if sparse_gp is None
                   else checked_gp_function(sparse_gp, settings))

    @property
    def name(self) -> str:
        """The controller's name (:data:`~mixedplatoon.core.contract.CONTROLLERS`)."""
        if not self.use_gp:
            return "nominal"
        return "gpmpc_conformal" if self.settings.tightening == "conformal" else "gpmpc"

    def _make_solver(self, args=None, res=None) -> Bound | NativeQp:
        return make_solver(self.problem, self.settings.solver, self.settings.solver_options,
                           args, res)

    def reset_solver(self) -> None:
        """A new solver on the same arrays: its internal state (e.g. a qpOASES hot start that a
        failed solve left broken, or the last solve of an earlier run) starts afresh."""
        self.solver = self._make_solver(args=self.solver.args, res=self.solver.res)

    def _set_parameters(self, meas: Measurement, gp: GpTerms | None) -> None:
        if len(meas.p_av_m) != self.n_av:
            raise ValueError(f"measurement of {len(meas.p_av_m)} AVs for a controller of "
                             f"{self.n_av}")
        for view, value in zip(self._measured_views, meas):
            view[...] = value
        if self.use_gp:
            self._gp_view[:] = 0.0 if gp is None else gp.values

    def gp_terms_in_use(self) -> GpTerms:
        """The GP terms of the current parameters (zeros for the nominal MPC)."""
        if not self.use_gp:
            return GpTerms.zeros(self.settings.horizon_steps)
        return GpTerms(self._gp_view.copy())

    def _set_warm_start(self, previous: Plan | None) -> None:
        """Initial guess: the previous solution shifted by one step, its multipliers."""
        if self._cold_start:
            return
        args = self.solver.args
        if (previous is None or not self.settings.warm_start
                or previous.lam_g.size != self.problem.n_g):
            args["x0"][:] = 0.0
            args["lam_x0"][:] = 0.0
            args["lam_g0"][:] = 0.0
            return
        self.problem.write_warm_start(previous.x, previous.a_av_mps2, args["x0"])
        args["lam_x0"][:] = previous.lam_x
        args["lam_g0"][:] = previous.lam_g

    def solve(self, meas: Measurement, gp: GpTerms | None, previous: Plan | None) -> Plan:
        """One step: the problem of ``meas`` with GP terms ``gp`` (zero when None), warm-started
        from ``previous``; a verified plan, or the fallback (:func:`fallback_plan`)."""
        self._set_parameters(meas, gp)
        self._set_warm_start(previous)
        success, solver_status = self._run_solver()
        if not success:
            success, solver_status = self._recover(solver_status)
        if not success:
            return fallback_plan(self, meas, previous, solver_status)
        res = self.solver.res
        plan = self._plan(res["x"].copy(), StepStatus.OK, solver_status,
                          self.settings.horizon_steps, res["lam_x"].copy(), res["lam_g"].copy())
        if plan.violation > self.settings.feasibility_tol:
            return fallback_plan(self, meas, previous,
                                 f"bound violation {plan.violation:.2e} (m/s or m/s^2)")
        return plan

    def evaluate(self, a: np.ndarray, meas: Measurement, gp: GpTerms | None = None,
                 status: StepStatus = StepStatus.OK, solver_status: str = "",
                 valid_steps: int | None = None) -> Plan:
        """The plan of accelerations ``a`` (M, N) from ``meas`` and ``gp``: rolled out, checked."""
        self._set_parameters(meas, gp)
        return self._rollout(a, status, solver_status, valid_steps)

    def _run_solver(self, solver: Bound | NativeQp | None = None, name: str | None = None
                    ) -> tuple[bool, str]:
        """Run ``solver`` (named ``name``; the controller's own by default) on the current
        arrays: whether it succeeded, and what failed (empty on success)."""
        solver = self.solver if solver is None else solver
        name = self.settings.solver if name is None else name
        try:
            solver()
            stats = solver.stats()
            success = bool(stats.get("success", False))
            status = "" if success else _status_text(name, stats.get("return_status", "failed"))
        except RuntimeError as err:   # a plugin that raises despite error_on_fail=False
            success, status = False, _solver_message(err)
        if success and not np.all(np.isfinite(solver.res["x"])):
            success, status = False, "non-finite solution"
        return success, status

    def _recover(self, failed: str) -> tuple[bool, str]:
        """After a failed solve (``failed``: its status), this problem once more: with the
        retry solver of :data:`RETRY_SOLVERS` where there is one (set up at the first failure
        on the same arrays; the native solvers keep no state between solves, so a reset would
        repeat the failure), else with the solver reset, cold (a failed qpOASES hot start
        breaks every later solve otherwise). Whether it succeeded, and the step's solver
        status: a retry's answer starts with :func:`retry_prefix`."""
        retry = RETRY_SOLVERS.get(self.settings.solver)
        if retry is None:
            self.reset_solver()
            self._set_warm_start(None)
            success, status = self._run_solver()
            return success, f"{failed}; after reset: {status or 'solved'}"
        solver = getattr(self, "_retry_solver", None)      # made at the first failure
        if solver is None:
            solver = self._retry_solver = self.solver.sibling(retry, RETRY_SOLVER_OPTIONS[retry])
        success, status = self._run_solver(solver, retry)
        if success:
            return True, f"{retry_prefix(retry)}{self.settings.solver}: {failed}"
        return False, f"{self.settings.solver}: {failed}; {retry_prefix(retry)}{status}"

    def _rollout(self, a: np.ndarray, status: str, solver_status: str,
                 valid_steps: int | None = None) -> Plan:
        """The plan of accelerations ``a`` (M, N) with the parameters already set."""
        return self._plan(self.problem.decision_vector(a), status, solver_status,
                          self.settings.horizon_steps if valid_steps is None else valid_steps,
                          np.zeros(0), np.zeros(0))

    def _plan(self, x: np.ndarray, status: str, solver_status: str, valid_steps: int,
              lam_x: np.ndarray, lam_g: np.ndarray) -> Plan:
        """Roll out the accelerations in ``x`` with the current parameters; check; copy out."""
        self.plan_fn.args["a"][:] = self.problem.accelerations(x).ravel()
        self.plan_fn()
        return self._assemble(self.plan_fn.res, x, status, solver_status, valid_steps, lam_x,
                              lam_g)

    def _assemble(self, r: Mapping[str, np.ndarray], x: np.ndarray, status: str,
                  solver_status: str, valid_steps: int, lam_x: np.ndarray,
                  lam_g: np.ndarray) -> Plan:
        """The plan of decision vector ``x`` from the plan function's outputs ``r`` (the
        rollout of ``x``'s accelerations, :data:`ROLLOUT_OUTPUTS`, and the GP there), copied."""
        slack, violation = float(r["shortfall"][0]), float(r["violation"][0])
        if status == StepStatus.OK and slack > self.settings.feasibility_tol:
            status = StepStatus.SLACK
        gp_next = None                       # no usable GP terms: the next step goes without
        if self.use_gp and math.isfinite(r["gp_sum"][0]):
            gp_next = GpTerms(r["gp"].copy())
        return Plan(self.problem.accelerations(x), r["v_av"].copy(), r["p_av"].copy(),
                    r["v_hv_arx"].copy(), r["v_hv_gp"].copy(), r["p_hv"].copy(),
                    r["var_p_hv"].copy(), r["tightening"].copy(), gp_next,
                    slack, violation, status, solver_status, valid_steps, x, lam_x, lam_g,
                    float(r["hv_shortfall"][0]))


def checked_gp_function(sparse_gp, settings: MpcSettings) -> ca.Function:
    """The controller's batched GP at ``N + 1`` points, as configured (spread, noise), checked
    against the predictor's numpy predictions."""
    function = gp_batch_function(sparse_gp, settings.horizon_steps + 1, settings.gp_spread,
                                 settings.gp_include_noise)
    check_gp_batch(function, sparse_gp, settings.gp_spread, settings.gp_include_noise)
    return function


def _status_text(solver: str, return_status: object) -> str:
    """A solver's return status as text; a numeric exit flag with its name
    (:attr:`~.mpc_problem.Solver.exit_flags`: DAQP's)."""
    flags = SOLVER_TABLE[solver].exit_flags
    if return_status in flags:
        return f"{solver.upper()} exit flag {return_status} ({flags[return_status]})"
    return str(return_status)


def _solver_message(err: Exception) -> str:
    """The informative line of a CasADi solver error (its return status), shortened."""
    lines = [ln.strip() for ln in str(err).splitlines() if ln.strip()]
    for line in reversed(lines):
        if "return_status" in line or "failed" in line.lower() or "status" in line.lower():
            return line[-160:]
    return (lines[-1] if lines else type(err).__name__)[-160:]


def braking_accelerations(v_av_mps: np.ndarray, settings: MpcSettings) -> np.ndarray:
    """Full braking over the horizon, stopping each AV at zero velocity instead of reversing."""
    M, N, T = len(v_av_mps), settings.horizon_steps, settings.dt_s
    a = np.empty((M, N))
    v = np.asarray(v_av_mps, dtype=np.float64).copy()
    for j in range(N):
        a[:, j] = np.clip(-v / T, settings.a_min_mps2, 0.0)
        v = v + T * a[:, j]
    return a


def fallback_plan(controller: MpcController, meas: Measurement, previous: Plan | None,
                  solver_status: str) -> Plan:
    """The defined fallback: the previous plan shifted by one step; full braking if none is left.

    Its states are rolled out from the current measurement (and the step's GP terms), so its
    gap shortfall is reported as slack like any plan's; ``solver_status`` says why the solve
    was not used.
    """
    if previous is not None and previous.valid_steps > 1:
        a_prev = previous.a_av_mps2
        a = np.concatenate([a_prev[:, 1:], a_prev[:, -1:]], axis=1)
        return controller._rollout(a, StepStatus.FALLBACK_SHIFT, solver_status,
                                   previous.valid_steps - 1)
    a = braking_accelerations(meas.v_av_mps, controller.settings)
    return controller._rollout(a, StepStatus.FALLBACK_BRAKE, solver_status)


def gp_terms(predictor, plan: Plan | None, settings: MpcSettings) -> GpTerms:
    """Dynamic GP prediction with ``predictor.predict`` (numpy): the plan's N+1 points at once.

    The reference for what the controller's batched GP computes inside its plan function;
    zero terms without a plan.
    """
    if plan is None:
        return GpTerms.zeros(settings.horizon_steps)
    mean, var = predictor.predict(plan.gp_inputs(), include_noise=settings.gp_include_noise)
    return GpTerms.of(mean, spread_of(var, settings.gp_spread))
