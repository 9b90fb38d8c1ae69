"""experiments.simulate, scene_file and shipped: a user's own part (Gmsh .msh with physical
groups, VTU with point fields, an Abaqus deck with node sets) and tool motion rolled out with the
tiny trained run; kinematic vertices on their prescribed path in the XDMF; refusals in one line
(units, node sets, element types); `--from DATA:test:0` past the stored end agrees with
evaluation's rollout; a packed run restores to the same parameters through the verified
checkpoint path."""

from __future__ import annotations

import json
import subprocess
import sys
import tracemalloc

import h5py
import jax
import meshio
import numpy as np
import pytest
from conftest import ROOT, train_env
from scipy.spatial.transform import Rotation

from experiments import evaluate, ood, rollouts, scene_file, shipped
from experiments import simulate as sim_mod
from experiments.checkpoint import CheckpointError
from experiments.layout import RunError
from maven_jax.data import DatasetError
from maven_jax.meshgen import hex_box, tet_box

LENGTH, WIDTH, THICK = 60.0, 12.0, 2.0  # mm, the tiny mbd bar
STEPS = 6
CLAMP_STEP = np.array([0.05, 0.0, -0.02])  # mm per step
CLAMP_TURN = 0.2  # degrees per step about +y


def bar():
    """(points [V,3], hexes): 12 x 2 x 2 hex8 cells; ids of the x = 0 and x = L end vertices."""
    pts, hexes = hex_box((12, 2, 2), (LENGTH, WIDTH, THICK))
    return pts, hexes, np.flatnonzero(pts[:, 0] < 1e-9), np.flatnonzero(pts[:, 0] > LENGTH - 1e-9)


def die():
    """A flat kinematic plate 0.2 mm under the bar: 4 x 2 quads."""
    pts, _ = hex_box((4, 2, 1), (80.0, 20.0, 1.0), (-10.0, -4.0, -1.2))
    top = np.flatnonzero(pts[:, 2] > -0.21)
    grid = np.arange(len(top)).reshape(5, 3)
    quads = np.stack([grid[:-1, :-1], grid[1:, :-1], grid[1:, 1:], grid[:-1, 1:]], -1)
    return pts[top], quads.reshape(-1, 4)


def die_path(points, frames):
    """[F,P,3] per-frame die positions (it sinks 0.01 mm a frame)."""
    return points[None] - 0.01 * np.arange(frames)[:, None, None] * np.array([0, 0, 1.0])


def clamp_path(rest, frames):
    """[F,n,3] the clamp's rigid motion, written out independently of the code under test:
    turn k * CLAMP_TURN degrees about +y through the rest centroid, then translate k steps."""
    out, c = [], rest.mean(0)
    for k in range(frames):
        a = np.deg2rad(k * CLAMP_TURN)
        rot = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
        out.append((rest - c) @ rot.T + c + k * CLAMP_STEP)
    return np.stack(out)


def end_quads(pts, ids):
    """Quads of an end face (a 3 x 3 vertex grid in y, z) as vertex ids."""
    order = ids[np.lexsort((pts[ids, 2], pts[ids, 1]))].reshape(3, 3)
    return np.stack([order[:-1, :-1], order[1:, :-1], order[1:, 1:], order[:-1, 1:]],
                    -1).reshape(-1, 4)


def write_part(folder, fmt, scale=1.0, shift=(0.0, 0.0, 0.0), order=None):
    """The bar in `fmt` (msh: Gmsh 2.2 physical groups; vtu: point fields; inp: an Abaqus deck
    with *NSET, its *NODE lines the bar's vertices `order` [V] in turn, renumbered 1..V), moved
    by `shift`; returns the scene's handle selectors."""
    pts, hexes, fixed, clamp = bar()
    pts = scale * pts + np.asarray(shift)
    if fmt == "msh":
        quads = [end_quads(pts / scale, fixed), end_quads(pts / scale, clamp)]
        mesh = meshio.Mesh(pts, [("hexahedron", hexes), ("quad", quads[0]), ("quad", quads[1])],
                           cell_data={"gmsh:physical": [np.full(len(hexes), 1), np.full(4, 2),
                                                        np.full(4, 3)],
                                      "gmsh:geometrical": [np.full(len(hexes), 1),
                                                           np.full(4, 2), np.full(4, 3)]},
                           field_data={"BAR": np.array([1, 3]), "FIXED": np.array([2, 2]),
                                       "CLAMP": np.array([3, 2])})
        meshio.write(folder / "bar.msh", mesh, file_format="gmsh22", binary=False)
        return "bar.msh", [{"set": "FIXED"}, {"set": "CLAMP"}]
    if fmt == "vtu":
        flags = {name: np.isin(np.arange(len(pts)), ids).astype(np.int32)
                 for name, ids in (("fixed", fixed), ("clamp", clamp))}
        meshio.write(folder / "bar.vtu", meshio.Mesh(pts, [("hexahedron", hexes)],
                                                      point_data=flags))
        return "bar.vtu", [{"field": "fixed"}, {"field": "clamp"}]
    order = np.arange(len(pts)) if order is None else np.asarray(order)
    node_id = np.empty(len(pts), int)
    node_id[order] = np.arange(1, len(pts) + 1)
    lines = ["*HEADING", "bar", "*NODE"]
    lines += [f"{node_id[i]}, {x:.12g}, {y:.12g}, {z:.12g}" for i, (x, y, z) in
              zip(order, pts[order])]
    lines.append("*ELEMENT, TYPE=C3D8R, ELSET=BAR")
    lines += [f"{i + 1}, " + ", ".join(str(node_id[v]) for v in h) for i, h in enumerate(hexes)]
    for name, ids in (("Fixed", fixed), ("Clamp", clamp)):
        lines += [f"*NSET, NSET={name}", ", ".join(str(node_id[v]) for v in ids)]
    lines += ["*STEP", "*STATIC", "*END STEP"]
    (folder / "bar.inp").write_text("\n".join(lines) + "\n")
    return "bar.inp", [{"set": "FIXED"}, {"set": "CLAMP"}]


def write_scene(folder, fmt, unit="mm", scale=1.0, shift=(0.0, 0.0, 0.0), order=None):
    """Bar + die files, the die's per-frame positions (npz) and scene.json (`shift`, `order`:
    `write_part`)."""
    folder.mkdir(parents=True, exist_ok=True)
    mesh, (fixed, clamp) = write_part(folder, fmt, scale, shift, order)
    pts, quads = die()
    meshio.write(folder / "die.vtu", meshio.Mesh(scale * pts + shift, [("quad", quads)]))
    np.savez(folder / "die.npz", positions=scale * die_path(pts, STEPS + 2) + shift)
    scene = {
        "units": {"length": unit},
        "part": {"mesh": mesh, "handles": [
            {**fixed, "motion": "fixed"},
            {**clamp, "motion": {"translation_per_step": (scale * CLAMP_STEP).tolist(),
                                 "rotation_per_step": [0.0, CLAMP_TURN, 0.0]}}]},
        "bodies": [{"name": "die", "mesh": "die.vtu", "motion": {"positions": "die.npz"}}],
    }
    (folder / "scene.json").write_text(json.dumps(scene))
    return folder / "scene.json"


@pytest.fixture(scope="module")
def run(reference):
    return shipped.open_run(reference["run"])


def read_xdmf(path):
    """(rest points, [F,V,3] positions, {field: [F,V]}) of an XDMF time series."""
    with meshio.xdmf.TimeSeriesReader(path) as reader:
        points, _ = reader.read_points_cells()
        frames = [reader.read_data(k)[1] for k in range(reader.num_steps)]
    pos = np.stack([points + f["displacement"] for f in frames])
    return points, pos, {k: np.stack([f[k] for f in frames]) for k in frames[0]}


@pytest.mark.parametrize("fmt", ["msh", "vtu", "inp"])
def test_scene_files_roll_out_with_kinematics_on_their_path(run, tmp_path, fmt):
    scene = write_scene(tmp_path / fmt, fmt)
    inp = scene_file.load_scene(scene, run)
    res = sim_mod.simulate(run, inp, progress=False)
    summary = sim_mod.write_output(tmp_path / "out", run, inp, res)
    points, pos, fields = read_xdmf(tmp_path / "out" / "rollout.xdmf")
    assert len(pos) == STEPS + 2 == summary["frames_written"]
    assert summary["steps"] == STEPS and summary["first_nonfinite_step"] is None
    assert all(np.isfinite(v).all() for v in fields.values())
    np.testing.assert_allclose(fields["position"], pos)
    pts, _, fixed, clamp = bar()
    # the deformable vertices come first, in the file's order; the die after them
    np.testing.assert_allclose(points[:len(pts)], pts, atol=1e-5)
    np.testing.assert_allclose(pos[:, fixed], np.repeat(pts[None, fixed], STEPS + 2, 0), atol=1e-5)
    np.testing.assert_allclose(pos[:, clamp], clamp_path(pts[clamp], STEPS + 2), atol=1e-5)
    np.testing.assert_allclose(pos[:, len(pts):], die_path(die()[0], STEPS + 2), atol=1e-5)
    normal = np.setdiff1d(np.arange(len(pts)), np.concatenate([fixed, clamp]))
    assert np.abs(pos[-1, normal] - pts[normal]).max() > 1e-4  # the model moved the bar
    np.testing.assert_array_equal(fields["step_contacts"][2:, 0], res.num_contacts)
    assert {"stress", "peeq"} <= set(fields)
    assert any("initial stress, peeq = 0" in n for n in summary["notes"])


def test_scene_in_metres_is_converted_and_gives_the_same_rollout(run, tmp_path):
    mm = scene_file.load_scene(write_scene(tmp_path / "mm", "inp"), run)
    m = scene_file.load_scene(write_scene(tmp_path / "m", "inp", "m", 1e-3), run)
    assert m.length_factor == pytest.approx(1e3)
    assert any("converted from m to the run's mm" in n for n in m.notes)
    np.testing.assert_allclose(m.state.pos, mm.state.pos, rtol=1e-6, atol=1e-5)
    np.testing.assert_allclose(m.kinematic_positions, mm.kinematic_positions, atol=1e-5)
    res = sim_mod.simulate(run, m, progress=False)
    sim_mod.write_output(tmp_path / "out", run, m, res)
    ref = sim_mod.simulate(run, mm, progress=False)
    _, pos, _ = read_xdmf(tmp_path / "out" / "rollout.xdmf")
    np.testing.assert_allclose(pos[2:], 1e-3 * ref.pos, atol=1e-8)  # written back in metres


@pytest.mark.parametrize("shift, renumber", [((1e3, -5e2, 2.5e2), False),
                                             ((1e4, -5e3, 2.5e3), False),
                                             ((0.0, 0.0, 0.0), True)])
def test_a_moved_or_renumbered_part_gives_the_same_rollout(run, tmp_path, shift, renumber):
    """The same bar 1 m or 10 m from the origin, or with its *NODE lines shuffled, rolls out as
    the bar at the origin with the file's numbering (an FE solver's answer depends on
    neither). The product's bound is 0.01 mm RMSE; the float64 centring and the canonical
    vertex order make it float64 round-off of the shift (1e-12 mm), and 1e-8 catches a lost
    canonical order (9e-7 mm here in 6 steps; 0.02 mm with the shipped mbd model on
    experiments/examples/bend over 98 steps)."""
    ref = sim_mod.simulate(
        run, scene_file.load_scene(write_scene(tmp_path / "ref", "inp"), run), progress=False)
    n = len(bar()[0])
    order = np.random.default_rng(0).permutation(n) if renumber else np.arange(n)
    inp = scene_file.load_scene(
        write_scene(tmp_path / "other", "inp", shift=shift, order=order), run)
    pos = sim_mod.simulate(run, inp, progress=False).pos - np.asarray(shift)
    want = np.concatenate([ref.pos[:, order], ref.pos[:, n:]], axis=1)  # file k: bar vertex
    rmse = np.sqrt(np.mean(np.sum((pos - want) ** 2, -1)))              # order[k], then the die
    assert rmse <= 1e-8, rmse
    assert np.abs(ref.pos[-1] - ref.pos[0]).max() > 1e-3  # the model moved the bar


def one_line_refusal(run, scene, match):
    with pytest.raises(DatasetError) as e:
        scene_file.load_scene(scene, run)
    text = str(e.value)
    assert "\n" not in text and str(scene) in text and match in text, text
    return text


def test_metres_labelled_mm_unknown_units_missing_set_and_tets_are_refused(run, tmp_path):
    wrong = write_scene(tmp_path / "wrong", "inp", "mm", 1e-3)  # metre coordinates, said mm
    text = one_line_refusal(run, wrong, "bounding-box diagonal")
    assert "check units.length" in text
    one_line_refusal(run, write_scene(tmp_path / "odd", "vtu", "furlong"), "units.length")
    missing = write_scene(tmp_path / "missing", "inp")
    scene = json.loads(missing.read_text())
    scene["part"]["handles"][1]["set"] = "CLAMPS"
    missing.write_text(json.dumps(scene))
    assert "node set CLAMPS not found (have: BAR, Clamp, Fixed)" in one_line_refusal(
        run, missing, "part.handles[1].set")
    # a mixed tet4 + hex8 part: read, then refused, the run having seen hex8 only
    mixed = write_scene(tmp_path / "mixed", "vtu")
    pts, hexes, _, _ = bar()
    tpts, tets = tet_box((1, 1, 1), (5.0, 5.0, 2.0), (0.0, 20.0, 0.0))
    meshio.write(mixed.parent / "bar.vtu", meshio.Mesh(
        np.concatenate([pts, tpts]), [("hexahedron", hexes), ("tetra", tets + len(pts))],
        point_data={k: np.concatenate([v, np.zeros(len(tpts), np.int32)]) for k, v in
                    meshio.read(tmp_path / "odd" / "bar.vtu").point_data.items()}))
    one_line_refusal(run, mixed, "6 tet4 cells; the run was trained on hex8 only")


def test_keyframes_interpolate_translation_and_rotation():
    motion = scene_file.parse_motion({"keyframes": [
        {"frame": 0}, {"frame": 4, "translation": [4.0, 0, 0], "rotation": [0, 0, 90.0]}],
        "center": [0, 0, 0]}, "scene.json", "m", ROOT, 1)
    pos = scene_file.motion_positions(motion, np.array([[1.0, 0, 0]]), 7, "extrapolate")
    half = np.sqrt(0.5)
    np.testing.assert_allclose(pos[2, 0], [2 + half, half, 0], atol=1e-12)  # 45 deg, 2 mm
    np.testing.assert_allclose(pos[4, 0], [4, 1, 0], atol=1e-12)
    np.testing.assert_allclose(pos[6, 0] - pos[5, 0], pos[4, 0] - pos[3, 0], atol=1e-12)
    held = scene_file.motion_positions(motion, np.array([[1.0, 0, 0]]), 7, "hold")
    np.testing.assert_allclose(held[6], held[4])


def test_from_dataset_runs_twice_the_stored_length_and_agrees_with_evaluation(
        run, reference, tmp_path):
    ds = run.dataset
    stored = ds.split("test")[0]["world_pos"].shape[0]
    proc = subprocess.run(
        [sys.executable, "-m", "experiments.simulate", "--run", str(reference["run"]),
         "--from", f"{reference['data']}:test:0", "--steps", str(2 * stored),
         "--kinematics", "extrapolate", "--out", str(tmp_path / "out"), "--quiet"],
        cwd=ROOT, env=train_env(reference["cache"]), capture_output=True, text=True,
        timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "extrapolate" in proc.stdout
    summary = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert summary["steps"] == 2 * stored and summary["first_nonfinite_step"] is None
    assert summary["kinematics"] == "extrapolate"
    _, pos, fields = read_xdmf(tmp_path / "out" / "rollout.xdmf")
    assert len(pos) == 2 * stored + 2 and np.isfinite(pos).all()
    episodes = evaluate.evaluated_episodes(run.config, ds, run.spec, run.sim, progress=False)
    out = rollouts.run_rollouts(run.sim, run.variables, episodes)[0]
    n = episodes[0].num_vertices
    np.testing.assert_allclose(pos[2:stored], out.pos[:, :n], atol=2e-4)
    np.testing.assert_allclose(fields["stress"][2:stored], out.fields[:, :n, 0], rtol=1e-4,
                               atol=2e-3)
    # past the end the script keeps its last velocity
    kin = np.asarray(episodes[0].scene.node_type[:n]) != 0
    true = ds.split("test")[0]["world_pos"]
    step = true[-1, kin] - true[-2, kin]
    np.testing.assert_allclose(pos[stored + 3, kin], true[-1, kin] + 4 * step, atol=1e-4)


def test_missing_node_set_is_one_line_from_the_command_line(reference, tmp_path):
    scene = write_scene(tmp_path / "s", "inp")
    text = json.loads(scene.read_text())
    text["part"]["handles"][0]["set"] = "BASE"
    scene.write_text(json.dumps(text))
    proc = subprocess.run(
        [sys.executable, "-m", "experiments.simulate", "--run", str(reference["run"]),
         "--scene", str(scene), "--quiet"], cwd=ROOT, env=train_env(reference["cache"]),
        capture_output=True, text=True, timeout=600)
    assert proc.returncode == 1
    assert proc.stderr.strip().splitlines() == [
        f"error: {scene}: part.handles[0].set: node set BASE not found (have: BAR, Clamp, "
        f"Fixed)"]


def test_packed_run_restores_the_same_parameters_and_is_verified(run, reference, tmp_path,
                                                                 monkeypatch):
    out = shipped.pack_run(reference["run"], "tiny", dest=tmp_path)
    size = sum(p.stat().st_size for p in out.rglob("*") if p.is_file())
    assert size < 5 << 20
    assert [p.name for p in (out / "checkpoints").iterdir()] == [str(run.step)]
    monkeypatch.setattr(shipped, "PRETRAINED_DIR", tmp_path)
    packed = shipped.open_run("pretrained:tiny")
    assert packed.step == run.step
    assert {k: packed.stats[k] for k in run.stats} == run.stats
    same = jax.tree_util.tree_map(lambda a, b: bool(np.array_equal(a, b)), run.variables,
                                  packed.variables)
    assert jax.tree_util.tree_all(same)
    with pytest.raises(RunError, match=r"^pretrained:nope: no shipped model of that name "
                                       r"\(shipped: tiny\)"):
        shipped.open_run("pretrained:nope")
    state = sorted((out / "checkpoints" / str(run.step) / "state").rglob("d/*"))[0]
    raw = bytearray(state.read_bytes())
    raw[len(raw) // 2] ^= 0xFF
    state.write_bytes(bytes(raw))
    with pytest.raises(CheckpointError, match="damaged"):
        shipped.open_run("pretrained:tiny")


@pytest.mark.parametrize("name", shipped.shipped_models())
def test_every_shipped_model_restores_verified_with_its_own_metrics(name):
    """Each shipped model loads through the verified checkpoint path, is the run its metrics
    file describes (model, checkpoint, test split), carries both model-free rows, and is listed
    in README and docs/simulate.md."""
    run = shipped.open_run(shipped.PRETRAINED + name)
    metrics = json.loads((run.path / "metrics.json").read_text())
    assert metrics["model"] == run.config.model.name and metrics["split"] == "test"
    assert metrics["checkpoint_step"] == run.step and metrics["num_trajectories"] >= 10
    for key in ("rmse_50", "rmse_all"):
        for prefix in ("", "baseline_", "scripted_fit_"):
            assert all(np.isfinite(v) for v in metrics[prefix + key].values())
        best = {f: min(metrics["baseline_" + key][f], metrics["scripted_fit_" + key][f])
                for f in metrics[key]}
        assert metrics["best_model_free_" + key] == pytest.approx(best)
    assert run.sim.num_params(run.variables) == metrics["num_params"]
    for doc in ("README.md", "docs/simulate.md"):
        assert f"pretrained:{name}" in (ROOT / doc).read_text(), doc


@pytest.mark.parametrize("name", shipped.shipped_models())
def test_every_shipped_model_reproduces_its_reference_rollout(name):
    """Each shipped model rolls its family's example scene out as it did when it was shipped
    (RUN/golden.npz, written by `--pack`): a change to what the shipped weights compute (a
    feature, an aggregation, a normalisation) fails here, and the model is then re-trained and
    re-shipped in the same change. Tolerance over 10 steps, 1 µm RMSE and 20 µm at any vertex:
    the tests compile without XLA's optimisations (tests/conftest.py), which rounds
    differently from the run that wrote the reference (MAVEN: 2 of 24,600 coordinates 1.4 µm
    apart), while a negated sender normal in the contact features moves MAVEN's by 21.5 µm
    RMSE and 210 µm at most, and the models' own error is ~0.1 mm."""
    run = shipped.open_run(shipped.PRETRAINED + name)
    want = np.load(run.path / sim_mod.GOLDEN_NAME)
    got = sim_mod.golden_rollout(run)
    d = np.linalg.norm(got["pos"] - want["pos"], axis=-1)
    assert np.sqrt(np.mean(d**2)) <= 1e-3 and d.max() <= 2e-2, (np.sqrt(np.mean(d**2)), d.max())
    assert got["fields"].shape == want["fields"].shape  # cg's scenes have no output field
    if want["fields"].size:
        scale = np.abs(want["fields"]).max(axis=(0, 1), keepdims=True) + 1e-12
        f = np.abs(got["fields"] - want["fields"]) / scale  # each field as a share of its largest
        assert np.sqrt(np.mean(f**2)) <= 1e-3 and f.max() <= 2e-2, (np.sqrt(np.mean(f**2)),
                                                                    f.max())


def bend_variant(folder, turn_deg=0.0, length_factor=None, every=1):
    """experiments/examples/bend copied to `folder`: turned `turn_deg` about z (mesh, die and
    motion), with `units.length_factor`, or with the clamp's motion `every` times faster (the
    same keyframed path in 1/every of the frames)."""
    src = scene_file.EXAMPLE_SCENES["mbd"].parent
    folder.mkdir(parents=True, exist_ok=True)
    turn = Rotation.from_euler("z", turn_deg, degrees=True)
    lines = (src / "bar.inp").read_text().splitlines()
    a = lines.index("*NODE") + 1
    b = next(i for i, line in enumerate(lines) if line.startswith("*ELEMENT"))
    for i in range(a, b):
        node, *xyz = lines[i].split(",")
        x = turn.apply([float(v) for v in xyz])
        lines[i] = f"{node}, {x[0]:.9f}, {x[1]:.9f}, {x[2]:.9f}"
    (folder / "bar.inp").write_text("\n".join(lines) + "\n")
    die = meshio.read(src / "die.vtu")
    meshio.write(folder / "die.vtu", meshio.Mesh(turn.apply(die.points), die.cells))
    scene = json.loads((src / "scene.json").read_text())
    clamp = next(h for h in scene["part"]["handles"] if h["set"] == "CLAMP")
    keys = [k for k in clamp["motion"]["keyframes"] if k["frame"] % every == 0]
    for k in keys:
        k["frame"] //= every
        k["translation"] = turn.apply(k["translation"]).tolist()
        k["rotation"] = turn.apply(k["rotation"]).tolist()
    clamp["motion"]["keyframes"] = keys
    if length_factor:
        scene["units"]["length_factor"] = length_factor
    (folder / "scene.json").write_text(json.dumps(scene))
    return folder / "scene.json"


@pytest.mark.parametrize("change, flagged", [({}, False), ({"turn_deg": 90.0}, True),
                                             ({"length_factor": 3.0}, True),
                                             ({"every": 5}, True)])
def test_the_shipped_model_says_when_a_scene_is_outside_its_training_data(tmp_path, change,
                                                                          flagged):
    """pretrained:mbd-maven on its example scene: no warning; the same scene turned 90°,
    3x larger or with a 5x faster clamp: a warning line (its summary carries the report).
    Every mbd training cell has one volume and area, so the cell columns are constant in
    training: the network is fed 0 there (`nn.normalize_input`), and so |z| is 0 even where
    every cell row is outside the training range (the 3x larger part)."""
    run = shipped.open_run(shipped.DEFAULT_RUN)
    inp = scene_file.load_scene(bend_variant(tmp_path, **change), run, steps=30)
    res = sim_mod.simulate(run, inp, progress=False)
    assert bool(ood.warnings(res.ood)) == flagged, ood.warnings(res.ood)
    cell = res.ood["groups"]["cell"]
    assert cell["max_abs_z"] == 0.0 and (cell["share_outside"] == 1.0) == ("length_factor" in
                                                                           change), cell
    summary = sim_mod.write_output(tmp_path / "out", run, inp, res)
    assert summary["out_of_distribution"]["groups"] == res.ood["groups"]


@pytest.fixture(scope="module")
def shipped_run():
    """The shipped default model (no training): its example scene in short rollouts."""
    return shipped.open_run(shipped.DEFAULT_RUN)


PIECE = 3  # steps a piece in the tests of long rollouts (scene_file.PIECE_STEPS patched)


def in_pieces(monkeypatch):
    monkeypatch.setattr(scene_file, "PIECE_STEPS", PIECE)


def test_a_rollout_written_in_pieces_is_the_rollout_in_one_piece(shipped_run, tmp_path,
                                                                 monkeypatch):
    """32 steps of the example scene in pieces of 3 (the last padded), each written as it
    comes: steps + 2 frames in the file, the frames the in-memory rollout of the same pieces
    holds; against the run's rollout of all 32 steps in one call, the same to round-off: 1e-5
    mm at the first step (XLA compiles a 3-step and a 32-step scan apart), which the model's
    dynamics grow to 0.006 mm RMSE at step 32 (measured; the product's bound is 0.01 mm), and
    each field the same as a share of its largest value (measured at step 32: stress 0.15 %,
    peeq 0.31 %). The script's pieces are the rows of the whole script; one piece shape
    compiles; the out-of-distribution report accumulated over the pieces is the report of all
    their frames at once; the disk estimate holds."""
    run, steps = shipped_run, 32
    in_pieces(monkeypatch)
    inp = scene_file.load_scene(scene_file.DEFAULT_SCENE, run, steps)
    assert scene_file.piece_steps(steps, len(inp.new_id)) == PIECE
    script = inp.kinematic_positions
    whole = np.asarray(script)
    assert whole.shape == script.shape == (steps, inp.scene.bucket.vertices, 3)
    pieces = np.concatenate([script.piece(a, PIECE) for a in range(0, steps, PIECE)])
    np.testing.assert_array_equal(pieces[:steps], whole)
    np.testing.assert_array_equal(pieces[steps:], np.repeat(whole[-1:], len(pieces) - steps, 0))
    seen = []  # the frames the report is given, piece by piece
    add = ood.RolloutReport.add
    monkeypatch.setattr(ood.RolloutReport, "add",
                        lambda self, pos, f: (seen.append((pos, f)), add(self, pos, f)))
    compiled = run.rollout._cache_size()
    summary, report = sim_mod.simulate_to(tmp_path / "out", run, inp, progress=False)
    assert run.rollout._cache_size() - compiled <= 1  # one shape of piece, the last padded
    assert len(seen) == 1 + -(-steps // PIECE)
    want = ood.report(run.sim, run.variables, run.ranges, inp.scene,
                      *(np.concatenate(x) for x in zip(*seen)))
    assert report == want and summary["out_of_distribution"] == report
    monkeypatch.undo()
    in_pieces(monkeypatch)
    held = sim_mod.simulate(run, inp, progress=False)
    _, pos, fields = read_xdmf(tmp_path / "out" / "rollout.xdmf")
    assert len(pos) == steps + 2 == summary["frames_written"] and summary["steps"] == steps
    np.testing.assert_allclose(pos[2:], held.pos / inp.length_factor, rtol=0, atol=1e-9)
    assert summary["num_contacts"] == held.num_contacts.tolist()
    traj, info = jax.device_get(run.rollout(run.variables, inp.scene, inp.state, whole))
    d = np.linalg.norm(pos[2:] - (traj.pos[:, inp.new_id] + inp.origin) / inp.length_factor,
                       axis=-1)
    assert d[0].max() <= 1e-5 and np.sqrt(np.mean(d**2, 1)).max() <= 1e-2, d.max(1)
    for k, name in enumerate(run.spec.fields):
        scale = np.abs(traj.fields[..., k]).max()
        gap = np.abs(fields[name][2:] - traj.fields[:, inp.new_id, k]) / scale
        per_step = np.sqrt(np.mean(gap**2, 1))
        assert gap[0].max() <= 1e-5 and per_step.max() <= 1e-2, (name, per_step)
    assert summary["first_nonfinite_step"] is None and np.all(info.finite)
    written = sum(q.stat().st_size for q in (tmp_path / "out").glob("rollout.*"))
    assert 0.9 * sim_mod.output_bytes(inp, len(run.spec.fields)) <= written
    assert written <= sim_mod.output_bytes(inp, len(run.spec.fields))


def test_a_non_finite_step_ends_the_file_at_its_frame(shipped_run, tmp_path, monkeypatch):
    """The script turned non-finite from step 7 (in the piece of steps 6..8): the model's step 7
    is non-finite, the file holds frames 0..8 (the input frames and steps 0..6, as the finite
    rollout has them) and its index says so, and the rollout stops after that piece."""
    run, steps, bad = shipped_run, 32, 7
    in_pieces(monkeypatch)
    inp = scene_file.load_scene(scene_file.DEFAULT_SCENE, run, steps)
    good = sim_mod.simulate(run, inp, progress=False)
    script = inp.kinematic_positions

    def frames(a, b):  # frame bad + 2 is step bad's script
        out = script.frames(a, b).copy()
        out[max(bad + 2 - a, 0):] = np.nan
        return out

    broken = inp._replace(kinematic_positions=scene_file.Script(frames, steps, script.order,
                                                                script.vertices))
    summary, _ = sim_mod.simulate_to(tmp_path / "out", run, broken, progress=False)
    assert summary["first_nonfinite_step"] == bad and summary["frames_written"] == bad + 2
    assert summary["steps"] == steps and len(summary["num_contacts"]) == 9  # stopped at 8
    _, pos, fields = read_xdmf(tmp_path / "out" / "rollout.xdmf")
    assert len(pos) == bad + 2 and np.isfinite(pos).all()
    np.testing.assert_allclose(pos[2:], good.pos[:bad] / inp.length_factor, rtol=0, atol=1e-6)
    with h5py.File(tmp_path / "out" / "rollout.h5") as h5:
        assert len(h5) == 2 + 6 * (bad + 2)  # the mesh, then six fields a frame


def test_peak_host_memory_does_not_grow_with_the_step_count(shipped_run, tmp_path, monkeypatch):
    """tracemalloc's peak (Python and numpy allocations) of `simulate_to` for 24 and 60 steps in
    pieces of 3: the 36 more steps add less than a tenth of what their positions alone take,
    where the in-memory `simulate`, which holds every frame, grows by more than that."""
    run = shipped_run
    in_pieces(monkeypatch)
    warm = scene_file.load_scene(scene_file.DEFAULT_SCENE, run, 21)
    assert sim_mod.Rollout(run, warm).size == PIECE  # the measured runs' piece shape, compiled
    sim_mod.simulate_to(tmp_path / "warm", run, warm, progress=False)  # before they are measured
    peak = {}
    for steps in (24, 60):
        inp = scene_file.load_scene(scene_file.DEFAULT_SCENE, run, steps)
        for how in ("pieces", "memory"):
            tracemalloc.start()
            if how == "pieces":
                sim_mod.simulate_to(tmp_path / str(steps), run, inp, progress=False)
            else:
                sim_mod.simulate(run, inp, progress=False)
            peak[how, steps] = tracemalloc.get_traced_memory()[1]
            tracemalloc.stop()
    more = 36 * len(inp.new_id) * 3 * 8  # float64 positions of 36 steps
    assert peak["pieces", 60] - peak["pieces", 24] < 0.1 * more, peak
    assert peak["memory", 60] - peak["memory", 24] > more, peak


def test_a_long_rollout_is_refused_only_for_the_disk_or_a_piece_s_memory(shipped_run, tmp_path,
                                                                        monkeypatch):
    """20,000,000 steps of the example scene load at once (nothing of them is made yet) and are
    refused for the disk, in one line with the estimate; a scene one piece of whose rollout
    does not fit in memory is refused in one line before anything is allocated."""
    run = shipped_run
    inp = scene_file.load_scene(scene_file.DEFAULT_SCENE, run, steps=20_000_000)
    nf, verts = len(run.spec.fields), inp.trajectory["mesh_pos"].shape[0]
    need = sim_mod.output_bytes(inp, nf)
    assert need > (20_000_000 + 2) * verts * ((6 + nf + 1) * 8 + 4)  # the arrays, and more
    monkeypatch.setattr(sim_mod.shutil, "disk_usage", lambda p: type("U", (), {"free": need})())
    sim_mod.check_disk(tmp_path / "out", inp, nf)  # exactly fits
    monkeypatch.setattr(sim_mod.shutil, "disk_usage",
                        lambda p: type("U", (), {"free": need - 1})())
    with pytest.raises(RunError, match=rf"^{tmp_path / 'out'}: the rollout's output needs "
                                       rf"about {need / 2**30:.2f} GiB, [\d.]+ GiB is free on "
                                       rf"that disk; give fewer --steps or another --out$"):
        sim_mod.check_disk(tmp_path / "out", inp, nf)
    pages = {"SC_AVPHYS_PAGES": 2**20 // 4096, "SC_PAGE_SIZE": 4096}  # 1 MiB available
    monkeypatch.setattr(scene_file.os, "sysconf", pages.__getitem__)
    with pytest.raises(DatasetError, match=rf"^{scene_file.DEFAULT_SCENE}: part: {verts} "
                                           rf"vertices: one piece of the rollout \(10 steps\) "
                                           rf"needs about 0\.0 GiB of memory, 0\.0 GiB is "
                                           rf"free$"):
        scene_file.load_scene(scene_file.DEFAULT_SCENE, run, steps=98)


def test_a_script_leaving_the_scene_late_is_refused_before_it_starts(shipped_run, tmp_path):
    """Every frame's magnitude is checked when the scene is read, not only the first pieces':
    the clamp moved 100 mm a step leaves 10^4 scene sizes after ~20,000 steps; the example's
    keyframed clamp extrapolated leaves them after ~10^9 steps (its last frame checked), held it
    never does."""
    run = shipped_run
    scene = bend_variant(tmp_path / "fast")
    spec = json.loads(scene.read_text())
    clamp = next(h for h in spec["part"]["handles"] if h["set"] == "CLAMP")
    clamp["motion"] = {"translation_per_step": [0.0, 0.0, 100.0]}
    scene.write_text(json.dumps(spec))
    assert len(scene_file.load_scene(scene, run, 10_000).kinematic_positions) == 10_000
    with pytest.raises(DatasetError, match=r"scene.json: field world_pos: magnitude .* exceeds "
                                           r"10000 scene sizes .*\(the scene as built from "
                                           r"its files\)$"):
        scene_file.load_scene(scene, run, 30_000)
    with pytest.raises(DatasetError, match=r"world_pos: magnitude"):
        scene_file.load_scene(scene_file.DEFAULT_SCENE, run, 10**10, "extrapolate")
    scene_file.load_scene(scene_file.DEFAULT_SCENE, run, 10**10, "hold")


def test_a_motion_s_frames_in_pieces_are_its_frames_at_once():
    """`motion_positions` of any range of frames is that range of all frames at once, bit for
    bit, for every kind of motion, past its end held or extrapolated."""
    rng = np.random.default_rng(0)
    rest = rng.normal(size=(5, 3))
    keys = [{"frame": 0}, {"frame": 4, "translation": [1, 2, 3], "rotation": [10, 20, 30]},
            {"frame": 7, "translation": [0, 1, 0], "rotation": [0, 0, 90]}]
    motions = [scene_file.parse_motion(m, "scene.json", "m", ROOT, 5) for m in (
        "fixed", {"keyframes": keys}, {"keyframes": keys[1:2]},
        {"translation_per_step": [0.1, 0, 0.2], "rotation_per_step": [0, 0.3, 0]})]
    motions += [scene_file.Motion("positions", len(p) - 1, {"positions": p})
                for p in (rng.normal(size=(6, 5, 3)), rng.normal(size=(1, 5, 3)))]
    for motion in motions:
        for mode in scene_file.KINEMATICS:
            every = scene_file.motion_positions(motion, rest, 15, mode)
            assert every.shape == (15, 5, 3)
            for a in range(15):
                for b in range(a + 1, 16):
                    got = scene_file.motion_positions(motion, rest, b, mode, a)
                    np.testing.assert_array_equal(got, every[a:b], err_msg=f"{motion.kind}")
