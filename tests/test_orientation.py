"""The orientation study: its rotation, and a turn by 0 or 360 degrees changing nothing."""

from __future__ import annotations

import numpy as np
import pytest

from experiments.research import orientation
from experiments.scene_file import DEFAULT_SCENE, load_scene
from experiments.shipped import DEFAULT_RUN, open_run


def test_rotation_turns_each_axis_right_handed():
    np.testing.assert_allclose(orientation.rotation(90, "z") @ [1, 0, 0], [0, 1, 0], atol=1e-12)
    np.testing.assert_allclose(orientation.rotation(90, "x") @ [0, 1, 0], [0, 0, 1], atol=1e-12)
    np.testing.assert_allclose(orientation.rotation(90, "y") @ [0, 0, 1], [1, 0, 0], atol=1e-12)
    r = orientation.rotation(37, "y")
    np.testing.assert_allclose(r @ r.T, np.eye(3), atol=1e-12)


@pytest.fixture(scope="module")
def bend():
    run = open_run(DEFAULT_RUN)
    return run, load_scene(DEFAULT_SCENE, run, 4)


def test_a_full_turn_gives_the_same_rollout_and_a_quarter_turn_does_not(bend):
    """360 degrees is the identity (float32 round-off of the turned coordinates only); 90 degrees
    moves the shipped model's answer by a share of the part's motion and is warned about. (The
    full turn's round-off is not asserted unwarned: the training data's out-of-plane velocity is
    exactly 0, so its range has width 0 and round-off lies outside it.)"""
    run, inp = bend
    full = orientation.measure(run, inp, 360.0, "z")
    assert full["finite"] and full["rmse"] < 1e-4 * full["part_rms_displacement"]
    quarter = orientation.measure(run, inp, 90.0, "z")
    assert quarter["rmse"] > 100 * full["rmse"]
    assert "outside the training range" in quarter["out_of_distribution_warning"]
