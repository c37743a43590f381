"""A GP trained on the j-step residuals of the HV predictor as the MPC uses it (issue 24).

The GP of the gp stage learned the one-step residual of an ARX run free from a zero history
(eq. 4), but the MPC (predictor ``paper``) adds its mean to an ARX restarted from the measured
history, at the previous plan's points. This GP is trained on what that use needs: along each
training log, the predictor without a GP mean (``arx_measured``) is run open-loop
(:mod:`mixedplatoon.studies.prediction_errors`); the correction ``mu[j]`` the QP adds at horizon
step ``j = 1..N-1`` of the prediction made at ``k`` would have to be the velocity residual
``v_HV,true[k+j] - v_pred[k, j]``, and the QP evaluates it at the previous prediction's point
``i = j - 1 + shift`` (``gp_plan_shift_steps``), i.e. at ``(v_pred[k-1, i], v_AV2[k-1+i])``.
Those (input, target) pairs of every training log, every ``stride``-th kept, train an exact GP
(zero mean, ARD SE kernel, ML-II by :func:`mixedplatoon.models.gp_exact.fit_exact` with the gp
stage's ``exact`` settings), exported as a :class:`~mixedplatoon.models.gp_predict.GPPredictor` with
its variance. The coverage stage runs predictor ``paper`` with it as the GP: row ``jstep_gp``
(training logs in-sample: it was fitted on them).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from statistics import NormalDist

import numpy as np

from mixedplatoon.core.kernels import se_kernel
from mixedplatoon.core.layout import variant_layout
from mixedplatoon.data.logs import DriverLog, resample
from mixedplatoon.models.arx import ArxModel
from mixedplatoon.models.gp_predict import GPPredictor
from mixedplatoon.studies.prediction_errors import PredictorSetup, open_loop_errors

#: Label of the predictor (``paper`` with this GP) in the coverage table.
JSTEP_LABEL = "jstep_gp"


def jstep_pairs(log: DriverLog, arx: ArxModel, gp, setup: PredictorSetup
                ) -> tuple[np.ndarray, np.ndarray]:
    """The (inputs (n, 2), targets (n,)) of one log (module docstring); m/s."""
    run = open_loop_errors(log, arx, gp, setup, "arx_measured")
    sampled = resample(log, setup.dt_s)
    v_hv, v_av2 = sampled["v_hv"], sampled["v_av2"]
    v_pred, N, shift = run.v_pred_mps, setup.horizon_steps, setup.gp_plan_shift_steps
    inputs, targets = [], []
    for k in range(1, v_pred.shape[0]):
        for j in range(1, N):
            i = j - 1 + shift
            inputs.append((v_pred[k - 1, i], v_av2[k - 1 + i]))
            targets.append(v_hv[k + j] - v_pred[k, j])
    return np.array(inputs), np.array(targets)


def exact_predictor(inputs: np.ndarray, targets: np.ndarray, lengthscales, outputscale: float,
                    noise_variance: float) -> GPPredictor:
    """The exact GP of eq. (7) with these hyperparameters, mean and variance, as the gp
    stage's export holds it (``var_minus = L^-1``, ``K + sigma^2 I = L L^T``)."""
    x = np.asarray(inputs, dtype=np.float64)
    ls = np.asarray(lengthscales, dtype=np.float64)
    d = (x[:, None, :] - x[None, :, :]) / ls
    k = se_kernel(np.sum(d * d, axis=-1), outputscale)
    k[np.diag_indices_from(k)] += noise_variance
    chol = np.linalg.cholesky(k)
    alpha = np.linalg.solve(chol.T, np.linalg.solve(chol, np.asarray(targets, np.float64)))
    return GPPredictor("exact", x, ls, float(outputscale), float(noise_variance), alpha,
                       np.linalg.inv(chol), np.zeros((0, len(x))))


def train_jstep_gp(logs: Sequence[DriverLog], arx: ArxModel, gp, setup: PredictorSetup,
                   exact: Mapping, stride: int) -> GPPredictor:
    """The j-step GP of the training ``logs`` (every ``stride``-th pair), its hyperparameters by
    ML-II with the gp stage's ``exact`` settings."""
    from mixedplatoon.models.gp_exact import fit_exact
    from mixedplatoon.models.gp_settings import ExactSettings

    parts = [jstep_pairs(log, arx, gp, setup) for log in logs]
    inputs = np.concatenate([p[0] for p in parts])[::stride]
    targets = np.concatenate([p[1] for p in parts])[::stride]
    fit = fit_exact(inputs, targets, ExactSettings.from_params(exact))
    h = fit.hyper
    return exact_predictor(inputs, targets, h.lengthscales, h.outputscale, h.noise_variance)


def main(argv: list[str] | None = None) -> int:
    """``python -m mixedplatoon.studies.jstep_gp --variant <v> [--stride 48]``: the j-step GP
    trained on the variant's training logs, and the coverage at 0.95 of predictor ``paper`` with it
    beside ``control.conformal.predictor`` (a measurement, not a stage of the DAG)."""
    import argparse

    from mixedplatoon.core.config import load_config, stage_params
    from mixedplatoon.data.logs import read_dataset
    from mixedplatoon.models.conformal import conformal_quantile
    from mixedplatoon.studies.prediction_errors import loop_arx, window_scores

    parser = argparse.ArgumentParser(prog="python -m mixedplatoon.studies.jstep_gp")
    parser.add_argument("--variant", required=True)
    parser.add_argument("--results", default="results")
    parser.add_argument("--dataset", default="data/raw/g1")
    parser.add_argument("--stride", type=int, default=48,
                        help="every stride-th (input, target) pair trains the GP")
    args = parser.parse_args(argv)
    config = load_config()
    control = stage_params(config, args.variant, "control")
    desc, logs = read_dataset(args.dataset)
    run = variant_layout(args.results, args.variant)
    arx = loop_arx(ArxModel.read(run.arx_json), control)
    gp = GPPredictor.from_npz(run.gp_npz("sparse"))
    setup = PredictorSetup.from_params(control)
    jstep = train_jstep_gp([logs[i] for i in desc.train], arx, gp, setup,
                           stage_params(config, args.variant, "gp")["exact"], args.stride)
    print(f"{args.variant}: j-step GP on {jstep.n_points} pairs, length scales "
          f"{np.round(jstep.lengthscales, 3).tolist()} m/s, outputscale "
          f"{jstep.outputscale:.4g}, noise variance {jstep.noise_variance:.4g} (m/s)^2")
    window = control["conformal"]["window_steps"]
    for label, model, predictor in ((JSTEP_LABEL, jstep, "paper"),
                                    (control["conformal"]["predictor"], gp,
                                     control["conformal"]["predictor"])):
        runs = {i: open_loop_errors(logs[i], arx, model, setup, predictor) for i in desc.logs}
        scores = np.vstack([window_scores(runs[i].error_m, window) for i in desc.train])
        q = np.array([conformal_quantile(scores[:, j], 0.95) for j in range(scores.shape[1])])
        for name, ids in (("train", desc.train), ("test", desc.test)):
            e = np.vstack([runs[i].error_m for i in ids])
            s = np.vstack([runs[i].std_m for i in ids])
            gaussian = np.round((e <= NormalDist().inv_cdf(0.95) * s).mean(0), 3).tolist()
            print(f"  {label:>12} {name:>5}: Gaussian {gaussian}, conformal "
                  f"{np.round((e <= q).mean(0), 3).tolist()}, error std "
                  f"{np.round(e.std(0), 2).tolist()} m")
        print(f"  {label:>12} q_j at 0.95 {np.round(q, 3).tolist()} m (mean {q.mean():.2f} m)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
