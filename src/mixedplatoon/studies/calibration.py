"""The authors' plant GP, recovered from their published closed-loop runs (REFERENCE.md sec. 4).

The authors' simulated HV is ``v_H,gp[k] = max(0, ARX[k] + mu(v_H,gp[k-1], v_AV2[k-1]))``
(``data/published/README.md``), so every loop step with a positive HV velocity shows one value
of their plant GP's posterior mean ``mu`` at a known input (:func:`implied_gp_means`).

Their plant GP is MATLAB ``fitrgp`` with an isotropic squared-exponential kernel and a constant
mean ``beta`` (REFERENCE.md sec. 2 and 3), trained on the residual data of ``GP_training.m``
(:func:`mixedplatoon.models.scoring.residual_data` with scoring ``published``): the model of
:mod:`mixedplatoon.models.constant_mean_gp`, whose posterior mean depends on the length scale ``l``
(m/s), the noise-to-signal ratio ``r = sigma_n^2 / sigma_f^2`` and the data only.
:func:`fit_to_implied_means` finds the ``(l, r)`` that reproduce the published means; the
maximum-marginal-likelihood fit of the same model
(:func:`~mixedplatoon.models.constant_mean_gp.fit_ml2`) is the comparison. ``sigma_f^2`` cannot be
seen in the means; :func:`~mixedplatoon.models.constant_mean_gp.profiled_outputscale` gives the
value an exported predictor's variance uses (its ML-II estimate at the calibrated ``l`` and ``r``).

Two conventions of the authors' scripts matter to the last digit
(:mod:`mixedplatoon.models.scoring`, ``published``): the logs are used at their own samples (about
10 Hz, *not* resampled to a uniform grid), and their ARX holds its first four outputs at zero before
the recursion starts.

Everything here is numpy/scipy in float64; velocities in m/s.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import scipy.io
from scipy.linalg import cho_solve
from scipy.optimize import least_squares

from mixedplatoon.core.kernels import se_kernel, squared_distances
from mixedplatoon.core.provenance import sha256_of
from mixedplatoon.models.constant_mean_gp import (
    DEFAULT_STARTS,
    KERNEL_NAME,
    ConstantMeanGP,
    Ml2Fit,
    check_data,
    check_query,
    check_starts,
    log_box,
)

#: Loop steps of a published run: 241 rows of states (k = 0 .. 240), 240 of per-step values.
STATE_ROWS = 241
STEP_ROWS = 240
#: The arrays a published run must hold and their shapes (MATLAB column vectors are (n, 1)).
PUBLISHED_ARRAYS = {
    "AV_positions": (STATE_ROWS, 2),
    "AV_velocities": (STATE_ROWS, 2),
    "AV_accelerations": (STEP_ROWS, 2),
    "H_positions_gp": (STATE_ROWS, 1),
    "H_velocities_gp": (STEP_ROWS, 1),
    "H_velocities": (STEP_ROWS, 1),
    "mpc_cost": (STEP_ROWS, 1),
    "v_reference": (STATE_ROWS, 1),
    "ET": (STEP_ROWS, 1),
}
_ROW_MEANING = {STATE_ROWS: "one state per loop step k = 0 .. 240",
                STEP_ROWS: "one value per loop step k = 0 .. 239"}


# --- published runs ---------------------------------------------------------------------------

@dataclasses.dataclass(frozen=True, eq=False)
class PublishedRun:
    """One of the authors' closed-loop runs, checked; arrays float64 and read-only.

    Column vectors of the file are flattened to 1-d. Rows are loop steps (T = 0.25 s).
    """

    path: str
    sha256: str
    av_positions_m: np.ndarray          # (241, 2): AV 1, AV 2
    av_velocities_mps: np.ndarray       # (241, 2)
    av_accelerations_mps2: np.ndarray   # (240, 2)
    hv_positions_m: np.ndarray          # (241,)  H_positions_gp
    hv_velocities_gp_mps: np.ndarray    # (240,)  ARX + plant GP mean, floored at 0
    hv_velocities_arx_mps: np.ndarray   # (240,)  the plant's ARX part alone (H_velocities)
    mpc_cost: np.ndarray                # (240,)
    v_reference_mps: np.ndarray         # (241,)
    step_times_s: np.ndarray            # (240,)  ET


def _published_array(contents: dict, name: str, path: Path) -> np.ndarray:
    expected = PUBLISHED_ARRAYS[name]
    if name not in contents:
        raise ValueError(
            f"{path}: array {name!r} missing; expected shape {expected} "
            f"({expected[0]} rows: {_ROW_MEANING[expected[0]]})"
        )
    raw = np.asarray(contents[name])
    if raw.dtype.kind not in "biuf":
        raise ValueError(f"{path}: array {name!r} has dtype {raw.dtype}; expected numbers "
                         f"of shape {expected}")
    if raw.shape != expected:
        raise ValueError(
            f"{path}: array {name!r} has shape {raw.shape}; expected {expected} "
            f"({expected[0]} rows: {_ROW_MEANING[expected[0]]})"
        )
    values = raw.astype(np.float64)
    bad = ~np.isfinite(values)
    if bad.any():
        row, col = (int(i) for i in np.argwhere(bad)[0])
        raise ValueError(f"{path}: array {name!r}, row {row}, column {col}: {values[row, col]}; "
                         "expected finite values")
    values = values[:, 0] if expected[1] == 1 else values
    values.setflags(write=False)
    return values


def read_published_run(path: str | Path, expected_sha256: str) -> PublishedRun:
    """Load one published run (MATLAB v5), verify its sha256 and its arrays' shapes.

    Parameters
    ----------
    path
        the ``.mat`` file (``data/published/README.md``).
    expected_sha256
        its hex sha256 from that README.

    Raises
    ------
    FileNotFoundError
        if ``path`` is not a file.
    ValueError
        naming the file: the checksum differs (expected and actual given), the file is not
        readable by ``scipy.io.loadmat``, or an array of :data:`PUBLISHED_ARRAYS` is missing,
        not numeric, not finite or of another shape (shape found and expected given).
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: published run not found")
    actual = sha256_of(path)
    if actual != expected_sha256.lower():
        raise ValueError(f"{path}: sha256 {actual}, expected {expected_sha256}; "
                         "not the published file (see data/published/README.md)")
    try:
        contents = scipy.io.loadmat(path)
    except (ValueError, OSError, NotImplementedError) as err:
        raise ValueError(f"{path}: not a readable MATLAB v5 file ({err})") from err
    arrays = {name: _published_array(contents, name, path) for name in PUBLISHED_ARRAYS}
    return PublishedRun(
        path=str(path), sha256=actual,
        av_positions_m=arrays["AV_positions"],
        av_velocities_mps=arrays["AV_velocities"],
        av_accelerations_mps2=arrays["AV_accelerations"],
        hv_positions_m=arrays["H_positions_gp"],
        hv_velocities_gp_mps=arrays["H_velocities_gp"],
        hv_velocities_arx_mps=arrays["H_velocities"],
        mpc_cost=arrays["mpc_cost"],
        v_reference_mps=arrays["v_reference"],
        step_times_s=arrays["ET"],
    )


def implied_gp_means(run: PublishedRun) -> tuple[np.ndarray, np.ndarray]:
    """The plant GP means a published run shows, and their inputs.

    At loop step k >= 1 the plant is ``H_velocities_gp[k] = max(0, H_velocities[k] +
    mu(H_velocities_gp[k-1], AV_velocities[k-1, 1]))``; where ``H_velocities_gp[k] > 0`` the
    floor is inactive and ``mu = H_velocities_gp[k] - H_velocities[k]``.

    Returns
    -------
    inputs_mps : (n, 2) array
        ``(H_velocities_gp[k-1], AV_velocities[k-1, 1])``, m/s.
    means_mps : (n,) array
        ``H_velocities_gp[k] - H_velocities[k]``, m/s.
    """
    v_gp, v_arx = run.hv_velocities_gp_mps, run.hv_velocities_arx_mps
    k = np.arange(1, len(v_gp))
    k = k[v_gp[k] > 0.0]
    inputs = np.column_stack([v_gp[k - 1], run.av_velocities_mps[k - 1, 1]])
    return inputs, v_gp[k] - v_arx[k]


class _MeanResiduals:
    """GP mean minus given means at query points, and its Jacobian in ``(log l, log r)``.

    With ``P = (K + r I)^-1``, ``w = P 1``, ``s = 1' w`` and ``dA`` the derivative of
    ``K + r I`` (``K * D2 / l^2`` for log l, ``r I`` for log r):
    ``d beta = -w' dA alpha / s``, ``d alpha = -P dA alpha - d beta w`` and
    ``d mean_q = d beta (1 - k_q' w) - k_q' P dA alpha + dk_q' alpha`` with
    ``dk_q = k_q * D2_q / l^2`` for log l (0 for log r). One factorisation serves both.
    """

    def __init__(self, gp: ConstantMeanGP, query_X: np.ndarray, query_means: np.ndarray):
        self.gp = gp
        self.d2_query = squared_distances(query_X, gp.X)
        self.means = query_means
        self.n_evaluations = 0
        self._cache: tuple[bytes, np.ndarray, np.ndarray] | None = None

    def _evaluate(self, log_theta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        key = np.asarray(log_theta, dtype=np.float64).tobytes()
        if self._cache is not None and self._cache[0] == key:
            return self._cache[1], self._cache[2]
        self.n_evaluations += 1
        gp = self.gp
        lengthscale, ratio = np.exp(log_theta)
        kernel = gp.kernel(lengthscale)
        chol = gp.factor(kernel, ratio, lengthscale)
        beta, alpha, inv_1 = gp.weights(chol)
        k_query = se_kernel(self.d2_query / lengthscale**2)
        residual = beta + k_query @ alpha - self.means
        d_kernel = kernel * gp.d2 / lengthscale**2
        d_a_alpha = np.column_stack([d_kernel @ alpha, ratio * alpha])   # dA alpha, (n, 2)
        d_beta = -(inv_1 @ d_a_alpha) / inv_1.sum()                       # (2,)
        p_d_a_alpha = cho_solve(chol, d_a_alpha, check_finite=False)
        jacobian = (np.outer(1.0 - k_query @ inv_1, d_beta) - k_query @ p_d_a_alpha)
        jacobian[:, 0] += (k_query * self.d2_query / lengthscale**2) @ alpha
        self._cache = (key, residual, jacobian)
        return residual, jacobian

    def residuals(self, log_theta) -> np.ndarray:
        return self._evaluate(log_theta)[0]

    def jacobian(self, log_theta) -> np.ndarray:
        return self._evaluate(log_theta)[1]



# --- calibration to the published means -------------------------------------------------------

@dataclasses.dataclass(frozen=True)
class CalibratedFit:
    """Hyperparameters that reproduce given GP means, and how well they do."""

    lengthscale: float           # m/s
    noise_to_signal: float       # sigma_n^2 / sigma_f^2
    beta: float                  # constant mean, m/s (GLS)
    rms_mean_error_mps: float    # RMS of (GP mean - given mean) over the query points
    max_abs_error_mps: float
    n_samples: int               # query points (given means)
    n_training_points: int
    n_evaluations: int           # GP mean evaluations over all starts
    starts: tuple[dict, ...]     # each start, where it ended and its RMS


def fit_to_implied_means(X, y, query_X, query_means,
                         starts: Sequence[Sequence[float]] = DEFAULT_STARTS) -> CalibratedFit:
    """Length scale and noise-to-signal ratio whose GP mean reproduces ``query_means``.

    Minimises ``sum((mean(query_X) - query_means)^2)`` over ``(log l, log r)`` with
    ``scipy.optimize.least_squares`` (trust-region reflective, analytic Jacobian,
    within :data:`~mixedplatoon.models.constant_mean_gp.LENGTHSCALE_BOUNDS_MPS` and
    :data:`~mixedplatoon.models.constant_mean_gp.NOISE_TO_SIGNAL_BOUNDS`) from each
    deterministic start; the start with the smallest RMS error is kept.

    Parameters
    ----------
    X, y
        training inputs (n, d) and targets (n,), m/s
        (:func:`mixedplatoon.models.scoring.residual_data`).
    query_X, query_means
        inputs (m, d) and the GP means seen there (m,), m/s (:func:`implied_gp_means`).
    starts
        (lengthscale_mps, noise_to_signal) pairs.
    """
    X, y = check_data(X, y, "training data")
    query_X = check_query(query_X, X.shape[1], "implied means")
    query_means = np.asarray(query_means, dtype=np.float64)
    if query_means.shape != (len(query_X),) or not np.isfinite(query_means).all():
        raise ValueError(f"implied means: shape {query_means.shape}, expected ({len(query_X)},) "
                         "finite values, one per row of query_X")
    starts = check_starts(starts)
    gp = ConstantMeanGP(X, y)
    objective = _MeanResiduals(gp, query_X, query_means)
    low, high = log_box()
    results = []
    for start in starts:
        x0 = np.clip(np.log(start), low, high)
        solution = least_squares(objective.residuals, x0, jac=objective.jacobian,
                                 bounds=(low, high), method="trf", x_scale=1.0,
                                 xtol=1e-14, ftol=1e-14, gtol=1e-14, max_nfev=200)
        results.append((float(np.sqrt(np.mean(solution.fun**2))), solution, start))
    rms, best, _ = min(results, key=lambda r: r[0])
    lengthscale, ratio = (float(v) for v in np.exp(best.x))
    beta = gp.fit_weights(lengthscale, ratio)[0]
    return CalibratedFit(
        lengthscale=lengthscale, noise_to_signal=ratio, beta=beta, rms_mean_error_mps=rms,
        max_abs_error_mps=float(np.max(np.abs(best.fun))), n_samples=len(query_means),
        n_training_points=len(y), n_evaluations=objective.n_evaluations,
        starts=tuple({"lengthscale": s[0], "noise_to_signal": s[1],
                      "end_lengthscale": float(np.exp(sol.x[0])),
                      "end_noise_to_signal": float(np.exp(sol.x[1])),
                      "rms_mean_error_mps": value, "status": int(sol.status)}
                     for value, sol, s in results),
    )


# --- record -----------------------------------------------------------------------------------

def calibration_record(
    calibrated: CalibratedFit,
    ml2: Ml2Fit,
    *,
    outputscale: float,
    ml2_rms_mean_error_mps: float | None = None,
    sources: Sequence[PublishedRun] = (),
) -> dict:
    """The calibration as a JSON-able dict.

    Keys: ``kernel`` (:data:`KERNEL_NAME`), ``lengthscale`` (m/s), ``noise_to_signal``,
    ``beta`` (m/s), ``n_samples`` (published means fitted), ``rms_mean_error_mps``,
    ``n_training_points``, ``outputscale`` (the sigma_f^2 an exported predictor uses, m^2/s^2;
    :func:`~mixedplatoon.models.constant_mean_gp.profiled_outputscale` at the calibrated ``l`` and
    ``r``) with ``noise_variance``
    ``= r * outputscale``, ``outputscale_rule``, ``sources`` (path and sha256 of each run),
    and ``ml2``: the ML-II fit (``lengthscale``, ``noise_to_signal``, ``beta``,
    ``outputscale``, ``noise_variance``, ``nlml``, ``n_points`` and, if given,
    ``rms_mean_error_mps``: its mean against the same published means).
    """
    if not (np.isfinite(outputscale) and outputscale > 0):
        raise ValueError(f"outputscale {outputscale!r}; expected a finite value > 0")
    ml2_part = {
        "lengthscale": ml2.lengthscale, "noise_to_signal": ml2.noise_to_signal,
        "beta": ml2.beta, "outputscale": ml2.outputscale, "noise_variance": ml2.noise_variance,
        "nlml": ml2.nlml, "n_points": ml2.n_points,
        "objective": "profiled ML (beta by GLS, sigma_f^2 closed form), L-BFGS-B over "
                     "log lengthscale and log noise_to_signal",
    }
    if ml2_rms_mean_error_mps is not None:
        ml2_part["rms_mean_error_mps"] = float(ml2_rms_mean_error_mps)
    return {
        "kernel": KERNEL_NAME,
        "lengthscale": calibrated.lengthscale,
        "noise_to_signal": calibrated.noise_to_signal,
        "beta": calibrated.beta,
        "n_samples": calibrated.n_samples,
        "rms_mean_error_mps": calibrated.rms_mean_error_mps,
        "max_abs_error_mps": calibrated.max_abs_error_mps,
        "n_training_points": calibrated.n_training_points,
        "outputscale": float(outputscale),
        "noise_variance": calibrated.noise_to_signal * float(outputscale),
        "outputscale_rule": "ML-II sigma_f^2 profiled at the calibrated lengthscale and "
                            "noise_to_signal: (y - beta)' (K + r I)^-1 (y - beta) / n",
        "sources": [{"path": run.path, "sha256": run.sha256} for run in sources],
        "ml2": ml2_part,
    }
