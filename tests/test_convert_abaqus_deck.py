"""Abaqus decks as Abaqus/CAE writes them: parts instanced twice with a translation and a
rotation, `****` comments inside data blocks, `*INCLUDE` relative to the deck, and one-line
refusals naming the deck, the line and the keyword (or the source file, never the shard)."""

from __future__ import annotations

import numpy as np
import pytest

from data_tools.convert.__main__ import main
from data_tools.convert.abaqus import convert_abaqus
from data_tools.convert.common import ConvertError
from data_tools.convert.series import KinematicSpec
from maven_jax import data

# unit cube, Abaqus C3D8 order (bottom loop, then top loop)
CUBE = {1: (0, 0, 0), 2: (1, 0, 0), 3: (1, 1, 0), 4: (0, 1, 0),
        5: (0, 0, 1), 6: (1, 0, 1), 7: (1, 1, 1), 8: (0, 1, 1)}

CAE_DECK = """*Heading
** Job name: Job-1 Model name: Model-1
*Preprint, echo=NO, model=NO, history=NO, contact=NO
**
** PARTS
**
*Part, name=Block
*Node
{nodes}
*Element, type=C3D8R
1, 1, 2, 3, 4, 5, 6, 7, 8
*Nset, nset=Bottom, generate
 1,  4,  1
*Elset, elset=All
 1,
** Section: Section-1
*Solid Section, elset=All, material=Steel
,
*End Part
**
** ASSEMBLY
**
*Assembly, name=Assembly
**
*Instance, name=Block-1, part=Block
*End Instance
**
*Instance, name=Block-2, part=Block
          2.,           0.,           0.
          2.,           0.,           0.,           2.,           0.,           1.,         90.
*End Instance
**
*Nset, nset=Clamp, instance=Block-1
 1, 4, 5, 8
*Elset, elset=Punch
 Block-2.All
*End Assembly
**
** MATERIALS
**
*Material, name=Steel
*Elastic
210000., 0.3
*Step, name=Step-1, nlgeom=YES
*Static
0.1, 1., 1e-05, 0.1
*End Step
"""


def cae_nodes() -> str:
    return "\n".join(f"{k:7d}, {x:12.1f}, {y:12.1f}, {z:12.1f}" for k, (x, y, z) in CUBE.items())


def block2(x, y, z):
    """Block-2 by hand: translate by (2,0,0), then 90 degrees about the z axis through (2,0,0)."""
    return 2.0 - y, float(x), float(z)


def write_csv(path, rows, header="Node Label,X,Y,Z"):
    path.write_text(header + "\n" + "\n".join(",".join(map(str, r)) for r in rows) + "\n")


def test_instances_are_placed_with_translation_then_rotation(tmp_path):
    job = tmp_path / "job"
    job.mkdir()
    (job / "job.inp").write_text(CAE_DECK.format(nodes=cae_nodes()))
    want = {f"BLOCK-1.{k}": tuple(map(float, p)) for k, p in CUBE.items()}
    want.update({f"BLOCK-2.{k}": block2(*p) for k, p in CUBE.items()})
    for f in range(3):  # frame 0 = rest; Block-1 sags, Block-2 (the punch) moves down
        rows = [(key, x, y, z - 0.01 * f * (key.startswith("BLOCK-2") or z > 0))
                for key, (x, y, z) in want.items()]
        write_csv(job / f"job_frame{f}.csv", rows[::-1])
    ds = convert_abaqus([job], tmp_path / "ds",
                        kinematic=KinematicSpec(cell_sets=("Punch",), handle_sets=("Clamp",)))
    traj = ds.split("train")[0]
    rest = np.array(list(want.values()), np.float32)
    np.testing.assert_allclose(traj["mesh_pos"], rest, atol=1e-7)  # cos(90 deg) round-off
    np.testing.assert_allclose(traj["world_pos"][0], rest, atol=1e-7)  # frame 0 on the rest mesh
    assert traj["world_pos"][2, 15, 2] == np.float32(1.0 - 0.02)  # Block-2 node 8: z=1 -> 0.98
    np.testing.assert_array_equal(traj["cells_hex"], [np.arange(8)])
    types = np.full(16, data.NodeType.NORMAL)
    types[[0, 3, 4, 7]] = data.NodeType.HANDLE
    types[8:] = data.NodeType.OBSTACLE
    np.testing.assert_array_equal(traj["node_type"], types)
    assert traj["obstacle_facets"].shape == (6, 4) and traj["obstacle_facets"].min() == 8


def test_plain_labels_with_two_instances_are_refused(tmp_path):
    job = tmp_path / "job"
    job.mkdir()
    (job / "job.inp").write_text(CAE_DECK.format(nodes=cae_nodes()))
    write_csv(job / "job_1.csv", [(k, *CUBE[k]) for k in CUBE])
    with pytest.raises(ConvertError) as err:
        convert_abaqus([job], tmp_path / "bad")
    assert str(err.value) == (f"{job / 'job_1.csv'}: label 1: ambiguous in {job / 'job.inp'} "
                              f"(nodes Block-1.1, Block-2.1); write labels as INSTANCE.LABEL")


def flat_deck_with_include(folder):
    """A flat deck whose nodes come from an *INCLUDE in a sub-folder, with `****` comment lines
    inside the *NODE block (legal Abaqus), and sets in the main file."""
    (folder / "mesh").mkdir(parents=True)
    lines = ["*NODE"]
    for k, (x, y, z) in CUBE.items():
        lines.append(f"{k}, {x}., {y}., {z}.")
        if k == 4:
            lines.append("**** top layer")
    (folder / "mesh" / "nodes.inc").write_text("\n".join(lines) + "\n")
    deck = ("*HEADING\ncube\n*INCLUDE, INPUT=mesh/nodes.inc\n*ELEMENT, TYPE=C3D8, ELSET=CUBE\n"
            "1, 1, 2, 3, 4,\n   5, 6, 7, 8\n*NSET, NSET=BASE\n1, 2, 3, 4\n*STEP\n*STATIC\n"
            "*END STEP\n")
    (folder / "cube.inp").write_text(deck)
    return folder / "cube.inp"


def test_comments_inside_node_blocks_and_relative_include(tmp_path, monkeypatch):
    inp = flat_deck_with_include(tmp_path / "job")
    for f in range(3):
        write_csv(inp.parent / f"cube_{f}.csv", [(k, x, y, z + 0.5 * f)
                                                 for k, (x, y, z) in CUBE.items()])
    monkeypatch.chdir(tmp_path)  # the include resolves against the deck, not the cwd
    ds = convert_abaqus([inp], tmp_path / "ds", kinematic=KinematicSpec(handle_sets=("BASE",)))
    traj = ds.split("train")[0]
    np.testing.assert_array_equal(traj["mesh_pos"], np.float32(list(CUBE.values())))
    np.testing.assert_array_equal(traj["world_pos"][1], traj["mesh_pos"] + [0, 0, 0.5])
    np.testing.assert_array_equal(traj["cells_hex"], [np.arange(8)])
    assert np.sum(traj["node_type"] == data.NodeType.HANDLE) == 4


def _line_of(path, text):
    return path.read_text().splitlines().index(text) + 1


@pytest.mark.parametrize(("old", "new", "expect"), [
    ("*ELEMENT, TYPE=C3D8, ELSET=CUBE", "*ELEMENT, TYPE=C3D20, ELSET=CUBE",
     "*ELEMENT: element type C3D20 not supported"),
    ("   5, 6, 7, 8", "   5, 6, 7, 99", "*ELEMENT: element 1: node 99 is not defined"),
    ("*NSET, NSET=BASE\n1, 2, 3, 4", "*NSET, NSET=BASE\n1, 2, 3, TOP",
     "*NSET: node set TOP is not defined"),
    ("*INCLUDE, INPUT=mesh/nodes.inc", "*INCLUDE, INPUT=nodes.inc",
     "*INCLUDE: file 'nodes.inc' not found"),
    ("*NSET, NSET=BASE", "*NMAP, NSET=BASE, TYPE=SCALE",
     "*NMAP: not supported (generates or moves nodes/elements)"),
])
def test_deck_errors_name_deck_line_and_keyword(tmp_path, capsys, old, new, expect):
    inp = flat_deck_with_include(tmp_path / "job")
    inp.write_text(inp.read_text().replace(old, new))
    write_csv(inp.parent / "cube_1.csv", [(k, *CUBE[k]) for k in CUBE])
    line = _line_of(inp, new.splitlines()[-1]) if "node 99" not in expect else _line_of(
        inp, "*ELEMENT, TYPE=C3D8, ELSET=CUBE")
    assert main(["abaqus", str(inp), "--out", str(tmp_path / "ds")]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    errors = [e for e in err if e.startswith("error:")]
    assert len(errors) == 1 and err[-1].startswith(f"error: {inp}: line {line}: {expect}")


def test_bad_number_in_included_file_and_refusal_names_the_source(tmp_path):
    inp = flat_deck_with_include(tmp_path / "job")
    inc = inp.parent / "mesh" / "nodes.inc"
    inc.write_text(inc.read_text().replace("3, 1., 1., 0.", "3, 1., one, 0."))
    write_csv(inp.parent / "cube_1.csv", [(k, *CUBE[k]) for k in CUBE])
    with pytest.raises(ConvertError, match=r"cube\.inp: line 4 \(in nodes\.inc, included\): "
                                           r"\*NODE: not a number in '3, 1\., one, 0\.'"):
        convert_abaqus([inp], tmp_path / "ds")
    inp = flat_deck_with_include(tmp_path / "job2")
    for f in range(3):
        write_csv(inp.parent / f"cube_{f}.csv", [(k, x, y, "nan" if k == 7 and f == 1 else z)
                                                 for k, (x, y, z) in CUBE.items()])
    with pytest.raises(data.DatasetError) as err:
        convert_abaqus([inp], tmp_path / "ds2")
    msg = str(err.value)
    assert msg.startswith(f"{inp}: field world_pos: 1 non-finite") and ".npz" not in msg


def test_one_instance_with_a_reference_point_labelled_like_a_node(tmp_path):
    """Abaqus/CAE numbers assembly reference points from 1, like the part's nodes."""
    deck = CAE_DECK.format(nodes=cae_nodes())
    start, end = deck.index("*Instance, name=Block-2"), deck.index("*End Assembly")
    deck = deck[:start] + "*Node\n      1,           5.,           5.,           5.\n" + deck[end:]
    job = tmp_path / "job"
    job.mkdir()
    (job / "job.inp").write_text(deck)
    for f in range(3):
        rows = [("Block-1.1" if k == 1 else k, x, y, z + 0.1 * f) for k, (x, y, z) in CUBE.items()]
        write_csv(job / f"job_{f}.csv", rows)
    traj = convert_abaqus([job], tmp_path / "ds").split("train")[0]
    np.testing.assert_array_equal(traj["world_pos"][2], np.float32(list(CUBE.values())) +
                                  np.float32([0, 0, 0.2]))  # the reference point is dropped
    write_csv(job / "job_1.csv", [(k, *CUBE[k]) for k in CUBE])
    with pytest.raises(ConvertError, match=r"job_1\.csv: label 1: ambiguous in .*job\.inp "
                                           r"\(nodes Block-1\.1, 1\)"):
        convert_abaqus([job], tmp_path / "bad")


def test_a_flat_deck_written_by_flat_deck_reads_back(tmp_path):
    """`flat_deck` (the example scenes' writer) against the reader: the same points (to the
    printed digits), cells and node sets, labels 1-based, a set longer than one 16-label line."""
    from data_tools.convert.inp import flat_deck, read_deck
    from maven_jax.meshgen import tet_box

    pts, tets = tet_box((4, 4, 1), (1.0, 2.0, 0.5))
    low = np.flatnonzero(pts[:, 2] == 0.0)
    assert len(low) > 16
    path = tmp_path / "part.inp"
    path.write_text(flat_deck(pts, tets, "C3D4", "PART", {"LOW": low, "ONE": np.array([3])},
                              "a part", number=repr))
    mesh = read_deck(path).mesh
    np.testing.assert_array_equal(mesh["mesh_pos"], pts)
    np.testing.assert_array_equal(mesh["cells_tet"], tets)
    assert path.read_text().splitlines()[:3] == ["*HEADING", "a part", "*NODE"]
    np.testing.assert_array_equal(np.sort(mesh["point_sets"]["LOW"]), low)
    np.testing.assert_array_equal(mesh["point_sets"]["ONE"], [3])
