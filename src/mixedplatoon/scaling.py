"""Scaling stage: the GP-MPC's step time against platoon size and horizon, both formulations.

Command line (Snakemake rule ``analyse_controller_scaling``)::

    python -m mixedplatoon.scaling --arx results/<v>/identify/arx.json \\
        --gp-exact results/<v>/gp/exact.npz --gp-sparse results/<v>/gp/sparse.npz \\
        --params '<control json with its scaling block>' \\
        --out results/<v>/tables/scaling.csv --fig-dir results/<v>/figures \\
        --manifest-dir results/<v>/scaling

For every cell (``n_av`` AVs, horizon ``N``; config ``control.scaling``) a scenario with that
many AVs (``scaling.scenario``: an emergency braking with the gaps of the config) is run in
closed loop with the GP-MPC (the variant's sparse GP) and the simulated human (ARX + the exact
GP), and every step's problem is recorded (:func:`mixedplatoon.bench_mpc.record_problems`).
Each case of ``scaling.cases`` (a formulation and its solver) then solves the same recorded
problems, warm-started from its own previous plan, and its per-step time
(``time.perf_counter`` around :meth:`~mixedplatoon.mpc.MpcController.solve`) gives the row;
``max_accel_diff`` is the largest difference of its first (applied) accelerations from the
reference case's (the first case) on the same problems (those both solved: a step that fell
back is counted in ``failed_steps``, not compared), ``max_plan_diff`` the same over the
whole planned sequence (whose last inputs the cost pins down least, so solver tolerances show
there first), ``compared_steps`` the number of problems compared, ``median_iterations`` the
solver's iterations per step where it reports them (CasADi's PIQP plugin does not: NaN).
Where the reference case is too slow to time, it still solves ``reference_sample_steps``
evenly spaced problems of the cell (untimed; :func:`sample_reference`), so the comparison
covers every cell it can. Cells are run in order of size; a case (or a
cell's recording) whose projected time, extrapolated from the case's smaller cells by a log-log
fit, exceeds ``max_case_s`` or what is left of ``budget_s`` is skipped, with the reason in the
row's ``skipped_reason``. The growth exponents (:func:`growth_exponents`) are log-log least
squares slopes of the median step in ``N`` (at the largest ``n_av`` where a case ran three
horizons or more) and in ``n_av`` (at the largest ``N`` where it ran three sizes or more).
This is a benchmark, not a test: it reports numbers, it asserts nothing.
"""

from __future__ import annotations

import argparse
import gc
import json
import math
import sys
import time
from collections.abc import Mapping
from pathlib import Path

import numpy as np
import pandas as pd

from mixedplatoon.arx import ArxModel
from mixedplatoon.bench_mpc import Recorded, record_problems
from mixedplatoon.contract import SCALING_COLUMNS
from mixedplatoon.gp_predict import GPPredictor
from mixedplatoon.mpc import MpcController, MpcSettings, checked_gp_function
from mixedplatoon.platoon import Scenario
from mixedplatoon.provenance import atomic_outputs, write_manifest
from mixedplatoon.simulation import LoopSettings

#: Keys of ``control.scaling``.
SCALING_KEYS = ("n_av", "horizons", "scenario", "record_with", "cases", "jit_plan_function",
                "max_case_s", "budget_s", "reference_sample_steps")
#: The projection's growth exponent in n_av * N is capped here (a dense QP's cost is cubic; a
#: noisy pair of nearby cells must not project a cell out of the budget).
MAX_PROJECTION_EXPONENT = 3.0
#: Growth exponents need at least this many cells on a line.
MIN_FIT_POINTS = 3


def case_name(case: Mapping[str, str]) -> str:
    return f"{case['formulation']}/{case['solver']}"


def case_params(params: Mapping[str, object], scaling: Mapping[str, object], horizon: int,
                case: Mapping[str, str]) -> dict:
    """The control parameters of one case at horizon ``horizon``: its formulation, and its
    solver as the solver of that formulation."""
    solver_key = "solver" if case["formulation"] == "condensed" else "sparse_solver"
    return {**params, "horizon": int(horizon), "formulation": case["formulation"],
            solver_key: case["solver"], "jit_plan_function": bool(scaling["jit_plan_function"])}


def cell_scenario(entry: Mapping[str, object], n_av: int) -> Scenario:
    """The scaling scenario with ``n_av`` AVs (``entry``: a scenario entry without ``n_av``)."""
    return Scenario.from_config(f"scaling_{n_av}_av", {**entry, "n_av": int(n_av)})


def time_case(params: Mapping[str, object], arx: ArxModel, n_av: int, gp_function,
              problems: list[Recorded]) -> dict:
    """One case on the recorded problems: build time, per-step times, plans, failures."""
    settings = MpcSettings.from_params(params)
    controller = MpcController(settings, arx, n_av, gp_function)
    times, plans, failed, iterations, previous = [], [], [], [], None
    gc_was_enabled = gc.isenabled()
    gc.collect()
    gc.disable()
    try:
        for rec in problems:
            started = time.perf_counter()
            plan = controller.solve(rec.meas, rec.gp, previous)
            times.append(time.perf_counter() - started)
            plans.append(plan.a_av_mps2)
            failed.append(plan.failed)
            iterations.append(controller.solver.stats().get("iter_count", -1))
            previous = plan
    finally:
        if gc_was_enabled:
            gc.enable()
    reported = [n for n in iterations if n is not None and n >= 0]
    return {"build_s": controller.build_s, "times": np.asarray(times), "plans": plans,
            "median_iterations": float(np.median(reported)) if reported else math.nan,
            "failed": np.asarray(failed, dtype=bool), "failed_steps": int(np.sum(failed)),
            "solver": controller.settings.solver,
            "formulation": controller.settings.formulation}


class Projection:
    """Projected cost of a case at a cell from the cells it ran: per-step and build time as
    log-log least squares in the number of accelerations ``n_av * N`` (the last four cells, the
    slope capped at :data:`MAX_PROJECTION_EXPONENT`; with one cell, that exponent)."""

    def __init__(self):
        self.points: dict[str, list[tuple[float, float, float]]] = {}

    def add(self, key: str, n_acc: int, step_s: float, build_s: float) -> None:
        self.points.setdefault(key, []).append((float(n_acc), step_s, build_s))

    def __call__(self, key: str, n_acc: int, steps: int) -> tuple[float, str]:
        points = self.points.get(key, [])[-4:]
        if not points:
            return 0.0, ""
        x = np.log([p[0] for p in points])
        estimates = []
        for column in (1, 2):
            y = np.log([max(p[column], 1e-9) for p in points])
            if len(points) >= 2 and np.ptp(x) > 0:
                slope, intercept = np.polyfit(x, y, 1)
                slope = min(max(slope, 0.0), MAX_PROJECTION_EXPONENT)
                intercept = float(np.mean(y - slope * x))
            else:
                slope, intercept = 3.0, y[-1] - 3.0 * x[-1]
            estimates.append(float(np.exp(intercept + slope * math.log(n_acc))))
        step_s, build_s = estimates
        total = build_s + steps * step_s
        return total, (f"projected {total:.0f} s (build {build_s:.1f} s + {steps} steps x "
                       f"{step_s * 1e3:.1f} ms)")


def scaling_table(params: Mapping[str, object], arx: ArxModel, exact_gp, sparse_gp,
                  log=print) -> pd.DataFrame:
    """Every cell and case of ``params["scaling"]``: one row each, skipped ones with a reason."""
    scaling = params["scaling"]
    missing = [k for k in SCALING_KEYS if k not in scaling]
    if missing:
        raise ValueError(f"control parameter 'scaling': missing keys {missing}")
    cases = list(scaling["cases"])
    if not cases:
        raise ValueError("control parameter 'scaling.cases': expected at least one case")
    reference = case_name(cases[0])
    arx = LoopSettings.from_params(params).loop_arx(arx)
    cells = sorted(((int(m), int(n)) for m in scaling["n_av"] for n in scaling["horizons"]),
                   key=lambda c: (c[0] * c[1], c[0]))
    projection, rows, started = Projection(), [], time.perf_counter()
    # The recording costs what its case costs (when it is one of the cases timed).
    record_key = case_name(scaling["record_with"])
    if record_key not in {case_name(c) for c in cases}:
        record_key = "record:" + record_key

    def skip_reason(key: str, n_acc: int, steps: int) -> str:
        projected, text = projection(key, n_acc, steps)
        left = float(scaling["budget_s"]) - (time.perf_counter() - started)
        if projected > float(scaling["max_case_s"]):
            return f"{text} > max_case_s {float(scaling['max_case_s']):g} s"
        if projected > left:
            return f"{text} > the {max(left, 0.0):.0f} s left of budget_s"
        return ""

    for n_av, horizon in cells:
        scenario = cell_scenario(scaling["scenario"], n_av)
        steps = round(scenario.duration_s / float(params["dt_s"]))
        n_acc = n_av * horizon
        base = {"n_av": n_av, "horizon": horizon, "reference": reference}
        record_params = case_params(params, scaling, horizon, scaling["record_with"])
        gp_function = checked_gp_function(sparse_gp, MpcSettings.from_params(record_params))
        reason = skip_reason(record_key, n_acc, steps + 1)
        problems = []
        if not reason:
            t0 = time.perf_counter()
            problems = record_problems(record_params, arx, exact_gp, gp_function, True, scenario)
            if record_key.startswith("record:"):
                elapsed = time.perf_counter() - t0
                projection.add(record_key, n_acc, elapsed / max(len(problems), 1), 0.0)
        else:
            reason = f"recording skipped: {reason}"
        reference_plans: dict[int, tuple[np.ndarray, bool]] = {}   # problem -> (plan, failed)
        for case in cases:
            key = case_name(case)
            row = {**base, "solver": case["solver"], "formulation": case["formulation"]}

            def run(subset, case=case):
                return time_case(case_params(params, scaling, horizon, case), arx, n_av,
                                 gp_function, subset)

            why = reason or skip_reason(key, n_acc, len(problems))
            if why:
                rows.append({**row, "status": "skipped", "skipped_reason": why, "steps": 0})
                log(f"scaling: n_av {n_av:3d} N {horizon:3d} {key:16s} skipped: {why}")
                if key == reference and problems:
                    reference_plans = sample_reference(projection, key, n_acc, problems,
                                                       scaling, run, log)
                continue
            try:
                result = run(problems)
            except RuntimeError as err:        # a solver that refuses the problem
                lines = [ln.strip() for ln in str(err).splitlines() if ln.strip()]
                why = f"error: {(lines[-1] if lines else type(err).__name__)[:160]}"
                rows.append({**row, "status": "skipped", "skipped_reason": why, "steps": 0})
                log(f"scaling: n_av {n_av:3d} N {horizon:3d} {key:16s} {why}")
                continue
            t = result["times"]
            projection.add(key, n_acc, float(np.median(t)), result["build_s"])
            if key == reference:
                reference_plans = dict(enumerate(zip(result["plans"], result["failed"])))
            # on the problems both solved (no fallback)
            both = [(result["plans"][i], plan) for i, (plan, failed) in reference_plans.items()
                    if not (failed or result["failed"][i])]
            diff = max((float(np.max(np.abs(a[:, 0] - b[:, 0]))) for a, b in both),
                       default=math.nan)
            plan_diff = max((float(np.max(np.abs(a - b))) for a, b in both), default=math.nan)
            rows.append({**row, "median_step_s": float(np.median(t)), "max_step_s": float(t.max()),
                         "build_s": result["build_s"], "steps": len(t),
                         "failed_steps": result["failed_steps"],
                         "median_iterations": result["median_iterations"], "max_accel_diff": diff,
                         "max_plan_diff": plan_diff, "compared_steps": len(both),
                         "reference": reference if reference_plans else "none",
                         "status": "ran", "skipped_reason": ""})
            log(f"scaling: n_av {n_av:3d} N {horizon:3d} {key:16s} median "
                f"{np.median(t) * 1e3:9.3f} ms  max {t.max() * 1e3:9.2f} ms  build "
                f"{result['build_s']:6.2f} s  failed {result['failed_steps']}  diff {diff:.1e} "
                f"on {len(both)}")
    log(f"scaling: {time.perf_counter() - started:.1f} s in all")
    return pd.DataFrame(rows).reindex(columns=list(SCALING_COLUMNS))


def sample_reference(projection: Projection, key: str, n_acc: int, problems: list[Recorded],
                     scaling: Mapping[str, object], run, log=print
                     ) -> dict[int, tuple[np.ndarray, bool]]:
    """The reference case's plans on ``scaling["reference_sample_steps"]`` evenly spaced
    recorded problems of a cell where it is too slow to time on all of them, so the other
    cases' plans are still compared (``compared_steps`` says on how many); nothing when even
    those would take more than ``max_case_s`` (projected). ``run(subset)`` solves a list of
    problems (:func:`time_case`)."""
    count = min(int(scaling["reference_sample_steps"]), len(problems))
    projected, text = projection(key, n_acc, count)
    if count < 1 or projected > float(scaling["max_case_s"]):
        log(f"scaling: {key} compares no plan here ({text} for {count} problems)")
        return {}
    index = sorted({int(i) for i in np.linspace(0, len(problems) - 1, count).round()})
    result = run([problems[i] for i in index])
    return {i: (plan, failed) for i, plan, failed in zip(index, result["plans"],
                                                          result["failed"])}


def _slope(x, y) -> float:
    return float(np.polyfit(np.log(np.asarray(x, float)), np.log(np.asarray(y, float)), 1)[0])


def growth_exponents(table: pd.DataFrame) -> pd.DataFrame:
    """Per case that ran: the log-log slope of the median step in ``N`` (at the largest
    ``n_av`` with at least :data:`MIN_FIT_POINTS` horizons run) and in ``n_av`` (at the largest
    ``N`` with that many sizes run); NaN where no line has enough cells."""
    ran = table[table["status"] == "ran"]
    rows = []
    for (formulation, solver), group in ran.groupby(["formulation", "solver"], sort=False):
        row = {"formulation": formulation, "solver": solver}
        for var, fixed, name in (("horizon", "n_av", "N"), ("n_av", "horizon", "n_av")):
            lines = [(value, line) for value, line in group.groupby(fixed)
                     if line[var].nunique() >= MIN_FIT_POINTS]
            if lines:
                value, line = max(lines, key=lambda item: item[0])
                row[f"exponent_{name}"] = _slope(line[var], line["median_step_s"])
                row[f"{name}_fit_at"] = f"{fixed} = {int(value)}"
                row[f"{name}_range"] = f"{int(line[var].min())}..{int(line[var].max())}"
            else:
                row[f"exponent_{name}"] = math.nan
                row[f"{name}_fit_at"] = row[f"{name}_range"] = ""
        rows.append(row)
    return pd.DataFrame(rows)


def plot_scaling(table: pd.DataFrame, stem: Path) -> list[Path]:
    """Figure ``scaling_step_time``: median step against N (one line per case and n_av) and
    against n_av (one line per case at the largest horizon)."""
    from mixedplatoon.plotting import save_figure, subplots

    ran = table[table["status"] == "ran"]
    fig, axes = subplots(1, 2, figsize=(12.0, 4.4))
    markers = {"condensed": "o", "sparse": "s"}
    for (formulation, solver), group in ran.groupby(["formulation", "solver"], sort=False):
        style = {"marker": markers.get(formulation, "x"),
                 "linestyle": "-" if formulation == "sparse" else "--"}
        for ax, x, per, label in ((axes[0, 0], "horizon", "n_av", "{} AV"),
                                  (axes[0, 1], "n_av", "horizon", "N = {}")):
            for value, line in group.groupby(per):
                line = line.sort_values(x)
                ax.plot(line[x], line["median_step_s"] * 1e3, **style,
                        label=f"{formulation}/{solver}, {label.format(value)}")
    for ax, xlabel in zip(axes[0], ("horizon N (steps)", "AVs in the platoon")):
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel(xlabel)
        ax.set_ylabel("median step (ms)")
        ax.axhline(250.0, color="k", linewidth=0.8, linestyle=":")
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=6, ncol=2)
    axes[0, 0].set_title("GP-MPC step time against the horizon")
    axes[0, 1].set_title("against the platoon size (dotted: the 0.25-s loop)")
    return save_figure(fig, stem)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m mixedplatoon.scaling",
                                     description=__doc__.splitlines()[0])
    parser.add_argument("--arx", type=Path, required=True)
    parser.add_argument("--gp-exact", type=Path, required=True, help="exact GP of the plant")
    parser.add_argument("--gp-sparse", type=Path, required=True, help="sparse GP of the GP-MPC")
    parser.add_argument("--params", required=True, help="control parameters (with 'scaling')")
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--fig-dir", type=Path, required=True)
    parser.add_argument("--manifest-dir", type=Path, help="writes this job's manifest.json")
    args = parser.parse_args(argv)
    try:
        params = json.loads(args.params)
        table = scaling_table(params, ArxModel.read(args.arx),
                              GPPredictor.from_npz(args.gp_exact),
                              GPPredictor.from_npz(args.gp_sparse))
    except (ValueError, KeyError) as err:
        print(f"scaling: {err!r}", file=sys.stderr)
        return 2
    with atomic_outputs(args.out) as (tmp,):
        table.to_csv(tmp, index=False, float_format="%.6g")
    figures = plot_scaling(table, args.fig_dir / "scaling_step_time")
    with pd.option_context("display.width", 200, "display.max_columns", 20):
        print(growth_exponents(table).to_string(index=False))
    if args.manifest_dir is not None:
        write_manifest(args.manifest_dir, "scaling", [args.arx, args.gp_exact, args.gp_sparse],
                       [args.out, *figures], {"control": params})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
