"""HCMT: the CMT/HMT split, the coarse-level inputs (shapes, masks, both directions), the coarse
levels carrying a perturbation farther than GT at the same depth, and padded coarse and mesh
edges changing nothing (shared contract checks, incl. hierarchy padding: test_models.py)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from test_simulator import (
    SMALL,
    TINY_DATA,
    jitted,
    make_case,
    random_variables,
    tiny_trajectory,
    trained_variables,
)

from maven_jax.meshgen import hex_box
from maven_jax.models.hcmt import schedule
from maven_jax.scene import make_scene, pad_vertices
from maven_jax.simulator import Sample, Simulator, model_config
from maven_jax.types import NodeType


def test_schedule_splits_the_layers():
    assert schedule(15, 3) == (6, ((0, 2), (1, 2), (2, 1), (1, 2), (0, 2)))  # paper: 6+9
    assert schedule(2, 3) == (1, ((2, 1),)) and schedule(3, 3) == (2, ((2, 1),))
    for layers in range(2, 31):
        n_cmt, stages = schedule(layers, 3)
        assert n_cmt >= 1 and n_cmt + sum(n for _, n in stages) == layers
        levels = [lv for lv, _ in stages]
        assert 2 in levels and levels == levels[::-1]  # the coarsest level, a symmetric U
    with pytest.raises(ValueError, match=">= 2 layers"):
        schedule(1, 3)
    with pytest.raises(ValueError, match=">= 2 layers"):
        Simulator(model_config("hcmt", latent=16, layers=1), TINY_DATA)


def _inputs(sim, scene, sample, variables):
    wp = sample.world_pos
    return jitted(sim, "network_inputs")(variables, scene, wp[0], wp[1], wp[2], sample.fields[0])


def test_coarse_inputs_follow_the_hierarchy():
    sim = Simulator(model_config("hcmt", **SMALL), TINY_DATA)
    variables = trained_variables(sim)
    scene, sample = make_case(tiny_trajectory(), hierarchy="bistride")
    (_, x), _ = _inputs(sim, scene, sample, variables)
    hi = scene.hierarchy
    levels, ec = hi.edge_mask.shape
    assert levels == 2 and hi.level_mask.shape[0] == 3
    assert x.coarse_edge.shape == (levels, 2 * ec, 8) and x.coarse.senders.shape == (levels, 2 * ec)
    np.testing.assert_array_equal(x.level_mask, hi.level_mask)
    e, m = np.asarray(hi.edges), np.asarray(hi.edge_mask)
    s, r, cm = (np.asarray(a) for a in x.coarse)
    for k in range(levels):
        np.testing.assert_array_equal(cm[k], np.r_[m[k], m[k]])
        pairs = {(a, b) for a, b, keep in zip(s[k], r[k], cm[k]) if keep}
        assert pairs == {(a, b) for a, b in e[k][m[k]]} | {(b, a) for a, b in e[k][m[k]]}
        members = np.flatnonzero(np.asarray(hi.level_mask[k + 1]))
        assert np.isin(s[k][cm[k]], members).all() and np.isin(r[k][cm[k]], members).all()
        assert np.all(np.asarray(x.coarse_edge)[k][~cm[k]] == 0)
        assert np.all(np.any(np.asarray(x.coarse_edge)[k][cm[k]] != 0, -1))
    assert m[0].sum() > 0  # the tiny scene's level 2 (one vertex per body) has no edges


def _bar(n: int = 16):
    """A 1x1xn hex bar (NORMAL, no contact) with its bistride hierarchy, and a sample."""
    pts, hexes = hex_box((1, 1, n), size=(1.0, 1.0, float(n)))
    node_type = np.full(len(pts), int(NodeType.NORMAL), np.int32)
    scene = make_scene(pts.astype(np.float32), node_type, cells_hex=hexes, hierarchy="bistride")
    v = scene.node_type.shape[0]
    rng = np.random.default_rng(0)
    frames = pts[None] + 0.01 * rng.standard_normal((3, *pts.shape)).cumsum(0)
    sample = Sample(jnp.asarray(pad_vertices(frames.astype(np.float32), v, axis=1)),
                    jnp.zeros((2, v, 1), jnp.float32))
    return pts, scene, sample


def _reach(name: str, pts, scene, sample, blind: bool = False) -> float:
    """How far along the bar (z) a change of vertex 0's input changes the prediction (`blind`:
    with every coarse edge masked out)."""
    sim = Simulator(model_config(name, latent=16, layers=2), TINY_DATA)
    variables = random_variables(sim, scene, sample)
    (sc, x), _ = _inputs(sim, scene, sample, variables)
    if blind:
        x = x._replace(coarse=x.coarse._replace(mask=jnp.zeros_like(x.coarse.mask)))
    mgn = x if name == "gt" else x.mesh
    bumped = mgn._replace(vertex=mgn.vertex.at[0].add(1.0))
    bumped = bumped if name == "gt" else x._replace(mesh=bumped)
    apply = jax.jit(lambda a: sim.network.apply({"params": variables["params"]}, sc, a)[0])
    changed = np.any(np.abs(np.asarray(apply(bumped) - apply(x)))[:len(pts)] > 1e-6, -1)
    assert changed[0]
    return float(np.max(np.abs(pts[changed, 2] - pts[0, 2])))


def test_coarse_levels_reach_farther_than_gt_at_the_same_depth():
    pts, scene, sample = _bar()
    gt, hcmt = _reach("gt", pts, scene, sample), _reach("hcmt", pts, scene, sample)
    assert gt == 2.0  # two attention layers: two mesh hops along the bar
    assert hcmt >= 2 * gt, (gt, hcmt)  # 1 CMT block + 1 block on level 2
    # without the coarse edges only the CMT block's one mesh hop is left
    assert _reach("hcmt", pts, scene, sample, blind=True) == 1.0


def test_padded_coarse_and_mesh_edges_change_nothing():
    """Extra edges with mask False, huge features and any end points: the same output."""
    sim = Simulator(model_config("hcmt", **SMALL), TINY_DATA)
    variables = trained_variables(sim)
    scene, sample = make_case(tiny_trajectory(), hierarchy="bistride")
    (sc, x), pairs = _inputs(sim, scene, sample, variables)
    assert int(pairs.count) > 0
    rng = np.random.default_rng(1)
    v = scene.node_type.shape[0]
    cat = lambda a, b, axis=0: jnp.concatenate([a, jnp.asarray(b)], axis)
    levels = x.coarse.senders.shape[0]
    idx = lambda *shape: rng.integers(0, v, shape).astype(np.int32)
    m = x.mesh
    bigger = x._replace(
        mesh=m._replace(mesh_edge=cat(m.mesh_edge, 1e3 * rng.standard_normal((40, 8))),
                        senders=cat(m.senders, idx(40)), receivers=cat(m.receivers, idx(40)),
                        edge_mask=cat(m.edge_mask, np.zeros(40, bool))),
        coarse_edge=cat(x.coarse_edge, 1e3 * rng.standard_normal((levels, 24, 8)), 1),
        coarse=x.coarse._replace(senders=cat(x.coarse.senders, idx(levels, 24), 1),
                                 receivers=cat(x.coarse.receivers, idx(levels, 24), 1),
                                 mask=cat(x.coarse.mask, np.zeros((levels, 24), bool), 1)))
    apply = jax.jit(lambda a: sim.network.apply({"params": variables["params"]}, sc, a))
    for got, ref in zip(apply(bigger), apply(x)):
        np.testing.assert_allclose(got, ref, atol=1e-5)
