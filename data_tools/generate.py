"""Generate a ground-truth dataset: `python -m data_tools.generate FAMILY --out DIR ...`.

Trajectories are independent: each is solved from its own seed (dataset seed, split, index,
attempt), so a dataset is reproducible and can be resumed: every trajectory is one shard,
written atomically, and shards already on disk are kept. A trajectory whose load step fails
after all cutbacks is recorded in `meta.json` (`source.params.failures`) and replaced by the
next attempt with a new seed; a failed frame never enters the data. `meta.json` is written last.

`--shard i/n` solves only part i of n into a shared --out (a Slurm array, Ray tasks, n machines),
each part keeping its own record file; `--finalize` then checks that every trajectory is there,
made with the same arguments, and writes meta.json (docs/generator.md, "Sharded generation").
"""

from __future__ import annotations

import argparse
import importlib
import json
import multiprocessing as mp
import os
import re
import sys
import time
import uuid
from pathlib import Path

import numpy as np
from tqdm import tqdm

from data_tools.families import DEFAULT_SPLITS, FAMILIES, OUTPUTS, SPLITS, UNITS
from maven_jax.cache import enable_compilation_cache

MAX_ATTEMPTS = 5
_RUN_FILE = "generate.json"
_RUN_KEYS = ("family", "preset", "seed", "splits", "steps", "shards")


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


def parse_shard(text: str) -> tuple[int, int]:
    """`"i/n"` -> (i, n) with 0 <= i < n, or a one-line ValueError."""
    m = re.fullmatch(r"(\d+)/(\d+)", text)
    if not m or not int(m[1]) < int(m[2]):
        raise ValueError(f"--shard must be i/n with 0 <= i < n (e.g. 0/3), got {text!r}")
    return int(m[1]), int(m[2])


def _trajectory_keys(sizes: dict) -> list[tuple[str, int]]:
    """Every trajectory of a run, in split order (train 0.., valid 0.., test 0..)."""
    return [(s, i) for s in SPLITS for i in range(sizes[s])]


def shard_part(sizes: dict, shard: int, shards: int) -> list[tuple[str, int]]:
    """The trajectories of part `shard` of `shards`: every `shards`-th one in split order, so
    every part gets a mix of the splits."""
    return _trajectory_keys(sizes)[shard::shards]


def _part_file(out: Path, shard: int, shards: int) -> Path:
    return out / f"generate-shard-{shard:05d}-of-{shards:05d}.json"


def _own_temp(name: str) -> bool:
    """A temp file of a generator record being written (possibly by another part right now)."""
    return name.startswith(".") and name.endswith(".tmp") and name.lstrip(".").startswith(
        "generate")


def _listed(names: list[str], most: int) -> str:
    """The first `most` names, comma-separated, then "..." if there are more."""
    return ", ".join(names[:most]) + (", ..." if len(names) > most else "")


def check_out_folder(out: str | os.PathLike) -> None:
    """Refuse to generate into anything but a missing or empty folder, or one this generator
    started (it holds `generate.json`): shards there of any other origin would be overwritten."""
    from maven_jax.data import DatasetError

    out = Path(out)
    if out.exists() and not out.is_dir():
        raise DatasetError(f"{out}: exists and is not a folder")
    if not out.is_dir() or (out / _RUN_FILE).exists():
        return
    names = sorted(p.name for p in out.iterdir() if not _own_temp(p.name))
    if names:
        raise DatasetError(f"{out}: has no meta.json or {_RUN_FILE} but holds {len(names)} "
                           f"entries ({_listed(names, 3)}); not generating over them: finish "
                           f"or remove that dataset, or choose another folder")


def _run_params(family: str, preset: str, sizes: tuple, seed: int, steps, shards) -> tuple:
    """(scene module, run parameters): what every part of one dataset must agree on."""
    mod = family_module(family)
    if preset not in mod.PRESETS:
        raise ValueError(f"unknown preset {preset!r}; known: {', '.join(mod.PRESETS)}")
    defaults = DEFAULT_SPLITS.get(preset, DEFAULT_SPLITS["small"])
    splits = {s: (n if n is not None else d) for s, n, d in zip(SPLITS, sizes, defaults)}
    return mod, {"family": family, "preset": preset, "seed": int(seed), "splits": splits,
                 "steps": steps, "shards": shards}


def _read_record(path: Path, run: dict | None, redo: str) -> dict:
    """A generator record (generate.json or one part's), checked against `run` when given."""
    from maven_jax.data import DatasetError

    try:
        old = json.loads(path.read_text())
    except (OSError, ValueError) as e:  # JSONDecodeError, UnicodeDecodeError
        raise DatasetError(f"{path}: unreadable ({e}); {redo}") from None
    if (not isinstance(old, dict) or not isinstance(old.get("infos"), dict)
            or not isinstance(old.get("failures"), list)):
        raise DatasetError(f"{path}: not a generator record; {redo}")
    if run is not None:
        diff = [f"{k} {old.get(k)!r} there, {run[k]!r} now" for k in _RUN_KEYS
                if old.get(k) != run[k]]
        if diff:
            where = path.parent if path.name == _RUN_FILE else path
            raise DatasetError(f"{where} holds a dataset made with other parameters ("
                               f"{'; '.join(diff)}); use another --out")
    return old


def _open_run(out: Path, run: dict) -> dict:
    """`out/generate.json`, created once or checked against `run`. Parts of one dataset may
    start at the same moment: the file is linked into place, so the first one wins whole and
    the others compare their arguments with it."""
    from maven_jax.data import atomic_write

    path = out / _RUN_FILE
    if not path.exists():
        tmp = atomic_write(out / f".{_RUN_FILE}.{uuid.uuid4().hex}.tmp",
                           json.dumps(dict(run, infos={}, failures=[]), indent=1))
        try:
            os.link(tmp, path)
        except FileExistsError:
            pass
        except OSError:  # a file system without hard links: rename (last writer wins)
            if not path.exists():
                os.replace(tmp, path)
        finally:
            tmp.unlink(missing_ok=True)
    return _read_record(path, run, "remove the folder to start over")


def generate(family: str, out, train: int | None = None, valid: int | None = None,
             test: int | None = None, seed: int = 0, workers: int = 1, preset: str = "small",
             steps: int | None = None, shard: tuple[int, int] | None = None) -> Path:
    """Generate (or resume) a dataset of `family` under `out`; returns the folder.

    Split sizes default to the preset's (`DEFAULT_SPLITS`); `steps` overrides the number of load
    steps of every trajectory. Existing shards of the same run are kept; a folder made with
    other parameters, or holding anything not made by this generator, is an error. With
    `shard=(i, n)` only part i of n is solved (`shard_part`) and `finalize` writes meta.json.
    """
    from maven_jax.data import atomic_write, shard_path

    if shard is not None:
        parse_shard(f"{shard[0]}/{shard[1]}")
    mod, run = _run_params(family, preset, (train, valid, test), seed, steps,
                           shard[1] if shard else None)
    out = Path(out)
    check_out_folder(out)
    out.mkdir(parents=True, exist_ok=True)
    record = _open_run(out, run)
    keys, record_file = _trajectory_keys(run["splits"]), out / _RUN_FILE
    if shard is not None:  # this part's own record: no other process writes it
        keys, record_file = shard_part(run["splits"], *shard), _part_file(out, *shard)
        record = (_read_record(record_file, run, "remove it to redo this part")
                  if record_file.exists() else dict(run, shard=list(shard), infos={}, failures=[]))
    sizes = run["splits"]
    todo = [(family, preset, int(seed), split, i, sizes[split], str(out), steps)
            for split, i in keys
            if not (shard_path(out, split, i, sizes[split]).exists()
                    and f"{split}/{i}" in record["infos"])]
    slots = max(1, workers)
    tasks = [t + ((k % slots) + 1,) for k, t in enumerate(todo)]
    desc = f"{family} trajectories" + (f" (shard {shard[0]}/{shard[1]})" if shard else "")
    with tqdm(total=len(tasks), desc=desc, unit="traj", position=0) as bar:
        for split, i, info, failures in _run_tasks(tasks, workers):
            record["infos"][f"{split}/{i}"] = info
            record["failures"].extend(failures)
            atomic_write(record_file, json.dumps(record, indent=1))
            bar.update(1)
    if shard is None:
        _write_dataset_meta(out, mod, run, record)
    return out


def finalize(family: str, out, train: int | None = None, valid: int | None = None,
             test: int | None = None, seed: int = 0, preset: str = "small",
             steps: int | None = None) -> Path:
    """After every `shard=(i, n)` part: check that each trajectory is on disk and recorded by
    its part with the same arguments, merge the part records into generate.json and write
    meta.json. A missing trajectory is a one-line error naming it and the parts to rerun."""
    from maven_jax.data import DatasetError, atomic_write, shard_path

    out = Path(out)
    path = out / _RUN_FILE
    if not path.is_file():
        raise DatasetError(f"{path}: missing; run the --shard i/n parts into {out} first")
    shards = _read_record(path, None, "remove the folder to start over").get("shards")
    if not isinstance(shards, int) or isinstance(shards, bool) or shards < 1:
        raise DatasetError(f"{out}: not made with --shard; rerun it without --finalize to "
                           f"resume it")
    mod, run = _run_params(family, preset, (train, valid, test), seed, steps, shards)
    _read_record(path, run, "remove the folder to start over")
    sizes = run["splits"]
    infos, failures, missing = {}, [], []
    for part in range(shards):
        file = _part_file(out, part, shards)
        rec = (_read_record(file, run, "remove it and rerun that part") if file.exists()
               else {"infos": {}, "failures": []})
        failures += rec["failures"]
        for split, i in shard_part(sizes, part, shards):
            key = f"{split}/{i}"
            if key in rec["infos"] and shard_path(out, split, i, sizes[split]).exists():
                infos[key] = rec["infos"][key]
            else:
                missing.append((key, part))
    order = [f"{s}/{i}" for s, i in _trajectory_keys(sizes)]
    rank = {k: n for n, k in enumerate(order)}  # failures in the order of an unsharded run
    if missing:
        names = sorted((k for k, _ in missing), key=rank.get)
        parts = [f"{p}/{shards}" for p in sorted({p for _, p in missing})]
        raise DatasetError(f"{out}: {len(missing)} of {len(order)} trajectories missing "
                           f"({_listed(names, 10)}); rerun --shard {_listed(parts, 10)}, then "
                           f"--finalize")
    failures.sort(key=lambda f: (rank.get(f"{f.get('split')}/{f.get('index')}", len(order)),
                                 f.get("attempt", 0)))
    record = dict(run, infos={k: infos[k] for k in order}, failures=failures)
    atomic_write(path, json.dumps(record, indent=1))
    _write_dataset_meta(out, mod, run, record)
    return out


def _write_dataset_meta(out: Path, mod, run: dict, record: dict) -> None:
    """Empty shards for empty splits, then meta.json (last), from a complete record."""
    from maven_jax.data import FIELDS, NODE_TYPES, shard_path, write_meta, write_shard

    family, preset, sizes = run["family"], run["preset"], run["splits"]
    for split, n in sizes.items():
        if n == 0 and not shard_path(out, split, 0, 1).exists():
            write_shard(out, split, 0, 1, [], element_types=mod.ELEMENT_TYPES)
    infos = [record["infos"][f"{s}/{i}"] for s, i in _trajectory_keys(sizes)]  # split order
    stored = ["mesh_pos", "world_pos", "node_type", "cells_tet", "cells_hex", "obstacle_facets"]
    stored += list(OUTPUTS[family])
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
            "seed": run["seed"],
            "params": {
                "preset": preset,
                "steps": run["steps"],
                "scene": mod.__name__,
                "example": infos[0]["params"] if infos else None,
                "failures": record["failures"],
                "newton_iterations_per_step": _mean_iterations(infos),
            },
        },
    }
    write_meta(out, meta)


def _mean_iterations(infos: list) -> float | None:
    its = [x for info in infos for x in info["iterations"]]
    return float(np.mean(its)) if its else None


def _glue_shard(argv: list[str]) -> list[str]:
    """`--shard -1/3` -> `--shard=-1/3`, so that argparse reads a negative part as a value."""
    out, it = [], iter(argv)
    for arg in it:
        out.append(f"--shard={next(it, '')}" if arg == "--shard" else arg)
    return out


def parse_args(argv=None) -> tuple[argparse.Namespace, tuple[int, int] | None]:
    """The command line, checked: (arguments, the --shard part (I, N) or None)."""
    p = argparse.ArgumentParser(prog="python -m data_tools.generate", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("family", help=f"one of {', '.join(FAMILIES)}")
    p.add_argument("--out", required=True, help="dataset folder")
    for split in SPLITS:
        p.add_argument(f"--{split}", type=int, help="trajectories (default: the preset's)")
    p.add_argument("--seed", type=int, default=0, help="dataset seed (default 0)")
    p.add_argument("--workers", type=int, default=1, help="worker processes (default 1)")
    sizes = ", ".join(f"{k} {'/'.join(map(str, v))}" for k, v in DEFAULT_SPLITS.items())
    p.add_argument("--preset", default="small",
                   help=f"scene size and train/valid/test trajectories: {sizes} (default "
                        f"small; docs/generator.md)")
    p.add_argument("--steps", type=int, help="load steps per trajectory (default: preset's)")
    p.add_argument("--shard", metavar="I/N",
                   help="solve only part I of N (0 <= I < N: every N-th trajectory from the "
                        "I-th) into the shared --out; no meta.json until --finalize")
    p.add_argument("--finalize", action="store_true",
                   help="once every --shard part is done: check that every trajectory is there, "
                        "made with these same arguments, merge the part records into "
                        "generate.json and write meta.json")
    a = p.parse_args(_glue_shard(list(sys.argv[1:] if argv is None else argv)))
    for flag, value, least in (("--train", a.train, 0), ("--valid", a.valid, 0),
                               ("--test", a.test, 0), ("--workers", a.workers, 1),
                               ("--steps", a.steps, 2)):  # 3 frames: t-1, t, t+1
        if value is not None and value < least:
            p.error(f"{flag} must be at least {least}, got {value}")
    shard = None
    if a.shard is not None:
        if a.finalize:
            p.error("--shard and --finalize exclude each other: run the parts, then --finalize")
        try:
            shard = parse_shard(a.shard)
        except ValueError as err:
            p.error(str(err))
    return a, shard


def main(argv=None) -> int:
    a, shard = parse_args(argv)
    try:
        family_module(a.family)
        if a.finalize:
            out = finalize(a.family, a.out, a.train, a.valid, a.test, a.seed, a.preset, a.steps)
        else:
            _enable_cache()
            out = generate(a.family, a.out, a.train, a.valid, a.test, a.seed, a.workers,
                           a.preset, a.steps, shard)
    except ValueError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    except OSError as err:  # out of space, permissions: the shards written so far are kept
        print(f"error: {err.filename or a.out}: {err.strerror}; rerun to resume",
              file=sys.stderr)
        return 1
    if shard is not None:
        print(f"part {shard[0]}/{shard[1]} written to {out}; once every part is done, run "
              f"the same command with --finalize instead of --shard")
    else:
        print(f"dataset written to {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
