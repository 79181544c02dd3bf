"""The node's privacy guard: one client mod that every reply leaving the node passes.

The ClientApp installs :func:`privacy_guard` for all of its routes (``ClientApp(mods=...)``),
so no message type a server chooses (``train``, ``train.scaffold``, ``train.local``,
``train.centralized``, ``evaluate``, ``evaluate.local``) reaches the node's data without it.
It enforces, in this order:

1. **The node's policy** (``umeda_flwr/privacy/policy.py``; ``policy.*`` node-config keys, or
   the simulation's node-config file): a run that asks for less privacy than the node
   accepts (a mechanism it does not take, a larger epsilon, delta or clip, a test seed,
   ``scope='kernel'``, ``attack.*``, ``'per-round'`` without a node budget) is refused with
   an error reply (code ``POLICY_REFUSED``) naming the key; so is ``train.centralized``, DP
   or not (the oracle trains on every partition's raw data).
2. **Routes under DP.** With ``privacy.mechanism`` set, the oracle routes that upload what
   DP does not cover are refused (code ``PRIVATE_ROUTE``): ``train.centralized`` (trains on
   every partition's raw data), ``train.scaffold`` (its control variate is an unclipped,
   un-noised mean gradient), ``train.local`` and ``evaluate.local`` (the client's own model),
   and plain ``evaluate``: its scores are measured on the private held-out split, so under
   DP the server scores the global model on its own held-out set instead. It is a
   whitelist: every route but ``train`` is refused under DP, also one added later.
3. **The budget.** The node's ledger (``umeda_flwr/privacy/ledger.py``; a file in
   ``ledger-dir``, else ``context.state``) composes the run's releases against the run's
   budget (``privacy.calibration='total'``) and all of the node's releases against
   ``policy.total-epsilon``; a release past either is refused (``BUDGET_EXHAUSTED``)
   before any training.
4. **The reply.** The train function's update is clipped and noised
   (:func:`privatized_state`), the release is written to the ledger *before* the reply
   leaves, and the reply is rebuilt from three records only: the privatized ``arrays``, the
   ``trained`` record (keys, partition id and sensor profile: the node's public facts the
   modality-aware aggregation needs) and ``metrics`` holding ``num-examples = 1`` (a
   constant: the private example count would weight the mean and leak) and ``epsilon`` (the
   run's spend, a function of the release count). The training loss and any other record a
   route adds are dropped.

Under ``distributed`` each client adds ``sigma / sqrt(K)`` with ``K`` the server's count of
clients sharing the noise; the guard takes ``K`` at most the run's planned clients per round
and at most ``policy.max-noise-shares``, so a server that sends ``K = 10^6`` gets no weaker
noise. The server tells a node later how many replies each round aggregated, and the ledger
records the weaker figure when fewer came back than planned.

The guard runs inside the app the run's submitter ships (Flower installs the FAB it is sent):
docs/privacy.md says what an operator can pin.
"""

from __future__ import annotations

import math
from functools import lru_cache
from logging import WARNING
from pathlib import Path

import torch
from flwr.app import ArrayRecord, ConfigRecord, Context, Error, Message, MetricRecord, RecordDict
from flwr.clientapp.typing import ClientAppCallable
from flwr.common import log

from umeda_flwr.config import UmedaConfig
from umeda_flwr.messages import (
    BUDGET_EXHAUSTED,
    LEDGER_RUN,
    POLICY_REFUSED,
    PRIOR_RELEASES,
    PRIVATE_ROUTE,
    SERVER_ROUND,
    SUM_CLIENTS,
    SUM_REPLIED,
    TRAINED_RECORD,
)
from umeda_flwr.nn.model import kernel_keys
from umeda_flwr.privacy.accounting import Calibration, run_calibration
from umeda_flwr.privacy.ledger import LedgerError, NodeLedger, Release
from umeda_flwr.privacy.policy import (
    LEDGER_DIR_KEY,
    NodePolicy,
    PolicyError,
    node_settings,
)
from umeda_flwr.privacy.spdp import (
    client_noise,
    dp_generator,
    privatize_update,
    scope_warning,
    signal_basis,
)
from umeda_flwr.seeds import derive_seed
from umeda_flwr.upload import layout_of

# The context.state record of a ledger kept in memory (no ledger-dir).
LEDGER_RECORD = "privacy"
# Routes that DP cannot cover (see the module docstring); plain "evaluate" is refused too.
UNCOVERED_ROUTES = {
    "train.centralized": "trains on every partition's raw training data",
    "train.scaffold": "its control variate is an unclipped, un-noised mean gradient",
    "train.local": "it uploads the client's own model, which DP does not cover",
    "evaluate.local": "it scores the client's own model on its private data",
    "evaluate": "its scores are measured on the node's private held-out split (under DP "
    "the server scores the global model on its own held-out set)",
}


def privacy_guard(msg: Message, context: Context, call_next: ClientAppCallable) -> Message:
    """Enforce the node's policy and the run's DP on every reply (the module docstring)."""
    category, _, action = msg.metadata.message_type.partition(".")
    route = f"{category}.{action}" if action and action != "default" else category
    if category == "query":
        return call_next(msg, context)  # the partition query: the node's public ID only
    cfg = UmedaConfig.from_run_config(context.run_config)
    try:
        settings = node_settings(context.node_config)
        policy = NodePolicy.from_node_config(settings)
    except PolicyError as err:
        return _refuse(msg, POLICY_REFUSED, f"this node's privacy policy is invalid: {err}")
    if policy is not None:
        refusal = policy.refusal(cfg.privacy, cfg.attack.kind)
        if refusal is not None:
            return _refuse(msg, POLICY_REFUSED, f"this node's privacy policy refuses {refusal}")
        if route == "train.centralized":  # even a run without DP: it is not this node's data
            why = UNCOVERED_ROUTES[route]
            return _refuse(
                msg, POLICY_REFUSED, f"a node with a privacy policy refuses '{route}': {why}"
            )
    if cfg.privacy.mechanism == "none":
        return call_next(msg, context)
    if route != "train":  # under DP only the plain train route is privatized: a whitelist
        why = UNCOVERED_ROUTES.get(route, "no privatization is defined for it")
        return _refuse(
            msg,
            PRIVATE_ROUTE,
            f"under privacy.mechanism={cfg.privacy.mechanism!r} this node refuses '{route}': {why}",
        )
    if "partition-id" not in context.node_config:
        return call_next(msg, context)  # the app explains the missing node config
    return _private_train(msg, context, call_next, cfg, policy, settings)


def _private_train(
    msg: Message,
    context: Context,
    call_next: ClientAppCallable,
    cfg: UmedaConfig,
    policy: NodePolicy | None,
    settings: dict,
) -> Message:
    partition_id = int(context.node_config["partition-id"])
    num_partitions = int(context.node_config.get("num-partitions", 1))
    config = msg.content["config"]
    server_round = int(config.get(SERVER_ROUND, 0))
    run = str(config.get(LEDGER_RUN, "")) or f"run-{context.run_id}"
    calibration = _calibration(cfg)
    try:
        ledger = _open_ledger(settings, context, partition_id, run, config, calibration)
    except LedgerError as err:
        return _refuse(msg, BUDGET_EXHAUSTED, f"partition {partition_id}: {err}")
    ledger.note_replies(run, _replied(config))
    shares = 1
    if cfg.privacy.mechanism == "distributed":
        shares = noise_shares(int(config.get(SUM_CLIENTS, 1)), cfg, num_partitions, policy)
    z = calibration.noise_multiplier
    over = _over_budget(ledger, cfg, calibration, policy, run, z)
    if over:
        reason = f"{over}; refusing round {server_round}"
        log(WARNING, "Client %d: %s", partition_id, reason)
        return _refuse(msg, BUDGET_EXHAUSTED, reason)
    received = msg.content["arrays"].to_torch_state_dict()
    layout = layout_of(msg.content)
    spectral: tuple[str, ...] = ()
    if layout is not None:  # the update is measured, clipped and noised in what is sent
        origin = layout.reference({k: v.numpy() for k, v in received.items()})
        received = {k: torch.from_numpy(v) for k, v in origin.items()}
        spectral = tuple(layout.bases)
    reply = call_next(msg, context)
    if reply.has_error():
        return reply
    trained_record = reply.content[TRAINED_RECORD]
    trained = [str(k) for k in trained_record["keys"]]
    local = reply.content["arrays"].to_torch_state_dict()
    state = privatized_state(
        cfg,
        calibration,
        received,
        local,
        trained,
        (partition_id, server_round),
        clients=shares,
        spectral=spectral,
    )
    mechanism = cfg.privacy.mechanism
    ledger.record(Release(run=run, round=server_round, mechanism=mechanism, z=z, shares=shares))
    if ledger.path is None:
        context.state[LEDGER_RECORD] = ConfigRecord({"ledger": ledger.to_json()})
    metrics = MetricRecord(
        {"num-examples": 1, "epsilon": ledger.epsilon(calibration.delta, run=run)}
    )
    content = RecordDict(
        {"arrays": ArrayRecord(state), "metrics": metrics, TRAINED_RECORD: trained_record}
    )
    return Message(content=content, reply_to=msg)


def noise_shares(
    asked: int, cfg: UmedaConfig, num_partitions: int, policy: NodePolicy | None
) -> int:
    """The clients this node assumes share the sum's noise (``distributed``).

    At most the server's ``asked``, the run's planned clients per round
    (``ceil(fraction-train x num-partitions)``) and the policy's ``max-noise-shares``.
    """
    planned = max(1, math.ceil(cfg.fraction_train * num_partitions - 1e-9))
    shares = max(1, min(int(asked), planned))
    return shares if policy is None else policy.noise_shares(shares)


def privatized_state(
    cfg: UmedaConfig,
    calibration: Calibration,
    received: dict[str, torch.Tensor],
    local: dict[str, torch.Tensor],
    keys: list[str],
    stream: tuple[int, int],
    *,
    clients: int = 1,
    spectral: tuple[str, ...] = (),
) -> dict[str, torch.Tensor]:
    """Global + privatized (local - global) on the trained keys; untrained keys as received.

    ``stream`` (partition id, round) makes a test seed give every client and round its own
    reproducible noise; without a test seed the noise is seeded by the OS's CSPRNG.
    ``clients`` is the number of uploads that share the noise of mechanism ``distributed``.
    In a compact upload ``received`` and ``local`` are in its layout (``umeda_flwr/upload.py``):
    ``spectral`` names the kernel keys that hold coefficients (their origin is zero), which
    have no SP-DP subspace (the config refuses SP-DP there).
    """
    p = cfg.privacy
    delta = {k: local[k] - received[k] for k in keys}
    mechanism, sigma = client_noise(p.mechanism, sigma_sig=calibration.sigma_sig, clients=clients)
    bases = {k: signal_basis(received[k], p.rank) for k in kernel_keys(keys) if k not in spectral}
    test_seed = None
    if p.seed is not None:
        test_seed = derive_seed(p.seed, *stream, bits=31)
    upload = privatize_update(
        delta,
        kernel_bases=bases,
        mechanism=mechanism,
        scope=p.scope,
        clip=p.clip,
        sigma_sig=sigma,
        kappa=p.kappa,
        generator=dp_generator(test_seed),
    )
    state = dict(received)
    for key, value in upload.delta.items():
        state[key] = received[key] + value
    return state


def ledger_path(directory: str | Path, partition_id: int) -> Path:
    """The ledger file of partition ``partition_id`` in a node's ``ledger-dir``."""
    return Path(directory).expanduser() / f"privacy-ledger-p{partition_id}.json"


def _open_ledger(
    settings: dict,
    context: Context,
    partition_id: int,
    run: str,
    config: ConfigRecord,
    calibration: Calibration,
) -> NodeLedger:
    directory = str(settings.get(LEDGER_DIR_KEY, "")).strip()
    if directory:
        return NodeLedger.open(ledger_path(directory, partition_id))
    if LEDGER_RECORD in context.state.config_records:
        return NodeLedger.from_json(str(context.state.config_records[LEDGER_RECORD]["ledger"]))
    # No ledger file and a fresh context.state: a resumed run in simulation. The server hands
    # over the releases it recorded (those it received; a file ledger counts every one sent).
    ledger = NodeLedger()
    prior = config.get(PRIOR_RELEASES, [])
    if isinstance(prior, list) and 0 <= partition_id < len(prior):
        mechanism = "prior"  # recorded at the run's calibration
        for _ in range(int(prior[partition_id])):
            ledger.releases.append(
                Release(run=run, round=0, mechanism=mechanism, z=calibration.noise_multiplier)
            )
    return ledger


def _replied(config: ConfigRecord) -> dict[int, int]:
    """Round -> replies aggregated, from the server's list (index i is round i + 1; 0 unknown)."""
    values = config.get(SUM_REPLIED, [])
    if not isinstance(values, list):
        return {}
    return {i + 1: int(n) for i, n in enumerate(values) if int(n) > 0}


def _over_budget(
    ledger: NodeLedger,
    cfg: UmedaConfig,
    calibration: Calibration,
    policy: NodePolicy | None,
    run: str,
    z: float,
) -> str | None:
    """Why one more release of multiplier ``z`` is refused, or None."""
    if calibration.calibration == "total" and ledger.would_exceed(
        calibration.epsilon, calibration.delta, z, run=run
    ):
        spent = ledger.epsilon(calibration.delta, run=run)
        return (
            f"privacy budget spent: epsilon {spent:.3f} of the run's {calibration.epsilon:g} "
            f"after {ledger.count(run)} releases"
        )
    if policy is not None and policy.total_epsilon is not None:
        if ledger.path is None:
            return "policy.total-epsilon needs a ledger-dir to keep the node's releases in"
        if ledger.would_exceed(policy.total_epsilon, policy.max_delta, z):
            spent = ledger.epsilon(policy.max_delta)
            return (
                f"node privacy budget spent: epsilon {spent:.3f} of this node's "
                f"{policy.total_epsilon:g} (policy.total-epsilon) after {ledger.count()} "
                "releases over every run"
            )
    return None


def _refuse(msg: Message, code: int, reason: str) -> Message:
    log(WARNING, "Privacy guard: %s", reason)
    return Message(Error(code=code, reason=reason), reply_to=msg)


@lru_cache(maxsize=4)
def _calibration(cfg: UmedaConfig) -> Calibration:
    warning = scope_warning(cfg.privacy.scope)
    if warning:
        log(WARNING, "%s", warning)
    return run_calibration(cfg)


__all__ = [
    "LEDGER_RECORD",
    "ledger_path",
    "noise_shares",
    "privacy_guard",
    "privatized_state",
]
