"""`umeda experiment`: conf files, the run loop (with a fake runner), summaries, analyses."""

import csv
import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import tomli_w
import torch

from umeda_flwr.config import PREDATING_VALUES, UmedaConfig
from umeda_flwr.experiment import (
    SUMMARY_COLUMNS,
    ExperimentError,
    FlowerRunner,
    app_defaults,
    global_metrics,
    load_experiment,
    packed_into_app,
    resolve,
    rounds_to_target,
    run_experiment,
    summarize,
    total_bytes,
)
from umeda_flwr.experiment.analysis import (
    paired_difference,
    paired_rows,
    plot_sweep,
    sweep_lines,
    write_paired,
)
from umeda_flwr.training import TensorData, drop_modalities

ROOT = Path(__file__).resolve().parents[1]
CONF = ROOT / "conf"
MAIN_METHODS = {
    "centralized",
    "local",
    "fedavg",
    "fedprox",
    "fedadam",
    "fedyogi",
    "fedavgm",
    "fedmedian",
    "scaffold",
    "dp-fedavg",
    "umeda",
    "umeda-no-sglt",
    "umeda-no-diffgno",
    "umeda-no-spdp",
}


@pytest.mark.parametrize("folder", sorted(p for p in CONF.iterdir() if p.is_dir()), ids=str)
def test_every_conf_file_is_a_valid_run_config(folder):
    experiment = load_experiment(folder)
    defaults = app_defaults(ROOT)
    for method in experiment.methods:
        config = resolve(experiment, method, 1, defaults)
        cfg = UmedaConfig.from_run_config(config)
        assert cfg.seed == 1 and cfg.privacy.test_seed == 1
        if method.x is not None:
            assert method.series


def test_main_has_every_method_with_three_seeds_and_states_privacy():
    experiment = load_experiment(CONF / "main")
    assert {m.name for m in experiment.methods} == MAIN_METHODS
    assert experiment.seeds == 3 and experiment.supernodes == 12
    for m in experiment.methods:
        assert "privacy.mechanism" in m.overrides, m.name
    defaults = app_defaults(ROOT)
    configs = {m.name: resolve(experiment, m, 0, defaults) for m in experiment.methods}
    baselines = ("fedavg", "fedprox", "fedadam", "fedyogi", "fedavgm", "fedmedian", "scaffold")
    for name in (*baselines, "dp-fedavg", "local", "centralized"):
        assert configs[name]["model.gate"] == "none", name
    assert configs["umeda"]["privacy.mechanism"] == "spdp"
    for key in ("privacy.epsilon", "privacy.clip", "privacy.scope", "privacy.calibration"):
        assert configs["umeda"][key] == configs["dp-fedavg"][key], key
    rounds = {c["num-server-rounds"] for c in configs.values()}
    steps = {c["local-steps"] for c in configs.values()}
    assert len(rounds) == 1 and len(steps) == 1  # one protocol for every method


def test_a_bad_method_file_names_the_file_and_key(tmp_path):
    (tmp_path / "bad.toml").write_text('model.gate = "medium"\n')
    experiment = load_experiment(tmp_path)
    with pytest.raises(ExperimentError, match=r"bad\.toml.*model\.gate"):
        resolve(experiment, experiment.methods[0], 0, app_defaults(ROOT))


def _record(mpjpe, top1, rmse, *, strategy="fedavg", rounds=((1, 150.0), (2, 90.0)), **cfg):
    config = UmedaConfig.from_run_config({"strategy": strategy, **cfg}).to_run_config()
    return {
        "config": config,
        "final": {
            "mpjpe_mm": mpjpe,
            "pa_mpjpe_mm": 100.0,
            "top1": top1,
            "loc_rmse_cm": rmse,
            "fed_mpjpe_mm": mpjpe + 1,
            "fed_loc_rmse_cm": rmse + 1,
            "mean_predictor_mpjpe_mm": 1300.0,
            "mean_predictor_loc_rmse_cm": 140.0,
            "scene_mean_predictor_mpjpe_mm": 1200.0,
            "scene_mean_predictor_loc_rmse_cm": 130.0,
            # Per-profile scores (the summaries ignore them).
            "profiles": {"B": {"mpjpe_mm": mpjpe, "n": 4, "mean_predictor_mpjpe_mm": 1300.0}},
            "wall_s": 10.0,
            "num_partitions": 12,
        },
        "rounds": [{"round": 0, "loc_rmse_cm": 400.0, "bytes_up": 0, "bytes_down": 0}]
        + [
            {
                "round": r,
                "loc_rmse_cm": v,
                "bytes_up": 1_000_000,
                "bytes_down": 2_000_000,
                "profiles": {"B": {"loc_rmse_cm": v, "n": 4}},
            }
            for r, v in rounds
        ],
    }


def test_summary_mean_and_sample_std(tmp_path):
    (tmp_path / "fedavg.toml").write_text('strategy = "fedavg"\n')
    experiment = load_experiment(tmp_path)
    runs = {"fedavg": [_record(500.0, 10.0, 60.0), _record(600.0, 20.0, 80.0)]}
    (row,) = summarize(experiment, runs)
    assert row["seeds"] == 2
    assert row["mpjpe_mm_mean"] == pytest.approx(550.0)
    assert row["mpjpe_mm_std"] == pytest.approx(np.std([500, 600], ddof=1))
    assert row["top1_mean"] == pytest.approx(15.0)
    assert row["loc_rmse_cm_std"] == pytest.approx(np.std([60, 80], ddof=1))
    assert row["privacy"] == "none"
    assert row["bytes_total_mb_mean"] == pytest.approx(6.0)
    (single,) = summarize(experiment, {"fedavg": [_record(500.0, 10.0, 60.0)]})
    assert single["mpjpe_mm_std"] == 0.0
    # A run whose clients never evaluate (fraction-evaluate = 0) has no fed_* scores.
    quiet = _record(500.0, 10.0, 60.0)
    quiet["final"] = {k: v for k, v in quiet["final"].items() if not k.startswith("fed_")}
    (row,) = summarize(experiment, {"fedavg": [quiet]})
    assert row["fed_mpjpe_mm_mean"] == "" and row["mpjpe_mm_mean"] == pytest.approx(500.0)
    # The pose against the mean pose: empty for runs made before it was recorded.
    assert row["rr_mpjpe_mm_mean"] == "" and row["mean_pose_rr_mpjpe_mm"] == ""
    posed = [_record(500.0, 10.0, 60.0), _record(600.0, 20.0, 80.0)]
    for record, rr in zip(posed, (110.0, 130.0), strict=True):
        refs = {"mean_pose_rr_mpjpe_mm": 160.0, "mean_pose_pa_mpjpe_mm": 120.0, "majority_top1": 8}
        record["final"].update({"rr_mpjpe_mm": rr, **refs})
    (row,) = summarize(experiment, {"fedavg": posed})
    assert row["rr_mpjpe_mm_mean"] == pytest.approx(120.0)
    assert row["mean_pose_rr_mpjpe_mm"] == 160.0 and row["majority_top1"] == 8.0


def test_local_runs_are_scored_by_their_clients_own_models():
    record = _record(3800.0, 7.0, 390.0, strategy="local")
    record["final"].update(
        {
            "fed_global-mpjpe_mm": 900.0,
            "fed_global-top1": 12.0,
            "fed_global-loc_rmse_cm": 100.0,
            "fed_global-pa_mpjpe_mm": 130.0,
        }
    )
    assert global_metrics(record) == {
        "mpjpe_mm": 900.0,
        "top1": 12.0,
        "loc_rmse_cm": 100.0,
        "pa_mpjpe_mm": 130.0,
    }


def test_rounds_and_bytes_to_target():
    record = _record(1.0, 1.0, 1.0, rounds=((1, 150.0), (2, 120.0), (3, 99.0), (4, 80.0)))
    assert rounds_to_target(record, 100.0) == 3
    assert total_bytes(record, 3) == 9_000_000
    assert rounds_to_target(record, 10.0) is None


def _tensor_data(present):
    n = len(next(iter(present.values())))
    from umeda_flwr.nn.model import SensorBatch

    return TensorData(
        batch=SensorBatch(
            inputs={k: torch.zeros(n, 2) for k in present},
            masks={k: torch.ones(n, 2, dtype=torch.bool) for k in present},
            present={k: torch.tensor(v) for k, v in present.items()},
        ),
        pose=torch.zeros(n, 17, 3),
        location=torch.zeros(n, 2),
        action=torch.zeros(n, dtype=torch.long),
    )


def test_drop_modalities_keeps_one_stream_and_leaves_single_sensor_samples():
    present = {"lidar": [True] * 200 + [False] * 50, "mmwave": [True] * 200 + [True] * 50}
    data = _tensor_data(present)
    same = drop_modalities(data, 0.0, generator=torch.Generator().manual_seed(0))
    assert same is data
    for rate in (0.5, 1.0):
        out = drop_modalities(data, rate, generator=torch.Generator().manual_seed(0))
        keep = torch.stack([out.batch.present["lidar"], out.batch.present["mmwave"]], 1)
        assert bool(keep.any(1).all())  # every sample keeps a stream
        assert bool(keep[200:, 1].all()) and not bool(keep[200:, 0].any())  # single sensor
        assert not bool((keep & ~torch.stack([data.batch.present[k] for k in present], 1)).any())
    half = drop_modalities(data, 0.5, generator=torch.Generator().manual_seed(0))
    both = int((half.batch.present["lidar"][:200] & half.batch.present["mmwave"][:200]).sum())
    assert 20 < both < 80  # about a quarter of the two-stream samples keep both


class FakeRunner:
    """Stands in for `flwr run`: writes a results.json whose numbers depend on the seed."""

    calls: list[str] = []
    configs: list[dict] = []
    supernodes: list[int] = []

    def __init__(self, app):
        self.closed = False

    def command(self, config_file, supernodes):
        return ["flwr", "run", ".", "--run-config", str(config_file)]

    def run(self, config_file, supernodes, log_file):
        import tomllib

        config = tomllib.loads(Path(config_file).read_text())
        FakeRunner.calls.append(config["run-name"])
        FakeRunner.configs.append(config)
        FakeRunner.supernodes.append(supernodes)
        log_file.write_text("ok\n")
        if config.get("lr") == 0.5:  # a method that crashes
            return 1
        run_dir = Path(config["output-dir"]) / config["run-name"]
        run_dir.mkdir(parents=True)
        record = _record(500.0 + config["seed"], 10.0, 60.0, strategy=config["strategy"])
        record["config"] = config
        record["final"]["num_partitions"] = supernodes
        (run_dir / "results.json").write_text(json.dumps(record))
        return 0

    def close(self):
        pass


def _experiment_folder(tmp_path, methods):
    folder = tmp_path / "conf" / "demo"
    folder.mkdir(parents=True)
    (folder / "_experiment.toml").write_text(tomli_w.dumps({"supernodes": 12, "seeds": 2}))
    for name, overrides in methods.items():
        (folder / f"{name}.toml").write_text(tomli_w.dumps(overrides))
    return folder


def _run_fake(experiment, out, **options):
    return run_experiment(
        experiment, out, app=ROOT, runner_factory=FakeRunner, echo=lambda s: None, **options
    )


def test_run_loop_resumes_forces_and_reuses(tmp_path):
    folder = _experiment_folder(tmp_path, {"a": {"strategy": "fedavg"}, "b": {"lr": 0.002}})
    out = tmp_path / "results" / "demo"
    FakeRunner.calls = []
    said: list[str] = []
    rows = run_experiment(
        load_experiment(folder), out, app=ROOT, runner_factory=FakeRunner, echo=said.append
    )
    # Seed-major order, one JSON per run, summary over both seeds.
    assert FakeRunner.calls == ["a-seed0", "b-seed0", "a-seed1", "b-seed1"]
    # Each run's line names the log that `flwr run` writes, to follow a long run.
    log = out / "flwr-outputs" / "a-seed0.log"
    assert f"[1/4] a-seed0: running (12 clients; its log: {log}) ..." in said
    assert log.read_text() == "ok\n"
    assert sorted(p.name for p in (out / "runs").iterdir()) == [
        "a-seed0.json",
        "a-seed1.json",
        "b-seed0.json",
        "b-seed1.json",
    ]
    assert rows[0]["mpjpe_mm_mean"] == pytest.approx(500.5)
    with (out / "summary.csv").open() as f:
        table = list(csv.DictReader(f))
    assert list(table[0]) == SUMMARY_COLUMNS and [r["method"] for r in table] == ["a", "b"]
    # Present runs are skipped; --force reruns them.
    FakeRunner.calls = []
    run_experiment(
        load_experiment(folder), out, app=ROOT, runner_factory=FakeRunner, echo=lambda s: None
    )
    assert FakeRunner.calls == []
    run_experiment(
        load_experiment(folder),
        out,
        app=ROOT,
        methods=["a"],
        seeds=1,
        force=True,
        runner_factory=FakeRunner,
        echo=lambda s: None,
    )
    assert FakeRunner.calls == ["a-seed0"]
    # A sibling experiment with the same method config reuses the stored run.
    other = _experiment_folder(tmp_path / "x", {"a": {"strategy": "fedavg"}})
    FakeRunner.calls = []
    _run_fake(load_experiment(other), tmp_path / "results" / "other", seeds=1)
    assert FakeRunner.calls == []
    assert (tmp_path / "results" / "other" / "runs" / "a-seed0.json").is_file()


def test_a_method_file_sets_its_own_supernodes(tmp_path):
    folder = _experiment_folder(
        tmp_path, {"a": {"strategy": "fedavg"}, "b": {"strategy": "fedavg", "supernodes": 48}}
    )
    experiment = load_experiment(folder)
    by_name = {m.name: m for m in experiment.methods}
    assert "supernodes" not in by_name["b"].overrides  # not a run-config key
    assert [experiment.supernodes_of(by_name[n]) for n in ("a", "b")] == [12, 48]
    # Same run config, so the two are told apart by their clients only.
    assert resolve(experiment, by_name["a"], 0, app_defaults(ROOT)) == resolve(
        experiment, by_name["b"], 0, app_defaults(ROOT)
    )
    FakeRunner.calls, FakeRunner.supernodes = [], []
    rows = _run_fake(experiment, tmp_path / "results" / "demo", seeds=1)
    assert FakeRunner.calls == ["a-seed0", "b-seed0"] and FakeRunner.supernodes == [12, 48]
    assert [r["clients"] for r in rows] == [12, 48]
    # A sibling's method is reused only from a run with its own number of clients.
    other = _experiment_folder(
        tmp_path / "x",
        {
            "c": {"strategy": "fedavg", "supernodes": 48},
            "d": {"strategy": "fedavg", "supernodes": 24},
        },
    )
    FakeRunner.calls, FakeRunner.supernodes = [], []
    _run_fake(load_experiment(other), tmp_path / "results" / "other", seeds=1)
    assert FakeRunner.calls == ["d-seed0"] and FakeRunner.supernodes == [24]
    reused = json.loads((tmp_path / "results" / "other" / "runs" / "c-seed0.json").read_text())
    assert reused["final"]["num_partitions"] == 48


@pytest.mark.parametrize("value", [0, -3, 2.5, "12", True])
def test_a_bad_method_supernodes_names_the_file(tmp_path, value):
    (tmp_path / "big.toml").write_text(tomli_w.dumps({"strategy": "fedavg", "supernodes": value}))
    with pytest.raises(ExperimentError, match=r"big\.toml.*supernodes"):
        load_experiment(tmp_path)


def test_summary_reports_clients_replies_and_server_time_per_round(tmp_path):
    (tmp_path / "a.toml").write_text('strategy = "fedavg"\n')
    experiment = load_experiment(tmp_path)
    runs = []
    for replies, seconds in (((3, 1), (0.5, 0.1)), ((2, 2), (0.2, 0.4))):
        record = _record(500.0, 10.0, 60.0)
        record["final"]["num_partitions"] = 96
        for entry, n, s in zip(record["rounds"][1:], replies, seconds, strict=True):
            entry["aggregate_s"] = s
            # Evaluate replies are not aggregated into the model: they do not count.
            entry["clients"] = [{"phase": "train"}] * n + [{"phase": "evaluate"}] * 5
        runs.append(record)
    (row,) = summarize(experiment, {"a": runs})
    assert row["clients"] == 96
    assert row["trained_per_round_mean"] == pytest.approx(((3 + 1) / 2 + (2 + 2) / 2) / 2)
    assert row["aggregate_s_mean"] == pytest.approx(((0.5 + 0.1) / 2 + (0.2 + 0.4) / 2) / 2)


def test_a_relative_init_from_is_resolved_where_the_experiment_runs(tmp_path, monkeypatch):
    # The ServerApp runs from another folder, so `flwr run` must get an absolute path.
    folder = _experiment_folder(tmp_path, {"a": {"init-from": "public/model.pt"}})
    monkeypatch.chdir(tmp_path)
    FakeRunner.configs = []
    run_experiment(
        load_experiment(folder),
        tmp_path / "out",
        app=ROOT,
        seeds=1,
        runner_factory=FakeRunner,
        echo=lambda s: None,
    )
    assert FakeRunner.configs[0]["init-from"] == str(tmp_path / "public" / "model.pt")


def test_a_results_folder_that_flwr_run_would_pack_is_refused(tmp_path):
    app = tmp_path / "app"
    app.mkdir()
    shutil.copyfile(ROOT / "pyproject.toml", app / "pyproject.toml")
    (app / ".gitignore").write_text("# run folders\nresults/*/flwr-outputs/\n")
    folder = _experiment_folder(tmp_path, {"a": {"strategy": "fedavg"}})
    assert packed_into_app(app / "results" / "demo" / "flwr-outputs", app) is None
    assert packed_into_app(tmp_path / "elsewhere" / "flwr-outputs", app) is None
    assert packed_into_app(app / "mine" / "flwr-outputs", app) == "mine/flwr-outputs"
    FakeRunner.calls = []
    with pytest.raises(ExperimentError, match="mine/flwr-outputs/ inside the Flower app"):
        run_experiment(
            load_experiment(folder),
            app / "mine",
            app=app,
            runner_factory=FakeRunner,
            echo=lambda s: None,
        )
    assert FakeRunner.calls == [] and not (app / "mine").exists()
    # Rewriting the summary runs nothing, so it is allowed there.
    run_experiment(load_experiment(folder), app / "mine", app=app, run=False, echo=lambda s: None)


def test_a_failing_run_does_not_stop_the_others(tmp_path):
    folder = _experiment_folder(tmp_path, {"bad": {"lr": 0.5}, "good": {"strategy": "fedavg"}})
    FakeRunner.calls = []
    with pytest.raises(ExperimentError, match="bad-seed0"):
        run_experiment(
            load_experiment(folder),
            tmp_path / "out",
            app=ROOT,
            seeds=1,
            runner_factory=FakeRunner,
            echo=lambda s: None,
        )
    assert FakeRunner.calls == ["bad-seed0", "good-seed0"]
    assert (tmp_path / "out" / "runs" / "good-seed0.json").is_file()


@pytest.mark.e2e
def test_experiment_runs_scaffold_through_flwr_run_and_stops_its_superlink(tmp_path):
    from tests.support import SMALL_RUN, app_dir, pids_mentioning

    folder = tmp_path / "conf" / "e2e"
    folder.mkdir(parents=True)
    base = dict(kv.split("=") for kv in SMALL_RUN.split())
    (folder / "_base.toml").write_text("\n".join(f"{k} = {v}" for k, v in base.items()) + "\n")
    (folder / "_experiment.toml").write_text('base = ["_base.toml"]\nsupernodes = 3\n')
    (folder / "scaffold.toml").write_text(
        'strategy = "scaffold"\nmodel.gate = "none"\nprivacy.mechanism = "none"\n'
    )
    homes = []

    class Recording(FlowerRunner):
        def __init__(self, app):
            super().__init__(app, timeout=400)
            homes.append(str(self.home))

    out = tmp_path / "results" / "e2e"
    lines = []
    rows = run_experiment(
        load_experiment(folder), out, app=app_dir(), runner_factory=Recording, echo=lines.append
    )
    record = json.loads((out / "runs" / "scaffold-seed0.json").read_text())
    assert record["config"]["strategy"] == "scaffold" and len(record["rounds"]) == 3
    # SCAFFOLD's replies (two ArrayRecords) were aggregated in both rounds.
    assert all(not r["failures"] for r in record["rounds"][1:]), record["rounds"]
    assert record["rounds"][2]["mpjpe_mm"] != record["rounds"][1]["mpjpe_mm"]
    assert rows[0]["seeds"] == 1 and rows[0]["mpjpe_mm_mean"] == record["final"]["mpjpe_mm"]
    assert any("done in" in line for line in lines)
    assert homes and not pids_mentioning(homes[0])


def test_no_run_only_rewrites_the_summary(tmp_path):
    folder = _experiment_folder(tmp_path, {"a": {"strategy": "fedavg"}})
    FakeRunner.calls = []
    rows = run_experiment(
        load_experiment(folder),
        tmp_path / "out",
        app=ROOT,
        run=False,
        runner_factory=FakeRunner,
        echo=lambda s: None,
    )
    assert FakeRunner.calls == [] and rows == []
    assert (tmp_path / "out" / "summary.csv").is_file()


def test_comm_csv_has_rounds_and_megabytes_to_the_target(tmp_path):
    from umeda_flwr.experiment.analysis import write_comm
    from umeda_flwr.experiment.spec import Experiment

    def record(rmse_by_round):
        rounds = [{"round": 0, "loc_rmse_cm": 99.0, "bytes_up": 0, "bytes_down": 0}]
        rounds += [
            {"round": i, "loc_rmse_cm": v, "bytes_up": 1_000_000, "bytes_down": 500_000}
            for i, v in enumerate(rmse_by_round, start=1)
        ]
        final = {"mpjpe_mm": 1.0, "top1": 2.0, "loc_rmse_cm": rmse_by_round[-1]}
        return {"rounds": rounds, "final": {**final, "pa_mpjpe_mm": 3.0}}

    experiment = Experiment(name="comm", folder=tmp_path, methods=[], target_loc_rmse_cm=40.0)
    runs = {"fast": [record([60.0, 35.0, 30.0])], "never": [record([80.0, 70.0, 65.0])]}
    paths = write_comm(experiment, runs, tmp_path)
    assert [p.name for p in paths] == ["comm.csv", "comm.png"] and paths[1].is_file()
    with paths[0].open() as f:
        rows = list(csv.DictReader(f))
    assert [r["method"] for r in rows] == ["fast", "never"]
    assert rows[0]["rounds_to_target"] == "2" and rows[0]["mb_to_target"] == "3"
    assert rows[1]["rounds_to_target"] == "" and rows[1]["mb_to_target"] == ""
    assert rows[0]["rounds_run"] == "3" and rows[0]["mb_per_round"] == "1.5"


# --------------------------------------------------------------------------- paired statistics

T_975_2 = 4.302652729911275  # Student's t, 97.5 % quantile, 2 degrees of freedom (tables)


def test_paired_difference_is_a_t_interval_and_its_verdict_follows_the_rule():
    lower = paired_difference([-10.0, -12.0, -11.0], better=-1)
    half = T_975_2 * 1.0 / 3**0.5
    assert lower["mean_diff"] == pytest.approx(-11.0)
    assert (lower["ci_low"], lower["ci_high"]) == pytest.approx((-11 - half, -11 + half))
    assert lower["verdict"] == "better" and lower["better_seeds"] == 3 and lower["n"] == 3
    assert paired_difference([-10.0, -12.0, -11.0], better=1)["verdict"] == "worse"
    assert paired_difference([5.0, -5.0, 1.0], better=-1)["verdict"] == "not resolved"
    # An interval inside the margin is no effect; one that crosses it is not resolved.
    small = [0.1, -0.1, 0.05]
    assert paired_difference(small, better=-1, margin=1.0)["verdict"] == "equivalent"
    assert paired_difference(small, better=-1, margin=0.1)["verdict"] == "not resolved"
    # A real but negligible difference is no effect too.
    assert paired_difference([0.1, 0.12, 0.11], better=-1, margin=1.0)["verdict"] == "equivalent"
    assert paired_difference([0.1, 0.12, 0.11], better=-1)["verdict"] == "worse"
    single = paired_difference([-3.0], better=-1)
    assert single["verdict"] == "not resolved" and single["ci_low"] == ""


def _scored(mpjpe, top1, rmse, seed):
    record = _record(mpjpe, top1, rmse, seed=seed)
    record["final"]["profiles"] = {
        "B": {"mpjpe_mm": mpjpe / 2, "top1": top1 + 1, "loc_rmse_cm": rmse / 2},
        "A-wifi": {"mpjpe_mm": mpjpe * 2, "top1": top1 - 1, "loc_rmse_cm": rmse * 2},
    }
    return record


def test_paired_rows_pair_seeds_and_sweep_points_with_the_reference(tmp_path):
    for name in ("umeda@0.5", "umeda@1", "fedavg@0.5", "fedavg@2"):
        (tmp_path / f"{name}.toml").write_text('strategy = "fedavg"\n')
    (tmp_path / "_experiment.toml").write_text('reference = "umeda"\n')
    experiment = load_experiment(tmp_path)
    assert experiment.reference_of("fedavg@0.5") == "umeda@0.5"
    assert experiment.reference_of("fedavg@2") is None  # umeda has no point at 2
    assert experiment.reference_of("umeda@0.5") is None
    runs = {
        "umeda@0.5": [_scored(100.0 + s, 50.0, 10.0, s) for s in (0, 1, 2)],
        # Seed 3 has no partner and is left out.
        "fedavg@0.5": [_scored(110.0 + 2 * s, 40.0, 10.0, s) for s in (0, 1, 3)],
    }
    rows = paired_rows(experiment, runs)
    assert {(r["metric"], r["profile"]) for r in rows} == {
        (m, p) for m in ("mpjpe_mm", "loc_rmse_cm", "top1") for p in ("overall", "B", "A-wifi")
    }
    overall = next(r for r in rows if (r["metric"], r["profile"]) == ("mpjpe_mm", "overall"))
    assert overall["reference"] == "umeda@0.5" and overall["seeds"] == "0 1"
    assert overall["diffs"] == "10 11" and overall["mean_diff"] == pytest.approx(10.5)
    wifi = next(r for r in rows if (r["metric"], r["profile"]) == ("mpjpe_mm", "A-wifi"))
    assert wifi["diffs"] == "20 22"
    top1 = next(r for r in rows if (r["metric"], r["profile"]) == ("top1", "overall"))
    assert top1["better_seeds"] == 0 and top1["mean_diff"] == pytest.approx(-10.0)
    path = write_paired(experiment, runs, tmp_path / "paired.csv")
    assert path.read_text().splitlines()[0].startswith("method,reference,metric,profile,seeds")
    (tmp_path / "_experiment.toml").write_text('reference = "nobody"\n')
    with pytest.raises(ExperimentError, match="reference 'nobody' is neither"):
        load_experiment(tmp_path)


def test_a_stored_run_that_predates_a_key_is_reused_at_that_keys_default(tmp_path):
    from umeda_flwr.experiment.runner import find_reusable

    experiment = load_experiment(_experiment_folder(tmp_path, {"a": {"lr": 0.002}}))
    config = resolve(experiment, experiment.methods[0], 0, app_defaults(ROOT))
    old = tmp_path / "results" / "old" / "runs"
    old.mkdir(parents=True)
    stored = {k: v for k, v in config.items() if k != "data.scenes"}  # made before the key
    (old / "a-seed0.json").write_text(
        json.dumps({"config": stored, "final": {"num_partitions": 12}})
    )
    out = tmp_path / "results" / "new"
    assert find_reusable(out, config, 12) == old / "a-seed0.json"
    assert find_reusable(out, {**config, "data.scenes": "E01,E02"}, 12) is None
    assert find_reusable(out, config, 3) is None
    # A run made before a key whose new default changed the computation ran at the old value.
    assert config["aggregation.locator-momentum"] != 0.0 and config["logit-adjustment"]
    older = {k: v for k, v in stored.items() if k not in PREDATING_VALUES}
    (old / "a-seed0.json").write_text(
        json.dumps({"config": older, "final": {"num_partitions": 12}})
    )
    assert find_reusable(out, config, 12) is None
    assert find_reusable(out, {**config, **PREDATING_VALUES}, 12) == old / "a-seed0.json"
    # A stored key the code no longer knows matches nothing.
    stored["gone-key"] = 1
    (old / "a-seed0.json").write_text(
        json.dumps({"config": stored, "final": {"num_partitions": 12}})
    )
    assert find_reusable(out, config, 12) is None


def test_missing_pairs_each_methods_loss_with_the_references(tmp_path, monkeypatch):
    from umeda_flwr.experiment import analysis

    folder = tmp_path / "conf"
    folder.mkdir()
    (folder / "_experiment.toml").write_text(
        'seeds = 2\ntest-missing = [0.0, 0.5, 1.0]\nreference = "ref"\n'
    )
    (folder / "a.toml").write_text('strategy = "fedavg"\n')
    (folder / "ref.toml").write_text('strategy = "fedprox"\n')
    experiment = load_experiment(folder)
    # MPJPE grows by `loss` per unit drop rate on B; A-lidar (one sensor) never changes.
    loss = {("fedavg", 0): 30.0, ("fedavg", 1): 50.0, ("fedprox", 0): 40.0, ("fedprox", 1): 80.0}

    def fake_scores(record, rates, *, seed):
        grow = loss[(record["config"]["strategy"], seed)]
        rows = []
        for rate in rates:
            b = {
                "mpjpe_mm": 100 + grow * rate,
                "pa_mpjpe_mm": 90.0,
                "top1": 50 - 10 * rate,
                "loc_rmse_cm": 6 + rate,
            }
            lidar = {"mpjpe_mm": 150.0, "pa_mpjpe_mm": 95.0, "top1": 40.0, "loc_rmse_cm": 7.0}
            overall = {k: (b[k] + lidar[k]) / 2 for k in b}
            for profile, values in (("overall", overall), ("B", b), ("A-lidar", lidar)):
                rows.append({"rate": rate, "profile": profile, **values})
        return rows

    monkeypatch.setattr(analysis, "missing_modality_scores", fake_scores)
    runs = {
        name: [_record(1.0, 1.0, 1.0, strategy=strategy, seed=s) for s in (0, 1)]
        for name, strategy in (("a", "fedavg"), ("ref", "fedprox"))
    }
    written = analysis.write_missing(experiment, runs, tmp_path, echo=lambda s: None)
    assert [p.name for p in written] == ["missing.csv", "missing.png", "missing-paired.csv"]
    with (tmp_path / "missing.csv").open() as f:
        table = list(csv.DictReader(f))
    assert len(table) == 2 * 2 * 3 * 3  # methods x seeds x rates x (overall + 2 profiles)
    with (tmp_path / "missing-paired.csv").open() as f:
        paired = {(r["metric"], r["profile"]): r for r in csv.DictReader(f)}
    assert {p for _, p in paired} == {"overall", "B"}  # A-lidar loses nothing to pair
    b = paired[("mpjpe_mm", "B")]
    # a loses 30 / 50 mm, the reference 40 / 80 mm: a loses 10 / 30 mm less.
    assert [float(d) for d in b["diffs"].split()] == pytest.approx([-10.0, -30.0])
    assert float(b["mean_diff"]) == pytest.approx(-20.0) and b["better_seeds"] == "2"
    overall = paired[("mpjpe_mm", "overall")]
    assert [float(d) for d in overall["diffs"].split()] == pytest.approx([-5.0, -15.0])
    # The same loss of top-1 on both: no difference.
    assert float(paired[("top1", "B")]["mean_diff"]) == pytest.approx(0.0)


def test_missing_scores_start_at_the_servers_own_per_profile_scores(tmp_path):
    from tests.support import TINY_RUN
    from umeda_flwr.data.federation import load_global, num_actions
    from umeda_flwr.evaluation import profile_of
    from umeda_flwr.experiment.analysis import missing_modality_scores
    from umeda_flwr.nn.model import build_model, feature_seed
    from umeda_flwr.training import evaluate_groups, to_tensors

    cfg = UmedaConfig.from_run_config({**TINY_RUN, "data.global-test-samples": 64})
    model = build_model(cfg.model, num_actions=num_actions(cfg), seed=7)
    torch.save(model.state_dict(), tmp_path / "model.pt")
    record = {"config": cfg.to_run_config(), "final": {}, "experiment": {"run_dir": str(tmp_path)}}
    rows = missing_modality_scores(record, [0.0, 1.0], seed=3)
    table = {(r["rate"], r["profile"]): r for r in rows}
    assert {p for _, p in table} == {"overall", "A-wifi", "A-lidar", "B", "C"}
    # Rate 0 is the model as the server scores it, computed here the training module's way.
    model.redraw_features(feature_seed(cfg.seed, cfg.model.feature_redraw, cfg.num_server_rounds))
    groups = load_global(cfg)
    expected = {"overall": evaluate_groups(model, [to_tensors(d) for _, d in groups])}
    for profile in ("A-lidar", "B"):
        mine = [to_tensors(d) for name, d in groups if profile_of(name) == profile]
        expected[profile] = evaluate_groups(model, mine)
    for profile, values in expected.items():
        for metric in ("mpjpe_mm", "loc_rmse_cm", "top1"):
            assert table[(0.0, profile)][metric] == pytest.approx(values[metric], rel=1e-5)
    # One sensor: nothing to drop. Two (B: LiDAR + mmWave): every sample loses one.
    assert table[(1.0, "A-lidar")]["mpjpe_mm"] == table[(0.0, "A-lidar")]["mpjpe_mm"]
    assert table[(1.0, "B")]["mpjpe_mm"] != table[(0.0, "B")]["mpjpe_mm"]


def test_a_sweeps_plain_methods_are_its_reference_lines(tmp_path):
    for name in ("central@8", "central@0.5", "central@2", "local@8", "clip-only", "no-dp"):
        (tmp_path / f"{name}.toml").write_text('strategy = "fedavg"\n')
    experiment = load_experiment(tmp_path)

    def row(method, mpjpe):
        return {
            "method": method,
            "mpjpe_mm_mean": mpjpe,
            "mpjpe_mm_std": 0.0,
            "loc_rmse_cm_mean": mpjpe / 10,
            "loc_rmse_cm_std": 0.0,
        }

    rows = [
        row("no-dp", 283.0),
        row("central@8", 296.0),
        row("clip-only", 288.0),
        row("central@0.5", 699.0),
        row("local@8", 642.0),
        row("central@2", 355.0),
    ]
    curves, references = sweep_lines(experiment, rows)
    assert list(curves) == ["central", "local"]
    assert [x for x, _ in curves["central"]] == [0.5, 2.0, 8.0]
    assert [r["mpjpe_mm_mean"] for _, r in curves["central"]] == [699.0, 355.0, 296.0]
    assert [r["method"] for r in references] == ["clip-only", "no-dp"]
    png = plot_sweep(experiment, rows, tmp_path / "sweep.png")
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
