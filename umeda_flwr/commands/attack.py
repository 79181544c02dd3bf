"""``umeda attack membership RUN_FOLDER``: what the released model says about its training data.

The run folder's final model (``umeda evaluate`` loads it the same way) scores every
client's training frames (members) and the same client's held-out frames (non-members,
same people, rooms and sensors), both regenerated from the run's config; the loss-threshold
attack's AUC and advantage per client, per sensor profile and pooled
(``umeda_flwr/membership.py``) go to the terminal and to ``membership.json`` and
``membership.png`` (the ROC curves) in the run folder. Run it on runs of each privacy
mechanism to compare them.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path
from typing import Annotated, Any

import typer

from umeda_flwr.commands.evaluate import RunFolderError, load_run

attack_app = typer.Typer(
    help="Attacks on a finished run: what an adversary learns from what was released.",
    no_args_is_help=True,
)

RunFolder = Annotated[
    Path, typer.Argument(help="A finished run folder (config.toml, results.json, model.pt).")
]
AsJson = Annotated[bool, typer.Option("--json", help="Print the report as one JSON object.")]

MEMBERSHIP_FILE = "membership.json"
MEMBERSHIP_FIGURE = "membership.png"


def membership_of_run(
    folder: Path,
    *,
    samples: int = 256,
    clients: int | None = None,
    echo: Callable[[str], None] = lambda _: None,
) -> dict[str, Any]:
    """The membership report of ``folder``'s final model; writes its JSON and figure there.

    At most ``samples`` training and ``samples`` held-out frames per client, drawn with the
    run's seed, so two calls on one folder give one report; ``clients``: only the first
    that many partitions (None: all; the sensor profiles cycle over partition IDs).
    """
    import torch

    from umeda_flwr.data.federation import load_client
    from umeda_flwr.membership import ClientFrames, frame_losses, membership_report
    from umeda_flwr.training import to_tensors

    run = load_run(folder)
    generator = torch.Generator().manual_seed(run.cfg.seed)
    attacked = []
    for pid in range(min(run.num_partitions, clients or run.num_partitions)):
        local = load_client(run.cfg, pid, run.num_partitions)
        if len(local.train) == 0 or len(local.test) == 0:
            echo(f"  partition {pid}: no training or no held-out frames, left out")
            continue
        splits = []
        for split in (local.train, local.test):
            take = torch.randperm(len(split), generator=generator)[:samples]
            frames = to_tensors(split.subset(take.sort().values.numpy()))
            splits.append(frame_losses(run.model, frames))
        attacked.append(ClientFrames(pid, local.profile.profile, *splits))
        echo(f"  partition {pid} ({local.profile.profile}): {len(splits[0])} + {len(splits[1])}")
    if not attacked:
        raise ValueError("no client of the run has both training and held-out frames")
    report = {
        "run": str(run.folder),
        "round": run.final_round,
        "privacy": {
            "mechanism": run.cfg.privacy.mechanism,
            "epsilon": run.cfg.privacy.epsilon if run.cfg.privacy.mechanism != "none" else None,
        },
        "attack": "loss threshold (lower loss = member); members: a client's training "
        "frames, non-members: its held-out frames",
        **membership_report(attacked),
    }
    files = [run.folder / MEMBERSHIP_FILE, run.folder / MEMBERSHIP_FIGURE]
    files[0].write_text(json.dumps(report, indent=2))
    _roc_figure(files[1], attacked, report)
    report["files"] = [str(f) for f in files]
    return report


def _roc_figure(path: Path, clients: list[Any], report: dict[str, Any]) -> None:
    import matplotlib
    import numpy as np

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from umeda_flwr.membership import roc_curve

    fig, ax = plt.subplots(figsize=(5.2, 4.6))
    groups = {p: [c for c in clients if c.profile == p] for p in report["profiles"]}
    groups["pooled"] = clients
    for name, mine in groups.items():
        fpr, tpr = roc_curve(
            np.concatenate([c.member_losses for c in mine]),
            np.concatenate([c.nonmember_losses for c in mine]),
        )
        auc = report["pooled" if name == "pooled" else "profiles"]
        auc = auc["auc"] if name == "pooled" else auc[name]["auc"]
        ax.plot(fpr, tpr, lw=2.2 if name == "pooled" else 1.2, label=f"{name} (AUC {auc:.3f})")
    ax.plot([0, 1], [0, 1], color="grey", ls=":", label="chance")
    mech = report["privacy"]["mechanism"]
    eps = report["privacy"]["epsilon"]
    ax.set_title(f"membership, loss threshold: {mech}" + (f", eps {eps:g}" if eps else ""))
    ax.set_xlabel("false-positive rate (held-out frames called members)")
    ax.set_ylabel("true-positive rate (training frames found)")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def format_membership(report: dict[str, Any]) -> str:
    """The report as tables: pooled, per profile and per client."""
    privacy = report["privacy"]
    eps = f", epsilon {privacy['epsilon']:g}" if privacy["epsilon"] is not None else ""
    pooled = report["pooled"]
    lines = [
        f"{report['run']}: round {report['round']}, privacy {privacy['mechanism']}{eps}",
        f"loss-threshold attack: pooled AUC {pooled['auc']:.3f} (0.5 = chance), advantage "
        f"{pooled['advantage']:.3f}; mean over clients AUC {report['mean_client_auc']:.3f}, "
        f"largest client advantage {report['max_client_advantage']:.3f}",
        "",
        "profile | AUC   | advantage | loss members | loss held-out",
    ]
    lines += [
        f"{name:<7} | {s['auc']:.3f} | {s['advantage']:>9.3f} | {s['member_loss']:>12.4g} | "
        f"{s['nonmember_loss']:.4g}"
        for name, s in report["profiles"].items()
    ]
    lines += ["", "partition | profile | members | held-out | AUC   | advantage"]
    lines += [
        f"{c['partition-id']:>9} | {c['profile']:<7} | {c['members']:>7} | {c['nonmembers']:>8} | "
        f"{c['auc']:.3f} | {c['advantage']:.3f}"
        for c in report["clients"]
    ]
    lines += ["", *(f"wrote {f}" for f in report["files"])]
    return "\n".join(lines)


@attack_app.command("membership")
def membership(
    run_folder: RunFolder,
    samples: Annotated[
        int, typer.Option(min=1, help="Training and held-out frames scored per client, each.")
    ] = 256,
    clients: Annotated[
        int | None,
        typer.Option(min=1, help="Attack only the first N partitions (default: every client)."),
    ] = None,
    as_json: AsJson = False,
) -> None:
    """Loss-threshold membership inference on the final model: AUC per client and pooled."""
    _report(
        run_folder,
        lambda echo: membership_of_run(run_folder, samples=samples, clients=clients, echo=echo),
        format_membership,
        as_json,
    )


@attack_app.command("invert")
def invert(
    run_folder: RunFolder,
    clients: Annotated[
        list[int],
        typer.Option("--client", min=0, help="The partition attacked (repeat for several)."),
    ],
    server_round: Annotated[
        int,
        typer.Option(
            "--round",
            min=1,
            help="The round whose upload is attacked (1, or one after a kept model).",
        ),
    ] = 1,
    mechanisms: Annotated[
        list[str] | None,
        typer.Option(
            "--mechanism",
            help="What protects the upload: none, isotropic, spdp, central or distributed "
            "(default: the run's privacy.mechanism; repeat for several).",
        ),
    ] = None,
    epsilon: Annotated[
        float | None, typer.Option(help="The budget (default: the run's privacy.epsilon).")
    ] = None,
    batch_size: Annotated[
        int | None,
        typer.Option(min=1, help="The client's batch size (default: the run's; 1: best case)."),
    ] = None,
    local_steps: Annotated[
        int | None, typer.Option(min=1, help="The client's local steps (default: the run's).")
    ] = None,
    iterations: Annotated[int, typer.Option(min=1, help="Attack steps per restart.")] = 200,
    restarts: Annotated[int, typer.Option(min=1, help="Attack restarts; the best is kept.")] = 2,
    surrogate: Annotated[
        str, typer.Option(help="The training the attacker unrolls: sgd or adamw (the clients').")
    ] = "sgd",
    as_json: AsJson = False,
) -> None:
    """Gradient inversion of client uploads: what they reveal, against trivial guesses.

    Several --client and --mechanism values attack every pair and add a summary per
    mechanism (inversion-summary.json in the run folder).
    """
    from umeda_flwr.commands.invert import format_inversion, inversion_of_run, inversion_sweep

    def attack(echo: Callable[[str], None]) -> dict[str, Any]:
        def one(client: int, mechanism: str | None) -> dict[str, Any]:
            return inversion_of_run(
                run_folder,
                client=client,
                server_round=server_round,
                mechanism=mechanism,
                epsilon=epsilon,
                batch_size=batch_size,
                local_steps=local_steps,
                iterations=iterations,
                restarts=restarts,
                surrogate=surrogate,
                echo=echo,
            )

        pairs = [(c, m) for m in mechanisms or [None] for c in clients]
        if len(pairs) == 1:
            return one(*pairs[0])
        return inversion_sweep(run_folder, pairs, one, echo=echo)

    _report(run_folder, attack, format_inversion, as_json)


def _report(
    run_folder: Path,
    attack: Callable[[Callable[[str], None]], dict[str, Any]],
    formatted: Callable[[dict[str, Any]], str],
    as_json: bool,
) -> None:
    """Run ``attack`` (progress to stderr) and print its report; errors as the CLI's."""
    try:
        report = attack(lambda line: typer.echo(line, err=True))
    except RunFolderError as err:
        raise typer.BadParameter(str(err), param_hint="'RUN_FOLDER'") from None
    except (OSError, ValueError) as err:
        typer.echo(f"Error: cannot attack {run_folder}: {err}", err=True)
        raise typer.Exit(1) from None
    typer.echo(json.dumps(report) if as_json else formatted(report))


__all__ = ["attack_app", "format_membership", "membership_of_run"]
