"""The car-following rows of the evaluation (issue 23): IDM, Gipps and IDM + GP on the test
logs, scored as the ARX rows are, the spacing table and the figure of all models.

- ``idm``, ``gipps``: the pooled fit (``identify/car_following.json``) run free along the
  logged AV 2 from the logged initial state (:mod:`mixedplatoon.models.car_following_fit`), read at
  the samples the variant's ``scoring`` scores (:func:`mixedplatoon.models.scoring.scored_log`);
- ``idm_gp``: ``IDM[k] + mu(a_{k-1})`` with the exact GP trained on the IDM's residuals
  (``gp/idm_exact.npz``), as ``gp_arx`` is ``ARX[k] + mu(a_{k-1})``.

Velocity RMSE goes into ``tables/rmse.csv`` (the contract's metric, beside the ARX rows);
the spacing RMSE (``p_hv`` of the model against the logged one, equal to the AV 2 - HV spacing
error) into a separate ``tables/spacing_rmse.csv`` (:data:`mixedplatoon.core.contract
.SPACING_RMSE_COLUMNS`) for the free-running models: ``arx`` (its velocity integrated by the
trapezoid from the logged position at the first scored sample), ``idm``, ``gipps``.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pandas as pd

from mixedplatoon.core.artifacts import read_json
from mixedplatoon.core.contract import SPACING_RMSE_COLUMNS, SPACING_RMSE_MODELS
from mixedplatoon.data.logs import DriverLog
from mixedplatoon.models.car_following_fit import (
    CarFollowingError,
    CarFollowingSettings,
    on_samples,
    read_car_following,
    sample_times,
)
from mixedplatoon.models.gp_predict import GPPredictor
from mixedplatoon.models.scoring import ScoredLog

#: rmse.csv rows of this module, in table order (after the ARX and GP+ARX rows).
FOLLOWING_MODELS = ("idm", "gipps", "idm_gp")
#: spacing_rmse.csv models: the free-running ones.
SPACING_MODELS = SPACING_RMSE_MODELS
LABELS = {"arx": "ARX", "gp_arx": "GP+ARX", "idm": "IDM", "gipps": "Gipps", "idm_gp": "IDM+GP"}


@dataclasses.dataclass(frozen=True)
class FollowingModels:
    """The pooled IDM and Gipps fits, their simulation settings and the IDM's GP."""

    settings: CarFollowingSettings
    params: dict
    idm_gp: GPPredictor

    @classmethod
    def read(cls, record_path: Path, gp_path: Path) -> FollowingModels:
        """From the car-following stage's ``car_following.json`` and ``idm_exact.npz``."""
        record = read_json(record_path, "car-following record", "fit_car_following_models",
                           ("pooled", "settings"))
        if not Path(gp_path).exists():
            raise CarFollowingError(f"{gp_path}: the IDM's GP not found (run the "
                                    "car-following stage first)")
        return cls(CarFollowingSettings.from_params(record["settings"]),
                   {m: read_car_following(record_path, m) for m in ("idm", "gipps")},
                   GPPredictor.from_npz(gp_path))


@dataclasses.dataclass(frozen=True)
class FollowingPrediction:
    """The car-following models on one log's scored samples: velocities (m/s) per
    :data:`FOLLOWING_MODELS`, HV positions (m) per :data:`SPACING_MODELS`, and the logged HV
    position and spacing there."""

    v_mps: dict
    p_hv_m: dict
    logged_p_hv_m: np.ndarray
    logged_spacing_m: np.ndarray


def predict_following(models: FollowingModels, log: DriverLog, scored: ScoredLog,
                      scoring: str) -> FollowingPrediction:
    """The models of :data:`FOLLOWING_MODELS` (and the ARX's integrated position) on the
    samples ``scored`` of ``log`` (module docstring)."""
    v, p = {}, {}
    for model in ("idm", "gipps"):
        p[model], v[model] = on_samples(model, models.params[model], log, scored, scoring,
                                        models.settings)
    mean, _ = models.idm_gp.predict(scored.inputs, include_noise=True)
    v["idm_gp"] = v["idm"] + mean
    t = sample_times(log, scored, scoring)
    t_log = log["t_s"] - log["t_s"][0]
    logged_p = np.interp(t, t_log, log["p_hv"])
    steps = np.diff(t) * 0.5 * (scored.arx_mps[1:] + scored.arx_mps[:-1])
    p["arx"] = logged_p[0] + np.concatenate([[0.0], np.cumsum(steps)])
    return FollowingPrediction(v, p, logged_p, np.interp(t, t_log, log["p_av2"]) - logged_p)


def spacing_table(log_ids: list[str], predictions: list[FollowingPrediction]) -> pd.DataFrame:
    """Columns :data:`SPACING_RMSE_COLUMNS`: each free-running model's spacing RMSE (m) on
    each log, then the mean over the logs."""
    rows = []
    for model in SPACING_MODELS:
        values = [float(np.sqrt(np.mean((f.p_hv_m[model] - f.logged_p_hv_m) ** 2)))
                  for f in predictions]
        rows += [{"model": model, "dataset": i, "rmse_m": v} for i, v in zip(log_ids, values)]
        rows.append({"model": model, "dataset": "mean", "rmse_m": float(np.mean(values))})
    return pd.DataFrame(rows, columns=list(SPACING_RMSE_COLUMNS))


def correction_gains(rmse: pd.DataFrame) -> dict | None:
    """What the GP correction is worth on each base model: ``1 - gp_arx / arx`` and
    ``1 - idm_gp / idm`` of the mean rows of ``tables/rmse.csv`` (fractions), the models'
    mean RMSE, and ``larger_on``: the base model whose correction gains more. None when a
    row is missing."""
    mean = rmse[rmse["dataset"] == "mean"].set_index("model")["rmse"]
    needed = ("arx", "gp_arx", "idm", "gipps", "idm_gp")
    if not set(needed) <= set(mean.index):
        return None
    gains = {"arx": float(1 - mean["gp_arx"] / mean["arx"]),
             "idm": float(1 - mean["idm_gp"] / mean["idm"])}
    return {"gain": gains, "larger_on": max(gains, key=gains.get),
            "mean_rmse": {m: float(mean[m]) for m in needed}}


def plot_following(log_ids, velocities: list[dict], logged_v: list[np.ndarray],
                   times: list[np.ndarray], spacings: list[FollowingPrediction],
                   rmse: pd.DataFrame, stem):
    """Small multiples, one row per test log: the HV velocity of every model against the
    logged one (left), the AV 2 - HV spacing of the free-running models (right)."""
    from mixedplatoon.core.plotting import save_figure, subplots

    fig, axes = subplots(len(log_ids), 2, figsize=(13.0, 2.8 * len(log_ids)), sharex=True)
    table = rmse.set_index(["model", "dataset"])["rmse"]
    colours = {"arx": "C0", "gp_arx": "C1", "idm": "C2", "gipps": "C3", "idm_gp": "C4"}
    for row, log_id in enumerate(log_ids):
        left, right = axes[row]
        left.plot(times[row], logged_v[row], "k", lw=1.2, label="HV logged")
        for model, v in velocities[row].items():
            left.plot(times[row], v, colours[model], lw=0.9,
                      label=f"{LABELS[model]} ({table[model, log_id]:.2f} m/s)")
        left.set_ylabel("v_hv (m/s)")
        left.set_title(f"test log {log_id}: HV velocity (RMSE)", fontsize=9)
        left.legend(fontsize=6, ncol=3)
        f = spacings[row]
        right.plot(times[row], f.logged_spacing_m, "k", lw=1.2, label="logged")
        for model in SPACING_MODELS:
            right.plot(times[row], f.logged_spacing_m + f.logged_p_hv_m - f.p_hv_m[model],
                       colours[model], lw=0.9, label=LABELS[model])
        right.set_ylabel("p_av2 - p_hv (m)")
        right.set_title(f"test log {log_id}: spacing of the free-running models", fontsize=9)
        right.legend(fontsize=6, ncol=4)
    for ax in axes[-1]:
        ax.set_xlabel("t (s)")
    fig.tight_layout()
    return save_figure(fig, stem)
