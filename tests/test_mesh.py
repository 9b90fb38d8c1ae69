"""Topology against closed-form counts on structured boxes, incidences and orientation."""

import numpy as np
import pytest

from maven_jax import geometry, mesh, meshgen


def _grid_faces(nx, ny, nz):
    """Number of unit squares in a structured grid (closed form)."""
    return (nx + 1) * ny * nz + nx * (ny + 1) * nz + nx * ny * (nz + 1)


@pytest.mark.parametrize("shape", [(1, 1, 1), (2, 3, 4), (4, 1, 2)])
def test_hex_box_counts(shape):
    pts, cells = meshgen.hex_box(shape)
    topo = mesh.build_topology(None, cells, None, len(pts))
    nx, ny, nz = shape
    assert topo.num_facets == _grid_faces(nx, ny, nz)
    assert topo.facet_boundary.sum() == 2 * (nx * ny + ny * nz + nx * nz)
    edges = (nx * (ny + 1) * (nz + 1)) + ((nx + 1) * ny * (nz + 1)) + ((nx + 1) * (ny + 1) * nz)
    assert len(topo.edges) == edges
    assert np.all(topo.facet_nverts == 4)


@pytest.mark.parametrize("shape", [(1, 1, 1), (2, 3, 4)])
def test_tet_box_counts(shape):
    pts, cells = meshgen.tet_box(shape)
    topo = mesh.build_topology(cells, None, None, len(pts))
    n = np.prod(shape)
    # Kuhn split: 6 interior triangles per cube + 2 triangles per grid square.
    assert topo.num_facets == 6 * n + 2 * _grid_faces(*shape)
    assert np.all(topo.facet_nverts == 3)
    assert np.all(topo.facets[:, 3] == -1)


@pytest.mark.parametrize("kind", ["tet", "hex"])
def test_incidences_and_outward_normals(kind):
    gen = meshgen.tet_box if kind == "tet" else meshgen.hex_box
    pts, cells = gen((2, 2, 3), size=(1.0, 2.0, 3.0))
    tet, hexes = (cells, None) if kind == "tet" else (None, cells)
    topo = mesh.build_topology(tet, hexes, None, len(pts))
    n_cells = (topo.facet_cells >= 0).sum(axis=1)
    assert np.all(n_cells[topo.facet_boundary] == 1)
    assert np.all(n_cells[~topo.facet_boundary] == 2)
    # cell_facets and facet_cells are inverse tables
    for c, row in enumerate(topo.cell_facets):
        for f in row[row >= 0]:
            assert c in topo.facet_cells[f]
    # boundary normals point away from the cell that owns the facet
    f = topo.facets[topo.facet_boundary]
    x = pts[np.where(f >= 0, f, f[:, :1])]
    normal, valid = geometry.facet_normal(x)
    owner = topo.facet_cells[topo.facet_boundary, 0]
    cell_centroid = pts[topo.cells[owner][:, : cells.shape[1]]].mean(axis=1)
    facet_centroid = np.asarray(geometry.masked_centroid(x, f >= 0))
    assert np.all(valid)
    assert np.all(np.sum(np.asarray(normal) * (facet_centroid - cell_centroid), axis=1) > 0)
    np.testing.assert_array_equal(mesh.boundary_facets(tet, hexes), f)


def test_mixed_mesh_bodies_and_kinematic_surface():
    pts_h, hexes = meshgen.hex_box((2, 1, 1))
    pts_t, tets = meshgen.tet_box((1, 1, 1), origin=(5.0, 0.0, 0.0))
    plate = np.array([[0, 0, -1], [1, 0, -1], [1, 1, -1], [0, 1, -1.0]])
    pts = np.concatenate([pts_h, pts_t, plate])
    n_h, n_t = len(pts_h), len(pts_t)
    obstacle = np.array([[0, 1, 2, 3]]) + n_h + n_t
    topo = mesh.build_topology(tets + n_h, hexes, obstacle, len(pts))
    assert topo.num_cells == 6 + 2
    assert list(topo.cell_nverts[:6]) == [4] * 6 and list(topo.cell_nverts[6:]) == [8, 8]
    assert len(np.unique(topo.vertex_body)) == 3
    assert topo.facet_kinematic.sum() == 1 and topo.facet_kinematic[-1]
    assert topo.facet_cells[-1].tolist() == [-1, -1]
    assert np.array_equal(topo.facet_contact, topo.facet_boundary)
    contact = mesh.contact_vertices(topo, len(pts))
    assert contact.all()  # every vertex of these tiny meshes is on the surface


def test_interior_vertices_are_not_contact_vertices():
    pts, cells = meshgen.hex_box((3, 3, 3))
    topo = mesh.build_topology(None, cells, None, len(pts))
    contact = mesh.contact_vertices(topo, len(pts))
    assert contact.sum() == len(pts) - 2**3


def test_bad_topology_is_reported():
    pts, cells = meshgen.hex_box((1, 1, 1))
    with pytest.raises(ValueError, match="out of range"):
        mesh.build_topology(None, cells, None, len(pts) - 1)
    with pytest.raises(ValueError, match="non-manifold"):
        mesh.build_topology(None, np.concatenate([cells, cells, cells]), None, len(pts))
    with pytest.raises(ValueError, match="cells_hex"):
        mesh.build_topology(None, cells[:, :7], None, len(pts))
