"""MeshGraphNets Deforming Plate (`meta.json` + `{train,valid,test}.tfrecord`) -> dataset.

Each record holds one trajectory: `mesh_pos [1,V,3]`, `node_type [1,V,1]`, `cells [1,C,4]`
(static) and `world_pos [T,V,3]`, `stress [T,V,1]` (dynamic). The actuator (node type 1) is
meshed with tets in the source; here it becomes a kinematic body: its tets are removed and their
outward boundary faces become `obstacle_facets`, so the plate keeps only its own cells.
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping
from pathlib import Path

import numpy as np

from data_tools.convert.common import (
    ALL_FRAMES,
    ConvertError,
    FrameWindow,
    SplitSource,
    build_scene,
    write_dataset,
)
from data_tools.convert.tfrecord import (
    FieldSpec,
    count_records,
    decode_fields,
    read_meta,
    read_records,
)
from maven_jax.data import NODE_TYPES, Dataset

SPLITS = ("train", "valid", "test")
REQUIRED = ("mesh_pos", "world_pos", "node_type", "cells")


def _fixed(a: np.ndarray, where: str, name: str, shape: tuple) -> np.ndarray:
    """Check `a` against `shape` (None = any size)."""
    if a.ndim != len(shape) or any(s is not None and s != n for s, n in zip(shape, a.shape)):
        want = ["*" if s is None else s for s in shape]
        raise ConvertError(f"{where}: field {name}: shape {list(a.shape)}, expected {want}")
    return a


def record_to_trajectory(raw: Mapping[str, np.ndarray], where: str,
                         window: FrameWindow = ALL_FRAMES) -> dict[str, np.ndarray]:
    """One decoded Deforming Plate record -> a trajectory dict (actuator split off)."""
    for name in REQUIRED:
        if name not in raw:
            raise ConvertError(f"{where}: field {name}: missing")
    mesh_pos = _fixed(raw["mesh_pos"], where, "mesh_pos", (1, None, 3))[0]
    num_vertices = mesh_pos.shape[0]
    node_type = _fixed(raw["node_type"], where, "node_type", (1, num_vertices, 1))[0, :, 0]
    cells = _fixed(raw["cells"], where, "cells", (1, None, 4))[0]
    world_pos = _fixed(raw["world_pos"], where, "world_pos", (None, num_vertices, 3))
    unknown = ~np.isin(node_type, list(NODE_TYPES.values()))
    if np.any(unknown):
        v = int(np.argmax(unknown))
        raise ConvertError(f"{where}: field node_type: unknown code {int(node_type[v])} at vertex "
                           f"{v}; known: {NODE_TYPES}")
    scene, keep = build_scene(mesh_pos, node_type, cells, np.zeros((0, 8), np.int64),
                              np.zeros((0, 4), np.int64), where)
    frames = window.indices(world_pos.shape[0], where)
    traj = {**scene, "world_pos": world_pos[frames][:, keep].astype(np.float32)}
    if "stress" in raw:
        stress = _fixed(raw["stress"], where, "stress", (world_pos.shape[0], num_vertices, 1))
        traj["stress"] = stress[frames][:, keep].astype(np.float32)
    return traj


def iter_trajectories(path: Path, specs: dict[str, FieldSpec], limit: int | None,
                      window: FrameWindow) -> Iterator[dict[str, np.ndarray]]:
    """Trajectories of one TFRecord file, in record order."""
    for k, payload in read_records(path):
        if limit is not None and k >= limit:
            return
        where = f"{path}: record {k}"
        yield record_to_trajectory(decode_fields(payload, specs, where), where, window)


def convert_deforming_plate(src: str | Path, out: str | Path, splits: list[str] | None = None,
                            max_trajectories: int | None = None,
                            window: FrameWindow = ALL_FRAMES, per_shard: int = 16,
                            overwrite: bool = False, units: Mapping[str, str] | None = None
                            ) -> Dataset:
    """Convert a Deforming Plate folder (meta.json + split tfrecords) into a dataset at `out`.

    `splits` picks source splits (default: all of train/valid/test present), `max_trajectories`
    caps each split, `window` crops/subsamples frames (the paper used 100-step windows).
    """
    src = Path(src)
    specs, meta = read_meta(src / "meta.json")
    for name in REQUIRED:
        if name not in specs:
            raise ConvertError(f"{src / 'meta.json'}: field {name}: missing from field_names")
    wanted = splits or [s for s in SPLITS if (src / f"{s}.tfrecord").exists()]
    sources = {}
    for split in wanted:
        path = src / f"{split}.tfrecord"
        if not path.exists():
            raise ConvertError(f"{path}: split {split}: file not found")
        count = count_records(path)
        if max_trajectories is not None:
            count = min(count, max_trajectories)
        sources[split] = SplitSource(count, iter_trajectories(path, specs, count, window))
    dt = float(meta.get("dt") or 0.0)
    params = {"src": str(src), "window": window._asdict(), "max_trajectories": max_trajectories,
              "source_dt": dt, "trajectory_length": meta.get("trajectory_length")}
    return write_dataset(out, "deforming_plate", sources,
                         {"converter": "deforming_plate", "params": params},
                         dt=(dt if dt > 0 else 1.0) * window.stride,
                         units=units or {"length": "m", "stress": "Pa", "time": "frame"},
                         per_shard=per_shard, overwrite=overwrite)
