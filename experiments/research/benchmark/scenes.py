"""Synthetic scenes at the sizes of the paper's datasets, and what a model gets from one.

Each is built from `maven_jax.meshgen` boxes; its kinematic bodies move a little every step so
the contact search does real work. `SCENES` maps a dataset family to its builder (argument: the
number of frames)."""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import jax
import numpy as np

from experiments import input_pipeline as ip
from experiments.configs import get_config
from maven_jax import meshgen
from maven_jax import scene as scene_lib
from maven_jax.data import NodeType
from maven_jax.mesh import boundary_facets
from maven_jax.simulator import DataSpec, Simulator
from maven_jax.xla import jit


class BenchScene(NamedTuple):
    """A synthetic trajectory at a dataset's size: rest mesh, T frames, dataset family."""

    name: str  # "mbd" | "dp" | "cg" (dataset family: radii, fields, FEM scene)
    traj: dict  # design.md trajectory dict (numpy)
    description: str


def _surface_grid(nu: int, nv: int, point: Callable[[np.ndarray, np.ndarray], np.ndarray]):
    """Quad surface of (nu+1) x (nv+1) vertices at point(u, v) for u, v in [0, 1]."""
    u, v = np.meshgrid(np.linspace(0, 1, nu + 1), np.linspace(0, 1, nv + 1), indexing="ij")
    pts = point(u.ravel(), v.ravel())
    pid = lambda i, j: i * (nv + 1) + j
    i, j = np.meshgrid(np.arange(nu), np.arange(nv), indexing="ij")
    i, j = i.ravel(), j.ravel()
    quads = np.stack([pid(i, j), pid(i + 1, j), pid(i + 1, j + 1), pid(i, j + 1)], -1)
    return pts, quads


def _assemble(parts, steps: int, motion: Callable[[np.ndarray, int], np.ndarray], fields,
              name: str, description: str, seed: int = 0) -> BenchScene:
    """Join deformable and kinematic parts into one trajectory dict.

    parts: list of (points, node_type [P], cells_tet | None, cells_hex | None, facets | None).
    Deformable vertices get a small smooth random motion, kinematic ones `motion(rest, t)`.
    """
    rng = np.random.default_rng(seed)
    pos, types, tets, hexes, facets, offset = [], [], [], [], [], 0
    for pts, nt, ct, ch, fo in parts:
        pos.append(pts)
        types.append(nt)
        if ct is not None:
            tets.append(ct + offset)
        if ch is not None:
            hexes.append(ch + offset)
        if fo is not None:
            facets.append(np.where(fo >= 0, fo + offset, -1))
        offset += len(pts)
    mesh_pos = np.concatenate(pos).astype(np.float32)
    node_type = np.concatenate(types).astype(np.int32)
    kinematic = node_type != NodeType.NORMAL
    scale = np.ptp(mesh_pos, axis=0).max()
    drift = 1e-4 * scale * rng.standard_normal((steps, *mesh_pos.shape)).cumsum(0)
    world = mesh_pos + drift
    world[:, kinematic] = np.stack([motion(mesh_pos, t) for t in range(steps)])[:, kinematic]
    traj = {
        "mesh_pos": mesh_pos,
        "world_pos": world.astype(np.float32),
        "node_type": node_type,
        "cells_tet": np.concatenate(tets or [np.zeros((0, 4))]).astype(np.int32),
        "cells_hex": np.concatenate(hexes or [np.zeros((0, 8))]).astype(np.int32),
        "obstacle_facets": (np.concatenate([np.pad(f, ((0, 0), (0, 4 - f.shape[1])),
                                                   constant_values=-1) for f in facets])
                            .astype(np.int32)),
    }
    for f in fields:
        traj[f] = np.abs(rng.standard_normal((steps, len(mesh_pos), 1))).astype(np.float32)
    return BenchScene(name, traj, description)


def mbd_scene(steps: int = 8, cells=(2, 4, 40), size=(2.0, 12.0, 200.0)) -> BenchScene:
    """MBD size by default: a 2x12x200 mm bar of 1x3x5 mm hexes (3x5x41 = 615 vertices, 320
    hexes), the z = 0 end clamped, over a (nz+1) x (ny+1) = 205-vertex quad die surface 0.1 below
    it, curved away from the bar (r_F = 0.3 finds pairs near its apex only) and moving toward it.
    Smaller `cells`/`size` give the same scene in miniature (tests)."""
    nx, ny, nz = cells
    length = size[2]
    bar, hexes = meshgen.hex_box(cells, size)
    bar_type = np.where(bar[:, 2] == 0.0, NodeType.HANDLE, NodeType.NORMAL)
    die, quads = _surface_grid(nz, ny, lambda u, v: np.stack(
        [-0.1 - 0.2 * ((u - 0.5) / 0.1) ** 2, size[1] * v, length * u], -1))
    quads = quads[:, ::-1]  # outward normal toward the bar (+x)
    motion = lambda rest, t: rest + t * np.array([0.005, 0.0, 0.0])
    parts = [(bar, bar_type, None, hexes, None),
             (die, np.full(len(die), NodeType.OBSTACLE), None, None, quads)]
    return _assemble(parts, steps, motion, ("stress", "peeq"), "mbd",
                     f"hex bar {nx + 1}x{ny + 1}x{nz + 1} vertices / {nx * ny * nz} hex8 + "
                     f"{len(die)}-vertex quad die")


def dp_scene(steps: int = 8) -> BenchScene:
    """DP size: a 12x12x5 Kuhn-tet plate (1014 vertices, 4320 tets), one edge clamped, pressed
    by a 4x4x2-vertex triangulated box actuator 0.005 above it (r_F = 0.01)."""
    plate, tets = meshgen.tet_box((12, 12, 5), (0.5, 0.5, 0.1))
    plate_type = np.where(plate[:, 0] == 0.0, NodeType.HANDLE, NodeType.NORMAL)
    act, act_tets = meshgen.tet_box((3, 3, 1), (0.06, 0.06, 0.03), (0.22, 0.22, 0.105))
    tris = boundary_facets(act_tets, None)[:, :3]
    step = np.array([0.0, 0.0, -0.0002])
    motion = lambda rest, t: rest + t * step
    parts = [(plate, plate_type, tets, None, None),
             (act, np.full(len(act), NodeType.OBSTACLE), None, None, tris)]
    return _assemble(parts, steps, motion, ("stress",), "dp",
                     "tet plate 13x13x6 vertices / 4320 tet4 + 32-vertex triangle actuator")


def _cone_shell(n_theta: int, n_z: int, r_bottom=0.8, r_top=0.5, height=1.0, thickness=0.1):
    """Hollow truncated cone of Kuhn tets: a (n_theta, 2, n_z) box wrapped around the axis."""
    pts, tets = meshgen.tet_box((n_theta, 2, n_z), (1.0, 1.0, 1.0))
    idx = np.rint(pts * [n_theta, 2, n_z]).astype(int)
    keep = idx[:, 0] < n_theta
    wrapped = np.where(idx[:, 0] == n_theta, 0, idx[:, 0])
    key = wrapped + n_theta * (idx[:, 1] + 3 * idx[:, 2])
    new_id = -np.ones(key.max() + 1, int)
    new_id[key[keep]] = np.arange(keep.sum())
    theta = 2 * np.pi * pts[keep, 0]
    z = height * pts[keep, 2]
    r = r_bottom + (r_top - r_bottom) * z / height + thickness * pts[keep, 1]
    xyz = np.stack([r * np.cos(theta), r * np.sin(theta), z], -1)
    cells = new_id[key[tets]]
    x = xyz[cells]
    vol = np.einsum("ni,ni->n", x[:, 1] - x[:, 0],
                    np.cross(x[:, 2] - x[:, 0], x[:, 3] - x[:, 0]))
    cells[vol < 0] = cells[vol < 0][:, [0, 2, 1, 3]]
    return xyz, cells


def cg_scene(steps: int = 8) -> BenchScene:
    """CG size: a hollow tet cone (24 x 3 x 19 = 1368 vertices, 5184 tets) gripped by two
    4x4-vertex quad jaws 0.02 from its widest section (r_F = 0.05), moving toward each other."""
    cone, tets = _cone_shell(24, 18)
    jaws = []
    for sign in (1.0, -1.0):
        pts, quads = _surface_grid(3, 3, lambda u, v, s=sign: np.stack(
            [np.full_like(u, s * 0.92), 0.3 * (u - 0.5), 0.3 * v], -1))
        jaws.append((pts, np.full(len(pts), NodeType.OBSTACLE), None, None,
                     quads if sign < 0 else quads[:, ::-1]))
    motion = lambda rest, t: rest - 0.0005 * t * np.sign(rest[:, :1]) * [1.0, 0.0, 0.0]
    parts = [(cone, np.full(len(cone), NodeType.NORMAL), tets, None, None), *jaws]
    return _assemble(parts, steps, motion, (), "cg",
                     "hollow tet cone 24x3x19 vertices / 5184 tet4 + two 16-vertex quad jaws")


SCENES = {"mbd": mbd_scene, "dp": dp_scene, "cg": cg_scene}


def data_spec(family: str) -> DataSpec:
    """The dataset family's DataSpec (paper Table 4) from its config, by the input pipeline's
    one builder."""
    return ip.data_spec(get_config(family))


def episode(bench: BenchScene, spec: DataSpec, hierarchy: str | None = None) -> ip.Episode:
    """The scene's trajectory padded to its own bucket, as the input pipeline does (with the
    model's `Model.hierarchy`)."""
    traj = bench.traj
    scene = scene_lib.scene_from_trajectory(traj, hierarchy=hierarchy)
    v = scene.bucket.vertices
    frames = traj["world_pos"].shape[0]
    fields = (np.concatenate([traj[f] for f in spec.fields], -1) if spec.fields
              else np.zeros((frames, traj["mesh_pos"].shape[0], 0), np.float32))
    return ip.Episode(scene, scene_lib.pad_vertices(traj["world_pos"], v, 1),
                      scene_lib.pad_vertices(fields, v, 1), traj["mesh_pos"].shape[0])


def fitted_episode(sim: Simulator, bench: BenchScene) -> ip.Episode:
    """`episode` for `sim`'s model with the pair slots sized from the data, as training sizes
    them (`input_pipeline.fit_capacity`)."""
    ep = episode(bench, sim.spec, sim.model.hierarchy)
    return ip.with_capacity([ep], ip.fit_capacity([ep], sim, progress=False))[0]


def init_variables(sim: Simulator, ep: ip.Episode, seed: int = 0) -> dict:
    """Parameters and normalisers after one statistics update on frame 1 (realistic scales)."""

    def init(rng, scene, sample):
        k_init, k_norm = jax.random.split(rng)
        variables = sim.init(k_init, scene, sample)
        norm = sim.update_normalizers(variables["norm"], scene, sample, k_norm)
        return {"params": variables["params"], "norm": norm}

    return jit(init)(jax.random.PRNGKey(seed), ep.scene, ip.sample_at(ep, 1))
