"""The artifact checks' readers: a file or a column that is not what the contract says is a
problem (a sentence naming the file, row or column), never an exception, so the verdict is
always complete. Used by :mod:`mixedplatoon.report.checks` and the checks of later stages.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd


def require_columns(path: Path, frame: pd.DataFrame, columns, problems: list[str]) -> bool:
    """Whether ``frame`` (read from ``path``) has every one of ``columns``; a problem if not."""
    missing = [c for c in columns if c not in frame.columns]
    if missing:
        problems.append(f"{path}: missing column(s) {missing}; has {list(frame.columns)}")
        return False
    return True


def require_finite(path: Path, frame: pd.DataFrame, columns, problems: list[str],
                    minimum: float | None = None) -> None:
    """A problem for the first non-finite value (or one below ``minimum``) of each column."""
    for column in columns:
        values = pd.to_numeric(frame[column], errors="coerce").to_numpy(dtype=float)
        bad = ~np.isfinite(values)
        if bad.any():
            row = int(np.flatnonzero(bad)[0]) + 1
            problems.append(f"{path}: row {row}, column {column!r}: {frame[column].iloc[row - 1]!r}"
                            " is not a finite number")
        elif minimum is not None and (values < minimum).any():
            row = int(np.flatnonzero(values < minimum)[0]) + 1
            problems.append(f"{path}: row {row}, column {column!r}: {values[row - 1]} "
                            f"below {minimum}")


def read_table(path: Path, problems: list[str]) -> pd.DataFrame | None:
    """The CSV at ``path``, or None and a problem when it is missing or unreadable."""
    if not path.is_file():
        problems.append(f"{path}: missing")
        return None
    try:
        return pd.read_csv(path)
    except (pd.errors.ParserError, pd.errors.EmptyDataError) as err:
        problems.append(f"{path}: not a readable CSV ({err})")
        return None


def read_record(path: Path, problems: list[str]) -> dict | None:
    """The JSON at ``path``, or None and a problem when it is missing or not JSON."""
    if not path.is_file():
        problems.append(f"{path}: missing")
        return None
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as err:
        problems.append(f"{path}: not valid JSON ({err})")
        return None


def require_rows(path: Path, expected: set, found: list, key: str, problems: list[str]) -> None:
    """A problem for the rows of ``expected`` not ``found``, for those found but not expected
    (the first six of each, and how many), and for a row found twice; ``key`` names a row's
    fields (``"(split, model, dataset)"``)."""
    for what, rows in (("missing", sorted(expected - set(found))),
                       ("unexpected", sorted(set(found) - expected))):
        if rows:
            problems.append(f"{path}: {what} {key} rows {rows[:6]}"
                            f"{' ...' if len(rows) > 6 else ''} ({len(rows)} in all)")
    if len(found) != len(set(found)):
        problems.append(f"{path}: a {key} row appears more than once")
