"""Attacks and analyses of an experiment's finished runs: membership, inversion, transfer.

An experiment whose ``_experiment.toml`` has a ``[membership]``, ``[invert]``,
``[alignment]`` or ``[transfer]`` table runs that command (``umeda attack membership``,
``umeda attack invert``, ``umeda analyze alignment``, ``umeda evaluate`` in the run's own
rooms and in ``scenes``) on the run folder of every run of the table's ``methods``, once
the runs are done. Each report is kept in the run's JSON
(``DIR/runs/<method>-seed<k>.json``, key ``analyses``) with the settings that made it, so
a rerun of the experiment only computes what is missing or was made with other settings,
and the tables can be rewritten (``--no-run``) on a machine that no longer has the run
folders. The tables themselves are written by :mod:`umeda_flwr.experiment.analysis`.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

from umeda_flwr.experiment.spec import Experiment, run_files

Echo = Callable[[str], None]
Analyzer = Callable[[Path, Mapping[str, Any], Echo], dict[str, Any]]


def _membership(folder: Path, settings: Mapping[str, Any], echo: Echo) -> dict[str, Any]:
    from umeda_flwr.commands.attack import membership_of_run

    report = membership_of_run(
        folder, samples=int(settings.get("samples", 256)), clients=settings.get("clients")
    )
    return {k: v for k, v in report.items() if k not in ("files", "run")}


def _invert(folder: Path, settings: Mapping[str, Any], echo: Echo) -> dict[str, Any]:
    from umeda_flwr.commands.invert import inversion_of_run, inversion_sweep

    def one(client: int, mechanism: str | None) -> dict[str, Any]:
        return inversion_of_run(
            folder,
            client=client,
            server_round=int(settings.get("round", 1)),
            mechanism=mechanism,
            epsilon=settings.get("epsilon"),
            batch_size=settings.get("batch-size"),
            local_steps=settings.get("local-steps"),
            iterations=int(settings.get("iterations", 200)),
            restarts=int(settings.get("restarts", 2)),
            surrogate=str(settings.get("surrogate", "sgd")),
        )

    mechanisms = settings.get("mechanisms") or [None]
    pairs = [(int(c), m) for m in mechanisms for c in settings["clients"]]
    result = inversion_sweep(folder, pairs, one, echo=lambda line: echo(f"    {line}"))
    kept = ("partition-id", "profile", "mechanism", "epsilon", "batch_size", "frames", "scores")
    return {
        "summary": result["summary"],
        "reports": [
            {**{k: r[k] for k in kept}, "cosine_distance": r["attack"]["cosine_distance"]}
            for r in result["reports"]
        ],
    }


def _alignment(folder: Path, settings: Mapping[str, Any], echo: Echo) -> dict[str, Any]:
    from umeda_flwr.commands.analyze import alignment_of_run

    report = alignment_of_run(folder, samples=int(settings.get("samples", 128)))
    return {k: v for k, v in report.items() if k not in ("files", "run")}


def _transfer(folder: Path, settings: Mapping[str, Any], echo: Echo) -> dict[str, Any]:
    """``umeda evaluate`` in the run's rooms (source) and in ``scenes`` (target), same seed."""
    from umeda_flwr.commands.evaluate import evaluate_run

    kwargs = {"seed": settings.get("seed"), "samples": settings.get("samples")}
    kept = ("overall", "profiles", "scenes", "seed", "samples")
    source = evaluate_run(folder, **kwargs)
    target = evaluate_run(folder, scenes=str(settings["scenes"]), **kwargs)
    return {
        "source": {k: source[k] for k in kept},
        "target": {k: target[k] for k in kept},
    }


ANALYZERS: dict[str, Analyzer] = {
    "membership": _membership,
    "invert": _invert,
    "alignment": _alignment,
    "transfer": _transfer,
}


def analyze_runs(
    experiment: Experiment,
    out: Path,
    *,
    methods: Sequence[str] | None = None,
    echo: Echo = print,
    analyzers: Mapping[str, Analyzer] = ANALYZERS,
) -> list[str]:
    """Run each of the experiment's analyses on its runs in ``out/runs``; those that failed.

    ``methods``: only these methods' runs (None: every method the analysis names). A run
    whose JSON already holds the analysis made with the same settings is left alone; one
    whose run folder (``model.pt``) is gone is reported and skipped. An analysis that fails
    on one run is reported (``"<analysis> of <run>"`` in the list returned) and the others
    go on.
    """
    failed = []
    for name, settings in experiment.analyses.items():
        for method in experiment.analyzed_methods(name):
            if methods and method not in methods:
                continue
            for _, path in run_files(out, method):
                record = json.loads(path.read_text())
                stored = record.get("analyses", {}).get(name)
                if stored is not None and stored.get("settings") == settings:
                    continue
                folder = Path(record.get("experiment", {}).get("run_dir", ""))
                if not (folder / "model.pt").is_file():
                    echo(f"{name}: {path.stem} skipped: its run folder {folder} has no model.pt")
                    continue
                echo(f"{name}: {path.stem} ({folder}) ...")
                start = time.monotonic()
                try:
                    report = analyzers[name](folder, settings, echo)
                except (OSError, ValueError, RuntimeError) as err:
                    echo(f"{name}: {path.stem} FAILED: {err}")
                    failed.append(f"{name} of {path.stem}")
                    continue
                record.setdefault("analyses", {})[name] = {"settings": settings, "report": report}
                path.write_text(json.dumps(record, indent=1))
                echo(f"{name}: {path.stem} done in {time.monotonic() - start:.0f} s")
    return failed


def analysis_of(record: Mapping[str, Any], name: str) -> dict[str, Any] | None:
    """The report of analysis ``name`` kept in a run record, or None."""
    stored = record.get("analyses", {}).get(name)
    return None if stored is None else stored["report"]


__all__ = ["ANALYZERS", "analysis_of", "analyze_runs"]
