"""Stage ``evaluate``: RMSE of ARX, ARX + exact GP and ARX + sparse GP on the test logs (eq. 8),
and of the car-following models IDM, Gipps and IDM + GP
(:mod:`mixedplatoon.models.evaluate_following`, with their spacing RMSE), seconds per call of the
exported GP predictors, and the figures.

The prediction at step k is ``ARX[k] + mu(a_{k-1})`` with ``a_{k-1} = (v_H[k-1], v_AV2[k-1])``
measured (REFERENCE.md section 2); the ARX runs free from a zero history on the measured AV 2
velocity, on the log resampled to the ARX's sample time, as in the identification stage, so the
ARX rows equal ``identify/arx_rmse.csv`` (checked). Only the exported predictors are used: no
torch.

Command line (Snakemake rule ``evaluate_models``)::

    python -m mixedplatoon.models.evaluate --dataset data/raw/g1 --arx results/<v>/identify/arx.json
    \\
        --arx-rmse results/<v>/identify/arx_rmse.csv --gp-exact results/<v>/gp/exact.npz \\
        --gp-sparse results/<v>/gp/sparse.npz --params '<json>' \\
        --car-following results/<v>/identify/car_following.json \\
        --idm-gp results/<v>/gp/idm_exact.npz \\
        --tables-dir results/<v>/tables --fig-dir results/<v>/figures \\
        --manifest-dir results/<v>/evaluate

``--params`` keys: ``timing`` with ``points`` (query sizes, 1 and N + 1), ``calls`` and
``warmup_calls`` (per model, size and path: a fixed number, so the table's rows never depend on
the machine's speed), ``rounds`` (the calls are spread over rounds of all models and sizes),
``seed`` (query points) and ``paths``: ``numpy`` times each exported predictor's ``predict``,
``controller`` the sparse GP as the GP-MPC runs it (the JIT-compiled CasADi batch of its plan
function; CasADi is loaded only for it); ``band_sigma`` (figure band, in predictive standard
deviations); ``comparison_log`` (test log of the sparse vs exact figure).
"""

from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path

import numpy as np
import pandas as pd

from mixedplatoon.core.artifacts import ArtifactError, read_csv
from mixedplatoon.core.cli import add_shared, run_guarded, stage_parser
from mixedplatoon.core.contract import GP_TIMING_COLUMNS
from mixedplatoon.core.layout import GP_TIMING_CSV, RMSE_CSV
from mixedplatoon.core.provenance import atomic_outputs, write_manifest
from mixedplatoon.core.speed_index import measure
from mixedplatoon.data.logs import (
    DriverLog,
    LogValidationError,
    description_file,
    log_path,
    read_dataset,
)
from mixedplatoon.models import arx as arx_model
from mixedplatoon.models.arx import ArxModel
from mixedplatoon.models.car_following_fit import CarFollowingError
from mixedplatoon.models.evaluate_following import (
    FOLLOWING_MODELS,
    FollowingModels,
    FollowingPrediction,
    plot_following,
    predict_following,
    spacing_table,
)
from mixedplatoon.models.gp_predict import GPPredictor, gp_batch_function
from mixedplatoon.models.scoring import scored_log

#: rmse.csv model names and the GP predictor each adds to the ARX (None: the ARX alone).
MODELS = {"arx": None, "gp_arx": "exact", "sparse_gp_arx": "sparse"}
KINDS = ("exact", "sparse")
#: How far the ARX rows may differ from identify/arx_rmse.csv (written with 6 decimals).
ARX_RMSE_TOL = 1e-6
#: Timing paths (params key ``timing.paths``): every predictor's numpy ``predict``, and the
#: sparse GP's compiled CasADi batch as the GP-MPC runs it.
TIMING_PATHS = ("numpy", "controller")


class EvaluationError(ValueError):
    """Inputs of the evaluation that do not fit together."""


@dataclasses.dataclass(frozen=True)
class LogPrediction:
    """One test log at the ARX's sample time: measured HV velocity, ARX and GP corrections.

    ``inputs`` are the GP inputs ``a_{k-1}`` (n, 2); ``gp_mean_mps[kind]`` is the GP mean added
    to the ARX; ``gp_var_m2ps2[kind]`` the predictive variance of a new observation (noise
    included); ``following`` the car-following models on the same samples (None: not scored).
    """

    log_id: str
    t_s: np.ndarray
    inputs: np.ndarray
    v_hv_mps: np.ndarray
    arx_mps: np.ndarray
    gp_mean_mps: dict[str, np.ndarray]
    gp_var_m2ps2: dict[str, np.ndarray]
    following: FollowingPrediction | None = None

    def prediction(self, model: str) -> np.ndarray:
        """The HV velocity model ``model`` (a key of :data:`MODELS` or one of
        :data:`~mixedplatoon.models.evaluate_following.FOLLOWING_MODELS`) predicts (m/s)."""
        if model in FOLLOWING_MODELS:
            return self.following.v_mps[model]
        kind = MODELS[model]
        return self.arx_mps if kind is None else self.arx_mps + self.gp_mean_mps[kind]


def predict_log(model: ArxModel, predictors: dict[str, GPPredictor], log: DriverLog,
                scoring: str = "pipeline", following: FollowingModels | None = None
                ) -> LogPrediction:
    """ARX and ARX + GP predictions on the samples of one log that ``scoring`` scores
    (:mod:`mixedplatoon.models.scoring`), and the car-following models' when given."""
    s = scored_log(model, log, scoring)
    means, variances = {}, {}
    for kind, predictor in predictors.items():
        means[kind], variances[kind] = predictor.predict(s.inputs, include_noise=True)
    cf = None if following is None else predict_following(following, log, s, scoring)
    return LogPrediction(log.log_id, s.t_s, s.inputs, s.v_hv_mps, s.arx_mps, means, variances,
                         cf)


def rmse_table(predictions: list[LogPrediction]) -> pd.DataFrame:
    """Columns ``model, dataset, rmse``: each model on each log, then the mean over the logs
    (the car-following models after the ARX ones, when the predictions hold them)."""
    rows = []
    scored_following = all(p.following is not None for p in predictions)
    for model in [*MODELS, *(FOLLOWING_MODELS if scored_following else ())]:
        values = [arx_model.rmse(p.prediction(model), p.v_hv_mps) for p in predictions]
        rows += [{"model": model, "dataset": p.log_id, "rmse": v}
                 for p, v in zip(predictions, values)]
        rows.append({"model": model, "dataset": "mean", "rmse": float(np.mean(values))})
    return pd.DataFrame(rows, columns=["model", "dataset", "rmse"])


def check_arx_rows(table: pd.DataFrame, identify_rmse: pd.DataFrame, source: str) -> None:
    """Refuse an RMSE table whose ARX rows differ from the identification stage's."""
    if not {"dataset", "rmse"} <= set(identify_rmse.columns):
        raise EvaluationError(f"{source}: columns {list(identify_rmse.columns)}, expected "
                              "'dataset,rmse'")
    ours = table[table["model"] == "arx"].set_index("dataset")["rmse"]
    theirs = identify_rmse.set_index("dataset")["rmse"]
    if set(ours.index) != set(theirs.index):
        raise EvaluationError(f"{source}: datasets {sorted(theirs.index)}, expected "
                              f"{sorted(ours.index)} (the test logs and 'mean')")
    worst = float(np.max(np.abs(ours - theirs.reindex(ours.index))))
    if worst > ARX_RMSE_TOL:
        raise EvaluationError(f"{source}: ARX RMSE differs from this evaluation's by {worst:.3g} "
                              "m/s; expected the same values (stale identify outputs?)")


def query_pool(inputs: np.ndarray, points: int, n_arrays: int, seed: int) -> list[np.ndarray]:
    """``n_arrays`` query arrays of ``points`` rows drawn from ``inputs`` (seeded)."""
    rng = np.random.default_rng(seed)
    return [np.ascontiguousarray(inputs[rng.choice(len(inputs), size=points)])
            for _ in range(n_arrays)]


def call_times(call, pool: list[np.ndarray], calls: int, warmup_calls: int) -> np.ndarray:
    """Wall times (s) of ``calls`` single calls ``call(x)``, ``x`` drawn from ``pool`` in turn.

    Each call is timed alone with ``time.perf_counter``, after ``warmup_calls`` untimed ones.
    The number of calls is fixed: the clock measures them but never decides how many run.
    """
    for i in range(warmup_calls):
        call(pool[i % len(pool)])
    times = np.empty(calls)
    clock = time.perf_counter
    for i in range(calls):
        x = pool[i % len(pool)]
        started = clock()
        call(x)
        times[i] = clock() - started
    return times


def controller_gp_call(predictor: GPPredictor, points: int):
    """The GP as the GP-MPC evaluates it at a plan's points: the batched CasADi function of
    ``points`` points, JIT-compiled and bound to arrays (:func:`gp_batch_function`); a callable
    of the ``(points, 2)`` query."""
    from mixedplatoon.core.casadi_util import Bound, jit_compiled

    function, _ = jit_compiled(gp_batch_function(predictor, points))
    bound = Bound.bind(function)
    v_hv, v_last = bound.args["v_hv"], bound.args["v_last"]

    def call(x: np.ndarray) -> None:
        v_hv[:] = x[:, 0]
        v_last[:] = x[:, 1]
        bound()

    return call


def timing_cases(predictors: dict[str, GPPredictor], points: list[int],
                 paths: tuple[str, ...] = TIMING_PATHS) -> dict:
    """(model, points, path) -> callable, for the ``paths`` asked for: every predictor's
    ``numpy`` path (``predict``, mean and variance) and the sparse GP's ``controller`` path
    (what the GP-MPC runs each step)."""
    unknown = sorted(set(paths) - set(TIMING_PATHS))
    if unknown or not paths:
        raise EvaluationError(f"params key 'timing.paths': {list(paths)}; expected one or more "
                              f"of {list(TIMING_PATHS)}")
    cases = {}
    for kind, predictor in predictors.items():
        for n in points:
            if "numpy" in paths:
                cases[kind, n, "numpy"] = predictor.predict
            if kind == "sparse" and "controller" in paths:
                cases[kind, n, "controller"] = controller_gp_call(predictor, n)
    return cases


def timing_table(predictors: dict[str, GPPredictor], inputs: np.ndarray,
                 timing: dict) -> pd.DataFrame:
    """Columns ``model, points, seconds_per_call, path``: the median time of one call of every
    case of :func:`timing_cases`, all measured here, in this process.

    Every case makes ``timing['calls']`` timed calls (rounded up to a multiple of the rounds),
    spread over ``timing['rounds']`` rounds, each timing every case in turn (after
    ``timing['warmup_calls']`` untimed calls of its own), so a change of the machine's load
    between blocks affects all of them alike and their ratios stay meaningful.
    """
    rounds = int(timing["rounds"])
    per_round = -(-int(timing["calls"]) // rounds)
    cases = timing_cases(predictors, [int(n) for n in timing["points"]],
                         tuple(timing["paths"]))
    pools = {case: query_pool(inputs, case[1], 64, int(timing["seed"])) for case in cases}
    times: dict[tuple, list[np.ndarray]] = {case: [] for case in cases}
    for _ in range(rounds):
        for case, call in cases.items():
            times[case].append(call_times(call, pools[case], per_round,
                                          int(timing["warmup_calls"])))
    rows = []
    for (kind, points, path) in cases:
        pooled = np.concatenate(times[kind, points, path])
        seconds = float(np.median(pooled))
        print(f"evaluate: {kind} predictor, {path} path, {points} point(s): median "
              f"{seconds:.3e} s over {len(pooled)} calls in {rounds} round(s)")
        rows.append({"model": kind, "points": points, "seconds_per_call": seconds,
                     "path": path})
    return pd.DataFrame(rows, columns=list(GP_TIMING_COLUMNS))



# --- findings the summary states --------------------------------------------------------------
def improvement_over_arx(rmse: pd.DataFrame) -> dict[str, float] | None:
    """The GP models' improvement over the ARX in mean RMSE, ``1 - model / arx``.

    Parameters
    ----------
    rmse : DataFrame
        ``tables/rmse.csv`` as written (:func:`rmse_table`).

    Returns
    -------
    dict or None
        ``{"gp_arx": ..., "sparse_gp_arx": ...}`` (fractions; negative: worse than the ARX),
        or None when a model's ``mean`` row is missing.
    """
    mean = rmse[rmse["dataset"] == "mean"].set_index("model")["rmse"]
    if not set(MODELS) <= set(mean.index):
        return None
    return {model: float(1 - mean[model] / mean["arx"]) for model in MODELS if model != "arx"}


def exact_sparse_time_ratios(timing: pd.DataFrame) -> dict[int, float]:
    """How many times longer a call of the exact predictor takes than one of the sparse, per
    number of query points, on the ``numpy`` path.

    Parameters
    ----------
    timing : DataFrame
        ``tables/gp_timing.csv`` as written (:func:`timing_table`).

    Returns
    -------
    dict
        ``{points: exact seconds per call / sparse seconds per call}``, in increasing
        ``points``, for the numbers of points at which both were timed.
    """
    numpy_rows = timing[timing["path"] == "numpy"]
    ratios = {}
    for points in sorted(set(timing["points"])):
        at = numpy_rows[numpy_rows["points"] == points].set_index("model")["seconds_per_call"]
        if set(KINDS) <= set(at.index):
            ratios[int(points)] = float(at["exact"] / at["sparse"])
    return ratios


# --- figures ---------------------------------------------------------------------------------

def plot_log(p: LogPrediction, table: pd.DataFrame, band_sigma: float, stem):
    """Measured HV velocity, ARX, ARX + exact GP with its band; below, the residual and the GP."""
    from mixedplatoon.core.plotting import save_figure, subplots

    fig, axes = subplots(2, sharex=True)
    top, bottom = axes[:, 0]
    rmse = table.set_index(["model", "dataset"])["rmse"]
    mean, std = p.prediction("gp_arx"), np.sqrt(p.gp_var_m2ps2["exact"])
    top.fill_between(p.t_s, mean - band_sigma * std, mean + band_sigma * std, color="C1",
                     alpha=0.25, lw=0, label=f"ARX + GP, {band_sigma:g} sigma")
    top.plot(p.t_s, p.v_hv_mps, "k", lw=1.2, label="HV measured")
    top.plot(p.t_s, p.arx_mps, "C0", lw=1, label=f"ARX (RMSE {rmse['arx', p.log_id]:.3f} m/s)")
    top.plot(p.t_s, mean, "C1", lw=1, label=f"ARX + GP (RMSE {rmse['gp_arx', p.log_id]:.3f} m/s)")
    top.set_ylabel("v (m/s)")
    top.set_title(f"test log {p.log_id}: HV velocity", fontsize=9)
    top.legend(fontsize=7, ncol=2)
    residual = p.v_hv_mps - p.arx_mps
    gp_mean = p.gp_mean_mps["exact"]
    bottom.fill_between(p.t_s, gp_mean - band_sigma * std, gp_mean + band_sigma * std,
                        color="C1", alpha=0.25, lw=0)
    bottom.plot(p.t_s, residual, "k", lw=1, label="measured - ARX (eq. 4 target)")
    bottom.plot(p.t_s, gp_mean, "C1", lw=1, label="GP mean")
    bottom.set_ylabel("residual (m/s)")
    bottom.set_xlabel("t (s)")
    bottom.legend(fontsize=7)
    return save_figure(fig, stem)


def plot_sparse_vs_exact(p: LogPrediction, table: pd.DataFrame, predictors, band_sigma: float,
                         stem):
    """One test log: ARX, ARX + exact GP, ARX + sparse GP; the inducing points in input space."""
    from mixedplatoon.core.plotting import save_figure, subplots

    fig, axes = subplots(2)
    top, bottom = axes[:, 0]
    rmse = table.set_index(["model", "dataset"])["rmse"]
    top.plot(p.t_s, p.v_hv_mps, "k", lw=1.2, label="HV measured")
    top.plot(p.t_s, p.arx_mps, "C0", lw=1, label=f"ARX ({rmse['arx', p.log_id]:.3f} m/s)")
    for model, kind, color in (("gp_arx", "exact", "C1"), ("sparse_gp_arx", "sparse", "C2")):
        mean, std = p.prediction(model), np.sqrt(p.gp_var_m2ps2[kind])
        top.fill_between(p.t_s, mean - band_sigma * std, mean + band_sigma * std, color=color,
                         alpha=0.2, lw=0)
        n = predictors[kind].n_points
        top.plot(p.t_s, mean, color, lw=1,
                 label=f"ARX + {kind} GP, {n} points ({rmse[model, p.log_id]:.3f} m/s)")
    top.set_xlabel("t (s)")
    top.set_ylabel("v (m/s)")
    top.set_title(f"test log {p.log_id}: sparse vs exact GP vs ARX "
                  f"(bands {band_sigma:g} sigma)", fontsize=9)
    top.legend(fontsize=7, ncol=2)
    exact, sparse = predictors["exact"], predictors["sparse"]
    bottom.plot(exact.points[:, 1], exact.points[:, 0], ".", color="0.6", ms=2,
                label="training inputs (exact GP)")
    bottom.plot(sparse.points[:, 1], sparse.points[:, 0], "x", color="C2", ms=6, mew=1.5,
                label="inducing points (sparse GP)")
    bottom.set_xlabel("v_AV2[k-1] (m/s)")
    bottom.set_ylabel("v_H[k-1] (m/s)")
    bottom.set_title("GP inputs a_{k-1}", fontsize=9)
    bottom.legend(fontsize=7)
    fig.tight_layout()
    return save_figure(fig, stem)


# --- CLI -------------------------------------------------------------------------------------

def _load_predictor(path: Path, kind: str) -> GPPredictor:
    if not Path(path).exists():
        raise EvaluationError(f"{path}: exported {kind} GP predictor not found "
                              "(run the gp stage first)")
    predictor = GPPredictor.from_npz(path)
    if predictor.kind != kind:
        raise EvaluationError(f"{path}: predictor kind {predictor.kind!r}, expected {kind!r}")
    return predictor


def run(dataset_dir: Path, arx_path: Path, arx_rmse_path: Path, gp_paths: dict[str, Path],
        params: dict, tables_dir: Path, fig_dir: Path, manifest_dir: Path,
        description_path: Path | None = None, following_paths: tuple[Path, Path] | None = None
        ) -> list[Path]:
    """Score, time and plot the GP models of one variant (on the test logs of
    ``description_path`` when given, else of the folder's ``dataset.json``); return the paths
    written."""
    for key in ("timing", "band_sigma", "comparison_log", "scoring"):
        if key not in params:
            raise EvaluationError(f"params: missing key {key!r}")
    for path in (arx_path, arx_rmse_path):
        if not Path(path).exists():
            raise EvaluationError(f"{path}: not found (run the identify stage first)")
    model = ArxModel.read(arx_path)
    predictors = {kind: _load_predictor(gp_paths[kind], kind) for kind in KINDS}
    description, logs = read_dataset(dataset_dir, description_path)
    if params["comparison_log"] not in description.test:
        raise EvaluationError(f"params key 'comparison_log': {params['comparison_log']!r} is not "
                              f"a test log of {dataset_dir} (test logs {list(description.test)})")
    following = None if following_paths is None else FollowingModels.read(*following_paths)
    predictions = [predict_log(model, predictors, logs[i], params["scoring"], following)
                   for i in description.test]
    table = rmse_table(predictions)
    check_arx_rows(table, read_csv(arx_rmse_path, "ARX RMSE table", "the identify stage"),
                   str(arx_rmse_path))
    print("evaluate: RMSE on the test logs (m/s):")
    print(table.to_string(index=False, float_format="%.4f"))

    timing = timing_table(predictors, np.vstack([p.inputs for p in predictions]),
                          params["timing"])
    print("evaluate: exported predictors, median seconds per call (mean and variance):")
    print(timing.to_string(index=False, float_format="%.3e"))
    one = timing[(timing["points"] == 1) & (timing["path"] == "numpy")].set_index("model")[
        "seconds_per_call"]
    if {"exact", "sparse"} <= set(one.index):
        print(f"evaluate: exact/sparse ratio at one point {one['exact'] / one['sparse']:.1f}x")

    tables_dir.mkdir(parents=True, exist_ok=True)
    fig_dir.mkdir(parents=True, exist_ok=True)
    paths = [tables_dir / RMSE_CSV, tables_dir / GP_TIMING_CSV]
    with atomic_outputs(*paths) as (tmp_rmse, tmp_timing):
        table.to_csv(tmp_rmse, index=False, float_format="%.6f")
        timing.to_csv(tmp_timing, index=False, float_format="%.6e")
    outputs = list(paths)
    if following is not None:
        outputs += write_following(predictions, table, tables_dir, fig_dir)
    band = float(params["band_sigma"])
    for p in predictions:
        outputs += plot_log(p, table, band, fig_dir / f"gp_arx_{p.log_id}")
    compared = next(p for p in predictions if p.log_id == params["comparison_log"])
    outputs += plot_sparse_vs_exact(compared, table, predictors, band,
                                    fig_dir / "gp_sparse_vs_exact")
    inputs = [Path(arx_path), Path(arx_rmse_path), *(Path(gp_paths[k]) for k in KINDS),
              *map(Path, following_paths or ()),
              description_path or description_file(dataset_dir)]
    inputs += [log_path(dataset_dir, i) for i in description.test]
    write_manifest(manifest_dir, "evaluate", inputs, outputs, params, speed_index=measure())
    return outputs


def write_following(predictions: list[LogPrediction], table: pd.DataFrame, tables_dir: Path,
                    fig_dir: Path) -> list[Path]:
    """``tables/spacing_rmse.csv`` and the figure of every model on the test logs
    (``car_following_test_logs``); return their paths."""
    log_ids = [p.log_id for p in predictions]
    spacing = spacing_table(log_ids, [p.following for p in predictions])
    print("evaluate: spacing RMSE of the free-running models (m):")
    print(spacing.to_string(index=False, float_format="%.3f"))
    path = tables_dir / "spacing_rmse.csv"
    with atomic_outputs(path) as (tmp,):
        spacing.to_csv(tmp, index=False, float_format="%.6f")
    models = ("arx", "gp_arx", *FOLLOWING_MODELS)
    figure = plot_following(log_ids, [{m: p.prediction(m) for m in models} for p in predictions],
                            [p.v_hv_mps for p in predictions], [p.t_s for p in predictions],
                            [p.following for p in predictions], table,
                            fig_dir / "car_following_test_logs")
    return [path, *figure]


def main(argv: list[str] | None = None) -> int:
    parser = stage_parser(__spec__.name, __doc__)
    add_shared(parser, "--dataset", "--arx", "--gp-exact", "--gp-sparse", "--params")
    parser.add_argument("--arx-rmse", type=Path, required=True,
                        help="arx_rmse.csv of the identify stage (cross-check)")
    parser.add_argument("--tables-dir", type=Path, required=True)
    add_shared(parser, "--fig-dir", "--manifest-dir", "--description",
               manifest_dir={"required": True})
    parser.add_argument("--car-following", type=Path,
                        help="car_following.json of the car-following stage (with --idm-gp)")
    parser.add_argument("--idm-gp", type=Path, help="idm_exact.npz: the IDM's exported GP")
    args = parser.parse_args(argv)
    if (args.car_following is None) != (args.idm_gp is None):
        parser.error("--car-following and --idm-gp go together")
    return run_guarded("evaluate: invalid input", lambda: run(
        args.dataset, args.arx, args.arx_rmse, {"exact": args.gp_exact, "sparse": args.gp_sparse},
        json.loads(args.params), args.tables_dir, args.fig_dir, args.manifest_dir,
        args.description,
        None if args.car_following is None else (args.car_following, args.idm_gp)),
        (LogValidationError, EvaluationError, CarFollowingError, ArtifactError))


if __name__ == "__main__":
    raise SystemExit(main())
