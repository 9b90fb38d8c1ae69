"""What every scene family shares: the scene description and its simulation to a trajectory."""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import numpy as np

from data_tools.fem.solver import Options, Problem, System, build_system, solve_path
from maven_jax.data import NodeType


class SceneSpec(NamedTuple):
    """One randomised scene, ready to solve.

    problem: deformable mesh, material, constrained dofs, rigid bodies (SDFs).
    prescribed(t) -> displacement of the constrained dofs at pseudo-time t (frames are 0..T).
    bodies(t) -> SDF parameter dicts of the rigid bodies at t.
    handle_nodes: deformable vertices whose motion is scripted (node_type HANDLE).
    obstacle_pos(t) -> [Vo,3] vertices of the kinematic surfaces; obstacle_facets [Fo,4] local
    indices (-1 in column 3 for triangles). key: equal keys share one compiled system (same
    mesh and constraint pattern). params: the sampled parameters (JSON-able).
    """

    problem: Problem
    prescribed: Callable[[float], np.ndarray]
    bodies: Callable[[float], tuple]
    num_frames: int
    handle_nodes: np.ndarray
    obstacle_pos: Callable[[float], np.ndarray]
    obstacle_facets: np.ndarray
    key: str
    params: dict
    outputs: tuple = ("stress",)
    options: Options = Options()


_CACHE: dict[str, System] = {}


def system_for(spec: SceneSpec) -> System:
    """Compiled system of the spec's mesh, reused while consecutive scenes share the key."""
    if spec.key not in _CACHE:
        _CACHE.clear()
        _CACHE[spec.key] = build_system(spec.problem)
    return _CACHE[spec.key]


def simulate(spec: SceneSpec, progress=None) -> tuple[dict, dict]:
    """Solve a scene; return (trajectory dict in the dataset layout, solver info)."""
    system = system_for(spec)
    out = solve_path(
        system, spec.prescribed, spec.bodies, spec.num_frames, spec.options, progress
    )
    return trajectory(spec, out)


def trajectory(spec: SceneSpec, out: dict) -> tuple[dict, dict]:
    """`solve_path`'s output of all the scene's frames as (trajectory dict in the dataset
    layout, solver info)."""
    nd = len(spec.problem.x0)
    frames = np.arange(spec.num_frames + 1, dtype=np.float64)
    obst = np.stack([spec.obstacle_pos(float(t)) for t in frames])
    no = obst.shape[1]
    node_type = np.full(nd + no, int(NodeType.NORMAL), np.int32)
    node_type[spec.handle_nodes] = int(NodeType.HANDLE)
    node_type[nd:] = int(NodeType.OBSTACLE)
    facets = np.asarray(spec.obstacle_facets, dtype=np.int64).copy()
    facets[facets >= 0] += nd
    traj = {
        "mesh_pos": np.concatenate([spec.problem.x0, obst[0]]),
        "world_pos": np.concatenate([out["x"], obst], axis=1),
        "node_type": node_type,
        "cells_tet": np.asarray(spec.problem.tets).reshape(-1, 4),
        "cells_hex": np.asarray(spec.problem.hexes).reshape(-1, 8),
        "obstacle_facets": facets.reshape(-1, 4),
    }
    pad = np.zeros((spec.num_frames + 1, no))
    if "stress" in spec.outputs:
        traj["stress"] = np.concatenate([out["von_mises"], pad], axis=1)[..., None]
    if "peeq" in spec.outputs:
        traj["peeq"] = np.concatenate([out["peeq"], pad], axis=1)[..., None]
    info = {
        "iterations": out["iterations"].tolist(),
        "seconds": out["seconds"].tolist(),
        "max_penetration_over_h": float(out["max_penetration"]),
        "cutbacks": int(out["cutbacks"]),
    }
    return traj, info


def orient_convex(verts: np.ndarray, facets: np.ndarray) -> np.ndarray:
    """Flip facets [F,4] (-1 = triangle) of a convex surface so their normals point outward."""
    facets = np.asarray(facets, dtype=np.int64).copy()
    center = verts.mean(axis=0)
    for f in facets:
        ids = f[f >= 0]
        p = verts[ids]
        n = np.cross(p[1] - p[0], p[2] - p[0])
        if np.dot(n, p.mean(axis=0) - center) < 0:
            f[: len(ids)] = ids[::-1]
    return facets


def capsule_surface(a, b, radius: float, around: int = 12, rings: int = 3):
    """Surface of a capsule from a (bottom) to b: vertices [N,3] and outward facets [F,4]."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    axis = (b - a) / np.linalg.norm(b - a)
    e1 = np.cross(axis, [1.0, 0.0, 0.0] if abs(axis[0]) < 0.9 else [0.0, 1.0, 0.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(axis, e1)
    ang = 2 * np.pi * np.arange(around) / around
    circle = np.cos(ang)[:, None] * e1 + np.sin(ang)[:, None] * e2
    verts = [a - radius * axis, b + radius * axis]
    ring_ids = []
    for k in range(1, rings + 1):
        phi = 0.5 * np.pi * k / rings
        ring_ids.append(len(verts) + np.arange(around))
        verts.extend(a - radius * np.cos(phi) * axis + radius * np.sin(phi) * circle)
    for k in range(rings, 0, -1):
        phi = 0.5 * np.pi * k / rings
        ring_ids.append(len(verts) + np.arange(around))
        verts.extend(b + radius * np.cos(phi) * axis + radius * np.sin(phi) * circle)
    verts = np.asarray(verts)
    nxt = np.roll(np.arange(around), -1)
    facets = [[0, r[j], r[nxt[j]], -1] for r in ring_ids[:1] for j in range(around)]
    facets += [[1, r[j], r[nxt[j]], -1] for r in ring_ids[-1:] for j in range(around)]
    for r0, r1 in zip(ring_ids[:-1], ring_ids[1:]):
        facets += [[r0[j], r0[nxt[j]], r1[nxt[j]], r1[j]] for j in range(around)]
    return verts, orient_convex(verts, np.asarray(facets))


def box_surface(center, half):
    """Axis-aligned box: 8 vertices and 6 outward quads."""
    signs = np.array([[i, j, k] for i in (-1, 1) for j in (-1, 1) for k in (-1, 1)], float)
    verts = np.asarray(center, float) + signs * np.asarray(half, float)
    quads = np.array([[0, 1, 3, 2], [4, 6, 7, 5], [0, 4, 5, 1], [2, 3, 7, 6], [0, 2, 6, 4],
                      [1, 5, 7, 3]])
    return verts, orient_convex(verts, quads)
