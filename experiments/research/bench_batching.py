"""Batching choice of the training step: vmap over padded scenes vs one concatenated graph.

    python -m experiments.research.bench_batching [--model maven@48x4] [--copies 8] [--steps 7]

Times the pipeline's jitted training step (`benchmark.records.train_rate`) on `copies` vmapped
windows of the MBD-size benchmark scene, and on one window of a single scene that concatenates
`copies` copies of it (1 m apart, so no contact pair crosses between copies): the same work without
per-scene padding, in one graph. Prints both; docs/design.md records the result.
"""

from __future__ import annotations

import argparse

import numpy as np

from experiments.research.benchmark import records, scenes
from maven_jax.simulator import Simulator

SPACING = 1000.0  # mm between copies: far beyond r_F and r_W


def concatenated(traj: dict, copies: int) -> dict:
    """One trajectory dict holding `copies` disjoint copies of `traj`, shifted along y."""
    n = len(traj["mesh_pos"])
    shift = [np.array([0.0, SPACING * k, 0.0], np.float32) for k in range(copies)]
    facets = traj["obstacle_facets"]
    out = {
        "mesh_pos": np.concatenate([traj["mesh_pos"] + s for s in shift]),
        "world_pos": np.concatenate([traj["world_pos"] + s for s in shift], axis=1),
        "node_type": np.tile(traj["node_type"], copies),
        "obstacle_facets": np.concatenate([np.where(facets >= 0, facets + n * k, -1)
                                           for k in range(copies)]),
    }
    for key in ("cells_tet", "cells_hex"):
        out[key] = np.concatenate([traj[key] + n * k for k in range(copies)])
    for f in ("stress", "peeq"):
        out[f] = np.tile(traj[f], (1, copies, 1))
    return out


def step_ms(sim: Simulator, scene: scenes.BenchScene, batch: int,
            steps: int) -> tuple[float, str]:
    """(median ms of the training step, bucket) with the capacity fitted as training fits it."""
    ep = scenes.fitted_episode(sim, scene)
    rate, _ = records.train_rate(sim, scenes.init_variables(sim, ep), ep, steps, batch)
    b = ep.scene.bucket
    return 1e3 / rate, f"{b.vertices} vertices, {b.facets} facets, {b.contacts} pair slots"


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--model", default="maven@48x4", help="NAME or NAME@LATENTxLAYERS")
    p.add_argument("--copies", type=int, default=8, help="batch size / number of copies")
    p.add_argument("--steps", type=int, default=7, help="timed training steps (median)")
    a = p.parse_args(argv)
    sim = records.simulator(a.model, "mbd")
    one = scenes.mbd_scene(steps=8)
    ms, bucket = step_ms(sim, one, a.copies, a.steps)
    print(f"{a.model}: vmap {a.copies} x ({bucket}): {ms:.0f} ms/step")
    joined = scenes.BenchScene("mbd", concatenated(one.traj, a.copies), "concatenated")
    ms, bucket = step_ms(sim, joined, 1, a.steps)
    print(f"{a.model}: concatenated 1 x ({bucket}): {ms:.0f} ms/step")


if __name__ == "__main__":
    main()
