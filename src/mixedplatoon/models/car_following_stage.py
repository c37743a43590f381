"""Stage ``car_following``: the IDM and Gipps calibrated on the training logs (pooled and per
driver; :mod:`mixedplatoon.models.car_following_fit`), and the GP correction of the IDM
(``idm_gp``): the gp stage's exact GP (its settings and code,
:func:`mixedplatoon.models.gp_stage.exact_model`) trained on the pooled IDM's residuals as the gp
stage trains it on the ARX's.

Writes ``<run>/identify/car_following.json`` (the record the SUMO human and the evaluation
read, :func:`mixedplatoon.models.car_following_fit.read_car_following`), ``<run>/gp/idm_exact.npz``
(the exported predictor) and the manifest ``<run>/car_following/manifest.json``.

Command line (rule ``fit_car_following_models``; a data split's job adds ``--description``)::

    python -m mixedplatoon.models.car_following_stage --dataset data/raw/g1 \\
        --arx results/<v>/identify/arx.json --params '<car_following json>' \\
        --gp-params '<gp json>' [--calibration results/<v>/published/plant_calibration.json] \\
        --out results/<v>/identify/car_following.json --gp-out results/<v>/gp/idm_exact.npz \\
        --manifest-dir results/<v>/car_following

The ARX (``--arx``) only names the samples the GP is trained on (its sample time and the
scoring convention, as for the ARX's residuals).
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import torch

from mixedplatoon.core.cli import add_shared, run_guarded, stage_parser
from mixedplatoon.core.provenance import atomic_outputs, write_json_atomic, write_manifest
from mixedplatoon.data.logs import LogValidationError, description_file, log_path, read_dataset
from mixedplatoon.models.arx import ArxModel
from mixedplatoon.models.car_following_fit import (
    FITTED,
    MODELS,
    CarFollowingError,
    CarFollowingSettings,
    driver_of,
    fit_models,
    idm_residual_data,
    spacing_convention,
)
from mixedplatoon.models.gp_data import check_points, check_training_data
from mixedplatoon.models.gp_settings import GPSettings
from mixedplatoon.models.gp_stage import exact_model
from mixedplatoon.models.scoring import GPTrainingError


def fit_all(train_logs, settings: CarFollowingSettings) -> dict:
    """Both models fitted pooled over ``train_logs`` and per driver: ``{"pooled": {model:
    fit}, "per_driver": {driver: {model: fit}}}`` (:func:`fit_model`'s records; a model's
    pooled and per-driver fits run side by side, :func:`fit_models`)."""
    fits = {"pooled": {}, "per_driver": {}}
    drivers = sorted({driver_of(log.log_id) for log in train_logs})
    groups = [train_logs] + [[log for log in train_logs if driver_of(log.log_id) == driver]
                             for driver in drivers]
    for model in MODELS:
        started = time.perf_counter()
        pooled, *own = fit_models(model, groups, settings)
        fits["pooled"][model] = pooled
        for driver, fit in zip(drivers, own):
            fits["per_driver"].setdefault(driver, {})[model] = fit
        print(f"car_following: {model} pooled on {len(train_logs)} logs: spacing RMSE "
              f"{pooled['rmse_spacing_m']:.3f} m, velocity RMSE "
              f"{pooled['rmse_velocity_mps']:.3f} m/s, {pooled['parameters']}; with "
              f"{len(drivers)} per-driver fits in {time.perf_counter() - started:.1f} s")
    return fits


def record_of(fits: dict, spacing: dict, settings: CarFollowingSettings, train: list[str],
              gp_summary: dict, params: dict) -> dict:
    """The ``car_following.json`` record (DESIGN.md section 6; format fixed for the SUMO
    human): parameters pooled and per driver, the spacing convention, how the models were
    simulated and fitted (``settings``: the stage's parameters, which the evaluation
    simulates with), and the IDM's GP correction."""
    def stripped(fit: dict) -> dict:
        return {k: v for k, v in fit.items() if k != "parameters"}

    return {
        "pooled": {m: fits["pooled"][m]["parameters"] for m in MODELS},
        "per_driver": {d: {m: f[m]["parameters"] for m in MODELS}
                       for d, f in fits["per_driver"].items()},
        "spacing": spacing,
        "simulation": {
            "leader": "the logged AV 2 position and velocity, linearly interpolated onto the "
                      "model's grid; the HV from its logged position and velocity at the "
                      "first sample",
            "idm": {"scheme": "ballistic: p += v dt + a dt^2/2, v += a dt, v >= 0 (a step "
                              "reaching v = 0 stops there)",
                    "dt_s": settings.idm_dt_s, "min_gap_m": settings.min_gap_m},
            "gipps": {"scheme": "v[i+1] = gipps_velocity(state at i), p += (v[i] + v[i+1]) "
                                "tau / 2", "tau_s": settings.gipps_tau_s},
        },
        "fit": {
            "objective": "least squares of the simulated spacing error at every logged sample "
                         "(cost = RMSE^2 / 2), scipy least_squares trf, box-scaled, every "
                         "start; the lowest cost kept",
            "fitted_fields": {m: list(FITTED[m]) for m in MODELS},
            "bounds": settings.bounds, "max_nfev": settings.max_nfev, "train_logs": train,
            "pooled": {m: stripped(fits["pooled"][m]) for m in MODELS},
            "per_driver": {d: {m: stripped(f[m]) for m in MODELS}
                           for d, f in fits["per_driver"].items()},
        },
        "settings": params,
        "idm_gp": gp_summary,
    }


def run(dataset_dir: Path, arx_path: Path, params: dict, gp_params: dict, out: Path,
        gp_out: Path, manifest_dir: Path, description_path: Path | None = None,
        calibration_path: Path | None = None) -> list[Path]:
    """Fit, train and write the stage's outputs (module docstring); return their paths."""
    settings = CarFollowingSettings.from_params(params)
    gp = GPSettings.from_params(gp_params)
    if gp.exact.hyperparameters == "calibrated" and calibration_path is None:
        raise GPTrainingError("gp exact.hyperparameters 'calibrated' needs --calibration")
    if not Path(arx_path).exists():
        raise CarFollowingError(f"{arx_path}: ARX model not found (run the identify stage)")
    description, logs = read_dataset(dataset_dir, description_path)
    train = [logs[i] for i in description.train]
    fits = fit_all(train, settings)

    idm = settings.parameters("idm", fits["pooled"]["idm"]["parameters"])
    inputs, targets = idm_residual_data(ArxModel.read(arx_path), idm, train, gp.stride,
                                        gp.scoring, settings)
    inputs, targets = check_training_data(
        inputs, targets, gp.min_points,
        f"IDM residual data of train logs {list(description.train)}")
    torch.set_num_threads(gp.threads)
    torch.manual_seed(gp.seed)
    points = check_points(inputs, gp.check_points, gp.seed)
    # With calibrated hyperparameters the calibration's beta check is for the ARX's residuals
    # on its own training logs; the IDM's residuals are other data, so (as for a data split)
    # the hyperparameters are kept and the constant mean is the IDM data's: no logs named.
    predictor, gp_summary, _ = exact_model(inputs, targets, gp, calibration_path, (), points)
    gp_summary.pop("export_error", None)
    gp_summary.update(targets="v_H[k] - IDM[k] (pooled IDM)", stride=gp.stride,
                      scoring=gp.scoring)

    record = record_of(fits, spacing_convention(logs, settings), settings,
                       list(description.train), gp_summary, params)
    out, gp_out = Path(out), Path(gp_out)
    for folder in (out.parent, gp_out.parent, Path(manifest_dir)):
        folder.mkdir(parents=True, exist_ok=True)
    with atomic_outputs(gp_out) as (tmp,):
        predictor.to_npz(tmp)
    write_json_atomic(out, record)
    used = [Path(arx_path), description_path or description_file(dataset_dir)]
    used += [Path(calibration_path)] if calibration_path else []
    used += [log_path(dataset_dir, i) for i in description.logs]
    write_manifest(manifest_dir, "car_following", used, [out, gp_out],
                   {"car_following": params, "gp": gp_params})
    return [out, gp_out]


def main(argv: list[str] | None = None) -> int:
    parser = stage_parser(__spec__.name, __doc__)
    add_shared(parser, "--dataset", "--arx", "--params", "--description",
               arx={"help": "arx.json of the run (names the GP's samples)"})
    parser.add_argument("--gp-params", required=True, help="gp stage parameters as JSON")
    parser.add_argument("--calibration", type=Path,
                        help="plant_calibration.json (gp exact.hyperparameters: calibrated)")
    parser.add_argument("--gp-out", type=Path, required=True, help="idm_exact.npz to write")
    add_shared(parser, "--out", "--manifest-dir", out={"help": "car_following.json to write"},
               manifest_dir={"required": True})
    args = parser.parse_args(argv)
    return run_guarded("car_following: invalid input", lambda: run(
        args.dataset, args.arx, json.loads(args.params), json.loads(args.gp_params), args.out,
        args.gp_out, args.manifest_dir, args.description, args.calibration),
        (LogValidationError, CarFollowingError, GPTrainingError))


if __name__ == "__main__":
    raise SystemExit(main())
