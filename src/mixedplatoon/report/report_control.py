"""The summary's closed-loop sections: the scenarios' table, the sensitivity cases, the MPC
solver benchmark and the controller scaling."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from mixedplatoon.core.contract import CONTROLLERS, RowStatus
from mixedplatoon.core.layout import VariantLayout
from mixedplatoon.report.report_format import fmt, markdown_table, missing, read_csv, rel_diff

COUNT_COLUMNS = ("n_av", "failed_steps", "slack_steps", "steps", "timing_repeats")


def closed_loop_section(run: VariantLayout, paper: Mapping[str, Any]) -> str:
    """Per scenario: every metric of ``tables/closed_loop.csv`` for each controller, beside
    the paper's where it has the scenario."""
    table = read_csv(run.closed_loop_csv)
    if table is None:
        return missing(run.closed_loop_csv)
    parts = []
    for scenario, group in table.groupby("scenario", sort=False):
        published = paper["closed_loop"].get(scenario, {})
        parts += [f"#### Scenario `{scenario}` ({int(group['n_av'].iloc[0])} AVs)", ""]
        n_av = int(group["n_av"].iloc[0])
        metrics = [f"final_p_av{i}" for i in range(1, n_av + 1)]
        metrics += ["final_p_hv", "min_gap_av", "min_gap_hv", "mean_step_s", "median_step_s",
                    "max_step_s", "std_step_s", "control_cost", "failed_steps"]
        metrics += [c for c in group.columns if c not in metrics and c not in
                    ("scenario", "controller", "n_av") and not c.startswith("final_p_av")]
        header = ["metric"]
        for controller in CONTROLLERS:
            header += [controller] + ([f"paper {controller}", "rel. diff"] if published else [])
        rows = []
        for metric in metrics:
            row = [metric]
            for controller in CONTROLLERS:
                match = group[group["controller"] == controller]
                value = float(match[metric].iloc[0]) if len(match) and metric in match else None
                if value is not None and metric in COUNT_COLUMNS:
                    value = str(int(value))
                row.append(value)
                if published:
                    ref = published.get(controller, {}).get(metric)
                    row += [ref, rel_diff(value, ref)]
            rows.append(row)
        parts += [markdown_table(header, rows), ""]
    return "\n".join(parts)


def solver_benchmark_section(run: VariantLayout) -> str:
    """Per solver of ``tables/mpc_solver_benchmark.csv``: its step times on the recorded
    problems and how far its plans are from the configured solver's."""
    table = read_csv(run.solver_benchmark_csv)
    if table is None:
        return missing(run.solver_benchmark_csv)
    rows = []
    for r in table.itertuples():
        built = "every step" if r.rebuilt_every_step else "once"
        if isinstance(r.error, str) and r.error:
            rows.append((r.solver, built, 0, "", "", "", "", f"not run: {r.error[:60]}..."))
        else:
            rows.append((r.solver, built, int(r.steps), r.mean_step_s, r.median_step_s,
                         r.max_step_s, int(r.failed_steps), r.max_abs_accel_diff_mps2))
    return "\n".join([
        "Per-step time of each solver on the same recorded GP-MPC problems (`bench_mpc`); the "
        "last column is the largest first-acceleration difference from the configured solver:",
        "", markdown_table(["solver", "built", "steps", "mean (s)", "median (s)", "max (s)",
                            "failed", "max accel diff (m/s^2)"], rows)])


def scaling_section(run: VariantLayout) -> str:
    """The scaling stage: median step per cell and case (``*``: timed on the config's fixed
    sample of the cell's problems), the agreement of the formulations and the fitted growth
    exponents (:func:`mixedplatoon.studies.scaling.formulation_agreement`, ``growth_exponents``)."""
    table = read_csv(run.scaling_csv)
    if table is None:
        return missing(run.scaling_csv)
    from mixedplatoon.studies.scaling import formulation_agreement, growth_exponents

    cases = list(dict.fromkeys(f"{r.formulation}/{r.solver}" for r in table.itertuples()))
    cells = {}
    for r in table.itertuples():
        key = f"{r.formulation}/{r.solver}"
        cells.setdefault((int(r.n_av), int(r.horizon)), {})[key] = (
            f"{1e3 * r.median_step_s:.3g}" + ("*" if str(r.sampled) == "True" else "")
            + (f" ({int(r.failed_steps)} failed)" if r.failed_steps else "")
            if r.status == RowStatus.RAN else RowStatus.ERROR)
    rows = [(str(m), str(n), *(cells[(m, n)].get(c, "") for c in cases))
            for m, n in sorted(cells)]
    parts = ["GP-MPC median step (ms) on the recorded closed-loop problems of a braking platoon "
             "of n_av AVs (`analyse_controller_scaling`; warm-started from each case's own "
             "previous plan; `*`: timed on the config's fixed sample of the cell's problems, "
             "`sample_above_accelerations`; every configured cell runs on every machine):", "",
             markdown_table(["n_av", "N", *cases], rows), ""]
    agreement = formulation_agreement(table)
    if agreement is not None:
        worst = agreement["worst"]
        per_solver = "; ".join(f"{solver} {fmt(diff)}"
                               for solver, diff in agreement["per_solver"].items())
        parts += [f"Sparse vs condensed plans on the same problems: largest first-acceleration "
                  f"difference {fmt(worst['max_accel_diff'])} m/s^2 "
                  f"({worst['solver']}, {worst['n_av']} AVs, N = {worst['horizon']}; "
                  f"whole plans: {fmt(agreement['max_plan_diff'])}; per solver: "
                  f"{per_solver}) over {agreement['compared_steps']} problem "
                  f"solves; {agreement['error_rows']} of {agreement['rows']} rows "
                  "ended in a solver error.", ""]
    fits = growth_exponents(table)
    parts += ["Growth exponents (log-log least squares slope of the median step):", "",
              markdown_table(["case", "in N", "at", "over N", "in n_av", "at", "over n_av"],
                             [(f"{f.formulation}/{f.solver}", f.exponent_N, f.N_fit_at, f.N_range,
                               f.exponent_n_av, f.n_av_fit_at, f.n_av_range)
                              for f in fits.itertuples()])]
    return "\n".join(parts)


def sensitivity_section(run: VariantLayout, paper: Mapping[str, Any]) -> str:
    """Per case and controller of ``tables/closed_loop_sensitivity.csv``: the outcome beside
    the paper's, how far it moved from the configured run, and how far that is from the
    paper (:func:`mixedplatoon.studies.sensitivity.position_change`, ``paper_distance``)."""
    table = read_csv(run.sensitivity_csv)
    if table is None:
        return missing(run.sensitivity_csv)
    # Imported here, as the scaling stage below: the stage modules load CasADi.
    from mixedplatoon.studies.sensitivity import paper_distance, position_change

    scenario = str(table["scenario"].iloc[0])
    published = paper["closed_loop"].get(scenario, {})
    metrics = ("final_p_av1", "final_p_av2", "final_p_hv", "min_gap_hv", "control_cost")
    moved = position_change(table)
    rows = []
    for r, change in zip(table.itertuples(), moved):
        ref = published.get(r.controller, {})
        rows.append((r.case, r.controller,
                     *(f"{fmt(getattr(r, m))} ({rel_diff(getattr(r, m), ref.get(m))})"
                       if ref else fmt(getattr(r, m)) for m in metrics),
                     f"{100 * change:.1f} %", int(r.failed_steps)))
    return "\n".join([
        f"What moves the closed-loop numbers (`{scenario}`; value and relative difference from "
        "the paper; each case changes one thing of the configured run, the first case; "
        "\"moved\" is the largest relative change of a final position from the configured "
        "run's):", "",
        markdown_table(["case", "controller", *metrics, "moved", "failed"], rows), "",
        *paper_distance_lines(paper_distance(table, published))])


def paper_distance_lines(distance: Mapping[str, float]) -> list[str]:
    """One line per controller: how far the configured run's final positions are from the
    paper's (:func:`mixedplatoon.studies.sensitivity.paper_distance`)."""
    return [f"- {controller}: the configured run's final positions are at most "
            f"{100 * off:.1f} % from the paper's." for controller, off in distance.items()]
