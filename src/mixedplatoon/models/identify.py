"""Stage ``identify``: driver-mean profiles, transfer-function fit (eq. 1), ARX (eq. 2).

Command line (Snakemake rule ``identify_driver_model``)::

    python -m mixedplatoon.models.identify --dataset data/raw/g1 --params '<json>' \
        --out-dir results/<v>/identify --fig-dir results/<v>/figures

``--params`` keys: ``model_dt_s`` (s), ``tf_source`` (``fitted`` or ``reference``),
``reference_tf`` (K, Tz, Tw, gamma, Td), ``profiles_from`` (``all`` or ``train`` logs),
``fit`` with ``bounds`` (name -> [low, high]) and ``starts`` (list of name -> value).
"""

from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path

import numpy as np
import pandas as pd
from scipy.interpolate import CubicSpline
from scipy.optimize import least_squares
from scipy.signal import cont2discrete, lfilter

from mixedplatoon.core.cli import add_shared, run_guarded, stage_parser
from mixedplatoon.core.layout import ARX_JSON, ARX_RMSE_CSV, TF_JSON
from mixedplatoon.core.provenance import atomic_outputs, write_json_atomic, write_manifest
from mixedplatoon.data.logs import (
    DriverLog,
    LogValidationError,
    description_file,
    log_path,
    read_dataset,
    resample,
)
from mixedplatoon.models import arx as arx_model
from mixedplatoon.models.arx import ArxModel, TransferFunction
from mixedplatoon.models.scoring import scored_log

PARAM_NAMES = tuple(f.name for f in dataclasses.fields(TransferFunction))


@dataclasses.dataclass(frozen=True)
class MeanProfile:
    """Driver-mean velocities of one driving scenario on a uniform grid."""

    scenario: str
    t_s: np.ndarray
    v_av2_mps: np.ndarray
    v_hv_mps: np.ndarray
    n_logs: int


@dataclasses.dataclass(frozen=True)
class FitResult:
    tf: TransferFunction
    rmse_mps: float
    n_evaluations: int


def mean_profiles(logs: list[DriverLog], dt_s: float) -> list[MeanProfile]:
    """Per driving scenario, the mean AV 2 and HV velocity of its logs on a grid of step dt_s.

    Each log is resampled from its own start; the grid ends with the shortest log.
    """
    by_scenario: dict[str, list[DriverLog]] = {}
    for log in logs:
        by_scenario.setdefault(log.scenario, []).append(resample(log, dt_s))
    profiles = []
    for scenario in sorted(by_scenario):
        group = by_scenario[scenario]
        n = min(len(log) for log in group)
        profiles.append(MeanProfile(
            scenario=scenario,
            t_s=group[0]["t_s"][:n],
            v_av2_mps=np.mean([log["v_av2"][:n] for log in group], axis=0),
            v_hv_mps=np.mean([log["v_hv"][:n] for log in group], axis=0),
            n_logs=len(group),
        ))
    return profiles


def tf_response(tf: TransferFunction, t_s: np.ndarray, u_mps: np.ndarray) -> np.ndarray:
    """Response of eq. (1) with its exact delay to ``u_mps`` sampled on the uniform grid ``t_s``.

    The input is taken as piecewise linear between samples, the system at rest at ``K u[0]``
    before the start. The rational part is discretised with a first-order hold, exact for such
    an input; the delay then shifts that response by ``Td`` through a cubic spline. Shifting
    the smooth response rather than the kinked input keeps the fit's objective smooth in
    ``Td``, so the delay need not land on a multiple of the sample time.
    """
    dt_s = float(t_s[1] - t_s[0])
    u0 = float(u_mps[0])
    num_d, den_d, _ = cont2discrete(tf.rational_coefficients(), dt_s, method="foh")
    undelayed = lfilter(np.ravel(num_d), np.ravel(den_d), u_mps - u0)
    shifted = t_s - t_s[0] - tf.Td
    delayed = np.where(shifted > 0.0,
                       CubicSpline(t_s - t_s[0], undelayed)(np.maximum(shifted, 0.0)), 0.0)
    return tf.K * u0 + delayed


def profile_residuals(tf: TransferFunction, profiles: list[MeanProfile]) -> np.ndarray:
    """Model minus mean HV velocity, all scenarios concatenated (m/s)."""
    return np.concatenate([
        tf_response(tf, p.t_s, p.v_av2_mps) - p.v_hv_mps for p in profiles
    ])


def profile_rmse(tf: TransferFunction, profiles: list[MeanProfile]) -> float:
    """RMSE of eq. (1) against the mean HV velocity over all profile samples (m/s)."""
    return float(np.sqrt(np.mean(profile_residuals(tf, profiles) ** 2)))


def fit_transfer_function(
    profiles: list[MeanProfile],
    bounds: dict[str, list[float]],
    starts: list[dict[str, float]],
) -> FitResult:
    """Least-squares fit of K, Tz, Tw, gamma, Td from each deterministic start; keep the best.

    Parameters
    ----------
    bounds
        parameter name -> [low, high]; every start must lie inside.
    starts
        parameter name -> start value; the fit runs once from each.
    """
    low = np.array([bounds[name][0] for name in PARAM_NAMES], dtype=np.float64)
    high = np.array([bounds[name][1] for name in PARAM_NAMES], dtype=np.float64)
    best: FitResult | None = None
    for start in starts:
        x0 = np.array([start[name] for name in PARAM_NAMES], dtype=np.float64)
        if np.any(x0 < low) or np.any(x0 > high):
            raise ValueError(f"fit start {start} lies outside the bounds {bounds}")
        solution = least_squares(
            lambda x: profile_residuals(TransferFunction.from_array(x), profiles),
            x0, bounds=(low, high), x_scale="jac", method="trf",
        )
        candidate = FitResult(
            TransferFunction.from_array(solution.x),
            float(np.sqrt(np.mean(solution.fun**2))),
            int(solution.nfev),
        )
        if best is None or candidate.rmse_mps < best.rmse_mps:
            best = candidate
    if best is None:
        raise ValueError("fit_transfer_function: no start given")
    return best


def test_log_rmse(model: ArxModel, logs: list[DriverLog], scoring: str = "pipeline"
                  ) -> pd.DataFrame:
    """Free-running ARX RMSE (eq. 8) on each log, scored by ``scoring``
    (:mod:`mixedplatoon.models.scoring`); plus ``mean``."""
    rows = []
    for log in logs:
        scored = scored_log(model, log, scoring)
        rows.append({"dataset": log.log_id,
                     "rmse": arx_model.rmse(scored.arx_mps, scored.v_hv_mps)})
    table = pd.DataFrame(rows)
    mean_row = pd.DataFrame([{"dataset": "mean", "rmse": table["rmse"].mean()}])
    return pd.concat([table, mean_row], ignore_index=True)


def plot_profiles(profiles, fitted: TransferFunction, reference: TransferFunction, stem):
    from mixedplatoon.core.plotting import save_figure, subplots

    fig, axes = subplots(len(profiles), sharex=True)
    for ax, p in zip(axes[:, 0], profiles):
        ax.plot(p.t_s, p.v_av2_mps, color="0.6", lw=1, label="AV 2 (mean, input)")
        ax.plot(p.t_s, p.v_hv_mps, color="k", lw=1.2, label="HV (mean, measured)")
        ax.plot(p.t_s, tf_response(fitted, p.t_s, p.v_av2_mps), "C0", lw=1, label="eq. (1), used")
        ax.plot(p.t_s, tf_response(reference, p.t_s, p.v_av2_mps), "C1--", lw=1,
                label="eq. (1), authors' values")
        ax.set_ylabel("v (m/s)")
        ax.set_title(f"driving scenario {p.scenario}: mean of {p.n_logs} drivers", fontsize=9)
    axes[0, 0].legend(fontsize=7, ncol=2)
    axes[-1, 0].set_xlabel("t (s)")
    return save_figure(fig, stem)


def plot_arx_test_logs(model: ArxModel, logs: list[DriverLog], scoring: str, stem):
    from mixedplatoon.core.plotting import save_figure, subplots

    fig, axes = subplots(len(logs), sharex=True)
    for ax, log in zip(axes[:, 0], logs):
        s = scored_log(model, log, scoring)
        ax.plot(s.t_s, s.v_hv_mps, "k", lw=1.2, label="HV measured")
        ax.plot(s.t_s, s.arx_mps, "C0", lw=1,
                label=f"ARX (RMSE {arx_model.rmse(s.arx_mps, s.v_hv_mps):.3f} m/s)")
        ax.set_ylabel("v (m/s)")
        ax.set_title(f"test log {log.log_id}", fontsize=9)
        ax.legend(fontsize=7)
    axes[-1, 0].set_xlabel("t (s)")
    return save_figure(fig, stem)


def run(dataset_dir: Path, params: dict, out_dir: Path, fig_dir: Path,
        description_path: Path | None = None) -> list[Path]:
    """Identify the driver model of one variant (on the logs of ``description_path`` when
    given, else of the folder's ``dataset.json``); return the paths written."""
    description, logs = read_dataset(dataset_dir, description_path)
    dt_s = float(params["model_dt_s"])
    profile_ids = description.logs if params["profiles_from"] == "all" else description.train
    profiles = mean_profiles([logs[i] for i in profile_ids], dt_s)
    reference = TransferFunction.from_mapping(params["reference_tf"])
    reference_rmse = profile_rmse(reference, profiles)

    if params["tf_source"] == "fitted":
        started = time.perf_counter()
        fit = fit_transfer_function(profiles, params["fit"]["bounds"], params["fit"]["starts"])
        print(f"identify: fitted eq. (1) on {len(profiles)} mean profiles in "
              f"{time.perf_counter() - started:.1f} s ({fit.n_evaluations} evaluations at best "
              f"start): RMSE {fit.rmse_mps:.4f} m/s vs the authors' {reference_rmse:.4f} m/s")
        tf, source = fit.tf, "fitted"
    elif params["tf_source"] == "reference":
        tf, source = reference, "reference"
    else:
        raise ValueError(f"params key 'tf_source': {params['tf_source']!r}, "
                         "expected 'fitted' or 'reference'")
    model = arx_model.discretise(tf, dt_s)
    scoring = params["scoring"]
    rmse_table = test_log_rmse(model, [logs[i] for i in description.test], scoring)
    print("identify: free-running ARX RMSE on the test logs (m/s):")
    print(rmse_table.to_string(index=False, float_format="%.4f"))

    tf_json = {**dataclasses.asdict(tf), "source": source,
               "fit_rmse": profile_rmse(tf, profiles), "reference_fit_rmse": reference_rmse}
    out_dir.mkdir(parents=True, exist_ok=True)
    fig_dir.mkdir(parents=True, exist_ok=True)
    # Figures first: if plotting fails, no table of this run is left behind.
    outputs = plot_profiles(profiles, tf, reference, fig_dir / "identify_profiles")
    outputs += plot_arx_test_logs(model, [logs[i] for i in description.test], scoring,
                                  fig_dir / "identify_arx_test_logs")
    tf_path, arx_path, rmse_path = (out_dir / name for name in (TF_JSON, ARX_JSON, ARX_RMSE_CSV))
    write_json_atomic(tf_path, tf_json)
    write_json_atomic(arx_path, model.to_json())
    with atomic_outputs(rmse_path) as (tmp,):
        rmse_table.to_csv(tmp, index=False, float_format="%.6f")
    outputs += [tf_path, arx_path, rmse_path]
    inputs = [description_path or description_file(dataset_dir)]
    inputs += [log_path(dataset_dir, i) for i in description.logs]
    write_manifest(out_dir, "identify", inputs, outputs, params)
    return outputs


def main(argv: list[str] | None = None) -> int:
    parser = stage_parser(__spec__.name, __doc__)
    parser.add_argument("--out-dir", type=Path, required=True)
    add_shared(parser, "--dataset", "--params", "--fig-dir", "--description")
    args = parser.parse_args(argv)
    return run_guarded("identify: invalid input", lambda: run(
        args.dataset, json.loads(args.params), args.out_dir, args.fig_dir, args.description),
        (LogValidationError,))


if __name__ == "__main__":
    raise SystemExit(main())
