"""Cavity-Grasping-like scenes: a hollow elastic cone squeezed by two rigid jaws.

The cavity is a cup: a cone frustum (base and top radius ~ U[50, 87.5] mm, the paper's radius
range; height ~ U[80, 120] mm) hollowed by the same frustum shrunk by the wall thickness and
open at the top, tet4 mesh from gmsh (~1000 vertices at `small`). Its base face is glued to
the table (HANDLE). Two box jaws (rigid, SDF + 8 OBSTACLE vertices / 6 quads each) start just
outside the wall at a random height and move toward each other along x. SI units (m, Pa).

Material: compressible Neo-Hookean, E ~ U[0.5, 2] MPa, nu drawn from {-0.5, 0.0, 0.45}. The
paper's {-0.9, 0.0, 0.49} is not usable here: the coupled Neo-Hookean energy has
lam = E nu / ((1 + nu)(1 - 2 nu)) = -3.2 E at nu = -0.9, which makes the volumetric term
concave in ln J and the squeezed wall loses stability at moderate volume change; nu = -0.5
keeps an auxetic material with lam = -0.5 E that stays stable under the squeeze. nu = 0.49 makes
linear tets lock volumetrically, so 0.45 is the nearly incompressible member.
"""

from __future__ import annotations

import numpy as np

from data_tools.families import OUTPUTS
from data_tools.fem.materials import neo_hookean
from data_tools.fem.solver import Options, Problem, RigidBody
from data_tools.scenes.common import SceneSpec, box_surface
from data_tools.scenes.gmsh_mesh import tet_mesh
from maven_jax.mesh import boundary_facets

PRESETS = {
    "small": {"vertices": 1000, "frames": (75, 125)},
    "paper": {"vertices": 1000, "frames": (75, 125)},
    "tiny": {"vertices": 150, "frames": (10, 10)},
}
ELEMENT_TYPES = ("tet4",)
POISSON = (-0.5, 0.0, 0.45)
GAP = 0.001
JAW_HALF = np.array([0.008, 0.035, 0.015])


def sample_params(rng: np.random.Generator, preset: str = "small") -> dict:
    """Random cone, jaws and material."""
    lo, hi = PRESETS[preset]["frames"]
    return {
        "preset": preset,
        "r_base": rng.uniform(0.05, 0.0875),
        "r_top": rng.uniform(0.05, 0.0875),
        "height": rng.uniform(0.08, 0.12),
        "wall": rng.uniform(0.007, 0.011),
        "jaw_height": rng.uniform(0.45, 0.8),
        "squeeze": rng.uniform(0.15, 0.35),
        "young": rng.uniform(0.5e6, 2e6),
        "poisson": float(rng.choice(POISSON)),
        "frames": int(rng.integers(lo, hi + 1)),
        "mesh_seed": int(rng.integers(0, 2**31 - 1)),
    }


def build(params: dict) -> SceneSpec:
    """Scene of one trajectory from sampled parameters."""
    rb, rt, h, w = params["r_base"], params["r_top"], params["height"], params["wall"]
    shell = np.pi * w * (rb * rb + (rb + rt) * np.hypot(h, rb - rt))
    size = 1.45 * (shell / PRESETS[params["preset"]]["vertices"]) ** (1.0 / 3.0)

    def geometry(occ):
        outer = occ.addCone(0.0, 0.0, 0.0, 0.0, 0.0, h, rb, rt)
        slope = (rt - rb) / h
        inner = occ.addCone(0.0, 0.0, w, 0.0, 0.0, h, rb + slope * w - w, rt + slope * w - w)
        occ.cut([(3, outer)], [(3, inner)])

    pts, tets = tet_mesh(geometry, size, params["mesh_seed"])
    base = np.nonzero(pts[:, 2] < 1e-9 * h)[0]
    surface = np.unique(boundary_facets(tets, np.zeros((0, 8), np.int64))[:, :3])
    contact = np.setdiff1d(surface, base)
    mat = neo_hookean(params["young"], params["poisson"])
    fixed = (3 * base[:, None] + np.arange(3)).ravel()
    zj = params["jaw_height"] * h
    rj = rb + (rt - rb) * zj / h
    travel = params["squeeze"] * rj + GAP
    frames = params["frames"]
    centers = [np.array([s * (rj + GAP + JAW_HALF[0]), 0.0, zj]) for s in (1.0, -1.0)]
    surfaces = [box_surface(c, JAW_HALF) for c in centers]
    bodies = tuple(RigidBody("box", contact, stiffness=mat.young * size) for _ in centers)
    problem = Problem(pts, mat, tets, np.zeros((0, 8), np.int64), fixed, bodies)

    def jaw_centers(time: float):
        step = travel * time / frames
        return [c - np.sign(c[0]) * np.array([step, 0.0, 0.0]) for c in centers]

    def obstacle_pos(time: float) -> np.ndarray:
        return np.concatenate(
            [v - c0 + c for (v, _), c0, c in zip(surfaces, centers, jaw_centers(time))]
        )

    facets = np.concatenate(
        [np.where(f >= 0, f + 8 * k, -1) for k, (_, f) in enumerate(surfaces)]
    )
    return SceneSpec(
        problem=problem,
        prescribed=lambda time: np.zeros(len(fixed)),
        bodies=lambda time: tuple(
            {"center": c, "half": JAW_HALF, "rot": np.eye(3)} for c in jaw_centers(time)
        ),
        num_frames=frames,
        handle_nodes=base,
        obstacle_pos=obstacle_pos,
        obstacle_facets=facets,
        key=f"cg-{params['mesh_seed']}",
        params=params,
        outputs=OUTPUTS["cg"],
        options=Options(rtol=1e-4),
    )
