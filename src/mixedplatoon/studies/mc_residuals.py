"""The ``residual_replay`` human's residual sequences, read from the held-out test logs.

The residuals ``v_H[k] - ARX[k]`` are scored as the variant's GP stage scores them
(:mod:`mixedplatoon.models.scoring`): one residual per ARX sample, applied one per loop step, as the
plant applies its ARX once per loop step.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np
import pandas as pd

from mixedplatoon.data.logs import log_path
from mixedplatoon.models.arx import ArxModel


def residual_lengths(dataset_dir: str | Path, log_ids: Sequence[str], arx_dt_s: float,
                     scoring: str) -> dict[str, int]:
    """How many residuals :func:`replay_residuals` gives per log, from the logs' times only
    (empty when a log is not there yet or not readable, before the ingest stage: the prepare
    job checks again)."""
    out = {}
    for log_id in log_ids:
        path = log_path(dataset_dir, log_id)
        try:
            t = pd.read_csv(path, usecols=["t_s"])["t_s"].to_numpy(dtype=float)
        except (OSError, ValueError, pd.errors.EmptyDataError):
            return {}
        if len(t) < 2:
            return {}
        if scoring == "pipeline":
            out[log_id] = int(np.floor((t[-1] - t[0]) / arx_dt_s + 1e-9))   # k = 1 .. n-1
        else:
            out[log_id] = len(t) - 2                                          # k = 1 .. N-2
    return out


def replay_residuals(arx: ArxModel, dataset_dir: str | Path, log_ids: Sequence[str],
                     scoring: str) -> dict[str, np.ndarray]:
    """Per log, the residuals ``v_H[k] - ARX[k]`` (k >= 1) of the ARX driven by the log's AV 2
    velocity, scored as ``scoring`` says (the GP stage's training targets, every sample)."""
    from mixedplatoon.data.logs import read_description, read_log
    from mixedplatoon.models.scoring import scored_log

    limits = read_description(dataset_dir).sample_limits
    return {log_id: scored_log(arx, read_log(log_path(dataset_dir, log_id), limits),
                               scoring).residuals()[1]
            for log_id in log_ids}

