"""The constant-mean isotropic SE GP: the model family of the authors' plant GP (MATLAB ``fitrgp``).

Its posterior mean, with the constant mean ``beta`` by generalised least squares,

    mu(x) = beta + k(x, X) @ alpha,   alpha = (K + r I)^-1 (y - beta 1),
    beta = 1' (K + r I)^-1 y / 1' (K + r I)^-1 1,

with ``k`` the *unit-variance* SE kernel ``exp(-0.5 |x - x'|^2 / l^2)``
(:func:`mixedplatoon.core.kernels.se_kernel`) and ``r = sigma_n^2 / sigma_f^2``, depends on the
length scale ``l`` (m/s), the ratio ``r`` and the data only (:func:`constant_mean_gp_weights`).
:func:`fit_ml2` is the maximum-marginal-likelihood fit of the model (beta and sigma_f^2
profiled); :func:`profiled_outputscale` the ML-II sigma_f^2 at given ``l`` and ``r``.

The gp stage exports the calibrated plant with it (:mod:`mixedplatoon.models.gp_export`); the study
of the authors' runs (:mod:`mixedplatoon.studies.calibration`) fits ``(l, r)`` to their published
means.

Everything here is numpy/scipy in float64; velocities in m/s.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import numpy as np
from scipy.linalg import LinAlgError, cho_factor, cho_solve
from scipy.optimize import minimize

from mixedplatoon.core.kernels import se_kernel, squared_distances

#: Search box of the calibration and of ML-II: length scale (m/s) and sigma_n^2 / sigma_f^2.
LENGTHSCALE_BOUNDS_MPS = (1e-2, 1e3)
NOISE_TO_SIGNAL_BOUNDS = (1e-8, 1e4)
#: Deterministic starts (length scale m/s, noise-to-signal ratio) used when none are given.
DEFAULT_STARTS = ((1.0, 0.1), (3.0, 1.0), (0.5, 0.01))
#: The model's name in a calibration record.
KERNEL_NAME = "isotropic_se_constant_mean"
_LOG_2PI = float(np.log(2.0 * np.pi))


def check_data(X, y, source: str = "GP data") -> tuple[np.ndarray, np.ndarray]:
    """``X`` (n, d) and ``y`` (n,) as float64, n >= 2, finite; else a ValueError naming
    ``source``."""
    X = np.asarray(X, dtype=np.float64)
    y = np.asarray(y, dtype=np.float64)
    if X.ndim != 2 or y.ndim != 1 or len(X) != len(y) or len(y) < 2:
        raise ValueError(f"{source}: X of shape {X.shape} and y of shape {y.shape}; expected "
                         "X (n, d) and y (n,) with the same n >= 2")
    if not (np.isfinite(X).all() and np.isfinite(y).all()):
        raise ValueError(f"{source}: X or y holds NaN or infinity; expected finite values")
    return X, y


def check_query(query_X, d: int, source: str) -> np.ndarray:
    """Query points (m, d) as float64; else a ValueError naming ``source``."""
    query_X = np.asarray(query_X, dtype=np.float64)
    if query_X.ndim != 2 or query_X.shape[1] != d:
        raise ValueError(f"{source}: query_X of shape {query_X.shape}; expected (m, {d})")
    return query_X


def check_hyper(lengthscale: float, noise_to_signal: float) -> None:
    """Refuse a length scale (m/s) or noise-to-signal ratio that is not finite and > 0."""
    if not (np.isfinite(lengthscale) and lengthscale > 0):
        raise ValueError(f"lengthscale {lengthscale!r} m/s; expected a finite value > 0")
    if not (np.isfinite(noise_to_signal) and noise_to_signal > 0):
        raise ValueError(f"noise_to_signal {noise_to_signal!r}; expected a finite value > 0")


# --- the model -------------------------------------------------------------------------------

class ConstantMeanGP:
    """The GLS posterior mean's algebra on fixed data; squared distances computed once."""

    def __init__(self, X: np.ndarray, y: np.ndarray):
        self.X, self.y = X, y
        self.n = len(y)
        self.d2 = squared_distances(X, X)
        np.fill_diagonal(self.d2, 0.0)
        self.ones = np.ones(self.n)

    def kernel(self, lengthscale: float) -> np.ndarray:
        """Unit-variance kernel matrix ``K(X, X)`` (a new array)."""
        # Times 1 / l^2, not divided by l^2 as elsewhere here: the bits of the fits so far.
        kernel = np.multiply(self.d2, 1.0 / lengthscale**2)
        return se_kernel(kernel, out=kernel)

    def factor(self, kernel: np.ndarray, noise_to_signal: float, lengthscale: float,
               overwrite: bool = False):
        """Cholesky factor of ``K + r I`` (``kernel`` is overwritten if ``overwrite``)."""
        system = kernel if overwrite else kernel.copy()
        system[np.diag_indices(self.n)] += noise_to_signal
        try:
            return cho_factor(system, lower=True, overwrite_a=True, check_finite=False)
        except LinAlgError as err:
            raise ValueError(f"K + r I is not positive definite at lengthscale {lengthscale} "
                             f"m/s, noise_to_signal {noise_to_signal} ({err})") from err

    def weights(self, chol) -> tuple[float, np.ndarray, np.ndarray]:
        """``beta`` (GLS), ``alpha = (K + r I)^-1 (y - beta)`` and ``(K + r I)^-1 1``."""
        solved = cho_solve(chol, np.column_stack([self.y, self.ones]), check_finite=False)
        inv_y, inv_1 = solved[:, 0], solved[:, 1]
        beta = float(inv_1 @ self.y / inv_1.sum())
        return beta, inv_y - beta * inv_1, inv_1

    def fit_weights(self, lengthscale: float, noise_to_signal: float):
        """:meth:`weights` at ``(l, r)``."""
        chol = self.factor(self.kernel(lengthscale), noise_to_signal, lengthscale, True)
        return self.weights(chol)


def constant_mean_gp_weights(X, y, lengthscale: float,
                             noise_to_signal: float) -> tuple[float, np.ndarray]:
    """Posterior-mean weights of the constant-mean isotropic SE GP.

    ``mean(x) = beta + k(x, X) @ alpha`` with ``k`` the unit-variance SE kernel
    (:func:`~mixedplatoon.core.kernels.se_kernel`), ``A = K(X, X) + r I``,
    ``r = noise_to_signal = sigma_n^2 / sigma_f^2``,
    ``beta = 1' A^-1 y / 1' A^-1 1`` (generalised least squares; also the maximum-likelihood
    beta for these ``l``, ``r``) and ``alpha = A^-1 (y - beta 1)``. ``sigma_f^2`` cancels.

    Parameters
    ----------
    X : (n, d) array
        training inputs (m/s).
    y : (n,) array
        training targets (m/s).
    lengthscale
        shared length scale of all inputs (m/s).
    noise_to_signal
        ``sigma_n^2 / sigma_f^2`` (dimensionless, > 0).

    Returns
    -------
    beta : float
        the constant mean (m/s).
    alpha : (n,) array
        weights of ``k(x, X)``.
    """
    X, y = check_data(X, y)
    check_hyper(lengthscale, noise_to_signal)
    beta, alpha, _ = ConstantMeanGP(X, y).fit_weights(lengthscale, noise_to_signal)
    return beta, alpha


def constant_mean_gp_mean(X, y, lengthscale: float, noise_to_signal: float,
                          query_X, weights: tuple[float, np.ndarray] | None = None) -> np.ndarray:
    """The posterior mean (m/s) of the constant-mean GP on ``(X, y)`` at ``query_X`` (m, d).

    ``weights`` are ``(beta, alpha)`` of :func:`constant_mean_gp_weights` at the same data and
    hyperparameters when the caller has them already (one factorisation of ``K + r I`` saved);
    by default they are computed here.
    """
    X, y = check_data(X, y)
    query_X = check_query(query_X, X.shape[1], "constant-mean GP mean")
    if weights is None:
        weights = constant_mean_gp_weights(X, y, lengthscale, noise_to_signal)
    beta, alpha = weights
    return beta + se_kernel(squared_distances(query_X, X) / lengthscale**2) @ alpha


def profiled_outputscale(X, y, lengthscale: float, noise_to_signal: float) -> float:
    """ML-II ``sigma_f^2`` (m^2/s^2) at fixed ``l`` and ``r``: ``z' (K + r I)^-1 z / n``.

    ``z = y - beta`` with ``beta`` by GLS. The posterior mean does not depend on
    ``sigma_f^2``; its variance does, ``sigma_f^2 (1 - k A^-1 k')`` plus
    ``r sigma_f^2`` for a new observation. This is the value that maximises the marginal
    likelihood given the calibrated ``l`` and ``r`` (beta and sigma_f^2 both profiled).
    """
    X, y = check_data(X, y)
    check_hyper(lengthscale, noise_to_signal)
    beta, alpha, _ = ConstantMeanGP(X, y).fit_weights(lengthscale, noise_to_signal)
    return float(alpha @ (y - beta) / len(y))


# --- search box and starts of the fits ----------------------------------------------------------

def log_box() -> tuple[np.ndarray, np.ndarray]:
    """Lower and upper bounds of ``(log l, log r)``: the log of the search box above."""
    return (np.log([LENGTHSCALE_BOUNDS_MPS[0], NOISE_TO_SIGNAL_BOUNDS[0]]),
            np.log([LENGTHSCALE_BOUNDS_MPS[1], NOISE_TO_SIGNAL_BOUNDS[1]]))


def check_starts(starts) -> list[tuple[float, float]]:
    """Starts as ``(lengthscale_mps, noise_to_signal)`` float pairs, each checked."""
    starts = [tuple(float(v) for v in s) for s in starts]
    if not starts or any(len(s) != 2 for s in starts):
        raise ValueError(f"starts {starts!r}: expected one or more (lengthscale_mps, "
                         "noise_to_signal) pairs")
    for lengthscale, ratio in starts:
        check_hyper(lengthscale, ratio)
    return starts


# --- maximum marginal likelihood (ML-II) ------------------------------------------------------

@dataclasses.dataclass(frozen=True)
class Ml2Fit:
    """ML-II fit of the constant-mean isotropic SE GP (beta and sigma_f^2 profiled)."""

    lengthscale: float           # m/s
    noise_to_signal: float
    beta: float                  # m/s
    outputscale: float           # sigma_f^2, m^2/s^2
    noise_variance: float        # sigma_n^2 = r sigma_f^2, m^2/s^2
    nlml: float                  # negative log marginal likelihood at the optimum
    n_points: int
    n_evaluations: int
    starts: tuple[dict, ...]


def _profiled_nlml(gp: ConstantMeanGP, log_theta) -> tuple[float, np.ndarray]:
    """Profiled negative log marginal likelihood and its gradient in ``(log l, log r)``.

    With ``A = K + r I``, ``z = y - beta``, ``a = A^-1 z`` and ``s2 = z' a / n``:
    ``nlml = n/2 log s2 + 1/2 log|A| + n/2 (1 + log 2 pi)`` and, beta and s2 being
    stationary, ``d nlml / d theta = 1/2 tr(A^-1 dA) - 1/2 a' dA a / s2``.
    """
    lengthscale, ratio = np.exp(log_theta)
    kernel = gp.kernel(lengthscale)
    chol = gp.factor(kernel, ratio, lengthscale)
    beta, a, _ = gp.weights(chol)
    s2 = float(a @ (gp.y - beta)) / gp.n
    log_det = 2.0 * float(np.log(np.diag(chol[0])).sum())
    nlml = 0.5 * gp.n * (np.log(s2) + 1.0 + _LOG_2PI) + 0.5 * log_det
    inverse = cho_solve(chol, np.eye(gp.n), check_finite=False)
    d_kernel = kernel * gp.d2 / lengthscale**2           # dA / dlog l
    grad_l = 0.5 * float(np.vdot(inverse, d_kernel)) - 0.5 * float(a @ d_kernel @ a) / s2
    grad_r = 0.5 * ratio * float(np.trace(inverse)) - 0.5 * ratio * float(a @ a) / s2
    return float(nlml), np.array([grad_l, grad_r])


def ml2_nlml(X, y, lengthscale: float, noise_to_signal: float) -> float:
    """The profiled negative log marginal likelihood that :func:`fit_ml2` minimises."""
    X, y = check_data(X, y)
    check_hyper(lengthscale, noise_to_signal)
    return _profiled_nlml(ConstantMeanGP(X, y), np.log([lengthscale, noise_to_signal]))[0]


def fit_ml2(X, y, starts: Sequence[Sequence[float]] = DEFAULT_STARTS) -> Ml2Fit:
    """Maximum marginal likelihood (ML-II) of the constant-mean isotropic SE GP.

    ``beta`` (GLS) and ``sigma_f^2`` (:func:`profiled_outputscale`) are profiled out in
    closed form: both are the exact maximisers of the Gaussian likelihood for given
    ``(l, r)`` (plain ML, not REML), so the joint optimum over
    ``(l, sigma_f^2, sigma_n^2, beta)`` is found by L-BFGS-B over ``(log l, log r)`` on the
    profiled objective with its analytic gradient, from each start; the best is kept. This is
    what MATLAB ``fitrgp`` maximises with ``'FitMethod','exact'`` (the authors instead chose
    sigma_n by Bayesian optimisation of a cross-validated loss).
    """
    X, y = check_data(X, y, "training data")
    starts = check_starts(starts)
    gp = ConstantMeanGP(X, y)
    n_evaluations = 0

    def objective(log_theta):
        nonlocal n_evaluations
        n_evaluations += 1
        try:
            return _profiled_nlml(gp, log_theta)
        except ValueError:   # K + r I numerically singular: reject the step
            return float("inf"), np.zeros(2)

    low, high = log_box()
    results = []
    for start in starts:
        x0 = np.clip(np.log(start), low, high)
        solution = minimize(objective, x0, jac=True, method="L-BFGS-B",
                            bounds=list(zip(low, high)),
                            options={"maxiter": 200, "ftol": 1e-13, "gtol": 1e-8})
        results.append((float(solution.fun), solution, start))
    nlml, best, _ = min(results, key=lambda r: r[0])
    if not np.isfinite(nlml):
        raise ValueError("ML-II: no start reached a finite marginal likelihood")
    lengthscale, ratio = (float(v) for v in np.exp(best.x))
    beta, alpha, _ = gp.fit_weights(lengthscale, ratio)
    outputscale = float(alpha @ (y - beta) / len(y))
    return Ml2Fit(
        lengthscale=lengthscale, noise_to_signal=ratio, beta=beta, outputscale=outputscale,
        noise_variance=ratio * outputscale, nlml=nlml, n_points=len(y),
        n_evaluations=n_evaluations,
        starts=tuple({"lengthscale": s[0], "noise_to_signal": s[1],
                      "end_lengthscale": float(np.exp(sol.x[0])),
                      "end_noise_to_signal": float(np.exp(sol.x[1])), "nlml": value,
                      "iterations": int(sol.nit)}
                     for value, sol, s in results),
    )

