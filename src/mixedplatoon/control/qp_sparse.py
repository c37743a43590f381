"""The sparse (stage-wise) QP of eq. (17): states, inputs and slacks per stage, the dynamics as
equality constraints, so a structure-exploiting solver can use the banded structure.

The same problem as the condensed QP (:mod:`mixedplatoon.control.qp_condensed`, whose docstring
states it: cost, ARX recursion on ARX velocities, GP terms, variance recursion, slacks with the
L1+L2 penalty); only the variables differ. Horizon index ``j = 0..N`` (``j = 0`` the measured state,
a parameter, not a variable), AV ``m = 0..M-1``, stage ``k = 0..N-1``.

Two forms of the state (:class:`StageLayout`), by what the solver needs:

- **Markov** (``markov=True``, for the OCP solvers HPIPM and Fatrop, which need every stage to
  depend on the previous stage only): ``x_j`` (``nx = 2M + 8``, ``+ M`` with the ``r_da``
  term) is ``p[0..M-1], v[0..M-1], vh[j], vh[j-1], vh[j-2], vh[j-3], v_last[j-1],
  v_last[j-2], v_last[j-3], ph[j]`` and, when ``r_da > 0``, the previous accelerations
  ``a[., j-1]`` (so the smoothing term ``r_da (a[j] - a[j-1])^2`` is a stage cost). The lagged
  entries hold the ARX's memory and are copied forward by the dynamics.
- **Banded** (``markov=False``, for a general sparse solver such as PIQP): ``x_j``
  (``nx = 2M + 2``) is ``p, v, vh[j], ph[j]`` only. The ARX recursion reads the HV and
  last-AV velocities of the three stages before directly, and the smoothing term the previous
  stage's accelerations: the KKT system stays banded (bandwidth four stages), with
  ``6 + M`` fewer variables and equality rows a stage than the Markov form.

``vh`` are the HV's ARX velocities, ``ph`` its GP-corrected position mean; at ``j <= 0`` the
measured values and histories (``v_hv``, ``v_hv_hist``, ``v_last_hist``) stand in.

- Input ``u_k`` (``nu = 2M``): the accelerations ``a[., k]``, then the slacks of the gaps at
  ``j = k + 1``: the ``M - 1`` AV-AV gaps, then the HV gap.
- Decision vector, stage-wise as HPIPM and Fatrop require: ``[u_0, x_1, u_1, x_2, ..., u_{N-1},
  x_N]`` (no ``x_0``: the measured state enters the dynamics of stage 0 as a constant).
- Constraints, in the order ``[dyn_0, gaps_0, dyn_1, gaps_1, ...]``: ``dyn_k``:
  ``f(x_k, u_k; theta) - x_{k+1} = 0`` (ARX recursion, ``ph[k+1] = ph[k] + T (vh[k] +
  mu[k])``, AV double integrators, and in the Markov form the shifts of the lags);
  ``gaps_k``: the gaps at ``j = k + 1`` written with ``x_k`` and ``u_k`` (``p[m, k+1] =
  p[m, k] + T v[m, k]``), each with its slack, ``>= Delta`` (the HV gap minus the tightening
  ``Phi^-1(p_def) sqrt(Sigma[k+1])``, a function of the GP parameters only, or the conformal
  ``q_{k+1}``, a parameter). Velocity bounds
  are bounds on the states, acceleration bounds and ``slack >= 0`` on the inputs.

The Hessian and the constraint Jacobian do not depend on the parameters (the GP terms and
measurements enter the linear cost and the constraints' constants only), which a solver that
factorises once may use (:mod:`mixedplatoon.control.qp_native`).

The plan checks and the rollout (:attr:`SparseQp.rollout`) are the condensed formulation's own
expressions of the accelerations and the parameters, so both formulations' plans are rolled out
and checked by the same code.
"""

from __future__ import annotations

import dataclasses
import functools

import casadi as ca
import numpy as np

from mixedplatoon.control.mpc_problem import (
    ROLLOUT_OUTPUTS,
    MpcSettings,
    ParameterLayout,
    QpProblem,
    hv_tightening,
    plan_checks,
    solvers_where,
)
from mixedplatoon.control.qp_condensed import _predict_symbolic
from mixedplatoon.models.arx import ARX_ORDER, ArxModel

#: Solvers that need the OCP structure (:attr:`~.mpc_problem.Solver.ocp_structure`).
OCP_SOLVERS = solvers_where(ocp_structure=True)
#: HV entries of a Markov state: 4 ARX velocities, 3 last-AV lags, the position mean.
MARKOV_HV_STATES = ARX_ORDER + (ARX_ORDER - 1) + 1
#: HV entries of a banded state: the ARX velocity and the position mean.
BANDED_HV_STATES = 2


@dataclasses.dataclass(frozen=True)
class StageLayout:
    """Sizes and offsets of the stage-wise decision vector ``[u_0, x_1, u_1, ..., x_N]``."""

    n_av: int
    horizon_steps: int
    smoothing: bool              # the cost has the r_da term
    markov: bool = True          # the Markov state (OCP solvers), else the banded one

    @property
    def hv_states(self) -> int:
        return MARKOV_HV_STATES if self.markov else BANDED_HV_STATES

    @property
    def smoothing_states(self) -> bool:
        """The previous accelerations are states (Markov form with the r_da term)."""
        return self.markov and self.smoothing

    @property
    def nx(self) -> int:
        return 2 * self.n_av + self.hv_states + (self.n_av if self.smoothing_states else 0)

    @property
    def nu(self) -> int:
        return 2 * self.n_av

    @property
    def size(self) -> int:
        return self.horizon_steps * (self.nx + self.nu)

    def u_offset(self, k: int) -> int:
        """Start of ``u_k``, ``k = 0..N-1``."""
        return 0 if k == 0 else self.nu + (k - 1) * (self.nx + self.nu) + self.nx

    def x_offset(self, j: int) -> int:
        """Start of ``x_j``, ``j = 1..N``."""
        return self.nu + (j - 1) * (self.nx + self.nu)

    @functools.cached_property
    def acceleration_index(self) -> np.ndarray:
        """``(M, N)``: where ``a[m, k]`` sits in the decision vector."""
        return np.array([[self.u_offset(k) + m for k in range(self.horizon_steps)]
                         for m in range(self.n_av)], dtype=np.intp)

    @functools.cached_property
    def shift_index(self) -> np.ndarray:
        """The warm start's source of each entry: every stage takes the next stage's values
        (``u_k <- u_{k+1}``, ``x_j <- x_{j+1}``), the last ones are kept."""
        N = self.horizon_steps
        index = np.empty(self.size, dtype=np.intp)
        for k in range(N):
            src = self.u_offset(min(k + 1, N - 1))
            index[self.u_offset(k): self.u_offset(k) + self.nu] = np.arange(src, src + self.nu)
        for j in range(1, N + 1):
            src = self.x_offset(min(j + 1, N))
            index[self.x_offset(j): self.x_offset(j) + self.nx] = np.arange(src, src + self.nx)
        return index

    def solver_structure(self) -> dict:
        """CasADi's OCP structure options (HPIPM, Fatrop): no ``x_0``, ``M`` gap rows per stage."""
        N = self.horizon_steps
        return {"N": N, "nx": [0] + [self.nx] * N, "nu": [self.nu] * N + [0],
                "ng": [self.n_av] * N + [0]}


@dataclasses.dataclass(frozen=True, eq=False)
class SparseQp(QpProblem):
    """The stage-wise QP: the decision vector as :class:`StageLayout` says, parameter ``p``
    (theta)."""

    stages: StageLayout

    def accelerations(self, x: np.ndarray) -> np.ndarray:
        return x[self.stages.acceleration_index]

    def decision_vector(self, a: np.ndarray) -> np.ndarray:
        x = np.zeros(self.n_x)
        x[self.stages.acceleration_index] = np.asarray(a, dtype=np.float64).reshape(
            self.stages.acceleration_index.shape)
        return x

    def write_warm_start(self, previous_x: np.ndarray, previous_a: np.ndarray,
                         x0: np.ndarray) -> None:
        """Every stage's states, inputs and slacks from the previous solution's next stage (the
        accelerations ``previous_a`` shifted by one step, as in the condensed QP)."""
        x0[:] = previous_x[self.stages.shift_index]

    def solver_structure(self, solver: str) -> dict:
        """Options a solver needs to see the structure: HPIPM and Fatrop the OCP's sizes."""
        if solver == "hpipm":
            return self.stages.solver_structure()
        if solver == "fatrop":
            return {**self.stages.solver_structure(), "structure_detection": "manual"}
        return {}


def _parameter_terms(settings: MpcSettings, layout: ParameterLayout, theta: ca.SX):
    """GP mean ``mu[j]`` and the HV constraint's tightening
    (:func:`~mixedplatoon.control.mpc_problem.hv_tightening`), ``j = 0..N``: the condensed
    formulation's expressions of the parameters."""
    N, T, shift = layout.horizon_steps, settings.dt_s, settings.gp_plan_shift_steps
    zero = ca.SX(0)
    if not layout.use_gp:
        return [zero] * (N + 1), [zero] * (N + 1)
    mean, spread = theta[layout.slices["gp_mean"]], theta[layout.slices["gp_spread"]]
    mu = [zero] + [zero if settings.hv_predictor == "arx_measured" else mean[j - 1 + shift]
                   for j in range(1, N + 1)]
    s = [zero] + [spread[j - 1 + shift] for j in range(1, N + 1)]
    var = [zero]
    for j in range(1, N + 1):
        var.append(var[j - 1] + T**2 * s[j - 1])
    return mu, hv_tightening(settings, layout, theta, var)


def build_sparse_qp(settings: MpcSettings, arx: ArxModel, n_av: int, use_gp: bool) -> SparseQp:
    """Eq. (17a-h) as a stage-wise parametric QP (see the module doc): the Markov form for the
    OCP solvers (``settings.solver`` in :data:`OCP_SOLVERS`), the banded form for the others."""
    if n_av < 1:
        raise ValueError(f"n_av = {n_av}: expected at least one AV")
    layout = ParameterLayout.of(settings, n_av, use_gp)
    M, N, T = n_av, settings.horizon_steps, settings.dt_s
    stages = StageLayout(M, N, settings.r_da > 0, markov=settings.solver in OCP_SOLVERS)
    w = ca.SX.sym("w", stages.size)
    theta = ca.SX.sym("theta", layout.size)
    par = {name: theta[s] for name, s in layout.slices.items()}
    mu, tight = _parameter_terms(settings, layout, theta)
    origin = par["p_av"][0]

    def variables(j):
        """The entries of ``x_j``, ``j = 1..N``."""
        o = stages.x_offset(j)
        return [w[o + i] for i in range(stages.nx)]

    def inputs(k):
        """``(a, slack)`` of ``u_k``, ``k = 0..N-1``."""
        o = stages.u_offset(k)
        return [w[o + m] for m in range(M)], [w[o + M + m] for m in range(M)]

    def hv_velocity(j):
        """The HV's ARX velocity at ``j >= -3``: measured at ``j <= 0``, else a state."""
        if j == 0:
            return par["v_hv_arx"][0] if layout.free_run else par["v_hv"][0]
        return par["v_hv_hist"][-j - 1] if j < 0 else w[stages.x_offset(j) + 2 * M]

    def last_velocity(j):
        """The last AV's velocity at ``j >= -3``: measured at ``j <= 0``, else a state."""
        if j == 0:
            return par["v_av"][M - 1]
        return par["v_last_hist"][-j - 1] if j < 0 else w[stages.x_offset(j) + 2 * M - 1]

    def state(j):
        """``x_j`` as a dict of expressions (parameters at ``j = 0``): ``vh`` the ARX velocities
        at ``j..j-3``, ``vl`` the last AV's at ``j-1..j-3``, ``a_prev`` the accelerations of
        stage ``j - 1`` (None at ``j = 0`` or without the r_da term)."""
        if j == 0:
            return {"p": [par["p_av"][m] - origin for m in range(M)],
                    "v": [par["v_av"][m] for m in range(M)],
                    "vh": [hv_velocity(-i) for i in range(ARX_ORDER)],
                    "vl": [last_velocity(-i) for i in range(1, ARX_ORDER)],
                    "ph": par["p_hv"][0] - origin, "a_prev": None}
        x = variables(j)
        if stages.markov:
            hv = x[2 * M: 2 * M + MARKOV_HV_STATES]
            return {"p": x[:M], "v": x[M:2 * M], "vh": hv[:ARX_ORDER],
                    "vl": hv[ARX_ORDER: 2 * ARX_ORDER - 1], "ph": hv[-1],
                    "a_prev": x[2 * M + MARKOV_HV_STATES:] if stages.smoothing else None}
        return {"p": x[:M], "v": x[M:2 * M],
                "vh": [hv_velocity(j - i) for i in range(ARX_ORDER)],
                "vl": [last_velocity(j - i) for i in range(1, ARX_ORDER)], "ph": x[2 * M + 1],
                "a_prev": inputs(j - 1)[0] if stages.smoothing else None}

    cost = 0
    g, lbg, ubg = [], [], []
    for k in range(N):
        xk = state(k)
        a, slack = inputs(k)
        # stage cost of u_k (and of the smoothing term with the previous accelerations)
        for m in range(M):
            cost += (settings.r_acc + settings.q_dv * T**2) * a[m] ** 2
            if stages.smoothing and k > 0:
                cost += settings.r_da * (a[m] - xk["a_prev"][m]) ** 2
        cost += settings.slack_l1_weight * sum(slack) \
            + settings.slack_l2_weight * sum(s**2 for s in slack)
        # dynamics: f(x_k, u_k) - x_{k+1} = 0
        vh, vl, v_last = xk["vh"], xk["vl"], xk["v"][M - 1]
        lags_u = [v_last] + vl                     # v_last[k], v_last[k-1], ..., v_last[k-3]
        vh_next = sum(-arx.c[i] * vh[i] + arx.b[i] * lags_u[i] for i in range(ARX_ORDER))
        # at k = 0 the measured velocity moves the position (it differs from the ARX
        # recursion's start with the free_arx predictor)
        v_now = par["v_hv"][0] if k == 0 and layout.free_run else vh[0]
        ph_next = xk["ph"] + T * (v_now + mu[k])
        hv_next = ([vh_next] + vh[:ARX_ORDER - 1] + [v_last] + vl[:ARX_ORDER - 2] + [ph_next]
                   if stages.markov else [vh_next, ph_next])
        nxt = ([xk["p"][m] + T * xk["v"][m] for m in range(M)]
               + [xk["v"][m] + T * a[m] for m in range(M)]
               + hv_next + (a if stages.smoothing_states else []))
        for expr, var in zip(nxt, variables(k + 1), strict=True):
            g.append(expr - var)
            lbg.append(0.0)
            ubg.append(0.0)
        # gaps at j = k + 1, from x_k: p[m, k+1] = p[m, k] + T v[m, k]
        pos = [xk["p"][m] + T * xk["v"][m] for m in range(M)]
        for m in range(1, M):
            g.append(pos[m - 1] - pos[m] + slack[m - 1])
            lbg.append(settings.gap_m)
            ubg.append(np.inf)
        g.append(pos[M - 1] - ph_next - tight[k + 1] + slack[M - 1])
        lbg.append(settings.gap_m)
        ubg.append(np.inf)
    for j in range(1, N + 1):
        v = state(j)["v"]
        cost += settings.q_ref * (v[0] - par["v_ref"][j]) ** 2
        for m in range(1, M):
            cost += settings.q_follow * (v[m] - v[m - 1]) ** 2

    lbx, ubx = np.full(stages.size, -np.inf), np.full(stages.size, np.inf)
    for k in range(N):
        uo = stages.u_offset(k)
        lbx[uo: uo + M], ubx[uo: uo + M] = settings.a_min_mps2, settings.a_max_mps2
        lbx[uo + M: uo + 2 * M] = 0.0
    for j in range(1, N + 1):
        xo = stages.x_offset(j)
        lbx[xo + M: xo + 2 * M], ubx[xo + M: xo + 2 * M] = settings.v_min_mps, settings.v_max_mps

    a_sym = ca.SX.sym("a", M * N)
    pred = _predict_symbolic(settings, arx, layout, a_sym, theta)
    pred.update(plan_checks(settings, a_sym, pred))
    rollout = ca.Function("rollout", [a_sym, theta], [pred[name] for name in ROLLOUT_OUTPUTS],
                          ["a", "theta"], list(ROLLOUT_OUTPUTS))
    return SparseQp(layout, w, theta, cost, ca.vertcat(*g), lbx, ubx, np.array(lbg),
                    np.array(ubg), rollout, stages)
