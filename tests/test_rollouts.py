"""Rollouts shared by evaluation and checkpoint selection (`experiments.rollouts`), the
model-free predictors, and the acceleration and fit targets: against analytic values (constant
velocity is exact on uniform motion, the scripted fit on affine motion, a zero correction is the
predictor it corrects) and a second method (vmapped = one by one, the fit by numpy lstsq over
scipy's connected components)."""

from __future__ import annotations

import jax
import numpy as np
import pytest
from conftest import lstsq_scripted_fit
from test_simulator import random_variables

from experiments import input_pipeline as ip
from experiments import metrics, rollouts
from experiments.research.benchmark import scenes
from maven_jax import scene as scene_lib
from maven_jax.simulator import Simulator, model_config


def _episode(traj: dict, spec, frames: int | None = None) -> ip.Episode:
    scene = scene_lib.scene_from_trajectory(traj)
    v = scene.bucket.vertices
    fields = np.concatenate([traj[f] for f in spec.fields], -1)
    wp = traj["world_pos"][:frames]
    return ip.Episode(scene, scene_lib.pad_vertices(wp, v, 1),
                      scene_lib.pad_vertices(fields[:frames], v, 1), traj["mesh_pos"].shape[0])


@pytest.fixture(scope="module")
def setup():
    spec = scenes.data_spec("mbd")
    traj = scenes.mbd_scene(10, (1, 2, 4), (2.0, 6.0, 20.0)).traj
    sim = Simulator(model_config("maven", latent=8, layers=1), spec)
    eps = [_episode(traj, spec), _episode(traj, spec, frames=7)]  # two horizons, one bucket
    variables = random_variables(sim, eps[0].scene, ip.sample_at(eps[0], 1))
    return sim, eps, variables


def test_constant_velocity_is_exact_on_uniform_motion(setup):
    _, eps, _ = setup
    ep = eps[0]
    v = np.float32(0.01) * np.array([1.0, -2.0, 0.5], np.float32)
    steps = np.arange(ep.num_frames, dtype=np.float32)[:, None, None]
    moving = ep._replace(world_pos=ep.world_pos[:1] + steps * v)
    pos, _ = rollouts.constant_velocity(moving, moving.num_frames - 2)
    err = rollouts.frame_errors(moving, pos, np.zeros((len(pos), pos.shape[1], 2)), ())
    np.testing.assert_allclose(err["pos"], 0.0, atol=1e-5)


def test_batched_rollouts_equal_single_rollouts(setup):
    """vmapped rollouts over two horizons equal one-by-one rollouts. The untrained network's
    position head is scaled down so each step moves vertices by ~1 % of what it would: at full
    size a random network's rollout amplifies round-off ~10x per step (the two compiled paths
    order their sums differently), which a comparison of whole trajectories would measure
    instead of the batching."""
    sim, eps, variables = setup
    variables = jax.tree_util.tree_map(np.asarray, variables)
    head = variables["params"]["decoder"]["pos_head"]
    variables["params"]["decoder"]["pos_head"] = jax.tree_util.tree_map(lambda w: 0.01 * w, head)
    outs = rollouts.run_rollouts(sim, variables, eps)
    single = jax.jit(sim.rollout)
    for ep, out in zip(eps, outs):
        n = ep.num_frames - 2
        assert out.pos.shape[0] == n and out.finite.all()
        traj, _ = single(variables, ep.scene, rollouts.initial_state(ep),
                         rollouts.scripted_positions(ep, n))
        np.testing.assert_allclose(out.pos, np.asarray(traj.pos), rtol=1e-5, atol=1e-5)
        np.testing.assert_allclose(out.fields, np.asarray(traj.fields), rtol=1e-5, atol=1e-4)


@pytest.mark.parametrize("target, predictor", [("acceleration", rollouts.constant_velocity),
                                               ("fit", rollouts.scripted_fit)])
def test_a_zero_correction_is_the_model_free_predictor_it_corrects(setup, target, predictor):
    """With the acceleration (fit) target an all-zero network output (zeroed position head,
    identity normaliser) integrates to exactly constant velocity (the scripted fit)."""
    _, eps, _ = setup
    sim = Simulator(model_config("maven", latent=8, layers=1, target=target),
                    scenes.data_spec("mbd"))
    ep = eps[0]
    variables = random_variables(sim, ep.scene, ip.sample_at(ep, 1), seed=1)
    head = variables["params"]["decoder"]["pos_head"]
    variables["params"]["decoder"]["pos_head"] = jax.tree_util.tree_map(np.zeros_like, head)
    out = rollouts.run_rollouts(sim, variables, [ep])[0]
    expected, _ = predictor(ep, ep.num_frames - 2)
    normal = rollouts.normal_mask(ep.scene)
    np.testing.assert_allclose(out.pos[:, normal], expected[:, normal], atol=2e-5)


def test_unknown_target_is_refused():
    with pytest.raises(ValueError,
                       match="unknown target 'jerk'; known: velocity, acceleration, fit"):
        Simulator(model_config("maven", target="jerk"), scenes.data_spec("mbd"))


def test_errors_spread_and_selection_score():
    a = {"pos": np.full(60, 1.0), "stress": np.full(60, 2.0)}
    b = {"pos": np.r_[np.full(50, 3.0), np.full(10, 9.0)], "stress": np.full(60, 2.0)}
    s = rollouts.spread([a, b])
    assert s["rmse_50_std"]["pos"] == pytest.approx(1e3)  # per-trajectory 1 and 3 (x10³)
    assert s["rmse_all_std"]["pos"] == pytest.approx(1.5e3)  # 1 and 4
    assert s["rmse_all_std"]["stress"] == 0.0
    err = rollouts.position_errors([a, b])
    assert err["rmse_all"] == pytest.approx(
        metrics.SCALE * metrics.dataset_error([a["pos"], b["pos"]]))
    assert err["rmse_50"] == pytest.approx(2e3)  # (50 x 1 + 50 x 3) / 100 frames
    # the worse horizon relative to the better model-free predictor ranks checkpoints
    c = {"pos": np.full(60, 2.5), "stress": np.full(60, 2.0)}
    best = rollouts.best_model_free({"x": [a, b], "y": [c, c]})
    assert best == pytest.approx({"rmse_50": 2e3, "rmse_all": 2.5e3})
    assert rollouts.selection_score({"rmse_50": 1e3, "rmse_all": 3e3}, best) == pytest.approx(1.2)
    assert rollouts.selection_score({"rmse_50": 3e3, "rmse_all": 1e3}, best) == pytest.approx(1.5)
    assert rollouts.selection_score(rollouts.position_errors([a, None]), best) == float("inf")


def test_scripted_fit_matches_an_independent_lstsq(setup):
    """The scripted-fit predictor on a trajectory whose kinematic vertices move at random: each
    NORMAL vertex's path is the running sum of its body's numpy lstsq fit of the script."""
    _, eps, _ = setup
    ep = eps[0]
    traj = scenes.mbd_scene(10, (1, 2, 4), (2.0, 6.0, 20.0)).traj
    rng = np.random.default_rng(3)
    n = ep.num_frames - 2
    real = traj["mesh_pos"].shape[0]
    wp = ep.world_pos.copy()
    wp[:, :real] += np.cumsum(1e-3 * rng.standard_normal((ep.num_frames, real, 3)), 0)
    ep = ep._replace(world_pos=wp.astype(np.float32))
    pos, fields = rollouts.scripted_fit(ep, n)
    expected = wp[1, :real] + np.cumsum(lstsq_scripted_fit(traj, wp[1:, :real]), 0)
    normal = rollouts.normal_mask(ep.scene)[:real]
    np.testing.assert_allclose(pos[:, :real][:, normal], expected[:, normal], atol=2e-5)
    kin = ~normal
    np.testing.assert_array_equal(pos[:, :real][:, kin], wp[2:, :real][:, kin])
    np.testing.assert_array_equal(fields, np.repeat(ep.fields[1:2], n, 0))


def test_scripted_fit_is_exact_on_affine_motion_and_still_without_motion(setup):
    """A body moved by one affine map (its kinematic vertices too) is predicted exactly; with
    the kinematic vertices at rest the bodies stand still. The bar's clamped vertices lie in
    the plane z = 0, so the map has no slope along z (which they could not tell)."""
    _, eps, _ = setup
    ep = eps[0]
    rest = ep.scene.mesh_pos
    a = np.array([[0.01, 0.002, 0.0], [0.0, -0.004, 0.0], [0.003, 0.001, 0.0]], np.float32)
    t = np.arange(ep.num_frames, dtype=np.float32)[:, None, None]
    moving = ep._replace(world_pos=(rest + t * (rest @ a.T + [0.05, 0.0, -0.02])).astype(
        np.float32))
    n = ep.num_frames - 2
    pos, _ = rollouts.scripted_fit(moving, n)
    err = rollouts.frame_errors(moving, pos, np.zeros((n, pos.shape[1], 2)), ())
    np.testing.assert_allclose(err["pos"], 0.0, atol=2e-5)
    still = ep._replace(world_pos=np.repeat(ep.world_pos[1:2], ep.num_frames, 0))
    pos, _ = rollouts.scripted_fit(still, n)
    normal = rollouts.normal_mask(ep.scene)
    np.testing.assert_allclose(pos[:, normal], np.repeat(still.world_pos[1:2, normal], n, 0),
                               atol=1e-6)


def test_scripted_fit_of_different_lengths_shares_one_program(setup):
    """The fit's steps are padded with still ones to their padding bucket (16 for up to 16
    steps): the padded result is the unpadded one, and once a script of 7 steps has compiled,
    one of 5 steps (the same bucket) compiles nothing."""
    _, eps, _ = setup
    ep = eps[0]
    rng = np.random.default_rng(5)
    script = (ep.world_pos[1] + np.cumsum(1e-3 * rng.standard_normal((8, *ep.world_pos.shape[1:])),
                                          0)).astype(np.float32)
    np.testing.assert_allclose(rollouts._fit_of_script(ep.scene, script),
                               np.asarray(rollouts._fit_steps(ep.scene, script)), atol=1e-7)
    before = rollouts._fit_steps._cache_size()
    short = rollouts._fit_of_script(ep.scene, script[:6])
    assert short.shape == (5, *script.shape[1:])
    rollouts._fit_of_script(ep.scene, script)
    assert rollouts._fit_steps._cache_size() == before


def test_pushforward_rolls_the_model_over_the_earlier_frames(setup):
    """k pushforward frames = k model steps before the trained window: with the constant-velocity
    model (acceleration target, zero head) on uniform motion they reproduce the true frames, and
    with k = 0 the sample is unchanged."""
    _, eps, _ = setup
    spec = scenes.data_spec("mbd")
    sim = Simulator(model_config("maven", latent=8, layers=1, target="acceleration"), spec)
    ep = eps[0]
    steps = np.arange(ep.num_frames, dtype=np.float32)[:, None, None]
    ep = ep._replace(world_pos=ep.world_pos[:1] + steps * np.float32(0.01))
    variables = random_variables(sim, ep.scene, ip.sample_at(ep, 1), seed=1)
    head = variables["params"]["decoder"]["pos_head"]
    variables["params"]["decoder"]["pos_head"] = jax.tree_util.tree_map(np.zeros_like, head)
    plain = ip.sample_at(ep, 5)
    assert sim.pushforward(variables, ep.scene, plain) is plain
    pushed = sim.pushforward(variables, ep.scene, ip.sample_at(ep, 5, history=3))
    real = np.asarray(ep.scene.vertex_mask)  # padding rows are not moved by a step
    np.testing.assert_allclose(np.asarray(pushed.world_pos)[:, real], plain.world_pos[:, real],
                               atol=1e-5)
    assert pushed.fields.shape == plain.fields.shape
    with pytest.raises(ValueError, match=r"window t=3 outside \[4, 8\]"):
        ip.sample_at(ep, 3, history=3)


def test_stack_puts_a_list_of_trees_on_a_new_axis():
    tree = {"a": np.arange(3), "b": (np.ones((2, 2)),)}
    out = rollouts.stack([tree] * 4)
    assert out["a"].shape == (4, 3) and out["b"][0].shape == (4, 2, 2)
    np.testing.assert_array_equal(out["a"][3], tree["a"])


def test_a_rollout_that_overflows_its_contact_slots_is_run_again_with_more(setup):
    """With 1 pair slot the search overflows; the rollout comes back with no overflow and equal
    to the one with the scene's own (ample) slots, and it was re-run with grown slots (a spy on
    the batched rollout sees the capacities)."""
    sim, eps, variables = setup
    ep = eps[1]
    assert ep.scene.has_contact
    ample = rollouts.run_rollouts(sim, variables, [ep])[0]
    assert not ample.contact_overflow.any()
    seen, inner = [], rollouts.batched_rollout(sim)

    def spy(variables, scenes, *args):
        seen.append(scenes.contact_capacity)
        return inner(variables, scenes, *args)

    tight = ip.with_capacity([ep], 1)
    out = rollouts.run_rollouts(sim, variables, tight, rollout=spy)[0]
    assert seen[0] == 1 and len(seen) > 1 and seen == sorted(seen)
    assert not out.contact_overflow.any()
    np.testing.assert_allclose(out.pos, ample.pos, atol=1e-5)
