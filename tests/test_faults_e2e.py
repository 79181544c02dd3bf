"""Fault injection in a real `flwr run` (marked e2e).

A test-only Flower app directory reuses the real ServerApp and wraps the real ClientApp so
that some partitions misbehave every round: one sends NaN, one a wrongly shaped array, one
crashes, one sends its update scaled by 1e6. The run must finish with a finite model that
still beats its initial one, and the log must name every dropped reply.
"""

import json
import math
import re
import subprocess

import pytest
import tomli_w
import tomllib

from tests.support import (
    FLWR,
    ROOT,
    SMALL_RUN,
    app_dir,
    flwr_environment,
    stop_processes_mentioning,
)

pytestmark = pytest.mark.e2e

FAULTY_CLIENT = '''"""Test-only ClientApp: the real one, but partitions 2-5 misbehave."""

import numpy as np
from flwr.app import Array, ArrayRecord, MetricRecord
from flwr.clientapp import ClientApp

from clients import client_app as real

app = ClientApp()
app.query()(real.report_partition)  # the server learns every node's partition first
FAULTS = {2: "nan", 3: "shape", 4: "crash", 5: "scaled"}


def _fault(context):
    return FAULTS.get(int(context.node_config["partition-id"]))


@app.train()
def train(msg, context):
    fault = _fault(context)
    if fault == "crash":
        raise RuntimeError("injected crash")
    reply = real.train(msg, context)
    if fault is None:
        return reply
    sent = {k: v.numpy() for k, v in msg.content["arrays"].items()}
    arrays = {k: v.numpy().copy() for k, v in reply.content["arrays"].items()}
    key = "pose_head.2.weight" if "pose_head.2.weight" in arrays else sorted(arrays)[0]
    if fault == "nan":
        arrays[key].flat[0] = np.nan
    elif fault == "shape":
        arrays[key] = arrays[key].reshape(-1)[:-1]
    elif fault == "scaled":
        arrays = {
            k: (sent[k] + 1e6 * (v - sent[k])).astype(v.dtype) if v.dtype.kind == "f" else v
            for k, v in arrays.items()
        }
    reply.content["arrays"] = ArrayRecord(
        {k: Array(np.ascontiguousarray(v)) for k, v in arrays.items()}
    )
    return reply


@app.evaluate()
def evaluate(msg, context):
    fault = _fault(context)
    if fault == "crash":
        raise RuntimeError("injected crash")
    reply = real.evaluate_local(msg, context)
    if fault == "nan":
        metrics = dict(reply.content["metrics"])
        metrics["mpjpe_mm"] = float("nan")
        reply.content["metrics"] = MetricRecord(metrics)
    return reply
'''


@pytest.fixture(scope="module")
def flwr_env(tmp_path_factory):
    home = tmp_path_factory.mktemp("flwr-home")
    yield flwr_environment(home)
    stop_processes_mentioning(str(home))


@pytest.fixture(scope="module")
def faulty_app(tmp_path_factory):
    """The project's pyproject with `clientapp` pointing at the faulty wrapper."""
    app = tmp_path_factory.mktemp("faulty-app")
    with open(ROOT / "pyproject.toml", "rb") as f:
        project = tomllib.load(f)
    project["project"]["name"] = "umeda-faults"
    project["tool"]["flwr"]["app"]["components"]["clientapp"] = "faulty_client:app"
    project["tool"].pop("setuptools", None)
    # Its own module is the whole bundle; the project's packages come installed.
    project["tool"]["flwr"]["app"]["fab-include"] = ["faulty_client.py"]
    with open(app / "pyproject.toml", "wb") as f:
        tomli_w.dump(project, f)
    (app / "faulty_client.py").write_text(FAULTY_CLIENT)
    return app


def _run(env, app, run_config, supernodes):
    cmd = [str(FLWR), "run", str(app), "--stream", "--run-config", run_config]
    cmd += ["--federation-config", f"num-supernodes={supernodes}"]
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=420)
    return proc.returncode, proc.stdout + proc.stderr


def test_run_with_faulty_nodes_drops_each_and_keeps_learning(flwr_env, faulty_app, tmp_path):
    # Execute: 6 nodes, partitions 2-5 faulty, 2 rounds.
    # Clients evaluate in every round (the default is every 5th and the last), so each
    # round's evaluate replies are checked too.
    config = f"{SMALL_RUN} evaluate-every=1 output-dir='{tmp_path}' run-name='faults'"
    rc, log = _run(flwr_env, faulty_app, config, supernodes=6)
    (tmp_path / "flwr.log").write_text(log)
    assert rc == 0, log
    results = json.loads((tmp_path / "faults" / "results.json").read_text())
    # Assert: every faulty reply of every round is named, with its reason.
    drops = re.findall(r"Reply validation: round (\d) (train|evaluate): dropped reply of (.*)", log)
    for rnd in ("1", "2"):
        train = [who for r, phase, who in drops if r == rnd and phase == "train"]
        assert any("(partition 2): 1 non-finite value(s) in array" in w for w in train), log
        assert any("(partition 3): array 'pose_head.2.weight' has shape" in w for w in train), log
        # A node that crashes before it ever replied is named by its partition too.
        assert any("(partition 4): error reply" in w and "injected crash" in w for w in train)
        assert any("(partition 5): update norm" in w for w in train), log
        assert len(train) == 4, train
        evaluate = [who for r, phase, who in drops if r == rnd and phase == "evaluate"]
        assert any("(partition 2): non-finite metric 'mpjpe_mm'" in w for w in evaluate), log
    assert "injected crash" in log
    # ... the results list them per round, the model stays finite and still improves.
    assert len(results["rounds"][1]["failures"]) >= 4
    scores = [r["mpjpe_mm"] for r in results["rounds"]]
    assert all(s is not None and math.isfinite(s) for s in scores), scores
    assert scores[-1] < scores[0], scores
    assert math.isfinite(results["rounds"][2]["fed_mpjpe_mm"])


def test_bad_privacy_epsilon_stops_before_round_one(flwr_env, tmp_path):
    rc, log = _run(flwr_env, app_dir(), f"privacy.epsilon=-1 output-dir='{tmp_path}'", supernodes=2)
    assert "privacy.epsilon" in log and "must be > 0" in log, log
    assert "[ROUND 1" not in log
    assert not any(tmp_path.iterdir())
