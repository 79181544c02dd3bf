"""Paper-style experiments: one ``flwr run`` per method (or sweep point) and seed.

An experiment ``NAME`` is the folder ``conf/NAME/``. Every ``*.toml`` in it whose name
does not start with ``_`` is one *method*: a flat run-config override file (keys as in
``[tool.flwr.app.config]``, Flower-baselines style; a top-level ``supernodes = K`` there
sets that method's number of clients). ``conf/NAME/_experiment.toml`` holds
the experiment's own settings (all optional)::

    base = ["../bench.toml"]   # override files applied before each method's, in order
    supernodes = 12            # simulated clients (--federation-config num-supernodes)
    seeds = 3                  # default --seeds
    x-label = "epsilon"        # sweep axis label; methods named "<series>@<x>.toml"
    target-loc-rmse-cm = 110   # comm: rounds and bytes until the global RMSE reaches it
    test-missing = [0.0, 0.5]  # missing: re-evaluate the final models with streams dropped
    [membership]               # attack or analyze every finished run's folder
    [invert]                   #   (umeda_flwr/experiment/probes.py); each table holds
    [alignment]                #   the command's options and ``methods``

Seed ``k`` sets ``seed = k`` and ``privacy.test-seed = k`` (reproducible DP noise), so
the same seed gives the same numbers on the same machine. Each run goes through
``flwr run <app> --run-config <resolved.toml>`` on a local simulation SuperLink with its
own ``FLWR_HOME`` and free ports (stopped when the experiment ends), writes its run folder
under ``DIR/flwr-outputs/`` and its ``results.json`` to ``DIR/runs/<method>-seed<k>.json``.
A run whose JSON is present is skipped (so an interrupted experiment resumes), and a run
with the very same resolved config found in a sibling experiment folder is reused.
``DIR/summary.csv`` has one row per method; sweeps also get plots.
"""

from umeda_flwr.experiment.analysis import (
    METRICS,
    SUMMARY_COLUMNS,
    global_metrics,
    privacy_label,
    rounds_to_target,
    summarize,
    total_bytes,
    write_summary,
)
from umeda_flwr.experiment.runner import FlowerRunner, packed_into_app, run_experiment
from umeda_flwr.experiment.spec import (
    Experiment,
    ExperimentError,
    Method,
    app_defaults,
    load_experiment,
    read_overrides,
    resolve,
)

__all__ = [
    "METRICS",
    "SUMMARY_COLUMNS",
    "Experiment",
    "ExperimentError",
    "FlowerRunner",
    "Method",
    "app_defaults",
    "global_metrics",
    "load_experiment",
    "packed_into_app",
    "privacy_label",
    "read_overrides",
    "resolve",
    "rounds_to_target",
    "run_experiment",
    "summarize",
    "total_bytes",
    "write_summary",
]
