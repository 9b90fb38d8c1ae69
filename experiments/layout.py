"""The run folder: every path of a run, its JSONL training log, its lock, and reading a trained
run back (`load_run`). Training writes what this module names; evaluation, plots and the study
read it here, so `train -> evaluate -> plots` imports one way.

    RUN/config.json         the full config (`experiments.configs`)
    RUN/run.json            dataset folder and fingerprint, command line, device and
                            process counts
    RUN/train_log.jsonl     one JSON object per line: train lines ("loss") and validation lines
                            ("valid_loss"; "valid_rollout", "valid_rollout_50": position
                            RMSE of the validation rollouts over both horizons;
                            "valid_rollout[_50]_baseline", "valid_rollout[_50]_scripted_fit":
                            those of the model-free predictors; "valid_score", which ranks
                            checkpoints: `rollouts.selection_score`)
    RUN/checkpoints/STEP/   orbax checkpoints (`experiments.checkpoint`)
    RUN/metrics.json        test-split evaluation (docs/metrics.md); metrics-<folder>.json: another
    RUN/rollouts/, plots/   the saved rollout (+ XDMF) and pictures of one test trajectory
"""

from __future__ import annotations

import fcntl
import json
import os
from pathlib import Path
from typing import Any

import numpy as np

from experiments import factory
from experiments import input_pipeline as ip
from experiments.checkpoint import Checkpointer
from experiments.configs import config_from_dict
from maven_jax.data import META_NAME, Dataset, atomic_write

CONFIG_NAME = "config.json"
RUN_NAME = "run.json"
LOG_NAME = "train_log.jsonl"
LOCK_NAME = ".lock"
CHECKPOINT_DIR = "checkpoints"
METRICS_NAME = "metrics.json"
ROLLOUT_DIR = "rollouts"
PLOT_DIR = "plots"


class RunError(RuntimeError):
    """A run folder cannot be used, or a training had to stop; the message says why."""


def default_run_dir(dataset: str, model: str) -> Path:
    """Where a run goes when no --run is given."""
    return Path("runs") / f"{dataset}-{model}"


def default_data_dir(dataset: str) -> Path:
    """Where a dataset family's data goes when no --data is given."""
    return Path("data") / dataset


def metrics_path(run_dir: Path, data: Path | None) -> Path:
    """RUN/metrics.json for the run's own data, RUN/metrics-<folder name>.json for another."""
    return run_dir / (METRICS_NAME if data is None else f"metrics-{Path(data).name}.json")


def rollout_path(run_dir: Path, split: str, index: int, suffix: str) -> Path:
    """RUN/rollouts/<split>_<index>.<suffix> (the saved rollout `npz`, its `xdmf`)."""
    return run_dir / ROLLOUT_DIR / f"{split}_{index:04d}.{suffix}"


def read_run_file(path: Path) -> dict:
    """A JSON file of a run folder, or RunError (one line) naming what is wrong."""
    if not path.parent.is_dir():
        raise RunError(f"{path.parent}: no such run folder")
    try:
        return json.loads(path.read_text())
    except FileNotFoundError:
        raise RunError(f"{path.parent}: not a run folder (no {path.name})") from None
    except (OSError, ValueError) as e:
        raise RunError(f"{path}: unreadable ({e})") from None


class JsonlLog:
    """Append-only JSONL log; on resume, entries after the restored step are dropped (the file
    is replaced atomically, so a full disk leaves the old log whole). `writer` False: a log
    that writes nothing (the processes other than 0 of a multi-process run)."""

    def __init__(self, path: Path, keep_until: int | None, writer: bool = True):
        self.path = path
        if not writer:
            self.file = open(os.devnull, "w")
            return
        entries = read_log(path) if path.exists() and keep_until is not None else []
        kept = [e for e in entries if e["step"] <= keep_until]
        atomic_write(path, "".join(json.dumps(e) + "\n" for e in kept))
        self.file = path.open("a")

    def write(self, **entry) -> None:
        self.file.write(json.dumps(entry) + "\n")
        self.file.flush()

    def close(self) -> None:
        self.file.close()


def read_log(path: str | Path) -> list[dict]:
    """Entries of a training log (train lines have "loss", validation lines "valid_loss"). A line
    that is not a JSON object with a "step" (the partial last line of a killed process) is
    skipped."""
    entries = []
    for line in Path(path).read_bytes().decode(errors="replace").splitlines():
        try:
            entry = json.loads(line)
        except ValueError:
            continue
        if isinstance(entry, dict) and isinstance(entry.get("step"), int):
            entries.append(entry)
    return entries


_HELD_LOCKS: dict[Path, Any] = {}


def lock_run(run_dir: Path):
    """Hold an exclusive lock on `run_dir` (flock on RUN/.lock, which holds our PID) until the
    returned file is closed or the process ends; RunError naming the holder if it is taken.
    A lock this process still holds from an earlier call (one that raised) is taken over."""
    key = run_dir.absolute()
    if key in _HELD_LOCKS:
        _HELD_LOCKS.pop(key).close()
    f = (run_dir / LOCK_NAME).open("a+")
    try:
        fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        f.seek(0)
        holder = f.read().strip() or "unknown"
        f.close()
        raise RunError(f"{run_dir}: in use by another training (PID {holder}); wait for it to "
                       f"end or choose another --run") from None
    f.seek(0)
    f.truncate()
    f.write(f"{os.getpid()}\n")
    f.flush()
    _HELD_LOCKS[key] = f
    return f


def trained_data_dir(run_dir: Path, data: str | Path | None = None) -> tuple[Path, bool]:
    """(the dataset folder a run was trained on, whether `data` is that dataset, moved): from
    RUN/run.json, or `data` when its fingerprint is the recorded one."""
    info = read_run_file(run_dir / RUN_NAME)
    if data is not None and info.get("data_fingerprint") == Dataset(data).fingerprint():
        return Path(data), True
    trained = Path(info["data"])
    if not (trained / META_NAME).exists():
        raise RunError(f"{run_dir} was trained on {trained}, which holds no dataset now; pass "
                       f"--data with the folder it moved to")
    return trained, False


def load_run(run_dir: Path, step: int | None = None, data_dir: Path | None = None):
    """(config, dataset, spec, simulator, variables, step) of a run's best (or given) checkpoint;
    `data_dir` is where its training dataset is (default: where run.json says)."""
    config = config_from_dict(read_run_file(run_dir / CONFIG_NAME))
    ds = Dataset(data_dir or trained_data_dir(run_dir)[0])
    spec = ip.data_spec(config, ds.fields)
    sim = factory.make_simulator(config, spec)
    ckpt = Checkpointer(run_dir / CHECKPOINT_DIR, config.to_dict(), keep=config.train.keep)
    step = ckpt.best_step() if step is None else step
    if step is None:
        raise RunError(f"{run_dir}: no checkpoint to evaluate")
    template_eps = ip.run_episodes(config, ds.split("train"), spec, sim.model.hierarchy,
                                   limit=1, progress=False)
    template = ip.make_batch(template_eps, np.array([[0, 1]]))
    state = ckpt.restore(step, factory.abstract_state(sim, factory.make_optimizer(config),
                                                      template, config.train.seed,
                                                      config.train.ema_decay > 0))
    ckpt.close()
    return config, ds, spec, sim, {"params": factory.eval_params(state), "norm": state.norm}, step
