"""Nominal MPC and chance-constrained GP-MPC of a platoon of ``n_av`` AVs and one HV (eq. 17).

The optimisation problem is built once per run as a CasADi ``qpsol`` (or, as a config option,
``nlpsol`` with IPOPT) over the accelerations and the gap slacks, with everything that changes
from step to step as its parameter vector: AV states, the HV's measured velocity and position,
the 4-step histories the ARX needs, the velocity reference and, for the GP-MPC, the GP means and
spreads of the dynamic GP prediction. With those fixed the problem is a convex QP.

Formulation (0-based horizon index ``j = 0..N``, ``j = 0`` the measured state; AV ``m = 0..M-1``,
``m = M-1`` the last AV, the one the HV follows):

- AVs, eq. (17b): ``v[m,j+1] = v[m,j] + T a[m,j]``, ``p[m,j+1] = p[m,j] + T v[m,j]``.
- HV ARX, eq. (17c): ``vh[0]`` measured; for ``j >= 1``
  ``vh[j] = -sum_i c_i vh[j-i] + sum_i b_i v[M-1,j-i]`` (negative indices: the measured histories).
  The recursion runs on ARX velocities, as eq. (17c) and the published code do.
- GP terms: ``mu[0] = s[0] = 0`` (``vh[0]`` is measured, so already corrected); for ``j >= 1``
  ``mu[j] = gp_mean[j - 1 + shift]`` and ``s[j] = gp_spread[j - 1 + shift]``, where ``gp_mean``,
  ``gp_spread`` (``N + 1`` values) are the GP evaluated at the previous plan's points
  ``(vh_gp[i], v[M-1,i])``, ``i = 0..N``, and ``shift`` (``gp_plan_shift_steps``) is 0 when the
  previous plan's point ``i`` is used at horizon index ``i`` (the published code) or 1 when it is
  moved to the time it belongs to in the current horizon.
- GP-corrected HV velocity ``vh_gp[j] = vh[j] + mu[j]``; position mean, eq. (17d):
  ``ph[0]`` measured, ``ph[j] = ph[j-1] + T vh_gp[j-1]``; position variance, eq. (17e):
  ``Sigma[0] = 0``, ``Sigma[j] = Sigma[j-1] + T^2 s[j-1]``. With ``shift = 0`` this is the
  published ``ph[i] = ph[i-1] + T vh[i-1] + T mu[i-2]``, ``Sigma[i] = Sigma[i-1] + T^2 s[i-2]``
  (1-based, ``i >= 3``). ``gp_spread`` is the GP's variance (eq. 12b) or standard deviation
  (published code), with or without the noise variance, by config.
- Cost, eq. (17a), plus optional smoothing terms (published code)::

      sum_m sum_{j<N} R a[m,j]^2 + sum_{j=1..N} [Q1 (v[0,j] - vref[j])^2
                                   + Q2 sum_{m>=1} (v[m,j] - v[m-1,j])^2]
      + q_dv sum_m sum_{j<N} (v[m,j+1] - v[m,j])^2 + r_da sum_m sum_{j<N-1} (a[m,j+1] - a[m,j])^2
      + w1 sum(slack) + w2 sum(slack^2)

  (the published velocity terms also include ``j = 0``, a constant that does not move the plan).
- Constraints, ``j = 1..N``: ``v_min <= v[m,j] <= v_max``; ``a_min <= a[m,j] <= a_max`` (bounds);
  eq. (17f) ``p[m-1,j] - p[m,j] + slack >= Delta``; eq. (17g)
  ``p[M-1,j] - ph[j] + slack >= Delta + Phi^-1(p_def) sqrt(Sigma[j])``; ``slack >= 0``.
  The nominal MPC is the same problem without GP parameters (``mu = s = 0``, plain ``Delta``).

  One slack per gap constraint, with the exact penalty ``w1`` per metre (larger than any
  multiplier, so a slack is non-zero only where the constraint cannot be met; the small ``w2``
  keeps the QP strictly convex). At ``j = 1`` the gaps are fixed by the measured state, so a
  slack there reports a violation the controller can no longer change.

Dynamic GP prediction (Sec. "Dynamic sparse GP prediction"): right after each solve the sparse
GP is evaluated in one batched call at the new plan's N+1 points (its GP-corrected HV velocity
and last-AV velocity), inside the same CasADi call that rolls the plan out
(:func:`plan_function`); its mean and spread are the GP parameters of the next step's problem
(:attr:`Plan.gp_next`). The first step has no previous plan and zero GP terms, as in the
published code.

Every solution is checked before it is returned: solver success (``stats()["success"]``),
bounds within ``feasibility_tol``, the states rolled out from the accelerations (so the dynamics
hold exactly), and the gap shortfall, reported as the plan's slack. A failed solve is retried
once with a freshly built solver (a failed qpOASES hot start otherwise breaks every later
solve); if that fails too, or the check fails, the step gets the fallback plan
(:func:`fallback_plan`): the previous plan shifted by one step, or full braking when none is
left. The solver and the plan Function are evaluated in place on preallocated
arrays (:class:`Bound`), so a step converts nothing between numpy and CasADi.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import time
from collections.abc import Mapping
from statistics import NormalDist

import casadi as ca
import numpy as np

from mixedplatoon.arx import ARX_ORDER, ArxModel

#: Solver names: CasADi ``qpsol`` plugins, plus ``ipopt`` through ``nlpsol``.
QP_SOLVERS = ("qpoases", "osqp", "hpipm", "daqp", "proxqp", "highs", "qrqp")
NLP_SOLVERS = ("ipopt",)
GP_SPREADS = ("variance", "std")

#: Solvers whose CasADi interface takes no initial guess (DAQP sets up and solves every QP
#: from scratch): the controller does not prepare a warm start for them.
COLD_START_SOLVERS = ("daqp",)
#: DAQP's exit flags (``stats()["return_status"]``), named in a failed step's solver status.
DAQP_EXIT_FLAGS = {2: "soft optimal", -1: "infeasible", -2: "cycling", -3: "unbounded",
                   -4: "iteration limit", -5: "nonconvex",
                   -6: "overdetermined initial working set"}

#: Step status values: a verified solution (with or without slack) or a fallback.
STATUS_OK = "ok"
STATUS_SLACK = "slack"
STATUS_FALLBACK_SHIFT = "fallback_shift"
STATUS_FALLBACK_BRAKE = "fallback_brake"
FALLBACK_STATUSES = (STATUS_FALLBACK_SHIFT, STATUS_FALLBACK_BRAKE)


@dataclasses.dataclass(frozen=True)
class MpcSettings:
    """Controller parameters (config section ``control``); units in the names."""

    dt_s: float
    horizon_steps: int
    q_ref: float
    q_follow: float
    r_acc: float
    q_dv: float
    r_da: float
    a_min_mps2: float
    a_max_mps2: float
    v_min_mps: float
    v_max_mps: float
    gap_m: float
    p_def: float
    slack_l1_weight: float
    slack_l2_weight: float
    gp_spread: str
    gp_include_noise: bool
    gp_plan_shift_steps: int
    solver: str
    solver_options: Mapping[str, object]
    feasibility_tol: float
    warm_start: bool
    jit_plan_function: bool

    #: Config keys, in field order (config ``horizon`` is the field ``horizon_steps``).
    KEYS = (
        "dt_s", "horizon", "q_ref", "q_follow", "r_acc", "q_dv", "r_da", "a_min_mps2",
        "a_max_mps2", "v_min_mps", "v_max_mps", "gap_m", "p_def", "slack_l1_weight",
        "slack_l2_weight", "gp_spread", "gp_include_noise", "gp_plan_shift_steps", "solver",
        "solver_options", "feasibility_tol", "warm_start", "jit_plan_function",
    )

    def __post_init__(self):
        checks = [
            ("dt_s", self.dt_s > 0, "a positive number"),
            ("horizon_steps", self.horizon_steps >= 2, "an integer >= 2"),
            ("a_min_mps2", self.a_min_mps2 < 0 < self.a_max_mps2, "a_min < 0 < a_max"),
            ("v_min_mps", self.v_min_mps < self.v_max_mps, "v_min < v_max"),
            ("p_def", 0.5 <= self.p_def < 1.0, "a probability in [0.5, 1)"),
            ("gp_spread", self.gp_spread in GP_SPREADS, f"one of {GP_SPREADS}"),
            ("gp_plan_shift_steps", self.gp_plan_shift_steps in (0, 1), "0 or 1"),
            ("solver", self.solver in QP_SOLVERS + NLP_SOLVERS,
             f"one of {QP_SOLVERS + NLP_SOLVERS}"),
            ("slack_l1_weight", self.slack_l1_weight > 0, "a positive number"),
            ("slack_l2_weight", self.slack_l2_weight >= 0, "a non-negative number"),
        ]
        for key, ok, expected in checks:
            if not ok:
                raise ValueError(f"control parameter {key!r} = {getattr(self, key)!r}: "
                                 f"expected {expected}")

    @classmethod
    def from_params(cls, params: Mapping[str, object], solver: str | None = None
                    ) -> MpcSettings:
        """Settings from the ``control`` config mapping.

        ``params["solver_options"]`` maps solver name -> CasADi options; the chosen solver's
        (``solver``, else ``params["solver"]``) are kept.
        """
        missing = [k for k in cls.KEYS if k not in params]
        if missing:
            raise ValueError(f"control parameters: missing keys {missing}")
        values = {k: params[k] for k in cls.KEYS}
        values["horizon_steps"] = values.pop("horizon")
        if solver is not None:
            values["solver"] = solver
        all_options = values["solver_options"] or {}
        if not isinstance(all_options, Mapping):
            raise ValueError("control parameter 'solver_options': expected a mapping "
                             f"solver name -> options, got {all_options!r}")
        values["solver_options"] = dict(all_options.get(values["solver"]) or {})
        for key in ("horizon_steps", "gp_plan_shift_steps"):
            values[key] = int(values[key])
        for key in ("gp_include_noise", "warm_start", "jit_plan_function"):
            values[key] = bool(values[key])
        for key in values:
            if key not in ("horizon_steps", "gp_plan_shift_steps", "gp_include_noise",
                           "warm_start", "jit_plan_function", "gp_spread", "solver",
                           "solver_options"):
                values[key] = float(values[key])
        return cls(**values)

    @property
    def z_score(self) -> float:
        """``Phi^-1(p_def)``."""
        return NormalDist().inv_cdf(self.p_def)


@dataclasses.dataclass(frozen=True)
class Measurement:
    """What the controller knows at one step (arrays float64).

    ``v_hv_hist_mps`` and ``v_last_hist_mps`` are the 4 previous HV and last-AV velocities,
    most recent first; ``v_ref_mps`` the lead reference at horizon points ``0..N``.
    """

    p_av_m: np.ndarray
    v_av_mps: np.ndarray
    p_hv_m: float
    v_hv_mps: float
    v_hv_hist_mps: np.ndarray
    v_last_hist_mps: np.ndarray
    v_ref_mps: np.ndarray


@dataclasses.dataclass(frozen=True)
class GpTerms:
    """GP mean (m/s) and spread (variance (m/s)^2 or std m/s) at the previous plan's N+1 points."""

    mean_mps: np.ndarray
    spread: np.ndarray

    @classmethod
    def zeros(cls, horizon_steps: int) -> GpTerms:
        return cls(np.zeros(horizon_steps + 1), np.zeros(horizon_steps + 1))


@dataclasses.dataclass(frozen=True, eq=False)
class Plan:
    """One step's plan: inputs, the states rolled out from them, and how it came about."""

    a_av_mps2: np.ndarray        # (M, N)
    v_av_mps: np.ndarray         # (M, N+1)
    p_av_m: np.ndarray           # (M, N+1)
    v_hv_arx_mps: np.ndarray     # (N+1,)
    v_hv_gp_mps: np.ndarray      # (N+1,)
    p_hv_m: np.ndarray           # (N+1,)
    var_p_hv_m2: np.ndarray      # (N+1,)
    tightening_m: np.ndarray     # (N+1,)
    gp_next_vector: np.ndarray | None  # GP [mean; spread] at this plan's points (GP-MPC)
    slack_m: float               # largest gap shortfall of the planned trajectory (>= 0)
    violation: float             # largest bound violation (a, v); 0 when within bounds
    status: str                  # one of the STATUS_* values
    solver_status: str           # "" for a clean solve; else what failed (and any recovery)
    valid_steps: int             # inputs of this plan a shifted fallback may still use
    x: np.ndarray                # raw decision vector and multipliers (warm start)
    lam_x: np.ndarray
    lam_g: np.ndarray

    @property
    def first_acceleration(self) -> np.ndarray:
        return self.a_av_mps2[:, 0]

    @property
    def failed(self) -> bool:
        return self.status in FALLBACK_STATUSES

    @property
    def gp_next(self) -> GpTerms | None:
        """The GP at this plan's points: the GP terms of the next step (GP-MPC only)."""
        if self.gp_next_vector is None:
            return None
        mean, spread = np.split(self.gp_next_vector, 2)
        return GpTerms(mean, spread)

    def gp_inputs(self) -> np.ndarray:
        """``(N+1, 2)`` GP inputs of this plan: (GP-corrected HV velocity, last-AV velocity)."""
        return np.column_stack([self.v_hv_gp_mps, self.v_av_mps[-1]])


@dataclasses.dataclass(frozen=True)
class ParameterLayout:
    """Where each measured quantity sits in the problem's parameter vector ``theta``."""

    n_av: int
    horizon_steps: int
    use_gp: bool

    @functools.cached_property
    def slices(self) -> dict[str, slice]:
        n1 = self.horizon_steps + 1
        sizes = [("p_av", self.n_av), ("v_av", self.n_av), ("p_hv", 1), ("v_hv", 1),
                 ("v_hv_hist", ARX_ORDER), ("v_last_hist", ARX_ORDER), ("v_ref", n1)]
        if self.use_gp:
            sizes += [("gp_mean", n1), ("gp_spread", n1)]
        return _stack_slices(sizes)

    @property
    def size(self) -> int:
        return max(s.stop for s in self.slices.values())


def _stack_slices(sizes: list[tuple[str, int]]) -> dict[str, slice]:
    out, start = {}, 0
    for name, size in sizes:
        out[name] = slice(start, start + size)
        start += size
    return out


def _predict_symbolic(settings: MpcSettings, arx: ArxModel, layout: ParameterLayout,
                      a: ca.SX, theta: ca.SX) -> dict[str, ca.SX]:
    """States over the horizon as expressions of the accelerations ``a`` and parameters."""
    M, N, T = layout.n_av, layout.horizon_steps, settings.dt_s
    par = {name: theta[s] for name, s in layout.slices.items()}
    v = [[par["v_av"][m]] for m in range(M)]
    p = [[par["p_av"][m]] for m in range(M)]
    for m in range(M):
        for j in range(N):
            v[m].append(v[m][j] + T * a[m * N + j])
            p[m].append(p[m][j] + T * v[m][j])

    def last_av_velocity(j):
        return v[M - 1][j] if j >= 0 else par["v_last_hist"][-j - 1]

    vh = [par["v_hv"][0]]

    def hv_velocity(j):
        return vh[j] if j >= 0 else par["v_hv_hist"][-j - 1]

    for j in range(1, N + 1):
        vh.append(sum(-arx.c[i - 1] * hv_velocity(j - i) + arx.b[i - 1] * last_av_velocity(j - i)
                      for i in range(1, ARX_ORDER + 1)))
    shift = settings.gp_plan_shift_steps
    zero = ca.SX(0)
    if layout.use_gp:
        mu = [zero] + [par["gp_mean"][j - 1 + shift] for j in range(1, N + 1)]
        spread = [zero] + [par["gp_spread"][j - 1 + shift] for j in range(1, N + 1)]
    else:
        mu = spread = [zero] * (N + 1)
    vh_gp = [vh[j] + mu[j] for j in range(N + 1)]
    ph, var = [par["p_hv"][0]], [zero]
    for j in range(1, N + 1):
        ph.append(ph[j - 1] + T * vh_gp[j - 1])
        var.append(var[j - 1] + T**2 * spread[j - 1])
    z = settings.z_score
    tight = [z * ca.sqrt(var_j) if layout.use_gp else zero for var_j in var]
    return {
        "v_av": ca.horzcat(*[ca.vertcat(*row) for row in v]),   # (N+1, M)
        "p_av": ca.horzcat(*[ca.vertcat(*row) for row in p]),
        "v_hv_arx": ca.vertcat(*vh),
        "v_hv_gp": ca.vertcat(*vh_gp),
        "p_hv": ca.vertcat(*ph),
        "var_p_hv": ca.vertcat(*var),
        "tightening": ca.vertcat(*tight),
        "v_ref": par["v_ref"],
    }


def _plan_checks(settings: MpcSettings, a: ca.SX, pred: Mapping[str, ca.SX]) -> dict[str, ca.SX]:
    """How far a plan is from its constraints, as expressions of ``a`` and the parameters.

    ``violation``: the largest bound violation (accelerations, velocities at ``j >= 1``), 0 within
    bounds; ``shortfall``: the largest gap shortfall, AV-AV and HV (with the tightening), 0 when
    every gap constraint holds without slack. Computed in the compiled plan function, so a
    step's check costs no numpy calls.
    """
    v, pos = pred["v_av"][1:, :], pred["p_av"][1:, :]
    bound_excess = ca.vertcat(settings.a_min_mps2 - a, a - settings.a_max_mps2,
                              ca.vec(settings.v_min_mps - v), ca.vec(v - settings.v_max_mps))
    gap_excess = settings.gap_m + pred["tightening"][1:] - (pos[:, -1] - pred["p_hv"][1:])
    if pos.shape[1] > 1:
        gap_excess = ca.vertcat(gap_excess, ca.vec(settings.gap_m - (pos[:, :-1] - pos[:, 1:])))
    return {"violation": ca.fmax(0, ca.mmax(bound_excess)),
            "shortfall": ca.fmax(0, ca.mmax(gap_excess))}


ROLLOUT_OUTPUTS = ("v_av", "p_av", "v_hv_arx", "v_hv_gp", "p_hv", "var_p_hv", "tightening",
                   "violation", "shortfall")


@dataclasses.dataclass(frozen=True, eq=False)
class Problem:
    """The symbolic QP: ``x = [a (M*N, AV-major); slack (M*N)]``, parameter ``p`` (theta)."""

    layout: ParameterLayout
    x: ca.SX
    p: ca.SX
    f: ca.SX
    g: ca.SX
    lbx: np.ndarray
    ubx: np.ndarray
    lbg: np.ndarray
    ubg: np.ndarray
    rollout: ca.Function     # (a, theta) -> ROLLOUT_OUTPUTS, (N+1, M) matrices for the AVs

    @property
    def n_acc(self) -> int:
        return self.layout.n_av * self.layout.horizon_steps

    @property
    def n_x(self) -> int:
        return self.x.numel()

    @property
    def n_g(self) -> int:
        return self.g.numel()


def build_problem(settings: MpcSettings, arx: ArxModel, n_av: int, use_gp: bool) -> Problem:
    """Eq. (17a-h) as a parametric QP in the accelerations and gap slacks (see module doc)."""
    if n_av < 1:
        raise ValueError(f"n_av = {n_av}: expected at least one AV")
    layout = ParameterLayout(n_av, settings.horizon_steps, use_gp)
    M, N = n_av, settings.horizon_steps
    a = ca.SX.sym("a", M * N)
    slack = ca.SX.sym("slack", M * N)   # (M-1)*N AV-AV gaps, then N HV gaps
    theta = ca.SX.sym("theta", layout.size)
    pred = _predict_symbolic(settings, arx, layout, a, theta)
    v, pos, v_ref = pred["v_av"], pred["p_av"], pred["v_ref"]

    cost = 0
    for m in range(M):
        for j in range(N):
            cost += settings.r_acc * a[m * N + j] ** 2
            cost += settings.q_dv * (v[j + 1, m] - v[j, m]) ** 2
            if j < N - 1:
                cost += settings.r_da * (a[m * N + j + 1] - a[m * N + j]) ** 2
    for j in range(1, N + 1):
        cost += settings.q_ref * (v[j, 0] - v_ref[j]) ** 2
        for m in range(1, M):
            cost += settings.q_follow * (v[j, m] - v[j, m - 1]) ** 2
    cost += settings.slack_l1_weight * ca.sum1(slack) + settings.slack_l2_weight * ca.sumsqr(slack)

    g, lbg, ubg = [], [], []
    for m in range(M):
        for j in range(1, N + 1):
            g.append(v[j, m])
            lbg.append(settings.v_min_mps)
            ubg.append(settings.v_max_mps)
    k = 0
    for m in range(1, M):
        for j in range(1, N + 1):
            g.append(pos[j, m - 1] - pos[j, m] + slack[k])
            lbg.append(settings.gap_m)
            ubg.append(np.inf)
            k += 1
    for j in range(1, N + 1):
        g.append(pos[j, M - 1] - pred["p_hv"][j] - pred["tightening"][j] + slack[k])
        lbg.append(settings.gap_m)
        ubg.append(np.inf)
        k += 1

    pred.update(_plan_checks(settings, a, pred))
    rollout = ca.Function("rollout", [a, theta], [pred[name] for name in ROLLOUT_OUTPUTS],
                          ["a", "theta"], list(ROLLOUT_OUTPUTS))
    lbx = np.concatenate([np.full(M * N, settings.a_min_mps2), np.zeros(M * N)])
    ubx = np.concatenate([np.full(M * N, settings.a_max_mps2), np.full(M * N, np.inf)])
    return Problem(layout, ca.vertcat(a, slack), theta, cost, ca.vertcat(*g), lbx, ubx,
                   np.array(lbg), np.array(ubg), rollout)


def make_solver(problem: Problem, solver: str, options: Mapping[str, object]) -> ca.Function:
    """A CasADi solver for ``problem``: ``qpsol`` for the QP plugins, ``nlpsol`` for IPOPT.

    ``error_on_fail`` is off: the controller reads ``stats()["success"]`` after every solve and
    turns a failure (or a hit limit) into a recorded fallback.
    """
    spec = {"x": problem.x, "p": problem.p, "f": problem.f, "g": problem.g}
    opts = {**dict(options), "error_on_fail": False}
    if solver in NLP_SOLVERS:
        # No parameter multipliers: d sqrt(Sigma)/dp is infinite where Sigma = 0.
        return ca.nlpsol("mpc", solver, spec, {"calc_lam_p": False, **opts})
    if solver in QP_SOLVERS:
        return ca.qpsol("mpc", solver, spec, opts)
    raise ValueError(f"control parameter 'solver' = {solver!r}: expected one of "
                     f"{QP_SOLVERS + NLP_SOLVERS}")


@dataclasses.dataclass(frozen=True, eq=False)
class Bound:
    """A CasADi Function with its inputs and outputs bound to numpy arrays.

    Calling it evaluates the Function in place through ``Function.buffer()``: no conversions,
    a fraction of a microsecond of overhead. Arrays hold CasADi's column-major data; pass
    ``args``/``res`` views to share memory between Functions (e.g. the GP writing straight into
    the solver's parameter vector).
    """

    function: ca.Function
    args: dict
    res: dict
    buffer: object
    evaluate: object

    @classmethod
    def bind(cls, function: ca.Function, args: Mapping[str, np.ndarray] | None = None,
             res: Mapping[str, np.ndarray] | None = None) -> Bound:
        buffer, evaluate = function.buffer()
        bound_args, bound_res = {}, {}
        for kind, names, sizes, given, out, setter in (
            ("input", function.name_in(), [function.numel_in(i) for i in range(function.n_in())],
             args or {}, bound_args, buffer.set_arg),
            ("output", function.name_out(),
             [function.numel_out(i) for i in range(function.n_out())], res or {}, bound_res,
             buffer.set_res),
        ):
            for i, (name, size) in enumerate(zip(names, sizes)):
                array = given.get(name)
                if array is None:
                    array = np.zeros(size)
                if array.size != size or array.dtype != np.float64 or \
                        not array.flags.c_contiguous:
                    raise ValueError(f"{function.name()} {kind} {name!r}: expected a contiguous "
                                     f"float64 array of {size} values, got {array.shape} "
                                     f"{array.dtype}")
                setter(i, memoryview(array.reshape(-1)))
                out[name] = array
        return cls(function, bound_args, bound_res, buffer, evaluate)

    def __call__(self) -> None:
        self.evaluate()

    def stats(self) -> dict:
        return self.buffer.stats()


def gp_batch_function(predictor, settings: MpcSettings) -> ca.Function:
    """Dynamic GP prediction: the GP at a plan's N+1 points in one batched CasADi evaluation.

    Inputs ``v_hv`` and ``v_last`` (N+1 each: GP-corrected HV and last-AV velocities); output
    ``gp`` = ``[mean; spread]`` (2 (N+1)), the spread being the variance or the standard
    deviation, with or without the noise variance, as configured. Formulas of
    :mod:`mixedplatoon.gp_predict` on its exported arrays, ``mean = k @ alpha`` and
    ``var = outputscale - |var_minus k|^2 + |var_plus k|^2``, the two variance terms folded
    into one quadratic form ``k^T (var_plus^T var_plus - var_minus^T var_minus) k``.

    One point is a scalar (SX) expression with the GP's arrays as constants, mapped serially
    over the N+1 points: compiled, that is one short loop body (about 650 operations) that
    stays in the instruction cache, measured faster in the closed loop than both the matrix
    (MX) form and the fully unrolled N+1 points. :func:`check_gp_batch` compares it with
    ``predictor.predict`` when a controller is built.
    """
    n1 = settings.horizon_steps + 1
    points = np.asarray(predictor.points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 2:
        raise ValueError(f"GP predictor points have shape {points.shape}, expected (m, 2) "
                         "(HV velocity, last-AV velocity)")
    inv_ls = 1.0 / np.asarray(predictor.lengthscales, dtype=np.float64)
    scaled_points = points * inv_ls
    sf2 = float(predictor.outputscale)
    quad = predictor.var_plus.T @ predictor.var_plus - predictor.var_minus.T @ predictor.var_minus

    x_hv, x_last = ca.SX.sym("v_hv"), ca.SX.sym("v_last")
    k = ca.exp(-0.5 * ((x_hv * inv_ls[0] - ca.DM(scaled_points[:, 0])) ** 2
                       + (x_last * inv_ls[1] - ca.DM(scaled_points[:, 1])) ** 2))  # kernel / sf2
    mean = ca.dot(k, ca.DM(sf2 * predictor.alpha))
    var = ca.fmax(sf2 + _symmetric_quadratic_form(sf2**2 * quad, k), 0.0)
    if settings.gp_include_noise:
        var = var + float(predictor.noise_variance)
    spread = var if settings.gp_spread == "variance" else ca.sqrt(var)
    one_point = ca.Function("gp_point", [x_hv, x_last], [ca.vertcat(mean, spread)])

    v_hv, v_last = ca.MX.sym("v_hv", n1), ca.MX.sym("v_last", n1)
    at_points = one_point.map(n1, "serial")(v_hv.T, v_last.T)         # (2, n1)
    return ca.Function("gp_batch", [v_hv, v_last],
                       [ca.vertcat(at_points[0, :].T, at_points[1, :].T)],
                       ["v_hv", "v_last"], ["gp"])


def _symmetric_quadratic_form(matrix: np.ndarray, k: ca.SX) -> ca.SX:
    """``k^T matrix k`` for a symmetric ``matrix``, from its upper triangle only:
    ``sum_i k_i (M_ii k_i + sum_{j>i} 2 M_ij k_j)``, about half the operations and constants
    of the dense product."""
    n = matrix.shape[0]
    upper = [ca.dot(k[i:], ca.DM(np.concatenate([[matrix[i, i]], 2.0 * matrix[i, i + 1:]])))
             for i in range(n)]
    return ca.dot(k, ca.vertcat(*upper))


def check_gp_batch(function: ca.Function, predictor, settings: MpcSettings,
                   rtol: float = 1e-8) -> float:
    """Largest deviation of :func:`gp_batch_function` from ``predictor.predict``; raises above
    ``rtol`` (relative to the output scale) on the GP's own points and a grid around them."""
    n1 = settings.horizon_steps + 1
    points = np.asarray(predictor.points, dtype=np.float64)
    low, high = points.min(axis=0), points.max(axis=0)
    span = np.maximum(high - low, 1.0)
    grid = np.linspace(low - 0.2 * span, high + 0.2 * span, 40)
    probe = np.vstack([points, grid, grid[:, ::-1]])
    probe = np.vstack([probe, probe[: (-len(probe)) % n1]])
    worst = 0.0
    for block in probe.reshape(-1, n1, 2):
        out = np.asarray(function(block[:, 0], block[:, 1])).ravel()
        mean, var = predictor.predict(block, include_noise=settings.gp_include_noise)
        spread = var if settings.gp_spread == "variance" else np.sqrt(var)
        scale = max(float(predictor.outputscale), 1e-12)
        dev = max(np.max(np.abs(out[:n1] - mean)) / np.sqrt(scale),
                  np.max(np.abs(out[n1:] - spread)) / (scale if settings.gp_spread == "variance"
                                                       else np.sqrt(scale)))
        worst = max(worst, float(dev))
    if worst > rtol:
        raise ValueError(f"batched GP deviates from GPPredictor.predict by {worst:.2e} "
                         f"(relative to the output scale; tolerance {rtol:.0e})")
    return worst


def plan_function(problem: Problem, gp: ca.Function | None) -> ca.Function:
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


#: Compiler flags tried in turn by :func:`jit_compiled`; the code runs on the machine that
#: compiles it, so it may use that machine's instruction set.
JIT_FLAG_SETS = (("-O3", "-march=native"), ("-O2",))


def jit_compiled(function: ca.Function) -> tuple[ca.Function, str]:
    """``function`` compiled to C by CasADi's JIT (the system C compiler), or, when that is not
    possible, ``function`` itself; with ``"jit"`` or ``"interpreted (<why>)"``.

    The function is compiled as it is, not expanded to scalar operations: expanded, the GP's
    serial map over the N+1 points (:func:`gp_batch_function`) is unrolled into straight-line
    code N+1 times as long, which is faster in a hot benchmark loop but, run once per control
    step with the caches cold, measured about 3x slower than the compiled loop.
    """
    inputs = [ca.MX.sym(function.name_in(i), function.sparsity_in(i))
              for i in range(function.n_in())]
    reason = "compilation failed"
    for flags in JIT_FLAG_SETS:
        try:
            compiled = ca.Function(f"{function.name()}_jit", inputs, function(*inputs),
                                   function.name_in(), function.name_out(),
                                   {"jit": True, "compiler": "shell", "jit_temp_suffix": True,
                                    "jit_options": {"flags": list(flags), "verbose": False}})
            compiled(*[np.zeros(function.sparsity_in(i).shape)
                       for i in range(function.n_in())])
        except RuntimeError as err:
            reason = (str(err).strip().splitlines() or [reason])[-1][:120]
            continue
        return compiled, "jit"
    return function, f"interpreted (JIT unavailable: {reason})"


@dataclasses.dataclass(frozen=True, eq=False)
class MpcController:
    """A controller built once: problem, solver, plan function and the checks of every plan.

    Solver and plan function share preallocated arrays (:class:`Bound`), so a step converts
    nothing. ``step(meas, previous)`` is the closed-loop step: the GP-MPC takes its GP terms
    from ``previous.gp_next`` (zero without a previous plan, as the published code starts);
    ``solve(meas, gp, previous)`` solves with given GP terms. Plans returned own copies of their
    arrays. Not thread-safe: one controller, one loop.
    """

    settings: MpcSettings
    arx: ArxModel
    n_av: int
    use_gp: bool
    problem: Problem
    solver: Bound
    plan_fn: Bound
    build_s: float
    plan_function_kind: str      # "jit" (compiled C) or "interpreted" (and why)

    @classmethod
    def build(cls, settings: MpcSettings, arx: ArxModel, n_av: int, use_gp: bool,
              gp_predictor=None, gp_function: ca.Function | None = None) -> MpcController:
        """Build once; the GP-MPC (``use_gp``) needs the sparse ``gp_predictor`` (or its
        :func:`gp_batch_function`, already checked, as ``gp_function``)."""
        if use_gp and gp_predictor is None and gp_function is None:
            raise ValueError("the GP-MPC needs a GP predictor (the sparse GP)")
        started = time.perf_counter()
        problem = build_problem(settings, arx, n_av, use_gp)
        solver = Bound.bind(
            make_solver(problem, settings.solver, settings.solver_options),
            args={"lbx": problem.lbx.copy(), "ubx": problem.ubx.copy(),
                  "lbg": problem.lbg.copy(), "ubg": problem.ubg.copy()})
        gp = gp_function if use_gp else None
        if use_gp and gp is None:
            gp = gp_batch_function(gp_predictor, settings)
            check_gp_batch(gp, gp_predictor, settings)
        function, kind = plan_function(problem, gp), "interpreted"
        if settings.jit_plan_function:
            function, kind = jit_compiled(function)
        plan_fn = Bound.bind(function, args={"theta": solver.args["p"]})
        return cls(settings, arx, n_av, use_gp, problem, solver, plan_fn,
                   time.perf_counter() - started, kind)

    @property
    def name(self) -> str:
        return "gpmpc" if self.use_gp else "nominal"

    def _set_measurement(self, meas: Measurement) -> None:
        if len(meas.p_av_m) != self.n_av:
            raise ValueError(f"measurement of {len(meas.p_av_m)} AVs for a controller of "
                             f"{self.n_av}")
        sl, theta = self.problem.layout.slices, self.solver.args["p"]
        theta[sl["p_av"]] = meas.p_av_m
        theta[sl["v_av"]] = meas.v_av_mps
        theta[sl["p_hv"]] = meas.p_hv_m
        theta[sl["v_hv"]] = meas.v_hv_mps
        theta[sl["v_hv_hist"]] = meas.v_hv_hist_mps
        theta[sl["v_last_hist"]] = meas.v_last_hist_mps
        theta[sl["v_ref"]] = meas.v_ref_mps

    def _set_gp(self, gp: GpTerms | None) -> None:
        if self.use_gp:
            sl, theta = self.problem.layout.slices, self.solver.args["p"]
            theta[sl["gp_mean"]] = 0.0 if gp is None else gp.mean_mps
            theta[sl["gp_spread"]] = 0.0 if gp is None else gp.spread

    def _set_gp_vector(self, gp: np.ndarray | None) -> None:
        """``[mean; spread]`` into the GP part of the parameters in one assignment."""
        if self.use_gp:
            self._gp_parameters[:] = 0.0 if gp is None else gp

    @functools.cached_property
    def _gp_parameters(self) -> np.ndarray:
        """The view of the solver's parameter vector that holds ``[gp_mean; gp_spread]``."""
        sl = self.problem.layout.slices
        return self.solver.args["p"][sl["gp_mean"].start: sl["gp_spread"].stop]

    def gp_terms_in_use(self) -> GpTerms:
        """The GP terms of the current parameters (zeros for the nominal MPC)."""
        if not self.use_gp:
            return GpTerms.zeros(self.settings.horizon_steps)
        sl, theta = self.problem.layout.slices, self.solver.args["p"]
        return GpTerms(theta[sl["gp_mean"]].copy(), theta[sl["gp_spread"]].copy())

    def _set_warm_start(self, previous: Plan | None) -> None:
        """Initial guess: the previous accelerations shifted by one step, its multipliers."""
        args, n_acc, N = self.solver.args, self.problem.n_acc, self.settings.horizon_steps
        if self.settings.solver in COLD_START_SOLVERS:
            return
        if (previous is None or not self.settings.warm_start
                or previous.lam_g.size != self.problem.n_g):
            args["x0"][:] = 0.0
            args["lam_x0"][:] = 0.0
            args["lam_g0"][:] = 0.0
            return
        x0 = args["x0"][:n_acc].reshape(self.n_av, N)
        x0[:, :-1] = previous.a_av_mps2[:, 1:]
        x0[:, -1] = previous.a_av_mps2[:, -1]
        args["x0"][n_acc:] = previous.x[n_acc:]
        args["lam_x0"][:] = previous.lam_x
        args["lam_g0"][:] = previous.lam_g

    def step(self, meas: Measurement, previous: Plan | None) -> Plan:
        """The closed-loop step: GP terms from the previous plan (GP-MPC), then the solve."""
        self._set_measurement(meas)
        self._set_gp_vector(None if previous is None else previous.gp_next_vector)
        return self._solve(meas, previous)

    def solve(self, meas: Measurement, gp: GpTerms | None = None,
              previous: Plan | None = None) -> Plan:
        """Solve one step with the given GP terms (zero when None); on failure the fallback."""
        self._set_measurement(meas)
        self._set_gp(gp)
        return self._solve(meas, previous)

    def reset_solver(self) -> None:
        """A new solver on the same arrays: its internal state (e.g. a qpOASES hot start that a
        failed solve left broken, or the last solve of an earlier run) starts afresh."""
        fresh = make_solver(self.problem, self.settings.solver, self.settings.solver_options)
        object.__setattr__(self, "solver",
                           Bound.bind(fresh, args=self.solver.args, res=self.solver.res))

    def _run_solver(self) -> tuple[bool, str]:
        try:
            self.solver()
            stats = self.solver.stats()
            success = bool(stats.get("success", False))
            status = "" if success else _status_text(self.settings.solver,
                                                     stats.get("return_status", "failed"))
        except RuntimeError as err:   # a plugin that raises despite error_on_fail=False
            success, status = False, _solver_message(err)
        if success and not np.all(np.isfinite(self.solver.res["x"])):
            success, status = False, "non-finite solution"
        return success, status

    def _solve(self, meas: Measurement, previous: Plan | None) -> Plan:
        self._set_warm_start(previous)
        success, solver_status = self._run_solver()
        if not success:
            # A failed solve can leave the solver's state broken (a qpOASES hot start then
            # fails on every later problem): reset it and retry this problem once, cold.
            first = solver_status
            self.reset_solver()
            self._set_warm_start(None)
            success, solver_status = self._run_solver()
            solver_status = f"{first}; after reset: {solver_status or 'solved'}"
        if not success:
            return fallback_plan(self, meas, previous, solver_status)
        res = self.solver.res
        plan = self._plan(res["x"].copy(), STATUS_OK, solver_status,
                          self.settings.horizon_steps, res["lam_x"].copy(), res["lam_g"].copy())
        if plan.violation > self.settings.feasibility_tol:
            return fallback_plan(self, meas, previous,
                                 f"bound violation {plan.violation:.2e} (m/s or m/s^2)")
        return plan

    def _plan(self, x: np.ndarray, status: str, solver_status: str, valid_steps: int,
              lam_x: np.ndarray, lam_g: np.ndarray) -> Plan:
        """Roll out the accelerations in ``x`` with the current parameters; check; copy out."""
        M = self.n_av
        self.plan_fn.args["a"][:] = x[: self.problem.n_acc]
        self.plan_fn()
        r = self.plan_fn.res
        slack, violation = float(r["shortfall"][0]), float(r["violation"][0])
        if status == STATUS_OK and slack > self.settings.feasibility_tol:
            status = STATUS_SLACK
        gp_next = None                       # no usable GP terms: the next step goes without
        if self.use_gp and math.isfinite(r["gp_sum"][0]):
            gp_next = r["gp"].copy()
        return Plan(x[: self.problem.n_acc].reshape(M, -1), r["v_av"].reshape(M, -1).copy(),
                    r["p_av"].reshape(M, -1).copy(), r["v_hv_arx"].copy(), r["v_hv_gp"].copy(),
                    r["p_hv"].copy(), r["var_p_hv"].copy(), r["tightening"].copy(), gp_next,
                    slack, violation, status, solver_status, valid_steps, x, lam_x, lam_g)

    def evaluate(self, a: np.ndarray, meas: Measurement, gp: GpTerms | None = None,
                 status: str = STATUS_OK, solver_status: str = "",
                 valid_steps: int | None = None) -> Plan:
        """The plan of accelerations ``a`` (M, N) from ``meas`` and ``gp``: rolled out, checked."""
        self._set_measurement(meas)
        self._set_gp(gp)
        return self.rollout_plan(a, status, solver_status, valid_steps)

    def rollout_plan(self, a: np.ndarray, status: str, solver_status: str,
                     valid_steps: int | None = None) -> Plan:
        """The plan of accelerations ``a`` (M, N) with the parameters of the current step."""
        a = np.asarray(a, dtype=np.float64).ravel()
        return self._plan(np.concatenate([a, np.zeros(a.size)]), status, solver_status,
                          self.settings.horizon_steps if valid_steps is None else valid_steps,
                          np.zeros(0), np.zeros(0))


def _status_text(solver: str, return_status: object) -> str:
    """A solver's return status as text; DAQP's numeric exit flags with their names."""
    if solver == "daqp" and return_status in DAQP_EXIT_FLAGS:
        return f"DAQP exit flag {return_status} ({DAQP_EXIT_FLAGS[return_status]})"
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
        return controller.rollout_plan(a, STATUS_FALLBACK_SHIFT, solver_status,
                                       previous.valid_steps - 1)
    a = braking_accelerations(meas.v_av_mps, controller.settings)
    return controller.rollout_plan(a, STATUS_FALLBACK_BRAKE, solver_status)


def gp_terms(predictor, plan: Plan | None, settings: MpcSettings) -> GpTerms:
    """Dynamic GP prediction with ``predictor.predict`` (numpy): the plan's N+1 points at once.

    The reference for what :func:`gp_batch_function` computes inside the controller; zero
    terms without a plan.
    """
    if plan is None:
        return GpTerms.zeros(settings.horizon_steps)
    mean, var = predictor.predict(plan.gp_inputs(), include_noise=settings.gp_include_noise)
    spread = var if settings.gp_spread == "variance" else np.sqrt(var)
    return GpTerms(mean, spread)
