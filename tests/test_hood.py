"""HOOD: the layer split of paper Table 3, coarse levels that carry information farther than MGN
with the same number of blocks, padding rows that change nothing, scanned = unrolled stages
(shared contract checks: test_models.py)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from test_simulator import TINY_DATA, jitted, make_case, random_variables, tiny_trajectory

from maven_jax.meshgen import hex_box
from maven_jax.models.hood import split_layers
from maven_jax.scene import make_scene, pad_vertices
from maven_jax.simulator import DataSpec, Sample, Simulator, model_config


def test_split_layers_gives_the_paper_splits():
    # Table 3: MBD "6+9" at 15 blocks as HOOD's five stages of 3 (fine, 1, 2, 1, fine)
    assert split_layers(15, 3) == ((0, 3), (1, 3), (2, 3), (1, 3), (0, 3))
    fine = lambda stages: sum(n for lvl, n in stages if lvl == 0)
    assert fine(split_layers(15, 3, 0.8)) == 12 and fine(split_layers(15, 3, 2 / 3)) == 10
    for layers in range(1, 21):
        stages = split_layers(layers, 3)
        assert sum(n for _, n in stages) == layers
        if layers >= 3:  # fine blocks before and after the coarse ones
            assert stages[0][0] == stages[-1][0] == 0 and 2 <= fine(stages) < layers
        levels = [lvl for lvl, _ in stages]
        assert levels == levels[::-1] or layers == 2  # a symmetric U


def _bar(cells=24):
    """A 1x1xN hex bar along z, no obstacle, every vertex NORMAL: mesh hops = z layers."""
    pts, hexes = hex_box((1, 1, cells), size=(1.0, 1.0, float(cells)))
    return pts.astype(np.float32), hexes


def _forward(name, scene, prev, pos, layers=5):
    spec = DataSpec(fields=(), input_fields=(), r_facet=0.1, r_world=0.1)
    sim = Simulator(model_config(name, latent=16, layers=layers), spec)
    v = scene.node_type.shape[0]
    fields = jnp.zeros((v, 0))
    wp = jnp.stack([prev, pos, pos])
    variables = random_variables(sim, scene, Sample(wp, jnp.zeros((2, v, 0))))
    out, _ = jitted(sim, "_forward")(variables, scene, prev, pos, pos, fields)
    return np.asarray(out)


def _reach(stages, graphs, start, n):
    """Vertices a change at `start` reaches through the blocks: one hop on the block's level
    graph (undirected edges [E,2]) per block."""
    reach = np.zeros(n, bool)
    reach[start] = True
    for lvl, blocks in stages:
        e = graphs[lvl]
        for _ in range(blocks):
            step = reach.copy()
            step[e[:, 1][reach[e[:, 0]]]] = True
            step[e[:, 0][reach[e[:, 1]]]] = True
            reach = step
    return reach


def test_coarse_levels_carry_information_farther_than_mgn():
    """A velocity kick at one end of a bar changes exactly the vertices the blocks' graphs reach
    from it: for MGN the 5-hop ball, for HOOD with the same 5 blocks also its coarse hops."""
    pts, hexes = _bar()
    n = len(pts)
    nt = np.zeros(n, np.int32)
    layer = np.round(pts[:, 2]).astype(int)  # z layer = hop distance from the z=0 face
    changed, expected = {}, {}
    for name in ("mgn", "hood"):
        scene = make_scene(pts, nt, cells_hex=hexes, hierarchy="hood" if name == "hood" else None)
        pos = jnp.asarray(pad_vertices(pts, scene.node_type.shape[0]))
        kicked = pos.at[0].add(jnp.array([0.0, 0.0, 0.3]))  # velocity of vertex 0 (z = 0)
        a, b = _forward(name, scene, pos, pos), _forward(name, scene, kicked, pos)
        changed[name] = np.abs(a - b).max(axis=1)[:n] > 0
        graphs = [scene.edges[scene.edge_mask]]
        stages = ((0, 5),)
        if name == "hood":
            h = scene.hierarchy
            graphs += [h.edges[k][h.edge_mask[k]] for k in range(2)]
            stages = split_layers(5, 3)
        expected[name] = _reach(stages, graphs, 0, n)
        np.testing.assert_array_equal(changed[name], expected[name])
    assert layer[changed["mgn"]].max() == 5
    assert layer[changed["hood"]].max() > 5 and changed["hood"].sum() > changed["mgn"].sum()


def test_padding_rows_change_nothing():
    pts, hexes = _bar(6)
    nt = np.zeros(len(pts), np.int32)
    own = make_scene(pts, nt, cells_hex=hexes, hierarchy="hood")
    b = own.bucket
    big = make_scene(pts, nt, cells_hex=hexes, hierarchy="hood",
                     bucket=b._replace(vertices=2 * b.vertices, edges=2 * b.edges,
                                       coarse_edges=2 * b.coarse_edges))
    n = len(pts)
    outs = []
    for scene, fill in ((own, 0.0), (big, 7.0)):
        v = scene.node_type.shape[0]
        pos = np.full((v, 3), fill, np.float32)  # padding rows hold garbage in `big`
        pos[:n] = pts
        prev = pos.copy()
        prev[:n] -= 0.01 * np.random.default_rng(0).standard_normal((n, 3)).astype(np.float32)
        outs.append(_forward("hood", scene, jnp.asarray(prev), jnp.asarray(pos))[:n])
    np.testing.assert_allclose(outs[0], outs[1], atol=1e-5)


def test_scanned_stages_equal_unrolled_blocks():
    scene, sample = make_case(tiny_trajectory(), hierarchy="hood")
    cfg = dict(latent=16, layers=5)
    scanned = Simulator(model_config("hood", **cfg), TINY_DATA)
    unrolled = Simulator(model_config("hood", **cfg, scan_layers=False), TINY_DATA)
    variables = random_variables(scanned, scene, sample)
    params = {k: ({f"processor_{i}": jax.tree_util.tree_map(lambda x, i=i: x[i], p["processor"])
                   for i in range(jax.tree_util.tree_leaves(p)[0].shape[0])}
                  if k.startswith("stage") else p) for k, p in variables["params"].items()}
    wp = sample.world_pos
    a, _ = jax.jit(scanned._forward)(variables, scene, wp[0], wp[1], wp[2], sample.fields[0])
    b, _ = jax.jit(unrolled._forward)({"params": params, "norm": variables["norm"]}, scene,
                                      wp[0], wp[1], wp[2], sample.fields[0])
    np.testing.assert_allclose(a, b, atol=1e-5)


def test_a_scene_without_coarse_levels_is_refused():
    scene, sample = make_case(tiny_trajectory())
    sim = Simulator(model_config("hood", latent=16, layers=3), TINY_DATA)
    with pytest.raises(ValueError, match="hierarchy='hood'"):
        sim.init(jax.random.PRNGKey(0), scene, sample)
