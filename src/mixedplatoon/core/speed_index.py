"""The machine-speed index: a fixed small Python + numpy kernel, timed inside a timed job.

Wall-clock figures differ by 4x per core between machines and drift within one. A timed job
measures :func:`measure` beside its own figures, so that

* a figure can be divided by ``kernel_s`` (the kernel's median seconds on the same machine, in
  the same job) to give a figure in *kernel units* that two machines can compare, and
* the summary prints the index of every timed job, so that two runs' absolute times can be
  set side by side.

The kernel is what the project's inner loops do: a pure-Python loop of scalar float arithmetic
(the closed loop's per-step bookkeeping) and small numpy array operations (a 2-AV MPC step's
vectors). It allocates nothing that grows, reads no file and is the same on every machine; only
its time differs. ``speed`` is ``REFERENCE_KERNEL_S / kernel_s``: 1.0 on the machine the
reference was measured on, 0.25 on one four times slower.
"""

from __future__ import annotations

import gc
import time

import numpy as np

#: Python-loop iterations and numpy calls of one kernel run.
PYTHON_ITERATIONS = 200_000
NUMPY_CALLS = 20_000
#: Timed repeats; the index is their median.
REPEATS = 5
#: The kernel's median seconds on the machine the README's numbers come from (2 shared cores,
#: CI, December 2026): the unit of ``speed``.
REFERENCE_KERNEL_S = 0.05


def _kernel() -> float:
    """One run of the kernel; returns a value so nothing is optimised away."""
    total, x = 0.0, 1.0
    for i in range(PYTHON_ITERATIONS):
        x = 0.5 * x + 0.25 * (i & 7)
        total += x
    a = np.arange(8.0)
    b = np.ones(8)
    for _ in range(NUMPY_CALLS):
        b = 0.5 * b + a
    return total + float(b.sum())


def measure(repeats: int = REPEATS) -> dict[str, float | int]:
    """Time the kernel ``repeats`` times (after one untimed run) with the cyclic GC paused.

    Returns
    -------
    dict
        ``kernel_s`` (median seconds of one run), ``kernel_min_s``, ``kernel_max_s``,
        ``speed`` (``REFERENCE_KERNEL_S / kernel_s``) and ``repeats``.
    """
    if repeats < 1:
        raise ValueError(f"speed index: repeats {repeats}; expected at least 1")
    _kernel()
    times = []
    gc_was_enabled = gc.isenabled()
    gc.disable()
    try:
        for _ in range(repeats):
            started = time.perf_counter()
            _kernel()
            times.append(time.perf_counter() - started)
    finally:
        if gc_was_enabled:
            gc.enable()
    kernel_s = float(np.median(times))
    return {"kernel_s": kernel_s, "kernel_min_s": float(min(times)),
            "kernel_max_s": float(max(times)), "speed": REFERENCE_KERNEL_S / kernel_s,
            "repeats": int(repeats)}
