"""Generic solver-output converter: VTU series / .pvd / XDMF written with meshio round-trip exactly
through conversion, the dataset reader and XDMF export; bad inputs name file and item."""

from __future__ import annotations

import meshio
import numpy as np
import pytest

from data_tools.convert.__main__ import main
from data_tools.convert.common import FrameWindow
from data_tools.convert.series import FieldMap, KinematicSpec, convert_series
from maven_jax import data, meshgen
from maven_jax.io import export_trajectory

FIELDS = FieldMap(displacement="U", stress="S_Mises", peeq="PEEQ")


def solver_scene(num_frames=4, seed=0):
    """A 3x1x1 hex bar and a 1x1x1 tet block (deformable) plus a rigid quad plate below them
    (a surface over its own vertices). Displacements and fields per frame, float64 values that
    are exact in float32 so the dataset can hold them exactly."""
    rng = np.random.default_rng(seed)
    ph, hexes = meshgen.hex_box((3, 1, 1), size=(3.0, 1.0, 1.0))
    pt, tets = meshgen.tet_box((1, 1, 1), origin=(4.0, 0.0, 0.0))
    plate = np.array([[0, 0, -0.5], [5, 0, -0.5], [5, 1, -0.5], [0, 1, -0.5]], float)
    points = np.concatenate([ph, pt, plate])
    cells = [("hexahedron", hexes), ("tetra", tets + len(ph)),
             ("quad", np.arange(4)[None] + len(ph) + len(pt))]
    f32 = lambda a: a.astype(np.float32).astype(np.float64)
    u = f32(rng.normal(0, 0.02, (num_frames, len(points), 3)))
    u[:, -4:] = np.linspace(0, 0.25, num_frames)[:, None, None] * [0, 0, 1]
    u = f32(u)
    stress = f32(rng.uniform(0, 300, (num_frames, len(points))))
    peeq = f32(rng.uniform(0, 0.05, (num_frames, len(points))))
    node_type = np.zeros(len(points), np.int32)
    node_type[: len(ph)][ph[:, 0] == 0] = data.NodeType.HANDLE
    node_type[-4:] = data.NodeType.OBSTACLE
    return points, cells, u, stress, peeq, node_type


def write_vtu_series(folder, scene, pvd=False, deformed=False):
    points, cells, u, stress, peeq, node_type = scene
    folder.mkdir(parents=True, exist_ok=True)
    meshio.Mesh(points, cells, point_data={"node_type": node_type}).write(folder / "rest.vtu")
    frames = folder / "frames"
    frames.mkdir()
    for k in range(len(u)):
        pts = points + u[k] if deformed else points
        meshio.Mesh(pts, cells, point_data={"U": u[k], "S_Mises": stress[k], "PEEQ": peeq[k]}
                    ).write(frames / f"step_{k}.vtu")
    if pvd:
        items = "\n".join(f'<DataSet timestep="{0.25 * k}" file="frames/step_{k}.vtu"/>'
                          for k in range(len(u)))
        (folder / "run.pvd").write_text(f'<?xml version="1.0"?>\n<VTKFile type="Collection">'
                                        f"<Collection>\n{items}\n</Collection></VTKFile>\n")
        return folder / "run.pvd"
    return frames


def test_vtu_series_round_trip_through_xdmf(tmp_path):
    scene = solver_scene(num_frames=12)
    points, cells, u, stress, peeq, node_type = scene
    src = write_vtu_series(tmp_path / "run", scene)
    kin = KinematicSpec(node_type_field="node_type")
    ds = convert_series([src], tmp_path / "ds", rest=tmp_path / "run" / "rest.vtu",
                        fields=FIELDS, kinematic=kin, dt=0.5)
    assert ds.fields == (*data.REQUIRED_FIELDS, "stress", "peeq")
    traj = ds.split("train")[0]
    # no vertex is unused here, so indices are the source's
    np.testing.assert_array_equal(traj["mesh_pos"], points.astype(np.float32))
    np.testing.assert_array_equal(traj["world_pos"], (points + u).astype(np.float32))
    np.testing.assert_array_equal(traj["stress"][..., 0], stress.astype(np.float32))
    np.testing.assert_array_equal(traj["peeq"][..., 0], peeq.astype(np.float32))
    np.testing.assert_array_equal(traj["node_type"], node_type)
    np.testing.assert_array_equal(traj["cells_hex"], cells[0][1])
    np.testing.assert_array_equal(traj["obstacle_facets"], cells[2][1])

    xdmf = export_trajectory(tmp_path / "export" / "traj.xdmf", traj)
    again = convert_series([xdmf], tmp_path / "ds2",
                           fields=FieldMap("displacement", "stress", "peeq"), kinematic=kin)
    back = again.split("train")[0]
    assert back.keys() == traj.keys()
    for key in traj:
        np.testing.assert_array_equal(back[key], traj[key], err_msg=key)


def test_pvd_with_deformed_points_and_times(tmp_path):
    scene = solver_scene(num_frames=7)
    points, _, u, stress, _, _ = scene
    src = write_vtu_series(tmp_path / "run", scene, pvd=True, deformed=True)
    ds = convert_series([src, src], tmp_path / "ds", fields=FieldMap(stress="S_Mises"),
                        window=FrameWindow(start=1, stride=2),
                        splits={"train": 0.5, "test": 0.5})
    assert set(ds.splits) == {"train", "test"} and ds.dt == pytest.approx(0.5)
    assert ds.fields == (*data.REQUIRED_FIELDS, "stress")
    traj = ds.split("test")[0]
    # rest = first frame's points (no --rest given); frames 1, 3 and 5 kept
    np.testing.assert_array_equal(traj["mesh_pos"], (points + u[0]).astype(np.float32))
    np.testing.assert_array_equal(traj["world_pos"], (points + u[[1, 3, 5]]).astype(np.float32))
    np.testing.assert_array_equal(traj["stress"][..., 0], stress[[1, 3, 5]].astype(np.float32))
    # the rigid plate (a surface on vertices of no cell) became kinematic by construction
    assert np.all(traj["node_type"][-4:] == data.NodeType.OBSTACLE)


def _error(tmp_path, srcs, **kw):
    with pytest.raises(data.DatasetError) as err:  # ConvertError or io.MeshReadError
        convert_series(srcs, tmp_path / "bad", **kw)
    msg = str(err.value)
    assert "\n" not in msg
    return msg


def test_bad_series_inputs(tmp_path):
    scene = solver_scene(num_frames=3)
    src = write_vtu_series(tmp_path / "run", scene)
    rest = tmp_path / "run" / "rest.vtu"
    (tmp_path / "empty").mkdir()
    assert "empty: empty series" in _error(tmp_path, [tmp_path / "empty"], rest=rest)
    assert "nope: source: not found" in _error(tmp_path, [tmp_path / "nope"], rest=rest)
    msg = _error(tmp_path, [src], rest=rest, fields=FieldMap(displacement="U", stress="Mises"))
    assert "step_0.vtu: field Mises: missing" in msg
    msg = _error(tmp_path, [src], rest=rest, fields=FieldMap(displacement="S_Mises"))
    assert "step_0.vtu: field S_Mises: shape" in msg
    msg = _error(tmp_path, [src], rest=rest, kinematic=KinematicSpec(point_sets=("DIE",)))
    assert "rest.vtu: node set DIE: not found" in msg
    broken = tmp_path / "broken"
    broken.mkdir()
    (broken / "step_0.vtu").write_text("<VTKFile> truncated")
    msg = _error(tmp_path, [broken], rest=rest)
    assert f"{broken / 'step_0.vtu'}: cannot read mesh" in msg and "Error" not in msg
    points, cells, u, *_ = scene
    meshio.Mesh(points[:-1], cells[:2], point_data={"U": u[2][:-1]}).write(src / "step_2.vtu")
    msg = _error(tmp_path, [src], rest=rest, fields=FieldMap(displacement="U"))
    assert f"{src / 'step_2.vtu'}: {len(points) - 1} vertices, the rest mesh has {len(points)}" \
        in msg
    assert not (tmp_path / "bad" / data.META_NAME).exists()
    xdmf = export_trajectory(tmp_path / "x.xdmf", {
        "mesh_pos": points, "world_pos": points + u, "node_type": np.zeros(len(points))})
    assert "name its displacement field" in _error(tmp_path, [xdmf])


def test_cli_series_with_splits(tmp_path, capsys):
    scene = solver_scene(num_frames=3)
    src = write_vtu_series(tmp_path / "run", scene)
    rest = str(tmp_path / "run" / "rest.vtu")
    code = main(["series", str(src), str(src), str(src), "--rest", rest, "--out",
                 str(tmp_path / "ds"), "--displacement", "U", "--stress", "S_Mises",
                 "--node-type-field", "node_type", "--split", "train=2", "valid=1",
                 "--units", "length=mm", "stress=MPa", "--dt", "0.1"])
    assert code == 0
    ds = data.Dataset(tmp_path / "ds")
    assert len(ds.split("train")) == 2 and len(ds.split("valid")) == 1
    assert ds.meta["units"] == {"length": "mm", "stress": "MPa"}
    code = main(["series", str(src), "--rest", rest, "--out", str(tmp_path / "ds2"),
                 "--displacement", "U", "--stress", "nope"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 1 and err[-1].startswith("error: ") and "field nope: missing" in err[-1]
