"""Metrics of a closed-loop run: the closed-loop table's row (DESIGN.md section 3)."""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np
import pandas as pd

from mixedplatoon.control.mpc import RETRY_PREFIXES, MpcSettings
from mixedplatoon.control.mpc_records import FALLBACK_STATUSES
from mixedplatoon.core.contract import closed_loop_columns


def eq18_cost(v_mps: np.ndarray, a_mps2: np.ndarray, v_ref_mps: np.ndarray,
              settings: MpcSettings) -> float:
    """Eq. (18) summed over all AVs and the steps, as the published loop accumulates it.

    Per step k: ``Q1 (v1 - vref)^2 + Q2 sum_{m>=2} (v_m - v_{m-1})^2 + R sum_m a_m^2`` at the
    step's measured velocities ``v_mps`` (K, n_av) and applied accelerations ``a_mps2``
    (K, n_av), with the lead's reference ``v_ref_mps`` (K,), summed over the K steps.
    """
    cost = settings.q_ref * np.sum((v_mps[:, 0] - v_ref_mps) ** 2)
    cost += settings.q_follow * np.sum(np.diff(v_mps, axis=1) ** 2)
    cost += settings.r_acc * np.sum(a_mps2**2)
    return float(cost)


def control_cost(frame: pd.DataFrame, n_av: int, settings: MpcSettings) -> float:
    """:func:`eq18_cost` of a closed-loop trace."""
    v = frame[[f"v_av{i + 1}" for i in range(n_av)]].to_numpy()
    a = frame[[f"a_av{i + 1}" for i in range(n_av)]].to_numpy()
    return eq18_cost(v, a, frame["v_ref"].to_numpy(), settings)


def summarise(frame: pd.DataFrame, final: Mapping[str, object], scenario: str,
              controller: str, n_av: int, settings: MpcSettings,
              timing: Mapping[str, object] | None = None) -> dict:
    """One row of the closed-loop table from a trace and the final state (DESIGN.md sec. 3).

    Final positions are those after the last step (t = duration); the smallest gaps run over
    every sample, the final one included; step-time statistics over the K steps of the trace
    (per-step medians over the timing runs), with ``timing`` (:func:`simulate_timed`) adding
    the number of runs and the slowest single step of any run (without it: one run).
    """
    p_final = np.asarray(final["p_av"], dtype=np.float64)
    p_av = np.vstack([frame[[f"p_av{i + 1}" for i in range(n_av)]].to_numpy(), p_final])
    gap_hv = np.append(frame["gap_hv"].to_numpy(), p_final[-1] - float(final["p_hv"]))
    t = frame["step_s"].to_numpy()
    row = {"scenario": scenario, "controller": controller, "n_av": n_av}
    row.update({f"final_p_av{i + 1}": float(p_final[i]) for i in range(n_av)})
    row.update(
        final_p_hv=float(final["p_hv"]),
        min_gap_av=float(np.min(-np.diff(p_av, axis=1))) if n_av > 1 else np.nan,
        min_gap_hv=float(np.min(gap_hv)),
        mean_step_s=float(np.mean(t)), median_step_s=float(np.median(t)),
        max_step_s=float(np.max(t)), std_step_s=float(np.std(t)),
        control_cost=control_cost(frame, n_av, settings),
        failed_steps=int(frame["status"].isin(FALLBACK_STATUSES).sum()),
        slack_steps=int((frame["slack_m"] > settings.feasibility_tol).sum()),
        max_slack_m=float(frame["slack_m"].max()),
        max_tightening_m=float(frame["tightening"].max()),
        steps=len(frame),
        timing_repeats=int(timing["timing_repeats"]) if timing else 1,
        max_step_any_repeat_s=float(timing["max_step_any_repeat_s"]) if timing else
        float(np.max(t)),
        retried_steps=retried_steps(frame),
    )
    return row




def retried_steps(frame: pd.DataFrame) -> int:
    """Steps of a trace that the retry solver answered
    (:data:`~mixedplatoon.control.mpc.RETRY_SOLVERS`: a solver status starting with its prefix, and
    no fallback)."""
    answered = frame["solver_status"].astype(str).str.startswith(RETRY_PREFIXES)
    return int((answered & ~frame["status"].isin(FALLBACK_STATUSES)).sum())


def closed_loop_table(rows: list[dict]) -> pd.DataFrame:
    """Rows of :func:`summarise` in the contract's column order; final_p_av up to max n_av."""
    return pd.DataFrame(rows).reindex(
        columns=closed_loop_columns(max(int(r["n_av"]) for r in rows)))
