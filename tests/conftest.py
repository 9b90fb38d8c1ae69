"""Shared fixtures: a tiny valid mixed scene (hex + tet + kinematic quad and triangle) and a tiny
dataset folder written with `maven_jax.data`."""

from __future__ import annotations

import numpy as np
import pytest

from maven_jax import data

UNIT_HEX = np.array(
    [[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0], [0, 0, 1], [1, 0, 1], [1, 1, 1], [0, 1, 1]], float
)
UNIT_TET = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], float)


def tiny_trajectory(num_frames: int = 3, seed: int = 0, stress: bool = True) -> dict:
    """19 vertices: a unit hex (0-7, vertex 0 HANDLE), a unit tet (8-11), a kinematic quad (12-15)
    and triangle (16-18). Positions move a little per frame; float64 on purpose (writer casts)."""
    rng = np.random.default_rng(seed)
    quad = np.array([[0, 0, -1], [1, 0, -1], [1, 1, -1], [0, 1, -1]], float)
    tri = np.array([[3, 0, 0], [4, 0, 0], [3, 1, 0]], float)
    mesh_pos = np.concatenate([UNIT_HEX, UNIT_TET + [2.0, 0, 0], quad, tri])
    node_type = np.zeros(len(mesh_pos), np.int64)
    node_type[0] = data.NodeType.HANDLE
    node_type[12:] = data.NodeType.OBSTACLE
    motion = 0.01 * rng.standard_normal((num_frames, len(mesh_pos), 3)).cumsum(axis=0)
    traj = {
        "mesh_pos": mesh_pos,
        "world_pos": mesh_pos + motion,
        "node_type": node_type,
        "cells_tet": np.array([[8, 9, 10, 11]]),
        "cells_hex": np.arange(8)[None],
        "obstacle_facets": np.array([[12, 13, 14, 15], [16, 17, 18, -1]]),
    }
    if stress:
        traj["stress"] = rng.uniform(0, 5, (num_frames, len(mesh_pos), 1))
    return traj


def tiny_meta(splits: dict[str, int], shards: dict[str, int], stress: bool = True) -> dict:
    """meta.json for `tiny_trajectory` data: splits {name: num_trajectories}, shards {name: n}."""
    names = [*data.REQUIRED_FIELDS, *(["stress"] if stress else [])]
    return {
        "format_version": data.FORMAT_VERSION,
        "name": "tiny",
        "units": {"length": "m", "stress": "Pa"},
        "dt": 0.1,
        "fields": {f: data.FIELDS[f] for f in names},
        "node_types": data.NODE_TYPES,
        "element_types": ["tet4", "hex8"],
        "splits": {s: {"num_trajectories": n, "num_shards": shards[s]} for s, n in splits.items()},
        "source": {"generator": "tests", "params": {}, "seed": 0},
    }


@pytest.fixture
def tiny_dataset(tmp_path):
    """A dataset folder: train = 2 shards (3 + 2 trajectories, T = 3..7), valid = 1 shard (2)."""
    root = tmp_path / "ds"
    layout = {"train": [[0, 1, 2], [3, 4]], "valid": [[5, 6]]}
    for split, shards in layout.items():
        for i, seeds in enumerate(shards):
            trajs = [tiny_trajectory(3 + s % 5, seed=s) for s in seeds]
            data.write_shard(root, split, i, len(shards), trajs)
    counts = {s: sum(map(len, v)) for s, v in layout.items()}
    data.write_meta(root, tiny_meta(counts, {s: len(v) for s, v in layout.items()}))
    return root


@pytest.fixture
def make_trajectory():
    """`tiny_trajectory` as a fixture: make_trajectory(num_frames=3, seed=0, stress=True)."""
    return tiny_trajectory


@pytest.fixture
def make_meta():
    """`tiny_meta` as a fixture: make_meta(splits, shards, stress=True)."""
    return tiny_meta
