"""Configuration mistakes are refused when the workflow is parsed, before any job runs: typos
(with the closest valid key), variant overrides checked as the stage sees them, what a job
would refuse (a scenario, the comparison log), a dataset.json that disagrees with the config,
and a dataset name that is not a plain identifier."""

from __future__ import annotations

import copy
import json
from pathlib import Path

import pytest
import yaml

from mixedplatoon.core.config import DEFAULT_SCHEMA, ConfigError, config_problems, load_config
from mixedplatoon.report.config_checks import validate_config

ROOT = Path(__file__).resolve().parents[1]
SCHEMA = ROOT / DEFAULT_SCHEMA


@pytest.fixture(scope="module")
def schema():
    return yaml.safe_load(SCHEMA.read_text())


@pytest.fixture
def config():
    return copy.deepcopy(load_config(ROOT / "workflow/config.yaml"))


def test_the_shipped_config_is_valid(config, schema):
    assert config_problems(config, schema) == []
    validate_config(config, SCHEMA)


def test_a_top_level_typo_is_refused_with_the_closest_key(config, schema):
    config["run_variantz"] = ["reference"]
    assert config_problems(config, schema) == [
        "config (top level): unknown key 'run_variantz' (did you mean 'run_variants'?)"]


def test_a_variant_override_is_checked_as_the_stage_sees_it(config, schema):
    config["variants"]["consistent"]["control"] = {"gp_sprad": "std", "p_def": 1.0}
    problems = config_problems(config, schema)
    assert ("config variants.consistent.control: unknown key 'gp_sprad' (did you mean "
            "'gp_spread'?)") in problems
    assert any(p.startswith("config variants.consistent.control.p_def: 1.0 is greater than or "
                            "equal to the maximum of 1") for p in problems)
    assert len(problems) == 2


def test_a_nested_value_passed_as_a_string_gets_the_configfile_hint(config, schema):
    config["defaults"]["control"]["p_def"] = "0.9"
    (problem,) = config_problems(config, schema)
    assert "'0.9' is not of type 'number'" in problem and "--configfile" in problem


def test_a_scenario_and_a_comparison_log_a_job_would_refuse_are_refused_at_start(config):
    config["scenarios"]["stress_braking"]["reference_mps"] = [[0.0, 15.0], [5.0, 0.0],
                                                              [3.0, 1.0]]
    config["defaults"]["evaluate"]["comparison_log"] = "1_ZH"
    with pytest.raises(ConfigError) as refused:
        validate_config(config, SCHEMA)
    message = str(refused.value)
    assert "scenario 'stress_braking': reference_mps times must start at 0 and increase" in message
    assert ("evaluate.comparison_log (variant 'reference'): '1_ZH' is not a test log of "
            "dataset 'g1'") in message


def test_controller_settings_a_job_would_refuse_are_refused_at_start(config):
    """A check across keys (v_min < v_max) that the schema cannot state."""
    config["variants"]["consistent"]["control"] = {"v_min_mps": 40.0}
    with pytest.raises(ConfigError) as refused:
        validate_config(config, SCHEMA)
    assert ("config (variant 'consistent'): control parameter 'v_min_mps' = 40.0: expected "
            "v_min < v_max") in str(refused.value)
    config["variants"]["consistent"]["control"] = {}
    validate_config(config, SCHEMA)


def test_a_dataset_json_that_disagrees_with_the_config_is_refused(config, tmp_path):
    config["dataset"] = {"name": "mystudy", "source": "csv", "train": ["1_A", "2_A", "1_B"],
                         "test": ["2_B"]}
    config["defaults"]["evaluate"]["comparison_log"] = "2_B"
    (tmp_path / "dataset.json").write_text(json.dumps(
        {"name": "mystudy", "train": ["1_A", "2_A"], "test": ["2_B"]}))
    with pytest.raises(ConfigError, match=r"config dataset.train \['1_A', '1_B', '2_A'\] "
                                          r"differs from .*dataset.json's train \['1_A', '2_A'\]"):
        validate_config(config, SCHEMA, dataset_dir=tmp_path)
    (tmp_path / "dataset.json").write_text(json.dumps(
        {"name": "mystudy", "train": ["2_B"], "test": ["1_A", "2_A", "1_B"]}))   # swapped
    with pytest.raises(ConfigError, match=r"dataset\.test"):
        validate_config(config, SCHEMA, dataset_dir=tmp_path)
    (tmp_path / "dataset.json").write_text(json.dumps(
        {"name": "mystudy", "train": ["1_B", "1_A", "2_A"], "test": ["2_B"]}))
    validate_config(config, SCHEMA, dataset_dir=tmp_path)


def test_sample_limits_of_a_dataset_json_and_the_config_must_agree(config, tmp_path):
    config["dataset"] = {"name": "mystudy", "source": "csv", "train": ["1_A"], "test": ["2_B"],
                         "sample_limits": {"max_gap_samples": 20}}
    config["defaults"]["evaluate"]["comparison_log"] = "2_B"
    description = {"name": "mystudy", "train": ["1_A"], "test": ["2_B"]}
    (tmp_path / "dataset.json").write_text(json.dumps(description))
    with pytest.raises(ConfigError, match=r"config dataset.sample_limits .*'max_gap_samples': "
                                          r"20.* differs from .*dataset.json's sample_limits"):
        validate_config(config, SCHEMA, dataset_dir=tmp_path)
    description["sample_limits"] = {"max_gap_samples": 20.0, "max_median_s": 1.0}
    (tmp_path / "dataset.json").write_text(json.dumps(description))
    validate_config(config, SCHEMA, dataset_dir=tmp_path)


def test_a_misspelt_sample_limit_is_refused(config, schema):
    config["dataset"]["sample_limits"] = {"max_gap_sample": 20}
    (problem,) = config_problems(config, schema)
    assert "max_gap_sample" in problem and "max_gap_samples" in problem


@pytest.mark.parametrize("name", [".", "..", "a/b", "my-study", "1st"])
def test_a_dataset_name_must_be_a_plain_identifier(config, schema, name):
    config["dataset"]["name"] = name
    (problem,) = config_problems(config, schema)
    assert problem.startswith(f"config dataset.name: {name!r} does not match")


def test_the_schema_names_the_solvers_of_the_solver_table(schema):
    """The schema cannot import the solver table (mixedplatoon.control.mpc_problem.SOLVER_TABLE);
    this keeps its list of solver names equal to it."""
    from mixedplatoon.control.mpc_problem import SOLVERS

    assert tuple(schema["$defs"]["solver_name"]["enum"]) == SOLVERS
