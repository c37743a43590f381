"""The Snakemake DAG: a complete run leaves nothing to do, and a change replans exactly the
stages it touches.

Each test works on a copy of the project in which every output is a placeholder that Snakemake
has recorded as up to date (``--touch``), so the planning is tested without running a stage.
"""

from __future__ import annotations

import hashlib
import re
import subprocess
from pathlib import Path

import pytest
import yaml

from conftest import snakemake_in

ROOT = Path(__file__).resolve().parents[1]
pytestmark = pytest.mark.pipeline

INGEST = {"fetch_raw_data", "convert_raw_data"}
IDENTIFY = {"identify_driver_model"}
GP = {"train_gp_models", "evaluate_models"}
CONTROL = {"simulate_platoon", "tabulate_closed_loop", "benchmark_mpc_solvers",
           "analyse_closed_loop_sensitivity", "analyse_controller_scaling"}
REPORT = {"check_artifacts", "write_summary", "all"}
#: The Monte Carlo's rules (its batches are closed-loop runs too).
MONTE_CARLO = {"prepare_safety_human", "simulate_safety_batch", "tabulate_safety"}


def snakemake(workdir: Path, *args: str) -> str:
    return snakemake_in(workdir, *args)


def planned_jobs(workdir: Path) -> dict[str, int]:
    """Rule name -> job count of ``snakemake -n`` (empty when nothing is to be done)."""
    out = snakemake(workdir, "-n")
    if "Nothing to be done" in out:
        return {}
    stats = out.split("Job stats:")[1].split("total")[0]
    return {m[1]: int(m[2]) for m in re.finditer(r"^(\w+)\s+(\d+)\s*$", stats, re.MULTILINE)
            if m[1] != "job"}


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
    (project / "src/mixedplatoon/models/identify.py").touch()
    assert planned_jobs(project) == {}


#: Job counts of everything downstream of the GP models, both variants, seven scenarios (two
#: with a SUMO human), and the SUMO cross-check, which reads a closed-loop trace.
AFTER_GP = {"evaluate_models": 2, "simulate_platoon": 14, "benchmark_mpc_solvers": 2,
            "analyse_closed_loop_sensitivity": 2, "analyse_controller_scaling": 2,
            "tabulate_closed_loop": 2, "check_sumo_idm": 2}
REPORT_JOBS = {"check_artifacts": 1, "write_summary": 1, "all": 1}
#: The data splits' jobs (7 splits x 2 variants: the identification and the GP models in one
#: job, the evaluation in another) and their collection.
SPLIT_JOBS = {"fit_split_models": 14, "fit_split_car_following": 14,
              "evaluate_split_models": 14, "tabulate_generalisation": 2}
#: The Monte Carlo jobs that read the identified ARX: every batch (3 scenarios x 5 humans x 3
#: controllers, the headline cells' two batches each, the conformal GP-MPC's 1000-run
#: residual_replay and other_driver cells two each, the 8 p_def sweep cells: 58 per variant), the
#: collection, and every human's data but sumo_krauss's (SUMO's own model: it reads none) ...
MC_ALL = {"prepare_safety_human": 8, "simulate_safety_batch": 116, "tabulate_safety": 2}
#: ... and those that read the gp module's GP: not the residual_replay human's data, nor the
#: nominal MPC's batches with the residual_replay and the two SUMO humans (9 per variant).
MC_GP = {"prepare_safety_human": 4, "simulate_safety_batch": 98, "tabulate_safety": 2}
#: The reference variant's plant calibration (it reads the identified ARX and builds the gp
#: stage's training set with mixedplatoon.models.scoring, not the gp module) and the comparison with
#: the published runs (it reads the closed loop).
PUBLISHED = {"calibrate_plant_gp": 1, "compare_published_runs": 1}
#: The HV predictor's coverage table and conformal quantiles (issue 24), per variant: the main
#: run's and the other_driver controller's split (lodo_YN).
CONFORMAL = {"calibrate_conformal": 2, "calibrate_split_conformal": 2,
             "tabulate_prediction_coverage": 2}


def test_identify_module_change_replans_identify_and_downstream_only(project):
    append_comment(project / "src/mixedplatoon/models/identify.py")
    assert planned_jobs(project) == {"identify_driver_model": 2, "train_gp_models": 2,
                                     "fit_car_following_models": 2, **SPLIT_JOBS, **PUBLISHED,
                                     **AFTER_GP, **MC_ALL,
                                     **CONFORMAL, **REPORT_JOBS}


def test_gp_module_change_replans_gp_and_downstream_only(project):
    """Not the plant calibration: its training set is built without the gp module."""
    append_comment(project / "src/mixedplatoon/models/gp.py")
    assert planned_jobs(project) == {"train_gp_models": 2, **SPLIT_JOBS,
                                     "compare_published_runs": 1, **AFTER_GP, **MC_GP,
                                     **CONFORMAL, **REPORT_JOBS}


def test_evaluate_module_change_replans_the_evaluations_not_the_models(project):
    """Every evaluation, and nothing that reads the models: no data split's models (the Monte
    Carlo's other_driver human reads them), no closed loop."""
    append_comment(project / "src/mixedplatoon/models/evaluate.py")
    assert planned_jobs(project) == {"evaluate_models": 2, "evaluate_split_models": 14,
                                     "tabulate_generalisation": 2, **REPORT_JOBS}


def test_training_set_code_change_replans_the_plant_calibration(project):
    append_comment(project / "src/mixedplatoon/models/scoring.py")
    assert planned_jobs(project)["calibrate_plant_gp"] == 1


def test_data_csv_change_replans_every_stage_after_ingest(project):
    path = project / "data/raw/g1/1_RZ.csv"
    path.write_text(path.read_text() + "\n")
    assert planned_jobs(project) == {"identify_driver_model": 2, "train_gp_models": 2,
                                     "fit_car_following_models": 2, **SPLIT_JOBS, **PUBLISHED,
                                     **AFTER_GP, **MC_ALL,
                                     **CONFORMAL, **REPORT_JOBS}


def test_one_scenario_entry_replans_that_scenario_and_the_collection_only(project):
    """Not the published comparison either: it reads emergency_braking's runs only."""
    edit_config(project, lambda c: c["scenarios"]["five_av_hard_braking"].update(
        duration_s=50.0))
    assert planned_jobs(project) == {"simulate_platoon": 2, "tabulate_closed_loop": 2,
                                     **REPORT_JOBS}


def test_the_drive_cycles_table_is_checked_and_replans_its_scenario_only(project):
    """An edited WLTC table is refused at parse time (its sha256 is pinned); with the new
    sha256 pinned, the drive cycle's closed loops and Monte Carlo batches (5 humans x 3
    controllers, one batch each) rerun, and their collections."""
    table = project / "workflow/data/wltc_class3.csv"
    table.write_text(table.read_text().replace("\n13,1.7,low\n", "\n13,1.8,low\n"))
    result = subprocess.run(["snakemake", "--cores", "1", "-n"], cwd=project,
                            capture_output=True, text=True, check=False)
    assert result.returncode != 0
    assert (f"config scenario 'wltc_class3': reference_profile.file workflow/data/"
            f"wltc_class3.csv: sha256 {hashlib.sha256(table.read_bytes()).hexdigest()}"
            ) in result.stdout + result.stderr
    edit_config(project, lambda c: c["scenarios"]["wltc_class3"]["reference_profile"].update(
        sha256=hashlib.sha256(table.read_bytes()).hexdigest()))
    assert planned_jobs(project) == {"simulate_platoon": 2, "tabulate_closed_loop": 2,
                                     "simulate_safety_batch": 30, "tabulate_safety": 2,
                                     **REPORT_JOBS}


def test_plot_helper_change_replans_only_the_rules_that_draw(project):
    append_comment(project / "src/mixedplatoon/studies/closed_loop_plots.py")
    assert planned_jobs(project) == {"tabulate_closed_loop": 2, **REPORT_JOBS}


def test_sensitivity_cases_do_not_replan_the_solver_benchmark(project):
    edit_config(project, lambda c: c["defaults"]["control"]["sensitivity"]["cases"].pop())
    assert planned_jobs(project) == {"analyse_closed_loop_sensitivity": 2, **REPORT_JOBS}


def test_solver_benchmark_cases_do_not_replan_the_closed_loop(project):
    edit_config(project, lambda c: c["defaults"]["control"]["benchmark"]["cases"].pop())
    assert planned_jobs(project) == {"benchmark_mpc_solvers": 2, **REPORT_JOBS}


def test_scaling_cells_replan_the_scaling_stage_only(project):
    edit_config(project, lambda c: c["defaults"]["control"]["scaling"]["horizons"].pop())
    assert planned_jobs(project) == {"analyse_controller_scaling": 2, **REPORT_JOBS}


def test_more_monte_carlo_runs_plan_only_the_new_batches(project):
    """A cell's seeds keep their batches: 1000 -> 1200 headline runs (batches of 500) adds one
    batch per headline cell (three controllers) and variant; control.p_def (each batch has its
    own) reruns none."""
    edit_config(project, lambda c: c["monte_carlo"]["run_presets"]["default"].update(
        headline=1200))
    assert planned_jobs(project) == {"simulate_safety_batch": 6, "tabulate_safety": 2,
                                     **REPORT_JOBS}


def test_control_p_def_replans_no_monte_carlo_batch(project):
    edit_config(project, lambda c: c["defaults"]["control"].update(p_def=0.9))
    assert not set(planned_jobs(project)) & {"prepare_safety_human", "simulate_safety_batch"}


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
    assert planned <= CONTROL | MONTE_CARLO | REPORT | {"compare_published_runs", "check_sumo_idm"}


def test_control_module_change_replans_closed_loop_and_report_only(project):
    append_comment(project / "src/mixedplatoon/control/mpc.py")
    planned = set(planned_jobs(project))
    assert {"simulate_platoon", "tabulate_closed_loop"} <= planned
    assert planned <= CONTROL | MONTE_CARLO | REPORT | {"compare_published_runs", "check_sumo_idm"}


# --- data splits and datasets side by side ----------------------------------------------------

#: Jobs of one data split, both variants (the description is shared by the variants).
ONE_SPLIT = {"write_split_description": 1, "fit_split_models": 2, "fit_split_car_following": 2,
             "evaluate_split_models": 2}


def test_adding_a_split_replans_only_that_split_and_the_collection(project):
    edit_config(project, lambda c: c["splits"]["g1"].update(
        lodo_YN_ZH={"train": ["1_RZ", "2_RZ", "3_RZ"],
                    "test": ["1_YN", "2_YN", "3_YN", "1_ZH", "2_ZH", "3_ZH"]}))
    assert planned_jobs(project) == {**ONE_SPLIT, "tabulate_generalisation": 2, **REPORT_JOBS}


def test_editing_one_split_replans_only_that_split_and_the_collection(project):
    edit_config(project, lambda c: c["splits"]["g1"]["loso_2"]["train"].pop())
    assert planned_jobs(project) == {**ONE_SPLIT, "tabulate_generalisation": 2, **REPORT_JOBS}


def planned_outputs(workdir: Path) -> list[str]:
    """Every output path of the jobs ``snakemake -n`` plans (rule ``all`` has none)."""
    out = snakemake(workdir, "-n")
    return [path.strip() for line in out.splitlines() if line.strip().startswith("output:")
            for path in line.split("output:", 1)[1].split(",")]


def mark_complete(workdir: Path) -> None:
    """Place every output of the current config's DAG and record it as up to date."""
    for line in snakemake(workdir, "--summary").splitlines()[1:]:
        path = workdir / line.split("\t")[0]
        if line.strip() and not path.exists():
            path.parent.mkdir(parents=True, exist_ok=True)
            path.touch()
    snakemake(workdir, "--touch")


def write_csv_dataset(workdir: Path, name: str, train: list[str], test: list[str]) -> None:
    """A small valid dataset folder data/raw/<name>/ (README, "Your own data")."""
    import numpy as np

    from conftest import synthetic_log
    from mixedplatoon.data.logs import DatasetDescription, write_description, write_log

    folder = workdir / "data/raw" / name
    folder.mkdir(parents=True)
    t = np.arange(0.0, 30.0, 0.1)
    for i, log_id in enumerate(train + test):
        v = 15.0 + 2.0 * np.sin(0.2 * t + i)
        write_log(synthetic_log(log_id, v, v - 0.5), folder / f"{log_id}.csv")
    write_description(DatasetDescription(name, tuple(train), tuple(test)), folder)


def test_second_dataset_lives_beside_the_default_and_switching_back_plans_nothing(project):
    default_config = (project / "workflow/config.yaml").read_text()
    write_csv_dataset(project, "mystudy", ["1_A", "2_A", "1_B"], ["2_B"])

    def select_mystudy(c):
        c["dataset"] = {"name": "mystudy", "source": "csv", "train": ["1_A", "2_A", "1_B"],
                        "test": ["2_B"]}
        c["defaults"]["evaluate"]["comparison_log"] = "2_B"

    edit_config(project, select_mystudy)
    outputs = planned_outputs(project)
    assert outputs, "selecting another dataset plans its whole pipeline"
    assert all(p.startswith("results/mystudy/") for p in outputs), [
        p for p in outputs if not p.startswith("results/mystudy/")][:5]
    jobs = planned_jobs(project)
    assert jobs["identify_driver_model"] == 2 and jobs["tabulate_generalisation"] == 2
    assert not set(jobs) & (INGEST | {"write_split_description", "fit_split_models"})
    mark_complete(project)
    assert (project / "results/mystudy/reference/tables/generalisation.csv").exists()

    (project / "workflow/config.yaml").write_text(default_config)
    assert planned_jobs(project) == {}
    assert (project / "results/mystudy/consistent/identify/arx.json").exists()
    edit_config(project, select_mystudy)
    assert planned_jobs(project) == {}


@pytest.mark.parametrize(("edit", "message"), [
    (lambda s: s["lodo_YN"]["test"].append("4_YN"),
     "split 'lodo_YN': test log '4_YN' is not a log of the dataset; expected one of 1_RZ"),
    (lambda s: s["loso_1"]["train"].append("1_YN"),
     "split 'loso_1': log '1_YN' is in both train and test; expected disjoint"),
    (lambda s: s["lodo_RZ"].update(train=[]),
     "split 'lodo_RZ': train is empty; expected at least one log id"),
])
def test_bad_split_is_refused_before_any_job_runs(project, edit, message):
    edit_config(project, lambda c: edit(c["splits"]["g1"]))
    result = subprocess.run(["snakemake", "--cores", "1", "-n"], cwd=project,
                            capture_output=True, text=True, check=False)
    assert result.returncode != 0
    assert f"config splits.g1: {message}" in result.stdout + result.stderr
