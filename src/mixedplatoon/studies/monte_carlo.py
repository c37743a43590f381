"""Stage ``monte_carlo``: does the GP-MPC's chance constraint deliver what it promises?

Many closed-loop runs of a scenario with a random human (:mod:`mixedplatoon.sim.human`), per
variant, scenario, controller, human and p_def (a *cell*,
:func:`mixedplatoon.studies.mc_cells.configured_cells`), in batches of seeds that run as separate
jobs; :mod:`mixedplatoon.studies.safety` collects them into ``tables/safety.csv`` and the figures.
This module is the stage's command line (the batches); its parts, one job each:

- :mod:`mixedplatoon.studies.mc_cells`: the configuration rules (cells, presets, humans' entries,
  :func:`~mixedplatoon.studies.mc_cells.check_config`);
- :mod:`mixedplatoon.studies.mc_residuals`: the ``residual_replay`` human's residuals from the test
  logs;
- :mod:`mixedplatoon.studies.mc_humans`: the humans built from a job's inputs
  (:func:`~mixedplatoon.studies.mc_humans.make_human`);
- :mod:`mixedplatoon.sim.mc_loop`: the lean loop of many seeds
  (:class:`~mixedplatoon.sim.mc_loop.LeanLoop`) and the seeds' rule (a row depends on its seed
  only).

The rules (``workflow/rules/monte_carlo.smk``) and :mod:`mixedplatoon.report.checks` take the cells
from :mod:`mixedplatoon.studies.mc_cells` directly.

Command line::

    python -m mixedplatoon.studies.monte_carlo prepare --human '<json>' ... --out-dir <dir>
    python -m mixedplatoon.studies.monte_carlo batch --controller gpmpc --p-def 0.95 ... \\
        --first-seed 0 --count 500 --out-dir <batch dir>
    python -m mixedplatoon.studies.monte_carlo rerun --batch <batch dir> --seed 17 [--trace run.csv]

``batch`` writes ``rows.csv`` (one row per seed,
:data:`~mixedplatoon.core.contract.SAFETY_RUN_COLUMNS`), ``run.json`` (its arguments, timing with
the machine-speed index measured before the runs, :func:`mixedplatoon.core.speed_index.measure`, and
the human's diagnostics) and ``manifest.json``; ``rerun`` reruns one seed of a batch from its
``run.json`` and compares the row with the batch's.
"""

from __future__ import annotations

import argparse
import dataclasses
import gc
import json
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd

from mixedplatoon.core.artifacts import read_csv, read_json
from mixedplatoon.core.cli import run_guarded, stage_parser
from mixedplatoon.core.contract import CONTROLLERS, SAFETY_RUN_COLUMNS
from mixedplatoon.core.layout import BATCH_RECORD, BATCH_ROWS, HUMAN_DATA, HUMAN_INFO
from mixedplatoon.core.provenance import atomic_outputs, write_json_atomic, write_manifest
from mixedplatoon.core.speed_index import measure as measure_speed_index
from mixedplatoon.data.logs import log_path
from mixedplatoon.models.arx import ArxModel
from mixedplatoon.sim.human import PredictiveStdGrid
from mixedplatoon.sim.mc_loop import LeanLoop, run_seeds, write_rows
from mixedplatoon.sim.platoon import Scenario
from mixedplatoon.sim.simulation import LoopSettings
from mixedplatoon.sim.sumo_human import SumoStartError
from mixedplatoon.studies.mc_cells import GP_HUMANS, HUMANS, SUMO_HUMANS
from mixedplatoon.studies.mc_humans import make_human, sumo_human, sumo_record
from mixedplatoon.studies.mc_residuals import replay_residuals


def prepare(args) -> int:
    """A human's data, once per variant: the std table of the plant's exact GP (GP humans), the
    residual sequences of the test logs (``residual_replay``), or a SUMO human's vType and road
    (SUMO humans; SUMO is started once here, so a failed start fails this job)."""
    human = json.loads(args.human)
    name = human["name"]
    out_dir = Path(args.out_dir)
    npz, info_path = out_dir / HUMAN_DATA, out_dir / HUMAN_INFO
    started = time.perf_counter()
    if name in GP_HUMANS:
        from mixedplatoon.models.gp_predict import GPPredictor

        gp = GPPredictor.from_npz(args.gp_exact)
        box = human["grid"]
        grid = PredictiveStdGrid.tabulate(gp, float(box["v_min_mps"]), float(box["v_max_mps"]),
                                          float(box["points_per_lengthscale"]),
                                          bool(human["include_noise"]))
        error = grid.interpolation_error(gp, int(box["check_points"]), int(box["check_seed"]))
        tolerance = float(box["max_abs_error_mps"])
        if error["max_abs_error_mps"] > tolerance:
            raise ValueError(
                f"config monte_carlo.humans.{name}.grid: the std table interpolates the exact "
                f"std with an error up to {error['max_abs_error_mps']:.4f} m/s on "
                f"{error['points']} random points, above max_abs_error_mps = {tolerance}; "
                "raise points_per_lengthscale")
        with atomic_outputs(npz) as (tmp,), open(tmp, "wb") as handle:
            grid.to_npz(handle)
        info = {"human": name, "kind": "std_grid", "gp": str(args.gp_exact),
                "include_noise": grid.include_noise, "shape": list(grid.values.shape),
                "low_mps": list(grid.low), "high_mps": list(grid.high),
                "step_mps": list(grid.step), "interpolation_error": error,
                "max_abs_error_mps": tolerance}
        inputs = [args.gp_exact]
    elif name == "residual_replay":
        params = json.loads(args.params)
        loop = LoopSettings.from_params(params)
        arx = loop.loop_arx(ArxModel.read(args.arx))
        residuals = replay_residuals(arx, args.dataset, args.logs, args.scoring)
        block = int(human["block_steps"])
        shortest = min(len(r) for r in residuals.values())
        if block > shortest:
            raise ValueError(f"config monte_carlo.humans.residual_replay.block_steps = {block}: "
                             f"expected 1 .. {shortest} (the shortest residual sequence)")
        with atomic_outputs(npz) as (tmp,), open(tmp, "wb") as handle:
            np.savez(handle, log_ids=np.array(list(residuals)),
                     **{f"residual_{i}": r for i, r in enumerate(residuals.values())})
        info = {"human": name, "kind": "residuals", "scoring": args.scoring,
                "arx_dt_s": arx.dt_s, "block_steps": block,
                "logs": {k: {"samples": len(r), "mean_mps": float(np.mean(r)),
                             "std_mps": float(np.std(r))} for k, r in residuals.items()}}
        inputs = [args.arx, *(log_path(args.dataset, i) for i in args.logs)]
    elif name in SUMO_HUMANS:
        from mixedplatoon.sim.sumo_human import SUMO_VERSION, SumoSession

        record = sumo_record(human, float(json.loads(args.params)["dt_s"]), args.car_following)
        plant = sumo_human(name, record)
        plant.start(10.0, 10.0, np.random.default_rng(0))     # a failed start fails here
        SumoSession.close()
        with atomic_outputs(npz) as (tmp,), open(tmp, "wb") as handle:
            np.savez(handle, record=np.array(json.dumps(record, sort_keys=True)))
        info = {"human": name, "kind": "sumo", "sumo_version": SUMO_VERSION, **record}
        inputs = [args.car_following] if args.car_following else []
    else:
        raise ValueError(f"human {name!r}: expected one of {HUMANS}")
    info["seconds"] = time.perf_counter() - started
    write_json_atomic(info_path, info)
    write_manifest(out_dir, "monte_carlo_human", inputs, [npz, info_path], {"human": human})
    print(f"monte_carlo prepare: {name}: {json.dumps(info)}")
    return 0


# --- batches and reruns ------------------------------------------------------------------------

BATCH_ARGS = ("controller", "arx", "gp_sparse", "conformal", "plant_arx", "plant_gp",
              "human_data", "human", "params", "p_def", "scenario")


@dataclasses.dataclass
class Job:
    """What a batch builds once: the loop (with its controller) and the human."""

    loop: LeanLoop
    human: object
    build_s: float


def build_job(args) -> Job:
    """Controller, loop and human from a batch's arguments (paths and JSON)."""
    from mixedplatoon.models.gp_predict import GPPredictor
    from mixedplatoon.sim.timing import build_controller

    started = time.perf_counter()
    params = {**json.loads(args.params), "p_def": float(args.p_def)}
    entry = json.loads(args.scenario)
    scenario = Scenario.from_config(entry.pop("name"), entry)
    loop = LoopSettings.from_params(params)
    arx = loop.loop_arx(ArxModel.read(args.arx))
    sparse = GPPredictor.from_npz(args.gp_sparse) if args.gp_sparse else None
    controller = build_controller(params, args.controller, scenario.n_av, arx, sparse,
                                  getattr(args, "conformal", None))
    plant_arx = loop.loop_arx(ArxModel.read(args.plant_arx))
    plant_gp = GPPredictor.from_npz(args.plant_gp) if args.plant_gp else None
    human = make_human(json.loads(args.human), plant_arx, plant_gp, Path(args.human_data),
                       loop.plant_v_hv_min_mps)
    human_dt = getattr(human, "dt_s", None)
    if human_dt is not None and human_dt != float(params["dt_s"]):
        raise ValueError(f"{args.human_data}: a SUMO human of step {human_dt} s, the loop's "
                         f"dt_s is {params['dt_s']} s (rerun prepare)")
    return Job(LeanLoop(scenario, controller, loop), human, time.perf_counter() - started)


def close_sumo() -> None:
    """End this process's SUMO simulation, if a SUMO human started one."""
    module = sys.modules.get("mixedplatoon.sim.sumo_human")
    if module is not None:
        module.SumoSession.close()


def batch(args) -> int:
    """One batch of seeds: ``rows.csv``, ``run.json`` (arguments, timing), ``manifest.json``."""
    if args.count < 1:
        raise ValueError(f"batch: --count {args.count}, expected at least 1 seed")
    job = build_job(args)
    seeds = list(range(args.first_seed, args.first_seed + args.count))
    speed = measure_speed_index()   # the machine's speed, to set the runs/s of jobs side by side
    gc.collect()
    gc.freeze()          # the objects of the build are never collected; runs make little cycles
    frame, seconds = run_seeds(job.loop, job.human, seeds)
    close_sumo()
    out_dir = Path(args.out_dir)
    rows, run_json = out_dir / BATCH_ROWS, out_dir / BATCH_RECORD
    write_rows(frame, rows)
    grid = getattr(job.human, "std", None)
    record = {
        "args": {key: getattr(args, key) for key in BATCH_ARGS} | {
            "first_seed": args.first_seed, "count": args.count},
        "seeds": [seeds[0], seeds[-1]],
        "timing": {"runs": len(seeds), "run_s": seconds, "build_s": job.build_s,
                   "runs_per_s": len(seeds) / seconds, "threads": 1,
                   "steps_per_run": job.loop.K, "n_av": job.loop.M,
                   "lanes": min(job.loop.lanes, getattr(job.human, "max_lanes", job.loop.lanes)),
                   "speed_index": speed},
        "controller": {"name": job.loop.controller.name, "build_s": job.loop.controller.build_s,
                       "plan_function": job.loop.controller.plan_function_kind},
        "human": {"exact_std_queries": getattr(grid, "exact_queries", None)},
        "violating_runs": int(frame["any_violation"].sum()),
        "infeasible_runs": int(frame["infeasible"].sum()),
        "failed_steps": int(frame["failed_steps"].sum()),
    }
    write_json_atomic(run_json, record)
    paths = ("arx", "gp_sparse", "conformal", "plant_arx", "plant_gp", "human_data")
    inputs = [getattr(args, key) for key in paths if getattr(args, key)]
    write_manifest(out_dir, "monte_carlo_batch", inputs, [rows, run_json],
                   {k: v for k, v in record["args"].items() if k not in paths})
    print(f"monte_carlo batch: {args.controller} seeds {seeds[0]}..{seeds[-1]}: "
          f"{len(seeds) / seconds:.1f} runs/s (build {job.build_s:.2f} s), "
          f"{record['violating_runs']} runs below Delta, {record['failed_steps']} failed steps")
    return 0


def rerun(args) -> int:
    """One seed of a batch again, from the batch's ``run.json``: prints the row, compares it
    with the batch's (exit 1 when they differ), and writes the run's trace with ``--trace``."""
    batch_dir = Path(args.batch)
    record = read_json(batch_dir / BATCH_RECORD, "Monte Carlo batch record",
                       "simulate_safety_batch", ["args"])
    job = build_job(argparse.Namespace(**record["args"]))
    frame = pd.DataFrame([job.loop.run(job.human, args.seed)], columns=list(SAFETY_RUN_COLUMNS))
    text = frame.to_csv(index=False, float_format="%.15g")
    print(text, end="")
    if args.trace:
        with atomic_outputs(args.trace) as (tmp,):
            job.loop.trace().to_csv(tmp, index=False, float_format="%.15g")
    stored = read_csv(batch_dir / BATCH_ROWS, "Monte Carlo batch table",
                      "simulate_safety_batch", ["seed"], keep_default_na=False, dtype=str)
    match = stored[stored["seed"] == str(args.seed)]
    if match.empty:
        print(f"monte_carlo rerun: seed {args.seed} is not in {batch_dir / BATCH_ROWS}")
        return 0
    again = pd.read_csv(pd.io.common.StringIO(text), keep_default_na=False, dtype=str)
    same = match.reset_index(drop=True).equals(again)
    print(f"monte_carlo rerun: seed {args.seed}: "
          f"{'identical to' if same else 'DIFFERS from'} the row in {batch_dir / BATCH_ROWS}")
    return 0 if same else 1


def main(argv: list[str] | None = None) -> int:
    parser = stage_parser(__spec__.name, __doc__)
    commands = parser.add_subparsers(dest="command", required=True)
    prep = commands.add_parser("prepare", help="a human's data (std table or residuals)")
    prep.add_argument("--human", required=True, help='{"name": ..., <entry>} as JSON')
    prep.add_argument("--gp-exact", type=Path, help="GP humans: the plant's exact GP")
    prep.add_argument("--arx", type=Path, help="residual_replay: the variant's ARX")
    prep.add_argument("--params", help="residual_replay, SUMO humans: control parameters (JSON)")
    prep.add_argument("--car-following", type=Path, default=None,
                      help="sumo_idm: identify/car_following.json (the pooled IDM fit)")
    prep.add_argument("--dataset", type=Path, help="residual_replay: the dataset folder")
    prep.add_argument("--logs", nargs="+", help="residual_replay: the test logs")
    prep.add_argument("--scoring", help="residual_replay: the GP stage's scoring")
    prep.add_argument("--out-dir", type=Path, required=True)
    run = commands.add_parser("batch", help="one batch of seeds of one cell")
    run.add_argument("--controller", choices=CONTROLLERS, required=True)
    run.add_argument("--arx", required=True, help="the controller's ARX")
    run.add_argument("--gp-sparse", default=None, help="the GP-MPCs' sparse GP")
    run.add_argument("--conformal", default=None,
                     help="gpmpc_conformal: control/conformal.json (its q_j at --p-def)")
    run.add_argument("--plant-arx", required=True, help="the plant's ARX")
    run.add_argument("--plant-gp", default=None, help="the plant's exact GP (GP humans)")
    run.add_argument("--human-data", required=True, help="the prepare job's human.npz")
    run.add_argument("--human", required=True, help='{"name": ..., <entry>} as JSON')
    run.add_argument("--params", required=True, help="control parameters as JSON")
    run.add_argument("--p-def", required=True, help="the GP-MPC's p_def (eq. 17g)")
    run.add_argument("--scenario", required=True, help='{"name": ..., <entry>} as JSON')
    run.add_argument("--first-seed", type=int, required=True)
    run.add_argument("--count", type=int, required=True)
    run.add_argument("--out-dir", type=Path, required=True)
    again = commands.add_parser("rerun", help="rerun one seed of a batch")
    again.add_argument("--batch", type=Path, required=True, help="the batch's folder")
    again.add_argument("--seed", type=int, required=True)
    again.add_argument("--trace", type=Path, default=None, help="write the run's states here")
    args = parser.parse_args(argv)
    command = {"prepare": prepare, "batch": batch, "rerun": rerun}[args.command]
    # SUMO that cannot start (no netconvert, a bad vType) is a message, not a traceback
    return run_guarded("monte_carlo", lambda: command(args), (ValueError, SumoStartError))


if __name__ == "__main__":
    raise SystemExit(main())
