"""What an experiment is: a folder of run-config override files, and how one resolves.

An experiment ``NAME`` is the folder ``conf/NAME/`` (see :mod:`umeda_flwr.experiment`).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from flwr.common.config import flatten_dict

from umeda_flwr.config import UmedaConfig

try:  # Python 3.11+
    import tomllib
except ModuleNotFoundError:  # pragma: no cover - Python 3.10
    import tomli as tomllib  # type: ignore[no-redef]

SETTINGS_FILE = "_experiment.toml"
SETTINGS_KEYS = {
    "base",
    "supernodes",
    "seeds",
    "x-label",
    "target-loc-rmse-cm",
    "test-missing",
    "reference",
}
# Tables of _experiment.toml that attack or analyze every finished run's model
# (umeda_flwr/experiment/probes.py), with the keys each accepts. Every one takes
# ``methods``: the methods whose runs it analyzes (default: all).
ANALYSIS_KEYS = {
    "membership": {"methods", "samples", "clients"},
    "invert": {
        "methods",
        "clients",
        "round",
        "mechanisms",
        "epsilon",
        "batch-size",
        "local-steps",
        "iterations",
        "restarts",
        "surrogate",
    },
    "alignment": {"methods", "samples"},
    "transfer": {"methods", "scenes", "seed", "samples"},
}
# Keys that name where a run writes, not what it computes (ignored when reusing a run).
LOCATION_KEYS = ("output-dir", "run-name")


class ExperimentError(ValueError):
    """An experiment folder, method or run that cannot be used; the message says why."""


@dataclass(frozen=True)
class Method:
    """One method (or sweep point) of an experiment: its name and run-config overrides."""

    name: str
    overrides: dict[str, Any]
    # Simulated clients of this method's runs; None: the experiment's ``supernodes``.
    supernodes: int | None = None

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
    # Analysis name (a key of ANALYSIS_KEYS) -> its settings table, in file order.
    analyses: dict[str, dict[str, Any]] = field(default_factory=dict)
    # The method (or sweep series) every other one is compared with, seed by seed.
    reference: str | None = None

    def reference_of(self, method: str) -> str | None:
        """The run ``method`` is paired with: the reference, or its point at the same x.

        In a sweep (``series@x`` methods) ``reference`` names a series and ``fedavg@0.5``
        pairs with ``<reference>@0.5``; None for the reference itself, without a
        reference, or where the reference has no such point.
        """
        if self.reference is None:
            return None
        names = {m.name for m in self.methods}
        if self.reference in names:
            partner = self.reference
        elif "@" in method:
            partner = f"{self.reference}@{method.split('@', 1)[1]}"
        else:
            return None
        return partner if partner in names and partner != method else None

    def supernodes_of(self, method: Method) -> int:
        """The number of simulated clients ``method`` runs with."""
        return self.supernodes if method.supernodes is None else method.supernodes

    def analyzed_methods(self, analysis: str) -> list[str]:
        """The methods whose runs ``analysis`` analyzes (its ``methods``, default all)."""
        chosen = self.analyses[analysis].get("methods")
        return list(chosen) if chosen else [m.name for m in self.methods]


def read_overrides(path: Path) -> dict[str, Any]:
    """A run-config override file as a flat dict (``a.b = 1`` and ``[a] b = 1`` alike)."""
    try:
        with path.open("rb") as f:
            return _flat(tomllib.load(f), str(path))
    except tomllib.TOMLDecodeError as err:
        raise ExperimentError(f"{path}: not valid TOML: {err}") from err
    except OSError as err:
        raise ExperimentError(f"cannot read {path}: {err.strerror}") from err


def read_method(path: Path) -> Method:
    """One method file: its run-config overrides and its own ``supernodes``, if set.

    ``supernodes`` is the one key of a method file that is not a run-config key: the
    method's number of simulated clients, overriding ``_experiment.toml``'s (a
    client-scalability sweep needs one per point).
    """
    overrides = read_overrides(path)
    supernodes = overrides.pop("supernodes", None)
    if supernodes is not None and (
        isinstance(supernodes, bool) or not isinstance(supernodes, int) or supernodes < 1
    ):
        raise ExperimentError(f"{path}: supernodes must be an integer >= 1, got {supernodes!r}")
    return Method(path.stem, overrides, supernodes)


def load_experiment(folder: Path) -> Experiment:
    """Parse ``folder`` (``conf/NAME``): settings, base files and one method per TOML file."""
    if not folder.is_dir():
        raise ExperimentError(f"no experiment folder {folder}")
    settings: dict[str, Any] = {}
    if (folder / SETTINGS_FILE).is_file():
        with (folder / SETTINGS_FILE).open("rb") as f:
            settings = tomllib.load(f)
    unknown = sorted(set(settings) - SETTINGS_KEYS - set(ANALYSIS_KEYS))
    if unknown:
        raise ExperimentError(f"{folder / SETTINGS_FILE}: unknown keys {unknown}")
    bases = settings.get("base", [])
    base: dict[str, Any] = {}
    for rel in [bases] if isinstance(bases, str) else bases:
        base.update(read_overrides((folder / rel).resolve()))
    methods = [
        read_method(path) for path in sorted(folder.glob("*.toml")) if not path.name.startswith("_")
    ]
    if not methods:
        raise ExperimentError(f"{folder} has no method files (*.toml)")
    analyses = _analyses(settings, folder / SETTINGS_FILE, {m.name for m in methods})
    reference = settings.get("reference")
    series = {m.name for m in methods} | {m.series for m in methods}
    if reference is not None and reference not in series:
        raise ExperimentError(
            f"{folder / SETTINGS_FILE}: reference {reference!r} is neither a method nor a "
            f"sweep series of {sorted(series)}"
        )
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
        analyses=analyses,
        reference=None if reference is None else str(reference),
    )


def _analyses(
    settings: Mapping[str, Any], where: Path, methods: set[str]
) -> dict[str, dict[str, Any]]:
    """The analysis tables of ``settings``, checked: known keys, methods that exist."""
    analyses = {}
    for name in (k for k in settings if k in ANALYSIS_KEYS):
        table = settings[name]
        if not isinstance(table, dict):
            raise ExperimentError(f"{where}: [{name}] must be a table, got {table!r}")
        unknown = sorted(set(table) - ANALYSIS_KEYS[name])
        if unknown:
            raise ExperimentError(
                f"{where}: [{name}] has unknown keys {unknown}; it takes "
                f"{sorted(ANALYSIS_KEYS[name])}"
            )
        missing = sorted(set(table.get("methods", ())) - methods)
        if missing:
            raise ExperimentError(
                f"{where}: [{name}] methods {missing} have no method file; there are "
                f"{sorted(methods)}"
            )
        if name == "invert" and not table.get("clients"):
            raise ExperimentError(f"{where}: [invert] needs clients = [partition IDs]")
        if name == "transfer" and not table.get("scenes"):
            raise ExperimentError(
                f'{where}: [transfer] needs scenes = "E04" (the rooms to score the runs in)'
            )
        analyses[name] = dict(table)
    return analyses


def app_defaults(app: Path) -> dict[str, Any]:
    """The app's default run config (``[tool.flwr.app.config]`` of its pyproject.toml)."""
    with (app / "pyproject.toml").open("rb") as f:
        project = tomllib.load(f)
    return _flat(project["tool"]["flwr"]["app"]["config"], str(app / "pyproject.toml"))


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


def run_files(out: Path, method: str) -> list[tuple[int, Path]]:
    """``(seed, out/runs/<method>-seed<k>.json)`` of every stored run of ``method``, by seed."""
    found = []
    for path in (out / "runs").glob(f"{method}-seed*.json"):
        tail = path.stem[len(method) + len("-seed") :]
        if tail.isdigit():
            found.append((int(tail), path))
    return sorted(found)


def _flat(table: dict[str, Any], where: str) -> dict[str, Any]:
    """Flower's own flattening of a TOML table (``a.b = 1`` and ``[a] b = 1`` alike)."""
    try:
        return flatten_dict(table)
    except ValueError as err:  # a value Flower's run config cannot hold (a list, say)
        raise ExperimentError(f"{where}: {err}") from err


__all__ = [
    "ANALYSIS_KEYS",
    "LOCATION_KEYS",
    "SETTINGS_FILE",
    "Experiment",
    "ExperimentError",
    "Method",
    "app_defaults",
    "load_experiment",
    "read_method",
    "read_overrides",
    "resolve",
    "run_files",
    "run_id",
]
