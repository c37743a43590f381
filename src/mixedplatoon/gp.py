"""Stage ``gp``: residual data (eq. 4), exact and sparse GP corrections (eq. 3b-7), export.

The GP ``g(a_{k-1})`` with ``a_{k-1} = (v_H[k-1], v_AV2[k-1])`` learns what the free-running ARX
misses: its targets are ``v_H[k] - ARX[k]`` on the training logs. Both models are zero-mean GPs
with the ARD squared-exponential kernel (GPyTorch ``ScaleKernel(RBFKernel)``) and a Gaussian
likelihood, in float64:

- exact: GPyTorch ``ExactGP``; hyperparameters maximise the exact marginal likelihood
  (Cholesky of the whole training set), L-BFGS-B from deterministic starts, keep the best;
- sparse: GPyTorch SGPR (``InducingPointKernel``) with ``n_inducing`` inducing points whose
  locations are optimised, by the VFE bound (Titsias 2009, GPyTorch's SGPR objective) or by the
  FITC marginal likelihood; the posterior is GPyTorch's SGPR posterior (its default diagonal
  correction, i.e. training points weighted by ``sigma^2 + diag(K - Q)``).

Each trained model is exported as a :class:`~mixedplatoon.gp_predict.GPPredictor` (closed-form
mean and variance, no torch), and checked against the GPyTorch posterior before it is written.

Command line (Snakemake rule ``train_gp_models``)::

    python -m mixedplatoon.gp --dataset data/raw/g1 --arx results/<v>/identify/arx.json \\
        --params '<json>' --out-dir results/<v>/gp

A data split's job (rule ``fit_split_models``) adds ``--identify-params '<identify json>'
--fig-dir <dir>``: the identify stage runs first, in the same process, writing the folder of
``--arx`` and its figures into ``--fig-dir`` as its own command line would
(:func:`identify_then_run`), so the split pays Python's and the libraries' start-up once.

``--params`` keys: ``stride`` (every stride-th residual of the concatenated training logs),
``min_points``, ``seed``, ``threads`` (torch threads), ``check_points`` (random points of the
export check), ``exact`` with ``starts`` (list of ``lengthscale``, ``outputscale``,
``noise_variance`` as multiples of the input standard deviation and the target variance),
``bounds`` (the same names -> [low, high], same units), ``screen_stride`` and
``max_iterations``; ``sparse`` with ``method`` (``vfe`` or ``fitc``), ``n_inducing``,
``restarts``, ``max_iterations`` and ``refit_hyperparameters``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

import gpytorch
import numpy as np
import torch
from scipy.optimize import minimize

from mixedplatoon.arx import ArxModel
from mixedplatoon.constant_mean_gp import constant_mean_gp_mean, constant_mean_gp_weights
from mixedplatoon.gp_predict import INPUT_NAMES, GPPredictor
from mixedplatoon.logs import LogValidationError, read_dataset
from mixedplatoon.provenance import atomic_outputs, write_json_atomic, write_manifest
from mixedplatoon.scoring import GPTrainingError, residual_data  # torch-free (calibration's too)

SPARSE_METHODS = ("vfe", "fitc")
HYPER_NAMES = ("lengthscale", "outputscale", "noise_variance")
#: Relative tolerance of the export check against the GPyTorch posterior.
EXPORT_RTOL = 1e-7
_LOG_2PI = float(np.log(2.0 * np.pi))


@dataclasses.dataclass(frozen=True)
class Hyperparameters:
    """Kernel and likelihood: length scales (m/s, one per input), sigma_f^2, sigma^2 (m^2/s^2)."""

    lengthscales: tuple[float, ...]
    outputscale: float
    noise_variance: float

    def to_log(self) -> np.ndarray:
        return np.log(np.array([*self.lengthscales, self.outputscale, self.noise_variance]))

    @classmethod
    def from_log(cls, log_values) -> Hyperparameters:
        values = np.exp(np.asarray(log_values, dtype=np.float64))
        return cls(tuple(float(v) for v in values[:-2]), float(values[-2]), float(values[-1]))

    def to_json(self) -> dict:
        return {"lengthscales": list(self.lengthscales), "outputscale": self.outputscale,
                "noise_variance": self.noise_variance}


@dataclasses.dataclass(frozen=True)
class ExactFit:
    """The exact GP's hyperparameters, its negative log marginal likelihood, how it was found."""

    hyper: Hyperparameters
    nlml: float
    n_points: int
    starts: tuple[dict, ...]
    n_evaluations: int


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


# --- training data ---------------------------------------------------------------------------

def check_training_data(inputs, targets, min_points: int, source: str = "GP training data"):
    """Refuse a training set that is malformed, not finite or smaller than ``min_points``.

    Returns the inputs (n, d) and targets (n,) as float64 arrays.

    Raises
    ------
    GPTrainingError
        naming ``source``, the row and column, and what was expected.
    """
    inputs = np.asarray(inputs, dtype=np.float64)
    targets = np.asarray(targets, dtype=np.float64)
    if inputs.ndim != 2 or targets.ndim != 1 or len(inputs) != len(targets):
        raise GPTrainingError(
            f"{source}: inputs of shape {inputs.shape} and targets of shape {targets.shape}; "
            "expected inputs (n, d) and targets (n,) with the same n"
        )
    names = INPUT_NAMES if inputs.shape[1] == len(INPUT_NAMES) else tuple(
        f"input {j}" for j in range(inputs.shape[1]))
    for array, columns in ((inputs, names), (targets[:, None], ("target",))):
        bad = ~np.isfinite(array)
        if bad.any():
            row, col = (int(i) for i in np.argwhere(bad)[0])
            raise GPTrainingError(
                f"{source}: row {row}, column {columns[col]!r} is {array[row, col]}; "
                "expected finite values (no NaN or infinity)"
            )
    if len(targets) < min_points:
        raise GPTrainingError(
            f"{source}: {len(targets)} point(s); expected at least {min_points} "
            "(params key 'min_points'; use more training logs or a smaller 'stride')"
        )
    return inputs, targets


# --- kernel in numpy/torch -------------------------------------------------------------------

def _kernel(a: torch.Tensor, b: torch.Tensor, lengthscales, outputscale) -> torch.Tensor:
    """ARD squared-exponential ``outputscale * exp(-0.5 |(a - b) / l|^2)``, (n, m)."""
    diff = a[:, None, :] / lengthscales - b[None, :, :] / lengthscales
    return outputscale * torch.exp(-0.5 * (diff * diff).sum(-1))


def _relative_scales(inputs: np.ndarray, targets: np.ndarray) -> tuple[np.ndarray, float]:
    """Input standard deviations and target variance: the units of starts and bounds."""
    std = inputs.std(axis=0)
    var = float(targets.var())
    return np.where(std > 0, std, 1.0), var if var > 0 else 1.0


def _log_box(inputs, targets, relative: dict) -> tuple[np.ndarray, np.ndarray]:
    """Log-space bounds of (lengthscales, outputscale, noise) from relative [low, high] pairs."""
    std, var = _relative_scales(inputs, targets)
    low = np.log(np.concatenate([relative["lengthscale"][0] * std,
                                 [relative["outputscale"][0] * var,
                                  relative["noise_variance"][0] * var]]))
    high = np.log(np.concatenate([relative["lengthscale"][1] * std,
                                  [relative["outputscale"][1] * var,
                                   relative["noise_variance"][1] * var]]))
    if np.any(low >= high):
        raise GPTrainingError(f"params key 'exact.bounds': {relative}; expected low < high")
    return low, high


# --- exact GP --------------------------------------------------------------------------------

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


def _lbfgs(fun, x0, bounds, max_iterations):
    return minimize(fun, x0, jac=True, method="L-BFGS-B", bounds=bounds,
                    options={"maxiter": int(max_iterations)})


def fit_exact(inputs, targets, params: dict) -> ExactFit:
    """Maximum marginal likelihood hyperparameters of the exact GP.

    L-BFGS-B in log parameters within ``params['bounds']`` from each of ``params['starts']``;
    with ``screen_stride`` s > 1 the starts run on every s-th point and the best one is then
    refined on all points (same optimum in practice, a fraction of the cost); the best start is
    kept. ``starts`` and ``bounds`` are multiples of the inputs' standard deviations
    (length scales) and of the targets' variance (outputscale, noise variance).
    """
    inputs, targets = check_training_data(inputs, targets, 2)
    if not params["starts"]:
        raise GPTrainingError("params key 'exact.starts': empty; expected at least one start")
    low, high = _log_box(inputs, targets, params["bounds"])
    bounds = list(zip(low, high))
    std, var = _relative_scales(inputs, targets)
    stride = int(params["screen_stride"])
    if stride < 1:
        raise GPTrainingError(f"params key 'exact.screen_stride': {stride}, expected >= 1")
    screen = _ExactObjective(inputs[::stride], targets[::stride])
    results = []
    for start in params["starts"]:
        missing = [k for k in HYPER_NAMES if k not in start]
        if missing:
            raise GPTrainingError(f"params key 'exact.starts': start {start} lacks {missing}")
        x0 = np.log(np.concatenate([start["lengthscale"] * std,
                                    [start["outputscale"] * var, start["noise_variance"] * var]]))
        x0 = np.clip(x0, low, high)
        solution = _lbfgs(screen, x0, bounds, params["max_iterations"])
        results.append((float(solution.fun), solution, start))
    best_value, best, _ = min(results, key=lambda r: r[0])
    if not np.isfinite(best_value):
        raise GPTrainingError("exact GP: no start reached a finite marginal likelihood")
    n_evaluations = screen.n_evaluations
    if stride > 1:
        full = _ExactObjective(inputs, targets)
        best = _lbfgs(full, best.x, bounds, params["max_iterations"])
        n_evaluations += full.n_evaluations
    starts = tuple({"start": dict(start), "n_points": screen.n, "nlml": value,
                    "iterations": int(sol.nit),
                    "hyperparameters": Hyperparameters.from_log(sol.x).to_json()}
                   for value, sol, start in results)
    return ExactFit(Hyperparameters.from_log(best.x), float(best.fun), len(targets), starts,
                    n_evaluations)


# --- sparse GP -------------------------------------------------------------------------------

def _sparse_terms(inducing, log_theta, x, y, method):
    """Shared algebra of the inducing-point models (torch, differentiable).

    With ``Luu Luu^T = Kuu`` and ``V = Luu^-1 Kuf``, ``Q = V^T V``; ``lam`` is the noise of the
    training points: ``sigma^2`` (VFE, DTC) or ``sigma^2 + diag(K - Q)`` (FITC and GPyTorch's
    SGPR posterior). Returns ``lam``, ``V``, the Cholesky factor of ``I + V lam^-1 V^T``, ``c``
    and the diagonal ``diag(K - Q)``.
    """
    d = x.shape[1]
    theta = torch.exp(log_theta)
    lengthscales, outputscale, noise = theta[:d], theta[d], theta[d + 1]
    kuu = _kernel(inducing, inducing, lengthscales, outputscale)
    luu, info = torch.linalg.cholesky_ex(kuu)
    if int(info) != 0:
        raise GPTrainingError("sparse GP: the inducing points' kernel matrix is not positive "
                              "definite (inducing points too close together)")
    v = torch.linalg.solve_triangular(luu, _kernel(inducing, x, lengthscales, outputscale),
                                      upper=False)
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
    lam, _, lb, c, gap, noise = _sparse_terms(inducing, log_theta, x, y, method)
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


def fit_sparse(inputs, targets, start_hyper: Hyperparameters, params: dict, seed: int,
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
    method = params["method"]
    if method not in SPARSE_METHODS:
        raise GPTrainingError(f"params key 'sparse.method': {method!r}, expected one of "
                              f"{SPARSE_METHODS}")
    m = int(params["n_inducing"])
    inputs, targets = check_training_data(inputs, targets, m + 1)
    distinct = np.unique(inputs, axis=0)
    if len(distinct) < m:
        raise GPTrainingError(f"sparse GP: {len(distinct)} distinct training inputs; expected "
                              f"at least n_inducing = {m}")
    if int(params["restarts"]) < 1:
        raise GPTrainingError(f"params key 'sparse.restarts': {params['restarts']}, expected >= 1")
    refit = bool(params["refit_hyperparameters"])
    n, d = inputs.shape
    scale, _ = _relative_scales(inputs, targets)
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
    for restart in range(int(params["restarts"])):
        z0 = initial_inducing_points(distinct / scale, m, rng).ravel()
        if refit:
            first = _lbfgs(hyper_only(z0), theta0, hyper_bounds, params["max_iterations"])
            solution = _lbfgs(joint, np.concatenate([z0, first.x]),
                              [(None, None)] * (m * d) + hyper_bounds, params["max_iterations"])
            flat_z, log_theta = solution.x[:m * d], solution.x[m * d:]
        else:
            solution = _lbfgs(z_only(theta0), z0, [(None, None)] * (m * d),
                              params["max_iterations"])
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


# --- GPyTorch models -------------------------------------------------------------------------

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


# --- export ----------------------------------------------------------------------------------

def _as_tensors(*arrays):
    return [torch.as_tensor(np.asarray(a, dtype=np.float64)) for a in arrays]


def export_exact(inputs, targets, hyper: Hyperparameters) -> GPPredictor:
    """Closed-form exact GP (eq. 7): ``alpha = (K + sigma^2 I)^-1 g``, ``var_minus = L^-1``."""
    x, y = _as_tensors(inputs, targets)
    ls = torch.tensor(hyper.lengthscales, dtype=torch.float64)
    k = _kernel(x, x, ls, hyper.outputscale)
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


#: ``gp.exact.hyperparameters``: the ARD zero-mean GP by maximum marginal likelihood (eq. 5-7),
#: or the published plant's isotropic constant-mean GP with the hyperparameters recovered from
#: the authors' closed-loop runs (:mod:`mixedplatoon.calibration`; the model is
#: :mod:`mixedplatoon.constant_mean_gp`).
EXACT_HYPERPARAMETERS = ("ml2", "calibrated")
#: Largest |beta| difference (m/s) between a calibration and the GLS beta on this stage's data.
CALIBRATION_BETA_TOL = 1e-9


def calibrated_weights(inputs, targets, record: dict) -> tuple[float, np.ndarray]:
    """``(beta, alpha)`` of the constant-mean GP at the calibration's length scale and
    noise-to-signal ratio (:func:`mixedplatoon.constant_mean_gp.constant_mean_gp_weights`)."""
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
    constant-mean GP (:func:`mixedplatoon.constant_mean_gp.constant_mean_gp_mean`, numpy/scipy; the
    export's weights come from torch) at ``x``. ``weights``: :func:`calibrated_weights`, if
    already computed."""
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
        _, _, lb, c, _, _ = _sparse_terms(z, torch.as_tensor(hyper.to_log()), x, y, "fitc")
        ls = torch.tensor(hyper.lengthscales, dtype=torch.float64)
        luu = torch.linalg.cholesky(_kernel(z, z, ls, hyper.outputscale))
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


def check_points(inputs: np.ndarray, n: int, seed: int) -> np.ndarray:
    """``n`` random points in the inputs' bounding box widened by 10 %, plus 20 inputs."""
    rng = np.random.default_rng(seed)
    low, high = inputs.min(axis=0), inputs.max(axis=0)
    pad = 0.1 * (high - low)
    box = rng.uniform(low - pad, high + pad, size=(n, inputs.shape[1]))
    return np.vstack([box, inputs[rng.choice(len(inputs), size=min(20, len(inputs)),
                                             replace=False)]])


# --- the stage's models ----------------------------------------------------------------------

def _checked(kind: str, error: dict, against: str) -> dict:
    if max(error.values()) > EXPORT_RTOL:
        raise GPTrainingError(f"{kind} GP export differs from {against} by {error} (relative); "
                              f"expected at most {EXPORT_RTOL}")
    return error


def ml2_exact(inputs, targets, params: dict, points) -> tuple[GPPredictor, dict, Hyperparameters]:
    """The ARD zero-mean exact GP by maximum marginal likelihood (eq. 5-7), exported from the
    hyperparameters as GPyTorch holds them and checked against its posterior at ``points``.
    Returns the predictor, its ``training.json`` entry and the hyperparameters (the sparse
    GP's start)."""
    started = time.perf_counter()
    exact = fit_exact(inputs, targets, params)
    seconds = time.perf_counter() - started
    print(f"gp: exact GP in {seconds:.1f} s ({exact.n_evaluations} evaluations): "
          f"{exact.hyper.to_json()}, nlml {exact.nlml:.3f}")
    model = exact_gpytorch_model(inputs, targets, exact.hyper)
    hyper = model_hyperparameters(model)
    predictor = export_exact(inputs, targets, hyper)
    error = _checked("exact", export_error(predictor, model, points), "the GPyTorch posterior")
    return predictor, {
        "model": "ARD SE, zero mean (ML-II)",
        "hyperparameters": hyper.to_json(),
        "nlml": exact.nlml,
        "nlml_gpytorch": gpytorch_nlml(model),
        "n_points": exact.n_points,
        "training_seconds": seconds,
        "n_evaluations": exact.n_evaluations,
        "starts": list(exact.starts),
        "export_error": error,
    }, exact.hyper


def calibrated_exact(inputs, targets, record: dict, train_logs, points
                     ) -> tuple[GPPredictor, dict]:
    """The published plant's GP (:func:`export_calibrated`), checked against a direct dense
    computation at ``points``; nothing is fitted (the hyperparameters are the calibration's).
    The export and the check share one dense factorisation (:func:`calibrated_weights`)."""
    weights = calibrated_weights(inputs, targets, record)
    predictor = export_calibrated(inputs, targets, record, train_logs, weights)
    error = _checked("calibrated exact", calibrated_export_error(predictor, inputs, targets,
                                                                 record, points, weights),
                     "the direct computation")
    return predictor, {
        "model": "isotropic SE, constant mean (published plant, calibrated)",
        "hyperparameters": {"lengthscales": predictor.lengthscales.tolist(),
                            "outputscale": predictor.outputscale,
                            "noise_variance": predictor.noise_variance,
                            "mean_offset": predictor.mean_offset},
        "n_points": len(targets),
        "training_seconds": 0.0,
        "export_error": error,
    }


def trained_sparse(inputs, targets, start: Hyperparameters, offset: float, params: dict,
                   points) -> tuple[GPPredictor, dict]:
    """The sparse GP on the targets less the exact GP's constant mean ``offset`` (0 for a
    zero-mean GP), from hyperparameters ``start``; exported with that offset, checked against
    GPyTorch's posterior at ``points``. Returns the predictor and its ``training.json``
    entry."""
    shifted = targets - offset
    started = time.perf_counter()
    sparse = fit_sparse(inputs, shifted, start, params["sparse"], int(params["seed"]),
                        _log_box(inputs, targets, params["exact"]["bounds"]))
    seconds = time.perf_counter() - started
    print(f"gp: sparse GP ({sparse.method}, {len(sparse.inducing_points)} inducing points) in "
          f"{seconds:.1f} s ({sparse.n_evaluations} evaluations): {sparse.hyper.to_json()}, "
          f"objective {sparse.objective:.3f}")
    model = sparse_gpytorch_model(inputs, shifted, sparse.hyper, sparse.inducing_points)
    hyper = model_hyperparameters(model)
    predictor = export_sparse(inputs, shifted, hyper, sparse.inducing_points)
    error = _checked("sparse", export_error(predictor, model, points), "the GPyTorch posterior")
    return dataclasses.replace(predictor, mean_offset=offset), {
        "method": sparse.method,
        "mean_offset": offset,
        "objective": {"vfe": "negative VFE bound (GPyTorch SGPR)",
                      "fitc": "negative FITC log marginal likelihood"}[sparse.method],
        "refit_hyperparameters": bool(params["sparse"]["refit_hyperparameters"]),
        "hyperparameters": hyper.to_json(),
        "nlml": sparse.objective,
        **({"nlml_gpytorch": gpytorch_nlml(model)} if sparse.method == "vfe" else {}),
        "n_points": sparse.n_points,
        "n_inducing": len(sparse.inducing_points),
        "training_seconds": seconds,
        "n_evaluations": sparse.n_evaluations,
        "restarts": list(sparse.restarts),
        "export_error": error,
    }


# --- CLI -------------------------------------------------------------------------------------

def _require(params: dict, keys, where="params"):
    missing = [k for k in keys if k not in params]
    if missing:
        raise GPTrainingError(f"{where}: missing key(s) {missing}")


def run(dataset_dir: Path, arx_path: Path, params: dict, out_dir: Path,
        description_path: Path | None = None, calibration_path: Path | None = None
        ) -> list[Path]:
    """Train, check and export the exact and the sparse GP of one variant (on the train logs
    of ``description_path`` when given, else of the folder's ``dataset.json``); return the
    paths written.

    With ``exact.hyperparameters: calibrated`` the exported exact GP is the published plant's
    (:func:`export_calibrated`, hyperparameters from ``calibration_path``); the ARD ML-II fit
    still runs (it starts the sparse GP) and is reported beside it in ``training.json``.
    """
    _require(params, ("stride", "scoring", "min_points", "seed", "threads", "check_points", "exact",
                      "sparse"))
    _require(params["exact"], ("hyperparameters", "starts", "bounds", "screen_stride",
                                "max_iterations"), "params key 'exact'")
    calibrated = params["exact"]["hyperparameters"] == "calibrated"
    if params["exact"]["hyperparameters"] not in EXACT_HYPERPARAMETERS:
        raise GPTrainingError(f"params key 'exact.hyperparameters': "
                              f"{params['exact']['hyperparameters']!r}, expected one of "
                              f"{EXACT_HYPERPARAMETERS}")
    if calibrated and calibration_path is None:
        raise GPTrainingError("exact.hyperparameters 'calibrated' needs the plant calibration "
                              "(--calibration results/<v>/published/plant_calibration.json)")
    _require(params["sparse"], ("method", "n_inducing", "restarts", "max_iterations",
                                "refit_hyperparameters"), "params key 'sparse'")
    arx_path = Path(arx_path)
    if not arx_path.exists():
        raise GPTrainingError(f"{arx_path}: ARX model not found (run the identify stage first)")
    model = ArxModel.read(arx_path)
    description, logs = read_dataset(dataset_dir, description_path)
    data = residual_data(model, [logs[i] for i in description.train], params["stride"],
                         params["scoring"])
    source = (f"residual data of train logs {list(description.train)} ({params['scoring']} "
              f"samples, ARX dt {model.dt_s} s), stride {data.stride}")
    inputs, targets = check_training_data(data.inputs, data.targets_mps,
                                          int(params["min_points"]), source)
    torch.set_num_threads(int(params["threads"]))
    torch.manual_seed(int(params["seed"]))
    print(f"gp: {data.n_points} training points ({source})")

    points = check_points(inputs, int(params["check_points"]), int(params["seed"]))
    if calibrated:
        record = json.loads(Path(calibration_path).read_text())
        exact_predictor, exact_summary = calibrated_exact(inputs, targets, record,
                                                          description.train, points)
        exact_summary["calibration"] = str(calibration_path)
        # The sparse GP approximates it: from its hyperparameters, on the targets less its
        # constant mean (added back on export).
        sf2 = float(record["outputscale"])
        sparse_start = Hyperparameters((float(record["lengthscale"]),) * inputs.shape[1], sf2,
                                       float(record["noise_to_signal"]) * sf2)
    else:
        exact_predictor, exact_summary, sparse_start = ml2_exact(inputs, targets,
                                                                 params["exact"], points)
    sparse_predictor, sparse_summary = trained_sparse(
        inputs, targets, sparse_start, exact_predictor.mean_offset, params, points)
    summary = {
        "n_points": data.n_points,
        "stride": data.stride,
        "dt": model.dt_s,
        "train_logs": list(description.train),
        "inputs": list(INPUT_NAMES),
        "seed": int(params["seed"]),
        "exact": exact_summary,
        "sparse": sparse_summary,
        "export_check": {"points": len(points), "max_relative_error": {
            "exact": exact_summary.pop("export_error"),
            "sparse": sparse_summary.pop("export_error")}},
        "training_seconds": exact_summary["training_seconds"] + sparse_summary["training_seconds"],
    }
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = [out_dir / "exact.npz", out_dir / "sparse.npz", out_dir / "residuals.npz"]
    with atomic_outputs(*paths) as (tmp_exact, tmp_sparse, tmp_data):
        exact_predictor.to_npz(tmp_exact)
        sparse_predictor.to_npz(tmp_sparse)
        np.savez(tmp_data, inputs=inputs, targets=targets, input_names=np.array(INPUT_NAMES))
    write_json_atomic(out_dir / "training.json", summary)
    outputs = [*paths, out_dir / "training.json"]
    inputs_used = [arx_path, description_path or Path(dataset_dir) / "dataset.json"]
    inputs_used += [Path(calibration_path)] if calibrated else []
    inputs_used += [Path(dataset_dir) / f"{i}.csv" for i in description.train]
    write_manifest(out_dir, "gp", inputs_used, outputs, params)
    return outputs


def identify_then_run(dataset_dir: Path, identify_params: dict, fig_dir: Path, arx_path: Path,
                      params: dict, out_dir: Path, description_path: Path | None = None,
                      calibration_path: Path | None = None) -> list[Path]:
    """The identify stage, then this one, in this process: return the paths both wrote.

    :func:`mixedplatoon.identify.run` writes ``arx_path``'s folder (``tf.json``, ``arx.json``,
    ``arx_rmse.csv``, its manifest) and its figures into ``fig_dir``; :func:`run` then trains on
    that ``arx.json``. Each stage reads and writes exactly what its own command line does, so
    the artifacts are those of two jobs.
    """
    # Only a data split's job identifies here; the main run's gp job need not load the stage.
    from mixedplatoon import identify

    arx_path = Path(arx_path)
    if arx_path.name != "arx.json":
        raise GPTrainingError(f"--arx {arx_path}: expected the identify stage's arx.json, "
                              "which it writes into that folder")
    outputs = identify.run(dataset_dir, identify_params, arx_path.parent, Path(fig_dir),
                           description_path)
    return outputs + run(dataset_dir, arx_path, params, out_dir, description_path,
                         calibration_path)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m mixedplatoon.gp",
                                     description=__doc__.splitlines()[0])
    parser.add_argument("--dataset", type=Path, required=True, help="dataset folder")
    parser.add_argument("--arx", type=Path, required=True, help="arx.json of the identify stage")
    parser.add_argument("--params", required=True, help="stage parameters as JSON")
    parser.add_argument("--out-dir", type=Path, required=True)
    parser.add_argument("--description", type=Path,
                        help="a dataset.json naming train/test logs of --dataset (a data split)")
    parser.add_argument("--calibration", type=Path,
                        help="plant_calibration.json (exact.hyperparameters: calibrated)")
    parser.add_argument("--identify-params",
                        help="identify stage parameters as JSON: identify first, writing --arx")
    parser.add_argument("--fig-dir", type=Path, help="the identify stage's figures (with "
                                                     "--identify-params)")
    args = parser.parse_args(argv)
    if (args.identify_params is None) != (args.fig_dir is None):
        parser.error("--identify-params and --fig-dir go together")
    try:
        if args.identify_params is None:
            run(args.dataset, args.arx, json.loads(args.params), args.out_dir,
                args.description, args.calibration)
        else:
            identify_then_run(args.dataset, json.loads(args.identify_params), args.fig_dir,
                              args.arx, json.loads(args.params), args.out_dir,
                              args.description, args.calibration)
    except (LogValidationError, GPTrainingError) as err:
        print(f"gp: invalid input: {err}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
