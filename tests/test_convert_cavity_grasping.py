"""Cavity Grasping converter: restricted unpickler (nothing runs), cells built on the rest shape
without new vertices (checked against the enclosed volume), grippers as kinematic surfaces."""

from __future__ import annotations

import os
import pickle

import numpy as np
import pytest

from data_tools.convert import safe_pickle
from data_tools.convert.__main__ import main
from data_tools.convert.cavity_grasping import convert_cavity_grasping, tetrahedralize_surface
from data_tools.convert.common import ConvertError
from maven_jax import data, meshgen
from maven_jax.mesh import boundary_facets


class MakesDirectory:
    """Pickles to a call of os.mkdir(path): proof of execution is the directory appearing."""

    def __init__(self, path):
        self.path = str(path)

    def __reduce__(self):
        return (os.mkdir, (self.path,))


def test_reduce_payload_is_refused_without_running(tmp_path):
    marker = tmp_path / "ran"
    payload = pickle.dumps([{"tissue_mesh_positions": np.zeros((2, 3)),
                             "x": MakesDirectory(marker)}])
    pickle.loads(payload)  # control: a plain unpickler does run it
    assert marker.is_dir()
    marker.rmdir()
    (tmp_path / "evil.pkl").write_bytes(payload)
    with pytest.raises(ConvertError, match=r"evil\.pkl: pickle: refused global .*mkdir"):
        safe_pickle.load(tmp_path / "evil.pkl")
    assert not marker.exists()


@pytest.mark.parametrize("protocol", [2, 4, 5])
def test_arrays_and_containers_load(tmp_path, protocol):
    obj = [{"a": np.arange(6, dtype=np.float32).reshape(2, 3), "b": np.float64(0.49),
            "c": (1, [2, 3], {4}), "d": np.array([1, 2], np.int64)}]
    (tmp_path / "ok.pkl").write_bytes(pickle.dumps(obj, protocol=protocol))
    got = safe_pickle.load(tmp_path / "ok.pkl")
    np.testing.assert_array_equal(got[0]["a"], obj[0]["a"])
    assert got[0]["a"].dtype == np.float32 and got[0]["b"] == 0.49 and got[0]["c"] == obj[0]["c"]
    np.testing.assert_array_equal(got[0]["d"], obj[0]["d"])


def cavity_surface(size=20.0):
    """Closed outward triangle surface of a square ring (3x3x1 blocks minus the centre one):
    non-convex, all 32 grid points on the surface, enclosed volume 8 blocks."""
    pts, tets = meshgen.tet_box((3, 3, 1), size=(3 * size, 3 * size, size))
    centre = pts[tets].mean(axis=1)
    ring = ~((np.abs(centre[:, 0] - 1.5 * size) < size / 2)
             & (np.abs(centre[:, 1] - 1.5 * size) < size / 2))
    tri = boundary_facets(tets[ring], None)[:, :3]
    return pts, tri.astype(np.int64), 8 * size ** 3


def jaw(x0):
    """A box jaw of 8 vertices and 12 outward triangles."""
    pts, tets = meshgen.tet_box((1, 1, 1), size=(5.0, 60.0, 20.0), origin=(x0, 0.0, 0.0))
    return pts, boundary_facets(tets, None)[:, :3].astype(np.int64)


def cg_dict(num_frames=6, seed=0):
    rng = np.random.default_rng(seed)
    pts, tri, _ = cavity_surface()
    motion = rng.normal(0, 0.1, (num_frames, *pts.shape))
    motion[0] = 0
    motion[:, pts[:, 2] == 0] = 0  # the bottom never moves
    tissue = (pts + motion).astype(np.float32)
    closing = np.linspace(0, 4, num_frames)[:, None, None] * [1, 0, 0]
    j1, t1 = jaw(-6.0)
    j2, t2 = jaw(61.0)
    return {"tissue_mesh_positions": tissue, "tissue_mesh_triangles": tri,
            "gripper_position_1": (j1 + closing).astype(np.float32), "gripper_triangles_1": t1,
            "gripper_position_2": (j2 - closing).astype(np.float32), "gripper_triangles_2": t2,
            "poisson_ratio": 0.49, "tissue_pcd_points": [rng.normal(size=(5, 3))]}


def test_tets_fill_the_surface_without_new_vertices():
    pts, tri, volume = cavity_surface()
    tets = tetrahedralize_surface(pts, tri, "test")
    assert tets.min() >= 0 and tets.max() < len(pts)
    x = pts[tets]
    e1, e2, e3 = x[:, 1] - x[:, 0], x[:, 2] - x[:, 0], x[:, 3] - x[:, 0]
    vol = np.einsum("ij,ij->i", np.cross(e1, e2), e3) / 6
    assert np.all(vol > 0)
    assert vol.sum() == pytest.approx(volume, rel=1e-9)
    assert {tuple(sorted(f[:3])) for f in boundary_facets(tets, None)} == {
        tuple(sorted(t)) for t in tri}


def test_convert_pickles(tmp_path):
    src = tmp_path / "cg"
    src.mkdir()
    train = [cg_dict(seed=s) for s in range(2)]
    (src / "cavity_grasping_dataset_train.pkl").write_bytes(pickle.dumps(train))
    (src / "cavity_grasping_dataset_eval.pkl").write_bytes(pickle.dumps([cg_dict(seed=5)]))
    ds = convert_cavity_grasping(src, tmp_path / "ds")
    assert set(ds.splits) == {"train", "valid"} and len(ds.split("train")) == 2
    assert ds.meta["source"]["params"]["poisson_ratio"]["train"] == [0.49, 0.49]
    traj, d = ds.split("train")[1], train[1]
    nt = d["tissue_mesh_positions"].shape[1]
    world = np.concatenate([d["tissue_mesh_positions"], d["gripper_position_1"],
                            d["gripper_position_2"]], axis=1)
    np.testing.assert_array_equal(traj["world_pos"], world)
    np.testing.assert_array_equal(traj["mesh_pos"], world[0])
    bottom = d["tissue_mesh_positions"][0, :, 2] == 0
    np.testing.assert_array_equal(traj["node_type"][:nt][bottom], data.NodeType.HANDLE)
    np.testing.assert_array_equal(traj["node_type"][:nt][~bottom], data.NodeType.NORMAL)
    assert np.all(traj["node_type"][nt:] == data.NodeType.OBSTACLE)
    want = np.concatenate([d["gripper_triangles_1"] + nt, d["gripper_triangles_2"] + nt + 8])
    np.testing.assert_array_equal(traj["obstacle_facets"][:, :3], want)
    assert len(traj["cells_tet"]) > 0 and traj["cells_tet"].max() < nt


def _refused(tmp_path, content, name="x_train.pkl"):
    src = tmp_path / "src"
    src.mkdir(exist_ok=True)
    (src / name).write_bytes(pickle.dumps(content))
    with pytest.raises(ConvertError) as err:
        convert_cavity_grasping(src, tmp_path / "out")
    msg = str(err.value)
    assert "\n" not in msg and name in msg
    return msg


def test_open_surface_is_refused(tmp_path):
    d = cg_dict()
    d["tissue_mesh_triangles"] = d["tissue_mesh_triangles"][1:]
    msg = _refused(tmp_path, [cg_dict(), d])
    assert "trajectory 1: tissue_mesh_triangles: surface is not closed" in msg


def test_missing_and_malformed_fields(tmp_path):
    d = cg_dict()
    del d["gripper_triangles_2"]
    assert "trajectory 0: field gripper_triangles_2: missing" in _refused(tmp_path, [d])
    d = cg_dict()
    d["tissue_mesh_positions"] = d["tissue_mesh_positions"][..., :2]
    assert "field tissue_mesh_positions: float32 [6, 32, 2]" in _refused(tmp_path, [d])
    assert "expected a list of trajectory dicts" in _refused(tmp_path, {"a": 1})
    d = cg_dict()
    frames = list(d["tissue_mesh_positions"])
    d["tissue_mesh_positions"] = frames[:2] + [frames[2][:-1]] + frames[3:]
    assert "tissue_mesh_positions: frames or rows of different sizes" in _refused(tmp_path, [d])
    d = cg_dict()
    d["tissue_mesh_positions"] = d["tissue_mesh_positions"][:0]
    d["gripper_position_1"] = d["gripper_position_1"][:0]
    assert "tissue_mesh_positions: empty series" in _refused(tmp_path, [d])


def test_cli_cavity_grasping(tmp_path):
    (tmp_path / "cg_test.pkl").write_bytes(pickle.dumps([cg_dict(seed=s) for s in range(3)]))
    code = main(["cavity_grasping", str(tmp_path / "cg_test.pkl"), "--out", str(tmp_path / "ds"),
                 "--max-trajectories", "2", "--num-frames", "3", "--no-static-handles"])
    assert code == 0
    ds = data.Dataset(tmp_path / "ds")
    traj = ds.split("train")[0]
    assert len(ds.split("train")) == 2 and traj["world_pos"].shape[0] == 3
    assert not np.any(traj["node_type"] == data.NodeType.HANDLE)
