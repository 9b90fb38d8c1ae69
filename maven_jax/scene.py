"""Padded device tuples for one scene, size buckets, and batching.

A `Scene` holds the static topology of a scene padded to a `Bucket`, so that a dataset compiles a
handful of shapes. Padding conventions (every consumer relies on them):
- padded vertices, cells, facets, edges have mask False; their index rows point at vertex 0;
- inside a real element, unused slots repeat the element's first vertex and have slot mask False
  (a triangle in a width-4 facet row, a tet in a width-8 cell row), which keeps
  `maven_jax.geometry` exact;
- incidence tables (`cell_facets`, `facet_cells`) point at entry 0 where their mask is False.
Padding never changes a result on real entries (tests/test_scene.py proves it).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import chex
import flax.struct
import jax
import numpy as np

from maven_jax import hierarchy as hier
from maven_jax.mesh import MAX_CELL_FACETS, Topology, build_topology, contact_vertices
from maven_jax.types import NodeType


class Bucket(NamedTuple):
    """Padded sizes: vertices, cells, facets, mesh edges, facet contact pairs, world edges, the
    contact search tables (receiver / sender facets and vertices; 0 when nothing can touch),
    the edge slots of each coarse hierarchy level (0: the scene carries no hierarchy) and the
    width of a cell row (8, or 4 where every cell is a tet: no slot is padding)."""

    vertices: int
    cells: int
    facets: int
    edges: int
    contacts: int
    world_edges: int
    contact_receivers: int = 0
    contact_senders: int = 0
    world_receivers: int = 0
    world_senders: int = 0
    coarse_edges: int = 0
    cell_width: int = 8  # vertex slots per cell row: 4 for a tet-only scene (and 4 facet slots)


def bucket_size(n: int, minimum: int = 8) -> int:
    """Smallest m = {4,5,6,7}·2^k with m >= max(n, minimum): at most 25 % padding, few shapes."""
    n = max(int(n), minimum)
    k = max(0, math.floor(math.log2(n)) - 2)
    while True:
        for mult in (4, 5, 6, 7):
            if mult * 2**k >= n:
                return mult * 2**k
        k += 1


def merge_buckets(buckets, max_count: int) -> list[Bucket]:
    """The bucket each of `buckets` is padded to when a split may compile at most `max_count`
    shapes (0: no limit, every scene keeps its own). Distinct buckets are ordered by size (the
    sum of their counts, a proxy for a step's work) and cut into at most `max_count` runs whose
    merged bucket (the elementwise max of its members, still on the `bucket_size` grid) is
    chosen to minimise the total padded size over all scenes (dynamic programming)."""
    buckets = list(buckets)
    counts: dict[Bucket, int] = {}
    for b in buckets:
        counts[b] = counts.get(b, 0) + 1
    if max_count <= 0 or len(counts) <= max_count:
        return buckets
    order = sorted(counts, key=lambda b: (sum(b), b))
    n = len(order)
    merged = {(i, j): Bucket(*np.max(np.array(order[i:j]), axis=0).tolist())
              for i in range(n) for j in range(i + 1, n + 1)}
    cost = {(i, j): sum(merged[i, j]) * sum(counts[b] for b in order[i:j]) for i, j in merged}
    # best[k][j]: least padded size of order[:j] in k runs, with the start of its last run
    best = [{0: (0, 0)}]
    for k in range(1, max_count + 1):
        best.append({j: min((best[k - 1][i][0] + cost[i, j], i) for i in best[k - 1] if i < j)
                     for j in range(k, n + 1)})
    target, j, k = {}, n, max_count  # more runs never cost more
    while j:
        i = best[k][j][1]
        target.update({b: merged[i, j] for b in order[i:j]})
        j, k = i, k - 1
    return [target[b] for b in buckets]


def can_touch(topology: Topology, self_contact: bool = False) -> bool:
    """True when the scene has two contact-eligible facets of different bodies (or self-contact)."""
    bodies = np.unique(topology.facet_body[topology.facet_contact])
    has_kinematic = bool(np.any(topology.facet_kinematic))
    has_deformable = bool(np.any(topology.facet_contact & ~topology.facet_kinematic))
    return has_deformable and (has_kinematic or self_contact or len(bodies) > 1)


def contact_capacity(topology: Topology, factor: float = 2.0, self_contact: bool = False) -> int:
    """Default facet-pair capacity: factor x deformable contact facets; 0 if untouchable."""
    if not can_touch(topology, self_contact):
        return 0
    n = int(np.sum(topology.facet_contact & ~topology.facet_kinematic))
    return bucket_size(factor * n)


def search_tables(eligible: np.ndarray, receiver: np.ndarray,
                  body: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Host-side contact search tables: receiver ids (eligible elements of deformable
    bodies) and sender ids (eligible elements of a body that differs from some receiver's body;
    with one deformable body these are only the other bodies' elements), both in index order, so
    the broad phase tests [R, S] boxes instead of every element against every element."""
    recv = np.flatnonzero(eligible & receiver)
    bodies = np.unique(body[recv])
    if len(bodies) == 1:
        send = eligible & (body != bodies[0])
    else:  # several deformable bodies: every eligible element faces another body; none: no one
        send = eligible if len(bodies) > 1 else np.zeros_like(eligible)
    return recv.astype(np.int32), np.flatnonzero(send).astype(np.int32)


def _tables(topology: Topology, node_type: np.ndarray) -> dict[str, np.ndarray]:
    """Facet and vertex search tables of a topology (unpadded)."""
    fr, fs = search_tables(topology.facet_contact, ~topology.facet_kinematic, topology.facet_body)
    vr, vs = search_tables(contact_vertices(topology, len(node_type)),
                           node_type != int(NodeType.OBSTACLE), topology.vertex_body)
    return {"contact_receivers": fr, "contact_senders": fs, "world_receivers": vr,
            "world_senders": vs}


def bucket_for(
    topology: Topology, num_vertices: int, node_type: np.ndarray, contact_factor: float = 2.0,
    self_contact: bool = False, mesh_pos: np.ndarray | None = None, hierarchy: str | None = None,
) -> Bucket:
    """The bucket of one scene: each count rounded up by `bucket_size` (node types [V] decide
    the vertex search tables: OBSTACLE vertices only send; a `hierarchy` rule, which needs the
    rest positions mesh_pos [V,3], sizes the coarse edge slots)."""
    node_type = np.asarray(node_type)
    levels = (hier.build(topology.edges, node_type, mesh_pos, hierarchy) if hierarchy
              else None)
    return _bucket(topology, num_vertices, _tables(topology, node_type), contact_factor,
                   self_contact, levels)


def _bucket(topology: Topology, num_vertices: int, tables: dict[str, np.ndarray],
            contact_factor: float, self_contact: bool,
            levels: hier.Levels | None = None) -> Bucket:
    """`bucket_for` from the scene's search tables (`_tables`) and host hierarchy, built once by
    the caller."""
    cap = contact_capacity(topology, contact_factor, self_contact)
    return Bucket(
        vertices=bucket_size(num_vertices),
        cells=bucket_size(topology.num_cells),
        facets=bucket_size(topology.num_facets),
        edges=bucket_size(len(topology.edges)),
        contacts=cap,
        world_edges=cap,
        **{k: bucket_size(len(v)) if cap else 0 for k, v in tables.items()},
        coarse_edges=bucket_size(max(len(e) for e in levels.edges)) if levels else 0,
        cell_width=4 if topology.num_cells and np.all(topology.cell_nverts == 4) else 8,
    )


@flax.struct.dataclass
class Scene:
    """Static padded topology of one scene (or a batch of scenes, leading axis)."""

    node_type: np.ndarray  # [V] int32
    vertex_mask: np.ndarray  # [V] bool
    vertex_contact: np.ndarray  # [V] bool: on a contact-eligible facet
    vertex_body: np.ndarray  # [V] int32
    mesh_pos: np.ndarray  # [V,3] float32 rest positions
    cells: np.ndarray  # [C,W] int32, W = Bucket.cell_width (8, or 4 for a tet-only scene)
    cell_vmask: np.ndarray  # [C,W] bool
    cell_nverts: np.ndarray  # [C] int32 (4 | 8; 8 on padding)
    cell_mask: np.ndarray  # [C] bool
    cell_facets: np.ndarray  # [C,6] int32 ([C,4] for a tet-only scene)
    cell_facet_mask: np.ndarray  # [C,6] bool
    facets: np.ndarray  # [F,4] int32
    facet_vmask: np.ndarray  # [F,4] bool
    facet_mask: np.ndarray  # [F] bool
    facet_cells: np.ndarray  # [F,2] int32
    facet_cell_mask: np.ndarray  # [F,2] bool
    facet_contact: np.ndarray  # [F] bool
    facet_kinematic: np.ndarray  # [F] bool
    facet_body: np.ndarray  # [F] int32
    edges: np.ndarray  # [E,2] int32 undirected mesh edges
    edge_mask: np.ndarray  # [E] bool
    contact_receivers: np.ndarray  # [R] int32 facet ids (`search_tables`)
    contact_receiver_mask: np.ndarray  # [R] bool
    contact_senders: np.ndarray  # [S] int32 facet ids
    contact_sender_mask: np.ndarray  # [S] bool
    world_receivers: np.ndarray  # [Rw] int32 vertex ids
    world_receiver_mask: np.ndarray  # [Rw] bool
    world_senders: np.ndarray  # [Sw] int32 vertex ids
    world_sender_mask: np.ndarray  # [Sw] bool
    contact_capacity: int = flax.struct.field(pytree_node=False, default=0)
    world_capacity: int = flax.struct.field(pytree_node=False, default=0)
    bodies: int = flax.struct.field(pytree_node=False, default=1)  # > every vertex_body id: the
    #   segment count of per-body reductions (`bucket_size` of the bodies, like other sizes)
    hierarchy: hier.Hierarchy | None = None  # coarse levels, only for models that need them

    @property
    def has_contact(self) -> bool:
        """Static: False compiles no contact search at all."""
        return self.contact_capacity > 0

    @property
    def bucket(self) -> Bucket:
        return Bucket(
            self.node_type.shape[-1],
            self.cells.shape[-2],
            self.facets.shape[-2],
            self.edges.shape[-2],
            self.contact_capacity,
            self.world_capacity,
            self.contact_receivers.shape[-1],
            self.contact_senders.shape[-1],
            self.world_receivers.shape[-1],
            self.world_senders.shape[-1],
            0 if self.hierarchy is None else self.hierarchy.edges.shape[-2],
            self.cells.shape[-1],
        )


def _pad(a: np.ndarray, n: int, fill, name: str) -> np.ndarray:
    if a.shape[0] > n:
        raise ValueError(f"{name}: {a.shape[0]} entries do not fit the bucket size {n}")
    out = np.full((n, *a.shape[1:]), fill, dtype=a.dtype)
    out[: a.shape[0]] = a
    return out


def _fill_slots(table: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Replace -1 slots by the row's first vertex; return (table, slot mask)."""
    mask = table >= 0
    return np.where(mask, table, table[:, :1]), mask


def make_scene(
    mesh_pos,
    node_type,
    cells_tet=None,
    cells_hex=None,
    obstacle_facets=None,
    bucket: Bucket | None = None,
    topology: Topology | None = None,
    contact_factor: float = 2.0,
    self_contact: bool = False,
    hierarchy: str | None = None,
) -> Scene:
    """Build the padded `Scene` of one trajectory's static arrays (host numpy); `hierarchy`
    names a `maven_jax.hierarchy.RULES` rule when the model needs coarse levels (None: none)."""
    mesh_pos = np.asarray(mesh_pos, np.float32)
    num_v = mesh_pos.shape[0]
    chex.assert_shape(mesh_pos, (num_v, 3))
    node_type = np.asarray(node_type, np.int32)
    chex.assert_shape(node_type, (num_v,))
    topo = topology or build_topology(cells_tet, cells_hex, obstacle_facets, num_v)
    ids = _tables(topo, node_type)
    levels = hier.build(topo.edges, node_type, mesh_pos, hierarchy) if hierarchy else None
    own = _bucket(topo, num_v, ids, contact_factor, self_contact, levels)
    bucket = bucket or own
    if own.contacts and not bucket.contacts:
        raise ValueError("bucket has no contact capacity but the scene can touch")
    if bucket.cell_width < own.cell_width:
        raise ValueError(f"bucket has {bucket.cell_width}-slot cell rows but the scene has hexes")
    tables = {}
    for name in ("contact_receiver", "contact_sender", "world_receiver", "world_sender"):
        found = ids[name + "s"] if bucket.contacts else np.zeros(0, np.int32)
        size = getattr(bucket, name + "s") if bucket.contacts else 0
        tables[name + "s"] = _pad(found, size, 0, name + "s")
        tables[name + "_mask"] = _pad(np.ones(len(found), bool), size, False, name + "s")
    width = bucket.cell_width  # 4: tet rows without their 4 padded slots
    cells, cell_vmask = (
        _fill_slots(topo.cells[:, :width])
        if topo.num_cells
        else (np.zeros((0, width), np.int32), np.zeros((0, width), bool))
    )
    facets, facet_vmask = (
        _fill_slots(topo.facets)
        if topo.num_facets
        else (np.zeros((0, 4), np.int32), np.zeros((0, 4), bool))
    )
    cell_facets = topo.cell_facets.reshape(-1, MAX_CELL_FACETS)[:, :4 if width == 4 else None]
    facet_cells = topo.facet_cells.reshape(-1, 2)
    V, C, F, E = bucket.vertices, bucket.cells, bucket.facets, bucket.edges
    return Scene(
        node_type=_pad(node_type, V, 0, "vertices"),
        vertex_mask=_pad(np.ones(num_v, bool), V, False, "vertices"),
        vertex_contact=_pad(contact_vertices(topo, num_v), V, False, "vertices"),
        vertex_body=_pad(topo.vertex_body, V, 0, "vertices"),
        mesh_pos=_pad(mesh_pos, V, 0.0, "vertices"),
        cells=_pad(cells.astype(np.int32), C, 0, "cells"),
        cell_vmask=_pad(cell_vmask, C, False, "cells"),
        cell_nverts=_pad(topo.cell_nverts.astype(np.int32), C, 8, "cells"),
        cell_mask=_pad(np.ones(topo.num_cells, bool), C, False, "cells"),
        cell_facets=_pad(np.maximum(cell_facets, 0).astype(np.int32), C, 0, "cells"),
        cell_facet_mask=_pad(cell_facets >= 0, C, False, "cells"),
        facets=_pad(facets.astype(np.int32), F, 0, "facets"),
        facet_vmask=_pad(facet_vmask, F, False, "facets"),
        facet_mask=_pad(np.ones(topo.num_facets, bool), F, False, "facets"),
        facet_cells=_pad(np.maximum(facet_cells, 0).astype(np.int32), F, 0, "facets"),
        facet_cell_mask=_pad(facet_cells >= 0, F, False, "facets"),
        facet_contact=_pad(topo.facet_contact, F, False, "facets"),
        facet_kinematic=_pad(topo.facet_kinematic, F, False, "facets"),
        facet_body=_pad(topo.facet_body.astype(np.int32), F, 0, "facets"),
        edges=_pad(topo.edges.astype(np.int32), E, 0, "edges"),
        edge_mask=_pad(np.ones(len(topo.edges), bool), E, False, "edges"),
        **tables,
        contact_capacity=bucket.contacts,
        world_capacity=bucket.world_edges,
        bodies=bucket_size(int(topo.vertex_body.max(initial=0)) + 1, minimum=4),
        hierarchy=None if levels is None else hier.pad(levels, V, num_v, bucket.coarse_edges,
                                                       hierarchy),
    )


def scene_from_trajectory(traj: dict, bucket: Bucket | None = None, **kwargs) -> Scene:
    """`make_scene` on a dataset trajectory dict (see docs/design.md)."""
    return make_scene(
        traj["mesh_pos"],
        traj["node_type"],
        traj.get("cells_tet"),
        traj.get("cells_hex"),
        traj.get("obstacle_facets"),
        bucket=bucket,
        **kwargs,
    )


def pad_vertices(a: np.ndarray, num_vertices: int, axis: int = 0) -> np.ndarray:
    """Zero-pad a per-vertex array (e.g. world_pos [T,V,3]) along `axis` to the bucket size."""
    a = np.asarray(a)
    if a.shape[axis] > num_vertices:
        raise ValueError(f"{a.shape[axis]} vertices do not fit the bucket size {num_vertices}")
    width = [(0, 0)] * a.ndim
    width[axis] = (0, num_vertices - a.shape[axis])
    return np.pad(a, width)


def stack_scenes(scenes) -> Scene:
    """Batch scenes of one bucket along a new leading axis (body segments: the largest)."""
    buckets = {s.bucket for s in scenes}
    if len(buckets) != 1:
        raise ValueError(f"stack_scenes needs one bucket, got {sorted(buckets)}")
    bodies = max(s.bodies for s in scenes)
    return jax.tree_util.tree_map(lambda *xs: np.stack(xs),
                                  *(s.replace(bodies=bodies) for s in scenes))
