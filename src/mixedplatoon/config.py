"""The pipeline configuration as the stages see it: per-variant stage parameters.

``workflow/config.yaml`` holds ``defaults`` (stage -> parameters) and ``variants`` (variant ->
stage -> overrides). Snakemake (``workflow/rules/common.smk``) and the report/check commands
both resolve a variant's parameters here, so there is one definition of what a variant means.
:func:`validate_config` checks the whole configuration, and every variant's merged stage
parameters, against ``workflow/schemas/config.schema.yaml`` when the workflow is parsed, so a
typo or an out-of-range value is refused before any job runs.
"""

from __future__ import annotations

import copy
import dataclasses
import difflib
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import jsonschema
import yaml

DEFAULT_CONFIG = Path("workflow/config.yaml")
DEFAULT_SCHEMA = Path("workflow/schemas/config.schema.yaml")


class ConfigError(ValueError):
    """The configuration breaks its schema; the message lists every problem by key."""


def deep_merge(base: Mapping[str, Any], override: Mapping[str, Any] | None) -> dict[str, Any]:
    """A copy of ``base`` with ``override`` merged in, recursively; values of ``override`` win."""
    merged = copy.deepcopy(dict(base))
    for key, value in (override or {}).items():
        if isinstance(value, Mapping) and isinstance(merged.get(key), Mapping):
            merged[key] = deep_merge(merged[key], value)
        else:
            merged[key] = copy.deepcopy(value)
    return merged


def stage_params(config: Mapping[str, Any], variant: str, stage: str) -> dict[str, Any]:
    """The parameters of ``stage`` for ``variant``: the defaults, then the variant's overrides."""
    if variant not in config["variants"]:
        raise KeyError(f"config variants: no variant {variant!r} "
                       f"(defined: {sorted(config['variants'])})")
    if stage not in config["defaults"]:
        raise KeyError(f"config defaults: no stage {stage!r} "
                       f"(defined: {sorted(config['defaults'])})")
    return deep_merge(config["defaults"][stage], config["variants"][variant].get(stage, {}))


def load_config(path: str | Path = DEFAULT_CONFIG) -> dict[str, Any]:
    """Read the YAML configuration (not validated here; Snakemake validates it at start)."""
    return yaml.safe_load(Path(path).read_text())


def _where(path) -> str:
    return ".".join(str(p) for p in path) or "(top level)"


def _describe(error: jsonschema.ValidationError, prefix: tuple = ()) -> str:
    """One problem: the key path, what is wrong, and for an unknown key the closest valid one."""
    where = _where((*prefix, *error.absolute_path))
    if error.validator == "additionalProperties" and "properties" in error.schema:
        known = list(error.schema["properties"])
        unknown = sorted(set(error.instance) - set(known))
        hints = []
        for key in unknown:
            close = difflib.get_close_matches(str(key), known, n=1, cutoff=0.6)
            hints.append(f"unknown key {key!r}" + (f" (did you mean {close[0]!r}?)" if close
                                                    else f" (expected one of {known})"))
        return f"config {where}: " + "; ".join(hints)
    message = error.message
    if error.validator == "type" and isinstance(error.instance, str):
        message += ("; a nested value given with --config arrives as a string: put it in a "
                    "file and pass --configfile FILE")
    return f"config {where}: {message}"


def config_problems(config: Mapping[str, Any], schema: Mapping[str, Any]) -> list[str]:
    """Every schema problem of ``config`` and of each variant's merged stage parameters.

    A variant's overrides are checked as the stage will see them, merged into the defaults,
    against the stage's own schema (``$defs/<stage>``): an override of a key the stage does not
    have, or a value out of its range, is a problem of that variant.
    """
    problems = [_describe(e) for e in jsonschema.Draft202012Validator(schema).iter_errors(config)]
    if problems:
        return problems
    defs = schema.get("$defs", {})
    for variant, overrides in config["variants"].items():
        for stage in overrides or {}:
            if stage not in defs or stage not in config["defaults"]:
                continue
            merged = stage_params(config, variant, stage)
            validator = jsonschema.Draft202012Validator({"$ref": f"#/$defs/{stage}",
                                                         "$defs": defs})
            problems += [_describe(e, ("variants", variant, stage))
                         for e in validator.iter_errors(merged)]
    return problems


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
    from mixedplatoon.logs import SampleLimits

    dataset = config["dataset"]
    path = Path(dataset_dir) / "dataset.json"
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
    (:meth:`mixedplatoon.platoon.Scenario.from_config`), every variant's controller settings
    (:meth:`mixedplatoon.mpc_problem.MpcSettings.from_params`: the checks across keys a schema
    cannot state, such as ``a_min < 0 < a_max``), and every variant's
    ``evaluate.comparison_log`` must be one of the dataset's test logs."""
    from mixedplatoon.mpc_problem import MpcSettings
    from mixedplatoon.platoon import Scenario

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
