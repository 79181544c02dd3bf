"""SP-DP as a client mod: the update is clipped and noised before the reply leaves the node.

Modelled on Flower's ``LocalDpMod``: the mod sits between the node and the train function,
keeps the received global model, lets the function train, and replaces the reply's model by
``global + privatize(local - global)`` on the keys the client trained (its ``trained``
record; every other key goes back exactly as received). With a compact upload (the
message's upload layout, ``umeda_flwr/upload.py``) the update is measured from the layout's
reference, so the clip and the noise apply to what is sent. The mechanism, clip, noise and scope
come from the run config's ``privacy.*`` keys: SP-DP or isotropic noise (local), the clip
alone (``central``: the server noises the sum) or ``1/sqrt(K)`` of the noise
(``distributed``, K from the round's config); with ``privacy.mechanism = "none"`` the mod
passes everything through.

The mod owns the client's privacy ledger in ``context.state``: a round that would take the
client past its budget is refused with an error reply (code ``BUDGET_EXHAUSTED``) before
any training, and each release adds ``epsilon`` (the client's cumulative spend) to the
reply's metrics. In a resumed run ``context.state`` is fresh, so the ledger starts from the
release count the server sends for this partition.
"""

from __future__ import annotations

from functools import lru_cache
from logging import WARNING

import torch
from flwr.app import ArrayRecord, ConfigRecord, Context, Error, Message
from flwr.clientapp.typing import ClientAppCallable
from flwr.common import log

from umeda_flwr.config import UmedaConfig
from umeda_flwr.messages import (
    BUDGET_EXHAUSTED,
    PRIOR_RELEASES,
    SERVER_ROUND,
    SUM_CLIENTS,
    TRAINED_RECORD,
)
from umeda_flwr.nn.model import kernel_keys
from umeda_flwr.privacy.accounting import Calibration, ClientAccountant, run_calibration
from umeda_flwr.privacy.spdp import (
    client_noise,
    dp_generator,
    privatize_update,
    scope_warning,
    signal_basis,
)
from umeda_flwr.seeds import derive_seed
from umeda_flwr.upload import layout_of

# The context.state record that holds the client's privacy ledger.
LEDGER_RECORD = "privacy"


def spdp_mod(msg: Message, context: Context, call_next: ClientAppCallable) -> Message:
    """Refuse an over-budget round, else train and privatize the reply's update."""
    cfg = UmedaConfig.from_run_config(context.run_config)
    if cfg.privacy.mechanism == "none" or "partition-id" not in context.node_config:
        return call_next(msg, context)  # a node without its partition: the app says so
    partition_id = int(context.node_config["partition-id"])
    config = msg.content["config"]
    server_round = int(config.get(SERVER_ROUND, 0))
    accountant = _ledger(context, cfg, config, partition_id)
    if accountant.would_exceed():
        reason = (
            f"privacy budget spent: epsilon {accountant.epsilon_spent():.3f} of "
            f"{accountant.budget:g} after {accountant.releases} releases; refusing round "
            f"{server_round}"
        )
        log(WARNING, "Client %d: %s", partition_id, reason)
        return Message(Error(code=BUDGET_EXHAUSTED, reason=reason), reply_to=msg)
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
    trained = [str(k) for k in reply.content[TRAINED_RECORD]["keys"]]
    local = reply.content["arrays"].to_torch_state_dict()
    stream = (partition_id, server_round)
    clients = int(config.get(SUM_CLIENTS, 1))
    state = privatized_state(
        cfg,
        accountant.calibration,
        received,
        local,
        trained,
        stream,
        clients=clients,
        spectral=spectral,
    )
    reply.content["arrays"] = ArrayRecord(state)
    reply.content["metrics"]["epsilon"] = accountant.spend()
    context.state[LEDGER_RECORD] = ConfigRecord({"ledger": accountant.to_json()})
    return reply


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


def _ledger(
    context: Context, cfg: UmedaConfig, config: ConfigRecord, partition_id: int
) -> ClientAccountant:
    calibration = _calibration(cfg)
    if LEDGER_RECORD in context.state.config_records:
        text = str(context.state.config_records[LEDGER_RECORD]["ledger"])
        return ClientAccountant.from_json(calibration, text)
    # A resumed run starts clients afresh; the server hands over the releases it recorded.
    prior = config.get(PRIOR_RELEASES, [])
    releases = 0
    if isinstance(prior, list) and 0 <= partition_id < len(prior):
        releases = int(prior[partition_id])
    return ClientAccountant(calibration, releases=releases)


@lru_cache(maxsize=4)
def _calibration(cfg: UmedaConfig) -> Calibration:
    warning = scope_warning(cfg.privacy.scope)
    if warning:
        log(WARNING, "%s", warning)
    return run_calibration(cfg)


__all__ = ["LEDGER_RECORD", "privatized_state", "spdp_mod"]
