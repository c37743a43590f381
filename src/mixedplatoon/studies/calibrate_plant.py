"""Stage ``published``, calibration: the authors' plant GP recovered from their published runs.

Command line (Snakemake rule ``calibrate_plant_gp``)::

    python -m mixedplatoon.studies.calibrate_plant --runs data/raw/published/nominal_q5_r20_60s.mat
    \\
        data/raw/published/gpmpc_q5_r20_60s.mat --sha256 <hex> <hex> --dataset data/raw/g1 \\
        --arx results/<v>/identify/arx.json --gp-params '<gp stage json>' \\
        --params '<published stage json>' --out results/<v>/published/plant_calibration.json

Every step of a published run with a positive HV velocity shows one value of the authors'
plant GP mean (:func:`mixedplatoon.studies.calibration.implied_gp_means`). The plant is an isotropic
SE GP with a constant mean on the residual data of ``GP_training.m``, which is the gp stage's own
training set under its parameters (scoring ``published``: the logs at their own samples,
stride 5; :func:`mixedplatoon.models.scoring.residual_data`), so the calibration and the exported GP
see the same data. Its length scale and noise-to-signal ratio are fitted to the implied means
(:func:`~mixedplatoon.studies.calibration.fit_to_implied_means`); the maximum-likelihood fit of the
same family (:func:`~mixedplatoon.models.constant_mean_gp.fit_ml2`) is recorded beside it, with how
far its mean is from the published one.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import numpy as np

from mixedplatoon.core.cli import stage_parser
from mixedplatoon.core.provenance import write_json_atomic, write_manifest
from mixedplatoon.data.logs import LogValidationError, description_file, log_path, read_dataset
from mixedplatoon.models import constant_mean_gp as cmgp
from mixedplatoon.models.arx import ArxModel
from mixedplatoon.models.scoring import residual_data
from mixedplatoon.studies import calibration as cal


def training_set(dataset_dir: Path, arx_path: Path, gp_params: dict):
    """The gp stage's training data (inputs, targets) under ``gp_params``, and its logs."""
    description, logs = read_dataset(dataset_dir)
    data = residual_data(ArxModel.read(arx_path), [logs[i] for i in description.train],
                         gp_params["stride"], gp_params["scoring"])
    return data.inputs, data.targets_mps, description


def calibrate(runs: list[cal.PublishedRun], inputs: np.ndarray, targets: np.ndarray,
              params: dict) -> dict:
    """The calibration record (``plant_calibration.json``) of the published ``runs``."""
    parts = [cal.implied_gp_means(run) for run in runs]
    query = np.concatenate([p[0] for p in parts])
    means = np.concatenate([p[1] for p in parts])
    started = time.perf_counter()
    fit = cal.fit_to_implied_means(inputs, targets, query, means, params["starts"])
    fit_s = time.perf_counter() - started
    print(f"calibrate_plant: {fit.n_samples} implied means, {fit.n_training_points} training "
          f"points: lengthscale {fit.lengthscale:.6g} m/s, sigma_n^2/sigma_f^2 "
          f"{fit.noise_to_signal:.6g}, beta {fit.beta:.6g} m/s, RMS error "
          f"{fit.rms_mean_error_mps:.3g} m/s ({fit_s:.1f} s)")
    started = time.perf_counter()
    ml2 = cmgp.fit_ml2(inputs, targets, params["ml2_starts"])
    ml2_rms = float(np.sqrt(np.mean((cmgp.constant_mean_gp_mean(
        inputs, targets, ml2.lengthscale, ml2.noise_to_signal, query) - means) ** 2)))
    print(f"calibrate_plant: ML-II of the same family: lengthscale {ml2.lengthscale:.6g} m/s, "
          f"ratio {ml2.noise_to_signal:.6g}; its mean is {ml2_rms:.3g} m/s RMS from the "
          f"published means ({time.perf_counter() - started:.1f} s)")
    outputscale = cmgp.profiled_outputscale(inputs, targets, fit.lengthscale, fit.noise_to_signal)
    return {**cal.calibration_record(fit, ml2, outputscale=outputscale,
                                     ml2_rms_mean_error_mps=ml2_rms, sources=runs),
            "seconds": fit_s}


def main(argv: list[str] | None = None) -> int:
    parser = stage_parser(__spec__.name, __doc__)
    parser.add_argument("--runs", type=Path, nargs="+", required=True,
                        help="the published runs (.mat)")
    parser.add_argument("--sha256", nargs="+", required=True, help="their pinned checksums")
    parser.add_argument("--dataset", type=Path, required=True, help="dataset folder")
    parser.add_argument("--arx", type=Path, required=True, help="arx.json (exact c2d values)")
    parser.add_argument("--gp-params", required=True, help="the gp stage's parameters (JSON)")
    parser.add_argument("--params", required=True, help="the published stage's parameters")
    parser.add_argument("--out", type=Path, required=True)
    args = parser.parse_args(argv)
    if len(args.runs) != len(args.sha256):
        parser.error(f"{len(args.runs)} runs but {len(args.sha256)} checksums")
    try:
        params = json.loads(args.params)["calibration"]
        runs = [cal.read_published_run(p, s) for p, s in zip(args.runs, args.sha256)]
        inputs, targets, description = training_set(args.dataset, args.arx,
                                                     json.loads(args.gp_params))
        record = calibrate(runs, inputs, targets, params)
    except (ValueError, FileNotFoundError, LogValidationError) as err:
        print(f"calibrate_plant: {err}", file=sys.stderr)
        return 2
    record["training_logs"] = list(description.train)
    write_json_atomic(args.out, record)
    used = [*args.runs, args.arx, description_file(args.dataset),
            *(log_path(args.dataset, i) for i in description.train)]
    write_manifest(args.out.parent, "published", used, [args.out],
                   {"calibration": params, "gp": json.loads(args.gp_params)})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
