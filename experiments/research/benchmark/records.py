"""One benchmark record per (model, scene), the ground-truth solver's cost, the issue's targets,
and the whole run (`run`), which rewrites the JSON and Markdown after every record."""

from __future__ import annotations

import json
import statistics
import subprocess
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax
from tqdm import tqdm

from experiments import factory, train
from experiments import input_pipeline as ip
from experiments.configs import SCRIPTED_FIT, TARGET, get_config
from experiments.device import device_name
from experiments.research import provenance
from experiments.research.benchmark import report
from experiments.research.benchmark.scenes import (
    SCENES,
    BenchScene,
    data_spec,
    fitted_episode,
    init_variables,
)
from experiments.research.benchmark.timing import (
    LIMIT_PROBE,
    MATMUL_SHAPES,
    compile_fn,
    matmul_probe,
    matmul_throughput,
    paired_times,
    rollout_inputs,
    split_ms,
    step_flops,
)
from maven_jax.models import REGISTRY, get_model
from maven_jax.simulator import Simulator, model_config

SCHEMA_VERSION = 1
RECORD_KEYS = (
    "model", "scene", "device", "ms_per_step", "compile_s", "peak_mem_mb", "gflops_per_step",
    "achieved_gflops", "matmul_gflops", "train_steps_per_s", "fem_s_per_step",
)
# Issue 7's targets for MAVEN on the MBD-size scene.
MATMUL_FRACTION_TARGET = 0.5  # share of the square-matmul probe's throughput
SPEEDUP_TARGET = 10.0  # ground-truth solver s/step over model s/step
GPU_MS_TARGET = 2.0  # ms/step on a GPU


class Options(NamedTuple):
    """What one benchmark run measures and how long it spends on it."""

    jobs: tuple[tuple[str, str], ...] = tuple((m, s) for s in SCENES for m in (
        *REGISTRY, "maven@48x4", "maven@32x3", "mgn@42x3"))
    rollout_steps: int = 20  # T of the timed rollout
    repeats: int = 5  # median over this many rollouts / step calls
    train_steps: int = 3  # timed training steps (after one warm-up step)
    train_batch: int = get_config().train.batch_size  # windows per timed training step
    train_microbatch: int = get_config().train.microbatch  # windows per gradient chunk
    fem_steps: int | None = None  # ground-truth solver load steps (None = all, 0 = skip)
    latent: int | None = None  # None = the model's paper width
    layers: int | None = None  # None = 15


def parse_model(spec: str) -> tuple[str, tuple[int, int] | None]:
    """'maven' -> ('maven', None); 'maven@48x4' -> ('maven', (latent 48, layers 4))."""
    name, _, size = spec.partition("@")
    get_model(name)
    if not size:
        return name, None
    latent, _, layers = size.partition("x")
    if not (latent.isdigit() and layers.isdigit()):
        raise ValueError(f"model {spec!r}: expected NAME@LATENTxLAYERS, e.g. maven@48x4")
    return name, (int(latent), int(layers))


def simulator(model: str, family: str, latent: int | None = None,
              layers: int | None = None) -> Simulator:
    """The Simulator of a NAME or NAME@LATENTxLAYERS spec on the family's DataSpec, with the
    family's default vertex inputs and target (`configs.SCRIPTED_FIT`, `configs.TARGET`: what
    `make train` runs); a size in
    the spec wins over `latent` / `layers` (None: the model's paper size)."""
    name, size = parse_model(model)
    latent, layers = size or (latent, layers)
    overrides = {k: v for k, v in (("latent", latent), ("layers", layers)) if v}
    return Simulator(model_config(name, **overrides, scripted_fit=SCRIPTED_FIT[family],
                                  target=TARGET[family]), data_spec(family))


def train_rate(sim: Simulator, variables: dict, ep: ip.Episode, steps: int,
               batch: int, microbatch: int = 0) -> tuple[float, float]:
    """(steps/s, seconds of the first step = compile + one run) of the pipeline's jitted
    training step at `batch` windows of `ep`, the gradient `microbatch` windows at a time
    (state donated), from `variables` (no second init compile)."""
    windows = np.array([[0, 1 + t % (ep.num_frames - 2)] for t in range(batch)])
    batch = jax.device_put(ip.make_batch([ep], windows))
    tx = optax.adam(1e-4)
    v = jax.tree_util.tree_map(jnp.copy, variables)  # the step donates its state
    state = factory.train_state(tx, v, seed=0)
    step = train.make_train_step(sim, tx, microbatch=microbatch)
    t0 = time.perf_counter()
    state, metrics = jax.block_until_ready(step(state, batch))
    first_s = time.perf_counter() - t0
    times = []
    for _ in range(steps):
        t0 = time.perf_counter()
        state, metrics = jax.block_until_ready(step(state, batch))
        times.append(time.perf_counter() - t0)
    return 1.0 / statistics.median(times), first_s


def bench_record(model: str, bench: BenchScene, opts: Options, device: str) -> dict:
    """Every figure of one (model, scene): see `report.METHOD`."""
    sim = simulator(model, bench.name, opts.latent, opts.layers)
    ep = fitted_episode(sim, bench)
    phase, t0 = {}, time.perf_counter()

    def lap(part: str) -> None:
        nonlocal t0
        phase[part] = time.perf_counter() - t0
        t0 = time.perf_counter()

    variables = init_variables(sim, ep)
    lap("init")
    T = opts.rollout_steps
    args = jax.device_put((variables, ep.scene, *rollout_inputs(ep, T)))
    roll = compile_fn(sim.rollout, *args)
    run_s, probe_gflops = paired_times(roll.fn, args, matmul_probe(MATMUL_SHAPES[LIMIT_PROBE]),
                                       opts.repeats)
    _, info = roll.fn(*args)
    ms = 1e3 * statistics.median(run_s) / T
    lap("rollout")
    layers = sim.config.layers
    flops = step_flops(sim, ep)
    pair_fraction = [flops * T / t / 1e9 / g for t, g in zip(run_s, probe_gflops)]
    lap("flops")
    part_ms = split_ms(sim, variables, ep, opts.repeats)
    lap("split")
    steps_per_s, train_first_s = train_rate(sim, variables, ep, opts.train_steps,
                                            opts.train_batch, opts.train_microbatch)
    lap("train")
    gflops = flops / 1e9
    return {
        "model": sim.config.name,
        "variant": model,
        "scene": bench.name,
        "scene_description": bench.description,
        "device": device,
        "latent": sim.config.latent,
        "layers": layers,
        "num_params": sim.num_params(variables),
        "bucket": ep.scene.bucket._asdict(),
        "rollout_steps": T,
        "ms_per_step": ms,
        "compile_s": roll.compile_s,
        "peak_mem_mb": roll.peak_mem_mb,
        "gflops_per_step": gflops,
        "achieved_gflops": gflops / (ms / 1e3),
        "matmul_gflops": statistics.median(probe_gflops),
        "matmul_fraction": statistics.median(pair_fraction),
        "matmul_fraction_pairs": pair_fraction,
        "train_steps_per_s": steps_per_s,
        "train_first_step_s": train_first_s,
        "split_ms": part_ms,
        "split_share": {k: v / ms for k, v in part_ms.items()},
        "num_contacts_first_step": int(info.num_contacts[0]),
        "contact_overflow_steps": int(np.sum(np.asarray(info.contact_overflow) > 0)),
        "rollout_finite": bool(np.all(np.asarray(info.finite))),
        "fem_s_per_step": None,
        "speedup_vs_fem": None,
        "bench_phase_s": phase,
    }


def fem_seconds_per_step(family: str, steps: int | None) -> tuple[float | None, str]:
    """Ground-truth solver seconds per load step on the family's scene (its first `steps` load
    steps, all when None), and a note. Runs in a child process: the solver switches JAX to
    float64, which must not leak into the models."""
    if steps is not None and steps <= 0:
        return None, "skipped (--fem-steps 0)"
    code = ("import json, sys\n"
            "from data_tools.bench_generate import seconds_per_load_step\n"
            f"print(json.dumps(seconds_per_load_step({family!r}, steps={steps!r})))\n")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    if proc.returncode != 0:
        last = (proc.stderr.strip().splitlines() or ["no output"])[-1]
        return None, f"not measured: the solver failed ({last})"
    note = "whole trajectory" if steps is None else f"first {steps} load steps"
    return float(json.loads(proc.stdout.strip().splitlines()[-1])), note


def targets(records: Sequence[dict]) -> dict:
    """Issue 7's targets for MAVEN on the MBD-size scene, with this run's figures."""
    rec = next((r for r in records if r["variant"] == "maven" and r["scene"] == "mbd"), None)
    if rec is None:
        return {}
    fem = rec["fem_s_per_step"]
    return {
        "maven_mbd_matmul_fraction": rec["matmul_fraction"],
        "maven_mbd_matmul_fraction_target": MATMUL_FRACTION_TARGET,
        "maven_mbd_speedup_vs_fem": rec["speedup_vs_fem"],
        "maven_mbd_speedup_target": SPEEDUP_TARGET,
        "maven_mbd_ms_per_step": rec["ms_per_step"],
        "maven_mbd_gpu_ms_target": GPU_MS_TARGET,
        # the speed-up target's step budget, and the fastest step this machine allows for the
        # model's FLOPs (every FLOP at the square-matmul probe's rate)
        "maven_mbd_budget_ms": None if fem is None else 1e3 * fem / SPEEDUP_TARGET,
        "maven_mbd_gflops_per_step": rec["gflops_per_step"],
        "maven_mbd_flop_floor_ms": 1e3 * rec["gflops_per_step"] / rec["matmul_gflops"],
        # every MAVEN size of the run on the same scene (e.g. the Pareto front's 32 x 3)
        "maven_mbd_speedups": {r["variant"]: r["speedup_vs_fem"] for r in records
                               if r["model"] == "maven" and r["scene"] == "mbd"},
    }


def run(opts: Options, out_json: Path, out_md: Path, command: str,
        scenes: dict[str, BenchScene] | None = None) -> dict:
    """Measure every (model, scene) of `opts`; rewrite the JSON and Markdown after each record.
    `scenes` replaces the paper-size `SCENES` (keys are dataset families, e.g. a miniature)."""
    device = device_name()
    matmul = matmul_throughput(repeats=opts.repeats)
    result = {
        "schema_version": SCHEMA_VERSION,
        "created": time.strftime("%Y-%m-%d %H:%M:%S %Z"),
        "command": command,
        "device": device,
        "jax_version": jax.__version__,
        "backend": jax.default_backend(),
        "options": opts._asdict(),
        "matmul_gflops": matmul,
        "matmul_limit_probe": LIMIT_PROBE,
        "fem": {},
        "records": [],
        "targets": {},
        # the commit and the hash of the code timed (docs_check: stale when the code changed)
        "provenance": provenance.record(report.CODE, command),
    }
    frames = opts.rollout_steps + 2
    names = tuple(dict.fromkeys(s for _, s in opts.jobs))
    scenes = scenes or {name: SCENES[name](frames) for name in names}
    for name in tqdm(scenes, desc="ground-truth solver", disable=opts.fem_steps == 0):
        sec, note = fem_seconds_per_step(name, opts.fem_steps)
        result["fem"][name] = {"s_per_step": sec, "note": note}
    for model, name in tqdm(opts.jobs, desc="benchmark"):
        t0 = time.perf_counter()
        rec = bench_record(model, scenes[name], opts, device)
        rec["bench_wall_s"] = time.perf_counter() - t0
        fem = result["fem"][name]["s_per_step"]
        rec["fem_s_per_step"] = fem
        rec["speedup_vs_fem"] = None if fem is None else fem / (rec["ms_per_step"] / 1e3)
        result["records"].append(rec)
        result["targets"] = targets(result["records"])
        report.write_outputs(result, out_json, out_md)
    report.write_outputs(result, out_json, out_md)
    return result
