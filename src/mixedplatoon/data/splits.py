"""Data splits: which logs of a dataset train the models and which test them.

A split names logs of one dataset: ``train`` (the transfer function is fitted on their
driver-mean profiles, the GP on their residuals) and ``test`` (the RMSE is taken on them).
``paper`` is always one of them: the dataset's own train/test (``dataset.json``, the config's
``dataset`` block). Others come from the config's ``splits`` block, keyed by dataset name, so a
dataset's splits never apply to another; ``run_splits`` may pick some of them (default: all).

The workflow (``workflow/rules/generalisation.smk``) calls :func:`configured_splits` at parse
time, so a bad split is refused before any job runs, and each split's job writes its
description with ``python -m mixedplatoon.data.splits write``. A log id is ``<S>_<driver>``
(:func:`mixedplatoon.data.logs.scenario_of`); what a split holds out is derived from the ids.

Command line (Snakemake rule ``write_split_description``)::

    python -m mixedplatoon.data.splits write --dataset data/raw/g1 --split '<json>' \\
        --out results/generalisation/<split>/dataset.json
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

from mixedplatoon.core.cli import run_guarded, stage_parser
from mixedplatoon.core.provenance import write_json_atomic, write_manifest
from mixedplatoon.data.logs import (
    LogValidationError,
    description_file,
    read_description,
    scenario_of,
)

#: The split that is the dataset's own train/test; its name is reserved in the config.
PAPER = "paper"
#: Parameter overrides of a split's jobs (beside the variant's stage parameters). The
#: identification fits the transfer function on the training logs' profiles only, or the test
#: logs would leak into the model; the predictor timing of the evaluate stage is cut to a
#: smoke run of the numpy path (its table is not read: the generalisation table is RMSE, the
#: timing the main run's), so split jobs stay light, need not run alone and compile nothing.
SPLIT_OVERRIDES: dict[str, dict[str, Any]] = {
    "identify": {"profiles_from": "train"},
    "evaluate": {"timing": {"points": [1], "calls": 100, "warmup_calls": 5, "rounds": 1,
                            "paths": ["numpy"]}},
}


class SplitError(ValueError):
    """A split that does not fit its dataset."""


@dataclasses.dataclass(frozen=True)
class Split:
    """One data split of a dataset.

    Attributes
    ----------
    name : str
        The split's name (``paper``, ``lodo_YN``, ...); also its results folder.
    train, test : tuple of str
        Log ids of the dataset, disjoint, neither empty.
    held_out : str
        What the test logs hold out, derived from the ids (:func:`held_out_of`).
    """

    name: str
    train: tuple[str, ...]
    test: tuple[str, ...]
    held_out: str

    def to_json(self) -> dict[str, Any]:
        return {"name": self.name, "train": list(self.train), "test": list(self.test),
                "held_out": self.held_out}


def driver_of(log_id: str) -> str:
    """The driver of a log id ``<S>_<driver>`` (``"1_RZ"`` -> ``"RZ"``)."""
    scenario_of(log_id)  # refuses a malformed id
    return log_id.partition("_")[2]


def held_out_of(train: Iterable[str], test: Sequence[str], logs: Iterable[str]) -> str:
    """What a split's test set holds out of the dataset's ``logs``.

    The driver(s), space-separated, when the test logs are exactly every log of some drivers
    and no training log is theirs (a leave-driver-out split); otherwise the test log ids
    (a scenario held out, or the paper's split, where every test driver is also seen in
    training).
    """
    train, logs = set(train), set(logs) | set(test)
    drivers = sorted({driver_of(i) for i in test})
    theirs = {i for i in logs if driver_of(i) in drivers}
    if theirs == set(test) and not theirs & train:
        return " ".join(drivers)
    return " ".join(test)


def make_split(name: str, train: Sequence[str], test: Sequence[str], logs: Iterable[str],
               where: str) -> Split:
    """A checked split of a dataset whose log ids are ``logs``.

    Raises
    ------
    SplitError
        naming ``where`` (the config key), the split, the log and what was expected: an empty
        train or test set, a log named twice, a log the dataset lacks, or a log in both sets.
    """
    logs = sorted(set(logs))
    for key, ids in (("train", train), ("test", test)):
        if not ids:
            raise SplitError(f"{where}: split {name!r}: {key} is empty; expected at least one "
                             f"log id of the dataset ({', '.join(logs)})")
        for log_id in ids:
            try:
                scenario_of(log_id)
            except LogValidationError as err:
                raise SplitError(f"{where}: split {name!r}: {key}: {err}") from None
            if log_id not in logs:
                raise SplitError(f"{where}: split {name!r}: {key} log {log_id!r} is not a log "
                                 f"of the dataset; expected one of {', '.join(logs)}")
        repeated = sorted({i for i in ids if list(ids).count(i) > 1})
        if repeated:
            raise SplitError(f"{where}: split {name!r}: {key} names log {repeated[0]!r} more "
                             "than once; expected each log once")
    both = sorted(set(train) & set(test))
    if both:
        raise SplitError(f"{where}: split {name!r}: log {both[0]!r} is in both train and test; "
                         "expected disjoint train and test logs")
    return Split(name, tuple(train), tuple(test), held_out_of(train, test, logs))


def configured_splits(config: Mapping[str, Any]) -> list[Split]:
    """The splits that run for the config's dataset: ``paper`` first, then those of
    ``splits.<dataset name>`` (all, or the ones ``run_splits`` names, in its order).

    The dataset's logs are its ``train`` and ``test`` ids. Raises SplitError for a bad split,
    a split named ``paper``, or a ``run_splits`` name the dataset has no split of.
    """
    dataset = config["dataset"]
    name = dataset["name"]
    logs = sorted(set(dataset["train"]) | set(dataset["test"]))
    defined = dict((config.get("splits") or {}).get(name) or {})
    where = f"config splits.{name}"
    if PAPER in defined:
        raise SplitError(f"{where}: split {PAPER!r} is reserved: it is the dataset's own train/"
                         "test (config dataset); expected another name")
    chosen = config.get("run_splits")
    if chosen is None:
        chosen = list(defined)
    for split in chosen:
        if split != PAPER and split not in defined:
            raise SplitError(f"config run_splits: split {split!r} is not defined for dataset "
                             f"{name!r}; expected one of {[PAPER, *defined]} (splits.{name})")
    splits = [make_split(PAPER, dataset["train"], dataset["test"], logs, "config dataset")]
    for split in dict.fromkeys(s for s in chosen if s != PAPER):
        entry = defined[split] or {}
        splits.append(make_split(split, list(entry.get("train") or []),
                                 list(entry.get("test") or []), logs, where))
    return splits


def leave_one_driver_out(logs: Iterable[str]) -> dict[str, dict[str, list[str]]]:
    """``lodo_<driver>`` per driver: train on every other driver's logs, test on this one's."""
    logs = sorted(logs)
    return {f"lodo_{d}": {"train": [i for i in logs if driver_of(i) != d],
                          "test": [i for i in logs if driver_of(i) == d]}
            for d in sorted({driver_of(i) for i in logs})}


def leave_one_scenario_out(logs: Iterable[str]) -> dict[str, dict[str, list[str]]]:
    """``loso_<S>`` per driving scenario: train on the other scenarios' logs, test on this one's."""
    logs = sorted(logs)
    return {f"loso_{s}": {"train": [i for i in logs if scenario_of(i) != s],
                          "test": [i for i in logs if scenario_of(i) == s]}
            for s in sorted({scenario_of(i) for i in logs})}


def split_stage_params(params: Mapping[str, Any], stage: str, split: Split) -> dict[str, Any]:
    """A variant's stage parameters as a split's job uses them: :data:`SPLIT_OVERRIDES`, and the
    evaluate stage's ``comparison_log`` (a test log of the main split) set to the split's first
    test log."""
    from mixedplatoon.core.config import deep_merge

    merged = deep_merge(params, SPLIT_OVERRIDES.get(stage, {}))
    if stage == "evaluate":
        merged["comparison_log"] = split.test[0]
    return merged


def description(split: Split, dataset: str) -> dict[str, Any]:
    """The split's ``dataset.json``: what :func:`mixedplatoon.data.logs.read_description` reads
    (``name``, ``train``, ``test``), plus the split's name and what it holds out."""
    return {"name": dataset, "split": split.name, "train": list(split.train),
            "test": list(split.test), "held_out": split.held_out}


def write_split_description(dataset_dir: Path, split_json: Mapping[str, Any], out: Path
                            ) -> Path:
    """Check a split against the dataset folder's ``dataset.json`` and write its description
    (and a manifest beside it); return the description's path."""
    base = read_description(dataset_dir)
    split = make_split(str(split_json["name"]), list(split_json["train"]),
                       list(split_json["test"]), base.logs, str(description_file(dataset_dir)))
    write_json_atomic(out, description(split, base.name))
    inputs = [description_file(dataset_dir)]
    write_manifest(out.parent, "split", inputs, [out], split.to_json())
    return out


def main(argv: list[str] | None = None) -> int:
    parser = stage_parser(__spec__.name, __doc__)
    commands = parser.add_subparsers(dest="command", required=True)
    write = commands.add_parser("write", help="write one split's dataset.json")
    write.add_argument("--dataset", type=Path, required=True, help="dataset folder")
    write.add_argument("--split", required=True, help="the split as JSON (name, train, test)")
    write.add_argument("--out", type=Path, required=True)
    args = parser.parse_args(argv)
    return run_guarded("splits: invalid input", lambda: print(
        f"splits: wrote {write_split_description(args.dataset, json.loads(args.split), args.out)}"),
        (LogValidationError, SplitError))


if __name__ == "__main__":
    raise SystemExit(main())
