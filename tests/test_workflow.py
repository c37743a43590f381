"""The Snakemake DAG: a complete run leaves nothing to do, and a change replans exactly the
stages it touches.

Each test works on a copy of the project in which every output is a placeholder that Snakemake
has recorded as up to date (``--touch``), so the planning is tested without running a stage.
"""

from __future__ import annotations

import re
import shutil
import subprocess
from pathlib import Path

import pytest
import yaml

ROOT = Path(__file__).resolve().parents[1]
pytestmark = pytest.mark.pipeline

INGEST = {"fetch_raw_data", "convert_raw_data"}
IDENTIFY = {"identify_driver_model"}
GP = {"train_gp_models", "evaluate_models"}
CONTROL = {"simulate_platoon", "tabulate_closed_loop", "benchmark_mpc_solvers",
           "analyse_closed_loop_sensitivity"}
REPORT = {"check_artifacts", "write_summary", "all"}


def snakemake(workdir: Path, *args: str) -> str:
    result = subprocess.run(["snakemake", "--cores", "1", *args], cwd=workdir,
                            capture_output=True, text=True, check=False)
    if result.returncode != 0:
        raise AssertionError(
            f"snakemake {' '.join(args)} failed:\n{result.stdout}\n{result.stderr}")
    return result.stdout + result.stderr


def planned_jobs(workdir: Path) -> dict[str, int]:
    """Rule name -> job count of ``snakemake -n`` (empty when nothing is to be done)."""
    out = snakemake(workdir, "-n")
    if "Nothing to be done" in out:
        return {}
    stats = out.split("Job stats:")[1].split("total")[0]
    return {m[1]: int(m[2]) for m in re.finditer(r"^(\w+)\s+(\d+)\s*$", stats, re.MULTILINE)
            if m[1] != "job"}


@pytest.fixture(scope="module")
def completed_copy(tmp_path_factory) -> Path:
    """A copy of the project's files with every output placed and marked up to date."""
    listing = subprocess.run(["git", "ls-files", "-co", "--exclude-standard"], cwd=ROOT,
                             capture_output=True, text=True, check=True).stdout.split()
    if not listing:
        pytest.skip("not a git checkout")
    work = tmp_path_factory.mktemp("project")
    for name in listing:
        if (ROOT / name).is_file():
            (work / name).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(ROOT / name, work / name)
    summary = snakemake(work, "--summary")
    for line in summary.splitlines()[1:]:
        path = work / line.split("\t")[0]
        if line.strip() and not path.exists():
            path.parent.mkdir(parents=True, exist_ok=True)
            path.touch()
    snakemake(work, "--touch")
    return work


@pytest.fixture
def project(completed_copy, tmp_path) -> Path:
    """A fresh copy of the completed project per test, so edits do not leak between tests."""
    work = tmp_path / "project"
    shutil.copytree(completed_copy, work, symlinks=True)
    return work


def edit_config(work: Path, edit) -> None:
    path = work / "workflow/config.yaml"
    config = yaml.safe_load(path.read_text())
    edit(config)
    path.write_text(yaml.safe_dump(config, sort_keys=False))


def append_comment(path: Path) -> None:
    path.write_text(path.read_text() + "\n# a change of content\n")


def test_complete_run_leaves_nothing_to_do(project):
    assert planned_jobs(project) == {}


def test_touching_a_module_is_not_a_change(project):
    (project / "src/mixedplatoon/identify.py").touch()
    assert planned_jobs(project) == {}


#: Job counts of everything downstream of the GP models, both variants, two scenarios.
AFTER_GP = {"evaluate_models": 2, "simulate_platoon": 4, "benchmark_mpc_solvers": 2,
            "analyse_closed_loop_sensitivity": 2, "tabulate_closed_loop": 2}
REPORT_JOBS = {"check_artifacts": 1, "write_summary": 1, "all": 1}


def test_identify_module_change_replans_identify_and_downstream_only(project):
    append_comment(project / "src/mixedplatoon/identify.py")
    assert planned_jobs(project) == {"identify_driver_model": 2, "train_gp_models": 2,
                                     **AFTER_GP, **REPORT_JOBS}


def test_gp_module_change_replans_gp_and_downstream_only(project):
    append_comment(project / "src/mixedplatoon/gp.py")
    assert planned_jobs(project) == {"train_gp_models": 2, **AFTER_GP, **REPORT_JOBS}


def test_data_csv_change_replans_every_stage_after_ingest(project):
    path = project / "data/raw/g1/1_RZ.csv"
    path.write_text(path.read_text() + "\n")
    assert planned_jobs(project) == {"identify_driver_model": 2, "train_gp_models": 2,
                                     **AFTER_GP, **REPORT_JOBS}


def test_one_scenario_entry_replans_that_scenario_and_the_collection_only(project):
    edit_config(project, lambda c: c["scenarios"]["five_av_hard_braking"].update(
        duration_s=50.0))
    assert planned_jobs(project) == {"simulate_platoon": 2, "tabulate_closed_loop": 2,
                                     **REPORT_JOBS}


def test_plot_helper_change_replans_only_the_rules_that_draw(project):
    append_comment(project / "src/mixedplatoon/closed_loop_plots.py")
    assert planned_jobs(project) == {"tabulate_closed_loop": 2, **REPORT_JOBS}


def test_sensitivity_cases_do_not_replan_the_solver_benchmark(project):
    edit_config(project, lambda c: c["defaults"]["control"]["sensitivity"]["cases"].pop())
    assert planned_jobs(project) == {"analyse_closed_loop_sensitivity": 2, **REPORT_JOBS}


def test_solver_benchmark_cases_do_not_replan_the_closed_loop(project):
    edit_config(project, lambda c: c["defaults"]["control"]["benchmark"]["cases"].pop())
    assert planned_jobs(project) == {"benchmark_mpc_solvers": 2, **REPORT_JOBS}


def test_identify_parameter_of_one_variant_replans_only_that_variant(project):
    edit_config(project, lambda c: c["variants"]["consistent"]["identify"].update(
        tf_source="reference"))
    jobs = planned_jobs(project)
    assert jobs.get("identify_driver_model") == 1
    assert not set(jobs) & INGEST


def test_gp_parameter_replans_gp_evaluation_control_report_not_identify(project):
    edit_config(project, lambda c: c["defaults"]["gp"].update(seed=c["defaults"]["gp"]["seed"] + 1))
    planned = set(planned_jobs(project))
    assert planned >= GP
    assert {"simulate_platoon", "tabulate_closed_loop"} <= planned
    assert {"check_artifacts", "write_summary"} <= planned
    assert not planned & (INGEST | IDENTIFY)


def test_mpc_parameter_replans_closed_loop_and_report_only(project):
    edit_config(project, lambda c: c["defaults"]["control"].update(
        q_ref=float(c["defaults"]["control"]["q_ref"]) + 1.0))
    planned = set(planned_jobs(project))
    assert {"simulate_platoon", "tabulate_closed_loop"} <= planned
    assert planned <= CONTROL | REPORT


def test_control_module_change_replans_closed_loop_and_report_only(project):
    append_comment(project / "src/mixedplatoon/mpc.py")
    planned = set(planned_jobs(project))
    assert {"simulate_platoon", "tabulate_closed_loop"} <= planned
    assert planned <= CONTROL | REPORT
