"""Run-config parsing: the pyproject defaults, overrides, and clear errors."""

import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
import tomllib

from umeda_flwr.config import ConfigError, UmedaConfig, run_config_keys

ROOT = Path(__file__).resolve().parents[1]

PYPROJECT = Path(__file__).resolve().parents[1] / "pyproject.toml"


def _flat(table, prefix=""):
    out = {}
    for k, v in table.items():
        if isinstance(v, dict):
            out.update(_flat(v, f"{prefix}{k}."))
        else:
            out[prefix + k] = v
    return out


def pyproject_run_config():
    with open(PYPROJECT, "rb") as f:
        return _flat(tomllib.load(f)["tool"]["flwr"]["app"]["config"])


def test_pyproject_defaults_parse_and_cover_every_key():
    run_config = pyproject_run_config()
    cfg = UmedaConfig.from_run_config(run_config)
    assert sorted(run_config) == run_config_keys()
    assert cfg.to_run_config() == {k: run_config[k] for k in run_config_keys()}


def test_overrides_are_typed():
    cfg = UmedaConfig.from_run_config({"model.d-model": 128, "lr": 1, "data.client-types": "B"})
    assert cfg.model.d_model == 128 and isinstance(cfg.lr, float) and cfg.data.types == ("B",)


@pytest.mark.parametrize(
    ("key", "value", "needle"),
    [
        ("num-server-rounds", 0, "num-server-rounds"),
        ("model.attention", "cnn", "model.attention"),
        ("model.gate", "medium", "model.gate"),
        ("model.d-model", 30, "model.d-model"),
        ("data.client-types", "A,X", "data.client-types"),
        ("lr", "fast", "lr"),
        ("local-steps", 2.5, "local-steps"),
        ("fraction-train", 0.0, "fraction-train"),
        ("aggregation.locator-momentum", 1.0, "aggregation.locator-momentum"),
        ("action-loss-weight", 0.0, "action-loss-weight"),
        ("aggregation.locator-momentum", -0.1, "aggregation.locator-momentum"),
        ("poll-interval", 0.0, "poll-interval"),
        ("no-such-key", 1, "no-such-key"),
    ],
)
def test_bad_values_name_the_key(key, value, needle):
    with pytest.raises(ConfigError, match=needle) as err:
        UmedaConfig.from_run_config({key: value})
    assert err.value.key == key


def test_rank_gate_needs_a_rank_within_the_head_width():
    with pytest.raises(ConfigError, match="model.rank"):
        UmedaConfig.from_run_config({"model.gate": "rank", "model.rank": 0})
    with pytest.raises(ConfigError, match="head width 16"):
        UmedaConfig.from_run_config({"model.gate": "rank", "model.rank": 17})
    cfg = UmedaConfig.from_run_config({"model.gate": "rank", "model.rank": 4})
    assert cfg.model.rank == 4


def test_config_is_a_leaf_and_the_math_imports_without_flower():
    # config.py imports nothing of the project...
    import ast

    tree = ast.parse((ROOT / "umeda_flwr" / "config.py").read_text())
    imported = {n.module for n in ast.walk(tree) if isinstance(n, ast.ImportFrom) and n.module} | {
        a.name for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names
    }
    assert not {m for m in imported if m.split(".")[0] in ("umeda_flwr", "strategies", "clients")}
    # ...and the math, the model and the data load in a process where flwr cannot be imported.
    code = textwrap.dedent(
        """
        import importlib.abc, sys

        class NoFlower(importlib.abc.MetaPathFinder):
            def find_spec(self, name, path, target=None):
                if name == "flwr" or name.startswith("flwr."):
                    raise ImportError("flwr is blocked: " + name)

        sys.meta_path.insert(0, NoFlower())
        import umeda_flwr.aggregation, umeda_flwr.config, umeda_flwr.data.federation
        import umeda_flwr.data.motion, umeda_flwr.data.sensors, umeda_flwr.data.synthetic
        import umeda_flwr.diffusion.diffgno, umeda_flwr.evaluation, umeda_flwr.nn.model
        import umeda_flwr.privacy.spdp, umeda_flwr.seeds, umeda_flwr.training, umeda_flwr.upload
        assert "flwr" not in sys.modules
        print("ok")
        """
    )
    out = subprocess.run(
        [sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120
    )
    assert out.returncode == 0 and out.stdout.strip() == "ok", out.stderr[-2000:]
