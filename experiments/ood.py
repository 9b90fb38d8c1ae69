"""How far a scene's model inputs are from what the run was trained on: the out-of-distribution
report of every rollout (`experiments.evaluate`, `experiments.simulate`).

At the end of training `training_ranges` records, per raw input group of the model (its
`Model.features`: vertex, cell, facet, contact, ... before normalisation), each column's
[min, max] over every training frame, and the per-frame range of the contact count and of the
tool speed (the largest per-step motion of a kinematic vertex); the run keeps them in
RUN/input_ranges.json (`RANGES_NAME`). `report` measures a rollout against them, for the scene
as given (the first step's inputs and the tool's motion throughout) and, apart, for every step
of the model's own rollout (where its errors take it):
- per group, `max_abs_z`: the largest |input - training mean| / training std over its rows
  (the run's own normaliser statistics, so it is what the network is fed: a column constant in
  training is fed as 0, `nn.normalize_input`, and shows only in the share outside), and
  `share_outside`: the share of its rows with a column outside the training range, widened by
  `SLACK` of the range's width and `SLACK_REL` of its magnitude on each side;
- the contact count's and the tool speed's [min, max] next to training's.
`warnings` gives one line per input past the documented thresholds (docs/simulate.md, "Out of
distribution"): a group with more than `SHARE_LIMIT` of its rows outside, or a contact count or
tool speed above `SLACK_FACTOR` x the training maximum.
"""

from __future__ import annotations

import functools
import json
from collections.abc import Sequence
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from experiments import input_pipeline as ip
from maven_jax import features as feat
from maven_jax.nn import normalize_input
from maven_jax.simulator import Simulator
from maven_jax.xla import jit

RANGES_NAME = "input_ranges.json"
SLACK = 0.1  # a column's training range widened by this share of its width on each side
SLACK_REL = 0.01  # ... and by this share of its magnitude (a column constant in training, such
#                   as the rest volume of a uniform mesh, has a range of width 0)
SHARE_LIMIT = 0.05  # a group with more than this share of its rows outside is flagged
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

    @jit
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


@functools.lru_cache(maxsize=8)
def _measures(sim: Simulator):
    """The jitted CHUNK-frame measures of `RolloutReport` (one per simulator, so that every
    rollout's report reuses its compilation): per frame, per group (largest |z|, rows outside
    `wide`, rows), the contact count and the tool speed."""

    @jit
    def chunk(scene, norm, wide, prev, pos, nxt, f):
        def one(xs):
            raw, count, speed = _frame_stats(sim, scene, *xs)
            out = {}
            for k, (x, m) in raw.items():
                z = jnp.max(jnp.abs(normalize_input(norm[k], x, m)), initial=0.0)
                lo, hi = wide[k]
                off = jnp.any((x < lo) | (x > hi), -1) & m
                out[k] = (z, jnp.sum(off), jnp.sum(m))
            return out, count, speed
        return jax.lax.map(one, (prev, pos, nxt, f))

    return chunk


class RolloutReport:
    """`report`, taking a rollout's frames piece by piece (`add`), so that a long rollout is
    measured without holding its frames: memory bounded by a piece and CHUNK frames. Each
    frame's measures are those of the whole at once (the same compiled CHUNK-frame call), and
    are reduced as they come (largest |z|, rows outside, ranges, the first step outside)."""

    def __init__(self, sim: Simulator, variables, ranges: dict, scene) -> None:
        groups = ranges["groups"]
        bounds = {k: (np.asarray(g["min"]), np.asarray(g["max"])) for k, g in groups.items()}
        pad = {k: SLACK * (hi - lo) + SLACK_REL * np.maximum(np.abs(lo), np.abs(hi))
               for k, (lo, hi) in bounds.items()}
        wide = {k: (lo - pad[k], hi + pad[k]) for k, (lo, hi) in bounds.items()}
        norm = jax.lax.stop_gradient(variables["norm"])
        chunk, fixed = _measures(sim), jax.device_put((scene, norm, wide))
        self._chunk = lambda *frames: chunk(*fixed, *frames)
        self.ranges = ranges
        self._pos: np.ndarray | None = None  # frames not yet measured, and the one before them
        self._fields: np.ndarray | None = None
        self._frame = 1  # the frame number of the first one waiting to be measured
        self._first = None  # the measures of frame 1 (the scene as given)
        self._groups: dict[str, list] = {}  # per group: largest |z|, rows outside, rows
        self._counts: list[int] = []  # smallest, largest contact count
        self._speeds: list[float] = []  # smallest, largest tool speed
        self._left = None  # the first step with a group's share outside over SHARE_LIMIT

    def add(self, positions: np.ndarray, fields: np.ndarray) -> None:
        """The rollout's next frames: positions [n,V,3], fields [n,V,nf] (the first call starts
        with frames 0 and 1, the input frames). Frames with a successor are measured in whole
        CHUNKs as they come; `result` measures the rest."""
        if self._pos is None:
            self._pos, self._fields = positions, fields
        else:
            self._pos = np.concatenate([self._pos, positions])
            self._fields = np.concatenate([self._fields, fields])
        while len(self._pos) >= CHUNK + 2:
            self._measure(CHUNK)

    def _measure(self, n: int) -> None:
        """Frames 1..n of the buffer (each with its frame before and after), in one CHUNK call
        (the last frame repeated to fill it); the buffer keeps its last two of them."""
        t = np.arange(1, n + 1)
        t = np.concatenate([t, np.repeat(t[-1:], CHUNK - n)])
        pos, fields = self._pos, self._fields
        per, counts, speeds = jax.device_get(self._chunk(pos[t - 1], pos[t], pos[t + 1],
                                                         fields[t]))
        per = {k: tuple(np.asarray(v)[:n] for v in zs) for k, zs in per.items()}
        counts, speeds = np.asarray(counts)[:n], np.asarray(speeds)[:n]
        if self._first is None:
            self._first = ({k: (z[0], o[0], r[0]) for k, (z, o, r) in per.items()},
                           int(counts[0]))
        for k, (z, o, r) in per.items():
            top, off, rows = self._groups.get(k, (-np.inf, 0, 0))
            self._groups[k] = (max(top, float(z.max())), off + int(o.sum()),
                               rows + int(r.sum()))
        over = np.any(np.stack([o / np.maximum(r, 1) > SHARE_LIMIT
                                for (_, o, r) in per.values()]), axis=0)
        if self._left is None and over.any():
            self._left = self._frame + int(np.argmax(over))
        self._counts = [int(min([*self._counts[:1], counts.min()])),
                        int(max([*self._counts[1:], counts.max()]))]
        self._speeds = [float(min([*self._speeds[:1], speeds.min()])),
                        float(max([*self._speeds[1:], speeds.max()]))]
        self._frame += n
        self._pos, self._fields = self._pos[n:], self._fields[n:]

    def result(self) -> dict | None:
        """The report (see `report`) of the frames added; None when no frame has a successor
        (a rollout whose first step is non-finite)."""
        if self._pos is not None and len(self._pos) > 2:
            self._measure(len(self._pos) - 2)
        if self._first is None:
            return None
        first, count = self._first
        return {
            "groups": {k: {"max_abs_z": float(z), "share_outside": float(o / max(r, 1))}
                       for k, (z, o, r) in first.items()},
            "contacts": [count, count],
            "training_contacts": self.ranges["contacts"],
            "tool_speed": self._speeds,
            "training_tool_speed": self.ranges["tool_speed"],
            "rollout": {
                "groups": {k: {"max_abs_z": z, "share_outside": float(o / max(r, 1))}
                           for k, (z, o, r) in self._groups.items()},
                "contacts": self._counts,
                "left_training_range_at_step": self._left,
            },
        }


def report(sim: Simulator, variables, ranges: dict, scene, positions: np.ndarray,
           fields: np.ndarray, stop: int | None = None) -> dict:
    """The report of one rollout: positions [T,V,3] (input frames 0, 1, then the predicted
    ones, kinematic rows scripted) and fields [T,V,nf] of the padded `scene`, frames up to
    `stop` (default all); `RolloutReport` takes them piece by piece.

    "groups", "contacts", "tool_speed": the scene as given, i.e. the first step's inputs (the
    given state, the rest geometry, the first contacts) and the tool's motion over the whole
    rollout: what `warnings` judges. "rollout": per group the largest |z| and share of rows
    outside over every step of the model's own rollout, and the first step where a group had
    more than SHARE_LIMIT of its rows outside (None: never), which shows a rollout drifting
    out of what the network saw in training (its own errors), not a scene outside it."""
    stop = len(positions) if stop is None else stop
    out = RolloutReport(sim, variables, ranges, scene)
    out.add(positions[:stop], fields[:stop])
    return out.result()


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
    outside (the worst trajectory), the ranges over all of them, which trajectories (indices)
    have a warning and at which step each rollout left the training range."""
    worst = lambda part, k: {
        "max_abs_z": max(part(r)["groups"][k]["max_abs_z"] for r in reports),
        "share_outside": max(part(r)["groups"][k]["share_outside"] for r in reports)}
    keys = reports[0]["groups"]
    span = lambda get: [min(get(r)[0] for r in reports), max(get(r)[1] for r in reports)]
    return {"groups": {k: worst(lambda r: r, k) for k in keys},
            "contacts": span(lambda r: r["contacts"]),
            "training_contacts": reports[0]["training_contacts"],
            "tool_speed": span(lambda r: r["tool_speed"]),
            "training_tool_speed": reports[0]["training_tool_speed"],
            "flagged_trajectories": [i for i, r in enumerate(reports) if warnings(r)],
            "rollout": {"groups": {k: worst(lambda r: r["rollout"], k) for k in keys},
                        "contacts": span(lambda r: r["rollout"]["contacts"]),
                        "left_training_range_at_step": [
                            r["rollout"]["left_training_range_at_step"] for r in reports]}}
