"""Solver benchmark of the MPC step: every configured solver on the same sequence of problems.

Command line (Snakemake rule ``benchmark_mpc_solvers``)::

    python -m mixedplatoon.studies.bench_mpc --arx results/<v>/identify/arx.json \\
        --gp-exact results/<v>/gp/exact.npz --gp-sparse results/<v>/gp/sparse.npz \\
        --params '<control json>' --scenario '<{"name": ..., <scenario entry>} json>' \\
        --out results/<v>/tables/mpc_solver_benchmark.csv \\
        --manifest-dir results/<v>/solver_benchmark

The benchmark scenario is first run in closed loop with the benchmark controller (``nominal`` or
``gpmpc``) and the configured solver; every step's measurement and GP terms are recorded. Each
case of ``control.benchmark.cases`` then solves that same sequence of problems (so the numbers
compare solvers, not diverging closed loops), warm-started from its own previous plan:
``rebuild: false`` with the problem built once and fed parameters every step (the pipeline's
way); ``rebuild: true`` with problem and solver built anew at every step and no warm start, and
the published code's IPOPT options (``published_ipopt_options``) for IPOPT, as the published
implementation does, over the first ``rebuilt_steps`` steps. Step time is ``time.perf_counter``
around the controller's work of a step (for a rebuilt case: build plus solve). Each row also
gives the largest difference of its planned accelerations from the configured solver's plans on
the same problems. This is a benchmark, not a test: it reports numbers, it asserts nothing.
"""

from __future__ import annotations

import argparse
import dataclasses
import gc
import json
import time
from collections.abc import Mapping

import numpy as np
import pandas as pd

from mixedplatoon.control.mpc import (
    GpTerms,
    Measurement,
    MpcController,
    MpcSettings,
    Plan,
    checked_gp_function,
)
from mixedplatoon.core.cli import add_shared, run_guarded, stage_parser
from mixedplatoon.core.contract import SOLVER_BENCHMARK_COLUMNS
from mixedplatoon.core.provenance import atomic_outputs, write_manifest
from mixedplatoon.core.speed_index import measure
from mixedplatoon.models.arx import ArxModel
from mixedplatoon.models.gp_predict import GPPredictor
from mixedplatoon.sim.human import ArxGpHuman
from mixedplatoon.sim.platoon import Scenario
from mixedplatoon.sim.simulation import ClosedLoop, LoopSettings, simulate


@dataclasses.dataclass(frozen=True)
class Recorded:
    """One step of the reference run: what the controller was given, and its plan."""

    meas: Measurement
    gp: GpTerms
    plan: Plan


class ProblemRecorder:
    """A one-lane closed loop's recorder (:class:`~mixedplatoon.sim.simulation.StepRecorder`) of
    every step's problem: what the controller was given (the measurement, the GP terms in use)
    and its plan, in :attr:`steps`."""

    def __init__(self):
        self.steps: list[Recorded] = []

    def record(self, k: int, run: ClosedLoop) -> None:
        self.steps.append(Recorded(run.state.measurement(k, 0),
                                   run.lanes.controller.gp_terms_in_use(), run.lanes.plan(0)))


def record_problems(params: Mapping[str, object], arx: ArxModel, exact_gp, gp_function,
                    use_gp: bool, scenario: Scenario) -> list[Recorded]:
    """The closed loop with the configured solver; its steps (the warm-up solve left out)."""
    loop = LoopSettings.from_params(params)
    settings = MpcSettings.from_params(params)
    controller = MpcController(settings, arx, scenario.n_av, gp_function if use_gp else None)
    recorder = ProblemRecorder()
    simulate(scenario, controller, ArxGpHuman(arx, exact_gp, loop.plant_v_hv_min_mps), loop,
             recorders=(recorder,))
    return recorder.steps


def run_case(params: Mapping[str, object], benchmark: Mapping[str, object], solver: str,
             rebuild: bool, arx: ArxModel, problems: list[Recorded], gp_function) -> dict:
    """One benchmark row: ``solver`` on the recorded problems; errors become the row's note."""
    use_gp = benchmark["controller"] == "gpmpc"
    row = {"solver": solver, "rebuilt_every_step": rebuild,
           "options": "published" if rebuild and solver == "ipopt" else "config", "error": ""}
    overrides = {}
    if rebuild:
        overrides.update(warm_start=False, jit_plan_function=False)
        if solver == "ipopt":
            overrides["solver_options"] = {"ipopt": benchmark["published_ipopt_options"]}
        problems = problems[: int(benchmark["rebuilt_steps"])]
    n_av = problems[0].meas.p_av_m.size
    try:
        settings = MpcSettings.from_params({**params, **overrides}, solver=solver)

        def build():
            return MpcController(settings, arx, n_av, gp_function if use_gp else None)

        controller = None if rebuild else build()
        times, diffs, failed, previous = [], [], 0, None
        for rec in problems:
            started = time.perf_counter()
            plan = (build() if rebuild else controller).solve(rec.meas, rec.gp, previous)
            times.append(time.perf_counter() - started)
            diffs.append(float(np.max(np.abs(plan.a_av_mps2 - rec.plan.a_av_mps2))))
            failed += plan.failed
            previous = plan
    except (RuntimeError, ValueError) as err:
        lines = [ln.strip() for ln in str(err).splitlines() if ln.strip()]
        row.update(steps=0, error=(lines[-1] if lines else type(err).__name__)[:200])
        return row
    t = np.asarray(times)
    row.update(steps=len(t), mean_step_s=float(np.mean(t)), median_step_s=float(np.median(t)),
               max_step_s=float(np.max(t)), std_step_s=float(np.std(t)),
               build_s=np.nan if rebuild else controller.build_s, failed_steps=failed,
               max_abs_accel_diff_mps2=max(diffs))
    return row


def benchmark_table(params: Mapping[str, object], arx: ArxModel, exact_gp, sparse_gp,
                    scenario: Scenario) -> pd.DataFrame:
    """Every case of ``params["benchmark"]["cases"]`` on the problems of the reference run."""
    benchmark = params["benchmark"]
    use_gp = benchmark["controller"] == "gpmpc"
    arx = LoopSettings.from_params(params).loop_arx(arx)
    gp_function = (checked_gp_function(sparse_gp, MpcSettings.from_params(params)) if use_gp
                   else None)
    problems = record_problems(params, arx, exact_gp, gp_function, use_gp, scenario)
    rows = []
    gc_was_enabled = gc.isenabled()
    gc.collect()
    gc.disable()
    try:
        for case in benchmark["cases"]:
            row = run_case(params, benchmark, case["solver"], bool(case["rebuild"]), arx,
                           problems, gp_function)
            rows.append(row)
            print(f"bench_mpc: {row['solver']:8s} rebuilt={row['rebuilt_every_step']!s:5s} "
                  f"median {row.get('median_step_s', np.nan) * 1e3:8.3f} ms {row['error']}",
                  flush=True)
    finally:
        if gc_was_enabled:
            gc.enable()
    return pd.DataFrame(rows).reindex(columns=list(SOLVER_BENCHMARK_COLUMNS))


def main(argv: list[str] | None = None) -> int:
    parser = stage_parser(__spec__.name, __doc__)
    add_shared(parser, "--arx", "--gp-exact", "--gp-sparse", "--params", "--scenario", "--out",
               "--manifest-dir")
    args = parser.parse_args(argv)
    return run_guarded("bench_mpc", lambda: benchmark(args), (ValueError, KeyError))


def benchmark(args: argparse.Namespace) -> None:
    """The stage: the solver table on the scenario's recorded problems, then its manifest."""
    params = json.loads(args.params)
    entry = json.loads(args.scenario)
    scenario = Scenario.from_config(entry.pop("name"), entry)
    table = benchmark_table(params, ArxModel.read(args.arx), GPPredictor.from_npz(args.gp_exact),
                            GPPredictor.from_npz(args.gp_sparse), scenario)
    with atomic_outputs(args.out) as (tmp,):
        table.to_csv(tmp, index=False, float_format="%.6g")
    with pd.option_context("display.width", 200, "display.max_columns", 20):
        print(table.to_string(index=False))
    if args.manifest_dir is not None:
        write_manifest(args.manifest_dir, "solver_benchmark",
                       [args.arx, args.gp_exact, args.gp_sparse], [args.out],
                       {"control": params, "scenario": scenario.name}, speed_index=measure())


if __name__ == "__main__":
    raise SystemExit(main())
