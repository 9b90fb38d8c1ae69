"""Generate a ground-truth dataset: `python -m data_tools.generate FAMILY --out DIR ...`.

Trajectories are independent: each is solved from its own seed (dataset seed, split, index,
attempt), so a dataset is reproducible and can be resumed: every trajectory is one shard,
written atomically, and shards already on disk are kept. A trajectory whose load step fails
after all cutbacks is recorded in `meta.json` (`source.params.failures`) and replaced by the
next attempt with a new seed; a failed frame never enters the data. `meta.json` is written last.
"""

from __future__ import annotations

import argparse
import importlib
import json
import multiprocessing as mp
import os
import sys
import time
from pathlib import Path

import numpy as np
from tqdm import tqdm

from maven_jax.cache import enable_compilation_cache

FAMILIES = ("mbd", "dp", "cg")
SPLITS = ("train", "valid", "test")
# (train, valid, test) trajectories per preset; small: >= 10 test trajectories so that a test
# error is more than noise (docs/training.md), generated in ~5 min on two cores.
DEFAULT_SPLITS = {"tiny": (2, 1, 1), "small": (48, 6, 12), "paper": (800, 100, 100)}
MAX_ATTEMPTS = 5
UNITS = {
    "mbd": {"length": "mm", "stress": "MPa", "time": "load step"},
    "dp": {"length": "m", "stress": "Pa", "time": "load step"},
    "cg": {"length": "m", "stress": "Pa", "time": "load step"},
}
_RUN_FILE = "generate.json"


def family_module(family: str):
    """The scene module of a family, or a one-line error listing the known ones."""
    if family not in FAMILIES:
        raise ValueError(f"unknown family {family!r}; known: {', '.join(FAMILIES)}")
    return importlib.import_module(f"data_tools.scenes.{family}")


def trajectory_seed(seed: int, split: str, index: int, attempt: int) -> list[int]:
    """Seed of one trajectory attempt (numpy SeedSequence entropy)."""
    return [int(seed), SPLITS.index(split), int(index), int(attempt)]


def make_trajectory(family: str, preset: str, seed: int, split: str, index: int, steps=None,
                    progress_position: int | None = None):
    """Solve one trajectory (retrying with new seeds on failure) -> (traj, info, failures)."""
    from data_tools.fem.solver import StepFailed
    from data_tools.scenes.common import simulate

    mod = family_module(family)
    failures = []
    for attempt in range(MAX_ATTEMPTS):
        rng = np.random.default_rng(trajectory_seed(seed, split, index, attempt))
        params = mod.sample_params(rng, preset)
        if steps is not None:
            params["frames"] = int(steps)
        spec = mod.build(params)
        bar = tqdm(
            total=spec.num_frames, desc=f"{family} {split}[{index}]", unit="step",
            position=progress_position, leave=False, disable=progress_position is None,
        )
        try:
            traj, info = simulate(spec, bar)
        except StepFailed as err:
            failures.append({"split": split, "index": index, "attempt": attempt,
                             "params": _jsonable(params), **err.record})
            continue
        finally:
            bar.close()
        info["params"] = _jsonable(params)
        info["attempt"] = attempt
        return traj, info, failures
    raise RuntimeError(f"{family} {split}[{index}]: {MAX_ATTEMPTS} attempts failed: {failures}")


def _jsonable(d: dict) -> dict:
    return {k: (v.item() if isinstance(v, np.generic) else v) for k, v in d.items()}


def _task(args):
    """Worker: make one trajectory and write it as its own shard."""
    from maven_jax.data import write_shard

    family, preset, seed, split, index, total, out, steps, position = args
    t0, c0 = time.perf_counter(), time.process_time()
    traj, info, failures = make_trajectory(family, preset, seed, split, index, steps, position)
    write_shard(out, split, index, total, [traj], element_types=_element_types(traj))
    info["wall_seconds"] = time.perf_counter() - t0
    info["cpu_seconds"] = time.process_time() - c0
    return split, index, info, failures


def _element_types(traj: dict) -> list[str]:
    kinds = []
    if len(traj["cells_tet"]):
        kinds.append("tet4")
    if len(traj["cells_hex"]):
        kinds.append("hex8")
    return kinds


def _enable_cache() -> None:
    """The generator's kernels are small: cache them even when they compile in 0.5 s."""
    enable_compilation_cache(min_compile_s=0.5)


def _worker_env() -> dict:
    """One thread per worker process: the workers already use every core."""
    return {
        "XLA_FLAGS": "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1",
        "OMP_NUM_THREADS": "1",
        "OPENBLAS_NUM_THREADS": "1",
        "MKL_NUM_THREADS": "1",
    }


def _run_tasks(tasks, workers: int):
    if workers <= 1:
        yield from map(_task, tasks)
        return
    saved = {k: os.environ.get(k) for k in _worker_env()}
    os.environ.update(_worker_env())
    try:
        ctx = mp.get_context("spawn")
        with ctx.Pool(workers, initializer=_enable_cache) as pool:
            yield from pool.imap_unordered(_task, tasks)
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def check_out_folder(out: str | os.PathLike) -> None:
    """Refuse to generate into anything but a missing or empty folder, or one this generator
    started (it holds `generate.json`): shards there of any other origin would be overwritten."""
    from maven_jax.data import DatasetError

    out = Path(out)
    if out.exists() and not out.is_dir():
        raise DatasetError(f"{out}: exists and is not a folder")
    if not out.is_dir() or (out / _RUN_FILE).exists():
        return
    names = sorted(p.name for p in out.iterdir())
    if names:
        shown = ", ".join(names[:3]) + (", ..." if len(names) > 3 else "")
        raise DatasetError(f"{out}: has no meta.json or {_RUN_FILE} but holds {len(names)} "
                           f"entries ({shown}); not generating over them: finish or remove "
                           f"that dataset, or choose another folder")


def generate(family: str, out, train: int | None = None, valid: int | None = None,
             test: int | None = None, seed: int = 0, workers: int = 1, preset: str = "small",
             steps: int | None = None) -> Path:
    """Generate (or resume) a dataset of `family` under `out`; returns the folder.

    Split sizes default to the preset's (`DEFAULT_SPLITS`); `steps` overrides the number of load
    steps of every trajectory. Existing shards of the same run are kept; a folder made with
    other parameters, or holding anything not made by this generator, is an error.
    """
    from maven_jax.data import (
        FIELDS,
        NODE_TYPES,
        DatasetError,
        atomic_write,
        shard_path,
        write_meta,
        write_shard,
    )

    mod = family_module(family)
    if preset not in mod.PRESETS:
        raise ValueError(f"unknown preset {preset!r}; known: {', '.join(mod.PRESETS)}")
    defaults = DEFAULT_SPLITS.get(preset, DEFAULT_SPLITS["small"])
    sizes = {s: (n if n is not None else d) for s, n, d in zip(SPLITS, (train, valid, test),
                                                              defaults)}
    out = Path(out)
    check_out_folder(out)
    out.mkdir(parents=True, exist_ok=True)
    run = {"family": family, "preset": preset, "seed": int(seed), "splits": sizes,
           "steps": steps}
    run_file = out / _RUN_FILE
    if run_file.exists():
        try:
            old = json.loads(run_file.read_text())
        except (OSError, ValueError) as e:  # JSONDecodeError, UnicodeDecodeError
            raise DatasetError(f"{run_file}: unreadable ({e}); remove the folder to start "
                               f"over") from None
        if not isinstance(old, dict) or not isinstance(old.get("infos"), dict):
            raise DatasetError(f"{run_file}: not a generator record; remove the folder to "
                               f"start over")
        diff = [f"{k} {old.get(k)!r} there, {v!r} now" for k, v in run.items() if old.get(k) != v]
        if diff:
            raise DatasetError(f"{out} holds a dataset made with other parameters ("
                               f"{'; '.join(diff)}); use another --out")
        record = old
    else:
        record = dict(run, infos={}, failures=[])
        atomic_write(run_file, json.dumps(record, indent=1))
    todo = []
    for split, n in sizes.items():
        for i in range(n):
            key = f"{split}/{i}"
            if shard_path(out, split, i, n).exists() and key in record["infos"]:
                continue
            todo.append((family, preset, int(seed), split, i, n, str(out), steps))
    slots = max(1, workers)
    tasks = [t + ((k % slots) + 1,) for k, t in enumerate(todo)]
    with tqdm(total=len(tasks), desc=f"{family} trajectories", unit="traj", position=0) as bar:
        for split, i, info, failures in _run_tasks(tasks, workers):
            record["infos"][f"{split}/{i}"] = info
            record["failures"].extend(failures)
            atomic_write(run_file, json.dumps(record, indent=1))
            bar.update(1)

    for split, n in sizes.items():
        if n == 0 and not shard_path(out, split, 0, 1).exists():
            write_shard(out, split, 0, 1, [], element_types=mod.ELEMENT_TYPES)
    first = next(iter(record["infos"].values()), None)
    stored = ["mesh_pos", "world_pos", "node_type", "cells_tet", "cells_hex", "obstacle_facets"]
    stored += list(mod.OUTPUTS)
    meta = {
        "format_version": 1,
        "name": f"{family}-{preset}",
        "units": UNITS[family],
        "dt": 1.0,
        "fields": {k: FIELDS[k] for k in stored},
        "node_types": NODE_TYPES,
        "element_types": list(mod.ELEMENT_TYPES),
        "splits": {s: {"num_trajectories": n, "num_shards": max(n, 1)} for s, n in sizes.items()},
        "source": {
            "generator": f"data_tools.generate/{family}",
            "seed": int(seed),
            "params": {
                "preset": preset,
                "steps": steps,
                "scene": mod.__name__,
                "example": first["params"] if first else None,
                "failures": record["failures"],
                "newton_iterations_per_step": _mean_iterations(record["infos"]),
            },
        },
    }
    write_meta(out, meta)
    return out


def _mean_iterations(infos: dict) -> float | None:
    its = [x for info in infos.values() for x in info["iterations"]]
    return float(np.mean(its)) if its else None


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m data_tools.generate", description=__doc__)
    p.add_argument("family", help=f"one of {', '.join(FAMILIES)}")
    p.add_argument("--out", required=True)
    p.add_argument("--train", type=int)
    p.add_argument("--valid", type=int)
    p.add_argument("--test", type=int)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--workers", type=int, default=1)
    p.add_argument("--preset", default="small")
    p.add_argument("--steps", type=int, help="load steps per trajectory (default: preset's)")
    a = p.parse_args(argv)
    for flag, value, least in (("--train", a.train, 0), ("--valid", a.valid, 0),
                               ("--test", a.test, 0), ("--workers", a.workers, 1),
                               ("--steps", a.steps, 2)):  # 3 frames: t-1, t, t+1
        if value is not None and value < least:
            p.error(f"{flag} must be at least {least}, got {value}")
    try:
        family_module(a.family)
        _enable_cache()
        out = generate(a.family, a.out, a.train, a.valid, a.test, a.seed, a.workers, a.preset,
                       a.steps)
    except ValueError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    except OSError as err:  # out of space, permissions: the shards written so far are kept
        print(f"error: {err.filename or a.out}: {err.strerror}; rerun to resume",
              file=sys.stderr)
        return 1
    print(f"dataset written to {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
