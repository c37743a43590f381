"""The controller's HV predictor run open-loop along the logged drives: j-step position errors.

At every sample ``k`` of a log (resampled to the control loop's ``dt_s``) the predictor of
:mod:`mixedplatoon.control.hv_predictor` predicts the HV over ``j = 0..N`` from what the controller
would know at ``k`` (the measured HV position, its velocity ``hv_velocity_delay_steps`` late and
its history; the last AV's (the log's AV 2) history; the free-run ARX for ``free_arx``), with the
log's own future AV-2 velocities ``v_AV2[k..k+N]`` as the plan and the GP terms of the
prediction made at ``k - 1`` (the controller's dynamic GP prediction: the GP at the previous
plan's points; zero terms at ``k = 0``, as the controller's first step). The HV's true position
is the log's velocity integrated as the loop integrates it, ``p[k+1] = p[k] + T v_HV[k]``,
from ``p[0] = 0``. The error is ``e[k, j] = p_HV,true[k+j] - p_HV,pred[k, j]`` (m; positive:
the HV further ahead than predicted, the dangerous side), with the predicted position
standard deviation ``sqrt(Sigma_j)`` of the QP's variance recursion.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping

import numpy as np

from mixedplatoon.control.hv_predictor import (
    FREE_RUN_PREDICTORS,
    GP_MEAN_PREDICTORS,
    check_predictor,
    free_run_from_rest,
    rollout,
)
from mixedplatoon.data.logs import DriverLog, resample
from mixedplatoon.models.arx import ARX_ORDER, ArxModel, rounded
from mixedplatoon.models.gp_predict import spread_of

#: The ``control`` keys the open-loop predictor reads (the rules hand it only these).
CONTROL_KEYS = ("dt_s", "horizon", "gp_plan_shift_steps", "hv_velocity_delay_steps",
                "gp_spread", "gp_include_noise", "arx_round_decimals", "conformal")


def loop_arx(arx: ArxModel, control: Mapping[str, object]) -> ArxModel:
    """The ARX the control loop runs (``control.arx_round_decimals``, as
    :meth:`mixedplatoon.sim.simulation.LoopSettings.loop_arx`)."""
    decimals = control["arx_round_decimals"]
    return rounded(arx, None if decimals is None else int(decimals))


@dataclasses.dataclass(frozen=True)
class PredictorSetup:
    """What the open-loop predictor needs of the control config (units in the names)."""

    dt_s: float
    horizon_steps: int
    gp_plan_shift_steps: int
    hv_velocity_delay_steps: int
    gp_spread: str
    gp_include_noise: bool

    @classmethod
    def from_params(cls, control: Mapping[str, object]) -> PredictorSetup:
        """From the ``control`` config block."""
        return cls(float(control["dt_s"]), int(control["horizon"]),
                   int(control["gp_plan_shift_steps"]), int(control["hv_velocity_delay_steps"]),
                   str(control["gp_spread"]), bool(control["gp_include_noise"]))


@dataclasses.dataclass(frozen=True)
class LogErrors:
    """One log's open-loop errors: ``error_m`` and ``std_m`` (K, N), row k, column j - 1, and
    the predicted (GP-corrected) HV velocities ``v_pred_mps`` (K, N + 1), column j."""

    log_id: str
    predictor: str
    error_m: np.ndarray
    std_m: np.ndarray
    v_pred_mps: np.ndarray


def _held(values: np.ndarray, k: int) -> float:
    """``values[k]``, the first sample for ``k < 0`` (held before the start)."""
    return float(values[max(k, 0)])


def open_loop_errors(log: DriverLog, arx: ArxModel, gp, setup: PredictorSetup,
                     predictor: str) -> LogErrors:
    """The j-step errors of ``predictor`` along ``log`` (module docstring).

    Parameters
    ----------
    log
        a driver log (any sample times; resampled here to ``setup.dt_s``).
    arx
        the loop's ARX (as the controller runs it).
    gp
        the controller's sparse GP (:class:`~mixedplatoon.models.gp_predict.GPPredictor`).
    setup
        the control loop's settings.
    predictor
        one of :data:`~mixedplatoon.control.hv_predictor.HV_PREDICTORS`.

    Returns
    -------
    LogErrors
        rows ``k = 0 .. K-1``, ``K = n - N`` (every sample with a whole horizon in the log).
    """
    check_predictor(predictor, f"predictor of log {log.log_id}")
    sampled = resample(log, setup.dt_s)
    v_hv, v_av2 = sampled["v_hv"], sampled["v_av2"]
    T, N, d = setup.dt_s, setup.horizon_steps, setup.hv_velocity_delay_steps
    n = len(v_hv)
    if n <= N + ARX_ORDER:
        raise ValueError(f"log {log.log_id}: {n} samples at dt_s = {T}; expected more than "
                         f"N + {ARX_ORDER} = {N + ARX_ORDER}")
    p_true = np.concatenate([[0.0], np.cumsum(T * v_hv)])
    v_free = (free_run_from_rest(arx, v_av2, v_hv[0]) if predictor in FREE_RUN_PREDICTORS
              else None)
    K = n - N
    error, std, v_pred = np.empty((K, N)), np.empty((K, N)), np.empty((K, N + 1))
    mean = spread = None
    for k in range(K):
        hist_meas = np.array([_held(v_hv, k - d - i) for i in range(1, ARX_ORDER + 1)])
        last_hist = np.array([_held(v_av2, k - i) for i in range(1, ARX_ORDER + 1)])
        v_meas = _held(v_hv, k - d)
        if v_free is None:
            start, hist = v_meas, hist_meas
        else:
            start = float(v_free[k])
            hist = np.array([v_free[k - i] if k - i >= 0 else v_free[0]
                             for i in range(1, ARX_ORDER + 1)])
        plan = v_av2[k:k + N + 1]
        pred = rollout(arx, T, setup.gp_plan_shift_steps, p_true[k], v_meas, start, hist,
                       last_hist, plan, mean if predictor in GP_MEAN_PREDICTORS else None,
                       spread)
        error[k] = p_true[k + 1:k + N + 1] - pred.p_m[1:]
        std[k] = np.sqrt(pred.var_m2[1:])
        v_pred[k] = pred.v_gp_mps
        gp_mean, gp_var = gp.predict(np.column_stack([pred.v_gp_mps, plan]),
                                     include_noise=setup.gp_include_noise)
        mean, spread = gp_mean, spread_of(gp_var, setup.gp_spread)
    return LogErrors(log.log_id, predictor, error, std, v_pred)


def window_scores(errors: np.ndarray, window_steps: int) -> np.ndarray:
    """Calibration scores of one log: the error at the first sample of each non-overlapping
    window of ``window_steps`` samples, per horizon step (rows: windows, columns: j - 1).

    The first sample, not the window's maximum: the bound must cover one step's error with the
    promised probability (as the chance constraint promises), which the quantile of single
    errors estimates; a window's maximum would bound all its steps at once and over-cover. The
    windows make the scores far apart in time (``window_steps`` samples), so that their serial
    correlation (one-step errors are strongly correlated) is small and their count ``n`` in the
    rank ``ceil((n + 1) level)`` is honest.
    """
    if int(window_steps) != window_steps or window_steps < 1:
        raise ValueError(f"control parameter 'conformal.window_steps' = {window_steps!r}: "
                         "expected an integer >= 1")
    return np.asarray(errors)[::int(window_steps)]
