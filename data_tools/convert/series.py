"""Generic solver output -> dataset: a rest mesh plus per-frame results.

Frames come as a VTU/VTK file series (a folder, a glob pattern or a ParaView `.pvd` collection;
what CalculiX/ccx2paraview, FEBio, SOFA and Abaqus `odb2vtk` export) or as an XDMF time series.
Fields are picked by name (`stress="S_Mises"`, `peeq="PEEQ"`); positions are the frame's points,
or rest + a displacement field (`displacement="U"`, required for XDMF, which stores one
geometry). Kinematic bodies are chosen by cell set, point set or a node-type point field; surface
elements on vertices that belong to no volume cell are kinematic surfaces by construction.
"""

from __future__ import annotations

import re
import xml.etree.ElementTree as ET
from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any, NamedTuple

import meshio
import numpy as np

from data_tools.convert.common import (
    ALL_FRAMES,
    ConvertError,
    FrameWindow,
    SplitSource,
    assign_splits,
    build_scene,
    scalar_field,
    write_dataset,
)
from maven_jax.data import NODE_TYPES, Dataset, NodeType
from maven_jax.io import load_meshio, mesh_arrays, read_mesh

FRAME_SUFFIXES = (".vtu", ".vtk")
XDMF_SUFFIXES = (".xdmf", ".xmf")


class KinematicSpec(NamedTuple):
    """How to find kinematic (OBSTACLE) and clamped (HANDLE) vertices in a rest mesh."""

    cell_sets: Sequence[str] = ()
    point_sets: Sequence[str] = ()
    node_type_field: str | None = None
    handle_sets: Sequence[str] = ()


class FieldMap(NamedTuple):
    """Source field names of the dataset's per-frame quantities (None: not converted)."""

    displacement: str | None = None
    stress: str | None = None
    peeq: str | None = None


NO_FIELDS = FieldMap()
NO_KINEMATIC = KinematicSpec()


def natural_key(path: Path) -> list:
    """Sort key that orders `f2` before `f10`."""
    return [int(t) if t.isdigit() else t for t in re.split(r"(\d+)", path.name)]


def node_types(mesh: Mapping[str, Any], spec: KinematicSpec, where: str) -> np.ndarray:
    """[V] node types of a rest mesh (read_mesh dict) from the kinematic selection."""
    num_vertices = len(mesh["mesh_pos"])
    node_type = np.full(num_vertices, int(NodeType.NORMAL), np.int64)
    if spec.node_type_field is not None:
        if spec.node_type_field not in mesh["point_data"]:
            raise ConvertError(f"{where}: field {spec.node_type_field}: missing (point fields: "
                               f"{sorted(mesh['point_data'])})")
        codes = np.asarray(mesh["point_data"][spec.node_type_field]).reshape(-1)
        bad = ~np.isin(codes, list(NODE_TYPES.values()))
        if len(codes) != num_vertices or np.any(bad):
            raise ConvertError(f"{where}: field {spec.node_type_field}: expected one code of "
                               f"{NODE_TYPES} per vertex")
        node_type[:] = codes
    for name in spec.point_sets:
        node_type[_point_set(mesh, name, where)] = NodeType.OBSTACLE
    for name in spec.cell_sets:
        if name not in mesh["cell_sets"]:
            raise ConvertError(f"{where}: cell set {name}: not found (have: "
                               f"{sorted(mesh['cell_sets'])})")
        for kind, rows in mesh["cell_sets"][name].items():
            table = mesh[kind][rows]
            node_type[table[table >= 0]] = NodeType.OBSTACLE
    facets = mesh["obstacle_facets"]
    node_type[facets[facets >= 0]] = NodeType.OBSTACLE
    for name in spec.handle_sets:
        node_type[_point_set(mesh, name, where)] = NodeType.HANDLE
    return node_type


def _point_set(mesh: Mapping[str, Any], name: str, where: str) -> np.ndarray:
    if name not in mesh["point_sets"]:
        raise ConvertError(f"{where}: node set {name}: not found (have: "
                           f"{sorted(mesh['point_sets'])})")
    return mesh["point_sets"][name]


class Frame(NamedTuple):
    """One frame as read: time (None if unknown), points [V,3], point fields, where it came from."""

    time: float | None
    points: np.ndarray
    point_data: dict[str, np.ndarray]
    where: str


def list_frame_files(src: Path) -> list[tuple[float | None, Path]]:
    """Frame files of a `.pvd` collection, a folder of VTU/VTK files or a glob pattern."""
    if src.suffix == ".pvd":
        try:
            root = ET.parse(src).getroot()
        except (OSError, ET.ParseError) as e:
            raise ConvertError(f"{src}: cannot read the .pvd collection ({e})") from e
        items = [(float(d.get("timestep", k)), src.parent / d.get("file", ""))
                 for k, d in enumerate(root.iter("DataSet"))]
        return sorted(items, key=lambda x: x[0])
    if src.is_dir():
        files = [p for p in src.iterdir() if p.suffix in FRAME_SUFFIXES]
    else:
        files = [p for p in src.parent.glob(src.name) if p.suffix in FRAME_SUFFIXES]
    return [(None, p) for p in sorted(files, key=natural_key)]


def read_frames(src: Path) -> tuple[dict[str, Any] | None, list[Frame]]:
    """(mesh of the series when it carries one, frames in time order)."""
    if src.suffix in XDMF_SUFFIXES:
        try:
            with meshio.xdmf.TimeSeriesReader(src) as reader:
                points, cells = reader.read_points_cells()
                frames = []
                for k in range(reader.num_steps):
                    t, point_data, _ = reader.read_data(k)
                    frames.append(Frame(t, np.asarray(points), point_data, f"{src}: frame {k}"))
        except (meshio.ReadError, OSError, KeyError, ValueError) as e:
            raise ConvertError(f"{src}: cannot read the XDMF time series "
                               f"({type(e).__name__}: {e})") from e
        # per-step attributes only: static fields (e.g. node types) come from the first step
        first = frames[0].point_data if frames else {}
        mesh = mesh_arrays(meshio.Mesh(points, cells, point_data=first), str(src))
        return mesh, frames
    frames = []
    for t, path in list_frame_files(src):
        m = load_meshio(path)
        frames.append(Frame(t, np.asarray(m.points, np.float64), dict(m.point_data), str(path)))
    return None, frames


def frame_field(frame: Frame, name: str, num_vertices: int, width: int | None) -> np.ndarray:
    """Field `name` of a frame, checked for one row per vertex (and `width` columns)."""
    if name not in frame.point_data:
        raise ConvertError(f"{frame.where}: field {name}: missing (point fields: "
                           f"{sorted(frame.point_data)})")
    a = np.asarray(frame.point_data[name])
    if width is not None and (a.ndim != 2 or a.shape != (num_vertices, width)):
        raise ConvertError(f"{frame.where}: field {name}: shape {list(a.shape)}, expected "
                           f"[{num_vertices}, {width}]")
    return a


def frames_to_trajectory(rest: Mapping[str, Any], frames: Sequence[Frame], fields: FieldMap,
                         kinematic: KinematicSpec, window: FrameWindow, where: str,
                         mesh_where: str) -> dict[str, np.ndarray]:
    """Rest mesh (read from `mesh_where`) + frames of series `where` -> trajectory."""
    mesh_pos = rest["mesh_pos"]
    num_vertices = len(mesh_pos)
    node_type = node_types(rest, kinematic, mesh_where)
    scene, keep = build_scene(mesh_pos, node_type, rest["cells_tet"], rest["cells_hex"],
                              rest["facets"], mesh_where)
    idx = window.indices(len(frames), where)
    world, extra = [], {f: [] for f in ("stress", "peeq") if getattr(fields, f)}
    for k in idx:
        frame = frames[k]
        if len(frame.points) != num_vertices:
            raise ConvertError(f"{frame.where}: {len(frame.points)} vertices, the rest mesh has "
                               f"{num_vertices}")
        if fields.displacement:
            u = frame_field(frame, fields.displacement, num_vertices, 3)
            world.append(mesh_pos + u)
        else:
            world.append(frame.points)
        for f in extra:
            a = frame_field(frame, getattr(fields, f), num_vertices, None)
            extra[f].append(scalar_field(a, num_vertices, f"{frame.where}: field "
                                                         f"{getattr(fields, f)}"))
    traj = {**scene, "world_pos": np.stack(world)[:, keep].astype(np.float32)}
    traj.update({f: np.stack(v)[:, keep] for f, v in extra.items()})
    return traj


def frame_times(frames: Sequence[Frame]) -> np.ndarray | None:
    """Frame times when every frame has one."""
    if frames and all(f.time is not None for f in frames):
        return np.array([f.time for f in frames], np.float64)
    return None


def series_trajectory(src: str | Path, rest: str | Path | None = None,
                      fields: FieldMap = NO_FIELDS, kinematic: KinematicSpec = NO_KINEMATIC,
                      window: FrameWindow = ALL_FRAMES) -> tuple[dict[str, np.ndarray], float]:
    """One trajectory from a series `src` (XDMF, .pvd, folder or glob) and its time step.

    The rest mesh is `rest` (any meshio format) if given, else the series' own mesh (XDMF) or
    its first frame (file series).
    """
    src = Path(src)
    if not src.exists() and not any(c in src.name for c in "*?["):
        raise ConvertError(f"{src}: source: not found")
    series_mesh, frames = read_frames(src)
    if not frames:
        raise ConvertError(f"{src}: empty series (no frames found)")
    if src.suffix in XDMF_SUFFIXES and not fields.displacement:
        raise ConvertError(f"{src}: positions: an XDMF time series stores one geometry; name its "
                           f"displacement field with --displacement")
    if rest is not None:
        mesh, mesh_where = read_mesh(rest), str(rest)
    elif series_mesh is not None:
        mesh, mesh_where = series_mesh, str(src)
    else:
        mesh_where = frames[0].where
        mesh = read_mesh(mesh_where)
    traj = frames_to_trajectory(mesh, frames, fields, kinematic, window, str(src), mesh_where)
    times = frame_times(frames)
    dt = float(np.mean(np.diff(times))) * window.stride if times is not None and len(
        times) > 1 else 0.0
    return traj, dt


def convert_series(srcs: Sequence[str | Path], out: str | Path, rest: str | Path | None = None,
                   fields: FieldMap = NO_FIELDS, kinematic: KinematicSpec = NO_KINEMATIC,
                   window: FrameWindow = ALL_FRAMES,
                   splits: Mapping[str, float | None] | None = None,
                   max_trajectories: int | None = None, dt: float | None = None,
                   per_shard: int = 16, overwrite: bool = False,
                   units: Mapping[str, str] | None = None) -> Dataset:
    """Convert one series per trajectory into a dataset (splits by fraction, in order).

    `dt` defaults to the frame spacing of the first series that has frame times, else 1.
    """
    srcs = [Path(s) for s in srcs][:max_trajectories]
    dts: list[float] = []

    def trajectories(indices: Sequence[int]) -> Iterator[dict[str, np.ndarray]]:
        for i in indices:
            traj, step = series_trajectory(srcs[i], rest, fields, kinematic, window)
            dts.append(step)
            yield traj

    sources = {name: SplitSource(len(ix), trajectories(ix))
               for name, ix in assign_splits(len(srcs), splits or {}).items()}
    params = {"srcs": [str(s) for s in srcs], "rest": str(rest) if rest else None,
              "fields": fields._asdict(), "kinematic": kinematic._asdict(),
              "window": window._asdict()}
    return write_dataset(out, "series", sources, {"converter": "series", "params": params},
                         dt=lambda: dt or next((d for d in dts if d > 0), 1.0),
                         units=units or {"length": "unknown"}, per_shard=per_shard,
                         overwrite=overwrite)
