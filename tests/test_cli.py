"""The stages' command lines (mixedplatoon.core.cli): expected errors become status 2 with the
stage named, shared arguments come from one table."""

from __future__ import annotations

import argparse
from pathlib import Path

import pytest

from mixedplatoon.core.cli import SHARED, add_shared, run_guarded, stage_parser


def fail(error: type[Exception]):
    def work():
        raise error("row 3: expected a number")
    return work


def test_an_expected_error_is_status_2_with_the_stage_named(capsys):
    assert run_guarded("gp: invalid input", fail(ValueError)) == 2
    assert capsys.readouterr().err == "gp: invalid input: row 3: expected a number\n"


def test_an_unexpected_error_is_not_swallowed():
    with pytest.raises(KeyError):
        run_guarded("gp", fail(KeyError), (ValueError,))


@pytest.mark.parametrize("returned, status", [(None, 0), (3, 3), (["a.csv"], 0), (True, 0)])
def test_the_status_is_the_work_s_int_or_0(returned, status):
    assert run_guarded("stage", lambda: returned) == status


def test_shared_arguments_and_overrides():
    parser = stage_parser("mixedplatoon.studies.sensitivity", "The sensitivity stage.\n\nMore.")
    assert parser.prog == "python -m mixedplatoon.studies.sensitivity"
    assert parser.description == "The sensitivity stage."
    add_shared(parser, "--arx", "--manifest-dir", manifest_dir={"required": True})
    args = parser.parse_args(["--arx", "a.json", "--manifest-dir", "m"])
    assert args.arx == Path("a.json") and args.manifest_dir == Path("m")
    with pytest.raises(SystemExit):
        parser.parse_args(["--arx", "a.json"])          # the override made it required
    assert SHARED["--manifest-dir"]["default"] is None  # and left the table as it was
    assert "required" not in SHARED["--manifest-dir"]


def test_an_unknown_shared_argument_is_named():
    with pytest.raises(KeyError, match="'--gp' is not a shared argument"):
        add_shared(argparse.ArgumentParser(), "--gp")
