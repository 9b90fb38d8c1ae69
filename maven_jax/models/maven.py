"""MAVEN (paper §3; docs/model.md) and variants: one flax module with switches, and the registered
entries `maven`, `fignet`, `maven_a`, `maven_b`, `maven_c`.

Vertices, cells and facets are nodes. Per step (once, shared by all layers): encoders of vertex,
cell, facet, scripted and face-face contact features, and the aggregation weights a_{e,v}
(geometric aggregator, `paper` or `equivariant` mode) and a_{c,f}. Per layer: vertex -> element
geometric aggregation, facet stage (contacts, scripted motion, adjacent cells), cell stage
(its facets), geometric disaggregation to vertices (`disaggregate`) with residual + FFN.

Switches: `geometric_weights=False` is Model A (degree averages instead of learned weights);
`geometric_features=False` is Model B (cell/facet input features replaced by zeros);
`use_cells=False` is the FIGNet adaptation (facets only, propagation through vertices). Model C
(no cell/facet nodes) is the MeshGraphNets network on vertex inputs that carry MAVEN's cell and
facet features averaged onto the vertices (`maven_jax.models.mgn.MeshGraphNetModel`).
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import chex
import flax.linen as nn
import jax.numpy as jnp

from maven_jax import features as feat
from maven_jax.contact import ContactPairs
from maven_jax.features import StepGeometry
from maven_jax.mesh import MAX_CELL_VERTS, MAX_FACET_VERTS
from maven_jax.models.base import Model, ModelConfig, Raw, Step, network_settings
from maven_jax.models.mgn import MeshGraphNetModel
from maven_jax.nn import (
    FFN,
    MLP,
    Decoder,
    Dense,
    layer_stack,
    masked_softmax,
    segment_sum,
    uses_matmul_dtype,
)
from maven_jax.scene import Scene

AGGREGATORS = ("paper", "equivariant")
# How an element's K vertex weights a_{e,v} are normalised (paper Eq. 6, "a centered normalized
# vertex aggregation weight a in R": two readings): "softmax", positive and summing to 1 (every
# aggregation a convex average); "centred", (1 + c_v) / K with a zero-mean correction c (sum 1,
# a zero correction is the plain average; negative weights can take differences of vertices).
WEIGHTS = ("softmax", "centred")
# The geometric disaggregation (paper Eq. 10): "sum", sum_c a_{v,c} h_c as the equation writes
# it (a vertex in more cells gets more); "mean", that sum divided by sum_c |a_{v,c}| (the
# text's "boundary-aware averaging").
DISAGGREGATIONS = ("mean", "sum")
# `weight_heads` H: how many sets of those weights each element has. The paper's a_{e,v} is one
# real number per vertex (H = 1). With H > 1 the latent's channels split into H equal groups,
# each aggregated (and disaggregated) with its own weights: a cell can then take several
# independent combinations of its vertices at once, as a shape function's gradient takes three
# (d/dx, d/dy, d/dz) where the plain average takes one.


class MavenInputs(NamedTuple):
    """Normalised per-step inputs of MAVEN (masked rows are 0)."""

    vertex: jnp.ndarray  # [V,dv]
    cell: jnp.ndarray  # [C,4] (+ [C,48] with ModelConfig.element_vectors, 8 slots padded;
    #   + [C,6] with ModelConfig.element_strain)
    facet: jnp.ndarray  # [F,4] (+ [F,24]; + [F,6])
    facet_scripted: jnp.ndarray  # [F,16]
    geom: StepGeometry  # index tables + scale-normalised element vectors
    contact: jnp.ndarray | None  # [K,34] (+ [K,2] with ModelConfig.contact_gap) or None when
    #   the scene cannot touch
    pairs: ContactPairs | None
    cell_rest_vec: jnp.ndarray | None = None  # [C,W,3] rest centroid -> vertex, `element_messages`
    facet_rest_vec: jnp.ndarray | None = None  # [F,4,3]


class _Context(NamedTuple):
    """What every processor layer reads: encoded elements, weights and index tables."""

    h_cell: jnp.ndarray | None
    h_facet: jnp.ndarray
    h_scripted: jnp.ndarray
    h_contact: jnp.ndarray | None
    a_cv: jnp.ndarray | None  # [C,8] sorted slots
    a_fv: jnp.ndarray  # [F,4] sorted slots
    a_cf: jnp.ndarray | None  # [C,6]
    a_fc: jnp.ndarray | None  # [F,2]
    inv_deg: jnp.ndarray  # [V,1] `disaggregation_scale`
    geom: StepGeometry
    facet_cells: jnp.ndarray
    cell_facets: jnp.ndarray
    pairs: ContactPairs | None
    cell_slots: jnp.ndarray | None = None  # [C,W,L] encoded slot geometry (`element_messages`)
    facet_slots: jnp.ndarray | None = None  # [F,4,L]


class ElementWeights(nn.Module):
    """Aggregation weights a_{e,v} over an element's slots (sum to 1 over real slots, 0 on
    padded ones): [N,K], or [N,K,H] with `heads` H > 1 (each head normalised on its own).

    `paper`: MLP on the concatenated centroid->vertex vectors in canonical slot order -> K (x H)
    logits. `equivariant`: a shared per-vertex MLP on its own vector and the element's pooled
    embedding, so permuting the slots permutes the weights. `normalisation`: see WEIGHTS.
    """

    hidden: int
    mode: str = "paper"
    num_hidden: int = 2
    normalisation: str = "softmax"
    heads: int = 1

    @nn.compact
    def __call__(self, vec: jnp.ndarray, mask: jnp.ndarray) -> jnp.ndarray:
        n, k, _ = vec.shape
        h = self.heads
        if self.mode == "paper":
            logits = MLP(k * h, self.hidden, self.num_hidden, layer_norm=False)(
                vec.reshape(n, 3 * k)).reshape(n, k, h)
        elif self.mode == "equivariant":
            emb = MLP(self.hidden, self.hidden, self.num_hidden - 1, layer_norm=False)(vec)
            m = mask[..., None].astype(vec.dtype)
            pooled = jnp.sum(emb * m, 1, keepdims=True) / jnp.maximum(jnp.sum(m, 1, keepdims=True),
                                                                        1.0)
            logits = MLP(h, self.hidden, 1, layer_norm=False)(
                nn.relu(emb), jnp.broadcast_to(pooled, emb.shape))
        else:
            raise ValueError(f"unknown aggregator {self.mode!r}; known: {', '.join(AGGREGATORS)}")
        norm = centred_weights if self.normalisation == "centred" else masked_softmax
        w = jnp.swapaxes(norm(jnp.swapaxes(logits, 1, 2), mask[:, None, :]), 1, 2)  # per head
        return w[..., 0] if h == 1 else w


def cell_weights(module: ElementWeights, vec: jnp.ndarray, mask: jnp.ndarray) -> jnp.ndarray:
    """[C,W] `module`'s weights of cells with W slots, computed on rows padded to
    MAX_CELL_VERTS slots: a tet-only scene's 4-slot rows get the weights (and use the
    parameters) of the same tets in 8-slot rows."""
    k = vec.shape[1]
    pad = MAX_CELL_VERTS - k
    padded = module(jnp.pad(vec, ((0, 0), (0, pad), (0, 0))), jnp.pad(mask, ((0, 0), (0, pad))))
    return padded[:, :k]


def _heads(weights: jnp.ndarray) -> jnp.ndarray:
    """[N,K,H] view of element weights given as [N,K] (one head) or [N,K,H]."""
    return weights[..., None] if weights.ndim == 2 else weights


def _split(h: jnp.ndarray, heads: int) -> jnp.ndarray:
    """[...,H,L/H]: the latent's channels [...,L] in `heads` equal groups."""
    return h.reshape(*h.shape[:-1], heads, -1)


def centred_weights(logits: jnp.ndarray, mask: jnp.ndarray) -> jnp.ndarray:
    """(1 + c_k) / K over the K real slots of each row, c = logits minus their mean over the
    real slots; 0 on padded slots. Rows sum to 1; all-equal logits give the plain average."""
    m = mask.astype(logits.dtype)
    k = jnp.maximum(jnp.sum(m, -1, keepdims=True), 1.0)
    c = logits - jnp.sum(logits * m, -1, keepdims=True) / k
    return jnp.where(mask, (1.0 + c) / k, 0.0)


def _uniform(mask: jnp.ndarray) -> jnp.ndarray:
    m = mask.astype(jnp.float32)
    return m / jnp.maximum(jnp.sum(m, -1, keepdims=True), 1.0)


def aggregate(weights, h, idx):
    """sum_k w[n,k] h[idx[n,k]]: weighted aggregation over an index table [N,K], one term per
    slot (K <= 8), which XLA fuses into one pass over the gathered rows instead of writing the
    gathered [N,K,H] block for a batched dot (4-6 % of a MAVEN step, docs/perf_findings.md).
    Weights [N,K,H] (`weight_heads`): head j's weights on the j-th group of h's channels."""
    w = _heads(weights)
    out = sum(w[:, k, :, None] * _split(h[idx[:, k]], w.shape[-1]) for k in range(idx.shape[1]))
    return out.reshape(idx.shape[0], h.shape[-1])


def disaggregation_scale(weights: jnp.ndarray, idx: jnp.ndarray, num: int,
                         mode: str) -> jnp.ndarray:
    """[V,H] factor of the disaggregation (paper Eq. 10) per vertex and head: 1 for "sum",
    1 / sum over (n,k) with idx[n,k] = v of |weights[n,k]| for "mean" (0 where v is in no
    element). weights [N,K] (H = 1) or [N,K,H], idx [N,K]."""
    w = _heads(weights)
    if mode == "sum":
        return jnp.ones((num, w.shape[-1]), weights.dtype)
    deg = segment_sum(jnp.abs(w).reshape(-1, w.shape[-1]), idx.reshape(-1), num)
    return jnp.where(deg > 0, 1.0 / jnp.where(deg > 0, deg, 1.0), 0.0)


def combine(weights: jnp.ndarray, msg: jnp.ndarray) -> jnp.ndarray:
    """[N,L]: sum_k w[n,k] msg[n,k] of per-slot messages msg [N,K,L] (`element_messages`;
    per group of channels with H heads, as in `aggregate`)."""
    w = _heads(weights)
    return jnp.sum(w[..., None] * _split(msg, w.shape[-1]), 1).reshape(msg.shape[0], -1)


def moment(d: jnp.ndarray, h: jnp.ndarray, idx: jnp.ndarray) -> jnp.ndarray:
    """[N,3L]: sum_k d[n,k] (x) h[idx[n,k]], the first moment of the vertex latents over an
    element (`element_moments`): for a field linear over the element, (sum_k d d^T) times its
    gradient. d [N,K,3] centroid -> vertex vectors, 0 on padded slots."""
    out = sum(d[:, k, :, None] * h[idx[:, k]][:, None] for k in range(idx.shape[1]))
    return out.reshape(idx.shape[0], -1)  # one term per slot, as in `aggregate`


def moment_back(d: jnp.ndarray, p: jnp.ndarray, idx: jnp.ndarray, num: int) -> jnp.ndarray:
    """[V,L]: sum over (n,k) with idx[n,k] = v of sum_j d[n,k,j] p[n,j], p [N,3,L]: each
    vertex of an element gets the element's three vectors combined by its own position in it
    (`element_moments`), as sigma . grad N_v gives a vertex its force."""
    msg = jnp.einsum("nkj,njl->nkl", d, p)
    return segment_sum(msg.reshape(-1, p.shape[-1]), idx.reshape(-1), num)


def disaggregate(weights: jnp.ndarray, h: jnp.ndarray, idx: jnp.ndarray,
                 scale: jnp.ndarray) -> jnp.ndarray:
    """[V,L]: scale[v] * sum over (n,k) with idx[n,k] = v of weights[n,k] h[n] (paper Eq. 10,
    the symmetric weights a_{v,n} = a_{n,v}); h [N,L], or per-slot messages [N,K,L] (h[n,k]
    in that sum), scale [V,H] from `disaggregation_scale`; with H heads, per group of channels
    as in `aggregate`."""
    w = _heads(weights)
    heads, width = w.shape[-1], h.shape[-1]
    per_slot = _split(h, heads) if h.ndim == 3 else _split(h, heads)[:, None]
    msg = (w[..., None] * per_slot).reshape(-1, width)
    out = segment_sum(msg, idx.reshape(-1), scale.shape[0])
    return (_split(out, heads) * scale[..., None]).reshape(-1, width)


def facet_cell_weights(a_cf: jnp.ndarray, scene: Scene, slot: jnp.ndarray) -> jnp.ndarray:
    """[F,2] a_{f,c} = a_{c,f} (paper Eqs. 8-9, symmetric): the weight cell facet_cells[f,k]
    gives facet f in its slot `slot`[f,k] of a_cf [C,6]; 0 where the facet has no k-th cell."""
    picked = jnp.take_along_axis(a_cf[scene.facet_cells], slot[..., None], axis=-1)[..., 0]
    return picked * scene.facet_cell_mask


class MavenLayer(nn.Module):
    """One processor layer (paper Eqs. 7-10; facets only when `use_cells` is False).

    The carry is h_v [V,L], or with `element_state` (h_v, s_c [C,L], s_f [F,L]): the element
    latents that Eq. 7 combines with the vertex aggregate, in place of the encoded h_c and h_f,
    and that each layer updates by a residual, s_c + h_C and s_f + h_F, as MGN's edge latents
    are (s_c is None without cells)."""

    latent: int
    mlp_layers: int
    use_cells: bool = True
    element_state: bool = False
    element_moments: bool = False  # Eqs. 7 and 10 also over the first moments (`moment`)

    @nn.compact
    def __call__(self, carry, ctx: _Context):
        mlp = lambda name: MLP(self.latent, self.latent, self.mlp_layers, name=name)
        h_v, s_c, s_f = carry if self.element_state else (carry, ctx.h_cell, ctx.h_facet)
        g, num_f = ctx.geom, s_f.shape[0]

        def gather(a, idx, slots, d, name):  # Eq. 7's sum, of h_v or of per-slot messages
            agg = aggregate(a, h_v, idx) if slots is None else \
                combine(a, mlp(f"{name}_message")(h_v[idx], slots))
            return [agg, moment(d, h_v, idx)] if self.element_moments else [agg]

        def scatter(a, h, idx, slots):  # Eq. 10, of h or of per-slot messages
            if slots is not None:
                h = mlp("to_vertex_message")(jnp.broadcast_to(h[:, None], slots.shape), slots)
            return disaggregate(a, h, idx, ctx.inv_deg)

        h_f = mlp("vertex_to_facet")(s_f, *gather(ctx.a_fv, g.facet_idx, ctx.facet_slots,
                                                  g.facet_vec, "vertex_facet"))
        facet_in = [ctx.h_scripted, h_f]
        if ctx.h_contact is not None:
            p = ctx.pairs
            msg = mlp("facet_to_facet")(ctx.h_contact, h_f[p.senders])
            facet_in.append(segment_sum(msg, p.receivers, num_f, p.mask))
        h_c = None
        if self.use_cells:
            h_c = mlp("vertex_to_cell")(s_c, *gather(ctx.a_cv, g.cell_idx, ctx.cell_slots,
                                                     g.cell_vec, "vertex_cell"))
            facet_in.append(aggregate(ctx.a_fc, h_c, ctx.facet_cells))
            h_f = mlp("facet_update")(*facet_in)
            h_c = mlp("cell_update")(h_c, aggregate(ctx.a_cf, h_f, ctx.cell_facets))
            a, h_e, idx, slots, d = ctx.a_cv, h_c, g.cell_idx, ctx.cell_slots, g.cell_vec
        else:
            h_f = mlp("facet_update")(*facet_in)
            a, h_e, idx, slots, d = ctx.a_fv, h_f, g.facet_idx, ctx.facet_slots, g.facet_vec
        back = [scatter(a, h_e, idx, slots)]
        if self.element_moments:
            p = Dense(3 * self.latent, name="to_vertex_moment")(h_e).reshape(-1, 3, self.latent)
            back.append(moment_back(d, p, idx, h_v.shape[0]))
        h_up = mlp("vertex_update")(h_v, *back)
        u = h_v + h_up
        h_v = u + FFN(self.latent, self.latent, name="ffn")(u)
        if not self.element_state:
            return h_v, None
        return (h_v, None if h_c is None else s_c + h_c, s_f + h_f), None


class Maven(nn.Module):
    """Encode -> `layers` x MavenLayer -> decode to normalised (Δx [V,3], Δfields [V,nf])."""

    latent: int = 96
    layers: int = 15
    mlp_layers: int = 2
    processor_mlp_layers: int = 1
    num_fields: int = 0
    aggregator: str = "paper"
    scan_layers: bool = True
    scan_unroll: int = 0
    matmul_dtype: str = "float32"
    use_cells: bool = True
    geometric_weights: bool = True
    geometric_features: bool = True
    weights: str = "softmax"  # WEIGHTS
    disaggregation: str = "mean"  # DISAGGREGATIONS
    weight_heads: int = 1  # sets of vertex weights per element (see WEIGHTS)
    element_messages: bool = False  # per-slot messages in Eqs. 7 and 10 (docs/model.md)
    element_state: bool = False  # element latents carried across layers (docs/model.md)
    element_moments: bool = False  # first moments in Eqs. 7 and 10 (docs/model.md)

    @nn.compact
    @uses_matmul_dtype
    def __call__(self, scene: Scene, x: MavenInputs):
        g = x.geom
        num_v = x.vertex.shape[0]
        chex.assert_shape(x.facet_scripted, (g.facet_idx.shape[0], 16))
        chex.assert_shape([x.cell, x.facet], [(g.cell_idx.shape[0], None),
                                              (g.facet_idx.shape[0], None)])
        cell, facet = (x.cell, x.facet) if self.geometric_features else \
            (jnp.zeros_like(x.cell), jnp.zeros_like(x.facet))
        mlp = lambda name: MLP(self.latent, self.latent, self.mlp_layers, name=name)
        weights = lambda name: ElementWeights(hidden=self.latent, mode=self.aggregator,
                                              num_hidden=self.mlp_layers,
                                              normalisation=self.weights,
                                              heads=self.weight_heads, name=name)
        fmask = g.facet_vmask & scene.facet_mask[:, None]
        a_fv = weights("facet_weights")(g.facet_vec, fmask) if self.geometric_weights \
            else _uniform(fmask)
        h_cell = a_cv = a_cf = a_fc = cell_slots = facet_slots = None
        if self.element_messages:  # each slot's centroid -> vertex vectors, current and rest
            facet_slots = mlp("facet_slot_encoder")(g.facet_vec, x.facet_rest_vec)
            if self.use_cells:
                cell_slots = mlp("cell_slot_encoder")(g.cell_vec, x.cell_rest_vec)
        if self.use_cells:
            cmask = g.cell_vmask & scene.cell_mask[:, None]
            a_cv = cell_weights(weights("cell_weights"), g.cell_vec, cmask) \
                if self.geometric_weights else _uniform(cmask)
            cf_mask = scene.cell_facet_mask & scene.cell_mask[:, None]
            a_cf = masked_softmax(MLP(1, self.latent, self.mlp_layers, layer_norm=False,
                                      name="cell_facet_weights")(g.cell_facet)[..., 0], cf_mask) \
                if self.geometric_weights else _uniform(cf_mask)
            a_fc = facet_cell_weights(a_cf, scene, g.facet_cell_slot)
            h_cell = mlp("cell_encoder")(cell)
            back_w, back_idx = a_cv, g.cell_idx
        else:
            back_w, back_idx = a_fv, g.facet_idx
        ctx = _Context(
            h_cell=h_cell,
            h_facet=mlp("facet_encoder")(facet),
            h_scripted=mlp("scripted_encoder")(x.facet_scripted),
            h_contact=None if x.contact is None else mlp("contact_encoder")(x.contact),
            a_cv=a_cv, a_fv=a_fv, a_cf=a_cf, a_fc=a_fc,
            inv_deg=disaggregation_scale(back_w, back_idx, num_v, self.disaggregation),
            geom=g, facet_cells=scene.facet_cells, cell_facets=scene.cell_facets, pairs=x.pairs,
            cell_slots=cell_slots, facet_slots=facet_slots,
        )
        h = mlp("vertex_encoder")(x.vertex)
        if self.element_state:
            h = (h, ctx.h_cell, ctx.h_facet)
        h = layer_stack(MavenLayer, self.layers, self.scan_layers, h, ctx,
                        unroll=self.scan_unroll, latent=self.latent,
                        mlp_layers=self.processor_mlp_layers, use_cells=self.use_cells,
                        element_state=self.element_state,
                        element_moments=self.element_moments)
        h = h[0] if self.element_state else h
        return Decoder(self.latent, self.num_fields, self.mlp_layers, name="decoder")(h)


@dataclasses.dataclass(frozen=True)
class MavenModel(Model):
    """A registered element model: `Maven` with its switches, facet-pair contact search."""

    search: str = "facets"
    use_cells: bool = True
    geometric_weights: bool = True
    geometric_features: bool = True

    def check(self, config: ModelConfig) -> None:
        super().check(config)
        for key, known in (("aggregator", AGGREGATORS), ("weights", WEIGHTS),
                           ("disaggregation", DISAGGREGATIONS)):
            if getattr(config, key) not in known:
                raise ValueError(f"unknown {key} {getattr(config, key)!r}; "
                                 f"known: {', '.join(known)}")
        if config.weight_heads < 1 or config.latent % config.weight_heads:
            raise ValueError(f"weight_heads {config.weight_heads} must be >= 1 and divide the "
                             f"latent width {config.latent}")

    def geometry(self, scene: Scene, pos: jnp.ndarray) -> StepGeometry:
        return feat.step_geometry(scene, pos)

    def features(self, step: Step, config: ModelConfig) -> tuple[Raw, StepGeometry]:
        scene, pairs = step.scene, step.pairs
        geom = self.geometry(scene, step.pos)
        raw = {
            "vertex": (feat.vertex_features(scene, step.prev_pos, step.pos, step.input_fields,
                                       step.scripted_fit),
                       scene.vertex_mask),
            "scripted": (feat.scripted_features(scene, step.pos, step.next_pos),
                         feat.is_scripted(scene)),
            "cell": (geom.cell, scene.cell_mask),
            "facet": (geom.facet, scene.facet_mask),
            "cell_vec": (geom.cell_vec, geom.cell_vmask & scene.cell_mask[:, None]),
            "facet_vec": (geom.facet_vec, geom.facet_vmask & scene.facet_mask[:, None]),
            "cell_facet": (geom.cell_facet, scene.cell_facet_mask & scene.cell_mask[:, None]),
        }
        if config.element_vectors:
            raw["cell_shape"] = (feat.element_vectors(geom.cell_vec, geom.cell_idx,
                                                      geom.cell_vmask, scene, MAX_CELL_VERTS),
                                 scene.cell_mask)
            raw["facet_shape"] = (feat.element_vectors(geom.facet_vec, geom.facet_idx,
                                                       geom.facet_vmask, scene, MAX_FACET_VERTS),
                                  scene.facet_mask)
        if config.element_strain:
            cell, facet = feat.element_strain(scene, geom)
            raw["cell_strain"] = (cell, scene.cell_mask)
            raw["facet_strain"] = (facet, scene.facet_mask)
        if config.element_messages:
            for k, idx, vmask in (("cell", geom.cell_idx, geom.cell_vmask),
                                  ("facet", geom.facet_idx, geom.facet_vmask)):
                raw[f"{k}_rest_vec"] = (feat.rest_vectors(scene, idx, vmask), raw[f"{k}_vec"][1])
        if pairs is not None:
            raw["contact"] = (feat.contact_features(geom, pairs), pairs.mask)
            if config.contact_gap:
                raw["contact_gap"] = (feat.contact_gaps(geom, pairs), pairs.mask)
        return raw, geom

    def inputs(self, step: Step, normalised: dict[str, jnp.ndarray],
               geom: StepGeometry) -> MavenInputs:
        n = normalised
        geom = geom._replace(cell_vec=n["cell_vec"], facet_vec=n["facet_vec"],
                             cell_facet=n["cell_facet"])
        # the flag of Eq. 4 is 1 on every row the scripted normaliser sees, which maps a
        # constant to 0: it is put back after normalisation
        flag = feat.is_scripted(step.scene).astype(n["scripted"].dtype)
        scripted = n["scripted"].at[:, 0].set(flag)
        cell, facet = (jnp.concatenate([n[k]] + [n[f"{k}_{extra}"] for extra in ("shape", "strain")
                                                 if f"{k}_{extra}" in n], -1)
                       for k in ("cell", "facet"))
        contact = n.get("contact")
        if "contact_gap" in n:
            contact = jnp.concatenate([contact, n["contact_gap"]], -1)
        return MavenInputs(n["vertex"], cell, facet, feat.facet_scripted(geom, scripted), geom,
                           contact, step.pairs, n.get("cell_rest_vec"),
                           n.get("facet_rest_vec"))

    def network(self, config: ModelConfig, num_fields: int) -> Maven:
        return Maven(**network_settings(config, num_fields),
                     processor_mlp_layers=config.processor_mlp_layers,
                     aggregator=config.aggregator, weights=config.weights,
                     disaggregation=config.disaggregation, weight_heads=config.weight_heads,
                     element_messages=config.element_messages,
                     element_state=config.element_state,
                     element_moments=config.element_moments,
                     use_cells=self.use_cells,
                     geometric_weights=self.geometric_weights,
                     geometric_features=self.geometric_features)


MAVEN = MavenModel("maven", "MAVEN: vertices, cells and facets as nodes, geometric aggregation",
                   latent=96)
FIGNET = MavenModel("fignet", "FIGNet adaptation: facets only, vertex -> facet -> vertex",
                    latent=96, use_cells=False)
MODEL_A = MavenModel("maven_a", "Model A: degree averages instead of learned geometric weights",
                     latent=96, geometric_weights=False)
MODEL_B = MavenModel("maven_b", "Model B: cell and facet input features replaced by zeros",
                     latent=96, geometric_features=False)
MODEL_C = MeshGraphNetModel("maven_c", "Model C: no cell/facet nodes; their features averaged "
                            "onto vertices, node message passing", latent=96, vertex_geometry=True)
