"""Multi-process data-parallel training with `jax.distributed` (two local CPU processes, gloo).

Against the shared single-process reference run of conftest (tiny preset, 30 steps):
- two processes with one CPU device each give its loss curve and final parameters;
- a two-process run stopped at a checkpoint and resumed by one process continues like it;
- only process 0 writes the run's files; no flag means no `jax.distributed` at all.
"""

import json
import shutil
import socket
import subprocess
from pathlib import Path

import jax
import numpy as np
import pytest
from conftest import ROOT, TRAIN_CLI, run_train, train_env
from test_train import DP_LOSS_RTOL, DP_PARAM_ATOL, _final_state, _train_losses

from experiments import layout, train

# Two processes vs one: the same global batch, its mean reduced across the two devices in
# another order (gloo all-reduce): the round-off of two local devices. Measured over 30 steps:
# loss curves within 1.5e-7 relative with XLA's default fusions, one step of 30 1.4e-5 apart
# without YNNPACK fusions (`maven_jax.xla`; test_train's DP_LOSS_RTOL), parameters within 3e-6
# absolute (the 2-process run and its 1-process resume alike); the parameter bound is
# test_train's DP_PARAM_ATOL.
DIST_LOSS_RTOL = DP_LOSS_RTOL


def free_port() -> int:
    """A TCP port on localhost that nothing listens on now (the coordinator binds it next)."""
    with socket.socket() as s:
        s.bind(("localhost", 0))
        return s.getsockname()[1]


def run_processes(args: list[str], cache: Path, n: int = 2, timeout: int = 900) -> list:
    """`n` training processes on localhost (one CPU device each) joined by jax.distributed;
    their CompletedProcess-like (returncode, stdout, stderr), process 0 first."""
    coordinator = f"localhost:{free_port()}"
    procs = [subprocess.Popen(TRAIN_CLI + args + ["--coordinator", coordinator,
                                                  "--num-processes", str(n),
                                                  "--process-id", str(i)],
                              cwd=ROOT, env=train_env(cache), stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True) for i in range(n)]
    try:
        outs = [p.communicate(timeout=timeout) for p in procs]
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
    return [subprocess.CompletedProcess(p.args, p.returncode, o, e)
            for p, (o, e) in zip(procs, outs)]


def _assert_curve(run: Path, ref: Path, steps) -> None:
    got, want = _train_losses(run), _train_losses(ref)
    assert sorted(got) == sorted(want)
    np.testing.assert_allclose([got[s] for s in steps], [want[s] for s in steps],
                               rtol=DIST_LOSS_RTOL)


def _assert_params(run: Path, ref: Path) -> None:
    (step, state), (ref_step, ref_state) = _final_state(run), _final_state(ref)
    assert step == ref_step
    for a, b in zip(jax.tree_util.tree_leaves(state["params"]),
                    jax.tree_util.tree_leaves(ref_state["params"]), strict=True):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-4, atol=DP_PARAM_ATOL)


@pytest.fixture(scope="module")
def two_process_run(reference, tmp_path_factory) -> Path:
    """The reference run's command on two processes (checkpoints 10, 20, 30)."""
    run = tmp_path_factory.mktemp("dist") / "run"
    procs = run_processes(["--run", str(run), "--data", str(reference["data"]), "--no-eval"],
                          reference["cache"])
    for p in procs:
        assert p.returncode == 0, p.stderr[-3000:]
    assert "checkpoints:" in procs[0].stdout and "checkpoints:" not in procs[1].stdout
    return run


def test_two_processes_give_the_single_process_loss_curve(reference, two_process_run):
    run = two_process_run
    info = json.loads((run / layout.RUN_NAME).read_text())
    assert (info["processes"], info["devices"]) == (2, 2)
    assert "--process-id" in info["command"] and info["command"][-1] == "0"  # process 0 wrote it
    entries = layout.read_log(run / layout.LOG_NAME)
    steps = [e["step"] for e in entries if "loss" in e]
    assert steps == list(range(1, 31))  # one writer: every step once
    assert [e["step"] for e in entries if "valid_loss" in e] == [10, 20, 30]
    _assert_curve(run, reference["run"], range(1, 31))
    _assert_params(run, reference["run"])
    config = lambda r: json.loads((r / layout.CONFIG_NAME).read_text())
    assert config(run) == config(reference["run"])


def test_one_process_resumes_a_two_process_run(reference, two_process_run, tmp_path):
    """Stopped after its checkpoint at step 10 (the later ones removed: what a stop there leaves;
    the log past step 10 is dropped on resume), resumed by one process: steps 11-30 follow the
    uninterrupted single-process run."""
    run = tmp_path / "run"
    shutil.copytree(two_process_run, run)
    for step in (20, 30):
        shutil.rmtree(run / "checkpoints" / str(step))
    proc = run_train(["--run", str(run), "--data", str(reference["data"]), "--no-eval",
                      "--resume"], reference["cache"])
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert f"resumed {run} from step 10" in proc.stdout
    assert json.loads((run / layout.RUN_NAME).read_text())["processes"] == 1
    _assert_curve(run, reference["run"], range(11, 31))
    _assert_curve(run, two_process_run, range(1, 31))
    _assert_params(run, reference["run"])


def test_two_processes_resume_past_a_damaged_checkpoint(reference, two_process_run, tmp_path):
    """The newest checkpoint (30) has lost its checksums: both processes skip it, process 0 alone
    moves it aside (one folder, one warning, no traceback) and both resume from 20; steps 21-30
    then follow the uninterrupted single-process run."""
    run = tmp_path / "run"
    shutil.copytree(two_process_run, run)
    ckpts = run / "checkpoints"
    shutil.rmtree(ckpts / "30" / "checksums")
    procs = run_processes(["--run", str(run), "--data", str(reference["data"]), "--no-eval",
                           "--resume"], reference["cache"])
    for p in procs:
        assert p.returncode == 0, p.stderr[-3000:]
        assert "Traceback" not in p.stderr, p.stderr[-3000:]
    warnings = [[ln for ln in p.stderr.splitlines() if ln.startswith("warning:")] for p in procs]
    assert len(warnings[0]) == 1 and str(ckpts / "30") in warnings[0][0], procs[0].stderr
    assert warnings[1] == [], procs[1].stderr
    assert f"resumed {run} from step 20" in procs[0].stdout
    assert sorted(p.name for p in ckpts.iterdir() if p.name.startswith("damaged")) == [
        "damaged-30"]
    assert (ckpts / "30" / "checksums").exists()  # step 30 trained again and saved whole
    _assert_curve(run, reference["run"], range(21, 31))


def test_distributed_flags(capsys):
    args, _ = train.parse_args(["--coordinator", "h:1234", "--num-processes", "4",
                                "--process-id", "3"])
    assert (args.coordinator, args.num_processes, args.process_id) == ("h:1234", 4, 3)
    for bad, says in ((["--num-processes", "0"], "at least 1"),
                      (["--num-processes", "2", "--process-id", "2"], "0 .. N-1"),
                      (["--process-id", "-1"], "0 .. N-1")):
        with pytest.raises(SystemExit):
            train.parse_args(bad)
        assert says in capsys.readouterr().err
    assert "SLURM_PROCID" in subprocess.run(TRAIN_CLI[:3] + ["--help"], cwd=ROOT,
                                            capture_output=True, text=True).stdout
    plain, _ = train.parse_args([])
    assert not train.init_distributed(plain)
    assert not jax.distributed.is_initialized()
