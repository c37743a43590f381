"""CasADi helpers the controllers share: Functions bound to numpy arrays, and JIT compilation."""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import os
import platform
import subprocess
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


#: The C compiler of :func:`jit_compiled` (CasADi's shell compiler's default).
JIT_COMPILER = "gcc"


def jit_cache_dir() -> str:
    """The folder of :func:`jit_compiled`'s compiled libraries (``cache`` in
    :func:`jit_work_dir`): one file per (C code, flags, CasADi version, host), so a job whose
    function another job compiled loads it instead of compiling. Deleting it is safe."""
    path = os.path.join(jit_work_dir(), "cache")
    os.makedirs(path, exist_ok=True)
    return path


def jit_library(function: ca.Function, flags: tuple[str, ...]) -> str:
    """The shared library of ``function``'s generated C code compiled with ``flags`` (as
    CasADi's JIT compiles it: ``gcc <flags> -fPIC -c``, then ``gcc -shared``), from
    :func:`jit_cache_dir`, compiled there first if absent (written under a temporary name and
    renamed, so jobs side by side never load half a file). Raises ``RuntimeError`` when the
    compiler fails."""
    generator = ca.CodeGenerator(f"{function.name()}.c")
    generator.add(function)
    source = generator.dump()
    key = hashlib.sha256("\0".join([source, JIT_COMPILER, *flags, ca.__version__,
                                     platform.node(), platform.machine()]).encode())
    library = os.path.join(jit_cache_dir(), f"{function.name()}_{key.hexdigest()[:32]}.so")
    if os.path.exists(library):
        return library
    with tempfile.TemporaryDirectory(dir=jit_cache_dir()) as work:
        c_file, obj, lib = (os.path.join(work, f"f.{ext}") for ext in ("c", "o", "so"))
        with open(c_file, "w") as handle:
            handle.write(source)
        for command in ([JIT_COMPILER, *flags, "-fPIC", "-c", c_file, "-o", obj],
                        [JIT_COMPILER, obj, "-o", lib, "-shared"]):
            try:
                done = subprocess.run(command, capture_output=True, text=True)
            except OSError as err:
                raise RuntimeError(f"{JIT_COMPILER}: {err}") from None
            if done.returncode:
                raise RuntimeError(f"{' '.join(command[:3])}: {done.stderr.strip()[-200:]}")
        os.replace(lib, library)
    return library


def jit_compiled(function: ca.Function) -> tuple[ca.Function, str]:
    """``function`` compiled to C (the system C compiler, the code CasADi's JIT would
    compile), or, when that is not possible, ``function`` itself; with ``"jit"`` or
    ``"interpreted (<why>)"``. The library comes from :func:`jit_library`'s cache when a job
    compiled the same code before (a Monte Carlo batch's or a closed loop's controller: about
    0.5 s of compiler a job).

    The function is compiled as it is, not expanded to scalar operations: expanded, the GP's
    serial map over the N+1 points (:func:`mixedplatoon.models.gp_predict.gp_batch_function`) is
    unrolled into straight-line code N+1 times as long, which is faster in a hot benchmark loop
    but, run once per control step with the caches cold, measured about 3x slower than the
    compiled loop.
    """
    inputs = [ca.MX.sym(function.name_in(i), function.sparsity_in(i))
              for i in range(function.n_in())]
    wrapped = ca.Function(f"{function.name()}_jit", inputs, function.call(inputs),
                          function.name_in(), function.name_out())
    reason = "compilation failed"
    for flags in JIT_FLAG_SETS:
        try:
            compiled = ca.external(wrapped.name(), jit_library(wrapped, flags))
            compiled(*[np.zeros(function.sparsity_in(i).shape)
                       for i in range(function.n_in())])
        except RuntimeError as err:
            reason = (str(err).strip().splitlines() or [reason])[-1][:120]
            continue
        return compiled, "jit"
    return function, f"interpreted (JIT unavailable: {reason})"
