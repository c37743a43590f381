"""A missed band never withholds results: the pipeline writes the summary and exits 0, the
summary and the run's last lines show the miss, and only the gate
(``python -m mixedplatoon.checks --strict``) exits non-zero.

Runs the two report rules for real on a copy of the project whose other outputs are
placeholders (``tests/test_workflow.py``'s completed copy): every artifact is unreadable, so
this also shows that a broken artifact cannot stop the summary from being written.
"""

from __future__ import annotations

import shutil
import subprocess
import sys

import pytest
import yaml

from mixedplatoon.core.provenance import verify_expected_outputs
from test_workflow import planned_jobs, snakemake

pytestmark = pytest.mark.pipeline

IMPOSSIBLE = {"name": "an impossible band", "metric": "identify/arx.json:dt", "max": -1.0}


def test_an_impossible_band_is_reported_and_only_the_gate_fails(project):
    path = project / "workflow/expected.yaml"
    expected = yaml.safe_load(path.read_text())
    expected["bands"] = [IMPOSSIBLE]
    path.write_text(yaml.safe_dump(expected, sort_keys=False))
    assert planned_jobs(project) == {"check_artifacts": 1, "write_summary": 1, "all": 1}

    out = snakemake(project)          # raises unless the main command exits 0

    summary = (project / "results/summary.md").read_text()
    assert "Verdict: **FAILED**" in summary
    assert "- MISSED [reference] an impossible band: `identify/arx.json:dt`" in summary
    assert "- MISSED [consistent] an impossible band" in summary
    assert "## Variant `consistent`" in summary and "## Pipeline timing" in summary
    assert "Artifact checks (results/checks.json): FAILED" in out
    assert "MISSED [reference] an impossible band: identify/arx.json:dt" in out

    def gate(*args: str) -> int:
        return subprocess.run([sys.executable, "-m", "mixedplatoon.report.checks", *args],
                              cwd=project, capture_output=True, text=True).returncode

    assert gate("--strict") == 1
    assert gate() == 0


@pytest.mark.parametrize(("override", "message"), [
    ({"variants": {"consistent": {"control": {"gp_sprad": "std"}}}},
     "unknown key 'gp_sprad' (did you mean 'gp_spread'?)"),
    ({"variants": {"consistent": {"control": {"p_def": 1.0}}}},
     "variants.consistent.control.p_def: 1.0 is greater than or equal to the maximum of 1"),
    ({"scenarios": {"stress_braking": {"reference_mps": [[0.0, 15.0], [5.0, 0.0], [3.0, 1.0]]}}},
     "reference_mps times must start at 0 and increase"),
    ({"run_variantz": ["reference"]}, "unknown key 'run_variantz' (did you mean 'run_variants'?)"),
    ({"defaults": {"evaluate": {"comparison_log": "1_ZH"}}},
     "evaluate.comparison_log (variant 'reference'): '1_ZH' is not a test log of dataset 'g1'"),
])
def test_a_config_mistake_stops_the_run_before_any_job_and_keeps_every_result(
        project, override, message):
    """The probes of issue 21: each used to pass start-up, fail inside its job and leave the
    stage's earlier outputs deleted. Now the run is refused at parse time, nothing runs, and
    every earlier output is still there."""
    (project / "bad.yaml").write_text(yaml.safe_dump(override))
    kept = sorted((project / "results/consistent/closed_loop").rglob("*"))
    result = subprocess.run(["snakemake", "--cores", "1", "--configfile", "bad.yaml"],
                            cwd=project, capture_output=True, text=True)
    assert result.returncode != 0
    assert message in result.stdout + result.stderr
    assert "Select jobs to execute" not in result.stdout + result.stderr
    assert kept and sorted((project / "results/consistent/closed_loop").rglob("*")) == kept


def test_a_deleted_monte_carlo_batch_folder_is_planned_again_and_verify_names_it(
        project, monkeypatch):
    """Issue 21: a batch folder removed after a complete run went unnoticed, so its seeds could
    no longer be rerun. Every batch is a final target: ``snakemake -n`` plans it again, and
    the collection after it; ``provenance verify`` names its files from the DAG's list of
    expected outputs (no remaining manifest needs to mention them)."""
    snakemake(project, "--force", "results/outputs.json")   # the list itself, not a placeholder
    cells = project / "results/consistent/safety/stress_braking/batches"
    batches = sorted(cells.glob("*/batch0"))
    assert batches
    deleted = sorted(str(path.relative_to(project)) for path in batches[0].iterdir())
    shutil.rmtree(batches[0])
    jobs = planned_jobs(project)
    assert jobs["simulate_safety_batch"] == 1 and jobs["tabulate_safety"] == 1
    monkeypatch.chdir(project)
    missing = [line for line in verify_expected_outputs(["results"])
               if line.endswith("is missing (snakemake rebuilds it)")]
    assert missing == [f"results/outputs.json: expected output {path} is missing (snakemake "
                       "rebuilds it)" for path in deleted]
