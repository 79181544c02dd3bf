"""Interleaved timing and peak-memory helpers shared by the benchmarks.

Each variant of a benchmark is a zero-argument callable. :func:`interleaved` runs them in
rounds, one call of every variant per round (the order rotates each round), after warm-up
calls, so drift on a busy machine (other processes, frequency changes) hits all variants
alike; each variant's median and spread is reported. Ratios are taken of the per-round
times (variant / reference in the same round) and their median reported, which cancels
slow drift better than a ratio of medians.
"""

from __future__ import annotations

import os
import platform
import statistics
import time
from collections.abc import Callable, Mapping
from typing import Any

import torch

__all__ = [
    "environment",
    "interleaved",
    "memory_note",
    "peak_memory_mb",
    "resolve_device",
    "sync",
]


def resolve_device(device: str) -> torch.device:
    """``"cpu"``, ``"cuda"`` or ``"cuda:N"``; a clear error if CUDA is asked for but missing."""
    dev = torch.device(device)
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise ValueError(f"device {device!r} asked for, but torch.cuda.is_available() is False")
    if dev.type not in ("cpu", "cuda"):
        raise ValueError(f"device must be cpu or cuda, got {device!r}")
    return dev


def sync(device: torch.device) -> None:
    """Wait for queued GPU work (no-op on CPU), so a wall-clock interval covers it."""
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def interleaved(
    variants: Mapping[str, Callable[[], Any]],
    *,
    repeats: int,
    warmup: int = 1,
    device: torch.device | None = None,
    reference: str | None = None,
) -> dict[str, dict[str, float]]:
    """Time every variant ``repeats`` times, interleaved, after ``warmup`` calls of each.

    Parameters
    ----------
    variants
        Name -> zero-argument callable doing one unit of work.
    repeats
        Timed rounds (``>= 1``); each round calls every variant once.
    warmup
        Untimed calls of each variant first (lazy init, allocator and cache warm-up).
    device
        Synchronized before and after each call (CUDA); CPU if omitted.
    reference
        Variant whose per-round time the others are divided by (``ratio``); none if omitted.

    Returns
    -------
    dict
        Per variant: wall-clock ``median_s``, ``min_s``, ``max_s``; ``cpu_median_s``, the
        median CPU time of this process over the call (all its threads: on a machine shared
        with other work it is what the call consumed, not what it waited); with a
        ``reference``, the median per-round wall-clock ``ratio``, its ``ratio_min`` and
        ``ratio_max``, and ``cpu_ratio``, the same for CPU time.

    """
    if repeats < 1:
        raise ValueError(f"repeats must be >= 1, got {repeats}")
    dev = device or torch.device("cpu")
    names = list(variants)
    for _ in range(warmup):
        for name in names:
            variants[name]()
    sync(dev)
    times: dict[str, list[float]] = {name: [] for name in names}
    cpu: dict[str, list[float]] = {name: [] for name in names}
    for i in range(repeats):
        shift = i % len(names)
        for name in names[shift:] + names[:shift]:
            sync(dev)
            start, start_cpu = time.perf_counter(), time.process_time()
            variants[name]()
            sync(dev)
            times[name].append(time.perf_counter() - start)
            cpu[name].append(time.process_time() - start_cpu)
    out: dict[str, dict[str, float]] = {}
    for name in names:
        t = times[name]
        stats = {
            "median_s": statistics.median(t),
            "min_s": min(t),
            "max_s": max(t),
            "cpu_median_s": statistics.median(cpu[name]),
        }
        if reference is not None:
            ratios = [a / b for a, b in zip(t, times[reference], strict=True)]
            cpu_ratios = [a / max(b, 1e-9) for a, b in zip(cpu[name], cpu[reference], strict=True)]
            stats.update(
                ratio=statistics.median(ratios),
                ratio_min=min(ratios),
                ratio_max=max(ratios),
                cpu_ratio=statistics.median(cpu_ratios),
            )
        out[name] = stats
    return out


def peak_memory_mb(fn: Callable[[], Any], device: torch.device) -> float:
    """Peak memory of one call of ``fn`` above what was allocated before it, in MiB.

    On CUDA this is ``torch.cuda.max_memory_allocated`` (reset before the call) minus the
    memory allocated at the start. On CPU torch has no allocator statistics, and neither
    ``tracemalloc`` (it sees only Python's allocator, not torch's) nor the process RSS high-water
    mark (monotone over the process, so it cannot separate variants) measures one call; so the
    call runs under ``torch.profiler`` with ``profile_memory=True`` and the peak is the maximum
    of the running sum of its allocation and free events in time order: the tensors torch
    allocates during the call (activations, saved tensors, gradients, workspace), not the
    parameters and inputs that exist before it.
    """
    if device.type == "cuda":
        sync(device)
        torch.cuda.reset_peak_memory_stats(device)
        base = torch.cuda.memory_allocated(device)
        fn()
        sync(device)
        return (torch.cuda.max_memory_allocated(device) - base) / 2**20
    from torch.profiler import ProfilerActivity, profile

    # Kineto prints a line on stderr at each profiler start and stop; read at its first use.
    os.environ.setdefault("KINETO_LOG_LEVEL", "99")
    with profile(activities=[ProfilerActivity.CPU], profile_memory=True) as prof:
        fn()
    # Self (not inclusive) usage, so nested ops are not counted twice; "[memory]" events
    # are frees outside any op. Resolution is one op: a temporary an op allocates and frees
    # inside itself is not seen.
    events = sorted(
        (e.time_range.start, e.self_cpu_memory_usage)
        for e in prof.events()
        if e.self_cpu_memory_usage
    )
    running = peak = 0
    for _, delta in events:
        running += delta
        peak = max(peak, running)
    return peak / 2**20


def memory_note(device: torch.device) -> str:
    """What the ``*_peak_mb`` fields measure on ``device`` (for a result's config)."""
    if device.type == "cuda":
        return "peak_mb: torch.cuda.max_memory_allocated during one call, above the baseline"
    return (
        "peak_mb: torch.profiler (profile_memory) running sum of torch's allocations during one "
        "call, op resolution, above the baseline (not RSS, not tracemalloc)"
    )


def environment(device: torch.device) -> dict[str, Any]:
    """The machine and library facts a benchmark's numbers depend on."""
    env: dict[str, Any] = {
        "device": str(device),
        "torch": torch.__version__,
        "torch_threads": torch.get_num_threads(),
        "python": platform.python_version(),
        "cpu": _cpu_model(),
    }
    if device.type == "cuda":
        env["gpu"] = torch.cuda.get_device_name(device)
    return env


def _cpu_model() -> str:
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"
