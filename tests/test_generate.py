"""End-to-end: `data_tools.generate` writes a valid, reproducible, resumable MBD dataset."""

import json
import os

import jax
import numpy as np
import pytest

from data_tools.fem.contact import signed_distance
from data_tools.generate import generate, main
from maven_jax.data import Dataset, NodeType, shard_path


def test_tiny_mbd_dataset_is_valid_physical_reproducible_and_resumable(tmp_path, fem_generate):
    """One tiny dataset (one setup, so xdist does not build it twice)."""
    tiny = tmp_path / "mbd"
    fem_generate.generate("mbd", tiny, 2, 1, 1, seed=3, workers=1, preset="tiny")
    ds = Dataset(tiny)
    meta = json.loads((tiny / "meta.json").read_text())
    assert meta["source"]["seed"] == 3
    assert meta["source"]["params"]["failures"] == []
    assert {s: len(ds.split(s)) for s in ("train", "valid", "test")} == {
        "train": 2, "valid": 1, "test": 1}
    run = json.loads((tiny / "generate.json").read_text())
    for k, traj in enumerate(ds.split("train")):
        nt = traj["node_type"]
        bar = nt != NodeType.OBSTACLE
        assert traj["world_pos"].shape[0] == 11
        # die vertices are static, the two clamps are handles (one fixed, one moving)
        assert np.ptp(traj["world_pos"][:, ~bar], axis=0).max() == 0.0
        handles = np.nonzero(nt == NodeType.HANDLE)[0]
        moved = np.linalg.norm(traj["world_pos"][-1, handles] - traj["mesh_pos"][handles], axis=1)
        assert (moved < 1e-6).sum() == (moved > 1.0).sum() == len(handles) // 2
        assert traj["peeq"][-1, bar].max() > 0.002  # stretched beyond yield
        assert 150.0 < traj["stress"][-1, bar].max() < 300.0  # MPa, near the flow stress
        params = run["infos"][f"train/{k}"]["params"]
        b = params["a"] * params["b_over_a"]
        die = {"a": params["a"], "b": b, "x0": params["a"] * params["c_over_a"], "z0": 0.0}
        x = traj["world_pos"][-1, bar].astype(np.float64)
        with jax.enable_x64(True):
            gap = np.asarray(jax.vmap(signed_distance, in_axes=(None, 0, None))("die", x, die))
        assert float(gap.min()) > -0.01 * 1.0  # < 1 % of the 1 mm element size
        assert float(np.abs(gap).min()) < 0.05  # the bar is really on the die
    ds.close()

    path = shard_path(tiny, "train", 1, 2)
    before = np.load(path)
    stamp = os.stat(shard_path(tiny, "train", 0, 2)).st_mtime_ns
    path.unlink()
    fem_generate.generate("mbd", tiny, 2, 1, 1, seed=3, workers=1, preset="tiny")
    after = np.load(path)
    assert sorted(before.files) == sorted(after.files)
    for key in before.files:
        np.testing.assert_array_equal(before[key], after[key])
    assert os.stat(shard_path(tiny, "train", 0, 2)).st_mtime_ns == stamp
    with pytest.raises(ValueError, match="made with"):
        fem_generate.generate("mbd", tiny, 2, 1, 1, seed=4, workers=1, preset="tiny")


def test_cli_rejects_unknown_family(capsys, tmp_path):
    assert main(["nope", "--out", str(tmp_path / "x")]) == 2
    assert "known: mbd, dp, cg" in capsys.readouterr().err


@pytest.mark.parametrize("family", ["dp", "cg"])
def test_tet_families_touch_without_penetrating(family, tmp_path, fem_generate):
    """dp / cg tiny trajectory: the actuator or jaws move, push the body, and never sink into it."""
    from data_tools.scenes import cg, dp

    traj, info, failures = fem_generate.make_trajectory(family, "tiny", 0, "train", 0, steps=6)
    assert failures == []
    nt = traj["node_type"]
    body = nt != NodeType.OBSTACLE
    moved = np.linalg.norm(traj["world_pos"][-1] - traj["mesh_pos"], axis=1)
    assert moved[nt == NodeType.OBSTACLE].min() > 0.0
    assert moved[nt == NodeType.HANDLE].max() == 0.0
    assert moved[nt == NodeType.NORMAL].max() > 1e-3  # metres: the body really deforms
    mod = {"dp": dp, "cg": cg}[family]
    spec = mod.build(info["params"])
    x = traj["world_pos"][-1, body].astype(np.float64)
    edge = traj["mesh_pos"][traj["cells_tet"][:, :2]]
    h = np.mean(np.linalg.norm(edge[:, 1] - edge[:, 0], axis=-1))
    for kind, prm in zip([b.kind for b in spec.problem.bodies], spec.bodies(6.0)):
        with jax.enable_x64(True):
            gap = np.asarray(jax.vmap(signed_distance, in_axes=(None, 0, None))(kind, x, prm))
        assert gap.min() > -0.01 * h
    assert info["max_penetration_over_h"] < 0.01
    assert ("stress" in traj) == (family == "dp")


@pytest.mark.parametrize("content", ["shard", "other"])
def test_refuses_a_folder_it_did_not_start(tmp_path, content, make_trajectory, monkeypatch):
    """Shards without meta.json (a killed converter) or any other file are never written over."""
    import data_tools.generate as gen
    from maven_jax.data import DatasetError, write_shard

    out = tmp_path / "out"
    if content == "shard":
        kept = write_shard(out, "train", 0, 2, [make_trajectory()])
    else:
        out.mkdir()
        kept = out / "notes.txt"
        kept.write_text("mine")
    before = kept.read_bytes()
    monkeypatch.setattr(gen, "_run_tasks", lambda *a: pytest.fail("generated over user data"))
    with pytest.raises(DatasetError, match=f"^{out}: .*{kept.name}"):
        generate("mbd", out, 2, 1, 1, preset="tiny")
    assert kept.read_bytes() == before and [p.name for p in out.iterdir()] == [kept.name]
    assert main(["mbd", "--out", str(out), "--preset", "tiny"]) == 2
    (tmp_path / "file").write_text("x")
    with pytest.raises(DatasetError, match="is not a folder"):
        generate("mbd", tmp_path / "file", preset="tiny")


FULL_DISK = """
import resource, signal, sys
import data_tools.generate as gen
info = {"iterations": [3] * 20000, "params": {}}
gen._run_tasks = lambda tasks, workers: iter([(t[3], t[4], info, []) for t in tasks])
signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # writes past the limit fail with EFBIG
resource.setrlimit(resource.RLIMIT_FSIZE, (20000, resource.RLIM_INFINITY))
sys.exit(gen.main(["mbd", "--out", sys.argv[1], "--preset", "tiny", "--train", "1",
                   "--valid", "0", "--test", "0"]))
"""


def test_full_disk_keeps_generate_json_and_says_so_in_one_line(tmp_path):
    import subprocess
    import sys

    out = tmp_path / "out"
    record = {"family": "mbd", "preset": "tiny", "seed": 0,
              "splits": {"train": 1, "valid": 0, "test": 0}, "steps": None, "infos": {},
              "failures": []}
    out.mkdir()
    (out / "generate.json").write_text(json.dumps(record))
    proc = subprocess.run([sys.executable, "-c", FULL_DISK, str(out)], capture_output=True,
                          text=True, timeout=120)
    assert proc.returncode == 1 and "Traceback" not in proc.stderr, proc.stderr
    assert proc.stderr.strip().splitlines()[-1].startswith("error: ")
    assert json.loads((out / "generate.json").read_text()) == record  # whole, resumable
    assert [p.name for p in out.iterdir()] == ["generate.json"]  # no temp file left


def test_unreadable_or_other_record_is_named_in_one_line(tmp_path):
    from maven_jax.data import DatasetError

    out = tmp_path / "out"
    out.mkdir()
    (out / "generate.json").write_text("")
    with pytest.raises(DatasetError, match=f"^{out / 'generate.json'}: unreadable"):
        generate("mbd", out, 1, 0, 0, preset="tiny")
    record = {"family": "mbd", "preset": "tiny", "seed": 3,
              "splits": {"train": 1, "valid": 0, "test": 0}, "steps": None,
              "infos": {f"train/{i}": {"params": list(range(100))} for i in range(100)},
              "failures": []}
    (out / "generate.json").write_text(json.dumps(record))
    with pytest.raises(DatasetError) as err:
        generate("mbd", out, 1, 0, 0, seed=4, preset="tiny")
    assert str(err.value) == (f"{out} holds a dataset made with other parameters (seed 3 "
                              f"there, 4 now); use another --out")


@pytest.mark.parametrize(("args", "problem"), [
    (["--steps", "0"], "--steps must be at least 2, got 0"),
    (["--steps", "1"], "--steps must be at least 2, got 1"),
    (["--train", "-1"], "--train must be at least 0, got -1"),
    (["--workers", "0"], "--workers must be at least 1, got 0"),
])
def test_cli_refuses_bad_counts(tmp_path, capsys, args, problem):
    with pytest.raises(SystemExit) as err:
        main(["mbd", "--out", str(tmp_path / "x"), "--preset", "tiny", *args])
    assert err.value.code == 2 and problem in capsys.readouterr().err
    assert not (tmp_path / "x").exists()


def _tiny_cli(out, *extra, seed=5):
    """CLI arguments of a 4-trajectory, 2-step tiny mbd dataset (train 2, valid 1, test 1)."""
    return ["mbd", "--out", str(out), "--preset", "tiny", "--train", "2", "--valid", "1",
            "--test", "1", "--steps", "2", "--seed", str(seed), "--workers", "1", *extra]


def _npz_arrays(path) -> dict:
    with np.load(path) as z:
        return {k: z[k] for k in z.files}


def test_three_shards_then_finalize_equal_the_unsharded_dataset(tmp_path, capsys, fem_generate):
    """--shard 0/3, 1/3, 2/3 + --finalize == one unsharded run, array for array; a missing part,
    other arguments and a resume of a part are handled as documented."""
    whole, parts = tmp_path / "whole", tmp_path / "parts"
    assert fem_generate.main(_tiny_cli(whole)) == 0
    # every 3rd trajectory in split order (train/0, train/1, valid/0, test/0): part 0 holds
    # train/0 and test/0, part 1 train/1, part 2 valid/0
    for i in (0, 2):
        assert fem_generate.main(_tiny_cli(parts, "--shard", f"{i}/3")) == 0
    assert not (parts / "meta.json").exists()
    shard_path(parts, "test", 0, 1).unlink()  # a part killed before its last trajectory
    capsys.readouterr()
    assert fem_generate.main(_tiny_cli(parts, "--finalize")) == 2
    assert capsys.readouterr().err == (
        f"error: {parts}: 2 of 4 trajectories missing (train/1, test/0); rerun --shard 0/3, "
        f"1/3, then --finalize\n")
    assert not (parts / "meta.json").exists()
    for extra, seed, differs in ((["--shard", "1/3"], 6, "seed 5 there, 6 now"),
                                 (["--shard", "1/4"], 5, "shards 3 there, 4 now"),
                                 (["--finalize"], 6, "seed 5 there, 6 now")):
        assert fem_generate.main(_tiny_cli(parts, *extra, seed=seed)) == 2
        assert capsys.readouterr().err == (f"error: {parts} holds a dataset made with other "
                                           f"parameters ({differs}); use another --out\n")
    assert fem_generate.main(_tiny_cli(whole, "--finalize")) == 2
    assert "not made with --shard" in capsys.readouterr().err
    kept = os.stat(shard_path(parts, "train", 0, 2)).st_mtime_ns
    assert fem_generate.main(_tiny_cli(parts, "--shard", "0/3")) == 0  # resumes: solves test/0 only
    assert os.stat(shard_path(parts, "train", 0, 2)).st_mtime_ns == kept
    assert fem_generate.main(_tiny_cli(parts, "--shard", "1/3")) == 0
    assert fem_generate.main(_tiny_cli(parts, "--finalize")) == 0

    npz = sorted(p.name for p in whole.glob("*.npz"))
    assert npz == sorted(p.name for p in parts.glob("*.npz")) and len(npz) == 4
    for name in npz:
        a, b = _npz_arrays(whole / name), _npz_arrays(parts / name)
        assert sorted(a) == sorted(b)
        for key in a:
            np.testing.assert_array_equal(a[key], b[key], err_msg=f"{name} {key}")
    # meta.json holds no timing: the whole file is equal
    assert (whole / "meta.json").read_text() == (parts / "meta.json").read_text()

    def untimed(path):
        run = json.loads(path.read_text())
        run["infos"] = {k: {f: v for f, v in info.items() if "seconds" not in f}
                        for k, info in run["infos"].items()}
        return dict(run, shards=None)

    assert untimed(whole / "generate.json") == untimed(parts / "generate.json")
    Dataset(parts).close()


def test_parts_started_at_once_share_one_record_and_finalize_merges_failures(
        tmp_path, make_trajectory, monkeypatch):
    """Three parts racing to create generate.json (threads, fake solver): one record wins whole,
    each part writes its own, and finalize gives the meta.json (failures included) of an
    unsharded run."""
    import threading

    import data_tools.generate as gen
    from maven_jax.data import DatasetError, write_shard

    def fake_tasks(tasks, workers):
        for _family, _preset, _seed, split, i, total, out, _steps, _pos in tasks:
            write_shard(out, split, i, total, [make_trajectory(seed=i)])
            failed = [{"split": split, "index": i, "attempt": 0, "frame": 1}] if i == 0 else []
            yield split, i, {"iterations": [i + 1, 2], "params": {"i": i}, "attempt": 0}, failed

    monkeypatch.setattr(gen, "_run_tasks", fake_tasks)
    barrier, open_run = threading.Barrier(3), gen._open_run
    monkeypatch.setattr(gen, "_open_run", lambda *a: (barrier.wait(), open_run(*a))[1])
    out, errors = tmp_path / "parts", []

    def part(i):
        try:
            generate("mbd", out, 2, 1, 1, seed=5, preset="tiny", shard=(i, 3))
        except Exception as e:  # noqa: BLE001 - reported by the assert below
            errors.append(e)

    with pytest.raises(DatasetError, match=f"^{out / 'generate.json'}: missing; run the"):
        gen.finalize("mbd", out, 2, 1, 1, seed=5, preset="tiny")
    threads = [threading.Thread(target=part, args=(i,)) for i in range(3)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert errors == []
    assert sorted(p.name for p in out.glob("generate*.json")) == [
        "generate-shard-00000-of-00003.json", "generate-shard-00001-of-00003.json",
        "generate-shard-00002-of-00003.json", "generate.json"]
    assert not list(out.glob(".*"))  # no temp file left
    gen.finalize("mbd", out, 2, 1, 1, seed=5, preset="tiny")
    monkeypatch.setattr(gen, "_open_run", open_run)
    whole = generate("mbd", tmp_path / "whole", 2, 1, 1, seed=5, preset="tiny")
    meta = json.loads((out / "meta.json").read_text())
    assert meta == json.loads((whole / "meta.json").read_text())
    assert [(f["split"], f["index"]) for f in meta["source"]["params"]["failures"]] == [
        ("train", 0), ("valid", 0), ("test", 0)]
    assert list(json.loads((out / "generate.json").read_text())["infos"]) == [
        "train/0", "train/1", "valid/0", "test/0"]


@pytest.mark.parametrize("value", ["3/3", "-1/3", "a/b", "0/0", "1", ""])
def test_cli_refuses_bad_shard_values(tmp_path, capsys, value):
    with pytest.raises(SystemExit) as err:
        main(["mbd", "--out", str(tmp_path / "x"), "--preset", "tiny", "--shard", value])
    lines = capsys.readouterr().err.strip().splitlines()
    assert err.value.code == 2 and lines[-1] == (
        f"python -m data_tools.generate: error: --shard must be i/n with 0 <= i < n (e.g. "
        f"0/3), got {value!r}")
    with pytest.raises(SystemExit):
        main(["mbd", "--out", str(tmp_path / "x"), "--shard", "0/3", "--finalize"])
    assert "exclude each other" in capsys.readouterr().err
    assert not (tmp_path / "x").exists()
