"""Rule ``calibrate_conformal``: the conformal quantiles ``{run_dir}/control/conformal.json``.

Command line::

    python -m mixedplatoon.studies.conformal_calibration --dataset data/raw/g1 \\
        [--description results/generalisation/<split>/dataset.json] --split paper \\
        --arx <run_dir>/identify/arx.json --gp-sparse <run_dir>/gp/sparse.npz \\
        --control '<control params json>' --levels '[0.5, 0.8, ...]' \\
        [--replayed-logs '["1_RZ", ...]'] --out <run_dir>/control/conformal.json

Per horizon step ``j = 1..N`` and level, the one-sided split-conformal quantile
(:func:`mixedplatoon.models.conformal.conformal_quantile`) of the j-step HV position errors
(:mod:`mixedplatoon.studies.prediction_errors`) of predictor ``control.conformal.predictor``, scored
on the split's TRAINING logs only, one score per non-overlapping window of
``control.conformal.window_steps`` samples of a log
(:func:`~mixedplatoon.studies.prediction_errors.window_scores`). A test log (it scores the model) or
a log the Monte Carlo's ``residual_replay`` human replays (``--replayed-logs``) is refused
(:func:`calibration_logs`).
"""

from __future__ import annotations

import json
import sys
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path

import numpy as np

from mixedplatoon.control.hv_predictor import check_predictor
from mixedplatoon.core.cli import stage_parser
from mixedplatoon.core.provenance import atomic_outputs, write_manifest
from mixedplatoon.data.logs import DriverLog, log_path, read_dataset
from mixedplatoon.models.arx import ArxModel
from mixedplatoon.models.conformal import ConformalTightening, conformal_quantile, level_key
from mixedplatoon.models.gp_predict import GPPredictor
from mixedplatoon.studies.prediction_errors import (
    PredictorSetup,
    loop_arx,
    open_loop_errors,
    window_scores,
)

#: Levels every record holds (besides control.p_def and the Monte Carlo's p_def sweep).
BASE_LEVELS = (0.8, 0.9, 0.95, 0.99)


class CalibrationError(ValueError):
    """A calibration set that would touch the logs that score the model or are replayed."""


def calibration_logs(train: Sequence[str], test: Iterable[str],
                     replayed: Iterable[str] = ()) -> list[str]:
    """The calibration logs: ``train``, checked disjoint from ``test`` and ``replayed``.

    Raises
    ------
    CalibrationError
        naming each training log that is also a test log or a replayed log.
    """
    bad = {log: why for why, logs in (("a test log", test), ("replayed by the Monte Carlo",
                                                               replayed))
           for log in logs if log in set(train)}
    if bad:
        raise CalibrationError(
            "conformal calibration logs: " + ", ".join(f"{log} is {why}" for log, why in
                                                       sorted(bad.items()))
            + "; expected the split's training logs only")
    if not train:
        raise CalibrationError("conformal calibration logs: none (the split has no training "
                               "logs)")
    return list(train)


def conformal_levels(p_def: float, sweep: Iterable[float]) -> list[float]:
    """The levels of a record: :data:`BASE_LEVELS`, ``p_def`` and the sweep's, sorted."""
    keys = {level_key(x): float(x) for x in (*BASE_LEVELS, p_def, *sweep)}
    return sorted(keys.values())


def calibration_scores(logs: Mapping[str, DriverLog], arx: ArxModel, gp,
                       setup: PredictorSetup, predictor: str, window_steps: int
                       ) -> np.ndarray:
    """Every calibration log's window scores, stacked: (windows, N) errors (m)."""
    return np.vstack([window_scores(open_loop_errors(log, arx, gp, setup, predictor).error_m,
                                    window_steps) for log in logs.values()])


def tightening(scores: np.ndarray, levels: Iterable[float], predictor: str,
               window_steps: int, logs: Sequence[str], split: str, gamma: float
               ) -> ConformalTightening:
    """The record of ``scores`` (windows, N): per level, ``q_j`` for ``j = 1..N``."""
    N = scores.shape[1]
    quantiles = {level_key(x): [conformal_quantile(scores[:, j], x) for j in range(N)]
                 for x in levels}
    return ConformalTightening(predictor, N, int(window_steps), quantiles,
                               [int(scores.shape[0])] * N, list(logs), split, float(gamma))


def calibrate(dataset: Path, description: Path | None, split: str, arx_path: Path,
              gp_path: Path, control: Mapping, levels: Sequence[float],
              replayed: Sequence[str]) -> ConformalTightening:
    """The record for one run directory (the module docstring)."""
    settings = control["conformal"]
    predictor = check_predictor(settings["predictor"],
                                "control parameter 'conformal.predictor'")
    desc, logs = read_dataset(dataset, description)
    ids = calibration_logs(desc.train, desc.test, replayed)
    arx = loop_arx(ArxModel.read(arx_path), control)
    gp = GPPredictor.from_npz(gp_path)
    scores = calibration_scores({i: logs[i] for i in ids}, arx, gp,
                                PredictorSetup.from_params(control), predictor,
                                settings["window_steps"])
    return tightening(scores, levels, predictor, settings["window_steps"], ids, split,
                      settings["gamma"])


def main(argv: list[str] | None = None) -> int:
    parser = stage_parser(__spec__.name, __doc__)
    parser.add_argument("--dataset", type=Path, required=True)
    parser.add_argument("--description", type=Path, default=None,
                        help="a split's dataset.json (default: the dataset's own)")
    parser.add_argument("--split", required=True, help="the split's name (paper: main run)")
    parser.add_argument("--arx", type=Path, required=True)
    parser.add_argument("--gp-sparse", type=Path, required=True)
    parser.add_argument("--control", required=True, help="the control parameters as JSON")
    parser.add_argument("--levels", required=True, help="JSON list of levels")
    parser.add_argument("--replayed-logs", default="[]",
                        help="JSON list of the logs the Monte Carlo replays (refused)")
    parser.add_argument("--out", type=Path, required=True)
    args = parser.parse_args(argv)
    control = json.loads(args.control)
    try:
        record = calibrate(args.dataset, args.description, args.split, args.arx,
                           args.gp_sparse, control, json.loads(args.levels),
                           json.loads(args.replayed_logs))
    except (CalibrationError, ValueError, KeyError) as err:
        print(f"calibrate_conformal: {err}", file=sys.stderr)
        return 2
    with atomic_outputs(args.out) as (tmp,):
        record.to_json(tmp)
    inputs = [args.arx, args.gp_sparse, *(log_path(args.dataset, i) for i in record.logs)]
    write_manifest(args.out.parent, "calibrate_conformal", inputs, [args.out],
                   {"control": control, "split": args.split, "levels": json.loads(args.levels)})
    q = record.quantile_m(0.95) if "0.95" in record.quantiles_m else None
    print(f"calibrate_conformal: {args.split}, predictor {record.predictor}, "
          f"{record.n_scores[0]} scores from {len(record.logs)} logs"
          + ("" if q is None else f"; q_j at 0.95: {np.round(q, 3).tolist()} m"))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
