"""SUMO as the simulated human (issue 23): the HV is a SUMO vehicle with SUMO's car-following
model, behind the last AV, on a straight single-lane road.

- **The road** (:func:`write_network`): a plain-XML node and edge file turned into a SUMO network
  by ``netconvert`` (from the ``eclipse-sumo`` wheel, a subprocess that is waited for), once per
  job, in a temporary folder.
- **The simulation** (:class:`SumoSession`): ``libsumo`` runs SUMO inside this process (one
  simulation per process, no server, no socket, nothing to leave behind); it is started once per
  job and reset for every run by ``libsumo.load`` with the run's arguments: step length = the
  loop's ``dt_s``, ``--seed`` = the run's seed, ``--step-method.ballistic`` (positions advance by
  the mean of the old and the new velocity, ``x[k+1] = x[k] + dt (v[k] + v[k+1]) / 2``). A start
  or load that fails raises :class:`SumoStartError` with SUMO's own error text.
- **The vehicles**: the last AV (the HV's leader; the AVs ahead of it cannot act on a
  single-lane follower) has speed mode 0 (SUMO's safety checks off); before each SUMO step it
  is put where the loop says, at the loop's HV gap ahead of the SUMO HV
  (``vehicle.moveTo``), at the loop's velocity of the last AV (``vehicle.setPreviousSpeed``). The
  HV then takes one step of its model on that gap and those velocities; its new velocity is the
  plant's output. The loop keeps owning the positions (its own integration, eq. 9), so the HV
  sees the loop's gap to the bit whatever SUMO's scheme; SUMO's own position integration
  matters where SUMO owns the HV's trajectory: :func:`follow_trajectory` (the cross-check,
  :mod:`mixedplatoon.studies.sumo_check`).
- **The humans** (:class:`SumoHuman`): ``sumo_idm`` (``carFollowModel="IDM"`` with the pooled
  IDM fit of ``identify/car_following.json``, :func:`idm_vtype`) and ``sumo_krauss`` (SUMO's
  default Krauss model with the configured driver imperfection ``sigma``, :func:`krauss_vtype`).

The loop's gap is ``p_last_AV - p_HV``; the net gap SUMO sees is that minus ``leader_length_m``
(config; 0: the loop's vehicles are points and its gap is the net gap the IDM was fitted on).
A SUMO plant runs one lane at a time (:attr:`SumoHuman.max_lanes`): SUMO draws each vehicle's
noise from generators seeded by ``--seed``, so only a simulation of its own keeps a run's draws
its seed's alone.
"""

from __future__ import annotations

import atexit
import dataclasses
import os
import shutil
import subprocess
import sys
import tempfile
import weakref
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from mixedplatoon.models.car_following import IdmParameters
from mixedplatoon.sim.human import OneLane

#: The SUMO release the pipeline is pinned to (requirements.txt; docs/sumo.md says why).
SUMO_VERSION = "1.28.0"
EDGE, LANE, ROUTE = "road", "road_0", "straight"
AV_ID, HV_ID = "av", "hv"
AV_LENGTH_M = HV_LENGTH_M = 5.0      # SUMO needs a length; the loop's gap sets the distance
START_M = 100.0                      # the HV's departure position on the road


def read_idm_parameters(path: str | Path) -> IdmParameters:
    """The pooled IDM fit of ``identify/car_following.json``: by
    ``car_following.read_car_following(path, "idm")`` where the module has it, else from
    ``record["pooled"]["idm"]`` (the fields of :class:`IdmParameters`)."""
    from mixedplatoon.core.artifacts import read_json
    from mixedplatoon.models import car_following

    reader = getattr(car_following, "read_car_following", None)
    if reader is not None:
        return reader(path, "idm")
    record = read_json(path, "car-following fits", "the car-following fit", ["pooled"])
    fields = [f.name for f in dataclasses.fields(IdmParameters)]
    entry = record["pooled"].get("idm") if isinstance(record["pooled"], dict) else None
    if not isinstance(entry, dict) or any(f not in entry for f in fields[:-1]):
        raise ValueError(f"{path}: pooled.idm must hold the IDM parameters {fields}; "
                         f"got {entry!r}")
    return IdmParameters(**{f: float(entry[f]) for f in fields if f in entry})


class SumoStartError(RuntimeError):
    """SUMO (``netconvert`` or the simulation) could not start; the message has SUMO's text."""


def sumo_home() -> Path:
    """The ``eclipse-sumo`` wheel's SUMO_HOME (its ``bin/netconvert``)."""
    try:
        import sumo
    except ImportError as err:
        raise SumoStartError(f"SUMO is not installed ({err}): pip install "
                             f"eclipse-sumo=={SUMO_VERSION} libsumo=={SUMO_VERSION} "
                             "(requirements.txt)") from None
    return Path(sumo.SUMO_HOME)


def write_network(folder: Path, length_m: float, speed_mps: float) -> Path:
    """A straight single-lane road of ``length_m`` (m, speed limit ``speed_mps``) as
    ``folder/road.net.xml``, by ``netconvert`` (waited for: no process outlives the call)."""
    if not length_m > START_M or not speed_mps > 0:
        raise ValueError(f"SUMO road: length {length_m} m and speed limit {speed_mps} m/s; "
                         f"expected a length > {START_M} m and a positive limit")
    folder = Path(folder)
    (folder / "road.nod.xml").write_text(
        f'<nodes>\n  <node id="start" x="0" y="0"/>\n  <node id="end" x="{length_m:.3f}" '
        'y="0"/>\n</nodes>\n')
    (folder / "road.edg.xml").write_text(
        f'<edges>\n  <edge id="{EDGE}" from="start" to="end" numLanes="1" '
        f'speed="{speed_mps:.6g}"/>\n</edges>\n')
    net = folder / "road.net.xml"
    command = [str(sumo_home() / "bin" / "netconvert"), "--node-files", str(folder /
               "road.nod.xml"), "--edge-files", str(folder / "road.edg.xml"),
               "--no-turnarounds", "true", "--output-file", str(net)]
    try:
        done = subprocess.run(command, capture_output=True, text=True, timeout=120)
    except (OSError, subprocess.TimeoutExpired) as err:
        raise SumoStartError(f"netconvert did not run: {' '.join(command)}: {err}") from None
    if done.returncode != 0 or not net.exists():
        raise SumoStartError(f"netconvert failed (exit {done.returncode}): {' '.join(command)}"
                             f"\n{done.stderr.strip()}")
    return net


def vtype_xml(type_id: str, attributes: Mapping[str, object]) -> str:
    """A ``<vType>`` element; numbers written with 17 significant digits (the double's bits)."""
    text = " ".join(f'{k}="{v:.17g}"' if isinstance(v, float) else f'{k}="{v}"'
                    for k, v in attributes.items())
    return f'  <vType id="{type_id}" {text}/>\n'


def idm_vtype(p: IdmParameters, dt_s: float, emergency_decel_mps2: float) -> dict:
    """SUMO's IDM with the parameters ``p``: accel = a_max, decel = b, tau = T, minGap = s0,
    maxSpeed = v0, delta; ``stepping`` = the step (one IDM update per step, no sub-steps)."""
    return {"carFollowModel": "IDM", "accel": float(p.a_max_mps2), "decel": float(p.b_comf_mps2),
            "emergencyDecel": float(emergency_decel_mps2), "tau": float(p.time_headway_s),
            "minGap": float(p.s0_m), "maxSpeed": float(p.v0_mps), "delta": float(p.delta),
            "stepping": float(dt_s), "speedFactor": 1.0, "speedDev": 0.0,
            "length": HV_LENGTH_M}


def krauss_vtype(sigma: float, max_speed_mps: float) -> dict:
    """SUMO's default Krauss model (its default accel 2.6, decel 4.5 m/s^2, tau 1 s, minGap
    2.5 m) with driver imperfection ``sigma`` in [0, 1] and ``maxSpeed``."""
    if not 0.0 <= sigma <= 1.0:
        raise ValueError(f"sumo_krauss: sigma = {sigma}; expected 0 .. 1")
    return {"carFollowModel": "Krauss", "sigma": float(sigma), "maxSpeed": float(max_speed_mps),
            "speedFactor": 1.0, "speedDev": 0.0, "length": HV_LENGTH_M}


class SumoSession:
    """The one SUMO simulation of this process (libsumo), started on the first :meth:`load`
    and reset by every later one; closed at exit (or by :meth:`close`)."""

    _started = False

    @classmethod
    def load(cls, args: Sequence[str], error_log: Path) -> None:
        """(Re)start the simulation with ``args``. What SUMO prints meanwhile (on the process's
        standard error, file descriptor 2) is caught in ``error_log``: passed on when the start
        succeeds, the text of the :class:`SumoStartError` raised when it fails."""
        import libsumo

        sys.stderr.flush()
        saved = os.dup(2)
        try:
            with open(error_log, "w+b") as log:
                os.dup2(log.fileno(), 2)
                try:
                    if cls._started:
                        libsumo.load(list(args))
                    else:
                        libsumo.start(["sumo", *args])
                        cls._started = True
                        atexit.register(cls.close)
                    failed = None
                except Exception as err:   # libsumo's exception has no text: stderr has it
                    failed, cls._started = repr(err), False
                finally:
                    os.dup2(saved, 2)
                log.seek(0)
                text = log.read().decode(errors="replace").strip()
        finally:
            os.close(saved)
        if failed is not None:
            raise SumoStartError(f"SUMO {SUMO_VERSION} did not start: sumo {' '.join(args)}"
                                 f"\n{text or failed}")
        if text:
            print(text, file=sys.stderr)

    @classmethod
    def close(cls) -> None:
        if cls._started:
            import libsumo

            libsumo.close()
            cls._started = False


def run_seed(rng: np.random.Generator) -> int:
    """The run's seed: the integer ``rng`` was made from (``default_rng(seed)``), which the loop
    gives every run; SUMO's ``--seed`` is this seed."""
    seq = getattr(rng.bit_generator, "seed_seq", None)
    entropy = getattr(seq, "entropy", None)
    if not isinstance(entropy, int) or getattr(seq, "spawn_key", ()) or not 0 <= entropy < 2**31:
        raise ValueError("SUMO human: the run's generator must be default_rng(seed) with a seed "
                         f"in 0 .. 2**31 - 1 (SUMO's --seed); got {rng.bit_generator!r}")
    return entropy


@dataclasses.dataclass(eq=False)
class SumoHuman:
    """A SUMO car-following human: the HV's ``vtype`` attributes (:func:`idm_vtype`,
    :func:`krauss_vtype`), the step ``dt_s``, the road's length (m) and speed limit (m/s), the
    leader's length taken off the loop's gap (m)."""

    name: str
    vtype: dict
    dt_s: float
    road_length_m: float
    speed_limit_mps: float
    leader_length_m: float = 0.0
    max_lanes = 1

    def __post_init__(self):
        self.folder = Path(tempfile.mkdtemp(prefix="mixedplatoon_sumo_"))
        weakref.finalize(self, shutil.rmtree, self.folder, True)      # the job's road, removed
        self.net = write_network(self.folder, self.road_length_m, self.speed_limit_mps)
        self._routes: dict[tuple[float, float], Path] = {}

    def routes(self, v0_hv_mps: float, v0_last_mps: float) -> Path:
        """The routes file of a run from these initial velocities (written once)."""
        key = (float(v0_hv_mps), float(v0_last_mps))
        if key not in self._routes:
            path = self.folder / f"run{len(self._routes)}.rou.xml"
            av = {"length": AV_LENGTH_M, "minGap": 0.0, "maxSpeed": 100.0, "accel": 100.0,
                  "decel": 100.0, "emergencyDecel": 100.0, "sigma": 0.0, "speedFactor": 1.0,
                  "speedDev": 0.0}
            depart = f'route="{ROUTE}" depart="0" insertionChecks="none"'
            path.write_text(
                "<routes>\n" + vtype_xml("av_type", av) + vtype_xml("hv_type", self.vtype)
                + f'  <route id="{ROUTE}" edges="{EDGE}"/>\n'
                f'  <vehicle id="{AV_ID}" type="av_type" {depart} departPos="{START_M + 1000.0}"'
                f' departSpeed="{max(key[1], 0.0):.17g}"/>\n'
                f'  <vehicle id="{HV_ID}" type="hv_type" {depart} departPos="{START_M}"'
                f' departSpeed="{max(key[0], 0.0):.17g}"/>\n</routes>\n')
            self._routes[key] = path
        return self._routes[key]

    def args(self, v0_hv_mps: float, v0_last_mps: float, seed: int) -> list[str]:
        """SUMO's arguments of one run."""
        return ["--net-file", str(self.net), "--route-files",
                str(self.routes(v0_hv_mps, v0_last_mps)), "--step-length", f"{self.dt_s:.17g}",
                "--step-method.ballistic", "true", "--seed", str(int(seed)), "--begin", "0",
                "--no-step-log", "true", "--no-warnings", "true", "--collision.action", "none"]

    def start(self, v0_hv_mps: float, v0_last_mps: float,
              rng: np.random.Generator) -> OneLane:
        return OneLane(self.start_lanes(v0_hv_mps, v0_last_mps, [rng]))

    def start_lanes(self, v0_hv_mps: float, v0_last_mps: float,
                    rngs: list[np.random.Generator]) -> SumoLanes:
        if len(rngs) != 1:
            raise ValueError(f"{self.name}: {len(rngs)} runs together; a SUMO human runs one "
                             "at a time (max_lanes = 1)")
        return SumoLanes(self, v0_hv_mps, v0_last_mps, run_seed(rngs[0]))


class SumoLanes:
    """The plant of one run (one lane): SUMO reset with the run's seed, the HV inserted at its
    initial velocity, the last AV at the loop's gap ahead of it before each step."""

    def __init__(self, human: SumoHuman, v0_hv_mps: float, v0_last_mps: float, seed: int):
        import libsumo

        self.human, self.sumo = human, libsumo
        SumoSession.load(human.args(v0_hv_mps, v0_last_mps, seed), human.folder / "errors.log")
        libsumo.simulationStep()                  # inserts both, at their initial states
        libsumo.vehicle.setSpeedMode(AV_ID, 0)
        self.v_mps = np.array([libsumo.vehicle.getSpeed(HV_ID)])
        if abs(self.v_mps[0] - max(v0_hv_mps, 0.0)) > 1e-9:
            raise ValueError(f"{human.name}: SUMO inserted the HV at {self.v_mps[0]} m/s, not "
                             f"{v0_hv_mps} m/s")

    def hv_position_m(self) -> float:
        """The HV's position on the road (m, its front bumper)."""
        return self.sumo.vehicle.getLanePosition(HV_ID)

    def step_behind(self, av_front_m: float, v_last_mps: float) -> float:
        """One SUMO step with the last AV's front at ``av_front_m`` on the road and its
        velocity ``v_last_mps``: the HV's new velocity."""
        vehicle = self.sumo.vehicle
        vehicle.moveTo(AV_ID, LANE, av_front_m)
        vehicle.setPreviousSpeed(AV_ID, max(float(v_last_mps), 0.0))
        self.sumo.simulationStep()
        if HV_ID not in vehicle.getIDList():
            raise ValueError(f"{self.human.name}: the HV left the SUMO road of "
                             f"{self.human.road_length_m} m (config road_length_m)")
        v = vehicle.getSpeed(HV_ID)
        self.v_mps[0] = v
        return v

    def advance(self, v_last_mps: np.ndarray, gap_m: np.ndarray, out: np.ndarray) -> None:
        """One loop step: the last AV at the loop's net gap (floored at 0: the HV brakes
        hardest) ahead of the HV, then one SUMO step."""
        net = max(float(gap_m[0]) - self.human.leader_length_m, 0.0)
        front = self.hv_position_m() + net + AV_LENGTH_M
        if front > self.human.road_length_m:
            raise ValueError(f"{self.human.name}: the last AV passed the end of the SUMO road "
                             f"({self.human.road_length_m} m, config road_length_m)")
        out[0] = self.step_behind(front, float(v_last_mps[0]))


def follow_trajectory(human: SumoHuman, p_av_m: np.ndarray, v_av_mps: np.ndarray,
                      p0_hv_m: float, v0_hv_mps: float, seed: int = 0) -> tuple[np.ndarray,
                                                                                 np.ndarray]:
    """The SUMO HV behind a given trajectory of the last AV (positions and velocities at the
    samples 0..K), SUMO owning the HV's motion (``--step-method.ballistic``): the HV's positions
    (in the trajectory's frame) and velocities at 0..K."""
    p_av, v_av = np.asarray(p_av_m, float), np.asarray(v_av_mps, float)
    lanes = SumoLanes(human, v0_hv_mps, float(v_av[0]), seed)
    offset = START_M - float(p0_hv_m) - human.leader_length_m   # AV front - its loop position
    p_hv, v_hv = np.empty(len(p_av)), np.empty(len(p_av))
    p_hv[0], v_hv[0] = p0_hv_m, lanes.v_mps[0]
    for k in range(len(p_av) - 1):
        v_hv[k + 1] = lanes.step_behind(p_av[k] + offset + AV_LENGTH_M, v_av[k])
        p_hv[k + 1] = lanes.hv_position_m() - START_M + float(p0_hv_m)
    return p_hv, v_hv
