"""Run folders never collide; results files are complete after every round."""

import csv
import json

import tomllib
import torch

from umeda_flwr.results import RunRecorder, create_run_dir


def test_run_dirs_never_overwrite(tmp_path):
    a = create_run_dir(tmp_path, "exp", "stem")
    b = create_run_dir(tmp_path, "exp", "stem")
    c = create_run_dir(tmp_path, "", "stem")
    assert a.name == "exp" and b.name == "exp-2" and c.name == "stem"
    assert len({a, b, c}) == 3


def test_recorder_writes_every_file(tmp_path):
    rec = RunRecorder(create_run_dir(tmp_path, "r", "s"), {"lr": 0.001, "model.gate": "soft"})
    for r in range(3):
        rec.add_round(
            {
                "round": r,
                "mpjpe_mm": 300.0 - r,
                "top1": 10.0 * r,
                "loc_rmse_cm": 50.0,
                "train_loss": None if r == 0 else 1.0 / r,
                "clients": [{"node_id": 1}],
            }
        )
        results = json.loads((rec.run_dir / "results.json").read_text())
        assert len(results["rounds"]) == r + 1  # nothing lost if the run dies now
    rec.finish({"mpjpe_mm": 298.0}, {"w": torch.ones(2)})
    results = json.loads((rec.run_dir / "results.json").read_text())
    assert results["final"] == {"mpjpe_mm": 298.0}
    assert results["config"]["model.gate"] == "soft"
    with open(rec.run_dir / "config.toml", "rb") as f:
        assert tomllib.load(f)["model"]["gate"] == "soft"
    rows = list(csv.DictReader(open(rec.run_dir / "metrics.csv")))
    assert [row["round"] for row in rows] == ["0", "1", "2"]
    assert (rec.run_dir / "curves.png").stat().st_size > 1000
    assert torch.equal(torch.load(rec.run_dir / "model.pt")["w"], torch.ones(2))


def test_non_finite_values_become_null(tmp_path):
    rec = RunRecorder(create_run_dir(tmp_path, "nan", "s"), {})
    rec.add_round({"round": 0, "mpjpe_mm": float("nan")})
    assert json.loads((rec.run_dir / "results.json").read_text())["rounds"][0]["mpjpe_mm"] is None
