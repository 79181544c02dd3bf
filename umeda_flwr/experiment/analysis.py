"""An experiment's analyses: summary, sweeps, communication, missing streams, attacks.

Reads the runs' ``results.json`` records (``DIR/runs/*.json``) and writes ``summary.csv``
and the plots; the attack and alignment tables come from the reports kept in those
records (:mod:`umeda_flwr.experiment.probes`). Nothing here runs Flower.
"""

from __future__ import annotations

import csv
import json
import math
from collections.abc import Callable, Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from umeda_flwr.config import UmedaConfig
from umeda_flwr.experiment.spec import Experiment, ExperimentError, run_files

METRICS = ("mpjpe_mm", "top1", "loc_rmse_cm")
SUMMARY_COLUMNS = [
    "method",
    "strategy",
    "seeds",
    *[f"{m}_{s}" for m in METRICS for s in ("mean", "std")],
    "rr_mpjpe_mm_mean",
    "pa_mpjpe_mm_mean",
    "mean_pose_rr_mpjpe_mm",
    "mean_pose_pa_mpjpe_mm",
    "majority_top1",
    "fed_mpjpe_mm_mean",
    "fed_loc_rmse_cm_mean",
    "mean_predictor_mpjpe_mm",
    "mean_predictor_loc_rmse_cm",
    "privacy",
    "epsilon_spent",
    "bytes_total_mb_mean",
    "clients",
    "trained_per_round_mean",
    "aggregate_s_mean",
    "wall_s_mean",
    "evaluated_on",
]


def load_runs(out: Path, order: Iterable[str]) -> dict[str, list[dict[str, Any]]]:
    """Every stored run of ``out/runs``, by method (in ``order``), sorted by seed."""
    runs: dict[str, list[dict[str, Any]]] = {}
    for name in order:
        found = run_files(out, name)
        if found:
            runs[name] = [json.loads(path.read_text()) for _, path in found]
    return runs


def is_local(record: Mapping[str, Any]) -> bool:
    """True for the ``local`` baseline, whose global-set numbers are its clients' mean."""
    return "fed_global-mpjpe_mm" in record["final"]


def global_metrics(record: Mapping[str, Any]) -> dict[str, float]:
    """MPJPE, top-1, RMSE and PA-MPJPE of a run on the global held-out set.

    For ``local`` (no global model) the plain mean over clients of each client's own model
    on the global set; for every other method the final global model.
    """
    final = record["final"]
    prefix = "fed_global-" if is_local(record) else ""
    return {k: float(final[prefix + k]) for k in (*METRICS, "pa_mpjpe_mm")}


def privacy_label(config: Mapping[str, Any]) -> str:
    """One phrase saying what a run's privacy is, e.g. ``spdp eps=2 per-round scope=all``."""
    mechanism = config.get("privacy.mechanism", "none")
    if mechanism == "none":
        return "none"
    return (
        f"{mechanism} eps={config['privacy.epsilon']:g} delta={config['privacy.delta']:g} "
        f"{config['privacy.calibration']} scope={config['privacy.scope']} "
        f"clip={config['privacy.clip']:g}"
        + (f" kappa={config['privacy.kappa']:g}" if mechanism == "spdp" else "")
    )


def _mean_std(values: Sequence[float]) -> tuple[float, float]:
    """Mean and sample standard deviation (0 for a single value)."""
    arr = np.asarray(values, dtype=float)
    return float(arr.mean()), float(arr.std(ddof=1)) if len(arr) > 1 else 0.0


def summarize(
    experiment: Experiment, runs: Mapping[str, list[dict[str, Any]]]
) -> list[dict[str, Any]]:
    """One summary row per method that has runs (mean and std over its seeds)."""
    rows = []
    for name, records in runs.items():
        config = records[0]["config"]
        scores = [global_metrics(r) for r in records]
        row: dict[str, Any] = {
            "method": name,
            "strategy": config.get("strategy", ""),
            "seeds": len(records),
        }
        for metric in METRICS:
            row[f"{metric}_mean"], row[f"{metric}_std"] = _mean_std([s[metric] for s in scores])
        row["pa_mpjpe_mm_mean"] = _mean_std([s["pa_mpjpe_mm"] for s in scores])[0]
        # The pose against the mean pose; runs made before these were recorded leave them empty.
        for key, column in (
            ("rr_mpjpe_mm", "rr_mpjpe_mm_mean"),
            ("mean_pose_rr_mpjpe_mm", "mean_pose_rr_mpjpe_mm"),
            ("mean_pose_pa_mpjpe_mm", "mean_pose_pa_mpjpe_mm"),
            ("majority_top1", "majority_top1"),
        ):
            values = [r["final"].get(key) for r in records]
            row[column] = "" if None in values else _mean_std([float(v) for v in values])[0]
        for key in ("fed_mpjpe_mm", "fed_loc_rmse_cm"):
            # Absent when the clients never evaluate (fraction-evaluate = 0): left empty.
            fed = [r["final"].get(key) for r in records]
            row[f"{key}_mean"] = "" if None in fed else _mean_std([float(v) for v in fed])[0]
        for key in ("mean_predictor_mpjpe_mm", "mean_predictor_loc_rmse_cm"):
            row[key] = _mean_std([float(r["final"][key]) for r in records])[0]
        row["privacy"] = privacy_label(config)
        spent = [r["rounds"][-1].get("epsilon") for r in records]
        row["epsilon_spent"] = "" if any(e is None for e in spent) else max(spent)
        row["bytes_total_mb_mean"] = _mean_std([total_bytes(r) / 1e6 for r in records])[0]
        row["clients"] = int(records[0]["final"]["num_partitions"])
        loads = [round_load(r) for r in records]
        row["trained_per_round_mean"] = _mean_std([trained for trained, _ in loads])[0]
        row["aggregate_s_mean"] = _mean_std([seconds for _, seconds in loads])[0]
        row["wall_s_mean"] = _mean_std([float(r["final"]["wall_s"]) for r in records])[0]
        row["evaluated_on"] = (
            "mean over clients of own model on global set"
            if is_local(records[0])
            else "global model on global set"
        )
        rows.append(row)
    return rows


def round_load(record: Mapping[str, Any]) -> tuple[float, float]:
    """A run's mean train replies aggregated per round, and mean seconds aggregating them.

    The seconds are the strategy's ``aggregate_train`` (Diff-GNO's fit, for UMEDA), the
    server's own compute in a round; the replies are its score model's samples.
    """
    rounds = [r for r in record["rounds"] if r["round"] >= 1]
    if not rounds:
        return math.nan, math.nan
    trained = [sum(c.get("phase") == "train" for c in r.get("clients", [])) for r in rounds]
    seconds = [float(r.get("aggregate_s") or 0.0) for r in rounds]
    return sum(trained) / len(rounds), sum(seconds) / len(rounds)


def total_bytes(record: Mapping[str, Any], upto_round: int | None = None) -> int:
    """Bytes up + down of a run over its rounds (up to and including ``upto_round``)."""
    return int(
        sum(
            (r.get("bytes_up") or 0) + (r.get("bytes_down") or 0)
            for r in record["rounds"]
            if upto_round is None or r["round"] <= upto_round
        )
    )


def write_summary(path: Path, rows: Sequence[Mapping[str, Any]]) -> None:
    """``summary.csv``: :data:`SUMMARY_COLUMNS`, one row per method, floats to 6 digits."""
    _write_csv(path, SUMMARY_COLUMNS, rows)


def _write_csv(path: Path, fields: Sequence[str], rows: Iterable[Mapping[str, Any]]) -> Path:
    """``fields`` of each row (blank where absent), floats to 6 significant digits."""
    with path.open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(fields))
        writer.writeheader()
        for row in rows:
            writer.writerow({k: _fmt(row.get(k, "")) for k in fields})
    return path


def _save_figure(fig: Any, path: Path) -> Path:
    import matplotlib.pyplot as plt

    fig.tight_layout()
    fig.savefig(path, dpi=100, bbox_inches="tight")
    plt.close(fig)
    return path


def _fmt(value: Any) -> Any:
    if isinstance(value, float):
        return f"{value:.6g}"
    return value


def write_analyses(
    experiment: Experiment,
    out: Path,
    runs: Mapping[str, list[dict[str, Any]]],
    rows: Sequence[Mapping[str, Any]],
    *,
    echo: Callable[[str], None] = print,
) -> list[Path]:
    """Plots and tables beyond the summary; the files written."""
    written = []
    methods = {m.name: m for m in experiment.methods}
    if any(methods[r["method"]].x is not None for r in rows):
        written.append(plot_sweep(experiment, rows, out / f"{experiment.name}.png"))
    if experiment.target_loc_rmse_cm is not None:
        written += write_comm(experiment, runs, out)
    if experiment.test_missing:
        written += write_missing(experiment, runs, out, echo=echo)
    if "membership" in experiment.analyses:
        written.append(write_membership(runs, out / "membership.csv"))
    if "invert" in experiment.analyses:
        written.append(write_inversion(runs, out / "inversion.csv"))
    if "alignment" in experiment.analyses:
        written += write_alignment(runs, out)
    if "transfer" in experiment.analyses:
        written.append(write_transfer(runs, out / "transfer.csv"))
    if experiment.reference is not None:
        written.append(write_paired(experiment, runs, out / "paired.csv"))
        if "transfer" in experiment.analyses:
            written.append(
                write_paired(
                    experiment, runs, out / "transfer-paired.csv", scores=transfer_target_scores
                )
            )
    return written


def sweep_lines(
    experiment: Experiment, rows: Sequence[Mapping[str, Any]]
) -> tuple[dict[str, list[tuple[float, Mapping[str, Any]]]], list[Mapping[str, Any]]]:
    """The summary rows of a sweep as its curves and its reference methods.

    Returns ``{series: [(x, row), ...]}`` (series by name, points by x) and the rows of the
    plain methods (no ``@x``), by name.
    """
    methods = {m.name: m for m in experiment.methods}
    series: dict[str, list[tuple[float, Mapping[str, Any]]]] = {}
    references = []
    for row in rows:
        m = methods[row["method"]]
        if m.x is None:
            references.append(row)
        else:
            series.setdefault(m.series, []).append((m.x, row))
    curves = {name: sorted(series[name], key=lambda p: p[0]) for name in sorted(series)}
    return curves, sorted(references, key=lambda r: r["method"])


def plot_sweep(experiment: Experiment, rows: Sequence[Mapping[str, Any]], path: Path) -> Path:
    """MPJPE and localization RMSE against the sweep value, one line per series.

    The experiment's plain methods (no ``@x`` in the name: a clip-only or no-DP run, say)
    are references and are drawn as dashed horizontal lines. One legend for both panels
    sits beside them, and every series has its own colour and marker, so that a frontier of
    twenty curves stays readable. The y axis is logarithmic when the values span more than
    a factor of 3 (a destroyed point beside ones that learn).
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.ticker import FuncFormatter

    series, references = sweep_lines(experiment, rows)
    colours = plt.get_cmap("tab20").colors
    markers = "osD^vP*Xh<>p"
    fig, axes = plt.subplots(1, 2, figsize=(12, 4.5))
    for ax, metric, label in zip(
        axes, ("mpjpe_mm", "loc_rmse_cm"), ("MPJPE (mm)", "loc RMSE (cm)"), strict=True
    ):
        values = []
        for i, (name, points) in enumerate(series.items()):
            ys = [p[1][f"{metric}_mean"] for p in points]
            es = [p[1][f"{metric}_std"] for p in points]
            values += ys
            ax.errorbar(
                [p[0] for p in points],
                ys,
                yerr=es,
                marker=markers[i % len(markers)],
                color=colours[i % len(colours)],
                capsize=3,
                label=name,
            )
        for i, row in enumerate(references):
            values.append(row[f"{metric}_mean"])
            ax.axhline(
                row[f"{metric}_mean"],
                color=str(0.15 + 0.5 * i / max(len(references), 1)),
                linestyle=("--", ":", "-.")[i % 3],
                linewidth=1.2,
                label=f"{row['method']} (reference)",
            )
        positive = [v for v in values if v > 0]
        if positive and max(positive) > 3 * min(positive):
            ax.set_yscale("log")
            plain = FuncFormatter(lambda v, _: f"{v:g}")
            ax.yaxis.set_major_formatter(plain)
            ax.yaxis.set_minor_formatter(plain)
        ax.set_xlabel(experiment.x_label or "sweep value")
        ax.set_ylabel(label)
        ax.grid(alpha=0.3, which="both")
    handles, labels = axes[0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="center left", bbox_to_anchor=(1.0, 0.5), fontsize="small")
    fig.suptitle(f"experiment {experiment.name} (global held-out set)")
    return _save_figure(fig, path)


def rounds_to_target(record: Mapping[str, Any], target_cm: float) -> int | None:
    """First round whose global localization RMSE is at most ``target_cm`` (None: never)."""
    key = "fed_global-loc_rmse_cm" if is_local(record) else "loc_rmse_cm"
    for entry in record["rounds"]:
        value = entry.get(key)
        if entry["round"] >= 1 and value is not None and value <= target_cm:
            return int(entry["round"])
    return None


def write_comm(
    experiment: Experiment, runs: Mapping[str, list[dict[str, Any]]], out: Path
) -> list[Path]:
    """``comm.csv`` (rounds and MB to the RMSE target, per seed) and ``comm.png`` (curves)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    target = float(experiment.target_loc_rmse_cm or 0)
    rows = []
    fig, ax = plt.subplots(figsize=(6, 4))
    for name, records in runs.items():
        for seed, record in enumerate(records):
            reached = rounds_to_target(record, target)
            rows.append(
                {
                    "method": name,
                    "seed": seed,
                    "target_loc_rmse_cm": target,
                    "rounds_to_target": "" if reached is None else reached,
                    "mb_to_target": "" if reached is None else total_bytes(record, reached) / 1e6,
                    "rounds_run": len(record["rounds"]) - 1,
                    "mb_per_round": total_bytes(record) / 1e6 / max(len(record["rounds"]) - 1, 1),
                    "final_loc_rmse_cm": global_metrics(record)["loc_rmse_cm"],
                }
            )
        first = records[0]
        rounds = [r for r in first["rounds"] if r["round"] >= 1]
        ax.plot(
            [total_bytes(first, r["round"]) / 1e6 for r in rounds],
            [r["loc_rmse_cm"] for r in rounds],
            marker=".",
            label=name,
        )
    ax.axhline(target, color="k", ls="--", lw=1, label=f"target {target:g} cm")
    ax.set_xlabel("cumulative traffic up + down (MB)")
    ax.set_ylabel("global loc RMSE (cm)")
    ax.grid(alpha=0.3)
    ax.legend()
    png = _save_figure(fig, out / "comm.png")
    fields = list(rows[0]) if rows else ["method"]
    return [_write_csv(out / "comm.csv", fields, rows), png]


def missing_modality_scores(
    record: Mapping[str, Any], rates: Sequence[float], *, seed: int
) -> list[dict[str, Any]]:
    """The run's final model on the global set with each stream dropped at each rate.

    One row per rate and profile (``overall`` first, then each sensor profile), with the
    server's own metrics (:func:`umeda_flwr.evaluation.score`), so rate 0 is the run's final
    score. Needs the run folder's ``model.pt`` (``experiment.run_dir`` of the record).
    Drops are drawn from a generator seeded with ``seed``, the same for every method.
    """
    import torch

    from umeda_flwr.data.federation import load_global, num_actions
    from umeda_flwr.evaluation import Estimates, HeldOut, score
    from umeda_flwr.nn.model import build_model, feature_seed
    from umeda_flwr.training import drop_modalities, predict, to_tensors

    if is_local(record):
        raise ExperimentError("the local baseline has no single model to re-evaluate")
    run_dir = Path(record.get("experiment", {}).get("run_dir", ""))
    weights = run_dir / "model.pt"
    if not weights.is_file():
        raise ExperimentError(f"no {weights}: rerun the method with --force to re-create it")
    cfg = UmedaConfig.from_run_config(record["config"])
    model = build_model(cfg.model, num_actions=num_actions(cfg), seed=cfg.seed)
    model.load_state_dict(torch.load(weights, map_location="cpu", weights_only=True))
    model.redraw_features(feature_seed(cfg.seed, cfg.model.feature_redraw, cfg.num_server_rounds))
    named = load_global(cfg)
    held = HeldOut.from_groups(named)
    groups = [to_tensors(data) for _, data in named]
    out = []
    for rate in rates:
        gen = torch.Generator().manual_seed(seed)
        dropped = [drop_modalities(g, rate, generator=gen) for g in groups]
        report = score(held, Estimates.join([predict(model, g) for g in dropped]))
        for profile, values in [("overall", report["overall"]), *report["profiles"].items()]:
            metrics = {k: v for k, v in values.items() if k != "n"}
            out.append({"rate": rate, "profile": profile, **metrics})
    return out


def write_missing(
    experiment: Experiment,
    runs: Mapping[str, list[dict[str, Any]]],
    out: Path,
    *,
    echo: Callable[[str], None] = print,
) -> list[Path]:
    """``missing.csv`` and ``missing.png``: metrics against the test-time drop rate."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = []
    degradation: dict[int, dict[str, dict[str, float]] | None] = {}  # by id() of the run
    for name, records in runs.items():
        for record in records:
            seed = int(record["config"]["seed"])
            try:
                scores = missing_modality_scores(record, experiment.test_missing, seed=seed)
            except ExperimentError as err:
                echo(f"missing: {name} seed {seed} skipped: {err}")
                continue
            rows += [{"method": name, "seed": seed, **s} for s in scores]
            degradation[id(record)] = missing_degradation(scores)
    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    for ax, metric, label in zip(
        axes, ("mpjpe_mm", "loc_rmse_cm"), ("MPJPE (mm)", "loc RMSE (cm)"), strict=True
    ):
        for name in runs:
            pts = [r for r in rows if r["method"] == name and r["profile"] == "overall"]
            rates = sorted({r["rate"] for r in pts})
            ax.plot(
                rates,
                [np.mean([r[metric] for r in pts if r["rate"] == q]) for q in rates],
                marker="o",
                label=name,
            )
        ax.set_xlabel("share of each sample's streams dropped at test time")
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
        ax.legend()
    png = _save_figure(fig, out / "missing.png")
    fields = ["method", "seed", "rate", "profile", "mpjpe_mm", "pa_mpjpe_mm", "top1", "loc_rmse_cm"]
    written = [_write_csv(out / "missing.csv", fields, rows), png]
    if experiment.reference is not None:
        written.append(
            write_paired(
                experiment,
                runs,
                out / "missing-paired.csv",
                scores=lambda record: degradation.get(id(record)),
            )
        )
    return written


def missing_degradation(
    scores: Sequence[Mapping[str, Any]],
) -> dict[str, dict[str, float]] | None:
    """How much each metric of one run changes from no stream dropped to the highest rate.

    ``scores`` are the run's rows of ``missing.csv`` (a ``rate``, a ``profile`` and the
    metrics each). Returns ``{profile: {metric: score at the top rate - score at rate 0}}``
    (``overall`` and each profile whose samples lose a stream; a single-sensor profile
    never does), the scores :func:`paired_rows` pairs in ``missing-paired.csv``: a method
    that loses less than the reference is ``better`` there. None without a rate-0 row and
    a higher one.
    """
    table: dict[str, dict[float, Mapping[str, Any]]] = {}
    for row in scores:
        table.setdefault(str(row.get("profile", "overall")), {})[float(row["rate"])] = row
    out = {}
    for profile, by_rate in table.items():
        top = max(by_rate)
        if 0.0 not in by_rate or top == 0.0:
            continue
        change = {m: float(by_rate[top][m]) - float(by_rate[0.0][m]) for m in PAIRED_METRICS}
        if profile == "overall" or any(change.values()):
            out[profile] = change
    return out or None


def _analyzed(
    runs: Mapping[str, list[dict[str, Any]]], name: str
) -> Iterable[tuple[str, Mapping[str, Any], dict[str, Any]]]:
    """(method, record, report) of every run that holds analysis ``name``."""
    from umeda_flwr.experiment.probes import analysis_of

    for method, records in runs.items():
        for record in records:
            report = analysis_of(record, name)
            if report is not None:
                yield method, record, report


def _run_columns(method: str, record: Mapping[str, Any]) -> dict[str, Any]:
    """Which run a row is of: method, seed, the run's privacy and its own final scores."""
    config = record["config"]
    mechanism = config.get("privacy.mechanism", "none")
    scores = global_metrics(record)
    return {
        "method": method,
        "seed": config["seed"],
        "run_mechanism": mechanism,
        "run_epsilon": "" if mechanism == "none" else config["privacy.epsilon"],
        "mpjpe_mm": scores["mpjpe_mm"],
        "top1": scores["top1"],
        "mean_predictor_mpjpe_mm": float(record["final"]["mean_predictor_mpjpe_mm"]),
    }


def write_membership(runs: Mapping[str, list[dict[str, Any]]], path: Path) -> Path:
    """``membership.csv``: the loss-threshold attack's AUC on each run's final model.

    One row per run: pooled AUC and advantage, the mean and worst client, each profile.
    """
    rows, profiles = [], set()
    for method, record, report in _analyzed(runs, "membership"):
        row = {
            **_run_columns(method, record),
            "auc": report["pooled"]["auc"],
            "advantage": report["pooled"]["advantage"],
            "mean_client_auc": report["mean_client_auc"],
            "max_client_advantage": report["max_client_advantage"],
        }
        for profile, scores in report["profiles"].items():
            row[f"auc_{profile}"] = scores["auc"]
            profiles.add(profile)
        rows.append(row)
    fields = [
        *_RUN_FIELDS,
        "auc",
        "advantage",
        "mean_client_auc",
        "max_client_advantage",
        *[f"auc_{p}" for p in sorted(profiles)],
    ]
    return _write_csv(path, fields, rows)


#: Which way is better for each paired metric: -1 lower (errors), +1 higher (top-1).
PAIRED_METRICS = {"mpjpe_mm": -1, "loc_rmse_cm": -1, "top1": 1}
#: The coverage of the paired interval.
PAIRED_LEVEL = 0.95


#: Differences inside this share of the reference's mean are no effect ("equivalent").
EQUIVALENCE_MARGIN = 0.01


def paired_difference(
    differences: Sequence[float], better: int, *, margin: float = 0.0
) -> dict[str, Any]:
    """Mean, ``PAIRED_LEVEL`` t-interval and verdict of per-seed differences (method - ref).

    The verdict is the rule of docs/results.md, given the metric's direction ``better``
    (-1: lower is better): ``equivalent`` when the whole interval lies inside ``[-margin,
    margin]`` (no effect at the benchmark's resolution, whatever its sign); else ``better``
    (or ``worse``) when it lies on that side of 0; ``not resolved`` otherwise, and always
    for a single seed.
    """
    from scipy import stats

    d = np.asarray(differences, dtype=np.float64)
    n = len(d)
    mean = float(d.mean())
    out: dict[str, Any] = {"n": n, "mean_diff": mean, "ci_low": "", "ci_high": ""}
    out["better_seeds"] = int((np.sign(d) == better).sum())
    verdict = "not resolved"
    if n >= 2:
        half = float(stats.t.ppf(0.5 + PAIRED_LEVEL / 2, n - 1) * d.std(ddof=1) / np.sqrt(n))
        low, high = mean - half, mean + half
        out["ci_low"], out["ci_high"] = low, high
        if -margin <= low and high <= margin:
            verdict = "equivalent"
        elif low > 0 or high < 0:
            verdict = "better" if np.sign(mean) == better else "worse"
    out["verdict"] = verdict
    return out


Scores = Callable[[Mapping[str, Any]], "Mapping[str, Mapping[str, float]] | None"]


def final_scores(record: Mapping[str, Any]) -> dict[str, Mapping[str, float]]:
    """A run's final scores on the global held-out set: ``overall`` and per profile."""
    out: dict[str, Mapping[str, float]] = {"overall": global_metrics(record)}
    if not is_local(record):
        out.update(record["final"].get("profiles", {}))
    return out


def transfer_target_scores(record: Mapping[str, Any]) -> dict[str, Mapping[str, float]] | None:
    """A run's scores in the [transfer] table's unseen rooms (None before the analysis)."""
    from umeda_flwr.experiment.probes import analysis_of

    report = analysis_of(record, "transfer")
    if report is None:
        return None
    return {"overall": report["target"]["overall"], **report["target"]["profiles"]}


def paired_rows(
    experiment: Experiment,
    runs: Mapping[str, list[dict[str, Any]]],
    *,
    scores: Scores = final_scores,
) -> list[dict[str, Any]]:
    """Every method against the experiment's reference, seed by seed, per metric and profile.

    ``scores`` gives a run's scores per profile (default its final ones on the global set;
    None leaves the run out). Only seeds both have are paired. One row per (method,
    metric, profile); ``profile`` is ``overall`` or a sensor profile both runs were scored on.
    """
    rows = []
    for method, records in runs.items():
        partner = experiment.reference_of(method)
        if partner is None or partner not in runs:
            continue
        mine = {r["config"]["seed"]: scores(r) for r in records}
        theirs = {r["config"]["seed"]: scores(r) for r in runs[partner]}
        seeds = sorted(s for s in set(mine) & set(theirs) if mine[s] and theirs[s])
        if not seeds:
            continue
        profiles = [
            p for p in mine[seeds[0]] if all(p in t[s] for t in (mine, theirs) for s in seeds)
        ]
        for metric, better in PAIRED_METRICS.items():
            for profile in profiles:
                ref = [float(theirs[s][profile][metric]) for s in seeds]
                got = [float(mine[s][profile][metric]) for s in seeds]
                diffs = [g - r for g, r in zip(got, ref, strict=True)]
                rows.append(
                    {
                        "method": method,
                        "reference": partner,
                        "metric": metric,
                        "profile": profile,
                        "seeds": " ".join(str(s) for s in seeds),
                        "reference_mean": float(np.mean(ref)),
                        "method_mean": float(np.mean(got)),
                        "diffs": " ".join(f"{d:.6g}" for d in diffs),
                        **paired_difference(
                            diffs, better, margin=EQUIVALENCE_MARGIN * abs(float(np.mean(ref)))
                        ),
                    }
                )
    return rows


PAIRED_FIELDS = [
    "method",
    "reference",
    "metric",
    "profile",
    "seeds",
    "n",
    "reference_mean",
    "method_mean",
    "diffs",
    "mean_diff",
    "ci_low",
    "ci_high",
    "better_seeds",
    "verdict",
]


def write_paired(
    experiment: Experiment,
    runs: Mapping[str, list[dict[str, Any]]],
    path: Path,
    *,
    scores: Scores = final_scores,
) -> Path:
    """``paired.csv``: :func:`paired_rows`, the differences to the reference per seed."""
    return _write_csv(path, PAIRED_FIELDS, paired_rows(experiment, runs, scores=scores))


def write_transfer(runs: Mapping[str, list[dict[str, Any]]], path: Path) -> Path:
    """``transfer.csv``: each run scored in its own rooms (source) and in unseen ones (target).

    One row per run and profile (``overall`` first): MPJPE, loc RMSE and top-1 on both
    sets, the gap (target minus source) and the target's mean predictor (in a room no
    client saw, the per-scene mean falls back to it).
    """
    rows = []
    for method, record, report in _analyzed(runs, "transfer"):
        source, target = report["source"], report["target"]
        names = ["overall", *sorted(target["profiles"])]
        for profile in names:
            src = source["overall"] if profile == "overall" else source["profiles"].get(profile)
            tgt = target["overall"] if profile == "overall" else target["profiles"][profile]
            if src is None:
                continue
            rows.append(
                {
                    "method": method,
                    "seed": record["config"]["seed"],
                    "source_scenes": " ".join(source["scenes"]),
                    "target_scenes": " ".join(target["scenes"]),
                    "profile": profile,
                    "source_mpjpe_mm": src["mpjpe_mm"],
                    "target_mpjpe_mm": tgt["mpjpe_mm"],
                    "gap_mpjpe_mm": tgt["mpjpe_mm"] - src["mpjpe_mm"],
                    "source_loc_rmse_cm": src["loc_rmse_cm"],
                    "target_loc_rmse_cm": tgt["loc_rmse_cm"],
                    "source_top1": src["top1"],
                    "target_top1": tgt["top1"],
                    "source_mean_predictor_mpjpe_mm": src["mean_predictor_mpjpe_mm"],
                    "target_mean_predictor_mpjpe_mm": tgt["mean_predictor_mpjpe_mm"],
                    "target_mean_predictor_loc_rmse_cm": tgt["mean_predictor_loc_rmse_cm"],
                }
            )
    fields = [
        "method",
        "seed",
        "source_scenes",
        "target_scenes",
        "profile",
        "source_mpjpe_mm",
        "target_mpjpe_mm",
        "gap_mpjpe_mm",
        "source_loc_rmse_cm",
        "target_loc_rmse_cm",
        "source_top1",
        "target_top1",
        "source_mean_predictor_mpjpe_mm",
        "target_mean_predictor_mpjpe_mm",
        "target_mean_predictor_loc_rmse_cm",
    ]
    return _write_csv(path, fields, rows)


def write_inversion(runs: Mapping[str, list[dict[str, Any]]], path: Path) -> Path:
    """``inversion.csv``: per run, mechanism and stream, the attack against its trivial guesses.

    ``attack``, ``start`` (the attack's own starting frames) and ``mean`` (the public
    frames' mean) are means over the attacked clients; ``beats_start`` counts the clients
    where the attack did better than its start.
    """
    rows = []
    for method, record, report in _analyzed(runs, "invert"):
        epsilon = {r["mechanism"]: r["epsilon"] for r in report["reports"]}
        for mechanism, streams in report["summary"].items():
            for stream, score in streams.items():
                rows.append(
                    {
                        **_run_columns(method, record),
                        "mechanism": mechanism,
                        "epsilon": "" if epsilon.get(mechanism) is None else epsilon[mechanism],
                        "stream": stream,
                        **score,
                    }
                )
    fields = [
        *_RUN_FIELDS,
        "mechanism",
        "epsilon",
        "stream",
        "metric",
        "clients",
        "attack",
        "start",
        "mean",
        "beats_start",
    ]
    return _write_csv(path, fields, rows)


def write_alignment(runs: Mapping[str, list[dict[str, Any]]], out: Path) -> list[Path]:
    """``alignment.csv`` (MMD per run and kept round) and ``alignment.png`` (over rounds).

    The figure shows each method's mean over seeds of the mean pairwise MMD between
    clients, with the seeds' standard deviation as error bars.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows, curves = [], {}
    for method, record, report in _analyzed(runs, "alignment"):
        for entry in report["rounds"]:
            rows.append(
                {
                    **_run_columns(method, record),
                    "round": entry["round"],
                    "mean_pairwise": entry["mean_pairwise"],
                    "within_profile": entry["within_profile"],
                    "across_profile": entry["across_profile"],
                    "mmd_to_pooled_mean": float(np.mean(entry["mmd_to_pooled"])),
                }
            )
            curves.setdefault(method, {}).setdefault(entry["round"], []).append(
                entry["mean_pairwise"]
            )
    fig, ax = plt.subplots(figsize=(6.5, 4.2))
    for method, by_round in curves.items():
        x = sorted(by_round)
        stats = [_mean_std(by_round[r]) for r in x]
        ax.errorbar(
            x,
            [m for m, _ in stats],
            yerr=[s for _, s in stats],
            marker="o",
            capsize=3,
            label=f"{method} ({len(by_round[x[-1]])} seeds)",
        )
    ax.set_xlabel("round")
    ax.set_ylabel("MMD between clients (mean over pairs)")
    ax.set_title("cross-client discrepancy of the encoder's embeddings")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    png = _save_figure(fig, out / "alignment.png")
    fields = [
        *_RUN_FIELDS,
        "round",
        "mean_pairwise",
        "within_profile",
        "across_profile",
        "mmd_to_pooled_mean",
    ]
    return [_write_csv(out / "alignment.csv", fields, rows), png]


_RUN_FIELDS = [
    "method",
    "seed",
    "run_mechanism",
    "run_epsilon",
    "mpjpe_mm",
    "top1",
    "mean_predictor_mpjpe_mm",
]


__all__ = [
    "METRICS",
    "PAIRED_METRICS",
    "final_scores",
    "paired_difference",
    "paired_rows",
    "plot_sweep",
    "sweep_lines",
    "transfer_target_scores",
    "SUMMARY_COLUMNS",
    "global_metrics",
    "is_local",
    "load_runs",
    "privacy_label",
    "rounds_to_target",
    "summarize",
    "total_bytes",
    "write_alignment",
    "write_analyses",
    "write_inversion",
    "write_membership",
    "write_paired",
    "write_transfer",
    "write_summary",
]
