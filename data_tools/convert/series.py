"""Generic solver output -> dataset: a rest mesh plus per-frame results.

Frames come as a VTU/VTK file series (a folder, a glob pattern or a ParaView `.pvd` collection;
what CalculiX/ccx2paraview, FEBio, SOFA and Abaqus `odb2vtk` export) or as an XDMF time series.
Fields are picked by name (`stress="S_Mises"`, a component `"S:Mises"`, or a 6/9-component
stress tensor reduced to von Mises); positions are the frame's points, or rest + a displacement
field (`displacement="U"`, required for XDMF, which stores one geometry, and for series whose
points never move while a 3-vector field does, as ccx2paraview and FEniCS write them). Frame
times must be uniform unless `dt` is given or the series is resampled. Kinematic bodies are
chosen by cell set, point set or a node-type point field; surface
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
    checked,
    scalar_field,
    write_dataset,
)
from data_tools.convert.inp import read_deck
from maven_jax.data import NODE_TYPES, Dataset, NodeType
from maven_jax.io import error_text, load_meshio, mesh_arrays, read_mesh

FRAME_SUFFIXES = (".vtu", ".vtk")
XDMF_SUFFIXES = (".xdmf", ".xmf")


class KinematicSpec(NamedTuple):
    """How to find kinematic (OBSTACLE) and clamped (HANDLE) vertices in a rest mesh."""

    cell_sets: Sequence[str] = ()
    point_sets: Sequence[str] = ()
    node_type_field: str | None = None
    handle_sets: Sequence[str] = ()


class FieldMap(NamedTuple):
    """Source fields of the dataset's per-frame quantities (None: not converted).

    `stress`/`peeq` are `FIELD` or `FIELD:COMPONENT` (a component name or index); a 6- or
    9-component `FIELD` is a stress tensor and becomes its von Mises stress. `keep_points`
    takes the frames' points as positions even when they never move (no displacement check).
    """

    displacement: str | None = None
    stress: str | None = None
    peeq: str | None = None
    keep_points: bool = False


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
    """One frame as read: time (None if unknown), points [V,3], point fields, where it came from,
    and the component names of multi-component fields (VTU `ComponentName<i>`)."""

    time: float | None
    points: np.ndarray
    point_data: dict[str, np.ndarray]
    where: str
    components: dict[str, list[str]] = {}


def read_pvd(src: Path) -> list[tuple[float | None, Path]]:
    """(timestep or None, file) of each `DataSet` of a `.pvd`, in the order listed."""
    try:
        root = ET.parse(src).getroot()
    except (OSError, ET.ParseError) as e:
        raise ConvertError(f"{src}: cannot read the .pvd collection ({e})") from None
    items = []
    for k, d in enumerate(root.iter("DataSet")):
        t = d.get("timestep")
        try:
            items.append((None if t is None else float(t), src.parent / d.get("file", "")))
        except ValueError:
            raise ConvertError(f"{src}: DataSet {k}: timestep {t!r} is not a number") from None
    return items


def _pvd_times(files: Sequence[Path]) -> list[float | None]:
    """Times of `files` from a `.pvd` beside them (or one folder up) that lists exactly them."""
    want = {p.resolve() for p in files}
    folders = {p.parent for p in files}
    for folder in sorted(folders | {f.parent for f in folders}):
        for pvd in sorted(folder.glob("*.pvd")):
            try:
                items = read_pvd(pvd)
            except ConvertError:
                continue
            times = {p.resolve(): t for t, p in items}
            if set(times) == want and len(items) == len(want):
                return [times[p.resolve()] for p in files]
    return [None] * len(files)


def list_frame_files(src: Path) -> list[tuple[float | None, Path]]:
    """Frame files of a `.pvd` collection (listed order), a folder or a glob (natural order).

    A folder or glob takes its frame times from a `.pvd` beside the files that lists exactly
    them, so both routes give the same `dt`.
    """
    if src.suffix == ".pvd":
        return read_pvd(src)
    if src.is_dir():
        files = [p for p in src.iterdir() if p.suffix in FRAME_SUFFIXES]
    else:
        files = [p for p in src.parent.glob(src.name) if p.suffix in FRAME_SUFFIXES]
    files = sorted(files, key=natural_key)
    return list(zip(_pvd_times(files), files))


_DATA_ARRAY = re.compile(rb"<DataArray\b[^>]*>")
_ATTR = re.compile(rb'(\w+)="([^"]*)"')


def vtu_component_names(path: Path) -> dict[str, list[str]]:
    """Component names of the named multi-component arrays of a VTU file (header only)."""
    if path.suffix != ".vtu":
        return {}
    with open(path, "rb") as f:
        head = f.read().split(b"<AppendedData", 1)[0]
    out = {}
    for tag in _DATA_ARRAY.findall(head):
        attrs = {k.decode(): v.decode("latin-1") for k, v in _ATTR.findall(tag)}
        names = [attrs.get(f"ComponentName{i}") for i in range(int(attrs.get(
            "NumberOfComponents", "1") or 1))]
        if "Name" in attrs and any(n is not None for n in names):
            out[attrs["Name"]] = [n if n is not None else str(i) for i, n in enumerate(names)]
    return out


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
            raise ConvertError(f"{src}: cannot read the XDMF time series ({error_text(e)})"
                               ) from None
        # per-step attributes only: static fields (e.g. node types) come from the first step
        first = frames[0].point_data if frames else {}
        mesh = mesh_arrays(meshio.Mesh(points, cells, point_data=first), str(src))
        return mesh, frames
    frames = []
    for t, path in list_frame_files(src):
        m = load_meshio(path)
        frames.append(Frame(t, np.asarray(m.points, np.float64), dict(m.point_data), str(path),
                            vtu_component_names(path)))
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


def von_mises(tensor: np.ndarray) -> np.ndarray:
    """von Mises stress of [N,6] (xx, yy, zz, then the three shears in any order) or [N,3,3]."""
    t = np.asarray(tensor, np.float64)
    if t.ndim == 3:
        normal, shear = np.diagonal(t, axis1=1, axis2=2), t[:, [0, 1, 0], [1, 2, 2]]
    else:
        normal, shear = t[:, :3], t[:, 3:]
    dev = (np.sum((normal - np.roll(normal, 1, axis=1)) ** 2, axis=1)
           + 6 * np.sum(shear ** 2, axis=1))
    return np.sqrt(dev / 2)


def field_scalar(frame: Frame, spec: str, num_vertices: int) -> np.ndarray:
    """[V,1] float32 from a field spec `FIELD`, `FIELD:COMPONENT` or a stress tensor `FIELD`."""
    name, _, comp = spec.partition(":")
    a = frame_field(frame, name, num_vertices, None)
    where = f"{frame.where}: field {name}"
    names = frame.components.get(name) or [str(i) for i in range(
        a.shape[1] if a.ndim == 2 else 1)]
    listed = ", ".join(names)
    if comp:
        if comp in names:
            col = names.index(comp)
        elif comp.isdigit() and int(comp) < len(names):
            col = int(comp)
        else:
            raise ConvertError(f"{where}: no component {comp!r} (components: {listed})")
        if a.ndim != 2 or a.shape[0] != num_vertices:
            raise ConvertError(f"{where}: shape {list(a.shape)}, expected [{num_vertices}, "
                               f"{len(names)}]")
        a = a[:, col]
    elif a.ndim == 2 and a.shape[1] in (6, 9) and a.shape[0] == num_vertices:
        a = von_mises(a if a.shape[1] == 6 else a.reshape(-1, 3, 3))
    elif a.ndim == 2 and a.shape[1] > 1:
        raise ConvertError(f"{where}: {a.shape[1]} components per vertex (components: "
                           f"{listed}); pick one with {name}:COMPONENT")
    return scalar_field(a, num_vertices, where)


def check_moving(frames: Sequence[Frame], src: str) -> None:
    """Refuse a series whose points never move while a 3-vector point field changes."""
    first = frames[0].points
    if len(frames) < 2 or any(not np.array_equal(f.points, first) for f in frames[1:]):
        return
    moving = {name for f in frames for name, a in f.point_data.items()
              if np.ndim(a) == 2 and np.shape(a) == (len(first), 3)
              and np.asarray(a).dtype.kind == "f" and np.any(np.asarray(a) != 0)}
    if moving:
        # displacement-like names first (CalculiX U, FEniCS "displacement"/"u", DISP)
        ranked = sorted(moving, key=lambda n: (not n.lower().startswith(("u", "disp")), n))
        others = f" (3-vector fields: {', '.join(ranked)})" if len(ranked) > 1 else ""
        raise ConvertError(f"{src}: positions: the frames' points never move but point field "
                           f"{ranked[0]} (3 components) is non-zero, as in a displacement series "
                           f"(ccx2paraview, FEniCS){others}; pass --displacement {ranked[0]}, "
                           f"or --keep-points if the points are the positions")


def frames_to_trajectory(rest: Mapping[str, Any], frames: Sequence[Frame], fields: FieldMap,
                         kinematic: KinematicSpec, where: str, mesh_where: str
                         ) -> dict[str, np.ndarray]:
    """Rest mesh (read from `mesh_where`) + all frames of series `where` -> trajectory."""
    mesh_pos = rest["mesh_pos"]
    num_vertices = len(mesh_pos)
    node_type = node_types(rest, kinematic, mesh_where)
    scene, keep = build_scene(mesh_pos, node_type, rest["cells_tet"], rest["cells_hex"],
                              rest["facets"], mesh_where)
    if not fields.displacement and not fields.keep_points:
        check_moving(frames, where)
    world, extra = [], {f: [] for f in ("stress", "peeq") if getattr(fields, f)}
    for frame in frames:
        if len(frame.points) != num_vertices:
            raise ConvertError(f"{frame.where}: {len(frame.points)} vertices, the rest mesh has "
                               f"{num_vertices}")
        if fields.displacement:
            u = frame_field(frame, fields.displacement, num_vertices, 3)
            world.append(mesh_pos + u)
        else:
            world.append(frame.points)
        for f in extra:
            extra[f].append(field_scalar(frame, getattr(fields, f), num_vertices))
    traj = {**scene, "world_pos": np.stack(world)[:, keep].astype(np.float32)}
    traj.update({f: np.stack(v)[:, keep] for f, v in extra.items()})
    return traj


def frame_times(frames: Sequence[Frame]) -> np.ndarray | None:
    """Frame times when every frame has one."""
    if frames and all(f.time is not None for f in frames):
        return np.array([f.time for f in frames], np.float64)
    return None


def uniform_step(times: np.ndarray | None, src: Path) -> float:
    """The step of uniform, increasing frame times; refuses others naming the first bad step."""
    hint = "pass --dt to set the step (frames are kept as listed) or --resample DT"
    if times is None or len(times) < 2:
        raise ConvertError(f"{src}: frame times: {'none given' if times is None else 'one frame'}"
                           f" (no .pvd timesteps or XDMF times for these frames); pass --dt")
    d = np.diff(times)
    step = (times[-1] - times[0]) / (len(times) - 1)
    if np.any(d <= 0):
        k = int(np.argmax(d <= 0)) + 1
        raise ConvertError(f"{src}: frame times: step {k} goes from {times[k - 1]:g} to "
                           f"{times[k]:g}, not increasing (frequencies, mode numbers or steps "
                           f"restarting their time?); {hint}")
    # 0.1 % of the step, plus the round-off of times printed with 5 digits (CalculiX .frd)
    bad = np.abs(d - d[0]) > 1e-3 * d[0] + 2e-5 * np.abs(times).max()
    if np.any(bad):
        k = int(np.argmax(bad)) + 1
        raise ConvertError(f"{src}: frame times: not uniform: step {k} ({times[k - 1]:g} -> "
                           f"{times[k]:g}) is {d[k - 1]:g}, step 1 is {d[0]:g}; {hint}")
    return float(step)


def resample(traj: dict[str, np.ndarray], times: np.ndarray, step: float
             ) -> dict[str, np.ndarray]:
    """Linear interpolation of the per-frame fields onto times `t0, t0 + step, ... <= t_end`."""
    count = int(np.floor((times[-1] - times[0]) / step * (1 + 1e-12))) + 1
    grid = times[0] + step * np.arange(count)
    i = np.clip(np.searchsorted(times, grid, side="right") - 1, 0, len(times) - 2)
    w = ((grid - times[i]) / (times[i + 1] - times[i]))[:, None, None]
    out = dict(traj)
    for f in ("world_pos", "stress", "peeq"):
        if f in traj:
            a = traj[f].astype(np.float64)
            out[f] = (a[i] * (1 - w) + a[i + 1] * w).astype(np.float32)
    return out


def series_trajectory(src: str | Path, rest: str | Path | None = None,
                      fields: FieldMap = NO_FIELDS, kinematic: KinematicSpec = NO_KINEMATIC,
                      window: FrameWindow = ALL_FRAMES, dt: float | None = None,
                      resample_dt: float | None = None) -> tuple[dict[str, np.ndarray], float]:
    """One trajectory from a series `src` (XDMF, .pvd, folder or glob) and its time step.

    The rest mesh is `rest` (any meshio format) if given, else the series' own mesh (XDMF) or
    its first frame (file series). The step is `dt` if given, else that of the (uniform) frame
    times, or frames are resampled linearly every `resample_dt`; either way times the stride.
    """
    src = Path(src)
    if dt is not None and resample_dt is not None:
        raise ConvertError(f"{src}: frame times: give --dt or --resample, not both")
    if not src.exists() and not any(c in src.name for c in "*?["):
        raise ConvertError(f"{src}: source: not found")
    series_mesh, frames = read_frames(src)
    if not frames:
        raise ConvertError(f"{src}: empty series (no frames found)")
    if src.suffix in XDMF_SUFFIXES and not fields.displacement:
        raise ConvertError(f"{src}: positions: an XDMF time series stores one geometry; name its "
                           f"displacement field with --displacement")
    if rest is not None:
        is_deck = Path(rest).suffix.lower() == ".inp"
        mesh, mesh_where = read_deck(rest).mesh if is_deck else read_mesh(rest), str(rest)
    elif series_mesh is not None:
        mesh, mesh_where = series_mesh, str(src)
    else:
        mesh_where = frames[0].where
        mesh = read_mesh(mesh_where)
    traj = frames_to_trajectory(mesh, frames, fields, kinematic, str(src), mesh_where)
    if resample_dt is not None:
        times = frame_times(frames)
        if times is None:
            raise ConvertError(f"{src}: frame times: none given, nothing to resample by; pass "
                               f"--dt")
        if not resample_dt > 0:
            raise ConvertError(f"{src}: --resample: step {resample_dt:g} must be positive")
        if np.any(np.diff(times) <= 0):
            uniform_step(times, src)  # names the non-increasing step
        traj = resample(traj, times, resample_dt)
        step = resample_dt
    elif dt is None:
        idx = window.indices(len(frames), str(src))
        step = uniform_step(frame_times([frames[k] for k in idx]), src) / window.stride
    else:
        step = dt
    idx = window.indices(len(traj["world_pos"]), str(src))
    traj = {k: v[idx] if k in ("world_pos", "stress", "peeq") else v for k, v in traj.items()}
    return traj, step * window.stride


def convert_series(srcs: Sequence[str | Path], out: str | Path, rest: str | Path | None = None,
                   fields: FieldMap = NO_FIELDS, kinematic: KinematicSpec = NO_KINEMATIC,
                   window: FrameWindow = ALL_FRAMES,
                   splits: Mapping[str, float | None] | None = None,
                   max_trajectories: int | None = None, dt: float | None = None,
                   per_shard: int = 16, overwrite: bool = False,
                   units: Mapping[str, str] | None = None,
                   resample_dt: float | None = None) -> Dataset:
    """Convert one series per trajectory into a dataset (splits by fraction, in order).

    `dt` defaults to the uniform frame spacing of the series, which must agree between series;
    `resample_dt` interpolates every series onto that step instead.
    """
    srcs = [Path(s) for s in srcs][:max_trajectories]
    dts: list[tuple[float, Path]] = []

    def trajectories(indices: Sequence[int]) -> Iterator[dict[str, np.ndarray]]:
        for i in indices:
            traj, step = series_trajectory(srcs[i], rest, fields, kinematic, window, dt,
                                           resample_dt)
            if dts and abs(step - dts[0][0]) > 1e-4 * dts[0][0]:
                raise ConvertError(f"{srcs[i]}: frame times: step {step:g} differs from "
                                   f"{dts[0][1]}'s {dts[0][0]:g}; pass --dt or --resample")
            dts.append((step, srcs[i]))
            yield checked(traj, str(srcs[i]))

    sources = {name: SplitSource(len(ix), trajectories(ix))
               for name, ix in assign_splits(len(srcs), splits or {}).items()}
    params = {"srcs": [str(s) for s in srcs], "rest": str(rest) if rest else None,
              "fields": fields._asdict(), "kinematic": kinematic._asdict(),
              "window": window._asdict(), "dt": dt, "resample_dt": resample_dt}
    return write_dataset(out, "series", sources, {"converter": "series", "params": params},
                         dt=lambda: dts[0][0], units=units or {"length": "unknown"},
                         per_shard=per_shard, overwrite=overwrite)
