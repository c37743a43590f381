"""The condensed QP of eq. (17): the accelerations and the gap slacks are the only variables.

Decision vector ``x = [a (M*N, AV-major: a[m*N + j]); slack (M*N)]``: the states are
expressions of the accelerations and the parameters (the dynamics substituted in), so the QP is
small and dense, which suits an active-set solver (DAQP, qpOASES) for short horizons and few
AVs. Formulation, 0-based horizon index ``j = 0..N`` (``j = 0`` the measured state), AV
``m = 0..M-1`` (``M-1`` the last AV, the one the HV follows):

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
  ``p[M-1,j] - ph[j] + slack >= Delta + Phi^-1(p_def) sqrt(Sigma[j])``; ``slack >= 0``. With
  the conformal tightening (``gpmpc_conformal``) the last term is the parameter ``q_j``
  instead (:func:`~mixedplatoon.control.mpc_problem.hv_tightening`).
  The nominal MPC is the same problem without GP parameters (``mu = s = 0``, plain ``Delta``).

  One slack per gap constraint, with the exact penalty ``w1`` per metre (larger than any
  multiplier, so a slack is non-zero only where the constraint cannot be met; the small ``w2``
  keeps the QP strictly convex). At ``j = 1`` the gaps are fixed by the measured state, so a
  slack there reports a violation the controller can no longer change.
"""

from __future__ import annotations

import dataclasses

import casadi as ca
import numpy as np

from mixedplatoon.control.mpc_problem import (
    ROLLOUT_OUTPUTS,
    MpcSettings,
    ParameterLayout,
    QpProblem,
    hv_tightening,
    plan_checks,
)
from mixedplatoon.models.arx import ARX_ORDER, ArxModel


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

    # the ARX recursion's start: the measured velocity, or the free run's (free_arx)
    vh = [par["v_hv_arx"][0] if layout.free_run else par["v_hv"][0]]

    def hv_velocity(j):
        return vh[j] if j >= 0 else par["v_hv_hist"][-j - 1]

    for j in range(1, N + 1):
        vh.append(sum(-arx.c[i - 1] * hv_velocity(j - i) + arx.b[i - 1] * last_av_velocity(j - i)
                      for i in range(1, ARX_ORDER + 1)))
    shift = settings.gp_plan_shift_steps
    zero = ca.SX(0)
    if layout.use_gp:
        mu = [zero] + [zero if settings.hv_predictor == "arx_measured"
                       else par["gp_mean"][j - 1 + shift] for j in range(1, N + 1)]
        spread = [zero] + [par["gp_spread"][j - 1 + shift] for j in range(1, N + 1)]
    else:
        mu = spread = [zero] * (N + 1)
    vh_gp = [vh[j] + mu[j] for j in range(N + 1)]
    if layout.free_run:     # the velocity at j = 0 is measured, whatever the ARX starts from
        vh_gp[0] = par["v_hv"][0]
    ph, var = [par["p_hv"][0]], [zero]
    for j in range(1, N + 1):
        ph.append(ph[j - 1] + T * vh_gp[j - 1])
        var.append(var[j - 1] + T**2 * spread[j - 1])
    tight = hv_tightening(settings, layout, theta, var)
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


@dataclasses.dataclass(frozen=True, eq=False)
class CondensedQp(QpProblem):
    """The condensed QP: ``x = [a (M*N, AV-major); slack (M*N)]``, parameter ``p`` (theta)."""

    def accelerations(self, x: np.ndarray) -> np.ndarray:
        return x[: self.n_acc].reshape(self.layout.n_av, self.layout.horizon_steps)

    def decision_vector(self, a: np.ndarray) -> np.ndarray:
        a = np.asarray(a, dtype=np.float64).ravel()
        return np.concatenate([a, np.zeros(self.n_x - a.size)])

    def write_warm_start(self, previous_x: np.ndarray, previous_a: np.ndarray,
                         x0: np.ndarray) -> None:
        guess = self.accelerations(x0)
        guess[:, :-1] = previous_a[:, 1:]
        guess[:, -1] = previous_a[:, -1]
        x0[self.n_acc:] = previous_x[self.n_acc:]


def build_condensed_qp(settings: MpcSettings, arx: ArxModel, n_av: int, use_gp: bool
                       ) -> CondensedQp:
    """Eq. (17a-h) as a parametric QP in the accelerations and gap slacks (see module doc)."""
    if n_av < 1:
        raise ValueError(f"n_av = {n_av}: expected at least one AV")
    layout = ParameterLayout.of(settings, n_av, use_gp)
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

    pred.update(plan_checks(settings, a, pred))
    rollout = ca.Function("rollout", [a, theta], [pred[name] for name in ROLLOUT_OUTPUTS],
                          ["a", "theta"], list(ROLLOUT_OUTPUTS))
    lbx = np.concatenate([np.full(M * N, settings.a_min_mps2), np.zeros(M * N)])
    ubx = np.concatenate([np.full(M * N, settings.a_max_mps2), np.full(M * N, np.inf)])
    return CondensedQp(layout, ca.vertcat(a, slack), theta, cost, ca.vertcat(*g), lbx, ubx,
                   np.array(lbg), np.array(ubg), rollout)

