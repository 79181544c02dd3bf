"""A node's own privacy policy: what a run may ask of it, whoever submitted the run.

The run config (``privacy.*``) is written by whoever submits the run; a node that holds
private data sets the limits it accepts in its *node config* instead, which only its
operator controls. On a real SuperNode these are ``--node-config`` keys (or a TOML file
passed as ``--node-config node.toml``); they reach the ClientApp as ``context.node_config``.
Flower's simulation builds the node config from ``partition-id`` and ``num-partitions``
only, so a simulation reads the same keys from a TOML file named by the environment
variable :data:`NODE_CONFIG_ENV` (top-level keys for every node, ``[partition.<id>]`` tables
for one), see :func:`node_settings`.

Keys (all optional; any ``policy.*`` key turns the policy on, the others keep their
defaults):

==============================  ============================================================
``policy.mechanisms``           comma-separated mechanisms the node accepts
                                (default ``spdp,isotropic,distributed``: ``central`` trusts
                                the server with the clipped update and ``none`` sends it in
                                the clear, so both must be listed to be accepted)
``policy.max-epsilon``          the largest ``privacy.epsilon`` a run may ask for (8)
``policy.max-delta``            the largest ``privacy.delta`` (1e-5)
``policy.max-clip``             the largest ``privacy.clip`` (no limit: epsilon does not
                                depend on the clip, the noise scales with it)
``policy.total-epsilon``        the node's budget over every run, at ``max-delta``, checked
                                against its ledger file (needs ``ledger-dir``; without it a
                                run must use ``privacy.calibration='total'``)
``policy.allow-test-seed``      whether ``privacy.test-seed`` may fix the noise (false)
``policy.allow-kernel-scope``   whether ``privacy.scope='kernel'`` may upload the rest in the
                                clear (false)
``policy.allow-attack``         whether ``attack.*`` may change this node's path (false)
``policy.max-noise-shares``     under ``distributed``, the most clients the node trusts to
                                share the noise on the sum: it adds ``sigma / sqrt(min(K,
                                max-noise-shares))`` whatever ``K`` the server sends (1)
``ledger-dir``                  the directory of the node's privacy ledger file (any node,
                                with or without a policy)
==============================  ============================================================

This module is framework-free: :class:`NodePolicy` checks a parsed run config and says which
key it refuses, the Flower side (``clients/guard.py``) turns that into an error reply.
"""

from __future__ import annotations

import math
import os
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import tomllib

#: The environment variable naming a simulation's node-config file (see node_settings).
NODE_CONFIG_ENV = "UMEDA_NODE_CONFIG"
#: The node-config prefix of the policy's keys.
PREFIX = "policy."
#: The node-config key of the ledger's directory.
LEDGER_DIR_KEY = "ledger-dir"

_KNOWN_MECHANISMS = ("spdp", "isotropic", "central", "distributed", "none")


class PolicyError(ValueError):
    """A node config whose policy keys cannot be read (unknown key, wrong type)."""


@dataclass(frozen=True)
class Refusal:
    """Why a node refuses a run: the run-config key and the reason."""

    key: str
    reason: str

    def __str__(self) -> str:
        return f"{self.key}: {self.reason}"


@dataclass(frozen=True)
class NodePolicy:
    """The limits a node accepts (see the module docstring for the node-config keys)."""

    mechanisms: tuple[str, ...] = ("spdp", "isotropic", "distributed")
    max_epsilon: float = 8.0
    max_delta: float = 1e-5
    max_clip: float = math.inf
    total_epsilon: float | None = None
    allow_test_seed: bool = False
    allow_kernel_scope: bool = False
    allow_attack: bool = False
    max_noise_shares: int = 1

    def __post_init__(self) -> None:
        unknown = [m for m in self.mechanisms if m not in _KNOWN_MECHANISMS]
        if unknown:
            raise PolicyError(f"policy.mechanisms: unknown {unknown}; use {_KNOWN_MECHANISMS}")
        if not self.max_epsilon > 0:
            raise PolicyError(f"policy.max-epsilon must be > 0, got {self.max_epsilon}")
        if not 0 < self.max_delta < 1:
            raise PolicyError(f"policy.max-delta must be in (0, 1), got {self.max_delta}")
        if not self.max_clip > 0:
            raise PolicyError(f"policy.max-clip must be > 0, got {self.max_clip}")
        if self.total_epsilon is not None and not self.total_epsilon > 0:
            raise PolicyError(f"policy.total-epsilon must be > 0, got {self.total_epsilon}")
        if self.max_noise_shares < 1:
            raise PolicyError(f"policy.max-noise-shares must be >= 1, got {self.max_noise_shares}")

    @classmethod
    def from_node_config(cls, node_config: Mapping[str, Any]) -> NodePolicy | None:
        """The policy in ``node_config``'s ``policy.*`` keys, or None if it sets none."""
        keys = {k[len(PREFIX) :]: v for k, v in node_config.items() if k.startswith(PREFIX)}
        if not keys:
            return None
        fields = {
            "mechanisms": lambda v: tuple(m.strip() for m in _text(v).split(",") if m.strip()),
            "max-epsilon": _number,
            "max-delta": _number,
            "max-clip": _number,
            "total-epsilon": _number,
            "allow-test-seed": _flag,
            "allow-kernel-scope": _flag,
            "allow-attack": _flag,
            "max-noise-shares": _count,
        }
        unknown = sorted(set(keys) - set(fields))
        if unknown:
            raise PolicyError(
                f"unknown node-config key(s) {[PREFIX + k for k in unknown]}; the policy "
                f"takes {[PREFIX + k for k in fields]}"
            )
        kwargs = {}
        for name, value in keys.items():
            try:
                kwargs[name.replace("-", "_")] = fields[name](value)
            except (TypeError, ValueError) as err:
                raise PolicyError(f"{PREFIX}{name}: {err}") from None
        return cls(**kwargs)

    def refusal(self, privacy: Any, attack_kind: str = "none") -> Refusal | None:
        """The first thing ``privacy`` (a ``PrivacyConfig``) asks that this node refuses.

        ``attack_kind`` is the run's ``attack.kind``. None if the node accepts the run.
        """
        p = privacy
        if p.mechanism not in self.mechanisms:
            what = "sends updates in the clear" if p.mechanism == "none" else "is not accepted"
            return Refusal(
                "privacy.mechanism",
                f"{p.mechanism!r} {what}; this node accepts {list(self.mechanisms)}",
            )
        if p.mechanism == "none":
            return None
        if p.epsilon > self.max_epsilon:
            return Refusal(
                "privacy.epsilon", f"{p.epsilon:g} exceeds this node's limit {self.max_epsilon:g}"
            )
        if p.delta > self.max_delta:
            return Refusal(
                "privacy.delta", f"{p.delta:g} exceeds this node's limit {self.max_delta:g}"
            )
        if p.clip > self.max_clip:
            return Refusal(
                "privacy.clip", f"{p.clip:g} exceeds this node's limit {self.max_clip:g}"
            )
        if p.calibration == "per-round" and self.total_epsilon is None:
            return Refusal(
                "privacy.calibration",
                "'per-round' bounds each release but not the run; this node needs "
                "'total' (or a node budget, policy.total-epsilon, with a ledger-dir)",
            )
        if p.seed is not None and not self.allow_test_seed:
            return Refusal(
                "privacy.test-seed",
                "a fixed noise seed lets whoever knows it subtract the noise; this node "
                "refuses it (policy.allow-test-seed)",
            )
        if p.scope == "kernel" and not self.allow_kernel_scope:
            return Refusal(
                "privacy.scope",
                "'kernel' uploads every other key in the clear; this node refuses it "
                "(policy.allow-kernel-scope)",
            )
        if attack_kind != "none" and not self.allow_attack:
            return Refusal(
                "attack.kind",
                f"{attack_kind!r} changes what this node trains and sends; it refuses it "
                "(policy.allow-attack)",
            )
        return None

    def noise_shares(self, asked: int) -> int:
        """The clients this node assumes share the sum's noise when the server says ``asked``."""
        return max(1, min(int(asked), self.max_noise_shares))


def node_settings(
    node_config: Mapping[str, Any], environ: Mapping[str, str] | None = None
) -> dict[str, Any]:
    """The node's settings: ``node_config``, completed from the simulation's node-config file.

    The file (TOML, named by :data:`NODE_CONFIG_ENV`) holds top-level keys for every node and
    ``[partition.<id>]`` tables for one partition; a key of the real node config wins. Without
    the variable this is ``node_config`` itself.

    Raises
    ------
    PolicyError
        If the variable names a file that cannot be read as such a TOML file.

    """
    environ = os.environ if environ is None else environ
    path = environ.get(NODE_CONFIG_ENV, "").strip()
    if not path:
        return dict(node_config)
    settings, partitions = _read_node_file(Path(path).expanduser())
    pid = node_config.get("partition-id")
    if pid is not None and isinstance(partitions, dict):
        own = partitions.get(str(pid), {})
        if not isinstance(own, dict):
            raise PolicyError(f"{path}: [partition.{pid}] must be a table")
        settings.update(_flatten(own))
    settings.update(node_config)
    return settings


def _read_node_file(path: Path) -> tuple[dict[str, Any], Any]:
    """The file's keys for every node (flattened) and its ``partition`` tables."""
    try:
        with path.open("rb") as f:
            data = tomllib.load(f)
    except (OSError, tomllib.TOMLDecodeError) as err:
        raise PolicyError(f"{NODE_CONFIG_ENV}={path}: cannot read it: {err}") from None
    partitions = data.pop("partition", {})
    return _flatten(data), partitions


def _flatten(table: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for key, value in table.items():
        if isinstance(value, dict):
            out.update(_flatten(value, f"{prefix}{key}."))
        else:
            out[f"{prefix}{key}"] = value
    return out


def _text(value: Any) -> str:
    if not isinstance(value, str):
        raise TypeError(f"must be a string, got {value!r}")
    return value


def _number(value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise TypeError(f"must be a number, got {value!r}")
    return float(value)


def _count(value: Any) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise TypeError(f"must be an integer, got {value!r}")
    return value


def _flag(value: Any) -> bool:
    if not isinstance(value, bool):
        raise TypeError(f"must be true or false, got {value!r}")
    return value


__all__ = [
    "LEDGER_DIR_KEY",
    "NODE_CONFIG_ENV",
    "NodePolicy",
    "PolicyError",
    "Refusal",
    "node_settings",
]
