"""Abaqus .inp + per-frame CSV converter: plain-text fixtures, label mapping with shuffled rows,
kinematic bodies by ELSET, exact round trip through XDMF export, bad-input errors."""

from __future__ import annotations

import meshio
import numpy as np
import pytest

from data_tools.convert.__main__ import main
from data_tools.convert.abaqus import convert_abaqus
from data_tools.convert.common import ConvertError
from data_tools.convert.series import KinematicSpec
from maven_jax import data
from maven_jax.io import export_trajectory

HEXES = {101: [1, 2, 5, 4, 7, 8, 11, 10], 102: [2, 3, 6, 5, 8, 9, 12, 11],
         103: [13, 14, 16, 15, 17, 18, 20, 19]}


def nodes():
    """Labels 1..12: two unit hexes side by side; 13..20: a unit hex (the punch) above them;
    50: an unused reference node (as Abaqus rigid bodies have)."""
    pts = {}
    for k, (z, y) in enumerate([(0, 0), (0, 1), (1, 0), (1, 1)]):
        for i in range(3):
            pts[1 + i + 3 * k] = (float(i), float(y), float(z))
    label = 13
    for z in (1.5, 2.5):
        for y in (0.0, 1.0):
            for x in (0.5, 1.5):
                pts[label] = (x, y, z)
                label += 1
    pts[50] = (9.0, 9.0, 9.0)
    return pts


def write_inp(folder, pts):
    folder.mkdir(parents=True, exist_ok=True)
    lines = ["*HEADING", "bar and punch", "*NODE"]
    lines += [f"{k}, {x!r}, {y!r}, {z!r}" for k, (x, y, z) in pts.items()]
    lines.append("*ELEMENT, TYPE=C3D8, ELSET=BAR")
    lines += [f"{e}, " + ", ".join(map(str, HEXES[e])) for e in (101, 102)]
    lines.append("*ELEMENT, TYPE=C3D8R, ELSET=PUNCH")
    lines.append("103, " + ", ".join(map(str, HEXES[103])))
    lines += ["*NSET, NSET=CLAMP", "1, 4, 7, 10", "*STEP", "*STATIC", "*END STEP"]
    (folder / "job.inp").write_text("\n".join(lines) + "\n")
    return folder / "job.inp"


def write_frames(folder, pts, num_frames=4, seed=0, drop=None, extra=None, columns=None):
    """Frame CSVs with shuffled rows: label, x, y, z (current), S_Mises, PEEQ."""
    rng = np.random.default_rng(seed)
    labels = np.array([k for k in pts if k != 50])
    rest = np.array([pts[k] for k in labels])
    frames = []
    for k in range(num_frames):
        x = (rest + rng.normal(0, 0.01, rest.shape)).astype(np.float32).astype(np.float64)
        s = rng.uniform(0, 250, len(labels)).astype(np.float32).astype(np.float64)
        p = rng.uniform(0, 0.02, len(labels)).astype(np.float32).astype(np.float64)
        frames.append({int(lab): (x[i], s[i], p[i]) for i, lab in enumerate(labels)})
        order = rng.permutation(len(labels))
        rows = [",".join([str(labels[i]), *(repr(float(v)) for v in (*x[i], s[i], p[i]))])
                for i in order if labels[i] != drop]
        if extra is not None:
            rows.append(f"{extra},0,0,0,0,0")
        header = columns or "Label,X,Y,Z,S_Mises,PEEQ"
        (folder / f"job_frame{k}.csv").write_text(header + "\n" + "\n".join(rows) + "\n")
    return frames


def test_inp_and_csv_round_trip_through_xdmf(tmp_path):
    pts = nodes()
    inp = write_inp(tmp_path / "job", pts)
    frames = write_frames(tmp_path / "job", pts, num_frames=11)
    ds = convert_abaqus([inp], tmp_path / "ds", stress="S_Mises", peeq="PEEQ",
                        kinematic=KinematicSpec(cell_sets=("PUNCH",), handle_sets=("CLAMP",)))
    traj = ds.split("train")[0]
    labels = [k for k in pts if k != 50]  # the unused reference node is dropped
    assert len(traj["mesh_pos"]) == len(labels)
    np.testing.assert_array_equal(traj["mesh_pos"], np.float32([pts[k] for k in labels]))
    index = {lab: i for i, lab in enumerate(labels)}
    np.testing.assert_array_equal(traj["cells_hex"], [[index[v] for v in HEXES[e]]
                                                      for e in (101, 102)])
    want_types = [data.NodeType.HANDLE if k in (1, 4, 7, 10) else
                  data.NodeType.OBSTACLE if k >= 13 else data.NodeType.NORMAL for k in labels]
    np.testing.assert_array_equal(traj["node_type"], want_types)
    # the punch hex is kinematic: its 6 faces are the obstacle facets, pointing outward
    facets = traj["obstacle_facets"]
    assert facets.shape == (6, 4)
    assert {tuple(sorted(f)) for f in facets} == {
        tuple(sorted(index[HEXES[103][i]] for i in face)) for face in
        ([0, 1, 2, 3], [4, 5, 6, 7], [0, 1, 5, 4], [1, 2, 6, 5], [2, 3, 7, 6], [3, 0, 4, 7])}
    x = traj["mesh_pos"][facets]
    normal = np.cross(x[:, 2] - x[:, 0], x[:, 3] - x[:, 1])
    outward = x.mean(axis=1) - np.float32([pts[k] for k in range(13, 21)]).mean(axis=0)
    assert np.all(np.einsum("ij,ij->i", normal, outward) > 0)

    xdmf = export_trajectory(tmp_path / "job.xdmf", traj)
    with meshio.xdmf.TimeSeriesReader(xdmf) as reader:
        points, _ = reader.read_points_cells()
        assert reader.num_steps == len(frames)
        for k, frame in enumerate(frames):
            _, pd, _ = reader.read_data(k)
            for lab, (pos, s, p) in frame.items():
                i = index[lab]
                np.testing.assert_array_equal((points[i] + pd["displacement"][i]).astype(
                    np.float32), pos.astype(np.float32))
                assert pd["stress"][i] == s and pd["peeq"][i] == p


def test_displacement_columns(tmp_path):
    pts = nodes()
    inp = write_inp(tmp_path / "job", pts)
    frames = write_frames(tmp_path / "job", pts, num_frames=3)
    ds = convert_abaqus([tmp_path / "job"], tmp_path / "ds", displacement=True,
                        kinematic=KinematicSpec(cell_sets=("PUNCH",)))
    traj = ds.split("train")[0]
    labels = [k for k in pts if k != 50]
    want = np.array([[pts[lab] + frames[k][lab][0] for lab in labels] for k in range(3)])
    np.testing.assert_array_equal(traj["world_pos"], want.astype(np.float32))
    assert inp.exists() and ds.fields == data.REQUIRED_FIELDS


def _error(tmp_path, **kw):
    with pytest.raises(ConvertError) as err:
        convert_abaqus([tmp_path / "job" / "job.inp"], tmp_path / "bad",
                       kinematic=KinematicSpec(cell_sets=("PUNCH",)), **kw)
    msg = str(err.value)
    assert "\n" not in msg
    return msg


@pytest.mark.parametrize(("case", "expect"), [
    ("unknown_label", "job_frame0.csv: label 77: not found in"),
    ("missing_label", "job_frame0.csv: label 5: missing"),
    ("missing_field", "job_frame0.csv: field S_Mises: missing"),
    ("bad_set", "job.inp: cell set DIE: not found"),
    ("no_frames", "job.inp: frames: empty series"),
])
def test_bad_abaqus_inputs(tmp_path, case, expect):
    pts = nodes()
    write_inp(tmp_path / "job", pts)
    if case != "no_frames":
        write_frames(tmp_path / "job", pts, num_frames=2,
                     drop=5 if case == "missing_label" else None,
                     extra=77 if case == "unknown_label" else None,
                     columns="Label,X,Y,Z,Mises,PEEQ" if case == "missing_field" else None)
    if case == "bad_set":
        with pytest.raises(ConvertError) as err:
            convert_abaqus([tmp_path / "job"], tmp_path / "bad",
                           kinematic=KinematicSpec(cell_sets=("DIE",)))
        assert expect in str(err.value)
        return
    assert expect in _error(tmp_path, stress="S_Mises")


def test_cli_abaqus(tmp_path):
    pts = nodes()
    write_inp(tmp_path / "job", pts)
    write_frames(tmp_path / "job", pts, num_frames=5)
    code = main(["abaqus", str(tmp_path / "job"), "--out", str(tmp_path / "ds"),
                 "--kinematic-elset", "PUNCH", "--clamp-nset", "CLAMP", "--stress", "S_Mises",
                 "--peeq", "PEEQ", "--dt", "0.1", "--stride", "2"])
    assert code == 0
    ds = data.Dataset(tmp_path / "ds")
    traj = ds.split("train")[0]
    assert ds.dt == pytest.approx(0.2) and traj["world_pos"].shape[0] == 3
    assert ds.fields == (*data.REQUIRED_FIELDS, "stress", "peeq")
    assert np.sum(traj["node_type"] == data.NodeType.HANDLE) == 4
