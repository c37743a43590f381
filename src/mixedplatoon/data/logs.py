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

import csv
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


def description_file(folder: str | Path) -> Path:
    """A dataset folder's description, ``<folder>/dataset.json``."""
    return Path(folder) / DESCRIPTION_NAME


def log_path(folder: str | Path, log_id: str) -> Path:
    """A dataset folder's log ``<folder>/<S>_<driver>.csv``."""
    return Path(folder) / f"{log_id}.csv"


class LogValidationError(ValueError):
    """A driver log or dataset description that does not meet the schema."""


@dataclasses.dataclass(frozen=True)
class SampleLimits:
    """What a plausible log's sample interval looks like.

    Attributes
    ----------
    max_median_s : float
        The median interval between samples at most this (s): a log whose time is in
        milliseconds has a median of about 100 "s".
    max_gap_samples : float
        No interval longer than this many median intervals: a pause in the recording would be
        bridged by straight-line interpolation, inventing the samples in between.
    """

    max_median_s: float = 1.0
    max_gap_samples: float = 5.0

    @classmethod
    def from_mapping(cls, raw: object, source: str) -> SampleLimits:
        """The limits of a ``sample_limits`` entry (absent keys keep their defaults).

        Raises
        ------
        LogValidationError
            naming ``source`` and the key, for an unknown key or a value that is not a
            positive number (``max_gap_samples`` at least 1).
        """
        if not isinstance(raw, dict):
            raise LogValidationError(f"{source}: 'sample_limits' must be an object, got {raw!r}")
        known = {field.name for field in dataclasses.fields(cls)}
        for key, value in raw.items():
            if key not in known:
                raise LogValidationError(
                    f"{source}: 'sample_limits' has unknown key {key!r}; expected {sorted(known)}")
            number = not isinstance(value, bool) and isinstance(value, (int, float)) \
                and bool(np.isfinite(value))
            gap = key == "max_gap_samples"
            if not number or (value < 1.0 if gap else value <= 0.0):
                raise LogValidationError(
                    f"{source}: 'sample_limits.{key}' is {value!r}; expected a number "
                    + ("of at least 1" if gap else "above 0"))
        return cls(**{key: float(value) for key, value in raw.items()})


DEFAULT_LIMITS = SampleLimits()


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
    """Which logs of a dataset folder train the GP and which test the models, and what a
    plausible log of the folder looks like (``sample_limits``)."""

    name: str
    train: tuple[str, ...]
    test: tuple[str, ...]
    sample_limits: SampleLimits = DEFAULT_LIMITS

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


def validate_frame(frame: pd.DataFrame, source: str,
                   limits: SampleLimits = DEFAULT_LIMITS) -> dict[str, np.ndarray]:
    """Check a raw table against the schema and return its columns as float64 arrays.

    Column names are compared without surrounding white space; a name given twice, a missing
    column, a non-numeric or non-finite value, time that does not increase, an implausible
    velocity and an implausible sample interval (``limits``) are refused.

    Raises
    ------
    LogValidationError
        naming ``source``, the column or the (1-based data) row, and what was expected.
    """
    names = [str(c).strip() for c in frame.columns]
    twice = sorted({n for n in names if names.count(n) > 1})
    if twice:
        raise LogValidationError(f"{source}: column(s) {twice} appear more than once; "
                                 "expected each column once")
    frame = frame.set_axis(names, axis=1)
    missing = [c for c in COLUMNS if c not in frame.columns]
    if missing:
        raise LogValidationError(
            f"{source}: missing column(s) {missing}; expected columns {list(COLUMNS)}, "
            f"found {names}"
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
    check_sample_interval(columns["t_s"], source, limits)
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


def check_sample_interval(t_s: np.ndarray, source: str, limits: SampleLimits) -> None:
    """Refuse a time column whose median sample interval or longest gap is implausible."""
    steps = np.diff(t_s)
    median = float(np.median(steps))
    if median > limits.max_median_s:
        raise LogValidationError(
            f"{source}: column 't_s': median sample interval {median:g} s; expected at most "
            f"{limits.max_median_s:g} s (is the time in milliseconds? t_s must be seconds)"
        )
    longest = int(np.argmax(steps))
    if steps[longest] > limits.max_gap_samples * median:
        raise LogValidationError(
            f"{source}: row {longest + 2}, column 't_s': a gap of {steps[longest]:g} s after "
            f"{t_s[longest]:g} s, {steps[longest] / median:.0f} median intervals; expected at "
            f"most {limits.max_gap_samples:g} (a pause in the log would be interpolated over)"
        )


def read_header(path: Path) -> list[str]:
    """The column names of a CSV as written (a UTF-8 byte-order mark removed)."""
    with open(path, newline="", encoding="utf-8-sig") as handle:
        return next(csv.reader(handle), [])


def read_log(path: str | Path, limits: SampleLimits = DEFAULT_LIMITS) -> DriverLog:
    """Read and validate one CSV log; its id is the file stem."""
    path = Path(path)
    if not path.exists():
        raise LogValidationError(f"{path}: driver log not found")
    try:
        header = read_header(path)
        frame = pd.read_csv(path, skipinitialspace=True)
    except (pd.errors.ParserError, pd.errors.EmptyDataError, UnicodeDecodeError,
            StopIteration) as err:
        raise LogValidationError(f"{path}: not a readable CSV ({err})") from err
    if len(header) == len(frame.columns):
        frame = frame.set_axis(header, axis=1)   # pandas renames a repeated name to 'x.1'
    try:
        scenario_of(path.stem)
    except LogValidationError as err:
        raise LogValidationError(f"{path}: file name: {err}") from None
    return DriverLog(path.stem, validate_frame(frame, str(path), limits))


def write_log(log: DriverLog, path: str | Path) -> None:
    """Write a log as CSV with the schema's column order (float64 at full precision)."""
    pd.DataFrame({c: log[c] for c in COLUMNS}).to_csv(path, index=False, float_format="%.17g")


def read_description(folder: str | Path, path: str | Path | None = None) -> DatasetDescription:
    """Read and check ``dataset.json`` of a dataset folder (or the description at ``path``,
    e.g. a data split, naming logs of that folder); every named log must exist."""
    folder = Path(folder)
    path = description_file(folder) if path is None else Path(path)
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
            if not log_path(folder, log_id).exists():
                raise LogValidationError(f"{path}: {key} log {log_id!r} has no file {log_id}.csv")
    limits = SampleLimits.from_mapping(raw.get("sample_limits", {}), str(path))
    return DatasetDescription(str(raw["name"]), tuple(raw["train"]), tuple(raw["test"]), limits)


def write_description(description: DatasetDescription, folder: str | Path) -> Path:
    """Write ``dataset.json`` into a dataset folder."""
    from mixedplatoon.core.provenance import write_json_atomic

    path = description_file(folder)
    write_json_atomic(path, dataclasses.asdict(description) | {
        "train": list(description.train), "test": list(description.test),
    })
    return path


def read_dataset(folder: str | Path, description_path: str | Path | None = None
                 ) -> tuple[DatasetDescription, dict[str, DriverLog]]:
    """The description (the folder's ``dataset.json``, or ``description_path``) and every
    validated log it names, checked against the folder's ``sample_limits``."""
    description = read_description(folder, description_path)
    limits = (description if description_path is None
              else read_description(folder)).sample_limits
    logs = {log_id: read_log(log_path(folder, log_id), limits)
            for log_id in description.logs}
    return description, logs


def resample(log: DriverLog, dt_s: float) -> DriverLog:
    """The log linearly interpolated onto the uniform grid 0, dt_s, ... within its time span."""
    t = log["t_s"]
    n = int(np.floor((t[-1] - t[0]) / dt_s + 1e-9)) + 1
    grid = t[0] + dt_s * np.arange(n)
    columns = {"t_s": grid - t[0]}
    columns.update({c: np.interp(grid, t, log[c]) for c in COLUMNS if c != "t_s"})
    return DriverLog(log.log_id, columns)
