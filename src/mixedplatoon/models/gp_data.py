"""The gp stage's training data and the units of its hyperparameters (numpy).

:func:`check_training_data` refuses a residual set
(:func:`mixedplatoon.models.scoring.residual_data`) a GP cannot be trained on;
:class:`Hyperparameters` are the ARD SE kernel's and the likelihood's, in the data's units (length
scales m/s, variances m^2/s^2); starts and bounds of the fits are relative to the data
(:func:`relative_scales`, :func:`log_box`); :func:`check_points` are where an export is compared
with its reference.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping

import numpy as np

from mixedplatoon.models.gp_predict import INPUT_NAMES
from mixedplatoon.models.scoring import GPTrainingError


@dataclasses.dataclass(frozen=True)
class Hyperparameters:
    """Kernel and likelihood: length scales (m/s, one per input), sigma_f^2, sigma^2 (m^2/s^2)."""

    lengthscales: tuple[float, ...]
    outputscale: float
    noise_variance: float

    def to_log(self) -> np.ndarray:
        """``log(l_1 .. l_d, sigma_f^2, sigma^2)``, the fits' parameters."""
        return np.log(np.array([*self.lengthscales, self.outputscale, self.noise_variance]))

    @classmethod
    def from_log(cls, log_values) -> Hyperparameters:
        """The inverse of :meth:`to_log`."""
        values = np.exp(np.asarray(log_values, dtype=np.float64))
        return cls(tuple(float(v) for v in values[:-2]), float(values[-2]), float(values[-1]))

    def to_json(self) -> dict:
        """As ``training.json`` records them."""
        return {"lengthscales": list(self.lengthscales), "outputscale": self.outputscale,
                "noise_variance": self.noise_variance}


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


def relative_scales(inputs: np.ndarray, targets: np.ndarray) -> tuple[np.ndarray, float]:
    """Input standard deviations and target variance: the units of starts and bounds."""
    std = inputs.std(axis=0)
    var = float(targets.var())
    return np.where(std > 0, std, 1.0), var if var > 0 else 1.0


def log_box(inputs, targets, relative: Mapping[str, tuple[float, float]]
            ) -> tuple[np.ndarray, np.ndarray]:
    """Log-space bounds of (lengthscales, outputscale, noise) from relative [low, high] pairs
    (``exact.bounds``, :class:`~mixedplatoon.models.gp_settings.ExactSettings`)."""
    std, var = relative_scales(inputs, targets)
    low = np.log(np.concatenate([relative["lengthscale"][0] * std,
                                 [relative["outputscale"][0] * var,
                                  relative["noise_variance"][0] * var]]))
    high = np.log(np.concatenate([relative["lengthscale"][1] * std,
                                  [relative["outputscale"][1] * var,
                                   relative["noise_variance"][1] * var]]))
    if np.any(low >= high):
        raise GPTrainingError(f"params key 'exact.bounds': {dict(relative)}; expected low < high")
    return low, high


def check_points(inputs: np.ndarray, n: int, seed: int) -> np.ndarray:
    """``n`` random points in the inputs' bounding box widened by 10 %, plus 20 inputs."""
    rng = np.random.default_rng(seed)
    low, high = inputs.min(axis=0), inputs.max(axis=0)
    pad = 0.1 * (high - low)
    box = rng.uniform(low - pad, high + pad, size=(n, inputs.shape[1]))
    return np.vstack([box, inputs[rng.choice(len(inputs), size=min(20, len(inputs)),
                                             replace=False)]])

