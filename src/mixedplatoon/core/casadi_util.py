"""CasADi helpers the controllers share: Functions bound to numpy arrays, and JIT compilation."""

from __future__ import annotations

import dataclasses
import functools
import os
import tempfile
from collections.abc import Mapping

import casadi as ca
import numpy as np


@dataclasses.dataclass(frozen=True, eq=False)
class Bound:
    """A CasADi Function with its inputs and outputs bound to numpy arrays.

    Calling it evaluates the Function in place through ``Function.buffer()``: no conversions,
    a fraction of a microsecond of overhead. Arrays hold CasADi's column-major data; pass
    ``args``/``res`` views to share memory between Functions (e.g. the GP writing straight into
    the solver's parameter vector).
    """

    function: ca.Function
    args: dict
    res: dict
    buffer: object
    evaluate: object

    @classmethod
    def bind(cls, function: ca.Function, args: Mapping[str, np.ndarray] | None = None,
             res: Mapping[str, np.ndarray] | None = None) -> Bound:
        buffer, evaluate = function.buffer()
        bound_args, bound_res = {}, {}
        for kind, names, sizes, given, out, setter in (
            ("input", function.name_in(), [function.numel_in(i) for i in range(function.n_in())],
             args or {}, bound_args, buffer.set_arg),
            ("output", function.name_out(),
             [function.numel_out(i) for i in range(function.n_out())], res or {}, bound_res,
             buffer.set_res),
        ):
            for i, (name, size) in enumerate(zip(names, sizes)):
                array = bindable_array(given.get(name), size, f"{function.name()} {kind} {name!r}")
                setter(i, memoryview(array.reshape(-1)))
                out[name] = array
        return cls(function, bound_args, bound_res, buffer, evaluate)

    def __call__(self) -> None:
        self.evaluate()

    def stats(self) -> dict:
        return self.buffer.stats()


def bindable_array(array: np.ndarray | None, size: int, what: str) -> np.ndarray:
    """``array`` checked to be a contiguous float64 array of ``size`` values (zeros when None),
    so a solver or Function can read and write it in place; ``what`` names it in the error."""
    if array is None:
        return np.zeros(size)
    if array.size != size or array.dtype != np.float64 or not array.flags.c_contiguous:
        raise ValueError(f"{what}: expected a contiguous float64 array of {size} values, got "
                         f"{array.shape} {array.dtype}")
    return array


#: Compiler flags tried in turn by :func:`jit_compiled`; the code runs on the machine that
#: compiles it, so it may use that machine's instruction set.
JIT_FLAG_SETS = (("-O3", "-march=native"), ("-O2",))


@functools.cache
def jit_work_dir() -> str:
    """The folder of CasADi's JIT files (``jit_tmp*.c``, the compiler's objects and libraries,
    each with a random suffix): ``mixedplatoon_jit`` in the system's temporary directory.
    CasADi writes them into the working directory otherwise, the repository root, where a
    killed job left them behind; it removes its own files when a function is freed."""
    path = os.path.join(tempfile.gettempdir(), "mixedplatoon_jit")
    os.makedirs(path, exist_ok=True)
    ca.GlobalOptions.setTempWorkDir(path + os.sep)
    return path


def jit_compiled(function: ca.Function) -> tuple[ca.Function, str]:
    """``function`` compiled to C by CasADi's JIT (the system C compiler), or, when that is not
    possible, ``function`` itself; with ``"jit"`` or ``"interpreted (<why>)"``.

    The function is compiled as it is, not expanded to scalar operations: expanded, the GP's
    serial map over the N+1 points (:func:`mixedplatoon.models.gp_predict.gp_batch_function`) is
    unrolled into straight-line code N+1 times as long, which is faster in a hot benchmark loop
    but, run once per control step with the caches cold, measured about 3x slower than the
    compiled loop.
    """
    jit_work_dir()
    inputs = [ca.MX.sym(function.name_in(i), function.sparsity_in(i))
              for i in range(function.n_in())]
    reason = "compilation failed"
    for flags in JIT_FLAG_SETS:
        try:
            compiled = ca.Function(f"{function.name()}_jit", inputs, function(*inputs),
                                   function.name_in(), function.name_out(),
                                   {"jit": True, "compiler": "shell", "jit_temp_suffix": True,
                                    "jit_options": {"flags": list(flags), "verbose": False}})
            compiled(*[np.zeros(function.sparsity_in(i).shape)
                       for i in range(function.n_in())])
        except RuntimeError as err:
            reason = (str(err).strip().splitlines() or [reason])[-1][:120]
            continue
        return compiled, "jit"
    return function, f"interpreted (JIT unavailable: {reason})"

