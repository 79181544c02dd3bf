"""One frozen, validated view of Flower's run config.

Flower hands apps a flat ``run_config`` whose keys are kebab-case and whose nested tables are
flattened with dots (``model.d-model``). :meth:`UmedaConfig.from_run_config` parses it once
into frozen dataclasses, so the rest of the code never sees strings, and rejects a bad or
unknown key before round 1 with a message that names it.

A leaf: it parses and validates, imports nothing else of the project and builds no objects
(they are built where they are used, from these values); the modules that implement a key's
choices import the tuple of choices from here.
"""

from __future__ import annotations

import dataclasses
import math
import types
import typing
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

# The choices of the keys below; the modules that implement them import them from here.
CLIENT_TYPES = ("A", "B", "C")
# The simulator's rooms (umeda_flwr.data.sensors.scene.SCENE_NAMES).
SIM_SCENES = ("E01", "E02", "E03", "E04")
#: SGLT's spectral gate (nn/attention.py) and the attention kinds it is compared with.
GATE_MODES: tuple[str, ...] = ("soft", "hard", "rank", "none")
ATTENTION_KINDS: tuple[str, ...] = ("sglt", "lat", "softmax")
#: How UmedaStrategy updates the kernel blocks, and what it does with the residual.
KERNEL_AGGREGATIONS = ("diffgno", "top-r-mean", "fedavg")
RESIDUALS = ("drop", "fedavg")
#: What hostile clients do (clients/attack.py): flip their update's sign, train on flipped
#: action labels, send the global model back unchanged, or send the same update in pairs.
ATTACKS = ("none", "sign-flip", "label-flip", "free-rider", "duplicate")
#: Byzantine-robust replacements of the mean (strategies/robust.py).
ROBUST_RULES = ("none", "trimmed-mean", "median", "krum", "multi-krum", "bulyan")
#: Consensus rules of Diff-GNO (DESIGN 3.9).
CONSENSUS: tuple[str, ...] = ("sample", "mean-of-samples", "denoise-mean")
#: The DP mechanism, what it covers, and how its noise is calibrated. ``spdp`` and
#: ``isotropic`` are local noise (each client noises its own upload); ``central`` (the server
#: adds one draw to the clipped sum) and ``distributed`` (each of K clients adds 1/sqrt(K) of
#: it) put one mechanism's noise on the sum (docs/privacy.md).
LOCAL_MECHANISMS = ("spdp", "isotropic")
SUM_MECHANISMS = ("central", "distributed")
MECHANISMS = (*LOCAL_MECHANISMS, *SUM_MECHANISMS, "none")
SCOPES = ("all", "kernel")
#: What the clients train and upload (nn/model.py, ``trainable_keys``).
TRAINABLE = ("all", "heads", "kernels+heads")
#: What a reply holds of each SGLT kernel block (umeda_flwr/upload.py): the block, or its
#: rank-r spectral coefficients in the global kernel's bases (r = diffusion.rank).
UPLOADS = ("full", "spectral")
CALIBRATIONS = ("per-round", "total")

FEATURE_REDRAW = ("fixed", "per-round")
LR_SCHEDULES = ("cosine", "constant", "late-cosine")
# The cosine schedule's last rounds still train at this share of ``lr``.
LR_FLOOR = 0.05
# ``late-cosine`` keeps ``lr`` for the first rounds and runs the cosine over this last share.
LATE_DECAY_SHARE = 0.25
# The Wi-Fi locator (nn.tokenizers.CsiLocator) learns at this multiple of ``lr``, by default
# on the cosine schedule (``locator-lr-schedule``). Only the clients with Wi-Fi train it,
# each in one room. Measured in the in-process harness (seed 0, test seed 5;
# docs/model.md, rows h, j, l, m): 3x takes A-wifi from 80.2 to 75.3 cm; with
# everything at a constant lr it ends at 80.6 cm, while the encoder learns posture and
# action better at a constant lr than on the cosine schedule. Its peak stays 3e-3 since
# issue 37 raised ``lr`` to 1.5e-3 (``locator-lr-scale`` 2; 3 before, PREDATING_VALUES).
WIFI_LOCATOR_LR_SCALE = 2.0
NORM_ACTIONS = ("drop", "clip")
# The file a run folder's latest checkpoint lives in (umeda_flwr/checkpoint.py writes it).
CHECKPOINT_FILE = "checkpoint.pt"
# The final global model a run folder keeps (umeda_flwr/results.py writes it).
MODEL_FILE = "model.pt"
DATASETS = ("synthetic", "mmfi", "reli11d")
MMFI_PROTOCOLS = ("protocol1", "protocol2", "protocol3")
MMFI_SPLITS = ("random", "cross-subject", "cross-scene", "manual")
MMFI_CLIENTS = ("subject", "scene-sensor")
# The MM-Fi streams the model reads (the keypoint folders rgb/infra* are not model inputs).
MMFI_MODALITIES = ("wifi-csi", "lidar", "mmwave", "depth")


class ConfigError(ValueError):
    """A run-config value that cannot be used; the message names the key."""

    def __init__(self, key: str, message: str) -> None:
        super().__init__(f"run config '{key}': {message}")
        self.key = key


def _check(ok: bool, key: str, message: str) -> None:
    if not ok:
        raise ConfigError(key, message)


@dataclass(frozen=True)
class DataConfig:
    """The embedded simulator's federation (run-config prefix ``data.``)."""

    samples_per_client: int = 640
    test_fraction: float = 0.25
    dirichlet_alpha: float = 1.0
    client_types: str = "A,B,C"
    global_test_samples: int = 768
    scenes: str = ",".join(SIM_SCENES)

    def __post_init__(self) -> None:
        _check(self.samples_per_client >= 8, "data.samples-per-client", "must be >= 8")
        _check(0.0 < self.test_fraction < 1.0, "data.test-fraction", "must be in (0, 1)")
        _check(self.dirichlet_alpha > 0.0, "data.dirichlet-alpha", "must be > 0")
        _check(self.global_test_samples >= 1, "data.global-test-samples", "must be >= 1")
        _check(
            bool(self.types) and all(t in CLIENT_TYPES for t in self.types),
            "data.client-types",
            f"must be a comma-separated list of {CLIENT_TYPES}, got {self.client_types!r}",
        )
        names = self.scene_list
        _check(
            bool(names) and all(n in SIM_SCENES for n in names) and len(set(names)) == len(names),
            "data.scenes",
            f"must be a comma-separated list of distinct rooms of {SIM_SCENES}, got "
            f"{self.scenes!r}",
        )

    @property
    def types(self) -> tuple[str, ...]:
        """Client types cycled over partition ids, e.g. ``("A", "B", "C")``."""
        return tuple(t.strip() for t in self.client_types.split(",") if t.strip())

    @property
    def scene_list(self) -> tuple[str, ...]:
        """The simulator's rooms the clients and the global held-out set sit in, in order."""
        return tuple(n.strip() for n in self.scenes.split(",") if n.strip())


@dataclass(frozen=True)
class Reli11dConfig:
    """How a folder of RELI11D pickles is read (prefix ``reli11d.``).

    ``frame-stride`` keeps every k-th frame of each 16-frame clip (neighbouring LiDAR
    frames are nearly identical).
    """

    frame_stride: int = 1

    def __post_init__(self) -> None:
        _check(self.frame_stride >= 1, "reli11d.frame-stride", "must be >= 1")


@dataclass(frozen=True)
class MMFiConfig:
    """How a downloaded (or exported) MM-Fi tree is read and federated (prefix ``mmfi.``).

    ``protocol`` selects the actions (MM-Fi's protocol1 daily, protocol2 rehabilitation,
    protocol3 all); ``split`` how sequences are divided into train and test; ``clients``
    the natural federation (one client per subject, or per scene x sensor set);
    ``split-file`` the TOML file of a ``manual`` split; ``frame-stride`` keeps every k-th
    usable frame of a sequence (MM-Fi's 10 Hz neighbours are nearly identical).
    """

    protocol: str = "protocol1"
    split: str = "random"
    modalities: str = "wifi-csi,lidar,mmwave"
    clients: str = "subject"
    split_file: str = ""
    frame_stride: int = 1

    def __post_init__(self) -> None:
        _check(
            self.protocol in MMFI_PROTOCOLS,
            "mmfi.protocol",
            f"must be one of {MMFI_PROTOCOLS}, got {self.protocol!r}",
        )
        _check(
            self.split in MMFI_SPLITS,
            "mmfi.split",
            f"must be one of {MMFI_SPLITS}, got {self.split!r}",
        )
        _check(
            self.clients in MMFI_CLIENTS,
            "mmfi.clients",
            f"must be one of {MMFI_CLIENTS}, got {self.clients!r}",
        )
        _check(
            bool(self.modality_list),
            "mmfi.modalities",
            f"must name at least one modality, got {self.modalities!r}",
        )
        _check(
            all(m in MMFI_MODALITIES for m in self.modality_list),
            "mmfi.modalities",
            f"must be a comma-separated list of {MMFI_MODALITIES}, got {self.modalities!r}",
        )
        _check(self.frame_stride >= 1, "mmfi.frame-stride", "must be >= 1")
        _check(
            self.split != "manual" or bool(self.split_file.strip()),
            "mmfi.split-file",
            "must name a TOML file when mmfi.split = 'manual'",
        )

    @property
    def modality_list(self) -> tuple[str, ...]:
        """The modalities to read, e.g. ``("wifi-csi", "lidar", "mmwave")``."""
        return tuple(m.strip() for m in self.modalities.split(",") if m.strip())


@dataclass(frozen=True)
class BaselineConfig:
    """Settings of the baseline strategies (run-config prefix ``baseline.``).

    ``proximal-mu`` is FedProx's mu; ``server-lr`` and ``server-tau`` are FedAdam's and
    FedYogi's server learning rate eta and adaptivity tau; ``server-momentum`` is FedAvgM's
    server momentum (its server learning rate is 1, Hsu et al. 2019).
    """

    proximal_mu: float = 0.01
    server_lr: float = 0.01
    server_tau: float = 0.001
    server_momentum: float = 0.9

    def __post_init__(self) -> None:
        _check(self.proximal_mu >= 0.0, "baseline.proximal-mu", "must be >= 0")
        _check(self.server_lr > 0.0, "baseline.server-lr", "must be > 0")
        _check(self.server_tau > 0.0, "baseline.server-tau", "must be > 0")
        _check(0.0 <= self.server_momentum < 1.0, "baseline.server-momentum", "must be in [0, 1)")


@dataclass(frozen=True)
class ModelConfig:
    """The SGLT encoder and its heads (run-config prefix ``model.``)."""

    d_model: int = 64
    heads: int = 4
    layers: int = 2
    features: int = 16
    attention: str = "sglt"
    gate: str = "soft"
    tau: float = 0.05
    beta: float = 0.01
    rank: int = 0
    feature_redraw: str = "fixed"
    point_group: int = 8
    point_tokens: int = 0

    def __post_init__(self) -> None:
        _check(self.d_model >= 8, "model.d-model", "must be >= 8")
        _check(self.heads >= 1, "model.heads", "must be >= 1")
        _check(
            self.d_model % self.heads == 0,
            "model.d-model",
            f"{self.d_model} is not divisible by model.heads={self.heads}",
        )
        _check(self.layers >= 1, "model.layers", "must be >= 1")
        _check(self.features >= 1, "model.features", "must be >= 1")
        _check(
            self.attention in ATTENTION_KINDS,
            "model.attention",
            f"must be one of {ATTENTION_KINDS}, got {self.attention!r}",
        )
        _check(
            self.gate in GATE_MODES,
            "model.gate",
            f"must be one of {GATE_MODES}, got {self.gate!r}",
        )
        _check(0.0 <= self.tau < 1.0, "model.tau", "must be in [0, 1)")
        _check(self.beta > 0.0, "model.beta", "must be > 0")
        _check(self.rank >= 0, "model.rank", "must be >= 0 (0 = unused)")
        if self.gate == "rank":
            head_dim = self.d_model // self.heads
            _check(
                1 <= self.rank <= head_dim,
                "model.rank",
                f"gate 'rank' needs 1 <= rank <= head width {head_dim}, got {self.rank}",
            )
        _check(self.point_group >= 1, "model.point-group", "must be >= 1")
        _check(self.point_tokens >= 0, "model.point-tokens", "must be >= 0 (0 = no cap)")
        _check(
            self.feature_redraw in FEATURE_REDRAW,
            "model.feature-redraw",
            f"must be one of {FEATURE_REDRAW}, got {self.feature_redraw!r}",
        )

    @property
    def head_dim(self) -> int:
        """Width of one attention head."""
        return self.d_model // self.heads


# Keys added with a default that changed what a run computes: a run (or checkpoint) saved
# before the key existed ran with this value, not with the new default. Reusing a stored run
# (umeda_flwr/experiment) and resuming a checkpoint read a missing key as this value.
PREDATING_VALUES: dict[str, Any] = {
    "aggregation.locator-momentum": 0.0,
    "logit-adjustment": False,
    "action-loss-weight": 1.0,
    "locator-lr-scale": 3.0,
}


@dataclass(frozen=True)
class AggregationConfig:
    """How UmedaStrategy aggregates (run-config prefix ``aggregation.``).

    The kernel blocks, a robust rule, and the server momentum on the Wi-Fi locator.
    """

    kernel: str = "diffgno"
    eta_s: float = 1.0
    residual: str = "drop"
    robust: str = "none"
    hostile: int = 1
    trim: float = 0.2
    locator_momentum: float = 0.5

    def __post_init__(self) -> None:
        _check(
            self.kernel in KERNEL_AGGREGATIONS,
            "aggregation.kernel",
            f"must be one of {KERNEL_AGGREGATIONS}, got {self.kernel!r}",
        )
        _check(self.eta_s > 0.0, "aggregation.eta-s", "must be > 0")
        _check(
            self.residual in RESIDUALS,
            "aggregation.residual",
            f"must be one of {RESIDUALS}, got {self.residual!r}",
        )
        _check(
            self.robust in ROBUST_RULES,
            "aggregation.robust",
            f"must be one of {ROBUST_RULES}, got {self.robust!r}",
        )
        _check(self.hostile >= 0, "aggregation.hostile", f"must be >= 0, got {self.hostile}")
        _check(0.0 <= self.trim < 0.5, "aggregation.trim", f"must be in [0, 0.5), got {self.trim}")
        _check(
            0.0 <= self.locator_momentum < 1.0,
            "aggregation.locator-momentum",
            f"must be in [0, 1), got {self.locator_momentum}",
        )
        _check(
            self.robust == "none" or self.kernel == "fedavg" or self.residual == "drop",
            "aggregation.robust",
            "a robust rule on the kernels' spectral states needs aggregation.residual='drop'",
        )


@dataclass(frozen=True)
class DiffusionConfig:
    """Diff-GNO's spectral projection and score model (run-config prefix ``diffusion.``)."""

    rank: int = 8
    sigma_min: float = 0.01
    sigma_max: float = 50.0
    steps: int = 50
    width: int = 512
    finetune_steps: int = 20
    lr: float = 1e-3
    consensus: str = "denoise-mean"
    num_samples: int = 16
    denoise_t: float = 0.3

    def __post_init__(self) -> None:
        _check(self.rank >= 1, "diffusion.rank", "must be >= 1")
        _check(self.sigma_min > 0.0, "diffusion.sigma-min", "must be > 0")
        _check(
            self.sigma_max > self.sigma_min,
            "diffusion.sigma-max",
            f"must be > diffusion.sigma-min={self.sigma_min}",
        )
        _check(self.steps >= 1, "diffusion.steps", "must be >= 1")
        _check(self.width >= 1, "diffusion.width", "must be >= 1")
        _check(self.finetune_steps >= 0, "diffusion.finetune-steps", "must be >= 0")
        _check(self.lr > 0.0, "diffusion.lr", "must be > 0")
        _check(
            self.consensus in CONSENSUS,
            "diffusion.consensus",
            f"must be one of {CONSENSUS}, got {self.consensus!r}",
        )
        _check(self.num_samples >= 1, "diffusion.num-samples", "must be >= 1")
        _check(0.0 < self.denoise_t <= 1.0, "diffusion.denoise-t", "must be in (0, 1]")


@dataclass(frozen=True)
class PrivacyConfig:
    """Client-side differential privacy of the upload (run-config prefix ``privacy.``)."""

    mechanism: str = "none"
    epsilon: float = 2.0
    delta: float = 1e-5
    clip: float = 1.0
    kappa: float = 4.0
    rank: int = 8
    scope: str = "all"
    calibration: str = "per-round"
    test_seed: int = -1
    trainable: str = "all"
    releases: int = 0
    upload: str = "full"

    def __post_init__(self) -> None:
        _check(
            self.mechanism in MECHANISMS,
            "privacy.mechanism",
            f"must be one of {MECHANISMS}, got {self.mechanism!r}",
        )
        _check(self.epsilon > 0.0, "privacy.epsilon", f"must be > 0, got {self.epsilon}")
        _check(0.0 < self.delta < 1.0, "privacy.delta", f"must be in (0, 1), got {self.delta}")
        _check(self.clip > 0.0, "privacy.clip", f"must be > 0, got {self.clip}")
        _check(self.kappa >= 1.0, "privacy.kappa", f"must be >= 1, got {self.kappa}")
        _check(self.rank >= 1, "privacy.rank", f"must be >= 1, got {self.rank}")
        _check(
            self.scope in SCOPES, "privacy.scope", f"must be one of {SCOPES}, got {self.scope!r}"
        )
        _check(
            self.scope == "all" or self.mechanism not in SUM_MECHANISMS,
            "privacy.scope",
            f"mechanism {self.mechanism!r} noises the sum of whole updates; it needs scope 'all'",
        )
        _check(
            self.calibration in CALIBRATIONS,
            "privacy.calibration",
            f"must be one of {CALIBRATIONS}, got {self.calibration!r}",
        )
        _check(
            self.releases >= 0,
            "privacy.releases",
            "must be >= 0 (0 = ceil(fraction-train x num-server-rounds))",
        )
        _check(
            self.trainable in TRAINABLE,
            "privacy.trainable",
            f"must be one of {TRAINABLE}, got {self.trainable!r}",
        )
        _check(
            self.upload in UPLOADS,
            "privacy.upload",
            f"must be one of {UPLOADS}, got {self.upload!r}",
        )
        if self.upload == "spectral":
            _check(
                self.trainable != "heads",
                "privacy.upload",
                "'spectral' sends the kernel blocks as coefficients, and privacy.trainable="
                "'heads' does not train them; use 'all' or 'kernels+heads'",
            )
            _check(
                self.mechanism != "spdp",
                "privacy.upload",
                "'spectral' sends only the kernels' signal subspace, where SP-DP's noise is "
                "isotropic; use privacy.mechanism='isotropic' (the same noise on what is sent)",
            )
            _check(
                self.scope == "all",
                "privacy.upload",
                "'spectral' needs privacy.scope='all' (the clip covers the whole upload)",
            )
        _check(
            self.test_seed >= -1,
            "privacy.test-seed",
            "must be -1 (noise from the OS's cryptographic source) or a seed >= 0",
        )

    @property
    def seed(self) -> int | None:
        """The reproducible test seed, or None for cryptographically seeded noise."""
        return None if self.test_seed < 0 else self.test_seed


@dataclass(frozen=True)
class AttackConfig:
    """Hostile clients for robustness tests (run-config prefix ``attack.``; clients/attack.py).

    ``kind``: what the hostile clients do (``none``: nobody is hostile); ``clients``: how many
    are hostile, the partitions with the highest IDs; ``partitions``: the hostile partition
    IDs instead, comma-separated (e.g. ``"6,10,11"``: one each of A-wifi, B and C of 12
    clients, where the three highest IDs are A-lidar, B and C); ``scale``: ``sign-flip``
    sends ``-scale`` times the honest update.
    """

    kind: str = "none"
    clients: int = 0
    partitions: str = ""
    scale: float = 1.0

    def __post_init__(self) -> None:
        _check(self.kind in ATTACKS, "attack.kind", f"must be one of {ATTACKS}, got {self.kind!r}")
        _check(self.clients >= 0, "attack.clients", f"must be >= 0, got {self.clients}")
        _check(
            self.kind != "duplicate" or self.clients != 1,
            "attack.clients",
            "'duplicate' needs at least 2 hostile clients (pairs send the same update)",
        )
        _check(self.scale > 0.0, "attack.scale", f"must be > 0, got {self.scale}")
        _check(
            all(p.strip().isdigit() for p in self.partitions.split(",")) or not self.partitions,
            "attack.partitions",
            f"must be comma-separated partition IDs, got {self.partitions!r}",
        )
        _check(
            not (self.partitions and self.clients),
            "attack.partitions",
            "set attack.clients or attack.partitions, not both",
        )
        _check(
            not (self.partitions and self.kind == "duplicate"),
            "attack.partitions",
            "'duplicate' pairs the attack.clients highest partitions; it takes no partitions",
        )

    @property
    def partition_ids(self) -> frozenset[int]:
        """The partitions named by ``partitions`` (empty when it is not set)."""
        return frozenset(int(p) for p in self.partitions.split(",") if p.strip())

    def hostile(self, partition_id: int, num_partitions: int) -> bool:
        """Whether partition ``partition_id`` of ``num_partitions`` is hostile."""
        if self.kind == "none":
            return False
        if self.partitions:
            return partition_id in self.partition_ids
        return partition_id >= num_partitions - self.clients


@dataclass(frozen=True)
class ValidationConfig:
    """Which client replies the server aggregates (run-config prefix ``validation.``).

    ``min-valid-replies``: fewest valid train replies a round aggregates, else the previous
    model is kept; ``max-update-norm``: flat bound on a reply's update norm (0: derived from
    ``privacy.clip`` and the noise when DP is on, none otherwise); ``max-relative-update``:
    bound on the update norm of keys DP does not cover, as a multiple of the global model's
    norm (0: off); ``norm-action``: ``drop`` or ``clip`` an update beyond a bound.
    """

    min_valid_replies: int = 1
    max_update_norm: float = 0.0
    max_relative_update: float = 1.0
    norm_action: str = "drop"

    def __post_init__(self) -> None:
        _check(
            self.min_valid_replies >= 1,
            "validation.min-valid-replies",
            f"must be >= 1, got {self.min_valid_replies}",
        )
        _check(
            self.max_update_norm >= 0.0,
            "validation.max-update-norm",
            f"must be >= 0 (0 = derived from privacy.clip and the noise), got "
            f"{self.max_update_norm}",
        )
        _check(
            self.max_relative_update >= 0.0,
            "validation.max-relative-update",
            f"must be >= 0 (0 = off), got {self.max_relative_update}",
        )
        _check(
            self.norm_action in NORM_ACTIONS,
            "validation.norm-action",
            f"must be one of {NORM_ACTIONS}, got {self.norm_action!r}",
        )


@dataclass(frozen=True)
class UmedaConfig:
    """Everything a run needs, parsed from ``[tool.flwr.app.config]``."""

    num_server_rounds: int = 20
    strategy: str = "umeda"
    fraction_train: float = 1.0
    fraction_evaluate: float = 1.0
    evaluate_every: int = 5
    min_available_nodes: int = 2
    local_steps: int = 56
    batch_size: int = 16
    lr: float = 1.5e-3
    lr_schedule: str = "late-cosine"
    locator_lr_schedule: str = "cosine"
    locator_lr_scale: float = WIFI_LOCATOR_LR_SCALE
    weight_decay: float = 1e-4
    single_view: float = 0.0
    logit_adjustment: bool = True
    action_loss_weight: float = 2.0
    seed: int = 0
    output_dir: str = "outputs"
    run_name: str = ""
    dataset: str = "synthetic"
    mmfi_root: str = ""
    reli11d_root: str = ""
    resume: str = ""
    init_from: str = ""
    snapshot_every: int = 0
    server_threads: int = 1
    client_threads: int = 0
    poll_interval: float = 0.2
    data: DataConfig = field(default_factory=DataConfig)
    mmfi: MMFiConfig = field(default_factory=MMFiConfig)
    reli11d: Reli11dConfig = field(default_factory=Reli11dConfig)
    baseline: BaselineConfig = field(default_factory=BaselineConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    aggregation: AggregationConfig = field(default_factory=AggregationConfig)
    diffusion: DiffusionConfig = field(default_factory=DiffusionConfig)
    privacy: PrivacyConfig = field(default_factory=PrivacyConfig)
    validation: ValidationConfig = field(default_factory=ValidationConfig)
    attack: AttackConfig = field(default_factory=AttackConfig)

    def __post_init__(self) -> None:
        _check(self.num_server_rounds >= 1, "num-server-rounds", "must be >= 1")
        _check(bool(self.strategy.strip()), "strategy", "must not be empty")
        _check(0.0 < self.fraction_train <= 1.0, "fraction-train", "must be in (0, 1]")
        _check(0.0 <= self.fraction_evaluate <= 1.0, "fraction-evaluate", "must be in [0, 1]")
        _check(self.evaluate_every >= 1, "evaluate-every", "must be >= 1")
        _check(self.min_available_nodes >= 1, "min-available-nodes", "must be >= 1")
        _check(self.local_steps >= 1, "local-steps", "must be >= 1")
        _check(self.batch_size >= 1, "batch-size", "must be >= 1")
        _check(self.lr > 0.0, "lr", "must be > 0")
        _check(
            self.lr_schedule in LR_SCHEDULES,
            "lr-schedule",
            f"must be one of {LR_SCHEDULES}, got {self.lr_schedule!r}",
        )
        _check(
            self.locator_lr_schedule in LR_SCHEDULES,
            "locator-lr-schedule",
            f"must be one of {LR_SCHEDULES}, got {self.locator_lr_schedule!r}",
        )
        _check(self.locator_lr_scale > 0.0, "locator-lr-scale", "must be > 0")
        _check(self.weight_decay >= 0.0, "weight-decay", "must be >= 0")
        _check(0.0 <= self.single_view <= 1.0, "single-view", "must be in [0, 1]")
        _check(
            self.action_loss_weight > 0.0,
            "action-loss-weight",
            f"must be > 0, got {self.action_loss_weight}",
        )
        _check(self.seed >= 0, "seed", "must be >= 0")
        _check(
            self.snapshot_every >= 0,
            "snapshot-every",
            "must be >= 0 (0 = keep only the final model)",
        )
        _check(self.server_threads >= 0, "server-threads", "must be >= 0 (0 = torch's default)")
        _check(self.client_threads >= 0, "client-threads", "must be >= 0 (0 = torch's default)")
        _check(self.poll_interval > 0.0, "poll-interval", "must be > 0 (seconds)")
        _check(bool(self.output_dir.strip()), "output-dir", "must not be empty")
        _check(
            "/" not in self.run_name and self.run_name not in (".", ".."),
            "run-name",
            f"must be a plain folder name, got {self.run_name!r}",
        )
        _check(
            self.dataset in DATASETS,
            "dataset",
            f"must be one of {DATASETS}, got {self.dataset!r}",
        )
        _check(
            self.dataset != "mmfi"
            or (bool(self.mmfi_root.strip()) and Path(self.mmfi_root).expanduser().is_dir()),
            "mmfi-root",
            f"dataset = 'mmfi' needs mmfi-root to be an existing folder, got {self.mmfi_root!r}",
        )
        _check(
            self.dataset != "reli11d"
            or (bool(self.reli11d_root.strip()) and Path(self.reli11d_root).expanduser().is_dir()),
            "reli11d-root",
            "dataset = 'reli11d' needs reli11d-root to be an existing folder of RELI11D "
            f"pickles, got {self.reli11d_root!r}",
        )
        _check(
            self.diffusion.rank <= self.model.d_model,
            "diffusion.rank",
            f"{self.diffusion.rank} exceeds the kernel size model.d-model={self.model.d_model}",
        )
        _check(
            self.privacy.rank <= self.model.d_model,
            "privacy.rank",
            f"{self.privacy.rank} exceeds the kernel size model.d-model={self.model.d_model}",
        )
        _check(
            self.aggregation.robust == "none" or self.privacy.mechanism not in SUM_MECHANISMS,
            "aggregation.robust",
            f"{self.aggregation.robust!r} is not a function of the mean update, so it cannot "
            f"follow noise on the sum (privacy.mechanism={self.privacy.mechanism!r})",
        )
        _check(
            self.privacy.upload != "spectral" or self.aggregation.residual == "drop",
            "aggregation.residual",
            "'fedavg' averages the kernels' out-of-subspace part, which privacy.upload="
            "'spectral' does not send; use 'drop'",
        )
        _check(
            self.validation.min_valid_replies <= self.min_available_nodes,
            "validation.min-valid-replies",
            f"{self.validation.min_valid_replies} exceeds min-available-nodes="
            f"{self.min_available_nodes}: a run that starts with that many nodes could never "
            "aggregate; must be in [1, min-available-nodes]",
        )

    def round_lr(self, server_round: int) -> float:
        """The clients' learning rate in ``server_round`` (1-based).

        ``constant`` keeps ``lr``; ``cosine`` decays it over the run's rounds, from ``lr``
        in round 1 to ``LR_FLOOR * lr`` in the last; ``late-cosine`` keeps ``lr`` and runs
        that cosine over the last ``LATE_DECAY_SHARE`` of the rounds only.
        """
        return self.lr * self._schedule(self.lr_schedule, server_round)

    def locator_lr(self, server_round: int) -> float:
        """The Wi-Fi locator's learning rate, ``locator-lr-scale * lr`` on its own schedule.

        ``locator-lr-schedule`` takes :meth:`round_lr`'s schedules; cosine by default.
        """
        scale = self._schedule(self.locator_lr_schedule, server_round)
        return self.locator_lr_scale * self.lr * scale

    def _schedule(self, name: str, server_round: int) -> float:
        """The share of the peak lr that schedule ``name`` gives ``server_round``."""
        if name == "constant":
            return 1.0
        total = self.num_server_rounds
        if name == "cosine":
            progress = (server_round - 1) / max(total - 1, 1)
        elif total == 1:
            progress = 0.0
        else:  # late-cosine: flat, then the cosine over the last LATE_DECAY_SHARE of rounds
            start = min(round((1 - LATE_DECAY_SHARE) * total), total - 1)
            progress = (server_round - start) / (total - start)
        progress = min(max(progress, 0.0), 1.0)
        return LR_FLOOR + (1 - LR_FLOOR) * 0.5 * (1 + math.cos(math.pi * progress))

    def samples_clients(self) -> bool:
        """Whether rounds train or evaluate only a sample of the nodes."""
        return self.fraction_train < 1.0 or 0.0 < self.fraction_evaluate < 1.0

    def check_resume(self) -> Path | None:
        """The checkpoint file ``resume`` names (None without ``resume``); server side only.

        Clients parse the same run config on machines that do not hold the server's run
        folder, so this check is not part of ``__post_init__``; the ServerApp calls it
        before round 1.
        """
        if not self.resume.strip():
            return None
        folder = Path(self.resume).expanduser()
        _check(
            folder.is_dir(),
            "resume",
            f"must be the folder of an earlier run, but {str(folder)!r} is not a folder",
        )
        checkpoint = folder / CHECKPOINT_FILE
        _check(
            checkpoint.is_file(),
            "resume",
            f"{str(folder)!r} holds no {CHECKPOINT_FILE}; a run folder gets one after its "
            "first completed round",
        )
        return checkpoint

    def check_init_from(self) -> Path | None:
        """The ``model.pt`` that ``init-from`` names (a file or a run folder); server side only.

        None without ``init-from``. Like :meth:`check_resume`, not part of ``__post_init__``:
        the clients never read the file.
        """
        if not self.init_from.strip():
            return None
        path = Path(self.init_from).expanduser()
        if path.is_dir():
            path = path / MODEL_FILE
        _check(
            path.is_file(),
            "init-from",
            f"must be a model file or a run folder holding {MODEL_FILE}; {str(path)!r} does "
            "not exist",
        )
        return path

    @classmethod
    def from_run_config(cls, run_config: Mapping[str, Any]) -> UmedaConfig:
        """Parse Flower's flat run config; unknown keys and bad values raise ConfigError."""
        remaining = dict(run_config)
        config = _parse_section(cls, "", remaining)
        if remaining:
            known = ", ".join(sorted(run_config_keys()))
            raise ConfigError(sorted(remaining)[0], f"unknown key (known keys: {known})")
        return config

    def to_run_config(self) -> dict[str, Any]:
        """The flat, kebab-case run config this object was parsed from."""
        return _flatten(self, "")


def run_config_keys() -> list[str]:
    """Every run-config key :class:`UmedaConfig` understands."""
    return sorted(_flatten(UmedaConfig(), ""))


def _key(prefix: str, name: str) -> str:
    return prefix + name.replace("_", "-")


def _is_section(tp: Any) -> bool:
    return isinstance(tp, type) and dataclasses.is_dataclass(tp)


def _parse_section(cls: type, prefix: str, remaining: dict[str, Any]) -> Any:
    hints = typing.get_type_hints(cls)
    kwargs: dict[str, Any] = {}
    for f in dataclasses.fields(cls):
        tp = hints[f.name]
        if _is_section(tp):
            kwargs[f.name] = _parse_section(tp, f"{prefix}{f.name}.", remaining)
            continue
        key = _key(prefix, f.name)
        if key in remaining:
            kwargs[f.name] = _coerce(key, remaining.pop(key), tp)
    return cls(**kwargs)


def _coerce(key: str, value: Any, tp: Any) -> Any:
    if isinstance(tp, types.UnionType):  # pragma: no cover - no optional keys yet
        tp = next(t for t in typing.get_args(tp) if t is not type(None))
    if tp is bool:
        if isinstance(value, bool):
            return value
        raise ConfigError(key, f"must be true or false, got {value!r}")
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, (int, float)) or value != int(value):
            raise ConfigError(key, f"must be an integer, got {value!r}")
        return int(value)
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(key, f"must be a number, got {value!r}")
        if not math.isfinite(value):
            raise ConfigError(key, f"must be a finite number, got {value!r}")
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(key, f"must be a string, got {value!r}")
        return value
    raise TypeError(f"unsupported config type {tp} for {key}")  # pragma: no cover


def _flatten(obj: Any, prefix: str) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for f in dataclasses.fields(obj):
        value = getattr(obj, f.name)
        if dataclasses.is_dataclass(value):
            out.update(_flatten(value, f"{prefix}{f.name}."))
        else:
            out[_key(prefix, f.name)] = value
    return out


__all__ = [
    "AggregationConfig",
    "BaselineConfig",
    "MMFiConfig",
    "AttackConfig",
    "DiffusionConfig",
    "PrivacyConfig",
    "ConfigError",
    "DataConfig",
    "ModelConfig",
    "UmedaConfig",
    "ValidationConfig",
    "run_config_keys",
]
