"""maven_jax.io: reading meshes written by independent writers (gmsh, plain-text Abaqus, meshio
VTU) and exporting trajectories to XDMF that read back exactly."""

from __future__ import annotations

import gmsh
import h5py
import meshio
import numpy as np
import pytest

from maven_jax import data, meshgen
from maven_jax.geometry import hex_volume, tet_volume
from maven_jax.io import MeshReadError, TrajectoryWriter, export_trajectory, mesh_cells, read_mesh


def test_gmsh_box_with_physical_groups(tmp_path):
    gmsh.initialize()
    try:
        gmsh.option.setNumber("General.Terminal", 0)
        gmsh.model.add("box")
        box = gmsh.model.occ.addBox(0, 0, 0, 2.0, 1.0, 0.5)
        gmsh.model.occ.synchronize()
        gmsh.model.addPhysicalGroup(3, [box], name="plate")
        gmsh.option.setNumber("Mesh.MeshSizeMax", 0.4)
        gmsh.model.mesh.generate(3)
        node_tags, _, _ = gmsh.model.mesh.getNodes()
        tet_tags, _ = gmsh.model.mesh.getElementsByType(4)
        gmsh.write(str(tmp_path / "box.msh"))
    finally:
        gmsh.finalize()
    mesh = read_mesh(tmp_path / "box.msh")
    assert len(mesh["mesh_pos"]) == len(node_tags)
    assert len(mesh["cells_tet"]) == len(tet_tags) and len(mesh["cells_hex"]) == 0
    vol = np.asarray(tet_volume(mesh["mesh_pos"][mesh["cells_tet"]]))
    assert vol.sum() == pytest.approx(1.0, rel=1e-6)  # the box volume 2 x 1 x 0.5, in float32
    assert np.all(vol > 0)
    np.testing.assert_array_equal(mesh["cell_sets"]["plate"]["cells_tet"],
                                  np.arange(len(tet_tags)))


INP = """*HEADING
two hexes and a rigid triangle
*NODE
{nodes}
*ELEMENT, TYPE=C3D8, ELSET=BAR
101, 1, 2, 5, 4, 7, 8, 11, 10
102, 2, 3, 6, 5, 8, 9, 12, 11
*ELEMENT, TYPE=R3D3, ELSET=DIE
201, 20, 21, 22
*NSET, NSET=CLAMP
1, 4, 7, 10
*ELSET, ELSET=FIRST
101
"""


def abaqus_nodes():
    """Labels 1..12 of a 2x1x1 hex grid (two unit hexes) plus a triangle 20-22 below it."""
    pts = {}
    for k, (z, y) in enumerate([(0, 0), (0, 1), (1, 0), (1, 1)]):
        for i in range(3):
            pts[1 + i + 3 * k] = (float(i), float(y), float(z))
    pts.update({20: (0.0, 0.0, -1.0), 21: (2.0, 0.0, -1.0), 22: (0.0, 1.0, -1.0)})
    return pts


def test_abaqus_inp_written_as_text(tmp_path):
    pts = abaqus_nodes()
    text = "\n".join(f"{k}, {x}, {y}, {z}" for k, (x, y, z) in pts.items())
    (tmp_path / "m.inp").write_text(INP.format(nodes=text))
    mesh = read_mesh(tmp_path / "m.inp")
    index = {label: i for i, label in enumerate(pts)}
    np.testing.assert_array_equal(mesh["mesh_pos"], np.array(list(pts.values())))
    want = [[index[v] for v in row] for row in ([1, 2, 5, 4, 7, 8, 11, 10],
                                                [2, 3, 6, 5, 8, 9, 12, 11])]
    np.testing.assert_array_equal(mesh["cells_hex"], want)
    np.testing.assert_array_equal(mesh["obstacle_facets"], [[index[20], index[21], index[22], -1]])
    assert np.all(np.asarray(hex_volume(mesh["mesh_pos"][mesh["cells_hex"]])) == pytest.approx(1))
    np.testing.assert_array_equal(mesh["cell_sets"]["FIRST"]["cells_hex"], [0])
    np.testing.assert_array_equal(mesh["cell_sets"]["DIE"]["facets"], [0])
    np.testing.assert_array_equal(sorted(mesh["point_sets"]["CLAMP"]),
                                  [index[v] for v in (1, 4, 7, 10)])


def mixed_trajectory(num_frames=4, seed=0):
    """Hex block + tet block (deformable) + kinematic quad and triangle, with stress and peeq."""
    rng = np.random.default_rng(seed)
    ph, hexes = meshgen.hex_box((2, 1, 1))
    pt, tets = meshgen.tet_box((1, 1, 1), origin=(3.0, 0.0, 0.0))
    obst = np.array([[0, 0, -1], [1, 0, -1], [1, 1, -1], [0, 1, -1], [5, 0, 0], [6, 0, 0],
                     [5, 1, 0]], float)
    mesh_pos = np.concatenate([ph, pt, obst]).astype(np.float32)
    nh, nt = len(ph), len(pt)
    node_type = np.zeros(len(mesh_pos), np.int32)
    node_type[nh + nt:] = data.NodeType.OBSTACLE
    node_type[0] = data.NodeType.HANDLE
    world = mesh_pos + rng.normal(0, 0.05, (num_frames, *mesh_pos.shape)).astype(np.float32)
    o = nh + nt
    return {
        "mesh_pos": mesh_pos, "world_pos": world, "node_type": node_type,
        "cells_tet": (tets + nh).astype(np.int32), "cells_hex": hexes.astype(np.int32),
        "obstacle_facets": np.array([[o, o + 1, o + 2, o + 3], [o + 4, o + 5, o + 6, -1]],
                                    np.int32),
        "stress": rng.uniform(0, 100, (num_frames, len(mesh_pos), 1)).astype(np.float32),
        "peeq": rng.uniform(0, 0.1, (num_frames, len(mesh_pos), 1)).astype(np.float32),
    }


def test_vtu_written_by_meshio(tmp_path):
    traj = mixed_trajectory()
    facets = traj["obstacle_facets"]
    m = meshio.Mesh(traj["mesh_pos"], [("hexahedron", traj["cells_hex"]),
                                       ("tetra", traj["cells_tet"]),
                                       ("quad", facets[:1]), ("triangle", facets[1:, :3])],
                    point_data={"S": traj["stress"][0, :, 0]})
    m.write(tmp_path / "m.vtu")
    mesh = read_mesh(tmp_path / "m.vtu")
    np.testing.assert_array_equal(mesh["mesh_pos"], traj["mesh_pos"])
    for key in ("cells_tet", "cells_hex", "obstacle_facets"):
        np.testing.assert_array_equal(mesh[key], traj[key])
    np.testing.assert_array_equal(mesh["point_data"]["S"], traj["stress"][0, :, 0])


def test_unsupported_element_is_a_one_line_error(tmp_path):
    m = meshio.Mesh(np.eye(3).tolist() + [[0, 0, 0], [1, 1, 1], [2, 2, 2]],
                    [("wedge", np.arange(6)[None])])
    m.write(tmp_path / "w.vtu")
    with pytest.raises(MeshReadError, match=r"w\.vtu: cells: unsupported element type 'wedge'"):
        read_mesh(tmp_path / "w.vtu")
    (tmp_path / "bad.msh").write_text("not a mesh")
    with pytest.raises(MeshReadError, match=r"bad\.msh: cannot read mesh"):
        read_mesh(tmp_path / "bad.msh")


def test_export_reads_back_exactly(tmp_path):
    traj = mixed_trajectory()
    rng = np.random.default_rng(1)
    pred = {"world_pos": traj["world_pos"] + rng.normal(0, 0.01, traj["world_pos"].shape),
            "stress": traj["stress"] + 1.0}
    path = export_trajectory(tmp_path / "sub" / "roll.xdmf", traj, predicted=pred, dt=0.5)
    assert (tmp_path / "sub" / "roll.h5").exists()
    with meshio.xdmf.TimeSeriesReader(path) as reader:
        points, cells = reader.read_points_cells()
        np.testing.assert_array_equal(points, traj["mesh_pos"])
        blocks = {c.type: c.data for c in cells}
        np.testing.assert_array_equal(blocks["tetra"], traj["cells_tet"])
        np.testing.assert_array_equal(blocks["hexahedron"], traj["cells_hex"])
        np.testing.assert_array_equal(blocks["quad"], traj["obstacle_facets"][:1])
        np.testing.assert_array_equal(blocks["triangle"], traj["obstacle_facets"][1:, :3])
        assert reader.num_steps == len(traj["world_pos"])
        for k in range(reader.num_steps):
            t, pd, _ = reader.read_data(k)
            assert t == 0.5 * k
            x = (points + pd["displacement"]).astype(np.float32)
            np.testing.assert_array_equal(x, traj["world_pos"][k])
            np.testing.assert_array_equal(pd["stress"], traj["stress"][k, :, 0])
            np.testing.assert_array_equal(pd["peeq"], traj["peeq"][k, :, 0])
            err = np.sqrt(np.sum((pred["world_pos"][k] - traj["world_pos"][k]) ** 2, axis=-1))
            np.testing.assert_allclose(pd["pos_error"], err, rtol=1e-12)
            diff = np.abs(pred["stress"][k, :, 0].astype(float) - traj["stress"][k, :, 0])
            np.testing.assert_allclose(pd["stress_error"], diff, rtol=1e-12)
            assert np.all(np.abs(pd["stress_error"] - 1.0) < 1e-4)
            assert "peeq_error" not in pd  # the prediction has no peeq
            np.testing.assert_array_equal(pd["node_type"], traj["node_type"])


def test_export_rejects_mismatched_prediction(tmp_path):
    traj = mixed_trajectory()
    with pytest.raises(AssertionError):
        export_trajectory(tmp_path / "r.xdmf", traj, predicted=traj["world_pos"][:-1])


def meshio_reference(folder, traj, dt, extra):
    """The file meshio's own TimeSeriesWriter writes of `traj` when given all frames at once
    (what `export_trajectory` wrote before it wrote piece by piece): the independent truth."""
    import os

    folder.mkdir()
    mesh_pos = np.asarray(traj["mesh_pos"], np.float64)
    old = os.getcwd()
    os.chdir(folder)
    try:
        with meshio.xdmf.TimeSeriesWriter("roll.xdmf") as writer:
            writer.write_points_cells(mesh_pos, mesh_cells(traj))
            for k, x in enumerate(np.asarray(traj["world_pos"], np.float64)):
                point_data = {"displacement": x - mesh_pos,
                              "node_type": np.asarray(traj["node_type"], np.int32)}
                for f in ("stress", "peeq"):
                    point_data[f] = traj[f][k, :, 0].astype(np.float64)
                point_data.update({f: v[k] for f, v in extra.items()})
                writer.write_data(k * dt, point_data=point_data)
    finally:
        os.chdir(old)
    return folder / "roll.xdmf"


def h5_datasets(path):
    with h5py.File(path, "r") as f:
        return {k: (f[k].dtype, f[k][()]) for k in f}


def test_pieces_write_meshio_s_file_byte_for_byte(tmp_path):
    """`TrajectoryWriter` appending frames 2 + 1 + rest, and `export_trajectory` at once, write
    the .xdmf meshio writes byte for byte and the same .h5 datasets (names, dtypes, values);
    after each piece the .xdmf is a whole document of exactly the frames appended."""
    traj = mixed_trajectory()
    count = np.arange(len(traj["world_pos"])) * 3
    ref = meshio_reference(tmp_path / "ref", traj, 0.5,
                           {"count": np.repeat(count[:, None].astype(np.float64),
                                               len(traj["mesh_pos"]), 1)})
    whole = export_trajectory(tmp_path / "whole" / "roll.xdmf", traj, dt=0.5,
                              frame_data={"count": count})
    cut = [0, 2, 3, len(count)]
    with TrajectoryWriter(tmp_path / "cut" / "roll.xdmf", traj, 0.5) as w:
        for a, b in zip(cut[:-1], cut[1:]):
            w.append(traj["world_pos"][a:b], {f: traj[f][a:b] for f in ("peeq", "stress")},
                     {"count": count[a:b]})
            with meshio.xdmf.TimeSeriesReader(w.path) as reader:
                assert reader.num_steps == b
    for got in (whole, tmp_path / "cut" / "roll.xdmf"):
        assert got.read_bytes() == ref.read_bytes()
        want, have = h5_datasets(ref.with_suffix(".h5")), h5_datasets(got.with_suffix(".h5"))
        assert list(have) == list(want)
        for k in want:
            assert have[k][0] == want[k][0], k
            np.testing.assert_array_equal(have[k][1], want[k][1])


def test_frames_go_to_an_hdf5_1_8_file(tmp_path):
    """The .h5 is HDF5 1.8's format (superblock version 2 at byte 8, the HDF5 file format
    specification): its groups index their links in a B-tree held by the bounded metadata cache.
    The default 1.6 format's symbol table grew a writer's memory with the datasets written (six
    per frame; docs/simulate.md), so a long rollout's memory grew with its step count."""
    traj = mixed_trajectory()
    with TrajectoryWriter(tmp_path / "roll.xdmf", traj, 0.5) as w:
        w.append(traj["world_pos"])
    head = (tmp_path / "roll.h5").read_bytes()[:9]
    assert head[:8] == b"\x89HDF\r\n\x1a\n"
    assert head[8] >= 2
    with meshio.xdmf.TimeSeriesReader(tmp_path / "roll.xdmf") as reader:
        reader.read_points_cells()
        assert reader.num_steps == len(traj["world_pos"])
        np.testing.assert_array_equal(reader.read_data(1)[1]["displacement"],
                                      traj["world_pos"][1] - traj["mesh_pos"])
