"""The artifact layout (mixedplatoon.core.layout): one spelling of every path under results/.

The rules ask it for their paths, with Snakemake wildcards left in (str roots); the checks and
the report read through it (Path roots). A file name of the contract written anywhere else in
the package is a second spelling, which the last test names.
"""

from __future__ import annotations

import ast
import re
from pathlib import Path

from mixedplatoon.core.layout import (
    ResultsLayout,
    RunLayout,
    SafetyLayout,
    VariantLayout,
    results_root,
    variant_layout,
)

PACKAGE = Path(__file__).resolve().parents[1] / "src" / "mixedplatoon"


def test_paths_keep_the_type_of_their_root():
    rule = variant_layout("results", "{variant}")
    assert rule.arx_json == "results/{variant}/identify/arx.json"
    assert rule.split("{split}").gp_npz("sparse") == \
        "results/{variant}/generalisation/{split}/gp/sparse.npz"
    stage = VariantLayout(Path("results/consistent"))
    assert stage.safety_csv == Path("results/consistent/tables/safety.csv")
    assert isinstance(stage.split("lodo_YN"), RunLayout)
    assert isinstance(stage.safety, SafetyLayout)


def test_the_contract_paths_of_design_md():
    # DESIGN.md section 3's names, spelled out once here so a change of the layout is seen
    v = ResultsLayout("results").variant("reference")
    assert [v.tf_json, v.arx_rmse_csv, v.gp_training_json, v.rmse_csv, v.gp_timing_csv,
            v.closed_loop_trace("emergency_braking", "gpmpc"), v.closed_loop_csv,
            v.scaling_csv, v.plant_calibration_json] == [
        "results/reference/identify/tf.json", "results/reference/identify/arx_rmse.csv",
        "results/reference/gp/training.json", "results/reference/tables/rmse.csv",
        "results/reference/tables/gp_timing.csv",
        "results/reference/closed_loop/emergency_braking/gpmpc.csv",
        "results/reference/tables/closed_loop.csv", "results/reference/tables/scaling.csv",
        "results/reference/published/plant_calibration.json"]
    assert v.safety.batch_file("stress_braking", "gpmpc_gp_sample_p0.95", 3, "rows.csv") == \
        "results/reference/safety/stress_braking/batches/gpmpc_gp_sample_p0.95/batch3/rows.csv"
    assert ResultsLayout("results/smoke").checks_json == "results/smoke/checks.json"


def test_results_root_per_preset_and_dataset():
    assert results_root() == "results"
    assert results_root("smoke") == "results/smoke"
    assert results_root(None, "mine") == "results/mine"
    assert results_root("smoke", "mine") == "results/smoke/mine"


#: File names of the artifact contract; written anywhere in the package but the layout (and
#: the logs' own module for the dataset's files), they are a second spelling.
CONTRACT_NAMES = re.compile(
    r"(^|/)(tf\.json|arx\.json|arx_rmse\.csv|(exact|sparse|residuals)\.npz|training\.json"
    r"|rmse\.csv|gp_timing\.csv|closed_loop(_sensitivity)?\.csv|scaling\.csv|safety\.csv"
    r"|generalisation\.csv|findings\.json|throughput\.json|rows\.csv|run\.json|human\.(npz|json)"
    r"|plant_calibration\.json|checks\.json|summary\.md|outputs\.json|manifest\.json"
    r"|mpc_solver_benchmark\.csv|published_comparison\.csv|dataset\.json)$")
OWNERS = {"layout": "results/", "logs": "the dataset's description"}


def contract_literals(path: Path) -> list[str]:
    """``file:line: 'literal'`` of every string constant (docstrings aside) naming a file of
    the contract."""
    tree = ast.parse(path.read_text())
    docstrings = {id(node.body[0].value) for node in ast.walk(tree)
                  if isinstance(node, (ast.Module, ast.ClassDef, ast.FunctionDef))
                  and ast.get_docstring(node, clean=False) is not None}
    return [f"{path.name}:{node.lineno}: {node.value!r}" for node in ast.walk(tree)
            if isinstance(node, ast.Constant) and isinstance(node.value, str)
            and id(node) not in docstrings and CONTRACT_NAMES.search(node.value)]


def test_no_artifact_file_name_outside_the_layout():
    found = [hit for path in sorted(PACKAGE.glob("*/*.py")) if path.stem not in OWNERS
             for hit in contract_literals(path)]
    assert found == []


def test_a_second_spelling_is_named(tmp_path):
    module = tmp_path / "stage.py"
    module.write_text('"""Doc: writes arx.json."""\nPATH = "identify/arx.json"\n')
    assert contract_literals(module) == ["stage.py:2: 'identify/arx.json'"]
