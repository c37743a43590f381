"""Soak runs of the dual active-set QP solver (issue 22): the families of
tests/test_qp_properties.py drawn at the issue's sizes, judged by the same verdict (KKT
certificate and the reference solvers), with the issue's criteria per family: no wrong answer,
no false "infeasible", at most 1 % of the feasible problems failed with another status.

``python -m pytest -m soak`` runs the CI soak (.ci/run): the first block of the random family
(100 draws, n 1-400), the 60 hand-built cases and 4 random MPC states per cell, judged against
PIQP. ``MIXEDPLATOON_SOAK=long`` runs the long soak: four blocks (400 draws, the first one the
CI soak's), the hand-built cases, 8 MPC states per cell, judged against PIQP and Clarabel
(where it is installed). The problems are solved by ``MIXEDPLATOON_SOAK_WORKERS`` forked
processes (default 2), in a fixed order of fixed seeds: the counts do not depend on them.
"""

from __future__ import annotations

import collections
import multiprocessing
import os

import numpy as np
import pytest

from test_qp_properties import (
    MPC_CELLS,
    Shape,
    das_solve,
    flat_qp,
    mpc_cells,  # noqa: F401  (the fixture)
    mpc_qp,
    one_blas_thread,  # noqa: F401  (the fixture)
    piqp_solve,
    random_qp,
    random_state,
    reference_solutions,
    verdict,
)

pytestmark = pytest.mark.soak

#: The long soak (MIXEDPLATOON_SOAK=long) or the CI soak.
LONG = os.environ.get("MIXEDPLATOON_SOAK", "") == "long"
#: Blocks of 100 random draws (the CI soak's block is the long soak's first).
RANDOM_BLOCKS = 4 if LONG else 1
#: Random states per MPC cell.
MPC_SOAK_STATES = 8 if LONG else 4
#: Processes that solve the problems (forked: each inherits the parent's one BLAS thread).
WORKERS = int(os.environ.get("MIXEDPLATOON_SOAK_WORKERS", "2"))


def references(qp: dict) -> list[tuple[str, np.ndarray]]:
    """PIQP's answer (the CI soak), or PIQP's and Clarabel's (the long soak)."""
    if LONG:
        return reference_solutions(qp)
    x = piqp_solve(qp)
    return [] if x is None else [("PIQP", x)]


def judge(case: tuple) -> str:
    """One case ``(label, problem, feasible, options)``: its verdict, ``label: verdict`` where
    it is not ok."""
    label, qp, feasible, options = case
    outcome = verdict(qp, das_solve(qp, **options), references(qp), feasible)
    return outcome if outcome == "ok" else f"{label}: {outcome}"


def judge_all(cases) -> tuple[collections.Counter, list[str]]:
    """The verdicts of ``cases`` (in order; by :data:`WORKERS` processes): counts by kind and
    the non-ok ones."""
    cases = list(cases)
    if WORKERS > 1 and len(cases) > 1:
        with multiprocessing.get_context("fork").Pool(WORKERS) as pool:
            outcomes = pool.map(judge, cases, chunksize=1)
    else:
        outcomes = [judge(case) for case in cases]
    details = [o for o in outcomes if o != "ok"]
    kinds = [o if o == "ok" else o.split(": ", 1)[1].split(":")[0] for o in outcomes]
    return collections.Counter(kinds), details


def soak_counts(outcomes: collections.Counter) -> tuple[int, int, int]:
    """(feasible problems, wrong or false-infeasible answers, other failures)."""
    bad = sum(v for k, v in outcomes.items() if k.startswith("wrong") or k == "false infeasible")
    failed = sum(v for k, v in outcomes.items() if k.startswith("failed"))
    feasible = sum(v for k, v in outcomes.items() if k != "unknown")
    return feasible, bad, failed


def assert_soak(family: str, outcomes: collections.Counter, details: list[str]) -> None:
    """The issue's criteria on one family: no wrong answer, no false infeasible, at most 1 %
    of the feasible problems failed with another status (``details``: the non-ok ones)."""
    feasible, bad, failed = soak_counts(outcomes)
    print(f"\nsoak {family}: {feasible} feasible, {bad} wrong or false infeasible, {failed} "
          f"other failures: {dict(outcomes)}")
    for line in details:
        print(f"  {line}")
    assert bad == 0, outcomes
    assert failed <= 0.01 * feasible, outcomes


def random_cases(block: int):
    """Block ``block`` of the random family: 100 QPs (n 1-400, condition numbers up to 1e8,
    degenerate, scaled, slack-patterned; feasible by construction), default iteration limit."""
    rng = np.random.default_rng(1000 + block)
    for i in range(100):
        n = int(rng.integers(1, 401))
        m = int(rng.integers(0, 2 * n + 2))
        shape = Shape(n, int(rng.integers(0, max(1, n // 3) + 1)) if n > 1 else 0, m,
                      float(rng.uniform(0, 8)),
                      int(rng.integers(0, min(m, 20) + 1)) if rng.random() < 0.4 else 0,
                      bool(rng.random() < 0.3), float(rng.choice([0.0, 2.0, 4.0])),
                      float(rng.choice([1e-8, 1e-2, 1.0, 1e2])))
        seed = int(rng.integers(2**32))
        yield f"block {block} #{i} {shape} seed {seed}", random_qp(shape, seed), True, {}


def test_soak_random_qps_up_to_400_variables():
    """:data:`RANDOM_BLOCKS` blocks of 100 random QPs (counts per block printed; the criteria
    hold for the family)."""
    outcomes, details = collections.Counter(), []
    for block in range(RANDOM_BLOCKS):
        block_outcomes, block_details = judge_all(random_cases(block))
        print(f"\nsoak random block {block}: {dict(block_outcomes)}")
        outcomes.update(block_outcomes)
        details += block_details
    assert_soak("random n 1-400", outcomes, details)


def hand_built_cases():
    """Ten of each hand-built case of the issue, with new draws (feasible by construction):
    flat directions, tiny slack curvature, rows scaled 1e+-4, a stiff cost with a tiny row,
    slacks with negative costs."""
    for seed in range(100, 110):
        for curvature in (1e-9, 1e-12):
            yield f"flat {curvature} seed {seed}", flat_qp(curvature, seed), True, {}
        shape = Shape(int(seed % 37 + 2), 1, 20, 2.0, 10, False, 0.0, 1e-8)
        yield f"tiny slack curvature seed {seed}", random_qp(shape, seed), True, {}
        qp = random_qp(Shape(int(seed % 37 + 2), 1, 30, 1.0, 0, False, 4.0, 1.0), seed)
        yield f"rows scaled 1e+-4 seed {seed}", qp, True, {}
        rng = np.random.default_rng(seed)
        stiff, a = 10.0 ** rng.uniform(3, 7), 10.0 ** rng.uniform(-6, -2)
        qp = {"H": np.array([[stiff]]), "A": np.zeros((0, 1)), "G": np.array([[a]]),
              "c": rng.normal(size=1), "b": np.zeros(0), "h_l": np.array([a]),
              "h_u": np.array([np.inf]), "x_l": np.array([-np.inf]), "x_u": np.array([np.inf])}
        yield f"stiff cost {stiff:.1e}, tiny row {a:.1e}", qp, True, {}
        shape = Shape(int(seed % 13 + 1), 0, int(seed % 5 + 1), 2.0, int(seed % 5 + 1), False,
                      0.0, 1.0)
        qp = random_qp(shape, seed)
        qp["c"] = qp["c"].copy()
        qp["c"][-shape.slacks:] = -np.abs(qp["c"][-shape.slacks:])    # slacks paid to grow
        yield f"negative slack costs seed {seed}", qp, True, {}


def test_soak_hand_built_cases():
    outcomes, details = judge_all(hand_built_cases())
    assert_soak("hand-built", outcomes, details)


@pytest.mark.parametrize("cell", MPC_CELLS)
def test_soak_random_mpc_states(mpc_cells, cell):  # noqa: F811  (the fixture)
    """Random states far from the closed loop's (gaps moved by up to 10 m, velocities by
    several m/s: hundreds of active constraints), with the solver's default iteration
    limit."""
    controller, steps = mpc_cells[cell]
    options = dict(controller.settings.solver_options)
    options.pop("max_iter", None)
    rng = np.random.default_rng(100 + cell[0])
    cases = []
    for k in range(MPC_SOAK_STATES):
        state, gp = random_state(steps[rng.integers(len(steps))], rng, cell[1], spread=5.0)
        cases.append((f"state {k}", mpc_qp(controller, state, gp), None, options))
    outcomes, details = judge_all(cases)
    assert_soak(f"MPC {cell[0]}x{cell[1]}", outcomes, details)
