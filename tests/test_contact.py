"""Contact search against independent references: analytic distances, a QP for the polygon
distance with a scipy cKDTree broad phase, cKDTree radius pairs for world edges; dense and grid
broad phases agree exactly; overflow is counted; scenes that cannot touch compile no search."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.optimize import minimize
from scipy.spatial import cKDTree

from maven_jax import contact
from maven_jax.contact import SearchConfig, facet_distance, find_facet_contacts, find_world_edges
from maven_jax.data import NodeType
from maven_jax.meshgen import hex_box, tet_box
from maven_jax.scene import make_scene

DENSE, GRID = SearchConfig("dense"), SearchConfig("grid", cell_slots=32)
distance = jax.jit(facet_distance)


def _rotation(rng):
    q, r = np.linalg.qr(rng.standard_normal((3, 3)))
    return q * np.sign(np.diag(r))


def random_scene(seed: int, num_obstacles: int = 12, spread: float = 1.5, capacity=None):
    """A hex box and a tet box (each under a random affine map, so quads stay planar) and random
    kinematic triangles and rectangles around them. Returns (scene, positions [Vp,3])."""
    rng = np.random.default_rng(seed)
    hp, hc = hex_box((2, 2, 2))
    tp, tc = tet_box((1, 1, 2), origin=(1.3, 0.0, 0.0))
    maps = [np.eye(3) + 0.2 * rng.standard_normal((3, 3)) for _ in range(2)]
    hp, tp = hp @ maps[0].T, tp @ maps[1].T
    obst_pts, obst_facets = [], []
    base = len(hp) + len(tp)
    for i in range(num_obstacles):
        c = rng.uniform(-0.5, spread, 3)
        rot, size = _rotation(rng), rng.uniform(0.2, 0.8, 2)
        if i % 2:
            local = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]]) * [*size, 0]
        else:
            local = np.array([[0, 0, 0], [1, 0, 0], [0.3, 1, 0]]) * [*size, 0]
        ids = base + sum(len(p) for p in obst_pts) + np.arange(len(local))
        obst_pts.append(c + local @ rot.T)
        obst_facets.append(np.r_[ids, [-1] * (4 - len(ids))])
    pos = np.concatenate([hp, tp, *obst_pts]).astype(np.float32)
    node_type = np.full(len(pos), int(NodeType.NORMAL), np.int32)
    node_type[base:] = int(NodeType.OBSTACLE)
    scene = make_scene(pos, node_type, cells_tet=tc + len(hp), cells_hex=hc,
                       obstacle_facets=np.array(obst_facets))
    if capacity is not None:
        scene = scene.replace(contact_capacity=capacity, world_capacity=capacity)
    pad = np.zeros((scene.node_type.shape[0], 3), np.float32)
    pad[: len(pos)] = pos
    return scene, pad


def qp_distance(a: np.ndarray, b: np.ndarray) -> float:
    """Distance between the convex hulls of point sets a [n,3], b [m,3] by SLSQP."""
    n, m = len(a), len(b)

    def f(w):
        d = w[:n] @ a - w[n:] @ b
        return d @ d, np.r_[2 * a @ d, -2 * b @ d]

    rows = [np.r_[np.ones(n), np.zeros(m)], np.r_[np.zeros(n), np.ones(m)]]
    cons = [{"type": "eq", "fun": lambda w, r=r: r @ w - 1, "jac": lambda w, r=r: r} for r in rows]
    w0 = np.r_[np.full(n, 1 / n), np.full(m, 1 / m)]
    res = minimize(f, w0, jac=True, method="SLSQP", bounds=[(0, 1)] * (n + m), constraints=cons,
                   options={"ftol": 1e-14, "maxiter": 500})
    return float(np.sqrt(max(res.fun, 0.0)))


def reference_facet_pairs(scene, pos, radius):
    """{(r, s): distance} of all eligible facet pairs within radius + 0.05, by cKDTree on facet
    centroids (radius grown by the largest circumradii) and the QP distance."""
    n = int(np.sum(scene.facet_mask))
    f, vm = np.asarray(scene.facets)[:n], np.asarray(scene.facet_vmask)[:n]
    ok = np.asarray(scene.facet_contact)[:n]
    kin, body = np.asarray(scene.facet_kinematic)[:n], np.asarray(scene.facet_body)[:n]
    pts = [pos[f[i][vm[i]]] for i in range(len(f))]
    cent = np.array([p.mean(0) for p in pts])
    rad = np.array([np.max(np.linalg.norm(p - p.mean(0), axis=1)) for p in pts])
    grow = 2 * rad[ok].max() + radius + 0.05
    tree = cKDTree(cent)
    out = {}
    for r in np.nonzero(ok & ~kin)[0]:
        for s in tree.query_ball_point(cent[r], grow):
            near = np.linalg.norm(cent[r] - cent[s]) <= rad[r] + rad[s] + radius + 0.05
            if ok[s] and body[s] != body[r] and near:
                d = qp_distance(pts[r], pts[s])
                if d <= radius + 0.05:
                    out[(int(r), int(s))] = d
    return out


def _pairs(c):
    m = np.asarray(c.mask)
    return list(zip(np.asarray(c.receivers)[m].tolist(), np.asarray(c.senders)[m].tolist()))


def test_facet_distance_analytic():
    sq = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], np.float32)
    tri = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 0]], np.float32)
    cases = [
        (sq, sq + [0.2, 0.3, 0.7], 0.7),  # parallel overlapping squares: plane gap
        (sq, sq + [1.5, 0, 0], 0.5),  # side by side in one plane: edge-edge gap
        (tri, tri[:, [2, 1, 0]] + [0.2, 0.2, -0.5], 0.0),  # triangle piercing the other
        (sq, np.array([[2, 0.5, 1], [2, 0.5, -1], [3, 0.5, 0], [2, 0.5, 1]], np.float32), 1.0),
        (sq, np.array([[0.5, -1, 0.3], [0.5, 2, 0.3], [0.5, 2, 1], [0.5, -1, 1]], np.float32), 0.3),
    ]
    a = jnp.asarray(np.stack([c[0] for c in cases]))
    b = jnp.asarray(np.stack([c[1] for c in cases]))
    np.testing.assert_allclose(distance(a, b), [c[2] for c in cases], atol=1e-6)
    np.testing.assert_allclose(distance(b, a), [c[2] for c in cases], atol=1e-6)


@pytest.mark.parametrize("seed", [0, 1])
def test_facet_contacts_match_qp_reference(seed):
    radius = 0.15
    scene, pos = random_scene(seed)
    ref = reference_facet_pairs(scene, pos, radius)
    got = find_facet_contacts(scene, jnp.asarray(pos), radius, scene.contact_capacity, DENSE)
    assert int(got.overflow) == 0
    found = _pairs(got)
    assert found == sorted(found), "pairs come sorted by (receiver, sender)"
    sure = {p for p, d in ref.items() if d <= radius - 1e-4}
    maybe = {p for p, d in ref.items() if abs(d - radius) < 1e-4}
    assert sure, "the random scene should produce contacts"
    assert sure <= set(found) <= sure | maybe
    # the exact distances agree with the QP on every found pair
    x = jnp.asarray(pos)[scene.facets]
    r, s = np.array(found).T
    np.testing.assert_allclose(distance(x[r], x[s]), [ref[p] for p in found], atol=2e-5)


def test_zero_contacts_and_overflow():
    scene, pos = random_scene(3, spread=1.5)
    far = pos.copy()
    kin = np.asarray(scene.node_type) == int(NodeType.OBSTACLE)
    far[kin] += 100.0
    none = find_facet_contacts(scene, jnp.asarray(far), 0.15, scene.contact_capacity, DENSE)
    assert int(none.count) == 0 and not bool(jnp.any(none.mask)) and int(none.overflow) == 0
    full = find_facet_contacts(scene, jnp.asarray(pos), 0.15, scene.contact_capacity, DENSE)
    n = int(full.count)
    assert n >= 4
    cap = n // 2
    small = find_facet_contacts(scene, jnp.asarray(pos), 0.15, cap,
                                SearchConfig("dense", candidate_factor=64))
    assert int(small.count) == n and int(small.overflow) == n - cap
    assert _pairs(small) == _pairs(full)[:cap]
    # too few broad-phase candidate slots: the count is a lower bound and overflow says so
    tight = find_facet_contacts(scene, jnp.asarray(pos), 0.15, cap,
                                SearchConfig("dense", candidate_factor=1))
    assert int(tight.overflow) > 0 and set(_pairs(tight)) <= set(_pairs(full))


@pytest.mark.parametrize("seed", [4, 5])
def test_grid_equals_dense(seed):
    scene, pos = random_scene(seed, num_obstacles=30, spread=2.0)
    for fn, radius in ((find_facet_contacts, 0.2), (find_world_edges, 0.4)):
        cap = scene.contact_capacity
        dense = fn(scene, jnp.asarray(pos), radius, cap, DENSE)
        grid = fn(scene, jnp.asarray(pos), radius, cap, GRID)
        assert int(dense.count) > 0 and int(grid.overflow) == int(dense.overflow) == 0
        for a, b in zip(dense, grid):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_grid_cell_overflow_is_counted():
    scene, pos = random_scene(4, num_obstacles=30, spread=2.0)
    got = find_facet_contacts(scene, jnp.asarray(pos), 0.2, scene.contact_capacity,
                              SearchConfig("grid", cell_slots=1))
    assert int(got.overflow) > 0


def test_world_edges_match_ckdtree():
    radius = 0.3
    scene, pos = random_scene(6)
    v = np.asarray(scene.vertex_mask & scene.vertex_contact)
    body = np.asarray(scene.vertex_body)
    recv = v & (np.asarray(scene.node_type) != int(NodeType.OBSTACLE))
    ref = set()
    for i, j in cKDTree(pos).query_pairs(radius):
        for r, s in ((i, j), (j, i)):
            if recv[r] and v[s] and body[r] != body[s]:
                ref.add((r, s))
    got = find_world_edges(scene, jnp.asarray(pos), radius, scene.world_capacity, DENSE)
    assert ref and int(got.overflow) == 0
    assert _pairs(got) == sorted(ref)


def test_search_inside_jit_and_vmap():
    scene, pos = random_scene(0)
    far = np.where((np.asarray(scene.node_type) == int(NodeType.OBSTACLE))[:, None], pos + 50, pos)
    search = lambda p: find_facet_contacts(scene, p, 0.15, scene.contact_capacity)
    out = jax.jit(jax.vmap(search))(jnp.stack([jnp.asarray(pos), jnp.asarray(far)]))
    for i, p in enumerate((pos, far)):
        one = search(jnp.asarray(p))
        for a, b in zip(one, out):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b)[i])
    assert int(out.count[0]) > int(out.count[1])


@pytest.mark.parametrize("n,size,hits", [(10, 32, 4), (900, 64, 40), (70_000, 64, 300),
                                         (200_000, 32, 5)])
@pytest.mark.parametrize("exact_f32", [True, False])
def test_first_true_entries_match_flatnonzero(n, size, hits, exact_f32, monkeypatch):
    """`_first` (top_k compaction, two-level above 4 x _BLOCK x size flags, jnp.nonzero past the
    float32 range) gives the first `size` True positions in order, for fewer and more hits."""
    if not exact_f32:
        monkeypatch.setattr(contact, "_EXACT_F32", 8)  # every size takes the nonzero fallback
    flags = np.zeros(n, bool)
    flags[np.random.default_rng(n).choice(n, hits, replace=False)] = True
    idx, mask, count = jax.jit(lambda f: contact._first(f, size))(jnp.asarray(flags))  # fresh trace
    ref = np.flatnonzero(flags)[:size]
    assert int(count) == hits
    np.testing.assert_array_equal(np.asarray(mask), np.arange(size) < hits)
    np.testing.assert_array_equal(np.asarray(idx)[: len(ref)], ref)
    assert not np.asarray(idx)[len(ref):].any()
