"""Each of MAVEN's paper equations (docs/model.md, "Equations and the code") against a hand
computation on a tiny scene: one tet and one box hex (Eq. 2), two facets facing each other
(Eqs. 3-5), and two tets sharing a face with given weights (Eqs. 6-10). A changed sign, a swapped
sender and receiver, or another normalisation fails one of these."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
import pytest
from test_simulator import SMALL, TINY_DATA, make_case, tiny_trajectory, trained_variables

from maven_jax import features as feat
from maven_jax.contact import find_facet_contacts
from maven_jax.models import maven
from maven_jax.scene import make_scene
from maven_jax.simulator import Simulator, model_config
from maven_jax.types import NodeType

BOX = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0],
                [0, 0, 1], [1, 0, 1], [1, 1, 1], [0, 1, 1]], float)
RIGHT_TET = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], float)


def _facet_row(scene, vertices) -> int:
    """The facet id of the real facet with exactly these vertices."""
    rows = [f for f in range(scene.facets.shape[0]) if scene.facet_mask[f] and
            set(np.asarray(scene.facets[f])[np.asarray(scene.facet_vmask[f])]) == set(vertices)]
    assert len(rows) == 1, vertices
    return rows[0]


def test_eq2_cell_and_facet_features_current_then_rest():
    """A right tet and a 1x2x3 box, both stretched 2x along x: [volume, surface area] of each
    cell and [area, perimeter] of each facet, at the current positions, then at rest."""
    rest = np.concatenate([RIGHT_TET, BOX * [1, 2, 3] + [5, 0, 0]])
    scene = make_scene(rest, np.zeros(12, np.int32), np.arange(4)[None], 4 + np.arange(8)[None])
    pos = jnp.asarray(np.pad(rest * [2, 1, 1], ((0, scene.node_type.shape[0] - 12), (0, 0))),
                      jnp.float32)
    cell, facet = feat.element_features(scene, pos)
    tet_area_rest, tet_area_now = 1.5 + np.sqrt(3) / 2, 1 + 1 + 0.5 + 1.5
    np.testing.assert_allclose(cell[0], [2 / 6, tet_area_now, 1 / 6, tet_area_rest], rtol=1e-6)
    np.testing.assert_allclose(cell[1], [12, 2 * (2 * 2 + 2 * 3 + 2 * 3), 6,
                                         2 * (1 * 2 + 1 * 3 + 2 * 3)], rtol=1e-6)
    s2, s5 = np.sqrt(2), np.sqrt(5)
    tet_facets = {  # the tet's faces as vertex sets: (current area, perimeter), (rest ...)
        (0, 1, 2): ((1.0, 3 + s5), (0.5, 2 + s2)),
        (0, 1, 3): ((1.0, 3 + s5), (0.5, 2 + s2)),
        (0, 2, 3): ((0.5, 2 + s2), (0.5, 2 + s2)),
        (1, 2, 3): ((1.5, 2 * s5 + s2), (np.sqrt(3) / 2, 3 * s2)),
    }
    for vertices, (now, then) in tet_facets.items():
        np.testing.assert_allclose(facet[_facet_row(scene, vertices)], [*now, *then], rtol=1e-6)
    # the box's x = 5 face (2 x 3, unchanged by the stretch along x) and its z = 0 face (1 x 2,
    # stretched to 2 x 2)
    np.testing.assert_allclose(facet[_facet_row(scene, (4, 7, 11, 8))], [6, 10, 6, 10], rtol=1e-6)
    np.testing.assert_allclose(facet[_facet_row(scene, (4, 5, 6, 7))], [4, 8, 2, 6], rtol=1e-6)


def _facing_facets():
    """A unit box hex (NORMAL) and, 0.1 above its top face, an OBSTACLE triangle whose normal
    points down at the box; the triangle moves down by 0.05 in the next step."""
    tri = np.array([[0.2, 0.2, 1.1], [0.2, 0.8, 1.1], [0.8, 0.2, 1.1]])  # normal -z
    rest = np.concatenate([BOX, tri])
    node_type = np.r_[np.zeros(8), np.full(3, int(NodeType.OBSTACLE))].astype(np.int32)
    scene = make_scene(rest, node_type, None, np.arange(8)[None], np.array([[8, 9, 10, -1]]))
    v = scene.node_type.shape[0]
    pos = jnp.asarray(np.pad(rest, ((0, v - 11), (0, 0))), jnp.float32)
    next_pos = pos.at[8:11, 2].add(-0.05)
    return scene, pos, next_pos


def test_eq3_face_face_features_of_two_facing_facets():
    scene, pos, _ = _facing_facets()
    top, tri = _facet_row(scene, (4, 5, 6, 7)), _facet_row(scene, (8, 9, 10))
    pairs = find_facet_contacts(scene, pos, 0.2, 8)
    # the box's top facet receives from the triangle (0.1 away), and nothing else is in reach
    assert int(pairs.count) == 1 and int(pairs.overflow) == 0
    assert (int(pairs.receivers[0]), int(pairs.senders[0])) == (top, tri)
    geom = feat.step_geometry(scene, pos)
    got = np.asarray(feat.contact_features(geom, pairs))[0]
    d = np.array([0.5, 0.5, 1.0]) - np.array([0.4, 0.4, 1.1])  # receiver - sender centroid
    # vertex -> own centroid vectors in canonical order, by their projection on (1, 0.618,
    # 0.414): -0.32, 0.05, 0.28 for the triangle, -0.81, -0.19, 0.19, 0.81 for the quad; the
    # triangle's slot 3 is padding
    sender = [[-0.2, -0.2, 0], [-0.2, 0.4, 0], [0.4, -0.2, 0], [0, 0, 0]]
    receiver = [[-0.5, -0.5, 0], [-0.5, 0.5, 0], [0.5, -0.5, 0], [0.5, 0.5, 0]]
    want = np.concatenate([d, [np.linalg.norm(d)], np.ravel(sender), np.ravel(receiver),
                           [0, 0, -1], [0, 0, 1]])
    np.testing.assert_allclose(got, want, atol=1e-6)
    assert np.all(np.asarray(feat.contact_features(geom, pairs))[1:] == 0)  # padded pairs
    # `model.contact_gap` (not in the paper): each centroid 0.1 from the other facet's plane, on
    # the side its normal points to; the triangle lowered to 0.05 below the top face: -0.15
    gaps = np.asarray(feat.contact_gaps(geom, pairs))
    np.testing.assert_allclose(gaps[0], [0.1, 0.1], atol=1e-6)
    assert np.all(gaps[1:] == 0)
    low = feat.step_geometry(scene, pos.at[8:11, 2].add(-0.25))
    np.testing.assert_allclose(np.asarray(feat.contact_gaps(low, pairs))[0], [-0.15, -0.15],
                               atol=1e-6)


def test_eq4_eq5_scripted_features_and_the_flag_through_the_normaliser():
    scene, pos, next_pos = _facing_facets()
    s = np.asarray(feat.scripted_features(scene, pos, next_pos))
    np.testing.assert_allclose(s[8:11], [[1, 0, 0, -0.05]] * 3, atol=1e-7)
    assert np.all(s[:8] == 0) and np.all(s[11:] == 0)
    geom = feat.step_geometry(scene, pos)
    tri, top = _facet_row(scene, (8, 9, 10)), _facet_row(scene, (4, 5, 6, 7))
    f = np.asarray(feat.facet_scripted(geom, jnp.asarray(s)))
    np.testing.assert_allclose(f[tri], [1, 0, 0, -0.05] * 3 + [0] * 4, atol=1e-7)
    assert np.all(f[top] == 0)
    # the flag is constant (1) over the rows its normaliser sees: normalised it would be 0, the
    # same as a free vertex; the network must still get 1
    sim = Simulator(model_config("maven", **SMALL), TINY_DATA)
    traj = tiny_trajectory()
    variables = trained_variables(sim)
    case_scene, sample = make_case(traj)
    wp = sample.world_pos
    (_, inputs), _ = sim.network_inputs(variables, case_scene, wp[0], wp[1], wp[2],
                                        sample.fields[0])
    plate = _facet_row(case_scene, tuple(range(len(traj["mesh_pos"]) - 4,
                                               len(traj["mesh_pos"]))))
    np.testing.assert_array_equal(np.asarray(inputs.facet_scripted)[plate, ::4], 1.0)
    free = np.asarray(~feat.is_scripted(case_scene))[np.asarray(case_scene.facets)].all(-1)
    assert np.all(np.asarray(inputs.facet_scripted)[free & np.asarray(case_scene.facet_mask)] == 0)


def test_eq6_weight_normalisations_by_hand():
    logits = jnp.array([[1.0, 2.0, 3.0, 6.0, 9.0], [0.5, 0.5, 0.5, 0.5, 0.5]])
    mask = jnp.array([[True, True, True, True, False], [True, True, True, True, True]])
    # centred: mean of the real logits 3, corrections (-2, -1, 0, 3), (1 + c) / 4
    np.testing.assert_allclose(maven.centred_weights(logits, mask),
                               [[-0.25, 0, 0.25, 1.0, 0], [0.2] * 5], atol=1e-7)
    e = np.exp([1.0, 2.0, 3.0, 6.0])
    np.testing.assert_allclose(maven.masked_softmax(logits, mask)[0], [*(e / e.sum()), 0],
                               rtol=1e-6)


def _two_tets():
    """Two tets sharing the face (1, 2, 3): vertex 0 and 4 are in one cell each, 1-3 in both."""
    cells = jnp.array([[0, 1, 2, 3], [4, 1, 3, 2]])
    w = jnp.array([[0.1, 0.2, 0.3, 0.4], [0.5, -0.25, 0.5, 0.25]])  # centred weights may be < 0
    return cells, w


def test_eq7_vertex_to_cell_aggregation():
    cells, w = _two_tets()
    h_v = jnp.arange(10.0).reshape(5, 2)  # vertex v carries (2v, 2v + 1)
    want = [[0.2 * 2 + 0.3 * 4 + 0.4 * 6, 0.1 + 0.2 * 3 + 0.3 * 5 + 0.4 * 7],
            [0.5 * 8 - 0.25 * 2 + 0.5 * 6 + 0.25 * 4, 0.5 * 9 - 0.25 * 3 + 0.5 * 7 + 0.25 * 5]]
    np.testing.assert_allclose(maven.aggregate(w, h_v, cells), want, rtol=1e-6)


def test_eq8_eq9_facet_cell_weights_are_the_cells_weights_of_that_facet():
    traj = tiny_trajectory()
    scene, _ = make_case(traj)
    geom = feat.step_geometry(scene, jnp.asarray(scene.mesh_pos))
    a_cf = jnp.asarray(np.random.default_rng(0).random(scene.cell_facets.shape), jnp.float32)
    a_fc = np.asarray(maven.facet_cell_weights(a_cf, scene, geom.facet_cell_slot))
    fc, fmask = np.asarray(scene.facet_cells), np.asarray(scene.facet_cell_mask)
    cf = np.asarray(scene.cell_facets)
    checked = 0
    for f in np.flatnonzero(np.asarray(scene.facet_mask)):
        for k in range(2):
            if not fmask[f, k]:
                assert a_fc[f, k] == 0
                continue
            c = fc[f, k]
            slot = int(np.flatnonzero(cf[c] == f)[0])  # where the cell lists this facet
            assert a_fc[f, k] == np.asarray(a_cf)[c, slot]
            checked += 1
    assert checked > scene.facet_mask.sum()  # interior facets (two cells) were among them


@pytest.mark.parametrize("mode", maven.DISAGGREGATIONS)
def test_eq10_disaggregation_sum_and_mean(mode):
    cells, w = _two_tets()
    h_c = jnp.array([[1.0, 10.0], [2.0, 20.0]])
    scale = maven.disaggregation_scale(w, cells, 6, mode)
    got = np.asarray(maven.disaggregate(w, h_c, cells, scale))
    # vertex: (its weight in cell 0, in cell 1); vertex 5 is in no cell
    share = {0: (0.1, 0), 1: (0.2, -0.25), 2: (0.3, 0.25), 3: (0.4, 0.5), 4: (0, 0.5), 5: (0, 0)}
    for v, (a0, a1) in share.items():
        total = a0 * np.array([1.0, 10.0]) + a1 * np.array([2.0, 20.0])
        norm = abs(a0) + abs(a1)
        want = total if mode == "sum" else (total / norm if norm else 0 * total)
        np.testing.assert_allclose(got[v], want, rtol=1e-6, atol=1e-7, err_msg=f"vertex {v}")


def _tiny_raw(**options):
    """The tiny scene and the raw inputs of its first step for a MAVEN with `options`."""
    sim = Simulator(model_config("maven", **SMALL, **options), TINY_DATA)
    scene, sample = make_case(tiny_trajectory())
    wp = sample.world_pos
    return scene, sim._raw(scene, wp[0], wp[1], wp[2], sample.fields[0])[1]


def test_element_vectors_current_then_rest_in_canonical_order():
    """`model.element_vectors` (not in the paper): a unit box stretched 2x along x carries its
    centroid->vertex vectors, current then rest, in the rest shape's order (the corners by their
    projection on (1, 0.618, 0.414): vertices 0, 4, 3, 1, 7, 5, 2, 6)."""
    scene = make_scene(BOX, np.zeros(8, np.int32), None, np.arange(8)[None])
    pos = jnp.asarray(np.pad(BOX * [2, 1, 1], ((0, scene.node_type.shape[0] - 8), (0, 0))),
                      jnp.float32)
    geom = feat.step_geometry(scene, pos)
    got = np.asarray(feat.element_vectors(geom.cell_vec, geom.cell_idx, geom.cell_vmask, scene, 8))
    order = [0, 4, 3, 1, 7, 5, 2, 6]
    rest = BOX[order] - 0.5
    np.testing.assert_allclose(got[0], np.r_[np.ravel(rest * [2, 1, 1]), np.ravel(rest)],
                               atol=1e-6)
    scene, raw = _tiny_raw(element_vectors=True)
    assert raw["cell_shape"][0].shape == (scene.cells.shape[0], 48)
    assert raw["facet_shape"][0].shape == (scene.facets.shape[0], 24)
    assert "cell_shape" not in _tiny_raw()[1]


def _rotation(a, b, c) -> np.ndarray:
    """A rotation matrix from three angles (about x, then y, then z)."""
    cx, sx, cy, sy, cz, sz = np.cos(a), np.sin(a), np.cos(b), np.sin(b), np.cos(c), np.sin(c)
    rx = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
    ry = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    rz = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
    return rz @ ry @ rx


def _voigt(e: np.ndarray) -> np.ndarray:
    return e[[0, 1, 2, 0, 1, 0], [0, 1, 2, 1, 2, 2]]


def test_element_strain_of_an_affine_motion_by_hand():
    """`model.element_strain` (not in the paper): a right tet and a unit box moved by one
    affine map x = R F X + t. Each cell's strain is (F^T F - I) / 2, exact for the tet and for
    the box's least-squares fit; each facet's is that tensor's in-plane part P E P (P = I - n n^T,
    n the facet's rest normal), 0 along its normal; a rigid motion (F = I) strains nothing."""
    rest = np.concatenate([RIGHT_TET, BOX + [3, 0, 0]])
    scene = make_scene(rest, np.zeros(12, np.int32), np.arange(4)[None], 4 + np.arange(8)[None])
    r = _rotation(0.3, -1.1, 0.7)
    for f in (np.array([[2.0, 0.3, 0.0], [0.0, 1.0, 0.1], [0.2, 0.0, 0.9]]), np.eye(3)):
        x = rest @ (r @ f).T + [5.0, -2.0, 1.0]
        pos = jnp.asarray(np.pad(x, ((0, scene.node_type.shape[0] - 12), (0, 0))), jnp.float32)
        cell, facet = map(np.asarray, feat.element_strain(scene, feat.step_geometry(scene, pos)))
        e = 0.5 * (f.T @ f - np.eye(3))
        np.testing.assert_allclose(cell[:2], [_voigt(e)] * 2, atol=2e-5)
        assert not np.any(cell[2:]) and not np.any(facet[~np.asarray(scene.facet_mask)])
        for k in np.flatnonzero(np.asarray(scene.facet_mask)):
            v = np.asarray(scene.facets[k])
            n = np.cross(rest[v[1]] - rest[v[0]], rest[v[2]] - rest[v[0]])
            p = np.eye(3) - np.outer(n, n) / (n @ n)
            np.testing.assert_allclose(facet[k], _voigt(p @ e @ p), atol=2e-5, err_msg=f"{k}")
    scene, raw = _tiny_raw(element_strain=True)
    assert raw["cell_strain"][0].shape == (scene.cells.shape[0], 6)
    assert raw["facet_strain"][0].shape == (scene.facets.shape[0], 6)
    assert "cell_strain" not in _tiny_raw()[1]


def test_eq1_vertex_inputs_node_type_velocity_fields():
    scene, pos, _ = _facing_facets()
    prev = pos.at[0].add(jnp.array([0.1, 0.0, -0.2]))
    fields = jnp.arange(pos.shape[0], dtype=jnp.float32)[:, None]
    got = np.asarray(feat.vertex_features(scene, prev, pos, fields))
    np.testing.assert_allclose(got[0], [1, 0, 0, -0.1, 0, 0.2, 0], atol=1e-6)  # NORMAL, x^t-x^t-1
    np.testing.assert_allclose(got[9], [0, 1, 0, 0, 0, 0, 9], atol=1e-6)  # OBSTACLE, at rest


def test_weight_heads_aggregate_each_channel_group_with_its_own_weights():
    """`weight_heads` H = 2: channels 0-1 of each vertex are aggregated with head 0's weights
    (those of the Eq. 7 test), channels 2-3 with head 1's (the same weights in reverse slot
    order), computed by hand; Eq. 10 the same way, per head, for both readings."""
    cells, w = _two_tets()
    w2 = jnp.stack([w, w[:, ::-1]], -1)  # [C,K,2]
    h_v = jnp.arange(20.0).reshape(5, 4)  # vertex v carries (4v, 4v + 1, 4v + 2, 4v + 3)
    rev = np.asarray(w[:, ::-1])
    want = [[sum(rev[c, k] * (4 * int(cells[c, k]) + j) for k in range(4)) for j in (2, 3)]
            for c in range(2)]
    got = np.asarray(maven.aggregate(w2, h_v, cells))
    np.testing.assert_allclose(got[:, :2], maven.aggregate(w, h_v[:, :2], cells), rtol=1e-6)
    np.testing.assert_allclose(got[:, 2:], want, rtol=1e-6)
    h_c = jnp.array([[1.0, 10.0, 100.0, 1000.0], [2.0, 20.0, 200.0, 2000.0]])
    for mode in maven.DISAGGREGATIONS:
        scale = maven.disaggregation_scale(w2, cells, 6, mode)
        assert scale.shape == (6, 2)
        got = np.asarray(maven.disaggregate(w2, h_c, cells, scale))
        for head, (ww, cols) in enumerate(((w, slice(0, 2)), (w[:, ::-1], slice(2, 4)))):
            one = maven.disaggregate(ww, h_c[:, cols], cells,
                                     maven.disaggregation_scale(ww, cells, 6, mode))
            np.testing.assert_allclose(got[:, cols], one, rtol=1e-6, err_msg=f"{mode} {head}")
    # vertex 0 is in cell 0 only, slot 0: head 1's weight there is w[0, 3] = 0.4
    ones = maven.disaggregation_scale(w2, cells, 6, "sum")
    np.testing.assert_allclose(maven.disaggregate(w2, h_c, cells, ones)[0],
                               [0.1, 1.0, 40.0, 400.0], rtol=1e-6)



def test_element_moments_by_hand_on_a_right_tet():
    """`element_moments`, on the right tet (centroid (1/4, 1/4, 1/4)) in an 8-slot row whose
    padded slots (d = 0) point at vertex 4. Eq. 7's moment of a linear field h = g . x is
    (sum_k d_k d_k^T) g = (I - J/4) g, J all ones: (1, 2, 3) -> (-1/2, 1/2, 3/2); a constant
    field has moment 0. Eq. 10's moment gives vertex k its own d_k . p, here p = (1, 0, 0) in
    channel 0 and (0, 0, 2) in channel 1: 0 to the padded slots' vertex, 0 summed over the
    cell (a difference of its vertices, as the internal forces of a uniform stress)."""
    d = np.zeros((1, 8, 3))
    d[0, :4] = RIGHT_TET - 0.25
    idx = jnp.array([[0, 1, 2, 3, 4, 4, 4, 4]])
    h = np.zeros((5, 2))
    h[:4, 0] = RIGHT_TET @ [1.0, 2.0, 3.0]
    h[:4, 1] = 7.0
    h[4] = 100.0
    got = np.asarray(maven.moment(jnp.asarray(d), jnp.asarray(h), idx)).reshape(1, 3, 2)
    np.testing.assert_allclose(got[0, :, 0], [-0.5, 0.5, 1.5], atol=1e-6)
    np.testing.assert_allclose(got[0, :, 1], [0, 0, 0], atol=1e-6)
    p = jnp.array([[[1.0, 0.0], [0.0, 0.0], [0.0, 2.0]]])  # [N,3,L]: the x and z vectors
    back = np.asarray(maven.moment_back(jnp.asarray(d), p, idx, 5))
    np.testing.assert_allclose(back[:, 0], [-0.25, 0.75, -0.25, -0.25, 0], atol=1e-6)
    np.testing.assert_allclose(back[:, 1], [-0.5, -0.5, -0.5, 1.5, 0], atol=1e-6)
    np.testing.assert_allclose(back[:4].sum(0), [0, 0], atol=1e-6)


def test_element_messages_sum_per_slot_messages_with_the_weights():
    """`element_messages`: Eq. 7 sums per-slot messages m[n,k] (not h_v) with the weights and
    Eq. 10 gives vertex idx[n,k] the weighted message of its own slot, by hand on two tets."""
    cells, w = _two_tets()
    msg = jnp.arange(16.0).reshape(2, 4, 2)  # m[n,k] = (8n + 2k, 8n + 2k + 1)
    want = [[sum(float(w[n, k]) * (8 * n + 2 * k + j) for k in range(4)) for j in (0, 1)]
            for n in range(2)]
    np.testing.assert_allclose(maven.combine(w, msg), want, rtol=1e-6)
    got = np.asarray(maven.disaggregate(w, msg, cells,
                                        maven.disaggregation_scale(w, cells, 6, "sum")))
    # vertex 2: slot 2 of cell 0 (weight 0.3, message (4, 5)), slot 3 of cell 1 (0.25, (14, 15))
    np.testing.assert_allclose(got[2], [0.3 * 4 + 0.25 * 14, 0.3 * 5 + 0.25 * 15], rtol=1e-6)
    np.testing.assert_allclose(got[0], [0.0, 0.1], rtol=1e-6)  # slot 0 of cell 0 only
    np.testing.assert_allclose(got[5], [0.0, 0.0])  # in no cell
    # the same message in every slot is the plain disaggregation of Eq. 10
    h = jnp.array([[1.0, 10.0], [2.0, 20.0]])
    scale = maven.disaggregation_scale(w, cells, 6, "mean")
    np.testing.assert_array_equal(maven.disaggregate(w, jnp.repeat(h[:, None], 4, 1), cells, scale),
                                  maven.disaggregate(w, h, cells, scale))
