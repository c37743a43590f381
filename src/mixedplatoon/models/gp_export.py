"""Trained GPs in closed form: :class:`~mixedplatoon.models.gp_predict.GPPredictor` arrays (torch).

The exact GP (eq. 7), the published plant's constant-mean GP at the calibration's
hyperparameters (:mod:`mixedplatoon.models.constant_mean_gp`) and the inducing-point posterior
(GPyTorch's SGPR), each with the error measure it is checked by before it is written.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import torch

from mixedplatoon.models.constant_mean_gp import constant_mean_gp_mean, constant_mean_gp_weights
from mixedplatoon.models.gp_data import Hyperparameters
from mixedplatoon.models.gp_predict import GPPredictor
from mixedplatoon.models.gp_reference import gpytorch_posterior
from mixedplatoon.models.gp_sparse import se_kernel_torch, sparse_terms
from mixedplatoon.models.scoring import GPTrainingError

#: Largest |beta| difference (m/s) between a calibration and the GLS beta on this stage's data.
CALIBRATION_BETA_TOL = 1e-9


def _as_tensors(*arrays):
    """Each array as a float64 torch tensor."""
    return [torch.as_tensor(np.asarray(a, dtype=np.float64)) for a in arrays]


def export_exact(inputs, targets, hyper: Hyperparameters) -> GPPredictor:
    """Closed-form exact GP (eq. 7): ``alpha = (K + sigma^2 I)^-1 g``, ``var_minus = L^-1``."""
    x, y = _as_tensors(inputs, targets)
    ls = torch.tensor(hyper.lengthscales, dtype=torch.float64)
    k = se_kernel_torch(x, x, ls, hyper.outputscale)
    k.diagonal().add_(hyper.noise_variance)
    chol, info = torch.linalg.cholesky_ex(k)
    if int(info) != 0:
        raise GPTrainingError("exact GP export: K + sigma^2 I is not positive definite")
    alpha = torch.cholesky_solve(y[:, None], chol)[:, 0]
    inverse = torch.linalg.solve_triangular(chol, torch.eye(len(y), dtype=torch.float64),
                                            upper=False)
    return GPPredictor(
        kind="exact", points=x.numpy().copy(), lengthscales=np.array(hyper.lengthscales),
        outputscale=hyper.outputscale, noise_variance=hyper.noise_variance,
        alpha=alpha.numpy().copy(), var_minus=inverse.numpy().copy(),
        var_plus=np.zeros((0, len(y))),
    )


def calibrated_weights(inputs, targets, record: dict) -> tuple[float, np.ndarray]:
    """``(beta, alpha)`` of the constant-mean GP at the calibration's length scale and
    noise-to-signal ratio
    (:func:`mixedplatoon.models.constant_mean_gp.constant_mean_gp_weights`)."""
    return constant_mean_gp_weights(inputs, targets, float(record["lengthscale"]),
                                    float(record["noise_to_signal"]))


def export_calibrated(inputs, targets, record: dict, train_logs,
                      weights: tuple[float, np.ndarray] | None = None) -> GPPredictor:
    """The published plant's GP (REFERENCE.md section 4) in closed form: isotropic SE kernel,
    constant mean ``beta`` by generalised least squares, the calibrated length scale and
    noise-to-signal ratio of ``record`` (``plant_calibration.json``), its ``outputscale``.

    ``mean(x) = beta + k(x, X) @ alpha`` with ``alpha = (K + sigma^2 I)^-1 (y - beta)``: the
    zero-mean export (:func:`export_exact`) of the targets less beta, with the mean offset.
    On the calibration's own training logs beta must come out as the calibration's (else the
    data differ: refused); on other logs (a data split) the hyperparameters are kept and beta
    is that of the split's data. ``weights``: :func:`calibrated_weights`, if already computed.
    """
    ls, ratio, sf2 = (float(record[k]) for k in ("lengthscale", "noise_to_signal",
                                                  "outputscale"))
    beta, _ = calibrated_weights(inputs, targets, record) if weights is None else weights
    same_logs = list(train_logs) == list(record["training_logs"])
    if same_logs and abs(beta - float(record["beta"])) > CALIBRATION_BETA_TOL:
        raise GPTrainingError(f"plant calibration: beta {record['beta']!r} m/s, but the GP "
                              f"training data give {beta!r} m/s; expected the calibration's "
                              "training set (gp.scoring 'published', the paper's train logs)")
    d = np.asarray(inputs).shape[1]
    base = export_exact(inputs, np.asarray(targets) - beta,
                        Hyperparameters((ls,) * d, sf2, ratio * sf2))
    return dataclasses.replace(base, mean_offset=beta)


def calibrated_export_error(predictor: GPPredictor, inputs, targets, record: dict, x,
                            weights: tuple[float, np.ndarray] | None = None) -> dict:
    """Largest relative difference of the export's mean from a direct dense computation of the
    constant-mean GP (:func:`mixedplatoon.models.constant_mean_gp.constant_mean_gp_mean`,
    numpy/scipy; the export's weights come from torch) at ``x``. ``weights``:
    :func:`calibrated_weights`, if already computed."""
    direct = constant_mean_gp_mean(inputs, targets, float(record["lengthscale"]),
                                   float(record["noise_to_signal"]), x, weights)
    mean, _ = predictor.predict(x)
    return {"mean": float(np.max(np.abs(mean - direct)) / max(np.max(np.abs(direct)), 1e-300))}


def export_sparse(inputs, targets, hyper: Hyperparameters, inducing_points) -> GPPredictor:
    """Closed-form inducing-point posterior, the same as GPyTorch's SGPR posterior.

    With ``lam = sigma^2 + diag(K - Q)`` and ``B = Kuu + Kuf lam^-1 Kfu``:
    ``mean = k B^-1 Kuf lam^-1 g`` and ``var = kss - k Kuu^-1 k + k B^-1 k``, so
    ``var_minus = Luu^-1`` and ``var_plus = (I + V lam^-1 V^T)^-1/2 Luu^-1`` (``V = Luu^-1 Kuf``).
    """
    x, y, z = _as_tensors(inputs, targets, inducing_points)
    with torch.no_grad():
        _, _, lb, c, _, _ = sparse_terms(z, torch.as_tensor(hyper.to_log()), x, y, "fitc")
        ls = torch.tensor(hyper.lengthscales, dtype=torch.float64)
        luu = torch.linalg.cholesky(se_kernel_torch(z, z, ls, hyper.outputscale))
        eye = torch.eye(len(z), dtype=torch.float64)
        luu_inv = torch.linalg.solve_triangular(luu, eye, upper=False)
        var_plus = torch.linalg.solve_triangular(lb, luu_inv, upper=False)
        alpha = var_plus.T @ c
    return GPPredictor(
        kind="sparse", points=z.numpy().copy(), lengthscales=np.array(hyper.lengthscales),
        outputscale=hyper.outputscale, noise_variance=hyper.noise_variance,
        alpha=alpha.numpy().copy(), var_minus=luu_inv.numpy().copy(),
        var_plus=var_plus.numpy().copy(),
    )


def export_error(predictor: GPPredictor, model, x) -> dict:
    """Largest relative differences of mean and variance between export and GPyTorch at ``x``.

    Differences are relative to the largest absolute value over ``x`` (mean) and to the
    outputscale (variance), so values near zero do not inflate them.
    """
    mean, var = predictor.predict(x)
    ref_mean, ref_var = gpytorch_posterior(model, x)
    return {
        "mean": float(np.max(np.abs(mean - ref_mean)) / max(np.max(np.abs(ref_mean)), 1e-300)),
        "variance": float(np.max(np.abs(var - ref_var)) / predictor.outputscale),
    }
