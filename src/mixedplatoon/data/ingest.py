"""Stage ``ingest``: place the authors' ``G1.mat`` (verified) and convert it to CSV logs.

Command lines (Snakemake rules ``fetch_raw_data`` and ``convert_raw_data``)::

    python -m mixedplatoon.data.ingest fetch --out data/raw/G1.mat --sha256 <hex> \
        (--source /path/to/G1.mat | --url <pinned url>)
    python -m mixedplatoon.data.ingest convert --mat data/raw/G1.mat --out-dir data/raw/g1 \
        --name g1 --train 1_YN 1_ZH ... --test 1_RZ 2_YN 3_YN
"""

from __future__ import annotations

import dataclasses
import json
import re
import shutil
import sys
import urllib.error
import urllib.request
from pathlib import Path

import numpy as np
import scipy.io

from mixedplatoon.core.cli import stage_parser
from mixedplatoon.core.provenance import atomic_outputs, sha256_of, write_manifest
from mixedplatoon.data.logs import (
    COLUMNS,
    DEFAULT_LIMITS,
    DatasetDescription,
    DriverLog,
    LogValidationError,
    SampleLimits,
    log_path,
    validate_frame,
    write_description,
    write_log,
)

ARRAY_NAME = re.compile(r"^logdata(?P<scenario>\d+)_(?P<driver>[A-Za-z0-9]+)$")
DOWNLOAD_TIMEOUT_S = 60


class IngestError(RuntimeError):
    """The raw data could not be placed or read; the message says what to do."""


def how_to_supply(expected_sha256: str) -> str:
    return (
        f"expected G1.mat with sha256 {expected_sha256} (see ../shared/data/README.md). "
        "Supply it with: snakemake --config raw_mat=/path/to/G1.mat"
    )


def fetch(out: Path, expected_sha256: str, source: Path | None, url: str | None) -> Path:
    """Copy ``source`` (or download ``url``) to ``out`` and verify its sha256; atomic."""
    with atomic_outputs(out) as (tmp,):
        if source is not None:
            if not source.is_file():
                raise IngestError(f"raw_mat {source}: file not found; "
                                  + how_to_supply(expected_sha256))
            shutil.copyfile(source, tmp)
            origin = str(source)
        elif url:
            print(f"ingest: downloading {url}")
            try:
                with urllib.request.urlopen(url, timeout=DOWNLOAD_TIMEOUT_S) as response:
                    tmp.write_bytes(response.read())
            except (urllib.error.URLError, OSError) as err:
                raise IngestError(
                    f"could not download {url} ({err}); offline? " + how_to_supply(expected_sha256)
                ) from err
            origin = url
        else:
            raise IngestError("neither raw_mat nor raw_url is set; "
                              + how_to_supply(expected_sha256))
        actual = sha256_of(tmp)
        if actual != expected_sha256:
            raise IngestError(
                f"{origin}: sha256 {actual} does not match; " + how_to_supply(expected_sha256)
            )
    print(f"ingest: {out} placed from {origin}, sha256 verified")
    return out


def logs_from_mat(mat_path: Path, limits: SampleLimits = DEFAULT_LIMITS) -> list[DriverLog]:
    """Every ``logdata<S>_<driver>`` array of the MATLAB file as a log validated against
    ``limits``.

    Other arrays (the file's stray ``ans``) are ignored.
    """
    try:
        contents = scipy.io.loadmat(mat_path)
    except (ValueError, OSError, NotImplementedError) as err:
        raise IngestError(f"{mat_path}: not a readable MATLAB v5 file ({err})") from err
    logs = []
    for name in sorted(contents):
        match = ARRAY_NAME.match(name)
        if not match:
            continue
        array = np.asarray(contents[name], dtype=np.float64)
        if array.ndim != 2 or array.shape[1] != len(COLUMNS):
            raise IngestError(
                f"{mat_path}: array {name} has shape {array.shape}; expected (n, {len(COLUMNS)})"
            )
        import pandas as pd

        frame = pd.DataFrame(array, columns=list(COLUMNS))
        log_id = f"{match['scenario']}_{match['driver']}"
        logs.append(DriverLog(log_id, validate_frame(frame, f"{mat_path}:{name}", limits)))
    if not logs:
        raise IngestError(f"{mat_path}: no arrays named logdata<S>_<driver> found")
    return logs


def convert(
    mat_path: Path, out_dir: Path, name: str, train: list[str], test: list[str],
    limits: SampleLimits = DEFAULT_LIMITS,
) -> list[Path]:
    """Write one CSV per log plus ``dataset.json`` (which records ``limits``, the check every
    reader of the folder's logs applies); every train/test id must be in the file."""
    logs = logs_from_mat(mat_path, limits)
    available = {log.log_id for log in logs}
    unknown = sorted(set(train + test) - available)
    if unknown:
        raise IngestError(
            f"{mat_path}: dataset logs {unknown} not in the file; it holds {sorted(available)}"
        )
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = [log_path(out_dir, log.log_id) for log in logs]
    with atomic_outputs(*paths) as temps:
        for log, tmp in zip(logs, temps):
            write_log(log, tmp)
    paths.append(write_description(
        DatasetDescription(name, tuple(train), tuple(test), limits), out_dir))
    write_manifest(out_dir, "ingest", [mat_path], paths,
                   {"name": name, "train": train, "test": test,
                    "sample_limits": dataclasses.asdict(limits)})
    print(f"ingest: wrote {len(logs)} logs ({', '.join(sorted(available))}) to {out_dir}")
    return paths


def main(argv: list[str] | None = None) -> int:
    parser = stage_parser(__spec__.name, __doc__)
    sub = parser.add_subparsers(dest="command", required=True)
    p_fetch = sub.add_parser("fetch", help="copy or download G1.mat and verify its sha256")
    p_fetch.add_argument("--out", type=Path, required=True)
    p_fetch.add_argument("--sha256", required=True)
    p_fetch.add_argument("--source", type=Path, default=None)
    p_fetch.add_argument("--url", default=None)
    p_conv = sub.add_parser("convert", help="G1.mat -> validated CSV logs + dataset.json")
    p_conv.add_argument("--mat", type=Path, required=True)
    p_conv.add_argument("--out-dir", type=Path, required=True)
    p_conv.add_argument("--name", required=True)
    p_conv.add_argument("--train", nargs="+", required=True)
    p_conv.add_argument("--test", nargs="+", required=True)
    p_conv.add_argument("--sample-limits", type=json.loads, default={},
                        help="the config's dataset.sample_limits as JSON")
    args = parser.parse_args(argv)
    try:
        if args.command == "fetch":
            fetch(args.out, args.sha256, args.source, args.url)
        else:
            limits = SampleLimits.from_mapping(args.sample_limits, "--sample-limits")
            convert(args.mat, args.out_dir, args.name, args.train, args.test, limits)
    except (IngestError, LogValidationError) as err:
        print(f"ingest: {err}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
