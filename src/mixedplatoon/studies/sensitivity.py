"""Stage ``control``, sensitivity: what moves the closed-loop numbers.

Command line (Snakemake rule ``analyse_closed_loop_sensitivity``)::

    python -m mixedplatoon.studies.sensitivity --arx results/<v>/identify/arx.json \\
        --gp-exact results/<v>/gp/exact.npz --gp-sparse results/<v>/gp/sparse.npz \\
        --residuals results/<v>/gp/residuals.npz --params '<control json>' \\
        --sensitivity '<control.sensitivity json>' --scenario '<json>' \\
        --out results/<v>/tables/closed_loop_sensitivity.csv \\
        --manifest-dir results/<v>/sensitivity

One scenario is rerun under both controllers with the plant or the settings changed case by
case (``control.sensitivity.cases``): the plant's GP replaced, its length scales scaled, or
control keys overridden. The table has one row per case and controller with the closed-loop
table's columns. What it is read for is the closed loop's outcome (positions, gaps, cost,
failed steps), not its step times: each case's loop runs ``control.sensitivity.timing_repeats``
times (1: untimed in all but name), and cases with the same control keys share their
controllers, built once (:class:`mixedplatoon.sim.timing.ControllerCache`).
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Mapping
from pathlib import Path

import numpy as np
import pandas as pd

from mixedplatoon.core.artifacts import open_npz
from mixedplatoon.core.cli import add_shared, run_guarded, stage_parser
from mixedplatoon.core.provenance import atomic_outputs, write_manifest
from mixedplatoon.core.speed_index import measure
from mixedplatoon.models.arx import ArxModel
from mixedplatoon.models.gp_predict import GPPredictor, exact_mean_predictor
from mixedplatoon.sim.metrics import closed_loop_table
from mixedplatoon.sim.platoon import Scenario
from mixedplatoon.sim.timing import ControllerCache, run_controllers

SENSITIVITY_PLANTS = ("exact", "sparse", "none")


def sensitivity_table(arx: ArxModel, exact_gp, sparse_gp, residuals: tuple | None,
                      params: Mapping[str, object], scenario: Scenario,
                      cases: list[Mapping[str, object]], timing_repeats: int | None = None
                      ) -> pd.DataFrame:
    """The scenario under both controllers for each case of ``control.sensitivity.cases``.

    A case may replace the plant's GP (``plant``: ``exact``, ``sparse`` or ``none``), scale the
    exact GP's length scales (``plant_lengthscale_factor``, refit on ``residuals`` =
    (inputs, targets) of the GP stage) and override control keys (``control``). Each case's
    loop runs ``timing_repeats`` times (default: ``params['timing_repeats']``); the controllers
    are built once per distinct set of control keys. Rows: case, controller and the closed-loop
    table's columns.
    """
    if timing_repeats is not None:
        params = {**params, "timing_repeats": int(timing_repeats)}
    cache = ControllerCache()
    rows = []
    for case in cases:
        label = str(case["label"])
        plant_name = case.get("plant", "exact")
        if plant_name not in SENSITIVITY_PLANTS:
            raise ValueError(f"sensitivity case {label!r}: plant {plant_name!r}, expected one "
                             f"of {SENSITIVITY_PLANTS}")
        plant = {"exact": exact_gp, "sparse": sparse_gp, "none": None}[plant_name]
        factor = float(case.get("plant_lengthscale_factor", 1.0))
        if factor != 1.0:
            if plant_name != "exact" or residuals is None:
                raise ValueError(f"sensitivity case {label!r}: plant_lengthscale_factor needs "
                                 "the exact plant GP and the GP's residual data")
            plant = exact_mean_predictor(residuals[0], residuals[1],
                                         exact_gp.lengthscales * factor, exact_gp.outputscale,
                                         exact_gp.noise_variance)
        case_params = {**params, **(case.get("control") or {})}
        runs = run_controllers(arx, plant, sparse_gp, case_params, scenario, cache=cache)
        for _, meta in runs.values():
            rows.append({"case": label, **meta["summary"]})
    columns = list(closed_loop_table(rows).columns)
    return pd.DataFrame(rows).reindex(columns=["case", *columns])


#: The final positions a case is measured by against the configured run and the paper.
FINAL_POSITIONS = ("final_p_av1", "final_p_av2", "final_p_hv")


def configured_rows(table: pd.DataFrame) -> pd.DataFrame:
    """The sensitivity table's configured run: the rows of its first case."""
    return table[table["case"] == table["case"].iloc[0]]


def position_change(table: pd.DataFrame) -> np.ndarray:
    """How far each case moved the final positions from the configured run.

    Parameters
    ----------
    table : DataFrame
        ``tables/closed_loop_sensitivity.csv`` as written (:func:`sensitivity_table`).

    Returns
    -------
    ndarray
        Per row: the largest relative change of a final position (:data:`FINAL_POSITIONS`)
        from the configured run's (the table's first case) of the same controller.
    """
    configured = configured_rows(table).set_index("controller")
    base = configured.loc[table["controller"], list(FINAL_POSITIONS)].to_numpy()
    return np.max(np.abs(table[list(FINAL_POSITIONS)].to_numpy() - base) / np.abs(base), axis=1)


def paper_distance(table: pd.DataFrame, published: Mapping[str, Mapping[str, float]]
                   ) -> dict[str, float]:
    """How far the configured run's final positions are from the paper's, per controller.

    Parameters
    ----------
    table : DataFrame
        ``tables/closed_loop_sensitivity.csv`` as written.
    published : mapping
        The paper's closed-loop numbers of the table's scenario, per controller
        (``expected.yaml``'s ``paper.closed_loop.<scenario>``).

    Returns
    -------
    dict
        ``{controller: largest relative difference of a final position}``, in table order,
        for the controllers of which the paper gives every final position.
    """
    distance = {}
    for r in configured_rows(table).itertuples():
        ref = published.get(r.controller, {})
        if all(m in ref for m in FINAL_POSITIONS):
            distance[r.controller] = max(abs(getattr(r, m) - ref[m]) / abs(ref[m])
                                         for m in FINAL_POSITIONS)
    return distance


def read_residuals(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """(inputs, targets) of the GP stage's ``residuals.npz``."""
    with open_npz(path, "GP training set (.npz)", "the gp stage",
                  ("inputs", "targets")) as data:
        return data["inputs"], data["targets"]


def main(argv: list[str] | None = None) -> int:
    parser = stage_parser(__spec__.name, __doc__)
    add_shared(parser, "--arx", "--gp-exact", "--gp-sparse", "--params", "--scenario", "--out",
               "--manifest-dir")
    parser.add_argument("--residuals", type=Path, help="the GP stage's residual data (npz)")
    parser.add_argument("--sensitivity", required=True, help="control.sensitivity as JSON")
    args = parser.parse_args(argv)
    return run_guarded("sensitivity", lambda: analyse(args))


def analyse(args: argparse.Namespace) -> None:
    """The stage: the sensitivity table of the configured cases, then its manifest."""
    params, spec = json.loads(args.params), json.loads(args.sensitivity)
    entry = json.loads(args.scenario)
    scenario = Scenario.from_config(entry.pop("name"), entry)
    residuals = None if args.residuals is None else read_residuals(args.residuals)
    table = sensitivity_table(ArxModel.read(args.arx), GPPredictor.from_npz(args.gp_exact),
                              GPPredictor.from_npz(args.gp_sparse), residuals, params,
                              scenario, spec["cases"], spec.get("timing_repeats"))
    with atomic_outputs(args.out) as (tmp,):
        table.to_csv(tmp, index=False, float_format="%.6g")
    with pd.option_context("display.width", 250, "display.max_columns", 40):
        print(table.drop(columns=["mean_step_s", "median_step_s", "max_step_s", "std_step_s"])
              .to_string(index=False))
    if args.manifest_dir is not None:
        inputs = [p for p in (args.arx, args.gp_exact, args.gp_sparse, args.residuals) if p]
        write_manifest(args.manifest_dir, "sensitivity", inputs, [args.out],
                       {"control": params, "sensitivity": spec, "scenario": scenario.name},
                       speed_index=measure())


if __name__ == "__main__":
    raise SystemExit(main())
