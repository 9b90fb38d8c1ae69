"""Cavity Grasping converter on pickles in the GGNS layout: SOFA volume meshes with interior
vertices (tets recovered from `tissue_mesh_edges`, against the mesh's own: a structured box, a
gmsh cup whose edge graph has many 4-cliques that are not cells, a dented box), the gripper
point/mesh variants, the panda arm, and refusals that print plain integers."""

from __future__ import annotations

import json
import pickle

import gmsh
import numpy as np
import pytest

from data_tools import inspect
from data_tools.convert.__main__ import main
from data_tools.convert.cavity_grasping import convert_cavity_grasping
from data_tools.convert.common import ConvertError
from maven_jax import data, meshgen
from maven_jax.mesh import boundary_facets

SIZE = 10.0


def tet_edges(tets):
    pairs = tets[:, [[0, 1], [0, 2], [0, 3], [1, 2], [1, 3], [2, 3]]].reshape(-1, 2)
    return np.unique(np.sort(pairs, axis=1), axis=0)


def box_surface(origin, size):
    pts, tets = meshgen.tet_box((1, 1, 1), size=size, origin=origin)
    return pts, boundary_facets(tets, None)[:, :3].astype(np.int64)


def ggns_dict(num_frames=5, seed=0, gripper="mesh"):
    """A 3x3x3-block tissue (64 vertices, 8 interior) as SOFA gives it: positions per frame,
    its tet edges, its surface; a gripper box; the panda arm (a box far away)."""
    rng = np.random.default_rng(seed)
    pts, tets = meshgen.tet_box((3, 3, 3), size=(3 * SIZE,) * 3)
    motion = rng.normal(0, 0.05, (num_frames, *pts.shape))
    motion[0] = 0
    tissue = (pts + motion).astype(np.float32)
    g_pts, g_tri = box_surface((0.0, 0.0, 3 * SIZE + 1), (5.0, 5.0, 5.0))
    p_pts, p_tri = box_surface((100.0, 0.0, 0.0), (10.0, 10.0, 50.0))
    lift = np.linspace(0, 2, num_frames)[:, None, None] * [0, 0, 1]
    d = {"tissue_mesh_positions": tissue,
         "tissue_mesh_triangles": boundary_facets(tets, None)[:, :3].astype(np.int64),
         "tissue_mesh_edges": tet_edges(tets),
         "panda_position": np.repeat(p_pts[None], num_frames, 0).astype(np.float32),
         "panda_triangles": p_tri,
         "tissue_pcd_points": [rng.normal(size=(7, 3)) for _ in range(num_frames)],
         "poisson_ratio": np.float64(0.3)}
    if gripper == "mesh":
        d["gripper_position"] = (g_pts - lift).astype(np.float32)
        d["gripper_triangles"] = g_tri
    else:  # GGNS test split: the gripper's point, and its mesh as gripper_mesh_*
        d["gripper_position"] = (np.zeros((1, 3)) - lift).astype(np.float32)
        d["gripper_mesh_positions"] = (g_pts - lift).astype(np.float32)
        d["gripper_mesh_triangles"] = g_tri
    return d, tets


def _write(tmp_path, trajs, name="cavity_grasping_dataset_test.pkl"):
    src = tmp_path / "src"
    src.mkdir(exist_ok=True)
    (src / name).write_bytes(pickle.dumps(trajs))
    return src


def test_tets_are_recovered_from_the_edges(tmp_path):
    d, tets = ggns_dict()
    ds = convert_cavity_grasping(_write(tmp_path, [d]), tmp_path / "ds")
    traj = ds.split("test")[0]
    num = d["tissue_mesh_positions"].shape[1]
    assert num == 64
    world = np.concatenate([d["tissue_mesh_positions"], d["gripper_position"]], axis=1)
    np.testing.assert_array_equal(traj["world_pos"], world)  # no vertex lost, panda dropped
    assert {tuple(sorted(t)) for t in traj["cells_tet"].tolist()} == {
        tuple(sorted(t)) for t in tets.tolist()}
    x = traj["mesh_pos"].astype(np.float64)[traj["cells_tet"]]
    vol = np.einsum("ij,ij->i", np.cross(x[:, 1] - x[:, 0], x[:, 2] - x[:, 0]),
                    x[:, 3] - x[:, 0]) / 6
    assert np.all(vol > 0) and vol.sum() == pytest.approx((3 * SIZE) ** 3, rel=1e-6)
    assert np.all(traj["node_type"][num:] == data.NodeType.OBSTACLE)
    assert len(traj["obstacle_facets"]) == 12
    assert ds.meta["source"]["params"]["panda"] == "dropped"

    kept = convert_cavity_grasping(tmp_path / "src", tmp_path / "kept", panda="kinematic")
    traj = kept.split("test")[0]
    assert traj["world_pos"].shape[1] == 64 + 8 + 8 and len(traj["obstacle_facets"]) == 24
    np.testing.assert_array_equal(traj["world_pos"][:, -8:], d["panda_position"])
    assert kept.meta["source"]["params"]["panda"] == "kinematic body"


def test_gripper_point_beside_its_mesh_uses_the_mesh(tmp_path):
    d, _ = ggns_dict(gripper="point")
    traj = convert_cavity_grasping(_write(tmp_path, [d]), tmp_path / "ds").split("test")[0]
    np.testing.assert_array_equal(traj["world_pos"][:, 64:], d["gripper_mesh_positions"])
    del d["gripper_mesh_positions"], d["gripper_mesh_triangles"]
    msg = _refused(tmp_path, d)
    assert "trajectory 0: field gripper_position: one point per frame and no gripper mesh" in msg


def _refused(tmp_path, d):
    src = _write(tmp_path, [d], "x_train.pkl")
    with pytest.raises(ConvertError) as err:
        convert_cavity_grasping(src, tmp_path / "out", splits=["train"])
    msg = str(err.value)
    assert "\n" not in msg and "np." not in msg and "x_train.pkl" in msg
    return msg


def test_bad_edges_and_interior_vertices_are_refused(tmp_path):
    d, _ = ggns_dict()
    inner = d["tissue_mesh_edges"]
    d["tissue_mesh_edges"] = inner[1:]  # one edge missing: its tets are not 4-cliques
    msg = _refused(tmp_path, d)
    assert "trajectory 0: tissue_mesh_edges: not the edges of a tet " \
        "mesh of the surface" in msg and "--tets-key" in msg
    d["tissue_mesh_edges"] = np.concatenate([inner, [[0, 63]]])  # a stray edge across the box
    assert "edge [0, 63] is in no tetrahedron" in _refused(tmp_path, d)
    del d["tissue_mesh_edges"]
    msg = _refused(tmp_path, d)
    assert "field tissue_mesh_edges: missing, and 8 tissue vertices (e.g. 21) are on no " \
        "surface triangle" in msg
    d, _ = ggns_dict()
    d["tissue_mesh_triangles"] = d["tissue_mesh_triangles"][1:]
    msg = _refused(tmp_path, d)
    assert "surface is not closed (3 edges not shared by exactly two triangles, e.g. [" in msg


def test_cli_panda_and_tets_from_edges(tmp_path):
    d, _ = ggns_dict()
    src = _write(tmp_path, [d])
    assert main(["cavity_grasping", str(src), "--out", str(tmp_path / "ds"), "--panda",
                 "kinematic"]) == 0
    ds = data.Dataset(tmp_path / "ds")
    assert ds.meta["source"]["params"]["panda"] == "kinematic body"
    assert ds.split("test")[0]["world_pos"].shape[1] == 64 + 8 + 8


def gmsh_cup():
    """gmsh's tet mesh of a thick-walled cup (radius 1, bore 0.35, height 1, floor 0.45): 144
    vertices (11 inside the wall), 424 tets; points [V,3] and tets [C,4] numbered from 0."""
    gmsh.initialize(interruptible=False)
    try:
        gmsh.option.setNumber("General.Terminal", 0)
        gmsh.model.add("cup")
        occ = gmsh.model.occ
        occ.cut([(3, occ.addCylinder(0, 0, 0, 0, 0, 1, 1))],
                [(3, occ.addCylinder(0, 0, 0.45, 0, 0, 1, 0.35))])
        occ.synchronize()
        gmsh.option.setNumber("Mesh.MeshSizeMin", 0.4)
        gmsh.option.setNumber("Mesh.MeshSizeMax", 0.4)
        gmsh.model.mesh.generate(3)
        tags, xyz, _ = gmsh.model.mesh.getNodes()
        types, _, nodes = gmsh.model.mesh.getElements(3)
        tets = np.asarray(nodes[list(types).index(4)], np.int64).reshape(-1, 4)
    finally:
        gmsh.finalize()
    index = np.zeros(int(tags.max()) + 1, np.int64)
    index[tags] = np.arange(len(tags))
    return xyz.reshape(-1, 3), index[tets]


def signed_volumes(x, tets):
    x = np.asarray(x, np.float64)[tets]
    return np.einsum("ij,ij->i", np.cross(x[:, 1] - x[:, 0], x[:, 2] - x[:, 0]),
                     x[:, 3] - x[:, 0]) / 6


def volume_dict(pts, tets, num_frames=4, seed=0):
    """A GGNS trajectory dict for the tet mesh (pts, tets): its positions per frame (frame 0 the
    mesh), surface, all tet edges, a gripper box and the panda arm."""
    d, _ = ggns_dict(num_frames, seed)
    rng = np.random.default_rng(seed)
    motion = rng.normal(0, 0.01, (num_frames, *pts.shape))
    motion[0] = 0
    d["tissue_mesh_positions"] = (pts + motion).astype(np.float32)
    d["tissue_mesh_triangles"] = boundary_facets(tets, None)[:, :3].astype(np.int64)
    d["tissue_mesh_edges"] = tet_edges(tets)
    return d


def test_thick_volume_mesh_converts_to_its_own_tets(tmp_path, capsys):
    pts, tets = gmsh_cup()
    num = len(pts)
    tri = boundary_facets(tets, None)[:, :3]
    assert num - len(np.unique(tri)) == 11  # vertices inside the wall
    d = volume_dict(pts, tets)
    src = _write(tmp_path, [d])
    ds = convert_cavity_grasping(src, tmp_path / "ds")
    traj = ds.split("test")[0]
    rest = d["tissue_mesh_positions"][0]
    assert {tuple(sorted(t)) for t in traj["cells_tet"].tolist()} == {
        tuple(sorted(t)) for t in tets.tolist()}
    vol = signed_volumes(traj["mesh_pos"], traj["cells_tet"])
    assert len(vol) == len(tets) and np.all(vol > 0)
    assert vol.sum() == pytest.approx(np.abs(signed_volumes(rest, tets)).sum(), rel=1e-6)
    np.testing.assert_array_equal(traj["world_pos"][:, :num], d["tissue_mesh_positions"])
    assert inspect.main([str(tmp_path / "ds"), "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)["splits"]["test"]
    assert summary["sizes"]["vertices"] == [num + 8] * 3  # the tissue and the gripper box
    assert summary["node_types"]["NORMAL"] == num and summary["node_types"]["OBSTACLE"] == 8


def test_clique_outside_a_dent_is_not_a_tet(tmp_path):
    """A boundary tet whose fourth vertex is inside the box, taken out: its vertices and edges
    stay in the mesh, the clique now lies outside the surface and must not come back."""
    d, tets = ggns_dict()
    faces = {tuple(sorted(f[:3])) for f in boundary_facets(tets, None).tolist()}
    inner = np.setdiff1d(np.arange(64), [v for f in faces for v in f])
    dent = next(k for k, t in enumerate(tets.tolist())
                if sum(tuple(sorted(set(t) - {v})) in faces for v in t) == 1
                and np.isin(t, inner).any())
    rest = np.delete(tets, dent, axis=0)
    d["tissue_mesh_triangles"] = boundary_facets(rest, None)[:, :3].astype(np.int64)
    d["tissue_mesh_edges"] = tet_edges(rest)
    np.testing.assert_array_equal(tet_edges(rest), tet_edges(tets))  # same edge graph
    traj = convert_cavity_grasping(_write(tmp_path, [d]), tmp_path / "ds").split("test")[0]
    assert {tuple(sorted(t)) for t in traj["cells_tet"].tolist()} == {
        tuple(sorted(t)) for t in rest.tolist()}


def test_volume_mesh_with_no_consistent_tets_is_refused(tmp_path):
    pts, tets = gmsh_cup()
    d = volume_dict(pts, tets)
    tri = boundary_facets(tets, None)[:, :3]
    on_surface = {tuple(e) for e in np.sort(tri[:, [[0, 1], [1, 2], [2, 0]]], axis=2)
                  .reshape(-1, 2).tolist()}
    inside = next(k for k, e in enumerate(d["tissue_mesh_edges"].tolist())
                  if tuple(e) not in on_surface)
    d["tissue_mesh_edges"] = np.delete(d["tissue_mesh_edges"], inside, axis=0)
    msg = _refused(tmp_path, d)
    assert "trajectory 0: tissue_mesh_edges: not the edges of a tet mesh of the surface: the " \
        "boundary of the tets has" in msg
