"""Hierarchical Contact Mesh Transformer (HCMT, Yu et al., ICLR 2024), after its authors' code
(github yuyudeep/hcmt, core_model.py `HCMT`).

A contact mesh transformer (CMT) on the fine level attends over mesh edges and contact (world)
edges. A hierarchical mesh transformer (HMT) then runs a U-cycle over the coarsened levels of
`maven_jax.hierarchy` (rule "bistride", the pooling HCMT's m_ids/m_gs tables come from): down
through levels 0..L-2, the coarsest level, and up again. Every level's vertices are a subset of
the level below and keep their original ids, so one [V,latent] array is carried: a block at
level l updates only level-l vertices. That is HCMT's pooling by gathering and its unpooling by
scattering the coarse result over the finer level's down-stage output.

Both are pre-norm blocks (LayerNorm -> attention -> projection + residual, LayerNorm -> 3-layer
FFN + residual) around the one attention implementation (`models.gt.EdgeAttention`) with HCMT's
edge gate on the values. Edge latents come from the encoder and are not updated. The mesh-edge
features, normaliser and encoder are shared by all levels, as in HCMT. `schedule` splits
`layers` into CMT and HMT blocks.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import chex
import flax.linen as nn
import jax.numpy as jnp

from maven_jax import features as feat
from maven_jax.models.base import ModelConfig, Raw, Step, network_settings
from maven_jax.models.gt import HEADS, EdgeAttention, EdgeSet, GraphTransformer
from maven_jax.models.mgn import MeshGeometry, MeshGraphNetModel, MgnInputs, encode
from maven_jax.nn import MLP, Decoder, Dense, layer_stack, uses_matmul_dtype
from maven_jax.scene import Scene


def schedule(layers: int, num_levels: int) -> tuple[int, tuple[tuple[int, int], ...]]:
    """(CMT blocks, HMT stages as (level, blocks)) for `layers` blocks over `num_levels` levels.

    ceil(2 layers / 5) CMT blocks, the rest HMT: 6 + 9 at 15, the paper's split on MBD. The HMT
    blocks follow HCMT's downs / bottom / ups, one stage per level on the way down
    (0..L-2), the coarsest level, and the way up (L-2..0). Each down and up stage gets
    (n_hmt - 1) // (2 (L-1)) blocks and the coarsest level the rest: with 3 levels and 9 HMT
    blocks, 2, 2 | 1 | 2, 2. Stages without blocks are dropped.
    """
    if layers < 2 or num_levels < 2:
        raise ValueError(f"HCMT needs >= 2 layers and >= 2 levels, got {layers}, {num_levels}")
    n_cmt = -(-2 * layers // 5)
    n_hmt = layers - n_cmt
    sides = 2 * (num_levels - 1)
    per = (n_hmt - 1) // sides
    down = [(lv, per) for lv in range(num_levels - 1)]
    stages = down + [(num_levels - 1, n_hmt - sides * per)] + down[::-1]
    return n_cmt, tuple(s for s in stages if s[1])


class HcmtInputs(NamedTuple):
    """Normalised per-step inputs (masked rows are 0)."""

    mesh: MgnInputs  # fine level: vertices, mesh edges, world (contact) edges
    coarse_edge: jnp.ndarray  # [L-1,2Ec,8] MGN mesh-edge features of each coarse level
    coarse: EdgeSet  # [L-1,2Ec] directed edges of each coarse level
    level_mask: jnp.ndarray  # [L,V] vertex belongs to level l


class _Level(NamedTuple):
    """What a block reads: edge latents with their edge sets, and the vertices it updates."""

    edge_sets: tuple[tuple[jnp.ndarray, EdgeSet], ...]  # ([N,latent], EdgeSet) per edge set
    mask: jnp.ndarray  # [V]


class HcmtBlock(nn.Module):
    """HCMT's GraphTransformerEdge (one edge set) and GraphTransformerCnt (mesh + contact: one
    softmax per set, messages projected and summed): pre-norm attention and FFN, residuals,
    only the vertices of `mask` updated."""

    latent: int
    heads: int = HEADS

    @nn.compact
    def __call__(self, h: jnp.ndarray, level: _Level):
        sets = [(nn.LayerNorm(name=f"norm_edge_{k}")(e), es)
                for k, (e, es) in enumerate(level.edge_sets)]
        att = EdgeAttention(self.latent, self.heads, gate=True, name="attention")(
            nn.LayerNorm(name="norm_1")(h), sets)
        u = h + sum(Dense(self.latent, use_bias=False, name=f"out_{k}")(a.message)
                    for k, a in enumerate(att))
        ffn = MLP(self.latent, self.latent, 2, layer_norm=False, name="ffn")
        u = u + ffn(nn.LayerNorm(name="norm_2")(u))
        return jnp.where(level.mask[:, None], u, h), None


class Hcmt(GraphTransformer):
    """Encode (MGN's encoders; the mesh-edge encoder serves every level), CMT blocks on the
    fine level, the HMT U-cycle (`schedule`), decode normalised (Δx, Δfields). GT's settings,
    its own processor."""

    @nn.compact
    @uses_matmul_dtype
    def __call__(self, scene: Scene, x: HcmtInputs):
        m = x.mesh
        num_v = scene.node_type.shape[0]
        chex.assert_shape(m.vertex, (num_v, None))
        chex.assert_shape(x.level_mask, (None, num_v))
        chex.assert_equal_shape([x.coarse.senders, x.coarse.receivers, x.coarse.mask])
        num_levels, slots = x.coarse.senders.shape[0] + 1, x.coarse.senders.shape[1]
        fine = m.mesh_edge.shape[0]
        all_edges = jnp.concatenate([m.mesh_edge, x.coarse_edge.reshape(-1, m.mesh_edge.shape[1])])
        h, e, w = encode(m._replace(mesh_edge=all_edges), self.latent, self.mlp_layers)
        e, e_coarse = e[:fine], e[fine:].reshape(num_levels - 1, slots, self.latent)
        mesh = (e, EdgeSet(m.senders, m.receivers, m.edge_mask))
        contact = () if w is None else ((w, EdgeSet(m.pairs.senders, m.pairs.receivers,
                                                    m.pairs.mask)),)
        levels = [_Level((mesh,), x.level_mask[0])] + [
            _Level(((e_coarse[k], EdgeSet(*(a[k] for a in x.coarse))),), x.level_mask[k + 1])
            for k in range(num_levels - 1)]
        n_cmt, stages = schedule(self.layers, num_levels)
        stack = lambda length, level, name: layer_stack(
            HcmtBlock, length, self.scan_layers, h, level, name=name, unroll=self.scan_unroll,
            latent=self.latent, heads=self.heads)
        h = stack(n_cmt, _Level((mesh, *contact), x.level_mask[0]), "cmt")
        for i, (lv, length) in enumerate(stages):
            h = stack(length, levels[lv], f"hmt_{i}_level{lv}")
        return Decoder(self.latent, self.num_fields, self.mlp_layers, name="decoder")(h)


class HcmtGeometry(NamedTuple):
    """Per-step geometry: the fine level (MGN's) and each coarse level's directed edges."""

    mesh: MeshGeometry
    coarse: EdgeSet  # [L-1,2Ec]
    coarse_edge: jnp.ndarray  # [L-1,2Ec,8]


@dataclasses.dataclass(frozen=True)
class HcmtModel(MeshGraphNetModel):
    """A registered HCMT: MGN's vertex and world-edge features, mesh-edge features on every
    level of the scene's "bistride" hierarchy (one normaliser group, as HCMT shares it)."""

    hierarchy: str | None = "bistride"

    def check(self, config: ModelConfig) -> None:
        super().check(config)
        schedule(config.layers, 2)

    def coarse_geometry(self, scene: Scene, pos: jnp.ndarray) -> tuple[EdgeSet, jnp.ndarray]:
        """Directed edges [L-1,2Ec] of each coarse level and their features [L-1,2Ec,8]."""
        if scene.hierarchy is None:
            raise ValueError(f"{self.name} needs a scene with the {self.hierarchy!r} hierarchy "
                             "(make_scene(..., hierarchy=model.hierarchy))")
        hi = scene.hierarchy
        s = jnp.concatenate([hi.edges[..., 0], hi.edges[..., 1]], -1)
        r = jnp.concatenate([hi.edges[..., 1], hi.edges[..., 0]], -1)
        mask = jnp.concatenate([hi.edge_mask, hi.edge_mask], -1)
        edge = jnp.stack([feat.mesh_edge_features(scene, pos, *a) for a in zip(s, r, mask)])
        return EdgeSet(s, r, mask), edge

    def features(self, step: Step, config: ModelConfig) -> tuple[Raw, HcmtGeometry]:
        raw, mesh = super().features(step, config)
        coarse, coarse_edge = self.coarse_geometry(step.scene, step.pos)
        fine, fine_mask = raw["mesh_edge"]
        raw["mesh_edge"] = (jnp.concatenate([fine, coarse_edge.reshape(-1, fine.shape[1])]),
                            jnp.concatenate([fine_mask, coarse.mask.reshape(-1)]))
        return raw, HcmtGeometry(mesh, coarse, coarse_edge)

    def inputs(self, step: Step, normalised: dict[str, jnp.ndarray],
               geom: HcmtGeometry) -> HcmtInputs:
        edge = normalised["mesh_edge"]
        fine = geom.mesh.mesh_edge.shape[0]
        mesh = super().inputs(step, {**normalised, "mesh_edge": edge[:fine]}, geom.mesh)
        return HcmtInputs(mesh, edge[fine:].reshape(geom.coarse_edge.shape), geom.coarse,
                          step.scene.hierarchy.level_mask)

    def network(self, config: ModelConfig, num_fields: int) -> Hcmt:
        return Hcmt(**network_settings(config, num_fields))


HCMT = HcmtModel("hcmt", "HCMT: contact mesh transformer + hierarchical mesh transformer",
                 latent=144)
