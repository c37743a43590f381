"""The sparse (inducing-point) GP's fit: GPyTorch's SGPR objective (VFE) or FITC (torch).

Inducing points are chosen by k-means++ seeding and then optimised with (optionally) the
hyperparameters, by L-BFGS-B with torch's gradients; the restart with the lowest objective is
kept. :func:`sparse_terms` is the algebra the fit and the export
(:func:`mixedplatoon.models.gp_export.export_sparse`) share.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import torch

from mixedplatoon.models.gp_data import Hyperparameters, check_training_data, relative_scales
from mixedplatoon.models.gp_exact import lbfgs
from mixedplatoon.models.gp_settings import SPARSE_METHODS, SparseSettings
from mixedplatoon.models.scoring import GPTrainingError

_LOG_2PI = float(np.log(2.0 * np.pi))


@dataclasses.dataclass(frozen=True)
class SparseFit:
    """The sparse GP's hyperparameters, inducing points (m, d) and its training objective."""

    hyper: Hyperparameters
    inducing_points: np.ndarray
    method: str
    objective: float
    n_points: int
    restarts: tuple[dict, ...]
    n_evaluations: int


def se_kernel_torch(a: torch.Tensor, b: torch.Tensor, lengthscales, outputscale) -> torch.Tensor:
    """ARD squared-exponential ``outputscale * exp(-0.5 |(a - b) / l|^2)``, (n, m).

    :func:`mixedplatoon.core.kernels.se_kernel` in torch: the sparse fit differentiates through it.
    """
    diff = a[:, None, :] / lengthscales - b[None, :, :] / lengthscales
    return outputscale * torch.exp(-0.5 * (diff * diff).sum(-1))


def sparse_terms(inducing, log_theta, x, y, method):
    """Shared algebra of the inducing-point models (torch, differentiable).

    With ``Luu Luu^T = Kuu`` and ``V = Luu^-1 Kuf``, ``Q = V^T V``; ``lam`` is the noise of the
    training points: ``sigma^2`` (VFE, DTC) or ``sigma^2 + diag(K - Q)`` (FITC and GPyTorch's
    SGPR posterior). Returns ``lam``, ``V``, the Cholesky factor of ``I + V lam^-1 V^T``, ``c``
    and the diagonal ``diag(K - Q)``.
    """
    d = x.shape[1]
    theta = torch.exp(log_theta)
    lengthscales, outputscale, noise = theta[:d], theta[d], theta[d + 1]
    kuu = se_kernel_torch(inducing, inducing, lengthscales, outputscale)
    luu, info = torch.linalg.cholesky_ex(kuu)
    if int(info) != 0:
        raise GPTrainingError("sparse GP: the inducing points' kernel matrix is not positive "
                              "definite (inducing points too close together)")
    kuf = se_kernel_torch(inducing, x, lengthscales, outputscale)
    v = torch.linalg.solve_triangular(luu, kuf, upper=False)
    gap = outputscale - (v * v).sum(0)
    # GPyTorch clamps the diagonal correction at zero; so does FITC here (VFE needs no clamp).
    lam = noise + torch.clamp(gap, min=0.0) if method == "fitc" else noise * torch.ones_like(y)
    v_scaled = v / torch.sqrt(lam)
    b = torch.eye(len(inducing), dtype=x.dtype) + v_scaled @ v_scaled.T
    lb = torch.linalg.cholesky(b)
    c = torch.linalg.solve_triangular(lb, v_scaled @ (y / torch.sqrt(lam))[:, None],
                                      upper=False)[:, 0]
    return lam, v, lb, c, gap, noise


def _sparse_objective_torch(inducing, log_theta, x, y, method):
    """Negative VFE bound (``method='vfe'``) or negative FITC log likelihood (``'fitc'``)."""
    lam, _, lb, c, gap, noise = sparse_terms(inducing, log_theta, x, y, method)
    value = (0.5 * ((y * y / lam).sum() - (c * c).sum()) + torch.log(lb.diagonal()).sum()
             + 0.5 * torch.log(lam).sum() + 0.5 * len(y) * _LOG_2PI)
    if method == "vfe":
        value = value + 0.5 * gap.sum() / noise
    return value


def sparse_objective(inputs, targets, inducing_points, hyper: Hyperparameters,
                     method: str) -> float:
    """The sparse GP's training objective at given inducing points and hyperparameters."""
    if method not in SPARSE_METHODS:
        raise GPTrainingError(f"params key 'sparse.method': {method!r}, expected one of "
                              f"{SPARSE_METHODS}")
    with torch.no_grad():
        return float(_sparse_objective_torch(
            torch.as_tensor(inducing_points, dtype=torch.float64),
            torch.as_tensor(hyper.to_log()), torch.as_tensor(inputs, dtype=torch.float64),
            torch.as_tensor(targets, dtype=torch.float64), method))


def initial_inducing_points(points: np.ndarray, m: int, rng: np.random.Generator) -> np.ndarray:
    """``m`` of ``points`` by k-means++ seeding: each next point drawn with probability
    proportional to its squared distance from those already chosen (spread out, never twice
    the same point, denser where the data are)."""
    chosen = [int(rng.integers(len(points)))]
    dist2 = ((points - points[chosen[0]]) ** 2).sum(axis=1)
    for _ in range(m - 1):
        total = dist2.sum()
        if total <= 0:
            raise GPTrainingError(f"sparse GP: fewer than {m} distinct training inputs")
        chosen.append(int(rng.choice(len(points), p=dist2 / total)))
        dist2 = np.minimum(dist2, ((points - points[chosen[-1]]) ** 2).sum(axis=1))
    return points[np.sort(chosen)]


def fit_sparse(inputs, targets, start_hyper: Hyperparameters, params: SparseSettings, seed: int,
               log_bounds: tuple[np.ndarray, np.ndarray] | None = None) -> SparseFit:
    """Inducing points (and hyperparameters, if ``refit_hyperparameters``) of the sparse GP.

    Each of ``restarts`` restarts takes ``n_inducing`` distinct training inputs, picked by
    :func:`initial_inducing_points` with ``numpy.random.default_rng(seed)``, as the initial
    inducing points and ``start_hyper`` (the exact GP's) as the initial hyperparameters. With
    ``refit_hyperparameters`` it first fits the hyperparameters alone at those inducing points,
    then everything jointly; without, only the inducing points move. L-BFGS-B on the objective
    of ``method`` (inducing points in units of the inputs' standard deviations); the restart
    with the lowest objective is kept. Hyperparameters stay within ``log_bounds`` (log space,
    as for the exact GP).
    """
    method = params.method
    m = params.n_inducing
    inputs, targets = check_training_data(inputs, targets, m + 1)
    distinct = np.unique(inputs, axis=0)
    if len(distinct) < m:
        raise GPTrainingError(f"sparse GP: {len(distinct)} distinct training inputs; expected "
                              f"at least n_inducing = {m}")
    refit = params.refit_hyperparameters
    n, d = inputs.shape
    scale, _ = relative_scales(inputs, targets)
    x = torch.as_tensor(inputs, dtype=torch.float64)
    y = torch.as_tensor(targets, dtype=torch.float64)
    scale_t = torch.as_tensor(np.tile(scale, m))
    n_evaluations = 0

    def objective(flat_z, log_theta):
        """Value and gradient; ``flat_z`` scaled inducing points, both numpy or None (fixed)."""
        nonlocal n_evaluations
        n_evaluations += 1
        z = torch.tensor(flat_z, dtype=torch.float64, requires_grad=True)
        theta = torch.tensor(log_theta, dtype=torch.float64, requires_grad=True)
        try:
            value = _sparse_objective_torch((z * scale_t).reshape(m, d), theta, x, y, method)
        except (GPTrainingError, torch.linalg.LinAlgError):
            return float("inf"), None, None
        value.backward()
        return float(value.detach()), z.grad.numpy().copy(), theta.grad.numpy().copy()

    def hyper_only(z0):
        def fun(log_theta):
            value, _, grad = objective(z0, log_theta)
            return value, (grad if grad is not None else np.zeros_like(log_theta))
        return fun

    def joint(flat):
        value, gz, gt = objective(flat[:m * d], flat[m * d:])
        return value, (np.concatenate([gz, gt]) if gz is not None else np.zeros_like(flat))

    def z_only(log_theta):
        def fun(flat_z):
            value, gz, _ = objective(flat_z, log_theta)
            return value, (gz if gz is not None else np.zeros_like(flat_z))
        return fun

    low, high = log_bounds if log_bounds is not None else (
        np.full(d + 2, -np.inf), np.full(d + 2, np.inf))
    hyper_bounds = [(float(lo), float(hi)) for lo, hi in zip(low, high)]
    theta0 = np.clip(start_hyper.to_log(), low, high) if refit else start_hyper.to_log()
    rng = np.random.default_rng(seed)
    results = []
    for restart in range(params.restarts):
        z0 = initial_inducing_points(distinct / scale, m, rng).ravel()
        if refit:
            first = lbfgs(hyper_only(z0), theta0, hyper_bounds, params.max_iterations)
            solution = lbfgs(joint, np.concatenate([z0, first.x]),
                             [(None, None)] * (m * d) + hyper_bounds, params.max_iterations)
            flat_z, log_theta = solution.x[:m * d], solution.x[m * d:]
        else:
            solution = lbfgs(z_only(theta0), z0, [(None, None)] * (m * d),
                             params.max_iterations)
            flat_z, log_theta = solution.x, theta0
        results.append((float(solution.fun), restart, int(solution.nit), flat_z, log_theta))
    best_value, _, _, flat_z, log_theta = min(results, key=lambda r: (r[0], r[1]))
    if not np.isfinite(best_value):
        raise GPTrainingError(f"sparse GP ({method}): no restart reached a finite objective")
    hyper = Hyperparameters.from_log(log_theta) if refit else start_hyper
    summary = tuple({"restart": r, "objective": value, "iterations": nit}
                    for value, r, nit, _, _ in results)
    return SparseFit(hyper, (flat_z.reshape(m, d) * scale).copy(), method, best_value, n,
                     summary, n_evaluations)
