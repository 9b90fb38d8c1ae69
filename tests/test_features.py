"""`features.body_affine_fit` (each body's affine least-squares fit of a vertex field) and
`features.scripted_fit` (that fit of the scripted motion)."""

import chex
import jax.numpy as jnp
import numpy as np
import pytest

from maven_jax import features, meshgen, scene


def _two_bars(offset: float = 0.0):
    """Two disjoint 6 x 2 x 2 hex bars (two bodies) in a padded scene, and their positions."""
    pts, hexes = meshgen.hex_box((6, 2, 2), size=(6.0, 1.0, 1.0))
    two = np.concatenate([pts, pts + [0.0, 5.0, 0.0]]) + offset
    sc = scene.make_scene(two, np.zeros(len(two)), None,
                          np.concatenate([hexes, hexes + len(pts)]))
    pos = np.zeros((sc.node_type.shape[0], 3), np.float32)
    pos[: len(two)] = two
    return sc, pos, len(pts)


def _affine_motion(pos, n, rng):
    """Per-body affine velocities: translation, rotation rate and stretch, different per body."""
    vel = np.zeros_like(pos, dtype=np.float64)
    for body in (slice(0, n), slice(n, 2 * n)):
        x = pos[body] - pos[body].mean(0)
        w = rng.normal(size=3) * 0.02  # small rotation rate: v = w x r is linear in r
        stretch = np.diag(rng.normal(size=3) * 0.01)
        vel[body] = rng.normal(size=3) * 0.1 + np.cross(w, x) + x @ stretch.T
    return vel


class BodyAffineFitTest(chex.TestCase):
    @chex.variants(with_jit=True, without_jit=True)
    def test_recovers_each_bodys_affine_motion(self):
        for offset in (0.0, 1e4):
            sc, rest, n = _two_bars(offset)
            pos = rest + 0.5  # a displaced state: the fit is affine in the rest coordinates
            vel = _affine_motion(rest, n, np.random.default_rng(0))
            prev = (pos - vel).astype(np.float32)
            measured = pos - prev  # rounded at the offset
            fit = np.asarray(self.variant(features.body_affine_fit)(
                sc, jnp.asarray(measured), jnp.asarray(sc.vertex_mask)))
            measured = measured[: 2 * n]
            tol = 1e-5 + 4 * np.finfo(np.float32).eps * (abs(offset) + 10)
            np.testing.assert_allclose(fit[: 2 * n], measured, atol=tol)
            assert np.all(fit[2 * n:] == 0.0)  # padding


def test_averages_independent_noise_as_least_squares_predicts():
    """On pure noise of std s the fit's RMS at the vertices is s sqrt(p / n) (mean leverage of
    a least-squares fit with p = 4 coefficients per component over n vertices)."""
    sc, pos, n = _two_bars()
    rng = np.random.default_rng(1)
    errs = []
    for _ in range(20):
        noise = (0.1 * rng.normal(size=pos.shape)).astype(np.float32)
        fit = np.asarray(features.body_affine_fit(sc, jnp.asarray(noise),
                                                  jnp.asarray(sc.vertex_mask)))
        errs.append(np.mean(fit[: 2 * n] ** 2))
    expected = 0.1 * np.sqrt(4 / n)
    assert np.sqrt(np.mean(errs)) == pytest.approx(expected, rel=0.15)
    assert np.sqrt(np.mean(errs)) < 0.1 / 3  # 63 vertices a body: well below the noise


def test_flat_body_gets_a_finite_fit():
    """A body whose vertices lie in a plane (a kinematic plate: rank-2 spread) gets a finite fit
    that reproduces an in-plane affine motion; the bar beside it keeps its own fit."""
    pts, hexes = meshgen.hex_box((4, 1, 1), size=(4.0, 1.0, 1.0))
    plate = np.array([[0, 0, -0.5], [4, 0, -0.5], [4, 1, -0.5], [0, 1, -0.5]], np.float32)
    allpts = np.concatenate([pts, plate]).astype(np.float32)
    node_type = np.r_[np.zeros(len(pts)), np.ones(4)].astype(np.int32)
    obstacle = np.array([[0, 2, 1], [0, 3, 2]]) + len(pts)
    sc = scene.make_scene(allpts, node_type, None, hexes, obstacle)
    pos = np.zeros((sc.node_type.shape[0], 3), np.float32)
    pos[: len(allpts)] = allpts
    vel = np.zeros_like(pos)
    vel[: len(pts)] = 0.2
    vel[len(pts): len(allpts)] = 0.01 * plate @ np.array([[1, 2, 0], [0, 1, 0], [0, 0, 0]]).T + 0.3
    fit = np.asarray(features.body_affine_fit(sc, jnp.asarray(vel), jnp.asarray(sc.vertex_mask)))
    assert np.all(np.isfinite(fit))
    np.testing.assert_allclose(fit[: len(allpts)], vel[: len(allpts)], atol=1e-5)


def test_scripted_fit_is_the_stretch_field_of_a_bar_pulled_at_one_end():
    """A bar held at x = 0 and pulled along x at x = L (kinematic end faces): the fit of the
    script is the uniform-stretch velocity c X / L at every vertex of the bar; a second,
    unscripted bar gets 0."""
    pts, hexes = meshgen.hex_box((8, 2, 2), size=(8.0, 1.0, 1.0))
    two = np.concatenate([pts, pts + [0.0, 5.0, 0.0]])
    ends = (pts[:, 0] == 0.0) | (pts[:, 0] == 8.0)
    node_type = np.r_[np.where(ends, 3, 0), np.zeros(len(pts))].astype(np.int32)
    sc = scene.make_scene(two, node_type, None, np.concatenate([hexes, hexes + len(pts)]))
    pos = np.zeros((sc.node_type.shape[0], 3), np.float32)
    pos[: len(two)] = two
    stretch = np.zeros_like(pos)
    stretch[: len(pts), 0] = 0.05 * pts[:, 0] / 8.0
    next_pos = pos + np.where((sc.node_type == 3)[:, None], stretch, 7.0)  # NORMAL rows: unused
    fit = np.asarray(features.scripted_fit(sc, jnp.asarray(pos), jnp.asarray(next_pos)))
    np.testing.assert_allclose(fit[: len(pts)], stretch[: len(pts)], atol=1e-6)
    assert np.all(fit[len(pts):] == 0.0)


def test_scripted_fit_of_one_planar_clamp_face_is_its_translation():
    """Only the end face x = L scripted (a planar set), the bar rotated off the axes: every
    vertex of the bar gets the face's translation, with no slope along the face normal (where
    the face has no spread, round-off must not make one)."""
    pts, hexes = meshgen.hex_box((8, 2, 2), size=(80.0, 10.0, 10.0))
    rot, _ = np.linalg.qr(np.random.default_rng(3).normal(size=(3, 3)))
    moved = (pts @ rot.T + 1000.0).astype(np.float32)
    node_type = np.where(pts[:, 0] == 80.0, 3, 0).astype(np.int32)
    sc = scene.make_scene(moved, node_type, None, hexes)
    pos = np.zeros((sc.node_type.shape[0], 3), np.float32)
    pos[: len(pts)] = moved
    shift = np.array([0.03, -0.02, 0.05], np.float32)
    fit = np.asarray(features.scripted_fit(sc, jnp.asarray(pos), jnp.asarray(pos + shift)))
    tol = 2 * np.finfo(np.float32).eps * 1100  # the script's own round-off at the offset
    np.testing.assert_allclose(fit[: len(pts)], np.broadcast_to(shift, (len(pts), 3)), atol=tol)
