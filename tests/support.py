"""Shared helpers for tests that start real Flower processes.

Every test that starts a SuperLink gives it its own FLWR_HOME and free ports, so a
SuperLink the developer already runs (or another test module's) is never touched, and
stops everything it started by looking for that FLWR_HOME in the processes' command lines
and environments, also when the test fails.
"""

from __future__ import annotations

import atexit
import functools
import os
import shutil
import subprocess
import sys
import tempfile
import uuid
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import tomllib
from flwr.app import Context, Error, Message, Metadata, RecordDict
from flwr.serverapp import Grid

# The same process helpers `umeda experiment` uses to stop the SuperLinks it starts.
from umeda_flwr.deploy.processes import free_port, pids_mentioning, stop_processes_mentioning

__all__ = [
    "BIN",
    "FLWR",
    "LocalGrid",
    "ROOT",
    "SMALL_RUN",
    "TINY_RUN",
    "app_dir",
    "flwr_environment",
    "flwr_run",
    "free_port",
    "message_metadata",
    "pids_mentioning",
    "reply_metadata",
    "stop_processes_mentioning",
]

ROOT = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent
FLWR = BIN / "flwr"


@functools.cache
def app_dir() -> Path:
    """A folder holding only the files of the app's bundle: what the tests `flwr run`.

    `flwr run DIR` lists every file under DIR before it keeps the bundle's (pyproject's
    `fab-include`): in a checkout with the README's `.venv` that is some 47,000 files and
    about 9 s of every run on the 2-core machine. The copy bundles to the same FAB
    (tests/test_docker_files.py checks it); it is made once a session and removed at exit.
    """
    with open(ROOT / "pyproject.toml", "rb") as f:
        patterns = tomllib.load(f)["tool"]["flwr"]["app"]["fab-include"]
    # `flwr build` takes the folder's name as the app's (letters, digits and hyphens only):
    # mkdtemp's random suffix may hold an underscore, so the app folder sits inside it.
    parent = Path(tempfile.mkdtemp(prefix="umeda-app-"))
    atexit.register(shutil.rmtree, parent, ignore_errors=True)
    dest = parent / "umeda-app"
    dest.mkdir()
    shutil.copy2(ROOT / "pyproject.toml", dest / "pyproject.toml")
    for pattern in patterns:
        for path in ROOT.glob(pattern):
            target = dest / path.relative_to(ROOT)
            target.parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(path, target)
    return dest


# A run small enough for CI: two rounds, a few steps, a narrow model.
SMALL_RUN = (
    "num-server-rounds=2 local-steps=3 batch-size=16 data.samples-per-client=40 "
    "data.global-test-samples=32 model.d-model=32 model.features=16"
)
# A run config to evaluate in unit tests (3 partitions): a tiny model, 16 samples a client,
# 16 global held-out samples (one per scene and profile); clients 0 and 1 sit in E01 and
# client 2 in E02, so E03 and E04 have no training data.
TINY_RUN = {
    "model.d-model": 16,
    "model.heads": 2,
    "model.layers": 1,
    "model.features": 8,
    "data.samples-per-client": 16,
    "data.global-test-samples": 16,
    "data.client-types": "A,B",
}


def reply_metadata(node_id: int, message_type: str = "train") -> Metadata:
    """Metadata of a mock reply from ``node_id`` to the server, as the SuperLink fills it."""
    return Metadata(
        run_id=1,
        message_id=f"m{node_id}",
        src_node_id=node_id,
        dst_node_id=0,
        reply_to_message_id="",
        group_id="1",
        created_at=0.0,
        ttl=60.0,
        message_type=message_type,
    )


def message_metadata(server_round: int, message_type: str = "train") -> Metadata:
    """Metadata of a mock message from the server to node 5 in round ``server_round``."""
    return Metadata(
        run_id=1,
        message_id=f"r{server_round}",
        src_node_id=0,
        dst_node_id=5,
        reply_to_message_id="",
        group_id=str(server_round),
        created_at=0.0,
        ttl=600.0,
        message_type=message_type,
    )


def flwr_environment(home: Path, *, pythonpath: list[Path] = ()) -> dict[str, str]:
    """Environment for `flwr run` with a private FLWR_HOME and local-SuperLink ports."""
    extra = [str(p) for p in pythonpath]
    return {
        **os.environ,
        "FLWR_HOME": str(home),
        "FLWR_LOCAL_SUPERLINK_HTTP_API_PORT": str(free_port()),
        "FLWR_LOCAL_CONTROL_API_PORT": str(free_port()),
        "FLWR_DISABLE_RUNTIME_DEPENDENCY_INSTALLATION": "1",
        "PYTHONPATH": os.pathsep.join([*extra, os.environ.get("PYTHONPATH", "")]),
        "PATH": os.pathsep.join([str(BIN), os.environ["PATH"]]),
    }


def flwr_run(
    env: dict[str, str],
    run_config: str,
    *,
    supernodes: int = 3,
    timeout: float = 420,
    check: bool = True,
) -> str:
    """`flwr run . --stream` on the local simulation SuperLink; returns the whole log."""
    cmd = [
        str(FLWR),
        "run",
        str(app_dir()),
        "--stream",
        "--run-config",
        run_config,
        "--federation-config",
        f"num-supernodes={supernodes}",
    ]
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=timeout)
    log = proc.stdout + proc.stderr
    if check:
        assert proc.returncode == 0, log
    return log


class LocalGrid(Grid):
    """A Grid that hands every message to ``client_fn(message, context)`` in this process.

    Node ``node_ids[i]`` (default ``1000 + i``) holds partition ``i`` and keeps its Context
    across rounds like a SuperNode. ``client_fn`` is normally the real ClientApp; an
    exception becomes an error reply (as Flower does), and ``None`` means no reply.
    """

    def __init__(
        self,
        config: dict[str, Any],
        num_nodes: int,
        client_fn: Callable[[Message, Context], Message | None],
        *,
        node_ids: Sequence[int] | None = None,
    ) -> None:
        ids = list(node_ids) if node_ids is not None else [1000 + i for i in range(num_nodes)]
        if len(ids) != num_nodes:
            raise ValueError(f"{len(ids)} node ids for {num_nodes} nodes")
        self.client_fn = client_fn
        self.contexts = {
            node: Context(
                run_id=1,
                node_id=node,
                node_config={"partition-id": i, "num-partitions": num_nodes},
                state=RecordDict(),
                run_config=config,
            )
            for i, node in enumerate(ids)
        }
        self.sent: list[Message] = []
        self._replies: dict[str, Message] = {}

    def partition(self, node_id: int) -> int:
        """The partition that node ``node_id`` holds."""
        return int(self.contexts[node_id].node_config["partition-id"])

    def set_run(self, run: Any) -> None:
        self._run = run

    @property
    def run(self) -> Any:
        return None

    def create_message(self, content, message_type, dst_node_id, group_id, ttl=None):
        return Message(content=content, message_type=message_type, dst_node_id=dst_node_id)

    def get_node_ids(self) -> list[int]:
        return sorted(self.contexts)  # by node ID, as the SuperLink's database lists them

    def push_messages(self, messages):
        """Run each message's client now; its reply waits for :meth:`pull_messages`."""
        ids = []
        for msg in messages:
            msg.metadata.__dict__["_message_id"] = uuid.uuid4().hex
            self.sent.append(msg)
            context = self.contexts[msg.metadata.dst_node_id]
            try:
                reply = self.client_fn(msg, context)
            except Exception as err:  # what Flower does with a ClientApp exception
                reply = Message(Error(code=1, reason=f"{type(err).__name__}: {err}"), reply_to=msg)
            if reply is not None:
                self._replies[msg.metadata.message_id] = reply
            ids.append(msg.metadata.message_id)
        return ids

    def pull_messages(self, message_ids):
        return [self._replies.pop(i) for i in message_ids if i in self._replies]

    def send_and_receive(self, messages, *, timeout=None):
        return self.pull_messages(self.push_messages(messages))
