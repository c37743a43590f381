"""The controller's HV predictor: one definition (config ``control.hv_predictor``).

The QP (:func:`mixedplatoon.control.qp_condensed._predict_symbolic`,
:mod:`mixedplatoon.control.qp_sparse`) predicts the HV over the horizon ``j = 0..N`` from the
measured HV position and velocity, an ARX recursion on the planned last-AV velocities and the GP
terms of the previous plan (``mu[j]``, ``s[j]``, see :mod:`mixedplatoon.control.qp_condensed`). The
predictors differ only in where the ARX recursion starts:

- ``paper`` (the published code's): from the *measured* HV velocity and its measured history
  (already corrected by the human's real behaviour), the GP mean added on top.
- ``free_arx``: from the ARX's own free run, carried by the controller since the start of the
  run on the last-AV velocities it knows (:class:`FreeArx`), the state from which the GP's
  training targets (eq. 4, :mod:`mixedplatoon.models.scoring`) and the simulated humans
  (:mod:`mixedplatoon.sim.human`) are built; the GP mean is added to that. The velocity at
  ``j = 0`` (and so ``p_HV[1]``) stays the measured one.
- ``arx_measured``: ``paper`` without the GP mean (the GP's spread still makes the variance).

:func:`rollout` is the prediction in numpy, operation for operation the QP's (tests compare it
with :meth:`mixedplatoon.control.mpc.MpcController.evaluate`); the prediction-coverage stage runs it
open-loop along the logs (:mod:`mixedplatoon.studies.prediction_errors`), so what it scores is the
controller's predictor by construction.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from mixedplatoon.control.mpc_problem import FREE_RUN_PREDICTORS, HV_PREDICTORS
from mixedplatoon.models.arx import ARX_ORDER, ArxModel

__all__ = ["FREE_RUN_PREDICTORS", "GP_MEAN_PREDICTORS", "HV_PREDICTORS", "FreeArx", "HvPrediction",
           "check_predictor", "free_run_from_rest", "rollout"]
#: The predictors that add the GP mean.
GP_MEAN_PREDICTORS = ("paper", "free_arx")


def check_predictor(name: str, source: str = "control parameter 'hv_predictor'") -> str:
    """``name`` if it is one of :data:`HV_PREDICTORS`; else a ValueError naming ``source``."""
    if name not in HV_PREDICTORS:
        raise ValueError(f"{source} = {name!r}: expected one of {HV_PREDICTORS}")
    return name


class FreeArx:
    """The ARX run free on the last AV's velocities, for ``n`` loops (lanes) at once.

    Both vehicles are taken to have held their initial velocities before ``t = 0`` (as the
    loop and the simulated human take them). After :meth:`advance` with the last AV's velocity
    at step ``k``, :attr:`v_arx_mps` (n,) is the ARX velocity at ``k + 1`` and :attr:`hist_mps`
    (n, 4) the four before it, most recent first: the recursion start and history of the QP.
    """

    def __init__(self, arx: ArxModel, n: int = 1):
        self.c = np.array(arx.c, dtype=np.float64)
        self.b = np.array(arx.b, dtype=np.float64)
        self.n = n
        self.v_arx_mps = np.zeros(n)
        self.hist_mps = np.zeros((n, ARX_ORDER))
        self.last_mps = np.zeros((n, ARX_ORDER))

    def start(self, v0_hv_mps, v0_last_mps) -> None:
        """Every lane at rest history: HV and last AV at their initial velocities (m/s)."""
        self.v_arx_mps[:] = v0_hv_mps
        self.hist_mps[:] = np.asarray(v0_hv_mps, dtype=np.float64).reshape(-1, 1)
        self.last_mps[:] = np.asarray(v0_last_mps, dtype=np.float64).reshape(-1, 1)

    def advance(self, v_last_mps) -> None:
        """One step: the last AVs' velocities (n,) at step k enter; the ARX moves to k + 1.

        ``v[k+1] = -sum_i c_i v[k+1-i] + sum_i b_i u[k+1-i]`` (eq. 2) on the ARX's own
        velocities ``v`` and the last-AV velocities ``u``.
        """
        self.last_mps[:, 1:] = self.last_mps[:, :-1]
        self.last_mps[:, 0] = v_last_mps
        self.hist_mps[:, 1:] = self.hist_mps[:, :-1]
        self.hist_mps[:, 0] = self.v_arx_mps
        self.v_arx_mps[:] = -(self.hist_mps @ self.c) + self.last_mps @ self.b


def free_run_from_rest(arx: ArxModel, v_last_mps: np.ndarray, v0_hv_mps: float
                       ) -> np.ndarray:
    """The :class:`FreeArx` velocities ``v_arx[0..n-1]`` along a whole drive of last-AV
    velocities ``v_last_mps`` (n,), the HV starting at ``v0_hv_mps`` (m/s)."""
    u = np.asarray(v_last_mps, dtype=np.float64)
    state = FreeArx(arx, 1)
    state.start(v0_hv_mps, u[0])
    out = np.empty(u.size)
    for k in range(u.size):
        out[k] = state.v_arx_mps[0]
        state.advance(u[k:k + 1])
    return out


@dataclasses.dataclass(frozen=True)
class HvPrediction:
    """One step's HV prediction over the horizon, ``j = 0..N`` (arrays (N+1,))."""

    v_arx_mps: np.ndarray      # the ARX recursion (``v_hv_arx`` of the rollout)
    v_gp_mps: np.ndarray       # GP-corrected velocity: what moves the position
    p_m: np.ndarray            # position mean, eq. (17d)
    var_m2: np.ndarray         # position variance, eq. (17e)


def rollout(arx: ArxModel, dt_s: float, shift: int, p_hv_m: float, v_hv_mps: float,
            v_start_mps: float, hist_mps: np.ndarray, last_hist_mps: np.ndarray,
            v_last_plan_mps: np.ndarray, gp_mean_mps: np.ndarray | None,
            gp_spread: np.ndarray | None) -> HvPrediction:
    """The HV over the horizon as the QP predicts it (module
    :mod:`mixedplatoon.control.qp_condensed`).

    Parameters
    ----------
    arx
        the loop's ARX (eq. 2).
    dt_s
        the control loop's sample time T (s).
    shift
        ``gp_plan_shift_steps`` (0 or 1): ``mu[j] = gp_mean[j - 1 + shift]``.
    p_hv_m, v_hv_mps
        measured HV position (m) and velocity (m/s): ``p[0]`` and the velocity at ``j = 0``.
    v_start_mps, hist_mps
        the ARX recursion's start ``vh[0]`` and its 4 previous velocities, most recent first
        (``paper``: the measured velocity and history; ``free_arx``: :class:`FreeArx`'s).
    last_hist_mps
        the 4 last-AV velocities before the current step, most recent first (m/s).
    v_last_plan_mps
        the planned last-AV velocities at ``j = 0..N`` (m/s).
    gp_mean_mps, gp_spread
        the GP terms (N+1 each; the previous plan's), or None for zero terms; ``gp_mean_mps``
        None with a spread: no mean (``arx_measured``).

    Returns
    -------
    HvPrediction
    """
    N = len(v_last_plan_mps) - 1
    T = float(dt_s)
    c, b = arx.c, arx.b
    vh = [float(v_start_mps)]
    for j in range(1, N + 1):
        total = 0.0
        for i in range(1, ARX_ORDER + 1):
            v_past = vh[j - i] if j - i >= 0 else hist_mps[i - j - 1]
            u_past = v_last_plan_mps[j - i] if j - i >= 0 else last_hist_mps[i - j - 1]
            total += -c[i - 1] * v_past + b[i - 1] * u_past
        vh.append(total)
    mean = np.zeros(N + 1) if gp_mean_mps is None else np.asarray(gp_mean_mps, np.float64)
    spread = np.zeros(N + 1) if gp_spread is None else np.asarray(gp_spread, np.float64)
    mu = [0.0] + [float(mean[j - 1 + shift]) for j in range(1, N + 1)]
    s = [0.0] + [float(spread[j - 1 + shift]) for j in range(1, N + 1)]
    v_gp = [float(v_hv_mps)] + [vh[j] + mu[j] for j in range(1, N + 1)]
    p, var = [float(p_hv_m)], [0.0]
    for j in range(1, N + 1):
        p.append(p[j - 1] + T * v_gp[j - 1])
        var.append(var[j - 1] + T**2 * s[j - 1])
    return HvPrediction(np.array(vh), np.array(v_gp), np.array(p), np.array(var))
