"""Metrics against hand-computed values and known invariances."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from umeda_flwr import metrics


def test_mpjpe_hand_computed():
    true = np.zeros((2, 2, 3))
    pred = np.zeros((2, 2, 3))
    pred[0, 0] = [0.3, 0.4, 0.0]  # 0.5 m
    pred[1, 1] = [0.0, 0.0, 0.1]  # 0.1 m
    # (0.5 + 0 + 0 + 0.1) / 4 joints = 0.15 m
    assert metrics.mpjpe_mm(pred, true) == pytest.approx(150.0)


def test_pa_mpjpe_removes_similarity_transform():
    rng = np.random.default_rng(0)
    true = rng.normal(size=(4, 17, 3))
    rot = Rotation.random(4, random_state=1).as_matrix()
    pred = 1.7 * np.einsum("njk,nik->nji", true, rot) + rng.normal(size=(4, 1, 3))
    assert metrics.mpjpe_mm(pred, true) > 100.0
    assert metrics.pa_mpjpe_mm(pred, true) == pytest.approx(0.0, abs=1e-6)


def test_pa_mpjpe_never_exceeds_mpjpe_and_does_not_reflect():
    rng = np.random.default_rng(1)
    true = rng.normal(size=(8, 17, 3))
    pred = true + 0.3 * rng.normal(size=true.shape)
    assert metrics.pa_mpjpe_mm(pred, true) <= metrics.mpjpe_mm(pred, true)
    mirrored = true * np.array([-1.0, 1.0, 1.0])  # a reflection is not a rotation
    assert metrics.pa_mpjpe_mm(mirrored, true) > 1.0


def test_top1_and_rmse_hand_computed():
    logits = np.array([[2.0, 1.0], [0.0, 3.0], [5.0, 0.0], [0.0, 1.0]])
    assert metrics.top1_percent(logits, np.array([0, 1, 1, 1])) == pytest.approx(75.0)
    pred = np.array([[0.0, 0.0], [3.0, 4.0]])
    true = np.zeros((2, 2))
    # sqrt((0 + 25) / 2) m = 3.5355 m
    assert metrics.loc_rmse_cm(pred, true) == pytest.approx(100 * np.sqrt(12.5))


def test_shape_errors_are_clear():
    with pytest.raises(ValueError, match="poses"):
        metrics.mpjpe_mm(np.zeros((2, 17, 3)), np.zeros((2, 16, 3)))
    with pytest.raises(ValueError, match="locations"):
        metrics.loc_rmse_cm(np.zeros((2, 3)), np.zeros((2, 3)))
