"""``umeda bench``: the performance benchmarks of DESIGN.md section 7 (docs/performance.md).

``sglt``, ``spdp``, ``diffgno`` and ``round`` each print a table, or with ``--json`` one
JSON object on stdout; progress goes to stderr. Every variant is timed interleaved with its
reference after warm-up calls, and medians are reported, so ratios are comparable on a busy
machine. The size options shrink a run (the tests use tiny sizes).
"""

from __future__ import annotations

import json
from collections.abc import Callable, Sequence
from typing import Annotated, Any

import click
import typer

bench_app = typer.Typer(
    help="Benchmarks: SGLT vs LAT vs softmax, SP-DP, Diff-GNO aggregation, a server round.",
    no_args_is_help=True,
)

JsonOption = Annotated[bool, typer.Option("--json", help="Print one JSON object instead of text.")]
DeviceOption = Annotated[
    str, typer.Option(help="Torch device: cpu or cuda (cuda:N); see each command for scope.")
]
RepeatsOption = Annotated[int, typer.Option(min=1, help="Timed repeats (median reported).")]
WarmupOption = Annotated[int, typer.Option(min=0, help="Untimed warm-up calls first.")]
QuietOption = Annotated[bool, typer.Option("--quiet", help="No progress lines on stderr.")]
ThreadsOption = Annotated[
    int, typer.Option(min=0, help="Torch intra-op threads for the run; 0 keeps torch's default.")
]


def _ints(option: str, text: str) -> list[int]:
    try:
        values = [int(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise typer.BadParameter(
            f"expected comma-separated integers, got {text!r}", param_hint=option
        ) from None
    if not values or min(values) < 1:
        raise typer.BadParameter(f"expected positive integers, got {text!r}", param_hint=option)
    return values


def _emit(result: dict[str, Any], as_json: bool, table: Callable[[dict[str, Any]], str]) -> None:
    typer.echo(json.dumps(result) if as_json else table(result))


def _run(fn: Callable[..., dict[str, Any]], threads: int, **kwargs: Any) -> dict[str, Any]:
    if threads:
        import torch

        torch.set_num_threads(threads)
    try:
        return fn(**kwargs)
    except ValueError as err:  # a bad device or size, said plainly
        raise typer.BadParameter(str(err)) from None


def _format(rows: Sequence[dict[str, Any]], columns: Sequence[tuple[str, str, str]]) -> str:
    head = "  ".join(f"{title:>{len(title) if len(title) > 9 else 9}}" for _, title, _ in columns)
    lines = [head]
    for row in rows:
        cells = []
        for key, title, fmt in columns:
            width = len(title) if len(title) > 9 else 9
            value = row.get(key)
            cells.append(f"{'-' if value is None else format(value, fmt):>{width}}")
        lines.append("  ".join(cells))
    return "\n".join(lines)


def _footer(config: dict[str, Any]) -> str:
    return (
        f"device {config['device']}, torch {config['torch']}, {config['torch_threads']} "
        f"threads, CPU {config['cpu']}"
    )


@bench_app.command("sglt")
def bench_sglt(
    as_json: JsonOption = False,
    device: DeviceOption = "cpu",
    size: Annotated[
        str,
        typer.Option(
            click_type=click.Choice(["both", "paper", "default"]),
            help="paper: d_model 256, 8 heads, 256 features per head; default: ModelConfig().",
        ),
    ] = "both",
    lengths: Annotated[str, typer.Option(help="Sequence lengths L, comma-separated.")] = (
        "256,512,1024,2048"
    ),
    tokens: Annotated[int, typer.Option(min=1, help="Tokens per batch: B = tokens // L.")] = 4096,
    softmax: Annotated[bool, typer.Option(help="Also time exact softmax attention.")] = True,
    repeats: RepeatsOption = 9,
    warmup: WarmupOption = 2,
    threads: ThreadsOption = 0,
    quiet: QuietOption = False,
) -> None:
    """Forward+backward of one attention layer: LAT, SGLT (soft gate) and softmax."""
    from umeda_flwr.bench import sglt

    sizes = {
        "paper": [sglt.PAPER_SIZE],
        "default": [sglt.default_size()],
        "both": [sglt.PAPER_SIZE, sglt.default_size()],
    }[size]
    result = _run(
        sglt.run,
        threads,
        sizes=sizes,
        lengths=_ints("--lengths", lengths),
        tokens=tokens,
        repeats=repeats,
        warmup=warmup,
        device=device,
        softmax=softmax,
        progress=not quiet,
    )

    def table(r: dict[str, Any]) -> str:
        cols = [
            ("d_model", "d_model", "d"),
            ("L", "L", "d"),
            ("batch", "B", "d"),
            ("lat_ms", "lat_ms", ".1f"),
            ("sglt_ms", "sglt_ms", ".1f"),
            ("softmax_ms", "softmax_ms", ".1f"),
            ("sglt_over_lat", "sglt/lat", ".3f"),
            ("sglt_over_lat_cpu", "sglt/lat_cpu", ".3f"),
            ("softmax_over_sglt", "softmax/sglt", ".2f"),
            ("lat_peak_mb", "lat_MiB", ".1f"),
            ("sglt_peak_mb", "sglt_MiB", ".1f"),
            ("softmax_peak_mb", "softmax_MiB", ".1f"),
        ]
        return _format(r["rows"], cols) + "\n" + _footer(r["config"])

    _emit(result, as_json, table)


@bench_app.command("spdp")
def bench_spdp(
    as_json: JsonOption = False,
    device: DeviceOption = "cpu",
    dims: Annotated[str, typer.Option(help="Kernel sizes d (d x d blocks), comma-separated.")] = (
        "64,256"
    ),
    rank: Annotated[int, typer.Option(min=1, help="Signal-subspace rank r.")] = 16,
    repeats: RepeatsOption = 31,
    warmup: WarmupOption = 3,
    threads: ThreadsOption = 0,
    quiet: QuietOption = False,
) -> None:
    """SP-DP privatization of one kernel update against the isotropic Gaussian mechanism."""
    from umeda_flwr.bench import spdp

    result = _run(
        spdp.run,
        threads,
        dims=_ints("--dims", dims),
        rank=rank,
        repeats=repeats,
        warmup=warmup,
        device=device,
        progress=not quiet,
    )

    def table(r: dict[str, Any]) -> str:
        cols = [
            ("d", "d", "d"),
            ("rank", "rank", "d"),
            ("isotropic_ms", "isotropic_ms", ".3f"),
            ("spdp_ms", "spdp_ms", ".3f"),
            ("spdp_over_isotropic", "spdp/iso", ".2f"),
            ("basis_ms", "basis_ms", ".3f"),
            ("spdp_peak_mb", "spdp_MiB", ".2f"),
        ]
        return _format(r["rows"], cols) + "\n" + _footer(r["config"])

    _emit(result, as_json, table)


@bench_app.command("diffgno")
def bench_diffgno(
    as_json: JsonOption = False,
    device: DeviceOption = "cpu",
    clients: Annotated[str, typer.Option(help="Participating clients, comma-separated.")] = (
        "10,40,100"
    ),
    ranks: Annotated[str, typer.Option(help="Ranks r, comma-separated.")] = "8,16",
    populations: Annotated[
        str, typer.Option(help="Population sizes K (40 participate, r = 16), comma-separated.")
    ] = "100,1000,10000",
    population_clients: Annotated[int, typer.Option(min=1)] = 40,
    d: Annotated[int, typer.Option(min=2, help="Kernel size d_model.")] = 256,
    layers: Annotated[int, typer.Option(min=1, help="SGLT layers (kernel blocks).")] = 2,
    repeats: RepeatsOption = 7,
    warmup: WarmupOption = 2,
    threads: Annotated[
        int,
        typer.Option(
            min=0, help="Torch intra-op threads; 1 as the ServerApp (server-threads), 0: default."
        ),
    ] = 1,
    quiet: QuietOption = False,
) -> None:
    """One Diff-GNO aggregation (projection, fine-tune, sampling, reconstruction); CPU."""
    from umeda_flwr.bench import diffgno

    result = _run(
        diffgno.run,
        threads,
        clients=_ints("--clients", clients),
        ranks=_ints("--ranks", ranks),
        populations=_ints("--populations", populations),
        population_clients=population_clients,
        population_rank=max(_ints("--ranks", ranks)),
        d=d,
        layers=layers,
        repeats=repeats,
        warmup=warmup,
        device=device,
        progress=not quiet,
    )

    def table(r: dict[str, Any]) -> str:
        cols = [
            ("clients", "clients", "d"),
            ("population", "population", "d"),
            ("rank", "rank", "d"),
            ("aggregate_s", "aggregate_s", ".3f"),
            ("aggregate_cpu_s", "cpu_s", ".3f"),
        ]
        return _format(r["rows"], cols) + "\n" + _footer(r["config"])

    _emit(result, as_json, table)


@bench_app.command("round")
def bench_round(
    as_json: JsonOption = False,
    device: DeviceOption = "cpu",
    clients: Annotated[int, typer.Option(min=1, help="Clients sampled and replying.")] = 40,
    rank: Annotated[int, typer.Option(min=1, help="Diff-GNO rank r.")] = 16,
    model: Annotated[
        str,
        typer.Option(
            click_type=click.Choice(["paper", "default"]),
            help="paper: d_model 256, 8 heads, 256 features; default: ModelConfig().",
        ),
    ] = "paper",
    repeats: RepeatsOption = 7,
    warmup: WarmupOption = 2,
    threads: ThreadsOption = 0,
    quiet: QuietOption = False,
) -> None:
    """A full server round (configure + aggregate) of UmedaStrategy and of FedAvg; CPU."""
    from umeda_flwr.bench import round as round_bench

    result = _run(
        round_bench.run,
        threads,
        clients=clients,
        rank=rank,
        paper_model=model == "paper",
        repeats=repeats,
        warmup=warmup,
        device=device,
        progress=not quiet,
    )

    def table(r: dict[str, Any]) -> str:
        c = r["config"]
        return (
            f"{c['clients']} clients, {c['parameters']} parameters "
            f"(d_model {c['model']['d_model']}, {c['model']['layers']} layers), rank {c['rank']}\n"
            f"umeda  {r['umeda_round_s']:.3f} s\nfedavg {r['fedavg_round_s']:.3f} s\n"
            f"umeda/fedavg {r['umeda_over_fedavg']:.2f} (target <= "
            f"{c['target_umeda_over_fedavg_max']}); in CPU time {r['umeda_over_fedavg_cpu']:.2f}\n"
            + _footer(c)
        )

    _emit(result, as_json, table)


@bench_app.command("local-step")
def bench_local_step(
    as_json: JsonOption = False,
    profiles: Annotated[
        str, typer.Option(help="Sensor profiles, comma-separated (A-wifi, B, C, A-lidar).")
    ] = "A-wifi,B,C,A-lidar",
    steps: Annotated[int, typer.Option(min=1, help="Local steps in one unit of work.")] = 10,
    repeats: RepeatsOption = 5,
    warmup: WarmupOption = 1,
    threads: Annotated[
        int, typer.Option(min=0, help="Torch intra-op threads; 1 as a simulation client.")
    ] = 1,
    quiet: QuietOption = False,
) -> None:
    """A client's local training step per sensor profile, against two earlier choices; CPU."""
    from umeda_flwr.bench import local_step

    result = _run(
        local_step.run,
        threads,
        profiles=tuple(p.strip() for p in profiles.split(",") if p.strip()),
        steps=steps,
        repeats=repeats,
        warmup=warmup,
        progress=not quiet,
    )

    def table(r: dict[str, Any]) -> str:
        cols = [
            ("profile", "profile", "s"),
            ("variant", "variant", "s"),
            ("step_ms", "step_ms", ".1f"),
            ("step_cpu_ms", "cpu_ms", ".1f"),
            ("ratio", "vs_default", ".3f"),
            ("cpu_ratio", "cpu_vs_default", ".3f"),
        ]
        c = r["config"]
        return (
            _format(r["rows"], cols)
            + f"\n{c['steps']} steps a unit, batch {c['batch_size']}, {c['features']} features"
            + " (default)\n"
            + _footer(c)
        )

    _emit(result, as_json, table)


@bench_app.command("polling")
def bench_polling(
    as_json: JsonOption = False,
    nodes: Annotated[int, typer.Option(min=1, help="Simulated nodes (SuperNodes).")] = 1000,
    messages: Annotated[
        int, typer.Option(min=0, help="Messages stored, one each for the first nodes.")
    ] = 100,
    repeats: RepeatsOption = 5,
) -> None:
    """The simulation engine's poll of every node: Flower's get_message_ins against ours."""
    from umeda_flwr.bench import polling

    result = _run(polling.run, 0, nodes=nodes, messages=messages, repeats=repeats)

    def table(r: dict[str, Any]) -> str:
        c = r["config"]
        return (
            f"one poll of {c['nodes']} nodes with {c['messages']} messages stored, median of"
            f" {c['repeats']}:\n  Flower {r['flower_sweep_ms']:.1f} ms, umeda"
            f" {r['umeda_sweep_ms']:.2f} ms, ratio {r['ratio']:.0f} x"
        )

    _emit(result, as_json, table)
