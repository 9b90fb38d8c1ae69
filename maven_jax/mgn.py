"""MeshGraphNets (Pfaff et al. 2021) encode-process-decode over vertices, in the same framework.

Mesh edges come from the cells (and kinematic surfaces), both directions; world edges join
contact vertices of different bodies within r_W (`maven_jax.contact.find_world_edges`). Each layer
updates mesh edges, world edges, then vertices, all with residuals. Model C of the paper's
ablation is this network with MAVEN's cell/facet features averaged onto the vertex inputs.
"""

from __future__ import annotations

from typing import NamedTuple

import flax.linen as nn
import jax.numpy as jnp

from maven_jax.contact import ContactPairs
from maven_jax.nn import MLP, Decoder, layer_stack, segment_sum


class MgnInputs(NamedTuple):
    """Normalised per-step inputs (masked rows are 0)."""

    vertex: jnp.ndarray  # [V,dv]
    mesh_edge: jnp.ndarray  # [2E,8]
    senders: jnp.ndarray  # [2E]
    receivers: jnp.ndarray  # [2E]
    edge_mask: jnp.ndarray  # [2E]
    world_edge: jnp.ndarray | None  # [K,4]
    pairs: ContactPairs | None


class MgnLayer(nn.Module):
    """Edge, world-edge and node updates with residuals (MGN's GraphNetBlock)."""

    latent: int
    mlp_layers: int

    @nn.compact
    def __call__(self, carry, x: MgnInputs):
        h, e, w = carry
        mlp = lambda name: MLP(self.latent, self.latent, self.mlp_layers, name=name)
        num_v = h.shape[0]
        e = e + mlp("mesh_edge")(e, h[x.senders], h[x.receivers])
        node_in = [h, segment_sum(e, x.receivers, num_v, x.edge_mask)]
        if w is not None:
            p = x.pairs
            w = w + mlp("world_edge")(w, h[p.senders], h[p.receivers])
            node_in.append(segment_sum(w, p.receivers, num_v, p.mask))
        h = h + mlp("node")(*node_in)
        return (h, e, w), None


class MeshGraphNet(nn.Module):
    """Encode vertices and edges, `layers` x MgnLayer, decode normalised (Δx, Δfields)."""

    latent: int = 128
    layers: int = 15
    mlp_layers: int = 2
    num_fields: int = 0
    scan_layers: bool = True

    @nn.compact
    def __call__(self, x: MgnInputs):
        mlp = lambda name: MLP(self.latent, self.latent, self.mlp_layers, name=name)
        carry = (mlp("vertex_encoder")(x.vertex), mlp("mesh_edge_encoder")(x.mesh_edge),
                 None if x.world_edge is None else mlp("world_edge_encoder")(x.world_edge))
        carry = layer_stack(MgnLayer, self.layers, self.scan_layers, carry, x,
                            latent=self.latent, mlp_layers=self.mlp_layers)
        return Decoder(self.latent, self.num_fields, self.mlp_layers, name="decoder")(carry[0])
