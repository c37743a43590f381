"""A pinned speed profile for a scenario's lead reference (config
``scenarios.<name>.reference_profile``), such as the WLTC class 3b drive cycle of
``workflow/data/wltc_class3.csv``.

A profile is a CSV file (``#`` lines are comments: its provenance) with the columns ``t_s``
(s, from 0, increasing) and the speed in the stated units (``v_kmh`` for ``km/h``, ``v_mps``
for ``m/s``); other columns (such as the WLTC's ``phase``) are kept for the tests and ignored
here. The file's sha256 must equal the pinned one, so the scenario cannot silently change.
"""

from __future__ import annotations

import dataclasses
import hashlib
import io
from collections.abc import Mapping
from pathlib import Path

import numpy as np
import pandas as pd

#: The profile's units (config ``reference_profile.units``) -> (speed column, factor to m/s).
PROFILE_UNITS = {"km/h": ("v_kmh", 1.0 / 3.6), "m/s": ("v_mps", 1.0)}
#: The profile's time column (s).
PROFILE_TIME_COLUMN = "t_s"
#: The keys of a ``reference_profile`` entry.
PROFILE_KEYS = ("file", "sha256", "units")


@dataclasses.dataclass(frozen=True)
class SpeedProfile:
    """A speed profile read from its pinned file: times (s) and speeds (m/s)."""

    path: Path
    times_s: np.ndarray
    speeds_mps: np.ndarray


def file_sha256(path: str | Path) -> str:
    """The sha256 (hex) of a file's bytes."""
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def read_profile(entry: Mapping[str, object], where: str) -> SpeedProfile:
    """Read a ``reference_profile`` entry (``file``, ``sha256``, ``units``); a relative
    ``file`` is relative to the working directory (the project root, as every config path).

    Raises ValueError naming ``where`` (the scenario), the file and, for a bad value, its data
    row (0-based, comment lines not counted): a missing key or unknown units, an unreadable
    file, a sha256 other than the pinned one, a missing column, a non-numeric or non-finite
    value, times that do not start at 0 or do not increase, a negative speed.
    """
    key = f"{where}: reference_profile"
    missing = [k for k in PROFILE_KEYS if k not in entry]
    if missing:
        raise ValueError(f"{key}: missing {missing}; expected {list(PROFILE_KEYS)}")
    units = str(entry["units"])
    if units not in PROFILE_UNITS:
        raise ValueError(f"{key}.units: {units!r}, expected one of {list(PROFILE_UNITS)}")
    column, to_mps = PROFILE_UNITS[units]
    path = Path(str(entry["file"]))
    try:
        data = path.read_bytes()
    except OSError as err:
        raise ValueError(f"{key}.file {path}: cannot be read ({err.strerror})") from None
    digest = hashlib.sha256(data).hexdigest()
    pinned = str(entry["sha256"]).lower()
    if digest != pinned:
        raise ValueError(f"{key}.file {path}: sha256 {digest}, expected the pinned {pinned} "
                         f"({key}.sha256): the file is not the pinned profile")
    try:
        frame = pd.read_csv(io.BytesIO(data), comment="#")
    except ValueError as err:
        raise ValueError(f"{key}.file {path}: not a CSV table ({err})") from None
    absent = [c for c in (PROFILE_TIME_COLUMN, column) if c not in frame.columns]
    if absent:
        raise ValueError(f"{key}.file {path}: no column {absent} (units {units!r} need "
                         f"{PROFILE_TIME_COLUMN!r} and {column!r}); has {list(frame.columns)}")
    values = {c: pd.to_numeric(frame[c], errors="coerce").to_numpy(np.float64)
              for c in (PROFILE_TIME_COLUMN, column)}
    for c, v in values.items():
        bad = np.flatnonzero(~np.isfinite(v))
        if bad.size:
            raise ValueError(f"{key}.file {path}: data row {bad[0]}: {c} = "
                             f"{frame[c].iloc[bad[0]]!r}, expected a finite number")
    t, v = values[PROFILE_TIME_COLUMN], values[column]
    if t.size < 2 or t[0] != 0.0:
        raise ValueError(f"{key}.file {path}: {PROFILE_TIME_COLUMN} must start at 0 and have "
                         f"at least 2 rows (has {t.size}, first {t[:1].tolist()})")
    step = np.flatnonzero(np.diff(t) <= 0)
    if step.size:
        raise ValueError(f"{key}.file {path}: data row {step[0] + 1}: {PROFILE_TIME_COLUMN} = "
                         f"{t[step[0] + 1]:g} after {t[step[0]]:g}, expected increasing times")
    negative = np.flatnonzero(v < 0)
    if negative.size:
        raise ValueError(f"{key}.file {path}: data row {negative[0]}: {column} = "
                         f"{v[negative[0]]:g}, expected a speed >= 0")
    return SpeedProfile(path, t, v * to_mps)
