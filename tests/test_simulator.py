"""The simulator contract: no stress head without stress, batched normaliser statistics,
rollout semantics (scripted / clamped / jit / vmap), parameter budgets and the README's Python API
example; the helpers here are shared by the per-model tests (`test_models.py` runs the contract
checks on every registered model)."""

from __future__ import annotations

import functools
import re
from pathlib import Path

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from maven_jax import features
from maven_jax.data import NodeType
from maven_jax.meshgen import hex_box, tet_box
from maven_jax.models import REGISTRY
from maven_jax.scene import Bucket, make_scene, pad_vertices, stack_scenes
from maven_jax.simulator import (
    DataSpec,
    Sample,
    Simulator,
    State,
    centred,
    model_config,
    random_rotation,
)

TINY_DATA = DataSpec(fields=("stress",), input_fields=("stress",), r_facet=0.1, r_world=0.25,
                noise_std=0.01)
SMALL = dict(latent=16, layers=2)


def tiny_trajectory(seed: int = 0, frames: int = 4, plate: bool = True, tets: bool = True,
                    perm=None) -> dict:
    """A 2x2x2 hex box and a 1x1x1 Kuhn tet box (rest positions jittered, so no element has
    distance ties), top layer of the hex box HANDLE, and a kinematic quad plate 0.05 below both
    that rises rigidly. Dataset trajectory format; `perm` relabels all vertices."""
    rng = np.random.default_rng(seed)
    hp, hc = hex_box((2, 2, 2))
    tp, tc = tet_box((1, 1, 1), size=(0.6, 0.6, 0.6), origin=(1.2, 0.0, 0.0))
    if not tets:
        tp, tc = np.zeros((0, 3)), np.zeros((0, 4), np.int64)
    rest = np.concatenate([hp, tp])
    rest = rest + 0.04 * rng.uniform(-1, 1, rest.shape)
    nd = len(rest)
    node_type = np.zeros(nd, np.int32)
    node_type[: len(hp)][hp[:, 2] == 1.0] = int(NodeType.HANDLE)
    motion = 0.01 * rng.standard_normal((frames, nd, 3)).cumsum(0)
    motion[:, node_type == int(NodeType.HANDLE)] = 0.0
    world = rest + motion
    cells_tet, cells_hex, obstacle = tc + len(hp), hc, np.zeros((0, 4), np.int64)
    if plate:
        quad = np.array([[-0.5, -0.5, -0.05], [2.5, -0.5, -0.05], [2.5, 1.5, -0.05],
                         [-0.5, 1.5, -0.05]])
        rise = 0.01 * np.arange(frames)[:, None, None] * [0, 0, 1]
        rest = np.concatenate([rest, quad])
        world = np.concatenate([world, quad + rise], axis=1)
        node_type = np.r_[node_type, np.full(4, int(NodeType.OBSTACLE), np.int32)]
        obstacle = nd + np.arange(4)[None]
    stress = rng.uniform(0, 1, (frames, len(rest), 1))
    traj = {"mesh_pos": rest, "world_pos": world, "node_type": node_type,
            "cells_tet": cells_tet, "cells_hex": cells_hex, "obstacle_facets": obstacle,
            "stress": stress}
    if perm is not None:
        inv = np.argsort(perm)  # new id of old vertex i is perm[i]; old of new j is inv[j]
        for k in ("mesh_pos", "node_type"):
            traj[k] = traj[k][inv]
        for k in ("world_pos", "stress"):
            traj[k] = traj[k][:, inv]
        for k in ("cells_tet", "cells_hex", "obstacle_facets"):
            traj[k] = np.where(traj[k] >= 0, perm[np.maximum(traj[k], 0)], -1)
    return {k: (np.asarray(v, np.float32) if np.asarray(v).dtype.kind == "f" else
                np.asarray(v, np.int32)) for k, v in traj.items()}


def make_case(traj: dict, t: int = 1, bucket: Bucket | None = None, fields=("stress",),
              hierarchy: str | None = None):
    """(scene, sample) of frame t of a trajectory, padded to `bucket`, with the coarse levels a
    model's `Model.hierarchy` names."""
    scene = make_scene(traj["mesh_pos"], traj["node_type"], traj["cells_tet"], traj["cells_hex"],
                       traj["obstacle_facets"], bucket=bucket, hierarchy=hierarchy)
    v = scene.node_type.shape[0]
    wp = pad_vertices(traj["world_pos"][t - 1: t + 2], v, axis=1)
    f = traj["stress"][t: t + 2] if fields else np.zeros((2, len(traj["mesh_pos"]), 0), np.float32)
    return scene, Sample(jnp.asarray(wp), jnp.asarray(pad_vertices(f, v, axis=1)))


@functools.cache
def jitted(sim: Simulator, method: str):
    """One jitted wrapper per (simulator, method), shared by the tests (compiles are the cost)."""
    return jax.jit(getattr(sim, method))


def unstack_layers(params, layers: int):
    """Scanned processor parameters [L,...] as the unrolled model's processor_0..L-1."""
    out = {k: v for k, v in params.items() if k != "processor"}
    for i in range(layers):
        out[f"processor_{i}"] = jax.tree_util.tree_map(lambda x, i=i: x[i], params["processor"])
    return out


def relabelled_steps(sim: Simulator, seed: int):
    """One step on `tiny_trajectory()` and on the same scene with its vertices relabelled by a
    random permutation: (perm, [(pos [n,3], fields [n,nf], contacts)] for both)."""
    variables = trained_variables(sim)
    traj = tiny_trajectory()
    n = len(traj["mesh_pos"])
    perm = np.random.default_rng(seed).permutation(n)
    out = []
    for tr in (traj, tiny_trajectory(perm=perm)):
        scene, sample = make_case(tr, hierarchy=sim.model.hierarchy)
        state, info = jitted(sim, "step")(variables, scene, _state(sample), sample.world_pos[2])
        out.append((np.asarray(state.pos)[:n], np.asarray(state.fields)[:n],
                    int(info.num_contacts)))
    return perm, out


def scanned_and_unrolled_steps(name: str):
    """One step of `name` with scanned layers and with the same parameters unrolled:
    (scanned sim, variables, scene, state, next kinematic, (scanned state, info), unrolled)."""
    scanned = Simulator(model_config(name, **SMALL), TINY_DATA)
    unrolled = Simulator(model_config(name, **SMALL, scan_layers=False), TINY_DATA)
    variables = trained_variables(scanned)
    params = unstack_layers(variables["params"], SMALL["layers"])
    scene, sample = make_case(tiny_trajectory(), hierarchy=scanned.model.hierarchy)
    state, nxt = _state(sample), sample.world_pos[2]
    a = jitted(scanned, "step")(variables, scene, state, nxt)
    b, _ = jax.jit(unrolled.step)({"params": params, "norm": variables["norm"]}, scene, state, nxt)
    return scanned, variables, scene, state, nxt, a, b


def random_variables(sim: Simulator, scene, sample, seed: int = 0) -> dict:
    """{"params", "norm"} in the tree, shapes and dtypes of `Simulator.init`, drawn on the host:
    every kernel normal / sqrt(fan-in) (flax's default scale), biases normal x 0.1 (no unit
    starts exactly at its kink), LayerNorm scales 1, empty normalisers. The tests need parameters
    of the model's structure, not its initialiser, whose random draws cost seconds of compiling
    per model (tests/test_nn.py tests `init`)."""
    rng = np.random.default_rng(seed)
    shapes = jax.eval_shape(sim._init, jax.random.PRNGKey(seed), scene, sample)

    def draw(path, leaf):
        name = path[-1].key
        if name == "kernel":
            return (rng.standard_normal(leaf.shape) / np.sqrt(leaf.shape[-2])).astype(leaf.dtype)
        if name in ("bias", "in_bias"):
            return (0.1 * rng.standard_normal(leaf.shape)).astype(leaf.dtype)
        if name == "scale":
            return np.ones(leaf.shape, leaf.dtype)
        raise ValueError(f"random_variables: no rule for parameter {jax.tree_util.keystr(path)}")

    params = jax.tree_util.tree_map_with_path(draw, shapes["params"])
    norm = jax.tree_util.tree_map(lambda s: np.zeros(s.shape, s.dtype), shapes["norm"])
    return {"params": params, "norm": norm}


@functools.cache
def trained_variables(sim: Simulator, seed: int = 0):
    """Parameters (`random_variables`) + normaliser statistics accumulated over
    `tiny_trajectory(seed)` with noise."""
    traj = tiny_trajectory(seed)
    h = sim.model.hierarchy
    scene, sample = make_case(traj, hierarchy=h)
    variables = random_variables(sim, scene, sample, seed)
    norm = variables["norm"]
    for t in range(1, traj["world_pos"].shape[0] - 1):
        for k in range(2):
            key = jax.random.PRNGKey(10 * t + k)
            norm = jitted(sim, "update_normalizers")(norm, *make_case(traj, t, hierarchy=h), key)
    return {"params": variables["params"], "norm": norm}


def _state(sample: Sample) -> State:
    return State(sample.world_pos[0], sample.world_pos[1], sample.fields[0])


@pytest.mark.parametrize("name", sorted(REGISTRY))
def test_no_stress_head_without_stress(name):
    traj = tiny_trajectory()
    heads = {}
    for spec in (TINY_DATA, DataSpec(r_facet=0.1, r_world=0.25)):
        sim = Simulator(model_config(name, **SMALL), spec)
        scene, sample = make_case(traj, fields=spec.fields, hierarchy=sim.model.hierarchy)
        v = jax.eval_shape(sim._init, jax.random.PRNGKey(0), scene, sample)
        heads[spec.fields] = set(v["params"]["decoder"])
        traj_out, _ = jax.eval_shape(sim.rollout, v, scene, _state(sample), sample.world_pos[1:])
        assert traj_out.fields.shape == (2, scene.node_type.shape[0], len(spec.fields))
    assert heads[("stress",)] == {"pos_head", "field_head"} and heads[()] == {"pos_head"}


def test_scripted_fit_is_three_more_vertex_inputs():
    """model.scripted_fit appends `features.scripted_fit` of the step (frames t, t+1) to the raw
    vertex group of every model that reads vertex features; off, the group is as before."""
    traj = tiny_trajectory()
    for name in ("maven", "mgn"):
        raw = {}
        for fit in (False, True):
            sim = Simulator(model_config(name, **SMALL, scripted_fit=fit), TINY_DATA)
            scene, sample = make_case(traj, hierarchy=sim.model.hierarchy)
            wp = sample.world_pos
            raw[fit] = np.asarray(
                jitted(sim, "_raw")(scene, wp[0], wp[1], wp[2], sample.fields[0])[1]["vertex"][0])
        expected = jax.jit(features.scripted_fit)(scene, wp[1], wp[2])
        k = jax.eval_shape(features.vertex_features, scene, wp[0], wp[1],
                           sim._input_fields(sample.fields[0])).shape[-1]
        block = np.arange(k, k + 3)  # right after the paper's vertex features
        assert raw[True].shape[-1] == raw[False].shape[-1] + 3
        np.testing.assert_array_equal(np.delete(raw[True], block, axis=1), raw[False])
        np.testing.assert_allclose(raw[True][:, block], expected, atol=1e-7)
        assert float(jnp.abs(expected).max()) > 0  # the HANDLE vertex moves: a real signal


def test_random_rotation_is_a_rotation_and_covers_every_orientation():
    """Each draw is orthonormal with det +1; over many draws the mean matrix goes to 0, as for
    the uniform (Haar) distribution on SO(3), whose E[R] = 0."""
    rs = np.asarray(jax.vmap(random_rotation)(jax.random.split(jax.random.PRNGKey(0), 4000)))
    np.testing.assert_allclose(rs @ rs.transpose(0, 2, 1), np.broadcast_to(np.eye(3), rs.shape),
                               atol=1e-5)
    np.testing.assert_allclose(np.linalg.det(rs), 1.0, atol=1e-5)
    assert np.abs(rs.mean(0)).max() < 0.05  # 4,000 draws: std of each entry's mean ~0.009
    assert np.abs(rs[:, 2, 2]).min() < 0.05 and rs[:, 2, 2].max() > 0.99  # z anywhere


@pytest.mark.parametrize("model", ["maven", "mgn"])
def test_augment_rotation_trains_on_the_scene_turned_by_the_drawn_rotation(model):
    """With `augment_rotation` the loss (and each normaliser update) of a sample is the loss
    without it of the same scene and frames turned by `random_rotation` of the key's third
    stream about the rest vertex 0; the rotation changes the loss, so it is applied."""
    scene, sample = make_case(tiny_trajectory())
    plain = Simulator(model_config(model, **SMALL), TINY_DATA)
    turned = Simulator(plain.config, DataSpec(**{**TINY_DATA.__dict__, "augment_rotation": True}))
    variables = plain.init(jax.random.PRNGKey(0), scene, sample)
    rng = jax.random.PRNGKey(3)
    r = np.asarray(random_rotation(jax.random.fold_in(rng, 2)))
    c_scene, c_pos, _ = centred(scene, sample.world_pos)
    by_hand_scene = c_scene.replace(mesh_pos=jnp.asarray(np.asarray(c_scene.mesh_pos) @ r.T))
    by_hand = sample._replace(world_pos=jnp.asarray(np.asarray(c_pos) @ r.T))
    loss = float(turned.loss(variables, scene, sample, rng)[0])
    np.testing.assert_allclose(loss, float(plain.loss(variables, by_hand_scene, by_hand, rng)[0]),
                               rtol=1e-4)
    assert abs(loss - float(plain.loss(variables, scene, sample, rng)[0])) > 1e-3 * loss
    norm = turned.update_normalizers(variables["norm"], scene, sample, rng)
    want = plain.update_normalizers(variables["norm"], by_hand_scene, by_hand, rng)
    chex.assert_trees_all_close(norm, want, rtol=1e-4, atol=1e-6)


def test_random_noise_scale_scales_the_fixed_noise():
    """With `noise_random_scale` a sample's noise is the fixed-std noise of the same key times one
    u in [0, 1) (the same for every vertex and component), its MGN target is corrected by the
    same noise, and different keys draw different scales; without it the noise is unchanged."""
    scene, sample = make_case(tiny_trajectory())
    clean = np.asarray(sample.world_pos)
    fixed = Simulator(model_config("maven", **SMALL), TINY_DATA)
    scaled = Simulator(fixed.config, DataSpec(**{**TINY_DATA.__dict__, "noise_random_scale": True}))
    scales = []
    for key in range(4):
        rng = jax.random.PRNGKey(key)
        f_frames, f_target, normal = fixed._training_step_inputs(scene, sample, rng)
        s_frames, s_target, _ = scaled._training_step_inputs(scene, sample, rng)
        normal = np.asarray(normal)
        assert normal.sum() == np.sum((np.asarray(scene.node_type) == int(NodeType.NORMAL))
                                      & np.asarray(scene.vertex_mask))
        f_noise = np.asarray(f_frames[1]) - clean[1]
        s_noise = np.asarray(s_frames[1]) - clean[1]
        assert np.abs(f_noise[normal]).min() > 0 and np.all(f_noise[~normal] == 0)
        u = np.sum(s_noise * f_noise) / np.sum(f_noise * f_noise)
        np.testing.assert_allclose(s_noise, u * f_noise, atol=5e-7)  # float32 rounding at |x| ~ 1
        assert 0.0 <= u < 1.0
        scales.append(u)
        np.testing.assert_allclose(np.asarray(s_target[:, :3]), clean[2] - np.asarray(s_frames[1]),
                                   atol=1e-6)
        np.testing.assert_array_equal(np.asarray(s_frames[0]), clean[0])
    assert len(set(np.round(scales, 6))) == 4


def _batch(seeds=(0, 1), hierarchy: str | None = None):
    cases = [make_case(tiny_trajectory(seed=s), hierarchy=hierarchy) for s in seeds]
    assert len({c[0].bucket for c in cases}) == 1
    samples = jax.tree_util.tree_map(lambda *x: jnp.stack(x), *[c[1] for c in cases])
    return cases, stack_scenes([c[0] for c in cases]), samples


def test_update_normalizers_batch_equals_serial():
    sim = Simulator(model_config("maven", **SMALL), TINY_DATA)
    cases, scenes, samples = _batch()
    norm0 = trained_variables(sim)["norm"]
    keys = jax.random.split(jax.random.PRNGKey(1), 2)
    serial = norm0
    for (scene, sample), k in zip(cases, keys):
        serial = jitted(sim, "update_normalizers")(serial, scene, sample, k)
    batched = jax.jit(sim.update_normalizers_batch)(norm0, scenes, samples, keys)
    chex.assert_trees_all_close(serial, batched, rtol=1e-5, atol=1e-6)
    assert float(serial["vertex"].count) > float(norm0["vertex"].count)


def test_rollout_semantics():
    sim = Simulator(model_config("maven", **SMALL), TINY_DATA)
    variables = trained_variables(sim)
    traj = tiny_trajectory()
    scene, sample = make_case(traj)
    v = scene.node_type.shape[0]
    kin = jnp.asarray(pad_vertices(traj["world_pos"][2:], v, axis=1))  # frames 2..3
    out, info = jitted(sim, "rollout")(variables, scene, _state(sample), kin)
    chex.assert_shape(out.pos, (2, v, 3))
    chex.assert_shape(out.fields, (2, v, 1))
    chex.assert_type([out.pos, out.fields, info.contact_overflow, info.num_contacts],
                     [jnp.float32, jnp.float32, jnp.int32, jnp.int32])
    assert bool(jnp.all(info.finite)) and bool(jnp.all(info.num_contacts > 0))
    nt, real = np.asarray(scene.node_type), np.asarray(scene.vertex_mask)
    scripted = real & (nt != int(NodeType.NORMAL))
    np.testing.assert_array_equal(np.asarray(out.pos)[:, scripted], np.asarray(kin)[:, scripted])
    handle = real & (nt == int(NodeType.HANDLE))
    np.testing.assert_array_equal(np.asarray(out.pos)[:, handle],
                                  np.stack([np.asarray(sample.world_pos[1])[handle]] * 2))
    assert np.all(np.asarray(out.pos)[:, ~real] == 0)
    # the scan equals stepping by hand
    state = _state(sample)
    for t in range(2):
        state, _ = jitted(sim, "step")(variables, scene, state, kin[t])
        np.testing.assert_allclose(out.pos[t], state.pos, atol=1e-5)
    # vmap over two initial states equals two rollouts
    moved = _state(sample)._replace(pos=sample.world_pos[1] + 0.01 * scene.vertex_mask[:, None])
    states = jax.tree_util.tree_map(lambda a, b: jnp.stack([a, b]), _state(sample), moved)
    batch, _ = jax.jit(jax.vmap(sim.rollout, in_axes=(None, None, 0, None)))(
        variables, scene, states, kin)
    np.testing.assert_allclose(batch.pos[0], out.pos, atol=1e-5)
    other, _ = jitted(sim, "rollout")(variables, scene, moved, kin)
    np.testing.assert_allclose(batch.pos[1], other.pos, atol=1e-5)


def test_maven_sees_a_tools_last_displacement_not_its_next():
    """docs/model.md, "A tool's next motion": a facet-only tool's scripted features end in a
    facet update that goes to cells, and a tool has none, so MAVEN's prediction for the part
    does not change with the tool's next positions (exactly), while the tool's last
    displacement (x^t - x^{t-1} of its vertices, the contact messages' input) does change it."""
    sim = Simulator(model_config("maven", **SMALL), TINY_DATA)
    variables = trained_variables(sim)
    scene, sample = make_case(tiny_trajectory())
    tool = np.asarray(scene.node_type) == int(NodeType.OBSTACLE)
    free = np.asarray(scene.vertex_mask) & (np.asarray(scene.node_type) == int(NodeType.NORMAL))
    lift = jnp.where(jnp.asarray(tool)[:, None], jnp.array([0.0, 0.0, 0.02]), 0.0)
    step = jitted(sim, "step")
    base, info = step(variables, scene, _state(sample), sample.world_pos[2])
    assert int(info.num_contacts) > 0
    later, _ = step(variables, scene, _state(sample), sample.world_pos[2] + lift)
    np.testing.assert_array_equal(np.asarray(later.pos)[free], np.asarray(base.pos)[free])
    earlier = _state(sample)._replace(prev_pos=sample.world_pos[0] - lift)
    seen, _ = step(variables, scene, earlier, sample.world_pos[2])
    assert np.abs(np.asarray(seen.pos) - np.asarray(base.pos))[free].max() > 1e-6


def test_parameter_counts_near_paper():
    """Full-size configurations (hidden 96 / 128, 15 layers), counted with eval_shape only."""
    scene, sample = make_case(tiny_trajectory())
    spec = DataSpec(fields=("stress", "peeq"), input_fields=("stress", "peeq"), r_facet=0.1,
                    r_world=0.25)
    sample = sample._replace(fields=jnp.concatenate([sample.fields] * 2, -1))
    for name, paper in (("maven", 3.1e6), ("mgn", 3.85e6)):
        sim = Simulator(model_config(name), spec)
        n = sim.num_params(jax.eval_shape(sim._init, jax.random.PRNGKey(0), scene, sample))
        assert abs(n - paper) <= 0.1 * paper, (name, n)


def test_readme_python_api_example():
    """The ```python block of README.md's `## Python API` section runs as user code."""
    readme = (Path(__file__).resolve().parents[1] / "README.md").read_text()
    section = re.search(r"^## Python API\n(.*?)(?=^## |\Z)", readme, re.S | re.M)
    assert section, "README.md has no '## Python API' section"
    block = re.search(r"```python\n(.*?)```", section.group(1), re.S)
    assert block, "the Python API section has no ```python block"
    namespace: dict = {}
    exec(compile(block.group(1), "README.md:Python API", "exec"), namespace)
    assert "traj" in namespace and bool(jnp.all(namespace["info"].finite))
