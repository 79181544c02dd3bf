"""Privacy ledgers: every release a client sent (the node's file) and the run's tally (server).

:class:`NodeLedger` is the node's own record. It lives in a file in the node's configured
directory (``ledger-dir``, written atomically: a temporary file, flushed and synced, then
renamed over the old one), is read when a message arrives, and records each release *before*
the reply leaves the node, so a reply the server drops or never receives still counts, and a
restarted SuperNode or a resumed run (a new run ID) continues from it. One file holds the
node's releases over every run: each names the run it belongs to (the key the server sends,
the run folder's name, which a resume keeps), so the run's own budget composes that run's
releases and a node budget (``policy.total-epsilon``) composes them all. Without a directory
the ledger lives in ``context.state`` for the run (the simulation's default).

:class:`RunTally` is the server's side: every client it sent a train message to has released
(the server sampled it, whether or not its reply came back), so the run's reported epsilon is
the worst, and the median, over all of them, not over the last round's repliers.

Each release is one Gaussian mechanism of noise multiplier ``z`` (noise std over the clip);
releases compose exactly as one Gaussian mechanism of ``(sum 1 / z_i^2)^(-1/2)``
(:func:`umeda_flwr.privacy.accounting.composed_epsilon`). Under ``distributed`` a release's
``z`` is the noise the sum carries: ``z sqrt(n / K)`` when ``n`` of the ``K`` clients that were
to share it replied; a release is recorded at ``n = K`` and weakened when the server says
fewer replied. No Flower import here.
"""

from __future__ import annotations

import json
import math
import os
import statistics
import tempfile
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

from umeda_flwr.privacy.accounting import composed_epsilon, composed_multiplier, gaussian_delta

SCHEMA = 1


class LedgerError(ValueError):
    """A ledger file that cannot be read as one (corrupt, another schema)."""


@dataclass(frozen=True)
class Release:
    """One release a client sent.

    ``z`` is the noise multiplier of the mechanism as calibrated (on the sum under
    ``distributed``), ``shares`` the clients the client assumed share that noise
    (``distributed``; 1 otherwise) and ``replied`` how many did, once the server says.
    """

    run: str
    round: int
    mechanism: str
    z: float
    shares: int = 1
    replied: int | None = None

    @property
    def noise_multiplier(self) -> float:
        """The noise multiplier this release actually has on what its observer sees."""
        if self.mechanism != "distributed" or self.replied is None:
            return self.z
        return self.z * math.sqrt(min(max(self.replied, 1), self.shares) / self.shares)


class NodeLedger:
    """A node's releases, kept in ``path`` (a JSON file) or in memory if ``path`` is None."""

    def __init__(self, path: Path | None = None, releases: Iterable[Release] = ()) -> None:
        self.path = path
        self.releases: list[Release] = list(releases)

    @classmethod
    def open(cls, path: Path) -> NodeLedger:
        """The ledger in ``path``; an empty one (not yet written) if the file does not exist."""
        path = Path(path)
        try:
            text = path.read_text()
        except FileNotFoundError:
            return cls(path)
        except OSError as err:
            raise LedgerError(f"cannot read the privacy ledger {path}: {err}") from None
        return cls(path, _parse(text, str(path)))

    @classmethod
    def from_json(cls, text: str) -> NodeLedger:
        """An in-memory ledger from :meth:`to_json`."""
        return cls(None, _parse(text, "the in-memory ledger"))

    def to_json(self) -> str:
        """The ledger as JSON text (the file's content)."""
        return json.dumps(
            {"schema": SCHEMA, "releases": [asdict(r) for r in self.releases]}, sort_keys=True
        )

    def record(self, release: Release) -> None:
        """Add ``release`` and write the file (before the reply leaves the node)."""
        self.releases.append(release)
        self._save()

    def note_replies(self, run: str, replied: Mapping[int, int]) -> None:
        """Weaken this run's ``distributed`` releases of rounds where fewer replied than planned.

        ``replied`` maps a round to the number of replies the server aggregated in it.
        """
        changed = False
        for i, r in enumerate(self.releases):
            n = replied.get(r.round)
            if r.run != run or r.mechanism != "distributed" or n is None:
                continue
            n = max(int(n), 1)
            if r.replied is None or n < r.replied:
                self.releases[i] = replace(r, replied=n)
                changed = True
        if changed:
            self._save()

    def count(self, run: str | None = None) -> int:
        """Releases recorded (of ``run``, or all)."""
        return len(self._of(run))

    def epsilon(self, delta: float, run: str | None = None) -> float:
        """Epsilon at ``delta`` of the releases (of ``run``, or all), composed exactly."""
        return composed_epsilon(self._events(run), delta)

    def would_exceed(
        self, budget: float, delta: float, next_z: float, run: str | None = None
    ) -> bool:
        """Whether one more release of multiplier ``next_z`` takes these past ``budget``."""
        after = composed_multiplier([*self._events(run), (next_z, 1)])
        return gaussian_delta(sigma=after, epsilon=budget) > delta

    def _of(self, run: str | None) -> list[Release]:
        return [r for r in self.releases if run is None or r.run == run]

    def _events(self, run: str | None) -> list[tuple[float, int]]:
        return [(r.noise_multiplier, 1) for r in self._of(run)]

    def _save(self) -> None:
        if self.path is None:
            return
        write_atomically(self.path, self.to_json())


def write_atomically(path: Path, text: str) -> None:
    """Write ``text`` to ``path`` so that a crash leaves either the old or the new file."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "w") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def _parse(text: str, where: str) -> list[Release]:
    try:
        data = json.loads(text)
        if data.get("schema") != SCHEMA:
            raise ValueError(f"schema {data.get('schema')!r}, expected {SCHEMA}")
        return [Release(**r) for r in data["releases"]]
    except (ValueError, TypeError, KeyError, AttributeError) as err:
        raise LedgerError(
            f"{where} is not a privacy ledger ({err}); it is never overwritten: move it "
            "away only if you know what it recorded"
        ) from None


class RunTally:
    """The server's count of who released in the run, and what each release's noise was.

    Parameters
    ----------
    mechanism : str
        The run's ``privacy.mechanism``.
    z : float
        The calibrated noise multiplier (on the sum under ``distributed``).
    delta : float
        The run's delta.

    """

    def __init__(self, mechanism: str, z: float, delta: float) -> None:
        self.mechanism = mechanism
        self.z = z
        self.delta = delta
        self._rounds: dict[int, tuple[list[str], int | None]] = {}

    def sent(self, server_round: int, clients: Sequence[str]) -> None:
        """Round ``server_round`` sent train messages to ``clients`` (each releases once)."""
        self._rounds[server_round] = (list(clients), None)

    def replied(self, server_round: int, replies: int) -> None:
        """``replies`` replies of round ``server_round`` went into the aggregate."""
        clients, _ = self._rounds.get(server_round, ([], None))
        self._rounds[server_round] = (clients, replies)

    def replies(self) -> dict[int, int]:
        """Round -> replies aggregated, for every round that has aggregated."""
        return {r: n for r, (_, n) in self._rounds.items() if n is not None}

    def round_multiplier(self, server_round: int) -> float:
        """The noise multiplier of round ``server_round``'s releases, as they came out."""
        clients, n = self._rounds[server_round]
        if self.mechanism != "distributed" or n is None or not clients:
            return self.z
        return self.z * math.sqrt(min(max(n, 1), len(clients)) / len(clients))

    def epsilons(self) -> dict[str, float]:
        """Each client that released: its epsilon at ``delta`` over its releases so far."""
        events: dict[str, list[tuple[float, int]]] = {}
        for r, (clients, _) in self._rounds.items():
            z = self.round_multiplier(r)
            for client in clients:
                events.setdefault(client, []).append((z, 1))
        return {c: composed_epsilon(e, self.delta) for c, e in events.items()}

    def report(self) -> dict[str, Any]:
        """The worst and the median epsilon over every client that released, and how many."""
        spent = list(self.epsilons().values())
        return {
            "epsilon": max(spent) if spent else None,
            "epsilon_median": statistics.median(spent) if spent else None,
            "released_clients": len(spent),
        }

    def round_entry(self, server_round: int) -> dict[str, Any]:
        """What a round's results entry keeps so that a resumed run can restore the tally."""
        clients, n = self._rounds.get(server_round, ([], None))
        return {"released": list(clients), "aggregated_replies": n}

    def restore(self, rounds: Iterable[Mapping[str, Any]]) -> None:
        """Rebuild the tally from the results entries of a checkpoint's rounds."""
        for entry in rounds:
            if "released" in entry and "round" in entry:
                n = entry.get("aggregated_replies")
                self._rounds[int(entry["round"])] = (
                    [str(c) for c in entry["released"]],
                    None if n is None else int(n),
                )


__all__ = ["LedgerError", "NodeLedger", "Release", "RunTally", "write_atomically"]
