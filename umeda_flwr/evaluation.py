"""Scores on the global held-out set per sensor profile, and the trivial references.

Framework-free (numpy; no Flower, no torch import). The global set comes in groups of
equal sensors named ``"<scene>/<profile>"`` (``"E02/A-lidar"``, ``"mmfi/B"``); an aggregate
over all of them hides which sensors work (DESIGN.md 3.11), so every score is also given
per profile, the groups of one profile in all scenes joined.

Both :func:`score` and :func:`reference_scores` return a *report*, the shape that
results.json and ``umeda evaluate --json`` store::

    {"overall": {metric: value, ...}, "profiles": {profile: {metric: value, ...}, ...}}

with profiles in the order they first appear in the groups. :func:`merge` joins the
reports of the model and of the references entry by entry.

The references predict from the clients' training labels only:

- the *mean predictor*: every sample gets the mean pose and mean location of all
  clients' training data;
- the *per-scene mean predictor*: a sample gets the mean pose and location of the training
  data of its own scene; a scene without training data gets the global mean pose and, where
  the dataset gives one, the scene's installation prior for the location (the simulator's
  walkable-area centre, the origin of the Wi-Fi frame the model is given), else the global
  mean location;
- the *mean pose*: the training labels' mean root-relative pose placed on each sample's true
  root, scored root-relative and after Procrustes alignment: what a model that finds the
  person but sees nothing of the body scores (``mean_pose_rr_mpjpe_mm``,
  ``mean_pose_pa_mpjpe_mm``);
- the *majority class*: every sample gets the most frequent training action
  (``majority_top1``).

A pose number is read against the mean pose: root-relative MPJPE and PA-MPJPE below it are
what the model knows of the body, absolute MPJPE is mostly where the person stands.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from umeda_flwr import metrics

Report = dict[str, Any]

#: The model's scores, in the order every table shows them.
SCORES = ("mpjpe_mm", "rr_mpjpe_mm", "pa_mpjpe_mm", "top1", "loc_rmse_cm")
#: The location references (their pose is where the mean person stands).
REFERENCES = ("mean_predictor", "scene_mean_predictor")
#: The pose and action references: the mean pose on the true root, the majority class.
POSE_REFERENCE_SCORES = ("mean_pose_rr_mpjpe_mm", "mean_pose_pa_mpjpe_mm", "majority_top1")
REFERENCE_SCORES = (
    *(f"{r}_{m}" for r in REFERENCES for m in ("mpjpe_mm", "loc_rmse_cm")),
    *POSE_REFERENCE_SCORES,
)


def _array(x: Any) -> np.ndarray:
    """A numpy view of an array or a (CPU or GPU) torch tensor."""
    if hasattr(x, "detach"):
        return x.detach().cpu().numpy()
    return np.asarray(x)


@dataclass(frozen=True)
class Labels:
    """Labels of ``N`` samples: pose ``(N, 17, 3)`` m, location ``(N, 2)`` m, action, scene."""

    pose: np.ndarray
    location: np.ndarray
    action: np.ndarray
    scene: np.ndarray

    def __len__(self) -> int:
        return len(self.pose)

    @classmethod
    def of(cls, data: Any) -> Labels:
        """The labels of anything with ``pose``, ``location``, ``action``, ``scene`` arrays."""
        return cls(*(_array(getattr(data, k)) for k in ("pose", "location", "action", "scene")))

    @classmethod
    def join(cls, parts: Sequence[Any]) -> Labels:
        """The labels of ``parts`` (e.g. :class:`SensingData`), concatenated in order."""
        labels = [cls.of(p) for p in parts]
        if not labels:
            raise ValueError("no labels to join")
        return cls(
            *(np.concatenate([getattr(p, k) for p in labels]) for k in cls.__dataclass_fields__)
        )

    def take(self, rows: np.ndarray) -> Labels:
        """Rows ``rows`` of every array."""
        return Labels(self.pose[rows], self.location[rows], self.action[rows], self.scene[rows])


@dataclass(frozen=True)
class Estimates:
    """Predictions for ``N`` samples: pose ``(N, 17, 3)`` m, location ``(N, 2)`` m, logits."""

    pose: np.ndarray
    location: np.ndarray
    action_logits: np.ndarray

    @classmethod
    def join(cls, outputs: Sequence[Any]) -> Estimates:
        """Model outputs (``pose``, ``location``, ``action_logits``) concatenated in order."""
        if not outputs:
            raise ValueError("no outputs to join")
        return cls(
            *(
                np.concatenate([_array(getattr(o, k)) for o in outputs])
                for k in cls.__dataclass_fields__
            )
        )

    def take(self, rows: np.ndarray) -> Estimates:
        """Rows ``rows`` of every array."""
        return Estimates(self.pose[rows], self.location[rows], self.action_logits[rows])


def profile_of(group: str) -> str:
    """The sensor profile of a global group: ``"E01/A-wifi"`` -> ``"A-wifi"``."""
    return group.split("/", 1)[1] if "/" in group else group


@dataclass(frozen=True)
class HeldOut:
    """The global held-out set's labels, joined over its groups, and each profile's rows."""

    labels: Labels
    profiles: dict[str, np.ndarray]

    @classmethod
    def from_groups(cls, groups: Sequence[tuple[str, Any]]) -> HeldOut:
        """``groups`` as :func:`umeda_flwr.data.federation.load_global` returns them."""
        labels = Labels.join([data for _, data in groups])
        rows: dict[str, list[np.ndarray]] = {}
        start = 0
        for name, data in groups:
            size = len(_array(data.pose))
            rows.setdefault(profile_of(name), []).append(np.arange(start, start + size))
            start += size
        return cls(labels, {p: np.concatenate(r) for p, r in rows.items()})


def task_scores(estimates: Estimates, labels: Labels) -> dict[str, float]:
    """MPJPE, root-relative MPJPE and PA-MPJPE (mm), top-1 (%) and loc RMSE (cm)."""
    return {
        "mpjpe_mm": metrics.mpjpe_mm(estimates.pose, labels.pose),
        "rr_mpjpe_mm": metrics.root_relative_mpjpe_mm(estimates.pose, labels.pose),
        "pa_mpjpe_mm": metrics.pa_mpjpe_mm(estimates.pose, labels.pose),
        "top1": metrics.top1_percent(estimates.action_logits, labels.action),
        "loc_rmse_cm": metrics.loc_rmse_cm(estimates.location, labels.location),
    }


def score(held: HeldOut, estimates: Estimates) -> Report:
    """The model's :func:`task_scores` and sample count overall and per profile."""
    if len(estimates.pose) != len(held.labels):
        raise ValueError(
            f"{len(estimates.pose)} predictions for a held-out set of {len(held.labels)}"
        )

    def one(rows: np.ndarray | None) -> dict[str, float]:
        if rows is None:
            return {**task_scores(estimates, held.labels), "n": len(held.labels)}
        return {**task_scores(estimates.take(rows), held.labels.take(rows)), "n": len(rows)}

    return {"overall": one(None), "profiles": {p: one(r) for p, r in held.profiles.items()}}


def mean_prediction(train: Labels, scene: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The mean predictor's pose ``(N, 17, 3)`` and location ``(N, 2)`` for ``N`` samples."""
    n = len(scene)
    return (
        np.broadcast_to(train.pose.mean(axis=0), (n, *train.pose.shape[1:])),
        np.broadcast_to(train.location.mean(axis=0), (n, 2)),
    )


def scene_mean_prediction(
    train: Labels, scene: np.ndarray, priors: Mapping[int, Sequence[float]] | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """The per-scene mean predictor for samples of scenes ``scene`` (``(N,)`` indices).

    A sample gets the mean pose and location of the training samples of its scene; a scene
    with no training sample gets the mean pose of all of them and the location ``priors``
    gives it (scene index -> ground-plane point), else the mean location of all of them.
    """
    pose, location = (np.array(a) for a in mean_prediction(train, scene))
    for s in np.unique(scene):
        mine = train.scene == s
        if mine.any():
            pose[scene == s] = train.pose[mine].mean(axis=0)
            location[scene == s] = train.location[mine].mean(axis=0)
        elif priors is not None and int(s) in priors:
            location[scene == s] = np.asarray(priors[int(s)], dtype=location.dtype)
    return pose, location


def mean_pose_prediction(train: Labels, test: Labels) -> np.ndarray:
    """The training labels' mean root-relative pose on each test sample's true root."""
    root = metrics.ROOT_JOINT
    relative = (train.pose - train.pose[:, root : root + 1]).mean(axis=0)
    return relative[None] + test.pose[:, root : root + 1]


def majority_class(train: Labels) -> int:
    """The most frequent labelled training action (the lowest on a tie); -1 if none."""
    labelled = train.action[train.action >= 0].astype(np.int64)
    return int(np.bincount(labelled).argmax()) if len(labelled) else -1


def reference_scores(
    train: Labels, held: HeldOut, priors: Mapping[int, Sequence[float]] | None = None
) -> Report:
    """Every reference's scores overall and per profile (:data:`REFERENCE_SCORES`).

    ``priors``: each scene's installation prior for the location (scene index ->
    ground-plane point), for scenes without training data (:func:`scene_mean_prediction`).
    """
    if len(train) == 0:
        raise ValueError("the references need at least one training label")
    test = held.labels
    predictions = {
        "mean_predictor": mean_prediction(train, test.scene),
        "scene_mean_predictor": scene_mean_prediction(train, test.scene, priors),
    }
    mean_pose = mean_pose_prediction(train, test)
    majority = majority_class(train)

    def one(rows: np.ndarray) -> dict[str, float]:
        out = {}
        for name, (pose, location) in predictions.items():
            out[f"{name}_mpjpe_mm"] = metrics.mpjpe_mm(pose[rows], test.pose[rows])
            out[f"{name}_loc_rmse_cm"] = metrics.loc_rmse_cm(location[rows], test.location[rows])
        pose, true = mean_pose[rows], test.pose[rows]
        out["mean_pose_rr_mpjpe_mm"] = metrics.root_relative_mpjpe_mm(pose, true)
        out["mean_pose_pa_mpjpe_mm"] = metrics.pa_mpjpe_mm(pose, true)
        labelled = test.action[rows] >= 0
        out["majority_top1"] = (
            float((test.action[rows][labelled] == majority).mean() * 100.0)
            if labelled.any()
            else float("nan")
        )
        return out

    return {
        "overall": one(np.arange(len(test))),
        "profiles": {p: one(rows) for p, rows in held.profiles.items()},
    }


def with_pose_ratios(report: Mapping[str, Any]) -> Report:
    """``report`` (the model's scores merged with the references) with the pose ratios.

    ``rr_vs_mean_pose`` and ``pa_vs_mean_pose``: root-relative MPJPE and PA-MPJPE over the
    mean pose's, per entry (below 1: the model sees more of the body than the mean pose).
    """

    def one(entry: Mapping[str, Any]) -> dict[str, Any]:
        out = dict(entry)
        for name, model, reference in (
            ("rr_vs_mean_pose", "rr_mpjpe_mm", "mean_pose_rr_mpjpe_mm"),
            ("pa_vs_mean_pose", "pa_mpjpe_mm", "mean_pose_pa_mpjpe_mm"),
        ):
            if entry.get(model) is not None and entry.get(reference):
                out[name] = entry[model] / entry[reference]
        return out

    return {
        "overall": one(report.get("overall", {})),
        "profiles": {p: one(e) for p, e in report.get("profiles", {}).items()},
    }


def merge(*reports: Mapping[str, Any]) -> Report:
    """Reports joined entry by entry (later reports win on equal keys)."""
    overall: dict[str, Any] = {}
    profiles: dict[str, dict[str, Any]] = {}
    for report in reports:
        overall.update(report.get("overall", {}))
        for name, entry in report.get("profiles", {}).items():
            profiles.setdefault(name, {}).update(entry)
    return {"overall": overall, "profiles": profiles}


__all__ = [
    "POSE_REFERENCE_SCORES",
    "REFERENCES",
    "REFERENCE_SCORES",
    "SCORES",
    "Estimates",
    "HeldOut",
    "Labels",
    "Report",
    "majority_class",
    "mean_pose_prediction",
    "mean_prediction",
    "merge",
    "profile_of",
    "reference_scores",
    "scene_mean_prediction",
    "score",
    "with_pose_ratios",
    "task_scores",
]
