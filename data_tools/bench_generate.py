"""Generation benchmark: FEM cost per load step and per dataset (not a test).

`python -m data_tools.bench_generate` solves one `small` trajectory per family (seed 0) after a
compile warm-up and reports seconds per load step, Newton iterations and LU factorisations per
step; then generates N `mbd` trajectories with 2 worker processes (default N = 8) and reports
the measured wall time and its extrapolation to 100 trajectories. Writes
`docs/generator_benchmark.json` and `docs/generator_benchmark.md`.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np
from tqdm import tqdm

from data_tools.families import FAMILIES
from data_tools.generate import MAX_ATTEMPTS, family_module, generate, trajectory_seed


def _spec(family: str, preset: str = "small", seed: int = 0, params: dict | None = None,
          attempt: int = 0):
    """The family's scene of train trajectory 0 of dataset `seed` (its `attempt`), the sampled
    parameters updated with `params`."""
    mod = family_module(family)
    rng = np.random.default_rng(trajectory_seed(seed, "train", 0, attempt))
    return mod.build({**mod.sample_params(rng, preset), **(params or {})})


def _solve(spec, steps: int | None, label: str = ""):
    from data_tools.fem.solver import solve_path
    from data_tools.scenes.common import system_for

    t0 = time.perf_counter()
    system = system_for(spec)
    solve_path(system, spec.prescribed, spec.bodies, 1, spec.options)
    warm = time.perf_counter() - t0
    n = spec.num_frames if steps is None else min(int(steps), spec.num_frames)
    with tqdm(total=n, desc=f"{label} load steps", unit="step", disable=not label) as bar:
        t0, c0 = time.perf_counter(), time.process_time()
        out = solve_path(system, spec.prescribed, spec.bodies, n, spec.options, bar)
        wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    return out, wall, n, warm, cpu


def seconds_per_load_step(family: str, steps: int | None = None, preset: str = "small") -> float:
    """Mean wall seconds per load step of the family's seed-0 scene (first `steps` steps, all by
    default), compile excluded: the FEM reference cost for the learned model's speed."""
    _, wall, n, _, _ = _solve(_spec(family, preset), steps)
    return wall / n


def bench_family(family: str, preset: str = "small") -> dict:
    """Per-step figures of one full trajectory of `family`."""
    spec = _spec(family, preset)
    return _figures(family, spec, *_solve(spec, None, family))


def solve_trajectory(family: str, preset: str = "small", seed: int = 0,
                     params: dict | None = None, label: str = "") -> tuple[dict, dict]:
    """One whole trajectory of the family's seed-`seed` scene (the `preset`'s sampling, the
    sampled parameters updated with `params`, e.g. mbd's "divisions" and "frames"), timed as
    `bench_family` times it (compile excluded); a load step that fails moves on to the
    generator's next attempt (`generate.make_trajectory`). Returns (the trajectory dict as the
    generator writes it, `bench_family`'s figures and the attempt)."""
    from data_tools.fem.solver import StepFailed
    from data_tools.scenes.common import trajectory

    failed = []
    for attempt in range(MAX_ATTEMPTS):
        spec = _spec(family, preset, seed, params, attempt)
        try:
            solved = _solve(spec, None, label)
        except StepFailed as err:
            failed.append(err.record)
            continue
        traj, _ = trajectory(spec, solved[0])
        return traj, {**_figures(family, spec, *solved), "attempt": attempt}
    raise RuntimeError(f"{family}: {MAX_ATTEMPTS} attempts failed: {failed}")


def _figures(family: str, spec, out: dict, wall: float, n: int, warm: float,
             cpu: float) -> dict:
    its = np.asarray(out["iterations"])
    return {
        "family": family,
        "vertices": int(len(spec.problem.x0)),
        "cells": int(len(spec.problem.tets) + len(spec.problem.hexes)),
        "load_steps": n,
        "seconds_per_load_step": wall / n,
        "cpu_seconds_per_load_step": cpu / n,
        "newton_iterations_per_step": float(its.mean()),
        "max_newton_iterations": int(its.max()),
        "lu_factorizations_per_step": out["factorizations"] / n,
        "cutbacks": int(out["cutbacks"]),
        "max_penetration_over_element_size": float(out["max_penetration"]),
        "compile_and_first_step_seconds": warm,
        "trajectory_seconds": wall,
    }


def bench_dataset(n: int, workers: int = 2) -> dict:
    """Wall time of generating n mbd trajectories with `workers` processes (compile included)."""
    out = Path(tempfile.mkdtemp(prefix="bench_mbd_"))
    try:
        t0 = time.perf_counter()
        generate("mbd", out, n, 0, 0, seed=123, workers=workers, preset="small")
        wall = time.perf_counter() - t0
        run = json.loads((out / "generate.json").read_text())
    finally:
        shutil.rmtree(out, ignore_errors=True)
    steps = sum(len(i["iterations"]) for i in run["infos"].values())
    cpu = sum(i["cpu_seconds"] for i in run["infos"].values())
    return {
        "trajectories": n,
        "workers": workers,
        "load_steps": steps,
        "wall_seconds": wall,
        "worker_cpu_seconds": cpu,
        "failures": len(run["failures"]),
        "extrapolated_100_trajectories_minutes": wall / n * 100 / 60.0,
        # Workers are single-threaded: on two otherwise idle cores wall ~ CPU time / workers.
        "idle_estimate_100_trajectories_minutes": cpu / workers / n * 100 / 60.0,
    }


def _markdown(res: dict) -> str:
    lines = [
        "# Ground-truth generator benchmark",
        "",
        f"Machine: {res['machine']}. Command: `{res['command']}`. 1-min load average "
        f"{res['load_average_before']:.1f} before, {res['load_average_after']:.1f} after (the "
        "machine is shared; a load above the core count slows every figure here).",
        "",
        "| family | vertices | cells | steps | wall s / load step | CPU s / load step | "
        "Newton it. / step | LU / step | max pen. / h |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for f in res["families"]:
        lines.append(
            f"| {f['family']} | {f['vertices']} | {f['cells']} | {f['load_steps']} | "
            f"{f['seconds_per_load_step']:.3f} | {f['cpu_seconds_per_load_step']:.3f} | "
            f"{f['newton_iterations_per_step']:.2f} | "
            f"{f['lu_factorizations_per_step']:.2f} | "
            f"{f['max_penetration_over_element_size']:.4f} |"
        )
    d = res.get("mbd_dataset")
    if d:
        lines += [
            "",
            f"`mbd` dataset: {d['trajectories']} trajectories ({d['load_steps']} load steps) with "
            f"{d['workers']} workers in {d['wall_seconds']:.1f} s wall (compile included), "
            f"{d['failures']} failed attempts; extrapolated to 100 trajectories: "
            f"**{d['extrapolated_100_trajectories_minutes']:.1f} min** wall at this load. "
            f"The single-threaded workers used {d['worker_cpu_seconds']:.1f} CPU s, so on two "
            f"idle cores 100 trajectories take about "
            f"**{d['idle_estimate_100_trajectories_minutes']:.1f} min** (target < 30 min).",
        ]
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m data_tools.bench_generate")
    p.add_argument("--families", default=",".join(FAMILIES))
    p.add_argument("--mbd-trajectories", type=int, default=8)
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--out", default="docs")
    a = p.parse_args(argv)
    res = {
        "machine": f"{platform.machine()}, {os.cpu_count()} cores, {platform.python_version()}",
        "command": "python -m data_tools.bench_generate "
        f"--families {a.families} --mbd-trajectories {a.mbd_trajectories} --workers {a.workers}",
        "load_average_before": os.getloadavg()[0],
        "families": [bench_family(f) for f in a.families.split(",")],
    }
    if a.mbd_trajectories > 0:
        res["mbd_dataset"] = bench_dataset(a.mbd_trajectories, a.workers)
    res["load_average_after"] = os.getloadavg()[0]
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "generator_benchmark.json").write_text(json.dumps(res, indent=2) + "\n")
    (out / "generator_benchmark.md").write_text(_markdown(res))
    print(_markdown(res))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
