"""The concatenated-graph probe: copies are disjoint, so every count is the copies' sum."""

import jax.numpy as jnp
import numpy as np

from experiments.research import bench_batching
from experiments.research.benchmark import scenes
from maven_jax import scene as scene_lib
from maven_jax.contact import find_facet_contacts


def test_concatenated_copies_do_not_interact():
    one = scenes.mbd_scene(steps=3, cells=(1, 2, 6), size=(1.0, 4.0, 12.0))
    joined = bench_batching.concatenated(one.traj, 3)
    n = len(one.traj["mesh_pos"])
    assert joined["world_pos"].shape == (3, 3 * n, 3)
    np.testing.assert_array_equal(joined["cells_hex"][len(one.traj["cells_hex"]):][:1],
                                  one.traj["cells_hex"][:1] + n)
    spec = scenes.data_spec("mbd")
    counts = []
    for traj in (one.traj, joined):
        s = scene_lib.scene_from_trajectory(traj)
        pos = jnp.asarray(scene_lib.pad_vertices(traj["world_pos"][1], s.bucket.vertices))
        c = find_facet_contacts(s, pos, spec.r_facet, s.contact_capacity)
        assert int(c.overflow) == 0
        counts.append((int(c.count), int(s.facet_mask.sum()), int(s.cell_mask.sum())))
    assert counts[0][0] > 0
    assert counts[1] == tuple(3 * x for x in counts[0])  # pairs, facets, cells: 3 x one copy
