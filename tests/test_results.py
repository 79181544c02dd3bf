"""Run folders never collide; results files are complete after every round."""

import csv
import json
import mmap
import sys

import numpy as np
import pytest
import tomllib
import torch

from umeda_flwr.results import CSV_COLUMNS, RunRecorder, create_run_dir, jsonable, plot_curves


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


def _round(r, profiles):
    return {
        "round": r,
        "mpjpe_mm": 300.0 - r,
        "top1": 10.0,
        "loc_rmse_cm": 50.0,
        "train_loss": 1.0,
        "profiles": {
            p: {
                "mpjpe_mm": 100.0 * i + r,
                "rr_mpjpe_mm": 95.0,
                "pa_mpjpe_mm": 90.0,
                "top1": 5.0,
                "loc_rmse_cm": 9.0,
            }
            for i, p in enumerate(profiles)
        },
    }


def test_csv_has_the_columns_of_every_profile_in_the_rounds(tmp_path):
    rec = RunRecorder(create_run_dir(tmp_path, "p", "s"), {})
    rec.add_round({"round": 0, "mpjpe_mm": 400.0})  # a round without profiles (older runs)
    rec.add_round(_round(1, ["A-wifi", "B"]))
    rec.add_round(_round(2, ["A-wifi", "B", "mmfi-only"]))
    with open(rec.run_dir / "metrics.csv") as f:
        reader = csv.DictReader(f)
        rows = list(reader)
    header = reader.fieldnames
    assert header[: len(CSV_COLUMNS)] == list(CSV_COLUMNS)
    assert header[len(CSV_COLUMNS) :] == [
        f"{p}.{m}"
        for p in ("A-wifi", "B", "mmfi-only")
        for m in ("mpjpe_mm", "rr_mpjpe_mm", "pa_mpjpe_mm", "top1", "loc_rmse_cm")
    ]
    assert [row["B.mpjpe_mm"] for row in rows] == ["", "101.0", "102.0"]
    assert [row["mmfi-only.top1"] for row in rows] == ["", "", "5.0"]
    assert rows[0]["train_loss"] == "" and rows[1]["A-wifi.loc_rmse_cm"] == "9.0"


def test_curves_draw_every_profile_and_both_references(tmp_path, monkeypatch):
    import matplotlib.pyplot as plt

    figures = []
    monkeypatch.setattr(plt, "close", figures.append)
    rounds = [_round(r, ["A-wifi", "A-lidar", "B", "C"]) for r in range(3)]
    final = {
        "mean_predictor_mpjpe_mm": 1300.0,
        "scene_mean_predictor_mpjpe_mm": 1200.0,
        "mean_predictor_loc_rmse_cm": 140.0,
        "scene_mean_predictor_loc_rmse_cm": 130.0,
        "mean_pose_rr_mpjpe_mm": 150.0,
        "mean_pose_pa_mpjpe_mm": 120.0,
        "majority_top1": 8.0,
    }
    plot_curves(rounds, tmp_path / "curves.png", final=final)
    assert (tmp_path / "curves.png").stat().st_size > 1000
    mpjpe, rr, pa, top1, rmse, loss = figures[0].axes
    profiles = ["A-wifi", "A-lidar", "B", "C"]
    references = ["mean predictor", "per-scene mean"]
    for ax in (mpjpe, rmse):
        labels = ax.get_legend_handles_labels()[1]
        assert labels == ["global held-out", *profiles, *references]
    for ax in (rr, pa):  # the pose panels read against the mean pose
        assert ax.get_legend_handles_labels()[1][-1] == "mean pose"
    assert pa.get_lines()[-1].get_ydata()[0] == 120.0
    assert top1.get_legend_handles_labels()[1] == ["global held-out", *profiles, "majority class"]
    b_line = mpjpe.get_lines()[3]
    assert list(b_line.get_ydata()) == [200.0, 201.0, 202.0]
    assert loss.get_legend() is None


def test_round_records_carry_the_servers_memory_and_the_run_folders_size(tmp_path):
    from umeda_flwr.metering import folder_mb, process_rss_mb

    (tmp_path / "a").mkdir()
    (tmp_path / "a" / "x.bin").write_bytes(b"\0" * 1_500_000)
    (tmp_path / "y.bin").write_bytes(b"\0" * 500_000)
    assert folder_mb(tmp_path) == pytest.approx(2.0)
    assert folder_mb(tmp_path / "missing") == 0.0
    # Fresh anonymous pages, written: a malloc'd array may reuse heap memory that
    # earlier tests freed and that is still resident, and then RSS does not move.
    block = mmap.mmap(-1, 50_000_000)
    before = process_rss_mb()
    for _ in range(50):
        block.write(b"\1" * 1_000_000)
    assert process_rss_mb() > before + 40 or sys.platform != "linux"
    block.close()


def test_jsonable_turns_every_non_finite_number_into_null():
    value = {1: np.float32("nan"), "t": torch.tensor(float("inf")), "n": [np.int64(3), -np.inf]}
    assert jsonable(value) == {"1": None, "t": None, "n": [3, None]}
    assert json.dumps(jsonable({"x": (1.5, float("nan"))})) == '{"x": [1.5, null]}'
