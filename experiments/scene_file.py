"""A scene file, or a dataset trajectory, as what a run's `Simulator.rollout` takes.

A scene file (JSON, docs/simulate.md) names the deformable mesh (any format meshio reads, or an
Abaqus `.inp`; tet4/hex8, mixed allowed), its clamped or scripted vertices (a node set or a point
field) with their motion, the kinematic bodies' surfaces with theirs (fixed, rigid per step,
keyframes, or per-frame positions in an npz), and the length unit of the files. It becomes a
trajectory dict of the dataset layout, checked by `maven_jax.data`, and then the padded scene,
initial state and scripted positions exactly as evaluation builds them
(`input_pipeline.make_episode`, `rollouts.initial_state`, `rollouts.scripted_positions`).
`DATA:split:k` takes a dataset trajectory instead, continued past its stored end. A scene that
does not fit the run (units, node types, size) is refused in one line. Kept apart from the
command (`experiments.simulate`), so that a scene can be read and checked from Python alone.
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from data_tools.convert.common import build_scene, fail
from data_tools.convert.inp import read_deck
from experiments import input_pipeline as ip
from experiments import rollouts
from experiments.evaluate import check_compatible
from experiments.shipped import Run, open_run
from maven_jax import data
from maven_jax.data import Dataset, DatasetError, NodeType
from maven_jax.io import error_text, read_mesh
from maven_jax.mesh import canonical_numbering, renumbered_rows
from maven_jax.scene import pad_vertices
from maven_jax.simulator import State

EXAMPLES_DIR = Path(__file__).resolve().parent / "examples"  # package data (pyproject.toml)
# each family's example scene (its shipped runs' golden): the bar bent over a die (mbd), a plate
# pressed by an actuator (dp), a cup grasped by two jaws (cg); docs/simulate.md
EXAMPLE_SCENES = {"mbd": EXAMPLES_DIR / "bend" / "scene.json",
                  "dp": EXAMPLES_DIR / "press" / "scene.json",
                  "cg": EXAMPLES_DIR / "grasp" / "scene.json"}
DEFAULT_SCENE = EXAMPLE_SCENES["mbd"]  # the default run's (pretrained:mbd-maven)
# metres per unit of the length units a scene or dataset may name
METRES = {"m": 1.0, "cm": 1e-2, "mm": 1e-3, "um": 1e-6, "in": 0.0254, "ft": 0.3048}
SIZE_FACTOR = 10.0  # a part more than this far outside the training sizes is refused
KINEMATICS = ("hold", "extrapolate")


CHUNKS = 10  # a rollout runs in this many equal pieces, so that a progress bar moves, ...
PIECE_STEPS = 100  # ... of at most this many steps (a long rollout: memory bounded by a piece)
PIECE_BYTES = 2**28  # ... and at most this many bytes (BYTES_PER_VERTEX_FRAME a vertex-frame)
BYTES_PER_VERTEX_FRAME = 160  # what a rollout holds per vertex and frame of a piece: the
#   script's positions (float64 and float32 copies), the predicted frames and their output


def piece_steps(steps: int, vertices: int) -> int:
    """Steps per piece of a rollout of `steps` steps of a scene of `vertices` vertices: CHUNKS
    equal pieces, each at most PIECE_STEPS steps and PIECE_BYTES, at least one step."""
    most = PIECE_BYTES // (BYTES_PER_VERTEX_FRAME * vertices)
    return max(1, min(-(-steps // CHUNKS), PIECE_STEPS, most))


class Script:
    """A rollout's scripted positions, `Simulator.rollout`'s `kinematic_positions` [steps,Vp,3]
    float32 (frames 2..steps+1 in the canonical vertex order, zero-padded to the bucket),
    computed when asked for: `script[a:b]` is steps a..b-1, `piece(a, n)` n steps from a (past
    the last step, the last repeated), `np.asarray(script)` all of them. A piece is the same
    numbers as that part of the whole array, which a long rollout never holds.
    `frames(a, b)` gives frames a..b-1 of the trajectory [b-a,V,3] (`SceneInput.trajectory`'s
    layout); `order` is the canonical order (`canonical`), `vertices` the bucket's size."""

    def __init__(self, frames: Callable[[int, int], np.ndarray], steps: int, order: np.ndarray,
                 vertices: int) -> None:
        self.frames, self.steps, self.order, self.vertices = frames, steps, order, vertices

    def __len__(self) -> int:
        return self.steps

    @property
    def shape(self) -> tuple[int, int, int]:
        return (self.steps, self.vertices, 3)

    def __getitem__(self, key: slice) -> np.ndarray:
        if not isinstance(key, slice):
            raise TypeError("a Script is sliced (script[a:b]), not indexed")
        a, b, stride = key.indices(self.steps)
        if stride != 1:
            raise ValueError("a Script is sliced with step 1")
        b = max(a, b)
        world = self.frames(a + 2, b + 2)[:, self.order].astype(np.float32)
        return pad_vertices(world, self.vertices, axis=1)

    def piece(self, start: int, size: int) -> np.ndarray:
        """[size,Vp,3]: steps start..start+size-1, past the last step the last one repeated."""
        got = self[start:start + size]
        return np.concatenate([got, np.repeat(self[self.steps - 1:], size - len(got), axis=0)])

    def __array__(self, dtype=None, copy=None) -> np.ndarray:
        whole = self[:]
        return whole if dtype is None else whole.astype(dtype)


class SceneInput(NamedTuple):
    """What `Simulator.rollout` takes (`scene`, `state`, `kinematic_positions`) and what the
    output needs: the host trajectory's first frames (0, 1: the input frames, and 2; the run's
    length unit, relative to `origin`; kinematic rows scripted, the others the input frames;
    `kinematic_positions.frames` gives any frame), the scene-to-run length factor and notes."""

    scene: Any
    state: State
    kinematic_positions: Script  # [steps,Vp,3], computed piece by piece (`Script`)
    trajectory: dict
    length_factor: float  # scene length x factor = run length
    origin: np.ndarray  # [3] float64, run length: the trajectory's positions + origin = the
    #                     scene's (a user's part is centred in float64 before float32)
    new_id: np.ndarray  # [V]: row new_id[i] of scene, state and positions is `trajectory`'s
    #                     vertex i (the canonical order, `canonical`)
    length_unit: str  # of the files given (the output is written in it)
    kinematics: str
    notes: list[str]
    source: str


# ---------------------------------------------------------------- motions


def _vector(value, where: str, item: str) -> np.ndarray:
    a = np.asarray(value, dtype=object)
    if a.shape != (3,) or not all(isinstance(v, (int, float)) and not isinstance(v, bool)
                                  for v in a):
        raise fail(where, item, f"expected three numbers, got {json.dumps(value)}")
    out = np.asarray(value, np.float64)
    if not np.all(np.isfinite(out)):
        raise fail(where, item, "not finite")
    return out


def _continued(frame_at: Callable[[np.ndarray], np.ndarray], end: int, start: int, stop: int,
               mode: str) -> np.ndarray:
    """Frames start..stop-1 of frames defined up to `end` (`frame_at(frames [k])` -> [k,...]),
    continued past it: the last frame held, or the last step repeated (constant velocity).
    Any range of frames is the same numbers as that range of the whole."""
    at = np.arange(start, stop)
    inside, past = at[at <= end], at[at > end] - end
    parts = [frame_at(inside)] if len(inside) or not len(past) else []
    if len(past):
        last = frame_at(np.arange(max(end - 1, 0), end + 1))
        step = last[-1] - last[-2] if mode == "extrapolate" and end > 0 else 0 * last[-1]
        parts.append(last[-1] + past.reshape(-1, *[1] * (last.ndim - 1)) * step)
    return np.concatenate(parts)


def _extend(frames: np.ndarray, total: int, mode: str, start: int = 0) -> np.ndarray:
    """Frames start..total-1 of [F,...] frames continued to `total`: the last frame held, or
    the last step repeated (constant velocity); cut when F >= total."""
    return _continued(lambda at: frames[at], len(frames) - 1, start, total, mode)


class Motion(NamedTuple):
    """Positions of a group of vertices per frame: `positions(rest [n,3], frames)` -> [F,n,3];
    `end` is the last frame it defines (None: every frame)."""

    kind: str
    end: int | None
    spec: dict


def parse_motion(value, where: str, item: str, folder: Path, count: int) -> Motion:
    """A motion of the scene file (docs/simulate.md): "fixed", a rigid motion per step,
    keyframes, or per-frame positions of the `count` vertices in an npz file."""
    if value == "fixed":
        return Motion("fixed", None, {})
    if not isinstance(value, Mapping):
        raise fail(where, item, "expected \"fixed\" or an object with translation_per_step / "
                                "rotation_per_step, keyframes, or positions")
    kinds = [k for k in ("keyframes", "positions") if k in value]
    per_step = [k for k in ("translation_per_step", "rotation_per_step") if k in value]
    if len(kinds) + bool(per_step) != 1:
        raise fail(where, item, "give exactly one of translation_per_step/rotation_per_step, "
                                "keyframes, positions")
    center = (None if "center" not in value
              else _vector(value["center"], where, f"{item}.center"))
    if per_step:
        return Motion("per_step", None, {
            "translation": _vector(value.get("translation_per_step", [0, 0, 0]), where,
                                   f"{item}.translation_per_step"),
            "rotation": _vector(value.get("rotation_per_step", [0, 0, 0]), where,
                                f"{item}.rotation_per_step"),
            "center": center})
    if "keyframes" in value:
        keys = value["keyframes"]
        if not isinstance(keys, list) or not keys:
            raise fail(where, f"{item}.keyframes", "expected a non-empty list")
        frames, trans, rots = [], [], []
        for i, key in enumerate(keys):
            at = f"{item}.keyframes[{i}]"
            frame = key.get("frame") if isinstance(key, Mapping) else None
            if not isinstance(frame, int) or isinstance(frame, bool) or frame < 0:
                raise fail(where, f"{at}.frame", "expected a frame number >= 0")
            if frames and frame <= frames[-1]:
                raise fail(where, f"{at}.frame", f"{frame} does not follow {frames[-1]}")
            frames.append(frame)
            trans.append(_vector(key.get("translation", [0, 0, 0]), where, f"{at}.translation"))
            rots.append(_vector(key.get("rotation", [0, 0, 0]), where, f"{at}.rotation"))
        return Motion("keyframes", frames[-1], {"frames": np.array(frames), "translation":
                                                np.array(trans), "rotation": np.array(rots),
                                                "center": center})
    path = folder / str(value["positions"])
    try:
        with np.load(path, allow_pickle=False) as z:
            pos = np.asarray(z["positions"], np.float64)
    except (OSError, ValueError, KeyError) as e:
        raise fail(path, "positions", f"cannot read ({error_text(e)})") from None
    if pos.ndim != 3 or pos.shape[1:] != (count, 3) or len(pos) < 1:
        raise fail(path, "positions", f"expected [frames, {count}, 3] (one row per vertex of "
                                      f"{item.rsplit('.', 1)[0]}), got {list(pos.shape)}")
    if not np.all(np.isfinite(pos)):
        raise fail(path, "positions", "not finite")
    return Motion("positions", len(pos) - 1, {"positions": pos})


def motion_positions(motion: Motion, rest: np.ndarray, frames: int, mode: str,
                     start: int = 0) -> np.ndarray:
    """[frames-start,n,3] positions at frames start..frames-1 of vertices at `rest` [n,3] under
    `motion` (scene length unit); past a motion's last frame `mode` holds or extrapolates it.
    Rotations (rotation vectors in degrees) turn about `center`, default the vertices' rest
    centroid, before the translation. A range of frames is the same numbers as that range of
    all of them (a long rollout takes its script piece by piece)."""
    s = motion.spec
    center = rest.mean(0) if s.get("center") is None else s["center"]
    if motion.kind == "fixed":
        return np.repeat(rest[None], frames - start, axis=0)
    if motion.kind == "positions":
        return _extend(s["positions"], frames, mode, start)
    if motion.kind == "per_step":
        k = np.arange(start, frames, dtype=np.float64)[:, None]
        turns = Rotation.from_rotvec(np.deg2rad(k * s["rotation"])).as_matrix()
        return _turned(turns, rest, center) + k[:, None] * s["translation"]
    keys = s["frames"].astype(np.float64)
    rots = Rotation.from_rotvec(np.deg2rad(s["rotation"]))

    def keyed(at: np.ndarray) -> np.ndarray:
        clipped = np.clip(at.astype(np.float64), keys[0], keys[-1])
        trans = np.stack([np.interp(clipped, keys, s["translation"][:, j]) for j in range(3)],
                         -1)
        turns = (Slerp(keys, rots)(clipped).as_matrix() if len(keys) > 1
                 else np.repeat(rots.as_matrix(), len(at), axis=0))
        return _turned(turns, rest, center) + trans[:, None]

    return _continued(keyed, motion.end, start, frames, mode)


def _turned(turns: np.ndarray, rest: np.ndarray, center: np.ndarray) -> np.ndarray:
    """[F,n,3] `rest` turned by each rotation matrix of `turns` [F,3,3] about `center`."""
    return np.einsum("fij,nj->fni", turns, rest - center) + center


# ---------------------------------------------------------------- scenes


def _read(path: Path, where: str, item: str) -> dict:
    """A mesh file as `read_mesh` arrays: Abaqus decks through the project's deck reader."""
    if not path.is_file():
        raise fail(where, item, f"{path}: no such file")
    return read_deck(path).mesh if path.suffix.lower() == ".inp" else read_mesh(path)


def _select(mesh: dict, sel: Mapping, where: str, item: str) -> np.ndarray:
    """File vertex ids of a handle group: a node set (point set, or the vertices of a cell set
    such as an Abaqus ELSET or a Gmsh physical group; names case-insensitive) or a point field
    (nonzero = in the group)."""
    if ("set" in sel) == ("field" in sel):
        raise fail(where, item, "give exactly one of set (a node set name) or field (a point "
                                "field name)")
    if "field" in sel:
        name = str(sel["field"])
        if name not in mesh["point_data"]:
            have = ", ".join(sorted(mesh["point_data"])) or "none"
            raise fail(where, f"{item}.field", f"{name}: no such point field (have: {have})")
        values = np.asarray(mesh["point_data"][name]).reshape(len(mesh["mesh_pos"]), -1)
        if values.shape[1] != 1 or values.dtype.kind not in "biuf":
            raise fail(where, f"{item}.field", f"{name}: expected one boolean or integer per "
                                               f"vertex")
        ids = np.flatnonzero(values[:, 0] != 0)
    else:
        name = str(sel["set"])
        points = {k.upper(): v for k, v in mesh["point_sets"].items()}
        cells = {k.upper(): v for k, v in mesh["cell_sets"].items()}
        if name.upper() in points:
            ids = np.unique(points[name.upper()])
        elif name.upper() in cells:
            tables = [mesh[kind][rows] for kind, rows in cells[name.upper()].items()]
            ids = np.unique(np.concatenate([t[t >= 0] for t in tables]))
        else:
            have = sorted({*mesh["point_sets"], *mesh["cell_sets"]})
            raise fail(where, f"{item}.set", f"node set {name} not found (have: "
                                             f"{', '.join(have) or 'none'})")
    if len(ids) == 0:
        raise fail(where, item, f"{name}: no vertices")
    return ids


def length_factor(scene_units, run_units: Mapping, where: str) -> tuple[float, str | None]:
    """(factor, note): scene length x factor = run length. Known units convert (said in the
    note); `length_factor` in the scene's units gives any other factor; else refused."""
    if not isinstance(scene_units, Mapping) or not isinstance(scene_units.get("length"), str):
        raise fail(where, "units.length", "missing: name the length unit of the files (e.g. "
                                          "\"mm\"); the run was trained in "
                                          f"{run_units.get('length')}")
    have, want = scene_units["length"], str(run_units.get("length"))
    if "length_factor" in scene_units:
        f = scene_units["length_factor"]
        if not isinstance(f, (int, float)) or isinstance(f, bool) or not 0 < f < float("inf"):
            raise fail(where, "units.length_factor", "expected a positive number")
        return float(f), f"note: scene lengths ({have}) x {f:g} = the run's {want}"
    if have == want:
        return 1.0, None
    if have in METRES and want in METRES:
        f = METRES[have] / METRES[want]
        return f, f"note: scene lengths converted from {have} to the run's {want} (x {f:g})"
    raise fail(where, "units.length", f"{have}, the run was trained in {want}; no known "
                                      f"conversion (give units.length_factor)")


def check_size(traj: dict, stats: Mapping, units: str, where: str) -> None:
    """Refuse a part whose deformable vertex count or rest bounding-box diagonal is more than
    SIZE_FACTOR outside the training split's [min, max] (after unit conversion)."""
    x = traj["mesh_pos"][traj["node_type"] != NodeType.OBSTACLE]
    checks = (("deformable vertices", len(x), stats["deformable_vertices"], ""),
              ("bounding-box diagonal", float(np.linalg.norm(x.max(0) - x.min(0))),
               stats["extent"], f" {units}"))
    for what, value, (lo, hi), unit in checks:
        if not lo / SIZE_FACTOR <= value <= hi * SIZE_FACTOR:
            raise fail(where, "part", f"{what} {value:.4g}{unit} is more than {SIZE_FACTOR:g}x "
                                      f"outside the training data's {lo:.4g}..{hi:.4g}{unit}"
                                      f" (check units.length)")


def _load_json(path: Path) -> dict:
    try:
        scene = json.loads(path.read_text())
    except FileNotFoundError:
        raise fail(path, "scene", "no such file") from None
    except (OSError, UnicodeDecodeError, ValueError) as e:
        raise fail(path, "scene", f"not a JSON file ({error_text(e)})") from None
    if not isinstance(scene, dict):
        raise fail(path, "scene", "expected a JSON object")
    return scene


def _steps(scene: dict, motions: Sequence[Motion], steps: int | None, where: str) -> int:
    if steps is None:
        steps = scene.get("steps")
        ends = [m.end for m in motions if m.end is not None]
        if steps is None and ends:
            steps = max(ends) - 1  # frames 0..end: two given, the rest predicted
    if not isinstance(steps, int) or isinstance(steps, bool) or steps < 1:
        raise fail(where, "steps", f"{steps}: expected a step count >= 1 (give steps in the "
                                   f"scene or --steps)")
    return steps


def check_memory(steps: int, vertices: int, where: str, source: str = "part") -> None:
    """Refuse in one line, before anything is allocated, a scene so large that one piece of its
    rollout (`piece_steps`; the rollout holds one at a time) would not fit in the machine's
    available memory (`BYTES_PER_VERTEX_FRAME` x vertices x the piece's frames)."""
    piece = piece_steps(steps, vertices)
    need = BYTES_PER_VERTEX_FRAME * vertices * (piece + 2)
    try:
        free = os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (ValueError, OSError, AttributeError):  # not a POSIX system: no check
        return
    if need > free:
        raise fail(where, source, f"{vertices} vertices: one piece of the rollout ({piece} "
                                  f"{'step' if piece == 1 else 'steps'}) needs about "
                                  f"{need / 2**30:.1f} GiB of memory, {free / 2**30:.1f} GiB "
                                  f"is free")


def _initial_fields(mesh: dict, keep: np.ndarray, spec, notes: list, where: str) -> dict:
    """Per-vertex start values of the run's fields: a point field of the field's name in the
    part's mesh file, else 0 (a part at rest, unstressed), said in a note."""
    out, zero = {}, []
    for name in spec.fields:
        values = mesh["point_data"].get(name)
        if values is None:
            out[name], _ = np.zeros((len(keep), 1)), zero.append(name)
            continue
        values = np.asarray(values, np.float64).reshape(len(mesh["mesh_pos"]), -1)
        if values.shape[1] != 1 or not np.all(np.isfinite(values)):
            raise fail(where, f"part.mesh: point field {name}", "expected one finite number "
                                                                "per vertex")
        out[name] = values[keep]
    if zero:
        notes.append(f"note: initial {', '.join(zero)} = 0 (the part's mesh has no point field "
                     f"of that name)")
    return out


def user_trajectory(path: str | Path, run: Run, steps: int | None = None,
                    kinematics: str = "hold"
                    ) -> tuple[dict, Callable, int, float, np.ndarray, list[str]]:
    """(trajectory dict in the run's length unit relative to origin, frames, steps, length
    factor, origin [3] float64 (the rest centroid), notes) of a scene file: the trajectory's
    frames 0..2, deformable vertices at rest (a part at rest), kinematic ones on their motion;
    `frames(a, b)` gives its frames a..b-1 of 0..steps+1 the same way, so that a long rollout
    takes them piece by piece. One-line DatasetError naming the file and the item when it does
    not fit (every frame's magnitude checked, piece by piece)."""
    path = Path(path)
    where = str(path)
    scene = _load_json(path)
    factor, note = length_factor(scene.get("units"), run.dataset.meta["units"], where)
    notes = [note] if note else []
    part = scene.get("part")
    if not isinstance(part, Mapping) or "mesh" not in part:
        raise fail(where, "part.mesh", "missing: the deformable mesh file")
    mesh = _read(path.parent / str(part["mesh"]), where, "part.mesh")
    if not len(mesh["cells_tet"]) + len(mesh["cells_hex"]):
        raise fail(where, "part.mesh", f"{part['mesh']}: no tet4 or hex8 cells")
    node_type = np.full(len(mesh["mesh_pos"]), int(NodeType.NORMAL), np.int64)
    groups = []
    handles = part.get("handles", [])
    if not isinstance(handles, list):
        raise fail(where, "part.handles", "expected a list")
    for i, h in enumerate(handles):
        item = f"part.handles[{i}]"
        if not isinstance(h, Mapping) or "motion" not in h:
            raise fail(where, item, "expected an object with set or field, and motion")
        ids = _select(mesh, h, where, item)
        if np.any(node_type[ids] == NodeType.HANDLE):
            raise fail(where, item, "shares vertices with an earlier handle group")
        node_type[ids] = NodeType.HANDLE
        groups.append((ids, parse_motion(h["motion"], where, f"{item}.motion", path.parent,
                                         len(ids))))
    part_scene, keep = build_scene(mesh["mesh_pos"], node_type, mesh["cells_tet"],
                                   mesh["cells_hex"], np.zeros((0, 4), np.int64), where)
    remap = -np.ones(len(mesh["mesh_pos"]), np.int64)
    remap[keep] = np.arange(len(keep))
    bodies = scene.get("bodies", [])
    if not isinstance(bodies, list):
        raise fail(where, "bodies", "expected a list")
    parts = [part_scene]
    offset = len(keep)
    body_groups = []
    for i, b in enumerate(bodies):
        item = f"bodies[{i}]"
        if not isinstance(b, Mapping) or "mesh" not in b or "motion" not in b:
            raise fail(where, item, "expected an object with mesh and motion")
        bm = _read(path.parent / str(b["mesh"]), where, f"{item}.mesh")
        kin = np.full(len(bm["mesh_pos"]), int(NodeType.OBSTACLE), np.int64)
        body, bkeep = build_scene(bm["mesh_pos"], kin, bm["cells_tet"], bm["cells_hex"],
                                  bm["facets"], where)
        if not len(body["obstacle_facets"]):
            raise fail(where, f"{item}.mesh", f"{b['mesh']}: no triangle or quad surface")
        motion = parse_motion(b["motion"], where, f"{item}.motion", path.parent,
                              len(bm["mesh_pos"]))
        body_groups.append((offset, bm["mesh_pos"], bkeep, motion))
        body["obstacle_facets"] = np.where(body["obstacle_facets"] >= 0,
                                           body["obstacle_facets"] + offset, -1)
        parts.append(body)
        offset += len(bkeep)
    steps = _steps(scene, [m for _, m in groups] + [g[3] for g in body_groups], steps, where)
    rest = np.concatenate([mesh["mesh_pos"][keep]] + [g[1][g[2]] for g in body_groups])
    check_memory(steps, len(rest), where)
    origin = factor * rest.mean(0)  # float64: the part's place is kept out of float32

    # (rows of `rest`, motion, the points it moves, the columns of those that are rows)
    movers = [(remap[ids][remap[ids] >= 0], motion, mesh["mesh_pos"][ids], remap[ids] >= 0)
              for ids, motion in groups]
    movers += [(np.arange(start, start + len(bkeep)), motion, points, bkeep)
               for start, points, bkeep, motion in body_groups]

    def frames(a: int, b: int) -> np.ndarray:
        world = np.repeat(rest[None], b - a, axis=0)
        for rows, motion, points, cols in movers:
            world[:, rows] = motion_positions(motion, points, b, kinematics, a)[:, cols]
        return (factor * world - origin).astype(np.float32)

    first = 3  # frames of the trajectory dict: the input frames and the first step's
    traj = {
        "mesh_pos": (factor * rest - origin).astype(np.float32),
        "world_pos": frames(0, first),
        "node_type": np.concatenate([p["node_type"] for p in parts]).astype(np.int32),
        "cells_tet": part_scene["cells_tet"],
        "cells_hex": part_scene["cells_hex"],
        "obstacle_facets": np.concatenate([p["obstacle_facets"] for p in parts]).astype(np.int32),
    }
    for name, values in _initial_fields(mesh, keep, run.spec, notes, where).items():
        full = np.zeros((len(rest), 1))
        full[:len(keep)] = values
        traj[name] = np.repeat(full[None], first, axis=0).astype(np.float32)
    trained = run.dataset.meta["element_types"]
    for name, etype in (("cells_tet", "tet4"), ("cells_hex", "hex8")):
        if len(traj[name]) and etype not in trained:
            raise fail(where, "part.mesh", f"{len(traj[name])} {etype} cells; the run was "
                                           f"trained on {', '.join(trained)} only")
    try:
        data.validate_trajectory(traj, where)
        # every later frame's magnitudes, piece by piece: the moved vertices only (the others
        # are at rest), and past a motion's end (held, or linear in the frame) its last frame
        total = steps + 2
        for _, motion, points, cols in movers:
            spans = ([(first, total)] if motion.end is None or total <= motion.end + 2 else
                     [(first, motion.end + 2), (total - 1, total)])
            size = max(1, PIECE_BYTES // (BYTES_PER_VERTEX_FRAME * len(points)))
            for a, b in ([] if motion.kind == "fixed" else spans):
                for at in range(a, b, size):
                    moved = motion_positions(motion, points, min(at + size, b), kinematics, at)
                    data.check_magnitudes({"mesh_pos": traj["mesh_pos"], "world_pos": (
                        factor * moved[:, cols] - origin).astype(np.float32)}, where)
    except DatasetError as e:
        raise DatasetError(f"{e} (the scene as built from its files)") from None
    check_size(traj, run.stats, run.dataset.meta["units"].get("length", ""), where)
    return traj, frames, steps, factor, origin, notes


def dataset_trajectory(source: str, run: Run, steps: int | None, kinematics: str
                       ) -> tuple[dict, Callable, int, list[str]]:
    """(trajectory, frames, steps, notes) of `DATA:split:k` continued to `steps` + 2 frames:
    the trajectory's frames 0..2, and `frames(a, b)` its positions of frames a..b-1; past the
    stored end the kinematic vertices hold their last position or keep their last velocity."""
    try:
        folder, split, index = source.rsplit(":", 2)
        k = int(index)
    except ValueError:
        raise DatasetError(f"--from {source}: expected DATA:split:k (e.g. data/mbd:test:0)"
                           ) from None
    other = Dataset(folder)
    check_compatible(run.dataset, other, run.spec, split)
    frames = other.split(split)
    if not 0 <= k < len(frames):
        raise DatasetError(f"{other.root}: split {split!r} has trajectories 0..{len(frames) - 1}"
                           f", not {k}")
    traj = frames[k]
    stored = traj["world_pos"].shape[0]
    steps = stored - 2 if steps is None else steps
    if steps < 1:
        raise DatasetError(f"--steps {steps}: expected a step count >= 1")
    check_memory(steps, len(traj["mesh_pos"]), source, "trajectory")
    notes = []
    if steps + 2 > stored:
        notes.append(f"note: {source} stores {stored} frames; kinematic vertices {kinematics} "
                     f"{'their last position' if kinematics == 'hold' else 'their last velocity'}"
                     f" for frames {stored}..{steps + 1}")
    out = dict(traj)
    for name in ("world_pos", *data.OPTIONAL_FIELDS):
        if name in out:
            out[name] = _extend(out[name], 3, kinematics if name == "world_pos" else "hold")
    world = traj["world_pos"]
    return out, lambda a, b: _extend(world, b, kinematics, a), steps, notes


def canonical(traj: dict) -> tuple[dict, np.ndarray]:
    """(the trajectory with its vertices, cells and facets in the canonical order of the rest
    positions (`maven_jax.mesh.canonical_numbering`), new_id [V]: the row of file vertex i).
    A renumbered file then computes the same floats."""
    order = canonical_numbering(traj["mesh_pos"])
    new_id = np.empty_like(order)
    new_id[order] = np.arange(len(order))
    out = {}
    for key, value in traj.items():
        if key in ("cells_tet", "cells_hex", "obstacle_facets"):
            out[key] = renumbered_rows(value, new_id).astype(np.int32)
        elif key in ("mesh_pos", "node_type"):
            out[key] = value[order]
        else:  # world_pos and the fields, [T,V,...]
            out[key] = value[:, order]
    return out, new_id


def prepare(traj: dict, frames: Callable, steps: int, run: Run, where: str
            ) -> tuple[Any, State, Script, np.ndarray]:
    """(scene, initial state, scripted positions, new_id) of a trajectory whose frames
    `frames(a, b)` gives (see `user_trajectory`), built as evaluation builds them (the config's
    node types, contact factor and capacity, the model's hierarchy; `rollouts.initial_state`,
    `rollouts.scripted_positions`), in the canonical vertex order (`canonical`: row new_id[i]
    is the file's vertex i)."""
    config = run.config
    try:
        ip.check_node_types(traj, config.data.node_types, where)
    except ValueError as e:
        raise DatasetError(str(e)) from None
    traj, new_id = canonical(traj)
    episode = ip.make_episode(traj, run.spec, config.data.contact_factor,
                              run.sim.model.hierarchy)
    episode = ip.with_capacity([episode], config.data.contact_capacity)[0]
    script = Script(frames, steps, np.argsort(new_id), episode.scene.bucket.vertices)
    return episode.scene, rollouts.initial_state(episode), script, new_id


def load_scene(scene: str | Path, run: Run | str | Path, steps: int | None = None,
               kinematics: str = "hold") -> SceneInput:
    """A scene file (or `DATA:split:k` when `scene` has that form and names no file) as the
    padded `Scene`, initial `State` and `kinematic_positions` [steps,Vp,3] that
    `run.sim.rollout(run.variables, ...)` takes. `run` is an `open_run` result or a run folder /
    `pretrained:NAME`; lengths are converted to the run's unit (`length_factor`)."""
    if kinematics not in KINEMATICS:
        raise DatasetError(f"--kinematics {kinematics}: expected one of {', '.join(KINEMATICS)}")
    run = run if isinstance(run, Run) else open_run(run)
    text = str(scene)
    run_unit = str(run.dataset.meta["units"].get("length"))
    if not Path(text).exists() and text.count(":") >= 2:
        traj, frames, steps, notes = dataset_trajectory(text, run, steps, kinematics)
        factor, origin, unit = 1.0, np.zeros(3), run_unit
    else:
        traj, frames, steps, factor, origin, notes = user_trajectory(text, run, steps,
                                                                     kinematics)
        unit = _load_json(Path(text))["units"]["length"]
    s, state, kin, new_id = prepare(traj, frames, steps, run, text)
    return SceneInput(s, state, kin, traj, factor, origin, new_id, unit, kinematics, notes, text)
