"""Faults and hostile input at the training entry point (issue 15): nothing already written is
lost, a damaged checkpoint or a diverged loss is never trained on, one training per run folder,
and every refusal is one line naming the file and the problem."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import jax
import numpy as np
import pytest
from conftest import ROOT, tiny_meta, tiny_trajectory, train_env
from test_train import _final_state

from experiments import layout, train
from maven_jax import data

# One xdist worker runs this module (`--dist loadgroup`): `trained` trains once, not per worker.
pytestmark = pytest.mark.xdist_group("test_faults")
# cg: no physical fields and metre units, like the tiny test scene
TINY = ["--dataset", "cg", "--preset", "tiny", "--quiet", "--no-eval",
        "--config.train.batch_size=2", "--config.train.checkpoint_every=2"]


def _one_line_error(excinfo) -> str:
    msg = str(excinfo.value.code if isinstance(excinfo.value, SystemExit) else excinfo.value)
    assert "\n" not in msg and "Traceback" not in msg
    return msg


def _dataset(root: Path, seeds=(0, 1, 2, 3, 4, 5), name: str = "tiny") -> Path:
    trajs = [tiny_trajectory(4 + s % 3, seed=s) for s in seeds]
    data.write_shard(root, "train", 0, 1, trajs[:-2])
    data.write_shard(root, "valid", 0, 1, trajs[-2:])
    meta = tiny_meta({"train": len(seeds) - 2, "valid": 2}, {"train": 1, "valid": 1},
                     stress=True)
    meta["name"] = name
    data.write_meta(root, meta)
    return root


@pytest.fixture(scope="module")
def trained(tmp_path_factory, train_main) -> dict:
    """A 4-step tiny run (checkpoints 2 and 4) on a tiny dataset; tests work on copies."""
    base = tmp_path_factory.mktemp("faults")
    ds = _dataset(base / "data")
    train_main([*TINY, "--steps", "4", "--run", str(base / "run"), "--data", str(ds)])
    return {"run": base / "run", "data": ds}


def _copy_run(trained, tmp_path) -> Path:
    run = tmp_path / "run"
    shutil.copytree(trained["run"], run)
    return run


def test_train_never_generates_over_shards_without_meta(tmp_path, make_trajectory, monkeypatch):
    """What a converter killed before its last write leaves: shards, no meta.json."""
    import data_tools.generate as gen

    folder = tmp_path / "converted"
    shard = data.write_shard(folder, "train", 0, 2, [make_trajectory()])
    before = shard.read_bytes()
    monkeypatch.setattr(gen, "_run_tasks", lambda *a: pytest.fail("generated over user data"))
    with pytest.raises(SystemExit) as err:
        train.main(["--preset", "tiny", "--quiet", "--no-eval", "--run", str(tmp_path / "run"),
                    "--data", str(folder)])
    msg = _one_line_error(err)
    assert msg.startswith(f"error: {folder}: ") and shard.name in msg
    assert shard.read_bytes() == before and sorted(p.name for p in folder.iterdir()) == [
        shard.name]


def test_damaged_latest_checkpoint_resumes_from_the_newest_intact(trained, train_main, tmp_path,
                                                                   capsys):
    run = _copy_run(trained, tmp_path)
    ckpts = run / "checkpoints"
    assert sorted(p.name for p in ckpts.iterdir()) == ["2", "4"]
    for path in (ckpts / "4" / "state").rglob("d/*"):  # one bit every 4 KiB of array data
        raw = bytearray(path.read_bytes())
        for at in range(2048, len(raw), 4096):
            raw[at] ^= 0x10
        path.write_bytes(bytes(raw))
    capsys.readouterr()
    train_main([*TINY, "--steps", "4", "--run", str(run), "--data", str(trained["data"]),
                "--resume"])
    out = capsys.readouterr()
    warnings = [ln for ln in out.err.splitlines() if ln.startswith("warning:")]
    assert len(warnings) == 1 and str(ckpts / "4") in warnings[0], out.err
    assert "Traceback" not in out.err
    assert f"resumed {run} from step 2" in out.out
    assert sorted(p.name for p in ckpts.iterdir()) == ["2", "4", "damaged-4"]  # 4 redone
    steps = [e["step"] for e in layout.read_log(run / layout.LOG_NAME) if "loss" in e]
    assert steps == [1, 2, 3, 4]  # the log was cut back to step 2 and continued


def test_a_diverging_loss_stops_with_the_last_good_checkpoint(trained, train_main, tmp_path):
    run = tmp_path / "run"
    with pytest.raises(SystemExit) as err:  # Adam steps of 1e30: the loss is inf by step 2
        train_main([*TINY, "--steps", "4", "--run", str(run), "--data", str(trained["data"]),
                    "--config.train.checkpoint_every=1", "--config.train.lr_init=1e30",
                    "--config.train.lr_final=1e30"])
    msg = _one_line_error(err)
    assert msg.startswith(f"error: {run}: step 2: loss ") and "training stopped" in msg, msg
    assert msg.endswith(f"the last good checkpoint is {run / 'checkpoints' / '1'}"), msg
    assert sorted(p.name for p in (run / "checkpoints").iterdir()) == ["1"]


def test_resume_on_another_dataset_is_refused_unless_asked(trained, train_main, tmp_path, capsys):
    run = _copy_run(trained, tmp_path)
    run_json = (run / layout.RUN_NAME).read_bytes()
    other = _dataset(tmp_path / "other", seeds=(6, 7, 8, 9, 10, 11))
    args = [*TINY, "--steps", "4", "--run", str(run), "--resume"]
    with pytest.raises(SystemExit) as err:
        train_main([*args, "--data", str(other)])
    msg = _one_line_error(err)
    assert msg == (f"error: {run} was trained on {trained['data']}; {other} holds another "
                   f"dataset (its fingerprint differs); pass --other-data to resume on it anyway")
    assert (run / layout.RUN_NAME).read_bytes() == run_json
    moved = tmp_path / "moved"
    shutil.copytree(trained["data"], moved)
    capsys.readouterr()
    train_main([*args, "--data", str(moved)])
    assert f"note: the dataset moved from {trained['data']} to {moved}" in capsys.readouterr().out
    train_main([*args, "--data", str(other), "--other-data"])
    assert json.loads((run / layout.RUN_NAME).read_text())["data"] == str(other)


class Killed(Exception):
    """Raised out of a training step in place of a SIGKILL: nothing after it writes to the run
    (no checkpoint, no log line), so the run folder is what a kill there leaves."""


def _dies_in_step(n: int):
    """A `make_train_step` whose step function raises Killed instead of training step `n`."""
    make = train.make_train_step

    def make_dying(*args, **kwargs):
        step_fn = make(*args, **kwargs)

        def step(state, batch):
            if int(state.step) == n - 1:
                raise Killed
            return step_fn(state, batch)

        return step

    return make_dying


def test_a_finished_run_trains_on_to_a_larger_total_and_resumes_exactly(trained, tmp_path,
                                                                         monkeypatch, capsys):
    """The 4-step run continued with `--resume --steps 8`: the log holds steps 1-8 once each and
    from step 4 (its end) the rate stays at lr_final, the rule's value there. The same extension
    killed in step 8 (checkpoint 6 the last; log lines to 7) and resumed again without --steps
    reaches step 8 with the uninterrupted extension's rates and parameters."""
    whole, cut = tmp_path / "whole", tmp_path / "cut"
    for run in (whole, cut):
        shutil.copytree(trained["run"], run)
    args = lambda run: [*TINY, "--run", str(run), "--data", str(trained["data"]), "--resume"]
    capsys.readouterr()
    train.main([*args(whole), "--steps", "8"])
    assert f"resumed {whole} from step 4; train.steps 4 -> 8" in capsys.readouterr().out
    with monkeypatch.context() as m:
        m.setattr(train, "make_train_step", _dies_in_step(8))
        with pytest.raises(Killed):
            train.main([*args(cut), "--steps", "8"])
    assert [e["step"] for e in layout.read_log(cut / layout.LOG_NAME) if "loss" in e][-1] == 7
    assert _final_state(cut)[0] == 6
    train.main(args(cut))  # no --steps: the run's own total, 8
    assert f"resumed {cut} from step 6\n" in capsys.readouterr().out
    rates = {}
    for run in (whole, cut):
        entries = layout.read_log(run / layout.LOG_NAME)
        assert [e["step"] for e in entries if "loss" in e] == list(range(1, 9))
        config = json.loads((run / layout.CONFIG_NAME).read_text())["train"]
        assert (config["steps"], config["steps_changes"]) == (8, [[4, 4]])
        rates[run] = {e["step"]: e["lr"] for e in entries if "loss" in e}
    assert rates[cut] == rates[whole]
    lr0, lr1 = config["lr_init"], config["lr_final"]
    for line, lr in rates[whole].items():  # the line of step n trained with lr(n - 1)
        want = lr0 * (lr1 / lr0) ** ((line - 1) / 4) if line <= 5 else lr1
        assert lr == pytest.approx(want, rel=1e-5), line
    (step, state), (whole_step, whole_state) = _final_state(cut), _final_state(whole)
    assert step == whole_step == 8
    for a, b in zip(*(jax.tree_util.tree_leaves(s) for s in (state, whole_state)), strict=True):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-6, atol=1e-7)


def test_a_resume_to_fewer_steps_than_the_checkpoint_is_one_line(trained, tmp_path):
    """Refused before any data is read or generated, the run left as it was."""
    run = _copy_run(trained, tmp_path)
    config = (run / layout.CONFIG_NAME).read_bytes()
    missing = tmp_path / "no_data"
    with pytest.raises(SystemExit) as err:
        train.main([*TINY, "--steps", "3", "--run", str(run), "--data", str(missing), "--resume"])
    assert _one_line_error(err) == (f"error: {run / 'checkpoints' / '4'}: the run is at step 4, "
                                    f"past train.steps 3 (--steps); pass --steps 4 or more")
    assert not missing.exists() and (run / layout.CONFIG_NAME).read_bytes() == config


@pytest.mark.parametrize(("dataset", "name", "problem"), [
    ("mbd", "tiny", "units length 'm', but --dataset mbd has its radii and noise in 'mm'"),
    ("cg", "dp-tiny", "dataset 'dp-tiny' is dp data, not cg; pass --dataset dp"),
])
def test_dataset_config_must_match_the_data(tmp_path, dataset, name, problem):
    ds = _dataset(tmp_path / "data", name=name)
    with pytest.raises(SystemExit) as err:
        train.main([*TINY, "--dataset", dataset, "--run", str(tmp_path / "run"), "--data",
                    str(ds)])
    assert _one_line_error(err) == f"error: {ds / data.META_NAME}: {problem}"


HOLDER = textwrap.dedent("""
    import sys, time
    from pathlib import Path
    from experiments import layout
    lock = layout.lock_run(Path(sys.argv[1]))
    print("locked", flush=True)
    time.sleep(600)
""")


def test_a_second_training_into_one_run_is_refused_naming_the_pid(trained, tmp_path):
    run = tmp_path / "run"
    run.mkdir()
    holder = subprocess.Popen([sys.executable, "-c", HOLDER, str(run)], cwd=ROOT,
                              stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "locked"
        with pytest.raises(SystemExit) as err:
            train.main([*TINY, "--run", str(run), "--data", str(trained["data"])])
        assert _one_line_error(err) == (f"error: {run}: in use by another training (PID "
                                        f"{holder.pid}); wait for it to end or choose another "
                                        f"--run")
        assert sorted(p.name for p in run.iterdir()) == [layout.LOCK_NAME]  # nothing written
    finally:
        holder.send_signal(signal.SIGKILL)
        holder.wait()
    layout.lock_run(run).close()  # the dead holder's lock is gone with it


FULL_DISK_LOG = textwrap.dedent("""
    import resource, signal, sys
    from pathlib import Path
    from experiments import layout
    signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # writes past the limit fail with EFBIG
    resource.setrlimit(resource.RLIMIT_FSIZE, (10_000, resource.RLIM_INFINITY))
    layout.JsonlLog(Path(sys.argv[1]), keep_until=90)
""")


def test_log_survives_a_partial_last_line_and_a_full_disk(tmp_path):
    log = tmp_path / layout.LOG_NAME
    lines = [json.dumps({"step": s, "loss": 1.0 / s, "note": "x" * 200}) for s in range(1, 101)]
    log.write_text("\n".join(lines) + '\n{"step": 101, "lo')  # killed in the middle of a line
    before = log.read_bytes()
    assert [e["step"] for e in layout.read_log(log)] == list(range(1, 101))
    # cut back to step 90 with room for less than the kept part: the old log stays whole
    proc = subprocess.run([sys.executable, "-c", FULL_DISK_LOG, str(log)], cwd=ROOT,
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode != 0 and "File too large" in proc.stderr
    assert log.read_bytes() == before and sorted(os.listdir(tmp_path)) == [layout.LOG_NAME]
    resumed = layout.JsonlLog(log, keep_until=90)
    resumed.write(step=91, loss=0.5)
    resumed.close()
    assert [e["step"] for e in layout.read_log(log)] == [*range(1, 92)]


def test_bad_paths_and_counts_are_one_line(trained, tmp_path, capsys):
    a_file = tmp_path / "file"
    a_file.write_text("x")
    for flag, problem in (("--run", "exists and is not a folder; choose another --run"),
                          ("--data", "exists and is not a folder")):
        paths = {"--run": str(tmp_path / "run"), "--data": str(trained["data"]), flag: str(a_file)}
        with pytest.raises(SystemExit) as err:
            train.main([*TINY, "--run", paths["--run"], "--data", paths["--data"]])
        assert _one_line_error(err) == f"error: {a_file}: {problem}"
    for bad, key in ((["--steps", "0"], "train.steps must be at least 1, got 0"),
                     (["--steps", "-3"], "train.steps must be at least 1, got -3"),
                     (["--config.train.batch_size=0"], "train.batch_size must be at least 1"),
                     (["--config.train.steps_changes=((1, 2),)"],
                      "train.steps_changes is the record --resume keeps")):
        with pytest.raises(SystemExit) as err:
            train.parse_args(bad)
        assert err.value.code == 2 and key in capsys.readouterr().err


def test_evaluate_errors_are_one_line_and_a_moved_dataset_is_found(reference, tmp_path):
    """`make eval` on a missing run, a missing checkpoint step or a dataset that moved: one line
    each; given the moved folder with --data, the run's own metrics.json is written."""
    def evaluate(*args):
        return subprocess.run([sys.executable, "-m", "experiments.evaluate", "--quiet", "--run",
                               *map(str, args)], cwd=ROOT, env=train_env(reference["cache"]),
                              capture_output=True, text=True, timeout=600)

    missing = evaluate(tmp_path / "nope")
    assert missing.returncode != 0
    assert missing.stderr.strip() == f"error: {tmp_path / 'nope'}: no such run folder"
    run = tmp_path / "run"
    shutil.copytree(reference["run"], run)
    bad_step = evaluate(run, "--step", "999")
    assert bad_step.returncode != 0 and len(bad_step.stderr.strip().splitlines()) == 1
    assert "no checkpoint at step 999" in bad_step.stderr and "Traceback" not in bad_step.stderr

    moved = tmp_path / "moved"
    shutil.copytree(reference["data"], moved)
    info = json.loads((run / layout.RUN_NAME).read_text())
    info["data"] = str(tmp_path / "gone")
    (run / layout.RUN_NAME).write_text(json.dumps(info))
    gone = evaluate(run)
    assert gone.returncode != 0
    assert gone.stderr.strip() == (f"error: {run} was trained on {tmp_path / 'gone'}, which holds "
                                   "no dataset now; pass --data with the folder it moved to")
    (run / "metrics.json").unlink()
    found = evaluate(run, "--data", moved)
    assert found.returncode == 0, found.stderr[-3000:]
    assert json.loads((run / "metrics.json").read_text())["data"] == str(moved.absolute())
    assert not list(run.glob("metrics-*.json"))
