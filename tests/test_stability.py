"""Numerical stability on hard cases (issue 7): long rollouts, far-away and rotated scenes,
degenerate elements, contact edge cases, float32 vs float64, extreme-input gradients.

One small MAVEN (latent 16, 2 layers) is trained briefly on a miniature MBD-like scene (a hex
bar over a moving die, `experiments.research.benchmark.scenes.mbd_scene`) with the pipeline's
own train step; every test reuses it. Scenes keep one bucket where possible so the rollout compiles
once. docs/stability.md states what the suite found.
"""

from __future__ import annotations

import os
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path
from typing import NamedTuple

import flax.serialization
import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from experiments import factory, rollouts
from experiments import input_pipeline as ip
from experiments.research.benchmark import scenes
from maven_jax import features
from maven_jax import scene as scene_lib
from maven_jax.contact import facet_distance, find_facet_contacts
from maven_jax.data import NodeType
from maven_jax.simulator import Simulator, State, first_nonfinite, model_config

# One xdist worker runs this module (`--dist loadgroup`): `trained` trains once, not per worker.
pytestmark = pytest.mark.xdist_group("test_stability")
HORIZON = 8  # frames of the training trajectory
ROLLOUT = 2 * HORIZON  # every rollout here: twice the training horizon
TRAIN_STEPS = 30
CELLS, SIZE = (1, 2, 4), (2.0, 6.0, 20.0)


def _episode(traj: dict, spec, bucket=None) -> ip.Episode:
    """A trajectory dict padded to `bucket` (its own by default) as the pipeline does."""
    scene = scene_lib.scene_from_trajectory(traj, bucket=bucket)
    v = scene.bucket.vertices
    fields = np.concatenate([traj[f] for f in spec.fields], -1)
    return ip.Episode(scene, scene_lib.pad_vertices(traj["world_pos"], v, 1),
                      scene_lib.pad_vertices(fields, v, 1), traj["mesh_pos"].shape[0])


def _model_and_episode():
    """The stability suite's model (untrained) and episode; also used by the float64 child."""
    spec = scenes.data_spec("mbd")
    sim = Simulator(model_config("maven", latent=16, layers=2), spec)
    return sim, _episode(scenes.mbd_scene(HORIZON, CELLS, SIZE).traj, spec)


class Trained(NamedTuple):
    sim: Simulator
    variables: dict
    episode: ip.Episode
    state: factory.TrainState  # the pipeline's training state after TRAIN_STEPS steps
    step: Callable  # the pipeline's jitted train step (donates its state argument)
    batch: ip.Batch


@pytest.fixture(scope="module")
def trained(train_steps) -> Trained:
    """MAVEN 16 x 2 after normaliser warm-up and 30 Adam steps with the pipeline's train step."""
    sim, ep = _model_and_episode()
    batch = ip.make_batch([ep], np.array([[0, t] for t in range(1, HORIZON - 1)]))
    tx = optax.adam(1e-3)
    state = factory.init_state(sim, tx, batch, seed=0)
    state = state.replace(norm=train_steps.make_warmup_step(sim)(state.norm, batch,
                                                           jax.random.PRNGKey(1)))
    step = train_steps.make_train_step(sim, tx)
    losses = []
    for _ in range(TRAIN_STEPS):
        state, metrics = step(state, batch)
        losses.append(float(metrics["loss"]))
    assert losses[-1] < losses[0], "brief training did not reduce the loss"
    return Trained(sim, {"params": state.params, "norm": state.norm}, ep, state, step, batch)


@pytest.fixture(scope="module")
def rollout(trained):
    """The jitted rollout, always over ROLLOUT steps (one compile per bucket and dtype)."""
    roll = jax.jit(trained.sim.rollout)
    return lambda variables, ep, state=None: roll(variables, ep.scene,
                                                  state or rollouts.initial_state(ep),
                                                  _kinematic(ep, ROLLOUT))


def _kinematic(ep: ip.Episode, steps: int) -> np.ndarray:
    """Frames 2..steps+1 of the script, extended by continuing the last kinematic velocity."""
    wp = ep.world_pos
    v = wp[-1] - wp[-2]
    extra = [wp[-1] + (k + 1) * v for k in range(max(0, steps + 2 - len(wp)))]
    return np.concatenate([wp, np.asarray(extra).reshape(-1, *wp.shape[1:])])[2:steps + 2]


def _real(ep: ip.Episode) -> np.ndarray:
    return np.asarray(ep.scene.vertex_mask)


def _assert_finite_rollout(ep: ip.Episode, traj, info) -> None:
    real = _real(ep)
    assert np.all(np.asarray(info.finite))
    assert np.all(np.isfinite(np.asarray(traj.pos)[:, real]))
    assert np.all(np.isfinite(np.asarray(traj.fields)[:, real]))


def test_rollout_of_twice_the_training_horizon_stays_finite(trained, rollout):
    ep = trained.episode
    traj, info = rollout(trained.variables, ep)
    assert traj.pos.shape[0] == ROLLOUT
    _assert_finite_rollout(ep, traj, info)
    # the trained model stays near the data: no vertex leaves a box 10x the bar's size
    extent = np.ptp(ep.world_pos[0][_real(ep)], axis=0).max()
    assert np.abs(np.asarray(traj.pos)[:, _real(ep)]).max() < 10 * extent


def _rotation(seed: int) -> np.ndarray:
    q, r = np.linalg.qr(np.random.default_rng(seed).standard_normal((3, 3)))
    q = q * np.sign(np.diag(r))
    return q if np.linalg.det(q) > 0 else -q


def _transformed(ep: ip.Episode, rot: np.ndarray, shift: float) -> ip.Episode:
    """The same episode rotated about the origin by `rot` and shifted by `shift` on every axis
    (rest positions too; padded vertices stay at 0)."""
    real = _real(ep)[:, None]
    move = lambda x: np.where(real, x @ rot.T + shift, x).astype(np.float32)
    scene = ep.scene.replace(mesh_pos=move(np.asarray(ep.scene.mesh_pos)))
    return ep._replace(scene=scene, world_pos=np.stack([move(f) for f in ep.world_pos]))


@pytest.mark.parametrize("case", ["shift_1e4", "rotation_0", "rotation_1", "rotation_2"])
def test_shifted_or_rotated_scene_runs_finite(trained, rollout, case):
    """A scene 1e4 units away, or randomly rotated, rolls out finite. The shift also keeps the
    first step's displacement: float32 at 1e4 has a spacing of ~1e-3, so the features, and the
    prediction, may move by a few spacings; the bound is 1e-2 of the bar's thickness."""
    ep = trained.episode
    rot = np.eye(3) if case == "shift_1e4" else _rotation(int(case[-1]))
    shift = 1e4 if case == "shift_1e4" else 0.0
    moved = _transformed(ep, rot, shift)
    traj, info = rollout(trained.variables, moved)
    _assert_finite_rollout(ep, traj, info)
    if shift:
        base, _ = rollout(trained.variables, ep)
        dx = np.asarray(traj.pos[0]) - moved.world_pos[1]
        dx0 = np.asarray(base.pos[0]) - ep.world_pos[1]
        assert np.abs(dx - dx0)[_real(ep)].max() < 1e-2 * SIZE[0]


def _degenerate_positions(ep: ip.Episode) -> np.ndarray:
    """Frame 1 with the bar's first hex nearly inverted (its top face pushed to 1e-6 of its
    height above the bottom, one top vertex 1e-6 below it) and one boundary facet collapsed to a
    point (zero-area slivers around it)."""
    pos = ep.world_pos[1].copy()
    scene = ep.scene
    cell = np.asarray(scene.cells[0])
    bottom, top = cell[:4], cell[4:]
    height = pos[top] - pos[bottom]
    pos[top] = pos[bottom] + 1e-6 * height
    pos[top[0]] = pos[bottom[0]] - 1e-6 * height[0]
    facet = np.asarray(scene.facets)[np.asarray(scene.facet_mask & ~scene.facet_kinematic)][-1]
    pos[facet] = pos[facet[0]]
    return pos


def _finite_tree(tree) -> bool:
    return all(bool(jnp.all(jnp.isfinite(x))) for x in jax.tree_util.tree_leaves(tree)
               if jnp.issubdtype(x.dtype, jnp.floating))


def test_slivers_and_nearly_inverted_hex_give_finite_geometry_and_predictions(trained, rollout):
    ep = trained.episode
    pos = _degenerate_positions(ep)
    geom = jax.jit(features.step_geometry)(ep.scene, jnp.asarray(pos))
    assert _finite_tree(geom)
    volume = np.asarray(geom.cell)[0, 0]
    assert abs(volume) < 1e-5 * float(np.asarray(geom.cell)[0, 2]), "hex 0 is not degenerate"
    lengths = np.linalg.norm(np.asarray(geom.facet_normal), axis=-1)
    assert np.all((np.abs(lengths - 1) < 1e-5) | (lengths == 0))
    assert np.any(lengths[np.asarray(ep.scene.facet_mask)] == 0), "no zero-area facet made"
    start = State(ep.world_pos[0], pos, ep.fields[1])
    traj, info = rollout(trained.variables, ep, start)
    _assert_finite_rollout(ep, traj, info)


def test_gradients_finite_for_extreme_inputs(trained):
    """Degenerate elements, a 1e3-unit jump of four vertices in one frame and stress values of
    1e6, all at once, through the pipeline's own train step: finite, non-zero gradients and
    finite updated parameters."""
    ep, batch = trained.episode, trained.batch
    wp = np.asarray(batch.sample.world_pos).copy()
    wp[:, 1] = _degenerate_positions(ep)
    wp[:, 2, :4] += 1e3
    fields = np.asarray(batch.sample.fields).copy()
    fields[..., 0] = 1e6
    extreme = batch._replace(sample=batch.sample._replace(world_pos=wp, fields=fields))
    state = jax.tree_util.tree_map(jnp.copy, trained.state)  # the step donates its input
    new, metrics = trained.step(state, extreme)
    assert np.isfinite(float(metrics["grad_norm"])) and float(metrics["grad_norm"]) > 0
    assert np.isfinite(float(metrics["loss"]))
    assert _finite_tree(new.params)


def _die_moved(ep: ip.Episode, dx: float) -> ip.Episode:
    """The episode with the kinematic die translated by dx along x in every frame."""
    kin = (np.asarray(ep.scene.node_type) == 1)[:, None]
    shift = np.where(kin, np.float32([dx, 0, 0]), 0).astype(np.float32)
    return ep._replace(world_pos=ep.world_pos + shift)


def test_zero_contacts_are_reported_not_crashed(trained, rollout):
    ep = trained.episode
    traj, info = rollout(trained.variables, _die_moved(ep, -100.0))
    assert np.all(np.asarray(info.num_contacts) == 0)
    assert np.all(np.asarray(info.contact_overflow) == 0)
    _assert_finite_rollout(ep, traj, info)


def test_contact_capacity_overflow_is_reported_not_crashed(trained, rollout):
    """The die pressed onto the bar finds N > 4 pairs with the default capacity and reports no
    overflow; with capacity 4 the same rollout still runs, finite, and reports an overflow."""
    ep = trained.episode
    near = _die_moved(ep, 0.09)
    _, full = rollout(trained.variables, near)
    assert int(full.num_contacts[0]) > 4 and int(full.contact_overflow[0]) == 0
    small_scene = scene_lib.scene_from_trajectory(
        scenes.mbd_scene(HORIZON, CELLS, SIZE).traj,
        bucket=ep.scene.bucket._replace(contacts=4, world_edges=4))
    small = near._replace(scene=small_scene)
    traj, info = rollout(trained.variables, small)
    assert int(info.contact_overflow[0]) > 0
    _assert_finite_rollout(ep, traj, info)


def _rollout_float64(variables: dict, workdir) -> np.ndarray:
    """Positions of the same rollout in a child process with JAX_ENABLE_X64=1 from the start
    (switching x64 inside one process trips JAX's cached index constants)."""
    (workdir / "variables.msgpack").write_bytes(flax.serialization.msgpack_serialize(
        flax.serialization.to_state_dict(jax.device_get(variables))))
    code = (
        "import sys, flax.serialization, jax, jax.numpy as jnp, numpy as np\n"
        "from experiments import rollouts\n"
        "from experiments import input_pipeline as ip\n"
        "from tests.test_stability import ROLLOUT, _kinematic, _model_and_episode\n"
        "assert jax.config.jax_enable_x64\n"
        "sim, ep = _model_and_episode()\n"
        "target = jax.eval_shape(sim.init, jax.random.PRNGKey(0), ep.scene, ip.sample_at(ep, 1))\n"
        "state = flax.serialization.msgpack_restore(open(sys.argv[1], 'rb').read())\n"
        "v = flax.serialization.from_state_dict(target, state)\n"
        "wide = lambda x: jnp.asarray(x, jnp.float64) if np.asarray(x).dtype.kind == 'f' "
        "else jnp.asarray(x)\n"
        "v, ep = jax.tree_util.tree_map(wide, (v, ep))\n"
        "traj, _ = jax.jit(sim.rollout)(v, ep.scene, rollouts.initial_state(ep), "
        "wide(_kinematic(ep, ROLLOUT)))\n"
        "assert traj.pos.dtype == jnp.float64\n"
        "np.save(sys.argv[2], np.asarray(traj.pos))\n"
    )
    env = dict(os.environ, JAX_ENABLE_X64="1", JAX_PLATFORMS="cpu")
    out = workdir / "pos64.npy"
    proc = subprocess.run([sys.executable, "-c", code, str(workdir / "variables.msgpack"),
                           str(out)], cwd=Path(__file__).resolve().parents[1], env=env,
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return np.load(out)


def test_float32_and_float64_rollouts_agree(trained, rollout, tmp_path):
    """The trained model and inputs rolled out in float32 and in float64 agree over the first
    N = 6 steps to 2.5e-3 of the bar's thickness (5e-3 mm; measured ~1e-3, about 1.5 % of one
    step's displacement). The float32 error starts at the velocity input x^t - x^{t-1}, a
    difference of positions ~1e4 times larger (relative error ~1e-3 after normalisation), and
    this briefly trained model roughly doubles it every 1-2 steps, so the bound is stated for
    N steps, not for the whole rollout."""
    ep = trained.episode
    n = 6
    pos32 = np.asarray(rollout(trained.variables, ep)[0].pos, np.float64)[:n]
    pos64 = _rollout_float64(trained.variables, tmp_path)[:n]
    real = _real(ep)
    err = np.abs(pos32 - pos64)[:, real].max()
    moved = np.abs(pos64[-1] - ep.world_pos[1])[real].max()
    assert moved > 1e-2 * SIZE[0], "the rollout should move the bar"
    assert err < 2.5e-3 * SIZE[0], f"float32 vs float64 differ by {err} within {n} steps"


def test_contact_search_on_a_paper_size_scene_matches_a_numpy_broad_phase():
    """MBD size (1,368 facets, a few hundred pairs near the die's apex): the on-device search finds
    exactly the pairs of a numpy AABB broad phase over eligible receivers x senders followed by
    the exact facet distance, in (receiver, sender) order, with no overflow."""
    traj = scenes.mbd_scene(4).traj
    scene = scene_lib.scene_from_trajectory(traj)
    pos = scene_lib.pad_vertices(traj["world_pos"][3], scene.bucket.vertices)
    radius = scenes.data_spec("mbd").r_facet
    got = find_facet_contacts(scene, jnp.asarray(pos), radius, scene.contact_capacity)
    x = pos[np.asarray(scene.facets)]
    lo, hi = x.min(1), x.max(1)
    eligible = np.asarray(scene.facet_mask & scene.facet_contact)
    recv = np.nonzero(eligible & ~np.asarray(scene.facet_kinematic))[0]
    send = np.nonzero(eligible)[0]
    body = np.asarray(scene.facet_body)
    r, s = np.meshgrid(recv, send, indexing="ij")
    box = np.all((lo[r] <= hi[s] + radius) & (lo[s] <= hi[r] + radius), -1) & (body[r] != body[s])
    r, s = r[box], s[box]
    d = np.asarray(facet_distance(jnp.asarray(x[r]), jnp.asarray(x[s])))
    want = sorted(zip(r[d <= radius].tolist(), s[d <= radius].tolist()))
    mask = np.asarray(got.mask)
    found = list(zip(np.asarray(got.receivers)[mask].tolist(),
                     np.asarray(got.senders)[mask].tolist()))
    assert int(got.overflow) == 0 and len(want) > 100
    assert found == want


def test_nonfinite_rollout_reports_first_bad_step_and_vertex(trained, rollout):
    """A die vertex whose scripted position is NaN from step K on: the rollout reports step K
    and the lowest-index bad vertex, as recomputed on the host from the trajectory (a vertex
    next to the die may go bad in the same step); a finite rollout reports None."""
    ep = trained.episode
    die = int(np.nonzero(np.asarray(ep.scene.node_type) == int(NodeType.OBSTACLE))[0][0])
    k = 3
    world = ep.world_pos.copy()
    world[2 + k:, die] = np.nan  # frame 2 + t is the script of step t
    traj, info = rollout(trained.variables, ep._replace(world_pos=world))
    real = _real(ep)
    bad = real & ~(np.isfinite(np.asarray(traj.pos)).all(-1)
                   & np.isfinite(np.asarray(traj.fields)).all(-1))
    assert not bad[:k].any() and bad[k, die]
    assert first_nonfinite(info) == (k, int(np.argmax(bad[k])))
    assert first_nonfinite(rollout(trained.variables, ep)[1]) is None
