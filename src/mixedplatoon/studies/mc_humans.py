"""The Monte Carlo's humans, built from a job's inputs (:func:`make_human`).

- ``gp_sample``: ARX + the plant GP's mean + its predictive std times a standard normal, drawn
  at every step (:class:`~mixedplatoon.sim.human.GpSampleHuman`); the std from a table of the exact
  GP made once per variant (:class:`~mixedplatoon.sim.human.PredictiveStdGrid`, job ``prepare``);
- ``residual_replay``: ARX + blocks of the real residual sequences of the held-out test logs
  (:class:`~mixedplatoon.sim.human.ResidualReplayHuman`, :mod:`mixedplatoon.studies.mc_residuals`);
- ``other_driver``: as ``gp_sample``, with the ARX and exact GP of data split ``only_<D>``
  (trained on driver D's logs only) as the plant, while the controller has the ARX and sparse GP
  of split ``lodo_<D>`` (trained on the other drivers' logs); D per dataset
  (``drivers.<dataset>``, :func:`mixedplatoon.studies.mc_cells.other_driver`), a dataset without one
  does not run it;
- ``sumo_idm``, ``sumo_krauss``: SUMO's IDM (the pooled fit of ``identify/car_following.json``)
  and SUMO's Krauss model with driver imperfection ``sigma``
  (:class:`~mixedplatoon.sim.sumo_human.SumoHuman`); the ``prepare`` job writes the HV's vType and
  the road (:func:`sumo_record`).
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from mixedplatoon.core.artifacts import open_npz
from mixedplatoon.models.arx import ArxModel
from mixedplatoon.sim.human import GpSampleHuman, PredictiveStdGrid, ResidualReplayHuman
from mixedplatoon.studies.mc_cells import GP_HUMANS, HUMANS, SUMO_HUMANS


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
        with open_npz(human_data, "replayed residuals (.npz)", "prepare_safety_human",
                      ["log_ids"]) as data:
            ids = [str(i) for i in data["log_ids"]]
            residuals = tuple(data[f"residual_{i}"] for i in range(len(ids)))
        return ResidualReplayHuman(plant_arx, residuals, int(human["block_steps"]), v_min_mps)
    if name in SUMO_HUMANS:
        with open_npz(human_data, "SUMO human (.npz)", "prepare_safety_human",
                      ["record"]) as data:
            record = json.loads(str(data["record"]))
        return sumo_human(name, record)
    raise ValueError(f"human {name!r}: expected one of {HUMANS}")


def sumo_human(name: str, record: Mapping[str, Any]):
    """The :class:`~mixedplatoon.sim.sumo_human.SumoHuman` of a :func:`sumo_record`."""
    from mixedplatoon.sim.sumo_human import SumoHuman

    road = record["sumo"]
    return SumoHuman(name, dict(record["vtype"]), float(record["dt_s"]),
                     float(road["road_length_m"]), float(road["speed_limit_mps"]),
                     float(road["leader_length_m"]))


def sumo_record(human: Mapping[str, Any], dt_s: float, car_following: Path | None) -> dict:
    """What a SUMO human's ``prepare`` job writes: the HV's vType attributes (``sumo_idm``: the
    pooled IDM fit read from ``car_following``), the step and the road (config ``sumo``)."""
    from mixedplatoon.sim.sumo_human import idm_vtype, krauss_vtype, read_idm_parameters

    road = human["sumo"]
    if human["name"] == "sumo_idm":
        if car_following is None:
            raise ValueError("human 'sumo_idm' needs identify/car_following.json "
                             "(--car-following)")
        idm = read_idm_parameters(car_following)
        vtype = idm_vtype(idm, dt_s, float(road["emergency_decel_mps2"]))
        extra = {"idm": dataclasses.asdict(idm)}
    else:
        vtype = krauss_vtype(float(human["sigma"]), float(human["max_speed_mps"]))
        extra = {}
    return {"vtype": vtype, "dt_s": float(dt_s), "sumo": dict(road), **extra}

