"""Checkpoints after every round, and resuming a run from its folder.

After round ``k`` the ServerApp writes ``<run folder>/checkpoint.pt`` (write to a temporary
file, flush, rename, so a crash leaves the previous checkpoint intact): the global arrays,
the strategy's server state (whatever its ``state_dict()`` returns: Diff-GNO's score model
and Adam moments for UmedaStrategy, the moments for FedAdam), the per-round results so far,
how many privatized releases each client made, the run config and ``k``.

``resume = "<run folder>"`` continues that run in the same folder: the model, strategy state
and results are restored and Flower's own ``Strategy.start`` runs the remaining
``num-server-rounds - k`` rounds, with round numbers offset by ``k`` (the wrapper
:class:`strategies.run.RunStrategy`) so clients, seeds and logs see the true round. Clients
start fresh in a resumed run (Flower gives every run a new ``context.state``), so the server
sends each client's release count in the train config under
:data:`umeda_flwr.messages.PRIOR_RELEASES` and a client without a ledger starts its privacy
accountant from it.
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from logging import INFO, WARNING
from pathlib import Path
from typing import Any

import torch
from flwr.app import ArrayRecord, MetricRecord
from flwr.common import log
from flwr.serverapp.strategy import Strategy

from umeda_flwr.config import CHECKPOINT_FILE, PREDATING_VALUES, ConfigError, UmedaConfig
from umeda_flwr.messages import PRIOR_RELEASES
from umeda_flwr.results import jsonable

SCHEMA = 1
# The folder of a run folder that keeps the models of earlier rounds (snapshot-every).
SNAPSHOT_DIR = "models"
# Keys a resumed run may change; everything else must match the checkpoint's run config.
RESUMABLE_CHANGES = ("num-server-rounds", "resume", "run-name", "output-dir", "poll-interval")


@dataclass
class Checkpoint:
    """What a run folder's checkpoint holds after ``server_round`` completed rounds."""

    server_round: int
    arrays: dict[str, torch.Tensor]
    strategy_state: Any | None
    rounds: list[dict[str, Any]]
    config: dict[str, Any]
    elapsed_s: float

    @property
    def releases(self) -> dict[int, int]:
        """Privatized releases per partition id, counted from the recorded train replies."""
        return prior_releases(self.rounds)


def save_checkpoint(run_dir: Path, checkpoint: Checkpoint) -> Path:
    """Write ``checkpoint`` to ``run_dir/checkpoint.pt`` atomically; returns the path."""
    path = Path(run_dir) / CHECKPOINT_FILE
    tmp = path.with_name(path.name + ".tmp")
    payload = {
        "schema": SCHEMA,
        "round": checkpoint.server_round,
        "arrays": checkpoint.arrays,
        "strategy_state": checkpoint.strategy_state,
        # JSON keeps the results loadable with weights_only=True (no pickled objects).
        "rounds": json.dumps(jsonable(checkpoint.rounds)),
        "releases": json.dumps(checkpoint.releases),
        "config": json.dumps(checkpoint.config),
        "elapsed_s": float(checkpoint.elapsed_s),
    }
    with open(tmp, "wb") as f:
        torch.save(payload, f)
        f.flush()
        os.fsync(f.fileno())
    tmp.replace(path)
    return path


def save_snapshot(run_dir: Path, server_round: int, state: Mapping[str, torch.Tensor]) -> Path:
    """Keep the global model after ``server_round`` as ``run_dir/models/round-RRRR.pt``."""
    path = snapshot_path(run_dir, server_round)
    path.parent.mkdir(exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    torch.save(dict(state), tmp)
    tmp.replace(path)
    return path


def snapshot_path(run_dir: Path, server_round: int) -> Path:
    """Where :func:`save_snapshot` keeps round ``server_round``'s model."""
    return Path(run_dir) / SNAPSHOT_DIR / f"round-{server_round:04d}.pt"


def snapshots(run_dir: Path) -> dict[int, Path]:
    """The kept models of ``run_dir``, by round (empty if it keeps none)."""
    folder = Path(run_dir) / SNAPSHOT_DIR
    found = {}
    for path in sorted(folder.glob("round-*.pt")) if folder.is_dir() else []:
        try:
            found[int(path.stem.removeprefix("round-"))] = path
        except ValueError:
            continue
    return found


def load_checkpoint(path: Path) -> Checkpoint:
    """Read a checkpoint; ConfigError on ``resume`` if it is not one this code wrote."""
    try:
        # weights_only: a checkpoint is data, and loading it must not run code.
        payload = torch.load(path, map_location="cpu", weights_only=True)
        if payload.get("schema") != SCHEMA:
            raise ValueError(f"schema {payload.get('schema')!r}, expected {SCHEMA}")
        return Checkpoint(
            server_round=int(payload["round"]),
            arrays=dict(payload["arrays"]),
            strategy_state=payload["strategy_state"],
            rounds=json.loads(payload["rounds"]),
            config=json.loads(payload["config"]),
            elapsed_s=float(payload["elapsed_s"]),
        )
    except Exception as err:  # noqa: BLE001 - every way a file can be corrupt ends here
        raise ConfigError("resume", f"{str(path)!r} is not a readable checkpoint: {err}") from err


def check_resumable(checkpoint: Checkpoint, cfg: UmedaConfig) -> None:
    """ConfigError unless ``cfg`` continues the checkpoint's run (same settings, more rounds)."""
    now = cfg.to_run_config()
    # A key added to the code after the checkpoint was written had its default then, or the
    # value that reproduces the code of then where the new default changed the computation.
    old = {**UmedaConfig().to_run_config(), **PREDATING_VALUES, **checkpoint.config}
    changed = [
        f"{key}: {old.get(key)!r} -> {now.get(key)!r}"
        for key in sorted(set(now) | set(old))
        if key not in RESUMABLE_CHANGES and old.get(key) != now.get(key)
    ]
    if changed:
        raise ConfigError(
            "resume",
            f"the run config differs from the checkpoint's ({'; '.join(changed)}); a resumed "
            f"run may only change {', '.join(RESUMABLE_CHANGES)}",
        )
    if cfg.num_server_rounds <= checkpoint.server_round:
        raise ConfigError(
            "resume",
            f"the checkpoint already completed {checkpoint.server_round} rounds; set "
            f"num-server-rounds > {checkpoint.server_round} to continue",
        )
    p = cfg.privacy
    old_rounds = checkpoint.config.get("num-server-rounds")
    if p.mechanism != "none" and p.calibration == "total" and old_rounds != cfg.num_server_rounds:
        raise ConfigError(
            "resume",
            f"privacy.calibration='total' calibrated the noise for {old_rounds} rounds; "
            "changing num-server-rounds would change sigma mid-run (keep it, or use "
            "calibration 'per-round')",
        )


def prior_releases(rounds: list[Mapping[str, Any]]) -> dict[int, int]:
    """Privatized releases per partition id: train replies that reported an epsilon."""
    counts: dict[int, int] = {}
    for entry in rounds:
        for client in entry.get("clients") or []:
            pid = client.get("partition-id")
            if client.get("phase") == "train" and "epsilon" in client and isinstance(pid, int):
                counts[pid] = counts.get(pid, 0) + 1
    return counts


def prior_releases_config(releases: Mapping[int, int]) -> dict[str, list[int]]:
    """Train-config entry that hands each client its release count (index = partition id)."""
    if not releases:
        return {}
    out = [0] * (max(releases) + 1)
    for pid, count in releases.items():
        out[pid] = count
    return {PRIOR_RELEASES: out}


def strategy_state(strategy: Strategy) -> Any | None:
    """The server-side state a resumed run needs: the strategy's ``state_dict()``, if any."""
    own = getattr(strategy, "state_dict", None)
    return own() if callable(own) else None


def restore_strategy_state(strategy: Strategy, state: Any | None) -> None:
    """Load what :func:`strategy_state` returned into a freshly built ``strategy``."""
    if state is None:
        name = type(getattr(strategy, "strategy", strategy)).__name__  # a wrapper's inner one
        if name not in ("FedAvg", "FedProx", "FedMedian"):
            log(
                WARNING,
                "Resume: %s saved no server state; if it keeps any (momentum, control "
                "variates) it restarts from zero",
                name,
            )
        return
    strategy.load_state_dict(state)  # type: ignore[attr-defined]


class Checkpointer:
    """Flower ``evaluate_fn`` that evaluates round ``i + offset``, then writes the checkpoint.

    Flower calls ``evaluate_fn`` after every round's aggregation, so the checkpoint holds
    exactly the arrays the next round starts from. The evaluation of the restored model that
    ``start()`` runs first is skipped: that round is already in the results. With
    ``snapshot_every = k > 0`` the global model of rounds 0, k, 2k, ... is also kept in
    ``run_dir/models/`` (:func:`save_snapshot`).
    """

    def __init__(
        self,
        evaluate_fn: Callable[[int, ArrayRecord], MetricRecord | None],
        *,
        run_dir: Path,
        strategy: Strategy,
        rounds: Callable[[], list[dict[str, Any]]],
        elapsed: Callable[[], float],
        config: Mapping[str, Any],
        offset: int = 0,
        snapshot_every: int = 0,
    ) -> None:
        self.evaluate_fn = evaluate_fn
        self.snapshot_every = snapshot_every
        self.run_dir = Path(run_dir)
        self.strategy = strategy
        self.rounds = rounds
        self.elapsed = elapsed
        self.config = dict(config)
        self.offset = offset

    def __call__(self, server_round: int, arrays: ArrayRecord) -> MetricRecord | None:
        """Evaluate and checkpoint the model after (true) round ``server_round + offset``."""
        true_round = server_round + self.offset
        if server_round == 0 and self.offset > 0:
            return None
        result = self.evaluate_fn(true_round, arrays)
        if self.snapshot_every and true_round % self.snapshot_every == 0:
            save_snapshot(self.run_dir, true_round, arrays.to_torch_state_dict())
        if true_round >= 1:
            checkpoint = Checkpoint(
                server_round=true_round,
                arrays=arrays.to_torch_state_dict(),
                strategy_state=strategy_state(self.strategy),
                rounds=self.rounds(),
                config=self.config,
                elapsed_s=self.elapsed(),
            )
            save_checkpoint(self.run_dir, checkpoint)
        return result


def log_resume(checkpoint: Checkpoint, cfg: UmedaConfig, run_dir: Path) -> None:
    """Say what a resumed run restores and how its log counts rounds."""
    remaining = cfg.num_server_rounds - checkpoint.server_round
    log(
        INFO,
        "Resuming %s after round %d of %d: %d more round(s); Flower's [ROUND i/%d] lines count "
        "these, the per-round result lines give the run's round",
        run_dir,
        checkpoint.server_round,
        cfg.num_server_rounds,
        remaining,
        remaining,
    )
    if cfg.privacy.mechanism != "none":
        log(
            INFO,
            "Resume: clients start their privacy ledgers from the server's release counts %s "
            "(releases of replies the server never received are not in them)",
            checkpoint.releases,
        )


__all__ = [
    "Checkpoint",
    "Checkpointer",
    "check_resumable",
    "load_checkpoint",
    "log_resume",
    "prior_releases",
    "prior_releases_config",
    "restore_strategy_state",
    "save_checkpoint",
    "strategy_state",
]
