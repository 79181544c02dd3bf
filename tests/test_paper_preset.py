"""conf/paper.toml: the paper's protocol as a run-config file that `flwr run` accepts."""

try:  # Python 3.11+
    import tomllib
except ModuleNotFoundError:  # pragma: no cover - Python 3.10
    import tomli as tomllib
from flwr.common.config import flatten_dict, parse_config_args

from tests.support import ROOT
from umeda_flwr.config import UmedaConfig

PAPER = ROOT / "conf" / "paper.toml"


def test_flwr_reads_the_preset_as_flat_run_config_keys_of_the_app():
    overrides = parse_config_args([str(PAPER)])  # what `flwr run --run-config FILE` does
    defaults = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["flwr"]["app"]
    known = flatten_dict(defaults["config"])
    assert set(overrides) <= set(known), set(overrides) - set(known)
    for key, value in overrides.items():
        assert type(value) is type(known[key]), key


def test_the_preset_is_the_papers_protocol():
    overrides = parse_config_args([str(PAPER)])
    defaults = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["flwr"]["app"]
    cfg = UmedaConfig.from_run_config({**flatten_dict(defaults["config"]), **overrides})
    assert cfg.num_server_rounds == 1000  # T
    assert cfg.fraction_train == 0.4  # q
    assert cfg.min_available_nodes == 100  # K
    assert cfg.local_steps == 100 and cfg.batch_size == 64  # E, B
    assert (cfg.model.d_model, cfg.model.heads, cfg.model.features) == (256, 8, 256)
    assert (cfg.model.tau, cfg.model.beta) == (0.05, 0.01)
    assert cfg.diffusion.rank == 16 and cfg.diffusion.width == 512
    assert (cfg.diffusion.sigma_min, cfg.diffusion.sigma_max) == (0.01, 50.0)
    assert cfg.model.d_model % cfg.model.heads == 0
