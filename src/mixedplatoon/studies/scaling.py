"""Scaling stage: the GP-MPC's step time against platoon size and horizon, both formulations.

Command line (Snakemake rule ``analyse_controller_scaling``)::

    python -m mixedplatoon.studies.scaling --arx results/<v>/identify/arx.json \\
        --gp-exact results/<v>/gp/exact.npz --gp-sparse results/<v>/gp/sparse.npz \\
        --params '<control json with its scaling block>' \\
        --out results/<v>/tables/scaling.csv --fig-dir results/<v>/figures \\
        --manifest-dir results/<v>/scaling

For every cell (``n_av`` AVs, horizon ``N``; config ``control.scaling``) a scenario with that
many AVs (``scaling.scenario``: an emergency braking with the gaps of the config) is run in
closed loop with the GP-MPC (the variant's sparse GP) and the simulated human (ARX + the exact
GP), and every step's problem is recorded (:func:`mixedplatoon.studies.bench_mpc.record_problems`).
Each case of ``scaling.cases`` (a formulation and its solver) then solves the same recorded
problems, warm-started from its own previous plan, and its per-step time
(``time.perf_counter`` around :meth:`~mixedplatoon.control.mpc.MpcController.solve`) gives the row;
``max_accel_diff`` is the largest difference of its first (applied) accelerations from the
reference case's (the first case) on the same problems (those both solved: a step that fell
back is counted in ``failed_steps``, not compared), ``max_plan_diff`` the same over the
whole planned sequence (whose last inputs the cost pins down least, so solver tolerances show
there first), ``compared_steps`` the number of problems compared, ``median_iterations`` the
solver's iterations per step where it reports them (CasADi's PIQP plugin does not: NaN).

Every configured cell and case runs, on every machine: what a row contains never depends on
the clock. A case beyond its range (the dense condensed QP, whose DAQP solve reaches its
iteration limit with 50 AVs) has a ``max_accelerations`` in the config, and no row in a larger
cell: there the sparse cases have no reference (``reference`` is ``none``). A case too slow to
time on all of a large cell's problems says so in the config too: above its
``sample_above_accelerations`` (``n_av * N``) it times ``sample_steps`` evenly spaced
recorded problems (``sampled`` is then true, ``steps`` says how many), and the other cases are
compared with it on those. ``median_step_kernels`` is the
median step divided by the job's machine-speed kernel (:mod:`mixedplatoon.core.speed_index`,
measured once per job and recorded in its manifest): a figure two machines can compare, on
which the step-time bands are set. The growth exponents (:func:`growth_exponents`) are log-log
least squares slopes of the median step in ``N`` (at the largest ``n_av`` where a case ran
three horizons or more) and in ``n_av`` (at the largest ``N`` where it ran three sizes or
more).
This is a benchmark, not a test: it reports numbers, it asserts nothing.
"""

from __future__ import annotations

import argparse
import gc
import json
import math
import time
from collections.abc import Mapping
from pathlib import Path

import numpy as np
import pandas as pd

from mixedplatoon.control.mpc import MpcController, MpcSettings, checked_gp_function
from mixedplatoon.core.cli import add_shared, run_guarded, stage_parser
from mixedplatoon.core.contract import SCALING_COLUMNS, RowStatus, scaling_case_covers
from mixedplatoon.core.provenance import atomic_outputs, write_manifest
from mixedplatoon.core.speed_index import measure
from mixedplatoon.models.arx import ArxModel
from mixedplatoon.models.gp_predict import GPPredictor
from mixedplatoon.sim.platoon import Scenario
from mixedplatoon.sim.simulation import LoopSettings
from mixedplatoon.studies.bench_mpc import Recorded, record_problems

#: Keys of ``control.scaling``.
SCALING_KEYS = ("n_av", "horizons", "scenario", "record_with", "cases", "jit_plan_function",
                "sample_steps")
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


def sample_index(count: int, steps: int) -> list[int]:
    """``steps`` indices of ``count`` recorded problems, each the middle of one of ``steps``
    equal parts of the run (all when fewer): one sample is the run's middle problem."""
    if steps >= count:
        return list(range(count))
    return [int((i + 0.5) * count / steps) for i in range(steps)]


def timed_problems(case: Mapping[str, object], n_acc: int, count: int,
                   sample_steps: int) -> list[int]:
    """The recorded problems a case times in a cell of ``n_acc`` accelerations: every one, or
    evenly spaced ones (the case's ``sample_steps``, else the stage's ``sample_steps``) where
    the cell is larger than the case's ``sample_above_accelerations`` (a dense QP too slow to
    time on all). Fixed by the config, so every machine times the same problems."""
    limit = case.get("sample_above_accelerations")
    if limit is not None and n_acc > int(limit):
        return sample_index(count, int(case.get("sample_steps", sample_steps)))
    return list(range(count))


def case_row(result: dict, index: list[int], reference: dict[int, tuple[np.ndarray, bool]],
             kernel_s: float) -> dict:
    """One case's row in one cell: its timing on the problems ``index``, and its plans against
    the reference case's on the problems both solved (no fallback)."""
    t = result["times"]
    plans = dict(zip(index, zip(result["plans"], result["failed"])))
    both = [(plans[i][0], plan) for i, (plan, failed) in reference.items()
            if i in plans and not (failed or plans[i][1])]
    return {"median_step_s": float(np.median(t)), "max_step_s": float(t.max()),
            "median_step_kernels": float(np.median(t)) / kernel_s,
            "build_s": result["build_s"], "steps": len(t),
            "sampled": len(index) < result["recorded"],
            "failed_steps": result["failed_steps"],
            "median_iterations": result["median_iterations"],
            "max_accel_diff": max((float(np.max(np.abs(a[:, 0] - b[:, 0]))) for a, b in both),
                                  default=math.nan),
            "max_plan_diff": max((float(np.max(np.abs(a - b))) for a, b in both),
                                 default=math.nan),
            "compared_steps": len(both)}


def scaling_table(params: Mapping[str, object], arx: ArxModel, exact_gp, sparse_gp,
                  kernel_s: float, log=print) -> pd.DataFrame:
    """Every cell of ``params["scaling"]`` and every case configured there
    (:func:`~mixedplatoon.core.contract.scaling_case_covers`): one timed row each.

    Parameters
    ----------
    params : Mapping
        The control parameters with their ``scaling`` block (:data:`SCALING_KEYS`).
    arx, exact_gp, sparse_gp
        The variant's ARX, the plant's exact GP and the GP-MPC's sparse GP.
    kernel_s : float
        The job's machine-speed kernel time (:func:`mixedplatoon.core.speed_index.measure`); the
        rows' ``median_step_kernels`` is the median step in that unit.
    """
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
    rows, started = [], time.perf_counter()
    # The imports' and the GPs' objects live to the end: frozen, so the full collection before
    # each timed case (time_case) scans only what the cells made (it took 36-60 ms a case);
    # unfrozen at the end.
    gc.collect()
    gc.freeze()
    try:
        for n_av, horizon in cells:
            n_acc = n_av * horizon
            record_params = case_params(params, scaling, horizon, scaling["record_with"])
            gp_function = checked_gp_function(sparse_gp, MpcSettings.from_params(record_params))
            problems = record_problems(record_params, arx, exact_gp, gp_function, True,
                                       cell_scenario(scaling["scenario"], n_av))
            reference_plans: dict[int, tuple[np.ndarray, bool]] = {}   # problem -> (plan, failed)
            for case in (c for c in cases if scaling_case_covers(c, n_av, horizon)):
                key = case_name(case)
                row = {"n_av": n_av, "horizon": horizon, "solver": case["solver"],
                       "formulation": case["formulation"]}
                index = timed_problems(case, n_acc, len(problems), int(scaling["sample_steps"]))
                try:
                    result = time_case(case_params(params, scaling, horizon, case), arx, n_av,
                                       gp_function, [problems[i] for i in index])
                except RuntimeError as err:        # a solver that refuses the problem
                    lines = [ln.strip() for ln in str(err).splitlines() if ln.strip()]
                    why = (lines[-1] if lines else type(err).__name__)[:160]
                    rows.append({**row, "steps": 0, "status": RowStatus.ERROR, "error": why,
                                 "reference": "none"})
                    log(f"scaling: n_av {n_av:3d} N {horizon:3d} {key:16s} error: {why}")
                    continue
                result["recorded"] = len(problems)
                if key == reference:
                    reference_plans = {i: (plan, failed) for i, plan, failed
                                       in zip(index, result["plans"], result["failed"])}
                timed = case_row(result, index, reference_plans, kernel_s)
                # "none" where no problem could be compared (the reference solved none of this
                # cell's problems, e.g. DAQP at its iteration limit): no agreement to band
                rows.append({**row, **timed,
                             "reference": reference if timed["compared_steps"] else "none",
                             "status": RowStatus.RAN, "error": ""})
                last = rows[-1]
                log(f"scaling: n_av {n_av:3d} N {horizon:3d} {key:16s} median "
                    f"{last['median_step_s'] * 1e3:9.3f} ms  max {last['max_step_s'] * 1e3:9.2f} ms"
                    f"  build {last['build_s']:6.2f} s  {last['steps']:3d} steps  failed "
                    f"{last['failed_steps']}  diff {last['max_accel_diff']:.1e} on "
                    f"{last['compared_steps']}")
    finally:
        gc.unfreeze()
    log(f"scaling: {time.perf_counter() - started:.1f} s in all")
    return pd.DataFrame(rows).reindex(columns=list(SCALING_COLUMNS))


def _slope(x, y) -> float:
    return float(np.polyfit(np.log(np.asarray(x, float)), np.log(np.asarray(y, float)), 1)[0])


def growth_exponents(table: pd.DataFrame) -> pd.DataFrame:
    """Per case that ran: the log-log slope of the median step in ``N`` (at the largest
    ``n_av`` with at least :data:`MIN_FIT_POINTS` horizons run) and in ``n_av`` (at the largest
    ``N`` with that many sizes run); NaN where no line has enough cells."""
    ran = table[table["status"] == RowStatus.RAN]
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


def formulation_agreement(table: pd.DataFrame) -> dict[str, object] | None:
    """How far the sparse formulation's plans are from the condensed reference's on the same
    recorded problems, and how many rows ended in a solver error.

    Parameters
    ----------
    table : DataFrame
        ``tables/scaling.csv`` as written (:func:`scaling_table`).

    Returns
    -------
    dict or None
        ``worst``: the compared row with the largest first-acceleration difference
        (``solver``, ``n_av``, ``horizon``, ``max_accel_diff``); ``max_plan_diff`` over every
        compared row; ``per_solver``: each solver's largest first-acceleration difference (in
        table order); ``compared_steps``: the problems compared in all; ``error_rows`` and
        ``rows`` of the whole table. None when no sparse row that ran has a reference.
    """
    compared = table[(table["status"] == RowStatus.RAN) & (table["reference"] != "none")
                     & (table["formulation"] == "sparse")]
    if not len(compared):
        return None
    worst = compared.loc[compared["max_accel_diff"].idxmax()]
    return {
        "worst": {"solver": str(worst["solver"]), "n_av": int(worst["n_av"]),
                  "horizon": int(worst["horizon"]),
                  "max_accel_diff": float(worst["max_accel_diff"])},
        "max_plan_diff": float(compared["max_plan_diff"].max()),
        "per_solver": {str(solver): float(group["max_accel_diff"].max())
                       for solver, group in compared.groupby("solver", sort=False)},
        "compared_steps": int(compared["compared_steps"].sum()),
        "error_rows": int(table["status"].eq(RowStatus.ERROR).sum()),
        "rows": len(table),
    }


def plot_scaling(table: pd.DataFrame, stem: Path) -> list[Path]:
    """Figure ``scaling_step_time``: small multiples, one panel per case (formulation/solver),
    the median step against the horizon N, one colour per platoon size; the dotted line is the
    0.25-s loop, open markers the sampled rows."""
    from matplotlib.ticker import NullLocator

    from mixedplatoon.core.plotting import save_figure, subplots

    ran = table[table["status"] == RowStatus.RAN]
    cases = list(dict.fromkeys(zip(ran["formulation"], ran["solver"])))
    sizes = sorted(ran["n_av"].unique())
    colours = dict(zip(sizes, plt_colours(len(sizes))))
    fig, axes = subplots(1, max(len(cases), 1), figsize=(3.2 * max(len(cases), 1), 3.6),
                         sharey=True)
    for ax, (formulation, solver) in zip(axes[0], cases):
        group = ran[(ran["formulation"] == formulation) & (ran["solver"] == solver)]
        for n_av, line in group.groupby("n_av"):
            line = line.sort_values("horizon")
            ax.plot(line["horizon"], line["median_step_s"] * 1e3, "-", color=colours[n_av],
                    label=f"{n_av} AV")
            sampled = line["sampled"].astype(bool)
            ax.plot(line["horizon"][~sampled], line["median_step_s"][~sampled] * 1e3, "o",
                    color=colours[n_av], markersize=4)
            ax.plot(line["horizon"][sampled], line["median_step_s"][sampled] * 1e3, "o",
                    mfc="none", color=colours[n_av], markersize=4)
        ax.set_title(f"{formulation}/{solver}", fontsize=9)
        ax.set_xscale("log")
        ax.set_yscale("log")
        horizons = sorted(int(n) for n in ran["horizon"].unique())
        ax.set_xticks(horizons, [str(n) for n in horizons])
        ax.xaxis.set_minor_locator(NullLocator())
        ax.set_xlabel("horizon N (steps)")
        ax.axhline(250.0, color="k", linewidth=0.8, linestyle=":")
        ax.grid(True, which="both", alpha=0.3)
    axes[0, 0].set_ylabel("median GP-MPC step (ms)")
    axes[0, -1].legend(fontsize=7, title="platoon", title_fontsize=7, loc="upper left",
                       bbox_to_anchor=(1.02, 1.0))
    return save_figure(fig, stem)


def plt_colours(count: int) -> list:
    """``count`` colours of one sequential map, small platoons light, large ones dark."""
    from matplotlib import colormaps

    return [colormaps["viridis"](x) for x in np.linspace(0.85, 0.0, max(count, 1))]


def main(argv: list[str] | None = None) -> int:
    parser = stage_parser(__spec__.name, __doc__)
    add_shared(parser, "--arx", "--gp-exact", "--gp-sparse", "--params", "--out", "--fig-dir",
               "--manifest-dir", gp_exact={"help": "exact GP of the plant"},
               gp_sparse={"help": "sparse GP of the GP-MPC"},
               params={"help": "control parameters (with 'scaling')"})
    args = parser.parse_args(argv)
    return run_guarded("scaling", lambda: analyse(args), (ValueError, KeyError))


def analyse(args: argparse.Namespace) -> None:
    """The stage: the scaling table, its figure and growth exponents, then its manifest."""
    params = json.loads(args.params)
    speed = measure()
    print(f"scaling: speed index {speed['speed']:.3f} (kernel {speed['kernel_s']:.4f} s)")
    table = scaling_table(params, ArxModel.read(args.arx), GPPredictor.from_npz(args.gp_exact),
                          GPPredictor.from_npz(args.gp_sparse), speed["kernel_s"])
    with atomic_outputs(args.out) as (tmp,):
        table.to_csv(tmp, index=False, float_format="%.6g")
    figures = plot_scaling(table, args.fig_dir / "scaling_step_time")
    with pd.option_context("display.width", 200, "display.max_columns", 20):
        print(growth_exponents(table).to_string(index=False))
    if args.manifest_dir is not None:
        write_manifest(args.manifest_dir, "scaling", [args.arx, args.gp_exact, args.gp_sparse],
                       [args.out, *figures], {"control": params}, speed_index=speed)


if __name__ == "__main__":
    raise SystemExit(main())
