"""Abaqus `.inp` rest mesh + one CSV per frame -> dataset.

The CSV of a frame has a header row and one row per node: node label, x, y, z (current
coordinates, or displacements with `displacement=True`), then any named fields
(`S_Mises`, `PEEQ`, ...). The deck is read by `inp.read_deck` (comments, includes, parts and
instances); labels are `INSTANCE.12`, or `12` where that number names one vertex of the
deck; rows may come in any order, and every vertex the scene keeps must appear in every
frame. Kinematic bodies are picked by ELSET / NSET (`KinematicSpec`).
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
    checked,
    scalar_field,
    write_dataset,
)
from data_tools.convert.inp import Deck, read_deck
from data_tools.convert.series import NO_KINEMATIC, KinematicSpec, natural_key, node_types
from maven_jax.data import Dataset


def _label(text: str) -> str:
    """A CSV label as a vertex key: `12`, `12.0` -> "12"; `Part-1-1.12` -> "PART-1-1.12"."""
    t = text.strip().upper()
    try:
        v = float(t)
    except ValueError:
        return t
    return str(int(v)) if v == int(v) else t


def read_csv_frame(path: Path) -> tuple[list[str], np.ndarray, dict[str, np.ndarray]]:
    """(labels [N], xyz [N,3], {column name: [N]}) of one frame CSV."""
    with open(path, newline="") as f:
        rows = [r for r in csv.reader(f) if r]
    if len(rows) < 2 or len(rows[0]) < 4:
        raise ConvertError(f"{path}: header: need a header row 'label,x,y,z[,fields...]' and at "
                           f"least one node row")
    header = [h.strip() for h in rows[0]]
    if any(len(r) != len(header) for r in rows[1:]):
        row = next(k for k, r in enumerate(rows[1:], 2) if len(r) != len(header))
        raise ConvertError(f"{path}: line {row}: {len(rows[row - 1])} columns, the header has "
                           f"{len(header)}")
    try:
        table = np.array([[float(x) for x in r[1:]] for r in rows[1:]], np.float64)
    except ValueError as e:
        raise ConvertError(f"{path}: rows: not a number ({e})") from None
    labels = [_label(r[0]) for r in rows[1:]]
    if len(set(labels)) != len(labels):
        seen: set[str] = set()
        dup = next(x for x in labels if x in seen or seen.add(x))
        raise ConvertError(f"{path}: label {dup}: appears more than once")
    return labels, table[:, :3], {h: table[:, i - 1] for i, h in enumerate(header) if i >= 4}


def _vertex_of(labels: Sequence[str], deck: Deck, path: Path, inp: Path) -> np.ndarray:
    """Vertex index of each CSV label: `INSTANCE.LABEL`, or a plain label that names exactly
    one vertex of the deck (in a flat deck, one instance, or the assembly's own nodes)."""
    index = {k.upper(): i for i, k in enumerate(deck.keys)}
    plain: dict[str, list[str]] = {}
    for k in deck.keys:
        plain.setdefault(k.rpartition(".")[2], []).append(k)
    out = np.empty(len(labels), np.int64)
    for r, lab in enumerate(labels):
        if "." in lab:
            i = index.get(lab)
        else:
            i = index[plain[lab][0].upper()] if len(plain.get(lab, ())) == 1 else None
        if i is None:
            if len(plain.get(lab, ())) > 1:
                raise ConvertError(f"{path}: label {lab}: ambiguous in {inp} (nodes "
                                   f"{', '.join(plain[lab])}); write labels as INSTANCE.LABEL")
            raise ConvertError(f"{path}: label {lab}: not found in {inp}")
        out[r] = i
    return out


def abaqus_trajectory(inp: str | Path, csv_files: Sequence[str | Path], displacement: bool = False,
                      stress: str | None = None, peeq: str | None = None,
                      kinematic: KinematicSpec = NO_KINEMATIC,
                      window: FrameWindow = ALL_FRAMES) -> dict[str, np.ndarray]:
    """One trajectory from an .inp and its frame CSVs (in frame order)."""
    inp = Path(inp)
    if not csv_files:
        raise ConvertError(f"{inp}: frames: empty series (no CSV files)")
    deck = read_deck(inp)
    mesh = deck.mesh
    scene, keep = build_scene(mesh["mesh_pos"], node_types(mesh, kinematic, str(inp)),
                              mesh["cells_tet"], mesh["cells_hex"], mesh["facets"], str(inp))
    idx = window.indices(len(csv_files), str(inp))
    world, fields = [], {f: [] for f, col in (("stress", stress), ("peeq", peeq)) if col}
    cache: tuple[list[str], np.ndarray] | None = None
    for k in idx:
        path = Path(csv_files[k])
        rows, xyz, columns = read_csv_frame(path)
        if cache is None or cache[0] != rows:
            cache = (rows, _vertex_of(rows, deck, path, inp))
        vertex = cache[1]
        row_of = -np.ones(len(deck.keys), np.int64)
        row_of[vertex] = np.arange(len(rows))
        missing = row_of[keep] < 0
        if np.any(missing):
            bad = deck.keys[keep[np.argmax(missing)]]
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
    return checked(traj, str(inp))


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
