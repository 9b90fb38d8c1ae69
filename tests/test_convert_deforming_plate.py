"""Deforming Plate converter: TFRecord reading against the PyPI `tfrecord` writer, CRC checks,
actuator split, frame windows and bad-input errors."""

from __future__ import annotations

import json
import subprocess
import sys
from collections import Counter

import crc32c
import numpy as np
import pytest
from tfrecord.writer import TFRecordWriter

from data_tools.convert import deforming_plate, tfrecord
from data_tools.convert.__main__ import main
from data_tools.convert.common import ConvertError, FrameWindow
from maven_jax import data, meshgen

FIELDS = ("cells", "mesh_pos", "node_type", "world_pos", "stress")


def dp_meta(num_frames: int, dtype_style: str = "plain") -> dict:
    """A meta.json in the published Deforming Plate layout."""
    dt = (lambda d: f"<dtype: '{d}'>") if dtype_style == "tf" else (lambda d: d)
    return {
        "simulator": "comsol", "dt": 0, "collision_radius": 0.03,
        "features": {
            "cells": {"type": "static", "shape": [1, -1, 4], "dtype": dt("int32")},
            "mesh_pos": {"type": "static", "shape": [1, -1, 3], "dtype": dt("float32")},
            "node_type": {"type": "static", "shape": [1, -1, 1], "dtype": dt("int32")},
            "world_pos": {"type": "dynamic", "shape": [num_frames, -1, 3], "dtype": dt("float32")},
            "stress": {"type": "dynamic", "shape": [num_frames, -1, 1], "dtype": dt("float32")},
        },
        "field_names": list(FIELDS),
        "trajectory_length": num_frames,
    }


def plate_with_actuator(seed: int, num_frames: int = 5):
    """Plate: 3x2x1 Kuhn tet box (left face clamped); actuator: one Kuhn cube above it, moving
    down. Some plate tets are stored inverted, as a COMSOL export may have them."""
    rng = np.random.default_rng(seed)
    plate_pts, plate_tets = meshgen.tet_box((3, 2, 1), size=(3.0, 2.0, 1.0))
    act_pts, act_tets = meshgen.tet_box((1, 1, 1), size=(0.5, 0.5, 0.5), origin=(1.2, 0.7, 1.2))
    mesh_pos = np.concatenate([plate_pts, act_pts]).astype(np.float32)
    act_tets = act_tets + len(plate_pts)
    cells = np.concatenate([plate_tets, act_tets]).astype(np.int32)
    flip = rng.random(len(plate_tets)) < 0.3
    cells[: len(plate_tets)][flip] = cells[: len(plate_tets)][flip][:, [1, 0, 2, 3]]
    node_type = np.zeros(len(mesh_pos), np.int32)
    node_type[: len(plate_pts)][plate_pts[:, 0] == 0] = data.NodeType.HANDLE
    node_type[len(plate_pts):] = data.NodeType.OBSTACLE
    t = np.linspace(0, 1, num_frames, dtype=np.float32)[:, None, None]
    world = mesh_pos + 0.01 * rng.standard_normal((num_frames, *mesh_pos.shape)).astype(np.float32)
    world[:, len(plate_pts):] = mesh_pos[len(plate_pts):] - t * np.float32([0, 0, 0.2])
    stress = rng.uniform(0, 1e5, (num_frames, len(mesh_pos), 1)).astype(np.float32)
    return {"cells": cells[None], "mesh_pos": mesh_pos[None], "node_type": node_type[None, :, None],
            "world_pos": world, "stress": stress}, plate_tets, act_tets


def write_dp(folder, records, split="train", meta=None):
    """Write meta.json and `split`.tfrecord with the independent `tfrecord` package writer."""
    folder.mkdir(parents=True, exist_ok=True)
    meta = meta or dp_meta(records[0]["world_pos"].shape[0])
    (folder / "meta.json").write_text(json.dumps(meta))
    writer = TFRecordWriter(str(folder / f"{split}.tfrecord"))
    for rec in records:
        writer.write({k: (v.tobytes(), "byte") for k, v in rec.items()})
    writer.close()
    return folder / f"{split}.tfrecord"


def test_crc32c_matches_reference_implementation():
    assert tfrecord.crc32c(b"123456789") == 0xE3069283  # the standard CRC-32C check value
    rng = np.random.default_rng(0)
    for n in (0, 3, 4095, 4096, 5000, 70001):
        buf = rng.integers(0, 256, n, dtype=np.uint8).tobytes()
        assert tfrecord.crc32c(buf) == crc32c.crc32c(buf)
        assert tfrecord.masked_crc32c(buf).to_bytes(4, "little") == TFRecordWriter.masked_crc(buf)


@pytest.mark.parametrize("dtype_style", ["plain", "tf"])
def test_tfrecord_read_back_bit_exact(tmp_path, dtype_style):
    records = [plate_with_actuator(seed)[0] for seed in range(3)]
    path = write_dp(tmp_path, records, meta=dp_meta(5, dtype_style))
    specs, _ = tfrecord.read_meta(tmp_path / "meta.json")
    assert specs["world_pos"].dtype == np.float32 and specs["cells"].dtype == np.int32
    assert tfrecord.count_records(path) == 3
    got = list(tfrecord.read_records(path))
    assert [k for k, _ in got] == [0, 1, 2]
    for (k, payload), rec in zip(got, records):
        arrays = tfrecord.decode_fields(payload, specs, f"record {k}")
        for name in FIELDS:
            assert arrays[name].dtype == rec[name].dtype
            assert arrays[name].tobytes() == rec[name].tobytes()
            assert arrays[name].shape == rec[name].shape


def _record_spans(path):
    """(start offset, payload length) of each record, parsed independently of the reader."""
    raw = path.read_bytes()
    spans, pos = [], 0
    while pos < len(raw):
        n = int.from_bytes(raw[pos:pos + 8], "little")
        spans.append((pos, n))
        pos += 16 + n
    return spans


@pytest.mark.parametrize(("where", "message"), [("payload", "payload CRC mismatch"),
                                                ("length", "length CRC mismatch")])
def test_corrupt_record_reports_its_index(tmp_path, where, message):
    records = [plate_with_actuator(seed)[0] for seed in range(3)]
    path = write_dp(tmp_path, records)
    raw = bytearray(path.read_bytes())
    start, length = _record_spans(path)[1]
    offset = start + 12 + length // 2 if where == "payload" else start + 1
    raw[offset] ^= 0x10
    path.write_bytes(bytes(raw))
    reader = tfrecord.count_records if where == "length" else lambda p: list(
        tfrecord.read_records(p))
    with pytest.raises(ConvertError, match=f"train.tfrecord: record 1: {message}"):
        reader(path)
    with pytest.raises(ConvertError, match=f"record 1: {message}"):
        deforming_plate.convert_deforming_plate(tmp_path, tmp_path / "out")
    assert not list((tmp_path / "out").glob("*.npz"))


def test_actuator_split_keeps_plate_cells_and_actuator_boundary(tmp_path):
    rec, plate_tets, act_tets = plate_with_actuator(0)
    write_dp(tmp_path / "src", [rec])
    ds = deforming_plate.convert_deforming_plate(tmp_path / "src", tmp_path / "out")
    assert ds.splits == ("train",) and "stress" in ds.fields
    traj = ds.split("train")[0]
    # Map converted vertices back to source vertices by position (all positions are distinct).
    src_pos = rec["mesh_pos"][0]
    back = np.array([np.flatnonzero(np.all(src_pos == p, axis=1))[0] for p in traj["mesh_pos"]])
    assert sorted(map(tuple, np.sort(back[traj["cells_tet"]], axis=1))) == sorted(
        map(tuple, np.sort(plate_tets, axis=1)))
    faces = Counter(tuple(sorted(t[list(f)])) for t in act_tets
                    for f in ((0, 1, 2), (0, 1, 3), (0, 2, 3), (1, 2, 3)))
    boundary = {f for f, n in faces.items() if n == 1}
    assert len(boundary) == 12  # a cube: 6 faces x 2 triangles
    facets = traj["obstacle_facets"]
    assert np.all(facets[:, 3] == -1)
    assert {tuple(sorted(back[f[:3]])) for f in facets} == boundary and len(facets) == 12
    x = traj["mesh_pos"]
    center = x[traj["node_type"] == data.NodeType.OBSTACLE].mean(axis=0)
    tri = x[facets[:, :3]]
    normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    assert np.all(np.einsum("ij,ij->i", normal, tri.mean(axis=1) - center) > 0)
    np.testing.assert_array_equal(traj["world_pos"], rec["world_pos"][:, back])
    np.testing.assert_array_equal(traj["stress"], rec["stress"][:, back])
    np.testing.assert_array_equal(traj["node_type"], rec["node_type"][0, back, 0])


def surface_actuator_record(extra_point=None, num_frames=4):
    """A record whose actuator is given by vertices only (in no cell): a 0.5 box's 8 corners,
    the centre of its top face and the midpoint of one edge (points inside flat faces)."""
    rec, plate_tets, _ = plate_with_actuator(1, num_frames)
    num_plate = int(plate_tets.max()) + 1
    lo, hi = np.float32([1.2, 0.7, 1.2]), np.float32([1.7, 1.2, 1.7])
    corners = [[(lo, hi)[i][0], (lo, hi)[j][1], (lo, hi)[k][2]]
               for i in (0, 1) for j in (0, 1) for k in (0, 1)]
    act = np.array([*corners, [(lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, hi[2]],
                    [lo[0], lo[1], (lo[2] + hi[2]) / 2], *([extra_point] if extra_point else [])],
                   np.float32)
    mesh_pos = np.concatenate([rec["mesh_pos"][0, :num_plate], act])
    node_type = np.zeros(len(mesh_pos), np.int32)
    node_type[:num_plate] = rec["node_type"][0, :num_plate, 0]
    node_type[num_plate:] = data.NodeType.OBSTACLE
    t = np.linspace(0, 1, num_frames, dtype=np.float32)[:, None, None]
    world = np.concatenate([rec["world_pos"][:, :num_plate], act - t * np.float32([0, 0, 0.2])],
                           axis=1)
    out = {"cells": plate_tets[None].astype(np.int32), "mesh_pos": mesh_pos[None],
           "node_type": node_type[None, :, None], "world_pos": world,
           "stress": np.zeros((num_frames, len(mesh_pos), 1), np.float32)}
    return out, num_plate, len(act)


def test_actuator_without_cells_is_refused_or_given_its_hull(tmp_path):
    rec, num_plate, num_act = surface_actuator_record()
    path = write_dp(tmp_path / "src", [rec])
    with pytest.raises(ConvertError) as err:
        deforming_plate.convert_deforming_plate(tmp_path / "src", tmp_path / "out")
    assert str(err.value) == (f"{path}: record 0: actuator: 10 of its 10 vertices (node type 1) "
                              f"are in no cell, so the record gives no actuator surface; pass "
                              f"--actuator-hull to use their convex hull (a convex actuator)")
    ds = deforming_plate.convert_deforming_plate(tmp_path / "src", tmp_path / "hull",
                                                 actuator_hull=True)
    traj = ds.split("train")[0]
    np.testing.assert_array_equal(traj["world_pos"], rec["world_pos"])  # no vertex dropped
    assert np.sum(traj["node_type"] == data.NodeType.OBSTACLE) == num_act
    facets = traj["obstacle_facets"]
    assert np.all(facets[:, 3] == -1) and set(facets[:, :3].ravel()) == set(
        range(num_plate, num_plate + num_act))
    edges = Counter(tuple(sorted(e)) for f in facets[:, :3].tolist()
                    for e in ((f[0], f[1]), (f[1], f[2]), (f[2], f[0])))
    assert set(edges.values()) == {2}  # closed
    x = traj["mesh_pos"].astype(np.float64)[facets[:, :3]]
    signed = np.einsum("ij,ij->i", x[:, 0], np.cross(x[:, 1], x[:, 2])).sum() / 6
    assert signed == pytest.approx(0.5 ** 3, rel=1e-5)  # outward, and the box's volume
    np.testing.assert_array_equal(traj["cells_tet"], rec["cells"][0])

    rec, *_ = surface_actuator_record(extra_point=[1.45, 0.95, 1.45])  # a point inside
    write_dp(tmp_path / "src2", [rec])
    with pytest.raises(ConvertError, match=r"record 0: actuator: 1 actuator vertices lie inside "
                                           r"the convex hull of the others"):
        deforming_plate.convert_deforming_plate(tmp_path / "src2", tmp_path / "out2",
                                                actuator_hull=True)


def test_frame_window_and_max_trajectories(tmp_path):
    records = [plate_with_actuator(seed, num_frames=9)[0] for seed in range(3)]
    write_dp(tmp_path / "src", records, split="valid")
    ds = deforming_plate.convert_deforming_plate(
        tmp_path / "src", tmp_path / "out", max_trajectories=2,
        window=FrameWindow(start=1, count=3, stride=2))
    split = ds.split("valid")
    assert len(split) == 2
    traj = split[1]
    keep_first = records[1]["world_pos"][[1, 3, 5]]
    assert traj["world_pos"].shape[0] == 3
    # each converted vertex's trajectory is one of the source vertices' (frames 1, 3, 5)
    for v in range(0, traj["world_pos"].shape[1], 7):
        match = np.all(keep_first == traj["world_pos"][:, v][:, None], axis=(0, 2))
        assert match.any()
    assert ds.dt == 2.0


def _bad(tmp_path, mutate, meta_mutate=None):
    rec = plate_with_actuator(0)[0]
    mutate(rec)
    meta = dp_meta(5)
    if meta_mutate:
        meta_mutate(meta)
    write_dp(tmp_path / "src", [plate_with_actuator(1)[0], rec], meta=meta)
    with pytest.raises(ConvertError) as err:
        deforming_plate.convert_deforming_plate(tmp_path / "src", tmp_path / "out")
    msg = str(err.value)
    assert "\n" not in msg
    return msg


def test_missing_field_names_record_and_field(tmp_path):
    msg = _bad(tmp_path, lambda r: r.pop("stress"))
    assert "train.tfrecord: record 1: field stress: missing" in msg


def test_wrong_shape_names_field(tmp_path):
    def drop_vertex(r):
        r["world_pos"] = r["world_pos"][:, :-1].copy()
    msg = _bad(tmp_path, drop_vertex)
    assert "record 1: field world_pos" in msg


def test_cell_mixing_actuator_and_plate_is_refused(tmp_path):
    def mix(r):
        r["cells"][0, -1, 0] = 0  # an actuator tet now touches plate vertex 0
    msg = _bad(tmp_path, mix)
    assert "record 1" in msg and "mixes kinematic" in msg


def test_unknown_dtype_in_meta(tmp_path):
    msg = _bad(tmp_path, lambda r: None,
               lambda m: m["features"]["stress"].update(dtype="<dtype: 'complex64'>"))
    assert "meta.json: field stress: unknown dtype" in msg


def test_cli_converts_and_inspect_summarises(tmp_path):
    records = [plate_with_actuator(seed, num_frames=6)[0] for seed in range(3)]
    write_dp(tmp_path / "src", records[:2], split="train")
    write_dp(tmp_path / "src", records[2:], split="test")
    out = tmp_path / "ds"
    run = subprocess.run(
        [sys.executable, "-m", "data_tools.convert", "deforming_plate", str(tmp_path / "src"),
         "--out", str(out), "--num-frames", "4", "--per-shard", "1"],
        capture_output=True, text=True, timeout=120, check=False)
    assert run.returncode == 0, run.stderr
    assert "wrote" in run.stdout and "train: 2" in run.stdout
    summary = subprocess.run([sys.executable, "-m", "data_tools.inspect", str(out), "--json"],
                             capture_output=True, text=True, timeout=120, check=False)
    assert summary.returncode == 0, summary.stderr
    s = json.loads(summary.stdout)
    assert s["source"]["converter"] == "deforming_plate"
    assert s["splits"]["train"]["trajectories"] == 2 and s["splits"]["train"]["shards"] == 2
    assert s["splits"]["test"]["sizes"]["steps"] == [4, 4.0, 4]
    plate_vertices = int(np.sum(records[2]["node_type"][0, :, 0] != data.NodeType.OBSTACLE))
    assert s["splits"]["test"]["sizes"]["kinematic facets"][0] == 12
    assert s["splits"]["test"]["node_types"]["OBSTACLE"] == 8  # the actuator cube's corners
    assert s["splits"]["test"]["sizes"]["vertices"][0] == plate_vertices + 8
    again = subprocess.run(
        [sys.executable, "-m", "data_tools.convert", "deforming_plate", str(tmp_path / "src"),
         "--out", str(out)], capture_output=True, text=True, timeout=120, check=False)
    assert again.returncode == 1
    assert again.stderr.strip().count("\n") == 0 and "--overwrite" in again.stderr


def test_cli_actuator_hull(tmp_path, capsys):
    rec, num_plate, num_act = surface_actuator_record()
    write_dp(tmp_path / "src", [rec])
    assert main(["deforming_plate", str(tmp_path / "src"), "--out", str(tmp_path / "a")]) == 1
    err = [e for e in capsys.readouterr().err.splitlines() if e.startswith("error:")]
    assert len(err) == 1 and err[0].endswith("pass --actuator-hull to use their convex hull (a "
                                             "convex actuator)")
    assert main(["deforming_plate", str(tmp_path / "src"), "--out", str(tmp_path / "b"),
                 "--actuator-hull"]) == 0
    ds = data.Dataset(tmp_path / "b")
    assert ds.meta["source"]["params"]["actuator_hull"] is True
    assert np.sum(ds.split("train")[0]["node_type"] == data.NodeType.OBSTACLE) == num_act
