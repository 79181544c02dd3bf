"""``umeda data``: export the simulator's data as MM-Fi or RELI11D, inspect either.

``umeda data export-mmfi OUT`` writes simulated people in MM-Fi's released layout and
``umeda data export-reli11d OUT`` as RELI11D's pickles (so the ``dataset = "mmfi"`` and
``"reli11d"`` paths run end to end without the download); ``umeda data inspect ROOT``
recognises which of the two ROOT holds, reads all of it and reports what it holds and
every flaw it found.
"""

from __future__ import annotations

import json
import sys
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Annotated, TypeVar

import click
import typer

from umeda_flwr.data import mmfi, reli11d
from umeda_flwr.data.types import MODALITIES

T = TypeVar("T")

data_app = typer.Typer(
    help="MM-Fi and RELI11D data: export the simulator's data in their formats, inspect them.",
    no_args_is_help=True,
)


def _progress(label: str) -> Callable[[Iterable[T]], Iterable[T]]:
    def wrap(items: Iterable[T]) -> Iterable[T]:
        items = list(items)
        with click.progressbar(items, label=label, file=sys.stderr, show_pos=True) as bar:
            yield from bar

    return wrap


def _refuse_a_full_folder(out: Path) -> None:
    if out.exists() and any(out.iterdir()):
        typer.echo(f"error: {out} exists and is not empty; choose a new folder", err=True)
        raise typer.Exit(1)


@data_app.command("export-mmfi")
def export_mmfi(
    out: Annotated[Path, typer.Argument(help="Folder to write the MM-Fi tree into.")],
    scenes: Annotated[int, typer.Option(help="Scenes E01..E0n (1-4).")] = 2,
    subjects_per_scene: Annotated[
        int, typer.Option(help="Subjects per scene (1-10), numbered as in MM-Fi: S01.. in E01.")
    ] = 2,
    actions: Annotated[int, typer.Option(help="Actions A01..An (1-27).")] = 3,
    frames: Annotated[
        int, typer.Option(help="Frames per sequence (MM-Fi and its toolbox: 297).")
    ] = mmfi.FRAMES_PER_SEQUENCE,
    modalities: Annotated[
        str, typer.Option(help=f"Comma-separated streams to write, of {', '.join(MODALITIES)}.")
    ] = "lidar,mmwave,wifi-csi",
    seed: Annotated[int, typer.Option(help="Seed of the simulation (same seed, same files).")] = 0,
) -> None:
    """Simulate people in MM-Fi's layout: E0x/Sxx/Axx/<modality>/frameNNN + ground truth."""
    names = [m.strip() for m in modalities.split(",") if m.strip()]
    unknown = [m for m in names if m not in MODALITIES]
    if unknown or not names:
        raise typer.BadParameter(
            f"must be a comma-separated list of {', '.join(MODALITIES)}, got {modalities!r}",
            param_hint="'--modalities'",
        )
    if seed < 0:
        raise typer.BadParameter(f"must be >= 0, got {seed}", param_hint="'--seed'")
    if frames < 1:
        raise typer.BadParameter(f"must be >= 1, got {frames}", param_hint="'--frames'")
    _refuse_a_full_folder(out)
    try:
        plan = mmfi.export_plan(scenes, subjects_per_scene, actions)
    except ValueError as err:
        raise typer.BadParameter(str(err)) from None
    mmfi.export_simulation(
        out,
        scenes=scenes,
        subjects_per_scene=subjects_per_scene,
        actions=actions,
        frames=frames,
        modalities=names,
        seed=seed,
        progress=_progress(f"writing {len(plan)} sequences"),
    )
    subjects = sorted({s.subject for s in plan})
    typer.echo(
        f"wrote {len(plan)} sequences x {frames} frames to {out}: scenes "
        f"{', '.join(sorted({s.scene for s in plan}))}; subjects {', '.join(subjects)}; "
        f"actions A01..A{actions:02d}; modalities {', '.join(names)}"
    )
    if frames != mmfi.FRAMES_PER_SEQUENCE:
        typer.echo(
            f"note: MM-Fi's toolbox expects {mmfi.FRAMES_PER_SEQUENCE} frames a sequence; "
            "this reader takes any number",
            err=True,
        )


@data_app.command("export-reli11d")
def export_reli11d(
    out: Annotated[Path, typer.Argument(help="Folder to write the RELI11D pickles into.")],
    train_subjects: Annotated[
        int, typer.Option(min=1, help="People in train.pkl (each a run of clips).")
    ] = 4,
    test_subjects: Annotated[
        int, typer.Option(min=1, help="People in the test files, one test_sNN.pkl each.")
    ] = 2,
    clips: Annotated[
        int, typer.Option(min=1, help=f"Clips of {reli11d.CLIP_FRAMES} frames per person.")
    ] = 8,
    scene: Annotated[str, typer.Option(help="The simulator's room the people are in.")] = "E01",
    seed: Annotated[int, typer.Option(min=0, help="Seed of the simulation.")] = 0,
) -> None:
    """Simulate people as RELI11D pickles: 512-point LiDAR clips and SMPL's 24 joints."""
    from umeda_flwr.config import SIM_SCENES

    if scene not in SIM_SCENES:
        raise typer.BadParameter(
            f"must be one of {', '.join(SIM_SCENES)}, got {scene!r}", param_hint="'--scene'"
        )
    _refuse_a_full_folder(out)
    written = reli11d.export_simulation(
        out,
        train_subjects=train_subjects,
        test_subjects=test_subjects,
        clips=clips,
        scene=scene,
        seed=seed,
        progress=_progress(f"simulating {train_subjects + test_subjects} people"),
    )
    typer.echo(
        f"wrote {', '.join(p.name for p in written)} to {out}: {clips} clips x "
        f"{reli11d.CLIP_FRAMES} frames per person, {train_subjects} training and "
        f"{test_subjects} test people, scene {scene}"
    )


@data_app.command("inspect")
def inspect(
    root: Annotated[
        Path,
        typer.Argument(
            help="Root of an MM-Fi tree (the folder with E01..) or a folder of RELI11D pickles."
        ),
    ],
    as_json: Annotated[
        bool, typer.Option("--json", help="Print one JSON object instead of text.")
    ] = False,
) -> None:
    """Read every frame; print what the data holds, its counts and its problems."""
    if root.is_dir() and any(root.glob("*.pkl")):
        _inspect_reli11d(root, as_json)
        return
    try:
        summary = mmfi.inspect_tree(root, progress=_progress("reading sequences"))
    except mmfi.NotMMFiTreeError as err:
        typer.echo(f"error: {err}", err=True)
        raise typer.Exit(1) from None
    if as_json:
        typer.echo(json.dumps(summary))
        return
    per_modality = ", ".join(f"{m} {n}" for m, n in summary["frames_per_modality"].items())
    lines = [
        f"MM-Fi tree   {summary['root']}",
        f"scenes       {len(summary['scenes'])}: {', '.join(summary['scenes'])}",
        f"subjects     {len(summary['subjects'])}: {', '.join(summary['subjects'])}",
        f"actions      {len(summary['actions'])}: {', '.join(summary['actions'])}",
        f"modalities   {', '.join(summary['modalities'])}",
        f"sequences    {summary['sequences']}",
        f"frames       {summary['frames']} usable in every modality ({per_modality})",
        f"skipped      {summary['skipped_frames']} frames with a zero-byte file",
        f"unreadable   {summary['unreadable_frames']} frame files",
        f"repaired     {summary['repaired_values']} non-finite CSI values",
        f"problems     {len(summary['problems'])}",
        *(f"  {p}" for p in summary["problems"]),
    ]
    typer.echo("\n".join(lines))


def _inspect_reli11d(root: Path, as_json: bool) -> None:
    try:
        summary = reli11d.inspect_folder(root, progress=_progress("reading pickles"))
    except reli11d.NotReli11dError as err:
        typer.echo(f"error: {err}", err=True)
        raise typer.Exit(1) from None
    if as_json:
        typer.echo(json.dumps({"format": "reli11d", **summary}))
        return
    lines = [
        f"RELI11D pickles  {summary['root']}",
        f"clips            {summary['clips']}",
        f"frames           {summary['train_frames']} train, {summary['test_frames']} test",
        "files",
    ]
    for f in summary["files"]:
        lines.append(
            f"  {f['file']}  {f['split']}: {f['clips']} clips x {f['frames_per_clip']} frames, "
            f"{f['points_per_frame']} points a frame ({100 * f['padded_point_share']:.1f} % "
            f"padding), up axis {f['up_axis']}"
            + (f"; unknown keys {', '.join(f['unknown_keys'])}" if f["unknown_keys"] else "")
        )
    lines.append(f"problems         {len(summary['problems'])}")
    lines += [f"  {p}" for p in summary["problems"]]
    typer.echo("\n".join(lines))
