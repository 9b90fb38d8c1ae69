"""The model contract, for every registered model (`maven_jax.models.REGISTRY`): a new entry gets
these tests without editing this file (with the scripted fit among the vertex inputs). Network
outputs (jitted = not jitted, per network class), vertex relabelling permutes the prediction,
translation and padding invariance, the contact search the model names is traced only when the
scene can touch, finite gradients, and overfitting one scene. The fast tier runs the contract
for the first model of each network class; conftest marks the variants' tests slow."""

from __future__ import annotations

import chex
import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from conftest import network_class_representatives
from test_simulator import (
    SMALL,
    TINY_DATA,
    _batch,
    _state,
    jitted,
    make_case,
    relabelled_steps,
    tiny_trajectory,
    trained_variables,
)

from experiments import factory, train
from experiments.input_pipeline import Batch
from maven_jax.models import REGISTRY, get_model
from maven_jax.models.base import SEARCHES
from maven_jax.scene import stack_scenes
from maven_jax.simulator import DataSpec, Simulator, model_config

NAMES = sorted(REGISTRY)


def _sim(name: str, spec: DataSpec = TINY_DATA) -> Simulator:
    """The model with the scripted fit in its vertex inputs (mbd's default), so the contract
    covers that feature too; tests/test_simulator.py covers the inputs without it."""
    return Simulator(model_config(name, **SMALL, scripted_fit=True), spec)


def _case(name: str, traj: dict, **kwargs):
    """`make_case` with the coarse levels the model needs (`Model.hierarchy`)."""
    return make_case(traj, hierarchy=REGISTRY[name].hierarchy, **kwargs)


def test_registry_entries_and_defaults():
    assert {"maven", "mgn", "fignet", "maven_a", "maven_b", "maven_c"} <= set(REGISTRY)
    for name, m in REGISTRY.items():
        assert m.name == name and m.search in SEARCHES and m.description
        c = model_config(name)
        assert (c.name, c.latent, c.layers) == (name, m.latent, m.layers)
    assert (model_config("mgn").latent, model_config("maven").latent) == (128, 96)
    with pytest.raises(ValueError, match="unknown model 'nope'; known: maven, mgn"):
        get_model("nope")
    with pytest.raises(ValueError, match="unknown matmul_dtype 'fp8'; known: float32, bfloat16"):
        Simulator(model_config("maven", matmul_dtype="fp8"), TINY_DATA)


@pytest.mark.parametrize("name", NAMES)
def test_network_gets_each_setting_by_its_name(name):
    """Distinct values for every setting, so that two swapped ints (or flags) show."""
    config = model_config(name, latent=24, layers=5, mlp_layers=3, processor_mlp_layers=4,
                          aggregator="equivariant", scan_layers=False, scan_unroll=2,
                          matmul_dtype="bfloat16")
    net = REGISTRY[name].network(config, 7)
    assert (net.latent, net.layers, net.mlp_layers, net.num_fields, net.scan_layers,
            net.scan_unroll, net.matmul_dtype) == (24, 5, 3, 7, False, 2, "bfloat16")
    if hasattr(net, "processor_mlp_layers"):
        assert (net.processor_mlp_layers, net.aggregator) == (4, "equivariant")


def _network_outputs(name: str, jit: bool):
    """(network outputs, vertex slots V): the network on the inputs of one step."""
    sim = _sim(name)
    scene, sample = _case(name, tiny_trajectory())
    variables = trained_variables(sim)
    wp = sample.world_pos
    args, pairs = jitted(sim, "network_inputs")(variables, scene, wp[0], wp[1], wp[2],
                                                 sample.fields[0])
    assert int(pairs.count) > 0
    apply = lambda p, a: sim.network.apply({"params": p}, *a)
    return (jax.jit(apply) if jit else apply)(variables["params"], args), scene.node_type.shape[0]


@pytest.mark.parametrize("name", NAMES)
def test_network_outputs(name):
    """One call signature for every model: network(scene, inputs) -> normalised (Δx, Δfields)."""
    out, v = _network_outputs(name, jit=True)
    chex.assert_shape(list(out), [(v, 3), (v, 1)])
    chex.assert_type(list(out), [jnp.float32, jnp.float32])
    chex.assert_tree_all_finite(out)


@pytest.mark.parametrize("name", network_class_representatives())
def test_network_outputs_jitted_and_not(name):
    """Each network class computes the same outputs op by op as compiled (its variants differ
    by flags on the same code; op by op costs hundreds of small compiles per network)."""
    chex.assert_trees_all_close(_network_outputs(name, jit=False), _network_outputs(name, jit=True),
                                atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize("name", NAMES)
def test_vertex_relabelling_permutes_the_prediction(name):
    perm, ((p0, f0, c0), (p1, f1, c1)) = relabelled_steps(_sim(name), seed=5)
    assert c0 == c1 > 0
    np.testing.assert_allclose(p1[perm], p0, atol=2e-5)
    np.testing.assert_allclose(f1[perm], f0, atol=2e-4)


@pytest.mark.parametrize("name", NAMES)
def test_padding_invariance(name):
    sim = _sim(name)
    variables = trained_variables(sim)
    traj = tiny_trajectory()
    scene, sample = _case(name, traj)
    b = scene.bucket
    big = b._replace(vertices=b.vertices * 2, cells=b.cells * 2, facets=b.facets + 16,
                     edges=b.edges * 2, contacts=b.contacts * 2, world_edges=b.world_edges * 2,
                     contact_receivers=b.contact_receivers * 2, world_senders=b.world_senders * 2,
                     coarse_edges=b.coarse_edges * 2)
    scene2, sample2 = _case(name, traj, bucket=big)
    step = jitted(sim, "step")
    s1, i1 = step(variables, scene, _state(sample), sample.world_pos[2])
    s2, i2 = step(variables, scene2, _state(sample2), sample2.world_pos[2])
    n = len(traj["mesh_pos"])
    assert int(i1.num_contacts) == int(i2.num_contacts) > 0
    np.testing.assert_allclose(s1.pos[:n], s2.pos[:n], atol=1e-5)
    np.testing.assert_allclose(s1.fields[:n], s2.fields[:n], atol=1e-4)
    # the noise draw depends on V, so the loss is compared without training noise
    quiet = Simulator(sim.config, DataSpec(**{**TINY_DATA.__dict__, "noise_std": 0.0}))
    key = jax.random.PRNGKey(3)
    l1, l2 = (jitted(quiet, "loss")(variables, sc, sa, key)[0]
              for sc, sa in ((scene, sample), (scene2, sample2)))
    np.testing.assert_allclose(l1, l2, rtol=1e-5)


@pytest.mark.parametrize("name", NAMES)
def test_translation_invariance(name):
    """Shifting everything by 1e3 leaves Δx unchanged up to float32 input quantisation: at 1e3 a
    float32 coordinate is only known to 6e-5, so we allow 2 % of the largest |Δx| (~1e-2 here)."""
    sim = _sim(name)
    variables = trained_variables(sim)
    traj = tiny_trajectory()
    shifted = {**traj, "mesh_pos": traj["mesh_pos"] + 1e3, "world_pos": traj["world_pos"] + 1e3}
    out = []
    for tr in (traj, shifted):
        scene, sample = _case(name, tr)
        s, info = jitted(sim, "step")(variables, scene, _state(sample), sample.world_pos[2])
        out.append((np.asarray(s.pos - sample.world_pos[1]), int(info.num_contacts)))
    n = len(traj["mesh_pos"])
    (d0, c0), (d1, c1) = out
    assert c0 == c1 and c0 > 0
    assert np.max(np.abs(d0[:n] - d1[:n])) <= 2e-2 * np.max(np.abs(d0[:n]))


@pytest.mark.parametrize("name", NAMES)
def test_contact_search_traced_only_when_the_scene_can_touch(name):
    sim = _sim(name)
    texts = {}
    for plate in (True, False):
        scene, sample = _case(name, tiny_trajectory(plate=plate, tets=plate))
        variables = jax.eval_shape(sim._init, jax.random.PRNGKey(0), scene, sample)
        assert scene.has_contact == plate
        texts[plate] = str(jax.make_jaxpr(sim.loss)(variables, scene, sample,
                                                    jax.random.PRNGKey(0)))
    searches = {"facets": "find_facet_contacts", "world_edges": "find_world_edges"}
    for search, fn in searches.items():
        assert (fn in texts[True]) == (sim.model.search == search)
        assert fn not in texts[False]


@pytest.mark.parametrize("name", NAMES)
def test_gradients_finite_on_a_batch(name):
    sim = _sim(name)
    _, scenes, samples = _batch(hierarchy=REGISTRY[name].hierarchy)
    variables = trained_variables(sim)
    keys = jax.random.split(jax.random.PRNGKey(1), 2)

    def batch_loss(v):
        return jnp.mean(jax.vmap(sim.loss, in_axes=(None, 0, 0, 0))(v, scenes, samples, keys)[0])

    loss, grads = jax.device_get(jax.jit(jax.value_and_grad(batch_loss))(variables))
    assert np.isfinite(loss)  # checked on the host: op by op each check would compile
    leaves = jax.tree_util.tree_leaves(grads["params"])
    assert all(np.isfinite(leaf).all() for leaf in leaves)
    assert sum(float(np.square(leaf).sum()) for leaf in leaves) > 0


def _mixed_batch(name: str) -> Batch:
    """Four scenes of different real sizes (with and without the tet box) in one bucket."""
    first = _case(name, tiny_trajectory(seed=0))
    cases = [first] + [_case(name, tiny_trajectory(seed=s, tets=s % 2 == 0),
                             bucket=first[0].bucket) for s in (1, 2, 3)]
    assert len({int(np.asarray(c[0].vertex_mask).sum()) for c in cases}) == 2
    return Batch(stack_scenes([c[0] for c in cases]),
                 jax.tree_util.tree_map(lambda *x: jnp.stack(x), *[c[1] for c in cases]))


@pytest.mark.parametrize("name", NAMES)
def test_microbatched_gradient_equals_the_whole_batch(name):
    """The training gradient taken 2 scenes at a time (`train.microbatch`) is the whole vmapped
    batch's, and so are the loss and its aux scalars: the same noise keys per scene, only the
    order of the sums differs."""
    sim = _sim(name)
    variables = trained_variables(sim)
    batch = _mixed_batch(name)

    def value_and_grad(microbatch):
        fn = lambda p: train._batch_value_and_grad(sim, p, variables["norm"], batch,
                                                   jax.random.PRNGKey(3), microbatch)
        return jax.device_get(jax.jit(fn)(variables["params"]))

    (loss, aux), grads = value_and_grad(0)
    (loss_m, aux_m), grads_m = value_and_grad(2)
    np.testing.assert_allclose(loss_m, loss, rtol=1e-5)
    chex.assert_trees_all_close(aux_m, aux, rtol=1e-5, atol=1e-6)
    scale = max(float(np.abs(g).max()) for g in jax.tree_util.tree_leaves(grads))
    chex.assert_trees_all_close(grads_m, grads, rtol=1e-4, atol=1e-5 * scale)
    assert scale > 0
    with pytest.raises(ValueError, match="does not divide the batch of 4"):
        train._batch_value_and_grad(sim, variables["params"], variables["norm"], batch,
                                    jax.random.PRNGKey(3), 3)


def test_microbatched_training_follows_the_same_loss_curve(train_steps):
    """The pipeline's train step with the gradient 1 and 2 scenes at a time trains the same
    run as with the whole batch at once: the loss curve and the final parameters agree to
    float round-off over 10 steps (noise on, so the per-scene keys must match too). Plain SGD:
    Adam would scale the round-off gradient of a bias that feeds a softmax (zero in exact
    arithmetic) up to lr-sized steps."""
    sim = _sim("maven")
    batch = _mixed_batch("maven")
    tx = optax.sgd(1e-2)
    init = factory.train_state(tx, trained_variables(sim), seed=0)
    curves, finals = {}, {}
    for microbatch in (0, 1, 2):
        step, losses = train_steps.make_train_step(sim, tx, microbatch=microbatch), []
        state = jax.tree_util.tree_map(jnp.copy, init)  # the step donates its state
        for _ in range(10):
            state, metrics = step(state, batch)
            losses.append(float(metrics["loss"]))
        curves[microbatch], finals[microbatch] = np.array(losses), jax.device_get(state.params)
    assert curves[0][-1] < curves[0][0]
    for microbatch in (1, 2):
        np.testing.assert_allclose(curves[microbatch], curves[0], rtol=1e-4)
        chex.assert_trees_all_close(finals[microbatch], finals[0], atol=1e-5)


@pytest.mark.parametrize("name", network_class_representatives())
def test_unrolling_the_layer_scan_keeps_parameters_and_outputs(name):
    """`scan_unroll` 1 (a loop over the layers) and 0 (no loop, the default) are one model: the
    same parameter tree and, on the same parameters, the same network outputs (so the same
    gradient; tests/test_nn.py checks values and gradients of `layer_stack` itself)."""
    scene, sample = _case(name, tiny_trajectory())
    wp = sample.world_pos
    default = _sim(name)
    looped = Simulator(default.config._replace(scan_unroll=1), TINY_DATA)
    variables = trained_variables(default)
    shapes = lambda sim: jax.eval_shape(sim.init, jax.random.PRNGKey(0), scene, sample)
    chex.assert_trees_all_equal_shapes_and_dtypes(shapes(looped), shapes(default))
    forward = lambda sim: jax.jit(lambda v, scene, wp, f: sim._forward(v, scene, *wp, f)[0])(
        variables, scene, wp, sample.fields[0])
    y1, y0 = forward(looped), forward(default)
    chex.assert_trees_all_close(y1, y0, rtol=1e-5, atol=1e-6)
    assert float(jnp.max(jnp.abs(y0))) > 0


@pytest.mark.parametrize("name", network_class_representatives())
def test_bfloat16_products_reach_every_network_and_stay_close(name):
    """`matmul_dtype="bfloat16"` changes the outputs of every network class (its layers are
    traced in it) by about bfloat16's rounding, on the same float32 parameters."""
    scene, sample = _case(name, tiny_trajectory())
    wp = sample.world_pos
    default = _sim(name)
    variables = trained_variables(default)
    forward = lambda sim: np.asarray(jax.jit(
        lambda v, scene, wp, f: sim._forward(v, scene, *wp, f)[0])(
        variables, scene, wp, sample.fields[0]))
    y32 = forward(default)
    y16 = forward(Simulator(default.config._replace(matmul_dtype="bfloat16"), TINY_DATA))
    assert np.all(np.isfinite(y16)) and not np.array_equal(y16, y32)
    scale = np.max(np.abs(y32))
    assert np.max(np.abs(y16 - y32)) < 0.1 * scale, (np.max(np.abs(y16 - y32)), scale)


@pytest.mark.slow  # 100 optimiser steps per model: no slow command for the conftest rule to see
@pytest.mark.parametrize("name", NAMES)
def test_overfit_one_scene(name):
    """100 Adam steps on one sample drive the one-step loss down >= 10x."""
    spec = DataSpec(**{**TINY_DATA.__dict__, "noise_std": 0.0})
    sim = _sim(name, spec)
    variables = trained_variables(Simulator(sim.config, TINY_DATA))
    scene, sample = _case(name, tiny_trajectory())
    opt = optax.adam(3e-3)
    key = jax.random.PRNGKey(0)
    loss_fn = lambda p: sim.loss({"params": p, "norm": variables["norm"]}, scene, sample, key)[0]

    @jax.jit
    def update(params, state):
        loss, g = jax.value_and_grad(loss_fn)(params)
        u, state = opt.update(g, state, params)
        return optax.apply_updates(params, u), state, loss

    params, state = variables["params"], opt.init(variables["params"])
    first = None
    for _ in range(100):
        params, state, loss = update(params, state)
        first = float(loss) if first is None else first
    final = float(jax.jit(loss_fn)(params))
    assert final <= first / 10, (first, final)
