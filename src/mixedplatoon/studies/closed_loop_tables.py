"""Stage ``control``, collection: the closed-loop table, its figures and the stage manifest.

Command line (Snakemake rule ``tabulate_closed_loop``)::

    python -m mixedplatoon.studies.closed_loop_tables --params '<control json>' \\
        --scenarios '<scenarios json>' --run-dir results/<v>/closed_loop \\
        --out results/<v>/tables/closed_loop.csv --fig-dir results/<v>/figures \\
        --inputs results/<v>/identify/arx.json ...

Reads every scenario's runs (:mod:`mixedplatoon.studies.closed_loop` wrote them), writes
``closed_loop.csv`` (one row per scenario and controller, :mod:`mixedplatoon.sim.metrics`), draws
each run's three panels and the HV-gap overlay per scenario
(:mod:`mixedplatoon.studies.closed_loop_plots`) and writes ``closed_loop/manifest.json``.
"""

from __future__ import annotations

import json
from pathlib import Path

import pandas as pd

from mixedplatoon.control.mpc import MpcSettings
from mixedplatoon.core.artifacts import read_csv, read_json
from mixedplatoon.core.cli import add_shared, run_guarded, stage_parser
from mixedplatoon.core.contract import CONTROLLERS, trace_columns
from mixedplatoon.core.provenance import atomic_outputs, write_manifest
from mixedplatoon.sim.metrics import closed_loop_table, summarise
from mixedplatoon.sim.platoon import Scenario
from mixedplatoon.studies.closed_loop_plots import plot_gap_overlay, plot_run


def read_run(run_dir: Path, scenario: Scenario, controller: str) -> tuple[pd.DataFrame, dict]:
    """A run's trace and metadata as ``simulate`` wrote them; errors name the file."""
    csv, meta_path = run_dir / f"{controller}.csv", run_dir / f"{controller}.json"
    if not csv.is_file():
        raise ValueError(f"trace {csv} is missing (run the closed loop first)")
    frame = read_csv(csv, "closed-loop trace", "simulate_platoon",
                     trace_columns(scenario.n_av), keep_default_na=False, na_values=[""])
    meta = read_json(meta_path, "closed-loop run record", "simulate_platoon", ["timing"])
    return frame, meta


def tabulate(args) -> int:
    params = json.loads(args.params)
    scenarios = json.loads(args.scenarios)
    settings = MpcSettings.from_params(params)
    run_dir, fig_dir = Path(args.run_dir), Path(args.fig_dir)
    rows, outputs, inputs = [], [], [Path(p) for p in args.inputs]
    runs = {}
    for name in scenarios:
        scenario = Scenario.from_config(name, scenarios[name])
        runs[name] = {c: read_run(run_dir / name, scenario, c) for c in CONTROLLERS}
        for controller, (frame, meta) in runs[name].items():
            rows.append(summarise(frame, meta["final_state"], name, controller, scenario.n_av,
                                  settings, meta["timing"]))
            inputs += [run_dir / name / f"{controller}.{e}" for e in ("csv", "json")]
    table = closed_loop_table(rows)
    with atomic_outputs(args.out) as (tmp,):
        table.to_csv(tmp, index=False, float_format="%.6g")
    outputs.append(Path(args.out))
    for name, by_controller in runs.items():
        n_av = int(scenarios[name]["n_av"])
        for controller, (frame, meta) in by_controller.items():
            s = meta["summary"]
            title = (f"{name}, {controller} (solver {meta['solver']}): min HV gap "
                     f"{s['min_gap_hv']:.2f} m, failed steps {s['failed_steps']}")
            outputs += plot_run(frame, n_av, settings.gap_m, title,
                                fig_dir / f"closed_loop_{name}_{controller}")
        outputs += plot_gap_overlay({c: f for c, (f, _) in by_controller.items()}, settings.gap_m,
                                    f"{name}: HV gap, both controllers",
                                    fig_dir / f"closed_loop_{name}_gap_overlay")
    with pd.option_context("display.width", 250, "display.max_columns", 40):
        print(table.to_string(index=False))
    write_manifest(run_dir, "control", inputs, outputs, {"control": params,
                                                         "scenarios": scenarios})
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = stage_parser(__spec__.name, __doc__)
    parser.add_argument("--scenarios", required=True, help="the config's scenarios as JSON")
    parser.add_argument("--run-dir", type=Path, required=True)
    add_shared(parser, "--params", "--out", "--fig-dir", "--inputs")
    args = parser.parse_args(argv)
    return run_guarded("closed_loop_tables", lambda: tabulate(args))


if __name__ == "__main__":
    raise SystemExit(main())
