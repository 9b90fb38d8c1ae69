"""Abaqus `.inp` rest mesh + one CSV per frame -> dataset.

The CSV of a frame has a header row and one row per node: node label, x, y, z (current
coordinates, or displacements with `displacement=True`), then any named fields
(`S_Mises`, `PEEQ`, ...). Node labels are mapped to the vertex indices of the `.inp` (read with
meshio, which keeps file order), so rows may come in any order; every vertex the scene keeps
must appear in every frame. Kinematic bodies are picked by ELSET / NSET (`KinematicSpec`).
"""

from __future__ import annotations

import csv
from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path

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
from data_tools.convert.series import NO_KINEMATIC, KinematicSpec, natural_key, node_types
from maven_jax.data import Dataset
from maven_jax.io import read_mesh


def read_inp_labels(path: str | Path) -> np.ndarray:
    """Node labels of an .inp in file order (the order meshio gives its points)."""
    path = Path(path)
    labels: list[int] = []
    blocks = 0
    in_nodes = False
    with open(path) as f:
        for line in f:
            if line.startswith("**"):
                continue
            if line.startswith("*"):
                in_nodes = line.partition(",")[0].strip().upper() == "*NODE"
                blocks += in_nodes
                continue
            if in_nodes and line.strip():
                labels.append(int(line.split(",")[0]))
    if blocks != 1:
        raise ConvertError(f"{path}: *NODE: found {blocks} node blocks; a flat input file with "
                           f"one *NODE block is needed (no parts/instances)")
    return np.array(labels, np.int64)


def read_csv_frame(path: Path) -> tuple[np.ndarray, np.ndarray, dict[str, np.ndarray]]:
    """(labels [N], xyz [N,3], {column name: [N]}) of one frame CSV."""
    with open(path, newline="") as f:
        rows = list(csv.reader(f))
    if len(rows) < 2 or len(rows[0]) < 4:
        raise ConvertError(f"{path}: header: need a header row 'label,x,y,z[,fields...]' and at "
                           f"least one node row")
    header = [h.strip() for h in rows[0]]
    try:
        table = np.array([[float(x) for x in r] for r in rows[1:] if r], np.float64)
    except ValueError as e:
        raise ConvertError(f"{path}: rows: not a number ({e})") from None
    if table.ndim != 2 or table.shape[1] != len(header):
        raise ConvertError(f"{path}: rows: every row needs {len(header)} columns like the header")
    labels = table[:, 0].astype(np.int64)
    unique, counts = np.unique(labels, return_counts=True)
    if np.any(counts > 1):
        raise ConvertError(f"{path}: label {int(unique[np.argmax(counts > 1)])}: appears more "
                           f"than once")
    return labels, table[:, 1:4], {h: table[:, i] for i, h in enumerate(header) if i >= 4}


def abaqus_trajectory(inp: str | Path, csv_files: Sequence[str | Path], displacement: bool = False,
                      stress: str | None = None, peeq: str | None = None,
                      kinematic: KinematicSpec = NO_KINEMATIC,
                      window: FrameWindow = ALL_FRAMES) -> dict[str, np.ndarray]:
    """One trajectory from an .inp and its frame CSVs (in frame order)."""
    inp = Path(inp)
    if not csv_files:
        raise ConvertError(f"{inp}: frames: empty series (no CSV files)")
    mesh = read_mesh(inp)
    labels = read_inp_labels(inp)
    if len(labels) != len(mesh["mesh_pos"]):
        raise ConvertError(f"{inp}: *NODE: {len(labels)} labels for {len(mesh['mesh_pos'])} nodes")
    order = np.argsort(labels)
    scene, keep = build_scene(mesh["mesh_pos"], node_types(mesh, kinematic, str(inp)),
                              mesh["cells_tet"], mesh["cells_hex"], mesh["facets"], str(inp))
    idx = window.indices(len(csv_files), str(inp))
    world, fields = [], {f: [] for f, col in (("stress", stress), ("peeq", peeq)) if col}
    for k in idx:
        path = Path(csv_files[k])
        rows, xyz, columns = read_csv_frame(path)
        pos = np.searchsorted(labels, rows, sorter=order)
        found = pos < len(labels)
        found[found] = labels[order[pos[found]]] == rows[found]
        if not np.all(found):
            bad = int(rows[np.argmin(found)])
            raise ConvertError(f"{path}: label {bad}: not found in {inp}")
        vertex = order[pos]
        row_of = -np.ones(len(labels), np.int64)
        row_of[vertex] = np.arange(len(rows))
        missing = row_of[keep] < 0
        if np.any(missing):
            bad = int(labels[keep[np.argmax(missing)]])
            raise ConvertError(f"{path}: label {bad}: missing (node of {inp} used by the scene)")
        rows_keep = row_of[keep]
        x = xyz[rows_keep] + (mesh["mesh_pos"][keep] if displacement else 0.0)
        world.append(x)
        for f, col in (("stress", stress), ("peeq", peeq)):
            if not col:
                continue
            if col not in columns:
                raise ConvertError(f"{path}: field {col}: missing (columns: {sorted(columns)})")
            fields[f].append(scalar_field(columns[col][rows_keep], len(keep),
                                          f"{path}: field {col}"))
    traj = {**scene, "world_pos": np.stack(world).astype(np.float32)}
    traj.update({f: np.stack(v) for f, v in fields.items()})
    return traj


def find_inputs(src: Path) -> tuple[Path, list[Path]]:
    """(.inp, frame CSVs in natural order) of a folder holding one .inp and its CSVs."""
    if not src.exists():
        raise ConvertError(f"{src}: source: not found")
    if src.suffix == ".inp":
        folder, inp = src.parent, src
        csvs = sorted(folder.glob(f"{src.stem}*.csv"), key=natural_key)
    else:
        inps = sorted(src.glob("*.inp"))
        if len(inps) != 1:
            raise ConvertError(f"{src}: .inp: expected one .inp file in the folder, found "
                               f"{len(inps)}")
        inp = inps[0]
        csvs = sorted(src.glob("*.csv"), key=natural_key)
    return inp, csvs


def convert_abaqus(srcs: Sequence[str | Path], out: str | Path, displacement: bool = False,
                   stress: str | None = None, peeq: str | None = None,
                   kinematic: KinematicSpec = NO_KINEMATIC, window: FrameWindow = ALL_FRAMES,
                   splits: Mapping[str, float | None] | None = None,
                   max_trajectories: int | None = None, dt: float = 1.0, per_shard: int = 16,
                   overwrite: bool = False, units: Mapping[str, str] | None = None) -> Dataset:
    """One trajectory per source (an .inp with CSVs `<stem>*.csv` beside it, or a folder)."""
    srcs = [Path(s) for s in srcs][:max_trajectories]

    def trajectories(indices: Sequence[int]) -> Iterator[dict[str, np.ndarray]]:
        for i in indices:
            inp, csvs = find_inputs(srcs[i])
            yield abaqus_trajectory(inp, csvs, displacement, stress, peeq, kinematic, window)

    sources = {name: SplitSource(len(ix), trajectories(ix))
               for name, ix in assign_splits(len(srcs), splits or {}).items()}
    params = {"srcs": [str(s) for s in srcs], "displacement": displacement, "stress": stress,
              "peeq": peeq, "kinematic": kinematic._asdict(), "window": window._asdict()}
    return write_dataset(out, "abaqus", sources, {"converter": "abaqus", "params": params},
                         dt=dt * window.stride, units=units or {"length": "unknown"},
                         per_shard=per_shard, overwrite=overwrite)
