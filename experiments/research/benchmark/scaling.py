"""Scaling study: how the ground-truth solver and the learned models slow down as the mesh grows.

    python -m experiments.research.benchmark.scaling [--quick] [--frames N] [--sizes 1x,2x]
                                                     [--models maven@32x3,mgn] [--repeats R]
                                                     [--untrained-output] [--report-only]

(`make bench-scaling [QUICK=1]`.) The MBD bar (`data_tools.scenes.mbd`, seed 0, the `small`
preset's sampling) refined to about 1, 2, 4 and 8 times its 615 vertices (`SIZES`: hex cells
along the length, width and thickness; the die is refined along the bar, the load path is the
preset's). Per size:

- the solver solves the whole trajectory in a child process (it switches JAX to float64, which
  must not leak into the models), timed as `data_tools.bench_generate` times it: wall s per load
  step with the compile excluded, Newton iterations per step;
- that trajectory becomes the models' input (`scenes.BenchScene`), so the contact pairs are
  the real scene's: per model its pair slots are sized from the trajectory's frames as training
  sizes them (`scenes.fitted_episode`), and the jitted `Simulator.rollout` over the trajectory's
  frames is timed (`timing.compile_fn`, `timing.median_time`) with XLA's peak memory; the
  parameters are untrained, with the output normaliser's spread zeroed (`quiet_output`) so the
  rollout stays near the solved frames and their contacts (`--untrained-output`: without).

Then, per series, the least-squares slope of log time against log vertices, and the size where
each model's s/step equals the solver's (from the two fits; marked when it lies outside the
measured sizes). Writes `docs/benchmarks_scaling.json` (with `provenance`),
`docs/benchmarks_scaling.md` and `docs/figures/scaling.png`. Times are reported, never asserted.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path
from typing import NamedTuple

import numpy as np

from maven_jax.xla import jit

# The source files the study times: its JSON records their hash (`provenance`), and
# `experiments.research.docs_check` reports the JSON as stale once they change.
CODE = ("maven_jax/**/*.py", "!maven_jax/io.py",  # io.py: mesh files and results, untimed
        "data_tools/fem/*.py", "data_tools/scenes/mbd.py")
SCHEMA_VERSION = 1
# The bar's hex cells (length, width, thickness) of each size: 615, 1,224, 2,440, 4,914 vertices.
SIZES = {"1x": (40, 4, 2), "2x": (50, 5, 3), "4x": (60, 7, 4), "8x": (90, 8, 5)}
MODELS = ("maven@32x3", "mgn@42x3", "maven", "mgn")  # the small presets, then the paper sizes
QUICK = dict(sizes=("1x", "2x"), models=("maven@32x3", "mgn@42x3"), repeats=2)
OUT_JSON = Path("docs/benchmarks_scaling.json")
OUT_MD = Path("docs/benchmarks_scaling.md")
OUT_PNG = Path("docs/figures/scaling.png")
FEM = "fem"  # the solver's series name in `fits`

METHOD = (
    "FEM s/step: `data_tools.bench_generate.solve_trajectory`: after a one-step warm-up (the "
    "compile), the whole trajectory's wall seconds over its load steps, in a child process; "
    "Newton it./step: its mean.",
    "ms/step: the jitted `Simulator.rollout` (`lax.scan`) over the trajectory's frames after "
    "compile, median of the repeats with `block_until_ready`; untrained parameters with "
    "normalisers from frame 1 (`scenes.init_variables`), as the speed benchmark times them, "
    "the output normaliser's spread zeroed by default (`quiet_output`: the same arithmetic, "
    "but the prediction stays at the model-free predictor it corrects, the scripted fit, so "
    "the rollout stays near the solved frames and their contacts instead of wandering off as "
    "an untrained network's does; `--untrained-output` times the plain one); peak MB: XLA's "
    "buffer assignment of that executable.",
    "Pairs: contact pairs per frame of the solved trajectory found by the model's own search at "
    "its fitted slots (`input_pipeline.fit_capacity`, mean / most); rollout pairs: those of the "
    "timed rollout (`RolloutInfo.num_contacts`). A rollout that dropped pairs "
    "(`RolloutInfo.contact_overflow`) is not a result: it is shown, and left out of the fits.",
    "Slopes: least squares of log(s/step) against log(bar vertices) over the sizes of a series; "
    "crossover: where a model's fitted s/step equals the solver's fitted s/load step "
    "(speed-up 1x; 10x: where it is ten times faster), extrapolated when outside the sizes "
    "measured.",
)


class Options(NamedTuple):
    """What one scaling run measures."""

    sizes: tuple[str, ...] = tuple(SIZES)
    models: tuple[str, ...] = MODELS
    frames: int | None = None  # load steps per trajectory (None: the sampled scene's)
    repeats: int = 3  # timed rollouts per model and size (median), after one warm-up
    quiet_output: bool = True  # the output normaliser's spread zeroed (`quiet_output`)
    preset: str = "small"
    seed: int = 0


# ---------------------------------------------------------------- the solver (child process)

def solve_command(cells: Sequence[int], opts: Options, out: Path) -> list[str]:
    """The child process that solves one size: writes the trajectory to `out` (npz) and prints
    the solver's figures as JSON on its last line."""
    params = {"divisions": [int(n) for n in cells]}
    if opts.frames is not None:
        params["frames"] = int(opts.frames)
    code = ("import json, numpy as np\n"
            "from data_tools.bench_generate import solve_trajectory\n"
            f"traj, fig = solve_trajectory('mbd', {opts.preset!r}, {opts.seed!r}, {params!r})\n"
            f"np.savez({str(out)!r}, **traj)\n"
            "print(json.dumps(fig))\n")
    return [sys.executable, "-c", code]


def solve(cells: Sequence[int], opts: Options) -> tuple[dict, dict]:
    """(trajectory dict in float32 / int32, the solver's figures) of the bar with `cells`."""
    with tempfile.TemporaryDirectory(prefix="scaling_") as tmp:
        out = Path(tmp) / "traj.npz"
        proc = subprocess.run(solve_command(cells, opts, out), capture_output=True, text=True)
        if proc.returncode != 0:
            last = (proc.stderr.strip().splitlines() or ["no output"])[-1]
            raise RuntimeError(f"the solver failed on cells {tuple(cells)}: {last}")
        with np.load(out) as z:
            traj = {k: z[k].astype(np.float32 if z[k].dtype.kind == "f" else np.int32)
                    for k in z.files}
    return traj, json.loads(proc.stdout.strip().splitlines()[-1])


# ---------------------------------------------------------------- the models

def bench_scene(traj: dict, cells: Sequence[int]):
    """The solved trajectory as the models' input."""
    from experiments.research.benchmark.scenes import BenchScene
    from maven_jax.data import NodeType

    bar = int(np.sum(traj["node_type"] != NodeType.OBSTACLE))
    die = len(traj["node_type"]) - bar
    nx, ny, nz = cells
    return BenchScene("mbd", traj, f"solved mbd bar {nx + 1}x{ny + 1}x{nz + 1} vertices / "
                                   f"{nx * ny * nz} hex8 + {die}-vertex quad die")


def data_pairs(sim, ep) -> dict:
    """Contact pairs per frame of the episode's own (solved) frames at its slots: mean, most,
    frames whose search overflowed."""
    import jax

    if not sim.capacity(ep.scene):
        return {"mean": 0.0, "max": 0, "overflow_frames": 0}

    @jit
    def counts(scene, frames):
        def one(pos):
            c = sim.contacts(scene, pos)
            return c.count, c.overflow > 0
        return jax.lax.map(one, frames)

    n, over = jax.device_get(counts(ep.scene, ep.world_pos[:ep.num_frames]))
    return {"mean": float(np.mean(n)), "max": int(np.max(n)), "overflow_frames": int(over.sum())}


def quiet_output(variables: dict) -> dict:
    """`variables` with the target normaliser's spread zeroed: its std falls to its floor (1 %
    of the mean's size, `nn.norm_std`), so an untrained network's output moves the prediction
    by little more than the target's mean: the rollout follows the model-free predictor the
    target corrects (the scripted fit where `model.target` is "fit") and stays near the data's
    contacts. Every product of the step is computed all the same."""
    import jax.numpy as jnp

    target = variables["norm"]["target"]
    return {**variables, "norm": {**variables["norm"],
                                  "target": target._replace(m2=jnp.zeros_like(target.m2))}}


def model_record(model: str, bench, repeats: int, quiet: bool = True) -> dict:
    """ms/step, compile, peak memory and contact pairs of `model`'s rollout of the whole
    solved trajectory (`quiet`: with `quiet_output`)."""
    import jax

    from experiments.research.benchmark.records import simulator
    from experiments.research.benchmark.scenes import fitted_episode, init_variables
    from experiments.research.benchmark.timing import compile_fn, median_time, rollout_inputs

    sim = simulator(model, bench.name)
    ep = fitted_episode(sim, bench)
    variables = init_variables(sim, ep)
    if quiet:
        variables = quiet_output(variables)
    steps = ep.num_frames - 2
    args = jax.device_put((variables, ep.scene, *rollout_inputs(ep, steps)))
    roll = compile_fn(sim.rollout, *args)
    seconds = median_time(roll.fn, *args, repeats=repeats)
    _, info = jax.device_get(roll.fn(*args))
    overflow = int(np.sum(np.asarray(info.contact_overflow) > 0))
    finite = bool(np.all(info.finite))
    return {
        "variant": model,
        "model": sim.config.name,
        "latent": sim.config.latent,
        "layers": sim.config.layers,
        "num_params": sim.num_params(variables),
        "bucket": ep.scene.bucket._asdict(),
        "contact_slots": int(sim.capacity(ep.scene)),
        "rollout_steps": steps,
        "ms_per_step": 1e3 * seconds / steps,
        "compile_s": roll.compile_s,
        "peak_mem_mb": roll.peak_mem_mb,
        "data_pairs": data_pairs(sim, ep),
        "rollout_pairs": {"mean": float(np.mean(info.num_contacts)),
                          "max": int(np.max(info.num_contacts))},
        "rollout_overflow_steps": overflow,
        "rollout_finite": finite,
        "valid": overflow == 0 and finite,
    }


# ---------------------------------------------------------------- fits

def fit_power_law(x: Sequence[float], y: Sequence[float]) -> dict | None:
    """y = exp(intercept) x^slope by least squares of log y on log x; None under 2 sizes."""
    if len(x) < 2 or len(set(x)) < 2:
        return None
    slope, intercept = np.polyfit(np.log(np.asarray(x, float)), np.log(np.asarray(y, float)), 1)
    return {"slope": float(slope), "intercept": float(intercept)}


def power_law(fit: dict, x):
    return np.exp(fit["intercept"]) * np.asarray(x, float) ** fit["slope"]


def crossover(model: dict, fem: dict, speedup: float = 1.0) -> float | None:
    """The vertices where the solver's fitted s/step is `speedup` times the model's fitted one
    (power laws `fit_power_law`); None when the slopes are equal (no crossing)."""
    ds = fem["slope"] - model["slope"]
    if abs(ds) < 1e-12:
        return None
    return float(math.exp((math.log(speedup) + model["intercept"] - fem["intercept"]) / ds))


def analyse(sizes: Sequence[dict]) -> dict:
    """Per series (the solver and each model's valid rollouts) its fit over the sizes, and per
    model the crossovers with the solver (1x and 10x), each with whether it was extrapolated and
    on which side the model is the faster."""
    series = {FEM: [(s["bar_vertices"], s["fem"]["seconds_per_load_step"]) for s in sizes]}
    for s in sizes:
        for r in s["models"]:
            if r["valid"]:
                series.setdefault(r["variant"], []).append((s["bar_vertices"],
                                                            r["ms_per_step"] / 1e3))
    fits = {name: {"points": len(pts), **(fit_power_law(*zip(*pts)) or {})}
            for name, pts in series.items() if pts}
    measured = [s["bar_vertices"] for s in sizes]
    lo, hi = min(measured, default=0), max(measured, default=0)
    fem = fits[FEM] if "slope" in fits.get(FEM, {}) else None
    cross = {}
    for name, fit in fits.items():
        if name == FEM or "slope" not in fit or fem is None:
            continue
        faster = ("above" if fem["slope"] > fit["slope"] else "below")
        cross[name] = {}
        for key, k in (("speedup_1x", 1.0), ("speedup_10x", 10.0)):
            v = crossover(fit, fem, k)
            cross[name][key] = None if v is None else {
                "bar_vertices": v, "extrapolated": not lo <= v <= hi, "model_faster": faster}
    return {"fits": fits, "crossovers": cross}


# ---------------------------------------------------------------- report

def _f(v, spec: str = ".2f") -> str:
    return "n/a" if v is None or (isinstance(v, float) and not math.isfinite(v)) \
        else format(v, spec)


def _cross_cell(c: dict | None, lo: float, hi: float) -> str:
    if c is None:
        return "none (equal slopes)"
    v = c["bar_vertices"]
    where = (f"extrapolated, outside {lo:,}-{hi:,}" if c["extrapolated"] else "within the sizes")
    shown = f"{v:,.0f}" if 1 <= v < 1e9 else f"{v:.2g}"
    return f"{shown} ({where}; the model faster {c['model_faster']} it)"


def size_table(s: dict) -> list[str]:
    """One size's table: the solver, then each model."""
    fem = s["fem"]
    sec = fem["seconds_per_load_step"]
    lines = [f"### {s['name']}: {s['bar_vertices']:,} bar vertices, cells "
             f"{' x '.join(map(str, s['cells']))}", "",
             f"{s['description']}; {fem['load_steps']} load steps (attempt {fem['attempt']}); "
             f"FEM **{_f(sec, '.3f')} s/load step** ({_f(fem['cpu_seconds_per_load_step'], '.3f')}"
             f" CPU s), {_f(fem['newton_iterations_per_step'])} Newton it./step, "
             f"{_f(fem['lu_factorizations_per_step'])} LU/step, compile and first step "
             f"{_f(fem['compile_and_first_step_seconds'], '.1f')} s.", "",
             "| model | latent x layers | params | ms/step | speed-up vs FEM | compile s | peak MB "
             "| pair slots | pairs / frame (mean / most) | rollout pairs (mean / most) "
             "| dropped pairs |",
             "| --- | --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | --- |"]
    for r in s["models"]:
        dp, rp = r["data_pairs"], r["rollout_pairs"]
        dropped = ("none" if r["valid"] else
                   f"{r['rollout_overflow_steps']} steps: not a result" if
                   r["rollout_overflow_steps"] else "non-finite rollout: not a result")
        lines.append(
            f"| {r['variant']} | {r['latent']} x {r['layers']} | {r['num_params']:,} "
            f"| {_f(r['ms_per_step'])} | {_f(sec / (r['ms_per_step'] / 1e3), '.1f')} "
            f"| {_f(r['compile_s'], '.1f')} | {_f(r['peak_mem_mb'], '.1f')} "
            f"| {r['contact_slots']} | {_f(dp['mean'], '.0f')} / {dp['max']} "
            f"| {_f(rp['mean'], '.0f')} / {rp['max']} | {dropped} |")
    return lines


def markdown(result: dict, figure: str | None = None) -> str:
    """docs/benchmarks_scaling.md: how it was made, the fits and crossovers, one table per size."""
    sizes = result["sizes"]
    measured = [s["bar_vertices"] for s in sizes]
    lo, hi = min(measured, default=0), max(measured, default=0)
    commit = (result.get("provenance") or {}).get("commit")
    at = f" at commit `{commit[:7]}`" if commit else ""
    m, o = result["machine"], result["options"]
    frames = ("" if o.get("frames") is None else
              f", the whole load path in {o['frames']} load steps")
    lines = [
        "# Scaling with mesh size: ground-truth solver against the learned models", "",
        f"Generated by `{result['command']}`{at} on **{result['device']}** (jax "
        f"{result['jax_version']}, backend `{result['backend']}`), {result['created']}; "
        f"{m['cores']} cores usable of {m['cpu_count']}, thread settings "
        f"{m['threads'] or 'the defaults'}; 1-min load average {_f(m['load_before'], '.1f')} "
        f"before, {_f(m['load_after'], '.1f')} after (a load above the core count slows every "
        "figure). Regenerate with `make bench-scaling` (full) or `make bench-scaling QUICK=1`; "
        "the raw figures are in `benchmarks_scaling.json`; the per-scene benchmark is "
        "[benchmarks.md](benchmarks.md). Nothing here is asserted by a test.", "",
        f"The MBD scene (seed {o['seed']}, the `{o['preset']}` preset's sampling"
        f"{frames}) with its bar refined; the solver and every model run the same solved "
        "trajectory of each size (the models' contact pairs are that scene's). Vertices below "
        "are the bar's (the solver's unknowns are 3 per bar vertex); the models also carry the "
        "die's surface vertices. The models' parameters are untrained ("
        + ("the output normaliser's spread zeroed, `quiet_output`: the rollout follows the "
           "scripted fit, near the solved frames' contacts" if o.get("quiet_output", True)
           else "their own output, as the speed benchmark times them") + ").", "",
        "## Fits (log-log slopes) and crossovers", "",
        "| series | sizes | slope | s/step at 1,000 vertices | FEM s/step = model s/step at "
        "| 10x faster than FEM at |", "| --- | ---: | ---: | ---: | --- | --- |"]
    fits, cross = result["fits"], result["crossovers"]
    for name, fit in fits.items():
        at_1000 = float(power_law(fit, 1000.0)) if "slope" in fit else None
        c = cross.get(name)
        cells = (["", ""] if name == FEM else ["n/a", "n/a"] if not c else
                 [_cross_cell(c[k], lo, hi) for k in ("speedup_1x", "speedup_10x")])
        lines.append(f"| {'FEM (s/load step)' if name == FEM else name} | {fit['points']} "
                     f"| {_f(fit.get('slope'))} | {_f(at_1000, '.4f')} | {' | '.join(cells)} |")
    if figure and sizes:
        lines += ["", f"![s/step against bar vertices, log-log, with the fitted slopes]({figure})"]
    lines += ["", "## Per size", ""]
    for s in sizes:
        lines += [*size_table(s), ""]
    lines += ["## How the figures are measured", "", *[f"- {x}" for x in METHOD]]
    return "\n".join(lines) + "\n"


def plot(result: dict, out: Path) -> Path | None:
    """Log-log s/step against bar vertices, one series per solver / model, fitted slopes in the
    legend; None without a measured size."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    sizes = result["sizes"]
    if not sizes:
        return None
    series = {FEM: [(s["bar_vertices"], s["fem"]["seconds_per_load_step"]) for s in sizes]}
    for s in sizes:
        for r in s["models"]:
            series.setdefault(r["variant"], []).append(
                (s["bar_vertices"], r["ms_per_step"] / 1e3, r["valid"]))
    fig, ax = plt.subplots(figsize=(6.4, 4.4))
    xs = np.array(sorted({s["bar_vertices"] for s in sizes}), float)
    grid = np.geomspace(xs.min() / 1.3, xs.max() * 1.3, 50)
    for name, pts in series.items():
        fit = result["fits"].get(name, {})
        label = "FEM (s/load step)" if name == FEM else name
        if "slope" in fit:
            label += f", slope {fit['slope']:.2f}"
        x = [p[0] for p in pts]
        y = [p[1] for p in pts]
        (line,) = ax.plot(x, y, "s" if name == FEM else "o", label=label)
        bad = [(p[0], p[1]) for p in pts if len(p) > 2 and not p[2]]
        if bad:
            ax.plot(*zip(*bad), "x", color="k", ms=9)
        if "slope" in fit:
            ax.plot(grid, power_law(fit, grid), "-" if name == FEM else "--",
                    color=line.get_color(), lw=1)
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("bar vertices")
    ax.set_ylabel("wall s per step")
    ax.set_title(f"mbd refined: solver vs learned models\n{result['device']}", fontsize=9)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=120)
    plt.close(fig)
    return out


def _jsonable(x):
    if isinstance(x, dict):
        return {k: _jsonable(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_jsonable(v) for v in x]
    if isinstance(x, float) and not math.isfinite(x):
        return None
    if isinstance(x, np.generic):
        return x.item()
    return x


def figure_link(out_md: Path, out_png: Path) -> str:
    """The figure's path relative to the page."""
    return os.path.relpath(out_png, out_md.parent).replace(os.sep, "/")


def write_outputs(result: dict, out_json: Path, out_md: Path, out_png: Path | None) -> None:
    """The JSON (NaN as null), the figure (when `out_png`) and the Markdown page."""
    out_json.parent.mkdir(parents=True, exist_ok=True)
    out_json.write_text(json.dumps(_jsonable(result), indent=2) + "\n")
    png = plot(result, out_png) if out_png is not None else None
    out_md.write_text(markdown(result, figure_link(out_md, png) if png else None))


# ---------------------------------------------------------------- the run

def machine() -> dict:
    """Cores and thread settings of this machine, and its load now."""
    keys = ("XLA_FLAGS", "OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")
    return {"cpu_count": os.cpu_count(), "cores": len(os.sched_getaffinity(0)),
            "threads": ", ".join(f"{k}={os.environ[k]}" for k in keys if k in os.environ),
            "load_before": os.getloadavg()[0], "load_after": None}


def run(opts: Options, command: str, out_json: Path = OUT_JSON, out_md: Path = OUT_MD,
        out_png: Path | None = OUT_PNG, sizes: dict[str, tuple[int, int, int]] | None = None,
        progress=print) -> dict:
    """Measure every size of `opts` (`sizes`: the cells of each name, default `SIZES`);
    rewrite the outputs after each size."""
    import jax

    from data_tools.scenes.mbd import bar_vertices
    from experiments.device import device_name
    from experiments.research import provenance

    cells_of = sizes or SIZES
    result = {
        "schema_version": SCHEMA_VERSION,
        "created": time.strftime("%Y-%m-%d %H:%M:%S %Z"),
        "command": command,
        "device": device_name(),
        "jax_version": jax.__version__,
        "backend": jax.default_backend(),
        "machine": machine(),
        "options": opts._asdict(),
        "sizes": [],
        "fits": {},
        "crossovers": {},
        "provenance": provenance.record(CODE, command),
    }
    for name in opts.sizes:
        cells = tuple(cells_of[name])
        t0 = time.perf_counter()
        traj, fem = solve(cells, opts)
        bench = bench_scene(traj, cells)
        progress(f"{name}: {bar_vertices(cells)} bar vertices, FEM "
                 f"{fem['seconds_per_load_step']:.3f} s/load step over {fem['load_steps']} "
                 f"steps ({time.perf_counter() - t0:.0f} s)")
        entry = {"name": name, "cells": list(cells), "bar_vertices": bar_vertices(cells),
                 "vertices": int(len(traj["mesh_pos"])), "description": bench.description,
                 "fem": fem, "models": []}
        for model in opts.models:
            t1 = time.perf_counter()
            rec = model_record(model, bench, opts.repeats, opts.quiet_output)
            rec["wall_s"] = time.perf_counter() - t1
            entry["models"].append(rec)
            progress(f"{name} {model}: {rec['ms_per_step']:.2f} ms/step, "
                     f"{rec['peak_mem_mb']:.1f} MB, pairs {rec['data_pairs']['max']} most, "
                     f"dropped {rec['rollout_overflow_steps']} steps ({rec['wall_s']:.0f} s)")
        result["sizes"].append(entry)
        result["machine"]["load_after"] = os.getloadavg()[0]
        result.update(analyse(result["sizes"]))
        write_outputs(result, out_json, out_md, out_png)
    return result


def parse_args(argv: Sequence[str] | None = None) -> tuple[Options, argparse.Namespace]:
    p = argparse.ArgumentParser(prog="python -m experiments.research.benchmark.scaling",
                                description=__doc__.splitlines()[0])
    sizes = ", ".join(f"{k} {'x'.join(map(str, v))}" for k, v in SIZES.items())
    p.add_argument("--quick", action="store_true",
                   help=f"sizes {', '.join(QUICK['sizes'])}, models {', '.join(QUICK['models'])}"
                        f", {QUICK['repeats']} repeats (tests, smoke checks)")
    p.add_argument("--sizes", help=f"comma list of bar sizes (cells): {sizes} (default: all)")
    p.add_argument("--models", help="comma list of NAME or NAME@LATENTxLAYERS (default: "
                                    f"{','.join(MODELS)})")
    p.add_argument("--frames", type=int,
                   help="load steps per trajectory, the whole load path in N steps as "
                        "`data_tools.generate --steps N` (default: the sampled scene's)")
    p.add_argument("--repeats", type=int, help="timed rollouts per model and size (default 3)")
    p.add_argument("--untrained-output", action="store_true",
                   help="time the untrained network's own output, as the speed benchmark does "
                        "(default: its output normaliser's spread zeroed, so the rollout stays "
                        "near the solved frames' contacts; the same arithmetic)")
    p.add_argument("--out-json", type=Path, default=OUT_JSON)
    p.add_argument("--out-md", type=Path, default=OUT_MD)
    p.add_argument("--out-png", type=Path, default=OUT_PNG)
    p.add_argument("--report-only", action="store_true",
                   help="rewrite the page and the figure from --out-json, measuring nothing")
    a = p.parse_args(argv)
    base = Options()._asdict() | (QUICK if a.quick else {})
    if a.sizes:
        base["sizes"] = tuple(a.sizes.split(","))
        bad = [s for s in base["sizes"] if s not in SIZES]
        if bad:
            p.error(f"unknown size {bad[0]!r}; known: {', '.join(SIZES)}")
    if a.models:
        from experiments.research.benchmark.records import parse_model

        base["models"] = tuple(a.models.split(","))
        for m in base["models"]:
            try:
                parse_model(m)
            except ValueError as err:
                p.error(str(err))
    for flag, value, least in (("--frames", a.frames, 2), ("--repeats", a.repeats, 1)):
        if value is not None and value < least:
            p.error(f"{flag} must be at least {least}, got {value}")
    given = {k: getattr(a, k) for k in ("frames", "repeats") if getattr(a, k) is not None}
    if a.untrained_output:
        given["quiet_output"] = False
    return Options(**(base | given)), a


def main(argv: Sequence[str] | None = None) -> dict:
    argv = sys.argv[1:] if argv is None else list(argv)
    opts, a = parse_args(argv)
    if a.report_only:
        result = json.loads(a.out_json.read_text())
        write_outputs(result, a.out_json, a.out_md, a.out_png)
        print(f"wrote {a.out_md} and {a.out_png} from {a.out_json}")
        return result
    import jax

    jax.config.update("jax_enable_compilation_cache", False)  # cold compiles: honest compile_s
    command = " ".join(["python -m experiments.research.benchmark.scaling", *argv])
    result = run(opts, command, a.out_json, a.out_md, a.out_png)
    print(f"wrote {a.out_json}, {a.out_md} and {a.out_png}")
    return result


if __name__ == "__main__":
    main()
