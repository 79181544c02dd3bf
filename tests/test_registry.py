"""Strategy selection by registry name or import path."""

import sys
import types

import pytest
from flwr.serverapp.strategy import FedAvg, FedProx

from strategies import STRATEGIES, build_strategy, register
from umeda_flwr.config import ConfigError, UmedaConfig


def _cfg(**kw):
    return UmedaConfig.from_run_config(kw)


@pytest.fixture
def user_module(monkeypatch):
    module = types.ModuleType("user_strats")

    class MyFedAvg(FedAvg):
        pass

    def make_prox(cfg):
        return FedProx(fraction_train=cfg.fraction_train, proximal_mu=0.1)

    module.MyFedAvg = MyFedAvg
    module.make_prox = make_prox
    module.not_a_strategy = 42
    module.returns_junk = lambda cfg: "junk"
    monkeypatch.setitem(sys.modules, "user_strats", module)
    return module


def test_registry_fedavg_uses_the_sampling_config():
    strategy = build_strategy(_cfg(**{"strategy": "fedavg", "fraction-train": 0.5}))
    assert type(strategy) is FedAvg and strategy.fraction_train == 0.5


def test_umeda_puts_its_server_momentum_on_the_wifi_locator_only():
    strategy = build_strategy(_cfg(**{"strategy": "umeda"}))
    keys = strategy.momentum.keys
    assert strategy.momentum.beta == 0.5
    assert keys and all(k.startswith("wifi_locator.") for k in keys)
    assert len(keys) == 6  # three Linear layers, weight and bias
    off = build_strategy(_cfg(**{"strategy": "umeda", "aggregation.locator-momentum": 0.0}))
    assert off.momentum is None


def test_import_path_class_and_factory(user_module):
    assert type(build_strategy(_cfg(strategy="user_strats:MyFedAvg"))) is user_module.MyFedAvg
    prox = build_strategy(_cfg(**{"strategy": "user_strats:make_prox", "fraction-train": 0.25}))
    assert isinstance(prox, FedProx) and prox.fraction_train == 0.25


@pytest.mark.parametrize(
    ("spec", "needle"),
    [
        ("nope", "unknown strategy 'nope'"),
        ("no_such_module:X", "cannot import module"),
        ("user_strats:Missing", "has no 'Missing'"),
        ("user_strats:not_a_strategy", "neither a Strategy subclass"),
        ("user_strats:returns_junk", "not a Flower Strategy"),
    ],
)
def test_bad_strategy_specs_fail_clearly(user_module, spec, needle):
    with pytest.raises(ConfigError, match=needle):
        build_strategy(_cfg(strategy=spec))


def test_register_refuses_duplicates():
    assert "fedavg" in STRATEGIES
    with pytest.raises(ValueError, match="already registered"):
        register("fedavg")(lambda cfg: FedAvg())
