"""Cavity Grasping (GGNS / SOFA pickles) -> dataset.

A split file (`cavity_grasping_dataset_{train,eval,test}.pkl`) holds a list of per-trajectory
dicts: `tissue_mesh_positions [T,V,3]`, `tissue_mesh_triangles [F,3]` (the cavity's closed
surface), one or more grippers (`gripper_position[_k] [T,Vg,3]` with `gripper_triangles[_k]` or
`gripper_mesh_triangles[_k]`), `poisson_ratio`, and more (point clouds) that are not used.
Pickles are loaded with `safe_pickle.load` (no code runs). When the dict carries no tets, cells
are built on the rest shape (frame 0) with gmsh from the surface triangles alone, without adding
vertices, so every cell vertex has a known trajectory; when that is impossible (open surface,
gmsh needs Steiner points) the trajectory is refused with a clear message.
"""

from __future__ import annotations

import re
from collections import Counter
from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any

import gmsh
import numpy as np

from data_tools.convert import safe_pickle
from data_tools.convert.common import (
    ALL_FRAMES,
    ConvertError,
    FrameWindow,
    SplitSource,
    build_scene,
    orient_cells,
    write_dataset,
)
from maven_jax.data import Dataset, NodeType
from maven_jax.mesh import boundary_facets

TISSUE_POS = "tissue_mesh_positions"
TISSUE_TRI = "tissue_mesh_triangles"
_GRIPPER_POS = re.compile(r"^gripper_(?:mesh_)?positions?(_\d+)?$")
SPLIT_NAMES = {"train": "train", "eval": "valid", "valid": "valid", "val": "valid",
               "test": "test"}


def _array(d: Mapping[str, Any], key: str, where: str, shape: tuple, kind: str) -> np.ndarray:
    """Field `key` as an array of `shape` (None = any) and dtype kind (f: numeric, i: integer)."""
    if key not in d:
        raise ConvertError(f"{where}: field {key}: missing (have: {sorted(d)})")
    try:
        a = np.asarray(d[key])
    except ValueError:
        raise ConvertError(f"{where}: field {key}: frames or rows of different sizes "
                           f"(mismatched vertex counts between frames?)") from None
    ok_kind = a.dtype.kind in ("fiu" if kind == "f" else "iu")
    if not ok_kind or a.ndim != len(shape) or any(
            s is not None and s != n for s, n in zip(shape, a.shape)):
        want = ["*" if s is None else s for s in shape]
        raise ConvertError(f"{where}: field {key}: {a.dtype} {list(a.shape)}, expected "
                           f"{'integer' if kind == 'i' else 'numeric'} {want}")
    return a


def _check_closed(triangles: np.ndarray, where: str) -> None:
    edges = np.sort(triangles[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1)
    counts = Counter(map(tuple, edges))
    bad = [e for e, n in counts.items() if n != 2]
    if bad:
        raise ConvertError(f"{where}: {TISSUE_TRI}: surface is not closed ({len(bad)} edges not "
                           f"shared by exactly two triangles, e.g. {list(bad[0])}); cannot build "
                           f"volume cells from it")


def tetrahedralize_surface(points: np.ndarray, triangles: np.ndarray, where: str) -> np.ndarray:
    """Tets [C,4] filling the closed triangle surface, using only its vertices (gmsh, HXT).

    The interior mesh size is made infinite so gmsh inserts no interior points; the result is
    checked: no new vertex, positive volumes, and its boundary faces are exactly `triangles`.
    """
    _check_closed(triangles, where)
    used = np.unique(triangles)
    was_initialized = gmsh.isInitialized()
    if not was_initialized:
        gmsh.initialize(interruptible=False)
    try:
        gmsh.option.setNumber("General.Terminal", 0)
        gmsh.model.add("cavity")
        surface = gmsh.model.addDiscreteEntity(2)
        gmsh.model.mesh.addNodes(2, surface, (used + 1).tolist(),
                                 np.asarray(points[used], np.float64).ravel().tolist())
        gmsh.model.mesh.addElementsByType(surface, 2, [], (triangles + 1).ravel().tolist())
        loop = gmsh.model.geo.addSurfaceLoop([surface])
        gmsh.model.geo.addVolume([loop])
        gmsh.model.geo.synchronize()
        for name, value in (("Mesh.Algorithm3D", 10), ("Mesh.MeshSizeExtendFromBoundary", 0),
                            ("Mesh.MeshSizeFromPoints", 0), ("Mesh.MeshSizeMin", 1e22),
                            ("Mesh.MeshSizeMax", 1e22), ("Mesh.Optimize", 1)):
            gmsh.option.setNumber(name, value)
        try:
            gmsh.model.mesh.generate(3)
        except Exception as e:  # gmsh raises a bare Exception with its log message
            raise ConvertError(f"{where}: {TISSUE_TRI}: gmsh could not tetrahedralize the surface "
                               f"({e})") from None
        types, _, nodes = gmsh.model.mesh.getElements(3)
        tets = [np.asarray(n, np.int64).reshape(-1, 4) for t, n in zip(types, nodes) if t == 4]
    finally:
        gmsh.model.remove()
        if not was_initialized:
            gmsh.finalize()
    tets = np.concatenate(tets) - 1 if tets else np.zeros((0, 4), np.int64)
    added = int(np.sum(~np.isin(tets, used)))
    if len(tets) == 0 or added:
        raise ConvertError(f"{where}: {TISSUE_TRI}: gmsh needs extra vertices to fill this "
                           f"surface ({added} cell corners on new points); refusing, since new "
                           f"vertices would have no trajectory")
    tets = orient_cells(np.asarray(points, np.float64), tets, f"{where}: generated tets")
    faces = {tuple(sorted(f[:3])) for f in boundary_facets(tets, None)}
    if faces != {tuple(sorted(t)) for t in triangles}:
        raise ConvertError(f"{where}: {TISSUE_TRI}: the generated tets do not conform to the "
                           f"surface; refusing")
    return tets


def gripper_surfaces(d: Mapping[str, Any], where: str) -> list[tuple[str, str]]:
    """(positions key, triangles key) of every gripper body in a trajectory dict."""
    pairs = []
    for key in sorted(k for k in d if isinstance(k, str) and _GRIPPER_POS.match(k)):
        suffix = _GRIPPER_POS.match(key).group(1) or ""
        candidates = [f"gripper_triangles{suffix}", f"gripper_mesh_triangles{suffix}",
                      "gripper_triangles", "gripper_mesh_triangles"]
        tri = next((c for c in candidates if c in d), None)
        if tri is None:
            raise ConvertError(f"{where}: field gripper_triangles{suffix}: missing (the surface "
                               f"of {key})")
        pairs.append((key, tri))
    if not pairs:
        raise ConvertError(f"{where}: field gripper_position: missing (no gripper_position[_k] "
                           f"key; have: {sorted(map(str, d))})")
    return pairs


def cg_trajectory(d: Mapping[str, Any], where: str, window: FrameWindow = ALL_FRAMES,
                  tets_key: str | None = None, handle_static: bool = True
                  ) -> dict[str, np.ndarray]:
    """One Cavity Grasping trajectory dict -> dataset trajectory.

    The cavity's vertices are NORMAL (HANDLE when `handle_static` and they never move), the
    grippers' OBSTACLE with their triangles as `obstacle_facets`. Rest shape = frame 0.
    """
    if not isinstance(d, Mapping):
        raise ConvertError(f"{where}: expected a dict, got {type(d).__name__}")
    tissue = _array(d, TISSUE_POS, where, (None, None, 3), "f").astype(np.float64)
    num_frames, num_tissue = tissue.shape[:2]
    if num_frames == 0:
        raise ConvertError(f"{where}: field {TISSUE_POS}: empty series (no frames)")
    triangles = _array(d, TISSUE_TRI, where, (None, 3), "i").astype(np.int64)
    if triangles.size and (triangles.min() < 0 or triangles.max() >= num_tissue):
        raise ConvertError(f"{where}: field {TISSUE_TRI}: vertex index out of range "
                           f"[0, {num_tissue})")
    if tets_key is not None:
        tets = _array(d, tets_key, where, (None, 4), "i").astype(np.int64)
    else:
        tets = tetrahedralize_surface(tissue[0], triangles, where)
    positions, facets = [tissue], []
    offset = num_tissue
    for pos_key, tri_key in gripper_surfaces(d, where):
        pos = _array(d, pos_key, where, (num_frames, None, 3), "f").astype(np.float64)
        tri = _array(d, tri_key, where, (None, 3), "i").astype(np.int64)
        if tri.size and (tri.min() < 0 or tri.max() >= pos.shape[1]):
            raise ConvertError(f"{where}: field {tri_key}: vertex index out of range "
                               f"[0, {pos.shape[1]}) of {pos_key}")
        facets.append(np.concatenate([tri + offset, -np.ones((len(tri), 1), np.int64)], axis=1))
        positions.append(pos)
        offset += pos.shape[1]
    world = np.concatenate(positions, axis=1)
    node_type = np.full(offset, int(NodeType.OBSTACLE), np.int64)
    node_type[:num_tissue] = NodeType.NORMAL
    if handle_static:
        still = np.all(tissue == tissue[:1], axis=(0, 2))
        node_type[:num_tissue][still] = NodeType.HANDLE
    scene, keep = build_scene(world[0], node_type, tets, np.zeros((0, 8), np.int64),
                              np.concatenate(facets), where)
    frames = window.indices(num_frames, where)
    return {**scene, "world_pos": world[frames][:, keep].astype(np.float32)}


def split_files(src: Path) -> dict[str, Path]:
    """Output split -> pickle: `*_{train,eval,test}.pkl` in a folder, or one file (train)."""
    if src.is_file():
        return {"train": src}
    found = {}
    for path in sorted(src.glob("*.pkl")):
        tag = path.stem.rsplit("_", 1)[-1].lower()
        if tag in SPLIT_NAMES:
            found[SPLIT_NAMES[tag]] = path
    if not found:
        raise ConvertError(f"{src}: split files: no '*_train.pkl', '*_eval.pkl' or '*_test.pkl'")
    return found


def _load_list(path: Path) -> Sequence[Any]:
    content = safe_pickle.load(path)
    if not isinstance(content, list | tuple):
        raise ConvertError(f"{path}: pickle: expected a list of trajectory dicts, got "
                           f"{type(content).__name__}")
    return content


def convert_cavity_grasping(src: str | Path, out: str | Path, splits: list[str] | None = None,
                            max_trajectories: int | None = None,
                            window: FrameWindow = ALL_FRAMES, tets_key: str | None = None,
                            handle_static: bool = True, per_shard: int = 16,
                            overwrite: bool = False, units: Mapping[str, str] | None = None
                            ) -> Dataset:
    """Convert GGNS Cavity Grasping pickles (a folder of split files, or one file) at `src`."""
    src = Path(src)
    files = split_files(src)
    wanted = splits or list(files)
    sources, poisson = {}, {}
    for split in wanted:
        if split not in files:
            raise ConvertError(f"{src}: split {split}: no pickle for it (have {sorted(files)})")
        path = files[split]
        content = _load_list(path)[:max_trajectories]
        poisson[split] = [float(np.asarray(d["poisson_ratio"]))
                          if isinstance(d, Mapping) and "poisson_ratio" in d else None
                          for d in content]

        def trajectories(content=content, path=path) -> Iterator[dict[str, np.ndarray]]:
            for k, d in enumerate(content):
                yield cg_trajectory(d, f"{path}: trajectory {k}", window, tets_key,
                                    handle_static)

        sources[split] = SplitSource(len(content), trajectories())
    params = {"src": str(src), "window": window._asdict(), "tets_key": tets_key,
              "handle_static": handle_static, "max_trajectories": max_trajectories,
              "poisson_ratio": poisson}
    return write_dataset(out, "cavity_grasping", sources,
                         {"converter": "cavity_grasping", "params": params},
                         dt=float(window.stride), units=units or {"length": "unknown",
                                                                  "time": "frame"},
                         per_shard=per_shard, overwrite=overwrite)
