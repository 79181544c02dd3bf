"""``umeda attack invert RUN_FOLDER``: what one client's upload of one round gives away.

The attacker is whoever reads the uploads (the server): it holds the global model that
client ``--client`` received in round ``--round`` (round 1: the run's initial model; later
rounds: the models the run kept, run config ``snapshot-every``), the client's upload, and
the run config. The upload is the client's own, replayed: its real training frames, its
seed stream and the run's training settings (``--batch-size`` / ``--local-steps`` change
what it would have sent; batch 1 and one step is the attacker's best case), privatized by
``--mechanism`` at ``--epsilon`` with the run's calibration (default: the run's own
mechanism; ``central`` and ``distributed`` noise the sum, so the server sees the clipped
upload itself or with its 1/sqrt(K) share). The noise is drawn from the run's seed, so one
call gives one report.

:func:`umeda_flwr.inversion.invert_update` then reconstructs frames and labels, and every
modality of the client is scored against the frames it really trained on, next to two
trivial guesses: the attack's own starting point (random public held-out frames of the
same sensors) and the public frames' mean (none for point clouds): SSIM of the CSI amplitude
map and the depth image, Chamfer distance of LiDAR / mmWave clouds, and the pose (MPJPE),
location (cm) and action (top-1) of the recovered labels. The report goes to the terminal
and, with a figure of truth vs reconstruction, into the run folder as
``inversion-<mechanism>-c<ID>-r<T>.json`` / ``.png``.
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from umeda_flwr.config import MECHANISMS


def inversion_of_run(
    folder: Path,
    *,
    client: int,
    server_round: int = 1,
    mechanism: str | None = None,
    epsilon: float | None = None,
    batch_size: int | None = None,
    local_steps: int | None = None,
    iterations: int = 200,
    restarts: int = 2,
    surrogate: str = "sgd",
    echo: Callable[[str], None] = lambda _: None,
) -> dict[str, Any]:
    """Attack client ``client``'s upload of ``server_round``; writes the JSON and figure."""
    import torch

    from umeda_flwr.commands.evaluate import load_run
    from umeda_flwr.data.federation import load_client, load_global, num_actions
    from umeda_flwr.inversion import invert_update
    from umeda_flwr.nn.model import feature_seed, trainable_keys, trained_keys
    from umeda_flwr.training import client_training, to_tensors

    run = load_run(folder)
    cfg = run.cfg
    if not 0 <= client < run.num_partitions:
        raise ValueError(f"--client {client}: the run has partitions 0..{run.num_partitions - 1}")
    if not 1 <= server_round <= cfg.num_server_rounds:
        raise ValueError(f"--round {server_round}: the run has rounds 1..{cfg.num_server_rounds}")
    mechanism = cfg.privacy.mechanism if mechanism is None else mechanism
    if mechanism not in MECHANISMS:
        raise ValueError(f"--mechanism must be one of {MECHANISMS}, got {mechanism!r}")
    epsilon = cfg.privacy.epsilon if epsilon is None else float(epsilon)
    if epsilon <= 0:
        raise ValueError(f"--epsilon must be > 0, got {epsilon}")
    batch_size = cfg.batch_size if batch_size is None else batch_size
    local_steps = cfg.local_steps if local_steps is None else local_steps

    # What the client received, and the upload it sends back (replayed as the ClientApp).
    received = _received_state(run, server_round)
    model = run.model
    model.load_state_dict(received)
    model.redraw_features(feature_seed(cfg.seed, cfg.model.feature_redraw, server_round))
    local = load_client(cfg, client, run.num_partitions)
    if len(local.train) == 0:
        raise ValueError(f"partition {client} has no training frames")
    train_set = to_tensors(local.train)
    trainable = set(trainable_keys(model, cfg.privacy.trainable))
    for name, param in model.named_parameters():
        param.requires_grad_(name in trainable)
    result = client_training(
        cfg,
        model,
        train_set,
        partition_id=client,
        server_round=server_round,
        steps=local_steps,
        batch_size=batch_size,
    )
    sent = {k: v.detach().clone() for k, v in model.state_dict().items()}
    modalities = local.profile.sensors.modalities
    keys = [k for k in trained_keys(sent.keys(), modalities) if k in trainable]
    if mechanism != "none":
        sent = _privatized(
            cfg,
            mechanism,
            epsilon,
            received,
            sent,
            keys,
            (client, server_round),
            clients=max(1, int(run.num_partitions * cfg.fraction_train)),
        )
    update = {k: sent[k] - received[k] for k in keys if not torch.equal(sent[k], received[k])}
    model.load_state_dict(received)
    echo(
        f"  partition {client} ({local.profile.profile}), round {server_round}: "
        f"{local_steps} step(s) of batch {batch_size}, mechanism {mechanism}; "
        f"{sum(v.numel() for v in update.values())} coordinates changed"
    )

    # The attack: public frames of the same sensors as the prior, every restart its own.
    generator = torch.Generator().manual_seed(cfg.seed)
    public = _public_frames(load_global(cfg), local.train)
    rows = len(result.batches) * len(result.batches[0])
    truth = train_set.take(torch.cat(list(result.batches)))
    template = _template(truth[0], modalities)
    actions = num_actions(cfg)
    priors = [_prior(public, rows, actions, generator) for _ in range(restarts)]
    inversion = invert_update(
        model,
        {k: received[k] for k in update},
        update,
        template,
        priors,
        steps=len(result.batches),
        batch_size=len(result.batches[0]),
        lr=cfg.round_lr(server_round),
        locator_lr=cfg.locator_lr(server_round),
        weight_decay=cfg.weight_decay,
        action_weight=cfg.action_loss_weight,
        iterations=iterations,
        surrogate=surrogate,
        generator=generator,
    )
    echo(f"  cosine distance of the reconstruction's update: {inversion.cosine_distance:.4f}")
    scores, shown = _scores(inversion, priors[0], truth, public, len(result.batches[0]), modalities)
    report = {
        "run": str(run.folder),
        "partition-id": client,
        "profile": local.profile.profile,
        "round": server_round,
        "mechanism": mechanism,
        "epsilon": epsilon if mechanism != "none" else None,
        "batch_size": len(result.batches[0]),
        "local_steps": len(result.batches),
        "frames": rows,
        "attack": {
            "iterations": iterations,
            "restarts": restarts,
            "surrogate": surrogate,
            "cosine_distance": inversion.cosine_distance,
            "restart_distances": inversion.restart_distances,
        },
        "scores": scores,
    }
    stem = f"inversion-{mechanism}-c{client}-r{server_round}"
    files = [run.folder / f"{stem}.json", run.folder / f"{stem}.png"]
    files[0].write_text(json.dumps(report, indent=2))
    _figure(files[1], shown, report)
    report["files"] = [str(f) for f in files]
    return report


def _received_state(run: Any, server_round: int) -> dict[str, Any]:
    """The global model the clients trained from in ``server_round``."""
    import torch

    from umeda_flwr.checkpoint import snapshots
    from umeda_flwr.data.federation import num_actions
    from umeda_flwr.nn.model import build_model

    kept = snapshots(run.folder)
    if server_round - 1 in kept:
        return torch.load(kept[server_round - 1], map_location="cpu", weights_only=True)
    if server_round == 1 and run.cfg.check_init_from() is None:
        model = build_model(run.cfg.model, num_actions=num_actions(run.cfg), seed=run.cfg.seed)
        return {k: v.detach().clone() for k, v in model.state_dict().items()}
    rounds = ", ".join(str(r + 1) for r in sorted(kept)) or "none"
    raise ValueError(
        f"the model the clients received in round {server_round} (the global model after "
        f"round {server_round - 1}) is not kept in {run.folder}; rounds that can be attacked: "
        f"1{' (initial model)' if run.cfg.check_init_from() is None else ''} and those after a "
        f"kept model ({rounds}); run with snapshot-every = k to keep more"
    )


def _privatized(cfg, mechanism, epsilon, received, sent, keys, stream, *, clients):
    """``sent`` after ``mechanism`` at ``epsilon`` (the run's calibration, seeded by the run)."""
    from clients.guard import privatized_state
    from umeda_flwr.privacy.accounting import run_calibration

    test_seed = cfg.privacy.test_seed if cfg.privacy.test_seed >= 0 else cfg.seed
    privacy = dataclasses.replace(
        cfg.privacy, mechanism=mechanism, epsilon=epsilon, test_seed=test_seed
    )
    private = dataclasses.replace(cfg, privacy=privacy)
    return privatized_state(
        private, run_calibration(private), received, sent, keys, stream, clients=clients
    )


def _public_frames(groups: list[tuple[str, Any]], like: Any) -> Any:
    """The public held-out frames with the sensors (and cloud sizes) of ``like``."""
    from umeda_flwr.data.types import SensingData

    def same(data: Any) -> bool:
        if data.modalities != like.modalities:
            return False
        return all(data.inputs[k].shape[1:] == like.inputs[k].shape[1:] for k in like.inputs)

    parts = [data for _, data in groups if same(data) and len(data)]
    if not parts:
        raise ValueError("the public held-out set has no frames of this client's sensors")
    return SensingData.concat(parts)


def _template(batch: Any, modalities: tuple[str, ...]) -> Any:
    """Masks, presence and Wi-Fi frames of the dummy frames: every point and stream there."""
    import torch

    from umeda_flwr.nn.model import SensorBatch

    return SensorBatch(
        inputs={},
        masks={k: torch.ones_like(v) for k, v in batch.masks.items()},
        present={k: torch.ones_like(v) if k in modalities else v for k, v in batch.present.items()},
        wifi_frame=batch.wifi_frame,
    )


def _prior(public: Any, rows: int, actions: int, generator: Any) -> Any:
    """One restart's start: ``rows`` random public frames and labels, uniform action."""
    import torch

    from umeda_flwr.inversion import DummyFrames
    from umeda_flwr.training import to_tensors

    take = torch.randint(len(public), (rows,), generator=generator).numpy()
    data = to_tensors(public.subset(take))
    raw = {}
    for name, value in data.batch.inputs.items():
        # CSI amplitudes are softplus(raw): start from its inverse.
        raw[name] = torch.log(torch.expm1(value.clamp_min(1e-4))) if name == "wifi-csi" else value
    logits = torch.zeros(rows, actions)
    return DummyFrames(raw, data.pose.clone(), data.location.clone(), logits)


def _scores(inversion, start, truth, public, batch_size, modalities):
    """Each modality and label: the attack's score, its starting point's and the public mean's.

    The reconstruction and its starting point (restart 1's public frames) are each matched
    to the true frames of their step's batch by a minimum-cost assignment; the public mean
    (of the inputs, pose and location; the majority action) needs no matching. Point
    clouds have no mean cloud. Also returns the first frame of each modality for the figure.
    """
    from umeda_flwr.inversion import chamfer_cm, csi_image, point_set, ssim

    batch, pose, location, action = truth
    pose, location, action = pose.numpy(), location.numpy(), action.numpy()
    start_inputs = {k: v.detach() for k, v in start.inputs().items()}
    scores: dict[str, Any] = {}
    shown: dict[str, Any] = {}
    for name in modalities:
        true = batch.inputs[name].numpy()
        # A type-C client's frame may lack a stream: score only frames that carry it.
        valid = batch.present[name].numpy().astype(bool)
        if not valid.any():
            continue
        if name in ("wifi-csi", "depth"):
            image = csi_image if name == "wifi-csi" else (lambda x: np.asarray(x, np.float64))

            def cost(a, b, im=image):
                truth_image = im(a)
                span = float(truth_image.max() - truth_image.min()) or 1.0
                return -ssim(truth_image, im(b), data_range=span)

            mean = np.asarray(public.inputs[name], np.float64).mean(0)
            rows = {
                "attack": _matched(cost, true, inversion.inputs[name].numpy(), batch_size, valid),
                "start": _matched(cost, true, start_inputs[name].numpy(), batch_size, valid),
                "mean": [cost(t, mean) for t in true[valid]],
            }
            scores[name] = _row("SSIM", {k: -np.asarray(v) for k, v in rows.items()}, True)
            first = int(valid.argmax())
            shown[name] = (true[first], inversion.inputs[name][first].numpy(), mean)
        else:
            masks = batch.masks[name].numpy()
            clouds = [
                point_set(t, m) if ok else None for t, m, ok in zip(true, masks, valid, strict=True)
            ]

            def cost(a, b):
                return chamfer_cm(a, point_set(b))

            rows = {
                "attack": _matched(cost, clouds, inversion.inputs[name].numpy(), batch_size, valid),
                "start": _matched(cost, clouds, start_inputs[name].numpy(), batch_size, valid),
            }
            scores[name] = _row("Chamfer cm", rows, False)
            shown[name] = (
                clouds[int(valid.argmax())],
                point_set(inversion.inputs[name][int(valid.argmax())].numpy()),
                point_set(start_inputs[name][int(valid.argmax())].numpy()),
            )

    def joints_mm(a, b):
        return float(np.linalg.norm(a - b, axis=-1).mean() * 1000)

    def location_cm(a, b):
        return float(np.linalg.norm(a - b) * 100)

    def wrong(a, b):
        return float(a != b)

    labels = (
        ("pose", "MPJPE mm", joints_mm, pose, inversion.pose, start.pose, public.pose),
        (
            "location",
            "error cm",
            location_cm,
            location,
            inversion.location,
            start.location,
            public.location,
        ),
    )
    for name, metric, fn, true, guess, begin, pub in labels:
        mean = np.asarray(pub, np.float64).mean(0)
        rows = {
            "attack": _matched(fn, true, guess.detach().numpy(), batch_size),
            "start": _matched(fn, true, begin.detach().numpy(), batch_size),
            "mean": [fn(t, mean) for t in true],
        }
        scores[name] = _row(metric, rows, False)
    majority = np.bincount(np.asarray(public.action)).argmax()
    # The dummy action starts uniform, so its start is no guess: the majority class is.
    rows = {
        "attack": _matched(wrong, action, inversion.action.numpy(), batch_size),
        "mean": [wrong(t, majority) for t in action],
    }
    top1 = {k: 100.0 - 100.0 * np.asarray(v) for k, v in rows.items()}
    scores["action"] = _row("top-1 %", top1, True)
    return scores, shown


def _matched(cost, true, guess, batch_size, valid=None) -> list[float]:
    """Each guess's cost against its true frame under the minimum-cost assignment per batch.

    ``valid``: the true frames that count (the others are nobody's match); a batch with
    fewer valid frames than guesses leaves its worst-placed guesses unscored.
    """
    from umeda_flwr.inversion import match

    valid = np.ones(len(true), bool) if valid is None else np.asarray(valid, bool)
    costs = []
    for begin in range(0, len(true), batch_size):
        columns = [j for j in range(begin, min(begin + batch_size, len(true))) if valid[j]]
        if not columns:
            continue
        guesses = range(begin, min(begin + batch_size, len(guess)))
        table = np.array([[cost(true[j], guess[i]) for j in columns] for i in guesses])
        picked = match(table)
        costs += [float(table[i, c]) for i, c in enumerate(picked) if c >= 0]
    return costs


def _row(metric: str, rows: dict[str, Any], higher_is_better: bool) -> dict[str, Any]:
    means = {k: float(np.mean(v)) for k, v in rows.items()}
    others = [v for k, v in means.items() if k != "attack"]
    best = max(others) if higher_is_better else min(others)
    gain = means["attack"] > best if higher_is_better else means["attack"] < best
    return {"metric": metric, **means, "better_than_trivial": bool(gain)}


def _figure(path: Path, shown: dict[str, Any], report: dict[str, Any]) -> None:
    """Truth, reconstruction and public mean (a cloud: the start) of frame 1, per modality."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from umeda_flwr.inversion import csi_image

    fig, axes = plt.subplots(
        len(shown), 3, figsize=(9, 2.9 * len(shown)), squeeze=False, layout="constrained"
    )
    titles = ("truth", "reconstruction", "public mean / start")
    for row, (name, frames) in zip(axes, shown.items(), strict=True):
        score = report["scores"][name]
        for ax, frame, title in zip(row, frames, titles, strict=True):
            if name in ("wifi-csi", "depth"):
                image = csi_image(frame) if name == "wifi-csi" else frame
                ax.imshow(image, aspect="auto", cmap="viridis")
                ax.set_xlabel("antenna x packet" if name == "wifi-csi" else "x")
            else:
                ax.scatter(frame[:, 0], frame[:, 2], s=4)
                ax.set_xlabel("x (m)")
                ax.set_aspect("equal", adjustable="datalim")
            ax.set_title(f"{name}: {title}", fontsize=9)
        row[0].set_ylabel(
            f"{score['metric']}: attack {score['attack']:.3g}\n"
            f"start {score.get('start', float('nan')):.3g}",
            fontsize=8,
        )
    eps = f", eps {report['epsilon']:g}" if report["epsilon"] else ""
    fig.suptitle(
        f"gradient inversion, partition {report['partition-id']} ({report['profile']}), "
        f"round {report['round']}, {report['mechanism']}{eps}, batch {report['batch_size']} "
        f"x {report['local_steps']} step(s)",
        fontsize=10,
    )
    fig.savefig(path, dpi=100)
    plt.close(fig)


def _cell(value: float | None, width: int) -> str:
    return f"{value:>{width}.3f}" if value is not None else "-".rjust(width)


def inversion_sweep(
    folder: Path,
    pairs: list[tuple[int, str | None]],
    attack: Callable[[int, str | None], dict[str, Any]],
    *,
    echo: Callable[[str], None] = lambda _: None,
) -> dict[str, Any]:
    """Attack every (client, mechanism) pair; the reports and a summary per mechanism.

    For each mechanism and each modality or label: the mean over the attacked clients of
    the attack's score, its start's and the public mean's, and in how many clients the
    attack beat its start. Also written to ``inversion-summary.json`` in ``folder``.
    """
    reports = []
    for number, (client, mechanism) in enumerate(pairs, start=1):
        echo(f"[{number}/{len(pairs)}] partition {client}, mechanism {mechanism or 'the run'}")
        reports.append(attack(client, mechanism))
    summary: dict[str, Any] = {}
    for report in reports:
        mine = summary.setdefault(report["mechanism"], {})
        for name, score in report["scores"].items():
            mine.setdefault(name, []).append(score)
    table = {}
    for mechanism, names in summary.items():
        table[mechanism] = {}
        for name, scores in names.items():
            higher = scores[0]["metric"] in ("SSIM", "top-1 %")
            row = {"metric": scores[0]["metric"], "clients": len(scores)}
            for key in ("attack", "start", "mean"):
                values = [s[key] for s in scores if key in s]
                if values:
                    row[key] = float(np.mean(values))
            if all("start" in s for s in scores):
                row["beats_start"] = sum(
                    (s["attack"] > s["start"]) if higher else (s["attack"] < s["start"])
                    for s in scores
                )
            table[mechanism][name] = row
    result = {"run": reports[0]["run"], "reports": reports, "summary": table}
    path = Path(reports[0]["run"]) / "inversion-summary.json"
    path.write_text(json.dumps(result, indent=2))
    result["files"] = [str(path)]
    return result


def format_inversion(report: dict[str, Any]) -> str:
    """The report as a table (a sweep: every report, then the summary per mechanism)."""
    if "summary" in report:
        return _format_sweep(report)
    return _format_one(report)


def _format_sweep(result: dict[str, Any]) -> str:
    lines = [_format_one({**r, "files": []}).rstrip() + "\n" for r in result["reports"]]
    lines += [
        "summary over the attacked clients (means; beats start: clients where the attack "
        "ended better than its start)",
        "mechanism   | what      | metric     | clients | attack   | its start | public mean "
        "| beats start",
    ]
    for mechanism, names in result["summary"].items():
        for name, row in names.items():
            beats = f"{row['beats_start']} of {row['clients']}" if "beats_start" in row else "-"
            lines.append(
                f"{mechanism:<11} | {name:<9} | {row['metric']:<10} | {row['clients']:>7} | "
                f"{row['attack']:>8.3f} | {_cell(row.get('start'), 9)} | "
                f"{_cell(row.get('mean'), 11)} | {beats}"
            )
    lines += ["", *(f"wrote {f}" for f in result.get("files", []))]
    return "\n".join(lines)


def _format_one(report: dict[str, Any]) -> str:
    """The report as a table: each modality and label, attack vs trivial guess."""
    eps = f" at epsilon {report['epsilon']:g}" if report["epsilon"] else ""
    attack = report["attack"]
    lines = [
        f"{report['run']}: partition {report['partition-id']} ({report['profile']}), round "
        f"{report['round']}, mechanism {report['mechanism']}{eps}",
        f"upload of {report['local_steps']} step(s) x batch {report['batch_size']} "
        f"({report['frames']} frames); attack: {attack['iterations']} iterations x "
        f"{attack['restarts']} restart(s) unrolling {attack['surrogate']}, cosine distance "
        f"{attack['cosine_distance']:.4f}",
        "",
        "what      | metric     | attack   | its start | public mean | better than both",
    ]
    lines += [
        f"{name:<9} | {s['metric']:<10} | {s['attack']:>8.3f} | {_cell(s.get('start'), 9)} | "
        f"{_cell(s.get('mean'), 11)} | {'yes' if s['better_than_trivial'] else 'no'}"
        for name, s in report["scores"].items()
    ]
    lines += ["", *(f"wrote {f}" for f in report.get("files", []))]
    return "\n".join(lines)


__all__ = ["format_inversion", "inversion_of_run", "inversion_sweep"]
