"""Stage ``monte_carlo``: does the GP-MPC's chance constraint deliver what it promises?

Many closed-loop runs of a scenario with a random human (:mod:`mixedplatoon.human`), per
variant, scenario, controller, human and p_def (a *cell*, :func:`configured_cells`), in batches
of seeds that run as separate jobs; :mod:`mixedplatoon.safety` collects them into
``tables/safety.csv`` and the figures.

Humans (config ``monte_carlo.humans``, one entry each; :data:`HUMANS`):

- ``gp_sample``: ARX + the plant GP's mean + its predictive std times a standard normal, drawn
  at every step (:class:`~mixedplatoon.human.GpSampleHuman`); the std from a table of the exact
  GP made once per variant (:class:`~mixedplatoon.human.PredictiveStdGrid`, job ``prepare``);
- ``residual_replay``: ARX + blocks of the real residual sequences ``v_H[k] - ARX[k]`` of the
  held-out test logs (:class:`~mixedplatoon.human.ResidualReplayHuman`), scored as the
  variant's GP stage scores them (:mod:`mixedplatoon.scoring`): one residual per ARX sample,
  applied one per loop step, as the plant applies its ARX once per loop step;
- ``other_driver``: as ``gp_sample``, with the ARX and exact GP of data split ``only_<D>``
  (trained on driver D's logs only) as the plant, while the controller has the ARX and sparse GP
  of split ``lodo_<D>`` (trained on the other drivers' logs); D per dataset
  (``drivers.<dataset>``), a dataset without one does not run it.

Seeds: a cell's runs are the seeds ``base_seed + 0 .. runs - 1``; run ``seed`` draws from
``numpy.random.default_rng(seed)`` and nothing else, and no solve of a run depends on another
run (a solver that keeps state is reset before each run; DAQP, the 2-AV platoon's, has none), so
a row depends on its seed only: rerun it alone (``rerun``), or batch the seeds in any way, and
the row is the same. The nominal MPC and the GP-MPC face the same draws for a seed (common
random numbers), and so do the cells of the p_def sweep.

The loop (:class:`LeanLoop`) is :func:`mixedplatoon.simulation.closed_loop_steps` without the
trace, for :data:`LANES` runs stepped together: the same measurements, the same plans (each
lane's problem solved by the controller's solver, the plans rolled out together,
:class:`~mixedplatoon.mpc.MpcLanes`), the same plant (its lanes,
:func:`~mixedplatoon.human.start_lanes`), on arrays allocated once per job, the runs' metrics
taken from them at the end. Its runs are those of :func:`~mixedplatoon.simulation.simulate` to
the bit, however many lanes (``tests/test_monte_carlo.py``).

Command line::

    python -m mixedplatoon.monte_carlo prepare --human '<json>' ... --out-dir <dir>
    python -m mixedplatoon.monte_carlo batch --controller gpmpc --p-def 0.95 ... \\
        --first-seed 0 --count 500 --out-dir <batch dir>
    python -m mixedplatoon.monte_carlo rerun --batch <batch dir> --seed 17 [--trace run.csv]

``batch`` writes ``rows.csv`` (one row per seed, :data:`~mixedplatoon.contract.SAFETY_RUN_COLUMNS`),
``run.json`` (its arguments, timing with the machine-speed index measured before the runs,
:func:`mixedplatoon.speed_index.measure`, and the human's diagnostics) and ``manifest.json``;
``rerun`` reruns one seed of a batch from its ``run.json`` and compares the row with the batch's.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import gc
import json
import math
import sys
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from mixedplatoon.arx import ArxModel
from mixedplatoon.contract import CONTROLLERS, SAFETY_RUN_COLUMNS
from mixedplatoon.human import (
    GpSampleHuman,
    PredictiveStdGrid,
    ResidualReplayHuman,
    start_lanes,
)
from mixedplatoon.mpc import STATELESS_SOLVERS, MpcController, MpcLanes
from mixedplatoon.platoon import Scenario
from mixedplatoon.provenance import atomic_outputs, write_json_atomic, write_manifest
from mixedplatoon.simulation import LoopSettings, PlatoonLanes
from mixedplatoon.speed_index import measure as measure_speed_index

#: The Monte Carlo's humans (config ``monte_carlo.humans``).
HUMANS = ("gp_sample", "residual_replay", "other_driver")
#: Humans that draw from a GP's predictive distribution (they need a std table).
GP_HUMANS = ("gp_sample", "other_driver")
#: What a cell is for: the headline cells, the rest of the p_def sweep, the other humans on the
#: headline scenario, the other scenarios (config ``monte_carlo.run_presets.<preset>``).
ROLES = ("headline", "p_def_sweep", "humans", "scenarios")
#: The data splits of the ``other_driver`` human: the plant's and the controller's.
PLANT_SPLIT, CONTROLLER_SPLIT = "only_{driver}", "lodo_{driver}"


def p_def_text(p_def: float) -> str:
    """A p_def as it appears in paths and in ``tables/safety.csv`` (``0.95``, ``0.5``)."""
    return f"{float(p_def):g}"


# --- the configuration ------------------------------------------------------------------------

@dataclasses.dataclass(frozen=True)
class Cell:
    """One cell of the Monte Carlo: its runs are seeds ``base_seed + 0 .. runs - 1``."""

    scenario: str
    controller: str
    human: str
    p_def: str
    runs: int
    role: str

    @property
    def name(self) -> str:
        """``<controller>_<human>_p<p_def>``: the cell's file stem."""
        return f"{self.controller}_{self.human}_p{self.p_def}"

    def batches(self, batch_size: int, base_seed: int) -> list[tuple[int, int, int]]:
        """``(batch index, first seed, number of seeds)`` of each batch."""
        return [(i, base_seed + first, min(batch_size, self.runs - first))
                for i, first in enumerate(range(0, self.runs, batch_size))]


def other_driver(config: Mapping[str, Any]) -> str | None:
    """The ``other_driver`` human's driver for the selected dataset
    (``monte_carlo.humans.other_driver.drivers.<dataset>``), or None: not run for it."""
    entry = config["monte_carlo"]["humans"].get("other_driver")
    if entry is None:
        return None
    return (entry.get("drivers") or {}).get(config["dataset"]["name"])


def active_humans(config: Mapping[str, Any]) -> list[str]:
    """The humans that run for the selected dataset, in config order: every entry of
    ``monte_carlo.humans``, ``other_driver`` only where the dataset names its driver."""
    return [h for h in config["monte_carlo"]["humans"]
            if h != "other_driver" or other_driver(config) is not None]


def run_preset(mc: Mapping[str, Any]) -> dict[str, int]:
    """The run counts (per role) and batch size of the selected preset (``monte_carlo.runs``)."""
    name = mc["runs"]
    presets = mc["run_presets"]
    if name not in presets:
        raise ValueError(f"config monte_carlo.runs: {name!r} is not a preset; expected one of "
                         f"{sorted(presets)} (monte_carlo.run_presets)")
    preset = dict(presets[name])
    missing = [role for role in ROLES if role not in preset]
    if missing:
        raise ValueError(f"config monte_carlo.run_presets.{name}: missing run counts {missing}")
    preset.setdefault("batch_size", mc["batch_size"])
    for key, value in preset.items():
        if int(value) < 1:
            raise ValueError(f"config monte_carlo.run_presets.{name}.{key} = {value}: expected "
                             "an integer >= 1")
    return {key: int(value) for key, value in preset.items()}


def configured_cells(config: Mapping[str, Any]) -> list[Cell]:
    """Every cell of the Monte Carlo, the same for every variant.

    Per scenario of ``monte_carlo.scenarios``, human of ``monte_carlo.humans`` and controller:
    one cell at the headline p_def (the nominal MPC has no p_def: its cells carry the p_def
    they are compared with). On the headline scenario with the headline human, the GP-MPC also
    runs every other p_def of ``monte_carlo.p_def_sweep``. Run counts by role
    (:func:`run_preset`).
    """
    mc = config["monte_carlo"]
    counts = run_preset(mc)
    head = mc["headline"]
    head_p = p_def_text(head["p_def"])
    cells = []
    for scenario in mc["scenarios"]:
        for human in active_humans(config):
            if scenario == head["scenario"]:
                role = "headline" if human == head["human"] else "humans"
            else:
                role = "scenarios"
            for controller in CONTROLLERS:
                cells.append(Cell(scenario, controller, human, head_p, counts[role], role))
    for p_def in mc["p_def_sweep"]:
        if p_def_text(p_def) != head_p:
            cells.append(Cell(head["scenario"], "gpmpc", head["human"], p_def_text(p_def),
                              counts["p_def_sweep"], "p_def_sweep"))
    return cells


def human_entry(config: Mapping[str, Any], variant: str, name: str) -> dict[str, Any]:
    """A human's config entry as a variant's jobs use it, with its name: a GP human's
    ``include_noise: controller`` becomes the variant's ``control.gp_include_noise`` (the
    human then draws from the predictive distribution the controller assumes)."""
    entry = {"name": name, **config["monte_carlo"]["humans"][name]}
    if entry.get("include_noise") == "controller":
        from mixedplatoon.config import stage_params

        control = stage_params(config, variant, "control")
        entry["include_noise"] = bool(control["gp_include_noise"])
    return entry


def check_config(config: Mapping[str, Any], dataset_dir: str | Path | None = None,
                 split_names: Sequence[str] | None = None) -> None:
    """What the schema cannot check, at parse time; raises ValueError naming the key.

    The headline and the scenarios must be configured ones; p_def values in [0.5, 1); the
    ``other_driver`` human's splits (``only_<D>``, ``lodo_<D>``) must run (``split_names``);
    ``residual_replay.block_steps`` at most the shortest residual sequence of the test logs in
    any run variant (read from the logs in ``dataset_dir`` when they are there; the job checks
    again).
    """
    mc = config["monte_carlo"]
    run_preset(mc)
    scenarios = config.get("scenarios") or {}
    for i, name in enumerate(mc["scenarios"]):
        if name not in scenarios:
            raise ValueError(f"config monte_carlo.scenarios[{i}]: {name!r} is not a scenario; "
                             f"expected one of {sorted(scenarios)}")
    head = mc["headline"]
    if head["scenario"] not in mc["scenarios"]:
        raise ValueError(f"config monte_carlo.headline.scenario: {head['scenario']!r} is not in "
                         f"monte_carlo.scenarios {list(mc['scenarios'])}")
    if head["human"] not in active_humans(config):
        raise ValueError(f"config monte_carlo.headline.human: {head['human']!r} is not one of "
                         f"the humans that run for dataset {config['dataset']['name']!r}: "
                         f"{active_humans(config)} (monte_carlo.humans)")
    for key, value in [("headline.p_def", head["p_def"]),
                       *((f"p_def_sweep[{i}]", p) for i, p in enumerate(mc["p_def_sweep"]))]:
        if not 0.5 <= float(value) < 1.0:
            raise ValueError(f"config monte_carlo.{key} = {value}: expected a probability in "
                             "[0.5, 1)")
    texts = [p_def_text(p) for p in mc["p_def_sweep"]]
    if len(set(texts)) != len(texts):
        raise ValueError(f"config monte_carlo.p_def_sweep: {list(mc['p_def_sweep'])} names a "
                         "p_def twice; expected each once")
    unknown = [h for h in mc["humans"] if h not in HUMANS]
    if unknown:
        raise ValueError(f"config monte_carlo.humans: {unknown[0]!r} is not a human; expected "
                         f"one of {list(HUMANS)}")
    driver = other_driver(config)
    if driver is not None and split_names is not None:
        dataset = config["dataset"]["name"]
        for split in (PLANT_SPLIT.format(driver=driver), CONTROLLER_SPLIT.format(driver=driver)):
            if split not in split_names:
                raise ValueError(f"config monte_carlo.humans.other_driver.drivers.{dataset} = "
                                 f"{driver!r} needs data split {split!r} (config splits."
                                 f"{dataset}, run_splits); running: {sorted(split_names)}")
    if "residual_replay" in mc["humans"] and dataset_dir is not None:
        block = int(mc["humans"]["residual_replay"]["block_steps"])
        from mixedplatoon.config import stage_params

        for variant in config["run_variants"]:
            dt = float(stage_params(config, variant, "identify")["model_dt_s"])
            scoring = stage_params(config, variant, "gp")["scoring"]
            lengths = residual_lengths(dataset_dir, config["dataset"]["test"], dt, scoring)
            if lengths and block > min(lengths.values()):
                shortest = min(lengths, key=lengths.get)
                raise ValueError(
                    f"config monte_carlo.humans.residual_replay.block_steps = {block}: expected "
                    f"1 .. {lengths[shortest]} (the shortest residual sequence of the test logs "
                    f"in variant {variant!r}: log {shortest}, ARX sample time {dt:g} s, scoring "
                    f"{scoring!r})")


# --- residual sequences -----------------------------------------------------------------------

def residual_lengths(dataset_dir: str | Path, log_ids: Sequence[str], arx_dt_s: float,
                     scoring: str) -> dict[str, int]:
    """How many residuals :func:`replay_residuals` gives per log, from the logs' times only
    (empty when a log is not there yet or not readable, before the ingest stage: the prepare
    job checks again)."""
    out = {}
    for log_id in log_ids:
        path = Path(dataset_dir) / f"{log_id}.csv"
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
    from mixedplatoon.logs import read_description, read_log
    from mixedplatoon.scoring import scored_log

    limits = read_description(dataset_dir).sample_limits
    return {log_id: scored_log(arx, read_log(Path(dataset_dir) / f"{log_id}.csv", limits),
                               scoring).residuals()[1]
            for log_id in log_ids}


# --- the loop -----------------------------------------------------------------------------

def step_ranges(steps: np.ndarray) -> str:
    """Sorted step indices as ranges: ``[3, 4, 5, 9]`` -> ``"3-5 9"``."""
    if len(steps) == 0:
        return ""
    breaks = np.flatnonzero(np.diff(steps) != 1)
    firsts = np.concatenate([[steps[0]], steps[breaks + 1]])
    lasts = np.concatenate([steps[breaks], [steps[-1]]])
    return " ".join(f"{a}" if a == b else f"{a}-{b}" for a, b in zip(firsts, lasts))


def parse_step_ranges(text: str) -> list[int]:
    """The inverse of :func:`step_ranges`."""
    steps = []
    for part in str(text).split():
        first, _, last = part.partition("-")
        steps += range(int(first), int(last or first) + 1)
    return steps


#: Runs a Monte Carlo job steps together (:class:`LeanLoop`): enough to spread each step's
#: array operations and plan-function call over many runs (8 to 64 measured alike).
LANES = 32


class LeanLoop:
    """One scenario's closed loop under one controller, prepared once for many runs.

    :func:`~mixedplatoon.simulation.closed_loop_steps` without the trace, ``lanes`` runs at a
    time: the same states (:class:`~mixedplatoon.simulation.PlatoonLanes`, one lane per run,
    allocated once per number of lanes), the same plans (the controller steps the lanes,
    :class:`~mixedplatoon.mpc.MpcLanes`), the same plants (the human's lanes). Every operation
    on a lane's numbers is the one its run alone makes, so a row does not depend on the lanes
    beside it. With a solver that keeps state between solves
    (:data:`~mixedplatoon.mpc.STATELESS_SOLVERS` names those that do not) runs go one at a
    time, each after a solver reset. The states of the last runs stay (:meth:`last`,
    :meth:`trace`).
    """

    def __init__(self, scenario: Scenario, controller: MpcController, loop: LoopSettings,
                 lanes: int = LANES):
        settings = controller.settings
        if controller.n_av != scenario.n_av:
            raise ValueError(f"scenario {scenario.name!r} has {scenario.n_av} AVs, the "
                             f"controller was built for {controller.n_av}")
        self.scenario, self.controller, self.loop = scenario, controller, loop
        self.lanes = lanes if settings.solver in STATELESS_SOLVERS else 1
        self._groups: dict[int, tuple[PlatoonLanes, MpcLanes]] = {}
        one = self._group(1)[0]
        self.K, self.M, self.pad, self.t_s = one.K, one.M, one.pad, one.t_s
        self.v_ref_trace = scenario.reference(self.t_s)[:self.K]
        self._last: PlatoonLanes | None = None

    def _group(self, n: int) -> tuple[PlatoonLanes, MpcLanes]:
        """The states and the controller's lanes of ``n`` runs stepped together."""
        if n not in self._groups:
            self._groups[n] = (PlatoonLanes(self.scenario, self.controller.settings, self.loop,
                                            n), MpcLanes(self.controller, n))
        return self._groups[n]

    def run(self, human, seed: int) -> dict[str, Any]:
        """One run with the human's draws from ``default_rng(seed)``: its row."""
        return self.run_lanes(human, [seed])[0]

    def run_many(self, human, seeds: Sequence[int]) -> list[dict[str, Any]]:
        """The rows of ``seeds`` (in order), :attr:`lanes` runs at a time."""
        seeds = [int(seed) for seed in seeds]
        return [row for first in range(0, len(seeds), self.lanes)
                for row in self.run_lanes(human, seeds[first:first + self.lanes])]

    def run_lanes(self, human, seeds: Sequence[int]) -> list[dict[str, Any]]:
        """The runs of ``seeds`` stepped together (one lane each, at most :attr:`lanes`), each
        with the human's draws from ``default_rng(seed)``: their rows."""
        if not 1 <= len(seeds) <= self.lanes:
            raise ValueError(f"{len(seeds)} runs together: expected 1 .. {self.lanes}")
        state, lanes = self._group(len(seeds))
        if not lanes.fast:
            self.controller.reset_solver()
        sc = self.scenario
        plants = start_lanes(human, sc.v0_hv_mps, sc.v0_av_mps[-1],
                             [np.random.default_rng(seed) for seed in seeds])
        state.start()
        lanes.start()
        failed = np.zeros(len(seeds), dtype=int)
        for k in range(state.K):
            lanes.step(state.measured(k), functools.partial(state.measurement, k))
            failed += lanes.failed
            state.advance(k, lanes.first_acceleration, plants)
        self._last = state
        return [self.row(seed, int(failed[lane]), state, lane) for lane, seed in enumerate(seeds)]

    def row(self, seed: int, failed: int, state: PlatoonLanes, lane: int) -> dict[str, Any]:
        """Lane ``lane``'s run's metrics (:data:`~mixedplatoon.contract.SAFETY_RUN_COLUMNS`):
        gaps over every sample ``0 .. K`` (the final state included, as the closed-loop table
        takes them), the control cost of eq. (18) over the K steps (as
        :func:`mixedplatoon.metrics.control_cost`)."""
        s = self.controller.settings
        p_av, p_hv = state.lane("p_av", lane), state.lane("p_hv", lane)
        gap_hv = p_av[:, -1] - p_hv
        below = np.flatnonzero(gap_hv < s.gap_m)
        v, a = state.lane("v_av", lane)[:self.K], state.lane("a_av", lane)
        cost = s.q_ref * np.sum((v[:, 0] - self.v_ref_trace) ** 2)
        cost += s.q_follow * np.sum(np.diff(v, axis=1) ** 2)
        cost += s.r_acc * np.sum(a**2)
        return {"seed": int(seed), "min_gap_hv": float(gap_hv.min()),
                "violation_steps": int(below.size), "any_violation": int(below.size > 0),
                "final_p_hv": float(p_hv[-1]), "control_cost": float(cost),
                "failed_steps": int(failed),
                "min_gap_av": (float(np.min(p_av[:, :-1] - p_av[:, 1:]))
                               if self.M > 1 else math.nan),
                "violated_steps": step_ranges(below)}

    def last(self, name: str, lane: int = -1) -> np.ndarray:
        """Array ``name`` (:meth:`~mixedplatoon.simulation.PlatoonLanes.lane`) of lane ``lane``
        of the last runs stepped together (by default the last run), samples first."""
        if self._last is None:
            raise ValueError("LeanLoop: no run yet")
        return self._last.lane(name, range(self._last.n)[lane])

    @property
    def p_av(self) -> np.ndarray:
        """The last run's AV positions (sample, AV)."""
        return self.last("p_av")

    @property
    def p_hv(self) -> np.ndarray:
        """The last run's HV positions."""
        return self.last("p_hv")

    @property
    def v_hv_pad(self) -> np.ndarray:
        """The last run's HV velocities, after :attr:`pad` values before t = 0."""
        return self.last("v_hv_pad")

    def trace(self, lane: int = -1) -> pd.DataFrame:
        """The states per sample (0 .. K) and the accelerations applied of lane ``lane`` of the
        last runs stepped together (by default the last run)."""
        p_av, v_av, a_av = (self.last(name, lane) for name in ("p_av", "v_av", "a_av"))
        p_hv, v_hv = self.last("p_hv", lane), self.last("v_hv", lane)
        cols = {"t": self.t_s}
        for m in range(self.M):
            cols.update({f"p_av{m + 1}": p_av[:, m], f"v_av{m + 1}": v_av[:, m],
                         f"a_av{m + 1}": np.append(a_av[:, m], np.nan)})
        cols.update(p_hv=p_hv, v_hv=v_hv, gap_hv=p_av[:, -1] - p_hv)
        return pd.DataFrame(cols)


def run_seeds(loop: LeanLoop, human, seeds: Sequence[int]) -> tuple[pd.DataFrame, float]:
    """Rows of ``seeds`` (in order) and the seconds the runs took (their loops only)."""
    started = time.perf_counter()
    rows = loop.run_many(human, seeds)
    return pd.DataFrame(rows, columns=list(SAFETY_RUN_COLUMNS)), time.perf_counter() - started


def write_rows(frame: pd.DataFrame, path: Path) -> None:
    """A batch's or cell's rows as CSV (every float to 15 significant digits)."""
    with atomic_outputs(path) as (tmp,):
        frame.to_csv(tmp, index=False, float_format="%.15g")


# --- the humans from their inputs -----------------------------------------------------------

def make_human(human: Mapping[str, Any], plant_arx: ArxModel, plant_gp, human_data: Path,
               v_min_mps: float | None):
    """The human ``human`` (``{"name": ..., <entry>}``) of one job: the plant's ARX (the
    loop's), its exact GP (GP humans) and the ``prepare`` job's data (std table or residuals)."""
    name = human["name"]
    if name in GP_HUMANS:
        if plant_gp is None:
            raise ValueError(f"human {name!r} needs the plant's exact GP (--plant-gp)")
        grid = PredictiveStdGrid.from_npz(human_data, gp=plant_gp)
        if grid.include_noise != bool(human["include_noise"]):
            raise ValueError(f"{human_data}: std table with include_noise = "
                             f"{grid.include_noise}, the human's entry says "
                             f"{human['include_noise']} (rerun prepare)")
        return GpSampleHuman(plant_arx, plant_gp, grid, v_min_mps)
    if name == "residual_replay":
        with np.load(human_data, allow_pickle=False) as data:
            ids = [str(i) for i in data["log_ids"]]
            residuals = tuple(data[f"residual_{i}"] for i in range(len(ids)))
        return ResidualReplayHuman(plant_arx, residuals, int(human["block_steps"]), v_min_mps)
    raise ValueError(f"human {name!r}: expected one of {HUMANS}")


def prepare(args) -> int:
    """A human's data, once per variant: the std table of the plant's exact GP (GP humans), or
    the residual sequences of the test logs (``residual_replay``)."""
    human = json.loads(args.human)
    name = human["name"]
    out_dir = Path(args.out_dir)
    npz, info_path = out_dir / "human.npz", out_dir / "human.json"
    started = time.perf_counter()
    if name in GP_HUMANS:
        from mixedplatoon.gp_predict import GPPredictor

        gp = GPPredictor.from_npz(args.gp_exact)
        box = human["grid"]
        grid = PredictiveStdGrid.tabulate(gp, float(box["v_min_mps"]), float(box["v_max_mps"]),
                                          float(box["points_per_lengthscale"]),
                                          bool(human["include_noise"]))
        error = grid.interpolation_error(gp, int(box["check_points"]), int(box["check_seed"]))
        tolerance = float(box["max_abs_error_mps"])
        if error["max_abs_error_mps"] > tolerance:
            raise ValueError(
                f"config monte_carlo.humans.{name}.grid: the std table interpolates the exact "
                f"std with an error up to {error['max_abs_error_mps']:.4f} m/s on "
                f"{error['points']} random points, above max_abs_error_mps = {tolerance}; "
                "raise points_per_lengthscale")
        with atomic_outputs(npz) as (tmp,), open(tmp, "wb") as handle:
            grid.to_npz(handle)
        info = {"human": name, "kind": "std_grid", "gp": str(args.gp_exact),
                "include_noise": grid.include_noise, "shape": list(grid.values.shape),
                "low_mps": list(grid.low), "high_mps": list(grid.high),
                "step_mps": list(grid.step), "interpolation_error": error,
                "max_abs_error_mps": tolerance}
        inputs = [args.gp_exact]
    elif name == "residual_replay":
        params = json.loads(args.params)
        loop = LoopSettings.from_params(params)
        arx = loop.loop_arx(ArxModel.read(args.arx))
        residuals = replay_residuals(arx, args.dataset, args.logs, args.scoring)
        block = int(human["block_steps"])
        shortest = min(len(r) for r in residuals.values())
        if block > shortest:
            raise ValueError(f"config monte_carlo.humans.residual_replay.block_steps = {block}: "
                             f"expected 1 .. {shortest} (the shortest residual sequence)")
        with atomic_outputs(npz) as (tmp,), open(tmp, "wb") as handle:
            np.savez(handle, log_ids=np.array(list(residuals)),
                     **{f"residual_{i}": r for i, r in enumerate(residuals.values())})
        info = {"human": name, "kind": "residuals", "scoring": args.scoring,
                "arx_dt_s": arx.dt_s, "block_steps": block,
                "logs": {k: {"samples": len(r), "mean_mps": float(np.mean(r)),
                             "std_mps": float(np.std(r))} for k, r in residuals.items()}}
        inputs = [args.arx, *(Path(args.dataset) / f"{i}.csv" for i in args.logs)]
    else:
        raise ValueError(f"human {name!r}: expected one of {HUMANS}")
    info["seconds"] = time.perf_counter() - started
    write_json_atomic(info_path, info)
    write_manifest(out_dir, "monte_carlo_human", inputs, [npz, info_path], {"human": human})
    print(f"monte_carlo prepare: {name}: {json.dumps(info)}")
    return 0


# --- batches and reruns ------------------------------------------------------------------------

BATCH_ARGS = ("controller", "arx", "gp_sparse", "plant_arx", "plant_gp", "human_data", "human",
              "params", "p_def", "scenario")


@dataclasses.dataclass
class Job:
    """What a batch builds once: the loop (with its controller) and the human."""

    loop: LeanLoop
    human: object
    build_s: float


def build_job(args) -> Job:
    """Controller, loop and human from a batch's arguments (paths and JSON)."""
    from mixedplatoon.gp_predict import GPPredictor
    from mixedplatoon.timing import build_controller

    started = time.perf_counter()
    params = {**json.loads(args.params), "p_def": float(args.p_def)}
    entry = json.loads(args.scenario)
    scenario = Scenario.from_config(entry.pop("name"), entry)
    loop = LoopSettings.from_params(params)
    arx = loop.loop_arx(ArxModel.read(args.arx))
    sparse = GPPredictor.from_npz(args.gp_sparse) if args.gp_sparse else None
    controller = build_controller(params, args.controller, scenario.n_av, arx, sparse)
    plant_arx = loop.loop_arx(ArxModel.read(args.plant_arx))
    plant_gp = GPPredictor.from_npz(args.plant_gp) if args.plant_gp else None
    human = make_human(json.loads(args.human), plant_arx, plant_gp, Path(args.human_data),
                       loop.plant_v_hv_min_mps)
    return Job(LeanLoop(scenario, controller, loop), human, time.perf_counter() - started)


def batch(args) -> int:
    """One batch of seeds: ``rows.csv``, ``run.json`` (arguments, timing), ``manifest.json``."""
    if args.count < 1:
        raise ValueError(f"batch: --count {args.count}, expected at least 1 seed")
    job = build_job(args)
    seeds = list(range(args.first_seed, args.first_seed + args.count))
    speed = measure_speed_index()   # the machine's speed, to set the runs/s of jobs side by side
    gc.collect()
    gc.freeze()          # the objects of the build are never collected; runs make little cycles
    frame, seconds = run_seeds(job.loop, job.human, seeds)
    out_dir = Path(args.out_dir)
    rows, run_json = out_dir / "rows.csv", out_dir / "run.json"
    write_rows(frame, rows)
    grid = getattr(job.human, "std", None)
    record = {
        "args": {key: getattr(args, key) for key in BATCH_ARGS} | {
            "first_seed": args.first_seed, "count": args.count},
        "seeds": [seeds[0], seeds[-1]],
        "timing": {"runs": len(seeds), "run_s": seconds, "build_s": job.build_s,
                   "runs_per_s": len(seeds) / seconds, "threads": 1,
                   "steps_per_run": job.loop.K, "n_av": job.loop.M, "lanes": job.loop.lanes,
                   "speed_index": speed},
        "controller": {"name": job.loop.controller.name, "build_s": job.loop.controller.build_s,
                       "plan_function": job.loop.controller.plan_function_kind},
        "human": {"exact_std_queries": getattr(grid, "exact_queries", None)},
        "violating_runs": int(frame["any_violation"].sum()),
        "failed_steps": int(frame["failed_steps"].sum()),
    }
    write_json_atomic(run_json, record)
    inputs = [p for p in (args.arx, args.gp_sparse, args.plant_arx, args.plant_gp,
                          args.human_data) if p]
    write_manifest(out_dir, "monte_carlo_batch", inputs, [rows, run_json],
                   {k: v for k, v in record["args"].items() if k not in ("arx", "gp_sparse",
                                                                         "plant_arx", "plant_gp",
                                                                         "human_data")})
    print(f"monte_carlo batch: {args.controller} seeds {seeds[0]}..{seeds[-1]}: "
          f"{len(seeds) / seconds:.1f} runs/s (build {job.build_s:.2f} s), "
          f"{record['violating_runs']} runs below Delta, {record['failed_steps']} failed steps")
    return 0


def rerun(args) -> int:
    """One seed of a batch again, from the batch's ``run.json``: prints the row, compares it
    with the batch's (exit 1 when they differ), and writes the run's trace with ``--trace``."""
    batch_dir = Path(args.batch)
    record = json.loads((batch_dir / "run.json").read_text())
    job = build_job(argparse.Namespace(**record["args"]))
    frame = pd.DataFrame([job.loop.run(job.human, args.seed)], columns=list(SAFETY_RUN_COLUMNS))
    text = frame.to_csv(index=False, float_format="%.15g")
    print(text, end="")
    if args.trace:
        with atomic_outputs(args.trace) as (tmp,):
            job.loop.trace().to_csv(tmp, index=False, float_format="%.15g")
    stored = pd.read_csv(batch_dir / "rows.csv", keep_default_na=False, dtype=str)
    match = stored[stored["seed"] == str(args.seed)]
    if match.empty:
        print(f"monte_carlo rerun: seed {args.seed} is not in {batch_dir / 'rows.csv'}")
        return 0
    again = pd.read_csv(pd.io.common.StringIO(text), keep_default_na=False, dtype=str)
    same = match.reset_index(drop=True).equals(again)
    print(f"monte_carlo rerun: seed {args.seed}: "
          f"{'identical to' if same else 'DIFFERS from'} the row in {batch_dir / 'rows.csv'}")
    return 0 if same else 1


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m mixedplatoon.monte_carlo",
                                     description=__doc__.splitlines()[0])
    commands = parser.add_subparsers(dest="command", required=True)
    prep = commands.add_parser("prepare", help="a human's data (std table or residuals)")
    prep.add_argument("--human", required=True, help='{"name": ..., <entry>} as JSON')
    prep.add_argument("--gp-exact", type=Path, help="GP humans: the plant's exact GP")
    prep.add_argument("--arx", type=Path, help="residual_replay: the variant's ARX")
    prep.add_argument("--params", help="residual_replay: control parameters (JSON)")
    prep.add_argument("--dataset", type=Path, help="residual_replay: the dataset folder")
    prep.add_argument("--logs", nargs="+", help="residual_replay: the test logs")
    prep.add_argument("--scoring", help="residual_replay: the GP stage's scoring")
    prep.add_argument("--out-dir", type=Path, required=True)
    run = commands.add_parser("batch", help="one batch of seeds of one cell")
    run.add_argument("--controller", choices=CONTROLLERS, required=True)
    run.add_argument("--arx", required=True, help="the controller's ARX")
    run.add_argument("--gp-sparse", default=None, help="the GP-MPC's sparse GP")
    run.add_argument("--plant-arx", required=True, help="the plant's ARX")
    run.add_argument("--plant-gp", default=None, help="the plant's exact GP (GP humans)")
    run.add_argument("--human-data", required=True, help="the prepare job's human.npz")
    run.add_argument("--human", required=True, help='{"name": ..., <entry>} as JSON')
    run.add_argument("--params", required=True, help="control parameters as JSON")
    run.add_argument("--p-def", required=True, help="the GP-MPC's p_def (eq. 17g)")
    run.add_argument("--scenario", required=True, help='{"name": ..., <entry>} as JSON')
    run.add_argument("--first-seed", type=int, required=True)
    run.add_argument("--count", type=int, required=True)
    run.add_argument("--out-dir", type=Path, required=True)
    again = commands.add_parser("rerun", help="rerun one seed of a batch")
    again.add_argument("--batch", type=Path, required=True, help="the batch's folder")
    again.add_argument("--seed", type=int, required=True)
    again.add_argument("--trace", type=Path, default=None, help="write the run's states here")
    args = parser.parse_args(argv)
    try:
        return {"prepare": prepare, "batch": batch, "rerun": rerun}[args.command](args)
    except ValueError as err:
        print(f"monte_carlo: {err}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    raise SystemExit(main())
