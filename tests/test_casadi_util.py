"""CasADi helpers: the JIT writes its temporary files outside the working directory."""

from __future__ import annotations

import os

import casadi as ca

from mixedplatoon.core.casadi_util import jit_compiled, jit_work_dir


def test_jit_files_never_land_in_the_working_directory(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    x = ca.SX.sym("x")
    compiled, kind = jit_compiled(ca.Function("square", [x], [x**2, x], ["x"], ["y", "x_out"]))
    assert float(compiled(3.0)[0]) == 9.0
    assert os.listdir(tmp_path) == [], kind
    assert not jit_work_dir().startswith(str(tmp_path))
