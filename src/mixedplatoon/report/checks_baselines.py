"""The artifact checks of issue 23's baselines: the car-following fit (``identify/
car_following.json``, ``tables/spacing_rmse.csv``) and the SUMO cross-check
(``sumo/check_idm.json``); :func:`mixedplatoon.report.checks.variant_checks` runs them.
"""

from __future__ import annotations

import itertools

import numpy as np

from mixedplatoon.core.contract import SPACING_RMSE_COLUMNS, SPACING_RMSE_MODELS, SUMO_CHECK_KEYS
from mixedplatoon.core.layout import VariantLayout
from mixedplatoon.report.checks_io import read_record, read_table, require_columns, require_finite


def check_car_following(run: VariantLayout, test_logs: list[str], problems: list[str]) -> None:
    """``identify/car_following.json`` and ``tables/spacing_rmse.csv`` (issue 23)."""
    from mixedplatoon.models.car_following_fit import record_problems

    problems += record_problems(run.car_following_json)
    path = run.spacing_rmse_csv
    frame = read_table(path, problems)
    if frame is not None and require_columns(path, frame, SPACING_RMSE_COLUMNS, problems):
        require_finite(path, frame, ("rmse_m",), problems, minimum=0.0)
        expected = set(itertools.product(SPACING_RMSE_MODELS, [*test_logs, "mean"]))
        if set(zip(frame["model"], frame["dataset"])) != expected:
            problems.append(f"{path}: (model, dataset) rows differ from {sorted(expected)}")


def check_sumo(run: VariantLayout, problems: list[str]) -> None:
    """The SUMO cross-check's record (keys of the contract, finite errors) and manifest."""
    path = run.sumo_check_json
    record = read_record(path, problems)
    if record is not None:
        missing = [k for k in SUMO_CHECK_KEYS if k not in record]
        bad = [k for k in SUMO_CHECK_KEYS[4:] if k in record and not np.isfinite(record[k])]
        if missing or bad:
            problems.append(f"{path}: missing key(s) {missing}, non-finite {bad}")
    if not run.manifest("sumo").is_file():
        problems.append(f"{run.manifest('sumo')}: missing")
