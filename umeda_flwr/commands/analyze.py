"""``umeda analyze alignment RUN_FOLDER``: how alike the clients' embeddings are (kernel MMD).

The run folder's final model embeds a sample of each client's training split (the run's
clients, regenerated from its config like ``umeda evaluate`` does); the report gives the MMD
between every pair of clients and from each client to all of them pooled
(``umeda_flwr/alignment.py``), and writes ``alignment.json`` and ``alignment.png`` (a PCA of
the embeddings coloured by sensor profile and by scene) into the run folder.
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


def alignment_of_run(
    folder: Path, *, samples: int = 128, echo: Callable[[str], None] = lambda _: None
) -> dict[str, Any]:
    """The alignment report of ``folder``'s final model, with the files it wrote."""
    import numpy as np
    import torch

    from umeda_flwr.alignment import ClientEmbeddings, alignment_report, embeddings, pca_2d
    from umeda_flwr.data.federation import load_client
    from umeda_flwr.training import to_tensors

    run = load_run(folder)
    echo(
        f"{run.folder}: no checkpoints of earlier rounds are kept, so this analyzes the final "
        f"model (round {run.final_round})"
    )
    generator = torch.Generator().manual_seed(run.cfg.seed)
    clients = []
    for pid in range(run.num_partitions):
        local = load_client(run.cfg, pid, run.num_partitions)
        train = local.train
        if len(train) == 0:
            continue
        take = torch.randperm(len(train), generator=generator)[:samples].sort().values.numpy()
        subset = train.subset(take)
        features = embeddings(run.model, to_tensors(subset))
        clients.append(
            ClientEmbeddings(pid, local.profile.profile, features, np.asarray(subset.scene))
        )
    echo(f"  {sum(len(c.features) for c in clients)} embeddings of {len(clients)} clients")
    report = {
        "run": str(run.folder),
        "round": run.final_round,
        "embedding": "encoder features read by the heads (summary token + mean token)",
        **alignment_report(clients),
    }
    (run.folder / REPORT_FILE).write_text(json.dumps(report, indent=2))
    _figure(run.folder / FIGURE_FILE, clients, pca_2d(torch.cat([c.features for c in clients])))
    report["files"] = [str(run.folder / REPORT_FILE), str(run.folder / FIGURE_FILE)]
    return report


def _figure(path: Path, clients: list[Any], points: Any) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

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
    lines += ["", *(f"wrote {f}" for f in report["files"])]
    return "\n".join(lines)


def _maybe(value: float | None) -> str:
    return "-" if value is None else f"{value:.4f}"


@analyze_app.command("alignment")
def alignment(
    run_folder: Annotated[
        Path,
        typer.Argument(help="A finished run folder (config.toml, results.json, model.pt)."),
    ],
    samples: Annotated[
        int, typer.Option(min=2, help="Training samples embedded per client.")
    ] = 128,
    as_json: Annotated[
        bool, typer.Option("--json", help="Print one JSON object instead of the table.")
    ] = False,
) -> None:
    """Kernel MMD between the clients' embeddings under the run's final model."""
    try:
        report = alignment_of_run(
            run_folder, samples=samples, echo=lambda s: typer.echo(s, err=True)
        )
    except RunFolderError as err:
        raise typer.BadParameter(str(err), param_hint="'RUN_FOLDER'") from None
    except (OSError, ValueError) as err:
        typer.echo(f"Error: cannot analyze {run_folder}: {err}", err=True)
        raise typer.Exit(1) from None
    typer.echo(json.dumps(report) if as_json else format_alignment(report))


__all__ = ["alignment_of_run", "analyze_app", "format_alignment"]
