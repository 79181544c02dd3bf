"""A run's folder: resolved config, per-round results, curves and final weights.

``<output-dir>/<run-name>/`` holds ``config.toml``, ``results.json`` (rewritten after
every round, so a crash loses at most the round in flight), ``metrics.csv``,
``curves.png`` and ``model.pt``. A run never reuses an existing folder.
"""

from __future__ import annotations

import csv
import json
import math
import os
import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import tomli_w
import torch
from flwr.common.config import unflatten_dict

from umeda_flwr.config import MODEL_FILE
from umeda_flwr.evaluation import SCORES

# Columns of metrics.csv, in order; results.json holds everything.
CSV_COLUMNS = (
    "round",
    "mpjpe_mm",
    "rr_mpjpe_mm",
    "pa_mpjpe_mm",
    "top1",
    "loc_rmse_cm",
    "train_loss",
    "fed_mpjpe_mm",
    "fed_top1",
    "fed_loc_rmse_cm",
    "bytes_up",
    "bytes_down",
    "aggregate_s",
    "epsilon",
    "elapsed_s",
)


def create_run_dir(output_dir: str | os.PathLike[str], run_name: str, default_stem: str) -> Path:
    """Make a new, empty run folder; an existing name gets a ``-2``, ``-3`` ... suffix."""
    root = Path(output_dir).expanduser()
    root.mkdir(parents=True, exist_ok=True)
    stem = run_name or default_stem
    for i in range(1, 10_000):
        path = root / (stem if i == 1 else f"{stem}-{i}")
        try:
            path.mkdir()
        except FileExistsError:
            continue
        return path.resolve()
    raise RuntimeError(f"no free run folder for {stem!r} under {root}")


class RunRecorder:
    """Collects what a run produces and writes it to its folder as it goes."""

    def __init__(self, run_dir: Path, config: Mapping[str, Any]) -> None:
        self.run_dir = run_dir
        self.config = dict(config)
        self.rounds: list[dict[str, Any]] = []
        self.final: dict[str, Any] = {}
        self.started = time.perf_counter()
        with open(run_dir / "config.toml", "wb") as f:
            tomli_w.dump(unflatten_dict(self.config), f)

    def elapsed(self) -> float:
        """Seconds since the run started."""
        return time.perf_counter() - self.started

    def add_round(self, entry: Mapping[str, Any]) -> None:
        """Append one round's entry and rewrite results.json and metrics.csv."""
        self.rounds.append(dict(entry))
        self._write()

    def finish(self, final: Mapping[str, Any], state_dict: Mapping[str, torch.Tensor]) -> None:
        """Store the final metrics and weights and draw the curves."""
        self.final = dict(final)
        torch.save(dict(state_dict), self.run_dir / MODEL_FILE)
        self._write()
        plot_curves(self.rounds, self.run_dir / "curves.png", final=self.final)

    def _write(self) -> None:
        results = {"config": self.config, "final": self.final, "rounds": self.rounds}
        _atomic_write(self.run_dir / "results.json", json.dumps(jsonable(results), indent=2))
        tmp = self.run_dir / "metrics.csv.tmp"
        columns = csv_columns(self.rounds)
        with open(tmp, "w", newline="") as f:
            writer = csv.DictWriter(f, fieldnames=columns)
            writer.writeheader()
            for entry in self.rounds:
                writer.writerow(csv_row(entry, columns))
        tmp.replace(self.run_dir / "metrics.csv")


def profile_names(rounds: list[dict[str, Any]]) -> list[str]:
    """The sensor profiles scored in any of ``rounds``, in the order they first appear."""
    names: dict[str, None] = {}
    for entry in rounds:
        names.update(dict.fromkeys(entry.get("profiles") or {}))
    return list(names)


def csv_columns(rounds: list[dict[str, Any]]) -> list[str]:
    """:data:`CSV_COLUMNS`, then ``<profile>.<score>`` for every profile in ``rounds``."""
    return [
        *CSV_COLUMNS,
        *(f"{p}.{m}" for p in profile_names(rounds) for m in SCORES),
    ]


def csv_row(entry: Mapping[str, Any], columns: list[str]) -> dict[str, Any]:
    """One round's values of ``columns`` ("" where the round has none)."""
    profiles = entry.get("profiles") or {}
    row = {}
    for column in columns:
        if column in CSV_COLUMNS:
            value = entry.get(column)
        else:
            profile, score = column.rsplit(".", 1)
            value = profiles.get(profile, {}).get(score)
        row[column] = "" if value is None else value
    return row


def plot_curves(
    rounds: list[dict[str, Any]], path: Path, final: Mapping[str, Any] | None = None
) -> None:
    """Global MPJPE (absolute, root-relative, PA), top-1, loc RMSE and train loss over rounds.

    The score panels also draw each sensor profile's curve (thin lines) and, with ``final``,
    the references as horizontal lines: the mean and per-scene mean predictors for absolute
    MPJPE and RMSE, the mean pose for root-relative and PA-MPJPE, the majority class for
    top-1.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels = [
        ("mpjpe_mm", "MPJPE (mm)"),
        ("rr_mpjpe_mm", "root-relative MPJPE (mm)"),
        ("pa_mpjpe_mm", "PA-MPJPE (mm)"),
        ("top1", "action top-1 (%)"),
        ("loc_rmse_cm", "localization RMSE (cm)"),
        ("train_loss", "train loss"),
    ]
    fed_key = {"mpjpe_mm": "fed_mpjpe_mm", "top1": "fed_top1", "loc_rmse_cm": "fed_loc_rmse_cm"}
    location = [
        ("mean_predictor", "mean predictor", ":"),
        ("scene_mean_predictor", "per-scene mean", "-."),
    ]
    references = {
        "mpjpe_mm": [(f"{p}_mpjpe_mm", name, style) for p, name, style in location],
        "loc_rmse_cm": [(f"{p}_loc_rmse_cm", name, style) for p, name, style in location],
        "rr_mpjpe_mm": [("mean_pose_rr_mpjpe_mm", "mean pose", ":")],
        "pa_mpjpe_mm": [("mean_pose_pa_mpjpe_mm", "mean pose", ":")],
        "top1": [("majority_top1", "majority class", ":")],
    }
    profiles = profile_names(rounds)
    fig, grid = plt.subplots(2, 3, figsize=(12, 7.2))
    for ax, (key, label) in zip(grid.ravel(), panels, strict=True):
        points = [(r["round"], r[key]) for r in rounds if _finite(r.get(key))]
        if points:
            xs, ys = zip(*points, strict=True)
            ax.plot(xs, ys, marker="o", label="global held-out" if key != "train_loss" else None)
        if key in fed_key:
            fed = [(r["round"], r[fed_key[key]]) for r in rounds if _finite(r.get(fed_key[key]))]
            if fed:
                xs, ys = zip(*fed, strict=True)
                ax.plot(xs, ys, marker="s", linestyle="--", label="clients' held-out")
        if key != "train_loss":
            for profile in profiles:
                curve = [
                    (r["round"], r["profiles"][profile][key])
                    for r in rounds
                    if _finite(((r.get("profiles") or {}).get(profile) or {}).get(key))
                ]
                if curve:
                    xs, ys = zip(*curve, strict=True)
                    ax.plot(xs, ys, linewidth=0.9, alpha=0.8, label=profile)
            for name_key, name, style in references.get(key, []):
                reference = (final or {}).get(name_key)
                if _finite(reference):
                    ax.axhline(reference, color="grey", linestyle=style, label=name)
            if ax.get_legend_handles_labels()[0]:
                ax.legend(fontsize=6)
        ax.set_xlabel("round")
        ax.set_title(label, fontsize=10)
        ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _finite(value: Any) -> bool:
    return isinstance(value, (int, float)) and math.isfinite(value)


def jsonable(obj: Any) -> Any:
    """``obj`` with numpy/torch scalars as Python numbers and nan/inf as None (JSON null)."""
    if isinstance(obj, Mapping):
        return {str(k): jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [jsonable(v) for v in obj]
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    if hasattr(obj, "item"):  # numpy / torch scalars (a float32 nan is None too)
        return jsonable(obj.item())
    return obj


def _atomic_write(path: Path, text: str) -> None:
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(text)
    tmp.replace(path)
