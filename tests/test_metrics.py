"""The rollout metric (docs/metrics.md) against values computed by hand."""

import math

import jax
import numpy as np
import pytest

from experiments import metrics


def _two_trajectories():
    """Trajectory a: T=2, V=3 (vertex 2 masked, with a huge error); b: T=3, V=1, error 2."""
    true_a = np.zeros((2, 3, 3), np.float32)
    pred_a = true_a.copy()
    pred_a[0, 0] = [3, 4, 0]  # squared 25; vertex 1 exact -> mean 12.5
    pred_a[1, 0] = [1, 0, 0]
    pred_a[1, 1] = [0, 1, 0]  # mean 1
    pred_a[:, 2] = 100.0  # masked out
    mask_a = np.array([True, True, False])
    true_b = np.ones((3, 1, 3), np.float32)
    pred_b = true_b + np.array([2.0, 0.0, 0.0], np.float32)
    return (pred_a, true_a, mask_a), (pred_b, true_b, np.array([True]))


def test_frame_rmse_by_hand():
    (pa, ta, ma), (pb, tb, mb) = _two_trajectories()
    np.testing.assert_allclose(metrics.frame_rmse(pa, ta, ma), [math.sqrt(12.5), 1.0], rtol=1e-6)
    np.testing.assert_allclose(metrics.frame_rmse(pb, tb, mb), [2.0, 2.0, 2.0], rtol=1e-6)
    jitted = jax.jit(metrics.frame_rmse)(pa, ta, ma)
    np.testing.assert_allclose(jitted, [math.sqrt(12.5), 1.0], rtol=1e-6)


def test_scalar_field_is_absolute_error_rms():
    true = np.zeros((1, 4, 1), np.float32)
    pred = np.array([[[1.0], [-1.0], [3.0], [50.0]]], np.float32)
    mask = np.array([True, True, True, False])
    # sqrt((1 + 1 + 9) / 3)
    np.testing.assert_allclose(metrics.frame_rmse(pred, true, mask), [math.sqrt(11 / 3)],
                               rtol=1e-6)


def test_dataset_error_weights_frames_not_trajectories():
    (pa, ta, ma), (pb, tb, mb) = _two_trajectories()
    per_frame = [np.asarray(metrics.frame_rmse(pa, ta, ma)),
                 np.asarray(metrics.frame_rmse(pb, tb, mb))]
    want_all = (math.sqrt(12.5) + 1 + 2 + 2 + 2) / 5
    want_2 = (math.sqrt(12.5) + 1 + 2 + 2) / 4
    assert metrics.dataset_error(per_frame) == pytest.approx(want_all, rel=1e-6)
    assert metrics.dataset_error(per_frame, horizon=2) == pytest.approx(want_2, rel=1e-6)
    with pytest.raises(ValueError, match="no frames"):
        metrics.dataset_error([np.zeros(0)])


def test_summarize_uses_50_steps_and_scales_by_1e3():
    errors = np.concatenate([np.full(50, 1.0), np.full(10, 3.0)])  # a 60-step rollout
    short = np.full(20, 2.0)  # shorter than 50: all its frames count in "50"
    out = metrics.summarize({"pos": [errors, short]})
    assert set(out) == {"rmse_50", "rmse_all"}
    assert out["rmse_50"]["pos"] == pytest.approx(1e3 * (50 * 1 + 20 * 2) / 70)
    assert out["rmse_all"]["pos"] == pytest.approx(1e3 * (50 + 30 + 40) / 80)
