"""Experiments that attack or analyze their runs: membership, invert, alignment, transfer."""

import csv
import json

import pytest
import tomli_w

from tests.test_cli_evaluate import TINY, _make_run
from tests.test_experiment import ROOT, _record
from umeda_flwr.commands.evaluate import evaluate_run
from umeda_flwr.experiment import ExperimentError, app_defaults, load_experiment, resolve
from umeda_flwr.experiment.analysis import (
    load_runs,
    write_alignment,
    write_analyses,
    write_inversion,
    write_membership,
)
from umeda_flwr.experiment.probes import ANALYZERS, analysis_of, analyze_runs

CONF = ROOT / "conf"


def _folder(tmp_path, settings, methods=("a", "b")):
    folder = tmp_path / "conf" / "demo"
    folder.mkdir(parents=True)
    (folder / "_experiment.toml").write_text(tomli_w.dumps(settings))
    for name in methods:
        (folder / f"{name}.toml").write_text(tomli_w.dumps({"strategy": "fedavg"}))
    return folder


def test_analysis_tables_are_read_and_checked(tmp_path):
    experiment = load_experiment(
        _folder(tmp_path, {"seeds": 2, "membership": {"samples": 8}, "alignment": {}})
    )
    assert experiment.analyses == {"membership": {"samples": 8}, "alignment": {}}
    assert experiment.analyzed_methods("membership") == ["a", "b"]
    bad = [
        ({"membership": {"sample": 8}}, "unknown keys ['sample']"),
        ({"alignment": {"methods": ["c"]}}, "methods ['c'] have no method file"),
        ({"invert": {"mechanisms": ["none"]}}, "[invert] needs clients"),
        ({"transfer": {"seed": 1}}, "[transfer] needs scenes"),
        ({"membership": 3}, "[membership] must be a table"),
    ]
    for i, (settings, message) in enumerate(bad):
        with pytest.raises(ExperimentError) as err:
            load_experiment(_folder(tmp_path / str(i), settings))
        assert message in str(err.value)


def test_attack_and_alignment_experiments_share_the_raw_umeda_runs():
    attack = load_experiment(CONF / "attack")
    alignment = load_experiment(CONF / "alignment")
    assert set(attack.analyses) == {"membership", "invert"}
    assert attack.analyzed_methods("invert") == ["raw"]
    assert attack.analyses["invert"]["mechanisms"] == ["none", "isotropic", "spdp", "central"]
    private = [m for m in attack.methods if m.name != "raw"]
    assert {m.overrides["privacy.mechanism"] for m in private} == {"isotropic", "spdp", "central"}
    assert {m.overrides["privacy.epsilon"] for m in private} == {2.0}
    assert attack.analyses["invert"]["epsilon"] == 2.0
    assert set(alignment.analyses) == {"alignment"} and alignment.seeds == attack.seeds == 3
    defaults = app_defaults(ROOT)
    by_name = {m.name: m for m in alignment.methods}
    raw = next(m for m in attack.methods if m.name == "raw")
    for seed in range(3):  # the same config, so `umeda experiment` reuses the run
        assert resolve(attack, raw, seed, defaults) == resolve(
            alignment, by_name["umeda"], seed, defaults
        )
        assert resolve(attack, raw, seed, defaults)["snapshot-every"] == 2


def _stored_runs(tmp_path, methods=("a", "b"), seeds=(0, 1)):
    """out/runs/<method>-seed<k>.json whose run folders hold a model.pt."""
    out = tmp_path / "out"
    (out / "runs").mkdir(parents=True)
    for method in methods:
        for seed in seeds:
            run_dir = tmp_path / "runs" / f"{method}-{seed}"
            run_dir.mkdir(parents=True)
            (run_dir / "model.pt").write_bytes(b"weights")
            record = _record(500.0 + seed, 10.0, 60.0, seed=seed)
            record["experiment"] = {"run_dir": str(run_dir)}
            (out / "runs" / f"{method}-seed{seed}.json").write_text(json.dumps(record))
    return out


def test_analyses_run_once_per_settings_and_are_kept_in_the_run_json(tmp_path):
    out = _stored_runs(tmp_path)
    calls = []

    def fake(folder, settings, echo):
        calls.append((folder.name, settings.get("samples")))
        if folder.name == "b-1":
            raise ValueError("broken run")
        return {"folder": folder.name}

    experiment = load_experiment(_folder(tmp_path, {"membership": {"samples": 8}}))
    lines = []
    failed = analyze_runs(experiment, out, echo=lines.append, analyzers={"membership": fake})
    assert calls == [("a-0", 8), ("a-1", 8), ("b-0", 8), ("b-1", 8)]
    assert failed == ["membership of b-seed1"]
    assert any("b-seed1 FAILED: broken run" in line for line in lines)
    record = json.loads((out / "runs" / "a-seed1.json").read_text())
    assert record["analyses"]["membership"]["settings"] == {"samples": 8}
    assert analysis_of(record, "membership") == {"folder": "a-1"}
    assert analysis_of(record, "alignment") is None

    # Done ones are not redone; the failed one is retried; new settings redo them all.
    calls.clear()
    analyze_runs(experiment, out, echo=lines.append, analyzers={"membership": fake})
    assert calls == [("b-1", 8)]
    calls.clear()
    changed = load_experiment(_folder(tmp_path / "2", {"membership": {"samples": 16}}))
    analyze_runs(changed, out, echo=lines.append, analyzers={"membership": fake})
    assert [c[0] for c in calls] == ["a-0", "a-1", "b-0", "b-1"]

    # Only the table's methods; a run whose folder is gone is skipped and said so.
    (tmp_path / "runs" / "a-0" / "model.pt").unlink()
    only_a = load_experiment(
        _folder(tmp_path / "3", {"membership": {"samples": 4, "methods": ["a"]}})
    )
    calls.clear()
    lines.clear()
    assert analyze_runs(only_a, out, echo=lines.append, analyzers={"membership": fake}) == []
    assert calls == [("a-1", 4)]
    assert any("a-seed0 skipped" in line and "no model.pt" in line for line in lines)
    # `umeda experiment --methods b` analyzes only b's runs.
    calls.clear()
    changed = load_experiment(_folder(tmp_path / "4", {"membership": {"samples": 2}}))
    analyze_runs(changed, out, methods=["b"], echo=lines.append, analyzers={"membership": fake})
    assert [c[0] for c in calls] == ["b-0", "b-1"]


def _rows(path):
    with path.open() as f:
        return list(csv.DictReader(f))


def test_membership_inversion_and_alignment_tables(tmp_path):
    def run(seed, mechanism, analyses):
        record = _record(400.0 + seed, 20.0, 50.0, seed=seed, **mechanism)
        record["analyses"] = {k: {"settings": {}, "report": v} for k, v in analyses.items()}
        return record

    membership = {
        "pooled": {"auc": 0.61, "advantage": 0.2},
        "mean_client_auc": 0.63,
        "max_client_advantage": 0.4,
        "profiles": {"B": {"auc": 0.7}, "A-wifi": {"auc": 0.55}},
    }
    inversion = {
        "summary": {
            "none": {"csi": {"metric": "SSIM", "clients": 2, "attack": 0.5, "start": 0.4}},
            "spdp": {"action": {"metric": "top-1 %", "clients": 2, "attack": 0.0}},
        },
        "reports": [{"mechanism": "none", "epsilon": None}, {"mechanism": "spdp", "epsilon": 2}],
    }
    rounds = [
        {"round": r, "mean_pairwise": m, "within_profile": m / 2, "across_profile": m * 2}
        | {"mmd_to_pooled": [m, 3 * m]}
        for r, m in ((0, 0.2), (2, 0.1))
    ]
    runs = {
        "raw": [run(s, {}, {"membership": membership, "invert": inversion}) for s in (0, 1)],
        "spdp": [
            run(0, {"privacy.mechanism": "spdp", "privacy.epsilon": 2.0}, {}),
            run(1, {"privacy.mechanism": "spdp"}, {"alignment": {"rounds": rounds}}),
        ],
    }
    rows = _rows(write_membership(runs, tmp_path / "membership.csv"))
    assert [(r["method"], r["seed"]) for r in rows] == [("raw", "0"), ("raw", "1")]
    assert rows[0]["auc"] == "0.61" and rows[0]["auc_B"] == "0.7" and rows[0]["auc_A-wifi"]
    assert rows[1]["mpjpe_mm"] == "401" and rows[0]["run_mechanism"] == "none"

    rows = _rows(write_inversion(runs, tmp_path / "inversion.csv"))
    assert [(r["seed"], r["mechanism"], r["stream"]) for r in rows] == [
        ("0", "none", "csi"),
        ("0", "spdp", "action"),
        ("1", "none", "csi"),
        ("1", "spdp", "action"),
    ]
    assert rows[0]["attack"] == "0.5" and rows[0]["start"] == "0.4" and rows[0]["epsilon"] == ""
    assert rows[1]["epsilon"] == "2" and rows[1]["start"] == ""

    csv_path, png = write_alignment(runs, tmp_path)
    rows = _rows(csv_path)
    assert [(r["method"], r["seed"], r["round"]) for r in rows] == [
        ("spdp", "1", "0"),
        ("spdp", "1", "2"),
    ]
    assert rows[0]["run_mechanism"] == "spdp" and rows[0]["run_epsilon"] == "2"
    assert rows[1]["mean_pairwise"] == "0.1" and rows[1]["mmd_to_pooled_mean"] == "0.2"
    assert png.stat().st_size > 0


def test_the_real_attacks_on_a_tiny_run_through_the_experiment(tmp_path):
    """Each analyzer runs its command on a run folder and the tables come out of it."""
    folder = tmp_path / "run"
    cfg, _ = _make_run(folder)
    out = tmp_path / "out"
    (out / "runs").mkdir(parents=True)
    record = _record(500.0, 10.0, 60.0, **{**TINY, "seed": cfg.seed})
    record["experiment"] = {"run_dir": str(folder)}
    (out / "runs" / f"a-seed{cfg.seed}.json").write_text(json.dumps(record))
    settings = {
        "membership": {"samples": 4},
        "invert": {
            "clients": [1],
            "mechanisms": ["none", "spdp"],
            "batch-size": 1,
            "local-steps": 1,
            "iterations": 2,
            "restarts": 1,
        },
        "alignment": {"samples": 4},
        "transfer": {"scenes": "E04", "seed": 3},
    }
    experiment = load_experiment(_folder(tmp_path, settings, methods=("a",)))
    assert set(ANALYZERS) == set(settings)
    assert analyze_runs(experiment, out, echo=lambda _: None) == []
    stored = json.loads((out / "runs" / f"a-seed{cfg.seed}.json").read_text())
    membership = analysis_of(stored, "membership")
    assert all(c["members"] == 4 for c in membership["clients"])
    inversion = analysis_of(stored, "invert")
    assert [r["mechanism"] for r in inversion["reports"]] == ["none", "spdp"]
    assert set(inversion["summary"]) == {"none", "spdp"}
    assert [r["round"] for r in analysis_of(stored, "alignment")["rounds"]] == [2]
    runs = load_runs(out, ["a"])
    written = write_analyses(experiment, out, runs, [])
    assert [p.name for p in written] == [
        "membership.csv",
        "inversion.csv",
        "alignment.csv",
        "alignment.png",
        "transfer.csv",
    ]
    assert {r["mechanism"] for r in _rows(out / "inversion.csv")} == {"none", "spdp"}
    # Transfer: the run's rooms and E04 on seed 3, each as `umeda evaluate` scores it.
    transfer = analysis_of(stored, "transfer")
    source = evaluate_run(folder, seed=3)
    target = evaluate_run(folder, seed=3, scenes="E04")
    assert transfer["source"]["overall"] == source["overall"]
    assert transfer["target"]["profiles"] == target["profiles"]
    rows = _rows(out / "transfer.csv")
    assert [r["profile"] for r in rows] == ["overall", "A-lidar", "A-wifi", "B", "C"]
    assert rows[0]["source_scenes"] == "E01 E02 E03 E04" and rows[0]["target_scenes"] == "E04"
    gap = target["overall"]["mpjpe_mm"] - source["overall"]["mpjpe_mm"]
    assert float(rows[0]["gap_mpjpe_mm"]) == pytest.approx(gap, rel=1e-5)


def test_transfer_target_scores_are_paired_with_the_reference(tmp_path):
    def run(seed, target_mpjpe):
        record = _record(400.0, 20.0, 50.0, seed=seed)
        record["final"]["profiles"]["B"] |= {"loc_rmse_cm": 40.0, "top1": 30.0}
        entry = {"mpjpe_mm": target_mpjpe, "loc_rmse_cm": 60.0, "top1": 10.0}
        entry |= {"mean_predictor_mpjpe_mm": 2400.0, "mean_predictor_loc_rmse_cm": 250.0}
        target = {"overall": entry, "profiles": {"B": entry}, "scenes": ["E04"]}
        source = {**target, "scenes": ["E01"]}
        report = {"source": source, "target": target}
        record["analyses"] = {"transfer": {"settings": {}, "report": report}}
        return record

    experiment = load_experiment(
        _folder(tmp_path, {"reference": "a", "transfer": {"scenes": "E04"}})
    )
    runs = {
        "a": [run(s, 500.0 + s) for s in (0, 1, 2)],
        "b": [run(s, 520.0 + 2 * s) for s in (0, 1, 2)],
    }
    written = write_analyses(experiment, tmp_path, runs, [])
    assert [p.name for p in written] == ["transfer.csv", "paired.csv", "transfer-paired.csv"]
    rows = _rows(tmp_path / "transfer-paired.csv")
    mpjpe = [r for r in rows if r["metric"] == "mpjpe_mm"]
    assert [(r["method"], r["profile"], r["diffs"]) for r in mpjpe] == [
        ("b", "overall", "20 21 22"),
        ("b", "B", "20 21 22"),
    ]
    assert mpjpe[0]["verdict"] == "worse"
    # The source-side table pairs the final scores, equal here: no effect.
    source = _rows(tmp_path / "paired.csv")
    assert {r["verdict"] for r in source if r["profile"] == "overall"} == {"equivalent"}
