"""MeshGraphNets (Pfaff et al. 2021) encode-process-decode over vertices, in the same framework.

Mesh edges come from the cells (and kinematic surfaces), both directions; world edges join
contact vertices of different bodies within r_W (`maven_jax.contact.find_world_edges`). Each layer
updates mesh edges, world edges, then vertices, all with residuals. Model C of the paper's
ablation is this network with MAVEN's cell/facet features averaged onto the vertex inputs
(`vertex_geometry=True`, registered in `maven_jax.models.maven`).
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import chex
import flax.linen as nn
import jax.numpy as jnp

from maven_jax import features as feat
from maven_jax.contact import ContactPairs
from maven_jax.models.base import Model, ModelConfig, Raw, Step, network_settings
from maven_jax.nn import MLP, Decoder, layer_stack, segment_sum, uses_matmul_dtype
from maven_jax.scene import Scene


class MgnInputs(NamedTuple):
    """Normalised per-step inputs (masked rows are 0)."""

    vertex: jnp.ndarray  # [V,dv]
    mesh_edge: jnp.ndarray  # [2E,8]
    senders: jnp.ndarray  # [2E]
    receivers: jnp.ndarray  # [2E]
    edge_mask: jnp.ndarray  # [2E]
    world_edge: jnp.ndarray | None  # [K,4]
    pairs: ContactPairs | None


def encode(x: MgnInputs, latent: int, mlp_layers: int):
    """MGN's encoders, called inside a parent's compact method: latents of the vertices [V,L],
    mesh edges [2E,L] and world edges [K,L] (None without contact)."""
    mlp = lambda name: MLP(latent, latent, mlp_layers, name=name)
    return (mlp("vertex_encoder")(x.vertex), mlp("mesh_edge_encoder")(x.mesh_edge),
            None if x.world_edge is None else mlp("world_edge_encoder")(x.world_edge))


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
    scan_unroll: int = 0
    matmul_dtype: str = "float32"

    @nn.compact
    @uses_matmul_dtype
    def __call__(self, scene: Scene, x: MgnInputs):
        chex.assert_shape(x.vertex, (scene.node_type.shape[0], None))
        chex.assert_equal_shape([x.senders, x.receivers, x.edge_mask])
        carry = encode(x, self.latent, self.mlp_layers)
        carry = layer_stack(MgnLayer, self.layers, self.scan_layers, carry, x,
                            unroll=self.scan_unroll, latent=self.latent,
                            mlp_layers=self.mlp_layers)
        return Decoder(self.latent, self.num_fields, self.mlp_layers, name="decoder")(carry[0])


class MeshGeometry(NamedTuple):
    """Per-step geometry of the node models: directed mesh edges and their features, and (Model
    C) the cell/facet features averaged onto vertices."""

    senders: jnp.ndarray  # [2E]
    receivers: jnp.ndarray  # [2E]
    edge_mask: jnp.ndarray  # [2E]
    mesh_edge: jnp.ndarray  # [2E,8]
    vertex_geometry: jnp.ndarray | None  # [V,8] or None


@dataclasses.dataclass(frozen=True)
class MeshGraphNetModel(Model):
    """A registered node model: `MeshGraphNet` over vertices, world-edge contact search."""

    search: str = "world_edges"
    vertex_geometry: bool = False  # Model C: MAVEN's element features averaged onto vertices

    def geometry(self, scene: Scene, pos: jnp.ndarray) -> MeshGeometry:
        s, r, m = feat.mesh_edges(scene)
        vg = feat.vertex_geometry(scene, *feat.element_features(scene, pos)) \
            if self.vertex_geometry else None
        return MeshGeometry(s, r, m, feat.mesh_edge_features(scene, pos, s, r, m), vg)

    def features(self, step: Step, config: ModelConfig) -> tuple[Raw, MeshGeometry]:
        scene, pairs = step.scene, step.pairs
        geom = self.geometry(scene, step.pos)
        parts = [feat.vertex_features(scene, step.prev_pos, step.pos, step.input_fields,
                                      step.scripted_fit),
                 feat.scripted_features(scene, step.pos, step.next_pos)]
        if geom.vertex_geometry is not None:
            parts.append(geom.vertex_geometry)
        raw = {"vertex": (jnp.concatenate(parts, -1), scene.vertex_mask),
               "mesh_edge": (geom.mesh_edge, geom.edge_mask)}
        if pairs is not None:
            raw["world_edge"] = (feat.world_edge_features(step.pos, pairs), pairs.mask)
        return raw, geom

    def inputs(self, step: Step, normalised: dict[str, jnp.ndarray],
               geom: MeshGeometry) -> MgnInputs:
        n = normalised
        return MgnInputs(n["vertex"], n["mesh_edge"], geom.senders, geom.receivers,
                         geom.edge_mask, n.get("world_edge"), step.pairs)

    def network(self, config: ModelConfig, num_fields: int) -> MeshGraphNet:
        return MeshGraphNet(**network_settings(config, num_fields))


MGN = MeshGraphNetModel("mgn", "MeshGraphNets: vertices as nodes, mesh and world edges",
                        latent=128)
