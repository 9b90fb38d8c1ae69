"""Host input pipeline: trajectories -> padded scenes -> batches of one size bucket -> device.

Each trajectory of a split is loaded once into an `Episode` (its padded `Scene`, and its
positions and fields padded to the bucket). A training example is a window (trajectory i, time t)
with frames t-1, t, t+1 (`Sample`). A batch holds `batch_size` windows of scenes of one `Bucket`,
stacked along a leading axis for `jax.vmap`. Batch `k` is a pure function of (seed, k), so a
resumed run sees exactly the batches an uninterrupted run would. `Prefetcher` builds batches and
puts them on the devices in a background thread while the step runs.

Data parallel over every device of every JAX process (`batch_sharding`): the batch axis is split
over a 1-D mesh of `jax.devices()`. Each process builds only the rows of a global batch that its
own devices hold (`process_rows`, `BatchSampler.batch(rows=...)`) and `place` assembles them into
one global array, so the global batch is the single-process one whatever the process count.
"""

from __future__ import annotations

import math
import queue
import threading
from collections.abc import Callable, Sequence
from typing import NamedTuple

import chex
import jax
import numpy as np
import tqdm
from jax.experimental import multihost_utils

from maven_jax.data import NODE_TYPES, Split
from maven_jax.mesh import build_topology
from maven_jax.scene import (
    Bucket,
    Scene,
    bucket_size,
    make_scene,
    merge_buckets,
    pad_vertices,
    scene_from_trajectory,
    stack_scenes,
)
from maven_jax.simulator import DataSpec, Sample, Simulator
from maven_jax.xla import jit

CAPACITY_MARGIN = 1.25


class Episode(NamedTuple):
    """One trajectory on the host, padded to its bucket."""

    scene: Scene
    world_pos: np.ndarray  # [T,Vp,3] float32
    fields: np.ndarray  # [T,Vp,nf] float32, DataSpec.fields order
    num_vertices: int  # real vertices V

    @property
    def num_frames(self) -> int:
        return self.world_pos.shape[0]


def data_spec(config, dataset_fields: Sequence[str] | None = None) -> DataSpec:
    """DataSpec of a run: the config's fields that the dataset stores (no head for absent ones;
    None: all the config's fields). The one place a DataSpec is built from a config."""
    fields = tuple(f for f in config.data.fields
                   if dataset_fields is None or f in dataset_fields)
    return DataSpec(
        fields=fields,
        input_fields=tuple(f for f in config.data.input_fields if f in fields),
        r_facet=float(config.data.r_facet),
        r_world=float(config.data.r_world),
        noise_std=float(config.data.noise_std),
        noise_history=float(config.data.noise_history),
        noise_random_scale=bool(config.data.noise_random_scale),
        augment_rotation=bool(config.data.augment_rotation),
    )


def run_episodes(config, split: Split, spec: DataSpec, hierarchy: str | None, limit: int = 0,
                 progress: bool = True, capacity: int | None = None) -> list[Episode]:
    """`load_episodes` with a run config's node types, contact settings (`capacity` None: the
    config's `data.contact_capacity`) and bucket limit (`data.max_buckets`)."""
    cap = config.data.contact_capacity if capacity is None else capacity
    return load_episodes(split, spec, config.data.node_types, config.data.contact_factor,
                         limit=limit, progress=progress, capacity=cap, hierarchy=hierarchy,
                         max_buckets=config.data.max_buckets)


def check_node_types(traj: dict, allowed: Sequence[str], where: str) -> None:
    codes = {NODE_TYPES[n] for n in allowed}
    found = set(np.unique(traj["node_type"]).tolist())
    if not found <= codes:
        names = {v: k for k, v in NODE_TYPES.items()}
        extra = ", ".join(names[c] for c in sorted(found - codes))
        raise ValueError(f"{where}: node types {extra} not used by this dataset config "
                         f"(allowed: {', '.join(allowed)})")


def load_episodes(split: Split, spec: DataSpec, node_types: Sequence[str] = tuple(NODE_TYPES),
                  contact_factor: float = 2.0, limit: int = 0, progress: bool = True,
                  capacity: int = 0, hierarchy: str | None = None,
                  max_buckets: int = 0) -> list[Episode]:
    """Load (up to `limit`, 0 = all) trajectories of a split as padded `Episode`s; `capacity` > 0
    sets the contact pair slots of every scene that can touch (`fit_capacity`), else they are
    `contact_factor` x its deformable contact facets; `hierarchy` is the model's
    `Model.hierarchy` (the coarse levels its scenes carry, None: none). `max_buckets` > 0 pads
    the scenes to at most that many buckets (`maven_jax.scene.merge_buckets`): each bucket
    compiles its own training step and rollout."""
    n = len(split) if limit <= 0 else min(limit, len(split))
    episodes, statics = [], []
    for i in tqdm.trange(n, desc=f"load {split.name}", disable=not progress, leave=False):
        traj = split[i]
        check_node_types(traj, node_types, f"split {split.name}: trajectory {i}")
        episodes.append(make_episode(traj, spec, contact_factor, hierarchy))
        statics.append({k: traj[k] for k in ("mesh_pos", "node_type", "cells_tet", "cells_hex",
                                             "obstacle_facets")})
    merged = merge_buckets([ep.scene.bucket for ep in episodes], max_buckets)
    episodes = [ep if b == ep.scene.bucket else ep._replace(
                    scene=scene_from_trajectory(static, b, contact_factor=contact_factor,
                                                hierarchy=hierarchy),
                    world_pos=pad_vertices(ep.world_pos, b.vertices, axis=1),
                    fields=pad_vertices(ep.fields, b.vertices, axis=1))
                for ep, static, b in zip(episodes, statics, merged)]
    return with_capacity(episodes, capacity)


def make_episode(traj: dict, spec: DataSpec, contact_factor: float = 2.0,
                 hierarchy: str | None = None) -> Episode:
    """One validated trajectory dict as a padded `Episode` (no contact capacity fit: see
    `with_capacity`). Shared by the dataset splits and `experiments.scene_file`'s user scenes."""
    num_v = traj["mesh_pos"].shape[0]
    topo = build_topology(traj["cells_tet"], traj["cells_hex"], traj["obstacle_facets"], num_v)
    scene = make_scene(traj["mesh_pos"], traj["node_type"], topology=topo,
                       contact_factor=contact_factor, hierarchy=hierarchy)
    bucket = scene.bucket
    T = traj["world_pos"].shape[0]
    fields = (np.concatenate([traj[f] for f in spec.fields], axis=-1) if spec.fields
              else np.zeros((T, num_v, 0), np.float32))
    return Episode(
        scene=scene,
        world_pos=pad_vertices(traj["world_pos"], bucket.vertices, axis=1),
        fields=pad_vertices(fields.astype(np.float32), bucket.vertices, axis=1),
        num_vertices=num_v,
    )


def episode_contacts(episodes: Sequence[Episode], sim: Simulator, progress: bool = True,
                     chunk: int = 16) -> np.ndarray:
    """[E, 3] int64 per episode: most pairs, most broad-phase candidates of any frame, and the
    searches that overflowed, of the model's own contact search (`Simulator.contacts`) at the
    episode's capacity (zeros where its scene cannot touch); frames go through in chunks of
    `chunk` (the last one repeats the final frame). In a multi-process run each process searches
    every `jax.process_count()`-th episode and the rows are combined over the processes (the same
    numbers, 1/N of the work each)."""

    @jit
    def counts(scene, frames):
        def one(pos):
            c = sim.contacts(scene, pos)
            return c.count, c.candidates, c.overflow > 0
        return jax.lax.map(one, frames)

    rows = np.zeros((len(episodes), 3), np.int64)
    mine = range(jax.process_index(), len(episodes), jax.process_count())
    for i in tqdm.tqdm(mine, desc="contact pairs", disable=not progress, leave=False):
        ep = episodes[i]
        if not sim.capacity(ep.scene):
            continue
        frames = ep.world_pos[np.minimum(np.arange(-(-ep.num_frames // chunk) * chunk),
                                         ep.num_frames - 1)]  # whole chunks: one compile
        for part in frames.reshape(-1, chunk, *frames.shape[1:]):
            n, c, o = jax.device_get(counts(ep.scene, part))
            rows[i] = max(rows[i, 0], n.max()), max(rows[i, 1], c.max()), rows[i, 2] + o.sum()
    if jax.process_count() > 1:  # every other process's rows are zero here
        rows = multihost_utils.process_allgather(rows).sum(axis=0)
    return rows


def max_contacts(episodes: Sequence[Episode], sim: Simulator,
                 progress: bool = True) -> tuple[int, int, int]:
    """(most pairs, most broad-phase candidates of any frame, searches that overflowed) over
    `episodes` (`episode_contacts`)."""
    rows = episode_contacts(episodes, sim, progress)
    return int(rows[:, 0].max(initial=0)), int(rows[:, 1].max(initial=0)), int(rows[:, 2].sum())


def most_pairs(scene) -> int:
    """Every (receiver, sender) pair of the scene's search tables: more slots cannot help."""
    return max(scene.contact_receivers.shape[-1] * scene.contact_senders.shape[-1],
               scene.world_receivers.shape[-1] * scene.world_senders.shape[-1])


def fit_capacity(episodes: Sequence[Episode], sim: Simulator, margin: float = CAPACITY_MARGIN,
                 progress: bool = True, minimum: int = 0) -> int:
    """Contact pair slots sized from the data: `margin` x the most pairs (and x the most
    broad-phase candidates / `candidate_factor`) of any frame of `episodes`, bucketed, and at
    least `minimum`. The default capacity is 1.3-60x the real count, and every processor layer
    pays for every slot. Where a search at the scenes' capacity overflows, the counts are only
    lower bounds: the episodes that overflowed are searched again at twice the capacity until
    none does, so the slots always hold every pair of the data. 0 when no frame of `episodes`
    has a pair."""
    capacity = max((sim.capacity(ep.scene) for ep in episodes), default=0)
    if not capacity:
        return minimum
    rows = episode_contacts(episodes, sim, progress)
    while (redo := np.flatnonzero(rows[:, 2])).size:  # only these counts are lower bounds
        if capacity >= max(most_pairs(episodes[i].scene) for i in redo):
            raise ValueError(f"the contact search overflows at {capacity} pair slots, more than "
                             "every (receiver, sender) pair: raise model.contact.cell_slots")
        capacity = bucket_size(2 * capacity)
        rows[redo] = episode_contacts(with_capacity([episodes[i] for i in redo], capacity), sim,
                                      progress)
    pairs, cands = int(rows[:, 0].max()), int(rows[:, 1].max())
    need = max(pairs, cands / sim.config.contact.candidate_factor)
    return max(bucket_size(math.ceil(margin * need)) if pairs else 0, minimum)


def with_capacity(episodes: Sequence[Episode], capacity: int) -> list[Episode]:
    """The episodes with `capacity` contact pair slots in every scene that can touch."""
    return [ep._replace(scene=ep.scene.replace(contact_capacity=capacity,
                                               world_capacity=capacity))
            if capacity and ep.scene.has_contact else ep for ep in episodes]


def sample_at(episode: Episode, t: int, history: int = 0) -> Sample:
    """The training window at time t (1 + history <= t <= T-2): frames t-1-history .. t+1 and
    fields t-history .. t+1 (`history` pushforward frames, `Simulator.pushforward`)."""
    if not 1 + history <= t <= episode.num_frames - 2:
        raise ValueError(f"window t={t} outside [{1 + history}, {episode.num_frames - 2}]")
    return Sample(world_pos=episode.world_pos[t - 1 - history:t + 2],
                  fields=episode.fields[t - history:t + 2])


class Batch(NamedTuple):
    """Scenes and samples with a leading batch axis."""

    scene: Scene
    sample: Sample


class BatchSampler:
    """Deterministic batches of `batch_size` windows whose scenes share one bucket.

    A bucket group is drawn with probability proportional to its number of windows, then windows
    uniformly (with replacement) inside it, so every window is equally likely. With `history`
    pushforward frames a window needs that many frames before it.
    """

    def __init__(self, episodes: Sequence[Episode], batch_size: int, seed: int,
                 history: int = 0):
        self.episodes = list(episodes)
        self.batch_size = batch_size
        self.seed = seed
        self.history = history
        groups: dict[Bucket, list[tuple[int, int]]] = {}
        for i, ep in enumerate(self.episodes):
            groups.setdefault(ep.scene.bucket, []).extend((i, t) for t in
                                                          range(1 + history, ep.num_frames - 1))
        self.groups = [np.asarray(w, np.int64) for w in groups.values() if w]
        if not self.groups:
            raise ValueError("no training windows: every trajectory has fewer than 3 frames")
        sizes = np.array([len(g) for g in self.groups], np.float64)
        self.weights = sizes / sizes.sum()

    @property
    def buckets(self) -> list[Bucket]:
        return [self.episodes[g[0, 0]].scene.bucket for g in self.groups]

    def windows(self, step: int, stream: int = 0) -> np.ndarray:
        """[batch_size, 2] (trajectory, t) of batch `step`: a pure function of (seed, stream,
        step); separate streams (training, warm-up, validation) never share draws."""
        rng = np.random.default_rng([self.seed, stream, step])
        group = self.groups[rng.choice(len(self.groups), p=self.weights)]
        return group[rng.integers(0, len(group), self.batch_size)]

    def batch(self, step: int, stream: int = 0, rows: np.ndarray | None = None) -> Batch:
        """Batch `step` of `stream`, or only its `rows` (a process's part, `process_rows`)."""
        windows = self.windows(step, stream)
        return make_batch(self.episodes, windows if rows is None else windows[rows],
                          self.history)


def make_batch(episodes: Sequence[Episode], windows: np.ndarray, history: int = 0) -> Batch:
    """Stack the scenes and windows [(trajectory, t), ...] (one bucket) into a `Batch`."""
    scene = stack_scenes([episodes[i].scene for i, _ in windows])
    samples = [sample_at(episodes[i], int(t), history) for i, t in windows]
    sample = jax.tree_util.tree_map(lambda *xs: np.stack(xs), *samples)
    chex.assert_tree_shape_prefix(sample, (len(windows),))
    return Batch(scene=scene, sample=sample)


def batch_sharding(devices: Sequence[jax.Device] | None = None) -> jax.sharding.NamedSharding:
    """Leading (batch) axis split over a 1-D mesh of `devices` (default: every device of every
    process, `jax.devices()`; the local ones in a single-process run); the rest replicated."""
    mesh = jax.sharding.Mesh(np.asarray(devices or jax.devices()), ("batch",))
    return jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("batch"))


def local_sharding(sharding: jax.sharding.NamedSharding) -> jax.sharding.NamedSharding:
    """`sharding` on the mesh of this process's own devices of its mesh (itself in a
    single-process run): for work each process does alone, e.g. validation."""
    mine = [d for d in sharding.mesh.devices.flat if d.process_index == jax.process_index()]
    return batch_sharding(mine) if len(mine) < sharding.mesh.size else sharding


def process_rows(sharding: jax.sharding.NamedSharding, batch_size: int) -> np.ndarray:
    """[rows] the global batch rows this process's devices hold under `sharding`, in the order
    `jax.make_array_from_process_local_data` reads a process's local rows (all rows, in order,
    in a single-process run)."""
    starts = sorted((s[0].start or 0, s[0].stop or batch_size) for s in
                    sharding.addressable_devices_indices_map((batch_size,)).values())
    return np.concatenate([np.arange(a, b) for a, b in dict(starts).items()])


def place(local, sharding: jax.sharding.NamedSharding):
    """One global array per leaf from this process's part: its `process_rows` of a batch (for
    the batch sharding) or the whole value, the same on every process (for `replicated`).
    In a single-process run this is `jax.device_put(local, sharding)`."""
    return jax.make_array_from_process_local_data(sharding, local)


def local_replica(tree, sharding: jax.sharding.NamedSharding):
    """This process's copies of the replicated global arrays of `tree`, as arrays replicated
    over the process-local mesh `sharding` (`local_sharding`): no copy, no communication."""
    rep = replicated(sharding)
    return jax.tree_util.tree_map(
        lambda x: x if x.is_fully_addressable else jax.make_array_from_single_device_arrays(
            x.shape, rep, [s.data for s in x.addressable_shards]), tree)


def replicated(sharding: jax.sharding.NamedSharding) -> jax.sharding.NamedSharding:
    """Full replication on the same mesh (parameters, optimiser state)."""
    return jax.sharding.NamedSharding(sharding.mesh, jax.sharding.PartitionSpec())


class Prefetcher:
    """Iterate `(step, make(step))` for step in [start, stop), built `depth` ahead in a thread.

    `place` (e.g. `jax.device_put` with a sharding) runs in the thread too, so the copy to the
    devices overlaps with the running step. An exception in the thread is re-raised here.
    """

    _END = object()

    def __init__(self, make: Callable[[int], object], start: int, stop: int, depth: int = 2,
                 place: Callable[[object], object] = lambda x: x):
        self._queue: queue.Queue = queue.Queue(maxsize=max(1, depth))
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, args=(make, place, start, stop),
                                        daemon=True)
        self._thread.start()

    def _put(self, item) -> bool:
        while not self._stop.is_set():
            try:
                self._queue.put(item, timeout=0.1)
                return True
            except queue.Full:
                continue
        return False

    def _run(self, make, place, start, stop):
        try:
            for step in range(start, stop):
                if not self._put((step, place(make(step)))):
                    return
        except BaseException as e:  # handed to the consumer, raised there
            self._put(e)
            return
        self._put(self._END)

    def __iter__(self):
        while True:
            item = self._queue.get()
            if item is self._END:
                return
            if isinstance(item, BaseException):
                raise item
            yield item

    def close(self) -> None:
        """Stop the thread (it may be blocked on a full queue) and wait for it."""
        self._stop.set()
        self._thread.join()

    def __enter__(self) -> Prefetcher:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
