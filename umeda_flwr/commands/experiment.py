"""``umeda experiment NAME``: run the paper-style experiment ``conf/NAME`` and summarize it."""

from __future__ import annotations

import signal
import sys
from pathlib import Path
from typing import Annotated

import typer

from umeda_flwr.experiment import ExperimentError, load_experiment, run_experiment

APP_ROOT = Path(__file__).resolve().parents[2]

experiment_app = typer.Typer(
    help="Run conf/NAME/*.toml (one method or sweep point per file) through `flwr run`.",
    no_args_is_help=True,
    # One command, no sub-commands: options may follow NAME.
    context_settings={"allow_interspersed_args": True},
)


@experiment_app.callback(invoke_without_command=True)
def experiment(
    name: Annotated[str, typer.Argument(help="Experiment: the folder conf/NAME.")],
    methods: Annotated[
        str, typer.Option(help="Comma-separated methods (file stems) to run; default all.")
    ] = "",
    seeds: Annotated[
        int, typer.Option(help="Seeds 0..N-1 per method; default from _experiment.toml.")
    ] = 0,
    out: Annotated[Path | None, typer.Option(help="Results folder; default results/NAME.")] = None,
    force: Annotated[bool, typer.Option(help="Rerun runs whose results are present.")] = False,
    reuse: Annotated[
        bool,
        typer.Option(help="Reuse a run with the same config from another results folder."),
    ] = True,
    run: Annotated[
        bool,
        typer.Option(
            help="--no-run: start no run; only reuse runs, analyze the run folders present "
            "(the membership, invert, alignment and transfer tables of _experiment.toml) "
            "and rewrite "
            "summary.csv and plots."
        ),
    ] = True,
    app: Annotated[
        Path, typer.Option(help="The Flower app (folder with pyproject.toml).")
    ] = APP_ROOT,
) -> None:
    """Run every method x seed not yet done, then write summary.csv (and plots)."""
    folder = Path(name) if Path(name).is_dir() else app / "conf" / name
    # SIGTERM (and SIGINT, which a background shell job ignores) unwind through the run
    # loop, so the SuperLink it started is stopped.
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))
    signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        experiment = load_experiment(folder)
        run_experiment(
            experiment,
            out or Path("results") / experiment.name,
            app=app,
            methods=[m.strip() for m in methods.split(",") if m.strip()],
            seeds=seeds or None,
            force=force,
            reuse=reuse,
            run=run,
            echo=typer.echo,
        )
    except ExperimentError as err:
        typer.echo(f"Error: {err}", err=True)
        raise typer.Exit(2) from None
