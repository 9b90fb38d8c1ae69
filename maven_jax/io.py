"""Mesh I/O with meshio: read a rest mesh into scene arrays, export trajectories for ParaView.

`read_mesh` reads any format meshio knows (Abaqus .inp, VTK/VTU, Gmsh .msh, XDMF, ...) and
returns the project's arrays (docs/design.md): tet4 and hex8 volume cells, triangle/quad surface
elements as width-4 facet rows (-1 in column 3 for triangles), plus the file's point data,
point sets and cell sets, so that converters can pick kinematic bodies and fields by name.

`export_trajectory` writes a trajectory (and optionally a prediction of it) as an XDMF time
series with HDF5 data: the rest mesh once, then per frame the displacement from the rest
position (ParaView: "Warp By Vector") and the scalar fields, with per-vertex error fields
`pos_error` (|x_pred - x|), `stress_error`, `peeq_error` (|pred - true|) when both sides have
them. Displacements are written in float64 so that rest + displacement is exactly the frame.
`TrajectoryWriter` writes the same files piece by piece (a long rollout as it goes): meshio's
file byte for byte, complete after every piece.
"""

from __future__ import annotations

import os
import re
from collections.abc import Mapping
from pathlib import Path
from typing import Any
from xml.etree import ElementTree as ET

import chex
import h5py
import meshio
import numpy as np

from maven_jax.data import DatasetError
from maven_jax.types import PHYSICAL_FIELDS

VOLUME_TYPES = {"tetra": "cells_tet", "hexahedron": "cells_hex"}
SURFACE_TYPES = {"triangle": 3, "quad": 4}
# Lower-dimensional helpers (gmsh physical curves/points) carry no scene information.
IGNORED_TYPES = {"vertex", "line"}
SCALAR_FIELDS = PHYSICAL_FIELDS  # per-vertex scalars exported next to the positions


class MeshReadError(DatasetError):
    """A mesh file cannot be read into scene arrays; the message names the file and the item."""


def _gmsh_sets(mesh: meshio.Mesh) -> dict[str, list[np.ndarray]]:
    """Gmsh physical groups as cell sets (per cell block), named from field_data when named."""
    tags = mesh.cell_data.get("gmsh:physical")
    if tags is None:
        return {}
    names = {int(v[0]): k for k, v in mesh.field_data.items()}
    out: dict[str, list[np.ndarray]] = {}
    for tag in np.unique(np.concatenate([np.asarray(t).ravel() for t in tags])):
        name = names.get(int(tag), f"physical_{int(tag)}")
        out[name] = [np.flatnonzero(np.asarray(t).ravel() == tag) for t in tags]
    return out


def mesh_arrays(mesh: meshio.Mesh, where: str) -> dict[str, Any]:
    """Scene arrays of an in-memory meshio mesh (see `read_mesh`)."""
    points = np.asarray(mesh.points, np.float64)
    if points.ndim != 2 or points.shape[1] != 3:
        raise MeshReadError(f"{where}: points: expected 3D points [V,3], got {list(points.shape)}")
    blocks: dict[str, list[np.ndarray]] = {"cells_tet": [], "cells_hex": [], "facets": []}
    # (kind, offset) of each cell block in its concatenated table, for cell sets
    block_index: list[tuple[str, int] | None] = []
    for block in mesh.cells:
        cells = np.asarray(block.data, np.int64)
        if block.type in VOLUME_TYPES:
            kind = VOLUME_TYPES[block.type]
        elif block.type in SURFACE_TYPES:
            kind = "facets"
            if block.type == "triangle":
                cells = np.concatenate([cells, -np.ones((len(cells), 1), np.int64)], axis=1)
        elif block.type in IGNORED_TYPES:
            block_index.append(None)
            continue
        else:
            raise MeshReadError(f"{where}: cells: unsupported element type {block.type!r} "
                                f"({len(cells)} cells); supported: tetra, hexahedron, triangle, "
                                f"quad")
        block_index.append((kind, sum(len(b) for b in blocks[kind])))
        blocks[kind].append(cells)
    width = {"cells_tet": 4, "cells_hex": 8, "facets": 4}
    out: dict[str, Any] = {"mesh_pos": points}
    for kind, parts in blocks.items():
        table = np.concatenate(parts) if parts else np.zeros((0, width[kind]), np.int64)
        if table.size and (table.max() >= len(points) or table[table != -1].min() < 0):
            raise MeshReadError(f"{where}: {kind}: vertex index out of range [0, {len(points)})")
        out[kind] = table.astype(np.int32)
    in_volume = np.zeros(len(points), bool)
    for kind in ("cells_tet", "cells_hex"):
        in_volume[out[kind].ravel()] = True
    facets = out["facets"]
    out["obstacle_facets"] = facets[~np.any(in_volume[np.maximum(facets, 0)] & (facets >= 0),
                                            axis=1)]
    cell_sets = {}
    for name, per_block in {**_gmsh_sets(mesh), **mesh.cell_sets}.items():
        sel: dict[str, list[np.ndarray]] = {k: [] for k in blocks}
        for info, idx in zip(block_index, per_block):
            if info is not None and len(idx):
                sel[info[0]].append(np.asarray(idx, np.int64) + info[1])
        cell_sets[name] = {k: (np.concatenate(v) if v else np.zeros(0, np.int64))
                           for k, v in sel.items()}
    out["point_data"] = {k: np.asarray(v) for k, v in mesh.point_data.items()}
    out["point_sets"] = {k: np.asarray(v, np.int64) for k, v in mesh.point_sets.items()}
    out["cell_sets"] = cell_sets
    return out


def error_text(e: BaseException) -> str:
    """An exception as plain words for a one-line message: no class name, no numpy reprs."""
    text = " ".join(re.sub(r"np\.\w+\(([^()]*)\)", r"\1", str(e)).split())
    if len(text) > 1 and text[0] == text[-1] and text[0] in "'\"":
        text = text[1:-1]
    if isinstance(e, KeyError):
        return f"missing entry {text}" if text else "missing entry"
    return text or "unreadable"


def load_meshio(path: str | os.PathLike) -> meshio.Mesh:
    """`meshio.read` that raises `MeshReadError` naming the file instead of exiting.

    meshio's own `read` prints and calls `sys.exit` when no reader accepts a file, so the
    format readers for the file's extension are called directly.
    """
    path = Path(path)
    suffix = "".join(path.suffixes[-2:]) if path.suffix in (".gz", ".bz2") else path.suffix
    formats = meshio.extension_to_filetypes.get(suffix.lower(), [])
    readers = [getattr(meshio, f).read for f in formats
               if hasattr(getattr(meshio, f, None), "read")]
    if not path.exists() or not readers:
        raise MeshReadError(f"{path}: cannot read mesh ("
                            f"{'file not found' if not path.exists() else 'unknown format'})")
    errors = []
    for read in readers:
        try:
            return read(path)
        except Exception as e:  # readers raise anything on a foreign or damaged file
            errors.append(error_text(e))
    raise MeshReadError(f"{path}: cannot read mesh ({'; '.join(errors)})")


def read_mesh(path: str | os.PathLike) -> dict[str, Any]:
    """Read a mesh in any meshio format into scene arrays.

    Returns `mesh_pos [V,3]` (float64, as in the file), `cells_tet [C4,4]`, `cells_hex [C8,8]`,
    `facets [Fs,4]` (all triangle/quad elements), `obstacle_facets` (the surface elements none
    of whose vertices is in a volume cell: kinematic surfaces), `point_data {name: [V,...]}`,
    `point_sets {name: vertex ids}` and `cell_sets {name: {"cells_tet"|"cells_hex"|"facets":
    row ids}}` (Abaqus ELSETs, Gmsh physical groups). Index tables are int32.
    """
    return mesh_arrays(load_meshio(path), str(path))


# The .h5 files' format, h5py's (low, high) `libver`: HDF5 1.8's. With the default (1.6) format's
# symbol table a writer's memory grew with the datasets written, six per frame of a rollout
# (experiments.research.h5_memory measures it).
H5_LIBVER = ("v108", "latest")

class _XdmfStream(meshio.xdmf.TimeSeriesWriter):
    """meshio's XDMF time series writer, written frame by frame: each frame's datasets go to the
    HDF5 file as meshio writes them (`data0`, `data1`, ... in the order written), and its XML is
    kept only until `flush` appends it to the .xdmf file, which then ends as meshio's would. The
    bytes are meshio's own serialisation of the document it would have built whole
    (tests/test_io.py compares them), so every reader of meshio's files reads these.

    After every `flush` the .xdmf file is a complete document describing exactly the frames
    flushed so far: a reader may open it while a long rollout is still being written."""

    def __init__(self, path: Path) -> None:
        super().__init__(path)
        self.h5_filename = str(path.with_suffix(".h5"))  # absolute: no change of directory
        self._pending: list[bytes] = []
        self._head = self._tail = None  # the document around its frames, from the first frame
        self._end = 0  # where the next frame goes in the .xdmf file (its tail follows)

    def __enter__(self):
        self.h5_file = h5py.File(self.h5_filename, "w", libver=H5_LIBVER)
        self._xdmf = open(self.filename, "wb")  # closed by `close`
        return self

    def __exit__(self, *_):
        self.close()

    def write_data(self, t, point_data=None, cell_data=None):
        super().write_data(t, point_data, cell_data)
        grid = self.collection[-1]
        # the frame as serialised inside the document: its own namespace declarations are the
        # document's (on the root element), so they come off the frame's first tag
        alone = ET.tostring(grid)
        first = alone.index(b">")
        frame = re.sub(rb' xmlns:[\w.-]+="[^"]*"', b"", alone[:first]) + alone[first:]
        if self._head is None:
            doc = ET.tostring(self.xdmf_file)
            at = doc.index(b"<Grid>")  # the first frame (meshio's other grids are named)
            if doc[at:at + len(frame)] != frame:
                raise RuntimeError("XDMF: a frame does not serialise as in meshio's document")
            self._head, self._tail = doc[:at], doc[at + len(frame):]
            self._pending.append(self._head)  # over the document of the mesh alone
        self.collection.remove(grid)
        self._pending.append(frame)

    def flush(self) -> None:
        """Append the frames written since the last flush to the .xdmf file and end it."""
        if self._head is None:  # no frame yet: meshio's document of the mesh alone
            self._xdmf.seek(0)
            self._xdmf.write(ET.tostring(self.xdmf_file))
        else:
            self._xdmf.seek(self._end)
            self._xdmf.write(b"".join(self._pending))
            self._end = self._xdmf.tell()
            self._xdmf.write(self._tail)
            self._pending.clear()
        self._xdmf.truncate()
        self._xdmf.flush()
        self.h5_file.flush()

    def close(self) -> None:
        if self._xdmf.closed:
            return
        try:
            self.flush()
        finally:
            self._xdmf.close()
            self.h5_file.close()


def mesh_cells(traj: Mapping[str, Any]) -> list[tuple[str, np.ndarray]]:
    """The meshio cell blocks of a trajectory's scene: tet4, hex8 cells, the kinematic surface's
    triangles and quads (the empty ones left out)."""
    facets = np.asarray(traj.get("obstacle_facets", np.zeros((0, 4))), np.int64).reshape(-1, 4)
    tri = facets[:, 3] < 0
    cells = [("tetra", np.asarray(traj.get("cells_tet", np.zeros((0, 4))), np.int64)),
             ("hexahedron", np.asarray(traj.get("cells_hex", np.zeros((0, 8))), np.int64)),
             ("triangle", facets[tri, :3]), ("quad", facets[~tri])]
    return [(name, c.reshape(len(c), -1)) for name, c in cells if len(c)]


class TrajectoryWriter:
    """`export_trajectory` piece by piece: `append` writes frames as they come (a long rollout
    never holds them all), frame k at time k*dt; after each `append` the files are complete and
    describe exactly the frames appended. The same files as `export_trajectory` of all the
    frames at once, byte for byte in the .xdmf, dataset for dataset in the .h5.

        with TrajectoryWriter("out/rollout.xdmf", traj, dt) as w:
            for world, fields in pieces:
                w.append(world, fields, frame_data={"position": world})

    `traj` gives the rest mesh: `mesh_pos` [V,3], `node_type` [V], the cell tables."""

    def __init__(self, path: str | os.PathLike, traj: Mapping[str, Any], dt: float = 1.0) -> None:
        path = Path(path).resolve()
        if path.suffix not in (".xdmf", ".xmf"):
            raise ValueError(f"{path}: export_trajectory writes XDMF; use a .xdmf file name")
        self.path, self.dt, self.frames = path, dt, 0
        self.mesh_pos = np.asarray(traj["mesh_pos"], np.float64)
        self.node_type = np.asarray(traj["node_type"], np.int32)
        path.parent.mkdir(parents=True, exist_ok=True)
        self._stream = _XdmfStream(path).__enter__()
        try:
            self._stream.write_points_cells(self.mesh_pos, mesh_cells(traj))
            self._stream.flush()
        except BaseException:
            self._stream.close()
            raise

    def __enter__(self) -> TrajectoryWriter:
        return self

    def __exit__(self, *_) -> None:
        self.close()

    def append(self, world: np.ndarray, fields: Mapping[str, np.ndarray] | None = None,
               frame_data: Mapping[str, np.ndarray] | None = None,
               predicted: Mapping[str, np.ndarray] | None = None) -> None:
        """Frames [n,V,3] of positions; `fields` {name: [n,V,...]} of the SCALAR_FIELDS;
        (others are not written); `frame_data` {name: [n] or [n,V,...]} (see
        `export_trajectory`); `predicted`
        {"world_pos": [n,V,3], SCALAR_FIELDS: [n,V,...]} a prediction of these frames."""
        world = np.asarray(world, np.float64)
        n, v = world.shape[:2]
        mesh_pos = self.mesh_pos
        chex.assert_shape(world, (n, len(mesh_pos), 3))
        fields = {f: np.asarray(fields[f]).reshape(n, v) for f in SCALAR_FIELDS
                  if f in (fields or {})}
        pred = {f: (np.asarray(x) if f == "world_pos" else np.asarray(x).reshape(n, v))
                for f, x in (predicted or {}).items()}
        if pred:
            chex.assert_shape(pred["world_pos"], (n, v, 3))
        extra = {}
        for name, value in (frame_data or {}).items():
            value = np.asarray(value, np.float64)
            if value.ndim == 1:
                value = np.repeat(value[:, None], v, axis=1)
            chex.assert_shape(value, (n, v, ...))
            extra[name] = value
        for k in range(n):
            point_data = {"displacement": world[k] - mesh_pos, "node_type": self.node_type}
            point_data.update({f: x[k].astype(np.float64) for f, x in fields.items()})
            point_data.update({f: x[k] for f, x in extra.items()})
            if pred:
                x_pred = np.asarray(pred["world_pos"][k], np.float64)
                point_data["predicted_displacement"] = x_pred - mesh_pos
                point_data["pos_error"] = np.linalg.norm(x_pred - world[k], axis=-1)
                for f in SCALAR_FIELDS:
                    if f in pred:
                        point_data[f"predicted_{f}"] = pred[f][k].astype(np.float64)
                    if f in pred and f in fields:
                        point_data[f"{f}_error"] = np.abs(
                            pred[f][k].astype(np.float64) - fields[f][k].astype(np.float64))
            self._stream.write_data((self.frames + k) * self.dt, point_data=point_data)
        self.frames += n
        self._stream.flush()

    def close(self) -> None:
        self._stream.close()


def _predicted_fields(predicted: Any) -> dict[str, np.ndarray]:
    if isinstance(predicted, Mapping):
        return {k: np.asarray(v) for k, v in predicted.items()
                if k in ("world_pos", *SCALAR_FIELDS)}
    return {"world_pos": np.asarray(predicted)}


def export_trajectory(path: str | os.PathLike, traj: Mapping[str, Any], predicted: Any = None,
                      dt: float = 1.0, frame_data: Mapping[str, Any] | None = None) -> Path:
    """Write `traj` (a dataset trajectory) as an XDMF time series (`path`.xdmf + `path`.h5).

    `predicted` is a rollout of the same scene: an array [T,V,3] of positions or a dict with
    `world_pos` and optionally `stress`/`peeq`, with the same T as `traj`. Per frame the file
    holds `displacement`, `node_type`, `stress`/`peeq` when present and, with a prediction,
    `predicted_displacement`, `pos_error` and `stress_error`/`peeq_error` where both sides have
    the field (plus `predicted_stress`/`predicted_peeq`). Frame k has time k*dt.
    `frame_data` {name: [T] or [T,V,...]} adds point fields per frame; a [T] value (one number
    per frame, e.g. a contact count) is written at every vertex, so ParaView plots it over time.
    """
    mesh_pos = np.asarray(traj["mesh_pos"], np.float64)
    world = np.asarray(traj["world_pos"], np.float64)
    num_frames, num_vertices = world.shape[:2]
    chex.assert_shape(mesh_pos, (num_vertices, 3))
    chex.assert_shape(world, (num_frames, num_vertices, 3))
    pred = _predicted_fields(predicted) if predicted is not None else {}
    if pred:
        chex.assert_shape(pred["world_pos"], (num_frames, num_vertices, 3))
    fields = {f: traj[f] for f in SCALAR_FIELDS if f in traj}
    with TrajectoryWriter(path, traj, dt) as writer:
        writer.append(world, fields, frame_data, pred)
        return writer.path
