"""Background processes that can be stopped later by pid, and only if they are still ours.

A pid alone is not an identity: after a process exits, the kernel may give its pid to an
unrelated process. Every started process is therefore recorded with its start time from
``/proc/<pid>/stat`` and its command line, and :func:`stop` signals a pid only while both
still match. A Flower SuperLink or SuperNode starts helpers in their own sessions
(``flower-superexec``, ``flwr-serverapp``, ``flwr-clientapp``), so stopping one also walks
its process tree and stops whatever of it outlives the parent.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import threading
import time
from collections.abc import Iterable, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path


@dataclass(frozen=True)
class ProcessRecord:
    """A process this package started: enough to find it again, and no other."""

    name: str
    pid: int
    start_time: int
    cmdline: tuple[str, ...]
    log: str

    def is_running(self) -> bool:
        """True while the pid still belongs to the very process that was started."""
        info = _proc_info(self.pid)
        return info is not None and info == (self.start_time, self.cmdline)

    def to_json(self) -> dict:
        """A JSON-ready dict (see :meth:`from_json`)."""
        return {**asdict(self), "cmdline": list(self.cmdline)}

    @classmethod
    def from_json(cls, data: dict) -> ProcessRecord:
        """Rebuild a record written by :meth:`to_json`."""
        return cls(
            name=str(data["name"]),
            pid=int(data["pid"]),
            start_time=int(data["start_time"]),
            cmdline=tuple(data["cmdline"]),
            log=str(data["log"]),
        )


def start(
    name: str,
    cmd: Sequence[str],
    *,
    log: Path,
    env: dict[str, str],
    cwd: Path,
) -> tuple[ProcessRecord, subprocess.Popen]:
    """Start ``cmd`` in the background in its own session, stdout and stderr to ``log``."""
    log.parent.mkdir(parents=True, exist_ok=True)
    with log.open("ab") as out:
        proc = subprocess.Popen(
            list(cmd),
            stdin=subprocess.DEVNULL,
            stdout=out,
            stderr=subprocess.STDOUT,
            env=env,
            cwd=cwd,
            start_new_session=True,
        )
    # Record the command line the kernel shows (a script run through its shebang has the
    # interpreter first), since that is what identifies the process later. Right after
    # Popen returns it can still read empty (exec in progress): wait until it is set.
    info = _proc_info(proc.pid)
    deadline = time.monotonic() + 10.0
    while (info is None or not info[1]) and proc.poll() is None:
        if time.monotonic() > deadline:
            break
        time.sleep(0.01)
        info = _proc_info(proc.pid)
    start_time, cmdline = info if info is not None and info[1] else (-1, tuple(cmd))
    record = ProcessRecord(
        name=name, pid=proc.pid, start_time=start_time, cmdline=cmdline, log=str(log)
    )
    return record, proc


def descendants(pid: int) -> list[tuple[int, int]]:
    """``(pid, start_time)`` of every live descendant of ``pid`` (children first)."""
    children: dict[int, list[int]] = {}
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        stat = _read_stat(int(entry.name))
        if stat is not None:
            children.setdefault(stat[0], []).append(int(entry.name))
    found: list[tuple[int, int]] = []
    todo = list(children.get(pid, []))
    while todo:
        child = todo.pop(0)
        stat = _read_stat(child)
        if stat is None:
            continue
        found.append((child, stat[1]))
        todo.extend(children.get(child, []))
    return found


def stop(records: Iterable[ProcessRecord], *, timeout: float = 15.0) -> list[str]:
    """Stop the recorded processes and their process trees; return one line per record.

    Each live record gets SIGTERM (Flower's processes then stop their own helpers), then
    SIGKILL after ``timeout`` seconds; any descendant still alive afterwards gets the same.
    A record whose pid no longer matches its start time and command line is left alone.
    """
    records = list(records)
    report: list[str] = []
    live: list[ProcessRecord] = []
    tree: list[tuple[int, int]] = []
    for record in records:
        if record.is_running():
            live.append(record)
            tree.extend(descendants(record.pid))
        else:
            report.append(f"{record.name} (pid {record.pid}): not running")
    roots = [(r.pid, r.start_time) for r in live]
    _terminate(roots, timeout)
    _terminate([p for p in tree if _alive(*p)], timeout)
    for record in live:
        state = "still running!" if _alive(record.pid, record.start_time) else "stopped"
        report.append(f"{record.name} (pid {record.pid}): {state}")
    return report


def snapshot(pids: Iterable[int]) -> list[tuple[int, int]]:
    """``(pid, start_time)`` of each live pid and of all its descendants, parents first."""
    found: list[tuple[int, int]] = []
    for pid in pids:
        stat = _read_stat(pid)
        if stat is not None:
            found.append((pid, stat[1]))
            found.extend(descendants(pid))
    return list(dict.fromkeys(found))


def terminate(targets: Iterable[tuple[int, int]], *, timeout: float = 15.0) -> bool:
    """SIGTERM, then SIGKILL after ``timeout`` s, each ``(pid, start_time)`` still alive.

    A pid whose start time differs (it was reused) is left alone. True if all are gone.
    """
    targets = list(targets)
    _terminate(targets, timeout)
    return not any(_alive(*p) for p in targets)


def kill_tree(record: ProcessRecord) -> None:
    """SIGKILL a recorded process and its whole tree at once, as a crash would."""
    if not record.is_running():
        return
    targets = [(record.pid, record.start_time), *descendants(record.pid)]
    for pid, start_time in targets:
        _signal(pid, start_time, signal.SIGKILL)
    _wait_gone(targets, 10.0)


def _terminate(targets: list[tuple[int, int]], timeout: float) -> None:
    for sig in (signal.SIGTERM, signal.SIGKILL):
        for pid, start_time in targets:
            _signal(pid, start_time, sig)
        if _wait_gone(targets, timeout):
            return


def _wait_gone(targets: list[tuple[int, int]], timeout: float) -> bool:
    deadline = time.monotonic() + timeout
    while any(_alive(*p) for p in targets):
        if time.monotonic() > deadline:
            return False
        time.sleep(0.1)
    return True


def _signal(pid: int, start_time: int, sig: int) -> None:
    if not _alive(pid, start_time):
        return
    try:
        os.kill(pid, sig)
    except ProcessLookupError:
        pass
    _reap(pid)


def _reap(pid: int) -> None:
    # A child of this very process stays a zombie (and "alive" in /proc) until waited for.
    try:
        os.waitpid(pid, os.WNOHANG)
    except ChildProcessError:
        pass


def _alive(pid: int, start_time: int) -> bool:
    _reap(pid)
    stat = _read_stat(pid)
    return stat is not None and stat[1] == start_time and stat[2] != "Z"


def _proc_info(pid: int) -> tuple[int, tuple[str, ...]] | None:
    stat = _read_stat(pid)
    if stat is None or stat[2] == "Z":
        return None
    try:
        raw = Path(f"/proc/{pid}/cmdline").read_bytes()
    except OSError:
        return None
    return stat[1], tuple(part.decode(errors="replace") for part in raw.split(b"\0")[:-1])


def _read_stat(pid: int) -> tuple[int, int, str] | None:
    """``(ppid, start_time, state)`` from ``/proc/<pid>/stat``, or None if gone."""
    try:
        text = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    # The command name may contain spaces and parentheses; the fields follow the last ')'.
    fields = text[text.rfind(")") + 2 :].split()
    return int(fields[1]), int(fields[19]), fields[0]


# ---------------------------------------------------------------- ports and leftovers


_PORTS_GIVEN: set[int] = set()
_PORTS_LOCK = threading.Lock()


def free_port() -> int:
    """A TCP port on 127.0.0.1 that is free right now and that this process never gave before.

    The kernel may hand the same port to two successive ``bind(("", 0))`` once the first
    socket is closed. Callers pick several ports before any is bound (a Ray head takes
    five, a local SuperLink two), so a repeat would make two servers fight for one port:
    CI saw Ray refuse ``metrics_export`` on the port of its dashboard agent.
    """
    with _PORTS_LOCK:
        for _ in range(1000):
            with socket.socket() as s:
                s.bind(("127.0.0.1", 0))
                port = s.getsockname()[1]
            if port not in _PORTS_GIVEN:
                _PORTS_GIVEN.add(port)
                return port
    raise RuntimeError(f"no new free port after 1000 tries ({len(_PORTS_GIVEN)} given)")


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
    if len(needle.strip()) < 8:  # an empty needle would match every process
        raise ValueError(f"refusing to stop processes by the short needle {needle!r}")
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
