"""Stage ``report``: ``results/summary.md``, every table beside the paper's numbers.

Command line (Snakemake rule ``write_summary``)::

    python -m mixedplatoon.report --results results --config-json '<json>' \
        --expected workflow/expected.yaml --checks results/checks.json --out results/summary.md

Everything in the summary is read from the artifacts on disk and the paper's numbers in
``workflow/expected.yaml``; nothing is typed in. The relative difference is
``(pipeline - paper) / paper``.
"""

from __future__ import annotations

import argparse
import json
import math
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import yaml

from mixedplatoon import safety_findings, speed_index
from mixedplatoon.contract import CONTROLLERS
from mixedplatoon.provenance import write_manifest, write_text_atomic

TF_KEYS = ("K", "Tz", "Tw", "gamma", "Td")
COUNT_COLUMNS = ("n_av", "failed_steps", "slack_steps", "steps", "timing_repeats")

def fmt(value: Any) -> str:
    """A table number: 4 decimals, 1 when large, scientific when small; empty when missing."""
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return ""
    if isinstance(value, str):
        return value
    if isinstance(value, (int,)) or (float(value).is_integer() and abs(value) >= 1000):
        return f"{int(value)}"
    if abs(value) >= 1000:
        return f"{value:.1f}"
    if abs(value) >= 0.01 or value == 0:
        return f"{value:.4f}"
    return f"{value:.3e}"


def rel_diff(value: float | None, paper: float | None) -> str:
    """``(value - paper) / paper`` in percent, or empty when either is missing."""
    if value is None or paper is None or paper == 0 or math.isnan(value):
        return ""
    return f"{100.0 * (value - paper) / abs(paper):+.1f} %"


def markdown_table(header: Sequence[str], rows: Iterable[Sequence[Any]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(fmt(c) if not isinstance(c, str) else c for c in row) + " |"
              for row in rows]
    return "\n".join(lines)


def _read_json(path: Path) -> dict | None:
    return json.loads(path.read_text()) if path.is_file() else None


def _read_csv(path: Path) -> pd.DataFrame | None:
    return pd.read_csv(path) if path.is_file() else None


def _missing(path: Path) -> str:
    return f"_{path} is missing: the stage has not run._"


def identify_section(vdir: Path, paper: Mapping[str, Any], test_logs: list[str]) -> str:
    tf, arx = _read_json(vdir / "identify/tf.json"), _read_json(vdir / "identify/arx.json")
    rmse = _read_csv(vdir / "identify/arx_rmse.csv")
    if tf is None or arx is None or rmse is None:
        return _missing(vdir / "identify")
    parts = [
        f"Transfer function (eq. 1), source `{tf['source']}`: fit RMSE on the driver-mean "
        f"profiles {fmt(tf['fit_rmse'])} m/s; the authors' values on the same profiles "
        f"{fmt(tf['reference_fit_rmse'])} m/s "
        f"({rel_diff(tf['fit_rmse'], tf['reference_fit_rmse'])}).",
        "",
        markdown_table(["parameter", "pipeline", "paper", "rel. diff"],
                       [(k, tf[k], paper["tf"][k], rel_diff(tf[k], paper["tf"][k]))
                        for k in TF_KEYS]),
        "",
    ]
    published = paper.get(f"arx_dt_{round(1000 * arx['dt'])}ms")
    rows = []
    for key in ("c", "b"):
        for i, value in enumerate(arx[key]):
            ref = published[key][i] if published else None
            rows.append((f"{key}{i + 1}", f"{value:.4f}", "" if ref is None else f"{ref:.4f}",
                         rel_diff(value, ref)))
    note = ("the published coefficients at this dt" if published
            else "no published coefficients at this dt")
    parts += [f"ARX (eq. 2) at dt = {arx['dt']:g} s, beside {note}:", "",
              markdown_table(["coefficient", "pipeline", "published", "rel. diff"], rows), ""]
    parts += ["Free-running ARX RMSE on the test logs (m/s):", "",
              markdown_table(["dataset", "pipeline", "paper", "rel. diff"],
                             [(r.dataset, r.rmse, paper["rmse"]["arx"].get(r.dataset),
                               rel_diff(r.rmse, paper["rmse"]["arx"].get(r.dataset)))
                              for r in rmse.itertuples()])]
    return "\n".join(parts)


def gp_section(vdir: Path, paper: Mapping[str, Any]) -> str:
    rmse, timing = _read_csv(vdir / "tables/rmse.csv"), _read_csv(vdir / "tables/gp_timing.csv")
    if rmse is None or timing is None:
        return _missing(vdir / "tables/rmse.csv")
    rows = []
    for r in rmse.itertuples():
        ref = paper["rmse"].get(r.model, {}).get(r.dataset)
        rows.append((r.model, r.dataset, r.rmse, ref, rel_diff(r.rmse, ref)))
    parts = ["RMSE of the HV velocity (eq. 8, m/s) on the test logs:", "",
             markdown_table(["model", "dataset", "pipeline", "paper", "rel. diff"], rows), ""]
    mean = rmse[rmse["dataset"] == "mean"].set_index("model")["rmse"]
    published_gain = paper["mean_rmse_improvement_over_arx"]
    if {"arx", "gp_arx", "sparse_gp_arx"} <= set(mean.index):
        parts += [f"Improvement over the ARX (mean RMSE): exact GP "
                  f"{100 * (1 - mean['gp_arx'] / mean['arx']):.1f} % (paper "
                  f"{100 * published_gain['gp_arx']:.2f} %), sparse GP "
                  f"{100 * (1 - mean['sparse_gp_arx'] / mean['arx']):.1f} % (paper "
                  f"{100 * published_gain['sparse_gp_arx']:.2f} %).", ""]
    numpy_rows = timing["path"] == "numpy"
    rows = [(r.model, r.path, int(r.points), r.seconds_per_call,
             paper["gp_seconds_per_call"].get(r.model) if int(r.points) == 1 and
             r.path == "numpy" else None)
            for r in timing.itertuples()]
    parts += ["Exported predictor, seconds per call (mean and variance; median after warm-up; "
              "`numpy`: `GPPredictor.predict`, `controller`: the GP-MPC's compiled CasADi "
              "batch; the paper's are MATLAB's `predict` on a laptop):", "",
              markdown_table(["model", "path", "points", "pipeline (s)", "paper (s)"], rows)]
    published = paper["gp_seconds_per_call"]
    for points in sorted(set(timing["points"])):
        at = timing[numpy_rows & (timing["points"] == points)].set_index("model")[
            "seconds_per_call"]
        if {"exact", "sparse"} <= set(at.index):
            parts += ["", f"Exact/sparse time ratio (numpy) at {points} point(s): "
                          f"{at['exact'] / at['sparse']:.1f}x (paper, one point: "
                          f"{published['exact'] / published['sparse']:.1f}x)."]
    return "\n".join(parts)


def closed_loop_section(vdir: Path, paper: Mapping[str, Any]) -> str:
    table = _read_csv(vdir / "tables/closed_loop.csv")
    if table is None:
        return _missing(vdir / "tables/closed_loop.csv")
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


def solver_benchmark_section(vdir: Path) -> str:
    table = _read_csv(vdir / "tables/mpc_solver_benchmark.csv")
    if table is None:
        return _missing(vdir / "tables/mpc_solver_benchmark.csv")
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


def scaling_section(vdir: Path) -> str:
    """The scaling stage: median step per cell and case (``*``: timed on the config's fixed
    sample of the cell's problems), the agreement of the formulations, and the fitted growth
    exponents."""
    table = _read_csv(vdir / "tables/scaling.csv")
    if table is None:
        return _missing(vdir / "tables/scaling.csv")
    from mixedplatoon.scaling import growth_exponents

    cases = list(dict.fromkeys(f"{r.formulation}/{r.solver}" for r in table.itertuples()))
    cells = {}
    for r in table.itertuples():
        key = f"{r.formulation}/{r.solver}"
        cells.setdefault((int(r.n_av), int(r.horizon)), {})[key] = (
            f"{1e3 * r.median_step_s:.3g}" + ("*" if str(r.sampled) == "True" else "")
            + (f" ({int(r.failed_steps)} failed)" if r.failed_steps else "")
            if r.status == "ran" else "error")
    rows = [(str(m), str(n), *(cells[(m, n)].get(c, "") for c in cases))
            for m, n in sorted(cells)]
    compared = table[(table["status"] == "ran") & (table["reference"] != "none")
                     & (table["formulation"] == "sparse")]
    parts = ["GP-MPC median step (ms) on the recorded closed-loop problems of a braking platoon "
             "of n_av AVs (`analyse_controller_scaling`; warm-started from each case's own "
             "previous plan; `*`: timed on the config's fixed sample of the cell's problems, "
             "`sample_above_accelerations`; every configured cell runs on every machine):", "",
             markdown_table(["n_av", "N", *cases], rows), ""]
    if len(compared):
        worst = compared.loc[compared["max_accel_diff"].idxmax()]
        per_solver = "; ".join(
            f"{solver} {fmt(float(group['max_accel_diff'].max()))}"
            for solver, group in compared.groupby("solver", sort=False))
        parts += [f"Sparse vs condensed plans on the same problems: largest first-acceleration "
                  f"difference {fmt(float(worst['max_accel_diff']))} m/s^2 "
                  f"({worst['solver']}, {int(worst['n_av'])} AVs, N = {int(worst['horizon'])}; "
                  f"whole plans: {fmt(float(compared['max_plan_diff'].max()))}; per solver: "
                  f"{per_solver}) over {int(compared['compared_steps'].sum())} problem "
                  f"solves; {int(table['status'].eq('error').sum())} of {len(table)} rows "
                  "ended in a solver error.", ""]
    fits = growth_exponents(table)
    parts += ["Growth exponents (log-log least squares slope of the median step):", "",
              markdown_table(["case", "in N", "at", "over N", "in n_av", "at", "over n_av"],
                             [(f"{f.formulation}/{f.solver}", f.exponent_N, f.N_fit_at, f.N_range,
                               f.exponent_n_av, f.n_av_fit_at, f.n_av_range)
                              for f in fits.itertuples()])]
    return "\n".join(parts)


def sensitivity_section(vdir: Path, paper: Mapping[str, Any]) -> str:
    table = _read_csv(vdir / "tables/closed_loop_sensitivity.csv")
    if table is None:
        return _missing(vdir / "tables/closed_loop_sensitivity.csv")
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
        *paper_distance(table, published)])


def generalisation_section(vdir: Path) -> str:
    """Per data split: the mean RMSE over its test logs of each model, the GP models'
    improvement over the ARX, and a sentence for each split where GP+ARX is not better
    (``generalisation/findings.json``)."""
    for path in (vdir / "tables/generalisation.csv", vdir / "generalisation/findings.json"):
        if not path.is_file():
            return _missing(path)
    found = _read_json(vdir / "generalisation/findings.json")
    below = found["no_transfer_below"]
    splits = {s["split"]: s for s in found["splits"]}
    rows = [(f"`{s['split']}`" + (" (main run)" if s["split"] == "paper" else ""),
             s["held_out"], s["profiles_from"], s["arx"], s["gp_arx"], s["sparse_gp_arx"],
             f"{100 * s['gp_arx_improvement']:+.1f} %",
             f"{100 * s['sparse_gp_arx_improvement']:+.1f} %") for s in found["splits"]]
    parts = ["Mean RMSE of the HV velocity (m/s) over each split's test logs, and the GP models' "
             "improvement over the ARX (positive: lower RMSE). `paper` is the paper's split, read "
             "from the main run, whose transfer function was fitted on the profiles named by "
             "`profiles_from`; every other split's on its training logs' only. "
             f"An improvement below {100 * below:g} % counts as no better. "
             "Per test log: `tables/generalisation.csv`.", "",
             markdown_table(["split", "held out", "profiles", "ARX", "GP+ARX", "sparse GP+ARX",
                             "GP+ARX vs ARX", "sparse vs ARX"], rows), ""]
    for failing in found["no_transfer"]:
        s = splits[failing["split"]]
        how = "worse than" if failing["worse"] else f"within {100 * below:g} % of"
        parts.append(f"- The GP correction does not transfer in split `{s['split']}` (held out: "
                     f"{s['held_out']}): GP+ARX {fmt(s['gp_arx'])} m/s is {how} the ARX's "
                     f"{fmt(s['arx'])} m/s ({100 * s['gp_arx_improvement']:+.1f} %; sparse "
                     f"GP+ARX {fmt(s['sparse_gp_arx'])} m/s, "
                     f"{100 * s['sparse_gp_arx_improvement']:+.1f} %).")
    for log in found["worse_logs"]:
        parts.append(f"- In split `{log['split']}`, GP+ARX is no better than the ARX on test log "
                     f"{log['dataset']} ({fmt(log['gp_arx'])} vs {fmt(log['arx'])} m/s).")
    if not found["no_transfer"]:
        smallest = found["smallest_improvement"]
        parts.append(f"GP+ARX beats the ARX in every split (smallest improvement: "
                     f"{100 * smallest['gp_arx_improvement']:.1f} %, split "
                     f"`{smallest['split']}`).")
    return "\n".join(parts)


def _pct(x: float) -> str:
    return f"{100 * x:.1f} %"


def _rate(row, rate: str, low: str, high: str) -> str:
    return f"{_pct(getattr(row, rate))} [{_pct(getattr(row, low))}, {_pct(getattr(row, high))}]"


#: How the summary says :func:`mixedplatoon.safety_findings.compare`'s verdicts.
COMPARISON_TEXT = {
    safety_findings.SAFER: "safer (the 95 % intervals do not overlap)",
    safety_findings.LESS_SAFE: "less safe (the 95 % intervals do not overlap)",
    safety_findings.OVERLAP: "not distinguishably safer (the 95 % intervals overlap)",
}
#: How the summary says a sweep break (:func:`mixedplatoon.safety_findings.sweep_breaks`).
BREAK_TEXT = {
    safety_findings.MORE_RUNS_BELOW: "p_def {p_def} has more runs below Delta than p_def "
                                     "{lower_p_def}'s interval allows",
    safety_findings.WORST_STEP_ABOVE: "p_def {p_def}'s worst step is above p_def "
                                      "{lower_p_def}'s interval",
    safety_findings.COSTS_LESS: "p_def {p_def} costs less than p_def {lower_p_def}'s interval "
                                "allows",
}


def _promise(row, promise: Mapping[str, Any], who: str = "the GP-MPC") -> str:
    """The worst step's share of runs below Delta against the promised 1 - p_def (the
    finding :func:`mixedplatoon.safety_findings.promise`), and the share of runs below Delta
    at any step beside it."""
    q = _pct(promise["promised_rate"])
    if promise["verdict"] == safety_findings.NONE_BELOW:
        return f"no run of {who} fell below Delta: within its promise of at most {q}"
    verdict = {
        safety_findings.SIGNIFICANTLY_ABOVE: f"above its promise of at most 1 - p_def = {q}, "
                                             "significantly",
        safety_findings.ABOVE_WITHIN_INTERVAL: f"above its promise of at most 1 - p_def = {q}, "
                                               "but within the interval",
        safety_findings.WITHIN: f"within its promise of at most 1 - p_def = {q}",
    }[promise["verdict"]]
    per_run = "above" if promise["any_step_above"] else "at or below"
    return (f"{who}'s worst step (sample {int(row.worst_step)}) had "
            f"{_rate(row, 'max_step_violation_rate', 'max_step_ci_low', 'max_step_ci_high')} of "
            f"runs below Delta: {verdict} (counted per run, at any step, its share "
            f"{_pct(row.p_any_violation)} is {per_run} 1 - p_def)")


def _below_delta(row) -> str:
    return _rate(row, "p_any_violation", "ci_low", "ci_high")


def safety_headline_lines(cells: Mapping[tuple, Any], finding: Mapping[str, Any]) -> list[str]:
    """The headline finding in words: below Delta, the promise and the price."""
    key = (finding["scenario"], finding["human"], finding["p_def"])
    nominal, gpmpc = cells[(key[0], "nominal", *key[1:])], cells[(key[0], "gpmpc", *key[1:])]
    return [
        f"**Finding.** On `{key[0]}` with the `{key[1]}` human "
        f"({int(gpmpc.runs)} runs each), the GP-MPC (p_def {key[2]}) let the HV gap fall below "
        f"Delta in {_below_delta(gpmpc)} of runs, the nominal MPC in {_below_delta(nominal)}: "
        f"the GP-MPC is {COMPARISON_TEXT[finding['comparison']]}. "
        f"{_promise(gpmpc, finding['promise'], 'The GP-MPC')}; the nominal MPC's worst step "
        f"had {_pct(nominal.max_step_violation_rate)}. The price: a mean control cost "
        f"{100 * finding['cost_change']:+.1f} % from the nominal MPC's "
        f"({fmt(gpmpc.mean_control_cost)} vs {fmt(nominal.mean_control_cost)}).", ""]


def safety_sweep_lines(cells: Mapping[tuple, Any], sweep: Mapping[str, Any]) -> list[str]:
    """The p_def sweep in words: its rows, then whether it is monotone and where the worst
    step keeps 1 - p_def (the finding :func:`mixedplatoon.safety_findings.sweep_finding`)."""
    rows = [cells[(sweep["scenario"], "gpmpc", sweep["human"], p)] for p in sweep["p_defs"]]
    breaks = [BREAK_TEXT[b["kind"]].format(**b) for b in sweep["breaks"]]
    kept, between = sweep["kept"], sweep["above_within_interval"]
    missed = sweep["significantly_above"]
    return [
        "The p_def sweep (GP-MPC, same scenario and human): "
        + "; ".join(f"p_def {r.p_def}: {_pct(r.p_any_violation)} below Delta, worst step "
                    f"{_pct(r.max_step_violation_rate)}, cost {fmt(r.mean_control_cost)}"
                    for r in rows) + ". "
        + ("It is monotone within its intervals (a higher p_def, no higher violation rate, "
           "no lower mean cost)" if not breaks else "It is NOT monotone within its "
           "intervals: " + "; ".join(breaks))
        + (", and so are the point estimates of the share below Delta. "
           if sweep["point_estimates_monotone"] else
           "; the point estimates of the share below Delta are not monotone. ")
        + (f"The worst step keeps 1 - p_def at p_def {', '.join(kept)}" if kept else
           "The worst step keeps 1 - p_def at no p_def")
        + (f"; it is above it within the interval at p_def {', '.join(between)}"
           if between else "")
        + (f"; it is significantly above it at p_def {', '.join(missed)}." if missed
           else "; it is nowhere significantly above it."), ""]


def safety_other_line(cells: Mapping[tuple, Any], finding: Mapping[str, Any]) -> str:
    """One (scenario, human) beside the headline's, in one line."""
    s, h, p = finding["scenario"], finding["human"], finding["p_def"]
    n, g = cells[(s, "nominal", h, p)], cells[(s, "gpmpc", h, p)]
    return (f"- `{s}`, `{h}` ({int(g.runs)} runs): below Delta {_below_delta(g)} (GP-MPC) vs "
            f"{_below_delta(n)} (nominal): the GP-MPC is "
            f"{COMPARISON_TEXT[finding['comparison']]}; {_promise(g, finding['promise'])}; "
            f"cost {100 * finding['cost_change']:+.1f} %; mean smallest HV gap "
            f"{fmt(g.mean_min_gap_hv)} vs {fmt(n.mean_min_gap_hv)} m.")


def safety_section(vdir: Path, config: Mapping[str, Any]) -> str:
    """The Monte Carlo: every cell of ``tables/safety.csv``, then its findings in words
    (``safety/findings.json``: is the GP-MPC safer, does it keep its promise, what does it
    cost, is the p_def sweep monotone), and the loop's throughput."""
    path = vdir / "tables/safety.csv"
    if "monte_carlo" not in config or not path.is_file():
        return _missing(path)
    from mixedplatoon.config import stage_params

    table = pd.read_csv(path, dtype={"p_def": str})
    mc, control = config["monte_carlo"], stage_params(config, vdir.name, "control")
    cells = {(r.scenario, r.controller, r.human, r.p_def): r for r in table.itertuples()}
    rows = [(f"`{r.scenario}`", r.controller, r.human, r.p_def, str(int(r.runs)),
             _below_delta(r),
             _rate(r, "max_step_violation_rate", "max_step_ci_low", "max_step_ci_high"),
             r.mean_min_gap_hv, r.q05_min_gap_hv, r.mean_control_cost, str(int(r.failed_steps)))
            for r in table.itertuples()]
    spread = (f"the GP's {'standard deviation' if control['gp_spread'] == 'std' else 'variance'}"
              f" ({'with' if control['gp_include_noise'] else 'without'} the noise variance)")
    parts = [
        f"Closed-loop runs with a random human (`tables/safety.csv`; per run: "
        f"`safety/<scenario>/<controller>_<human>_p<p_def>.csv`). A cell's runs are the seeds "
        f"{mc['base_seed']} .. {mc['base_seed']} + runs - 1 (preset `{mc['runs']}`), the same "
        "draws for both controllers. \"below Delta\": the HV gap under Delta = "
        f"{control['gap_m']:g} m at some sample of the run (95 % Clopper-Pearson intervals); "
        "\"worst step\": the sample with the largest share of runs below Delta, which eq. "
        "(17g) promises to keep at most 1 - p_def (the constraint is per step, so the share "
        "of runs below Delta at any of 240 samples may exceed it without breaking the "
        f"promise). This variant's GP-MPC adds {spread} in its variance recursion.", "",
        markdown_table(["scenario", "controller", "human", "p_def", "runs", "below Delta",
                        "worst step", "mean min gap (m)", "5 % min gap (m)", "mean cost",
                        "failed"], rows), ""]
    findings = _read_json(vdir / "safety/findings.json")
    if findings is None:
        parts += [_missing(vdir / "safety/findings.json"), ""]
    else:
        if findings["headline"] is not None:
            parts += safety_headline_lines(cells, findings["headline"])
        if findings["sweep"] is not None:
            parts += safety_sweep_lines(cells, findings["sweep"])
        parts += [safety_other_line(cells, f) for f in findings["others"]]
    parts += ["", *safety_throughput_lines(vdir, list(dict.fromkeys(table["human"])))]
    return "\n".join(parts)


def safety_throughput_lines(vdir: Path, humans: Sequence[str]) -> list[str]:
    """The Monte Carlo loop's runs per second per core (from the batch jobs' own timing), the
    stage's job time, and the std tables' interpolation error."""
    speed = _read_json(vdir / "safety/throughput.json")
    lines = []
    if speed and "headline" in speed:
        h = speed["headline"]
        per = ", ".join(f"{c} {h[c]['runs_per_s']:.1f} (slowest batch "
                        f"{h[c]['slowest_batch_runs_per_s']:.1f})" for c in CONTROLLERS if c in h)
        lines.append(f"**Throughput** (benchmark: the batch jobs' own timing of their loops, one "
                     f"thread each, build and I/O excluded): {h['n_av']} AVs, "
                     f"{h['steps_per_run']} steps, `{h['human']}` human: {per} closed-loop runs "
                     f"per second per core; over every batch of the stage "
                     f"{speed['all']['runs_per_s']:.1f} ({speed['all']['runs']} runs in "
                     f"{speed['all']['batches']} batches); "
                     f"{fmt(speed['all'].get('runs_per_kernel'))} runs per speed-index "
                     f"kernel time (kernel {fmt(speed['all'].get('kernel_s'))} s here).")
    jobs = sorted((vdir / "benchmarks/safety").glob("*.tsv"))
    others = [vdir / f"benchmarks/{name}.tsv" for name in
              [f"prepare_safety_human_{h}" for h in humans] + ["tabulate_safety"]]
    if jobs:
        batch_s = sum(float(pd.read_csv(p, sep="\t")["s"].iloc[0]) for p in jobs)
        rest = sum(float(pd.read_csv(p, sep="\t")["s"].iloc[0]) for p in others if p.is_file())
        lines.append(f"Stage time: {len(jobs)} batch jobs, {batch_s:.0f} s of job wall time "
                     f"(`benchmarks/safety/`), plus {rest:.0f} s for the humans' data and the "
                     "collection.")
    for human in humans:
        info = _read_json(vdir / f"safety/humans/{human}/human.json")
        if info and "interpolation_error" in info:
            e = info["interpolation_error"]
            noise = "with" if info["include_noise"] else "without"
            lines.append(f"- `{human}`: the exact GP's predictive std ({noise} noise, "
                         f"{e['std_min_mps']:.2f}-{e['std_max_mps']:.2f} m/s) tabulated on "
                         f"{info['shape'][0]} x {info['shape'][1]} points and interpolated "
                         f"bilinearly: error at most {e['max_abs_error_mps']:.4f} m/s "
                         f"({100 * e['max_rel_error']:.2f} %) on {e['points']} random points "
                         f"(tolerance {info['max_abs_error_mps']} m/s).")
        elif info and "logs" in info:
            logs = ", ".join(f"{k} {v['samples']}" for k, v in info["logs"].items())
            lines.append(f"- `{human}`: blocks of {info['block_steps']} residual samples of "
                         f"the test logs (scoring `{info['scoring']}`, ARX dt "
                         f"{info['arx_dt_s']:g} s; samples per log: {logs}).")
    return lines


def published_section(vdir: Path) -> str:
    """The plant GP recovered from the authors' runs, and the pipeline's run beside theirs."""
    calibration = _read_json(vdir / "published/plant_calibration.json")
    comparison = _read_csv(vdir / "tables/published_comparison.csv")
    if calibration is None or comparison is None:
        return "Not run for this variant (`published.enabled` is false)."
    ml2 = calibration["ml2"]
    parts = [
        f"Plant GP recovered from the {calibration['n_samples']} GP means the two published runs "
        f"show (`published/plant_calibration.json`): {calibration['kernel']}, on the "
        f"{calibration['n_training_points']} training points of `GP_training.m`. It is this "
        "variant's exact GP, so it is the simulated human of both controllers and the exact GP "
        "of the RMSE table above.", "",
        markdown_table(
            ["fit", "length scale (m/s)", "sigma_n^2 / sigma_f^2", "beta (m/s)",
             "RMS error vs the published means (m/s)"],
            [("calibrated to the published runs", calibration["lengthscale"],
              calibration["noise_to_signal"], calibration["beta"],
              calibration["rms_mean_error_mps"]),
             ("ML-II of the same family (reported, not used)", ml2["lengthscale"],
              ml2["noise_to_signal"], ml2["beta"], ml2.get("rms_mean_error_mps"))]),
        "", "The pipeline's run of the same scenario beside the published runs "
        "(`tables/published_comparison.csv`; figures `published_vs_pipeline_<controller>`):", ""]
    rows = []
    for r in comparison.itertuples():
        for name in ("final_p_av1", "final_p_av2", "final_p_hv", "min_gap_hv", "control_cost"):
            value, published = getattr(r, name), getattr(r, f"published_{name}")
            rows.append((r.controller, name, value, published, rel_diff(value, published)))
    parts += [markdown_table(["controller", "metric", "pipeline", "published", "rel. diff"],
                             rows), ""]
    parts += [markdown_table(
        ["controller", "RMS HV velocity diff (m/s)", "RMS AV 2 position diff (m)",
         "max AV 2 position diff (m)", "first step an AV velocity parts"],
        [(r.controller, r.rms_v_hv_mps, r.rms_p_av2_m, r.max_abs_p_av2_m,
          f"{int(r.first_parting_step)} (t = {r.first_parting_t_s:g} s)"
          if r.first_parting_step >= 0 else "never") for r in comparison.itertuples()])]
    return "\n".join(parts)


FINAL_POSITIONS = ("final_p_av1", "final_p_av2", "final_p_hv")


def configured_rows(table: pd.DataFrame) -> pd.DataFrame:
    """The sensitivity table's configured run: the rows of its first case."""
    return table[table["case"] == table["case"].iloc[0]]


def position_change(table: pd.DataFrame) -> np.ndarray:
    """Per row: the largest relative change of a final position from the configured run (the
    table's first case) of the same controller."""
    configured = configured_rows(table).set_index("controller")
    base = configured.loc[table["controller"], list(FINAL_POSITIONS)].to_numpy()
    return np.max(np.abs(table[list(FINAL_POSITIONS)].to_numpy() - base) / np.abs(base), axis=1)


def paper_distance(table: pd.DataFrame, published: Mapping[str, Any]) -> list[str]:
    """One line per controller with the paper's numbers: how far the configured run's final
    positions are from them (largest relative difference)."""
    lines = []
    for r in configured_rows(table).itertuples():
        ref = published.get(r.controller, {})
        if all(m in ref for m in FINAL_POSITIONS):
            off = max(abs(getattr(r, m) - ref[m]) / abs(ref[m]) for m in FINAL_POSITIONS)
            lines.append(f"- {r.controller}: the configured run's final positions are at most "
                         f"{100 * off:.1f} % from the paper's.")
    return lines


def flatten(mapping: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    """Nested mapping -> {"a.b.c": value}."""
    flat = {}
    for key, value in mapping.items():
        if isinstance(value, Mapping):
            flat.update(flatten(value, f"{prefix}{key}."))
        else:
            flat[f"{prefix}{key}"] = value
    return flat


def parameter_differences(config: Mapping[str, Any]) -> list[tuple[str, ...]]:
    """Rows (stage.key, value per variant) for every parameter on which the variants differ."""
    from mixedplatoon.config import stage_params

    variants = list(config["run_variants"])
    per_variant = {v: {} for v in variants}
    for stage in config["defaults"]:
        for v in variants:
            per_variant[v].update(flatten(stage_params(config, v, stage), f"{stage}."))
    keys = sorted(set().union(*per_variant.values()))
    return [(f"`{key}`", *(json.dumps(per_variant[v].get(key)) for v in variants))
            for key in keys if len({json.dumps(per_variant[v].get(key)) for v in variants}) > 1]


def headline_metrics(vdir: Path) -> dict[str, float | None]:
    """The few numbers that tell the variants apart, read from one variant's artifacts."""
    metrics: dict[str, float | None] = {}
    tf = _read_json(vdir / "identify/tf.json")
    if tf:
        metrics["TF fit RMSE on the mean profiles (m/s)"] = tf["fit_rmse"]
    rmse = _read_csv(vdir / "tables/rmse.csv")
    if rmse is not None:
        for model in ("arx", "gp_arx", "sparse_gp_arx"):
            row = rmse[(rmse["model"] == model) & (rmse["dataset"] == "mean")]
            metrics[f"{model} mean RMSE (m/s)"] = float(row["rmse"].iloc[0]) if len(row) else None
    table = _read_csv(vdir / "tables/closed_loop.csv")
    if table is not None:
        for r in table.itertuples():
            for column in ("min_gap_hv", "final_p_hv", "control_cost", "median_step_s"):
                metrics[f"{r.scenario} {r.controller} {column}"] = float(getattr(r, column))
    return metrics


def differences_section(results: Path, config: Mapping[str, Any]) -> str:
    variants = list(config["run_variants"])
    parts = ["Parameters on which the variants differ (everything else is shared):", ""]
    rows = parameter_differences(config)
    parts += [markdown_table(["parameter", *variants], rows) if rows else "_none_", ""]
    metrics = {v: headline_metrics(results / v) for v in variants}
    names = list(dict.fromkeys(k for v in variants for k in metrics[v]))
    parts += ["What those differences do to the headline numbers (read from the artifacts):", "",
              markdown_table(["metric", *variants],
                             [(name, *(metrics[v].get(name) for v in variants)) for name in names])]
    return "\n".join(parts)


def speed_indices(results: Path, variants: Sequence[str]) -> list[tuple]:
    """(job, variant, kernel s, speed) of every timed job: the speed index each recorded in its
    manifest (``speed_index``) or, for a Monte Carlo batch, its ``run.json``; the batches of a
    variant are one row, their median."""
    rows, batches = [], {}
    for variant in variants:
        vdir = results / variant
        for path in sorted(vdir.rglob("manifest.json")):
            index = json.loads(path.read_text()).get("speed_index")
            if index:
                rows.append((path.parent.relative_to(vdir).as_posix(), variant,
                             index["kernel_s"], index["speed"]))
        for path in sorted(vdir.glob("safety/*/batches/*/batch*/run.json")):
            index = json.loads(path.read_text()).get("timing", {}).get("speed_index")
            if index:
                batches.setdefault(variant, []).append(index["kernel_s"])
    for variant, kernels in batches.items():
        kernel_s = float(np.median(kernels))
        rows.append((f"safety batches ({len(kernels)}, median)", variant, kernel_s,
                     speed_index.REFERENCE_KERNEL_S / kernel_s))
    return rows


def timing_section(results: Path, variants: Sequence[str] | None = None) -> str:
    """Every job's wall time, peak memory and CPU time (Snakemake benchmark files), their sums,
    and the machine-speed index of every timed job."""
    rows = []
    for path in sorted(results.rglob("benchmarks/**/*.tsv")):
        folder = next(p for p in path.parents if p.name == "benchmarks")
        scope = folder.parent.relative_to(results).as_posix() or "(shared)"
        if variants is not None and scope not in (".", *variants):
            continue  # another dataset's results (results/<dataset>/), or not a run variant
        frame = pd.read_csv(path, sep="\t")
        rows.append((path.stem, scope if scope != "." else "(shared)", float(frame["s"].iloc[0]),
                     float(frame["max_rss"].iloc[0]) if "max_rss" in frame else None,
                     float(frame["cpu_time"].iloc[0]) if "cpu_time" in frame else 0.0))
    if not rows:
        return "_No benchmark files found._"
    cost = (f"{len(rows)} jobs; {sum(r[2] for r in rows) / 3600:.3f} job-hours of wall time and "
            f"{sum(r[4] for r in rows) / 3600:.3f} core-hours of CPU time in all (what the same "
            "DAG asks of a cluster, one job per row).")
    speeds = speed_indices(results, variants or [])
    index = ("" if not speeds else
             "\n\nMachine-speed index of every timed job (`mixedplatoon.speed_index`: a fixed "
             "Python + numpy kernel timed inside the job; speed 1.0 = the kernel's "
             f"{speed_index.REFERENCE_KERNEL_S} s on the machine the README's numbers come from, "
             "0.25 = four times slower). Divide a job's absolute times by its kernel time to "
             "compare two machines.\n\n"
             + markdown_table(["timed job", "variant", "kernel (s)", "speed"], speeds))
    return cost + index + "\n\n" + markdown_table(
        ["stage", "variant", "wall time (s)", "peak memory (MB)", "CPU time (s)"], rows)


def checks_section(checks: Mapping[str, Any] | None) -> str:
    """The checks' verdict: one line of counts, then every missed and warned band with its
    value and every contract problem. The gate on it is ``python -m mixedplatoon.checks
    --strict``."""
    if checks is None:
        return "_Artifact checks have not run._"
    bands = checks["bands"]
    missed = [b for b in bands if not b["ok"] and b["severity"] == "fail"]
    warned = [b for b in bands if not b["ok"] and b["severity"] != "fail"]
    verdict = "**passed**" if checks["passed"] else "**FAILED**"
    lines = [f"Verdict: {verdict}. {len(bands)} bands checked: "
             f"{len(bands) - len(missed) - len(warned)} met, {len(missed)} missed, "
             f"{len(warned)} warnings; {len(checks['contract_problems'])} contract problems "
             "(bands and tolerances: `workflow/expected.yaml`; the gate: "
             "`python -m mixedplatoon.checks --strict`).", ""]
    for b in missed + warned:
        value = "n/a" if b["value"] is None else fmt(b["value"])
        lines.append(f"- {'MISSED' if b in missed else 'warning'} [{b['variant']}] {b['name']}: "
                     f"`{b['metric']}` = {value}, band {b['band']}")
    lines += [f"- contract: {p}" for p in checks["contract_problems"]]
    return "\n".join(lines)


def rendered(section, *args) -> str:
    """``section(*args)``, or a note naming the error where its artifacts cannot be read: one
    broken artifact never withholds the rest of the summary."""
    try:
        return section(*args)
    except Exception as err:  # any unreadable artifact; the checks name it too
        return (f"_This section could not be rendered from the artifacts: "
                f"{type(err).__name__}: {err}_")


def variant_sections(vdir: Path, config: Mapping[str, Any], paper: Mapping[str, Any]
                     ) -> list[tuple[str, Any, tuple]]:
    """(heading, section function, arguments) of one variant's part of the summary."""
    test_logs = list(config["dataset"]["test"])
    return [
        ("### Human-driver model: transfer function and ARX", identify_section,
         (vdir, paper, test_logs)),
        ("### GP correction: RMSE and prediction time", gp_section, (vdir, paper)),
        ("### Closed loop", closed_loop_section, (vdir, paper)),
        ("#### Sensitivity", sensitivity_section, (vdir, paper)),
        ("#### MPC solvers", solver_benchmark_section, (vdir,)),
        ("#### Controller scaling", scaling_section, (vdir,)),
        ("### The authors' published runs", published_section, (vdir,)),
        ("### Generalisation across drivers", generalisation_section, (vdir,)),
        ("### Monte Carlo safety", safety_section, (vdir, config)),
    ]


def summary_markdown(results: Path, config: Mapping[str, Any], expected: Mapping[str, Any],
                     checks: Mapping[str, Any] | None) -> str:
    """The whole summary: the checks' verdict first, then each variant's sections, the
    variants' differences and the pipeline's timing."""
    paper = expected["paper"]
    parts = [
        "# Summary: the pipeline's results beside the paper's",
        "",
        "Generated by `python -m mixedplatoon.report` (rule `write_summary`) from the artifacts "
        "under `results/`; do not edit. Relative difference = (pipeline - paper) / paper. "
        "The paper's timings are MATLAB on a laptop; ours are this machine's.",
        "",
        "## Artifact checks",
        "",
        checks_section(checks),
    ]
    for variant in config["run_variants"]:
        parts += ["", f"## Variant `{variant}`"]
        for heading, section, args in variant_sections(results / variant, config, paper):
            parts += ["", heading, "", rendered(section, *args)]
    parts += ["", "## Where the variants differ", "",
              rendered(differences_section, results, config)]
    parts += ["", "## Pipeline timing", "",
              "Wall time and peak resident memory of each job (Snakemake `benchmark:`).", "",
              rendered(timing_section, results, list(config["run_variants"])), ""]
    return "\n".join(parts)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m mixedplatoon.report",
                                     description=__doc__.splitlines()[0])
    parser.add_argument("--results", type=Path, default=Path("results"))
    parser.add_argument("--config-json", required=True, help="the effective configuration")
    parser.add_argument("--expected", type=Path, default=Path("workflow/expected.yaml"))
    parser.add_argument("--checks", type=Path, default=None)
    parser.add_argument("--out", type=Path, default=Path("results/summary.md"))
    args = parser.parse_args(argv)
    config = json.loads(args.config_json)
    expected = yaml.safe_load(args.expected.read_text())
    checks = json.loads(args.checks.read_text()) if args.checks and args.checks.is_file() else None
    write_text_atomic(args.out, summary_markdown(args.results, config, expected, checks))
    inputs = [args.expected] + ([args.checks] if args.checks else [])
    inputs += sorted(p for v in config["run_variants"]
                     for sub in ("identify", "gp", "tables", "safety", "generalisation")
                     for p in (args.results / v / sub).glob("*.[cj]s[vo]*")
                     if p.name != "manifest.json")
    write_manifest(args.out.parent / "report", "report", inputs, [args.out],
                   {"run_variants": config["run_variants"]})
    print(f"report: wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
