"""The summary's sections on the two collections that judge their own tables: the
generalisation across drivers (``generalisation/findings.json``) and the Monte Carlo safety
(``safety/findings.json``, :mod:`mixedplatoon.studies.safety_findings`). They only put the findings
into words."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import pandas as pd

from mixedplatoon.core.contract import CONTROLLERS
from mixedplatoon.core.layout import HUMAN_INFO, VariantLayout
from mixedplatoon.report.report_format import fmt, markdown_table, missing, read_json
from mixedplatoon.studies import safety_findings


def generalisation_section(run: VariantLayout) -> str:
    """Per data split: the mean RMSE over its test logs of each model, the GP models'
    improvement over the ARX, and a sentence for each split where GP+ARX is not better
    (``generalisation/findings.json``)."""
    for path in (run.generalisation_csv, run.generalisation_findings_json):
        if not path.is_file():
            return missing(path)
    found = read_json(run.generalisation_findings_json)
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


#: How the summary says :func:`mixedplatoon.studies.safety_findings.compare`'s verdicts.
COMPARISON_TEXT = {
    safety_findings.SAFER: "safer (the 95 % intervals do not overlap)",
    safety_findings.LESS_SAFE: "less safe (the 95 % intervals do not overlap)",
    safety_findings.OVERLAP: "not distinguishably safer (the 95 % intervals overlap)",
}
#: How the summary says a sweep break (:func:`mixedplatoon.studies.safety_findings.sweep_breaks`).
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
    finding :func:`mixedplatoon.studies.safety_findings.promise`), and the share of runs below Delta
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
    step keeps 1 - p_def (the finding
    :func:`mixedplatoon.studies.safety_findings.sweep_finding`)."""
    controller = sweep.get("controller", "gpmpc")
    rows = [cells[(sweep["scenario"], controller, sweep["human"], p)] for p in sweep["p_defs"]]
    breaks = [BREAK_TEXT[b["kind"]].format(**b) for b in sweep["breaks"]]
    kept, between = sweep["kept"], sweep["above_within_interval"]
    missed = sweep["significantly_above"]
    return [
        f"The p_def sweep ({CONTROLLER_NAMES.get(controller, controller)}, same scenario and "
        "human): "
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


#: The controllers in words.
CONTROLLER_NAMES = {"nominal": "nominal MPC", "gpmpc": "GP-MPC",
                    "gpmpc_conformal": "conformal GP-MPC"}


def _ratio(ratio: Mapping[str, Any] | None) -> str:
    if ratio is None:
        return ""
    return (f", cost {ratio['ratio']:.3f}x the GP-MPC's "
            f"[{ratio['ci_low']:.3f}, {ratio['ci_high']:.3f}]")


def safety_promise_line(cell: Mapping[str, Any]) -> str:
    """One cell of ``findings["cells"]``
    (:func:`~mixedplatoon.studies.safety_findings.promise_cells`) in one line: who keeps the
    promise, at what cost against the GP-MPC, and how much of each controller's violation came from
    runs whose HV constraint needed slack."""
    kept = [CONTROLLER_NAMES.get(c, c) for c in cell["kept_by"]]
    parts = []
    for name, c in cell["controllers"].items():
        share = ("no run below Delta" if c["infeasible_share"] is None else
                 f"{100 * c['infeasible_share']:.0f} % of its runs below Delta infeasible")
        feasible = ("" if c["feasible_max_step_violation_rate"] is None else
                    f", feasible runs' worst step {_pct(c['feasible_max_step_violation_rate'])}")
        parts.append(f"{CONTROLLER_NAMES.get(name, name)} worst step "
                     f"{_pct(c['max_step_violation_rate'])} [{_pct(c['max_step_ci_low'])}, "
                     f"{_pct(c['max_step_ci_high'])}]{_ratio(c['cost_ratio_to_gpmpc'])}; "
                     f"{share} (infeasible runs {_pct(c['p_infeasible'])}, HV overran "
                     f"{_pct(c['p_overran'])}{feasible})")
    return (f"- `{cell['scenario']}`, `{cell['human']}`, p_def {cell['p_def']}: the promise "
            f"(worst step at most {_pct(cell['promised_rate'])}, judged by the interval) is "
            f"kept by {', '.join(kept) if kept else 'no controller'}. " + "; ".join(parts) + ".")


def safety_other_line(cells: Mapping[tuple, Any], finding: Mapping[str, Any]) -> str:
    """One (scenario, human) beside the headline's, in one line."""
    s, h, p = finding["scenario"], finding["human"], finding["p_def"]
    n, g = cells[(s, "nominal", h, p)], cells[(s, "gpmpc", h, p)]
    return (f"- `{s}`, `{h}` ({int(g.runs)} runs): below Delta {_below_delta(g)} (GP-MPC) vs "
            f"{_below_delta(n)} (nominal): the GP-MPC is "
            f"{COMPARISON_TEXT[finding['comparison']]}; {_promise(g, finding['promise'])}; "
            f"cost {100 * finding['cost_change']:+.1f} %; mean smallest HV gap "
            f"{fmt(g.mean_min_gap_hv)} vs {fmt(n.mean_min_gap_hv)} m.")


def safety_section(run: VariantLayout, config: Mapping[str, Any]) -> str:
    """The Monte Carlo: every cell of ``tables/safety.csv``, then its findings in words
    (``safety/findings.json``: is the GP-MPC safer, does it keep its promise, what does it
    cost, is the p_def sweep monotone), and the loop's throughput."""
    path = run.safety_csv
    if "monte_carlo" not in config or not path.is_file():
        return missing(path)
    from mixedplatoon.core.config import stage_params

    table = pd.read_csv(path, dtype={"p_def": str})
    mc, control = config["monte_carlo"], stage_params(config, run.root.name, "control")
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
    findings = read_json(run.safety.findings_json)
    if findings is None:
        parts += [missing(run.safety.findings_json), ""]
    else:
        if findings["headline"] is not None:
            parts += safety_headline_lines(cells, findings["headline"])
        if findings["sweep"] is not None:
            parts += safety_sweep_lines(cells, findings["sweep"])
        parts += [safety_other_line(cells, f) for f in findings["others"]]
        if findings.get("conformal_sweep") is not None:
            parts += ["", *safety_sweep_lines(cells, findings["conformal_sweep"])]
        if findings.get("cells"):
            parts += ["", "**Who keeps the promise, at what cost, and where no controller can** "
                      "(per cell; cost: the ratio of mean control costs to the GP-MPC's over the "
                      "same seeds, 95 % delta-method interval; infeasible: the HV gap "
                      "constraint needed slack at some step):", "",
                      *(safety_promise_line(c) for c in findings["cells"])]
    parts += ["", *safety_throughput_lines(run, list(dict.fromkeys(table["human"])))]
    return "\n".join(parts)


def safety_throughput_lines(run: VariantLayout, humans: Sequence[str]) -> list[str]:
    """The Monte Carlo loop's runs per second per core (from the batch jobs' own timing), the
    stage's job time, and the std tables' interpolation error."""
    speed = read_json(run.safety.throughput_json)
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
    jobs = sorted(run.batch_benchmarks_dir.glob("*.tsv"))
    others = [run.benchmark(name) for name in
              [f"prepare_safety_human_{h}" for h in humans] + ["tabulate_safety"]]
    if jobs:
        batch_s = sum(float(pd.read_csv(p, sep="\t")["s"].iloc[0]) for p in jobs)
        rest = sum(float(pd.read_csv(p, sep="\t")["s"].iloc[0]) for p in others if p.is_file())
        lines.append(f"Stage time: {len(jobs)} batch jobs, {batch_s:.0f} s of job wall time "
                     f"(`benchmarks/safety/`), plus {rest:.0f} s for the humans' data and the "
                     "collection.")
    for human in humans:
        info = read_json(run.safety.human_file(human, HUMAN_INFO))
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
