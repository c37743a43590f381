"""The MPC problem's shared definitions: controller settings, the parameter vector, and the
interface every QP formulation implements.

A formulation (:mod:`mixedplatoon.control.qp_condensed`, the condensed QP in the accelerations)
builds eq. (17a-h) as a parametric CasADi problem ``min f(x; theta) s.t. lbg <= g(x; theta) <= ubg,
lbx <= x <= ubx`` and tells the controller, through :class:`QpProblem`, where the accelerations
sit in its decision vector, how to warm-start it from the previous solution, and how to roll an
acceleration plan out (``rollout``, with the plan checks of :func:`plan_checks`). The controller
(:mod:`mixedplatoon.control.mpc`) assumes no variable layout beyond that interface.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from collections.abc import Mapping
from statistics import NormalDist

import casadi as ca
import numpy as np

from mixedplatoon.models.arx import ARX_ORDER
from mixedplatoon.models.conformal import ConformalTightening
from mixedplatoon.models.gp_predict import GP_SPREADS


@dataclasses.dataclass(frozen=True)
class Solver:
    """What the controller needs to know of one solver (``control.solver``/``sparse_solver``).

    Attributes
    ----------
    name : str
        The config's name.
    interface : str
        ``qpsol`` (a CasADi QP plugin), ``nlpsol`` (``ipopt``) or ``native`` (called through
        its own package, :mod:`mixedplatoon.control.qp_native`).
    cold_start : bool
        Takes no initial guess, so the controller prepares no warm start: DAQP's CasADi
        interface sets up and solves every QP from scratch; the native ones start from their
        own point (PIQP, an interior-point method; the dual active-set method, from the
        unconstrained optimum).
    stateless : bool
        Every call sets up, solves and frees its QP (DAQP's CasADi interface: ``setup_daqp``,
        ``daqp_solve``, ``free_daqp_workspace``; its outputs are only written): a solve depends
        on its parameters alone, so one solver can take the problems of independent loops in
        turn (``mpc_lanes.MpcLanes``).
    ocp_structure : bool
        Needs the sparse QP's stage structure (CasADi options ``N``, ``nx``, ``nu``, ``ng``).
    retry : str or None
        The solver a failed solve is retried with before the fallback (PIQP, an interior-point
        method, where the dual active-set method stops).
    exit_flags : Mapping[int, str]
        Names of its numeric return statuses, for a failed step's solver status.
    """

    name: str
    interface: str
    cold_start: bool = False
    stateless: bool = False
    ocp_structure: bool = False
    retry: str | None = None
    exit_flags: Mapping[int, str] = dataclasses.field(default_factory=dict)


#: Every solver, in the order the config's messages list them.
SOLVER_TABLE = {solver.name: solver for solver in (
    Solver("qpoases", "qpsol"), Solver("osqp", "qpsol"),
    Solver("hpipm", "qpsol", ocp_structure=True),
    Solver("daqp", "qpsol", cold_start=True, stateless=True, exit_flags={
        2: "soft optimal", -1: "infeasible", -2: "cycling", -3: "unbounded",
        -4: "iteration limit", -5: "nonconvex", -6: "overdetermined initial working set"}),
    Solver("proxqp", "qpsol"), Solver("highs", "qpsol"), Solver("qrqp", "qpsol"),
    Solver("piqp", "qpsol"), Solver("fatrop", "qpsol", ocp_structure=True),
    Solver("ipopt", "nlpsol"),
    Solver("piqp_native", "native", cold_start=True),
    Solver("dual_active_set", "native", cold_start=True, retry="piqp_native"),
)}
SOLVERS = tuple(SOLVER_TABLE)


def solvers_where(**flags: object) -> tuple[str, ...]:
    """The names of the solvers whose :class:`Solver` fields equal ``flags``."""
    return tuple(name for name, solver in SOLVER_TABLE.items()
                 if all(getattr(solver, key) == value for key, value in flags.items()))


QP_SOLVERS = solvers_where(interface="qpsol")
NLP_SOLVERS = solvers_where(interface="nlpsol")
NATIVE_SOLVERS = solvers_where(interface="native")
#: QP formulations (config ``control.formulation``); each is a builder of a :class:`QpProblem`,
#: except ``auto``, which picks one of the two by the platoon's size
#: (:meth:`MpcSettings.for_platoon`).
FORMULATIONS = ("condensed", "sparse", "auto")
#: The HV predictors (config ``control.hv_predictor``; :mod:`mixedplatoon.control.hv_predictor`
#: defines them), the first the default, and those whose ARX starts from the free run. Here, not
#: there: every rule reads this module (the config's validation), so editing the predictor's code
#: reruns only the rules that run it.
HV_PREDICTORS = ("paper", "free_arx", "arx_measured")
FREE_RUN_PREDICTORS = ("free_arx",)
#: What a chance-constraint level p_def may be (eq. 17g: Phi^-1(p_def) >= 0 tightens).
P_DEF_EXPECTED = "a probability in [0.5, 1)"
#: How the GP-MPC tightens its HV gap constraint at ``j = 1..N``: ``gaussian``, eq. (17g)'s
#: ``Phi^-1(p_def) sqrt(Sigma_j)``; ``conformal``, the split-conformal quantiles ``q_j`` of
#: ``control/conformal.json`` at p_def (:mod:`mixedplatoon.models.conformal`), QP parameters.
TIGHTENINGS = ("gaussian", "conformal")


def valid_p_def(p_def: float) -> bool:
    """Whether ``p_def`` is :data:`P_DEF_EXPECTED`."""
    return 0.5 <= float(p_def) < 1.0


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
    formulation: str
    solver: str
    solver_options: Mapping[str, object]
    feasibility_tol: float
    warm_start: bool
    jit_plan_function: bool
    #: The sparse formulation's solver and its options (``solver`` is the condensed one's), and
    #: the ``auto`` crossover: sparse when ``n_av * horizon`` reaches it. Optional keys: a
    #: parameter set without them gets these defaults.
    sparse_solver: str = "hpipm"
    sparse_solver_options: Mapping[str, object] = dataclasses.field(default_factory=dict)
    auto_sparse_min_accelerations: int = 2**31
    #: The HV predictor (:mod:`mixedplatoon.control.hv_predictor`; ``paper`` the published code's).
    hv_predictor: str = "paper"
    #: The HV gap constraint's tightening (:data:`TIGHTENINGS`) and, for ``conformal``, its
    #: ``q_j`` (m), ``j = 1..N`` (set by :meth:`with_conformal`, not by the config).
    tightening: str = "gaussian"
    conformal_q_m: tuple[float, ...] = ()

    #: Config keys, in field order (config ``horizon`` is the field ``horizon_steps``).
    KEYS = (
        "dt_s", "horizon", "q_ref", "q_follow", "r_acc", "q_dv", "r_da", "a_min_mps2",
        "a_max_mps2", "v_min_mps", "v_max_mps", "gap_m", "p_def", "slack_l1_weight",
        "slack_l2_weight", "gp_spread", "gp_include_noise", "gp_plan_shift_steps", "formulation",
        "solver", "solver_options", "feasibility_tol", "warm_start", "jit_plan_function",
    )
    #: Optional config keys (defaults: the fields' defaults).
    OPTIONAL_KEYS = ("sparse_solver", "auto_sparse_min_accelerations", "hv_predictor")

    def __post_init__(self):
        checks = [
            ("dt_s", self.dt_s > 0, "a positive number"),
            ("horizon_steps", self.horizon_steps >= 2, "an integer >= 2"),
            ("a_min_mps2", self.a_min_mps2 < 0 < self.a_max_mps2, "a_min < 0 < a_max"),
            ("v_min_mps", self.v_min_mps < self.v_max_mps, "v_min < v_max"),
            ("p_def", valid_p_def(self.p_def), P_DEF_EXPECTED),
            ("gp_spread", self.gp_spread in GP_SPREADS, f"one of {GP_SPREADS}"),
            ("gp_plan_shift_steps", self.gp_plan_shift_steps in (0, 1), "0 or 1"),
            ("formulation", self.formulation in FORMULATIONS, f"one of {FORMULATIONS}"),
            ("solver", self.solver in SOLVERS, f"one of {SOLVERS}"),
            ("sparse_solver", self.sparse_solver in SOLVERS, f"one of {SOLVERS}"),
            ("auto_sparse_min_accelerations", self.auto_sparse_min_accelerations >= 1,
             "an integer >= 1"),
            ("slack_l1_weight", self.slack_l1_weight > 0, "a positive number"),
            ("slack_l2_weight", self.slack_l2_weight >= 0, "a non-negative number"),
            ("hv_predictor", self.hv_predictor in HV_PREDICTORS, f"one of {HV_PREDICTORS}"),
            ("tightening", self.tightening in TIGHTENINGS, f"one of {TIGHTENINGS}"),
            ("conformal_q_m", (len(self.conformal_q_m) == self.horizon_steps
                               and all(math.isfinite(q) for q in self.conformal_q_m))
             if self.tightening == "conformal" else not self.conformal_q_m,
             "N = horizon finite quantiles (m) with tightening 'conformal', none without"),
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
        values.update({k: params[k] for k in cls.OPTIONAL_KEYS if k in params})
        values["horizon_steps"] = values.pop("horizon")
        if solver is not None:
            values["solver"] = solver
        all_options = values["solver_options"] or {}
        if not isinstance(all_options, Mapping):
            raise ValueError("control parameter 'solver_options': expected a mapping "
                             f"solver name -> options, got {all_options!r}")
        values["solver_options"] = dict(all_options.get(values["solver"]) or {})
        values["sparse_solver_options"] = dict(
            all_options.get(values.get("sparse_solver", cls.sparse_solver)) or {})
        for key in ("horizon_steps", "gp_plan_shift_steps", "auto_sparse_min_accelerations"):
            if key not in values:
                continue
            values[key] = int(values[key])
        for key in ("gp_include_noise", "warm_start", "jit_plan_function"):
            values[key] = bool(values[key])
        for key in values:
            if key not in ("horizon_steps", "gp_plan_shift_steps", "gp_include_noise",
                           "warm_start", "jit_plan_function", "gp_spread", "formulation",
                           "solver", "solver_options", "sparse_solver", "sparse_solver_options",
                           "auto_sparse_min_accelerations", "hv_predictor"):
                values[key] = float(values[key])
        return cls(**values)

    def for_platoon(self, n_av: int) -> MpcSettings:
        """The settings a controller of ``n_av`` AVs runs with: ``auto`` resolved (``sparse``
        when ``n_av * horizon >= auto_sparse_min_accelerations``, else ``condensed``), and for
        the sparse formulation its own solver and options in ``solver``/``solver_options``."""
        formulation = self.formulation
        if formulation == "auto":
            formulation = ("sparse" if n_av * self.horizon_steps
                           >= self.auto_sparse_min_accelerations else "condensed")
        if formulation == "sparse":
            return dataclasses.replace(self, formulation="sparse", solver=self.sparse_solver,
                                       solver_options=dict(self.sparse_solver_options))
        return dataclasses.replace(self, formulation=formulation)

    def with_conformal(self, record: ConformalTightening, hv_predictor: str) -> MpcSettings:
        """These settings with the HV predictor ``hv_predictor`` (``control.conformal.predictor``)
        and the HV constraint tightened by ``record``'s ``q_j`` at :attr:`p_def` (the
        ``gpmpc_conformal`` controller: the quantiles are of that predictor's errors).

        Refused, with the reason, when the record scored a predictor other than
        ``hv_predictor`` or one the controller does not know (:data:`HV_PREDICTORS`), was made
        for another horizon, asks for online adaptation (``gamma > 0``, not implemented), or
        has no finite quantile at p_def (too few scores)."""
        if record.predictor not in HV_PREDICTORS:
            raise ValueError(f"conformal record: HV predictor {record.predictor!r} is not one "
                             f"the controller knows {HV_PREDICTORS}")
        if record.predictor != hv_predictor:
            raise ValueError(f"conformal record: scored HV predictor {record.predictor!r}, but "
                             f"the controller predicts with {hv_predictor!r} "
                             "(control.conformal.predictor)")
        if record.horizon_steps != self.horizon_steps:
            raise ValueError(f"conformal record: horizon_steps {record.horizon_steps}, the "
                             f"controller's horizon is {self.horizon_steps}")
        if record.gamma != 0.0:
            raise ValueError(f"conformal record: gamma = {record.gamma}: adaptive conformal "
                             "inference (gamma > 0) is not implemented; expected 0")
        q = [float(x) for x in record.quantile_m(self.p_def)]
        if not all(math.isfinite(x) for x in q):
            raise ValueError(f"conformal record: quantiles at level {self.p_def:g} are {q}: an "
                             f"infinite one has too few scores (n_scores {list(record.n_scores)})")
        return dataclasses.replace(self, hv_predictor=hv_predictor, tightening="conformal",
                                   conformal_q_m=tuple(q))

    @property
    def free_run(self) -> bool:
        """Whether the HV predictor's ARX starts from the free run (parameter ``v_hv_arx``)."""
        return self.hv_predictor in FREE_RUN_PREDICTORS

    @property
    def z_score(self) -> float:
        """``Phi^-1(p_def)``."""
        return NormalDist().inv_cdf(self.p_def)



@dataclasses.dataclass(frozen=True)
class ParameterLayout:
    """Where each measured quantity sits in the problem's parameter vector ``theta``.

    With ``free_run`` (predictor ``free_arx``) a last block ``v_hv_arx`` holds the ARX
    recursion's start (``v_hv_hist`` then holds the free run's history; ``v_hv`` stays the
    measured velocity that moves the position); without it the layout is the published one.
    """

    n_av: int
    horizon_steps: int
    use_gp: bool
    free_run: bool = False
    #: The HV constraint's tightening is the parameter block ``tightening_q`` (``q_j``,
    #: ``j = 1..N``, m) instead of Phi^-1(p_def) sqrt(Sigma_j); GP-MPC only.
    conformal: bool = False

    def __post_init__(self):
        if self.conformal and not self.use_gp:
            raise ValueError("conformal tightening: the controller needs the GP (GP-MPC only)")

    @classmethod
    def of(cls, settings: MpcSettings, n_av: int, use_gp: bool) -> ParameterLayout:
        """The layout of a controller of ``n_av`` AVs with ``settings``."""
        return cls(n_av, settings.horizon_steps, use_gp, settings.free_run,
                   settings.tightening == "conformal")

    @functools.cached_property
    def slices(self) -> dict[str, slice]:
        n1 = self.horizon_steps + 1
        sizes = [("p_av", self.n_av), ("v_av", self.n_av), ("p_hv", 1), ("v_hv", 1),
                 ("v_hv_hist", ARX_ORDER), ("v_last_hist", ARX_ORDER), ("v_ref", n1)]
        if self.use_gp:
            sizes += [("gp_mean", n1), ("gp_spread", n1)]
        if self.free_run:
            sizes += [("v_hv_arx", 1)]
        if self.conformal:
            sizes += [("tightening_q", self.horizon_steps)]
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



def hv_tightening(settings: MpcSettings, layout: ParameterLayout, theta: ca.SX,
                  var: list) -> list:
    """The HV gap constraint's tightening at ``j = 0..N`` (0 at ``j = 0``, the measured state):
    none for the nominal MPC; ``Phi^-1(p_def) sqrt(Sigma_j)`` of the position variances ``var``
    (eq. 17g); or, with the conformal layout, the parameters ``q_j`` (``tightening_q``). The
    one definition both formulations and the rollout use."""
    N, zero = layout.horizon_steps, ca.SX(0)
    if not layout.use_gp:
        return [zero] * (N + 1)
    if layout.conformal:
        q = theta[layout.slices["tightening_q"]]
        return [zero] + [q[j - 1] for j in range(1, N + 1)]
    return [settings.z_score * ca.sqrt(v) for v in var]


def plan_checks(settings: MpcSettings, a: ca.SX, pred: Mapping[str, ca.SX]) -> dict[str, ca.SX]:
    """How far a plan is from its constraints, as expressions of ``a`` and the parameters.

    ``violation``: the largest bound violation (accelerations, velocities at ``j >= 1``), 0 within
    bounds; ``shortfall``: the largest gap shortfall, AV-AV and HV (with the tightening), 0 when
    every gap constraint holds without slack; ``hv_shortfall``: the HV gap's alone (m).
    Computed in the compiled plan function, so a step's check costs no numpy calls.
    """
    v, pos = pred["v_av"][1:, :], pred["p_av"][1:, :]
    bound_excess = ca.vertcat(settings.a_min_mps2 - a, a - settings.a_max_mps2,
                              ca.vec(settings.v_min_mps - v), ca.vec(v - settings.v_max_mps))
    hv_excess = settings.gap_m + pred["tightening"][1:] - (pos[:, -1] - pred["p_hv"][1:])
    gap_excess = hv_excess
    if pos.shape[1] > 1:
        gap_excess = ca.vertcat(gap_excess, ca.vec(settings.gap_m - (pos[:, :-1] - pos[:, 1:])))
    return {"violation": ca.fmax(0, ca.mmax(bound_excess)),
            "shortfall": ca.fmax(0, ca.mmax(gap_excess)),
            "hv_shortfall": ca.fmax(0, ca.mmax(hv_excess))}


ROLLOUT_OUTPUTS = ("v_av", "p_av", "v_hv_arx", "v_hv_gp", "p_hv", "var_p_hv", "tightening",
                   "violation", "shortfall", "hv_shortfall")


@dataclasses.dataclass(frozen=True, eq=False)
class QpProblem:
    """What the controller needs of a formulation: the CasADi problem and its variable layout.

    ``x``, ``p`` (= theta, laid out by ``layout``), ``f``, ``g`` and the bounds define the
    problem; ``rollout`` maps ``(a, theta)`` (``a``: the ``n_acc`` accelerations, AV-major) to
    :data:`ROLLOUT_OUTPUTS`, the states rolled out by the dynamics and the plan checks. A
    formulation subclasses it and says where the accelerations sit in ``x``.
    """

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
        """Number of accelerations (``n_av * horizon_steps``)."""
        return self.layout.n_av * self.layout.horizon_steps

    @property
    def n_x(self) -> int:
        return self.x.numel()

    @property
    def n_g(self) -> int:
        """Number of constraint rows (the size of the constraint multipliers)."""
        return self.g.numel()

    def solver_structure(self, solver: str) -> dict:
        """CasADi options that tell ``solver`` the problem's structure (the OCP sizes HPIPM
        and Fatrop need for a stage-wise QP); ``{}`` when it needs none."""
        return {}

    def accelerations(self, x: np.ndarray) -> np.ndarray:
        """The accelerations in decision vector ``x``, shape (n_av, N)."""
        raise NotImplementedError

    def decision_vector(self, a: np.ndarray) -> np.ndarray:
        """A decision vector whose accelerations are ``a`` (n_av, N), the rest zero."""
        raise NotImplementedError

    def write_warm_start(self, previous_x: np.ndarray, previous_a: np.ndarray,
                         x0: np.ndarray) -> None:
        """Write into ``x0`` the initial guess from the previous step's solution: its
        accelerations ``previous_a`` shifted by one step, the rest of ``previous_x`` kept."""
        raise NotImplementedError
