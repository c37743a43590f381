"""The package's layers: each module lives in the folder of its layer, and imports only from its
own or lower layers.

The layers follow the DAG (docs/layout.md, "Layers"): the shared records at the bottom, then the
driver data, the models fitted on it, the controllers, the simulated platoon, the studies that
run the stages, and the report and checks on top. A new module goes into its layer's folder
(``src/mixedplatoon/<layer>/``); a new folder must be given its place in :data:`LAYERS`; an
import that runs up a layer (a model that reads a study's code, a controller that knows the
report) fails this test, naming the file and the line.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "src" / "mixedplatoon"

#: The layers' folders, from the bottom up.
LAYERS = ("core", "data", "models", "control", "sim", "studies", "report")
#: Modules beside ``__init__.py``: command names a contract fixes (DESIGN.md's gate), each an
#: alias of a layer's module and nothing else.
ALIASES = {"checks": "mixedplatoon.report.checks"}


def module_files() -> dict[str, Path]:
    """Module name -> source file, for every module of the layers' folders."""
    return {p.stem: p for p in sorted(PACKAGE.glob("*/*.py")) if p.stem != "__init__"}


#: Module -> its layer's place in :data:`LAYERS`.
LEVEL = {path.stem: LAYERS.index(path.parent.name) for path in module_files().values()
         if path.parent.name in LAYERS}


def test_every_module_is_in_a_layer_folder():
    assert sorted(p.stem for p in PACKAGE.glob("*.py")) == sorted(["__init__", *ALIASES]), \
        "a module beside __init__.py: move it into its layer's folder"
    folders = sorted(p.name for p in PACKAGE.iterdir() if p.is_dir() and p.name != "__pycache__")
    assert folders == sorted(LAYERS), "give a new folder its place in tests/test_layers.py LAYERS"
    assert all((PACKAGE / layer / "__init__.py").is_file() for layer in LAYERS)
    stems = [p.stem for p in PACKAGE.glob("*/*.py") if p.stem != "__init__"]
    assert len(stems) == len(set(stems)), \
        "a module name in two layers (the rules find a module's code by its name)"


def test_an_alias_only_imports_its_module():
    for alias, target in ALIASES.items():
        tree = ast.parse((PACKAGE / f"{alias}.py").read_text())
        imported = {node.module for node in ast.walk(tree) if isinstance(node, ast.ImportFrom)}
        defined = [node for node in tree.body if isinstance(node, (ast.FunctionDef, ast.ClassDef))]
        assert imported == {target} and defined == [], alias


def package_imports(path: Path) -> list[tuple[str, int]]:
    """``(module, line)`` of every import of a ``mixedplatoon`` module in ``path``, at any
    depth (a function-level import counts as much as one at the top)."""
    found = []
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        if isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            parts = node.module.split(".")
            if parts[0] != "mixedplatoon":
                continue
            names = parts[2:3] if len(parts) > 2 else [a.name for a in node.names]
            found += [(name, node.lineno) for name in names]
        elif isinstance(node, ast.Import):
            found += [(a.name.split(".")[2], node.lineno) for a in node.names
                      if a.name.startswith("mixedplatoon.") and a.name.count(".") >= 2]
    return found


def upward_imports(level: dict[str, int]) -> list[str]:
    """Every import from a higher layer than the importing module's, as a sentence."""
    problems = []
    for module, path in module_files().items():
        for imported, line in package_imports(path):
            if imported in level and level[imported] > level[module]:
                problems.append(f"{path.relative_to(PACKAGE.parents[1])}:{line} "
                                f"({LAYERS[level[module]]}) imports {imported} "
                                f"({LAYERS[level[imported]]}), a higher layer")
    return problems


def test_imports_only_go_down():
    assert upward_imports(LEVEL) == []


def test_an_upward_import_is_named():
    # the guard itself: lift `scoring` to the top and the models' imports of it run upward
    lifted = {**LEVEL, "scoring": len(LAYERS) - 1}
    problems = upward_imports(lifted)
    assert any(p.startswith("src/mixedplatoon/models/identify.py:")
               and "imports scoring (report)" in p for p in problems), problems


@pytest.mark.parametrize("module", ["config", "contract", "artifacts"])
def test_core_modules_import_no_stage(module):
    assert all(LEVEL[imported] == 0 for imported, _ in package_imports(module_files()[module])
               if imported in LEVEL)
