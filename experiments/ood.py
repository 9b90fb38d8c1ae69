"""How far a scene's model inputs are from what the run was trained on: the out-of-distribution
report of every rollout (`experiments.evaluate`, `experiments.simulate`).

At the end of training `training_ranges` records, per raw input group of the model (its
`Model.features`: vertex, cell, facet, contact, ... before normalisation), each column's
[min, max] over every training frame, and the per-frame range of the contact count and of the
tool speed (the largest per-step motion of a kinematic vertex); the run keeps them in
RUN/input_ranges.json (`RANGES_NAME`). `report` measures a rollout against them:
- per group, `max_abs_z`: the largest |input - training mean| / training std over its rows
  (the run's own normaliser statistics, so it is what the network is fed), and
  `share_outside`: the share of its rows with a column outside the training range, widened by
  `SLACK` of the range's width on each side;
- the contact count's and the tool speed's [min, max] over the rollout next to training's.
`warnings` gives one line per input past the documented thresholds (docs/simulate.md, "Out of
distribution"): a group with more than `SHARE_LIMIT` of its rows outside, or a contact count or
tool speed above `SLACK_FACTOR` x the training maximum.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from experiments import input_pipeline as ip
from maven_jax import features as feat
from maven_jax.nn import normalize
from maven_jax.simulator import Simulator

RANGES_NAME = "input_ranges.json"
SLACK = 0.1  # a column's training range widened by this share of its width on each side
SHARE_LIMIT = 0.02  # a group with more than this share of its rows outside is flagged
SLACK_FACTOR = 1.5  # contact count or tool speed above this x the training maximum is flagged
CHUNK = 16  # frames per compiled call


def _frame_stats(sim: Simulator, scene, prev, pos, nxt, fields):
    """Per raw group (values [N,D], mask [N]: rows of every leading axis) of one frame, the
    contact count and the tool speed."""
    step, raw, _ = sim._raw(scene, prev, pos, nxt, fields)
    raw = {k: (x.reshape(-1, x.shape[-1]), m.reshape(-1)) for k, (x, m) in raw.items()}
    kin = feat.is_scripted(step.scene)
    speed = jnp.max(jnp.where(kin, jnp.linalg.norm(nxt - pos, axis=-1), 0.0))
    count = jnp.int32(0) if step.pairs is None else step.pairs.count
    return raw, count, speed


def _frames(positions: np.ndarray, fields: np.ndarray, stop: int):
    """(prev, pos, next, fields) of frames 1..stop-2 of positions [T,V,3], in CHUNK-sized
    pieces (the last repeats its final frame)."""
    t = np.arange(1, stop - 1)
    t = np.concatenate([t, np.repeat(t[-1:], -len(t) % CHUNK)])
    for part in t.reshape(-1, CHUNK):
        yield positions[part - 1], positions[part], positions[part + 1], fields[part]


def training_ranges(sim: Simulator, episodes: Sequence[ip.Episode]) -> dict:
    """{"groups": {name: {"min": [D], "max": [D]}}, "contacts": [min, max], "tool_speed":
    [min, max]} over every frame of `episodes` (the training split)."""

    @jax.jit
    def chunk(scene, prev, pos, nxt, fields):
        def one(xs):
            raw, count, speed = _frame_stats(sim, scene, *xs)
            lo = {k: jnp.min(jnp.where(m[:, None], x, jnp.inf), 0) for k, (x, m) in raw.items()}
            hi = {k: jnp.max(jnp.where(m[:, None], x, -jnp.inf), 0) for k, (x, m) in raw.items()}
            return lo, hi, count, speed
        return jax.lax.map(one, (prev, pos, nxt, fields))

    lo, hi, counts, speeds = {}, {}, [], []
    for ep in episodes:
        for part in _frames(ep.world_pos, ep.fields, ep.num_frames):
            a, b, c, s = jax.device_get(chunk(ep.scene, *part))
            for k in a:
                lo[k] = np.minimum(lo.get(k, np.inf), a[k].min(0))
                hi[k] = np.maximum(hi.get(k, -np.inf), b[k].max(0))
            counts.append(c)
            speeds.append(s)
    counts, speeds = np.concatenate(counts), np.concatenate(speeds)
    return {"groups": {k: {"min": lo[k].tolist(), "max": hi[k].tolist()} for k in lo},
            "contacts": [int(counts.min()), int(counts.max())],
            "tool_speed": [float(speeds.min()), float(speeds.max())]}


def write_ranges(run_dir: Path, ranges: dict) -> Path:
    path = Path(run_dir) / RANGES_NAME
    path.write_text(json.dumps(ranges) + "\n")
    return path


def read_ranges(run_dir: Path) -> dict | None:
    """The run's training ranges; None for a run trained before they were recorded."""
    path = Path(run_dir) / RANGES_NAME
    return json.loads(path.read_text()) if path.is_file() else None


def report(sim: Simulator, variables, ranges: dict, scene, positions: np.ndarray,
           fields: np.ndarray, stop: int | None = None) -> dict:
    """The report of one rollout: positions [T,V,3] (input frames 0, 1, then the predicted
    ones, kinematic rows scripted) and fields [T,V,nf] of the padded `scene`, frames up to
    `stop` (default all)."""
    stop = len(positions) if stop is None else stop
    groups = ranges["groups"]
    bounds = {k: (np.asarray(g["min"]), np.asarray(g["max"])) for k, g in groups.items()}
    wide = {k: (lo - SLACK * (hi - lo), hi + SLACK * (hi - lo)) for k, (lo, hi) in bounds.items()}
    norm = jax.lax.stop_gradient(variables["norm"])

    @jax.jit
    def chunk(scene, prev, pos, nxt, f):
        def one(xs):
            raw, count, speed = _frame_stats(sim, scene, *xs)
            out = {}
            for k, (x, m) in raw.items():
                z = jnp.max(jnp.abs(normalize(norm[k], x, m)), initial=0.0)
                lo, hi = wide[k]
                off = jnp.any((x < lo) | (x > hi), -1) & m
                out[k] = (z, jnp.sum(off), jnp.sum(m))
            return out, count, speed
        return jax.lax.map(one, (prev, pos, nxt, f))

    z, off, rows, counts, speeds = {}, {}, {}, [], []
    for part in _frames(positions, fields, stop):
        per, c, s = jax.device_get(chunk(scene, *part))
        for k, (zk, ok, rk) in per.items():
            z[k] = max(z.get(k, 0.0), float(zk.max()))
            off[k] = off.get(k, 0) + int(ok.sum())
            rows[k] = rows.get(k, 0) + int(rk.sum())
        counts.append(c)
        speeds.append(s)
    counts, speeds = np.concatenate(counts), np.concatenate(speeds)
    return {
        "groups": {k: {"max_abs_z": z[k], "share_outside": off[k] / max(rows[k], 1)}
                   for k in z},
        "contacts": [int(counts.min()), int(counts.max())],
        "training_contacts": ranges["contacts"],
        "tool_speed": [float(speeds.min()), float(speeds.max())],
        "training_tool_speed": ranges["tool_speed"],
    }


def warnings(rep: dict) -> list[str]:
    """One line per input of `rep` (a `report`) past the thresholds; [] when none is."""
    out = [f"{k} inputs: {100 * g['share_outside']:.1f} % of rows outside the training range "
           f"(largest |z| {g['max_abs_z']:.1f})"
           for k, g in rep["groups"].items() if g["share_outside"] > SHARE_LIMIT]
    for key, label in (("contacts", "contact pairs"), ("tool_speed", "tool speed")):
        top, trained = rep[key][1], rep[f"training_{key}"][1]
        if top > SLACK_FACTOR * trained:
            out.append(f"{label}: up to {top:.4g} per step, the training data's at most "
                       f"{trained:.4g}")
    return out


def warning_line(rep: dict) -> str | None:
    """The one line a rollout (or a split, `merge`) prints when inputs are out of distribution."""
    found = warnings(rep)
    return ("warning: out of distribution (docs/simulate.md, 'Out of distribution'): "
            + "; ".join(found)) if found else None


def run_ranges(run_dir: Path, sim: Simulator, config, ds, spec, progress: bool = True) -> dict:
    """The run's training ranges: RUN/input_ranges.json, computed from the run's training split
    and written there when absent (the first evaluation of a run, which training ends with)."""
    found = read_ranges(run_dir)
    if found is not None:
        return found
    train = ip.run_episodes(config, ds.split("train"), spec, sim.model.hierarchy,
                            progress=progress, capacity=config.data.contact_capacity)
    ranges = training_ranges(sim, train)
    write_ranges(run_dir, ranges)
    return ranges


def rollout_positions(ep: ip.Episode, out) -> tuple[np.ndarray, np.ndarray, int]:
    """(positions, fields, frames) of a `rollouts.Rollout` with the episode's two input frames
    before it, up to its first non-finite step."""
    good = len(out.finite) if out.finite.all() else int(np.argmin(out.finite))
    pos = np.concatenate([ep.world_pos[:2], out.pos[:good]])
    fields = np.concatenate([ep.fields[:2], out.fields[:good]])
    return pos, fields, len(pos)


def merge(reports: Sequence[dict]) -> dict:
    """Reports of several rollouts as one: per group the largest |z| and the largest share
    outside (the worst trajectory), the ranges over all of them, and which trajectories
    (indices) have a warning."""
    groups = {k: {"max_abs_z": max(r["groups"][k]["max_abs_z"] for r in reports),
                  "share_outside": max(r["groups"][k]["share_outside"] for r in reports)}
              for k in reports[0]["groups"]}
    span = lambda key: [min(r[key][0] for r in reports), max(r[key][1] for r in reports)]
    return {"groups": groups, "contacts": span("contacts"),
            "training_contacts": reports[0]["training_contacts"],
            "tool_speed": span("tool_speed"),
            "training_tool_speed": reports[0]["training_tool_speed"],
            "flagged_trajectories": [i for i, r in enumerate(reports) if warnings(r)]}
