"""The exact GP's hyperparameters by maximum marginal likelihood (eq. 5-7; torch, float64).

Zero mean, ARD squared-exponential kernel, Gaussian likelihood: L-BFGS-B in log parameters
on the exact negative log marginal likelihood with its analytic gradient (Cholesky of the whole
training set), from deterministic starts; the best start is kept.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import torch
from scipy.optimize import minimize

from mixedplatoon.models.gp_data import (
    Hyperparameters,
    check_training_data,
    log_box,
    relative_scales,
)
from mixedplatoon.models.gp_settings import ExactSettings
from mixedplatoon.models.scoring import GPTrainingError

_LOG_2PI = float(np.log(2.0 * np.pi))


@dataclasses.dataclass(frozen=True)
class ExactFit:
    """The exact GP's hyperparameters, its negative log marginal likelihood, how it was found."""

    hyper: Hyperparameters
    nlml: float
    n_points: int
    starts: tuple[dict, ...]
    n_evaluations: int


class _ExactObjective:
    """Negative log marginal likelihood of the exact GP and its analytic gradient.

    In log parameters ``theta = log(l_1 .. l_d, sigma_f^2, sigma^2)``, with
    ``W = K^-1 - alpha alpha^T``: ``d nlml / d theta_j = 0.5 sum(W * dK/dtheta_j)``, where
    ``dK/dlog l_j = K_f * (x_j - x_j')^2 / l_j^2``, ``dK/dlog sigma_f^2 = K_f`` and
    ``dK/dlog sigma^2 = sigma^2 I``. That costs one Cholesky and one inverse per evaluation
    (autograd through the Cholesky costs several times more). The n x n work arrays are
    allocated once.
    """

    def __init__(self, inputs: np.ndarray, targets: np.ndarray):
        x = torch.as_tensor(inputs, dtype=torch.float64)
        self.y = torch.as_tensor(targets, dtype=torch.float64)
        self.n, self.d = x.shape
        self.sq = [(x[:, j, None] - x[None, :, j]) ** 2 for j in range(self.d)]
        self.kf = torch.empty((self.n, self.n), dtype=torch.float64)
        self.work = torch.empty_like(self.kf)
        self.chol = torch.empty_like(self.kf)
        self.info = torch.empty((), dtype=torch.int32)
        self.n_evaluations = 0

    def __call__(self, log_theta: np.ndarray) -> tuple[float, np.ndarray]:
        self.n_evaluations += 1
        theta = np.exp(log_theta)
        lengthscales, outputscale, noise = theta[:self.d], theta[self.d], theta[self.d + 1]
        kf, work, chol = self.kf, self.work, self.chol
        # The SE kernel (mixedplatoon.core.kernels) in torch, in place on the work arrays: its
        # per-input squared differences are also the gradient's.
        torch.mul(self.sq[0], -0.5 / lengthscales[0] ** 2, out=kf)
        for j in range(1, self.d):
            kf.add_(self.sq[j], alpha=-0.5 / lengthscales[j] ** 2)
        kf.exp_().mul_(outputscale)
        work.copy_(kf).diagonal().add_(noise)
        torch.linalg.cholesky_ex(work, out=(chol, self.info))
        if int(self.info) != 0:
            return float("inf"), np.zeros_like(log_theta)
        alpha = torch.cholesky_solve(self.y[:, None], chol)[:, 0]
        nlml = (0.5 * float(self.y @ alpha) + float(torch.log(chol.diagonal()).sum())
                + 0.5 * self.n * _LOG_2PI)
        torch.cholesky_inverse(chol, out=work)
        work.addr_(alpha, alpha, alpha=-1.0)                    # W
        noise_grad = 0.5 * noise * float(work.diagonal().sum())
        work.mul_(kf)                                           # W * K_f
        grad = [0.5 * float(torch.tensordot(work, sq)) / ls**2
                for sq, ls in zip(self.sq, lengthscales)]
        grad += [0.5 * float(work.sum()), noise_grad]
        return nlml, np.array(grad)


def exact_nlml(inputs, targets, hyper: Hyperparameters) -> float:
    """Negative log marginal likelihood of the exact GP (the training objective)."""
    return _ExactObjective(np.asarray(inputs, float), np.asarray(targets, float))(hyper.to_log())[0]


def lbfgs(fun, x0, bounds, max_iterations: int):
    """L-BFGS-B with ``fun`` returning (value, gradient), as every fit of the stage runs it."""
    return minimize(fun, x0, jac=True, method="L-BFGS-B", bounds=bounds,
                    options={"maxiter": int(max_iterations)})


def fit_exact(inputs, targets, params: ExactSettings) -> ExactFit:
    """Maximum marginal likelihood hyperparameters of the exact GP.

    L-BFGS-B in log parameters within ``params.bounds`` from each of ``params.starts``;
    with ``screen_stride`` s > 1 the starts run on every s-th point and the best one is then
    refined on all points (same optimum in practice, a fraction of the cost); the best start is
    kept. ``starts`` and ``bounds`` are multiples of the inputs' standard deviations
    (length scales) and of the targets' variance (outputscale, noise variance).
    """
    inputs, targets = check_training_data(inputs, targets, 2)
    low, high = log_box(inputs, targets, params.bounds)
    bounds = list(zip(low, high))
    std, var = relative_scales(inputs, targets)
    stride = params.screen_stride
    screen = _ExactObjective(inputs[::stride], targets[::stride])
    results = []
    for start in params.starts:
        x0 = np.log(np.concatenate([start["lengthscale"] * std,
                                    [start["outputscale"] * var, start["noise_variance"] * var]]))
        x0 = np.clip(x0, low, high)
        solution = lbfgs(screen, x0, bounds, params.max_iterations)
        results.append((float(solution.fun), solution, start))
    best_value, best, _ = min(results, key=lambda r: r[0])
    if not np.isfinite(best_value):
        raise GPTrainingError("exact GP: no start reached a finite marginal likelihood")
    n_evaluations = screen.n_evaluations
    if stride > 1:
        full = _ExactObjective(inputs, targets)
        best = lbfgs(full, best.x, bounds, params.max_iterations)
        n_evaluations += full.n_evaluations
    starts = tuple({"start": dict(start), "n_points": screen.n, "nlml": value,
                    "iterations": int(sol.nit),
                    "hyperparameters": Hyperparameters.from_log(sol.x).to_json()}
                   for value, sol, start in results)
    return ExactFit(Hyperparameters.from_log(best.x), float(best.fun), len(targets), starts,
                    n_evaluations)
