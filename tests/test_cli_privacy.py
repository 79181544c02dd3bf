"""`umeda privacy plan`: output consistent with the library, bad values rejected by name."""

import json

import pytest
from typer.testing import CliRunner

from umeda_flwr.cli import app
from umeda_flwr.privacy import accounting

runner = CliRunner()


def _plan(*args: str):
    return runner.invoke(app, ["privacy", "plan", *args])


@pytest.mark.parametrize("calibration", ["per-round", "total"])
def test_json_output_matches_calibrate(calibration):
    result = _plan(
        "--epsilon", "2", "--delta", "1e-6", "--clip", "0.5", "--rounds", "30",
        "--fraction", "0.1", "--calibration", calibration, "--json",
    )  # fmt: skip
    assert result.exit_code == 0, result.output
    record = json.loads(result.stdout)  # exactly one JSON object, nothing else
    expected = accounting.calibrate(
        epsilon=2.0, delta=1e-6, clip=0.5, calibration=calibration, releases=3
    )
    for key in ("sigma_sig", "noise_multiplier", "epsilon", "delta", "clip", "paper_sigma"):
        assert record[key] == pytest.approx(getattr(expected, key), rel=1e-12), key
    assert record["releases"] == 3 and record["calibration"] == calibration
    assert record["epsilon_total"] == pytest.approx(expected.epsilon_total(), rel=1e-12)
    assert record["epsilon_total_rdp"] > record["epsilon_total"]  # the looser cross-check
    assert record["paper_sigma_valid"] is False
    if calibration == "total":
        assert record["epsilon_total"] == pytest.approx(2.0, rel=1e-12)
    else:
        assert record["epsilon_total"] > 2.0  # three releases compose past one release's epsilon


def test_defaults_and_human_output():
    result = _plan("--epsilon", "2")
    assert result.exit_code == 0, result.output
    sigma = accounting.analytic_gaussian_sigma(epsilon=2.0, delta=1e-5)
    assert f"{sigma:.6g}" in result.stdout
    assert "releases          20" in result.stdout
    assert "not a valid" in result.stdout  # the paper's formula at epsilon >= 1
    assert "not a valid" not in _plan("--epsilon", "0.5").stdout


@pytest.mark.parametrize(
    ("option", "args"),
    [
        ("--epsilon", ["--epsilon", "0"]),
        ("--epsilon", ["--epsilon", "-1"]),
        ("--epsilon", ["--epsilon", "nan"]),
        ("--delta", ["--epsilon", "1", "--delta", "1.5"]),
        ("--clip", ["--epsilon", "1", "--clip", "0"]),
        ("--rounds", ["--epsilon", "1", "--rounds", "0"]),
        ("--fraction", ["--epsilon", "1", "--fraction", "1.2"]),
        ("--calibration", ["--epsilon", "1", "--calibration", "per-client"]),
    ],
)
def test_bad_values_exit_2_naming_the_option(option, args):
    result = _plan(*args)
    assert result.exit_code == 2
    assert option in result.output
