"""How a model is scored on a driver log (eq. 8): which samples, and how the ARX starts.

Two conventions (``scoring``, a key of the identify, gp and evaluate stages):

- ``pipeline``: the log resampled to the ARX's sample time on a uniform grid, the ARX run free
  from a zero history before sample 0 (:func:`mixedplatoon.models.arx.free_run`), every sample
  scored.
- ``published``: what the authors' scripts do (REFERENCE.md section 3): the log at its own
  samples (about 10 Hz, not resampled), the ARX's first four outputs held at zero before its
  recursion starts, samples k = 1 .. N-2 scored (and used as GP training data).

The GP's input at sample k is ``a_{k-1} = (v_H[k-1], v_AV2[k-1])`` (eq. 4) in both; its
residual target is ``v_H[k] - ARX[k]``. Residual (training) data never include sample 0,
whose GP input is the zero history. :func:`residual_data` is the GP's training set built from
them (the gp stage's, and the plant calibration's), here so that building it needs no torch.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from mixedplatoon.data.logs import DriverLog, resample
from mixedplatoon.models import arx as arx_model
from mixedplatoon.models.arx import ARX_ORDER, ArxModel
from mixedplatoon.models.gp_predict import lagged_inputs

SCORINGS = ("pipeline", "published")


class GPTrainingError(ValueError):
    """Training data or settings a GP cannot be trained on."""


@dataclasses.dataclass(frozen=True)
class ScoredLog:
    """The scored samples of one log: sample index ``k`` into the (resampled) log, time,
    measured HV velocity, the ARX's prediction and the GP inputs ``a_{k-1}``."""

    log_id: str
    k: np.ndarray
    t_s: np.ndarray
    v_hv_mps: np.ndarray
    arx_mps: np.ndarray
    inputs: np.ndarray

    def residuals(self) -> tuple[np.ndarray, np.ndarray]:
        """GP training data of this log: inputs and targets ``v_H[k] - ARX[k]`` for k >= 1."""
        keep = self.k >= 1
        return self.inputs[keep], self.v_hv_mps[keep] - self.arx_mps[keep]


def scored_log(model: ArxModel, log: DriverLog, scoring: str) -> ScoredLog:
    """The samples of ``log`` that ``scoring`` scores, with the ARX driven by the measured AV 2
    velocity (see the module docstring)."""
    if scoring not in SCORINGS:
        raise ValueError(f"scoring {scoring!r}: expected one of {SCORINGS}")
    if scoring == "pipeline":
        sampled = resample(log, model.dt_s)
        prediction = arx_model.free_run(model, sampled["v_av2"])
        k = np.arange(len(prediction))
    else:
        sampled = log
        if len(log["v_hv"]) < ARX_ORDER + 2:
            raise ValueError(f"log {log.log_id}: {len(log['v_hv'])} samples; expected at least "
                             f"{ARX_ORDER + 2}")
        prediction = arx_model.free_run(model, sampled["v_av2"], held_outputs=ARX_ORDER)
        k = np.arange(1, len(prediction) - 1)
    inputs = lagged_inputs(sampled["v_hv"], sampled["v_av2"])
    return ScoredLog(log.log_id, k, sampled["t_s"][k], sampled["v_hv"][k], prediction[k],
                     inputs[k])


@dataclasses.dataclass(frozen=True)
class ResidualData:
    """Eq. (4): inputs ``a_{k-1}`` (n, 2) in m/s and targets ``v_H[k] - ARX[k]`` (n,) in m/s."""

    inputs: np.ndarray
    targets_mps: np.ndarray
    log_ids: tuple[str, ...]
    stride: int

    @property
    def n_points(self) -> int:
        return len(self.targets_mps)


def residual_data(model: ArxModel, logs: list[DriverLog], stride: int,
                  scoring: str = "pipeline") -> ResidualData:
    """Every ``stride``-th residual of the logs' concatenated residual data (eq. 4): inputs
    ``a_{k-1}`` and targets ``v_H[k] - ARX[k]`` on the samples ``scoring`` uses
    (:func:`scored_log`), the logs in the given order. With ``published`` and the paper's train
    logs in the authors' order this is the training set of ``GP_training.m`` (REFERENCE.md
    section 3: 2152 points on G1).

    Raises
    ------
    GPTrainingError
        for a ``stride`` that is not an integer >= 1, or no logs.
    """
    if int(stride) != stride or stride < 1:
        raise GPTrainingError(f"params key 'stride': {stride!r}, expected an integer >= 1")
    if not logs:
        raise GPTrainingError("residual data: no training logs given")
    parts = [scored_log(model, log, scoring).residuals() for log in logs]
    inputs = np.concatenate([p[0] for p in parts])[::stride]
    targets = np.concatenate([p[1] for p in parts])[::stride]
    return ResidualData(inputs, targets, tuple(log.log_id for log in logs), int(stride))
