"""Parameter counts and compile/step times of every model on an MBD-size scene.

    python -m experiments.research.model_info [--models maven,mgn] [--layers 15] [--unrolled]

The scene is the benchmark's (`experiments.research.benchmark.scenes.mbd_scene`, 3 frames): a
2x12x200 mm bar meshed 1x3x5 mm (615 vertices, 320 hex8) over a curved kinematic die of 205
vertices / 160 quads (1,368 facets in all), the paper's metal-bending sizes. Parameters are
counted with `jax.eval_shape` (nothing is allocated); compile time is the jit of one rollout step
(features, contact search, model, integration) from frames 0 and 1 of the episode.
"""

from __future__ import annotations

import argparse
import time

import jax
from tqdm import tqdm

from experiments import input_pipeline as ip
from experiments import rollouts
from experiments.research.benchmark import scenes
from maven_jax.models import REGISTRY, get_model
from maven_jax.simulator import Simulator, model_config
from maven_jax.xla import jit

FAMILY = "mbd"


def mbd_episode(hierarchy: str | None = None) -> ip.Episode:
    """The benchmark's MBD-size scene as a 3-frame episode, with the coarse levels `hierarchy`
    (a model's `Model.hierarchy`)."""
    return scenes.episode(scenes.mbd_scene(steps=3), scenes.data_spec(FAMILY), hierarchy)


def model_info(name: str, ep: ip.Episode, layers: int, scan: bool) -> dict:
    """Parameter count (eval_shape), compile time and mean run time of one jitted step."""
    sim = Simulator(model_config(name, layers=layers, scan_layers=scan), scenes.data_spec(FAMILY))
    sample = ip.sample_at(ep, 1)
    shapes = jax.eval_shape(sim._init, jax.random.PRNGKey(0), ep.scene, sample)
    variables = sim.init(jax.random.PRNGKey(0), ep.scene, sample)
    state, nxt = rollouts.initial_state(ep), ep.world_pos[2]
    t0 = time.perf_counter()
    step = jit(sim.step).lower(variables, ep.scene, state, nxt).compile()
    compile_s = time.perf_counter() - t0
    jax.block_until_ready(step(variables, ep.scene, state, nxt))
    t0 = time.perf_counter()
    for _ in range(5):
        out = step(variables, ep.scene, state, nxt)
    jax.block_until_ready(out)
    return {"model": name, "params": sim.num_params(shapes), "compile_s": compile_s,
            "ms_per_step": 1e3 * (time.perf_counter() - t0) / 5,
            "contacts": int(out[1].num_contacts), "overflow": int(out[1].contact_overflow)}


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--models", default=",".join(REGISTRY))
    p.add_argument("--layers", type=int, default=15)
    p.add_argument("--unrolled", action="store_true", help="unrolled layers instead of nn.scan")
    args = p.parse_args(argv)
    print(f"scene bucket: {mbd_episode().scene.bucket}")
    rows = [model_info(m, mbd_episode(get_model(m).hierarchy), args.layers, not args.unrolled)
            for m in tqdm(args.models.split(","), desc="models")]
    print(f"{'model':10s} {'params':>10s} {'compile s':>10s} {'ms/step':>9s} {'contacts':>9s}")
    for r in rows:
        print(f"{r['model']:10s} {r['params']:10,d} {r['compile_s']:10.1f} {r['ms_per_step']:9.1f} "
              f"{r['contacts']:5d} ({r['overflow']} over)")


if __name__ == "__main__":
    main()
