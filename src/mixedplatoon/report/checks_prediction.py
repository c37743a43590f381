"""The artifact checks of the prediction-coverage stage and the conformal quantiles (issue 24),
run by :mod:`mixedplatoon.report.checks` with the others."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from mixedplatoon.control.hv_predictor import HV_PREDICTORS
from mixedplatoon.core.artifacts import ArtifactError
from mixedplatoon.core.config import stage_params
from mixedplatoon.core.contract import COVERAGE_BOUNDS, PREDICTION_COVERAGE_COLUMNS
from mixedplatoon.core.layout import VariantLayout
from mixedplatoon.models.conformal import ConformalTightening, level_key
from mixedplatoon.report.checks_io import read_table, require_columns, require_finite, require_rows
from mixedplatoon.studies.conformal_calibration import BASE_LEVELS, conformal_levels
from mixedplatoon.studies.mc_cells import CONTROLLER_SPLIT, other_driver
from mixedplatoon.studies.prediction_coverage import LOG_SETS


def check_prediction_coverage(run: VariantLayout, variant: str, config: Mapping[str, Any],
                              problems: list[str]) -> None:
    """Issue 24: ``tables/prediction_coverage.csv`` (one row per predictor, log set, bound,
    level and horizon step; coverages and intervals in [0, 1], the interval around the
    coverage) and ``control/conformal.json`` of the main run and of the other_driver
    controller's split (the configured predictor and horizon, every level the controller
    needs, no test log among the calibration logs)."""

    control = stage_params(config, variant, "control")
    horizon = int(control["horizon"])
    path = run.prediction_coverage_csv
    frame = read_table(path, problems)
    if frame is not None and require_columns(path, frame, PREDICTION_COVERAGE_COLUMNS,
                                              problems):
        expected = {(p, s, b, level_key(x), j) for p in HV_PREDICTORS for s in LOG_SETS
                    for b in COVERAGE_BOUNDS for x in BASE_LEVELS for j in range(1, horizon + 1)}
        found = [(r.predictor, r.log_set, r.bound, level_key(r.p_def), int(r.j))
                 for r in frame.itertuples()]
        require_rows(path, expected, found, "(predictor, log_set, bound, p_def, j)", problems)
        require_finite(path, frame, ("coverage", "ci_low", "ci_high", "samples", "covered"),
                        problems, minimum=0.0)
        bad = frame[(frame["ci_low"] > frame["coverage"] + 1e-12)
                    | (frame["coverage"] > frame["ci_high"] + 1e-12) | (frame["ci_high"] > 1)]
        for row in bad.head(3).itertuples():
            problems.append(f"{path}: row {row.Index + 1}: coverage {row.coverage} outside its "
                            f"interval [{row.ci_low}, {row.ci_high}] or above 1")
    levels = {level_key(x) for x in conformal_levels(control["p_def"],
                                                     config["monte_carlo"]["p_def_sweep"])}
    driver = other_driver(config)
    split = CONTROLLER_SPLIT.format(driver=driver) if driver else None
    runs = [(None, run)] + ([(split, run.split(split))] if split else [])
    for split_name, run_of in runs:
        record_path = run_of.conformal_json
        try:
            record = ConformalTightening.from_json(record_path)
        except ArtifactError as err:
            problems.append(str(err))
            continue
        if record.predictor != control["conformal"]["predictor"]:
            problems.append(f"{record_path}: predictor {record.predictor!r}; expected "
                            f"control.conformal.predictor {control['conformal']['predictor']!r}")
        if record.horizon_steps != horizon:
            problems.append(f"{record_path}: horizon_steps {record.horizon_steps}; expected "
                            f"{horizon}")
        if levels - set(record.quantiles_m):
            missing = sorted(levels - set(record.quantiles_m))
            problems.append(f"{record_path}: missing levels {missing}")
        split_test = config["dataset"]["test"] if split_name is None else (
            config["splits"][config["dataset"]["name"]][split_name]["test"])
        leaked = sorted(set(record.logs) & set(split_test))
        if leaked:
            problems.append(f"{record_path}: calibration logs {leaked} are test logs")
