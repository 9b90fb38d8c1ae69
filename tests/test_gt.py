"""Graph Transformer baseline: its attention against a per-receiver numpy loop (rows sum to 1
over real incoming edges, padding gets weight 0) and padded edges leave the network output
unchanged (scan = unrolled and world edges matter: test_mgn.py; shared contract checks:
test_models.py)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from test_simulator import (
    SMALL,
    TINY_DATA,
    jitted,
    make_case,
    tiny_trajectory,
    trained_variables,
)

from maven_jax.contact import ContactPairs
from maven_jax.models.gt import EdgeSet, edge_attention
from maven_jax.simulator import Simulator, model_config


def test_edge_attention_against_a_per_receiver_loop():
    rng = np.random.default_rng(0)
    v, n, heads, dim = 6, 30, 2, 3
    q, k, val = (rng.standard_normal((v, heads, dim)).astype(np.float32) for _ in range(3))
    edge, gate = (rng.standard_normal((n, heads, dim)).astype(np.float32) for _ in range(2))
    senders, receivers = rng.integers(0, v, n), rng.choice([0, 1, 2, 3, 5], n)  # 4: no edges
    mask = rng.uniform(size=n) > 0.25
    edges = EdgeSet(jnp.asarray(senders), jnp.asarray(receivers), jnp.asarray(mask))
    for g in (None, gate):
        out = jax.jit(edge_attention)(q, k, val, edge, edges, g)
        w = np.asarray(out.weight)
        assert np.all(w[~mask] == 0.0)
        sums = np.zeros((v, heads))
        np.add.at(sums, receivers, w)
        np.testing.assert_allclose(sums[[0, 1, 2, 3, 5]], 1.0, rtol=1e-5)
        np.testing.assert_array_equal(sums[4], 0.0)
        msg = np.asarray(out.message).reshape(v, heads, dim)
        for r in range(v):
            inc = np.nonzero((receivers == r) & mask)[0]
            if not len(inc):
                np.testing.assert_array_equal(msg[r], 0.0)
                continue
            s = senders[inc]
            score = k[s] * q[r][None] / np.sqrt(dim) * edge[inc]  # [n_r,H,D]
            logit = score.sum(-1)
            a = np.exp(logit - logit.max(0))
            a /= a.sum(0)
            value = val[s] * (1.0 if g is None else g[inc])
            np.testing.assert_allclose(w[inc], a, rtol=1e-5, atol=1e-7)
            np.testing.assert_allclose(msg[r], np.einsum("nh,nhd->hd", a, value), atol=1e-5)
            np.testing.assert_allclose(np.asarray(out.score)[inc].reshape(score.shape), score,
                                       rtol=1e-5, atol=1e-6)


def test_padded_edges_change_nothing():
    """Extra edges with mask False and huge features, pointing anywhere: the same output."""
    sim = Simulator(model_config("gt", **SMALL), TINY_DATA)
    variables = trained_variables(sim)
    scene, sample = make_case(tiny_trajectory())
    wp = sample.world_pos
    (sc, x), pairs = jitted(sim, "network_inputs")(variables, scene, wp[0], wp[1], wp[2],
                                                   sample.fields[0])
    assert int(pairs.count) > 0
    rng = np.random.default_rng(1)
    v = scene.node_type.shape[0]
    extra = lambda n, d: jnp.asarray(rng.standard_normal((n, d)).astype(np.float32) * 1e3)
    idx = lambda n: jnp.asarray(rng.integers(0, v, n).astype(np.int32))
    no = lambda n: jnp.zeros(n, bool)
    cat = jnp.concatenate
    p = x.pairs
    bigger = x._replace(
        mesh_edge=cat([x.mesh_edge, extra(40, x.mesh_edge.shape[1])]),
        senders=cat([x.senders, idx(40)]), receivers=cat([x.receivers, idx(40)]),
        edge_mask=cat([x.edge_mask, no(40)]),
        world_edge=cat([x.world_edge, extra(24, x.world_edge.shape[1])]),
        pairs=ContactPairs(cat([p.receivers, idx(24)]), cat([p.senders, idx(24)]),
                           cat([p.mask, no(24)]), p.count, p.overflow, p.candidates))
    apply = jax.jit(lambda inputs: sim.network.apply({"params": variables["params"]}, sc, inputs))
    for got, ref in zip(apply(bigger), apply(x)):
        np.testing.assert_allclose(got, ref, atol=1e-5)

