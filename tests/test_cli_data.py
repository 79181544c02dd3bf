"""`umeda data export-mmfi` and `umeda data inspect`: trees, counts, flaws, exit codes."""

import json

import numpy as np
from scipy.io import loadmat, savemat
from typer.testing import CliRunner

from umeda_flwr.cli import app
from umeda_flwr.data import mmfi

runner = CliRunner()


def _export(out, *args):
    return runner.invoke(app, ["data", "export-mmfi", str(out), *args])


def _inspect(root, *args):
    return runner.invoke(app, ["data", "inspect", str(root), *args])


def test_export_then_inspect_json(tmp_path):
    out = tmp_path / "tree"
    result = _export(
        out, "--scenes", "2", "--subjects-per-scene", "1", "--actions", "2", "--frames", "5",
        "--modalities", "wifi-csi,lidar", "--seed", "3",
    )  # fmt: skip
    assert result.exit_code == 0, result.output
    assert "wrote 4 sequences x 5 frames" in result.stdout
    assert sorted(p.name for p in out.iterdir()) == ["E01", "E02"]
    assert (out / "E02" / "S11" / "A02" / "wifi-csi" / "frame005.mat").is_file()
    assert not (out / "E01" / "S01" / "A01" / "mmwave").exists()

    result = _inspect(out, "--json")
    assert result.exit_code == 0, result.output
    summary = json.loads(result.stdout)  # exactly one JSON object on stdout
    assert summary["scenes"] == ["E01", "E02"]
    assert summary["subjects"] == ["S01", "S11"]
    assert summary["actions"] == ["A01", "A02"]
    assert summary["modalities"] == ["lidar", "wifi-csi"]
    assert summary["sequences"] == 4 and summary["frames"] == 20
    assert summary["skipped_frames"] == 0 and summary["repaired_values"] == 0
    assert summary["problems"] == []


def test_inspect_reports_every_flaw_with_its_file(tmp_path):
    mmfi.export_simulation(
        tmp_path, scenes=1, subjects_per_scene=1, actions=1, frames=4,
        modalities=("lidar", "wifi-csi"),
    )  # fmt: skip
    seq = tmp_path / "E01" / "S01" / "A01"
    (seq / "lidar" / "frame002.bin").write_bytes(b"")
    csi = seq / "wifi-csi" / "frame003.mat"
    amp = loadmat(str(csi))["CSIamp"]
    amp[1, 2, 3], amp[0, 0, 0] = np.inf, np.nan
    savemat(str(csi), {"CSIamp": amp})
    broken = seq / "wifi-csi" / "frame004.mat"
    broken.write_bytes(b"garbage")
    summary = json.loads(_inspect(tmp_path, "--json").stdout)
    assert summary["frames"] == 2  # frame 2 skipped (zero bytes), frame 4 unreadable
    assert summary["skipped_frames"] == 1
    assert summary["unreadable_frames"] == 1
    assert summary["repaired_values"] == 2
    zero = seq / "lidar" / "frame002.bin"
    assert summary["problems"] == [
        f"{zero}: zero-byte file, frame skipped",
        *[p for p in summary["problems"] if str(broken) in p],
    ]
    assert len(summary["problems"]) == 2

    text = _inspect(tmp_path)
    assert text.exit_code == 0
    assert "frames       2 usable" in text.stdout
    assert "repaired     2 non-finite CSI values" in text.stdout
    assert str(broken) in text.stdout and f"{zero}: zero-byte file" in text.stdout


def test_inspect_exits_1_on_what_is_not_an_mmfi_tree(tmp_path):
    for root in (tmp_path, tmp_path / "missing"):
        result = _inspect(root, "--json")
        assert result.exit_code == 1
        assert "not" in result.output and result.stdout.strip() == ""
    (tmp_path / "notes").mkdir()
    assert _inspect(tmp_path).exit_code == 1


def test_export_rejects_bad_options(tmp_path):
    result = _export(tmp_path / "a", "--modalities", "lidar,rgb")
    assert result.exit_code == 2 and "--modalities" in result.output
    result = _export(tmp_path / "b", "--subjects-per-scene", "11")
    assert result.exit_code == 2 and "subjects per scene" in result.output
    (tmp_path / "full").mkdir()
    (tmp_path / "full" / "x").write_text("x")
    result = _export(tmp_path / "full", "--frames", "2")
    assert result.exit_code == 1 and "not empty" in result.output
