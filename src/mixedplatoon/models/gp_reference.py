"""The GPyTorch models the exported GPs are checked against (float64, exact Cholesky).

``ExactGP`` with ``ScaleKernel(RBFKernel)`` and a zero mean, and SGPR
(``InducingPointKernel``), set to given hyperparameters: their posterior and training objective
are the reference of the stage's own fits and exports.
"""

from __future__ import annotations

import gpytorch
import numpy as np
import torch

from mixedplatoon.models.gp_data import Hyperparameters


def _gpytorch_settings():
    """Exact Cholesky everywhere: no iterative solvers, no fast approximations."""
    return (gpytorch.settings.max_cholesky_size(10**6),
            gpytorch.settings.fast_computations(covar_root_decomposition=False, log_prob=False,
                                                solves=False))


class _ExactGP(gpytorch.models.ExactGP):
    def __init__(self, x, y, likelihood, d):
        super().__init__(x, y, likelihood)
        self.mean_module = gpytorch.means.ZeroMean()
        self.covar_module = gpytorch.kernels.ScaleKernel(
            gpytorch.kernels.RBFKernel(ard_num_dims=d))

    def forward(self, x):
        return gpytorch.distributions.MultivariateNormal(self.mean_module(x), self.covar_module(x))


class _SparseGP(gpytorch.models.ExactGP):
    def __init__(self, x, y, likelihood, inducing):
        super().__init__(x, y, likelihood)
        self.mean_module = gpytorch.means.ZeroMean()
        self.base_covar_module = gpytorch.kernels.ScaleKernel(
            gpytorch.kernels.RBFKernel(ard_num_dims=x.shape[1]))
        self.covar_module = gpytorch.kernels.InducingPointKernel(
            self.base_covar_module, inducing_points=inducing, likelihood=likelihood)

    def forward(self, x):
        return gpytorch.distributions.MultivariateNormal(self.mean_module(x), self.covar_module(x))


def _likelihood() -> gpytorch.likelihoods.GaussianLikelihood:
    # Positive() instead of the default GreaterThan(1e-4): the optimiser's bounds rule the noise.
    return gpytorch.likelihoods.GaussianLikelihood(
        noise_constraint=gpytorch.constraints.Positive()).double()


def _set_hyper(kernel: gpytorch.kernels.ScaleKernel, likelihood, hyper: Hyperparameters):
    kernel.base_kernel.lengthscale = torch.tensor([hyper.lengthscales], dtype=torch.float64)
    kernel.outputscale = torch.tensor(hyper.outputscale, dtype=torch.float64)
    likelihood.noise = torch.tensor([hyper.noise_variance], dtype=torch.float64)


def _get_hyper(kernel: gpytorch.kernels.ScaleKernel, likelihood) -> Hyperparameters:
    """The hyperparameters as the model holds them (after its constraint transforms)."""
    return Hyperparameters(
        tuple(float(v) for v in kernel.base_kernel.lengthscale.detach().reshape(-1)),
        float(kernel.outputscale.detach()), float(likelihood.noise.detach().reshape(-1)[0]))


def exact_gpytorch_model(inputs, targets, hyper: Hyperparameters) -> _ExactGP:
    """The exact GP as a GPyTorch ``ExactGP`` (float64, eval mode) with given hyperparameters."""
    x = torch.as_tensor(np.asarray(inputs, float))
    y = torch.as_tensor(np.asarray(targets, float))
    likelihood = _likelihood()
    model = _ExactGP(x, y, likelihood, x.shape[1]).double()
    _set_hyper(model.covar_module, likelihood, hyper)
    return model.eval()


def sparse_gpytorch_model(inputs, targets, hyper: Hyperparameters, inducing_points) -> _SparseGP:
    """The sparse GP as GPyTorch SGPR (``InducingPointKernel``; float64, eval mode)."""
    x = torch.as_tensor(np.asarray(inputs, float))
    y = torch.as_tensor(np.asarray(targets, float))
    likelihood = _likelihood()
    inducing = torch.as_tensor(np.array(inducing_points, dtype=np.float64))
    model = _SparseGP(x, y, likelihood, inducing).double()
    _set_hyper(model.base_covar_module, likelihood, hyper)
    return model.eval()


def model_hyperparameters(model) -> Hyperparameters:
    """The hyperparameters a GPyTorch model built here holds."""
    kernel = model.base_covar_module if isinstance(model, _SparseGP) else model.covar_module
    return _get_hyper(kernel, model.likelihood)


def gpytorch_posterior(model, x) -> tuple[np.ndarray, np.ndarray]:
    """GPyTorch's posterior mean and variance of the latent function at ``x`` (n, d)."""
    model.eval()
    model.likelihood.eval()
    cholesky, fast = _gpytorch_settings()
    with torch.no_grad(), cholesky, fast:
        posterior = model(torch.as_tensor(np.atleast_2d(np.asarray(x, dtype=np.float64))))
        return posterior.mean.numpy().copy(), posterior.variance.numpy().copy()


def gpytorch_nlml(model) -> float:
    """GPyTorch's training objective at the model's parameters, times n: exact negative log
    marginal likelihood for ``ExactGP``, negative VFE bound for SGPR (its added loss term)."""
    x, y = model.train_inputs[0], model.train_targets
    model.train()
    model.likelihood.train()
    try:
        cholesky, fast = _gpytorch_settings()
        with torch.no_grad(), cholesky, fast:
            mll = gpytorch.mlls.ExactMarginalLogLikelihood(model.likelihood, model)
            return -float(mll(model(x), y)) * len(y)
    finally:
        model.eval()
        model.likelihood.eval()
