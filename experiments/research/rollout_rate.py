"""What bounds a small model's rollout step: its rate against trajectories rolled out together.

    python -m experiments.research.rollout_rate [--models maven@32x3,mgn@42x3] [--scene mbd]
        [--batches 1,2,4,8] [--steps 20] [--repeats 5] [--out docs/rollout_rate.json]

Rolls out B copies of the benchmark scene in one jitted, vmapped call (what evaluation does with
the trajectories of one bucket, `rollouts.batched_rollout`) for each B, timed with the
dense-matmul probe right before each call (`timing.paired_times`). A step bound by FLOPs costs B
times as much at B trajectories; one bound by the fixed cost of each of its ops (dispatch, a
thread pool's start, a pass over a small block) costs about the same. The JSON holds, per model
and B, the median ms per call, ms per trajectory-step, GFLOP/s, the share of the probe and the
gain in trajectory-steps per second over B = 1.
"""

from __future__ import annotations

import argparse
import json
import statistics
from pathlib import Path

import jax

from experiments import rollouts
from experiments.device import device_name
from experiments.research.benchmark import records, scenes, timing


def model_rates(model: str, scene: str, batches: list[int], steps: int,
                repeats: int) -> dict:
    """{B: figures} of one model's rollout at each batch of B trajectories (see the module)."""
    sim = records.simulator(model, scene)
    ep = scenes.fitted_episode(sim, scenes.SCENES[scene]())
    variables = scenes.init_variables(sim, ep)
    flops = timing.step_flops(sim, ep)
    probe = timing.matmul_probe(timing.MATMUL_SHAPES[timing.LIMIT_PROBE])
    one = (ep.scene, *timing.rollout_inputs(ep, steps))
    roll = rollouts.batched_rollout(sim)
    out = {}
    for b in batches:
        args = jax.device_put((variables, *rollouts.stack([one] * b)))
        seconds, gflops = timing.paired_times(roll, args, probe, repeats)
        call, gflop = statistics.median(seconds), flops * b * steps / 1e9
        out[str(b)] = {
            "ms_per_call": 1e3 * call,
            "ms_per_trajectory_step": 1e3 * call / (b * steps),
            "gflops": gflop / call,
            "probe_gflops": statistics.median(gflops),
            "matmul_fraction": statistics.median(gflop / t / g for t, g in zip(seconds, gflops)),
        }
    for r in out.values():  # batches start at 1 (main checks)
        r["gain_over_one"] = out["1"]["ms_per_trajectory_step"] / r["ms_per_trajectory_step"]
    return {"gflop_per_step": flops / 1e9, "bucket": ep.scene.bucket._asdict(), "batches": out}


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--models", default="maven@32x3,mgn@42x3",
                   help="comma-separated NAME or NAME@LATENTxLAYERS")
    p.add_argument("--scene", default="mbd", choices=tuple(scenes.SCENES))
    p.add_argument("--batches", default="1,2,4,8", help="comma-separated trajectories per call")
    p.add_argument("--steps", type=int, default=20, help="rollout steps per call")
    p.add_argument("--repeats", type=int, default=5, help="timed calls per batch (median)")
    p.add_argument("--out", type=Path, default=Path("docs/rollout_rate.json"))
    a = p.parse_args(argv)
    try:
        batches = [int(b) for b in a.batches.split(",")]
    except ValueError:
        p.error(f"--batches must be comma-separated counts, got {a.batches!r}")
    if batches[0] != 1 or any(b < 1 for b in batches):
        p.error("--batches must start at 1 and hold positive counts")
    result = {"scene": a.scene, "steps": a.steps, "repeats": a.repeats,
              "device": device_name(), "models": {}}
    for model in a.models.split(","):
        result["models"][model] = model_rates(model, a.scene, batches, a.steps, a.repeats)
        for b, r in result["models"][model]["batches"].items():
            print(f"{model} B={b}: {r['ms_per_call']:.1f} ms per call, "
                  f"{r['ms_per_trajectory_step']:.2f} ms per trajectory-step, "
                  f"{100 * r['matmul_fraction']:.0f} % of matmul, "
                  f"{r['gain_over_one']:.2f}x the trajectory-steps/s of one", flush=True)
    a.out.parent.mkdir(parents=True, exist_ok=True)
    a.out.write_text(json.dumps(result, indent=2) + "\n")
    print(f"wrote {a.out}")


if __name__ == "__main__":
    main()
