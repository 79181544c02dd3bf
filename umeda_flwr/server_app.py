"""ServerApp: build the model and strategy from the run config, run, save the results."""

from __future__ import annotations

import math
import time
from collections.abc import Mapping
from dataclasses import dataclass
from logging import INFO, WARNING
from pathlib import Path
from typing import Any

import torch
from flwr.app import ArrayRecord, ConfigRecord, Context, MetricRecord
from flwr.common import log
from flwr.serverapp import Grid, ServerApp
from flwr.serverapp.strategy import Strategy

from strategies import build_strategy
from strategies.run import RunStrategy
from strategies.validation import rules_from_config
from umeda_flwr import polling
from umeda_flwr.checkpoint import (
    Checkpointer,
    check_resumable,
    load_checkpoint,
    log_resume,
    prior_releases_config,
    restore_strategy_state,
)
from umeda_flwr.config import SUM_MECHANISMS, ConfigError, UmedaConfig
from umeda_flwr.data.federation import load_global, num_actions, scene_priors, training_labels
from umeda_flwr.data.synthetic import SIMULATOR_VERSION
from umeda_flwr.evaluation import Estimates, HeldOut, Report, reference_scores, score
from umeda_flwr.evaluation import merge as merge_reports
from umeda_flwr.grid import PromptGrid
from umeda_flwr.metering import MeteredGrid, RoundLog, folder_mb, process_rss_mb
from umeda_flwr.nn.model import build_model, feature_seed, kernel_keys, trainable_keys
from umeda_flwr.privacy.accounting import exact_epsilon, run_calibration
from umeda_flwr.privacy.ledger import RunTally
from umeda_flwr.privacy.spdp import mean_noise_ratio, scope_warning
from umeda_flwr.results import RunRecorder, create_run_dir
from umeda_flwr.sampling import PartitionOrderedGrid, query_partitions
from umeda_flwr.threads import use_threads
from umeda_flwr.training import predict, to_tensors
from umeda_flwr.upload import numpy_state, run_layout

app = ServerApp()
GLOBAL_METRICS = ("mpjpe_mm", "rr_mpjpe_mm", "pa_mpjpe_mm", "top1", "loc_rmse_cm")
PRIVACY_TOTALS = ("epsilon", "epsilon_median", "released_clients")


@app.main()
def main(grid: Grid, context: Context) -> None:
    """Run ``num-server-rounds`` rounds of the configured strategy and save everything."""
    cfg = UmedaConfig.from_run_config(context.run_config)
    use_threads(cfg.server_threads)
    grid = PromptGrid(grid, interval=cfg.poll_interval)  # not Flower's 3 s between pulls
    polling.install()  # the simulation engine's per-node scan of every message (in-process)
    strategy = build_strategy(cfg)
    model = build_model(cfg.model, num_actions=num_actions(cfg), seed=cfg.seed)
    initial = cfg.check_init_from()
    if initial is not None:
        load_initial_model(model, initial)
    state = model.state_dict()
    run = RunStart.open(cfg, strategy, ArrayRecord(state))
    nodes_at_start = len(list(grid.get_node_ids()))
    # Which partition each node holds: the order of sampled rounds, and the name of a node
    # whose reply is dropped before it ever said (e.g. one that crashes in round 1).
    partitions = query_partitions(grid)
    clients = max(int(nodes_at_start * cfg.fraction_train), 1)
    log_privacy(cfg, noised_dims(cfg, model), clients)
    round_log = RoundLog()
    evaluator = GlobalEvaluator(cfg, run.recorder, round_log)
    # The references from every client's training labels, so each round's line reads its
    # pose and action against the mean pose and the majority class.
    evaluator.reference_report = evaluator.references(nodes_at_start)
    layout = run_layout(cfg, model)
    reference = state if layout is None else layout.reference(numpy_state(state))
    rules = rules_from_config(cfg, reference, kernel_keys(state))
    tally = run_tally(cfg, run.recorder.rounds)
    result = RunStrategy(
        strategy,
        num_rounds=cfg.num_server_rounds,
        rules=rules,
        seed=cfg.seed,
        evaluate_every=cfg.evaluate_every,
        offset=run.done,
        round_log=round_log,
        partitions=partitions,
        tally=tally,
        ledger_run=run.recorder.run_dir.name,
    ).start(
        grid=metered_grid(grid, cfg, round_log, partitions),
        initial_arrays=run.initial,
        num_rounds=cfg.num_server_rounds - run.done,
        train_config=run.train_config,
        evaluate_config=ConfigRecord(),
        evaluate_fn=run.checkpointer(evaluator, strategy),
    )
    # Nodes that died during the run are offline now but still count as partitions.
    num_partitions = max(nodes_at_start, len(list(grid.get_node_ids())))
    references = evaluator.reference_report
    if num_partitions != nodes_at_start:
        references = evaluator.references(num_partitions)
    final = final_results(cfg, run.recorder, references, num_partitions)
    # A run in which no round aggregated anything still ends with a loadable model.
    arrays = result.arrays if len(result.arrays) else run.initial
    run.recorder.finish(final, arrays.to_torch_state_dict())
    log_done(final, run.recorder.run_dir)


@dataclass
class RunStart:
    """Where a run starts: a new folder, or the folder and checkpoint of a resumed run."""

    cfg: UmedaConfig
    recorder: RunRecorder
    initial: ArrayRecord
    train_config: ConfigRecord
    done: int = 0

    @classmethod
    def open(cls, cfg: UmedaConfig, strategy: Strategy, initial: ArrayRecord) -> RunStart:
        """A new run folder, or (``resume``) the checkpoint's state restored into ``strategy``."""
        resume_from = cfg.check_resume()
        if resume_from is None:
            stem = time.strftime("%Y%m%d-%H%M%S-") + cfg.strategy.replace(":", "-")
            run_dir = create_run_dir(cfg.output_dir, cfg.run_name, stem.replace(".", "-"))
            recorder = RunRecorder(run_dir, cfg.to_run_config())
            log(INFO, "UMEDA run folder: %s", recorder.run_dir)
            return cls(cfg, recorder, initial, ConfigRecord())
        checkpoint = load_checkpoint(resume_from)
        check_resumable(checkpoint, cfg)
        run_dir = resume_from.parent.resolve()
        recorder = RunRecorder(run_dir, cfg.to_run_config())
        log(INFO, "UMEDA run folder: %s", recorder.run_dir)
        log_resume(checkpoint, cfg, run_dir)
        restore_strategy_state(strategy, checkpoint.strategy_state)
        recorder.rounds = list(checkpoint.rounds)
        recorder.started -= checkpoint.elapsed_s
        train_config = ConfigRecord(prior_releases_config(checkpoint.releases))
        initial = ArrayRecord(checkpoint.arrays)
        return cls(cfg, recorder, initial, train_config, checkpoint.server_round)

    def checkpointer(self, evaluator: GlobalEvaluator, strategy: Strategy) -> Checkpointer:
        """The ``evaluate_fn``: evaluate the global model, then checkpoint the round."""
        return Checkpointer(
            evaluator,
            run_dir=self.recorder.run_dir,
            strategy=strategy,
            rounds=lambda: self.recorder.rounds,
            elapsed=self.recorder.elapsed,
            config=self.cfg.to_run_config(),
            offset=self.done,
            snapshot_every=self.cfg.snapshot_every,
        )


def run_tally(cfg: UmedaConfig, rounds: list[dict[str, Any]]) -> RunTally | None:
    """The server's privacy tally under DP (restored from a resumed run's rounds), else None."""
    p = cfg.privacy
    if p.mechanism == "none":
        return None
    tally = RunTally(p.mechanism, run_calibration(cfg).noise_multiplier, p.delta)
    tally.restore(rounds)
    return tally


def metered_grid(
    grid: Grid,
    cfg: UmedaConfig,
    round_log: RoundLog,
    partitions: Mapping[int, int] | None = None,
) -> Grid:
    """``grid`` counting bytes into ``round_log``; in partition order when rounds sample.

    ``partitions`` (node ID -> partition ID) is queried from the nodes if not given.
    """
    metered: Grid = MeteredGrid(grid, round_log)
    if cfg.samples_clients():
        # Sampled rounds train a subset: make which one a function of the seed (sampling.py).
        if partitions is None:
            partitions = query_partitions(grid)
        metered = PartitionOrderedGrid(metered, partitions)
    return metered


def final_results(
    cfg: UmedaConfig, recorder: RunRecorder, references: Report, num_partitions: int
) -> dict[str, Any]:
    """The last round's scores, overall and per profile, with both references beside them."""
    last = recorder.rounds[-1]
    report = merge_reports({"profiles": last.get("profiles", {})}, references)
    return {
        **{k: last[k] for k in GLOBAL_METRICS},
        **{k: v for k, v in last.items() if k.startswith("fed_")},
        # Under DP: the worst and the median epsilon over every client that released.
        **{k: last[k] for k in PRIVACY_TOTALS if last.get(k) is not None},
        **report["overall"],
        "profiles": report["profiles"],
        "rounds": cfg.num_server_rounds,
        "num_partitions": num_partitions,
        **({"simulator": SIMULATOR_VERSION} if cfg.dataset == "synthetic" else {}),
        "wall_s": recorder.elapsed(),
    }


def log_done(final: dict[str, Any], run_dir: Path) -> None:
    """The run's last line: the three tasks next to both references, and the folder."""
    log(
        INFO,
        "UMEDA done in %.1f s: MPJPE %.1f mm (mean predictor %.1f, per-scene mean %.1f), "
        "root-relative %.1f and PA %.1f mm (mean pose %.1f and %.1f), top-1 %.1f %% "
        "(majority class %.1f), loc RMSE %.1f cm (mean predictor %.1f, per-scene mean %.1f). "
        "Results: %s",
        final["wall_s"],
        final["mpjpe_mm"],
        final["mean_predictor_mpjpe_mm"],
        final["scene_mean_predictor_mpjpe_mm"],
        final["rr_mpjpe_mm"],
        final["pa_mpjpe_mm"],
        final["mean_pose_rr_mpjpe_mm"],
        final["mean_pose_pa_mpjpe_mm"],
        final["top1"],
        final["majority_top1"],
        final["loc_rmse_cm"],
        final["mean_predictor_loc_rmse_cm"],
        final["scene_mean_predictor_loc_rmse_cm"],
        run_dir,
    )
    if final.get("epsilon") is not None:
        log(
            INFO,
            "Privacy: epsilon %.3g for the worst of the %d clients that released (median %.3g)",
            final["epsilon"],
            final["released_clients"],
            final["epsilon_median"],
        )


def load_initial_model(model: torch.nn.Module, path: Path) -> None:
    """Load ``init-from``'s weights into ``model``; ConfigError if they do not fit it."""
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:  # a truncated or foreign file: say which and why
        raise ConfigError("init-from", f"cannot read {str(path)!r}: {err}") from err
    if not isinstance(state, dict) or not all(isinstance(v, torch.Tensor) for v in state.values()):
        raise ConfigError("init-from", f"{str(path)!r} is not a state dict of tensors")
    own = model.state_dict()
    missing = sorted(set(own) - set(state))
    unexpected = sorted(set(state) - set(own))
    shapes = [k for k in own if k in state and state[k].shape != own[k].shape]
    if missing or unexpected or shapes:
        raise ConfigError(
            "init-from",
            f"{str(path)!r} does not fit this run's model (model.* keys): missing "
            f"{missing[:3]}, unexpected {unexpected[:3]}, other shapes {shapes[:3]}",
        )
    model.load_state_dict(state)
    log(INFO, "Initial global model from %s", path)


def noised_dims(cfg: UmedaConfig, model: torch.nn.Module) -> int:
    """Coordinates a client noises at most: what it trains, or its kernel blocks (scope kernel).

    A spectral upload sends each kernel block as ``diffusion.rank ** 2`` coefficients.
    """
    named = dict(model.named_parameters())
    keys = trainable_keys(model, cfg.privacy.trainable)
    kernels = set(kernel_keys(keys))
    if cfg.privacy.scope == "kernel":
        keys = list(kernels)
    spectral = kernels if cfg.privacy.upload == "spectral" else set()
    return sum(cfg.diffusion.rank**2 if k in spectral else named[k].numel() for k in keys)


def log_privacy(cfg: UmedaConfig, dims: int, clients: int) -> None:
    """Say what the clients' DP noise guarantees and what it does to the mean, before round 1.

    ``dims`` is how many coordinates a client noises, ``clients`` how many uploads a round
    averages; a noise on the mean larger than the clip is warned about (the run goes on).
    """
    p = cfg.privacy
    if p.mechanism == "none":
        log(WARNING, "privacy.mechanism='none': client updates are uploaded without DP")
        return
    calibration = run_calibration(cfg)
    observer = {
        "central": "whoever sees the models, the server being trusted",
        "distributed": "whoever sees only the sum or the models",
    }.get(p.mechanism, "the server")
    log(INFO, "Privacy (%s, scope %s): %s", p.mechanism, p.scope, calibration.summary(observer))
    log(
        INFO,
        "\tsigma_sig %.4g (noise multiplier %.4g); the paper's formula gives %.4g%s",
        calibration.sigma_sig,
        calibration.noise_multiplier,
        calibration.paper_sigma,
        "" if p.epsilon < 1 else ", which is not a valid bound for epsilon >= 1",
    )
    warning = scope_warning(p.scope)
    if warning:
        log(WARNING, "%s", warning)
    z = calibration.noise_multiplier
    on_sum = p.mechanism in SUM_MECHANISMS
    if p.mechanism == "distributed":
        log(
            WARNING,
            "privacy.mechanism='distributed' without secure aggregation (Flower's SecAgg+ "
            "runs only in its legacy workflow): the server sees each upload with noise "
            "multiplier %.4g (epsilon %.4g per upload at delta %g); the guarantee of "
            "multiplier %.4g holds against whoever sees only the aggregate or the model",
            z / math.sqrt(clients),
            exact_epsilon(noise_multiplier=z / math.sqrt(clients), releases=1, delta=p.delta),
            p.delta,
            z,
        )
    ratio = mean_noise_ratio(noise_multiplier=z, dims=dims, clients=clients, on_sum=on_sum)
    log(
        INFO,
        "\tnoise on the mean of %d uploads of %d noised coordinates: %.3g x the clip "
        "(noise multiplier x %s)",
        clients,
        dims,
        ratio,
        "sqrt(D) / K, one draw on the sum" if on_sum else "sqrt(D / K)",
    )
    if ratio > 1:
        needed = z * math.sqrt(dims) if on_sum else z**2 * dims
        log(
            WARNING,
            "The DP noise on each round's mean is %.3g x the clip, larger than any signal "
            "the mean can carry (<= 1 x the clip): each update is mostly noise and the model "
            "is unlikely to learn. With %s it takes about %s = %.3g clients a round, or "
            "fewer noised coordinates, or a larger epsilon (the run goes on).",
            ratio,
            "noise on the sum" if on_sum else "local noise",
            "K >= z sqrt(D)" if on_sum else "K >= z^2 D",
            needed,
        )


class GlobalEvaluator:
    """Server-side evaluation on the global held-out set; closes each round's record."""

    def __init__(self, cfg: UmedaConfig, recorder: RunRecorder, round_log: RoundLog) -> None:
        self.cfg = cfg
        self.recorder = recorder
        self.round_log = round_log
        self.groups = load_global(cfg)
        # Labels joined once, with each sensor profile's rows; the inputs stay per group
        # (they differ in sensors).
        self.held = HeldOut.from_groups(self.groups)
        self.tensors = [to_tensors(data) for _, data in self.groups]
        self.model = build_model(cfg.model, num_actions=num_actions(cfg), seed=cfg.seed)
        #: The references' report (:meth:`references`), shown beside each round's scores.
        self.reference_report: Report | None = None

    def __call__(self, server_round: int, arrays: ArrayRecord) -> MetricRecord:
        """Evaluate ``arrays``, log the round's lines and append it to the results."""
        self.model.load_state_dict(arrays.to_torch_state_dict())
        self.model.redraw_features(
            feature_seed(self.cfg.seed, self.cfg.model.feature_redraw, server_round)
        )
        report = self.evaluate()
        scores = {k: report["overall"][k] for k in GLOBAL_METRICS}
        entry: dict[str, Any] = {
            "round": server_round,
            **scores,
            "profiles": report["profiles"],
            **self.round_log.flush(),
        }
        entry["elapsed_s"] = self.recorder.elapsed()
        # What a long run must keep bounded: the server's memory and its run folder.
        entry["server_rss_mb"] = process_rss_mb()
        entry["run_dir_mb"] = folder_mb(self.recorder.run_dir)
        self.recorder.add_round(entry)
        rounds = self.cfg.num_server_rounds
        log(INFO, "%s", format_round(entry, rounds, self.reference_report))
        if entry["profiles"]:
            log(INFO, "%s", format_profiles(entry, rounds, self.reference_report))
        return MetricRecord(scores)

    def evaluate(self) -> Report:
        """Scores over the whole global set and per sensor profile (run per group)."""
        return score(self.held, Estimates.join([predict(self.model, t) for t in self.tensors]))

    def references(self, num_partitions: int) -> Report:
        """Every reference's scores (evaluation.py), from all clients' training labels."""
        labels = training_labels(self.cfg, num_partitions)
        return reference_scores(labels, self.held, scene_priors(self.cfg))


def format_round(entry: dict[str, Any], num_rounds: int, references: Report | None = None) -> str:
    """One progress line: loss, the three tasks (pose against the mean pose), traffic, time."""
    loss = entry.get("train_loss")
    ref = (references or {}).get("overall", {})
    return (
        f"[round {entry['round']}/{num_rounds}] "
        f"train loss {'-' if loss is None else f'{loss:.4f}'} | "
        f"MPJPE {entry['mpjpe_mm']:.1f} mm, root-rel. {entry['rr_mpjpe_mm']:.1f}"
        f"{_against(ref, 'mean_pose_rr_mpjpe_mm', ' (mean pose {:.1f})')}, "
        f"PA {entry['pa_mpjpe_mm']:.1f}{_against(ref, 'mean_pose_pa_mpjpe_mm', ' ({:.1f})')} | "
        f"top-1 {entry['top1']:.1f} %{_against(ref, 'majority_top1', ' (majority {:.1f})')} | "
        f"loc RMSE {entry['loc_rmse_cm']:.1f} cm | "
        f"up {entry['bytes_up'] / 1e6:.2f} MB down {entry['bytes_down'] / 1e6:.2f} MB | "
        f"aggregate {entry['aggregate_s'] * 1000:.1f} ms"
        + (
            ""
            if entry.get("epsilon") is None
            else f" | epsilon {entry['epsilon']:.2f} (worst client, cumulative"
            + (
                ""
                if entry.get("epsilon_median") is None
                else f"; median {entry['epsilon_median']:.2f} of "
                f"{entry['released_clients']} that released"
            )
            + ")"
        )
    )


def format_profiles(
    entry: dict[str, Any], num_rounds: int, references: Report | None = None
) -> str:
    """The round's second line: each sensor profile's scores.

    MPJPE, the pose against the mean pose (root-relative and PA, as ratios when the
    references are known), top-1 and loc RMSE.
    """
    parts = []
    for name, p in entry["profiles"].items():
        ref = (references or {}).get("profiles", {}).get(name, {})
        rr = _ratio(p["rr_mpjpe_mm"], ref.get("mean_pose_rr_mpjpe_mm"))
        pa = _ratio(p["pa_mpjpe_mm"], ref.get("mean_pose_pa_mpjpe_mm"))
        parts.append(
            f"{name} {p['mpjpe_mm']:.1f} / {rr} / {pa} / {p['top1']:.1f} / {p['loc_rmse_cm']:.1f}"
        )
    return (
        f"[round {entry['round']}/{num_rounds}] per profile, MPJPE mm / root-rel. / PA "
        f"({'x the mean pose' if references else 'mm'}) / top-1 % / loc RMSE cm: "
        + " | ".join(parts)
    )


def _against(reference: Mapping[str, Any], key: str, text: str) -> str:
    value = reference.get(key)
    return "" if value is None else text.format(value)


def _ratio(value: float, reference: float | None) -> str:
    """``value`` as a ratio to ``reference`` (``0.62x``), or in mm without one."""
    if reference is None or not reference:
        return f"{value:.1f}"
    return f"{value / reference:.2f}x"


__all__ = [
    "GlobalEvaluator",
    "RunStart",
    "app",
    "final_results",
    "format_profiles",
    "format_round",
    "main",
    "metered_grid",
]
