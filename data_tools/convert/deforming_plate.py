"""MeshGraphNets Deforming Plate (`meta.json` + `{train,valid,test}.tfrecord`) -> dataset.

Each record holds one trajectory: `mesh_pos [1,V,3]`, `node_type [1,V,1]`, `cells [1,C,4]`
(static) and `world_pos [T,V,3]`, `stress [T,V,1]` (dynamic); there is no separate actuator
surface field. When the actuator (node type 1) is meshed with tets in `cells`, it becomes a
kinematic body: its tets are removed and their outward boundary faces become `obstacle_facets`.
Actuator vertices in no cell have no surface in the record: refused, or with `actuator_hull`
their convex hull (at rest) becomes the surface, checked to pass through every one of them.
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping
from pathlib import Path

import numpy as np
from scipy.spatial import ConvexHull, Delaunay, QhullError

from data_tools.convert.common import (
    ALL_FRAMES,
    ConvertError,
    FrameWindow,
    SplitSource,
    build_scene,
    check_closed,
    checked,
    write_dataset,
)
from data_tools.convert.tfrecord import (
    FieldSpec,
    count_records,
    decode_fields,
    read_meta,
    read_records,
)
from maven_jax.data import NODE_TYPES, Dataset, NodeType

SPLITS = ("train", "valid", "test")
REQUIRED = ("mesh_pos", "world_pos", "node_type", "cells")


def _fixed(a: np.ndarray, where: str, name: str, shape: tuple) -> np.ndarray:
    """Check `a` against `shape` (None = any size)."""
    if a.ndim != len(shape) or any(s is not None and s != n for s, n in zip(shape, a.shape)):
        want = ["*" if s is None else s for s in shape]
        raise ConvertError(f"{where}: field {name}: shape {list(a.shape)}, expected {want}")
    return a


def hull_surface(points: np.ndarray, where: str) -> np.ndarray:
    """Outward triangles [F,3] of the convex hull of `points` using every point as a vertex.

    Hull faces are grouped by plane and each plane's points re-triangulated (Delaunay in the
    plane), so points inside a flat face become vertices too. A point inside the hull (a
    non-convex body, or interior vertices) is refused: the hull would not be its surface.
    """
    x = np.asarray(points, np.float64)
    tol = 1e-6 * float(np.ptp(x, axis=0).max()) if len(x) else 0.0
    try:
        hull = ConvexHull(x)
    except (QhullError, ValueError):
        raise ConvertError(f"{where}: the {len(x)} actuator vertices are flat or too few for a "
                           f"closed hull") from None
    dist = x @ hull.equations[:, :3].T + hull.equations[:, 3]
    inside = np.all(dist < -tol, axis=1)
    if np.any(inside):
        raise ConvertError(f"{where}: {int(inside.sum())} actuator vertices lie inside the convex "
                           f"hull of the others: the actuator is not convex (or has interior "
                           f"vertices), so its hull is not its surface")
    planes: list[np.ndarray] = []
    for eq in hull.equations:
        if not any(abs(eq[:3] @ q[:3] - 1) < 1e-9 and abs(eq[3] - q[3]) <= tol for q in planes):
            planes.append(eq)
    triangles = []
    for eq in planes:
        members = np.flatnonzero(np.abs(x @ eq[:3] + eq[3]) <= tol)
        u = np.cross(eq[:3], [1.0, 0, 0] if abs(eq[0]) < 0.9 else [0, 1.0, 0])
        u /= np.linalg.norm(u)
        flat = np.stack([x[members] @ u, x[members] @ np.cross(eq[:3], u)], axis=1)
        tri = members[Delaunay(flat).simplices]
        a, b, c = x[tri[:, 0]], x[tri[:, 1]], x[tri[:, 2]]
        flip = np.cross(b - a, c - a) @ eq[:3] < 0
        tri[flip] = tri[flip][:, [0, 2, 1]]
        triangles.append(tri)
    triangles = np.concatenate(triangles)
    check_closed(triangles, f"{where}: actuator hull")
    return triangles


def actuator_facets(mesh_pos: np.ndarray, node_type: np.ndarray, cells: np.ndarray,
                    where: str, hull: bool) -> np.ndarray:
    """Kinematic facets [F,4] for actuator vertices that are in no cell (none: empty)."""
    in_cell = np.zeros(len(mesh_pos), bool)
    flat = cells.ravel()
    in_cell[flat[(flat >= 0) & (flat < len(mesh_pos))]] = True  # build_scene reports the rest
    orphan = np.flatnonzero((node_type == NodeType.OBSTACLE) & ~in_cell)
    stray = np.flatnonzero((node_type != NodeType.OBSTACLE) & ~in_cell)
    if len(stray):
        raise ConvertError(f"{where}: field cells: {len(stray)} plate vertices (node type 0/3, "
                           f"e.g. vertex {int(stray[0])}) are in no cell; refusing to drop them")
    if not len(orphan):
        return np.zeros((0, 4), np.int64)
    if not hull:
        total = int(np.sum(node_type == NodeType.OBSTACLE))
        raise ConvertError(f"{where}: actuator: {len(orphan)} of its {total} vertices (node type "
                           f"1) are in no cell, so the record gives no actuator surface; pass "
                           f"--actuator-hull to use their convex hull (a convex actuator)")
    tri = orphan[hull_surface(mesh_pos[orphan], f"{where}: actuator")]
    return np.concatenate([tri, -np.ones((len(tri), 1), np.int64)], axis=1)


def record_to_trajectory(raw: Mapping[str, np.ndarray], where: str,
                         window: FrameWindow = ALL_FRAMES, actuator_hull: bool = False
                         ) -> dict[str, np.ndarray]:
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
    facets = actuator_facets(mesh_pos, node_type, cells, where, actuator_hull)
    scene, keep = build_scene(mesh_pos, node_type, cells, np.zeros((0, 8), np.int64), facets,
                              where)
    frames = window.indices(world_pos.shape[0], where)
    traj = {**scene, "world_pos": world_pos[frames][:, keep].astype(np.float32)}
    if "stress" in raw:
        stress = _fixed(raw["stress"], where, "stress", (world_pos.shape[0], num_vertices, 1))
        traj["stress"] = stress[frames][:, keep].astype(np.float32)
    return checked(traj, where)


def iter_trajectories(path: Path, specs: dict[str, FieldSpec], limit: int | None,
                      window: FrameWindow, actuator_hull: bool = False
                      ) -> Iterator[dict[str, np.ndarray]]:
    """Trajectories of one TFRecord file, in record order."""
    for k, payload in read_records(path):
        if limit is not None and k >= limit:
            return
        where = f"{path}: record {k}"
        yield record_to_trajectory(decode_fields(payload, specs, where), where, window,
                                   actuator_hull)


def convert_deforming_plate(src: str | Path, out: str | Path, splits: list[str] | None = None,
                            max_trajectories: int | None = None,
                            window: FrameWindow = ALL_FRAMES, per_shard: int = 16,
                            overwrite: bool = False, units: Mapping[str, str] | None = None,
                            actuator_hull: bool = False) -> Dataset:
    """Convert a Deforming Plate folder (meta.json + split tfrecords) into a dataset at `out`.

    `splits` picks source splits (default: all of train/valid/test present), `max_trajectories`
    caps each split, `window` crops/subsamples frames (the paper used 100-step windows),
    `actuator_hull` gives actuator vertices in no cell their convex hull as surface.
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
        sources[split] = SplitSource(count, iter_trajectories(path, specs, count, window,
                                                              actuator_hull))
    dt = float(meta.get("dt") or 0.0)
    params = {"src": str(src), "window": window._asdict(), "max_trajectories": max_trajectories,
              "actuator_hull": actuator_hull, "source_dt": dt,
              "trajectory_length": meta.get("trajectory_length")}
    return write_dataset(out, "deforming_plate", sources,
                         {"converter": "deforming_plate", "params": params},
                         dt=(dt if dt > 0 else 1.0) * window.stride,
                         units=units or {"length": "m", "stress": "Pa", "time": "frame"},
                         per_shard=per_shard, overwrite=overwrite)
