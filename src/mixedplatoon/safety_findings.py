"""The Monte Carlo's findings: ``safety/findings.json``, judged from ``tables/safety.csv``.

Written by the collection (:mod:`mixedplatoon.safety`, rule ``tabulate_safety``) and rendered
in words by the summary (:mod:`mixedplatoon.report`), which computes nothing itself. Per
(scenario, human) at the headline p_def: is the GP-MPC safer than the nominal MPC (do the
95 % intervals of the share of runs below Delta overlap, :func:`compare`), does it keep its
promise (is the worst step's share of runs below Delta within 1 - p_def, :func:`promise`),
and what does it cost (:func:`pair_finding`). On the headline scenario and human: is the
GP-MPC's p_def sweep monotone within its intervals (:func:`sweep_finding`).
"""

from __future__ import annotations

import itertools
from collections.abc import Mapping
from typing import Any

import pandas as pd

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


def sweep_finding(table: pd.DataFrame, scenario: str, human: str) -> dict[str, Any] | None:
    """The GP-MPC's p_def sweep in one (scenario, human), or None with fewer than two p_def.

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
                    if (r.scenario, r.controller, r.human) == (scenario, "gpmpc", human)),
                   key=lambda r: float(r.p_def))
    if len(sweep) < 2:
        return None
    breaks = [{"p_def": hi.p_def, "lower_p_def": lo.p_def, "kind": kind}
              for lo, hi in itertools.pairwise(sweep) for kind in sweep_breaks(lo, hi)]
    rates = [r.p_any_violation for r in sweep]
    kept = [r.p_def for r in sweep if r.max_step_violation_rate <= 1 - float(r.p_def)]
    missed = [r.p_def for r in sweep if r.max_step_ci_low > 1 - float(r.p_def)]
    return {"scenario": scenario, "human": human, "p_defs": [r.p_def for r in sweep],
            "breaks": breaks,
            "point_estimates_monotone": all(b <= a for a, b in itertools.pairwise(rates)),
            "kept": kept, "above_within_interval": [r.p_def for r in sweep
                                                    if r.p_def not in kept + missed],
            "significantly_above": missed}


def findings(table: pd.DataFrame, headline: Mapping[str, Any]) -> dict[str, Any]:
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
        (:func:`sweep_finding` on the headline scenario and human, or None) and ``others``:
        the pair findings of every other (scenario, human) at the headline p_def, in the
        table's order.
    """
    scenario, human, p_def = headline["scenario"], headline["human"], str(headline["p_def"])
    others = [(s, h) for s in dict.fromkeys(table["scenario"])
              for h in dict.fromkeys(table["human"]) if (s, h) != (scenario, human)]
    return {"headline": pair_finding(table, scenario, human, p_def),
            "sweep": sweep_finding(table, scenario, human),
            "others": [f for s, h in others
                       if (f := pair_finding(table, s, h, p_def)) is not None]}
