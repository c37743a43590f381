"""Stage ``control``: one scenario of the simulated mixed platoon under the nominal MPC, the
GP-MPC and the conformally tightened GP-MPC.

Command line (Snakemake rule ``simulate_platoon``)::

    python -m mixedplatoon.studies.closed_loop --arx results/<v>/identify/arx.json \\
        --gp-exact results/<v>/gp/exact.npz --gp-sparse results/<v>/gp/sparse.npz \\
        --conformal results/<v>/control/conformal.json \\
        --params '<control json>' --scenario '<{"name": ..., <scenario entry>} json>' \\
        --out-dir results/<v>/closed_loop/<scenario>

Runs the scenario with every controller in lockstep, timed (:mod:`mixedplatoon.sim.timing`), the
simulated human (:mod:`mixedplatoon.sim.human`) being ARX + the exact GP's mean, or the SUMO
human the scenario names (``human: sumo_idm | sumo_krauss``; run one controller after the
other, SUMO being one simulation per process; :mod:`mixedplatoon.sim.sumo_human`); writes
``<controller>.csv`` (the per-step trace), ``<controller>.json`` (run metadata) and the job's
``manifest.json``. The table and the figures are drawn from these files by
:mod:`mixedplatoon.studies.closed_loop_tables`, so a figure's change reruns no timed simulation.
"""

from __future__ import annotations

import json
from pathlib import Path

import pandas as pd

from mixedplatoon.core.cli import add_shared, run_guarded, stage_parser
from mixedplatoon.core.contract import CONTROLLERS
from mixedplatoon.core.provenance import atomic_outputs, write_json_atomic, write_manifest
from mixedplatoon.core.speed_index import measure
from mixedplatoon.models.arx import ArxModel
from mixedplatoon.models.gp_predict import GPPredictor
from mixedplatoon.sim.platoon import Scenario
from mixedplatoon.sim.timing import run_controllers


def simulate_scenario(args) -> int:
    params = json.loads(args.params)
    entry = json.loads(args.scenario)
    if "timing_repeats" in entry:       # the scenario's own, e.g. fewer for a long one
        params = {**params, "timing_repeats": int(entry.pop("timing_repeats"))}
    human_name = entry.pop("human", None)
    scenario = Scenario.from_config(entry.pop("name"), entry)
    arx = ArxModel.read(args.arx)
    human = None
    if human_name is not None:                 # a SUMO human (docs/sumo.md)
        from mixedplatoon.studies.mc_humans import sumo_human, sumo_record

        if args.human is None:
            raise ValueError(f"scenario {scenario.name!r}: human {human_name!r} needs its "
                             "entry (--human)")
        record = sumo_record(json.loads(args.human), float(params["dt_s"]), args.car_following)
        human = sumo_human(human_name, record)
    runs = run_controllers(arx, GPPredictor.from_npz(args.gp_exact),
                           GPPredictor.from_npz(args.gp_sparse), params, scenario, CONTROLLERS,
                           human=human, conformal=args.conformal)
    out_dir = Path(args.out_dir)
    outputs = []
    for name, (frame, meta) in runs.items():
        with atomic_outputs(out_dir / f"{name}.csv") as (tmp,):
            frame.to_csv(tmp, index=False, float_format="%.15g")
        write_json_atomic(out_dir / f"{name}.json", meta)
        outputs += [out_dir / f"{name}.csv", out_dir / f"{name}.json"]
        print(f"closed_loop: {scenario.name} {name}: ARX dt {arx.dt_s} s applied per loop step "
              f"of {meta['loop_dt_s']} s; statuses {meta['status_counts']}")
    summary = pd.DataFrame([meta["summary"] for _, meta in runs.values()])
    print(summary.T.to_string(header=False))
    inputs = [args.arx, args.gp_exact, args.gp_sparse, args.conformal,
              *([args.car_following] if args.car_following else [])]
    write_manifest(out_dir, "closed_loop", inputs, outputs,
                   {"control": params, "scenario": {"name": scenario.name, **entry},
                    "human": json.loads(args.human) if args.human else None},
                   speed_index=measure())
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = stage_parser(__spec__.name, __doc__)
    add_shared(parser, "--arx", "--gp-exact", "--gp-sparse",
               gp_exact={"help": "exact GP of the simulated HV"},
               gp_sparse={"help": "sparse GP of the GP-MPC"})
    parser.add_argument("--conformal", type=Path, required=True,
                        help="control/conformal.json: the quantiles of gpmpc_conformal")
    add_shared(parser, "--params", "--scenario")
    parser.add_argument("--human", default=None,
                        help="a scenario with a SUMO human: its entry as JSON (with `sumo`)")
    parser.add_argument("--car-following", type=Path, default=None,
                        help="human sumo_idm: identify/car_following.json")
    parser.add_argument("--out-dir", type=Path, required=True,
                        help="writes <controller>.csv (trace) and <controller>.json per "
                             "controller, and manifest.json")
    args = parser.parse_args(argv)
    return run_guarded("closed_loop", lambda: simulate_scenario(args))


if __name__ == "__main__":
    raise SystemExit(main())
