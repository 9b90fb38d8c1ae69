"""The rigid / shape split of a rollout's error, against motions whose split is known."""

import numpy as np

from experiments.research import error_shape
from experiments.research.orientation import rotation


def _points(n=9, seed=0):
    return np.random.default_rng(seed).normal(size=(n, 3))


def test_a_rigidly_moved_body_has_no_shape_error():
    q = _points()
    p = q @ rotation(30.0, "z").T @ rotation(-50.0, "x").T + np.array([0.2, -1.0, 3.0])
    parts = error_shape.frame_parts(p[None], q[None], np.zeros(len(q), int))
    assert parts["shape"][0] < 1e-7
    np.testing.assert_allclose(parts["rigid"], parts["total"], rtol=1e-9)
    np.testing.assert_allclose(parts["total"], np.sqrt(((p - q) ** 2).sum(1).mean()))


def test_a_swelling_about_the_centre_is_all_shape_by_hand():
    """p = c + 1.1 (q - c): the best rigid motion is none, so shape = total = 0.1 RMS|q - c|."""
    q = _points()
    c = q.mean(0)
    p = c + 1.1 * (q - c)
    parts = error_shape.frame_parts(p[None], q[None], np.zeros(len(q), int))
    want = 0.1 * np.sqrt(((q - c) ** 2).sum(1).mean())
    np.testing.assert_allclose(parts["shape"], [want], rtol=1e-9)
    np.testing.assert_allclose(parts["total"], [want], rtol=1e-9)
    assert parts["rigid"][0] < 1e-6 * want


def test_each_body_gets_its_own_rigid_fit_and_a_mirror_is_not_one():
    q = _points(12)
    body = np.repeat([0, 1], 6)
    p = q.copy()
    p[body == 1] = q[body == 1] @ rotation(90.0, "y").T + 1.0
    parts = error_shape.frame_parts(p[None], q[None], body)
    assert parts["shape"][0] < 1e-7 and parts["rigid"][0] > 0.1
    one = error_shape.frame_parts(p[None], q[None], np.zeros(12, int))
    assert one["shape"][0] > 0.1  # one fit over both bodies cannot undo the turn of one
    mirror = q * np.array([1.0, 1.0, -1.0])
    got = error_shape.frame_parts(mirror[None], q[None], np.zeros(12, int))
    assert got["shape"][0] > 0.1  # a reflection is no rigid motion
    np.testing.assert_allclose(got["rigid"] ** 2 + got["shape"] ** 2, got["total"] ** 2)
