"""Shared pieces of the converters: errors, scene assembly, frame windows and the dataset writer.

Every converter turns its source into trajectory dicts (docs/design.md, "A trajectory") through
`build_scene`, which is where kinematic bodies are split off, cells are oriented and unused
vertices are dropped, and writes them with `write_dataset`, which shards them with
`maven_jax.data.write_shard` (validating every trajectory) and writes `meta.json` last.
"""

from __future__ import annotations

import itertools
import math
import re
from collections.abc import Callable, Iterable, Iterator, Mapping
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
from tqdm import tqdm

from maven_jax import data
from maven_jax.data import DatasetError, NodeType
from maven_jax.geometry import hex_volume, tet_volume
from maven_jax.mesh import boundary_facets, obstacle_table

# Reversing a hex: swap the two ends of every bottom/top edge loop (keeps VTK order, flips sign).
_HEX_FLIP = np.array([0, 3, 2, 1, 4, 7, 6, 5])


class ConvertError(DatasetError):
    """A source file cannot be converted; the one-line message names the file and the item."""


def fail(file: str | Path, item: str, problem: str) -> ConvertError:
    """`ConvertError("FILE: ITEM: PROBLEM")` (item: record, trajectory, frame, field, label)."""
    return ConvertError(f"{file}: {item}: {problem}")


class FrameWindow(NamedTuple):
    """Frames `start, start+stride, ...` of a trajectory, at most `count` of them (None: all)."""

    start: int = 0
    count: int | None = None
    stride: int = 1

    def indices(self, num_frames: int, where: str) -> np.ndarray:
        """Frame indices kept out of `num_frames`; an empty window is an error."""
        if self.start < 0 or self.stride < 1 or (self.count is not None and self.count < 1):
            raise ConvertError(f"{where}: bad frame window {tuple(self)} (start >= 0, stride >= 1,"
                               f" count >= 1)")
        idx = np.arange(self.start, num_frames, self.stride)[: self.count]
        if len(idx) == 0:
            raise ConvertError(f"{where}: frame window {tuple(self)} is empty: the source has "
                               f"{num_frames} frames")
        return idx


ALL_FRAMES = FrameWindow()


def orient_cells(mesh_pos: np.ndarray, cells: np.ndarray, where: str) -> np.ndarray:
    """Reorder tet4/hex8 rows with negative rest volume so every cell is positively oriented.

    Sources (COMSOL, SOFA, user meshes) do not all follow the VTK orientation; the dataset
    requires positive signed rest volumes. A flat cell cannot be fixed and is an error.
    """
    if len(cells) == 0:
        return cells
    tet = cells.shape[1] == 4
    x = np.asarray(mesh_pos)[cells]
    vol = np.asarray((tet_volume if tet else hex_volume)(x))
    # flat within float32 round-off of the cell's size (volumes are float32 unless x64 is on)
    flat = np.abs(vol) <= 1e-6 * np.ptp(x, axis=1).max(axis=1) ** 3
    if np.any(flat):
        row = int(np.argmax(flat))
        raise ConvertError(f"{where}: {'tet' if tet else 'hex'} cell {row} "
                           f"{cells[row].tolist()} has zero rest volume")
    out = cells.copy()
    neg = vol < 0
    out[neg] = cells[neg][:, [0, 2, 1, 3] if tet else _HEX_FLIP]
    return out


def check_closed(triangles: np.ndarray, where: str) -> None:
    """Refuse a triangle surface with an edge not shared by exactly two triangles."""
    edges = np.sort(np.asarray(triangles)[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1)
    uniq, count = np.unique(edges, axis=0, return_counts=True)
    bad = uniq[count != 2]
    if len(bad):
        raise ConvertError(f"{where}: surface is not closed ({len(bad)} edges not shared by "
                           f"exactly two triangles, e.g. {bad[0].tolist()})")


def _unique_facets(facets: np.ndarray) -> np.ndarray:
    """Drop repeated facets (same vertex set), keeping the first orientation."""
    if len(facets) == 0:
        return facets
    _, first = np.unique(np.sort(facets, axis=1), axis=0, return_index=True)
    return facets[np.sort(first)]


def build_scene(mesh_pos: np.ndarray, node_type: np.ndarray, cells_tet: np.ndarray,
                cells_hex: np.ndarray, facets: np.ndarray, where: str
                ) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """Assemble a scene from a source mesh whose kinematic vertices are already typed OBSTACLE.

    Cells whose vertices are all OBSTACLE belong to a kinematic body: they are removed and their
    outward boundary faces become `obstacle_facets`, as do the given surface `facets` [F,4]
    lying wholly on OBSTACLE vertices (other surface facets only annotate a deformable body and
    are dropped). A cell mixing OBSTACLE and deformable vertices is an error. Vertices left in no
    cell and no facet are dropped. Returns the scene (mesh_pos, node_type, cells_tet, cells_hex,
    obstacle_facets; float32/int32) and `keep`, the source index of each kept vertex, so that
    per-frame arrays are converted with `a[:, keep]`.
    """
    num_vertices = len(mesh_pos)
    kinematic = np.asarray(node_type) == NodeType.OBSTACLE
    deformable: dict[str, np.ndarray] = {}
    surface = obstacle_table(facets)
    on_kinematic = kinematic[np.maximum(surface, 0)] | (surface < 0)
    obstacle = [surface[np.all(on_kinematic, axis=1)]]
    kin_cells = {"cells_tet": np.zeros((0, 4), np.int64), "cells_hex": np.zeros((0, 8), np.int64)}
    for name, cells in (("cells_tet", cells_tet), ("cells_hex", cells_hex)):
        cells = np.asarray(cells, np.int64).reshape(-1, 4 if name == "cells_tet" else 8)
        bad = (cells < 0) | (cells >= num_vertices)
        if np.any(bad):
            row = int(np.argmax(bad.any(axis=1)))
            raise ConvertError(f"{where}: {name} row {row}: vertex index out of range "
                               f"[0, {num_vertices}): {cells[row].tolist()}")
        cells = orient_cells(mesh_pos, cells, f"{where}: {name}")
        k = kinematic[cells]
        mixed = k.any(axis=1) & ~k.all(axis=1)
        if np.any(mixed):
            row = int(np.argmax(mixed))
            raise ConvertError(f"{where}: {name} row {row} {cells[row].tolist()} mixes kinematic "
                               f"(OBSTACLE) and deformable vertices")
        deformable[name] = cells[~k.all(axis=1)]
        kin_cells[name] = cells[k.all(axis=1)]
    obstacle.append(boundary_facets(kin_cells["cells_tet"], kin_cells["cells_hex"]))
    obstacle_facets = _unique_facets(np.concatenate(obstacle).astype(np.int64))

    used = np.zeros(num_vertices, bool)
    for table in (deformable["cells_tet"], deformable["cells_hex"], obstacle_facets):
        used[table[table >= 0]] = True
    keep = np.nonzero(used)[0]
    remap = -np.ones(num_vertices + 1, np.int64)  # index -1 (triangle pad) maps to -1
    remap[keep] = np.arange(len(keep))
    scene = {
        "mesh_pos": np.asarray(mesh_pos)[keep].astype(np.float32),
        "node_type": np.asarray(node_type)[keep].astype(np.int32),
        "cells_tet": remap[deformable["cells_tet"]].astype(np.int32),
        "cells_hex": remap[deformable["cells_hex"]].astype(np.int32),
        "obstacle_facets": remap[obstacle_facets].astype(np.int32),
    }
    return scene, keep


def checked(traj: dict[str, np.ndarray], where: str) -> dict[str, np.ndarray]:
    """`traj` after `maven_jax.data.validate_trajectory`, so that a refusal names the source."""
    data.validate_trajectory(traj, where)
    return traj


def scalar_field(values: np.ndarray, num_vertices: int, where: str) -> np.ndarray:
    """A per-vertex scalar as [V,1] float32 ([V] and [V,1] accepted)."""
    a = np.asarray(values)
    if a.ndim == 1:
        a = a[:, None]
    if a.shape != (num_vertices, 1) or a.dtype.kind not in "fiu":
        raise ConvertError(f"{where}: expected a numeric scalar per vertex [{num_vertices}] or "
                           f"[{num_vertices},1], got {a.dtype} {list(a.shape)}")
    return a.astype(np.float32)


def parse_splits(spec: Iterable[str] | None) -> dict[str, float | None]:
    """`["train=0.8", "valid=0.2"]` -> fractions; `["test"]` -> {"test": None} (all / selection)."""
    out: dict[str, float | None] = {}
    for item in spec or ():
        name, _, frac = item.partition("=")
        if not re.match(r"^[A-Za-z0-9_]+$", name):
            raise ConvertError(f"--split: bad split name {name!r} (letters, digits, _)")
        try:
            out[name] = float(frac) if frac else None
        except ValueError as e:
            raise ConvertError(f"--split: {item!r}: fraction is not a number") from e
    return out


def assign_splits(num: int, spec: Mapping[str, float | None], default: str = "train"
                  ) -> dict[str, list[int]]:
    """Partition trajectory indices 0..num-1 in order by split fractions (largest remainder)."""
    if not spec:
        return {default: list(range(num))}
    if len(spec) == 1 and next(iter(spec.values())) is None:
        return {next(iter(spec)): list(range(num))}
    if any(f is None or f < 0 for f in spec.values()):
        raise ConvertError(f"--split: give every split a fraction >= 0, got {dict(spec)}")
    total = sum(spec.values())
    exact = [num * f / total for f in spec.values()]
    counts = [math.floor(e) for e in exact]
    for i in sorted(range(len(exact)), key=lambda i: counts[i] - exact[i])[: num - sum(counts)]:
        counts[i] += 1
    bounds = np.cumsum([0, *counts])
    return {name: list(range(bounds[i], bounds[i + 1])) for i, name in enumerate(spec)
            if counts[i]}


class SplitSource(NamedTuple):
    """Trajectories of one output split: how many, and an iterator producing them in order."""

    count: int
    trajectories: Iterator[dict[str, np.ndarray]]


def _counted(items: Iterable[Any], bar: tqdm) -> Iterator[Any]:
    for item in items:
        bar.update(1)
        yield item


def _prepare_out(out: Path, overwrite: bool) -> None:
    stale = [*out.glob("*.npz"), *out.glob(data.META_NAME)] if out.exists() else []
    if stale and not overwrite:
        raise ConvertError(f"{out}: already holds a dataset ({len(stale)} files); pass "
                           f"--overwrite to replace it")
    for p in stale:
        p.unlink()
    out.mkdir(parents=True, exist_ok=True)


def write_dataset(out: str | Path, name: str, splits: Mapping[str, SplitSource],
                  source: Mapping[str, Any], dt: float | Callable[[], float],
                  units: Mapping[str, str],
                  per_shard: int = 16, overwrite: bool = False) -> data.Dataset:
    """Write all splits as shards of `per_shard` trajectories, then meta.json; return the dataset.

    `dt` may be a callable, evaluated after all trajectories were produced (sources that learn
    their time step while reading). Optional fields (stress, peeq) must be present in every
    trajectory or in none.
    """
    out = Path(out)
    _prepare_out(out, overwrite)
    optional: set[str] | None = None
    element_types: set[str] = set()
    meta_splits = {}

    def track(traj: dict[str, np.ndarray], split: str, k: int) -> dict[str, np.ndarray]:
        nonlocal optional
        have = {f for f in data.OPTIONAL_FIELDS if f in traj}
        if optional is None:
            optional = have
        elif have != optional:
            raise ConvertError(f"{split} trajectory {k}: has fields {sorted(have)}, earlier "
                               f"trajectories {sorted(optional)}; all must carry the same")
        if len(traj.get("cells_tet", ())):
            element_types.add("tet4")
        if len(traj.get("cells_hex", ())):
            element_types.add("hex8")
        return traj

    try:
        for split, src in splits.items():
            if src.count == 0:
                continue
            num_shards = max(1, math.ceil(src.count / per_shard))
            with tqdm(total=src.count, desc=f"{name}/{split}", unit="traj") as bar:
                stream = (track(t, split, k) for k, t in enumerate(src.trajectories))
                counted = _counted(stream, bar)
                for i in range(num_shards):
                    data.write_shard(out, split, i, num_shards, itertools.islice(counted,
                                                                                 per_shard))
                if bar.n != src.count or next(stream, None) is not None:
                    raise ConvertError(f"{split}: expected {src.count} trajectories, the source "
                                       f"gave {'more' if bar.n == src.count else bar.n}")
            meta_splits[split] = {"num_trajectories": src.count, "num_shards": num_shards}
        if not meta_splits:
            raise ConvertError(f"{out}: nothing to convert (no trajectories selected)")
        fields = [*data.REQUIRED_FIELDS, *sorted(optional or ())]
        meta = {
            "format_version": data.FORMAT_VERSION,
            "name": name,
            "units": dict(units),
            "dt": float(dt() if callable(dt) else dt),
            "fields": {f: data.FIELDS[f] for f in fields},
            "node_types": data.NODE_TYPES,
            "element_types": [e for e in data.ELEMENT_TYPES if e in element_types],
            "splits": meta_splits,
            "source": dict(source),
        }
        data.write_meta(out, meta)
    except BaseException:
        for p in out.glob("*.npz"):
            p.unlink()
        raise
    return data.Dataset(out)
