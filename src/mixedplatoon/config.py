"""The pipeline configuration as the stages see it: per-variant stage parameters.

``workflow/config.yaml`` holds ``defaults`` (stage -> parameters) and ``variants`` (variant ->
stage -> overrides). Snakemake (``workflow/rules/common.smk``) and the report/check commands
both resolve a variant's parameters here, so there is one definition of what a variant means.
"""

from __future__ import annotations

import copy
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import yaml

DEFAULT_CONFIG = Path("workflow/config.yaml")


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
