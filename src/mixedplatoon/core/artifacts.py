"""Reading the pipeline's own artifacts, with errors that name the file.

A stage reads what an earlier stage wrote: JSON records, CSV tables, ``.npz`` arrays. A file
that is truncated, empty, of the wrong kind or lacking a key would otherwise stop the stage with
a bare library error (``BadZipFile: File is not a zip file``, ``JSONDecodeError``). Here every
such failure is an :class:`ArtifactError` (a ``ValueError``) naming the file, what it should
have been and which stage writes it, so the user knows what to rerun.
"""

from __future__ import annotations

import contextlib
import json
import zipfile
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import Any

import numpy as np


class ArtifactError(ValueError):
    """An artifact that cannot be read as what it should be."""


def _refusal(path: str | Path, what: str, writer: str, why: str) -> ArtifactError:
    return ArtifactError(f"{path}: not a readable {what} ({why}); rerun {writer}")


def read_json(path: str | Path, what: str, writer: str,
              keys: Iterable[str] = ()) -> dict[str, Any]:
    """The JSON object at ``path``, with every one of ``keys``.

    Parameters
    ----------
    path : path-like
        The file.
    what, writer : str
        What the file is (``"closed-loop run record"``) and what writes it (``"the closed-loop
        stage"``), for the message.
    keys : iterable of str
        Keys the object must have.

    Raises
    ------
    ArtifactError
        naming ``path``: missing, not JSON, not an object, or without one of ``keys``.
    """
    try:
        record = json.loads(Path(path).read_text())
    except (OSError, ValueError) as err:    # JSONDecodeError, UnicodeDecodeError too
        raise _refusal(path, what, writer, f"{type(err).__name__}: {err}") from None
    if not isinstance(record, dict):
        raise _refusal(path, what, writer, f"a JSON {type(record).__name__}, not an object")
    if missing := [key for key in keys if key not in record]:
        raise _refusal(path, what, writer, f"missing keys {missing}")
    return record


def read_csv(path: str | Path, what: str, writer: str, columns: Iterable[str] = (),
             **read_options: Any):
    """The CSV table at ``path`` (``pandas.read_csv`` with ``read_options``), with every one of
    ``columns``.

    Raises
    ------
    ArtifactError
        naming ``path``: missing, empty, not parseable as CSV, or without one of ``columns``.
    """
    import pandas as pd

    try:
        frame = pd.read_csv(path, **read_options)
    except (OSError, ValueError) as err:    # pandas' ParserError, EmptyDataError too
        raise _refusal(path, what, writer, f"{type(err).__name__}: {err}") from None
    if missing := sorted(set(columns) - set(frame.columns)):
        raise _refusal(path, what, writer, f"missing columns {missing}")
    return frame


@contextlib.contextmanager
def open_npz(path: str | Path, what: str, writer: str,
             keys: Iterable[str] = ()) -> Iterator[np.lib.npyio.NpzFile]:
    """The ``.npz`` archive at ``path`` (no pickles), open for the block, with every array
    of ``keys``.

    Raises
    ------
    ArtifactError
        naming ``path``: missing, truncated, not a zip archive, a single array, or without one
        of ``keys``.
    """
    try:
        data = np.load(path, allow_pickle=False)
    except (OSError, EOFError, ValueError, zipfile.BadZipFile) as err:
        raise _refusal(path, what, writer, f"{type(err).__name__}: {err}") from None
    if not isinstance(data, np.lib.npyio.NpzFile):
        raise _refusal(path, what, writer, "one array, not an .npz archive")
    with data:
        if missing := [key for key in keys if key not in data.files]:
            raise _refusal(path, what, writer, f"missing arrays {missing}")
        yield data
