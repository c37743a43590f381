"""Runs in lockstep (mixedplatoon.core.lockstep): answers in order, rounds batched, errors
raised."""

from __future__ import annotations

import pytest

from mixedplatoon.core.lockstep import Lockstep


def test_runs_get_their_own_answers_one_round_per_request_of_the_longest():
    batches = []

    def double(requests):
        batches.append(len(requests))
        return [2 * x for (x,) in requests]

    lockstep = Lockstep(double)

    def task(key, n):
        ask = lockstep.evaluator(key)
        return [ask(10 * key + i) for i in range(n)]

    results = lockstep.run([lambda: task(0, 3), lambda: task(1, 1), lambda: task(2, 2)])
    assert results == [[0, 2, 4], [20], [40, 42]]
    assert batches == [3, 2, 1]         # every run still going, in each round
    assert lockstep.rounds == 3


def test_a_failing_run_raises_its_error_and_does_not_hold_up_the_others():
    lockstep = Lockstep(lambda requests: [x for (x,) in requests])
    ask0, ask1 = lockstep.evaluator(0), lockstep.evaluator(1)

    def failing():
        ask0(1)
        raise RuntimeError("run 0 failed")

    with pytest.raises(RuntimeError, match="run 0 failed"):
        lockstep.run([failing, lambda: [ask1(i) for i in range(4)]])


def test_an_error_of_the_batch_evaluation_ends_every_run_of_its_round():
    def failing(requests):
        raise ValueError(f"batch of {len(requests)}")

    import threading
    import time

    threads = threading.active_count()
    lockstep = Lockstep(failing)
    asks = [lockstep.evaluator(i) for i in range(3)]
    with pytest.raises(ValueError, match="batch of 3"):
        lockstep.run([lambda ask=ask: ask(1) for ask in asks])
    deadline = time.monotonic() + 5.0
    while threading.active_count() > threads and time.monotonic() < deadline:
        time.sleep(0.01)
    assert threading.active_count() == threads      # no run left waiting for its answer
