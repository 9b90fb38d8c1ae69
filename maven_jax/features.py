"""Per-step input features (raw, before normalisation), computed once per step on device.

Everything is relative (differences of positions, lengths, areas, volumes), so a scene shifted as
a whole gives the same features up to float32 rounding of the differences.
"""

from __future__ import annotations

from typing import NamedTuple

import chex
import jax.numpy as jnp
import jraph
import numpy as np

from maven_jax import geometry
from maven_jax.contact import ContactPairs
from maven_jax.nn import node_type_one_hot, segment_mean, segment_sum
from maven_jax.scene import Scene
from maven_jax.types import NodeType


class StepGeometry(NamedTuple):
    """Geometry of cells and facets at the current positions; element slots in their rest
    shape's canonical order (`geometry.canonical_order` of the rest centroid->vertex vectors:
    by their projection on a fixed generic direction, padded slots last), which neither
    training noise, the motion nor the file's vertex numbering can change."""

    cell: jnp.ndarray  # [C,4] volume, surface area (current), volume, surface area (rest)
    facet: jnp.ndarray  # [F,4] area, perimeter (current), area, perimeter (rest)
    cell_idx: jnp.ndarray  # [C,W] vertex ids, sorted slots (W: the scene's cell width)
    cell_vmask: jnp.ndarray  # [C,W]
    cell_vec: jnp.ndarray  # [C,W,3] centroid -> vertex, sorted, 0 on padded slots
    facet_idx: jnp.ndarray  # [F,4]
    facet_vmask: jnp.ndarray  # [F,4]
    facet_vec: jnp.ndarray  # [F,4,3]
    facet_centroid: jnp.ndarray  # [F,3]
    facet_normal: jnp.ndarray  # [F,3] unit (0 for a degenerate facet)
    cell_facet: jnp.ndarray  # [C,6|4,6] cell centroid -> facet centroid, facet normal (outward)
    facet_cell_slot: jnp.ndarray  # [F,2] slot of facet f in cell facet_cells[f,k]


def _sorted_slots(idx, vmask, x, rest):
    """(centroid, idx, vmask, centroid->vertex vectors) of elements at positions x [N,K,3],
    slots in the canonical order of the rest positions rest [N,K,3]."""
    centroid, vec = geometry.centroid_vectors(x, vmask)
    perm = geometry.canonical_order(geometry.centroid_vectors(rest, vmask)[1], vmask)
    take = lambda a: jnp.take_along_axis(a, perm if a.ndim == 2 else perm[..., None], axis=1)
    return centroid, take(idx), take(vmask), take(vec)


def element_features(scene: Scene, pos: jnp.ndarray) -> tuple[jnp.ndarray, jnp.ndarray]:
    """Raw cell [C,4] and facet [F,4] features (paper Eq. 2) at positions pos [V,3]."""
    rest = scene.mesh_pos
    cx, cr = pos[scene.cells], rest[scene.cells]
    fx, fr = pos[scene.facets], rest[scene.facets]
    n = scene.cell_nverts
    cell = jnp.stack([geometry.cell_volume(cx, n), geometry.cell_surface_area(cx, n),
                      geometry.cell_volume(cr, n), geometry.cell_surface_area(cr, n)], axis=-1)
    facet = jnp.stack([geometry.facet_area(fx), geometry.facet_perimeter(fx),
                       geometry.facet_area(fr), geometry.facet_perimeter(fr)], axis=-1)
    return (jnp.where(scene.cell_mask[:, None], cell, 0.0),
            jnp.where(scene.facet_mask[:, None], facet, 0.0))


def step_geometry(scene: Scene, pos: jnp.ndarray) -> StepGeometry:
    """All element geometry one step needs, shared by every processor layer."""
    chex.assert_shape(pos, (scene.node_type.shape[0], 3))
    cell, facet = element_features(scene, pos)
    rest = scene.mesh_pos
    cell_c, cell_idx, cell_vmask, cell_vec = _sorted_slots(scene.cells, scene.cell_vmask,
                                                           pos[scene.cells], rest[scene.cells])
    fx = pos[scene.facets]
    facet_c, facet_idx, facet_vmask, facet_vec = _sorted_slots(scene.facets, scene.facet_vmask, fx,
                                                               rest[scene.facets])
    normal, _ = geometry.facet_normal(fx)
    to_facet = facet_c[scene.cell_facets] - cell_c[:, None, :]  # [C,6,3]
    n_cf = normal[scene.cell_facets]
    n_cf = n_cf * jnp.where(jnp.sum(n_cf * to_facet, -1, keepdims=True) < 0, -1.0, 1.0)
    cell_facet = jnp.where(scene.cell_facet_mask[..., None],
                           jnp.concatenate([to_facet, n_cf], axis=-1), 0.0)
    own = scene.cell_facets[scene.facet_cells] == jnp.arange(scene.facets.shape[0])[:, None, None]
    slot = jnp.argmax(own & scene.cell_facet_mask[scene.facet_cells], axis=-1).astype(jnp.int32)
    return StepGeometry(cell, facet, cell_idx, cell_vmask, cell_vec, facet_idx, facet_vmask,
                           facet_vec, facet_c, normal, cell_facet, slot)


def rest_vectors(scene: Scene, idx, vmask) -> jnp.ndarray:
    """[N,K,3]: the centroid->vertex vectors of elements idx [N,K] (slot order kept) in the
    rest shape; 0 on padded slots."""
    return geometry.centroid_vectors(scene.mesh_pos[idx], vmask)[1]


def element_vectors(vec, idx, vmask, scene: Scene, slots: int) -> jnp.ndarray:
    """[N,6 slots]: an element's centroid->vertex vectors at the current positions (vec [N,K,3],
    in its canonical slot order idx [N,K]) and at rest, each zero-padded to `slots` slots and
    flattened; 0 on padded slots (so 4-slot tet rows give the inputs of 8-slot ones)."""
    rest = rest_vectors(scene, idx, vmask)
    pad = lambda a: jnp.pad(a, ((0, 0), (0, slots - a.shape[1]), (0, 0))).reshape(a.shape[0], -1)
    return jnp.concatenate([pad(vec), pad(rest)], -1)


def element_strain(scene: Scene, geom: StepGeometry) -> tuple[jnp.ndarray, jnp.ndarray]:
    """Raw cell [C,6] and facet [F,6] Green strains (`geometry.green_strain`) at the step's
    positions: what a finite element computes its stress from."""
    cell = geometry.green_strain(geom.cell_vec, rest_vectors(scene, geom.cell_idx,
                                                             geom.cell_vmask), geom.cell_vmask)
    rest_normal, _ = geometry.facet_normal(scene.mesh_pos[scene.facets])
    facet = geometry.green_strain(geom.facet_vec, rest_vectors(scene, geom.facet_idx,
                                                               geom.facet_vmask),
                                  geom.facet_vmask, geom.facet_normal, rest_normal)
    return cell, facet


FIT_RCOND = 1e-6  # spread (eigenvalue) below this share of a body's largest counts as none


def vertex_features(scene: Scene, prev_pos, pos, input_fields,
                    scripted_fit: jnp.ndarray | None = None) -> jnp.ndarray:
    """[V, 3+3+n_in(+3)]: node-type one-hot, x^t - x^{t-1}, input fields (paper Table 4), and
    the body's affine fit of the scripted motion at the vertex when given (`scripted_fit`)."""
    chex.assert_equal_shape((prev_pos, pos))
    parts = [node_type_one_hot(scene.node_type), pos - prev_pos, input_fields]
    return jnp.concatenate(parts + ([] if scripted_fit is None else [scripted_fit]), -1)


def body_affine_fit(scene: Scene, values: jnp.ndarray, mask: jnp.ndarray) -> jnp.ndarray:
    """[V,D]: each body's (connected component's) least-squares affine field of `values` [V,D]
    over its vertices where `mask`, u(X) = u_b + A_b (X - X_b) in rest coordinates X
    (`mesh_pos`), evaluated at every real vertex of the body; 0 on padding and on a body without
    masked vertices. A body whose masked vertices span fewer than 3 dimensions (a planar clamp
    face, one vertex) gets the least-norm fit: no slope along the missing directions."""
    chex.assert_equal_shape_prefix((values, mask), 1)
    num, body, rest = scene.bodies, scene.vertex_body, scene.mesh_pos
    m = mask & scene.vertex_mask
    w = m.astype(values.dtype)[:, None]
    count = jnp.maximum(segment_sum(w, body, num), 1.0)
    centre = segment_sum(rest * w, body, num) / count
    mean = segment_sum(values * w, body, num) / count
    dx = rest - centre[body]
    sxx = segment_sum((dx * w)[:, :, None] * dx[:, None, :], body, num)  # [B,3,3]
    sux = segment_sum(((values - mean[body]) * w)[:, :, None] * dx[:, None, :], body, num)
    lam, vec = jnp.linalg.eigh(sxx)  # pseudo-inverse: no slope along a missing direction
    keep = lam > FIT_RCOND * jnp.maximum(lam[:, -1:], 1e-30)
    inv = jnp.einsum("bij,bj,bkj->bik", vec, jnp.where(keep, 1.0 / jnp.where(keep, lam, 1.0), 0.0),
                     vec)
    slope = jnp.einsum("bdj,bjk->bdk", sux, inv)  # [B,D,3]
    fit = mean[body] + jnp.einsum("vij,vj->vi", slope[body], dx)
    return jnp.where(scene.vertex_mask[:, None], fit, 0.0)


def scripted_fit(scene: Scene, pos, next_pos) -> jnp.ndarray:
    """[V,3]: each body's affine fit of the scripted motion x^{t+1} - x^t of its kinematic
    vertices (`body_affine_fit`), at every vertex of the body; 0 on bodies without any.

    The script is exact input at every step (never predicted, never noised), so this carries
    the clamps' motion across a whole body at once: a bar held at one end and pulled at the
    other gets its uniform-stretch velocity field exactly, which a few message-passing layers
    cannot propagate along a 40-cell bar.
    """
    chex.assert_equal_shape((pos, next_pos))
    return body_affine_fit(scene, next_pos - pos, is_scripted(scene))


def is_scripted(scene: Scene) -> jnp.ndarray:
    """[V] bool: kinematic vertices (OBSTACLE or HANDLE), whose next positions are given."""
    return scene.vertex_mask & (scene.node_type != int(NodeType.NORMAL))


def scripted_features(scene: Scene, pos, next_pos) -> jnp.ndarray:
    """[V,4]: [1, x^{t+1} - x^t] on kinematic vertices, 0 elsewhere (paper Eq. 4)."""
    chex.assert_equal_shape((pos, next_pos))
    s = is_scripted(scene)
    feat = jnp.concatenate([jnp.ones_like(pos[:, :1]), next_pos - pos], axis=-1)
    return jnp.where(s[:, None], feat, 0.0)


def facet_scripted(geom: StepGeometry, vertex_scripted) -> jnp.ndarray:
    """[F,16]: each facet's vertex scripted features in sorted slot order (padded slots 0)."""
    f = jnp.where(geom.facet_vmask[..., None], vertex_scripted[geom.facet_idx], 0.0)
    return f.reshape(f.shape[0], -1)


def contact_features(geom: StepGeometry, pairs: ContactPairs) -> jnp.ndarray:
    """[K,34] face-face edge features: d_rs, |d_rs|, sorted vertex->own-centroid vectors of
    sender and receiver, both unit normals (paper Eq. 3); 0 on padded pairs."""
    r, s = pairs.receivers, pairs.senders
    d = geom.facet_centroid[r] - geom.facet_centroid[s]
    feat = jnp.concatenate([
        d, geometry.safe_norm(d, keepdims=True),
        geom.facet_vec[s].reshape(-1, 12), geom.facet_vec[r].reshape(-1, 12),
        geom.facet_normal[s], geom.facet_normal[r],
    ], axis=-1)
    return jnp.where(pairs.mask[:, None], feat, 0.0)


def contact_gaps(geom: StepGeometry, pairs: ContactPairs) -> jnp.ndarray:
    """[K,2] signed distance of each face-face edge's receiver centroid from the sender's plane
    (along the sender's unit normal) and of the sender's centroid from the receiver's plane:
    a facing pair's gap, which Eq. 3's vectors give only as a product the network would have
    to learn; 0 on padded pairs."""
    r, s = pairs.receivers, pairs.senders
    d = geom.facet_centroid[r] - geom.facet_centroid[s]
    gaps = jnp.stack([jnp.sum(geom.facet_normal[s] * d, -1),
                      -jnp.sum(geom.facet_normal[r] * d, -1)], -1)
    return jnp.where(pairs.mask[:, None], gaps, 0.0)


def mesh_edges(scene: Scene) -> tuple[jnp.ndarray, jnp.ndarray, jnp.ndarray]:
    """Directed mesh edges, both ways: (senders [2E], receivers [2E], mask [2E])."""
    e = scene.edges
    return (jnp.concatenate([e[:, 0], e[:, 1]]), jnp.concatenate([e[:, 1], e[:, 0]]),
            jnp.concatenate([scene.edge_mask, scene.edge_mask]))


def mesh_edge_features(scene: Scene, pos, senders, receivers, mask) -> jnp.ndarray:
    """[2E,8] MGN mesh-edge features: world and rest relative positions and their norms."""
    dx = pos[senders] - pos[receivers]
    dr = scene.mesh_pos[senders] - scene.mesh_pos[receivers]
    feat = jnp.concatenate([dx, geometry.safe_norm(dx, keepdims=True),
                            dr, geometry.safe_norm(dr, keepdims=True)], axis=-1)
    return jnp.where(mask[:, None], feat, 0.0)


def to_graphs_tuple(scene: Scene, pos) -> jraph.GraphsTuple:
    """The mesh graph of one scene at positions pos [V,3] as a `jraph.GraphsTuple`, for
    jraph-based code: real vertices (node features: position, node type) and both directions of
    every real mesh edge (edge features: `mesh_edge_features`), padding removed. Host arrays."""
    n = int(np.sum(np.asarray(scene.vertex_mask)))
    if not np.asarray(scene.vertex_mask)[:n].all():
        raise ValueError("real vertices must come first (as make_scene pads)")
    s, r, m = mesh_edges(scene)
    keep = np.asarray(m)
    edge = np.asarray(mesh_edge_features(scene, jnp.asarray(pos), s, r, m))[keep]
    return jraph.GraphsTuple(
        nodes={"pos": np.asarray(pos)[:n], "node_type": np.asarray(scene.node_type)[:n]},
        edges={"features": edge}, senders=np.asarray(s)[keep], receivers=np.asarray(r)[keep],
        globals=None, n_node=np.array([n]), n_edge=np.array([int(keep.sum())]))


def world_edge_features(pos, pairs: ContactPairs) -> jnp.ndarray:
    """[K,4] MGN world-edge features: relative world position and its norm."""
    dx = pos[pairs.senders] - pos[pairs.receivers]
    feat = jnp.concatenate([dx, geometry.safe_norm(dx, keepdims=True)], axis=-1)
    return jnp.where(pairs.mask[:, None], feat, 0.0)


def vertex_geometry(scene: Scene, cell, facet) -> jnp.ndarray:
    """[V,8]: cell and facet features averaged onto their vertices (Model C's inputs)."""
    v = scene.node_type.shape[0]
    c = segment_mean(jnp.repeat(cell, scene.cells.shape[-1], axis=0), scene.cells.reshape(-1), v,
                     (scene.cell_vmask & scene.cell_mask[:, None]).reshape(-1))
    f = segment_mean(jnp.repeat(facet, 4, axis=0), scene.facets.reshape(-1), v,
                     (scene.facet_vmask & scene.facet_mask[:, None]).reshape(-1))
    return jnp.concatenate([c, f], axis=-1)
