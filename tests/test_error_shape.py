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


def test_near_and_far_split_the_squares_by_hand():
    """Errors 3, 4 and 0 on three vertices, the first near: near² = 9/3, far² = 16/3."""
    q = np.zeros((3, 3))
    p = np.array([[3.0, 0, 0], [0, 4.0, 0], [0, 0, 0]])
    parts = error_shape.frame_parts(p[None], q[None], np.zeros(3, int),
                                    np.array([True, False, False]))
    np.testing.assert_allclose(parts["near"], [np.sqrt(3.0)], rtol=1e-12)
    np.testing.assert_allclose(parts["far"], [np.sqrt(16.0 / 3.0)], rtol=1e-12)
    np.testing.assert_allclose(parts["near"] ** 2 + parts["far"] ** 2, parts["total"] ** 2)


def test_the_tool_band_is_the_closest_distance_to_a_tool_facet_in_any_frame():
    """A unit quad tool in z = 0: a free vertex 0.3 above its middle is near (r = 0.5), one 1.0
    beside its edge is not, one that passes 0.2 under it in the second frame only is; a
    non-kinematic facet next to the far vertex does not count."""
    from types import SimpleNamespace

    tool = [[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]]
    frame0 = np.array(tool + [[0.5, 0.5, 0.3], [2.0, 0.5, 0.0], [0.5, 0.5, 5.0],
                              [2.1, 0.5, 0.0], [2.2, 0.5, 0.0], [2.1, 0.6, 0.0]])
    frame1 = frame0.copy()
    frame1[6] = [0.5, 0.5, -0.2]
    scene = SimpleNamespace(facets=np.array([[0, 1, 2, 3], [7, 8, 9, 9]]),
                            facet_mask=np.array([True, True]),
                            facet_kinematic=np.array([True, False]))
    free = np.array([False] * 4 + [True, True, True, False, False, False])
    got = error_shape.tool_band(np.stack([frame0, frame1]).astype(np.float32), scene, free, 0.5)
    np.testing.assert_array_equal(got, [True, False, True])
    no_tool = SimpleNamespace(facets=scene.facets, facet_mask=scene.facet_mask,
                              facet_kinematic=np.array([False, False]))
    assert not error_shape.tool_band(frame0[None], no_tool, free, 0.5).any()
