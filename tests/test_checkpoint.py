"""Checkpoints and resume: the real ServerApp `main` and ClientApp code, run in-process.

`LocalGrid` delivers each message to the real ClientApp in this process (one Context per
node, kept across rounds like a SuperNode's), so a whole run takes seconds and a resumed
run can be compared with an uninterrupted one bit for bit.
"""

import json
import math
from pathlib import Path

import numpy as np
import pytest
import tomllib
import torch
from flwr.app import Context, MessageType, RecordDict
from flwr.serverapp.strategy import FedAdam
from flwr.supercore.task_identity import TaskIdentity

from clients import client_app, guard
from strategies.baselines import FedAdamSameDtypes, FedAvgMSameDtypes, FedYogiSameDtypes
from strategies.run import RunStrategy
from tests.support import LocalGrid
from umeda_flwr import server_app
from umeda_flwr.checkpoint import (
    Checkpoint,
    load_checkpoint,
    prior_releases,
    prior_releases_config,
    restore_strategy_state,
    save_checkpoint,
    strategy_state,
)
from umeda_flwr.config import CHECKPOINT_FILE, PREDATING_VALUES, ConfigError, UmedaConfig
from umeda_flwr.messages import PRIOR_RELEASES
from umeda_flwr.nn.model import build_model

ROOT = Path(__file__).resolve().parents[1]
TINY = {
    "local-steps": 2,
    "batch-size": 16,
    "data.samples-per-client": 24,
    "data.global-test-samples": 16,
    "model.d-model": 16,
    "model.heads": 2,
    "model.layers": 1,
    "model.features": 8,
    "diffusion.rank": 2,
    "diffusion.width": 32,
    "diffusion.finetune-steps": 3,
    "diffusion.steps": 5,
    "diffusion.num-samples": 2,
    "privacy.rank": 2,
    # These tests stop a run early by giving it fewer rounds; the lr schedules depend on the
    # run's length, so its rounds would train at other rates than the full run's, and its
    # last round would add a federated evaluation that the full run has not.
    "lr-schedule": "constant",
    "locator-lr-schedule": "constant",
    "evaluate-every": 1,
}


def run_config(**overrides):
    with open(ROOT / "pyproject.toml", "rb") as f:
        table = tomllib.load(f)["tool"]["flwr"]["app"]["config"]

    def flat(t, prefix=""):
        out = {}
        for k, v in t.items():
            out.update(flat(v, f"{prefix}{k}.") if isinstance(v, dict) else {prefix + k: v})
        return out

    return {**flat(table), **TINY, **overrides}


@pytest.fixture(autouse=True)
def task_identity():
    """What a ServerApp process has: Flower's Message() reads the run and node from it."""
    saved = (TaskIdentity._run_id, TaskIdentity._node_id, TaskIdentity._task_id)
    threads = torch.get_num_threads()
    TaskIdentity.run_id, TaskIdentity.node_id, TaskIdentity.task_id = 1, 0, 1
    # Server and clients share this process; one thread each avoids oversubscribing CI.
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)
    TaskIdentity._run_id, TaskIdentity._node_id, TaskIdentity._task_id = saved


def run_server(config, num_nodes=3, client_fn=None, node_ids=None):
    grid = LocalGrid(config, num_nodes, client_fn or client_app.app, node_ids=node_ids)
    context = Context(run_id=1, node_id=0, node_config={}, state=RecordDict(), run_config=config)
    server_app.main(grid, context)
    return grid


def _results(run_dir):
    return json.loads((run_dir / "results.json").read_text())


def _same_scores(a, b):
    keys = ("mpjpe_mm", "pa_mpjpe_mm", "top1", "loc_rmse_cm", "train_loss", "fed_mpjpe_mm")
    return [(r["round"], *(r.get(k) for k in keys)) for r in a] == [
        (r["round"], *(r.get(k) for k in keys)) for r in b
    ]


@pytest.mark.parametrize(
    ("rounds", "extra", "num_nodes"),
    [
        (3, {}, 3),
        (2, {"privacy.mechanism": "spdp", "privacy.test-seed": 5, "privacy.epsilon": 8.0}, 3),
        # 2 of 5 clients per round; the resumed SuperLink gives the nodes new IDs.
        (3, {"fraction-train": 0.4}, 5),
    ],
    ids=["umeda-3-vs-2+1", "umeda-spdp-2-vs-1+1", "umeda-sampled-3-vs-2+1"],
)
def test_resumed_run_ends_exactly_like_an_uninterrupted_one(tmp_path, rounds, extra, num_nodes):
    # Prepare: an uninterrupted run, and a run of the same seeds stopped one round early.
    base = {"output-dir": str(tmp_path), **extra}
    whole_cfg = run_config(**base, **{"num-server-rounds": rounds, "run-name": "whole"})
    run_server(whole_cfg, num_nodes)
    run_server(
        run_config(**base, **{"num-server-rounds": rounds - 1, "run-name": "part"}), num_nodes
    )
    part = tmp_path / "part"
    stopped = load_checkpoint(part / CHECKPOINT_FILE)
    assert stopped.server_round == rounds - 1
    assert stopped.strategy_state["diffgno"]["rounds"] == rounds - 1
    # Execute: resume the shorter run to the full length.
    # New node IDs, in another order than the partitions (the first run's are in order).
    new_ids = [7_000_000 + 17 * int(r) for r in np.random.default_rng(1).permutation(num_nodes)]
    grid = run_server(
        run_config(**base, **{"num-server-rounds": rounds, "resume": str(part)}),
        num_nodes,
        node_ids=new_ids,
    )
    # Assert: clients were asked for the last round only, under its true number ...
    sent = [m for m in grid.sent if m.metadata.message_type != MessageType.QUERY]
    assert {int(m.content["config"]["server-round"]) for m in sent} == {rounds}
    # ... the last round changed the model (so equality below is not trivial) ...
    whole_model = torch.load(tmp_path / "whole" / "model.pt")
    assert not all(torch.equal(whole_model[k], stopped.arrays[k]) for k in whole_model)
    # ... and the runs end with bit-identical weights and identical per-round scores.
    part_model = torch.load(part / "model.pt")
    assert whole_model.keys() == part_model.keys()
    for key in whole_model:
        assert torch.equal(whole_model[key], part_model[key]), key
    whole, resumed = _results(tmp_path / "whole"), _results(part)
    assert [r["round"] for r in resumed["rounds"]] == list(range(rounds + 1))
    assert _same_scores(whole["rounds"], resumed["rounds"])
    for key in ("mpjpe_mm", "top1", "loc_rmse_cm", "rounds"):
        assert whole["final"][key] == resumed["final"][key], key
    trained = [
        [sorted(c["partition-id"] for c in r["clients"] if c["phase"] == "train") for r in x]
        for x in (whole["rounds"][1:], resumed["rounds"][1:])
    ]
    assert trained[0] == trained[1]
    assert {len(t) for t in trained[0]} == {max(1, int(num_nodes * base.get("fraction-train", 1)))}
    if "privacy.mechanism" in extra:
        # The resumed clients continued their privacy ledgers: same cumulative epsilon.
        assert whole["rounds"][-1]["epsilon"] == resumed["rounds"][-1]["epsilon"]
        assert resumed["rounds"][-1]["epsilon"] > resumed["rounds"][1]["epsilon"]
    final = load_checkpoint(part / CHECKPOINT_FILE)
    assert final.server_round == rounds and all(math.isfinite(r["mpjpe_mm"]) for r in final.rounds)


def test_checkpoint_is_written_atomically_and_round_trips(tmp_path):
    # Prepare
    arrays = {"w": torch.arange(6.0).reshape(2, 3), "i": torch.tensor([1, 2])}
    rounds = [{"round": 1, "clients": [{"phase": "train", "partition-id": 0, "epsilon": 1.0}]}]
    ckpt = Checkpoint(1, arrays, {"custom": {"x": torch.ones(2)}}, rounds, {"seed": 0}, 2.5)
    # Execute
    path = save_checkpoint(tmp_path, ckpt)
    (tmp_path / (CHECKPOINT_FILE + ".tmp")).write_bytes(b"half-written garbage")
    back = load_checkpoint(path)
    # Assert
    assert path.name == CHECKPOINT_FILE and back.server_round == 1
    assert torch.equal(back.arrays["w"], arrays["w"]) and back.arrays["i"].dtype == torch.int64
    assert back.rounds == rounds and back.config == {"seed": 0} and back.elapsed_s == 2.5
    assert back.releases == {0: 1}


def test_corrupt_checkpoint_is_a_config_error_naming_resume(tmp_path):
    (tmp_path / CHECKPOINT_FILE).write_bytes(b"not a checkpoint")
    with pytest.raises(ConfigError, match="resume") as err:
        load_checkpoint(tmp_path / CHECKPOINT_FILE)
    assert err.value.key == "resume"


def _fake_finished_run(folder, **overrides):
    """A run folder whose checkpoint says round 1 of a run with ``overrides`` is done."""
    folder.mkdir()
    config = UmedaConfig.from_run_config(run_config(**overrides)).to_run_config()
    save_checkpoint(folder, Checkpoint(1, {"w": torch.zeros(2)}, None, [], config, 0.0))
    return str(folder)


def test_resume_checks_folder_checkpoint_and_config(tmp_path):
    # Not a folder, a folder without a checkpoint: named errors before anything runs.
    with pytest.raises(ConfigError, match="resume.*not a folder"):
        UmedaConfig.from_run_config({"resume": str(tmp_path / "nope")}).check_resume()
    with pytest.raises(ConfigError, match=f"resume.*no {CHECKPOINT_FILE}"):
        UmedaConfig.from_run_config({"resume": str(tmp_path)}).check_resume()
    assert UmedaConfig().check_resume() is None
    # A finished 1-round run cannot be "resumed" to 1 round, nor with another setting.
    done = _fake_finished_run(tmp_path / "done", **{"num-server-rounds": 1})
    with pytest.raises(ConfigError, match="num-server-rounds > 1"):
        run_server(run_config(**{"num-server-rounds": 1, "resume": done}))
    with pytest.raises(ConfigError, match=f"lr: {UmedaConfig().lr} -> 0.5"):
        run_server(run_config(**{"num-server-rounds": 2, "resume": done, "lr": 0.5}))


def test_total_calibration_cannot_change_its_planned_rounds(tmp_path):
    kw = {"privacy.mechanism": "spdp", "privacy.calibration": "total", "privacy.epsilon": 50.0}
    done = _fake_finished_run(tmp_path / "t", **kw, **{"num-server-rounds": 1})
    with pytest.raises(ConfigError, match="calibration='total'"):
        run_server(run_config(**kw, **{"num-server-rounds": 2, "resume": done}))


def test_prior_releases_count_train_replies_with_epsilon():
    rounds = [
        {"round": 0},
        {
            "round": 1,
            "clients": [
                {"phase": "train", "partition-id": 0, "epsilon": 1.0},
                {"phase": "train", "partition-id": 2, "epsilon": 1.0},
                {"phase": "evaluate", "partition-id": 0},
                {"phase": "train", "partition-id": 1},  # no DP: not a release
            ],
        },
        {"round": 2, "clients": [{"phase": "train", "partition-id": 2, "epsilon": 2.0}]},
    ]
    assert prior_releases(rounds) == {0: 1, 2: 2}
    assert prior_releases_config({0: 1, 2: 2}) == {PRIOR_RELEASES: [1, 0, 2]}
    assert prior_releases_config({}) == {}


def test_client_starts_its_ledger_from_the_servers_release_count():
    # Prepare: a fresh client context (no ledger-dir) and a train message that says
    # partition 0 released 3x.
    config = run_config(**{"privacy.mechanism": "spdp", "privacy.test-seed": 1})
    grid = LocalGrid(config, 1, client_app.app)
    cfg = UmedaConfig.from_run_config(config)
    calibration = guard._calibration(cfg)
    prior = RecordDict({"c": _cfg_record({PRIOR_RELEASES: [3]})})["c"]
    context = grid.contexts[1000]
    ledger = guard._open_ledger({}, context, 0, "run", prior, calibration)
    # Assert
    assert ledger.count("run") == 3
    fresh = guard._open_ledger({}, context, 0, "run", _cfg_record({}), calibration)
    assert fresh.count() == 0


def _cfg_record(d):
    from flwr.app import ConfigRecord

    return ConfigRecord(d)


def test_fedyogi_moments_and_fedavgm_momentum_survive_a_checkpoint():
    yogi = FedYogiSameDtypes()
    yogi.m_t, yogi.v_t = {"w": np.ones(2, np.float32)}, {"w": np.full(2, 3.0, np.float32)}
    fresh = FedYogiSameDtypes()
    restore_strategy_state(fresh, strategy_state(yogi))
    np.testing.assert_array_equal(fresh.v_t["w"], yogi.v_t["w"])
    avgm = FedAvgMSameDtypes(server_momentum=0.9)
    assert strategy_state(avgm) == {"fedavgm": {"momentum": None}}
    avgm.momentum_vector = [np.ones(2, np.float32), np.arange(3, dtype=np.float32)]
    fresh = FedAvgMSameDtypes(server_momentum=0.9)
    restore_strategy_state(fresh, strategy_state(avgm))
    assert [m.tolist() for m in fresh.momentum_vector] == [[1.0, 1.0], [0.0, 1.0, 2.0]]


def test_fedadam_moments_survive_a_checkpoint():
    # Prepare
    strategy = FedAdamSameDtypes()
    strategy.m_t = {"w": np.ones(3, dtype=np.float32)}
    strategy.v_t = {"w": np.full(3, 2.0, dtype=np.float32)}
    # Execute
    state = strategy_state(strategy)
    fresh = FedAdamSameDtypes()
    restore_strategy_state(fresh, state)
    # Assert
    np.testing.assert_array_equal(fresh.m_t["w"], strategy.m_t["w"])
    np.testing.assert_array_equal(fresh.v_t["w"], strategy.v_t["w"])


def test_run_strategy_offset_shifts_every_round_number():
    seen = []

    class Recorder(FedAdam):
        def configure_train(self, server_round, arrays, config, grid):
            seen.append(("ct", server_round))
            return []

        def configure_evaluate(self, server_round, arrays, config, grid):
            seen.append(("ce", server_round))
            return []

    s = RunStrategy(Recorder(), num_rounds=10, offset=4, evaluate_every=3)
    s.configure_train(1, None, None, None)
    s.configure_evaluate(2, None, None, None)  # run round 6: the clients evaluate
    s.configure_evaluate(3, None, None, None)  # run round 7: they do not
    assert seen == [("ct", 5), ("ce", 6)]


def test_init_from_starts_the_run_from_that_model_and_refuses_one_that_does_not_fit(tmp_path):
    public = build_model(UmedaConfig.from_run_config(run_config()).model, num_actions=12, seed=9)
    torch.save(public.state_dict(), tmp_path / "model.pt")
    cfg = UmedaConfig.from_run_config(run_config(**{"init-from": str(tmp_path)}))
    assert cfg.check_init_from() == tmp_path / "model.pt"
    model = build_model(cfg.model, num_actions=12, seed=0)
    server_app.load_initial_model(model, cfg.check_init_from())
    assert all(torch.equal(model.state_dict()[k], v) for k, v in public.state_dict().items())
    wider = build_model(
        UmedaConfig.from_run_config(run_config(**{"model.d-model": 32})).model, num_actions=12
    )
    torch.save(wider.state_dict(), tmp_path / "wide.pt")
    with pytest.raises(ConfigError, match="init-from.*does not fit"):
        server_app.load_initial_model(model, tmp_path / "wide.pt")
    (tmp_path / "junk.pt").write_bytes(b"junk")
    with pytest.raises(ConfigError, match="init-from.*cannot read"):
        server_app.load_initial_model(model, tmp_path / "junk.pt")
    with pytest.raises(ConfigError, match="init-from"):
        UmedaConfig.from_run_config({"init-from": str(tmp_path / "none")}).check_init_from()


def test_a_checkpoint_older_than_a_behaviour_changing_key_resumes_only_at_its_old_value():
    from umeda_flwr.checkpoint import check_resumable

    config = UmedaConfig.from_run_config(run_config(**{"num-server-rounds": 1})).to_run_config()
    older = {k: v for k, v in config.items() if k not in PREDATING_VALUES}
    checkpoint = Checkpoint(1, {"w": torch.zeros(2)}, None, [], older, 0.0)
    now = {**config, "num-server-rounds": 2}
    with pytest.raises(ConfigError, match="logit-adjustment: False -> True"):
        check_resumable(checkpoint, UmedaConfig.from_run_config(now))
    check_resumable(checkpoint, UmedaConfig.from_run_config({**now, **PREDATING_VALUES}))
