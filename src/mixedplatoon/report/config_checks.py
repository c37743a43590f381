"""The configuration checked when the workflow is parsed, before any job runs.

:func:`validate_config` runs the schema's checks (:func:`mixedplatoon.core.config.config_problems`),
then the ones a schema cannot state, which need the stages' own records: every scenario builds,
every variant's controller settings build, the comparison log is a test log, and a dataset of
your own agrees with its ``dataset.json``. It sits above the stages it asks (the package's
top layer, beside the report), so ``mixedplatoon.core.config`` itself stays free of them.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import yaml

from mixedplatoon.control.mpc_problem import MpcSettings
from mixedplatoon.core.config import DEFAULT_SCHEMA, ConfigError, config_problems, stage_params
from mixedplatoon.data.logs import SampleLimits, description_file
from mixedplatoon.sim.platoon import Scenario


def validate_config(config: Mapping[str, Any], schema_path: str | Path = DEFAULT_SCHEMA,
                    dataset_dir: str | Path | None = None) -> None:
    """Raise :class:`ConfigError` listing every problem of :func:`config_problems`, then of
    :func:`stage_problems` and :func:`dataset_problems` (``dataset_dir``: the dataset's
    folder, ``data/raw/<name>``)."""
    schema = yaml.safe_load(Path(schema_path).read_text())
    problems = config_problems(config, schema)
    if not problems:
        problems = stage_problems(config)
        if dataset_dir is not None:
            problems += dataset_problems(config, dataset_dir)
    if problems:
        raise ConfigError("invalid configuration:\n  " + "\n  ".join(problems))


def dataset_problems(config: Mapping[str, Any], dataset_dir: str | Path) -> list[str]:
    """A dataset of your own (``source: csv``): its ``dataset.json`` must name the same train
    and test logs, and the same ``sample_limits``, as the config's ``dataset`` block, so the
    GP, the splits and the Monte Carlo all see one split of the logs, checked one way. (A
    ``g1_mat`` dataset's file is written from the config.)"""
    dataset = config["dataset"]
    path = description_file(dataset_dir)
    if dataset["source"] != "csv" or not path.is_file():
        return []
    try:
        described = yaml.safe_load(path.read_text())
    except yaml.YAMLError as err:
        return [f"{path}: not valid JSON ({err})"]
    problems = []
    for key in ("train", "test"):
        theirs = described.get(key) if isinstance(described, Mapping) else None
        if sorted(theirs or []) != sorted(dataset[key]):
            problems.append(f"config dataset.{key} {sorted(dataset[key])} differs from {path}'s "
                            f"{key} {sorted(theirs or [])}; the two must name the same logs "
                            "(edit one of them)")
    defaults = dataclasses.asdict(SampleLimits())
    ours = {**defaults, **dataset.get("sample_limits", {})}
    raw = described.get("sample_limits", {}) if isinstance(described, Mapping) else {}
    theirs = {**defaults, **raw} if isinstance(raw, Mapping) else raw
    if theirs != ours:
        problems.append(f"config dataset.sample_limits {ours} differs from {path}'s "
                        f"sample_limits {theirs} (an absent key is its default); the two must "
                        "agree (edit one of them)")
    return problems


def stage_problems(config: Mapping[str, Any]) -> list[str]:
    """What a job would refuse, found when the workflow is parsed: every scenario must build
    (:meth:`mixedplatoon.sim.platoon.Scenario.from_config`), every variant's controller settings
    (:meth:`mixedplatoon.control.mpc_problem.MpcSettings.from_params`: the checks across keys a
    schema cannot state, such as ``a_min < 0 < a_max``), and every variant's
    ``evaluate.comparison_log`` must be one of the dataset's test logs."""
    problems = []
    for name, entry in config.get("scenarios", {}).items():
        try:
            Scenario.from_config(name, entry)
        except ValueError as err:
            problems.append(f"config {err}")
    test = list(config["dataset"]["test"])
    for variant in config["run_variants"]:
        try:
            MpcSettings.from_params(stage_params(config, variant, "control"))
        except ValueError as err:
            problems.append(f"config (variant {variant!r}): {err}")
        log = stage_params(config, variant, "evaluate")["comparison_log"]
        if log not in test:
            problems.append(f"config evaluate.comparison_log (variant {variant!r}): {log!r} is "
                            f"not a test log of dataset {config['dataset']['name']!r} {test}")
    return problems
