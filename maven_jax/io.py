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
"""

from __future__ import annotations

import contextlib
import os
import re
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any

import chex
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


@contextlib.contextmanager
def _working_dir(path: Path) -> Iterator[None]:
    """meshio's XDMF writer puts its .h5 file in the working directory; write beside the .xdmf."""
    old = Path.cwd()
    os.chdir(path)
    try:
        yield
    finally:
        os.chdir(old)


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
    path = Path(path).resolve()
    if path.suffix not in (".xdmf", ".xmf"):
        raise ValueError(f"{path}: export_trajectory writes XDMF; use a .xdmf file name")
    mesh_pos = np.asarray(traj["mesh_pos"], np.float64)
    world = np.asarray(traj["world_pos"], np.float64)
    num_frames, num_vertices = world.shape[:2]
    chex.assert_shape(mesh_pos, (num_vertices, 3))
    chex.assert_shape(world, (num_frames, num_vertices, 3))
    pred = _predicted_fields(predicted) if predicted is not None else {}
    if pred:
        chex.assert_shape(pred["world_pos"], (num_frames, num_vertices, 3))
    fields = {f: np.asarray(traj[f]).reshape(num_frames, num_vertices)
              for f in SCALAR_FIELDS if f in traj}
    for f in SCALAR_FIELDS:
        if f in pred:
            pred[f] = np.asarray(pred[f]).reshape(num_frames, num_vertices)

    facets = np.asarray(traj.get("obstacle_facets", np.zeros((0, 4))), np.int64).reshape(-1, 4)
    tri = facets[:, 3] < 0
    cells = [("tetra", np.asarray(traj.get("cells_tet", np.zeros((0, 4))), np.int64)),
             ("hexahedron", np.asarray(traj.get("cells_hex", np.zeros((0, 8))), np.int64)),
             ("triangle", facets[tri, :3]), ("quad", facets[~tri])]
    cells = [(name, c.reshape(len(c), -1)) for name, c in cells if len(c)]
    node_type = np.asarray(traj["node_type"], np.int32)
    extra = {}
    for name, value in (frame_data or {}).items():
        value = np.asarray(value, np.float64)
        if value.ndim == 1:
            value = np.repeat(value[:, None], num_vertices, axis=1)
        chex.assert_shape(value, (num_frames, num_vertices, ...))
        extra[name] = value

    path.parent.mkdir(parents=True, exist_ok=True)
    with _working_dir(path.parent), meshio.xdmf.TimeSeriesWriter(path.name) as writer:
        writer.write_points_cells(mesh_pos, cells)
        for k in range(num_frames):
            point_data = {"displacement": world[k] - mesh_pos, "node_type": node_type}
            point_data.update({f: v[k].astype(np.float64) for f, v in fields.items()})
            point_data.update({f: v[k] for f, v in extra.items()})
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
            writer.write_data(k * dt, point_data=point_data)
    return path
