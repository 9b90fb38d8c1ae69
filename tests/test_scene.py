"""Size buckets, padded scene conventions, batching and the jraph export."""

import itertools

import jraph
import numpy as np
import pytest

from maven_jax import features, meshgen, scene


def test_bucket_size_rule():
    for n in range(0, 5000, 7):
        m = scene.bucket_size(n)
        assert m >= max(n, 8)
        assert m <= max(8, 1.25 * n)  # at most 25 % padding
        k = int(np.log2(m)) - 2
        assert m // 2**k in (4, 5, 6, 7) and m % 2**k == 0
    sizes = {scene.bucket_size(n) for n in range(513, 1025)}
    assert len(sizes) == 4  # a few shapes per octave


def _random_buckets(rng, distinct: int, scenes: int) -> list:
    """`scenes` draws from `distinct` random buckets on the `bucket_size` grid."""
    grid = [scene.bucket_size(n) for n in range(8, 400, 9)]
    pool = [scene.Bucket(*rng.choice(grid, len(scene.Bucket._fields)).tolist())
            for _ in range(distinct)]
    return [pool[i] for i in rng.integers(0, distinct, scenes)]


def _padded_size(buckets) -> int:
    return sum(map(sum, buckets))


@pytest.mark.parametrize("distinct,limit", [(7, 3), (6, 1), (5, 2), (4, 4), (3, 0)])
def test_merge_buckets_is_the_least_padding_of_its_runs(distinct, limit):
    rng = np.random.default_rng(distinct)
    own = _random_buckets(rng, distinct, 20)
    merged = scene.merge_buckets(own, limit)
    if not 0 < limit < distinct:
        assert merged == own
        return
    assert len(set(own)) > limit  # the draws reach more buckets than the limit: a real merge
    assert len(set(merged)) <= limit
    for a, m in zip(own, merged):
        assert all(x <= y for x, y in zip(a, m))  # every scene fits its merged bucket
        assert all(scene.bucket_size(y) == y for y in m)  # still on the grid
    assert {m for a, m in zip(own, merged) if a == own[0]} == {merged[0]}  # one per own bucket
    # a second method: every way to cut the size-ordered buckets into `limit` runs
    order = sorted(set(own), key=lambda b: (sum(b), b))
    best = None
    for cuts in itertools.combinations(range(1, len(order)), limit - 1):
        runs = [order[i:j] for i, j in zip((0, *cuts), (*cuts, len(order)))]
        to = {b: scene.Bucket(*np.max(run, axis=0).tolist()) for run in runs for b in run}
        size = _padded_size(to[b] for b in own)
        best = size if best is None else min(best, size)
    assert _padded_size(merged) == best


def test_merge_buckets_by_hand():
    small, mid, big = (scene.Bucket(v, v, v, v, 0, 0) for v in (16, 20, 64))
    # 10 small, 1 mid and 1 big scene in two buckets: padding the small ones to mid (10 x 4 rows
    # per count) costs less than padding mid to big (44 rows per count)
    assert scene.merge_buckets([small] * 10 + [mid, big], 2) == [mid] * 11 + [big]
    assert scene.merge_buckets([small, mid, big], 1) == [big] * 3


def _bar_with_plate():
    pts, hexes = meshgen.hex_box((4, 1, 1), size=(4.0, 1.0, 1.0))
    plate = np.array([[0, 0, -0.5], [4, 0, -0.5], [4, 1, -0.5], [0, 1, -0.5]])
    allpts = np.concatenate([pts, plate])
    node_type = np.r_[np.zeros(len(pts)), np.ones(4)].astype(np.int32)
    obstacle = np.array([[0, 2, 1], [0, 3, 2]]) + len(pts)  # width 3 is accepted
    return allpts, node_type, hexes, obstacle


def test_make_scene_conventions():
    pts, nt, hexes, obstacle = _bar_with_plate()
    sc = scene.make_scene(pts, nt, None, hexes, obstacle)
    b = sc.bucket
    assert b.vertices == scene.bucket_size(len(pts))
    assert sc.vertex_mask.sum() == len(pts)
    assert sc.cell_mask.sum() == 4 and sc.facet_mask.sum() == 21 + 2
    # unused slots of real rows repeat the first vertex; padded rows point at 0
    tri = sc.facets[sc.facet_kinematic]
    assert np.all(tri[:, 3] == tri[:, 0]) and not sc.facet_vmask[sc.facet_kinematic][:, 3].any()
    assert np.all(sc.cells[~sc.cell_mask] == 0) and not sc.cell_vmask[~sc.cell_mask].any()
    assert not sc.cell_facet_mask[~sc.cell_mask].any()
    # contact: deformable boundary + kinematic facets; interior facets never
    n_real = int(sc.facet_mask.sum())
    interior = sc.facet_mask & ~sc.facet_contact
    assert interior.sum() == 3 and np.all(sc.facet_cell_mask[interior].all(axis=1))
    assert sc.has_contact and sc.contact_capacity >= 2 * (n_real - 3 - 2)
    assert sc.vertex_contact[: len(pts)].all()


def test_scene_without_anything_to_touch_has_no_contact_capacity():
    pts, hexes = meshgen.hex_box((2, 2, 2))
    sc = scene.make_scene(pts, np.zeros(len(pts)), None, hexes, None)
    assert sc.contact_capacity == 0 and sc.world_capacity == 0 and not sc.has_contact
    two = np.concatenate([pts, pts + 5.0])
    sc2 = scene.make_scene(two, np.zeros(len(two)), None, np.concatenate([hexes, hexes + len(pts)]))
    assert sc2.has_contact  # two deformable bodies can touch each other


def test_bucket_too_small_and_stacking():
    pts, nt, hexes, obstacle = _bar_with_plate()
    own = scene.make_scene(pts, nt, None, hexes, obstacle).bucket
    with pytest.raises(ValueError, match="do not fit"):
        scene.make_scene(pts, nt, None, hexes, obstacle, bucket=own._replace(cells=2))
    big = own._replace(vertices=own.vertices * 2)
    a = scene.make_scene(pts, nt, None, hexes, obstacle, bucket=big)
    b = scene.make_scene(pts + 1.0, nt, None, hexes, obstacle, bucket=big)
    batch = scene.stack_scenes([a, b])
    assert batch.mesh_pos.shape == (2, big.vertices, 3)
    assert batch.contact_capacity == a.contact_capacity
    with pytest.raises(ValueError, match="one bucket"):
        scene.stack_scenes([a, scene.make_scene(pts, nt, None, hexes, obstacle)])


def test_trajectory_helpers():
    pts, nt, hexes, obstacle = _bar_with_plate()
    traj = {
        "mesh_pos": pts.astype(np.float32),
        "node_type": nt,
        "cells_tet": np.zeros((0, 4)),
        "cells_hex": hexes,
        "obstacle_facets": obstacle,
    }
    sc = scene.scene_from_trajectory(traj)
    world = np.ones((5, len(pts), 3))
    padded = scene.pad_vertices(world, sc.bucket.vertices, axis=1)
    assert padded.shape == (5, sc.bucket.vertices, 3) and padded[:, len(pts) :].sum() == 0


def _ids(ids, mask):
    return set(np.asarray(ids)[np.asarray(mask)].tolist())


def test_search_tables_follow_the_contact_rules():
    pts, nt, hexes, obstacle = _bar_with_plate()
    sc = scene.make_scene(pts, nt, None, hexes, obstacle)
    n = int(sc.facet_mask.sum())
    eligible = np.flatnonzero(sc.facet_contact[:n])
    kinematic = set(np.flatnonzero(sc.facet_kinematic[:n]).tolist())
    # one deformable body: its boundary facets receive, only the plate's two triangles send
    assert _ids(sc.contact_receivers, sc.contact_receiver_mask) == set(eligible) - kinematic
    assert _ids(sc.contact_senders, sc.contact_sender_mask) == kinematic == {n - 2, n - 1}
    # vertices: the bar's boundary vertices receive, the plate's OBSTACLE vertices only send
    bar = set(range(len(pts) - 4))
    assert _ids(sc.world_receivers, sc.world_receiver_mask) == bar
    assert _ids(sc.world_senders, sc.world_sender_mask) == set(range(len(pts) - 4, len(pts)))
    # padded table entries point at 0 with mask False, and the sizes are buckets
    b = sc.bucket
    assert b.contact_receivers == scene.bucket_size(len(eligible) - 2)
    assert not sc.contact_sender_mask[2:].any() and np.all(sc.contact_senders[2:] == 0)
    # two deformable bodies: every eligible facet both receives and sends
    box, hx = meshgen.hex_box((1, 1, 1))
    two = np.concatenate([box, box + [1.5, 0, 0]])
    sc2 = scene.make_scene(two, np.zeros(len(two)), None, np.concatenate([hx, hx + len(box)]))
    both = set(np.flatnonzero(sc2.facet_contact & sc2.facet_mask).tolist())
    assert len(both) == 12
    assert _ids(sc2.contact_receivers, sc2.contact_receiver_mask) == both
    assert _ids(sc2.contact_senders, sc2.contact_sender_mask) == both


def test_untouchable_scene_has_empty_tables():
    pts, hexes = meshgen.hex_box((2, 2, 2))
    sc = scene.make_scene(pts, np.zeros(len(pts)), None, hexes, None)
    b = sc.bucket
    assert (b.contact_receivers, b.contact_senders, b.world_receivers, b.world_senders) == (0,) * 4
    assert sc.contact_receivers.shape == (0,) and sc.world_sender_mask.shape == (0,)


def test_graphs_tuple_export_is_the_real_mesh_graph():
    """The jraph export of a padded scene holds the real vertices and both directions of every
    hex edge (12 per hex, shared ones once) and plate-triangle edge, whatever the bucket, and
    jraph's own batching takes it."""
    pts, nt, hexes, obstacle = _bar_with_plate()
    small = scene.make_scene(pts, nt, None, hexes, obstacle)
    b = small.bucket
    big = scene.make_scene(pts, nt, None, hexes, obstacle,
                           bucket=b._replace(vertices=2 * b.vertices, edges=2 * b.edges))
    hex_edges = [(0, 1), (1, 2), (2, 3), (3, 0), (4, 5), (5, 6), (6, 7), (7, 4),
                 (0, 4), (1, 5), (2, 6), (3, 7)]
    undirected = {frozenset((int(h[i]), int(h[j]))) for h in hexes for i, j in hex_edges}
    undirected |= {frozenset((int(t[i]), int(t[(i + 1) % 3]))) for t in obstacle for i in range(3)}
    expected = {(a, c) for e in undirected for a, c in (tuple(e), tuple(e)[::-1])}
    graphs = []
    for sc in (small, big):
        pos = scene.pad_vertices(pts.astype(np.float32) + 0.1, sc.bucket.vertices)
        g = features.to_graphs_tuple(sc, pos)
        assert g.n_node.tolist() == [len(pts)] and g.n_edge.tolist() == [len(expected)]
        assert set(zip(g.senders.tolist(), g.receivers.tolist())) == expected
        np.testing.assert_array_equal(g.nodes["node_type"], nt)
        np.testing.assert_allclose(g.edges["features"][:, :3],
                                   g.nodes["pos"][g.senders] - g.nodes["pos"][g.receivers],
                                   atol=1e-6)
        graphs.append(g)
    both = jraph.batch(graphs)
    assert both.n_node.tolist() == [len(pts)] * 2 and both.senders.max() == 2 * len(pts) - 1


def test_body_segments_bound_every_body_id_and_stack_to_the_largest():
    """`Scene.bodies` (the static segment count of per-body fits) exceeds every body id; a batch
    of scenes with 1 and 6 bodies (unit hexes 3 apart) takes the larger."""
    pts, hexes = meshgen.hex_box((1, 1, 1))
    cubes = lambda n: (np.concatenate([pts + 3.0 * k for k in range(n)]),
                       np.concatenate([hexes + 8 * k for k in range(n)]))
    bucket = scene.make_scene(cubes(6)[0], np.zeros(48), None, cubes(6)[1]).bucket
    scenes = [scene.make_scene(p, np.zeros(len(p)), None, c, bucket=bucket)
              for p, c in (cubes(1), cubes(6))]
    assert [int(s.vertex_body[s.vertex_mask].max()) + 1 for s in scenes] == [1, 6]
    assert [s.bodies for s in scenes] == [scene.bucket_size(1, 4), scene.bucket_size(6, 4)]
    assert scene.stack_scenes(scenes).bodies == scene.bucket_size(6, 4)
