"""The gp stage's parameters as typed, frozen records, built once from its params mapping.

:meth:`GPSettings.from_params` refuses a missing or an unknown key, naming it (``gp.exact.bounds``
...); the values are kept as the config gives them where they reach an artifact (a start is
recorded in ``training.json`` as written in the config), converted where they only count
(iterations, sizes, flags).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from types import MappingProxyType

from mixedplatoon.models.scoring import GPTrainingError

#: ``exact.hyperparameters``: the ARD zero-mean GP by maximum marginal likelihood (eq. 5-7),
#: or the published plant's isotropic constant-mean GP with the hyperparameters recovered from
#: the authors' closed-loop runs (:mod:`mixedplatoon.studies.calibration`).
EXACT_HYPERPARAMETERS = ("ml2", "calibrated")
#: ``sparse.method``: the VFE bound (Titsias 2009) or the FITC marginal likelihood.
SPARSE_METHODS = ("vfe", "fitc")
#: The hyperparameters of a start and of the bounds, relative to the data: ``lengthscale`` in
#: input standard deviations, ``outputscale`` and ``noise_variance`` in target variances.
HYPER_NAMES = ("lengthscale", "outputscale", "noise_variance")


def _checked_keys(params, keys: tuple[str, ...], where: str) -> Mapping:
    """``params`` if it is a mapping with exactly ``keys``; else a GPTrainingError naming the
    missing or unknown keys and ``where`` they are."""
    if not isinstance(params, Mapping):
        raise GPTrainingError(f"params key '{where}': {params!r}; expected a mapping of {keys}")
    missing = [k for k in keys if k not in params]
    unknown = [k for k in params if k not in keys]
    if missing or unknown:
        raise GPTrainingError(f"params key '{where}': missing key(s) {missing}, unknown key(s) "
                              f"{unknown}; expected {list(keys)}")
    return params


def _keys(record: type) -> tuple[str, ...]:
    """The params keys of a settings record: its field names."""
    return tuple(field.name for field in dataclasses.fields(record))


def _integer(value, where: str, minimum: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
        raise GPTrainingError(f"params key '{where}': {value!r}, expected an integer >= {minimum}")
    return value


def _choice(value, where: str, choices: tuple[str, ...]) -> str:
    if value not in choices:
        raise GPTrainingError(f"params key '{where}': {value!r}, expected one of {choices}")
    return value


def _flag(value, where: str) -> bool:
    if not isinstance(value, bool):
        raise GPTrainingError(f"params key '{where}': {value!r}, expected true or false")
    return value


@dataclasses.dataclass(frozen=True)
class ExactSettings:
    """``gp.exact``: how the exact GP's hyperparameters are found.

    ``starts`` and ``bounds`` are relative (see :data:`HYPER_NAMES`); ``bounds`` maps each
    name to ``(low, high)``.
    """

    hyperparameters: str
    starts: tuple[Mapping[str, float], ...]
    bounds: Mapping[str, tuple[float, float]]
    screen_stride: int
    max_iterations: int

    @classmethod
    def from_params(cls, params: Mapping, where: str = "exact") -> ExactSettings:
        params = _checked_keys(params, _keys(cls), where)
        starts = params["starts"]
        if not isinstance(starts, list | tuple) or not starts:
            raise GPTrainingError(f"params key '{where}.starts': {starts!r}; expected at "
                                  "least one start")
        starts = tuple(MappingProxyType(dict(_checked_keys(s, HYPER_NAMES, f"{where}.starts")))
                       for s in starts)
        bounds = _checked_keys(params["bounds"], HYPER_NAMES, f"{where}.bounds")
        for name, pair in bounds.items():
            if not (isinstance(pair, list | tuple) and len(pair) == 2 and 0 < pair[0] < pair[1]):
                raise GPTrainingError(f"params key '{where}.bounds.{name}': {pair!r}; expected "
                                      "[low, high] with 0 < low < high")
        return cls(
            hyperparameters=_choice(params["hyperparameters"], f"{where}.hyperparameters",
                                    EXACT_HYPERPARAMETERS),
            starts=starts,
            bounds=MappingProxyType({name: tuple(pair) for name, pair in bounds.items()}),
            screen_stride=_integer(params["screen_stride"], f"{where}.screen_stride", 1),
            max_iterations=_integer(params["max_iterations"], f"{where}.max_iterations", 1),
        )


@dataclasses.dataclass(frozen=True)
class SparseSettings:
    """``gp.sparse``: the inducing-point GP's objective (:data:`SPARSE_METHODS`), size,
    restarts, iterations per L-BFGS-B run and whether its hyperparameters move."""

    method: str
    n_inducing: int
    restarts: int
    max_iterations: int
    refit_hyperparameters: bool

    @classmethod
    def from_params(cls, params: Mapping, where: str = "sparse") -> SparseSettings:
        params = _checked_keys(params, _keys(cls), where)
        return cls(
            method=_choice(params["method"], f"{where}.method", SPARSE_METHODS),
            n_inducing=_integer(params["n_inducing"], f"{where}.n_inducing", 1),
            restarts=_integer(params["restarts"], f"{where}.restarts", 1),
            max_iterations=_integer(params["max_iterations"], f"{where}.max_iterations", 1),
            refit_hyperparameters=_flag(params["refit_hyperparameters"],
                                        f"{where}.refit_hyperparameters"),
        )


@dataclasses.dataclass(frozen=True)
class GPSettings:
    """The gp stage's parameters (``--params``).

    ``stride``: every stride-th residual of the concatenated training logs; ``scoring``: the
    residual samples (:func:`mixedplatoon.models.scoring.residual_data`); ``min_points``: fewer
    training points are refused; ``seed``: torch's and the inducing-point restarts';
    ``threads``: torch threads; ``check_points``: random points of the export check.
    """

    stride: int
    scoring: str
    min_points: int
    seed: int
    threads: int
    check_points: int
    exact: ExactSettings
    sparse: SparseSettings

    @classmethod
    def from_params(cls, params: Mapping) -> GPSettings:
        params = _checked_keys(params, _keys(cls), "gp")
        if not isinstance(params["scoring"], str):
            raise GPTrainingError(f"params key 'scoring': {params['scoring']!r}, expected a "
                                  "name (residual_data checks which)")
        return cls(
            stride=_integer(params["stride"], "stride", 1),
            scoring=params["scoring"],
            min_points=_integer(params["min_points"], "min_points", 1),
            seed=_integer(params["seed"], "seed", 0),
            threads=_integer(params["threads"], "threads", 1),
            check_points=_integer(params["check_points"], "check_points", 1),
            exact=ExactSettings.from_params(params["exact"]),
            sparse=SparseSettings.from_params(params["sparse"]),
        )
