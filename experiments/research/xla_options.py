"""Rollout ms/step with the project's XLA compiler options (`maven_jax.xla`) against XLA's
defaults, timed alternately in one process, and how far the two rollouts differ.

    python -m experiments.research.xla_options [--models maven@32x3,mgn@42x3]
        [--scenes mbd,dp,cg] [--steps 10] [--repeats 8] [--out docs/xla_options.json]

Both programs are the same `sim.rollout` of the benchmark's scene (`experiments.research.
benchmark`, randomly initialised weights), compiled once with `maven_jax.xla.compiler_options()`
and once without; calls alternate (defaults, options, defaults, ...) so that the machine's drift
falls on both. The medians per step go to the JSON with the largest position difference.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from pathlib import Path

import jax
import jax.numpy as jnp

from experiments.device import device_name
from experiments.research.benchmark.records import fitted_episode, init_variables, simulator
from experiments.research.benchmark.scenes import SCENES
from experiments.research.benchmark.timing import rollout_inputs
from maven_jax.xla import compiler_options, jit


def paired(model: str, scene: str, steps: int, repeats: int) -> dict:
    """ms/step of `model`'s rollout of the `scene` benchmark scene under XLA's defaults and
    under the project's options (medians of `repeats` alternate calls), and max |Δpos|."""
    sim = simulator(model, scene)
    ep = fitted_episode(sim, SCENES[scene](steps=steps + 2))
    variables = init_variables(sim, ep)
    state, kinematic = rollout_inputs(ep, steps)
    args = jax.device_put((variables, ep.scene, state, kinematic))
    programs = {"defaults": jax.jit(sim.rollout), "options": jit(sim.rollout)}
    outputs = {k: jax.block_until_ready(f(*args)) for k, f in programs.items()}
    times: dict[str, list[float]] = {k: [] for k in programs}
    for _ in range(repeats):
        for k, f in programs.items():
            t0 = time.perf_counter()
            jax.block_until_ready(f(*args))
            times[k].append(time.perf_counter() - t0)
    ms = {k: 1e3 * statistics.median(t) / steps for k, t in times.items()}
    diff = jnp.max(jnp.abs(outputs["options"][0].pos - outputs["defaults"][0].pos))
    return {"model": model, "scene": scene, "ms_per_step_defaults": ms["defaults"],
            "ms_per_step_options": ms["options"], "speedup": ms["defaults"] / ms["options"],
            "max_abs_dpos": float(diff)}


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--models", default="maven@32x3,mgn@42x3")
    p.add_argument("--scenes", default=",".join(SCENES))
    p.add_argument("--steps", type=int, default=10)
    p.add_argument("--repeats", type=int, default=8)
    p.add_argument("--out", type=Path, default=Path("docs/xla_options.json"))
    a = p.parse_args(argv)
    bad = [s for s in a.scenes.split(",") if s not in SCENES]
    if bad:
        p.error(f"unknown scene {bad[0]!r}; known: {', '.join(SCENES)}")
    rows = []
    for scene in a.scenes.split(","):
        for model in a.models.split(","):
            rows.append(paired(model, scene, a.steps, a.repeats))
            r = rows[-1]
            print(f"{model} {scene}: {r['ms_per_step_defaults']:.2f} -> "
                  f"{r['ms_per_step_options']:.2f} ms/step ({r['speedup']:.2f}x), "
                  f"max |dpos| {r['max_abs_dpos']:.1e}", flush=True)
    result = {"options": compiler_options(), "rows": rows, "steps": a.steps,
              "repeats": a.repeats, "jax": jax.__version__, "device": device_name(),
              "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())}
    a.out.parent.mkdir(parents=True, exist_ok=True)
    a.out.write_text(json.dumps(result, indent=1) + "\n")
    print(f"wrote {a.out}")
    return result


if __name__ == "__main__":
    main()
