"""The pipeline configuration as the stages see it: per-variant stage parameters.

``workflow/config.yaml`` holds ``defaults`` (stage -> parameters) and ``variants`` (variant ->
stage -> overrides). Snakemake (``workflow/rules/common.smk``) and the report/check commands
both resolve a variant's parameters here, so there is one definition of what a variant means.
:func:`config_problems` checks the whole configuration, and every variant's merged stage
parameters, against ``workflow/schemas/config.schema.yaml``; the checks that need the stages'
own records (scenarios, controller settings, a dataset's description) are
:mod:`mixedplatoon.report.config_checks`, which runs both when the workflow is parsed, so a typo or
an out-of-range value is refused before any job runs.
"""

from __future__ import annotations

import copy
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
