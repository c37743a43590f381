"""The gp stage's parameter record (mixedplatoon.models.gp_settings): built once, refusing by
name."""

from __future__ import annotations

import copy
import dataclasses

import pytest

from conftest import ROOT
from mixedplatoon.core.config import load_config, stage_params
from mixedplatoon.models.gp_settings import GPSettings
from mixedplatoon.models.scoring import GPTrainingError

#: ``edited``'s value that deletes the key.
DELETE = object()


def edited(params: dict, path: tuple[str, ...], value) -> dict:
    """A deep copy of ``params`` with the key at ``path`` set to ``value`` (or deleted)."""
    copied = copy.deepcopy(params)
    parent = copied
    for key in path[:-1]:
        parent = parent[key]
    if value is DELETE:
        del parent[path[-1]]
    else:
        parent[path[-1]] = value
    return copied


@pytest.fixture(scope="module", params=["reference", "consistent"])
def params(request):
    return stage_params(load_config(ROOT / "workflow" / "config.yaml"), request.param, "gp")


def test_the_configured_parameters_build_a_frozen_record(params):
    settings = GPSettings.from_params(params)
    assert settings.sparse.n_inducing == params["sparse"]["n_inducing"]
    assert settings.exact.bounds["lengthscale"] == tuple(params["exact"]["bounds"]["lengthscale"])
    # A start stays as the config writes it: training.json records it.
    assert [dict(s) for s in settings.exact.starts] == params["exact"]["starts"]
    with pytest.raises(dataclasses.FrozenInstanceError):
        settings.seed = 1
    with pytest.raises(TypeError):
        settings.exact.starts[0]["lengthscale"] = 2.0


@pytest.mark.parametrize("path, message", [
    (("seed",), r"'gp': missing key\(s\) \['seed'\]"),
    (("exact", "bounds"), r"'exact': missing key\(s\) \['bounds'\]"),
    (("sparse", "restarts"), r"'sparse': missing key\(s\) \['restarts'\]"),
])
def test_a_missing_key_is_refused_by_name(params, path, message):
    with pytest.raises(GPTrainingError, match=message):
        GPSettings.from_params(edited(params, path, DELETE))


@pytest.mark.parametrize("where", [(), ("exact",), ("sparse",)])
def test_an_unknown_key_is_refused_by_name(params, where):
    with pytest.raises(GPTrainingError, match=r"unknown key\(s\) \['n_inducng'\]"):
        GPSettings.from_params(edited(params, (*where, "n_inducng"), 20))


def test_a_start_with_an_unknown_or_missing_hyperparameter_is_refused(params):
    broken = copy.deepcopy(params)
    broken["exact"]["starts"][0]["length_scale"] = broken["exact"]["starts"][0].pop("lengthscale")
    with pytest.raises(GPTrainingError, match=r"'exact.starts': missing key\(s\) \['lengthscale'\]"
                                              r", unknown key\(s\) \['length_scale'\]"):
        GPSettings.from_params(broken)
    broken["exact"]["starts"] = []
    with pytest.raises(GPTrainingError, match=r"'exact.starts'.*at least one start"):
        GPSettings.from_params(broken)


@pytest.mark.parametrize("path, value, message", [
    (("exact", "bounds", "noise_variance"), [1.0, 0.5],
     r"'exact.bounds.noise_variance'.*low < high"),
    (("sparse", "method"), "dtc", r"'sparse.method': 'dtc', expected one of \('vfe', 'fitc'\)"),
    (("exact", "hyperparameters"), "map", r"'exact.hyperparameters': 'map'"),
    (("sparse", "n_inducing"), 20.5, r"'sparse.n_inducing': 20.5, expected an integer >= 1"),
    (("sparse", "restarts"), 0, r"'sparse.restarts': 0, expected an integer >= 1"),
    (("stride",), True, r"'stride': True, expected an integer"),
    (("sparse", "refit_hyperparameters"), "yes", r"'sparse.refit_hyperparameters': 'yes'"),
])
def test_a_bad_value_is_refused_by_name(params, path, value, message):
    with pytest.raises(GPTrainingError, match=message):
        GPSettings.from_params(edited(params, path, value))
