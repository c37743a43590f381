"""Split-conformal quantiles of the HV position error, artifact ``control/conformal.json``.

The conformally calibrated GP-MPC (issue 24) tightens its HV gap constraint at horizon step
``j`` by ``q_j``: the one-sided conformal quantile of the j-step position error
``p_HV,true - p_HV,pred`` (m; positive: the HV is further ahead than predicted, the dangerous
side) of its own HV predictor, scored on calibration data (the training logs of the variant's
split only). With ``n`` exchangeable scores, the score of finite-sample rank
``ceil((n + 1) level)`` bounds a new score from above with probability at least ``level``
(Vovk et al. 2005; Angelopoulos and Bates 2023, sec. 1); with fewer than
``1 / (1 - level) - 1`` scores that rank exceeds ``n`` and the quantile is ``+inf``.

This module is the one definition of the rank, the quantile and the artifact's record
(:class:`ConformalTightening`): the stage that scores the predictor writes it, the controller
reads it.
"""

from __future__ import annotations

import dataclasses
import json
import math
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from mixedplatoon.core.artifacts import ArtifactError, read_json


def conformal_rank(n_scores: int, level: float) -> int:
    """The finite-sample rank ``ceil((n + 1) level)`` (1-based) of the conformal quantile.

    Parameters
    ----------
    n_scores
        number of calibration scores ``n`` (>= 0).
    level
        the promised coverage, in (0, 1).

    Returns
    -------
    int
        the rank; above ``n_scores`` when there are too few scores for the level.
    """
    if not 0.0 < level < 1.0:
        raise ValueError(f"conformal level {level!r}: expected a probability in (0, 1)")
    if n_scores < 0:
        raise ValueError(f"n_scores = {n_scores}: expected a count >= 0")
    # the product is rounded first so that, e.g., (19 + 1) * 0.95 = 19.000000000000004 is 19
    return math.ceil(round((n_scores + 1) * level, 9))


def conformal_quantile(scores: Sequence[float] | np.ndarray, level: float) -> float:
    """The one-sided split-conformal quantile of ``scores`` at ``level``.

    Parameters
    ----------
    scores : array (n,)
        calibration scores (here: j-step HV position errors, m); NaN is refused.
    level
        the promised coverage, in (0, 1).

    Returns
    -------
    float
        the score of rank :func:`conformal_rank` in ascending order; ``+inf`` when that rank
        exceeds the number of scores.
    """
    values = np.sort(np.asarray(scores, dtype=float).ravel())
    if np.isnan(values).any():
        raise ValueError(f"{int(np.isnan(values).sum())} NaN calibration scores")
    rank = conformal_rank(values.size, level)
    return math.inf if rank > values.size else float(values[rank - 1])


def level_key(level: float) -> str:
    """A level as a key of ``conformal.json`` (``"0.95"``), as p_def appears in paths."""
    return f"{float(level):g}"


@dataclasses.dataclass(frozen=True)
class ConformalTightening:
    """The record of ``results/<variant>/control/conformal.json``.

    Attributes
    ----------
    predictor : str
        the HV predictor whose errors were scored (config ``control.hv_predictor``: ``paper``,
        ``free_arx``, ...); the controller must use the same one.
    horizon_steps : int
        N: the quantiles are for ``j = 1..N``.
    window_steps : int
        scores are one per non-overlapping window of this many samples of a log (serial
        dependence: consecutive errors are not exchangeable, windows far apart nearly are).
    quantiles_m : dict
        level text (:func:`level_key`) -> ``q_j`` (m), ``j = 1..N``.
    n_scores : list of int
        number of calibration scores at each ``j = 1..N``.
    logs : list of str
        the calibration logs (training logs of the split only).
    split : str
        the data split whose training logs were used.
    gamma : float
        adaptive conformal inference rate (Gibbs and Candes 2021); 0 is the static method.
    """

    predictor: str
    horizon_steps: int
    window_steps: int
    quantiles_m: Mapping[str, Sequence[float]]
    n_scores: Sequence[int]
    logs: Sequence[str]
    split: str
    gamma: float = 0.0

    def __post_init__(self):
        for key, q in self.quantiles_m.items():
            if len(q) != self.horizon_steps:
                raise ValueError(f"conformal quantiles at level {key}: {len(q)} values, "
                                 f"expected horizon_steps = {self.horizon_steps}")
        if len(self.n_scores) != self.horizon_steps:
            raise ValueError(f"conformal n_scores: {len(self.n_scores)} values, expected "
                             f"horizon_steps = {self.horizon_steps}")

    def quantile_m(self, level: float) -> np.ndarray:
        """``q_j`` (m), ``j = 1..N``, at ``level`` (one of the recorded levels)."""
        key = level_key(level)
        if key not in self.quantiles_m:
            raise KeyError(f"no conformal quantiles at level {key}: recorded levels are "
                           f"{sorted(self.quantiles_m)}")
        return np.asarray(self.quantiles_m[key], dtype=float)

    def to_json(self, path: str | Path) -> None:
        """Write the record as JSON (``inf`` as the string ``"inf"``: JSON has no infinity)."""
        record = dataclasses.asdict(self)
        record["quantiles_m"] = {k: [_json_float(x) for x in q]
                                 for k, q in self.quantiles_m.items()}
        Path(path).write_text(json.dumps(record, indent=2) + "\n")

    @classmethod
    def from_mapping(cls, record: Mapping[str, object]) -> ConformalTightening:
        """The record from a parsed ``conformal.json``; a missing key is named."""
        names = [f.name for f in dataclasses.fields(cls)]
        required = [f.name for f in dataclasses.fields(cls)
                    if f.default is dataclasses.MISSING]
        missing = [k for k in required if k not in record]
        if missing:
            raise KeyError(f"conformal record: missing keys {missing}")
        values = {k: record[k] for k in names if k in record}
        values["quantiles_m"] = {k: [float(x) for x in q]
                                 for k, q in dict(values["quantiles_m"]).items()}
        return cls(**values)

    @classmethod
    def from_json(cls, path: str | Path) -> ConformalTightening:
        """Read ``conformal.json``; a file that is not one names itself."""
        required = [f.name for f in dataclasses.fields(cls)
                    if f.default is dataclasses.MISSING]
        record = read_json(path, "conformal quantile record", "rule calibrate_conformal",
                           keys=required)
        try:
            return cls.from_mapping(record)
        except (KeyError, ValueError, TypeError) as err:
            raise ArtifactError(f"{path}: not a conformal quantile record: {err}") from err


def _json_float(x: float) -> float | str:
    return "inf" if math.isinf(x) else float(x)
