"""Dataset folder on disk: `meta.json` + npz shards per split, with full validation on read.

Layout (docs/design.md, "Dataset folder"): `root/meta.json` and
`root/{split}-{i:05d}-of-{n:05d}.npz`; inside a shard, trajectory `k` stores field `f` under the
key `"{k:04d}.{f}"`. Writes are atomic (temp file in the same folder, fsync, `os.replace`), so a
crash never leaves a half-written shard under its final name. Reads never unpickle, read only
regular files, check every size a zip directory or .npy header claims before reading it, keep at
most two shards open and validate every trajectory they return; every problem raises
`DatasetError("<file>: trajectory <k>: field <name>: <problem>")`, so a broken dataset is found at
its source, not as a NaN hours into training.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import re
import stat
import tempfile
import threading
import zipfile
import zlib
from collections import OrderedDict
from collections.abc import Iterable, Iterator, Mapping
from pathlib import Path
from typing import Any

import numpy as np

from maven_jax.geometry import hex_volume, tet_volume
from maven_jax.mesh import obstacle_table
from maven_jax.types import NODE_TYPES, PHYSICAL_FIELDS, NodeType

FORMAT_VERSION = 1
META_NAME = "meta.json"
ELEMENT_TYPES = ("tet4", "hex8")
META_KEYS = (
    "format_version",
    "name",
    "units",
    "dt",
    "fields",
    "node_types",
    "element_types",
    "splits",
    "source",
)


# Every field a trajectory may hold, as written into meta.json "fields". Symbolic dims: T frames,
# V vertices, C4 tets, C8 hexes, Fo kinematic facets.
FIELDS: dict[str, dict[str, Any]] = {
    "mesh_pos": {"dtype": "float32", "shape": ["V", 3]},
    "world_pos": {"dtype": "float32", "shape": ["T", "V", 3]},
    "node_type": {"dtype": "int32", "shape": ["V"]},
    "cells_tet": {"dtype": "int32", "shape": ["C4", 4]},
    "cells_hex": {"dtype": "int32", "shape": ["C8", 8]},
    "obstacle_facets": {"dtype": "int32", "shape": ["Fo", 4]},
    "stress": {"dtype": "float32", "shape": ["T", "V", 1]},
    "peeq": {"dtype": "float32", "shape": ["T", "V", 1]},
}
OPTIONAL_FIELDS = PHYSICAL_FIELDS  # stored only when a scene has them
REQUIRED_FIELDS = tuple(f for f in FIELDS if f not in OPTIONAL_FIELDS)
# Topology fields a caller may omit; they are stored as empty tables.
_EMPTY_OK = {"cells_tet": 4, "cells_hex": 8, "obstacle_facets": 4}
# A reader also accepts kinematic triangles stored as [Fo,3] (widened to 4 on read).
_WIDTH3 = {"obstacle_facets": {"dtype": "int32", "shape": ["Fo", 3]}}
_CELL_FIELDS = {"cells_tet": "tet4", "cells_hex": "hex8"}
_SPLIT_NAME = re.compile(r"^[A-Za-z0-9_]+$")
_KEY = re.compile(r"^(\d{4})\.([a-z_]+)\.npy$")
_SHARD_CACHE = 2
# A learned step reads frames t-1 and t and predicts t+1: a shorter trajectory can be neither
# trained nor evaluated on, so it is refused when written and when read.
MIN_FRAMES = 3
# Coordinates beyond this many rest-scene sizes from the origin leave float32 a resolution
# coarser than ~1e-3 of the scene; any value (coordinate, field, cell volume) beyond MAX_FIELD
# overflows float32 when squared and summed (normaliser statistics, losses).
MAX_SCENE_SIZES = 1e4
MAX_FIELD = 1e15
# Bounds on what a file may claim before anything is read: meta.json's size, and how far a
# compressed shard member may inflate (write_shard stores uncompressed; float simulation data
# deflates far less, so a larger ratio is a deflate bomb or a constant field).
MAX_META_BYTES = 64 << 20
MAX_INFLATE = 100
# What numpy / zipfile raise on a damaged member.
_CORRUPT = (zipfile.BadZipFile, zlib.error, ValueError, OSError, EOFError)


class DatasetError(ValueError):
    """A dataset on disk (or about to be written) is malformed; the message says where and why."""


def shard_path(root: str | os.PathLike, split: str, index: int, num_shards: int) -> Path:
    """Path of shard `index` of `num_shards` of `split`: `{split}-{i:05d}-of-{n:05d}.npz`."""
    return Path(root) / f"{split}-{index:05d}-of-{num_shards:05d}.npz"


# --------------------------------------------------------------------------- validation


def _fail(where: str, field: str, problem: str) -> DatasetError:
    return DatasetError(f"{where}: field {field}: {problem}")


def _check_array(
    traj: Mapping[str, Any], name: str, where: str, dims: dict[str, tuple[int, str]]
) -> None:
    """Dtype, rank, fixed dims and symbolic dims of one field; `dims` maps a symbolic dim to the
    (size, field) that first fixed it."""
    a = traj[name]
    spec = FIELDS[name]
    if not isinstance(a, np.ndarray):
        raise _fail(where, name, f"expected a numpy array, got {type(a).__name__}")
    if a.dtype != np.dtype(spec["dtype"]):
        raise _fail(where, name, f"wrong dtype {a.dtype}, expected {spec['dtype']}")
    shape = spec["shape"]
    if a.ndim != len(shape):
        raise _fail(where, name, f"wrong shape {list(a.shape)}, expected {shape}")
    for size, want in zip(a.shape, shape, strict=True):
        if isinstance(want, int) and size != want:
            raise _fail(where, name, f"wrong shape {list(a.shape)}, expected {shape}")
        if isinstance(want, str):
            first, source = dims.setdefault(want, (size, name))
            if first != size:
                raise _fail(where, name, f"{want} mismatch: {size} here, {first} in {source}")
    if a.dtype.kind == "f" and not np.all(np.isfinite(a)):
        raise _fail(where, name, f"{int(np.sum(~np.isfinite(a)))} non-finite values (NaN/inf)")


def _check_indices(
    table: np.ndarray,
    name: str,
    where: str,
    node_type: np.ndarray,
    allowed: tuple[NodeType, ...],
    pad_ok: bool,
) -> None:
    """Indices in [0, V), distinct per row, pointing at vertices of an allowed node type."""
    num_vertices = node_type.shape[0]
    real = np.ones(table.shape, bool)
    if pad_ok:  # only the last column of a facet may be -1 (a triangle)
        real[:, -1] = table[:, -1] != -1
    bad = real & ((table < 0) | (table >= num_vertices))
    if np.any(bad):
        row = int(np.argwhere(bad)[0, 0])
        raise _fail(
            where,
            name,
            f"row {row}: vertex index out of range [0, {num_vertices}): "
            f"{table[row].tolist()} (negative or too large)",
        )
    rows = np.sort(np.where(real, table, -1 - np.arange(table.shape[1])), axis=1)
    dup = np.any(rows[:, 1:] == rows[:, :-1], axis=1)
    if np.any(dup):
        row = int(np.argmax(dup))
        raise _fail(where, name, f"row {row}: repeated vertex {table[row].tolist()}")
    types = node_type[np.where(real, table, 0)]
    wrong = real & ~np.isin(types, [int(t) for t in allowed])
    if np.any(wrong):
        row, col = (int(i) for i in np.argwhere(wrong)[0])
        v = int(table[row, col])
        kind = NodeType(int(node_type[v])).name
        raise _fail(
            where,
            name,
            f"row {row}: vertex {v} has node type {kind}, "
            f"expected {'/'.join(t.name for t in allowed)}",
        )


def _check_volumes(mesh_pos: np.ndarray, cells: np.ndarray, name: str, where: str,
                   what: str = "rest volume") -> None:
    """Volume of every cell at `mesh_pos` must be positive (an inverted or flat element is an
    error); `what` names the configuration in the message."""
    if cells.shape[0] == 0:
        return
    volume = tet_volume if cells.shape[1] == 4 else hex_volume
    vol = np.asarray(volume(mesh_pos[cells]))
    bad = ~(vol > 0)
    if np.any(bad):
        row = int(np.argmax(bad))
        raise _fail(
            where,
            name,
            f"{int(np.sum(bad))} cells with non-positive {what} "
            f"(first: row {row}, volume {float(vol[row]):.3g})",
        )
    if float(vol.max()) > MAX_FIELD:  # a volume feature whose square overflows float32
        raise _fail(where, name, f"{what} {float(vol.max()):.3g} exceeds {MAX_FIELD:g}")


def validate_trajectory(
    traj: Mapping[str, Any], where: str, element_types: Iterable[str] = ELEMENT_TYPES
) -> dict[str, np.ndarray]:
    """Check one trajectory; return it with absent topology tables filled in and facets widened.

    Raises `DatasetError(f"{where}: field F: problem")`. `where` is "FILE: trajectory K".
    Cells may only use NORMAL/HANDLE vertices, kinematic facets only OBSTACLE vertices.
    """
    unknown = sorted(set(traj) - set(FIELDS))
    if unknown:
        raise _fail(where, unknown[0], f"unknown field; known: {', '.join(FIELDS)}")
    out = dict(traj)
    for name in REQUIRED_FIELDS:
        if name not in out:
            if name not in _EMPTY_OK:
                raise _fail(where, name, "missing")
            out[name] = np.zeros((0, _EMPTY_OK[name]), np.int32)
    obstacle = out["obstacle_facets"]
    if isinstance(obstacle, np.ndarray) and obstacle.ndim == 2 and obstacle.shape[1] == 3:
        if obstacle.dtype != np.int32:
            raise _fail(where, "obstacle_facets", f"wrong dtype {obstacle.dtype}, expected int32")
        out["obstacle_facets"] = obstacle_table(obstacle).astype(np.int32)

    dims: dict[str, tuple[int, str]] = {}
    order = ("world_pos", "mesh_pos", *(f for f in FIELDS if f not in ("world_pos", "mesh_pos")))
    for name in (f for f in order if f in out):
        _check_array(out, name, where, dims)
    size = {k: v[0] for k, v in dims.items()}
    if size["T"] < 1 or size["V"] < 1:
        raise _fail(where, "world_pos", f"empty: {size['T']} frames, {size['V']} vertices")
    if size["T"] < MIN_FRAMES:
        raise _fail(where, "world_pos", f"{size['T']} frames: a learned step needs at least "
                    f"{MIN_FRAMES} (t-1, t, t+1)")
    check_magnitudes(out, where)

    node_type = out["node_type"]
    bad = ~np.isin(node_type, list(NODE_TYPES.values()))
    if np.any(bad):
        raise _fail(
            where,
            "node_type",
            f"unknown code {int(node_type[np.argmax(bad)])} at vertex "
            f"{int(np.argmax(bad))}; known: {NODE_TYPES}",
        )
    allowed = set(element_types)
    if size["C4"] + size["C8"] == 0:
        raise _fail(where, "cells_tet", "scene has no cells (cells_tet and cells_hex both empty)")
    for name, etype in _CELL_FIELDS.items():
        cells = out[name]
        if cells.shape[0] and etype not in allowed:
            raise _fail(
                where, name, f"element type {etype} not in meta element_types {sorted(allowed)}"
            )
        _check_indices(cells, name, where, node_type, (NodeType.NORMAL, NodeType.HANDLE), False)
        _check_duplicates(cells, name, where)
        _check_volumes(out["mesh_pos"], cells, name, where)
        _check_volumes(out["world_pos"][0], cells, name, where, "volume in world frame 0")
    _check_indices(
        out["obstacle_facets"], "obstacle_facets", where, node_type, (NodeType.OBSTACLE,), True
    )
    in_cell = np.zeros(size["V"], bool)
    for name in _CELL_FIELDS:
        in_cell[out[name].ravel()] = True
    orphan = (node_type == NodeType.NORMAL) & ~in_cell
    if np.any(orphan):
        raise _fail(where, "node_type", f"{int(orphan.sum())} NORMAL vertices in no cell (first: "
                    f"vertex {int(np.argmax(orphan))}); a predicted vertex needs a cell")
    return out


def _check_duplicates(cells: np.ndarray, name: str, where: str) -> None:
    """No two cells on the same set of vertices."""
    if cells.shape[0] < 2:
        return
    _, first, counts = np.unique(np.sort(cells, axis=1), axis=0, return_index=True,
                                 return_counts=True)
    if np.any(counts > 1):
        row = int(first[np.argmax(counts > 1)])
        raise _fail(where, name, f"{int(np.sum(counts[counts > 1] - 1))} duplicated cells "
                    f"(first: row {row}, {cells[row].tolist()})")


def check_magnitudes(out: Mapping[str, np.ndarray], where: str) -> None:
    """Positions within MAX_SCENE_SIZES rest-scene sizes of the origin, everything within
    MAX_FIELD (finite values that would still overflow training are refused here)."""
    rest = out["mesh_pos"]
    size = float(np.max(rest.max(axis=0) - rest.min(axis=0)))
    if not size > 0:
        raise _fail(where, "mesh_pos", "all vertices at one point (scene size 0)")
    far = min(MAX_SCENE_SIZES * size, MAX_FIELD)
    limits = {"mesh_pos": far, "world_pos": far, **{f: MAX_FIELD for f in OPTIONAL_FIELDS}}
    for name, limit in ((k, v) for k, v in limits.items() if k in out):
        top = float(np.max(np.abs(out[name]))) if out[name].size else 0.0
        if top > limit:
            scale = (f"{MAX_SCENE_SIZES:g} scene sizes ({size:.3g})" if limit < MAX_FIELD
                     else f"{MAX_FIELD:g}")
            raise _fail(where, name, f"magnitude {top:.3g} exceeds {scale}")


def _meta_fail(where: str, problem: str) -> DatasetError:
    return DatasetError(f"{where}: {problem}")


def validate_meta(meta: Mapping[str, Any], where: str = META_NAME) -> dict[str, Any]:
    """Check the keys and values of meta.json (see docs/design.md); return it as a dict."""
    if not isinstance(meta, Mapping):
        raise _meta_fail(where, f"expected a JSON object, got {type(meta).__name__}")
    for key in META_KEYS:
        if key not in meta:
            raise _meta_fail(where, f"missing meta key '{key}'")
    if meta["format_version"] != FORMAT_VERSION:
        raise _meta_fail(
            where,
            f"format_version {meta['format_version']!r}, this reader supports {FORMAT_VERSION}",
        )
    if not isinstance(meta["name"], str) or not meta["name"]:
        raise _meta_fail(where, "name: expected a non-empty string")
    if not isinstance(meta["units"], Mapping):
        raise _meta_fail(where, 'units: expected an object like {"length": "mm"}')
    bad_units = [k for k, v in meta["units"].items() if not (isinstance(v, str) and v)]
    if bad_units:
        raise _meta_fail(where, f"units: {bad_units[0]}: expected a unit name like \"mm\", got "
                         f"{json.dumps(meta['units'][bad_units[0]])[:80]}")
    dt = meta["dt"]
    if isinstance(dt, bool) or not isinstance(dt, int | float) or not 0 < dt < math.inf:
        raise _meta_fail(where, f"dt: expected a positive number, got {dt!r}")
    if dict(meta["node_types"]) != NODE_TYPES:
        raise _meta_fail(where, f"node_types {meta['node_types']!r}, expected {NODE_TYPES}")

    etypes = meta["element_types"]
    if not isinstance(etypes, list) or not etypes or len(set(etypes)) != len(etypes):
        raise _meta_fail(where, f"element_types: expected a non-empty list, got {etypes!r}")
    for e in etypes:
        if e not in ELEMENT_TYPES:
            raise _meta_fail(
                where,
                f"element_types: unknown element type {e!r}; known: {', '.join(ELEMENT_TYPES)}",
            )

    fields = meta["fields"]
    if not isinstance(fields, Mapping):
        raise _meta_fail(where, "fields: expected an object {name: {dtype, shape}}")
    for name, spec in fields.items():
        if name not in FIELDS:
            raise _meta_fail(where, f"fields: unknown field '{name}'; known: {', '.join(FIELDS)}")
        if dict(spec) not in (FIELDS[name], _WIDTH3.get(name)):
            raise _meta_fail(where, f"fields: {name} is {dict(spec)}, expected {FIELDS[name]}")
    for name in REQUIRED_FIELDS:
        if name not in fields:
            raise _meta_fail(where, f"fields: missing required field '{name}'")

    splits = meta["splits"]
    if not isinstance(splits, Mapping) or not splits:
        raise _meta_fail(where, "splits: expected a non-empty object {name: {...}}")
    for name, info in splits.items():
        if not _SPLIT_NAME.match(name):
            raise _meta_fail(where, f"splits: bad split name {name!r} (letters, digits, _)")
        n, s = info.get("num_trajectories"), info.get("num_shards")
        if not (isinstance(n, int) and n >= 0 and isinstance(s, int) and s >= 1):
            raise _meta_fail(
                where,
                f"splits: {name}: need integer num_trajectories >= 0 and "
                f"num_shards >= 1, got {dict(info)}",
            )

    source = meta["source"]
    if not isinstance(source, Mapping) or not ({"generator", "converter"} & set(source)):
        raise _meta_fail(where, "source: expected an object with 'generator' or 'converter'")
    return dict(meta)


# --------------------------------------------------------------------------- writing


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def atomic_write(path: str | os.PathLike, write) -> Path:
    """Call `write(file)` (or write `bytes` / `str`) on a temp file beside `path`, fsync, then
    rename it over `path`: a crash or a full disk leaves the previous file whole. The file gets
    the permissions of a plain `open` (0666 less the umask)."""
    path = Path(path)
    if isinstance(write, str | bytes):
        data = write.encode() if isinstance(write, str) else write
        write = lambda f: f.write(data)  # noqa: E731
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            write(f)
            f.flush()
            os.fchmod(f.fileno(), 0o666 & ~_umask())
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException as e:
        Path(tmp).unlink(missing_ok=True)
        if isinstance(e, OSError) and e.filename is None:  # name the file (e.g. disk full)
            raise OSError(e.errno, e.strerror, str(path)) from None
        raise
    dir_fd = os.open(path.parent, os.O_RDONLY)
    try:
        os.fsync(dir_fd)
    finally:
        os.close(dir_fd)
    return path


def _to_stored(traj: Mapping[str, Any], where: str) -> dict[str, Any]:
    """Cast arrays to their on-disk dtype (float -> float32, int -> int32) when that is lossless
    in kind; anything else is left for `validate_trajectory` to reject."""
    out = dict(traj)
    for name in FIELDS.keys() & out.keys():
        a = np.asarray(out[name])
        want = np.dtype(FIELDS[name]["dtype"])
        if a.dtype.kind == want.kind or (want.kind == "i" and a.dtype.kind in "ub"):
            if want.kind == "i" and a.size and (a.min() < -1 or a.max() > np.iinfo(want).max):
                raise _fail(where, name, "index out of int32 range")
            out[name] = a.astype(want, copy=False)
    return out


def write_shard(
    root: str | os.PathLike,
    split: str,
    index: int,
    num_shards: int,
    trajectories: Iterable[Mapping[str, Any]],
    element_types: Iterable[str] = ELEMENT_TYPES,
) -> Path:
    """Validate and write trajectories (any iterable, consumed once) as one shard, atomically.

    If a trajectory is invalid or the iterable raises midway, the previous file (if any) is left
    untouched and no temp file remains.
    """
    if not _SPLIT_NAME.match(split) or not 0 <= index < num_shards:
        raise DatasetError(f"bad shard name: split {split!r}, index {index} of {num_shards}")
    path = shard_path(root, split, index, num_shards)
    element_types = tuple(element_types)

    def write(f):
        with zipfile.ZipFile(f, "w", zipfile.ZIP_STORED, allowZip64=True) as zf:
            for k, traj in enumerate(trajectories):
                where = f"{path}: trajectory {k}"
                arrays = validate_trajectory(_to_stored(traj, where), where, element_types)
                for name, a in arrays.items():
                    with zf.open(f"{k:04d}.{name}.npy", "w", force_zip64=True) as member:
                        np.lib.format.write_array(member, a, allow_pickle=False)

    return atomic_write(path, write)


def write_meta(root: str | os.PathLike, meta: Mapping[str, Any]) -> Path:
    """Validate and write `root/meta.json` atomically."""
    path = Path(root) / META_NAME
    text = json.dumps(validate_meta(meta, str(path)), indent=2, sort_keys=True) + "\n"
    return atomic_write(path, text)


# --------------------------------------------------------------------------- reading


def _regular_size(path: Path, what: str) -> int:
    """Size of `path` if it is a regular file (or a link to one); DatasetError for a missing
    file, a FIFO, a device (/dev/zero) or a folder, which would hang or never end."""
    try:
        st = path.stat()
    except OSError as e:
        raise DatasetError(f"{path}: cannot read {what} ({e.strerror})") from None
    if not stat.S_ISREG(st.st_mode):
        raise DatasetError(f"{path}: not a regular file (a FIFO, device or folder); refusing to "
                           f"read it as {what}")
    return st.st_size


def _check_member_sizes(path: Path, zf: zipfile.ZipFile, size: int) -> None:
    """Sizes the zip directory claims: members within the file, inflating at most MAX_INFLATE."""
    infos = zf.infolist()
    if sum(i.compress_size for i in infos) > size:
        raise DatasetError(f"{path}: zip directory claims more compressed bytes than the file "
                           f"holds ({size})")
    for i in infos:
        stored = i.compress_type == zipfile.ZIP_STORED
        if (stored and i.file_size != i.compress_size) or i.file_size > max(
                MAX_INFLATE * i.compress_size, 1 << 16):
            raise DatasetError(f"{path}: member {i.filename} claims {i.file_size} bytes from "
                               f"{i.compress_size} (more than {MAX_INFLATE}:1, a deflate bomb or a "
                               f"constant field); rewrite the shard with write_shard")


def _read_member(zf: zipfile.ZipFile, member: str) -> np.ndarray:
    """One .npy member, after checking that its header's shape fits the bytes the member holds
    (a header claiming a petabyte is refused before anything is allocated)."""
    info = zf.getinfo(member)
    with zf.open(info) as f:
        version = np.lib.format.read_magic(f)
        if version not in ((1, 0), (2, 0)):
            raise ValueError(f"unsupported .npy version {version}")
        read = (np.lib.format.read_array_header_1_0 if version == (1, 0)
                else np.lib.format.read_array_header_2_0)
        shape, _, dtype = read(f)
        header = f.tell()
    if dtype.hasobject:
        raise ValueError("object arrays (pickles) are never read")
    claimed = math.prod(shape) * dtype.itemsize
    if claimed != info.file_size - header:
        raise ValueError(f"header claims shape {list(shape)} ({claimed} bytes), the member holds "
                         f"{info.file_size - header}")
    with zf.open(info) as f:
        return np.lib.format.read_array(f, allow_pickle=False)


def _shard_index(path: Path) -> tuple[zipfile.ZipFile, list[dict[str, str]]]:
    """Open a shard and group its members by trajectory: [{field: member name}, ...]."""
    size = _regular_size(path, "a shard")
    try:
        zf = zipfile.ZipFile(path)
    except (zipfile.BadZipFile, OSError) as e:
        raise DatasetError(f"{path}: truncated or corrupt shard ({e})") from e
    groups: dict[int, dict[str, str]] = {}
    for member in zf.namelist():
        m = _KEY.match(member)
        if not m:
            zf.close()
            raise DatasetError(f"{path}: unexpected member {member!r} (want 'KKKK.field.npy')")
        groups.setdefault(int(m.group(1)), {})[m.group(2)] = member
    try:
        _check_member_sizes(path, zf, size)
    except DatasetError:
        zf.close()
        raise
    if sorted(groups) != list(range(len(groups))):
        zf.close()
        raise DatasetError(
            f"{path}: trajectory numbers {sorted(groups)} are not 0..{len(groups)}-1"
        )
    return zf, [groups[k] for k in range(len(groups))]


class Split:
    """The trajectories of one split: `len(s)`, `s[i]`, `iter(s)`; shards are opened lazily.

    At most two shards are open at a time (LRU); every returned trajectory is validated.
    """

    def __init__(self, root: Path, name: str, meta: Mapping[str, Any]):
        self.name = name
        self.meta = meta
        info = meta["splits"][name]
        self.paths = [
            shard_path(root, name, i, info["num_shards"]) for i in range(info["num_shards"])
        ]
        self._members: list[list[dict[str, str]]] = []
        self._open: OrderedDict[int, zipfile.ZipFile] = OrderedDict()
        self._lock = threading.Lock()
        for i, path in enumerate(self.paths):
            zf, members = _shard_index(path)
            self._members.append(members)
            self._remember(i, zf)
        self._offsets = np.cumsum([0] + [len(m) for m in self._members])
        if self._offsets[-1] != info["num_trajectories"]:
            self.close()
            raise DatasetError(
                f"{root / META_NAME}: split '{name}': meta says num_trajectories "
                f"{info['num_trajectories']}, its {len(self.paths)} shards hold "
                f"{int(self._offsets[-1])}"
            )

    def _remember(self, i: int, zf: zipfile.ZipFile) -> None:
        self._open[i] = zf
        self._open.move_to_end(i)
        while len(self._open) > _SHARD_CACHE:
            self._open.popitem(last=False)[1].close()

    def _zip(self, i: int) -> zipfile.ZipFile:
        if i in self._open:
            self._open.move_to_end(i)
        else:
            self._remember(i, _shard_index(self.paths[i])[0])
        return self._open[i]

    def __len__(self) -> int:
        return int(self._offsets[-1])

    def __getitem__(self, i: int) -> dict[str, np.ndarray]:
        n = len(self)
        if not -n <= i < n:
            raise IndexError(f"split '{self.name}' has {n} trajectories, asked for {i}")
        i %= n
        shard = int(np.searchsorted(self._offsets, i, side="right")) - 1
        k = i - int(self._offsets[shard])
        path = self.paths[shard]
        where = f"{path}: trajectory {k}"
        members = self._members[shard][k]
        fields = self.meta["fields"]
        for name in sorted(set(fields) ^ set(members)):
            problem = (
                "missing (declared in meta.json)"
                if name in fields
                else "not declared in meta.json fields"
            )
            raise _fail(where, name, problem)
        traj = {}
        with self._lock:
            zf = self._zip(shard)
            for name, member in members.items():
                try:
                    traj[name] = _read_member(zf, member)
                except _CORRUPT as e:
                    raise _fail(where, name, f"corrupt data ({e})") from None
        return validate_trajectory(traj, where, self.meta["element_types"])

    def __iter__(self) -> Iterator[dict[str, np.ndarray]]:
        for i in range(len(self)):
            yield self[i]

    def close(self) -> None:
        """Close the open shard files (reopened on the next access)."""
        with self._lock:
            while self._open:
                self._open.popitem()[1].close()


class Dataset:
    """A dataset folder: `Dataset(root)` reads and validates meta.json and checks shard files.

    `ds.split(name)` -> `Split` (cached), `ds.splits` split names, `ds.fields` stored field names
    (`"stress" in ds.fields` tells whether stress exists), `ds.meta` the validated meta dict.
    """

    def __init__(self, root: str | os.PathLike):
        self.root = Path(root)
        path = self.root / META_NAME
        if _regular_size(path, "meta.json") > MAX_META_BYTES:
            raise DatasetError(f"{path}: larger than {MAX_META_BYTES >> 20} MiB; not a meta.json")
        try:
            text = path.read_bytes().decode()
        except OSError as e:
            raise DatasetError(f"{path}: cannot read meta.json ({e.strerror})") from None
        except UnicodeDecodeError as e:
            raise DatasetError(f"{path}: not UTF-8 text (byte {e.start})") from None
        try:
            raw = json.loads(text)
        except json.JSONDecodeError as e:
            raise DatasetError(f"{path}: truncated or corrupt JSON ({e})") from None
        except RecursionError:
            raise DatasetError(f"{path}: JSON nested too deeply") from None
        self.meta = validate_meta(raw, str(path))
        for name, info in self.meta["splits"].items():
            have = {p.name for p in self.root.glob(f"{name}-*-of-*.npz")}
            # never more names than files on disk: meta.json may claim 10**9 shards
            count = min(info["num_shards"], len(have) + 1)
            want = {shard_path(self.root, name, i, info["num_shards"]).name
                    for i in range(count)}
            if want != have or count != info["num_shards"]:
                missing, extra = sorted(want - have), sorted(have - want)
                more = lambda names: names[:3] + (["..."] if len(names) > 3 else [])  # noqa: E731
                raise DatasetError(
                    f"{path}: split '{name}': meta says {info['num_shards']} shards;"
                    f" missing {more(missing)}, unexpected {more(extra)}"
                )
        self._splits: dict[str, Split] = {}

    def fingerprint(self) -> str:
        """SHA-256 over meta.json and each shard's member names, sizes and CRC-32s (from the zip
        directories, no data read): the same for a moved or copied folder, different when any
        stored array differs."""
        h = hashlib.sha256(json.dumps(self.meta, sort_keys=True).encode())
        for name, info in self.meta["splits"].items():
            for i in range(info["num_shards"]):
                path = shard_path(self.root, name, i, info["num_shards"])
                zf = _shard_index(path)[0]
                members = sorted((m.filename, m.file_size, m.CRC) for m in zf.infolist())
                zf.close()
                h.update(json.dumps([path.name, members]).encode())
        return h.hexdigest()

    @property
    def splits(self) -> tuple[str, ...]:
        return tuple(self.meta["splits"])

    @property
    def fields(self) -> tuple[str, ...]:
        return tuple(f for f in FIELDS if f in self.meta["fields"])

    @property
    def dt(self) -> float:
        return float(self.meta["dt"])

    def split(self, name: str) -> Split:
        if name not in self.meta["splits"]:
            raise DatasetError(f"{self.root / META_NAME}: no split '{name}'; have {self.splits}")
        if name not in self._splits:
            self._splits[name] = Split(self.root, name, self.meta)
        return self._splits[name]

    def close(self) -> None:
        for s in self._splits.values():
            s.close()

    def __enter__(self) -> Dataset:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
