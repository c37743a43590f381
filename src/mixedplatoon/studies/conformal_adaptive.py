"""Adaptive conformal inference (Gibbs and Candes 2021) of the HV bound, along the logs.

Not a stage of the DAG: a measurement of what the rate ``gamma`` of ``control.conformal`` would
do, run by hand::

    python -m mixedplatoon.studies.conformal_adaptive --variant consistent [--gammas 0 0.005 0.01]

Per horizon step ``j`` the level is updated from the run's own observed errors,
``alpha <- alpha + gamma (alpha_0 - miss)``, ``alpha_0 = 1 - p_def``, ``miss = 1`` when the
error exceeded its bound; the error of the prediction made at ``k`` for step ``j`` is known
``j`` steps later, so the bound at ``k`` uses the misses of predictions up to ``k - j``. The
bound is the conformal quantile of the calibration scores at level ``1 - alpha``
(``+inf`` when that level reaches 1: the constraint cannot be met, the controller's slack
takes it; ``-inf`` when it falls to 0). ``gamma = 0`` is the static bound. Printed per
``gamma``: coverage (j = 1..N) when each training log is scored with the quantiles of the
other training logs (leave one training log out: the choice of ``gamma`` on training data
only), and on the test logs with the quantiles of all training logs, with the share of
infinite bounds and the mean finite ``q_N``.
"""

from __future__ import annotations

import math

import numpy as np

from mixedplatoon.core.cli import stage_parser
from mixedplatoon.core.layout import variant_layout
from mixedplatoon.models.conformal import conformal_quantile


def _quantile(sorted_scores: np.ndarray, level: float) -> float:
    if level >= 1.0:
        return math.inf
    if level <= 0.0:
        return -math.inf
    return conformal_quantile(sorted_scores, level)


def adaptive_bounds(errors: np.ndarray, scores: np.ndarray, p_def: float, gamma: float
                    ) -> tuple[np.ndarray, np.ndarray]:
    """The adaptive bounds ``q[k, j]`` (m) along one log, and whether each covers its error.

    Parameters
    ----------
    errors : array (K, N)
        the log's errors ``p_true - p_pred`` (m), row k, column j - 1.
    scores : array (n, N)
        the calibration scores (m).
    p_def
        the promised coverage.
    gamma
        the adaptation rate (0: the static conformal bound).
    """
    errors = np.asarray(errors, dtype=float)
    K, N = errors.shape
    bounds, covered = np.empty((K, N)), np.zeros((K, N), dtype=bool)
    alpha0 = 1.0 - p_def
    for j in range(N):
        ranked = np.sort(np.asarray(scores, dtype=float)[:, j])
        alpha = alpha0
        for k in range(K):
            seen = k - (j + 1)              # the latest prediction whose step-j error is known
            if seen >= 0:
                alpha += gamma * (alpha0 - float(not covered[seen, j]))
            bounds[k, j] = _quantile(ranked, 1.0 - alpha)
            covered[k, j] = errors[k, j] <= bounds[k, j]
    return bounds, covered


def main(argv: list[str] | None = None) -> int:
    from mixedplatoon.core.config import load_config, stage_params
    from mixedplatoon.data.logs import read_dataset
    from mixedplatoon.models.arx import ArxModel
    from mixedplatoon.models.gp_predict import GPPredictor
    from mixedplatoon.studies.prediction_errors import (
        PredictorSetup,
        loop_arx,
        open_loop_errors,
        window_scores,
    )

    parser = stage_parser(__spec__.name, __doc__)
    parser.add_argument("--variant", required=True)
    parser.add_argument("--results", default="results")
    parser.add_argument("--dataset", default="data/raw/g1")
    parser.add_argument("--p-def", type=float, default=0.95)
    parser.add_argument("--gammas", type=float, nargs="+",
                        default=[0.0, 0.002, 0.005, 0.01, 0.02, 0.05])
    args = parser.parse_args(argv)
    control = stage_params(load_config(), args.variant, "control")
    settings = control["conformal"]
    desc, logs = read_dataset(args.dataset)
    run = variant_layout(args.results, args.variant)
    arx = loop_arx(ArxModel.read(run.arx_json), control)
    gp = GPPredictor.from_npz(run.gp_npz("sparse"))
    setup = PredictorSetup.from_params(control)
    errors = {i: open_loop_errors(logs[i], arx, gp, setup, settings["predictor"]).error_m
              for i in desc.logs}
    window = settings["window_steps"]
    print(f"{args.variant}, predictor {settings['predictor']}, p_def {args.p_def}, "
          f"coverage at j = 1..N")
    for gamma in args.gammas:
        held_out = []
        for out in desc.train:
            scores = np.vstack([window_scores(errors[i], window) for i in desc.train
                                if i != out])
            held_out.append(adaptive_bounds(errors[out], scores, args.p_def, gamma)[1])
        train = np.vstack(held_out).mean(axis=0)
        scores = np.vstack([window_scores(errors[i], window) for i in desc.train])
        runs = [adaptive_bounds(errors[i], scores, args.p_def, gamma) for i in desc.test]
        q = np.vstack([r[0] for r in runs])
        test = np.vstack([r[1] for r in runs]).mean(axis=0)
        finite = np.isfinite(q[:, -1])
        print(f"gamma {gamma:g}: training logs (one left out) {np.round(train, 3).tolist()}, "
              f"test logs {np.round(test, 3).tolist()}; infinite bounds "
              f"{100 * float(np.mean(~np.isfinite(q))):.2f} %, mean finite q_N "
              f"{float(q[finite, -1].mean()):.2f} m")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
