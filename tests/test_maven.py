"""MAVEN and its element variants: aggregation weights, vertex relabelling in the equivariant
mode, scan = unrolled layers, and what the ablation switches remove (the contract checks shared by
every model are in test_models.py)."""

from __future__ import annotations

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
    relabelled_steps,
    scanned_and_unrolled_steps,
    tiny_trajectory,
    trained_variables,
)

from maven_jax import features
from maven_jax.models.maven import WEIGHTS, ElementWeights
from maven_jax.simulator import Simulator, model_config


@pytest.mark.parametrize("normalisation", WEIGHTS)
@pytest.mark.parametrize("mode", ["paper", "equivariant"])
def test_element_weights_are_a_partition_of_unity(mode, normalisation):
    rng = np.random.default_rng(0)
    vec = jnp.asarray(rng.standard_normal((6, 8, 3)).astype(np.float32))
    mask = jnp.asarray(np.arange(8)[None] < np.array([4, 8, 8, 4, 6, 8])[:, None])
    vec = jnp.where(mask[..., None], vec, 0.0)
    module = ElementWeights(16, mode, normalisation=normalisation)
    params = module.init(jax.random.PRNGKey(0), vec, mask)
    w = module.apply(params, vec, mask)
    np.testing.assert_allclose(jnp.sum(w, -1), 1.0, atol=1e-6)
    assert bool(jnp.all(jnp.where(mask, True, w == 0)))
    if normalisation == "softmax":  # centred weights may be negative (test_paper_equations)
        assert bool(jnp.all(w >= 0))
    perm = np.r_[rng.permutation(4), 4 + rng.permutation(4)]
    wp = module.apply(params, vec[1:3, perm], mask[1:3, perm])
    if mode == "equivariant":  # permuting slots permutes the weights
        np.testing.assert_allclose(wp, w[1:3, perm], atol=1e-6)
    else:  # paper mode is order dependent (hence the canonical slot order in features.py)
        assert not np.allclose(wp, w[1:3, perm], atol=1e-4)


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
