"""The ``umeda`` command: sub-commands around a UMEDA-on-Flower run.

``umeda privacy plan`` shows the SP-DP noise that a privacy target calls for (paper
Eq. dp_calib, DESIGN.md 3.7) before a run is started; ``umeda spectrum RUN_DIR`` shows the
singular-value spectra the SGLT gate sees in a trained model; ``umeda evaluate RUN_DIR``
scores a trained model per sensor profile on newly generated held-out data; ``umeda analyze
alignment RUN_DIR`` measures how alike the clients' embeddings are (kernel MMD); ``umeda
attack membership RUN_DIR`` measures what the final model gives away about its training frames.
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict
from pathlib import Path
from typing import Annotated

import click
import typer

from umeda_flwr.commands.analyze import analyze_app
from umeda_flwr.commands.attack import attack_app
from umeda_flwr.commands.bench import bench_app
from umeda_flwr.commands.data import data_app
from umeda_flwr.commands.deploy import deploy_app
from umeda_flwr.commands.evaluate import evaluate
from umeda_flwr.commands.experiment import experiment_app
from umeda_flwr.privacy import accounting

app = typer.Typer(
    name="umeda",
    help="UMEDA on Flower: privacy-preserving federated learning for device-free sensing.",
    no_args_is_help=True,
    add_completion=False,
)
privacy_app = typer.Typer(
    help="Privacy planning for SP-DP: noise calibration and epsilon accounting.",
    no_args_is_help=True,
)
app.add_typer(privacy_app, name="privacy")
app.add_typer(experiment_app, name="experiment")
app.add_typer(data_app, name="data")
app.add_typer(deploy_app, name="deploy")
app.add_typer(bench_app, name="bench")
app.add_typer(analyze_app, name="analyze")
app.add_typer(attack_app, name="attack")
app.command("evaluate")(evaluate)


@privacy_app.command("plan")
def privacy_plan(
    epsilon: Annotated[
        float,
        typer.Option(
            help="Privacy epsilon: per release (per-round) or a client's whole-run budget (total)."
        ),
    ],
    delta: Annotated[float, typer.Option(help="Privacy delta, in (0, 1).")] = 1e-5,
    clip: Annotated[float, typer.Option(help="L2 clipping bound C of the whole update.")] = 1.0,
    rounds: Annotated[int, typer.Option(help="Server rounds (num-server-rounds).")] = 20,
    fraction: Annotated[
        float, typer.Option(help="Fraction of clients trained per round (fraction-train).")
    ] = 1.0,
    calibration: Annotated[
        str,
        typer.Option(
            click_type=click.Choice(accounting.CALIBRATIONS),
            help="per-round: each release is (epsilon, delta)-DP; total: epsilon is the "
            "budget of a client over the whole run.",
        ),
    ] = "per-round",
    as_json: Annotated[
        bool, typer.Option("--json", help="Print one JSON object instead of text.")
    ] = False,
) -> None:
    """Show sigma_sig, the noise multiplier and the epsilon a run would spend."""
    _require(math.isfinite(epsilon) and epsilon > 0, "--epsilon", f"must be > 0, got {epsilon}")
    _require(math.isfinite(delta) and 0 < delta < 1, "--delta", f"must be in (0, 1), got {delta}")
    _require(math.isfinite(clip) and clip > 0, "--clip", f"must be > 0, got {clip}")
    _require(rounds >= 1, "--rounds", f"must be >= 1, got {rounds}")
    _require(
        math.isfinite(fraction) and 0 < fraction <= 1,
        "--fraction",
        f"must be in (0, 1], got {fraction}",
    )
    releases = accounting.planned_releases(num_rounds=rounds, fraction_train=fraction)
    plan = accounting.calibrate(
        epsilon=epsilon, delta=delta, clip=clip, calibration=calibration, releases=releases
    )
    epsilon_total, epsilon_rdp = plan.epsilon_total(), plan.epsilon_total_rdp()
    paper_valid = epsilon < 1
    if as_json:
        record = {
            **asdict(plan),
            "epsilon_total": epsilon_total,
            "epsilon_total_rdp": epsilon_rdp,
            "paper_sigma_valid": paper_valid,
            "rounds": rounds,
            "fraction": fraction,
        }
        typer.echo(json.dumps(record))
        return
    paper_note = "" if paper_valid else " (not a valid (epsilon, delta) bound for epsilon >= 1)"
    lines = [
        plan.summary(),
        f"sigma_sig         {plan.sigma_sig:.6g}",
        f"noise multiplier  {plan.noise_multiplier:.6g}  (sigma_sig / C)",
        f"paper sigma       {plan.paper_sigma:.6g}  (Eq. dp_calib){paper_note}",
        f"releases          {releases}  (ceil({fraction:g} * {rounds}) rounds per client)",
        f"epsilon total     {epsilon_total:.6g}  after {releases} releases at delta="
        f"{delta:g} (exact composition, no amplification by sampling; RDP gives "
        f"{epsilon_rdp:.6g})",
    ]
    typer.echo("\n".join(lines))


@app.command("spectrum")
def spectrum(
    run_dir: Annotated[
        Path, typer.Argument(help="A finished run folder (results.json, model.pt).")
    ],
    as_json: Annotated[
        bool, typer.Option("--json", help="Print one JSON object instead of text.")
    ] = False,
) -> None:
    """Relative singular values s_i/s_1 of the model's SGLT kernels on the global set."""
    from umeda_flwr.spectrum import spectrum_report

    try:
        report = spectrum_report(run_dir)
    except (FileNotFoundError, ValueError) as err:
        typer.echo(f"Error: {err}", err=True)
        raise typer.Exit(1) from None
    if as_json:
        typer.echo(json.dumps(report))
        return
    lines = [
        f"{report['run']}: gate {report['gate']!r}, {report['kernels']} kernels "
        f"(samples x layers x heads) of width {report['width']}, s_i / s_1:",
    ]
    for name, row in report["quantiles"].items():
        lines.append(f"  {name:<4} " + " ".join(f"{x:.3f}" for x in row[:8]))
    lines.append("hard gate at tau keeps on average (s_1 included); share with s_2/s_1 <= tau:")
    for tau, kept in report["hard_gate_kept_mean"].items():
        lines.append(f"  tau {tau:<5} {kept:6.2f}   {report['rank_one_share'][tau]:6.1%}")
    typer.echo("\n".join(lines))


def main() -> None:
    """Run the ``umeda`` command."""
    app()


def _require(condition: bool, option: str, message: str) -> None:
    if not condition:
        raise typer.BadParameter(message, param_hint=f"'{option}'")


if __name__ == "__main__":
    main()
