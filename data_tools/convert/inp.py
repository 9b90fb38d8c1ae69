"""Abaqus input decks (`.inp`) read into scene arrays, without meshio's Abaqus reader.

What is legal Abaqus and handled here: `**` comment lines anywhere (also inside data blocks),
`*INCLUDE, INPUT=file` (resolved relative to the including file), data lines continued by a
trailing comma, `*PART`/`*END PART` with `*ASSEMBLY` and `*INSTANCE, NAME=I, PART=P` (a part
instanced several times gives several bodies; the instance's optional data lines are a
translation, then a rotation `ax, ay, az, bx, by, bz, angle`: about the axis from point a to
point b by `angle` degrees, applied after the translation), `*NODE[, NSET=]`, `*ELEMENT, TYPE=,
[ELSET=]`, `*NSET`/`*ELSET` with `GENERATE`, `INSTANCE=`, set names as members, and
`*NSET, ELSET=`. Every other keyword is skipped with its data lines. Vertices are keyed by label
(`"12"`) in a flat deck and by `"INSTANCE.12"` in an assembly (assembly-level nodes, such as
rigid-body reference points, by label); part sets become `INSTANCE.SET`. Every problem raises
one line naming the file, the line and the keyword.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator, Mapping
from pathlib import Path
from typing import Any, NamedTuple

import meshio
import numpy as np

from data_tools.convert.common import ConvertError
from maven_jax.io import mesh_arrays

# Abaqus element type -> meshio cell type, for the types the dataset holds (tet4, hex8) and
# surface elements that may carry a kinematic body; line and point elements are ignored.
_VOLUME = {**{t: "tetra" for t in ("C3D4", "C3D4H", "C3D4T")},
           **{t: "hexahedron" for t in ("C3D8", "C3D8R", "C3D8I", "C3D8H", "C3D8RH", "C3D8IH",
                                        "C3D8T", "C3D8RT", "C3D8HT", "SC8R")}}
_SURFACE = {**{t: "triangle" for t in ("R3D3", "S3", "S3R", "S3RS", "STRI3", "M3D3", "SFM3D3",
                                       "CPS3", "CPE3")},
            **{t: "quad" for t in ("R3D4", "S4", "S4R", "S4RS", "S4R5", "M3D4", "M3D4R",
                                   "SFM3D4", "SFM3D4R", "CPS4", "CPS4R", "CPE4", "CPE4R")}}
# keywords that create or move nodes or elements; refused rather than silently ignored
_GENERATORS = {"*NGEN", "*NFILL", "*NCOPY", "*NMAP", "*ELGEN", "*ELCOPY"}
_IGNORED_PREFIXES = ("B3", "T3D", "T2D", "B2", "MASS", "ROTARYI", "SPRING", "DASHPOT", "CONN")


class Line(NamedTuple):
    """A non-comment line of a deck: file, 1-based line number, text."""

    file: Path
    number: int
    text: str


class Deck(NamedTuple):
    """A deck as scene arrays (`maven_jax.io.read_mesh` layout) and the key of every vertex."""

    mesh: dict[str, Any]
    keys: list[str]
    instances: list[str]


def _where(deck: Path, line: Line, keyword: str) -> str:
    inside = "" if line.file == deck else f" (in {line.file.name}, included)"
    return f"{deck}: line {line.number}{inside}: {keyword}"


def _lines(path: Path, deck: Path, stack: tuple[Path, ...] = ()) -> Iterator[Line]:
    """Non-blank, non-comment lines of `path`, `*INCLUDE`s expanded in place."""
    try:
        text = path.read_text(errors="replace").splitlines()
    except OSError as e:
        raise ConvertError(f"{deck}: cannot read {path} ({e.strerror})") from None
    for number, raw in enumerate(text, 1):
        s = raw.strip()
        if not s or s.startswith("**"):
            continue
        line = Line(path, number, s)
        if s.upper().startswith("*INCLUDE"):
            params = keyword_params(s)[1]
            name = params.get("INPUT", "").strip("'\"")
            target = (path.parent / name).resolve()
            if not name or not target.is_file():
                raise ConvertError(f"{_where(deck, line, '*INCLUDE')}: file {name!r} not found "
                                   f"(relative to {path.parent})")
            if target in stack:
                raise ConvertError(f"{_where(deck, line, '*INCLUDE')}: {name} includes itself")
            yield from _lines(target, deck, (*stack, target))
            continue
        yield line


def keyword_params(text: str) -> tuple[str, dict[str, str]]:
    """`*Element, type=C3D8, elset=A` -> ("*ELEMENT", {"TYPE": "C3D8", "ELSET": "A"})."""
    parts = [p.strip() for p in text.split(",")]
    params = {}
    for p in parts[1:]:
        if p:
            key, _, value = p.partition("=")
            params[key.strip().upper()] = value.strip()
    return " ".join(parts[0].upper().split()), params


class _Set(NamedTuple):
    """One `*NSET`/`*ELSET` block as written: kind, name, INSTANCE=, GENERATE, NSET's ELSET=."""

    kind: str
    name: str
    instance: str | None
    generate: bool
    elset: str | None
    line: Line
    members: list


class _Block(NamedTuple):
    """One `*ELEMENT` block: Abaqus type, keyword line, element labels, node labels per row."""

    etype: str
    line: Line
    labels: list[int]
    nodes: list[list[int]]


class _Scope:
    """Nodes, element blocks and sets of one part, or of the model (flat deck / assembly)."""

    def __init__(self):
        self.nodes: dict[int, np.ndarray] = {}
        self.blocks: list[_Block] = []
        self.sets: list[_Set] = []


class _Instance(NamedTuple):
    name: str
    part: str
    line: Line
    data: list[Line]


def _numbers(deck: Path, line: Line, keyword: str, count: int = 0, text: str | None = None
             ) -> list[float]:
    fields = [f.strip() for f in (line.text if text is None else text).split(",") if f.strip()]
    try:
        values = [float(f) for f in fields]
    except ValueError:
        raise ConvertError(f"{_where(deck, line, keyword)}: not a number in {line.text!r}"
                           ) from None
    if len(values) < count:
        raise ConvertError(f"{_where(deck, line, keyword)}: expected {count} values, got "
                           f"{len(values)} in {line.text!r}")
    return values


def _labels(deck: Path, line: Line, keyword: str, values: list[float]) -> list[int]:
    if any(v != int(v) for v in values):
        raise ConvertError(f"{_where(deck, line, keyword)}: label not an integer in "
                           f"{line.text!r}")
    return [int(v) for v in values]


def _members(deck: Path, line: Line, keyword: str, generate: bool) -> list[int | str]:
    """Labels (ints) and set or qualified names (strings) of one set data line."""
    if generate:
        start, stop, *step = _labels(deck, line, keyword, _numbers(deck, line, keyword, 2))
        return list(range(start, stop + 1, step[0] if step else 1))
    fields = [f.strip() for f in line.text.split(",") if f.strip()]
    return [int(f) if f.lstrip("-").isdigit() else f for f in fields]


def _parse(deck: Path) -> tuple[dict[str | None, _Scope], list[_Instance], list[_Set]]:
    """Scopes by part name (None: the model), instances in order, and assembly-level sets."""
    scopes: dict[str | None, _Scope] = {None: _Scope()}
    instances: list[_Instance] = []
    assembly_sets: list[_Set] = []
    scope, keyword, params = scopes[None], "", {}
    in_assembly, in_instance, block, current, pending = False, False, None, None, None
    for line in _lines(deck, deck):
        if line.text.startswith("*"):
            if pending is not None:
                raise ConvertError(f"{_where(deck, pending[0], keyword)}: data line ends with "
                                   f"',' but the next line is a keyword")
            keyword, params = keyword_params(line.text)
            block = current = None
            if in_instance and keyword in ("*NODE", "*ELEMENT", "*NSET", "*ELSET"):
                raise ConvertError(f"{_where(deck, line, keyword)}: inside *INSTANCE "
                                   f"{instances[-1].name}: instances defining their own nodes, "
                                   f"elements or sets are not supported (define them in the part)")
            if keyword in _GENERATORS or (keyword in ("*NODE", "*ELEMENT") and (
                    "INPUT" in params or params.get("SYSTEM", "R").upper() != "R")):
                why = ("generates or moves nodes/elements" if keyword in _GENERATORS
                       else "INPUT= or a non-rectangular SYSTEM=")
                raise ConvertError(f"{_where(deck, line, keyword)}: not supported ({why}); "
                                   f"write the nodes and elements out explicitly")
            if keyword == "*PART":
                name = params.get("NAME", "")
                if name.upper() in {str(k).upper() for k in scopes}:
                    raise ConvertError(f"{_where(deck, line, keyword)}: part {name} defined "
                                       f"twice")
                scope = scopes[name] = _Scope()
            elif keyword in ("*END PART", "*END INSTANCE"):
                scope, in_instance = scopes[None], False
            elif keyword in ("*ASSEMBLY", "*END ASSEMBLY"):
                in_assembly = keyword == "*ASSEMBLY"
            elif keyword == "*INSTANCE":
                if "PART" not in params:
                    raise ConvertError(f"{_where(deck, line, keyword)}: instance "
                                       f"{params.get('NAME', '?')} has no PART= (instances "
                                       f"defining their own nodes are not supported)")
                instances.append(_Instance(params.get("NAME", ""), params["PART"], line, []))
                in_instance = True
            elif keyword == "*ELEMENT":
                etype = params.get("TYPE", "").upper()
                if etype in _VOLUME or etype in _SURFACE:
                    block = _Block(etype, line, [], [])
                    scope.blocks.append(block)
                elif not etype.startswith(_IGNORED_PREFIXES):
                    raise ConvertError(f"{_where(deck, line, keyword)}: element type "
                                       f"{etype or '(none)'} not supported (tet4 C3D4*, hex8 "
                                       f"C3D8*, triangle/quad surfaces such as R3D3, R3D4, S3, "
                                       f"S4R; line and point elements are skipped)")
                if params.get("ELSET") and block is not None:
                    scope.sets.append(_Set("ELSET", params["ELSET"], None, False, None, line,
                                           [(line, [("block", block)])]))
            elif keyword in ("*NSET", "*ELSET"):
                kind = keyword[1:]
                if not params.get(kind):
                    raise ConvertError(f"{_where(deck, line, keyword)}: no {kind}= name")
                current = _Set(kind, params[kind], params.get("INSTANCE"), "GENERATE" in params,
                               params.get("ELSET") if kind == "NSET" else None, line, [])
                (assembly_sets if in_assembly else scope.sets).append(current)
            continue
        if keyword == "*INSTANCE":
            instances[-1].data.append(line)
        elif keyword == "*NODE":
            label, *xyz = _numbers(deck, line, keyword, 3)
            label = _labels(deck, line, keyword, [label])[0]
            if label in scope.nodes:
                raise ConvertError(f"{_where(deck, line, keyword)}: node {label} defined twice")
            scope.nodes[label] = np.array((xyz + [0.0, 0.0])[:3], np.float64)
            if params.get("NSET"):
                scope.sets.append(_Set("NSET", params["NSET"], None, False, None, line,
                                       [(line, [label])]))
        elif keyword == "*ELEMENT" and block is not None:
            text = (pending[1] if pending else "") + line.text
            if text.rstrip().endswith(","):
                pending = (pending[0] if pending else line, text)
                continue
            first = pending[0] if pending else line
            pending = None
            values = _labels(deck, first, keyword, _numbers(deck, first, keyword, 2, text))
            block.labels.append(values[0])
            block.nodes.append(values[1:])
        elif current is not None:
            current.members.append((line, _members(deck, line, keyword, current.generate)))
    return scopes, instances, assembly_sets


_CORNERS = {"tetra": 4, "hexahedron": 8, "triangle": 3, "quad": 4}


class _Placed(NamedTuple):
    """A scope placed in the model: its vertex and element indices and its sets by name."""

    nodes: dict[int, int]
    elements: dict[int, tuple[int, int]]
    nsets: dict[str, list[int]]
    elsets: dict[str, list[tuple[int, int]]]


class _Builder:
    """Collects placed scopes into points, cell blocks and named sets."""

    def __init__(self, deck: Path):
        self.deck = deck
        self.points: list[np.ndarray] = []
        self.keys: list[str] = []
        self.blocks: list[tuple[str, np.ndarray]] = []
        self.point_sets: dict[str, list[int]] = {}
        self.cell_sets: dict[str, list[tuple[int, int]]] = {}

    def place(self, scope: _Scope, prefix: str, transform) -> _Placed:
        labels = list(scope.nodes)
        xyz = np.array([scope.nodes[n] for n in labels], np.float64).reshape(-1, 3)
        base = len(self.keys)
        self.points.append(transform(xyz))
        self.keys.extend(f"{prefix}{n}" for n in labels)
        nodes = {n: base + i for i, n in enumerate(labels)}
        elements: dict[int, tuple[int, int]] = {}
        for b in scope.blocks:
            cell_type = _VOLUME.get(b.etype) or _SURFACE[b.etype]
            rows = []
            for label, corners in zip(b.labels, b.nodes):
                where = _where(self.deck, b.line, "*ELEMENT")
                if len(corners) != _CORNERS[cell_type]:
                    raise ConvertError(f"{where}: element {label}: {len(corners)} nodes, type "
                                       f"{b.etype} has {_CORNERS[cell_type]}")
                missing = [n for n in corners if n not in nodes]
                if missing:
                    raise ConvertError(f"{where}: element {label}: node {missing[0]} is not "
                                       f"defined{' in ' + prefix[:-1] if prefix else ''}")
                if label in elements:
                    raise ConvertError(f"{where}: element {label} defined twice")
                elements[label] = (len(self.blocks), len(rows))
                rows.append([nodes[n] for n in corners])
            self.blocks.append((cell_type, np.array(rows, np.int64).reshape(
                -1, _CORNERS[cell_type])))
        placed = _Placed(nodes, elements, {}, {})
        self.add_sets(scope.sets, placed, prefix, {})
        return placed

    def add_sets(self, sets: list[_Set], own: _Placed, prefix: str,
                 instances: Mapping[str, _Placed]) -> None:
        """Resolve set blocks against `own` (labels, earlier sets) or `INSTANCE.` names."""
        for st in sets:
            scope = own
            if st.instance is not None:
                scope = instances.get(st.instance.upper())
                if scope is None:
                    raise ConvertError(f"{_where(self.deck, st.line, '*' + st.kind)}: instance "
                                       f"{st.instance} is not defined")
            items = self._members(st, scope, instances)
            table = own.nsets if st.kind == "NSET" else own.elsets
            table.setdefault(st.name.upper(), []).extend(items)
            target = self.point_sets if st.kind == "NSET" else self.cell_sets
            target.setdefault(prefix + st.name, []).extend(items)

    def _members(self, st: _Set, scope: _Placed, instances: Mapping[str, _Placed]) -> list:
        where = _where(self.deck, st.line, "*" + st.kind)
        items: list = []
        if st.elset is not None:  # *NSET, ELSET=: the nodes of those elements
            for name in (n.strip() for n in st.elset.split(",")):
                rows = scope.elsets.get(name.upper())
                if rows is None:
                    raise ConvertError(f"{where}: elset {name} is not defined")
                items.extend(int(v) for b, r in rows for v in self.blocks[b][1][r])
        for line, members in st.members:
            for m in members:
                items.extend(self._member(m, st, scope, instances, _where(
                    self.deck, line, "*" + st.kind)))
        return items

    def _member(self, m, st: _Set, scope: _Placed, instances: Mapping[str, _Placed],
                where: str) -> list:
        node = st.kind == "NSET"
        if isinstance(m, tuple):  # ("block", _Block): all elements of an *ELEMENT, ELSET= block
            return [scope.elements[label] for label in m[1].labels]
        if isinstance(m, str) and "." in m and st.instance is None:
            inst, _, rest = m.rpartition(".")
            if inst.upper() not in instances:
                raise ConvertError(f"{where}: {m}: instance {inst} is not defined")
            scope = instances[inst.upper()]
            m = int(rest) if rest.lstrip("-").isdigit() else rest
        if isinstance(m, int):
            table = scope.nodes if node else scope.elements
            if m not in table:
                raise ConvertError(f"{where}: {'node' if node else 'element'} {m} is not "
                                   f"defined")
            return [table[m]]
        named = (scope.nsets if node else scope.elsets).get(m.upper())
        if named is None:
            raise ConvertError(f"{where}: {'node' if node else 'element'} set {m} is not "
                               f"defined (before this line)")
        return list(named)


def _transform(inst: _Instance, deck: Path):
    """x -> rotation(x + translation): Abaqus applies the translation first."""
    if len(inst.data) > 2:
        raise ConvertError(f"{_where(deck, inst.line, '*INSTANCE')}: instance {inst.name}: "
                           f"more than two data lines (translation, rotation)")
    shift = np.zeros(3)
    if inst.data:
        shift = np.array((_numbers(deck, inst.data[0], "*INSTANCE") + [0.0] * 3)[:3])
    if len(inst.data) < 2:
        return lambda x: x + shift
    r = _numbers(deck, inst.data[1], "*INSTANCE", 7)
    a, b = np.array(r[:3]), np.array(r[3:6])
    if np.allclose(a, b):
        raise ConvertError(f"{_where(deck, inst.data[1], '*INSTANCE')}: instance {inst.name}: "
                           f"rotation axis points a and b coincide")
    k = (b - a) / np.linalg.norm(b - a)
    c, s = np.cos(np.radians(r[6])), np.sin(np.radians(r[6]))
    cross = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    rot = c * np.eye(3) + s * cross + (1 - c) * np.outer(k, k)
    return lambda x: a + (x + shift - a) @ rot.T


def read_deck(path: str | Path) -> Deck:
    """Read an Abaqus deck (flat, or parts + assembly) into scene arrays and vertex keys."""
    deck = Path(path)
    if not deck.is_file():
        raise ConvertError(f"{deck}: source: not found")
    scopes, instances, assembly_sets = _parse(deck)
    parts = {str(k).upper(): v for k, v in scopes.items() if k is not None}
    build = _Builder(deck)
    placed: dict[str, _Placed] = {}
    if parts and not instances:
        names = ", ".join(str(k) for k in scopes if k is not None)
        raise ConvertError(f"{deck}: *INSTANCE: the deck defines parts ({names}) but no "
                           f"instance of them in an *ASSEMBLY")
    for inst in instances:
        where = _where(deck, inst.line, "*INSTANCE")
        if inst.name.upper() in placed:
            raise ConvertError(f"{where}: instance {inst.name} defined twice")
        part = parts.get(inst.part.upper())
        if part is None:
            raise ConvertError(f"{where}: instance {inst.name}: part {inst.part} is not defined")
        placed[inst.name.upper()] = build.place(part, f"{inst.name}.", _transform(inst, deck))
    model = build.place(scopes[None], "", lambda x: x)
    build.add_sets(assembly_sets, model, "", placed)
    if not build.keys:
        raise ConvertError(f"{deck}: *NODE: no nodes defined")
    cells = [(t, rows) for t, rows in build.blocks]
    cell_sets = {}
    for name, items in build.cell_sets.items():
        per_block = [[] for _ in cells]
        for b, r in items:
            per_block[b].append(r)
        cell_sets[name] = [np.unique(np.array(rows, np.int64)) for rows in per_block]
    mesh = meshio.Mesh(np.concatenate(build.points), cells,
                       point_sets={k: np.unique(np.array(v, np.int64))
                                   for k, v in build.point_sets.items()},
                       cell_sets=cell_sets)
    return Deck(mesh_arrays(mesh, str(deck)), build.keys, [i.name for i in instances])


def flat_deck(points: np.ndarray, cells: np.ndarray, element: str, elset: str,
              sets: Mapping[str, np.ndarray], heading: str,
              number: Callable[[float], str] = lambda x: f"{x:.6f}") -> str:
    """A flat Abaqus deck that `read_deck` reads back: *HEADING, *NODE (each coordinate written
    by `number`), one *ELEMENT block of `element` cells in ELSET `elset`, one *NSET per set, 16
    labels a line; labels are 1-based (vertex i is label i + 1)."""
    lines = ["*HEADING", heading, "*NODE"]
    lines += [f"{i + 1}, " + ", ".join(number(float(c)) for c in p) for i, p in enumerate(points)]
    lines.append(f"*ELEMENT, TYPE={element}, ELSET={elset}")
    lines += [f"{i + 1}, " + ", ".join(str(v + 1) for v in c) for i, c in enumerate(cells)]
    for name, ids in sets.items():
        lines.append(f"*NSET, NSET={name}")
        labels = [str(v + 1) for v in ids]
        lines += [", ".join(labels[k:k + 16]) for k in range(0, len(labels), 16)]
    return "\n".join(lines) + "\n"
