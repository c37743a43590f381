"""The stages' command lines, said once: their parser, the arguments several stages share, and
how an expected error becomes exit status 2.

A stage's ``main(argv)`` builds its parser with :func:`stage_parser`, adds the shared arguments
by flag (:data:`SHARED`, :func:`add_shared`) and its own, and runs its work through
:func:`run_guarded`, which prints ``<stage>: <message>`` on stderr for the errors the stage
names (a bad input file, an infeasible setting) and returns 2, so Snakemake's log names the
stage and the problem instead of a traceback.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

#: Arguments several stages take: flag -> ``add_argument`` keywords (a stage may override any).
SHARED: dict[str, dict[str, Any]] = {
    "--dataset": {"type": Path, "required": True, "help": "dataset folder (data/raw/<dataset>)"},
    "--description": {"type": Path, "default": None,
                      "help": "a split's dataset.json naming train/test logs of --dataset"},
    "--arx": {"type": Path, "required": True, "help": "the identify stage's ARX model (arx.json)"},
    "--gp-exact": {"type": Path, "required": True, "help": "gp/exact.npz (the exported exact GP)"},
    "--gp-sparse": {"type": Path, "required": True,
                    "help": "gp/sparse.npz (the exported sparse GP)"},
    "--params": {"required": True, "help": "the stage's parameters as JSON"},
    "--scenario": {"required": True, "help": '{"name": ..., <scenario entry>} as JSON'},
    "--out": {"type": Path, "required": True, "help": "the table or record written"},
    "--fig-dir": {"type": Path, "required": True, "help": "the figures' folder"},
    "--manifest-dir": {"type": Path, "default": None,
                       "help": "writes this job's manifest.json there"},
    "--inputs": {"nargs": "*", "default": [], "help": "the stage's inputs, for its manifest"},
}


def stage_parser(module: str, doc: str | None) -> argparse.ArgumentParser:
    """The parser of ``python -m <module>``, described by the first line of its docstring."""
    return argparse.ArgumentParser(prog=f"python -m {module}",
                                   description=(doc or "").strip().splitlines()[0])


def add_shared(parser: argparse.ArgumentParser, *flags: str,
               **overrides: dict[str, Any]) -> None:
    """Add the shared arguments ``flags`` (keys of :data:`SHARED`); ``overrides`` maps an
    argument's dest (``gp_exact``) to keywords replacing the shared ones."""
    for flag in flags:
        if flag not in SHARED:
            raise KeyError(f"{flag!r} is not a shared argument; expected one of {sorted(SHARED)}")
        dest = flag.lstrip("-").replace("-", "_")
        parser.add_argument(flag, **SHARED[flag] | overrides.get(dest, {}))


def run_guarded(stage: str, work: Callable[[], object],
                errors: tuple[type[BaseException], ...] = (ValueError,)) -> int:
    """Run ``work``: the exit status it returns if that is an ``int``, else 0 (a stage function
    may return what it wrote); 2, with ``<stage>: <message>`` on stderr, when it raises one of
    ``errors``. ``stage`` is the message's prefix: the stage's name, with the kind of problem
    where the stage's messages have always said it (``"gp: invalid input"``)."""
    try:
        status = work()
    except errors as err:
        print(f"{stage}: {err}", file=sys.stderr)
        return 2
    return status if type(status) is int else 0
