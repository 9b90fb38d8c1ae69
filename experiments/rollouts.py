"""Rollouts of whole trajectories and their errors, shared by evaluation and checkpoint selection.

A rollout starts from the first two true frames; kinematic vertices follow their scripted
positions. `run_rollouts` runs the trajectories of one size bucket together (`jax.vmap` over
`Simulator.rollout`, all at the group's longest horizon, extra steps cut off), so validating a
checkpoint on many trajectories costs one compiled call per bucket. `constant_velocity` is the
reference every learned error is reported against.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple

import jax
import numpy as np

from experiments import input_pipeline as ip
from experiments import metrics
from maven_jax.data import NodeType
from maven_jax.simulator import Simulator, State


def initial_state(episode: ip.Episode) -> State:
    """Rollout start: frames 0 and 1 of the trajectory (positions, fields at frame 1)."""
    return State(prev_pos=episode.world_pos[0], pos=episode.world_pos[1],
                 fields=episode.fields[1])


def scripted_positions(episode: ip.Episode, num_steps: int) -> np.ndarray:
    """[num_steps,Vp,3] positions of frames 2.. (kinematic rows are the script), padded past the
    end by repeating the last frame."""
    future = episode.world_pos[2:]
    extra = num_steps - future.shape[0]
    return np.concatenate([future, np.repeat(future[-1:], extra, axis=0)]) if extra else future


def normal_mask(scene) -> np.ndarray:
    """[Vp] bool: real NORMAL vertices (where the error is measured)."""
    return np.asarray(scene.vertex_mask) & (np.asarray(scene.node_type) == int(NodeType.NORMAL))


def constant_velocity(episode: ip.Episode, num_steps: int) -> tuple[np.ndarray, np.ndarray]:
    """Reference rollout without a model: NORMAL vertices keep their last velocity, kinematic
    ones follow the script, fields stay at frame 1. Anchors what a learned error is worth."""
    normal = normal_mask(episode.scene)[:, None]
    script = scripted_positions(episode, num_steps)
    prev, pos = episode.world_pos[0], episode.world_pos[1]
    out = []
    for k in range(num_steps):
        prev, pos = pos, np.where(normal, 2 * pos - prev, script[k])
        out.append(pos)
    return np.stack(out), np.repeat(episode.fields[1:2], num_steps, axis=0)


def frame_errors(episode: ip.Episode, pos, fields, field_names) -> dict[str, np.ndarray]:
    """Per-frame RMSE {"pos": [T-2], field: [T-2]} of a rollout against the trajectory."""
    mask = normal_mask(episode.scene)
    steps = episode.num_frames - 2
    out = {"pos": np.asarray(metrics.frame_rmse(pos[:steps], episode.world_pos[2:], mask))}
    for k, name in enumerate(field_names):
        out[name] = np.asarray(metrics.frame_rmse(fields[:steps, :, k:k + 1],
                                                  episode.fields[2:, :, k:k + 1], mask))
    return out


class Rollout(NamedTuple):
    """One trajectory's rollout on the host, cut to its own T-2 steps."""

    pos: np.ndarray  # [T-2,Vp,3]
    fields: np.ndarray  # [T-2,Vp,nf]
    finite: np.ndarray  # [T-2] bool
    contact_overflow: np.ndarray  # [T-2] int32


class Errors(NamedTuple):
    """Per-trajectory frame errors of a set of rollouts (lists in episode order)."""

    model: list  # per trajectory {field: [T-2]}; None where the rollout went non-finite
    baseline: list  # constant velocity on the same frames


def batched_rollout(sim: Simulator):
    """Jitted rollout of a stack of trajectories of one bucket: (variables, scenes [B,...],
    states [B,...], kinematic positions [B,T,V,3]) -> (Trajectory [B,T,...], RolloutInfo [B,T])."""
    return jax.jit(jax.vmap(sim.rollout, in_axes=(None, 0, 0, 0)))


def _stack(trees):
    return jax.tree_util.tree_map(lambda *xs: np.stack(xs), *trees)


def run_rollouts(sim: Simulator, variables, episodes: Sequence[ip.Episode],
                 rollout=None) -> list[Rollout]:
    """Roll out every episode: the episodes of one bucket together (vmapped, at the group's
    longest horizon), one compiled call per bucket."""
    rollout = rollout or batched_rollout(sim)
    out: list = [None] * len(episodes)
    groups: dict = {}
    for i, ep in enumerate(episodes):
        groups.setdefault(ep.scene.bucket, []).append(i)
    for idx in groups.values():
        eps = [episodes[i] for i in idx]
        horizon = max(ep.num_frames for ep in eps) - 2
        traj, info = jax.device_get(rollout(
            variables, _stack([ep.scene for ep in eps]), _stack([initial_state(ep) for ep in eps]),
            np.stack([scripted_positions(ep, horizon) for ep in eps])))
        for k, (i, ep) in enumerate(zip(idx, eps)):
            n = ep.num_frames - 2
            out[i] = Rollout(traj.pos[k, :n], traj.fields[k, :n], info.finite[k, :n],
                             info.contact_overflow[k, :n])
    return out


def model_errors(episodes: Sequence[ip.Episode], outs: Sequence[Rollout], field_names) -> list:
    """Frame errors of the rollouts; None for one that went non-finite."""
    return [frame_errors(ep, o.pos, o.fields, field_names) if o.finite.all() else None
            for ep, o in zip(episodes, outs)]


def baseline_errors(episodes: Sequence[ip.Episode], field_names) -> list:
    """Frame errors of constant velocity on the same frames (fixed for a set of episodes:
    compute it once, not per checkpoint)."""
    return [frame_errors(ep, *constant_velocity(ep, ep.num_frames - 2), field_names)
            for ep in episodes]


def rollout_errors(episodes: Sequence[ip.Episode], outs: Sequence[Rollout],
                   field_names) -> Errors:
    """`model_errors` and `baseline_errors` together."""
    return Errors(model_errors(episodes, outs, field_names),
                  baseline_errors(episodes, field_names))


def spread(per_traj: Sequence[dict[str, np.ndarray]]) -> dict:
    """Per-trajectory dataset errors (x10³) and their std: {"rmse_50_std": {field: x},
    "rmse_all_std": {...}} (population std over trajectories; 0 for one trajectory)."""
    out = {}
    for key, horizon in (("rmse_50", metrics.SHORT), ("rmse_all", None)):
        out[f"{key}_std"] = {f: float(np.std([metrics.SCALE * metrics.dataset_error([e[f]], horizon)
                                              for e in per_traj]))
                             for f in per_traj[0]}
    return out


def selection_score(per_traj: Sequence) -> float:
    """The checkpoint-selection score of per-trajectory frame errors (`Errors.model`): position
    RMSE over whole rollouts (x10³, docs/metrics.md "ALL"); inf if any rollout was non-finite."""
    if any(e is None for e in per_traj):
        return float("inf")
    return metrics.summarize({"pos": [e["pos"] for e in per_traj]})["rmse_all"]["pos"]
