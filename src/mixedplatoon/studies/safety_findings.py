"""The Monte Carlo's findings: ``safety/findings.json``, judged from ``tables/safety.csv``.

Written by the collection (:mod:`mixedplatoon.studies.safety`, rule ``tabulate_safety``) and
rendered in words by the summary (:mod:`mixedplatoon.report.summary`), which computes nothing
itself. Per (scenario, human) at the headline p_def: is the GP-MPC safer than the nominal MPC (do
the 95 % intervals of the share of runs below Delta overlap, :func:`compare`), does it keep its
promise (is the worst step's share of runs below Delta within 1 - p_def, :func:`promise`),
and what does it cost (:func:`pair_finding`). On the headline scenario and human: is the
GP-MPC's p_def sweep monotone within its intervals (:func:`sweep_finding`). Per cell (issue
24): which controllers keep the promise, at what cost relative to the GP-MPC (paired seeds,
:func:`cost_ratio`), and how much of the remaining violation is infeasibility
(:func:`promise_cells`).
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Mapping
from typing import Any

import numpy as np
import pandas as pd

#: The controller the cost ratios of :func:`promise_cells` are taken against.
COST_REFERENCE = "gpmpc"
#: Two-sided 95 % normal quantile of the cost ratios' intervals.
Z_95 = 1.959963984540054

#: :func:`compare`'s verdicts.
SAFER, LESS_SAFE, OVERLAP = "safer", "less_safe", "overlap"
#: :func:`promise`'s verdicts, from kept to broken.
NONE_BELOW, WITHIN, ABOVE_WITHIN_INTERVAL, SIGNIFICANTLY_ABOVE = (
    "no_run_below", "within", "above_within_interval", "significantly_above")
#: What a :func:`sweep_finding` break says of the higher p_def against the lower one's interval.
MORE_RUNS_BELOW, WORST_STEP_ABOVE, COSTS_LESS = "more_runs_below", "worst_step_above", "costs_less"


def compare(nominal: Any, gpmpc: Any) -> str:
    """Whether the GP-MPC's share of runs below Delta is below the nominal MPC's, judged by
    their 95 % intervals.

    Parameters
    ----------
    nominal, gpmpc : row
        Rows of ``tables/safety.csv`` (attributes ``ci_low``, ``ci_high``).

    Returns
    -------
    str
        ``SAFER`` or ``LESS_SAFE`` when the intervals do not overlap, else ``OVERLAP``.
    """
    if gpmpc.ci_high < nominal.ci_low:
        return SAFER
    if gpmpc.ci_low > nominal.ci_high:
        return LESS_SAFE
    return OVERLAP


def promise(row: Any) -> dict[str, Any]:
    """The worst step's share of runs below Delta against the promised 1 - p_def (eq. 17g).

    Parameters
    ----------
    row : row
        A GP-MPC row of ``tables/safety.csv``.

    Returns
    -------
    dict
        ``promised_rate`` (1 - p_def); ``verdict``: ``NONE_BELOW`` (no run fell below Delta),
        ``SIGNIFICANTLY_ABOVE`` (the worst step's interval lies above 1 - p_def),
        ``ABOVE_WITHIN_INTERVAL`` (its rate is above, its interval not) or ``WITHIN``;
        ``any_step_above``: whether the share of runs below Delta at any step exceeds
        1 - p_def (allowed: the constraint is per step).
    """
    promised = 1.0 - float(row.p_def)
    if row.worst_step < 0:
        verdict = NONE_BELOW
    elif row.max_step_ci_low > promised:
        verdict = SIGNIFICANTLY_ABOVE
    elif row.max_step_violation_rate > promised:
        verdict = ABOVE_WITHIN_INTERVAL
    else:
        verdict = WITHIN
    return {"promised_rate": promised, "verdict": verdict,
            "any_step_above": bool(row.p_any_violation > promised)}


def _cells(table: pd.DataFrame) -> dict[tuple[str, str, str, str], Any]:
    """The table's rows by (scenario, controller, human, p_def)."""
    return {(r.scenario, r.controller, r.human, r.p_def): r for r in table.itertuples()}


def pair_finding(table: pd.DataFrame, scenario: str, human: str, p_def: str
                 ) -> dict[str, Any] | None:
    """The GP-MPC against the nominal MPC in one (scenario, human) at ``p_def``, or None when
    either cell is not in the table.

    Returns
    -------
    dict or None
        The cell's keys, ``comparison`` (:func:`compare`), ``promise`` (:func:`promise`, the
        GP-MPC's) and ``cost_change``: the GP-MPC's mean control cost relative to the nominal
        MPC's, minus 1.
    """
    cells = _cells(table)
    nominal = cells.get((scenario, "nominal", human, p_def))
    gpmpc = cells.get((scenario, "gpmpc", human, p_def))
    if nominal is None or gpmpc is None:
        return None
    return {"scenario": scenario, "human": human, "p_def": p_def,
            "comparison": compare(nominal, gpmpc), "promise": promise(gpmpc),
            "cost_change": float(gpmpc.mean_control_cost / nominal.mean_control_cost - 1.0)}


def sweep_breaks(lower: Any, higher: Any) -> list[str]:
    """Where a higher p_def's GP-MPC row is worse than a lower one's interval allows: more runs
    below Delta, a worse worst step, or a lower mean cost (a higher p_def tightens more)."""
    breaks = []
    if higher.p_any_violation > lower.ci_high:
        breaks.append(MORE_RUNS_BELOW)
    if higher.max_step_violation_rate > lower.max_step_ci_high:
        breaks.append(WORST_STEP_ABOVE)
    if higher.mean_control_cost < lower.mean_control_cost_ci_low:
        breaks.append(COSTS_LESS)
    return breaks


def sweep_finding(table: pd.DataFrame, scenario: str, human: str,
                  controller: str = "gpmpc") -> dict[str, Any] | None:
    """A GP-MPC's p_def sweep in one (scenario, human), or None with fewer than two p_def.

    Returns
    -------
    dict or None
        ``p_defs`` in increasing order; ``breaks``: per neighbouring pair its
        :func:`sweep_breaks` (``{"p_def", "lower_p_def", "kind"}``; none: monotone within the
        intervals); ``point_estimates_monotone``: the share of runs below Delta never rises
        with p_def; ``kept`` / ``above_within_interval`` / ``significantly_above``: the p_defs
        whose worst step is within 1 - p_def, above it within its interval, or significantly
        above it.
    """
    sweep = sorted((r for r in table.itertuples()
                    if (r.scenario, r.controller, r.human) == (scenario, controller, human)),
                   key=lambda r: float(r.p_def))
    if len(sweep) < 2:
        return None
    breaks = [{"p_def": hi.p_def, "lower_p_def": lo.p_def, "kind": kind}
              for lo, hi in itertools.pairwise(sweep) for kind in sweep_breaks(lo, hi)]
    rates = [r.p_any_violation for r in sweep]
    kept = [r.p_def for r in sweep if r.max_step_violation_rate <= 1 - float(r.p_def)]
    missed = [r.p_def for r in sweep if r.max_step_ci_low > 1 - float(r.p_def)]
    return {"scenario": scenario, "human": human, "controller": controller,
            "p_defs": [r.p_def for r in sweep], "breaks": breaks,
            "point_estimates_monotone": all(b <= a for a, b in itertools.pairwise(rates)),
            "kept": kept, "above_within_interval": [r.p_def for r in sweep
                                                    if r.p_def not in kept + missed],
            "significantly_above": missed}


def cost_ratio(cost: np.ndarray, reference: np.ndarray) -> dict[str, Any]:
    """The ratio of two controllers' mean control costs over paired runs (the same seeds),
    with its 95 % delta-method interval.

    Parameters
    ----------
    cost, reference : array (n,)
        Each run's control cost (eq. 18) under the controller and under the reference, run
        ``i`` of both with the same seed.

    Returns
    -------
    dict
        ``ratio`` = mean(cost) / mean(reference); ``ci_low``, ``ci_high``: ``ratio -+ 1.96
        se``, ``se = std(cost - ratio reference, ddof=1) / (sqrt(n) mean(reference))`` (NaN
        with fewer than two pairs); ``pairs``: n.
    """
    x, y = np.asarray(cost, dtype=float), np.asarray(reference, dtype=float)
    if x.shape != y.shape or x.size == 0:
        raise ValueError(f"cost_ratio: {x.size} and {y.size} paired runs; expected the same "
                         "number, at least one")
    ratio = float(x.mean() / y.mean())
    se = (float(np.std(x - ratio * y, ddof=1) / (math.sqrt(x.size) * y.mean()))
          if x.size > 1 else math.nan)
    return {"ratio": ratio, "ci_low": ratio - Z_95 * se, "ci_high": ratio + Z_95 * se,
            "pairs": int(x.size)}


def keeps_promise(row: Any) -> bool:
    """Whether a row's worst-step share of runs below Delta is consistent with 1 - p_def: its
    Clopper-Pearson interval reaches down to 1 - p_def or below (``max_step_ci_low <=
    1 - p_def``)."""
    return bool(row.max_step_ci_low <= 1.0 - float(row.p_def))


def infeasible_share(row: Any) -> float | None:
    """The share of a row's runs below Delta whose HV constraint needed slack at some step
    (``1 - feasible violating runs / violating runs``); None when no run fell below Delta."""
    violating = round(row.p_any_violation * row.runs)
    if violating == 0:
        return None
    feasible = (0 if row.feasible_runs == 0
                else round(row.feasible_p_any_violation * row.feasible_runs))
    return float(1.0 - feasible / violating)


def _number(x: float) -> float | None:
    return None if x is None or not math.isfinite(float(x)) else float(x)


def promise_cells(table: pd.DataFrame, ratios: Mapping[tuple, Mapping[str, Any]]
                  ) -> list[dict[str, Any]]:
    """Per cell (scenario, human, p_def) of the table, in its order: which controllers keep
    the promise (:func:`keeps_promise`), at what cost relative to the GP-MPC (``ratios``, by
    (scenario, controller, human, p_def), :func:`cost_ratio`) and how much of the remaining
    violation is infeasibility (:func:`infeasible_share`).

    Returns
    -------
    list of dict
        ``scenario``, ``human``, ``p_def``, ``kept_by`` (the controllers that keep it) and
        ``controllers``: per controller its worst step's rate and interval, the feasible runs'
        worst step, ``p_infeasible``, ``p_overran``, ``infeasible_share`` and
        ``cost_ratio_to_gpmpc`` (None for the GP-MPC itself).
    """
    out: dict[tuple, dict[str, Any]] = {}
    for r in table.itertuples():
        key = (r.scenario, r.human, r.p_def)
        cell = out.setdefault(key, {"scenario": r.scenario, "human": r.human,
                                    "p_def": r.p_def, "promised_rate": 1.0 - float(r.p_def),
                                    "kept_by": [], "controllers": {}})
        kept = keeps_promise(r)
        if kept:
            cell["kept_by"].append(r.controller)
        cell["controllers"][r.controller] = {
            "runs": int(r.runs), "keeps_promise": kept,
            "max_step_violation_rate": float(r.max_step_violation_rate),
            "max_step_ci_low": float(r.max_step_ci_low),
            "max_step_ci_high": float(r.max_step_ci_high),
            "feasible_runs": int(r.feasible_runs),
            "feasible_max_step_violation_rate": _number(r.feasible_max_step_violation_rate),
            "feasible_max_step_ci_low": _number(r.feasible_max_step_ci_low),
            "p_infeasible": float(r.p_infeasible), "p_overran": float(r.p_overran),
            "infeasible_share": infeasible_share(r),
            "mean_control_cost": float(r.mean_control_cost),
            "cost_ratio_to_gpmpc": (None if r.controller == COST_REFERENCE else
                                    ratios.get((r.scenario, r.controller, r.human, r.p_def)))}
    return list(out.values())


def findings(table: pd.DataFrame, headline: Mapping[str, Any],
             ratios: Mapping[tuple, Mapping[str, Any]] | None = None) -> dict[str, Any]:
    """Every finding of ``tables/safety.csv`` (read back from disk, so the findings judge the
    numbers the table shows), the record ``safety/findings.json`` holds.

    Parameters
    ----------
    table : DataFrame
        ``tables/safety.csv``, ``p_def`` read as text.
    headline : Mapping
        ``monte_carlo.headline``: ``scenario``, ``human`` and ``p_def`` (as the table's text).

    Returns
    -------
    dict
        ``headline`` (:func:`pair_finding` of the headline cell, or None), ``sweep``
        (:func:`sweep_finding` on the headline scenario and human, or None), ``others``:
        the pair findings of every other (scenario, human) at the headline p_def, in the
        table's order; ``conformal_sweep`` (the conformal GP-MPC's sweep, or None) and
        ``cells`` (:func:`promise_cells`, with the paired cost ``ratios``).
    """
    scenario, human, p_def = headline["scenario"], headline["human"], str(headline["p_def"])
    others = [(s, h) for s in dict.fromkeys(table["scenario"])
              for h in dict.fromkeys(table["human"]) if (s, h) != (scenario, human)]
    return {"headline": pair_finding(table, scenario, human, p_def),
            "sweep": sweep_finding(table, scenario, human),
            "others": [f for s, h in others
                       if (f := pair_finding(table, s, h, p_def)) is not None],
            "conformal_sweep": sweep_finding(table, scenario, human, "gpmpc_conformal"),
            "cells": promise_cells(table, ratios or {})}
