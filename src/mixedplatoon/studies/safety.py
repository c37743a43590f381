"""Stage ``monte_carlo``, collection: ``tables/safety.csv``, the per-cell run files, figures.

Command line (Snakemake rule ``tabulate_safety``)::

    python -m mixedplatoon.studies.safety --cells '<json>' --batch-size 500 --base-seed 0 \\
        --safety-dir results/<v>/safety --gap-m 20 --out results/<v>/tables/safety.csv \\
        --fig-dir results/<v>/figures

Per cell (:func:`mixedplatoon.studies.mc_cells.configured_cells`) the batches' rows are concatenated
in seed order into ``safety/<scenario>/<controller>_<human>_p<p_def>.csv`` (every seed of the
cell exactly once, or the stage stops), and summarised into one row of ``tables/safety.csv``
(:func:`cell_summary`): the share of runs whose HV gap ever fell below Delta and the worst
step's share, each with its Clopper-Pearson 95 % interval (:func:`clopper_pearson`), gap
quantiles and the control cost. ``safety/throughput.json`` holds the closed-loop runs per
second per core that the batch jobs measured (their loops only, one thread each);
``safety/findings.json`` what the table shows (:mod:`mixedplatoon.studies.safety_findings`: is the
GP-MPC safer, does it keep its promise, is the p_def sweep monotone). Figures per
scenario: ``safety_min_gap_<scenario>`` (the distribution of the smallest HV gap),
``safety_calibration_<scenario>`` (violation rates against 1 - p_def),
``safety_cost_tradeoff_<scenario>`` (violation rate against control cost).
"""

from __future__ import annotations

import argparse
import json
import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from mixedplatoon.core.artifacts import read_csv, read_json
from mixedplatoon.core.cli import add_shared, run_guarded, stage_parser
from mixedplatoon.core.contract import SAFETY_COLUMNS, SAFETY_RUN_COLUMNS
from mixedplatoon.core.layout import BATCH_RECORD, BATCH_ROWS, SafetyLayout
from mixedplatoon.core.provenance import atomic_outputs, write_json_atomic, write_manifest
from mixedplatoon.sim.mc_loop import parse_step_ranges, write_rows
from mixedplatoon.studies.mc_cells import Cell
from mixedplatoon.studies.safety_findings import cost_ratio, findings

#: Confidence level of every interval of the table.
CONFIDENCE = 0.95


def clopper_pearson(successes, trials, confidence: float = CONFIDENCE):
    """The exact (Clopper-Pearson) interval of a binomial proportion: ``(low, high)``.

    ``low = Beta^-1(a/2; k, n - k + 1)`` (0 when ``k = 0``), ``high = Beta^-1(1 - a/2; k + 1,
    n - k)`` (1 when ``k = n``), ``a = 1 - confidence``; arrays broadcast.
    """
    from scipy.stats import beta

    k = np.asarray(successes, dtype=np.float64)
    n = np.asarray(trials, dtype=np.float64)
    if np.any(n < 1) or np.any(k < 0) or np.any(k > n):
        raise ValueError(f"clopper_pearson: {k} successes of {n} trials; expected "
                         "0 <= successes <= trials, trials >= 1")
    a = 1.0 - confidence
    with np.errstate(invalid="ignore"):
        low = np.where(k > 0, beta.ppf(a / 2, k, n - k + 1), 0.0)
        high = np.where(k < n, beta.ppf(1 - a / 2, k + 1, n - k), 1.0)
    if low.ndim == 0:
        return float(low), float(high)
    return low, high


def step_counts(violated_steps: Sequence[str]) -> np.ndarray:
    """Per sample index, how many runs were below Delta there (from the rows' ranges)."""
    steps = [parse_step_ranges(text) for text in violated_steps]
    size = 1 + max((max(s) for s in steps if s), default=0)
    counts = np.zeros(size, dtype=np.int64)
    for s in steps:
        counts[s] += 1
    return counts


def cell_summary(cell: Cell, rows: pd.DataFrame) -> dict[str, Any]:
    """One row of ``tables/safety.csv`` from a cell's run rows."""
    n = len(rows)
    if n == 0:
        raise ValueError(f"cell {cell.scenario}/{cell.name}: no runs")
    k = int(rows["any_violation"].sum())
    low, high = clopper_pearson(k, n)
    counts = step_counts(rows["violated_steps"].fillna("").astype(str))
    worst = int(np.argmax(counts))
    step_low, step_high = clopper_pearson(int(counts[worst]), n)
    cost = rows["control_cost"].to_numpy(dtype=float)
    half = 1.959963984540054 * (cost.std(ddof=1) / math.sqrt(n) if n > 1 else math.nan)
    gap = rows["min_gap_hv"].to_numpy(dtype=float)
    return {
        "scenario": cell.scenario, "controller": cell.controller, "human": cell.human,
        "p_def": cell.p_def, "runs": n, "p_any_violation": k / n, "ci_low": low, "ci_high": high,
        "max_step_violation_rate": counts[worst] / n, "max_step_ci_low": step_low,
        "max_step_ci_high": step_high, "mean_min_gap_hv": float(gap.mean()),
        "q05_min_gap_hv": float(np.quantile(gap, 0.05)),
        "mean_control_cost": float(cost.mean()), "failed_steps": int(rows["failed_steps"].sum()),
        "worst_step": worst if counts[worst] else -1,
        "mean_violation_steps": float(rows["violation_steps"].mean()),
        "mean_control_cost_ci_low": float(cost.mean() - half),
        "mean_control_cost_ci_high": float(cost.mean() + half),
        "min_min_gap_av": float(rows["min_gap_av"].min()), "role": cell.role,
        "first_seed": int(rows["seed"].min()), "last_seed": int(rows["seed"].max()),
        **feasibility_summary(rows),
    }


def feasibility_summary(rows: pd.DataFrame) -> dict[str, Any]:
    """Where no controller can (issue 24):
    :data:`~mixedplatoon.core.contract.SAFETY_FEASIBLE_COLUMNS` of a cell's run rows. Among the runs
    whose HV constraint never needed slack (``infeasible == 0``) the share ever below Delta and the
    worst step's share, each with its Clopper-Pearson interval (NaN when no run stayed feasible);
    the share of infeasible runs (with its interval) and of runs in which the HV overran the
    platoon."""
    n = len(rows)
    infeasible = rows["infeasible"].to_numpy(dtype=int)
    feasible = rows[infeasible == 0]
    m = len(feasible)
    out = {"feasible_runs": m}
    if m:
        k = int(feasible["any_violation"].sum())
        counts = step_counts(feasible["violated_steps"].fillna("").astype(str))
        worst = int(counts.max())
        out.update(zip(("feasible_ci_low", "feasible_ci_high"), clopper_pearson(k, m)))
        out.update(zip(("feasible_max_step_ci_low", "feasible_max_step_ci_high"),
                       clopper_pearson(worst, m)))
        out.update(feasible_p_any_violation=k / m, feasible_max_step_violation_rate=worst / m)
    else:
        out.update(dict.fromkeys(("feasible_p_any_violation", "feasible_ci_low",
                                  "feasible_ci_high", "feasible_max_step_violation_rate",
                                  "feasible_max_step_ci_low", "feasible_max_step_ci_high"),
                                 math.nan))
    low, high = clopper_pearson(int(infeasible.sum()), n)
    out.update(p_infeasible=float(infeasible.mean()), infeasible_ci_low=low,
               infeasible_ci_high=high, p_overran=float(rows["overran"].mean()))
    return out


def paired_cost_ratios(rows: Mapping[Cell, pd.DataFrame]) -> dict[tuple, dict[str, Any]]:
    """Per cell other than the GP-MPC's, its mean control cost relative to the GP-MPC's in the
    same (scenario, human, p_def), over the seeds both ran (common random numbers:
    :func:`~mixedplatoon.studies.safety_findings.cost_ratio`); keyed by (scenario, controller,
    human, p_def)."""
    reference = {(c.scenario, c.human, c.p_def): r for c, r in rows.items()
                 if c.controller == "gpmpc"}
    out = {}
    for cell, frame in rows.items():
        ref = reference.get((cell.scenario, cell.human, cell.p_def))
        if cell.controller == "gpmpc" or ref is None:
            continue
        paired = frame.merge(ref, on="seed", suffixes=("", "_ref"))
        out[(cell.scenario, cell.controller, cell.human, cell.p_def)] = cost_ratio(
            paired["control_cost"].to_numpy(float), paired["control_cost_ref"].to_numpy(float))
    return out


def batch_dir(safety_dir: Path, cell: Cell, index: int) -> Path:
    """Where batch ``index`` of a cell writes (:data:`~mixedplatoon.core.layout.BATCH_FILES`)."""
    return SafetyLayout(safety_dir).batch_dir(cell.scenario, cell.name, index)


def collect_cell(safety_dir: Path, cell: Cell, batch_size: int, base_seed: int
                 ) -> tuple[pd.DataFrame, list[dict]]:
    """A cell's rows in seed order (every seed of the cell exactly once) and its batches'
    ``run.json`` records."""
    frames, records = [], []
    for index, first, count in cell.batches(batch_size, base_seed):
        folder = batch_dir(safety_dir, cell, index)
        frame = read_csv(folder / BATCH_ROWS, "Monte Carlo batch table",
                         "simulate_safety_batch", SAFETY_RUN_COLUMNS, keep_default_na=False,
                         na_values={c: [""] for c in SAFETY_RUN_COLUMNS
                                    if c != "violated_steps"})
        expected = list(range(first, first + count))
        if frame["seed"].tolist() != expected:
            raise ValueError(f"{folder / BATCH_ROWS}: seeds {frame['seed'].tolist()[:3]}...; "
                             f"expected {first} .. {first + count - 1} (rerun the batch)")
        frames.append(frame)
        records.append(read_json(folder / BATCH_RECORD, "Monte Carlo batch record",
                                 "simulate_safety_batch"))
    return pd.concat(frames, ignore_index=True), records


def throughput(records: Mapping[Cell, list[dict]], headline: Mapping[str, Any]) -> dict:
    """Closed-loop runs per second per core, from the batch jobs' own timing (their loops
    only; each job one thread): per controller on the headline cells, and over every batch.

    ``runs_per_kernel`` is the same rate times the batches' median machine-speed kernel time
    (:mod:`mixedplatoon.core.speed_index`, measured in each batch job): runs per kernel time, a
    figure two machines can compare; NaN when the batches recorded no speed index.
    """
    def rate(recs):
        runs = sum(r["timing"]["runs"] for r in recs)
        seconds = sum(r["timing"]["run_s"] for r in recs)
        per_batch = [r["timing"]["runs_per_s"] for r in recs]
        kernels = [r["timing"]["speed_index"]["kernel_s"] for r in recs
                   if "speed_index" in r["timing"]]
        kernel_s = float(np.median(kernels)) if kernels else math.nan
        return {"runs": runs, "run_s": seconds, "runs_per_s": runs / seconds,
                "runs_per_kernel": runs / seconds * kernel_s, "kernel_s": kernel_s,
                "slowest_batch_runs_per_s": min(per_batch), "batches": len(recs)}

    out: dict[str, Any] = {"what": "closed-loop runs per second per core (one thread per "
                                   "batch job, loops only, build and I/O excluded)"}
    head = {c.controller: recs for c, recs in records.items()
            if (c.scenario, c.human, c.p_def) == (headline["scenario"], headline["human"],
                                                   headline["p_def"])}
    if head:
        some = next(iter(head.values()))[0]["timing"]
        out["headline"] = {"scenario": headline["scenario"], "human": headline["human"],
                           "p_def": headline["p_def"], "n_av": some["n_av"],
                           "steps_per_run": some["steps_per_run"],
                           **{c: rate(r) for c, r in head.items()}}
        out["headline"]["min_runs_per_s"] = min(out["headline"][c]["runs_per_s"] for c in head)
        out["headline"]["min_runs_per_kernel"] = min(out["headline"][c]["runs_per_kernel"]
                                                     for c in head)
    out["all"] = rate([r for recs in records.values() for r in recs])
    return out


# --- figures ------------------------------------------------------------------------------

CONTROLLER_STYLE = {"nominal": {"color": "tab:red", "label": "nominal MPC"},
                    "gpmpc": {"color": "tab:blue", "label": "GP-MPC"},
                    "gpmpc_conformal": {"color": "tab:green", "label": "conformal GP-MPC"}}
HUMAN_MARKERS = {"gp_sample": "o", "residual_replay": "s", "other_driver": "^", "sumo_idm": "D",
                 "sumo_krauss": "v"}
HUMAN_LINES = {"gp_sample": "--", "residual_replay": ":", "other_driver": "-.",
               "sumo_idm": (0, (5, 1)), "sumo_krauss": (0, (1, 2))}


def plot_min_gap(scenario: str, cells: list[Cell], rows: Mapping[Cell, pd.DataFrame],
                 gap_m: float, headline_p: str, stem: Path) -> list[Path]:
    """Per human, the distribution (empirical CDF) of the smallest HV gap of each run, both
    controllers at the headline p_def; Delta marked (the curve's height there is the share of
    runs that fell below it)."""
    from mixedplatoon.core.plotting import save_figure, subplots

    humans = list(dict.fromkeys(c.human for c in cells))
    fig, axes = subplots(1, len(humans), figsize=(4.6 * len(humans), 3.4), sharey=True)
    for ax, human in zip(axes[0], humans):
        for cell in cells:
            if cell.human != human or cell.p_def != headline_p:
                continue
            gap = np.sort(rows[cell]["min_gap_hv"].to_numpy(dtype=float))
            frac = np.arange(1, len(gap) + 1) / len(gap)
            style = CONTROLLER_STYLE[cell.controller]
            ax.step(gap, frac, where="post", color=style["color"],
                    label=f"{style['label']} ({len(gap)} runs)")
        ax.axvline(gap_m, color="k", ls="--", lw=0.8, label=f"Delta = {gap_m:g} m")
        ax.set_title(f"{human}")
        ax.set_xlabel("smallest HV gap of a run (m)")
        ax.grid(alpha=0.3)
    axes[0][0].set_ylabel("share of runs at or below")
    axes[0][0].legend(fontsize=8, loc="upper left")
    fig.suptitle(f"{scenario}: smallest HV gap per run (p_def {headline_p})", fontsize=10)
    return save_figure(fig, stem)


def _floor(values: np.ndarray, runs: np.ndarray) -> np.ndarray:
    """Rates for a log axis: a zero drawn at half of one run's share."""
    return np.where(values > 0, values, 0.5 / runs)


def plot_calibration(scenario: str, table: pd.DataFrame, stem: Path) -> list[Path]:
    """The GP-MPCs' violation rates against 1 - p_def (their promise): left the worst step's
    share of runs below Delta (the chance constraint is per step), right the share of runs
    ever below; the diagonal is the promise, the nominal MPC's rates the dashed lines."""
    from mixedplatoon.core.plotting import save_figure, subplots

    sub = table[table["scenario"] == scenario]
    fig, axes = subplots(1, 2, figsize=(10.0, 3.8))
    measures = (("max_step_violation_rate", "max_step_ci_low", "max_step_ci_high",
                 "worst step: share of runs below Delta"),
                ("p_any_violation", "ci_low", "ci_high", "share of runs ever below Delta"))
    for ax, (col, lo, hi, title) in zip(axes[0], measures):
        x_all = []
        for (controller, human), group in sub[sub["controller"] != "nominal"].groupby(
                ["controller", "human"], sort=False):
            group = group.assign(q=1 - group["p_def"].astype(float)).sort_values("q")
            runs = group["runs"].to_numpy(dtype=float)
            y = _floor(group[col].to_numpy(dtype=float), runs)
            err = np.vstack([y - _floor(group[lo].to_numpy(dtype=float), runs),
                             _floor(group[hi].to_numpy(dtype=float), runs) - y])
            style = CONTROLLER_STYLE[controller]
            ax.errorbar(group["q"], y, yerr=np.maximum(err, 0), marker=HUMAN_MARKERS[human],
                        color=style["color"], capsize=3, ls="-" if len(group) > 1 else "none",
                        label=f"{style['label']}, {human}")
            x_all += list(group["q"])
        for human, group in sub[sub["controller"] == "nominal"].groupby("human", sort=False):
            ax.axhline(max(float(group[col].iloc[0]), 0.5 / float(group["runs"].iloc[0])),
                       color="tab:red", ls=HUMAN_LINES[human], lw=1.2,
                       label=f"nominal MPC, {human}")
        if x_all:
            q = np.geomspace(min(x_all) / 1.5, max(x_all) * 1.5, 20)
            ax.plot(q, q, color="k", lw=0.8, label="rate = 1 - p_def")
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("1 - p_def")
        ax.set_title(title, fontsize=9)
        ax.grid(alpha=0.3, which="both")
    axes[0][0].set_ylabel("rate (95 % Clopper-Pearson); 0 drawn at 1/(2 runs)")
    axes[0][1].legend(fontsize=7, loc="lower right")
    fig.suptitle(f"{scenario}: empirical violation rate against 1 - p_def", fontsize=10)
    return save_figure(fig, stem)


def plot_cost_tradeoff(scenario: str, table: pd.DataFrame, stem: Path) -> list[Path]:
    """Per human (panels: the human sets the scenario's cost scale), the share of runs ever
    below Delta against the mean control cost (eq. 18), both with 95 % intervals: the GP-MPC's
    p_def values joined and labelled, the nominal MPC a point."""
    from mixedplatoon.core.plotting import save_figure, subplots

    sub = table[table["scenario"] == scenario]
    humans = list(dict.fromkeys(sub["human"]))
    fig, axes = subplots(1, len(humans), figsize=(4.6 * len(humans), 3.6))
    for ax, human in zip(axes[0], humans):
        for controller, group in sub[sub["human"] == human].groupby("controller", sort=False):
            group = group.iloc[np.argsort(group["p_def"].astype(float).to_numpy())]
            x, y = group["mean_control_cost"].to_numpy(), group["p_any_violation"].to_numpy()
            xerr = np.vstack([x - group["mean_control_cost_ci_low"],
                              group["mean_control_cost_ci_high"] - x])
            yerr = np.vstack([y - group["ci_low"], group["ci_high"] - y])
            style = CONTROLLER_STYLE[controller]
            ax.errorbar(x, y, xerr=np.maximum(xerr, 0), yerr=np.maximum(yerr, 0),
                        marker=HUMAN_MARKERS[human], color=style["color"], capsize=2,
                        ls="-" if len(group) > 1 else "none", label=style["label"])
            if controller != "nominal":
                for i, (xi, yi, p) in enumerate(zip(x, y, group["p_def"])):
                    ax.annotate(f"{p}", (xi, yi), fontsize=7, textcoords="offset points",
                                xytext=(6, 6) if i % 2 == 0 else (6, -10))
        ax.set_title(human, fontsize=10)
        ax.set_xlabel("mean control cost, eq. (18)")
        ax.grid(alpha=0.3)
        ax.ticklabel_format(axis="x", style="sci", scilimits=(0, 0))
    axes[0][0].set_ylabel("share of runs ever below Delta")
    axes[0][0].legend(fontsize=8)
    fig.suptitle(f"{scenario}: violation rate against control cost (GP-MPC points labelled "
                 "with p_def)", fontsize=10)
    return save_figure(fig, stem)


# --- the stage ----------------------------------------------------------------------------

def tabulate(cells: list[Cell], safety_dir: Path, batch_size: int, base_seed: int,
             headline: Mapping[str, Any], gap_m: float, out: Path, fig_dir: Path
             ) -> tuple[pd.DataFrame, list[Path]]:
    """Every cell's file, ``tables/safety.csv``, ``safety/throughput.json`` and the figures;
    returns the table and the paths written."""
    rows, records, written = {}, {}, []
    layout = SafetyLayout(safety_dir)
    for cell in cells:
        rows[cell], records[cell] = collect_cell(safety_dir, cell, batch_size, base_seed)
        path = layout.cell_csv(cell.scenario, cell.name)
        write_rows(rows[cell], path)
        written.append(path)
    table = pd.DataFrame([cell_summary(c, rows[c]) for c in cells],
                         columns=list(SAFETY_COLUMNS))
    with atomic_outputs(out) as (tmp,):
        table.to_csv(tmp, index=False, float_format="%.6g")
    written.append(out)
    # Judged on the table as written (6 significant digits), the numbers the summary shows.
    shown = pd.read_csv(out, dtype={"p_def": str})
    write_json_atomic(layout.findings_json, findings(shown, headline, paired_cost_ratios(rows)))
    written.append(layout.findings_json)
    speed = throughput(records, headline)
    write_json_atomic(layout.throughput_json, speed)
    written.append(layout.throughput_json)
    head_p = str(headline["p_def"])
    for scenario in dict.fromkeys(c.scenario for c in cells):
        mine = [c for c in cells if c.scenario == scenario]
        written += plot_min_gap(scenario, mine, rows, gap_m, head_p,
                                fig_dir / f"safety_min_gap_{scenario}")
        written += plot_calibration(scenario, table, fig_dir / f"safety_calibration_{scenario}")
        written += plot_cost_tradeoff(scenario, table,
                                      fig_dir / f"safety_cost_tradeoff_{scenario}")
    return table, written


def main(argv: list[str] | None = None) -> int:
    parser = stage_parser(__spec__.name, __doc__)
    parser.add_argument("--cells", required=True, help="the cells as a JSON list")
    parser.add_argument("--headline", required=True, help="monte_carlo.headline as JSON")
    parser.add_argument("--batch-size", type=int, required=True)
    parser.add_argument("--base-seed", type=int, required=True)
    parser.add_argument("--safety-dir", type=Path, required=True)
    parser.add_argument("--gap-m", type=float, required=True, help="Delta (m)")
    add_shared(parser, "--out", "--fig-dir", "--inputs")
    args = parser.parse_args(argv)
    return run_guarded("safety", lambda: collect(args), (ValueError, FileNotFoundError))


def collect(args: argparse.Namespace) -> None:
    """The stage: the table, figures and findings of the batches, then its manifest."""
    cells = [Cell(**c) for c in json.loads(args.cells)]
    headline = json.loads(args.headline)
    headline["p_def"] = f"{float(headline['p_def']):g}"
    table, written = tabulate(cells, args.safety_dir, args.batch_size, args.base_seed,
                              headline, args.gap_m, args.out, args.fig_dir)
    batches = [batch_dir(args.safety_dir, c, i) / name for c in cells
               for i, _, _ in c.batches(args.batch_size, args.base_seed)
               for name in (BATCH_ROWS, BATCH_RECORD)]
    write_manifest(args.safety_dir, "monte_carlo", [*args.inputs, *batches], written,
                   {"cells": json.loads(args.cells), "headline": headline,
                    "batch_size": args.batch_size, "base_seed": args.base_seed,
                    "gap_m": args.gap_m})
    with pd.option_context("display.width", 200, "display.max_columns", 30):
        print(table[["scenario", "controller", "human", "p_def", "runs", "p_any_violation",
                     "ci_low", "ci_high", "max_step_violation_rate", "mean_min_gap_hv",
                     "mean_control_cost", "failed_steps"]].to_string(index=False))


if __name__ == "__main__":
    raise SystemExit(main())
