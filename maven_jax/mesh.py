"""Host-side mesh topology (numpy): unique facets, incidences, boundary flags, bodies, edges.

Cells are tet4 and hex8 in VTK/Abaqus node order. Local face tables below are ordered so that a
positively oriented cell (positive signed volume) yields outward normals by the right-hand rule;
a boundary facet keeps the orientation of its only cell, so boundary normals point outward.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components

TET_FACES = np.array([[0, 2, 1, 0], [0, 1, 3, 0], [1, 2, 3, 1], [0, 3, 2, 0]], np.int32)
HEX_FACES = np.array(
    [[0, 3, 2, 1], [4, 5, 6, 7], [0, 1, 5, 4], [1, 2, 6, 5], [2, 3, 7, 6], [3, 0, 4, 7]], np.int32
)
TET_EDGES = np.array([[0, 1], [1, 2], [2, 0], [0, 3], [1, 3], [2, 3]], np.int32)
HEX_EDGES = np.array(
    [
        [0, 1],
        [1, 2],
        [2, 3],
        [3, 0],
        [4, 5],
        [5, 6],
        [6, 7],
        [7, 4],
        [0, 4],
        [1, 5],
        [2, 6],
        [3, 7],
    ],
    np.int32,
)
MAX_CELL_VERTS = 8
MAX_CELL_FACETS = 6
MAX_FACET_VERTS = 4


class Topology(NamedTuple):
    """Static topology of one scene. Index tables use -1 for absent entries."""

    cells: np.ndarray  # [C,8] int32, tets first (slots 4..7 = -1)
    cell_nverts: np.ndarray  # [C] 4 | 8
    facets: np.ndarray  # [F,4] int32, triangles have -1 in column 3
    facet_nverts: np.ndarray  # [F] 3 | 4
    facet_cells: np.ndarray  # [F,2] int32, -1 = none
    cell_facets: np.ndarray  # [C,6] int32, -1 padded
    facet_boundary: np.ndarray  # [F] bool: one cell, or a kinematic surface facet
    facet_kinematic: np.ndarray  # [F] bool: facet of a kinematic body surface
    facet_contact: np.ndarray  # [F] bool: may take part in contact search
    vertex_body: np.ndarray  # [V] int32 connected component id
    facet_body: np.ndarray  # [F] int32
    cell_body: np.ndarray  # [C] int32
    edges: np.ndarray  # [E,2] int32 unique undirected mesh edges, i < j

    @property
    def num_cells(self) -> int:
        return int(self.cells.shape[0])

    @property
    def num_facets(self) -> int:
        return int(self.facets.shape[0])


def _as_index_table(a, width: int, name: str) -> np.ndarray:
    a = np.asarray(a if a is not None else np.zeros((0, width)), dtype=np.int64)
    if a.size == 0:
        return np.zeros((0, width), np.int64)
    if a.ndim != 2 or a.shape[1] != width:
        raise ValueError(f"{name}: expected shape [N,{width}], got {list(a.shape)}")
    return a


def obstacle_table(obstacle_facets) -> np.ndarray:
    """Kinematic surface facets as [Fo,4] with -1 in column 3 for triangles (width 3 accepted)."""
    a = np.asarray(obstacle_facets if obstacle_facets is not None else np.zeros((0, 4)), np.int64)
    if a.size == 0:
        return np.zeros((0, 4), np.int64)
    if a.ndim != 2 or a.shape[1] not in (3, 4):
        raise ValueError(f"obstacle_facets: expected shape [N,3|4], got {list(a.shape)}")
    if a.shape[1] == 3:
        a = np.concatenate([a, -np.ones((a.shape[0], 1), np.int64)], axis=1)
    return a


def _cell_table(cells_tet, cells_hex) -> tuple[np.ndarray, np.ndarray]:
    tet = _as_index_table(cells_tet, 4, "cells_tet")
    hex_ = _as_index_table(cells_hex, 8, "cells_hex")
    cells = -np.ones((len(tet) + len(hex_), MAX_CELL_VERTS), np.int64)
    cells[: len(tet), :4] = tet
    cells[len(tet) :] = hex_
    nverts = np.concatenate([np.full(len(tet), 4), np.full(len(hex_), 8)]).astype(np.int32)
    return cells, nverts


def _local_faces(cells: np.ndarray, nverts: np.ndarray):
    """All local faces: vertex rows [N,4] (-1 for triangle slot 3), owning cell, local slot."""
    rows, owner, slot = [], [], []
    for nv, table in ((4, TET_FACES), (8, HEX_FACES)):
        idx = np.nonzero(nverts == nv)[0]
        if len(idx) == 0:
            continue
        f = cells[idx][:, table]  # [n, nf, 4]
        if nv == 4:
            f[..., 3] = -1
        rows.append(f.reshape(-1, 4))
        owner.append(np.repeat(idx, len(table)))
        slot.append(np.tile(np.arange(len(table)), len(idx)))
    if not rows:
        empty = np.zeros((0,), np.int64)
        return np.zeros((0, 4), np.int64), empty, empty
    return np.concatenate(rows), np.concatenate(owner), np.concatenate(slot)


def _face_keys(rows: np.ndarray) -> np.ndarray:
    """Orientation-free key per face: sorted vertex ids, -1 (triangle pad) first."""
    return np.sort(rows, axis=1)


def _unique_cell_faces(cells_tet, cells_hex):
    cells, nverts = _cell_table(cells_tet, cells_hex)
    rows, owner, slot = _local_faces(cells, nverts)
    keys = _face_keys(rows)
    if len(keys) == 0:
        return cells, nverts, rows, owner, slot, np.zeros(0, np.int64), np.zeros(0, np.int64)
    _, first, inverse, counts = np.unique(
        keys, axis=0, return_index=True, return_inverse=True, return_counts=True
    )
    inverse = inverse.reshape(-1)
    if np.any(counts > 2):
        bad = rows[first[np.argmax(counts)]]
        raise ValueError(f"non-manifold mesh: facet {bad.tolist()} is shared by more than 2 cells")
    return cells, nverts, rows, owner, slot, first, inverse


def boundary_facets(cells_tet, cells_hex) -> np.ndarray:
    """Outward-oriented boundary faces of the cells, [Fb,4] with -1 in column 3 for triangles."""
    _, _, rows, _, _, first, inverse = _unique_cell_faces(cells_tet, cells_hex)
    if len(first) == 0:
        return np.zeros((0, 4), np.int32)
    counts = np.bincount(inverse, minlength=len(first))
    return rows[first[counts == 1]].astype(np.int32)


def _edges(cells: np.ndarray, nverts: np.ndarray, obstacle: np.ndarray) -> np.ndarray:
    parts = []
    for nv, table in ((4, TET_EDGES), (8, HEX_EDGES)):
        sel = cells[nverts == nv]
        if len(sel):
            parts.append(sel[:, table].reshape(-1, 2))
    if len(obstacle):
        tri = obstacle[:, 3] < 0
        nxt = np.where(tri[:, None], obstacle[:, [1, 2, 0, 0]], obstacle[:, [1, 2, 3, 0]])
        pairs = np.stack([obstacle, nxt], axis=-1)  # [Fo,4,2]
        keep = np.ones(pairs.shape[:2], bool)
        keep[tri, 3] = False
        parts.append(pairs[keep])
    if not parts:
        return np.zeros((0, 2), np.int32)
    e = np.sort(np.concatenate(parts), axis=1)
    e = e[e[:, 0] != e[:, 1]]
    return np.unique(e, axis=0).astype(np.int32)


def build_topology(cells_tet, cells_hex, obstacle_facets, num_vertices: int) -> Topology:
    """Unique facets (cell faces, interior and boundary, then kinematic facets) and tables."""
    cells, nverts, rows, owner, slot, first, inverse = _unique_cell_faces(cells_tet, cells_hex)
    obstacle = obstacle_table(obstacle_facets)
    for name, table in (("cells", cells), ("obstacle_facets", obstacle)):
        if table.size and (table.max() >= num_vertices or table[table != -1].min() < 0):
            raise ValueError(f"{name}: vertex index out of range [0, {num_vertices})")
    n_cell_faces = len(first)
    cell_facets = -np.ones((len(cells), MAX_CELL_FACETS), np.int64)
    facet_cells = -np.ones((n_cell_faces + len(obstacle), 2), np.int64)
    if n_cell_faces:
        cell_facets[owner, slot] = inverse
        order = np.argsort(inverse, kind="stable")
        sorted_inv = inverse[order]
        is_second = np.r_[False, sorted_inv[1:] == sorted_inv[:-1]]
        facet_cells[sorted_inv[~is_second], 0] = owner[order][~is_second]
        facet_cells[sorted_inv[is_second], 1] = owner[order][is_second]
    facets = np.concatenate([rows[first], obstacle]).astype(np.int32)
    facet_nverts = np.where(facets[:, 3] < 0, 3, 4).astype(np.int32)
    kinematic = np.r_[np.zeros(n_cell_faces, bool), np.ones(len(obstacle), bool)]
    boundary = (facet_cells[:, 1] < 0) | kinematic

    edges = _edges(cells, nverts, obstacle)
    graph = sp.coo_matrix(
        (np.ones(len(edges)), (edges[:, 0], edges[:, 1])), shape=(num_vertices, num_vertices)
    )
    _, vertex_body = connected_components(graph, directed=False)
    vertex_body = vertex_body.astype(np.int32)
    return Topology(
        cells=cells.astype(np.int32),
        cell_nverts=nverts,
        facets=facets,
        facet_nverts=facet_nverts,
        facet_cells=facet_cells.astype(np.int32),
        cell_facets=cell_facets.astype(np.int32),
        facet_boundary=boundary,
        facet_kinematic=kinematic,
        facet_contact=boundary.copy(),
        vertex_body=vertex_body,
        facet_body=vertex_body[facets[:, 0]] if len(facets) else np.zeros(0, np.int32),
        cell_body=vertex_body[cells[:, 0]] if len(cells) else np.zeros(0, np.int32),
        edges=edges,
    )


def contact_vertices(topology: Topology, num_vertices: int) -> np.ndarray:
    """[V] bool: vertices on a contact-eligible facet (boundary of a deformable body, kinematic)."""
    mask = np.zeros(num_vertices, bool)
    f = topology.facets[topology.facet_contact]
    mask[f[f >= 0]] = True
    return mask


GRID = 1e-6  # `canonical_numbering` compares rest positions on a grid of this share of the extent


def canonical_numbering(mesh_pos: np.ndarray) -> np.ndarray:
    """[V] old vertex ids in the canonical order of their rest positions (lexicographic in x, y,
    z on a grid of GRID x the mesh's extent, so that float rounding cannot swap two vertices):
    any numbering of the same mesh gives the same order of its vertices (coincident vertices
    keep their relative order). Computing in it makes every sum over elements run in one order,
    so a renumbered file gives the same floats."""
    x = np.asarray(mesh_pos, np.float64)
    extent = float(np.ptp(x, axis=0).max(initial=0.0)) or 1.0
    q = np.round((x - x.min(axis=0)) / (GRID * extent)).astype(np.int64)
    return np.lexsort((q[:, 2], q[:, 1], q[:, 0]))


def renumbered_rows(table: np.ndarray, new_id: np.ndarray) -> np.ndarray:
    """An index table [N,K] (-1: absent) in new vertex ids, its rows in the order of their
    sorted ids (each row keeps its own vertex order, so elements keep their orientation)."""
    table = np.asarray(table)
    if not len(table):
        return table
    out = np.where(table >= 0, new_id[np.maximum(table, 0)], -1)
    key = np.sort(np.where(out >= 0, out, np.iinfo(np.int64).max), axis=1)
    return out[np.lexsort(key.T[::-1])]
