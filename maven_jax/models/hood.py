"""HOOD (Grigorev et al., CVPR 2023): MeshGraphNets message passing on a mesh hierarchy, in a
U over the levels (fine blocks, coarse blocks down to the coarsest level and back, fine blocks).

The hierarchy is `maven_jax.hierarchy` rule "hood" (`Scene.hierarchy`): level 0 is the mesh,
levels 1..L-1 subsets of its vertices joined by long-range edges. All levels share one [V, latent]
vertex array (ids stay the mesh's): a block on level l updates the edges of level l and, as in
HOOD's GraphNetBlock (github Dolorousrtur/HOOD models/core/cvpr.py), every vertex with the sum
of its incoming messages (0 off the level), with residuals. Contact is MGN's world edges
(`search="world_edges"`), updated in the fine-level blocks. Inputs are MGN's, plus a one-hot of
each vertex's coarsest level (HOOD's vertex-level embedding) and the same 8 edge features on
coarse edges, normalised together with the mesh edges (HOOD shares that normaliser).

Depth: `layers` blocks split into fine and coarse ones by `split_layers` (15 -> "6+9" on MBD,
paper Table 3): half the fine blocks before the coarse ones and half after, the coarse blocks
spread over the levels of the U (1, 2, .., L-1, .., 2, 1), e.g. 3+3+3 at 9 with 3 levels, as in
HOOD's five stages of 3 blocks. Choices where the papers are silent: docs/model.md.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import chex
import flax.linen as nn
import jax
import jax.numpy as jnp

from maven_jax import features as feat
from maven_jax.models.base import ModelConfig, Raw, Step, network_settings
from maven_jax.models.mgn import MeshGeometry, MeshGraphNetModel, MgnInputs, encode
from maven_jax.nn import MLP, Decoder, layer_stack, segment_sum, uses_matmul_dtype
from maven_jax.scene import Scene


def split_layers(layers: int, levels: int, fine_fraction: float = 0.4) -> tuple[tuple[int, int],
                                                                               ...]:
    """The U of `layers` blocks over `levels` levels as stages (level, blocks), in order.

    Fine blocks f = round(fine_fraction * layers), at least 2 (one before and one after the
    coarse levels) and at most layers - 1 (at least one coarse block); layers = 2 gives 1 + 1
    and layers = 1 one fine block. The f fine blocks are split ceil/floor before/after; the
    c = layers - f coarse blocks are spread evenly over the 2L-3 coarse stages, a remainder
    going to the coarsest stage (when odd) and then to the stage pairs nearest it.
    """
    if layers < 1 or levels < 1:
        raise ValueError(f"need layers >= 1 and levels >= 1, got {layers}, {levels}")
    fine = layers if levels == 1 else max(1, min(layers - 1, max(2, round(fine_fraction * layers))))
    down = [k for k in range(1, levels)]
    coarse_levels = down + down[-2::-1]
    c = layers - fine
    counts = [c // len(coarse_levels) if coarse_levels else 0] * len(coarse_levels)
    r = c - sum(counts)
    mid = len(coarse_levels) // 2
    if r % 2:
        counts[mid] += 1
        r -= 1
    for k in range(1, r // 2 + 1):
        counts[mid - k] += 1
        counts[mid + k] += 1
    stages = [(0, fine - fine // 2), *zip(coarse_levels, counts), (0, fine // 2)]
    return tuple((lvl, n) for lvl, n in stages if n)


class HoodInputs(NamedTuple):
    """Normalised per-step inputs (masked rows are 0): MGN's, and the coarse edges."""

    mgn: MgnInputs  # vertices, mesh edges, world edges
    coarse_edge: jnp.ndarray  # [L-1,2Ec,8] edges of level l (row l-1), both directions
    coarse_senders: jnp.ndarray  # [L-1,2Ec]
    coarse_receivers: jnp.ndarray  # [L-1,2Ec]
    coarse_mask: jnp.ndarray  # [L-1,2Ec]


class HoodBlock(nn.Module):
    """One block on one level: its edges (and on level 0 the world edges), then every vertex,
    with residuals (HOOD's GraphNetBlock)."""

    latent: int
    mlp_layers: int

    @nn.compact
    def __call__(self, carry, x):
        h, e, w = carry
        senders, receivers, mask, pairs = x
        mlp = lambda name: MLP(self.latent, self.latent, self.mlp_layers, name=name)
        num_v = h.shape[0]
        e = e + mlp("edge")(e, h[senders], h[receivers])
        node_in = [h, segment_sum(e, receivers, num_v, mask)]
        if w is not None:
            w = w + mlp("world_edge")(w, h[pairs.senders], h[pairs.receivers])
            node_in.append(segment_sum(w, pairs.receivers, num_v, pairs.mask))
        h = h + mlp("node")(*node_in)
        return (h, e, w), None


class HoodStage(nn.Module):
    """`blocks` HoodBlocks on one level (scanned or unrolled, `layer_stack`)."""

    blocks: int
    latent: int
    mlp_layers: int
    scan_layers: bool
    scan_unroll: int

    @nn.compact
    def __call__(self, carry, x):
        return layer_stack(HoodBlock, self.blocks, self.scan_layers, carry, x,
                           unroll=self.scan_unroll, latent=self.latent,
                           mlp_layers=self.mlp_layers)


class HoodNet(nn.Module):
    """Encode vertices, mesh, coarse and world edges; the U of `split_layers`; decode."""

    latent: int = 128
    layers: int = 15
    mlp_layers: int = 2
    num_fields: int = 0
    scan_layers: bool = True
    scan_unroll: int = 0
    matmul_dtype: str = "float32"
    fine_fraction: float = 0.4

    @nn.compact
    @uses_matmul_dtype
    def __call__(self, scene: Scene, x: HoodInputs):
        levels = scene.hierarchy.level_mask.shape[0]  # `HoodModel.features` checked it is there
        g = x.mgn
        chex.assert_shape(g.vertex, (scene.node_type.shape[0], None))
        chex.assert_equal_shape([g.senders, g.receivers, g.edge_mask])
        chex.assert_equal_shape([x.coarse_senders, x.coarse_receivers, x.coarse_mask])
        chex.assert_axis_dimension(x.coarse_edge, 0, levels - 1)
        h, mesh, w = encode(g, self.latent, self.mlp_layers)
        coarse = MLP(self.latent, self.latent, self.mlp_layers, name="coarse_edge_encoder")(
            x.coarse_edge.reshape(-1, x.coarse_edge.shape[-1]))
        edges = [mesh, *coarse.reshape(*x.coarse_edge.shape[:-1], self.latent)]
        for i, (lvl, n) in enumerate(split_layers(self.layers, levels, self.fine_fraction)):
            if lvl == 0:
                ctx = (g.senders, g.receivers, g.edge_mask, g.pairs)
            else:
                ctx = (x.coarse_senders[lvl - 1], x.coarse_receivers[lvl - 1],
                       x.coarse_mask[lvl - 1], None)
            stage = HoodStage(blocks=n, latent=self.latent, mlp_layers=self.mlp_layers,
                              scan_layers=self.scan_layers, scan_unroll=self.scan_unroll,
                              name=f"stage{i}_level{lvl}")
            h, edges[lvl], w_out = stage((h, edges[lvl], w if lvl == 0 else None), ctx)
            w = w_out if lvl == 0 else w
        return Decoder(self.latent, self.num_fields, self.mlp_layers, name="decoder")(h)


class HoodStructure(NamedTuple):
    """What the network needs besides the feature groups: mesh and coarse edge tables."""

    mesh: MeshGeometry
    coarse_senders: jnp.ndarray  # [L-1,2Ec]
    coarse_receivers: jnp.ndarray  # [L-1,2Ec]
    coarse_mask: jnp.ndarray  # [L-1,2Ec]


@dataclasses.dataclass(frozen=True)
class HoodModel(MeshGraphNetModel):
    """A registered hierarchical node model: `HoodNet` on the "hood" hierarchy, world edges."""

    hierarchy: str = "hood"
    fine_fraction: float = 0.4  # fine share of the blocks (Table 3: MBD 6+9; 0.8 DP, 2/3 CG)

    def features(self, step: Step, config: ModelConfig) -> tuple[Raw, HoodStructure]:
        raw, mesh = super().features(step, config)
        scene = step.scene
        h = scene.hierarchy
        if h is None:
            raise ValueError(f"{self.name} needs a scene with coarse levels: "
                             f"make_scene(..., hierarchy={self.hierarchy!r})")
        levels = h.level_mask.shape[0]
        top = jnp.sum(h.level_mask, axis=0) - 1  # coarsest level of each vertex (-1: padding)
        level = jax.nn.one_hot(top, levels) * scene.vertex_mask[:, None]
        vertex, vmask = raw["vertex"]
        e = h.edges
        s = jnp.concatenate([e[..., 0], e[..., 1]], axis=-1)
        r = jnp.concatenate([e[..., 1], e[..., 0]], axis=-1)
        m = jnp.concatenate([h.edge_mask, h.edge_mask], axis=-1)
        coarse = jax.vmap(lambda a, b, c: feat.mesh_edge_features(scene, step.pos, a, b, c))(
            s, r, m)
        mesh_feat, mesh_mask = raw["mesh_edge"]
        raw["vertex"] = (jnp.concatenate([vertex, level], -1), vmask)
        raw["mesh_edge"] = (jnp.concatenate([mesh_feat, coarse.reshape(-1, coarse.shape[-1])]),
                            jnp.concatenate([mesh_mask, m.reshape(-1)]))
        return raw, HoodStructure(mesh, s, r, m)

    def inputs(self, step: Step, normalised: dict[str, jnp.ndarray],
               structure: HoodStructure) -> HoodInputs:
        edges = normalised["mesh_edge"]
        num_mesh = structure.mesh.senders.shape[0]
        mgn = super().inputs(step, {**normalised, "mesh_edge": edges[:num_mesh]}, structure.mesh)
        coarse = edges[num_mesh:].reshape(*structure.coarse_senders.shape, -1)
        return HoodInputs(mgn, coarse, structure.coarse_senders, structure.coarse_receivers,
                          structure.coarse_mask)

    def network(self, config: ModelConfig, num_fields: int) -> HoodNet:
        return HoodNet(**network_settings(config, num_fields), fine_fraction=self.fine_fraction)


HOOD = HoodModel("hood", "HOOD: MGN blocks in a U over a 3-level mesh hierarchy, world edges",
                 latent=128)
