"""Driver logs: the CSV schema, its validation, the dataset description, resampling.

A dataset is a folder ``data/raw/<name>/`` holding one CSV per drive, named ``<S>_<driver>.csv``
for driving scenario ``S``, plus ``dataset.json`` naming the training and test logs. Every CSV
is validated when it is read, by every stage, so a bad file is refused wherever it is used.

Columns (SI units): ``t_s`` time since start (s); ``v_av1, a_av1, p_av1`` lead AV velocity (m/s),
acceleration (m/s^2), position (m); ``v_av2, a_av2, p_av2`` the same for the last AV, the one the
human follows; ``v_hv, a_hv, p_hv`` the human-driven vehicle; ``aux`` the source's unlabelled
11th column (most likely a pedal input, in [0, 1]).
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pandas as pd

COLUMNS = (
    "t_s", "v_av1", "a_av1", "p_av1", "v_av2", "a_av2", "p_av2", "v_hv", "a_hv", "p_hv", "aux",
)
VELOCITY_COLUMNS = ("v_av1", "v_av2", "v_hv")
#: Plausible longitudinal velocities of a road vehicle (m/s); outside this a unit is wrong.
VELOCITY_RANGE_MPS = (-1.0, 70.0)
DESCRIPTION_NAME = "dataset.json"


class LogValidationError(ValueError):
    """A driver log or dataset description that does not meet the schema."""


@dataclasses.dataclass(frozen=True)
class DriverLog:
    """One validated drive: a column name -> float64 array mapping plus the log id."""

    log_id: str
    columns: dict[str, np.ndarray]

    def __getitem__(self, name: str) -> np.ndarray:
        return self.columns[name]

    @property
    def scenario(self) -> str:
        return scenario_of(self.log_id)

    def __len__(self) -> int:
        return len(self.columns["t_s"])


@dataclasses.dataclass(frozen=True)
class DatasetDescription:
    """Which logs of a dataset folder train the GP and which test the models."""

    name: str
    train: tuple[str, ...]
    test: tuple[str, ...]

    @property
    def logs(self) -> tuple[str, ...]:
        return tuple(sorted(set(self.train) | set(self.test)))


def scenario_of(log_id: str) -> str:
    """The driving scenario of a log id ``<S>_<driver>`` (``"1_RZ"`` -> ``"1"``)."""
    scenario, sep, driver = log_id.partition("_")
    if not sep or not scenario or not driver:
        raise LogValidationError(
            f"log id {log_id!r}: expected '<scenario>_<driver>', e.g. '1_RZ'"
        )
    return scenario


def validate_frame(frame: pd.DataFrame, source: str) -> dict[str, np.ndarray]:
    """Check a raw table against the schema and return its columns as float64 arrays.

    Raises
    ------
    LogValidationError
        naming ``source``, the column or the (1-based data) row, and what was expected.
    """
    missing = [c for c in COLUMNS if c not in frame.columns]
    if missing:
        raise LogValidationError(
            f"{source}: missing column(s) {missing}; expected columns {list(COLUMNS)}"
        )
    columns = {}
    for name in COLUMNS:
        values = pd.to_numeric(frame[name], errors="coerce").to_numpy(dtype=np.float64)
        bad_text = np.isnan(values) & frame[name].notna().to_numpy()
        if bad_text.any():
            row = int(np.flatnonzero(bad_text)[0]) + 1
            raise LogValidationError(
                f"{source}: row {row}, column {name!r}: value {frame[name].iloc[row - 1]!r} "
                "is not a number"
            )
        nonfinite = ~np.isfinite(values)
        if nonfinite.any():
            row = int(np.flatnonzero(nonfinite)[0]) + 1
            raise LogValidationError(
                f"{source}: row {row}, column {name!r}: {values[row - 1]} "
                "(NaN, empty or infinite); expected a finite number"
            )
        columns[name] = values
    if len(columns["t_s"]) < 2:
        raise LogValidationError(f"{source}: {len(columns['t_s'])} row(s); expected at least 2")
    steps = np.diff(columns["t_s"])
    if (steps <= 0).any():
        row = int(np.flatnonzero(steps <= 0)[0]) + 2
        raise LogValidationError(
            f"{source}: row {row}, column 't_s': time {columns['t_s'][row - 1]} s does not "
            f"increase (previous row {columns['t_s'][row - 2]} s); "
            "expected strictly increasing time"
        )
    low, high = VELOCITY_RANGE_MPS
    for name in VELOCITY_COLUMNS:
        outside = (columns[name] < low) | (columns[name] > high)
        if outside.any():
            row = int(np.flatnonzero(outside)[0]) + 1
            raise LogValidationError(
                f"{source}: row {row}, column {name!r}: velocity {columns[name][row - 1]} m/s "
                f"outside the plausible range [{low}, {high}] m/s"
            )
    return columns


def read_log(path: str | Path) -> DriverLog:
    """Read and validate one CSV log; its id is the file stem."""
    path = Path(path)
    if not path.exists():
        raise LogValidationError(f"{path}: driver log not found")
    try:
        frame = pd.read_csv(path)
    except (pd.errors.ParserError, pd.errors.EmptyDataError, UnicodeDecodeError) as err:
        raise LogValidationError(f"{path}: not a readable CSV ({err})") from err
    try:
        scenario_of(path.stem)
    except LogValidationError as err:
        raise LogValidationError(f"{path}: file name: {err}") from None
    return DriverLog(path.stem, validate_frame(frame, str(path)))


def write_log(log: DriverLog, path: str | Path) -> None:
    """Write a log as CSV with the schema's column order (float64 at full precision)."""
    pd.DataFrame({c: log[c] for c in COLUMNS}).to_csv(path, index=False, float_format="%.17g")


def read_description(folder: str | Path, path: str | Path | None = None) -> DatasetDescription:
    """Read and check ``dataset.json`` of a dataset folder (or the description at ``path``,
    e.g. a data split, naming logs of that folder); every named log must exist."""
    folder = Path(folder)
    path = folder / DESCRIPTION_NAME if path is None else Path(path)
    if not path.exists():
        raise LogValidationError(
            f"{path}: dataset description not found; expected a JSON file with keys "
            "'name', 'train' (list of log ids) and 'test' (list of log ids)"
        )
    try:
        raw = json.loads(path.read_text())
    except json.JSONDecodeError as err:
        raise LogValidationError(f"{path}: not valid JSON ({err})") from err
    if not isinstance(raw, dict):
        raise LogValidationError(f"{path}: expected a JSON object, got {type(raw).__name__}")
    for key in ("name", "train", "test"):
        if key not in raw:
            raise LogValidationError(f"{path}: missing key {key!r}")
    for key in ("train", "test"):
        if not isinstance(raw[key], list) or not raw[key]:
            raise LogValidationError(f"{path}: key {key!r} must be a non-empty list of log ids")
        for log_id in raw[key]:
            if not isinstance(log_id, str):
                raise LogValidationError(f"{path}: key {key!r}: log id {log_id!r} is not a string")
            try:
                scenario_of(log_id)
            except LogValidationError as err:
                raise LogValidationError(f"{path}: key {key!r}: {err}") from None
            if not (folder / f"{log_id}.csv").exists():
                raise LogValidationError(f"{path}: {key} log {log_id!r} has no file {log_id}.csv")
    return DatasetDescription(str(raw["name"]), tuple(raw["train"]), tuple(raw["test"]))


def write_description(description: DatasetDescription, folder: str | Path) -> Path:
    """Write ``dataset.json`` into a dataset folder."""
    from mixedplatoon.provenance import write_json_atomic

    path = Path(folder) / DESCRIPTION_NAME
    write_json_atomic(path, dataclasses.asdict(description) | {
        "train": list(description.train), "test": list(description.test),
    })
    return path


def read_dataset(folder: str | Path, description_path: str | Path | None = None
                 ) -> tuple[DatasetDescription, dict[str, DriverLog]]:
    """The description (the folder's ``dataset.json``, or ``description_path``) and every
    validated log it names."""
    description = read_description(folder, description_path)
    logs = {log_id: read_log(Path(folder) / f"{log_id}.csv") for log_id in description.logs}
    return description, logs


def resample(log: DriverLog, dt_s: float) -> DriverLog:
    """The log linearly interpolated onto the uniform grid 0, dt_s, ... within its time span."""
    t = log["t_s"]
    n = int(np.floor((t[-1] - t[0]) / dt_s + 1e-9)) + 1
    grid = t[0] + dt_s * np.arange(n)
    columns = {"t_s": grid - t[0]}
    columns.update({c: np.interp(grid, t, log[c]) for c in COLUMNS if c != "t_s"})
    return DriverLog(log.log_id, columns)
