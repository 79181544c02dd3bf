"""Paper-style experiments: one ``flwr run`` per method (or sweep point) and seed.

An experiment ``NAME`` is the folder ``conf/NAME/``. Every ``*.toml`` in it whose name
does not start with ``_`` is one *method*: a flat run-config override file (keys as in
``[tool.flwr.app.config]``, Flower-baselines style). ``conf/NAME/_experiment.toml`` holds
the experiment's own settings (all optional)::

    base = ["../bench.toml"]   # override files applied before each method's, in order
    supernodes = 12            # simulated clients (--federation-config num-supernodes)
    seeds = 3                  # default --seeds
    x-label = "epsilon"        # sweep axis label; methods named "<series>@<x>.toml"
    target-loc-rmse-cm = 110   # comm: rounds and bytes until the global RMSE reaches it
    test-missing = [0.0, 0.5]  # missing: re-evaluate the final models with streams dropped

Seed ``k`` sets ``seed = k`` and ``privacy.test-seed = k`` (reproducible DP noise), so
the same seed gives the same numbers on the same machine. Each run goes through
``flwr run <app> --run-config <resolved.toml>`` on a local simulation SuperLink with its
own ``FLWR_HOME`` and free ports (stopped when the experiment ends), writes its run folder
under ``DIR/flwr-outputs/`` and its ``results.json`` to ``DIR/runs/<method>-seed<k>.json``.
A run whose JSON is present is skipped (so an interrupted experiment resumes), and a run
with the very same resolved config found in a sibling experiment folder is reused.
``DIR/summary.csv`` has one row per method; sweeps also get plots.
"""

from __future__ import annotations

import csv
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pathspec
import tomli_w

from umeda_flwr.config import UmedaConfig

try:  # Python 3.11+
    import tomllib
except ModuleNotFoundError:  # pragma: no cover - Python 3.10
    import tomli as tomllib  # type: ignore[no-redef]

SETTINGS_FILE = "_experiment.toml"
SETTINGS_KEYS = {"base", "supernodes", "seeds", "x-label", "target-loc-rmse-cm", "test-missing"}
# Keys that name where a run writes, not what it computes (ignored when reusing a run).
LOCATION_KEYS = ("output-dir", "run-name")
METRICS = ("mpjpe_mm", "top1", "loc_rmse_cm")
SUMMARY_COLUMNS = [
    "method",
    "strategy",
    "seeds",
    *[f"{m}_{s}" for m in METRICS for s in ("mean", "std")],
    "pa_mpjpe_mm_mean",
    "fed_mpjpe_mm_mean",
    "fed_loc_rmse_cm_mean",
    "mean_predictor_mpjpe_mm",
    "mean_predictor_loc_rmse_cm",
    "privacy",
    "epsilon_spent",
    "bytes_total_mb_mean",
    "wall_s_mean",
    "evaluated_on",
]


class ExperimentError(ValueError):
    """An experiment folder, method or run that cannot be used; the message says why."""


@dataclass(frozen=True)
class Method:
    """One method (or sweep point) of an experiment: its name and run-config overrides."""

    name: str
    overrides: dict[str, Any]

    @property
    def series(self) -> str:
        """The curve a sweep point belongs to (the name before ``@``)."""
        return self.name.split("@", 1)[0]

    @property
    def x(self) -> float | None:
        """The sweep value (the name after ``@``), or None for a plain method."""
        if "@" not in self.name:
            return None
        try:
            return float(self.name.split("@", 1)[1])
        except ValueError:
            raise ExperimentError(
                f"method {self.name!r}: the part after '@' is not a number"
            ) from None


@dataclass(frozen=True)
class Experiment:
    """An experiment folder ``conf/NAME`` parsed: its settings and methods."""

    name: str
    folder: Path
    methods: list[Method]
    supernodes: int = 12
    seeds: int = 1
    x_label: str = ""
    target_loc_rmse_cm: float | None = None
    test_missing: tuple[float, ...] = ()
    base: dict[str, Any] = field(default_factory=dict)


def read_overrides(path: Path) -> dict[str, Any]:
    """A run-config override file as a flat dict (``a.b = 1`` and ``[a] b = 1`` alike)."""
    try:
        with path.open("rb") as f:
            return _flatten(tomllib.load(f))
    except tomllib.TOMLDecodeError as err:
        raise ExperimentError(f"{path}: not valid TOML: {err}") from err
    except OSError as err:
        raise ExperimentError(f"cannot read {path}: {err.strerror}") from err


def _flatten(table: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for key, value in table.items():
        if isinstance(value, Mapping):
            out.update(_flatten(value, f"{prefix}{key}."))
        else:
            out[f"{prefix}{key}"] = value
    return out


def load_experiment(folder: Path) -> Experiment:
    """Parse ``folder`` (``conf/NAME``): settings, base files and one method per TOML file."""
    if not folder.is_dir():
        raise ExperimentError(f"no experiment folder {folder}")
    settings: dict[str, Any] = {}
    if (folder / SETTINGS_FILE).is_file():
        with (folder / SETTINGS_FILE).open("rb") as f:
            settings = tomllib.load(f)
    unknown = sorted(set(settings) - SETTINGS_KEYS)
    if unknown:
        raise ExperimentError(f"{folder / SETTINGS_FILE}: unknown keys {unknown}")
    bases = settings.get("base", [])
    base: dict[str, Any] = {}
    for rel in [bases] if isinstance(bases, str) else bases:
        base.update(read_overrides((folder / rel).resolve()))
    methods = [
        Method(path.stem, read_overrides(path))
        for path in sorted(folder.glob("*.toml"))
        if not path.name.startswith("_")
    ]
    if not methods:
        raise ExperimentError(f"{folder} has no method files (*.toml)")
    target = settings.get("target-loc-rmse-cm")
    return Experiment(
        name=folder.name,
        folder=folder,
        methods=methods,
        supernodes=int(settings.get("supernodes", 12)),
        seeds=int(settings.get("seeds", 1)),
        x_label=str(settings.get("x-label", "")),
        target_loc_rmse_cm=None if target is None else float(target),
        test_missing=tuple(float(r) for r in settings.get("test-missing", ())),
        base=base,
    )


def app_defaults(app: Path) -> dict[str, Any]:
    """The app's default run config (``[tool.flwr.app.config]`` of its pyproject.toml)."""
    with (app / "pyproject.toml").open("rb") as f:
        project = tomllib.load(f)
    return _flatten(project["tool"]["flwr"]["app"]["config"])


def resolve(
    experiment: Experiment, method: Method, seed: int, defaults: Mapping[str, Any]
) -> dict[str, Any]:
    """The full, validated run config of ``method`` with seed ``seed`` (no output keys)."""
    overrides = {**experiment.base, **method.overrides, "seed": seed, "privacy.test-seed": seed}
    for key in LOCATION_KEYS:
        overrides.pop(key, None)
    try:
        cfg = UmedaConfig.from_run_config({**defaults, **overrides})
    except ValueError as err:
        raise ExperimentError(f"{experiment.folder / method.name}.toml: {err}") from err
    return {k: v for k, v in cfg.to_run_config().items() if k not in LOCATION_KEYS}


def run_id(method: str, seed: int) -> str:
    """File stem of a run: ``<method>-seed<k>``."""
    return f"{method}-seed{seed}"


# ---------------------------------------------------------------------------------------
# Running `flwr run`
# ---------------------------------------------------------------------------------------


def free_port() -> int:
    """A TCP port on 127.0.0.1 that is free right now."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def pids_mentioning(needle: str) -> list[int]:
    """Pids of this user's processes whose command line or environment contains ``needle``."""
    pids = []
    for proc in Path("/proc").iterdir():
        if not proc.name.isdigit() or int(proc.name) == os.getpid():
            continue
        try:
            cmdline = (proc / "cmdline").read_bytes().replace(b"\0", b" ").decode()
            environ = (proc / "environ").read_bytes().decode(errors="replace")
        except OSError:
            continue
        if needle in cmdline or needle in environ:
            pids.append(int(proc.name))
    return pids


def stop_processes_mentioning(needle: str, timeout: float = 10.0) -> None:
    """SIGTERM, then SIGKILL, every process that mentions ``needle``; wait until gone."""
    if len(needle.strip()) < 8:  # an empty needle would match every process
        raise ValueError(f"refusing to stop processes by the short needle {needle!r}")
    for sig in (signal.SIGTERM, signal.SIGKILL):
        pids = pids_mentioning(needle)
        for pid in pids:
            try:
                os.kill(pid, sig)
            except ProcessLookupError:
                pass
        deadline = time.monotonic() + timeout
        while pids and time.monotonic() < deadline and pids_mentioning(needle):
            time.sleep(0.2)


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


# ---------------------------------------------------------------------------------------
# The experiment loop
# ---------------------------------------------------------------------------------------


def find_reusable(out: Path, config: Mapping[str, Any], supernodes: int) -> Path | None:
    """A run JSON in a sibling experiment folder of ``out`` with exactly ``config``."""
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
        same = {k: v for k, v in stored.items() if k not in LOCATION_KEYS} == dict(config)
        if same and clients == supernodes:
            return path
    return None


def packed_into_app(folder: Path, app: Path) -> str | None:
    """``folder`` relative to the Flower app if ``flwr run`` would pack files in it, else None.

    ``flwr run`` bundles the app folder into a FAB (Flower refuses one over 10 MB), leaving
    out what the app's ``.gitignore`` ignores. Run folders hold weights and checkpoints,
    so a results folder inside the app that ``.gitignore`` does not cover makes every run
    pack the finished ones until the bundle is too big and the runs fail.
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

    With ``run=False`` nothing is run: runs are only reused, and the summary and plots
    are rewritten from the runs present.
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
            source = (
                find_reusable(out, config, experiment.supernodes) if reuse and not force else None
            )
            if source is not None:
                shutil.copyfile(source, target)
                echo(f"{prefix}: same config as {source}, reused")
                continue
            if not run:
                echo(f"{prefix}: missing, not run (--no-run)")
                continue
            if runner is None:
                runner = runner_factory(app)
            echo(f"{prefix}: running ({experiment.supernodes} clients) ...")
            try:
                record = _run_one(runner, experiment, config, work, rid)
            except ExperimentError as err:  # the other runs can still go on
                echo(f"{prefix}: FAILED: {err}")
                failed.append(rid)
                continue
            target.write_text(json.dumps(record, indent=1))
            echo(f"{prefix}: done in {record['experiment']['wall_s']:.0f} s: {_brief(record)}")
    finally:
        if runner is not None:
            runner.close()
    runs = load_runs(out, [m.name for m in experiment.methods])
    rows = summarize(experiment, runs)
    write_summary(out / "summary.csv", rows)
    echo(f"summary: {out / 'summary.csv'}")
    for path in write_analyses(experiment, out, runs, rows, echo=echo):
        echo(f"wrote {path}")
    if failed:
        raise ExperimentError(f"{len(failed)} run(s) failed: {', '.join(failed)}")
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
    runner: FlowerRunner, experiment: Experiment, config: dict[str, Any], work: Path, rid: str
) -> dict[str, Any]:
    run_dir = work / rid
    if run_dir.exists():  # left by an interrupted run
        shutil.rmtree(run_dir)
    work.mkdir(parents=True, exist_ok=True)
    config_file = work / f"{rid}.toml"
    full = {**config, "output-dir": str(work.resolve()), "run-name": rid}
    config_file.write_text(tomli_w.dumps(full))
    log_file = work / f"{rid}.log"
    start = time.monotonic()
    rc = runner.run(config_file, experiment.supernodes, log_file)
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
        "command": " ".join(runner.command(config_file, experiment.supernodes)),
        "wall_s": wall,
        "run_dir": str(run_dir.resolve()),
    }
    return record


def _brief(record: Mapping[str, Any]) -> str:
    g = global_metrics(record)
    return (
        f"MPJPE {g['mpjpe_mm']:.1f} mm, top-1 {g['top1']:.1f} %, loc RMSE {g['loc_rmse_cm']:.1f} cm"
    )


def load_runs(out: Path, order: Iterable[str]) -> dict[str, list[dict[str, Any]]]:
    """Every stored run of ``out/runs``, by method (in ``order``), sorted by seed."""
    runs: dict[str, list[dict[str, Any]]] = {}
    for name in order:
        found = []
        for path in (out / "runs").glob(f"{name}-seed*.json"):
            tail = path.stem[len(name) + len("-seed") :]
            if tail.isdigit():
                found.append((int(tail), json.loads(path.read_text())))
        if found:
            runs[name] = [r for _, r in sorted(found, key=lambda x: x[0])]
    return runs


# ---------------------------------------------------------------------------------------
# Summaries
# ---------------------------------------------------------------------------------------


def is_local(record: Mapping[str, Any]) -> bool:
    """True for the ``local`` baseline, whose global-set numbers are its clients' mean."""
    return "fed_global-mpjpe_mm" in record["final"]


def global_metrics(record: Mapping[str, Any]) -> dict[str, float]:
    """MPJPE, top-1, RMSE and PA-MPJPE of a run on the global held-out set.

    For ``local`` (no global model) the plain mean over clients of each client's own model
    on the global set; for every other method the final global model.
    """
    final = record["final"]
    prefix = "fed_global-" if is_local(record) else ""
    return {k: float(final[prefix + k]) for k in (*METRICS, "pa_mpjpe_mm")}


def privacy_label(config: Mapping[str, Any]) -> str:
    """One phrase saying what a run's privacy is, e.g. ``spdp eps=2 per-round scope=all``."""
    mechanism = config.get("privacy.mechanism", "none")
    if mechanism == "none":
        return "none"
    return (
        f"{mechanism} eps={config['privacy.epsilon']:g} delta={config['privacy.delta']:g} "
        f"{config['privacy.calibration']} scope={config['privacy.scope']} "
        f"clip={config['privacy.clip']:g}"
        + (f" kappa={config['privacy.kappa']:g}" if mechanism == "spdp" else "")
    )


def _mean_std(values: Sequence[float]) -> tuple[float, float]:
    """Mean and sample standard deviation (0 for a single value)."""
    arr = np.asarray(values, dtype=float)
    return float(arr.mean()), float(arr.std(ddof=1)) if len(arr) > 1 else 0.0


def summarize(
    experiment: Experiment, runs: Mapping[str, list[dict[str, Any]]]
) -> list[dict[str, Any]]:
    """One summary row per method that has runs (mean and std over its seeds)."""
    rows = []
    for name, records in runs.items():
        config = records[0]["config"]
        scores = [global_metrics(r) for r in records]
        row: dict[str, Any] = {
            "method": name,
            "strategy": config.get("strategy", ""),
            "seeds": len(records),
        }
        for metric in METRICS:
            row[f"{metric}_mean"], row[f"{metric}_std"] = _mean_std([s[metric] for s in scores])
        row["pa_mpjpe_mm_mean"] = _mean_std([s["pa_mpjpe_mm"] for s in scores])[0]
        for key in ("fed_mpjpe_mm", "fed_loc_rmse_cm"):
            row[f"{key}_mean"] = _mean_std([float(r["final"][key]) for r in records])[0]
        for key in ("mean_predictor_mpjpe_mm", "mean_predictor_loc_rmse_cm"):
            row[key] = _mean_std([float(r["final"][key]) for r in records])[0]
        row["privacy"] = privacy_label(config)
        spent = [r["rounds"][-1].get("epsilon") for r in records]
        row["epsilon_spent"] = "" if any(e is None for e in spent) else max(spent)
        row["bytes_total_mb_mean"] = _mean_std([total_bytes(r) / 1e6 for r in records])[0]
        row["wall_s_mean"] = _mean_std([float(r["final"]["wall_s"]) for r in records])[0]
        row["evaluated_on"] = (
            "mean over clients of own model on global set"
            if is_local(records[0])
            else "global model on global set"
        )
        rows.append(row)
    return rows


def total_bytes(record: Mapping[str, Any], upto_round: int | None = None) -> int:
    """Bytes up + down of a run over its rounds (up to and including ``upto_round``)."""
    return int(
        sum(
            (r.get("bytes_up") or 0) + (r.get("bytes_down") or 0)
            for r in record["rounds"]
            if upto_round is None or r["round"] <= upto_round
        )
    )


def write_summary(path: Path, rows: Sequence[Mapping[str, Any]]) -> None:
    """``summary.csv``: :data:`SUMMARY_COLUMNS`, one row per method, floats to 4 digits."""
    with path.open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=SUMMARY_COLUMNS)
        writer.writeheader()
        for row in rows:
            writer.writerow({k: _fmt(row.get(k, "")) for k in SUMMARY_COLUMNS})


def _fmt(value: Any) -> Any:
    if isinstance(value, float):
        return f"{value:.6g}"
    return value


# ---------------------------------------------------------------------------------------
# Sweeps, communication, missing modalities
# ---------------------------------------------------------------------------------------


def write_analyses(
    experiment: Experiment,
    out: Path,
    runs: Mapping[str, list[dict[str, Any]]],
    rows: Sequence[Mapping[str, Any]],
    *,
    echo: Callable[[str], None] = print,
) -> list[Path]:
    """Plots and tables beyond the summary; the files written."""
    written = []
    methods = {m.name: m for m in experiment.methods}
    if any(methods[r["method"]].x is not None for r in rows):
        written.append(plot_sweep(experiment, rows, out / f"{experiment.name}.png"))
    if experiment.target_loc_rmse_cm is not None:
        written += write_comm(experiment, runs, out)
    if experiment.test_missing:
        written += write_missing(experiment, runs, out, echo=echo)
    return written


def plot_sweep(experiment: Experiment, rows: Sequence[Mapping[str, Any]], path: Path) -> Path:
    """MPJPE and localization RMSE against the sweep value, one line per series."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    methods = {m.name: m for m in experiment.methods}
    series: dict[str, list[tuple[float, Mapping[str, Any]]]] = {}
    for row in rows:
        m = methods[row["method"]]
        if m.x is not None:
            series.setdefault(m.series, []).append((m.x, row))
    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    for ax, metric, label in zip(
        axes, ("mpjpe_mm", "loc_rmse_cm"), ("MPJPE (mm)", "loc RMSE (cm)"), strict=True
    ):
        for name, points in sorted(series.items()):
            points.sort(key=lambda p: p[0])
            xs = [p[0] for p in points]
            ys = [p[1][f"{metric}_mean"] for p in points]
            es = [p[1][f"{metric}_std"] for p in points]
            ax.errorbar(xs, ys, yerr=es, marker="o", capsize=3, label=name)
        if any(p[1][f"{metric}_mean"] > 1e4 for pts in series.values() for p in pts):
            ax.set_yscale("log")
        ax.set_xlabel(experiment.x_label or "sweep value")
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
        ax.legend()
    fig.suptitle(f"experiment {experiment.name} (global held-out set)")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def rounds_to_target(record: Mapping[str, Any], target_cm: float) -> int | None:
    """First round whose global localization RMSE is at most ``target_cm`` (None: never)."""
    key = "fed_global-loc_rmse_cm" if is_local(record) else "loc_rmse_cm"
    for entry in record["rounds"]:
        value = entry.get(key)
        if entry["round"] >= 1 and value is not None and value <= target_cm:
            return int(entry["round"])
    return None


def write_comm(
    experiment: Experiment, runs: Mapping[str, list[dict[str, Any]]], out: Path
) -> list[Path]:
    """``comm.csv`` (rounds and MB to the RMSE target, per seed) and ``comm.png`` (curves)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    target = float(experiment.target_loc_rmse_cm or 0)
    rows = []
    fig, ax = plt.subplots(figsize=(6, 4))
    for name, records in runs.items():
        for seed, record in enumerate(records):
            reached = rounds_to_target(record, target)
            rows.append(
                {
                    "method": name,
                    "seed": seed,
                    "target_loc_rmse_cm": target,
                    "rounds_to_target": "" if reached is None else reached,
                    "mb_to_target": "" if reached is None else total_bytes(record, reached) / 1e6,
                    "rounds_run": len(record["rounds"]) - 1,
                    "mb_per_round": total_bytes(record) / 1e6 / max(len(record["rounds"]) - 1, 1),
                    "final_loc_rmse_cm": global_metrics(record)["loc_rmse_cm"],
                }
            )
        first = records[0]
        rounds = [r for r in first["rounds"] if r["round"] >= 1]
        ax.plot(
            [total_bytes(first, r["round"]) / 1e6 for r in rounds],
            [r["loc_rmse_cm"] for r in rounds],
            marker=".",
            label=name,
        )
    ax.axhline(target, color="k", ls="--", lw=1, label=f"target {target:g} cm")
    ax.set_xlabel("cumulative traffic up + down (MB)")
    ax.set_ylabel("global loc RMSE (cm)")
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    png = out / "comm.png"
    fig.savefig(png, dpi=100)
    plt.close(fig)
    csv_path = out / "comm.csv"
    with csv_path.open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]) if rows else ["method"])
        writer.writeheader()
        for row in rows:
            writer.writerow({k: _fmt(v) for k, v in row.items()})
    return [csv_path, png]


def missing_modality_scores(
    record: Mapping[str, Any], rates: Sequence[float], *, seed: int
) -> list[dict[str, float]]:
    """The run's final model on the global set with each stream dropped at each rate.

    Needs the run folder's ``model.pt`` (``experiment.run_dir`` of the record). Drops are
    drawn from a generator seeded with ``seed``, the same for every method.
    """
    import torch

    from umeda_flwr.data.federation import load_global, num_actions
    from umeda_flwr.nn.model import build_model, feature_seed
    from umeda_flwr.training import drop_modalities, evaluate_groups, to_tensors

    if is_local(record):
        raise ExperimentError("the local baseline has no single model to re-evaluate")
    run_dir = Path(record.get("experiment", {}).get("run_dir", ""))
    weights = run_dir / "model.pt"
    if not weights.is_file():
        raise ExperimentError(f"no {weights}: rerun the method with --force to re-create it")
    cfg = UmedaConfig.from_run_config(record["config"])
    model = build_model(cfg.model, num_actions=num_actions(cfg), seed=cfg.seed)
    model.load_state_dict(torch.load(weights, map_location="cpu", weights_only=True))
    model.redraw_features(feature_seed(cfg.seed, cfg.model.feature_redraw, cfg.num_server_rounds))
    groups = [to_tensors(data) for _, data in load_global(cfg)]
    out = []
    for rate in rates:
        gen = torch.Generator().manual_seed(seed)
        dropped = [drop_modalities(g, rate, generator=gen) for g in groups]
        out.append({"rate": rate, **evaluate_groups(model, dropped)})
    return out


def write_missing(
    experiment: Experiment,
    runs: Mapping[str, list[dict[str, Any]]],
    out: Path,
    *,
    echo: Callable[[str], None] = print,
) -> list[Path]:
    """``missing.csv`` and ``missing.png``: metrics against the test-time drop rate."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = []
    for name, records in runs.items():
        for seed, record in enumerate(records):
            try:
                scores = missing_modality_scores(record, experiment.test_missing, seed=seed)
            except ExperimentError as err:
                echo(f"missing: {name} seed {seed} skipped: {err}")
                continue
            rows += [{"method": name, "seed": seed, **s} for s in scores]
    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    for ax, metric, label in zip(
        axes, ("mpjpe_mm", "loc_rmse_cm"), ("MPJPE (mm)", "loc RMSE (cm)"), strict=True
    ):
        for name in runs:
            pts = [r for r in rows if r["method"] == name]
            rates = sorted({r["rate"] for r in pts})
            ax.plot(
                rates,
                [np.mean([r[metric] for r in pts if r["rate"] == q]) for q in rates],
                marker="o",
                label=name,
            )
        ax.set_xlabel("share of each sample's streams dropped at test time")
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
        ax.legend()
    fig.tight_layout()
    png = out / "missing.png"
    fig.savefig(png, dpi=100)
    plt.close(fig)
    csv_path = out / "missing.csv"
    with csv_path.open("w", newline="") as f:
        fields = ["method", "seed", "rate", "mpjpe_mm", "pa_mpjpe_mm", "top1", "loc_rmse_cm"]
        writer = csv.DictWriter(f, fieldnames=fields)
        writer.writeheader()
        for row in rows:
            writer.writerow({k: _fmt(row[k]) for k in fields})
    return [csv_path, png]


__all__ = [
    "Experiment",
    "ExperimentError",
    "FlowerRunner",
    "Method",
    "app_defaults",
    "global_metrics",
    "load_experiment",
    "privacy_label",
    "read_overrides",
    "resolve",
    "rounds_to_target",
    "run_experiment",
    "summarize",
    "write_summary",
]
