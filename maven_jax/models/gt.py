"""Graph Transformer (GT) baseline: multi-head attention over each vertex's incoming mesh and
world edges, with edge features, in the encode-process-decode frame of MeshGraphNets.

The layer is the edge-featured graph transformer of Dwivedi & Bresson (2021, reference code
graphdeeplearning/graphtransformer, layers/graph_transformer_edge_layer.py): per head the score
of edge s->r is (K h_s * Q h_r / sqrt(d)) scaled channel-wise by a projection of the edge latent;
the sum over the channels is softmax-normalised over r's incoming edges; the channel-wise scores
also update the edge latent. Residual + LayerNorm + FFN on vertices and edges (post-norm).
Mesh and world edges are one edge set (their own encoders, shared layer weights), so a vertex
attends over both at once. Features, geometry and encoders are MGN's (`models.mgn`).

`edge_attention` / `EdgeAttention` are the one attention implementation of the tree: HCMT
(`models.hcmt`) calls them with its own blocks around them.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from typing import NamedTuple

import chex
import flax.linen as nn
import jax.numpy as jnp

from maven_jax.models.base import ModelConfig, network_settings
from maven_jax.models.mgn import MeshGraphNetModel, MgnInputs, encode
from maven_jax.nn import (
    FFN,
    Decoder,
    Dense,
    layer_stack,
    segment_softmax,
    segment_sum,
    uses_matmul_dtype,
)
from maven_jax.scene import Scene

HEADS = 4  # attention heads of GT and HCMT (HCMT's code: num_heads = 4)


class EdgeSet(NamedTuple):
    """Directed edges sender -> receiver; padded rows have mask False."""

    senders: jnp.ndarray  # [N]
    receivers: jnp.ndarray  # [N]
    mask: jnp.ndarray  # [N]


class Attended(NamedTuple):
    """What attention over one edge set returns."""

    message: jnp.ndarray  # [V,H*D] attention-weighted sum of the sender values per receiver
    score: jnp.ndarray  # [N,H*D] channel-wise scores before the softmax (GT's edge update)
    weight: jnp.ndarray  # [N,H] softmax over each receiver's real incoming edges, 0 on padding


def edge_attention(q, k, v, edge, edges: EdgeSet, gate=None) -> Attended:
    """Multi-head attention of every receiver over its incoming edges.

    q, k, v [V,H,D]: projected vertex latents; edge [N,H,D]: projected edge latents that scale
    the query-key products channel-wise; gate [N,H,D] (optional, HCMT) multiplies the values.
    """
    num_v, heads, dim = q.shape
    chex.assert_equal_shape((q, k, v))
    chex.assert_shape(edge, (edges.senders.shape[0], heads, dim))
    score = k[edges.senders] * q[edges.receivers] / math.sqrt(dim) * edge
    weight = segment_softmax(jnp.sum(score, -1), edges.receivers, num_v, edges.mask)
    value = v[edges.senders] if gate is None else v[edges.senders] * gate
    message = segment_sum(weight[..., None] * value, edges.receivers, num_v, edges.mask)
    return Attended(message.reshape(num_v, heads * dim), score.reshape(-1, heads * dim), weight)


class EdgeAttention(nn.Module):
    """Query/key/value projections of the vertex latents and the edge-latent projection (and,
    with `gate`, HCMT's value gate), all without bias, shared by every edge set given; one
    softmax per edge set. Head width latent // heads."""

    latent: int
    heads: int = HEADS
    gate: bool = False

    @nn.compact
    def __call__(self, h: jnp.ndarray, edge_sets: Sequence[tuple[jnp.ndarray, EdgeSet]]):
        dim = max(1, self.latent // self.heads)
        proj = lambda name: Dense(self.heads * dim, use_bias=False, name=name)
        split = lambda a: a.reshape(a.shape[0], self.heads, dim)
        q, k, v = (split(proj(n)(h)) for n in ("query", "key", "value"))
        to_edge, to_gate = proj("edge"), proj("gate") if self.gate else None
        return [edge_attention(q, k, v, split(to_edge(e)), es,
                               split(to_gate(e)) if self.gate else None)
                for e, es in edge_sets]


class GtLayer(nn.Module):
    """Attention, then residual + LayerNorm and FFN + residual + LayerNorm, on vertex and edge
    latents alike (Dwivedi & Bresson's GraphTransformerLayer with edge features)."""

    latent: int
    heads: int = HEADS

    @nn.compact
    def __call__(self, carry, edges: EdgeSet):
        h, e = carry
        att, = EdgeAttention(self.latent, self.heads, name="attention")(h, [(e, edges)])
        h = nn.LayerNorm(name="norm_h1")(h + Dense(self.latent, name="out_h")(att.message))
        e = nn.LayerNorm(name="norm_e1")(e + Dense(self.latent, name="out_e")(att.score))
        h = nn.LayerNorm(name="norm_h2")(h + FFN(self.latent, 2 * self.latent, name="ffn_h")(h))
        e = nn.LayerNorm(name="norm_e2")(e + FFN(self.latent, 2 * self.latent, name="ffn_e")(e))
        return (h, e), None


def joined_edges(x: MgnInputs, e: jnp.ndarray, w: jnp.ndarray | None):
    """Mesh edges then world edges as one edge set, with their latents [2E+K,L]."""
    edges = EdgeSet(x.senders, x.receivers, x.edge_mask)
    if w is None:
        return e, edges
    p = x.pairs
    return (jnp.concatenate([e, w]),
            EdgeSet(*(jnp.concatenate(a) for a in zip(edges, (p.senders, p.receivers, p.mask)))))


class GraphTransformer(nn.Module):
    """Encode (MGN's encoders), `layers` x GtLayer, decode normalised (Δx, Δfields)."""

    latent: int = 128
    layers: int = 15
    mlp_layers: int = 2
    num_fields: int = 0
    scan_layers: bool = True
    scan_unroll: int = 0
    matmul_dtype: str = "float32"
    heads: int = HEADS

    @nn.compact
    @uses_matmul_dtype
    def __call__(self, scene: Scene, x: MgnInputs):
        chex.assert_shape(x.vertex, (scene.node_type.shape[0], None))
        chex.assert_equal_shape([x.senders, x.receivers, x.edge_mask])
        h, e, w = encode(x, self.latent, self.mlp_layers)
        e, edges = joined_edges(x, e, w)
        h, _ = layer_stack(GtLayer, self.layers, self.scan_layers, (h, e), edges,
                           unroll=self.scan_unroll, latent=self.latent, heads=self.heads)
        return Decoder(self.latent, self.num_fields, self.mlp_layers, name="decoder")(h)


@dataclasses.dataclass(frozen=True)
class GraphTransformerModel(MeshGraphNetModel):
    """A registered GT: MGN's features, inputs and world-edge search, `GraphTransformer`."""

    def network(self, config: ModelConfig, num_fields: int) -> GraphTransformer:
        return GraphTransformer(**network_settings(config, num_fields))


GT = GraphTransformerModel("gt", "Graph Transformer: attention over mesh and world edges",
                           latent=128)
