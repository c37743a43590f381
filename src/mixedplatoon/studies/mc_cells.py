"""The Monte Carlo's configuration rules: its cells, run presets and humans' entries.

A *cell* (:class:`Cell`, :func:`configured_cells`) is one variant's scenario, controller,
human and p_def, run for the seeds ``base_seed + 0 .. runs - 1`` in batches; the run counts
come from the selected preset (:func:`run_preset`). The humans (config
``monte_carlo.humans``, one entry each; :data:`HUMANS`) are built by
:func:`mixedplatoon.studies.mc_humans.make_human`. :func:`check_config` checks, at parse time, what
the schema cannot.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from mixedplatoon.control.mpc_problem import P_DEF_EXPECTED, valid_p_def
from mixedplatoon.core.contract import CONTROLLERS
from mixedplatoon.studies.mc_residuals import residual_lengths

#: The Monte Carlo's humans (config ``monte_carlo.humans``).
HUMANS = ("gp_sample", "residual_replay", "other_driver", "sumo_idm", "sumo_krauss")
#: Humans simulated by SUMO (:mod:`mixedplatoon.sim.sumo_human`; their entries get config ``sumo``).
SUMO_HUMANS = ("sumo_idm", "sumo_krauss")
#: Humans that draw from a GP's predictive distribution (they need a std table).
GP_HUMANS = ("gp_sample", "other_driver")
#: What a cell is for: the headline cells, the rest of the p_def sweep, the other humans on the
#: headline scenario, the other scenarios (config ``monte_carlo.run_presets.<preset>``).
ROLES = ("headline", "p_def_sweep", "humans", "scenarios")
#: The controllers that run the p_def sweep (the nominal MPC has no p_def).
SWEPT = tuple(c for c in CONTROLLERS if c != "nominal")
#: The data splits of the ``other_driver`` human: the plant's and the controller's.
PLANT_SPLIT, CONTROLLER_SPLIT = "only_{driver}", "lodo_{driver}"
#: A cell's name, its file stem (``gpmpc_gp_sample_p0.95``).
CELL_NAME = "{controller}_{human}_p{p_def}"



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
        """``<controller>_<human>_p<p_def>`` (:data:`CELL_NAME`): the cell's file stem."""
        return CELL_NAME.format(controller=self.controller, human=self.human, p_def=self.p_def)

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
    preset.pop("scenario_runs", None)
    preset.pop("controllers", None)         # per-controller counts: controller_counts
    missing = [role for role in ROLES if role not in preset]
    if missing:
        raise ValueError(f"config monte_carlo.run_presets.{name}: missing run counts {missing}")
    preset.setdefault("batch_size", mc["batch_size"])
    for key, value in preset.items():
        if int(value) < 1:
            raise ValueError(f"config monte_carlo.run_presets.{name}.{key} = {value}: expected "
                             "an integer >= 1")
    return {key: int(value) for key, value in preset.items()}


def scenario_runs(mc: Mapping[str, Any]) -> dict[str, int]:
    """The selected preset's per-scenario run counts (``run_presets.<preset>.scenario_runs``):
    every cell of a scenario named there runs that many seeds, whatever its role (a long
    scenario, such as the 1800-s ``wltc_class3``, runs fewer). Each must be an integer >= 1."""
    name = mc["runs"]
    overrides = dict((mc["run_presets"].get(name) or {}).get("scenario_runs") or {})
    for scenario, value in overrides.items():
        if int(value) < 1:
            raise ValueError(f"config monte_carlo.run_presets.{name}.scenario_runs.{scenario} = "
                             f"{value}: expected an integer >= 1")
    return {scenario: int(value) for scenario, value in overrides.items()}


def controller_counts(mc: Mapping[str, Any]) -> dict[str, dict[str, int]]:
    """The selected preset's per-controller run counts (``run_presets.<preset>.controllers``:
    controller -> role or human -> runs), which replace the role's count in that controller's
    cells (a human's count, on the headline scenario, beats its role's)."""
    name = mc["runs"]
    run_preset(mc)
    counts = {}
    for controller, roles in (mc["run_presets"][name].get("controllers") or {}).items():
        key = f"config monte_carlo.run_presets.{name}.controllers.{controller}"
        if controller not in CONTROLLERS:
            raise ValueError(f"{key}: {controller!r} is not a controller; expected one of "
                             f"{list(CONTROLLERS)}")
        for role, runs in roles.items():
            if role not in (*ROLES, *HUMANS) or int(runs) < 1:
                raise ValueError(f"{key}.{role} = {runs}: expected a role of {list(ROLES)} "
                                 f"or a human of {list(HUMANS)}, and an integer >= 1")
        counts[controller] = {role: int(runs) for role, runs in roles.items()}
    return counts


def configured_cells(config: Mapping[str, Any]) -> list[Cell]:
    """Every cell of the Monte Carlo, the same for every variant.

    Per scenario of ``monte_carlo.scenarios``, human of ``monte_carlo.humans`` and controller:
    one cell at the headline p_def (the nominal MPC has no p_def: its cells carry the p_def
    they are compared with). On the headline scenario with the headline human, the GP-MPC also
    runs every other p_def of ``monte_carlo.p_def_sweep`` (both GP-MPCs: :data:`SWEPT`). Run
    counts by role (:func:`run_preset`), a controller's own where the preset gives one
    (:func:`controller_counts`), the scenario's own above both (:func:`scenario_runs`).
    """
    mc = config["monte_carlo"]
    counts, own, overrides = run_preset(mc), controller_counts(mc), scenario_runs(mc)

    def runs(scenario: str, controller: str, role: str, human: str) -> int:
        mine = own.get(controller, {})
        by_human = mine.get(human) if role in ("headline", "humans") else None
        return overrides.get(scenario, by_human or mine.get(role, counts[role]))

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
                cells.append(Cell(scenario, controller, human, head_p,
                                  runs(scenario, controller, role, human), role))
    for controller in SWEPT:
        for p_def in mc["p_def_sweep"]:
            if p_def_text(p_def) != head_p:
                cells.append(Cell(head["scenario"], controller, head["human"],
                                  p_def_text(p_def),
                                  runs(head["scenario"], controller, "p_def_sweep",
                                       head["human"]),
                                  "p_def_sweep"))
    return cells


def human_entry(config: Mapping[str, Any], variant: str, name: str) -> dict[str, Any]:
    """A human's config entry as a variant's jobs use it, with its name: a GP human's
    ``include_noise: controller`` becomes the variant's ``control.gp_include_noise`` (the
    human then draws from the predictive distribution the controller assumes)."""
    entry = {"name": name, **config["monte_carlo"]["humans"][name]}
    if name in SUMO_HUMANS:
        entry["sumo"] = {k: v for k, v in config["sumo"].items() if k != "check"}
    if entry.get("include_noise") == "controller":
        from mixedplatoon.core.config import stage_params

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
    controller_counts(mc)
    scenarios = config.get("scenarios") or {}
    for i, name in enumerate(mc["scenarios"]):
        if name not in scenarios:
            raise ValueError(f"config monte_carlo.scenarios[{i}]: {name!r} is not a scenario; "
                             f"expected one of {sorted(scenarios)}")
    for name in scenario_runs(mc):
        if name not in mc["scenarios"]:
            raise ValueError(f"config monte_carlo.run_presets.{mc['runs']}.scenario_runs: "
                             f"{name!r} is not in monte_carlo.scenarios {list(mc['scenarios'])}")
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
        if not valid_p_def(value):
            raise ValueError(f"config monte_carlo.{key} = {value}: expected {P_DEF_EXPECTED}")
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
        from mixedplatoon.core.config import stage_params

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

