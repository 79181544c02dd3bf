"""An in-process federation for the model ablations of docs/model.md.

``python -m umeda_flwr.bench.ablation [--rounds R] [--test-seed S] [key=value ...]`` trains
the default 12-client federation with modality-aware FedAvg in one process: each round
every client starts from the global weights and runs :func:`umeda_flwr.training.train_local`
on its split (the ClientApp's own loop and learning rates), and each key is averaged
over the clients that trained it (``trained_keys``), weighted by examples, as UmedaStrategy
does for every non-kernel key, then the Wi-Fi locator takes UmedaStrategy's server momentum
(``aggregation.locator-momentum``). It prints the per-profile scores on a global held-out set of
people no client has (``--test-seed``) every 5 rounds, and both trivial references.

This is the fast loop for comparing model changes on paired seeds, without Ray, messages or
Diff-GNO; the numbers a user sees come from ``flwr run`` and ``umeda evaluate``.
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Sequence

import torch

from umeda_flwr.aggregation import ServerMomentum, modality_aware_average
from umeda_flwr.config import UmedaConfig
from umeda_flwr.data.federation import load_client, load_global, num_actions
from umeda_flwr.evaluation import (
    Estimates,
    HeldOut,
    Labels,
    Report,
    merge,
    reference_scores,
    score,
)
from umeda_flwr.nn.model import build_model, locator_keys, trained_keys
from umeda_flwr.seeds import derived_generator
from umeda_flwr.training import predict, to_tensors, train_local


def federated_fit(
    cfg: UmedaConfig,
    *,
    num_clients: int,
    test_seed: int,
    every: int = 5,
    log=print,
) -> Report:
    """Train ``cfg.num_server_rounds`` rounds in process; the last round's scored report."""
    started = time.perf_counter()
    clients = [load_client(cfg, pid, num_clients) for pid in range(num_clients)]
    train = [to_tensors(c.train) for c in clients]
    groups = load_global(UmedaConfig.from_run_config({**cfg.to_run_config(), "seed": test_seed}))
    held = HeldOut.from_groups(groups)
    tensors = [to_tensors(data) for _, data in groups]
    references = reference_scores(Labels.join([c.train for c in clients]), held)
    log(f"data ready in {time.perf_counter() - started:.1f} s")
    model = build_model(cfg.model, num_actions=num_actions(cfg), seed=cfg.seed)
    state = {k: v.clone() for k, v in model.state_dict().items()}
    beta = cfg.aggregation.locator_momentum
    momentum = ServerMomentum(locator_keys(state), beta) if beta > 0 else None
    report: Report = {}
    for server_round in range(1, cfg.num_server_rounds + 1):
        replies = []
        for pid, client in enumerate(clients):
            model.load_state_dict(state)
            result = train_local(
                model,
                train[pid],
                steps=cfg.local_steps,
                batch_size=cfg.batch_size,
                lr=cfg.round_lr(server_round),
                locator_lr=cfg.locator_lr(server_round),
                weight_decay=cfg.weight_decay,
                generator=derived_generator(cfg.seed, pid, server_round),
                single_view=cfg.single_view,
            )
            keys = set(trained_keys(state, client.profile.sensors.modalities))
            local = {k: v.clone() for k, v in model.state_dict().items()}
            replies.append((local, keys, result.num_examples))
        state = _modality_aware_mean(state, replies, momentum)
        if server_round % every == 0 or server_round == cfg.num_server_rounds:
            model.load_state_dict(state)
            report = score(held, Estimates.join([predict(model, t) for t in tensors]))
            log(
                f"[round {server_round}] {time.perf_counter() - started:.0f} s :: "
                + format_report(report)
            )
    return merge(report, references)


def _modality_aware_mean(
    state: dict[str, torch.Tensor],
    replies: Sequence[tuple[dict[str, torch.Tensor], set[str], int]],
    momentum: ServerMomentum | None = None,
) -> dict[str, torch.Tensor]:
    """UmedaStrategy's :func:`~umeda_flwr.aggregation.modality_aware_average`, on tensors.

    Then its server momentum on the Wi-Fi locator, where the run has one.
    """
    sent = {k: v.numpy() for k, v in state.items()}
    trained = [keys for _, keys, _ in replies]
    mean = modality_aware_average(
        sent,
        [{k: v.numpy() for k, v in local.items()} for local, _, _ in replies],
        trained,
        [n for _, _, n in replies],
    )
    if momentum is not None:
        mean = momentum.step(sent, mean, set().union(*trained))
    return {k: torch.from_numpy(v) for k, v in mean.items()}


def format_report(report: Report) -> str:
    """``profile MPJPE/PA-MPJPE/top-1%/loc`` for every profile and overall."""
    entries = {**report["profiles"], "all": report["overall"]}
    return " | ".join(
        f"{p} {r['mpjpe_mm']:.0f}/{r['pa_mpjpe_mm']:.0f}/{r['top1']:.0f}%/{r['loc_rmse_cm']:.1f}"
        for p, r in entries.items()
    )


def main(argv: Sequence[str] | None = None) -> None:
    """Parse the command line, train, print the last round and the references."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--clients", type=int, default=12)
    parser.add_argument("--test-seed", type=int, default=5)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("overrides", nargs="*", help="run-config key=value pairs")
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    defaults = UmedaConfig.from_run_config({}).to_run_config()
    overrides = {}
    for pair in args.overrides:
        key, _, value = pair.partition("=")
        if key not in defaults:
            parser.error(f"unknown run-config key {key!r}")
        kind = type(defaults[key])
        overrides[key] = value.lower() == "true" if kind is bool else kind(value)
    cfg = UmedaConfig.from_run_config(overrides)
    report = federated_fit(cfg, num_clients=args.clients, test_seed=args.test_seed)
    for name, entry in report["profiles"].items():
        print(
            f"references {name}: mean predictor {entry['mean_predictor_mpjpe_mm']:.0f} mm / "
            f"{entry['mean_predictor_loc_rmse_cm']:.1f} cm, per-scene mean "
            f"{entry['scene_mean_predictor_mpjpe_mm']:.0f} mm / "
            f"{entry['scene_mean_predictor_loc_rmse_cm']:.1f} cm"
        )


if __name__ == "__main__":
    main()
