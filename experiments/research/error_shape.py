"""Where a rollout's position error is: in each body's rigid motion (a lag, a drift, a turn) or in
its shape; near the tools or away from them.

    python -m experiments.research.error_shape --runs RUN [RUN ...] [--out FILE.json]

Each run's best checkpoint rolls out its test split as `experiments.evaluate` does (the same
episodes, contact slots grown until no pair is dropped). Per trajectory, frame and deformable
body, the error of the body's free vertices (`rollouts.normal_mask`) splits exactly as
total² = rigid² + shape²: `shape` is the RMSE left after the best rigid motion of the predicted
vertices onto the true ones (`shape_rmse`, the Kabsch fit), `rigid` what that motion removes.
Per frame the bodies' squares are summed over their vertices (so `total` is the frame RMSE of
the metrics files), and the three are averaged over frames and trajectories as the metrics files
average the RMSE (`metrics.dataset_error`, over 50 steps and the whole rollout; x10³).

The same error also splits exactly as total² = near² + far² by where the vertex is: `near` sums
the squares of the free vertices that come within the facet contact radius r_F of a kinematic
facet (a tool: mbd's die, dp's actuator, cg's jaws) in some frame of the true trajectory
(`tool_band`), `far` those of the rest, both over all free vertices (so near² + far² is the
frame's total²); `near_share` is the fraction of free vertices in the band.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import tqdm

from experiments import metrics, rollouts
from experiments.evaluate import evaluated_episodes
from experiments.layout import load_run
from experiments.research.provenance import command
from maven_jax.cache import enable_compilation_cache
from maven_jax.contact import facet_distance

PARTS = ("total", "rigid", "shape", "near", "far")


def shape_sq(pred: np.ndarray, true: np.ndarray) -> np.ndarray:
    """[T]: Σ over vertices of |R p + t − q|² for the best rigid motion (R, t) of each frame's
    pred [T,n,3] onto true [T,n,3] (Kabsch: R from the SVD of the centred covariance, det +1)."""
    p = pred - pred.mean(1, keepdims=True)
    q = true - true.mean(1, keepdims=True)
    u, s, vt = np.linalg.svd(np.einsum("tni,tnj->tij", p, q))
    flip = np.sign(np.linalg.det(np.einsum("tij,tjk->tik", u, vt)))
    s[:, -1] *= flip  # a reflection is not a motion: the smallest axis turns the other way
    return np.maximum((p ** 2).sum((1, 2)) + (q ** 2).sum((1, 2)) - 2 * s.sum(1), 0.0)


def frame_parts(pred: np.ndarray, true: np.ndarray, body: np.ndarray,
                near: np.ndarray | None = None) -> dict[str, np.ndarray]:
    """{total, rigid, shape, near, far: [T]} RMSEs of one trajectory's free vertices (pred,
    true [T,n,3] float64, body [n] ids, near [n] bool, default none): each body's shape after
    its own rigid fit; near / far the squares of the vertices in / out of `near`, over n."""
    n = len(body)
    near = np.zeros(n, bool) if near is None else near
    sq = ((pred - true) ** 2).sum(2)
    total = sq.sum(1)
    shape = sum(shape_sq(pred[:, body == b], true[:, body == b]) for b in np.unique(body))
    shape = np.minimum(shape, total)  # round-off: a rigid fit never adds error
    return {"total": np.sqrt(total / n), "rigid": np.sqrt((total - shape) / n),
            "shape": np.sqrt(shape / n), "near": np.sqrt(sq[:, near].sum(1) / n),
            "far": np.sqrt(sq[:, ~near].sum(1) / n)}


def tool_band(world_pos: np.ndarray, scene, free: np.ndarray, radius: float) -> np.ndarray:
    """[n] bool: the free vertices (mask `free` [V]) within `radius` of a kinematic facet in
    some frame of world_pos [T,V,3] (closest-point distance, `contact.facet_distance` with the
    vertex as a degenerate facet). No kinematic facet: none."""
    tools = np.asarray(scene.facet_mask) & np.asarray(scene.facet_kinematic)
    idx = np.asarray(scene.facets)[tools]  # [Ft,4]
    if not len(idx):
        return np.zeros(int(free.sum()), bool)
    dist = jax.jit(jax.vmap(lambda x: jnp.min(facet_distance(
        jnp.broadcast_to(x[free][:, None, None, :], (int(free.sum()), len(idx), 4, 3)),
        jnp.broadcast_to(x[idx][None], (int(free.sum()), len(idx), 4, 3))), axis=1)))
    return np.asarray(jnp.min(dist(jnp.asarray(world_pos)), axis=0)) <= radius


def measure(run: Path, progress: bool = True) -> dict:
    """The run's test-split decomposition: {part: {"rmse_50", "rmse_all"}} x10³, the checkpoint,
    the trajectory count and the pairs dropped (0: every contact kept)."""
    config, ds, spec, sim, variables, step = load_run(run)
    episodes = evaluated_episodes(config, ds, spec, sim, progress)
    outs = rollouts.run_rollouts(sim, variables, episodes)
    per_traj, shares = [], []
    for ep, out in zip(episodes, outs):
        mask = rollouts.normal_mask(ep.scene)
        near = tool_band(ep.world_pos, ep.scene, mask, spec.r_facet)
        shares.append(near.mean())
        per_traj.append(frame_parts(np.asarray(out.pos[:, mask], np.float64),
                                    np.asarray(ep.world_pos[2:][:, mask], np.float64),
                                    np.asarray(ep.scene.vertex_body)[mask], near))
    return {"run": str(run), "model": config.model.name, "dataset": config.dataset,
            "checkpoint_step": int(step), "num_trajectories": len(episodes),
            "contact_overflow_pairs": int(sum(np.sum(o.contact_overflow) for o in outs)),
            "near_share": float(np.mean(shares)),
            **{part: {key: metrics.SCALE * metrics.dataset_error([e[part] for e in per_traj],
                                                                 horizon)
                      for key, horizon in (("rmse_50", metrics.SHORT), ("rmse_all", None))}
               for part in PARTS}}


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--runs", nargs="+", required=True, help="run folders")
    p.add_argument("--out", help="JSON file of the results (default: printed only)")
    args = p.parse_args(argv)
    enable_compilation_cache()
    results = [measure(Path(r), progress=False) for r in tqdm.tqdm(args.runs, desc="runs")]
    for r in results:
        print(f"{r['run']}: " + "; ".join(
            f"{part} {r[part]['rmse_50']:.3f} / {r[part]['rmse_all']:.3f}" for part in PARTS))
    if args.out:
        Path(args.out).write_text(json.dumps({"command": command(
            "experiments.research.error_shape", argv), "results": results},
                                             indent=2) + "\n")
        print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
