"""Blocking solvers run side by side, their evaluation requests answered in batches.

An optimiser such as ``scipy.optimize.least_squares`` asks for one evaluation at a time and
waits for it. When an evaluation costs the same for one lane as for many (a time-stepped
numpy simulation: the cost is per step), several independent runs are cheaper together:
:class:`Lockstep` runs each in its own thread and, once every run still going has asked,
answers all their requests with one call of ``evaluate_batch`` (a round). A run's answers
are the same as alone as long as ``evaluate_batch`` computes every request on its own (no
reduction across requests), so the results do not depend on the threads' timing.
"""

from __future__ import annotations

import threading
from collections.abc import Callable, Sequence


class _Failed:
    """The answer of a round whose batch evaluation raised ``error``."""

    def __init__(self, error: Exception):
        self.error = error


class Lockstep:
    """Rounds of batched evaluations for runs in threads (module docstring).

    Parameters
    ----------
    evaluate_batch : callable
        ``evaluate_batch(requests) -> answers``: a list of requests (each the argument tuple
        one run passed to its evaluator) to the list of their answers, in order.
    """

    def __init__(self, evaluate_batch: Callable[[list[tuple]], list]):
        self._evaluate_batch = evaluate_batch
        self._cond = threading.Condition()
        self._pending: dict[int, tuple] = {}
        self._answers: dict[int, object] = {}
        self._live = 0
        self.rounds = 0

    def evaluator(self, key: int) -> Callable:
        """The evaluation function of run ``key`` (its index in :meth:`run`'s tasks): called
        with a request's arguments, it blocks until the request's round is evaluated."""
        def evaluate(*request):
            with self._cond:
                self._pending[key] = request
                self._cond.notify_all()
                self._cond.wait_for(lambda: key in self._answers)
                answer = self._answers.pop(key)
            if isinstance(answer, _Failed):
                raise answer.error
            return answer
        return evaluate

    def run(self, tasks: Sequence[Callable[[], object]]) -> list:
        """Call every ``task()`` in its own thread, answering their evaluators' requests in
        rounds; the tasks' results in order (the first task's error raised again; an error of
        ``evaluate_batch`` is raised in every run of its round)."""
        results, errors = [None] * len(tasks), [None] * len(tasks)

        def worker(i: int) -> None:
            try:
                results[i] = tasks[i]()
            except BaseException as err:  # any error: raised again below
                errors[i] = err
            finally:
                with self._cond:
                    self._live -= 1
                    self._cond.notify_all()

        self._live = len(tasks)
        threads = [threading.Thread(target=worker, args=(i,), daemon=True)
                   for i in range(len(tasks))]
        for thread in threads:
            thread.start()
        with self._cond:
            while True:
                self._cond.wait_for(lambda: len(self._pending) == self._live)
                if not self._live:
                    break
                keys = sorted(self._pending)
                try:
                    answers = self._evaluate_batch([self._pending.pop(k) for k in keys])
                except Exception as err:  # every waiting run raises it, so every thread ends
                    answers = [_Failed(err)] * len(keys)
                self._answers.update(zip(keys, answers))
                self.rounds += 1
                self._cond.notify_all()
        for thread in threads:
            thread.join()
        for err in errors:
            if err is not None:
                raise err
        return results
