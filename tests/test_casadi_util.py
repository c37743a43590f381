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


def test_a_compiled_library_is_cached_and_computes_what_casadis_own_jit_does(tmp_path,
                                                                              monkeypatch):
    import subprocess

    import numpy as np

    import mixedplatoon.core.casadi_util as cu

    cache = tmp_path / "cache"
    cache.mkdir()
    monkeypatch.setattr(cu, "jit_cache_dir", lambda: str(cache))
    x, y = ca.MX.sym("x", 8), ca.MX.sym("y", 8)
    f = ca.Function("fma_like", [x, y], [x * y + ca.sin(x) * ca.exp(y / 3)], ["x", "y"], ["z"])
    compiled, kind = jit_compiled(f)
    assert kind == "jit" and len(list(cache.glob("fma_like_jit_*.so"))) == 1
    inputs = [ca.MX.sym("x", 8), ca.MX.sym("y", 8)]
    casadi_jit = ca.Function("fma_like_jit", inputs, f.call(inputs), ["x", "y"], ["z"], {
        "jit": True, "compiler": "shell", "jit_temp_suffix": True,
        "jit_options": {"flags": list(cu.JIT_FLAG_SETS[0]), "verbose": False}})
    rng = np.random.default_rng(0)
    for _ in range(20):
        a, b = rng.normal(size=8), rng.normal(size=8)
        assert np.array_equal(np.asarray(compiled(a, b)), np.asarray(casadi_jit(a, b)))

    def no_compiler(*args, **kwargs):
        raise AssertionError(f"compiled again: {args[0]}")

    monkeypatch.setattr(subprocess, "run", no_compiler)
    again, kind = jit_compiled(f)
    assert kind == "jit"
    assert float(again(np.ones(8), np.zeros(8))[0]) == np.sin(1.0)
