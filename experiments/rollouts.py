"""Rollouts of whole trajectories and their errors, shared by evaluation and checkpoint selection.

A rollout starts from the first two true frames; kinematic vertices follow their scripted
positions. `run_rollouts` runs the trajectories of one size bucket together (`jax.vmap` over
`Simulator.rollout`, all at the group's longest horizon, extra steps cut off), so validating a
checkpoint on many trajectories costs one compiled call per bucket.

Two model-free predictors are the yardsticks every learned error is reported against
(docs/metrics.md): `constant_velocity` and `scripted_fit` (each deformable body moved by the
affine fit of its own kinematic vertices' prescribed motion). A model earns its keep where it is
below the better of the two (`best_model_free`) on both horizons.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from experiments import input_pipeline as ip
from experiments import metrics
from maven_jax import features
from maven_jax.data import NodeType
from maven_jax.scene import bucket_size
from maven_jax.simulator import Simulator, State
from maven_jax.xla import jit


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


@jit
def _fit_steps(scene, script) -> jnp.ndarray:
    """[T-1,V,3] the scripted fit (`features.scripted_fit`) of each step of a script [T,V,3]."""
    return jax.vmap(lambda a, b: features.scripted_fit(scene, a, b))(script[:-1], script[1:])


def _fit_of_script(scene, script: np.ndarray) -> np.ndarray:
    """`_fit_steps` of a script [T,V,3], its steps padded with still ones (its last frame
    repeated) to the padding bucket of their count (`scene.bucket_size`), so that trajectories
    of different lengths share a few compiled programs per padded scene instead of one each."""
    steps = script.shape[0] - 1
    pad = bucket_size(steps, minimum=16) - steps
    padded = np.concatenate([script, np.repeat(script[-1:], pad, axis=0)])
    return np.asarray(_fit_steps(scene, padded))[:steps]


def scripted_fit(episode: ip.Episode, num_steps: int) -> tuple[np.ndarray, np.ndarray]:
    """Reference rollout without a model: each step every NORMAL vertex moves by its body's
    affine least-squares fit, in rest coordinates, of the body's kinematic vertices' prescribed
    motion x^{t+1} - x^t (a body whose kinematic vertices do not move stands still); kinematic
    vertices follow the script, fields stay at frame 1."""
    normal = normal_mask(episode.scene)[:, None]
    script = np.concatenate([episode.world_pos[1:2], scripted_positions(episode, num_steps)])
    moved = episode.world_pos[1] + np.cumsum(_fit_of_script(episode.scene, script), 0)
    return (np.where(normal, moved, script[1:]),
            np.repeat(episode.fields[1:2], num_steps, axis=0))


MODEL_FREE = {"baseline": constant_velocity, "scripted_fit": scripted_fit}
# the model-free predictors by the key prefix of their entries in a metrics file
# ("baseline_rmse_50" is constant velocity's, "scripted_fit_rmse_50" the fit's)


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
    model_free: dict  # MODEL_FREE key -> the same list for that predictor, on the same frames


def batched_rollout(sim: Simulator):
    """Jitted rollout of a stack of trajectories of one bucket: (variables, scenes [B,...],
    states [B,...], kinematic positions [B,T,V,3]) -> (Trajectory [B,T,...], RolloutInfo [B,T])."""
    return jit(jax.vmap(sim.rollout, in_axes=(None, 0, 0, 0)))


def stack(trees):
    """A list of pytrees of one structure as one pytree, the list's axis first (host arrays)."""
    return jax.tree_util.tree_map(lambda *xs: np.stack(xs), *trees)


def _more_slots(episodes: Sequence[ip.Episode]) -> list[ip.Episode] | None:
    """The episodes with twice their contact pair slots; None where the slots already hold
    every (receiver, sender) pair of the search tables (more cannot help)."""
    s = episodes[0].scene
    capacity = max(s.contact_capacity, s.world_capacity)
    if capacity >= ip.most_pairs(s):
        return None
    return ip.with_capacity(episodes, bucket_size(2 * capacity))


def run_rollouts(sim: Simulator, variables, episodes: Sequence[ip.Episode],
                 rollout=None) -> list[Rollout]:
    """Roll out every episode: the episodes of one bucket together (vmapped, at the group's
    longest horizon), one compiled call per bucket. A group whose contact search overflowed
    (the model's own positions can bring more elements within reach than any frame of the data)
    is rolled out again with twice the pair slots until none does, so no rollout drops a pair
    (`Rollout.contact_overflow` stays nonzero only where the slots cannot grow further)."""
    rollout = rollout or batched_rollout(sim)
    out: list = [None] * len(episodes)
    groups: dict = {}
    for i, ep in enumerate(episodes):
        groups.setdefault(ep.scene.bucket, []).append(i)
    for idx in groups.values():
        eps = [episodes[i] for i in idx]
        horizon = max(ep.num_frames for ep in eps) - 2
        while True:
            traj, info = jax.device_get(rollout(
                variables, stack([ep.scene for ep in eps]),
                stack([initial_state(ep) for ep in eps]),
                np.stack([scripted_positions(ep, horizon) for ep in eps])))
            grown = _more_slots(eps) if np.any(info.contact_overflow) else None
            if grown is None:
                break
            eps = grown
        for k, (i, ep) in enumerate(zip(idx, eps)):
            n = ep.num_frames - 2
            out[i] = Rollout(traj.pos[k, :n], traj.fields[k, :n], info.finite[k, :n],
                             info.contact_overflow[k, :n])
    return out


def model_errors(episodes: Sequence[ip.Episode], outs: Sequence[Rollout], field_names) -> list:
    """Frame errors of the rollouts; None for one that went non-finite."""
    return [frame_errors(ep, o.pos, o.fields, field_names) if o.finite.all() else None
            for ep, o in zip(episodes, outs)]


def model_free_errors(episodes: Sequence[ip.Episode], field_names) -> dict:
    """{MODEL_FREE key: frame errors of that predictor} on the same frames (fixed for a set of
    episodes: compute them once, not per checkpoint)."""
    return {name: [frame_errors(ep, *predict(ep, ep.num_frames - 2), field_names)
                   for ep in episodes]
            for name, predict in MODEL_FREE.items()}


def rollout_errors(episodes: Sequence[ip.Episode], outs: Sequence[Rollout],
                   field_names) -> Errors:
    """`model_errors` and `model_free_errors` together."""
    return Errors(model_errors(episodes, outs, field_names),
                  model_free_errors(episodes, field_names))


def spread(per_traj: Sequence[dict[str, np.ndarray]]) -> dict:
    """Per-trajectory dataset errors (x10³) and their std: {"rmse_50_std": {field: x},
    "rmse_all_std": {...}} (population std over trajectories; 0 for one trajectory)."""
    out = {}
    for key, horizon in (("rmse_50", metrics.SHORT), ("rmse_all", None)):
        out[f"{key}_std"] = {f: float(np.std([metrics.SCALE * metrics.dataset_error([e[f]], horizon)
                                              for e in per_traj]))
                             for f in per_traj[0]}
    return out


def position_errors(per_traj: Sequence) -> dict[str, float]:
    """{"rmse_50", "rmse_all"}: position RMSE (x10³) of per-trajectory frame errors over both
    horizons; inf when any rollout went non-finite."""
    if any(e is None for e in per_traj):
        return {"rmse_50": float("inf"), "rmse_all": float("inf")}
    s = metrics.summarize({"pos": [e["pos"] for e in per_traj]})
    return {k: s[k]["pos"] for k in ("rmse_50", "rmse_all")}


def best_model_free(model_free: dict) -> dict[str, float]:
    """{"rmse_50", "rmse_all"}: per horizon the lower position error of the model-free
    predictors (`model_free_errors`)."""
    errs = [position_errors(e) for e in model_free.values()]
    return {k: min(e[k] for e in errs) for k in ("rmse_50", "rmse_all")}


def selection_score(err: dict[str, float], reference: dict[str, float]) -> float:
    """The checkpoint-selection score of a model's `position_errors`: the worse of the two
    horizons' error relative to `reference` (`best_model_free` of the same frames), so that
    neither the first 50 steps nor the whole rollout is traded for the other; < 1 where the
    model beats every model-free predictor on both; inf when a rollout went non-finite."""
    return max(err[k] / max(reference[k], 1e-12) for k in ("rmse_50", "rmse_all"))
