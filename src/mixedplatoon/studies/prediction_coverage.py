"""Stage ``prediction_coverage``: how well the HV predictor's bounds cover, along the logs.

Command line (rule ``tabulate_prediction_coverage``)::

    python -m mixedplatoon.studies.prediction_coverage --dataset data/raw/g1 \\
        --arx results/<v>/identify/arx.json --gp-sparse results/<v>/gp/sparse.npz \\
        --control '<control params json>' --out results/<v>/tables/prediction_coverage.csv \\
        --fig-dir results/<v>/figures --manifest-dir results/<v>/prediction_coverage

For every predictor of :data:`~mixedplatoon.control.hv_predictor.HV_PREDICTORS`, run open-loop along
every log (:mod:`mixedplatoon.studies.prediction_errors`), for the training and the test logs apart,
every horizon step ``j = 1..N`` and nominal level ``p_def`` in ``LEVELS``: the share of samples
whose error ``e = p_HV,true - p_HV,pred`` lies at or below (a) the Gaussian bound
``Phi^-1(p_def) sqrt(Sigma_j)`` (the controller's tightening, eq. 17g) and (b) the conformal
bound ``q_j`` (calibrated on the training logs' window scores, exactly as
:mod:`mixedplatoon.studies.conformal_calibration` writes ``conformal.json``; on the training logs it
is in-sample), with Clopper-Pearson 95 % intervals. Columns:
:data:`~mixedplatoon.core.contract.PREDICTION_COVERAGE_COLUMNS`. The figure
``prediction_coverage`` shows coverage against the nominal level at ``j = N``, one panel per
predictor, and ``prediction_coverage_by_step`` coverage against ``j`` at ``p_def = 0.95``.
"""

from __future__ import annotations

import json
import sys
from collections.abc import Mapping, Sequence
from pathlib import Path
from statistics import NormalDist

import numpy as np
import pandas as pd

from mixedplatoon.control.hv_predictor import HV_PREDICTORS
from mixedplatoon.core.cli import stage_parser
from mixedplatoon.core.contract import PREDICTION_COVERAGE_COLUMNS
from mixedplatoon.core.provenance import atomic_outputs, write_manifest
from mixedplatoon.data.logs import read_dataset
from mixedplatoon.models.arx import ArxModel
from mixedplatoon.models.conformal import conformal_quantile
from mixedplatoon.models.gp_predict import GPPredictor
from mixedplatoon.studies.conformal_calibration import BASE_LEVELS, calibration_logs
from mixedplatoon.studies.prediction_errors import (
    PredictorSetup,
    loop_arx,
    open_loop_errors,
    window_scores,
)

LOG_SETS = ("train", "test")
FIGURES = ("prediction_coverage", "prediction_coverage_by_step")


def clopper_pearson(successes: int, trials: int) -> tuple[float, float]:
    """The exact (Clopper-Pearson) 95 % interval of ``successes`` of ``trials`` (SciPy's
    ``binomtest(...).proportion_ci(method="exact")``: the Beta quantiles, 0 and 1 at the
    ends, as :func:`mixedplatoon.studies.safety.clopper_pearson`)."""
    from scipy.stats import binomtest

    ci = binomtest(int(successes), int(trials)).proportion_ci(0.95, method="exact")
    return float(ci.low), float(ci.high)


def coverage_rows(predictor: str, log_set: str, errors: np.ndarray, std: np.ndarray,
                  calibration: np.ndarray, levels: Sequence[float]) -> list[dict]:
    """The table's rows of one predictor and log set.

    Parameters
    ----------
    errors, std : array (samples, N)
        errors ``p_true - p_pred`` (m) and predicted standard deviations ``sqrt(Sigma_j)`` (m).
    calibration : array (scores, N)
        the conformal scores (training logs' windows).
    levels
        nominal levels ``p_def``.
    """
    rows = []
    n = errors.shape[0]
    for level in levels:
        z = NormalDist().inv_cdf(level)
        for j in range(errors.shape[1]):
            e = errors[:, j]
            q = conformal_quantile(calibration[:, j], level)
            for bound, width in (("gaussian", z * std[:, j]),
                                 ("conformal", np.full(n, q))):
                covered = int(np.count_nonzero(e <= width))
                low, high = clopper_pearson(covered, n)
                rows.append({"predictor": predictor, "log_set": log_set, "bound": bound,
                             "p_def": float(level), "j": j + 1, "samples": n,
                             "covered": covered, "coverage": covered / n, "ci_low": low,
                             "ci_high": high, "mean_width_m": float(np.mean(width)),
                             "mean_error_m": float(e.mean()), "std_error_m": float(e.std()),
                             "calibration_scores": int(calibration.shape[0])})
    return rows


def coverage_table(dataset: Path, arx_path: Path, gp_path: Path, control: Mapping,
                   replayed: Sequence[str] = ()) -> pd.DataFrame:
    """The whole table of one run (module docstring)."""
    desc, logs = read_dataset(dataset)
    train = calibration_logs(desc.train, desc.test, replayed)
    sets = {"train": train, "test": list(desc.test)}
    arx = loop_arx(ArxModel.read(arx_path), control)
    gp = GPPredictor.from_npz(gp_path)
    setup = PredictorSetup.from_params(control)
    window = control["conformal"]["window_steps"]
    rows = []
    for predictor in HV_PREDICTORS:
        runs = {i: open_loop_errors(logs[i], arx, gp, setup, predictor) for i in desc.logs}
        calibration = np.vstack([window_scores(runs[i].error_m, window) for i in train])
        for log_set in LOG_SETS:
            errors = np.vstack([runs[i].error_m for i in sets[log_set]])
            std = np.vstack([runs[i].std_m for i in sets[log_set]])
            rows += coverage_rows(predictor, log_set, errors, std, calibration, BASE_LEVELS)
    return pd.DataFrame(rows, columns=list(PREDICTION_COVERAGE_COLUMNS))


def sharpest_predictor(table: pd.DataFrame, level: float = 0.95) -> tuple[str, dict]:
    """The predictor whose conformal bound at ``level`` is the narrowest on the training logs
    (mean of ``q_j`` over ``j``), and every predictor's mean ``q_j`` (m)."""
    rows = table[(table["bound"] == "conformal") & (table["log_set"] == "train")
                 & np.isclose(table["p_def"], level)]
    widths = rows.groupby("predictor")["mean_width_m"].mean()
    return str(widths.idxmin()), {k: float(v) for k, v in widths.items()}


def plot_coverage(table: pd.DataFrame, horizon: int, fig_dir: Path) -> list[Path]:
    """The two figures (module docstring)."""
    from mixedplatoon.core.plotting import save_figure, subplots

    colours = {"train": "tab:blue", "test": "tab:orange"}
    styles = {"gaussian": "o-", "conformal": "s--"}
    paths = []
    for name, x_key, fixed in (("prediction_coverage", "p_def", ("j", horizon)),
                               ("prediction_coverage_by_step", "j", ("p_def", 0.95))):
        fig, axes = subplots(1, len(HV_PREDICTORS), figsize=(4 * len(HV_PREDICTORS), 3.4),
                             sharey=True)
        axes = axes.ravel()
        for ax, predictor in zip(axes, HV_PREDICTORS):
            part = table[(table["predictor"] == predictor)
                         & np.isclose(table[fixed[0]], fixed[1])]
            for (log_set, bound), rows in part.groupby(["log_set", "bound"]):
                rows = rows.sort_values(x_key)
                ax.errorbar(rows[x_key], rows["coverage"],
                            yerr=[rows["coverage"] - rows["ci_low"],
                                  rows["ci_high"] - rows["coverage"]],
                            fmt=styles[bound], color=colours[log_set], ms=4, capsize=2,
                            label=f"{bound}, {log_set}")
            if x_key == "p_def":
                ax.plot([0.8, 0.99], [0.8, 0.99], "k:", lw=1, label="nominal")
                ax.set_xlabel("nominal level p_def")
            else:
                ax.axhline(0.95, color="k", ls=":", lw=1, label="nominal 0.95")
                ax.set_xlabel("horizon step j")
            ax.set_title(predictor)
            ax.grid(alpha=0.3)
        axes[0].set_ylabel(
            f"coverage of the HV position error ({fixed[0]} = {fixed[1]})")
        axes[-1].legend(fontsize=7, loc="lower right")
        paths += save_figure(fig, fig_dir / name)
    return paths


def main(argv: list[str] | None = None) -> int:
    parser = stage_parser(__spec__.name, __doc__)
    parser.add_argument("--dataset", type=Path, required=True)
    parser.add_argument("--arx", type=Path, required=True)
    parser.add_argument("--gp-sparse", type=Path, required=True)
    parser.add_argument("--control", required=True, help="the control parameters as JSON")
    parser.add_argument("--replayed-logs", default="[]",
                        help="JSON list of the logs the Monte Carlo replays")
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--fig-dir", type=Path, required=True)
    parser.add_argument("--manifest-dir", type=Path, required=True)
    args = parser.parse_args(argv)
    control = json.loads(args.control)
    try:
        table = coverage_table(args.dataset, args.arx, args.gp_sparse, control,
                               json.loads(args.replayed_logs))
    except (ValueError, KeyError) as err:
        print(f"prediction_coverage: {err}", file=sys.stderr)
        return 2
    with atomic_outputs(args.out) as (tmp,):
        table.to_csv(tmp, index=False)
    figures = plot_coverage(table, int(control["horizon"]), args.fig_dir)
    best, widths = sharpest_predictor(table)
    write_manifest(args.manifest_dir, "prediction_coverage",
                   [args.arx, args.gp_sparse], [args.out, *figures],
                   {"control": control, "sharpest_conformal_0.95": best,
                    "mean_q_0.95_train_m": widths})
    print(f"prediction_coverage: sharpest conformal bound at 0.95 on the training logs: {best} "
          f"(mean q_j, m: {json.dumps({k: round(v, 3) for k, v in widths.items()})})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
