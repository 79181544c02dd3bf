"""``umeda evaluate RUN_FOLDER``: score a finished run's model on newly generated data.

The run folder's ``config.toml`` (the resolved run config), ``model.pt`` and
``results.json`` (for ``final.num_partitions`` and the last round) give the model; on the
simulator the global held-out set is generated again with ``--seed`` and ``--samples``
(the test subjects are drawn from the seed, so another seed gives people the run never
saw), on MM-Fi it is the run's validation split, on RELI11D its test files. ``--scenes``
(other rooms of the simulator) and ``--reli11d`` (RELI11D's test files) score the model on
data unlike what it trained on: zero-shot transfer. The model is scored per sensor profile
and overall next to the two trivial references (the mean and the per-scene mean of the
training labels of the run's own federation), see :mod:`umeda_flwr.evaluation`.
"""

from __future__ import annotations

import json
import pickle
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any

import typer

from umeda_flwr.commands.data import _progress
from umeda_flwr.evaluation import (
    Estimates,
    HeldOut,
    merge,
    reference_scores,
    score,
    with_pose_ratios,
)

RUN_FILES = ("config.toml", "results.json", "model.pt")


class RunFolderError(ValueError):
    """A run folder that cannot be evaluated; the message names the file."""


class OptionError(ValueError):
    """An option value this run cannot be evaluated with; ``option`` names it."""

    def __init__(self, option: str, message: str) -> None:
        super().__init__(message)
        self.option = option


@dataclass
class Run:
    """What a finished run folder holds: its config, final model and federation size."""

    folder: Path
    cfg: Any  # UmedaConfig
    model: Any  # UmedaModel, FAVOR+ features of the final round drawn
    num_partitions: int
    final_round: int


def load_run(folder: Path) -> Run:
    """The run in ``folder``; :class:`RunFolderError` says which file is missing or wrong."""
    import torch

    from umeda_flwr.config import ConfigError, UmedaConfig
    from umeda_flwr.data.federation import num_actions
    from umeda_flwr.experiment import ExperimentError, read_overrides
    from umeda_flwr.nn.model import build_model, feature_seed

    folder = Path(folder)
    if not folder.is_dir():
        raise RunFolderError(f"{folder} is not a folder")
    for name in RUN_FILES:
        if not (folder / name).is_file():
            raise RunFolderError(f"{folder} has no {name}: not a finished UMEDA run folder")
    try:
        cfg = UmedaConfig.from_run_config(read_overrides(folder / "config.toml"))
    except (ExperimentError, ConfigError) as err:
        raise RunFolderError(f"{folder / 'config.toml'}: {err}") from None
    results_path = folder / "results.json"
    try:
        results = json.loads(results_path.read_text())
    except (OSError, ValueError) as err:
        raise RunFolderError(f"{results_path} is not readable JSON: {err}") from None
    final = results.get("final") if isinstance(results, Mapping) else None
    partitions = final.get("num_partitions") if isinstance(final, Mapping) else None
    if not isinstance(partitions, int) or isinstance(partitions, bool) or partitions < 1:
        raise RunFolderError(
            f"{results_path} has no final.num_partitions (the number of clients the run "
            "federated): the run did not finish, so its clients' training data is unknown"
        )
    if any(k.startswith("fed_global-") for k in final):
        raise RunFolderError(
            f"{results_path} is a run of the local baseline, which has no single global model "
            "to evaluate (each client kept its own)"
        )
    rounds = results.get("rounds") or [{}]
    final_round = rounds[-1].get("round", final.get("rounds", cfg.num_server_rounds))

    weights = folder / "model.pt"
    try:
        state = torch.load(weights, map_location="cpu", weights_only=True)
    except (OSError, RuntimeError, EOFError, ValueError, pickle.UnpicklingError) as err:
        raise RunFolderError(f"{weights} is not a saved state dict: {err}") from None
    model = build_model(cfg.model, num_actions=num_actions(cfg), seed=cfg.seed)
    problem = state_mismatch(model.state_dict(), state)
    if problem:
        raise RunFolderError(
            f"{weights} does not fit the model of {folder / 'config.toml'} "
            f"(model.d-model={cfg.model.d_model}, model.layers={cfg.model.layers}, "
            f"model.attention={cfg.model.attention!r}): {problem}"
        )
    model.load_state_dict(state)
    # The FAVOR+ projection the server evaluated the final model with (GlobalEvaluator).
    model.redraw_features(feature_seed(cfg.seed, cfg.model.feature_redraw, final_round))
    return Run(folder, cfg, model, partitions, int(final_round))


def state_mismatch(expected: Mapping[str, Any], state: Any) -> str:
    """What keeps ``state`` from loading as ``expected`` (a state dict); "" if nothing."""
    if not isinstance(state, Mapping):
        return f"it holds a {type(state).__name__}, not a state dict"

    def some(keys: list[str]) -> str:
        return ", ".join(keys[:3]) + (f" and {len(keys) - 3} more" if len(keys) > 3 else "")

    problems = []
    missing = [k for k in expected if k not in state]
    extra = [k for k in state if k not in expected]
    shapes = [
        f"{k} {tuple(state[k].shape)} instead of {tuple(v.shape)}"
        for k, v in expected.items()
        if k in state and getattr(state[k], "shape", None) != v.shape
    ]
    if missing:
        problems.append(f"{len(missing)} missing key(s) ({some(missing)})")
    if extra:
        problems.append(f"{len(extra)} unexpected key(s) ({some(extra)})")
    if shapes:
        problems.append(f"{len(shapes)} shape mismatch(es) ({some(shapes)})")
    return "; ".join(problems)


def held_out_config(
    cfg: Any,
    *,
    seed: int | None,
    samples: int | None,
    scenes: str | None = None,
    reli11d_root: str | None = None,
) -> Any:
    """The run's config with the held-out set's seed, size and rooms replaced where given.

    On MM-Fi with ``mmfi.split='random'`` the seed also draws which subjects train, so a
    seed other than the run's is refused (it would score subjects the run trained on).
    ``scenes`` (the simulator's ``data.scenes``) scores the model in other rooms than the
    ones it trained in, ``reli11d_root`` on the test files of a folder of RELI11D pickles:
    zero-shot transfer.
    """
    from umeda_flwr.config import ConfigError, UmedaConfig

    flat = cfg.to_run_config()
    if reli11d_root is not None:
        if scenes is not None:
            raise OptionError("--reli11d", "scores RELI11D's test files; drop --scenes")
        flat["dataset"], flat["reli11d-root"] = "reli11d", reli11d_root
        try:
            UmedaConfig.from_run_config(flat)
        except ConfigError as err:
            raise OptionError("--reli11d", str(err)) from None
    if scenes is not None:
        if cfg.dataset != "synthetic":
            raise OptionError(
                "--scenes", f"picks the simulator's rooms; this run read {cfg.dataset!r} data"
            )
        flat["data.scenes"] = scenes
        try:
            UmedaConfig.from_run_config(flat)
        except ConfigError as err:
            raise OptionError("--scenes", str(err)) from None
    if seed is not None and seed != cfg.seed:
        if cfg.dataset == "mmfi" and cfg.mmfi.split == "random":
            raise OptionError(
                "--seed",
                f"on an MM-Fi run with mmfi.split='random' the seed also draws the "
                f"train/validation split, so seed {seed} would score subjects the run trained "
                f"on; use the run's seed ({cfg.seed}) or a run with a fixed split",
            )
        flat["seed"] = seed
    if samples is not None:
        flat["data.global-test-samples"] = samples
    return UmedaConfig.from_run_config(flat)


def evaluate_run(
    folder: Path,
    *,
    seed: int | None = None,
    samples: int | None = None,
    scenes: str | None = None,
    reli11d_root: str | None = None,
    echo: Callable[[str], None] = lambda _: None,
) -> dict[str, Any]:
    """Scores of the run's model per profile and overall, with both references.

    ``scenes`` replaces the held-out set's rooms and ``reli11d_root`` the data itself (see
    :func:`held_out_config`); the references stay those of the run's own training labels,
    so in a room no client saw the per-scene mean is the global mean. ``echo`` gets
    progress lines (data generation). The result is what ``--json`` prints.
    """
    from umeda_flwr.data.federation import load_global, scene_priors, training_labels
    from umeda_flwr.data.synthetic import SIMULATOR_VERSION
    from umeda_flwr.training import predict, to_tensors

    run = load_run(folder)
    cfg = held_out_config(
        run.cfg, seed=seed, samples=samples, scenes=scenes, reli11d_root=reli11d_root
    )
    start = time.perf_counter()
    size = cfg.data.global_test_samples
    echo(
        f"generating {size} held-out samples (seed {cfg.seed}) ..."
        if cfg.dataset == "synthetic"
        else f"reading up to {size} {cfg.dataset} held-out frames (seed {cfg.seed}) ..."
    )
    groups = load_global(cfg)
    held = HeldOut.from_groups(groups)
    estimates = Estimates.join([predict(run.model, to_tensors(data)) for _, data in groups])
    echo(f"  {len(held.labels)} samples scored in {time.perf_counter() - start:.1f} s")
    start = time.perf_counter()
    echo(
        f"regenerating the training labels of the run's {run.num_partitions} clients "
        f"(seed {run.cfg.seed}) ..."
    )
    pids = _progress("  clients")(range(run.num_partitions))
    train = training_labels(run.cfg, run.num_partitions, pids)
    echo(f"  {len(train)} training labels in {time.perf_counter() - start:.1f} s")
    references = reference_scores(train, held, scene_priors(cfg))
    report = with_pose_ratios(merge(score(held, estimates), references))
    return {
        "run": str(run.folder),
        "dataset": cfg.dataset,
        "run_dataset": run.cfg.dataset,
        "round": run.final_round,
        "seed": cfg.seed,
        "run_seed": run.cfg.seed,
        **(
            {"scenes": list(cfg.data.scene_list), "run_scenes": list(run.cfg.data.scene_list)}
            if cfg.dataset == "synthetic"
            else {}
        ),
        "samples": len(held.labels),
        "num_partitions": run.num_partitions,
        **({"simulator": SIMULATOR_VERSION} if cfg.dataset == "synthetic" else {}),
        **report,
    }


# The text table's column groups: title, then (header, key, format) per column.
COLUMNS = (
    (
        "model",
        (
            ("n", "n", "d"),
            ("MPJPE mm", "mpjpe_mm", ".1f"),
            ("root-rel. mm", "rr_mpjpe_mm", ".1f"),
            ("PA-MPJPE mm", "pa_mpjpe_mm", ".1f"),
            ("top-1 %", "top1", ".1f"),
            ("loc RMSE cm", "loc_rmse_cm", ".1f"),
        ),
    ),
    (
        "mean predictor",
        (
            ("MPJPE mm", "mean_predictor_mpjpe_mm", ".1f"),
            ("RMSE cm", "mean_predictor_loc_rmse_cm", ".1f"),
        ),
    ),
    (
        "per-scene mean",
        (
            ("MPJPE mm", "scene_mean_predictor_mpjpe_mm", ".1f"),
            ("RMSE cm", "scene_mean_predictor_loc_rmse_cm", ".1f"),
        ),
    ),
    (
        "mean pose",
        (
            ("root-rel. mm", "mean_pose_rr_mpjpe_mm", ".1f"),
            ("PA mm", "mean_pose_pa_mpjpe_mm", ".1f"),
        ),
    ),
    ("majority", (("top-1 %", "majority_top1", ".1f"),)),
    (
        "x mean pose",
        (
            ("root-rel.", "rr_vs_mean_pose", ".2f"),
            ("PA", "pa_vs_mean_pose", ".2f"),
        ),
    ),
)


def format_report(report: Mapping[str, Any]) -> str:
    """The text table of :func:`evaluate_run`'s result: one row per profile, then overall."""
    source = {
        "mmfi": "validation frames of the run's split",
        "reli11d": "frames of RELI11D test files",
    }.get(report["dataset"], "newly generated held-out samples")
    if report["dataset"] != report.get("run_dataset", report["dataset"]):
        source += f" (the run trained on {report['run_dataset']} data)"
    same = report["seed"] == report["run_seed"]
    scenes = report.get("scenes")
    if scenes is not None and scenes != report.get("run_scenes"):
        unseen = [s for s in scenes if s not in report.get("run_scenes", [])]
        source += f" in {', '.join(scenes)}" + (
            f" (unseen by the run: {', '.join(unseen)})" if unseen else ""
        )
    rows = [*report["profiles"].items(), ("overall", report["overall"])]
    names = ["profile", *(name for name, _ in rows)]
    blocks = []  # per group: its title and its lines (header, then one per row)
    for title, columns in COLUMNS:
        cells = [[h, *(format(entry[k], f) for _, entry in rows)] for h, k, f in columns]
        widths = [max(map(len, col)) for col in cells]
        lines = [
            "  ".join(c[i].rjust(w) for c, w in zip(cells, widths, strict=True))
            for i in range(len(names))
        ]
        blocks.append((title, lines))
    name_width = max(map(len, names))
    head = " " * name_width + "".join(f" | {t.ljust(len(lines[0]))}" for t, lines in blocks)
    table = [head.rstrip()]
    for i, name in enumerate(names):
        table.append(name.ljust(name_width) + "".join(f" | {lines[i]}" for _, lines in blocks))
    return "\n".join(
        [
            f"{report['run']}: model after round {report['round']} on {report['samples']} "
            f"{source} ({report['dataset']}, seed {report['seed']}"
            + (", the run's seed)" if same else f"; the run's seed was {report['run_seed']})"),
            "references, from the training labels of the run's "
            f"{report['num_partitions']} clients: their mean and per-scene mean, their mean "
            "root-relative pose on each sample's true root, their most frequent action",
            "",
            *table,
        ]
    )


def evaluate(
    run_folder: Annotated[
        Path,
        typer.Argument(help="A finished run folder (config.toml, results.json, model.pt)."),
    ],
    seed: Annotated[
        int | None,
        typer.Option(
            help="Seed of the held-out set; default the run's. On the simulator it draws the "
            "test people (another seed: people the run never saw). On MM-Fi the set is the "
            "run's validation split and the seed only changes which frames are drawn (and "
            "their point subsets and dropped streams); not allowed with mmfi.split='random', "
            "where it also draws the split."
        ),
    ] = None,
    samples: Annotated[
        int | None,
        typer.Option(
            min=1,
            help="Held-out samples (data.global-test-samples); default the run's. On MM-Fi "
            "at most the validation frames there are.",
        ),
    ] = None,
    scenes: Annotated[
        str | None,
        typer.Option(
            help="Simulator only: the held-out set's rooms (data.scenes), e.g. E04 for a run "
            "trained on E01,E02,E03 (zero-shot transfer); default the run's.",
        ),
    ] = None,
    reli11d: Annotated[
        Path | None,
        typer.Option(
            help="A folder of RELI11D pickles: score the model on its test files (test*.pkl) "
            "instead, e.g. a simulator-trained model with no fine-tuning (zero-shot).",
        ),
    ] = None,
    as_json: Annotated[
        bool, typer.Option("--json", help="Print one JSON object instead of the table.")
    ] = False,
) -> None:
    """Score a run's final model per sensor profile on new held-out data.

    Next to it: the mean and the per-scene mean predictor of its clients' training labels.
    """
    try:
        report = evaluate_run(
            run_folder,
            seed=seed,
            samples=samples,
            scenes=scenes,
            reli11d_root=None if reli11d is None else str(reli11d),
            echo=lambda s: typer.echo(s, err=True),
        )
    except RunFolderError as err:
        raise typer.BadParameter(str(err), param_hint="'RUN_FOLDER'") from None
    except OptionError as err:
        raise typer.BadParameter(str(err), param_hint=f"'{err.option}'") from None
    except (OSError, ValueError) as err:
        typer.echo(f"Error: cannot score {run_folder}: {err}", err=True)
        raise typer.Exit(1) from None
    from umeda_flwr.results import jsonable

    typer.echo(json.dumps(jsonable(report)) if as_json else format_report(report))
