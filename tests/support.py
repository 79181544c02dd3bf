"""Shared helpers for tests that start real Flower processes.

Every test that starts a SuperLink gives it its own FLWR_HOME and free ports, so a
SuperLink the developer already runs (or another test module's) is never touched, and
stops everything it started by looking for that FLWR_HOME in the processes' command lines
and environments, also when the test fails.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent
FLWR = BIN / "flwr"

# A run small enough for CI: two rounds, a few steps, a narrow model.
SMALL_RUN = (
    "num-server-rounds=2 local-steps=3 batch-size=16 data.samples-per-client=40 "
    "data.global-test-samples=32 model.d-model=32 model.features=16"
)


def free_port() -> int:
    """A TCP port on 127.0.0.1 that is free right now."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def pids_mentioning(needle: str) -> list[int]:
    """Pids of this user's processes whose command line or environment contains ``needle``."""
    pids = []
    for proc in Path("/proc").iterdir():
        if not proc.name.isdigit() or int(proc.name) == os.getpid():
            continue
        try:
            cmdline = (proc / "cmdline").read_bytes().replace(b"\0", b" ").decode()
            environ = (proc / "environ").read_bytes().decode(errors="replace")
        except OSError:
            continue
        if needle in cmdline or needle in environ:
            pids.append(int(proc.name))
    return pids


def stop_processes_mentioning(needle: str, timeout: float = 10.0) -> None:
    """SIGTERM, then SIGKILL, every process that mentions ``needle``; wait until gone."""
    for sig in (signal.SIGTERM, signal.SIGKILL):
        pids = pids_mentioning(needle)
        for pid in pids:
            try:
                os.kill(pid, sig)
            except ProcessLookupError:
                pass
        deadline = time.monotonic() + timeout
        while pids and time.monotonic() < deadline and pids_mentioning(needle):
            time.sleep(0.2)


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
        str(ROOT),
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
