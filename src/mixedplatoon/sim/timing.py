"""The lockstep timing harness: the controllers of a scenario run side by side, repeatedly.

Both controllers advance one step at a time, alternating which goes first
(:func:`~mixedplatoon.sim.simulation.simulate_lockstep`), so their step times are measured under
the same machine conditions; the whole loop runs ``timing_repeats`` times and each step's time
is its median over the runs (:func:`simulate_timed`). :func:`run_controllers` builds the
controllers of a scenario from the config (or reuses them, :class:`ControllerCache`) and returns
each one's trace, summary and metadata: what the closed-loop stage and the sensitivity stage
both run.
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Mapping
from pathlib import Path

import numpy as np
import pandas as pd

from mixedplatoon.control.mpc import MpcController, MpcSettings
from mixedplatoon.core.contract import CONFORMAL_CONTROLLERS, CONTROLLERS
from mixedplatoon.models.arx import ArxModel
from mixedplatoon.models.conformal import ConformalTightening
from mixedplatoon.sim.human import ArxGpHuman, HumanModel
from mixedplatoon.sim.metrics import summarise
from mixedplatoon.sim.platoon import Scenario
from mixedplatoon.sim.simulation import LoopSettings, Trace, closed_loop_steps, simulate_lockstep


def simulate_timed(scenario: Scenario, controllers: Mapping[str, MpcController],
                   human: HumanModel, loop: LoopSettings, seed: int = 0
                   ) -> tuple[dict[str, Trace], dict]:
    """The controllers in lockstep, run ``loop.timing_repeats`` times; per-step median times.

    Every run starts from freshly reset solvers and gives each controller's human a generator
    seeded with ``seed`` (the same draws for every controller and every run), so every run
    takes the same decisions and only its timings differ; a run that does not is an error. A
    human that runs one lane at a time (``max_lanes`` 1: SUMO, one simulation per process) has
    its controllers run one after the other, not in lockstep. Each
    step's time is the median over the runs, which keeps a step that the machine's scheduler
    happened to interrupt once from moving the table's means. Returns the traces (those of the
    first run, with the median step times) and, per controller, the raw timings:
    ``max_step_any_repeat_s`` (the slowest single step of any run) and the mean of each run.
    """
    runs = []
    for repeat in range(loop.timing_repeats):
        for controller in controllers.values():
            controller.reset_solver()
        loops = {name: closed_loop_steps(scenario, c, human, loop, np.random.default_rng(seed))
                 for name, c in controllers.items()}
        if getattr(human, "max_lanes", None) == 1:    # one SUMO a process: one loop at a time
            runs.append({name: simulate_lockstep({name: steps})[name]
                         for name, steps in loops.items()})
        else:
            runs.append(simulate_lockstep(loops))
        for name, trace in runs[-1].items():
            first = runs[0][name]
            if not (np.array_equal(trace.a_av_mps2, first.a_av_mps2, equal_nan=True)
                    and np.array_equal(trace.p_hv_m, first.p_hv_m)):
                raise RuntimeError(
                    f"scenario {scenario.name!r}, controller {name!r}: timing run {repeat + 1} "
                    "took other decisions than run 1; the loop is not deterministic (set "
                    "control.timing_repeats to 1 to time a single run)")
    traces, timing = {}, {}
    for name in controllers:
        step_s = np.stack([run[name].step_s for run in runs])      # (repeats, K + 1)
        traces[name] = dataclasses.replace(runs[0][name], step_s=np.median(step_s, axis=0))
        timing[name] = {"timing_repeats": loop.timing_repeats,
                        "max_step_any_repeat_s": float(np.nanmax(step_s)),
                        "mean_step_per_repeat_s": np.nanmean(step_s, axis=1).tolist()}
    return traces, timing


#: The controllers a run builds unless told otherwise: those that need no conformal record.
GAUSSIAN_CONTROLLERS = tuple(c for c in CONTROLLERS if c not in CONFORMAL_CONTROLLERS)


def build_controller(params: Mapping[str, object], controller: str, n_av: int, arx: ArxModel,
                     sparse_gp=None, conformal: str | Path | None = None) -> MpcController:
    """The named controller (:data:`~mixedplatoon.core.contract.CONTROLLERS`) from the control
    config; the GP-MPCs need the sparse GP, ``gpmpc_conformal`` also the conformal record
    ``conformal`` (``control/conformal.json``), whose ``q_j`` at ``params["p_def"]`` tighten
    its HV constraint (:meth:`MpcSettings.with_conformal`)."""
    if controller not in CONTROLLERS:
        raise ValueError(f"controller {controller!r}: expected one of {CONTROLLERS}")
    use_gp = controller != "nominal"
    if use_gp and sparse_gp is None:
        raise ValueError(f"controller {controller!r} needs the sparse GP (--gp-sparse)")
    settings = MpcSettings.from_params(params)
    if controller in CONFORMAL_CONTROLLERS:
        if conformal is None:
            raise ValueError(f"controller {controller!r} needs the conformal quantiles "
                             "(--conformal control/conformal.json)")
        try:
            predictor = (params.get("conformal") or {}).get("predictor")
            if predictor is None:
                raise ValueError("control.conformal.predictor is not set: the conformal "
                                 "GP-MPC predicts with the predictor its record scored")
            settings = settings.with_conformal(ConformalTightening.from_json(conformal),
                                               str(predictor))
        except (KeyError, ValueError) as err:
            raise ValueError(f"{conformal}: {err}") from err
    return MpcController.for_predictor(settings, arx, n_av, sparse_gp if use_gp else None)


class ControllerCache:
    """Controllers built once and reused by later runs with the same ingredients.

    A controller is a function of its control parameters, the loop's ARX, the platoon size and
    the sparse GP; building one compiles its plan function, which can take longer than the
    run. Every timed run starts from freshly reset solvers (:func:`simulate_timed`), and its
    decisions are those of a fresh controller (the timing runs check it), so a stage that runs
    several plants under the same controllers (the sensitivity cases) builds each only once.
    """

    def __init__(self):
        self._built: dict[tuple, MpcController] = {}

    def get(self, params: Mapping[str, object], controller: str, n_av: int, arx: ArxModel,
            sparse_gp=None, conformal: str | Path | None = None) -> MpcController:
        """The controller :func:`build_controller` builds from these arguments, built on the
        first request only. The key holds every control parameter, so a changed one builds
        anew."""
        key = (controller, n_av, json.dumps(params, sort_keys=True), arx.dt_s, arx.c, arx.b,
               id(sparse_gp), None if conformal is None else str(conformal))
        if key not in self._built:
            self._built[key] = build_controller(params, controller, n_av, arx, sparse_gp,
                                                conformal)
        return self._built[key]


def run_controllers(arx: ArxModel, plant_gp, sparse_gp, params: Mapping[str, object],
                    scenario: Scenario, controllers: tuple[str, ...] = GAUSSIAN_CONTROLLERS,
                    cache: ControllerCache | None = None, human: HumanModel | None = None,
                    conformal: str | Path | None = None
                    ) -> dict[str, tuple[pd.DataFrame, dict]]:
    """Build the controllers (or take them from ``cache``) and run the scenario with all of
    them in lockstep, timed.

    The human is ``human``, by default ARX + ``plant_gp``'s mean (``None``: ARX alone);
    ``conformal`` is the conformal record of ``gpmpc_conformal``. Returns controller name ->
    (trace frame, run metadata with its summary row).
    """
    loop = LoopSettings.from_params(params)
    arx = loop.loop_arx(arx)
    if human is None:
        human = ArxGpHuman(arx, plant_gp, loop.plant_v_hv_min_mps)
    cache = ControllerCache() if cache is None else cache
    built = {name: cache.get(params, name, scenario.n_av, arx, sparse_gp,
                             conformal if name in CONFORMAL_CONTROLLERS else None)
             for name in controllers}
    traces, timing = simulate_timed(scenario, built, human, loop)
    sumo = getattr(human, "max_lanes", None) == 1
    out = {}
    for name, controller in built.items():
        frame, final = traces[name].to_frame(), traces[name].final_state()
        summary = summarise(frame, final, scenario.name, name, scenario.n_av,
                            controller.settings, timing[name])
        out[name] = frame, {
            "scenario": scenario.name, "controller": name, "n_av": scenario.n_av,
            "solver": controller.settings.solver, "build_s": controller.build_s,
            "plan_function": controller.plan_function_kind,
            "loop_dt_s": controller.settings.dt_s, "arx_dt_s": arx.dt_s,
            "arx_steps_per_loop_step": 1, "arx": arx.to_json(),
            "tightening": controller.settings.tightening,
            "conformal_q_m": list(controller.settings.conformal_q_m),
            "hv_velocity_delay_steps": loop.hv_velocity_delay_steps,
            "timed_in_lockstep_with": [] if sumo else [n for n in built if n != name],
            **({"human": human.name} if sumo else {}),
            "status_counts": {s: int(n) for s, n in frame["status"].value_counts().items()},
            "final_state": final,
            "timing": timing[name],
            "summary": summary,
        }
    return out
