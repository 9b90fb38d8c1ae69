"""MAVEN and its element variants: aggregation weights, vertex relabelling in the equivariant
mode, scan = unrolled layers, and what the ablation switches remove (the contract checks shared by
every model are in test_models.py)."""

from __future__ import annotations

import flax.linen
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from test_simulator import (
    SMALL,
    TINY_DATA,
    _state,
    jitted,
    make_case,
    random_variables,
    relabelled_steps,
    scanned_and_unrolled_steps,
    tiny_trajectory,
    trained_variables,
)

from maven_jax import features
from maven_jax.meshgen import tet_box
from maven_jax.models.maven import WEIGHTS, ElementWeights
from maven_jax.nn import MLP
from maven_jax.scene import pad_vertices
from maven_jax.simulator import Simulator, model_config
from maven_jax.types import NodeType


@pytest.mark.parametrize("heads", [1, 3])
@pytest.mark.parametrize("normalisation", WEIGHTS)
@pytest.mark.parametrize("mode", ["paper", "equivariant"])
def test_element_weights_are_a_partition_of_unity(mode, normalisation, heads):
    """Per head (`weight_heads`): [N,K] for one head, [N,K,H] for several, each head summing to
    1 over an element's real slots and 0 on its padded ones; the heads differ."""
    rng = np.random.default_rng(0)
    vec = jnp.asarray(rng.standard_normal((6, 8, 3)).astype(np.float32))
    mask = jnp.asarray(np.arange(8)[None] < np.array([4, 8, 8, 4, 6, 8])[:, None])
    vec = jnp.where(mask[..., None], vec, 0.0)
    module = ElementWeights(16, mode, normalisation=normalisation, heads=heads)
    params = module.init(jax.random.PRNGKey(0), vec, mask)
    w = module.apply(params, vec, mask)
    assert w.shape == ((6, 8) if heads == 1 else (6, 8, heads))
    w3 = w if heads > 1 else w[..., None]
    np.testing.assert_allclose(jnp.sum(w3, 1), 1.0, atol=1e-6)
    assert bool(jnp.all(jnp.where(mask[..., None], True, w3 == 0)))
    if heads > 1:
        assert float(jnp.max(jnp.abs(w3[..., 0] - w3[..., 1]))) > 1e-3
    if normalisation == "softmax":  # centred weights may be negative (test_paper_equations)
        assert bool(jnp.all(w >= 0))
    perm = np.r_[rng.permutation(4), 4 + rng.permutation(4)]
    wp = module.apply(params, vec[1:3, perm], mask[1:3, perm])
    if mode == "equivariant":  # permuting slots permutes the weights
        np.testing.assert_allclose(wp, w[1:3, perm], atol=1e-6)
    else:  # paper mode is order dependent (hence the canonical slot order in features.py)
        assert not np.allclose(wp, w[1:3, perm], atol=1e-4)


@pytest.mark.parametrize("options", [dict(weight_heads=4), dict(element_messages=True),
                                     dict(element_messages=True, weight_heads=2),
                                     dict(element_state=True), dict(element_moments=True),
                                     dict(element_moments=True, element_state=True),
                                     dict(element_strain=True),
                                     dict(element_strain=True, element_vectors=True),
                                     dict(contact_gap=True)])
def test_maven_options_build_a_model_that_steps(options):
    scene, sample = make_case(tiny_trajectory())
    sim = Simulator(model_config("maven", **SMALL, **options), TINY_DATA)
    variables = random_variables(sim, scene, sample)
    pred, _ = jitted(sim, "step")(variables, scene, _state(sample), sample.world_pos[2])
    assert np.all(np.isfinite(np.asarray(pred.pos)))
    params = variables["params"]
    messages = {"vertex_cell_message", "vertex_facet_message", "to_vertex_message"}
    assert (messages <= set(params["processor"])) == options.get("element_messages", False)
    moments = "to_vertex_moment" in params["processor"] and \
        "in_2" in params["processor"]["vertex_to_cell"]  # Eq. 7's third input: the moment
    assert moments == options.get("element_moments", False)
    extra = 48 * options.get("element_vectors", False) + 6 * options.get("element_strain", False)
    assert params["cell_encoder"]["in_0"]["kernel"].shape[0] == 4 + extra  # Eq. 2 (+ the options)
    gap = 2 * options.get("contact_gap", False)
    assert params["contact_encoder"]["in_0"]["kernel"].shape[0] == 34 + gap  # Eq. 3 (+ gaps)


def test_element_messages_of_fignet_are_the_facets_only():
    scene, sample = make_case(tiny_trajectory())
    sim = Simulator(model_config("fignet", **SMALL, element_messages=True), TINY_DATA)
    params = jax.eval_shape(sim._init, jax.random.PRNGKey(0), scene, sample)["params"]
    assert "facet_slot_encoder" in params and "cell_slot_encoder" not in params
    assert "vertex_cell_message" not in params["processor"]


def test_weight_heads_must_divide_the_latent():
    with pytest.raises(ValueError, match="weight_heads 3 must be >= 1 and divide the latent"):
        Simulator(model_config("maven", **SMALL, weight_heads=3), TINY_DATA)


def test_vertex_relabelling_permutes_the_prediction_equivariant_mode():
    """(paper mode, the default, is checked for every model in test_models.py)"""
    sim = Simulator(model_config("maven", **SMALL, aggregator="equivariant"), TINY_DATA)
    perm, ((p0, f0, c0), (p1, f1, c1)) = relabelled_steps(sim, seed=5)
    assert c0 == c1 > 0
    np.testing.assert_allclose(p1[perm], p0, atol=2e-5)
    np.testing.assert_allclose(f1[perm], f0, atol=2e-4)


def test_scan_equals_unrolled_layers():
    *_, (a, _), b = scanned_and_unrolled_steps("maven")
    np.testing.assert_allclose(a.pos, b.pos, atol=1e-5)
    np.testing.assert_allclose(a.fields, b.fields, atol=1e-4)


def test_ablation_switches():
    scene, sample = make_case(tiny_trajectory())
    names = ("maven", "maven_a", "maven_b", "fignet")
    trees = {n: jax.eval_shape(Simulator(model_config(n, **SMALL), TINY_DATA)._init,
                               jax.random.PRNGKey(0), scene, sample)["params"] for n in names}
    weights = {"cell_weights", "facet_weights", "cell_facet_weights"}
    assert weights <= set(trees["maven"]) and not weights & set(trees["maven_a"])
    assert "cell_encoder" not in trees["fignet"] and "vertex_to_cell" not in \
        trees["fignet"]["processor"]
    # Model B ignores the cell/facet geometric features: changing the rest mesh (which only
    # enters through them) leaves its prediction unchanged, while MAVEN's changes
    traj = tiny_trajectory()
    other = {**traj, "mesh_pos": traj["mesh_pos"] * 1.3}
    variables = trained_variables(Simulator(model_config("maven", **SMALL), TINY_DATA))
    for name, same in (("maven_b", True), ("maven", False)):
        sim = Simulator(model_config(name, **SMALL), TINY_DATA)  # same parameter tree as maven
        preds = []
        for tr in (traj, other):
            sc, sa = make_case(tr)
            preds.append(jitted(sim, "step")(variables, sc, _state(sa), sa.world_pos[2])[0].pos)
        assert np.allclose(preds[0], preds[1], atol=1e-6) == same, name


def test_slot_order_ignores_noise_and_the_cells_local_numbering():
    """Element slots follow the rest shape: noise on the current positions keeps every cell's
    and facet's slot order, and the same mesh written with each cell starting at another of its
    vertices (orientation kept: tets (1, 2, 0, 3), hexes turned about their axis) gives the
    same slots and the same prediction."""
    traj = tiny_trajectory()
    scene, sample = make_case(traj)
    pos = sample.world_pos[1]
    noisy = pos + 0.02 * jax.random.normal(jax.random.PRNGKey(3), pos.shape)
    step_geometry = jax.jit(features.step_geometry)
    a, b = step_geometry(scene, pos), step_geometry(scene, noisy)
    np.testing.assert_array_equal(a.cell_idx, b.cell_idx)
    np.testing.assert_array_equal(a.facet_idx, b.facet_idx)
    turned = {**traj, "cells_tet": traj["cells_tet"][:, [1, 2, 0, 3]],
              "cells_hex": traj["cells_hex"][:, [1, 2, 3, 0, 5, 6, 7, 4]]}
    other, _ = make_case(turned)
    c = step_geometry(other, pos)
    cells = lambda g: {tuple(r[m]) for r, m in zip(np.asarray(g.cell_idx),
                                                   np.asarray(g.cell_vmask))}
    assert cells(c) == cells(a)  # the same vertices in each slot, whatever the file's order
    sim = Simulator(model_config("maven", **SMALL), TINY_DATA)
    variables = trained_variables(sim)
    preds = [jitted(sim, "step")(variables, sc, _state(sample), sample.world_pos[2])[0].pos
             for sc in (scene, other)]
    np.testing.assert_allclose(preds[1], preds[0], atol=2e-5)


def _tet_trajectory(frames: int = 5) -> dict:
    """A 2x2x1 Kuhn-tet box (jittered) over a kinematic quad plate that rises: no hexes."""
    rng = np.random.default_rng(7)
    pts, tets = tet_box((2, 2, 1), size=(1.0, 1.0, 0.5))
    pts = pts + 0.03 * rng.uniform(-1, 1, pts.shape)
    plate = np.array([[-0.5, -0.5, -0.05], [1.5, -0.5, -0.05], [1.5, 1.5, -0.05],
                      [-0.5, 1.5, -0.05]])
    n = len(pts)
    rest = np.concatenate([pts, plate])
    world = np.repeat(rest[None], frames, 0)
    world[:, :n] += 0.01 * rng.standard_normal((frames, n, 3)).cumsum(0)
    world[:, n:, 2] += 0.01 * np.arange(frames)[:, None]
    node_type = np.r_[np.zeros(n), np.full(4, int(NodeType.OBSTACLE))].astype(np.int32)
    return {"mesh_pos": rest.astype(np.float32), "world_pos": world.astype(np.float32),
            "node_type": node_type, "cells_tet": tets.astype(np.int32),
            "cells_hex": np.zeros((0, 8), np.int32),
            "obstacle_facets": (n + np.arange(4))[None].astype(np.int32),
            "stress": rng.uniform(0, 1, (frames, len(rest), 1)).astype(np.float32)}


@pytest.mark.parametrize("element_vectors", [False, True])
def test_a_tet_only_scene_has_4_slot_cells_and_the_same_rollout_as_8(element_vectors):
    """Tets carry 4 vertex slots and 4 facet slots, not 8 and 6 with half of them padding; the
    same parameters roll the scene out as on 8-slot rows (bucket cell_width 8), to float32
    round-off (the sums skip the zero-weight padded terms)."""
    traj = _tet_trajectory()
    four, sample = make_case(traj)
    assert four.cells.shape[1] == 4 and four.cell_facets.shape[1] == 4
    assert four.bucket.cell_width == 4
    eight, _ = make_case(traj, bucket=four.bucket._replace(cell_width=8))
    assert eight.cells.shape[1] == 8 and eight.cell_facets.shape[1] == 6
    sim = Simulator(model_config("maven", **SMALL, element_vectors=element_vectors), TINY_DATA)
    variables = random_variables(sim, eight, sample)
    norm = variables["norm"]
    for t in range(1, 4):
        norm = jitted(sim, "update_normalizers")(norm, *make_case(traj, t, bucket=eight.bucket),
                                                 jax.random.PRNGKey(t))
    variables = {"params": variables["params"], "norm": norm}
    kin = jnp.asarray(pad_vertices(traj["world_pos"][2:], four.node_type.shape[0], axis=1))
    outs = [jitted(sim, "rollout")(variables, sc, _state(sample), kin)[0] for sc in (four, eight)]
    np.testing.assert_allclose(outs[0].pos, outs[1].pos, atol=1e-5)
    np.testing.assert_allclose(outs[0].fields, outs[1].fields, atol=1e-4)


def _mlp_calls(sim: Simulator, variables, scene, sample) -> dict[tuple[str, ...], tuple]:
    """{module path: (inputs, output)} of every MLP the network calls in one step."""
    calls = {}

    def record(next_fun, args, kwargs, context):
        out = next_fun(*args, **kwargs)
        if isinstance(context.module, MLP) and context.method_name == "__call__":
            calls[context.module.path] = (args, out)
        return out

    w = sample.world_pos
    net_args, _ = sim.network_inputs(variables, scene, w[0], w[1], w[2], sample.fields[1])
    with flax.linen.intercept_methods(record):
        sim.network.apply({"params": variables["params"]}, *net_args)
    return calls


def test_element_state_carries_the_element_latents_by_residuals():
    """`element_state`: layer 0's Eq. 7 combines the vertex aggregate with the encoded cell and
    facet (as the paper's), layer 1's with those plus layer 0's h_C (`cell_update`) and h_F
    (`facet_update`), as an MGN edge latent gets its update. One layer is the paper's map."""
    scene, sample = make_case(tiny_trajectory())
    unrolled = dict(SMALL, scan_layers=False, layers=2)
    sim = Simulator(model_config("maven", **unrolled, element_state=True), TINY_DATA)
    variables = random_variables(sim, scene, sample)
    calls = _mlp_calls(sim, variables, scene, sample)
    out = lambda *path: np.asarray(calls[path][1])
    first_input = lambda *path: np.asarray(calls[path][0][0])
    for element, update in (("cell", "cell_update"), ("facet", "facet_update")):
        encoded = out(f"{element}_encoder")
        np.testing.assert_array_equal(first_input("processor_0", f"vertex_to_{element}"), encoded)
        np.testing.assert_allclose(first_input("processor_1", f"vertex_to_{element}"),
                                   encoded + out("processor_0", update), rtol=1e-6, atol=1e-6)
        assert np.abs(out("processor_0", update)).max() > 0.1  # the state does change
    one = dict(unrolled, layers=1)
    paper = Simulator(model_config("maven", **one), TINY_DATA)
    state = Simulator(model_config("maven", **one, element_state=True), TINY_DATA)
    variables = random_variables(paper, scene, sample)
    step = lambda s: np.asarray(jitted(s, "step")(variables, scene, _state(sample),
                                                  sample.world_pos[2])[0].pos)
    np.testing.assert_array_equal(step(state), step(paper))
