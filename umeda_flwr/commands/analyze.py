"""``umeda analyze alignment RUN_FOLDER``: how alike the clients' embeddings are (kernel MMD).

The run folder's final model embeds a sample of each client's training split (the run's
clients, regenerated from its config like ``umeda evaluate`` does); the report gives the MMD
between every pair of clients and from each client to all of them pooled
(``umeda_flwr/alignment.py``), and writes ``alignment.json`` and ``alignment.png`` (a PCA of
the embeddings coloured by sensor profile and by scene) into the run folder. A run with
``snapshot-every = k`` keeps the models of rounds 0, k, 2k, ...: the report then follows the
MMD over those rounds (``alignment-rounds.png``; several run folders share one figure).
"""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path
from typing import Annotated, Any

import typer

from umeda_flwr.commands.evaluate import RunFolderError, load_run

analyze_app = typer.Typer(
    help="Analyses of a finished run folder.",
    no_args_is_help=True,
)

REPORT_FILE = "alignment.json"
FIGURE_FILE = "alignment.png"
ROUNDS_FIGURE_FILE = "alignment-rounds.png"
# What the report keeps of each round.
ROUND_KEYS = ("mean_pairwise", "within_profile", "across_profile", "mmd_to_pooled")


def alignment_of_run(
    folder: Path, *, samples: int = 128, echo: Callable[[str], None] = lambda _: None
) -> dict[str, Any]:
    """The alignment report of ``folder``'s final model, over its kept rounds if any.

    The report is the final model's (:func:`~umeda_flwr.alignment.alignment_report`) with
    ``rounds``: the summary of every model the run kept (``snapshot-every``) and the final
    one. It writes ``alignment.json`` and ``alignment.png`` into the run folder, and
    ``alignment-rounds.png`` when there is more than one round.
    """
    import torch

    from umeda_flwr.alignment import ClientEmbeddings, alignment_report, embeddings, pca_2d
    from umeda_flwr.checkpoint import snapshots
    from umeda_flwr.data.federation import load_client
    from umeda_flwr.nn.model import feature_seed
    from umeda_flwr.training import to_tensors

    run = load_run(folder)
    kept = snapshots(run.folder)
    if not kept:
        echo(
            f"{run.folder}: no models of earlier rounds are kept (run config snapshot-every), "
            f"so this analyzes the final model (round {run.final_round})"
        )
    generator = torch.Generator().manual_seed(run.cfg.seed)
    clients = []
    for pid in range(run.num_partitions):
        local = load_client(run.cfg, pid, run.num_partitions)
        if len(local.train) == 0:
            continue
        take = torch.randperm(len(local.train), generator=generator)[:samples]
        clients.append((pid, local.profile.profile, local.train.subset(take.sort().values.numpy())))
    final_state = {k: v.clone() for k, v in run.model.state_dict().items()}
    states = {r: path for r, path in kept.items() if r != run.final_round}
    rounds, report, embedded = [], None, []
    for server_round in [*sorted(states), run.final_round]:
        state = final_state
        if server_round in states:
            state = torch.load(states[server_round], map_location="cpu", weights_only=True)
        run.model.load_state_dict(state)
        seed = feature_seed(run.cfg.seed, run.cfg.model.feature_redraw, server_round)
        run.model.redraw_features(seed)
        embedded = [
            ClientEmbeddings(pid, profile, embeddings(run.model, to_tensors(data)), data.scene)
            for pid, profile, data in clients
        ]
        report = alignment_report(embedded)
        rounds.append({"round": server_round, **{k: report[k] for k in ROUND_KEYS}})
        echo(f"  round {server_round}: mean pairwise MMD {report['mean_pairwise']:.4f}")
    assert report is not None
    echo(f"  {sum(len(c.features) for c in embedded)} embeddings of {len(embedded)} clients")
    report = {
        "run": str(run.folder),
        "round": run.final_round,
        "embedding": "encoder features read by the heads (summary token + mean token)",
        **report,
        "rounds": rounds,
    }
    files = [run.folder / REPORT_FILE, run.folder / FIGURE_FILE]
    files[0].write_text(json.dumps(report, indent=2))
    points = pca_2d(torch.cat([c.features for c in embedded]))
    _pca_figure(files[1], embedded, points)
    if len(rounds) > 1:
        files.append(run.folder / ROUNDS_FIGURE_FILE)
        rounds_figure(files[-1], {run.folder.name: rounds})
    report["files"] = [str(f) for f in files]
    return report


def rounds_figure(path: Path, runs: dict[str, list[dict[str, Any]]]) -> None:
    """Mean pairwise MMD over the rounds, one line per run (dashed: across profiles)."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(6.5, 4.2))
    for name, rounds in runs.items():
        x = [r["round"] for r in rounds]
        (line,) = ax.plot(x, [r["mean_pairwise"] for r in rounds], marker="o", label=name)
        across = [r["across_profile"] for r in rounds]
        if all(a is not None for a in across):
            ax.plot(x, across, ls="--", color=line.get_color(), label=f"{name}, across profiles")
    ax.set_xlabel("round")
    ax.set_ylabel("MMD between clients (mean over pairs)")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _pyplot() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _pca_figure(path: Path, clients: list[Any], points: Any) -> None:
    import numpy as np

    plt = _pyplot()
    xy = points.numpy()
    profiles = np.concatenate([[c.profile] * len(c.features) for c in clients])
    scenes = np.concatenate([c.scenes for c in clients])
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.8))
    for ax, labels, title in ((axes[0], profiles, "sensor profile"), (axes[1], scenes, "scene")):
        for value in sorted(set(labels.tolist())):
            rows = labels == value
            name = f"E{int(value) + 1:02d}" if title == "scene" else str(value)
            ax.scatter(xy[rows, 0], xy[rows, 1], s=6, alpha=0.6, label=name)
        ax.set_title(f"embeddings by {title} (PCA; umap-learn is not installed)")
        ax.set_xlabel("PC 1")
        ax.set_ylabel("PC 2")
        ax.legend(markerscale=3, fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def format_alignment(report: dict[str, Any]) -> str:
    """The report as a short table: each client's profile and MMD to the pooled set."""
    lines = [
        f"{report['run']}: round {report['round']}, RBF bandwidth {report['bandwidth']:.4g} "
        "(median pairwise distance)",
        f"mean pairwise MMD {report['mean_pairwise']:.4f}; within a sensor profile "
        f"{_maybe(report['within_profile'])}, across profiles {_maybe(report['across_profile'])}",
        "",
        "partition | profile | samples | MMD to pooled",
    ]
    for client, mmd in zip(report["clients"], report["mmd_to_pooled"], strict=True):
        lines.append(
            f"{client['partition-id']:>9} | {client['profile']:<7} | {client['samples']:>7} | "
            f"{mmd:.4f}"
        )
    if len(report["rounds"]) > 1:
        lines += ["", "round | mean pairwise | within profile | across profiles"]
        lines += [
            f"{r['round']:>5} | {r['mean_pairwise']:>13.4f} | {_maybe(r['within_profile']):>14} | "
            f"{_maybe(r['across_profile'])}"
            for r in report["rounds"]
        ]
    lines += ["", *(f"wrote {f}" for f in report["files"])]
    return "\n".join(lines)


def _maybe(value: float | None) -> str:
    return "-" if value is None else f"{value:.4f}"


@analyze_app.command("alignment")
def alignment(
    run_folders: Annotated[
        list[Path],
        typer.Argument(help="Finished run folders (config.toml, results.json, model.pt)."),
    ],
    samples: Annotated[
        int, typer.Option(min=2, help="Training samples embedded per client.")
    ] = 128,
    figure: Annotated[
        Path,
        typer.Option(help="With several run folders: the figure of all of them over rounds."),
    ] = Path(ROUNDS_FIGURE_FILE),
    as_json: Annotated[
        bool, typer.Option("--json", help="Print one JSON object per run instead of tables.")
    ] = False,
) -> None:
    """Kernel MMD between the clients' embeddings, over the rounds each run kept."""
    reports = []
    for folder in run_folders:
        try:
            reports.append(
                alignment_of_run(folder, samples=samples, echo=lambda s: typer.echo(s, err=True))
            )
        except RunFolderError as err:
            raise typer.BadParameter(str(err), param_hint="'RUN_FOLDERS'") from None
        except (OSError, ValueError) as err:
            typer.echo(f"Error: cannot analyze {folder}: {err}", err=True)
            raise typer.Exit(1) from None
    if len(reports) > 1:
        rounds_figure(figure, {Path(r["run"]).name: r["rounds"] for r in reports})
        typer.echo(f"wrote {figure}", err=True)
    for report in reports:
        typer.echo(json.dumps(report) if as_json else format_alignment(report))


__all__ = ["alignment_of_run", "analyze_app", "format_alignment", "rounds_figure"]
