"""The package's layers: each module belongs to one, and imports only from its own or lower ones.

The layers follow the DAG (docs/layout.md, "Layers"): the shared records at the bottom, then the
driver data, the models fitted on it, the controllers, the simulated platoon, the studies that
run the stages, and the report and checks on top. A new module must be given its layer here;
an import that runs up a layer (a model that reads a study's code, a controller that knows the
report) fails this test, naming the file and the line.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "src" / "mixedplatoon"

#: Layer -> modules, from the bottom up.
LAYERS: dict[str, tuple[str, ...]] = {
    "core": ("contract", "layout", "config", "provenance", "artifacts", "speed_index", "plotting",
             "casadi_util", "kernels", "lockstep"),
    "data": ("logs", "ingest", "splits", "profiles"),
    "models": ("scoring", "arx", "identify", "gp", "gp_stage", "gp_settings", "gp_data",
               "gp_exact", "gp_sparse", "gp_reference", "gp_export", "gp_predict",
               "constant_mean_gp", "car_following", "car_following_fit", "car_following_stage",
               "conformal", "evaluate", "evaluate_following"),
    "control": ("mpc", "mpc_problem", "mpc_records", "mpc_lanes", "qp_condensed", "qp_sparse",
                "qp_native", "qp_active_set", "qp_active_set_form", "qp_active_set_schur",
                "qp_active_set_iterations", "qp_active_set_refine", "qp_active_set_phase_one",
                "hv_predictor"),
    "sim": ("platoon", "human", "idm_human", "sumo_human", "simulation", "metrics", "timing",
            "mc_loop"),
    "studies": ("closed_loop", "closed_loop_tables", "closed_loop_plots", "bench_mpc",
                "sensitivity", "scaling", "calibration", "calibrate_plant",
                "published_comparison", "generalisation", "monte_carlo", "mc_cells",
                "mc_humans", "mc_residuals", "safety", "safety_findings", "sumo_check",
                "prediction_errors", "prediction_coverage", "conformal_calibration",
                "conformal_adaptive", "jstep_gp"),
    "report": ("config_checks", "bands", "checks", "report", "report_format", "report_models",
               "report_control", "report_published", "report_findings", "report_variants",
               "report_timing", "report_sumo",
               "checks_prediction", "checks_io", "checks_baselines"),
}
LEVEL = {module: level for level, modules in enumerate(LAYERS.values()) for module in modules}
NAMES = list(LAYERS)


def package_modules() -> list[str]:
    return sorted(p.stem for p in PACKAGE.glob("*.py") if p.stem != "__init__")


def package_imports(path: Path) -> list[tuple[str, int]]:
    """``(module, line)`` of every import of a ``mixedplatoon`` module in ``path``, at any
    depth (a function-level import counts as much as one at the top)."""
    found = []
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        if isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            head, _, rest = node.module.partition(".")
            if head != "mixedplatoon":
                continue
            names = [rest.split(".")[0]] if rest else [a.name for a in node.names]
            found += [(name, node.lineno) for name in names]
        elif isinstance(node, ast.Import):
            found += [(a.name.split(".")[1], node.lineno) for a in node.names
                      if a.name.startswith("mixedplatoon.")]
    return found


def upward_imports(level: dict[str, int]) -> list[str]:
    """Every import from a higher layer than the importing module's, as a sentence."""
    problems = []
    for module in (m for m in package_modules() if m in level):   # unmapped: the test above
        for imported, line in package_imports(PACKAGE / f"{module}.py"):
            if imported in level and level[imported] > level[module]:
                problems.append(f"src/mixedplatoon/{module}.py:{line} ({NAMES[level[module]]}) "
                                f"imports {imported} ({NAMES[level[imported]]}), a higher layer")
    return problems


def test_every_module_has_one_layer():
    listed = [m for modules in LAYERS.values() for m in modules]
    assert len(listed) == len(set(listed)), "a module is in two layers"
    assert sorted(set(package_modules()) - set(listed)) == [], \
        "give the new module its layer in tests/test_layers.py (and docs/layout.md)"
    assert sorted(set(listed) - set(package_modules())) == [], "a listed module is gone"


def test_imports_only_go_down():
    assert upward_imports(LEVEL) == []


def test_an_upward_import_is_named():
    # the guard itself: lift `scoring` to the top and the models' imports of it run upward
    lifted = {**LEVEL, "scoring": len(NAMES) - 1}
    problems = upward_imports(lifted)
    assert any(p.startswith("src/mixedplatoon/identify.py:") and "imports scoring (report)" in p
               for p in problems), problems


@pytest.mark.parametrize("module", ["config", "contract", "artifacts"])
def test_core_modules_import_no_stage(module):
    assert all(LEVEL[imported] == 0 for imported, _ in package_imports(PACKAGE / f"{module}.py")
               if imported in LEVEL)
