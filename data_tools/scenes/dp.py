"""Deforming-Plate-like scenes: a hyperelastic plate pressed by a scripted rigid actuator.

Plate Lx x Ly x t (SI units, m / Pa) with an optional cylindrical hole near the clamped side,
tet4 mesh from gmsh (~1000 vertices at the `small` preset); the face x = 0 is clamped (HANDLE).
A vertical capsule actuator (rigid, SDF + triangulated surface as OBSTACLE vertices) starts just
above the top face at a random point of the free half and moves straight down. Material:
compressible Neo-Hookean, E ~ U[1, 5] MPa, nu ~ U[0.25, 0.4] (rubber-like; nu kept below the
range where linear tets lock volumetrically). Output: von Mises stress.
"""

from __future__ import annotations

import numpy as np

from data_tools.families import OUTPUTS
from data_tools.fem.materials import neo_hookean
from data_tools.fem.solver import Options, Problem, RigidBody
from data_tools.scenes.common import SceneSpec, capsule_surface
from data_tools.scenes.gmsh_mesh import tet_mesh
from maven_jax.mesh import boundary_facets

PRESETS = {
    "small": {"vertices": 1000, "frames": (75, 125)},
    "paper": {"vertices": 1000, "frames": (75, 125)},
    "tiny": {"vertices": 60, "frames": (10, 10)},
}
ELEMENT_TYPES = ("tet4",)
GAP = 0.001


def sample_params(rng: np.random.Generator, preset: str = "small") -> dict:
    """Random plate, hole, actuator and material."""
    lo, hi = PRESETS[preset]["frames"]
    lx, ly = rng.uniform(0.16, 0.24, 2)
    return {
        "preset": preset,
        "lx": lx,
        "ly": ly,
        "thickness": rng.uniform(0.02, 0.035),
        "hole": bool(rng.uniform() < 0.5),
        "hole_x": rng.uniform(0.2, 0.35) * lx,
        "hole_y": rng.uniform(0.3, 0.7) * ly,
        "hole_r": rng.uniform(0.08, 0.15) * min(lx, ly),
        "act_x": rng.uniform(0.55, 0.85) * lx,
        "act_y": rng.uniform(0.25, 0.75) * ly,
        "act_r": rng.uniform(0.012, 0.03),
        "depth": rng.uniform(0.01, 0.035),
        "young": rng.uniform(1e6, 5e6),
        "poisson": rng.uniform(0.25, 0.4),
        "frames": int(rng.integers(lo, hi + 1)),
        "mesh_seed": int(rng.integers(0, 2**31 - 1)),
    }


def build(params: dict) -> SceneSpec:
    """Scene of one trajectory from sampled parameters."""
    lx, ly, t = params["lx"], params["ly"], params["thickness"]
    size = 1.2 * (lx * ly * t / PRESETS[params["preset"]]["vertices"]) ** (1.0 / 3.0)

    def geometry(occ):
        box = occ.addBox(0.0, 0.0, 0.0, lx, ly, t)
        if params["hole"]:
            hole = occ.addCylinder(
                params["hole_x"], params["hole_y"], -t, 0.0, 0.0, 3 * t, params["hole_r"]
            )
            occ.cut([(3, box)], [(3, hole)])

    pts, tets = tet_mesh(geometry, size, params["mesh_seed"])
    clamped = np.nonzero(pts[:, 0] < 1e-9 * lx)[0]
    surface = np.unique(boundary_facets(tets, np.zeros((0, 8), np.int64))[:, :3])
    contact = np.setdiff1d(surface, clamped)
    mat = neo_hookean(params["young"], params["poisson"])
    body = RigidBody("capsule", contact, stiffness=mat.young * size)
    fixed = (3 * clamped[:, None] + np.arange(3)).ravel()
    problem = Problem(pts, mat, tets, np.zeros((0, 8), np.int64), fixed, (body,))
    r = params["act_r"]
    a0 = np.array([params["act_x"], params["act_y"], t + GAP + r])
    axis = np.array([0.0, 0.0, 2.0 * r])
    verts, facets = capsule_surface(a0, a0 + axis, r)
    frames = params["frames"]

    def offset(time: float) -> np.ndarray:
        return np.array([0.0, 0.0, -(params["depth"] + GAP) * time / frames])

    return SceneSpec(
        problem=problem,
        prescribed=lambda time: np.zeros(len(fixed)),
        bodies=lambda time: ({"a": a0 + offset(time), "b": a0 + axis + offset(time), "radius": r},),
        num_frames=frames,
        handle_nodes=clamped,
        obstacle_pos=lambda time: verts + offset(time),
        obstacle_facets=facets,
        key=f"dp-{params['mesh_seed']}",
        params=params,
        outputs=OUTPUTS["dp"],
        options=Options(rtol=1e-4),
    )
