"""Running an experiment: one ``flwr run`` per (method, seed) on a private local SuperLink.

See :mod:`umeda_flwr.experiment` for the folder layout and what is skipped or reused.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import pathspec
import tomli_w

from umeda_flwr.config import PREDATING_VALUES, ConfigError, UmedaConfig
from umeda_flwr.deploy.processes import free_port, stop_processes_mentioning
from umeda_flwr.experiment.analysis import (
    global_metrics,
    load_runs,
    summarize,
    write_analyses,
    write_summary,
)
from umeda_flwr.experiment.probes import analyze_runs
from umeda_flwr.experiment.spec import (
    LOCATION_KEYS,
    Experiment,
    ExperimentError,
    Method,
    app_defaults,
    resolve,
    run_id,
)


class FlowerRunner:
    """Runs ``flwr run`` on a private local SuperLink; :meth:`close` stops what it started."""

    def __init__(self, app: Path, *, timeout: float = 3600) -> None:
        self.app = app
        self.timeout = timeout
        self.home = Path(tempfile.mkdtemp(prefix="umeda-experiment-flwr-"))
        bin_dir = Path(sys.executable).parent
        self.flwr = shutil.which("flwr", path=str(bin_dir)) or shutil.which("flwr") or "flwr"
        self.env = {
            **os.environ,
            "FLWR_HOME": str(self.home),
            "FLWR_LOCAL_SUPERLINK_HTTP_API_PORT": str(free_port()),
            "FLWR_LOCAL_CONTROL_API_PORT": str(free_port()),
            "FLWR_DISABLE_RUNTIME_DEPENDENCY_INSTALLATION": "1",
            "PATH": os.pathsep.join([str(bin_dir), os.environ.get("PATH", "")]),
        }

    def command(self, config_file: Path, supernodes: int) -> list[str]:
        """The ``flwr run`` command line of one run."""
        return [
            str(self.flwr),
            "run",
            str(self.app),
            "--stream",
            "--run-config",
            str(config_file),
            "--federation-config",
            f"num-supernodes={supernodes} client-resources-num-cpus=1",
        ]

    def run(self, config_file: Path, supernodes: int, log_file: Path) -> int:
        """Run to the end, the log in ``log_file``; the exit status."""
        with log_file.open("w") as log:
            proc = subprocess.run(
                self.command(config_file, supernodes),
                env=self.env,
                stdout=log,
                stderr=subprocess.STDOUT,
                timeout=self.timeout,
                check=False,
            )
        return proc.returncode

    def close(self) -> None:
        """Stop the SuperLink (and everything it started) and remove the private home."""
        stop_processes_mentioning(str(self.home))
        shutil.rmtree(self.home, ignore_errors=True)


def find_reusable(out: Path, config: Mapping[str, Any], supernodes: int) -> Path | None:
    """A run JSON in a sibling experiment folder of ``out`` with exactly ``config``.

    A key that a stored run predates counts at its default (the behaviour of the code that
    made the run), or at its :data:`PREDATING_VALUES` entry where the new default changed
    that behaviour; a stored config that no longer parses (a key since removed) matches
    nothing.
    """
    parent = out.resolve().parent
    if not parent.is_dir():
        return None
    for path in sorted(parent.glob("*/runs/*.json")):
        if path.parent.parent == out.resolve():
            continue
        try:
            record = json.loads(path.read_text())
            stored, clients = record["config"], record["final"]["num_partitions"]
        except (OSError, ValueError, KeyError):
            continue
        try:
            full = UmedaConfig.from_run_config({**PREDATING_VALUES, **stored}).to_run_config()
        except ConfigError:
            continue
        same = {k: v for k, v in full.items() if k not in LOCATION_KEYS} == {
            k: v for k, v in config.items() if k not in LOCATION_KEYS
        }
        if same and clients == supernodes:
            return path
    return None


def packed_into_app(folder: Path, app: Path) -> str | None:
    """``folder`` relative to the Flower app if ``.gitignore`` leaves it packable, else None.

    ``flwr run`` bundles the app folder into a FAB (Flower refuses one over 10 MB), leaving
    out what the app's ``.gitignore`` ignores. Run folders hold weights and checkpoints, so
    a results folder inside the app that ``.gitignore`` does not cover could make every run
    pack the finished ones until the bundle is too big. This project's bundle is now its
    packages' ``.py`` files only (``fab-include`` in pyproject.toml), so the check is
    conservative there: it guards apps whose bundle rules are Flower's defaults.
    """
    try:
        relative = folder.resolve().relative_to(app.resolve())
    except ValueError:
        return None
    ignore = app / ".gitignore"
    lines = ignore.read_text(encoding="utf-8").splitlines() if ignore.is_file() else []
    spec = pathspec.GitIgnoreSpec.from_lines(lines)  # skips comments and blank lines
    ignored = spec.match_file((relative / "run" / "model.pt").as_posix())
    return None if ignored else relative.as_posix()


def run_experiment(
    experiment: Experiment,
    out: Path,
    *,
    app: Path,
    methods: Sequence[str] | None = None,
    seeds: int | None = None,
    force: bool = False,
    reuse: bool = True,
    run: bool = True,
    echo: Callable[[str], None] = print,
    runner_factory: Callable[[Path], FlowerRunner] = FlowerRunner,
) -> list[dict[str, Any]]:
    """Run every (method, seed) not yet done, then write the summary; the summary rows.

    With ``run=False`` no run is started: runs are only reused, the experiment's analyses
    (:mod:`~umeda_flwr.experiment.probes`) run on the run folders present, and the summary
    and plots are rewritten.
    """
    chosen = _choose(experiment, methods)
    n_seeds = experiment.seeds if seeds is None else seeds
    if n_seeds < 1:
        raise ExperimentError(f"--seeds must be >= 1, got {n_seeds}")
    defaults = app_defaults(app)
    # Seed-major: every method gets seed 0 before any gets seed 1, so a cut-short
    # experiment still covers every method.
    plan = [(m, s, resolve(experiment, m, s, defaults)) for s in range(n_seeds) for m in chosen]
    work = out / "flwr-outputs"
    packed = packed_into_app(work, app) if run else None
    if packed is not None:
        raise ExperimentError(
            f"the run folders would go to {packed}/ inside the Flower app {app}, which its "
            ".gitignore does not exclude: `flwr run` would pack every finished run into the "
            "app bundle (at most 10 MB) until the runs fail. Choose --out outside the app, "
            "or under results/ (whose flwr-outputs/ are ignored)."
        )
    (out / "runs").mkdir(parents=True, exist_ok=True)
    runner: FlowerRunner | None = None
    failed: list[str] = []
    try:
        for i, (method, seed, config) in enumerate(plan, 1):
            rid = run_id(method.name, seed)
            target = out / "runs" / f"{rid}.json"
            prefix = f"[{i}/{len(plan)}] {rid}"
            if target.is_file() and not force:
                echo(f"{prefix}: present, skipped (--force reruns it)")
                continue
            clients = experiment.supernodes_of(method)
            source = find_reusable(out, config, clients) if reuse and not force else None
            if source is not None:
                shutil.copyfile(source, target)
                echo(f"{prefix}: same config as {source}, reused")
                continue
            if not run:
                echo(f"{prefix}: missing, not run (--no-run)")
                continue
            if runner is None:
                runner = runner_factory(app)
            echo(f"{prefix}: running ({clients} clients; its log: {work / f'{rid}.log'}) ...")
            try:
                record = _run_one(runner, experiment, config, work, rid, clients)
            except ExperimentError as err:  # the other runs can still go on
                echo(f"{prefix}: FAILED: {err}")
                failed.append(f"run {rid}")
                continue
            target.write_text(json.dumps(record, indent=1))
            echo(f"{prefix}: done in {record['experiment']['wall_s']:.0f} s: {_brief(record)}")
    finally:
        if runner is not None:
            runner.close()
    if experiment.analyses:
        failed += analyze_runs(experiment, out, methods=[m.name for m in chosen], echo=echo)
    runs = load_runs(out, [m.name for m in experiment.methods])
    rows = summarize(experiment, runs)
    write_summary(out / "summary.csv", rows)
    echo(f"summary: {out / 'summary.csv'}")
    for path in write_analyses(experiment, out, runs, rows, echo=echo):
        echo(f"wrote {path}")
    if failed:
        raise ExperimentError(f"{len(failed)} failed: {', '.join(failed)}")
    return rows


def _choose(experiment: Experiment, methods: Sequence[str] | None) -> list[Method]:
    if not methods:
        return list(experiment.methods)
    by_name = {m.name: m for m in experiment.methods}
    unknown = [m for m in methods if m not in by_name]
    if unknown:
        raise ExperimentError(
            f"experiment {experiment.name!r} has no method {unknown}; it has {sorted(by_name)}"
        )
    return [by_name[m] for m in methods]


def _run_one(
    runner: FlowerRunner,
    experiment: Experiment,
    config: dict[str, Any],
    work: Path,
    rid: str,
    clients: int,
) -> dict[str, Any]:
    run_dir = work / rid
    if run_dir.exists():  # left by an interrupted run
        shutil.rmtree(run_dir)
    work.mkdir(parents=True, exist_ok=True)
    config_file = work / f"{rid}.toml"
    full = {**config, "output-dir": str(work.resolve()), "run-name": rid}
    if str(config.get("init-from", "")).strip():
        # Relative to where `umeda experiment` runs; the ServerApp runs elsewhere.
        full["init-from"] = str(Path(config["init-from"]).expanduser().resolve())
    config_file.write_text(tomli_w.dumps(full))
    log_file = work / f"{rid}.log"
    start = time.monotonic()
    rc = runner.run(config_file, clients, log_file)
    wall = time.monotonic() - start
    results = run_dir / "results.json"
    if rc != 0 or not results.is_file():
        tail = "".join(log_file.read_text(errors="replace").splitlines(True)[-20:])
        raise ExperimentError(f"run {rid} failed (exit {rc}); log {log_file}:\n{tail}")
    record = json.loads(results.read_text())
    if "final" not in record:
        raise ExperimentError(f"run {rid}: {results} has no 'final' metrics")
    record["experiment"] = {
        "name": experiment.name,
        "run": rid,
        "command": " ".join(runner.command(config_file, clients)),
        "wall_s": wall,
        "run_dir": str(run_dir.resolve()),
    }
    return record


def _brief(record: Mapping[str, Any]) -> str:
    g = global_metrics(record)
    return (
        f"MPJPE {g['mpjpe_mm']:.1f} mm, top-1 {g['top1']:.1f} %, loc RMSE {g['loc_rmse_cm']:.1f} cm"
    )


__all__ = ["FlowerRunner", "find_reusable", "packed_into_app", "run_experiment"]
