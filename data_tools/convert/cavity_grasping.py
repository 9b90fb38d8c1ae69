"""Cavity Grasping (GGNS / SOFA pickles) -> dataset.

A split file (`cavity_grasping_dataset_{train,eval,test}.pkl`) holds a list of per-trajectory
dicts: `tissue_mesh_positions [T,V,3]`, `tissue_mesh_edges [E,2]` (the edges of SOFA's tet
mesh, interior vertices included), `tissue_mesh_triangles [F,3]` (its closed surface), grippers
(`gripper_position[_k] [T,Vg,3]` with `gripper_triangles[_k]`, or `gripper_mesh_positions` with
`gripper_mesh_triangles`), the robot arm (`panda_position`, `panda_triangles`), `poisson_ratio`,
and point clouds that are not used. Pickles are loaded with `safe_pickle.load` (no code runs).
Tets are recovered from the edges (the 4-cliques of the edge graph that hold no other vertex and
are crossed by no edge) and checked; without edges they are built on the rest shape with gmsh
from the surface alone, never adding a vertex, so every cell vertex has a known trajectory.
"""

from __future__ import annotations

import re
from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any

import gmsh
import numpy as np
from scipy.spatial import cKDTree

from data_tools.convert import safe_pickle
from data_tools.convert.common import (
    ALL_FRAMES,
    ConvertError,
    FrameWindow,
    SplitSource,
    build_scene,
    check_closed,
    checked,
    orient_cells,
    write_dataset,
)
from maven_jax.data import Dataset, NodeType
from maven_jax.mesh import boundary_facets

TISSUE_POS = "tissue_mesh_positions"
TISSUE_TRI = "tissue_mesh_triangles"
TISSUE_EDGES = "tissue_mesh_edges"
_GRIPPER_POS = re.compile(r"^gripper_(mesh_)?positions?(_\d+)?$")
PANDA = ("panda_position", "panda_triangles")
PANDA_CHOICES = ("drop", "kinematic")
_TET_EDGES = [[0, 1], [0, 2], [0, 3], [1, 2], [1, 3], [2, 3]]
_FACES = np.array([[1, 2, 3], [0, 2, 3], [0, 1, 3], [0, 1, 2]])  # face f: opposite corner f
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
    try:
        check_closed(triangles, f"{where}: {TISSUE_TRI}")
    except ConvertError as e:
        raise ConvertError(f"{e}; cannot build volume cells from it") from None


def enclosed_volume(points: np.ndarray, triangles: np.ndarray) -> float:
    """Volume inside a closed, consistently oriented triangle surface (divergence theorem)."""
    x = np.asarray(points, np.float64)[triangles]
    return abs(float(np.einsum("ij,ij->i", x[:, 0], np.cross(x[:, 1], x[:, 2])).sum()) / 6)


def _orient3d(a: np.ndarray, b: np.ndarray, c: np.ndarray, d: np.ndarray) -> np.ndarray:
    """Signed volumes of the tets (a, b, c, d), row by row ([..., 3] each)."""
    return np.einsum("...i,...i->...", np.cross(b - a, c - a), d - a) / 6


def tet_volumes(points: np.ndarray, tets: np.ndarray) -> np.ndarray:
    """Signed volumes of tets [C,4] (float64)."""
    x = np.asarray(points, np.float64)[tets]
    return _orient3d(x[:, 0], x[:, 1], x[:, 2], x[:, 3])


def _near(centre: np.ndarray, radius: np.ndarray, items: np.ndarray, reach: float
          ) -> tuple[np.ndarray, np.ndarray]:
    """(sphere, item) index pairs whose item centre `items` lies within the sphere (`centre`,
    `radius`) widened by `reach`."""
    hits = cKDTree(items).query_ball_point(centre, radius * (1 + 1e-9) + reach)
    rows = np.repeat(np.arange(len(centre)), [len(h) for h in hits])
    cols = np.concatenate([np.asarray(h, np.int64) for h in hits]) if len(hits) else rows
    return rows, cols


def _face_planes(corner: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(a point, the inward normal x face area x2) of each face of the tets `corner` [C,4,3],
    face f opposite corner f; both [C,4,3]."""
    a, b, d = (corner[:, _FACES[:, k]] for k in range(3))
    normal = np.cross(b - a, d - a)
    return a, normal * np.sign(np.einsum("cfi,cfi->cf", corner - a, normal))[..., None]


def _empty_cliques(x: np.ndarray, tets: np.ndarray, pairs: np.ndarray, triangles: np.ndarray,
                   chunk: int = 100_000) -> np.ndarray:
    """Mask of the cliques `tets` that are cells of the mesh: no other vertex in the closed tet,
    no edge of `pairs` through the inside of one of its faces, and inside the surface.

    For the edges of a valid tet mesh this is exact: a clique that is not a cell overlaps a cell,
    and two overlapping tets either hold a vertex of one another or have an edge of one through
    a face of the other (never a cell's vertex or edge, as cells do not overlap). A clique crossed
    by nothing is wholly inside or wholly outside; only one whose edges all lie on the surface can
    be outside, so only those are tested with the winding number of their centroid.
    """
    corner = x[tets]
    tol = 1e-9 * np.ptp(corner, axis=1).max(axis=1) ** 3  # on determinants (6 x volume)
    keep = np.ones(len(tets), bool)
    origin, inward = _face_planes(corner)

    def sides(points: np.ndarray, rows: np.ndarray) -> np.ndarray:  # [n,4], > 0: inner side
        return np.einsum("nfi,nfi->nf", points[:, None] - origin[rows], inward[rows])

    centre = corner.mean(axis=1)
    radius = np.linalg.norm(corner - centre[:, None], axis=2).max(axis=1)
    rows, cols = _near(centre, radius, x, 0.0)
    other = ~np.any(tets[rows] == cols[:, None], axis=1)
    rows, cols = rows[other], cols[other]
    keep[rows[np.all(sides(x[cols], rows) >= -tol[rows, None], axis=1)]] = False
    ends = x[pairs]
    half = np.linalg.norm(ends[:, 1] - ends[:, 0], axis=1).max(initial=0) / 2
    rows, cols = _near(centre, radius, ends.mean(axis=1), half)
    step = ends[cols, 1] - ends[cols, 0]
    at = np.clip(np.einsum("ni,ni->n", centre[rows] - ends[cols, 0], step)
                 / np.maximum(np.einsum("ni,ni->n", step, step), np.finfo(float).tiny), 0, 1)
    gap = np.linalg.norm(ends[cols, 0] + at[:, None] * step - centre[rows], axis=1)
    near = gap <= radius[rows] * (1 + 1e-9)  # the segment meets the sphere
    rows, cols = rows[near], cols[near]
    for lo in range(0, len(rows), chunk):
        r, e = rows[lo:lo + chunk], cols[lo:lo + chunk]
        u, v, t = ends[e, 0], ends[e, 1], tol[r, None]
        su, sv = sides(u, r), sides(v, r)
        split = ((su > t) & (sv < -t)) | ((su < -t) & (sv > t))  # [n,4]: ends apart, per face
        rel = corner[r] - u[:, None]
        turn = np.einsum("nki,nli->nkl", np.cross((v - u)[:, None], rel), rel)  # [n,4,4]
        w = turn[:, _FACES, np.roll(_FACES, -1, axis=1)]  # [n,4,3]: along each face's edges
        through = np.all(w > t[..., None], axis=2) | np.all(w < -t[..., None], axis=2)
        apart = ~np.any(tets[r][:, _FACES][..., None] == pairs[e][:, None, None], axis=(2, 3))
        keep[r[np.any(split & through & apart, axis=1)]] = False
    on_surface = {tuple(e) for e in np.sort(triangles[:, [[0, 1], [1, 2], [2, 0]]], axis=2)
                  .reshape(-1, 2).tolist()}
    ordered = np.sort(tets, axis=1)[:, _TET_EDGES]
    test = [k for k in np.flatnonzero(keep)
            if all(tuple(e) in on_surface for e in ordered[k].tolist())]
    if test:
        rel = x[triangles][None] - corner[test].mean(axis=1)[:, None, None]
        a, b, c = rel[:, :, 0], rel[:, :, 1], rel[:, :, 2]
        la, lb, lc = (np.linalg.norm(y, axis=2) for y in (a, b, c))
        num = np.einsum("kfi,kfi->kf", a, np.cross(b, c))
        den = (la * lb * lc + np.einsum("kfi,kfi->kf", a, b) * lc
               + np.einsum("kfi,kfi->kf", a, c) * lb + np.einsum("kfi,kfi->kf", b, c) * la)
        winding = np.arctan2(num, den).sum(axis=1) / (2 * np.pi)
        keep[np.asarray(test)[np.abs(winding) < 0.5]] = False
    return keep


def tets_from_edges(points: np.ndarray, edges: np.ndarray, triangles: np.ndarray,
                    where: str) -> np.ndarray:
    """The tets of a tet mesh given by its edges and its surface, checked, oriented positive.

    Candidates are the 4-cliques of the edge graph with non-zero volume; in a volume mesh four
    mutually connected vertices are often not a cell, so only the empty ones are kept
    (`_empty_cliques`). Accepted only if every vertex and every edge is in a tet, every face is
    shared by at most two tets, the faces used once are exactly `triangles`, and the volumes
    add up to the volume the surface encloses (no overlaps, no holes).
    """
    _check_closed(triangles, where)
    num = len(points)
    x = np.asarray(points, np.float64)
    key = f"{where}: {TISSUE_EDGES}"
    pairs = np.unique(np.sort(edges, axis=1), axis=0)
    pairs = pairs[pairs[:, 0] != pairs[:, 1]]
    adj: list[set[int]] = [set() for _ in range(num)]
    for a, b in pairs.tolist():
        adj[a].add(b)
        adj[b].add(a)
    cliques = []
    for a, b in pairs.tolist():
        common = sorted(w for w in adj[a] & adj[b] if w > b)
        for i, c in enumerate(common):
            cliques.extend((a, b, c, d) for d in common[i + 1:] if d in adj[c])
    tets = np.array(cliques, np.int64).reshape(-1, 4)
    flat = np.abs(tet_volumes(x, tets)) <= 1e-6 * np.ptp(x[tets], axis=1).max(axis=1) ** 3
    tets = tets[~flat]  # the threshold of `orient_cells`
    tets = orient_cells(x, tets, f"{where}: tets from edges")
    if len(tets):
        tets = tets[_empty_cliques(x, tets, pairs, triangles)]
    lost = np.setdiff1d(np.arange(num), tets)
    if len(lost):
        raise ConvertError(f"{key}: vertex {int(lost[0])} is in no tetrahedron of the edge graph "
                           f"({len(lost)} such vertices); refusing to drop them")
    faces = np.sort(tets[:, [[1, 2, 3], [0, 2, 3], [0, 1, 3], [0, 1, 2]]].reshape(-1, 3), axis=1)
    uniq, count = np.unique(faces, axis=0, return_counts=True)
    surface = {tuple(t) for t in np.sort(triangles, axis=1).tolist()}
    boundary = {tuple(f) for f in uniq[count == 1].tolist()}
    covered = {tuple(e) for e in np.sort(tets, axis=1)[:, _TET_EDGES].reshape(-1, 2).tolist()}
    stray = [e for e in pairs.tolist() if tuple(e) not in covered]
    volume, want = float(np.sum(tet_volumes(x, tets))), enclosed_volume(x, triangles)
    problem = None
    if stray:
        problem = f"edge {[int(v) for v in stray[0]]} is in no tetrahedron"
    elif np.any(count > 2):
        problem = f"{int(np.sum(count > 2))} faces are shared by more than two tets"
    elif boundary != surface:
        problem = (f"the boundary of the tets has {len(boundary)} faces, "
                   f"{len(boundary & surface)} of the {len(surface)} {TISSUE_TRI}")
    elif abs(volume - want) > 1e-6 * want:
        problem = f"tet volumes add up to {volume:g}, the surface encloses {want:g} (overlaps)"
    if problem:
        raise ConvertError(f"{key}: not the edges of a tet mesh of the surface: {problem}; "
                           f"name a tets key with --tets-key")
    return tets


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


def kinematic_surfaces(d: Mapping[str, Any], where: str, panda: str = "drop"
                       ) -> list[tuple[str, str]]:
    """(positions key, triangles key) of every kinematic body: grippers, and the panda arm
    when `panda == "kinematic"`.

    `gripper_position[_k]` pairs with `gripper_triangles[_k]`, `gripper_mesh_positions[_k]`
    with `gripper_mesh_triangles[_k]`; a `gripper_position` without triangles that sits beside
    a gripper mesh (GGNS test files: the gripper's point) is skipped; a lone point is refused.
    """
    pairs = []
    for key in sorted(k for k in d if isinstance(k, str) and _GRIPPER_POS.match(k)):
        mesh, suffix = (g or "" for g in _GRIPPER_POS.match(key).groups())
        tri = f"gripper_{mesh}triangles{suffix}"
        if tri in d:
            pairs.append((key, tri))
            continue
        if not mesh and f"gripper_mesh_positions{suffix}" in d:
            continue
        shape = np.shape(d[key])
        if len(shape) == 2 or (len(shape) == 3 and shape[1] == 1):
            raise ConvertError(f"{where}: field {key}: one point per frame and no gripper mesh "
                               f"({tri} or gripper_mesh_positions): a point has no surface to be "
                               f"a kinematic body")
        raise ConvertError(f"{where}: field {tri}: missing (the surface of {key})")
    if not pairs:
        raise ConvertError(f"{where}: field gripper_position: missing (no gripper_position[_k] "
                           f"key; have: {sorted(map(str, d))})")
    if panda == "kinematic" and PANDA[0] in d:
        pairs.append(PANDA)
    return pairs


def tissue_tets(d: Mapping[str, Any], rest: np.ndarray, triangles: np.ndarray, where: str,
                tets_key: str | None) -> np.ndarray:
    """Tissue tets: `tets_key`, else recovered from `tissue_mesh_edges`, else built by gmsh
    from the surface; refused if any tissue vertex would be in no tet."""
    num = len(rest)
    if tets_key is not None:
        tets = _array(d, tets_key, where, (None, 4), "i").astype(np.int64)
    elif TISSUE_EDGES in d:
        edges = _array(d, TISSUE_EDGES, where, (None, None), "i").astype(np.int64)
        if edges.ndim == 2 and edges.shape[0] == 2 and edges.shape[1] != 2:
            edges = edges.T  # PyG edge_index layout [2, E]
        if edges.shape[1] != 2 or edges.min(initial=0) < 0 or edges.max(initial=0) >= num:
            raise ConvertError(f"{where}: field {TISSUE_EDGES}: expected vertex pairs [E, 2] "
                               f"in [0, {num}), got {list(edges.shape)}")
        tets = tets_from_edges(rest, edges, triangles, where)
    else:
        inner = np.setdiff1d(np.arange(num), triangles)
        if len(inner):
            raise ConvertError(f"{where}: field {TISSUE_EDGES}: missing, and {len(inner)} tissue "
                               f"vertices (e.g. {int(inner[0])}) are on no surface triangle: a "
                               f"volume mesh's interior cannot be rebuilt from its surface; pass "
                               f"--tets-key")
        tets = tetrahedralize_surface(rest, triangles, where)
    lost = np.setdiff1d(np.arange(num), tets)
    if len(lost):
        raise ConvertError(f"{where}: tissue vertex {int(lost[0])} is in no tet ({len(lost)} "
                           f"such vertices); refusing to drop them")
    return tets


def cg_trajectory(d: Mapping[str, Any], where: str, window: FrameWindow = ALL_FRAMES,
                  tets_key: str | None = None, handle_static: bool = True,
                  panda: str = "drop") -> dict[str, np.ndarray]:
    """One Cavity Grasping trajectory dict -> dataset trajectory.

    The cavity's vertices are NORMAL (HANDLE when `handle_static` and they never move), the
    grippers' (and with `panda="kinematic"` the arm's) OBSTACLE with their triangles as
    `obstacle_facets`. Rest shape = frame 0.
    """
    if not isinstance(d, Mapping):
        raise ConvertError(f"{where}: expected a dict, got {type(d).__name__}")
    if panda not in PANDA_CHOICES:
        raise ConvertError(f"{where}: --panda {panda}: expected one of {', '.join(PANDA_CHOICES)}")
    tissue = _array(d, TISSUE_POS, where, (None, None, 3), "f").astype(np.float64)
    num_frames, num_tissue = tissue.shape[:2]
    if num_frames == 0:
        raise ConvertError(f"{where}: field {TISSUE_POS}: empty series (no frames)")
    triangles = _array(d, TISSUE_TRI, where, (None, 3), "i").astype(np.int64)
    if triangles.size and (triangles.min() < 0 or triangles.max() >= num_tissue):
        raise ConvertError(f"{where}: field {TISSUE_TRI}: vertex index out of range "
                           f"[0, {num_tissue})")
    tets = tissue_tets(d, tissue[0], triangles, where, tets_key)
    positions, facets = [tissue], []
    offset = num_tissue
    for pos_key, tri_key in kinematic_surfaces(d, where, panda):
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
    return checked({**scene, "world_pos": world[frames][:, keep].astype(np.float32)}, where)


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
                            overwrite: bool = False, units: Mapping[str, str] | None = None,
                            panda: str = "drop") -> Dataset:
    """Convert GGNS Cavity Grasping pickles (a folder of split files, or one file) at `src`.

    `panda`: "drop" (default; GGNS does not use the arm) or "kinematic" (an OBSTACLE surface).
    """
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
                                    handle_static, panda)

        sources[split] = SplitSource(len(content), trajectories())
    params = {"src": str(src), "window": window._asdict(), "tets_key": tets_key,
              "handle_static": handle_static, "max_trajectories": max_trajectories,
              "panda": "kinematic body" if panda == "kinematic" else "dropped",
              "poisson_ratio": poisson}
    return write_dataset(out, "cavity_grasping", sources,
                         {"converter": "cavity_grasping", "params": params},
                         dt=float(window.stride), units=units or {"length": "unknown",
                                                                  "time": "frame"},
                         per_shard=per_shard, overwrite=overwrite)
