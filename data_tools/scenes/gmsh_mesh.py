"""Tetrahedral meshes of OpenCASCADE solids with the gmsh Python API (host side)."""

from __future__ import annotations

from collections.abc import Callable

import gmsh
import numpy as np


def tet_mesh(geometry: Callable[[object], None], size: float, seed: int = 0):
    """Mesh the solid(s) built by `geometry(gmsh.model.occ)` with tet4 of target edge `size`.

    Returns (points [V,3] float64, tets [C,4] int64), unused nodes dropped, every tet with
    positive volume. Deterministic for a given geometry, size and seed.
    """
    gmsh.initialize(interruptible=False)
    try:
        gmsh.option.setNumber("General.Terminal", 0)
        gmsh.option.setNumber("General.NumThreads", 1)
        gmsh.option.setNumber("Mesh.RandomSeed", seed)
        gmsh.model.add("scene")
        geometry(gmsh.model.occ)
        gmsh.model.occ.synchronize()
        gmsh.option.setNumber("Mesh.MeshSizeMin", 0.8 * size)
        gmsh.option.setNumber("Mesh.MeshSizeMax", size)
        gmsh.option.setNumber("Mesh.Algorithm3D", 1)
        gmsh.model.mesh.generate(3)
        tags, coords, _ = gmsh.model.mesh.getNodes()
        types, _, nodes = gmsh.model.mesh.getElements(3)
    finally:
        gmsh.finalize()
    tet_nodes = [n for t, n in zip(types, nodes) if t == 4]
    if not tet_nodes:
        raise RuntimeError("gmsh produced no tetrahedra")
    conn_tags = np.concatenate(tet_nodes).astype(np.int64).reshape(-1, 4)
    lookup = np.zeros(int(tags.max()) + 1, np.int64)
    lookup[tags.astype(np.int64)] = np.arange(len(tags))
    conn = lookup[conn_tags]
    pts = coords.reshape(-1, 3)
    used, conn = np.unique(conn, return_inverse=True)
    conn = conn.reshape(-1, 4)
    pts = pts[used]
    e = pts[conn[:, 1:]] - pts[conn[:, :1]]
    neg = np.einsum("ci,ci->c", e[:, 0], np.cross(e[:, 1], e[:, 2])) < 0
    conn[neg] = conn[neg][:, [0, 2, 1, 3]]
    return pts, conn
