"""MeshGraphNets baseline and Model C: scan = unrolled and world edges carry the contact (MGN and
GT), and Model C's vertex geometry against a numpy average (shared contract checks:
test_models.py)."""

from __future__ import annotations

import jax
import numpy as np
import pytest
from test_simulator import (
    TINY_DATA,
    make_case,
    scanned_and_unrolled_steps,
    tiny_trajectory,
)

from maven_jax import features as feat
from maven_jax.simulator import Simulator


@pytest.mark.parametrize("name", ["mgn", "gt"])
def test_scan_equals_unrolled_layers_and_world_edges_matter(name):
    """Node models on mesh + world edges (MGN, GT): scanned = unrolled, contact is seen."""
    scanned, variables, scene, state, nxt, (a, ia), b = scanned_and_unrolled_steps(name)
    np.testing.assert_allclose(a.pos, b.pos, atol=1e-5)
    # without world edges (radius 0) the prediction near the plate changes
    blind = Simulator(scanned.config, TINY_DATA.__class__(**{**TINY_DATA.__dict__, "r_world": 0.0}))
    c, ic = jax.jit(blind.step)(variables, scene, state, nxt)
    assert int(ia.num_contacts) > 0 and int(ic.num_contacts) == 0
    assert not np.allclose(np.asarray(a.pos), np.asarray(c.pos), atol=1e-6)


def test_model_c_vertex_geometry_is_the_incident_average():
    traj = tiny_trajectory()
    scene, sample = make_case(traj)
    cell, facet = jax.jit(feat.element_features)(scene, sample.world_pos[1])
    got = np.asarray(jax.jit(feat.vertex_geometry)(scene, cell, facet))
    cells, cmask = np.asarray(scene.cells), np.asarray(scene.cell_vmask & scene.cell_mask[:, None])
    facets = np.asarray(scene.facets)
    fmask = np.asarray(scene.facet_vmask & scene.facet_mask[:, None])
    for v in range(len(traj["mesh_pos"])):
        c = np.nonzero(np.any((cells == v) & cmask, 1))[0]
        f = np.nonzero(np.any((facets == v) & fmask, 1))[0]
        ref_c = np.asarray(cell)[c].mean(0) if len(c) else np.zeros(4)
        np.testing.assert_allclose(got[v, :4], ref_c, rtol=1e-5, atol=1e-7)
        np.testing.assert_allclose(got[v, 4:], np.asarray(facet)[f].mean(0), rtol=1e-5)
