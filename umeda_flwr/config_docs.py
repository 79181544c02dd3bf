"""The run-config reference page, ``docs/configuration.md``, generated from the code.

:data:`KEY_HELP` holds a one-line description of every key that
:func:`umeda_flwr.config.run_config_keys` returns, and :func:`render` builds the page from
it and from the defaults of :class:`umeda_flwr.config.UmedaConfig`, so the page cannot drift
from the code (``tests/test_docs.py`` checks both).

``python -m umeda_flwr.config_docs`` prints the page; ``--write`` writes it to
``docs/configuration.md``.
"""

from __future__ import annotations

import argparse
import textwrap
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from umeda_flwr.config import UmedaConfig, run_config_keys

# The page this module generates, relative to the repository root.
DOCS_PATH = Path(__file__).resolve().parent.parent / "docs" / "configuration.md"

KEY_HELP: dict[str, str] = {
    # Top-level keys.
    "num-server-rounds": "federated rounds",
    "strategy": (
        "registry name (`umeda`, `fedavg`, `fedprox`, `fedadam`, `fedyogi`, `fedavgm`, "
        "`fedmedian`, `scaffold`, `local`, `centralized`, `dp-fedavg`, `umeda-no-sglt`, "
        "`umeda-no-diffgno`, `umeda-no-spdp`) "
        "or `package.module:Name` (see [strategies.md](strategies.md))"
    ),
    "fraction-train": (
        "share of nodes sampled for training per round (reproducibly: the same `seed` samples "
        "the same partitions, see [reliability.md](reliability.md))"
    ),
    "fraction-evaluate": "share of nodes sampled for federated evaluation per round",
    "evaluate-every": (
        "the clients evaluate the global model on their own held-out splits (the `fed_*` "
        "metrics) every this many rounds and in the last; the server scores the global "
        "held-out set every round"
    ),
    "min-available-nodes": "nodes to wait for before round 1",
    "local-steps": "AdamW steps per client per round",
    "batch-size": "local mini-batch size",
    "lr": "AdamW learning rate",
    "lr-schedule": (
        "`late-cosine`: the clients train at `lr`, then over the last quarter of the rounds "
        "their lr decays on a cosine to 0.05 x `lr` in the last round; `constant`: `lr` in "
        "every round; `cosine`: the decay from `lr` in round 1 to 0.05 x `lr` over the whole "
        "run"
    ),
    "locator-lr-schedule": (
        "the same for the Wi-Fi locator, which trains at `locator-lr-scale` x `lr` (its "
        "cosine runs from 2 x `lr` to 0.1 x `lr` by default)"
    ),
    "locator-lr-scale": (
        "the Wi-Fi locator's lr over `lr`: 2 x 1.5e-3 keeps its peak at 3e-3, what it was "
        "measured at (3 x 1e-3 before issue 37)"
    ),
    "weight-decay": "AdamW weight decay",
    "single-view": (
        "probability that a multi-sensor training sample is shown through one of its streams "
        "only (modality dropout)"
    ),
    "logit-adjustment": (
        "add the log of a client's own label shares to the action logits in its loss "
        "(balanced softmax), against label skew; see [model.md](model.md)"
    ),
    "action-loss-weight": (
        "weight of the action cross-entropy in the clients' loss (root-relative pose 100, "
        "location 1)"
    ),
    "seed": "model init, data, sampling",
    "output-dir": "results folder",
    "run-name": "name of the run folder; empty = date-time-strategy",
    "dataset": (
        "`synthetic` (the embedded simulator), `mmfi` (see [mmfi.md](mmfi.md) for its keys) "
        "or `reli11d` (RELI11D's pickles, see [reli11d.md](reli11d.md))"
    ),
    "mmfi-root": "root of the MM-Fi tree (the folder with `E01`..)",
    "reli11d-root": "folder of RELI11D pickles (`test*.pkl` test, every other `*.pkl` trains)",
    "resume": (
        "run folder (holding a `checkpoint.pt`) to continue, see [reliability.md](reliability.md)"
    ),
    "init-from": (
        "a `model.pt` (or a run folder holding one) the first round starts from instead of a "
        "fresh model, e.g. a public model for private fine-tuning (see [privacy.md](privacy.md))"
    ),
    "snapshot-every": (
        "keep the global model of rounds 0, N, 2N, ... in the run folder's `models/` (for "
        "`umeda analyze alignment` over rounds); 0 = only the final `model.pt`"
    ),
    "server-threads": (
        "torch threads of the ServerApp process (aggregation, global evaluation); 0 = torch's "
        "default"
    ),
    "poll-interval": (
        "seconds between two pulls of the ServerApp for outstanding replies (Flower's own "
        "grid waits 3 s); timing only, no result depends on it"
    ),
    "client-threads": (
        "torch threads of each ClientApp process; 0 = torch's default (in a simulation, what "
        "`client-resources-num-cpus` gives an actor)"
    ),
    # data.
    "data.samples-per-client": "mean samples per client before the Dirichlet split",
    "data.test-fraction": "held-out share of each client's data",
    "data.dirichlet-alpha": "action skew (smaller = more non-IID)",
    "data.client-types": "types cycled over partition ids, of `A`, `B`, `C`",
    "data.global-test-samples": (
        "server-side held-out set (unseen subjects, every scene of `data.scenes` and every "
        "sensor profile; 48 per scene and profile by default)"
    ),
    "data.scenes": (
        "simulator rooms the clients (cycled over consecutive groups) and the held-out set "
        "sit in, of `E01`..`E04`; train on some, score an unseen one with `umeda evaluate "
        "--scenes`"
    ),
    # reli11d.
    "reli11d.frame-stride": "keep every k-th frame of each 16-frame RELI11D clip",
    # mmfi.
    "mmfi.protocol": (
        "`protocol1` (14 daily actions), `protocol2` (13 rehabilitation), `protocol3` (all "
        "27); sets the action head size"
    ),
    "mmfi.split": (
        "`random` (the toolbox's: per action, 80 % of the 40 subjects train, the permutation "
        "of the k-th action seeded `seed + k`), `cross-subject` (S05, S10, .., S40 validate), "
        "`cross-scene` (E04 validates), `manual`"
    ),
    "mmfi.modalities": "streams to read, of `wifi-csi`, `lidar`, `mmwave`, `depth`",
    "mmfi.clients": (
        "`subject`: the training subjects dealt over the SuperNodes; `scene-sensor`: "
        "consecutive groups of `data.client-types` sit in a scene and share its frames by a "
        "Dirichlet(`data.dirichlet-alpha`) action split"
    ),
    "mmfi.split-file": (
        "TOML file of a `manual` split: `[train_dataset]` and `[val_dataset]`, each with "
        '`subjects = ["S01", ..]` and `actions = ["A02", ..]` (actions of the protocol)'
    ),
    "mmfi.frame-stride": (
        "keep every k-th usable frame of a sequence (neighbouring 10 Hz frames are nearly "
        "identical)"
    ),
    # baseline.
    "baseline.proximal-mu": "FedProx's proximal term mu (`strategy='fedprox'`)",
    "baseline.server-lr": "server learning rate eta of `fedadam` and `fedyogi`",
    "baseline.server-tau": "adaptivity tau of `fedadam` and `fedyogi`",
    "baseline.server-momentum": "FedAvgM's server momentum (`strategy='fedavgm'`, server lr 1)",
    # model.
    "model.d-model": "encoder width (divisible by `model.heads`)",
    "model.heads": "attention heads",
    "model.layers": "encoder layers",
    "model.features": "FAVOR+ random features per head",
    "model.attention": "`sglt`, `lat` (no gate) or `softmax` (exact, quadratic)",
    "model.gate": "`soft`, `hard`, `rank` or `none`",
    "model.tau": "gate threshold on `s_i/s_1`",
    "model.beta": "soft-gate temperature",
    "model.rank": "kept singular values for `gate='rank'` (<= head width; 0 = unused)",
    "model.feature-redraw": "FAVOR+ projection: `fixed` per run or `per-round`",
    "model.point-group": (
        "points of one height slice max-pooled into one token (1 = a token per point)"
    ),
    "model.point-tokens": (
        "at most this many tokens a cloud (fatter slices of a denser one; 0 = no cap)"
    ),
    # aggregation.
    "aggregation.kernel": (
        "kernel blocks by `diffgno`, `top-r-mean` (the weighted mean of the top-r spectral "
        "coefficients, no diffusion) or modality-aware `fedavg`"
    ),
    "aggregation.eta-s": "server step on the kernel consensus",
    "aggregation.residual": (
        "`drop` (paper: only the in-subspace consensus) or `fedavg` (add the mean "
        "out-of-subspace update)"
    ),
    "aggregation.robust": (
        "a Byzantine-robust rule in place of the mean: `none`, `trimmed-mean`, `median`, "
        "`krum`, `multi-krum` or `bulyan` (Flower's math; per group of keys over the clients "
        "that trained them, and on the kernels' spectral states; see "
        "[reliability.md](reliability.md))"
    ),
    "aggregation.hostile": (
        "`f`, the hostile clients a round's robust rule tolerates (Krum: `n >= 2f + 3`, "
        "Bulyan: `n >= 4f + 3`)"
    ),
    "aggregation.trim": "share of values `trimmed-mean` drops at each end of every coordinate",
    "aggregation.locator-momentum": (
        "server momentum (FedAvgM's, server lr 1) on the Wi-Fi locator's keys after the "
        "aggregate; 0 for none (see [model.md](model.md))"
    ),
    # diffusion.
    "diffusion.rank": "rank r of the spectral projection (<= `model.d-model`)",
    "diffusion.sigma-min": "VE-SDE schedule: smallest noise scale",
    "diffusion.sigma-max": "VE-SDE schedule: largest noise scale (> `diffusion.sigma-min`)",
    "diffusion.steps": "Euler-Maruyama steps of the reverse SDE",
    "diffusion.width": "score MLP width (2 hidden layers, sinusoidal time embedding)",
    "diffusion.finetune-steps": "DSM fine-tuning steps of the score model per round",
    "diffusion.lr": "learning rate of the score model's DSM fine-tuning",
    "diffusion.consensus": "`sample`, `mean-of-samples` or `denoise-mean`",
    "diffusion.num-samples": "for `consensus='mean-of-samples'`: samples averaged",
    "diffusion.denoise-t": (
        "for `consensus='denoise-mean'`: the states' mean is noised to this diffusion time "
        "(in (0, 1]) and run through the reverse SDE from it"
    ),
    # privacy.
    "privacy.mechanism": (
        "`spdp`, `isotropic` (local noise), `central`, `distributed` (noise on the sum) or "
        "`none` (see [privacy.md](privacy.md))"
    ),
    "privacy.epsilon": "per upload, or per client and run with `calibration='total'`",
    "privacy.delta": "per upload, or per client and run with `calibration='total'`",
    "privacy.clip": "clipping bound of the update",
    "privacy.kappa": "SP-DP null-space noise factor (>= 1)",
    "privacy.rank": "SP-DP signal-subspace rank (<= `model.d-model`)",
    "privacy.scope": "`all` (the whole upload) or `kernel` (the paper's scope)",
    "privacy.calibration": "`per-round` or `total`",
    "privacy.trainable": (
        "what clients train and upload: `all`, `heads` (each task head's readout layer) or "
        "`kernels+heads` (those and the SGLT kernel blocks)"
    ),
    "privacy.upload": (
        "what a reply holds of each SGLT kernel block: `full`, or `spectral`, its rank-r "
        "coefficients `U_r^T dM W_r` in the global kernel's top-r bases (r = "
        "`diffusion.rank`; what Diff-GNO aggregates); the clip and the noise apply to what "
        "is sent"
    ),
    "privacy.releases": (
        "uploads one client's `total` budget is planned for; 0 = `ceil(fraction-train x "
        "num-server-rounds)`, which random sampling exceeds for some clients (they refuse)"
    ),
    "privacy.test-seed": (
        "-1: noise from the OS's cryptographic source; N >= 0: reproducible noise"
    ),
    # validation.
    "validation.min-valid-replies": (
        "fewest valid train replies a round aggregates (<= `min-available-nodes`); with fewer "
        "the round keeps the previous global model"
    ),
    "validation.max-update-norm": (
        "flat bound on a reply's update norm; 0 = the clip + noise bound with DP, none without"
    ),
    "validation.max-relative-update": (
        "bound on the update norm of keys DP does not cover, times the global model's norm on "
        "them (0 = off)"
    ),
    "validation.norm-action": "`drop` an update beyond its bound, or `clip` it onto the bound",
    # attack.
    "attack.kind": (
        "hostile clients for robustness tests (clients/attack.py): `none`, `sign-flip`, "
        "`label-flip`, `free-rider` or `duplicate` (pairs send the same update)"
    ),
    "attack.clients": "how many partitions are hostile: those with the highest IDs",
    "attack.partitions": (
        'the hostile partition IDs instead of `attack.clients`, comma-separated (`"6,10,11"`: '
        "one each of A-wifi, B and C of 12 clients; not with `duplicate`)"
    ),
    "attack.scale": "`sign-flip` sends `-scale` times the honest update",
}

# Table sections in page order: (prefix, heading, one-line introduction). The empty prefix
# holds the keys without a dot.
SECTIONS: tuple[tuple[str, str, str], ...] = (
    ("", "Top-level keys", "The run, the strategy, local training and the output."),
    ("data.", "`data.`", "The embedded simulator's federation."),
    (
        "mmfi.",
        "`mmfi.`",
        "How a downloaded (or exported) MM-Fi tree is read and federated ([mmfi.md](mmfi.md)).",
    ),
    ("baseline.", "`baseline.`", "Settings of the baseline strategies."),
    ("model.", "`model.`", "The SGLT encoder and its heads."),
    (
        "aggregation.",
        "`aggregation.`",
        "How UmedaStrategy updates the kernel blocks, and the robust rules.",
    ),
    ("diffusion.", "`diffusion.`", "Diff-GNO's spectral projection and score model."),
    (
        "privacy.",
        "`privacy.`",
        "Client-side differential privacy of the upload ([privacy.md](privacy.md)).",
    ),
    (
        "validation.",
        "`validation.`",
        "Which client replies the server aggregates ([reliability.md](reliability.md)).",
    ),
    (
        "attack.",
        "`attack.`",
        "Hostile clients, for robustness tests of `aggregation.robust` "
        "([reliability.md](reliability.md)).",
    ),
)

_INTRO = (
    "Every key below can be set in `[tool.flwr.app.config]` in `pyproject.toml` (the "
    "defaults), in a flat TOML file passed as `flwr run . --run-config FILE.toml`, or on the "
    'command line as `flwr run . --run-config "key=value key2=value2"` (strings in single '
    "quotes: `strategy='fedavg'`). Every key is validated before round 1; a bad value or an "
    "unknown key stops the run with a message naming the key. The paper-size model is "
    "`model.d-model=256 model.heads=8 model.features=256`."
)


def format_default(value: Any) -> str:
    """Write one default value as TOML would: strings quoted, floats as Python's ``repr``.

    Parameters
    ----------
    value
        A value of :meth:`UmedaConfig.to_run_config`.

    Returns
    -------
    str
        ``"umeda"`` for a string, ``true``/``false`` for a bool, ``repr`` otherwise.

    """
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        escaped = value.replace("\\", "\\\\").replace('"', '\\"')
        return f'"{escaped}"'
    return repr(value)


def _section_of(key: str) -> str:
    return key.split(".", 1)[0] + "." if "." in key else ""


def _cell(text: str) -> str:
    return text.replace("|", "\\|")


def render() -> str:
    """Build the markdown text of ``docs/configuration.md``.

    Returns
    -------
    str
        A title, how to set keys, then one table per section of ``| key | default |
        description |`` rows, in the order of :meth:`UmedaConfig.to_run_config`.

    Raises
    ------
    KeyError
        If a run-config key has no entry in :data:`KEY_HELP`.

    """
    defaults = UmedaConfig().to_run_config()
    keys = run_config_keys()
    missing = sorted(set(keys) - set(KEY_HELP))
    if missing:
        raise KeyError(f"KEY_HELP has no description for {missing}")
    ordered = [k for k in defaults if k in set(keys)]
    known = [prefix for prefix, _, _ in SECTIONS]
    extra = sorted({_section_of(k) for k in ordered} - set(known))
    sections = list(SECTIONS) + [(p, f"`{p}`", "") for p in extra]

    lines = [
        "# Run configuration",
        "",
        "<!-- Generated from umeda_flwr/config_docs.py by",
        "     `python -m umeda_flwr.config_docs --write`; do not edit by hand. -->",
        "",
        *textwrap.wrap(_INTRO, width=92, break_long_words=False, break_on_hyphens=False),
    ]
    for prefix, heading, intro in sections:
        rows = [k for k in ordered if _section_of(k) == prefix]
        if not rows:
            continue
        lines += ["", f"## {heading}", ""]
        if intro:
            lines += [intro, ""]
        lines += ["| key | default | description |", "| --- | --- | --- |"]
        for key in rows:
            default = _cell(format_default(defaults[key]))
            lines.append(f"| `{key}` | `{default}` | {_cell(KEY_HELP[key])} |")
    return "\n".join(lines) + "\n"


def main(argv: Sequence[str] | None = None) -> int:
    """Print the page, or write it to ``docs/configuration.md`` with ``--write``.

    Parameters
    ----------
    argv
        Command-line arguments (default ``sys.argv[1:]``).

    Returns
    -------
    int
        The exit code, 0.

    """
    parser = argparse.ArgumentParser(
        prog="python -m umeda_flwr.config_docs", description=__doc__.splitlines()[0]
    )
    parser.add_argument(
        "--write", action="store_true", help=f"write the page to {DOCS_PATH} instead of printing"
    )
    args = parser.parse_args(argv)
    text = render()
    if args.write:
        DOCS_PATH.write_text(text, encoding="utf-8")
        print(f"wrote {DOCS_PATH}")
    else:
        print(text, end="")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
