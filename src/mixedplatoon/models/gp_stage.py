"""Stage ``gp``: residual data (eq. 4), exact and sparse GP corrections (eq. 3b-7), export.

:func:`run` trains, checks and writes one variant's models (the command line is
:mod:`mixedplatoon.models.gp`); :func:`identify_then_run` runs the identify stage first, in the same
process (a data split's job).
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path

import numpy as np
import torch

from mixedplatoon.core.artifacts import read_json
from mixedplatoon.core.layout import ARX_JSON, GP_TRAINING_JSON, gp_npz_name
from mixedplatoon.core.provenance import atomic_outputs, write_json_atomic, write_manifest
from mixedplatoon.data.logs import description_file, log_path, read_dataset
from mixedplatoon.models.arx import ArxModel
from mixedplatoon.models.gp_data import Hyperparameters, check_points, check_training_data, log_box
from mixedplatoon.models.gp_exact import fit_exact
from mixedplatoon.models.gp_export import (
    calibrated_export_error,
    calibrated_weights,
    export_calibrated,
    export_error,
    export_exact,
    export_sparse,
)
from mixedplatoon.models.gp_predict import INPUT_NAMES, GPPredictor
from mixedplatoon.models.gp_reference import (
    exact_gpytorch_model,
    gpytorch_nlml,
    model_hyperparameters,
    sparse_gpytorch_model,
)
from mixedplatoon.models.gp_settings import ExactSettings, GPSettings
from mixedplatoon.models.gp_sparse import fit_sparse
from mixedplatoon.models.scoring import GPTrainingError, residual_data

#: Relative tolerance of the export check against the GPyTorch posterior.
EXPORT_RTOL = 1e-7


def _checked(kind: str, error: dict, against: str) -> dict:
    """``error`` if no entry exceeds :data:`EXPORT_RTOL`; else a GPTrainingError."""
    if max(error.values()) > EXPORT_RTOL:
        raise GPTrainingError(f"{kind} GP export differs from {against} by {error} (relative); "
                              f"expected at most {EXPORT_RTOL}")
    return error


def ml2_exact(inputs, targets, params: ExactSettings, points
              ) -> tuple[GPPredictor, dict, Hyperparameters]:
    """The ARD zero-mean exact GP by maximum marginal likelihood (eq. 5-7), exported from the
    hyperparameters as GPyTorch holds them and checked against its posterior at ``points``.
    Returns the predictor, its ``training.json`` entry and the hyperparameters (the sparse
    GP's start)."""
    started = time.perf_counter()
    exact = fit_exact(inputs, targets, params)
    seconds = time.perf_counter() - started
    print(f"gp: exact GP in {seconds:.1f} s ({exact.n_evaluations} evaluations): "
          f"{exact.hyper.to_json()}, nlml {exact.nlml:.3f}")
    model = exact_gpytorch_model(inputs, targets, exact.hyper)
    hyper = model_hyperparameters(model)
    predictor = export_exact(inputs, targets, hyper)
    error = _checked("exact", export_error(predictor, model, points), "the GPyTorch posterior")
    return predictor, {
        "model": "ARD SE, zero mean (ML-II)",
        "hyperparameters": hyper.to_json(),
        "nlml": exact.nlml,
        "nlml_gpytorch": gpytorch_nlml(model),
        "n_points": exact.n_points,
        "training_seconds": seconds,
        "n_evaluations": exact.n_evaluations,
        "starts": list(exact.starts),
        "export_error": error,
    }, exact.hyper


def calibrated_exact(inputs, targets, record: dict, train_logs, points
                     ) -> tuple[GPPredictor, dict]:
    """The published plant's GP (:func:`export_calibrated`), checked against a direct dense
    computation at ``points``; nothing is fitted (the hyperparameters are the calibration's).
    The export and the check share one dense factorisation (:func:`calibrated_weights`)."""
    weights = calibrated_weights(inputs, targets, record)
    predictor = export_calibrated(inputs, targets, record, train_logs, weights)
    error = _checked("calibrated exact", calibrated_export_error(predictor, inputs, targets,
                                                                 record, points, weights),
                     "the direct computation")
    return predictor, {
        "model": "isotropic SE, constant mean (published plant, calibrated)",
        "hyperparameters": {"lengthscales": predictor.lengthscales.tolist(),
                            "outputscale": predictor.outputscale,
                            "noise_variance": predictor.noise_variance,
                            "mean_offset": predictor.mean_offset},
        "n_points": len(targets),
        "training_seconds": 0.0,
        "export_error": error,
    }


def trained_sparse(inputs, targets, start: Hyperparameters, offset: float, params: GPSettings,
                   points) -> tuple[GPPredictor, dict]:
    """The sparse GP on the targets less the exact GP's constant mean ``offset`` (0 for a
    zero-mean GP), from hyperparameters ``start``; exported with that offset, checked against
    GPyTorch's posterior at ``points``. Returns the predictor and its ``training.json``
    entry."""
    shifted = targets - offset
    started = time.perf_counter()
    sparse = fit_sparse(inputs, shifted, start, params.sparse, params.seed,
                        log_box(inputs, targets, params.exact.bounds))
    seconds = time.perf_counter() - started
    print(f"gp: sparse GP ({sparse.method}, {len(sparse.inducing_points)} inducing points) in "
          f"{seconds:.1f} s ({sparse.n_evaluations} evaluations): {sparse.hyper.to_json()}, "
          f"objective {sparse.objective:.3f}")
    model = sparse_gpytorch_model(inputs, shifted, sparse.hyper, sparse.inducing_points)
    hyper = model_hyperparameters(model)
    predictor = export_sparse(inputs, shifted, hyper, sparse.inducing_points)
    error = _checked("sparse", export_error(predictor, model, points), "the GPyTorch posterior")
    return dataclasses.replace(predictor, mean_offset=offset), {
        "method": sparse.method,
        "mean_offset": offset,
        "objective": {"vfe": "negative VFE bound (GPyTorch SGPR)",
                      "fitc": "negative FITC log marginal likelihood"}[sparse.method],
        "refit_hyperparameters": params.sparse.refit_hyperparameters,
        "hyperparameters": hyper.to_json(),
        "nlml": sparse.objective,
        **({"nlml_gpytorch": gpytorch_nlml(model)} if sparse.method == "vfe" else {}),
        "n_points": sparse.n_points,
        "n_inducing": len(sparse.inducing_points),
        "training_seconds": seconds,
        "n_evaluations": sparse.n_evaluations,
        "restarts": list(sparse.restarts),
        "export_error": error,
    }


def training_set(dataset_dir: Path, arx_path: Path, params: GPSettings,
                 description_path: Path | None = None):
    """The residual data (eq. 4) of the train logs, checked, and where they come from.

    Returns the inputs (n, d) and targets (n,) (m/s), the :class:`ResidualData`, the ARX model
    and the dataset description whose train logs were used.
    """
    arx_path = Path(arx_path)
    if not arx_path.exists():
        raise GPTrainingError(f"{arx_path}: ARX model not found (run the identify stage first)")
    model = ArxModel.read(arx_path)
    description, logs = read_dataset(dataset_dir, description_path)
    data = residual_data(model, [logs[i] for i in description.train], params.stride,
                         params.scoring)
    source = (f"residual data of train logs {list(description.train)} ({params.scoring} "
              f"samples, ARX dt {model.dt_s} s), stride {data.stride}")
    inputs, targets = check_training_data(data.inputs, data.targets_mps, params.min_points,
                                          source)
    print(f"gp: {data.n_points} training points ({source})")
    return inputs, targets, data, model, description


def exact_model(inputs, targets, params: GPSettings, calibration_path: Path | None,
                train_logs, points) -> tuple[GPPredictor, dict, Hyperparameters]:
    """The exported exact GP, its ``training.json`` entry and the sparse GP's start.

    ``exact.hyperparameters: ml2``: :func:`ml2_exact`. ``calibrated``: the published plant's
    (:func:`calibrated_exact`, hyperparameters from ``calibration_path``), which the sparse GP
    then approximates from its hyperparameters.
    """
    if params.exact.hyperparameters == "ml2":
        return ml2_exact(inputs, targets, params.exact, points)
    record = read_json(calibration_path, "plant calibration record", "calibrate_plant_gp",
                       ("outputscale", "lengthscale", "noise_to_signal"))
    predictor, summary = calibrated_exact(inputs, targets, record, train_logs, points)
    summary["calibration"] = str(calibration_path)
    sf2 = float(record["outputscale"])
    start = Hyperparameters((float(record["lengthscale"]),) * inputs.shape[1], sf2,
                            float(record["noise_to_signal"]) * sf2)
    return predictor, summary, start


def run(dataset_dir: Path, arx_path: Path, params: dict, out_dir: Path,
        description_path: Path | None = None, calibration_path: Path | None = None
        ) -> list[Path]:
    """Train, check and export the exact and the sparse GP of one variant (on the train logs
    of ``description_path`` when given, else of the folder's ``dataset.json``); return the
    paths written.

    ``params`` is the stage's mapping (:class:`~mixedplatoon.models.gp_settings.GPSettings`; the
    manifest records it as given). With ``exact.hyperparameters: calibrated`` the exported
    exact GP is the published plant's (:func:`exact_model`).
    """
    settings = GPSettings.from_params(params)
    if settings.exact.hyperparameters == "calibrated" and calibration_path is None:
        raise GPTrainingError("exact.hyperparameters 'calibrated' needs the plant calibration "
                              "(--calibration results/<v>/published/plant_calibration.json)")
    inputs, targets, data, model, description = training_set(dataset_dir, arx_path, settings,
                                                             description_path)
    torch.set_num_threads(settings.threads)
    torch.manual_seed(settings.seed)
    points = check_points(inputs, settings.check_points, settings.seed)
    exact_predictor, exact_summary, sparse_start = exact_model(
        inputs, targets, settings, calibration_path, description.train, points)
    # On the targets less the exact GP's constant mean (added back on export).
    sparse_predictor, sparse_summary = trained_sparse(
        inputs, targets, sparse_start, exact_predictor.mean_offset, settings, points)
    summary = {
        "n_points": data.n_points,
        "stride": data.stride,
        "dt": model.dt_s,
        "train_logs": list(description.train),
        "inputs": list(INPUT_NAMES),
        "seed": settings.seed,
        "exact": exact_summary,
        "sparse": sparse_summary,
        "export_check": {"points": len(points), "max_relative_error": {
            "exact": exact_summary.pop("export_error"),
            "sparse": sparse_summary.pop("export_error")}},
        "training_seconds": exact_summary["training_seconds"] + sparse_summary["training_seconds"],
    }
    inputs_used = [Path(arx_path), description_path or description_file(dataset_dir)]
    inputs_used += [Path(calibration_path)] if settings.exact.hyperparameters == "calibrated" \
        else []
    inputs_used += [log_path(dataset_dir, i) for i in description.train]
    return write_outputs(out_dir, exact_predictor, sparse_predictor, inputs, targets, summary,
                         inputs_used, params)


def write_outputs(out_dir: Path, exact: GPPredictor, sparse: GPPredictor, inputs, targets,
                  summary: dict, inputs_used: list[Path], params: dict) -> list[Path]:
    """Write the stage's files (``exact.npz``, ``sparse.npz``, ``residuals.npz``,
    ``training.json``, the manifest) into ``out_dir``; return the paths of the first four."""
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = [out_dir / gp_npz_name(kind) for kind in ("exact", "sparse", "residuals")]
    with atomic_outputs(*paths) as (tmp_exact, tmp_sparse, tmp_data):
        exact.to_npz(tmp_exact)
        sparse.to_npz(tmp_sparse)
        np.savez(tmp_data, inputs=inputs, targets=targets, input_names=np.array(INPUT_NAMES))
    write_json_atomic(out_dir / GP_TRAINING_JSON, summary)
    outputs = [*paths, out_dir / GP_TRAINING_JSON]
    write_manifest(out_dir, "gp", inputs_used, outputs, params)
    return outputs


def identify_then_run(dataset_dir: Path, identify_params: dict, fig_dir: Path, arx_path: Path,
                      params: dict, out_dir: Path, description_path: Path | None = None,
                      calibration_path: Path | None = None) -> list[Path]:
    """The identify stage, then this one, in this process: return the paths both wrote.

    :func:`mixedplatoon.models.identify.run` writes ``arx_path``'s folder (``tf.json``,
    ``arx.json``, ``arx_rmse.csv``, its manifest) and its figures into ``fig_dir``; :func:`run` then
    trains on that ``arx.json``. Each stage reads and writes exactly what its own command line does,
    so the artifacts are those of two jobs.
    """
    # Only a data split's job identifies here; the main run's gp job need not load the stage.
    from mixedplatoon.models import identify

    arx_path = Path(arx_path)
    if arx_path.name != ARX_JSON:
        raise GPTrainingError(f"--arx {arx_path}: expected the identify stage's arx.json, "
                              "which it writes into that folder")
    outputs = identify.run(dataset_dir, identify_params, arx_path.parent, Path(fig_dir),
                           description_path)
    return outputs + run(dataset_dir, arx_path, params, out_dir, description_path,
                         calibration_path)
