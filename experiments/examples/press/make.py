"""Write the dp example scene (docs/simulate.md) into this folder: a plate with a hole, clamped
on its face x = 0, pressed by a capsule actuator moving straight down. The plate is a Gmsh mesh
`plate.msh` (format 4.1, the physical volume PLATE and the physical surface CLAMPED: the
triangles of the clamped face), the actuator's surface a Wavefront OBJ `actuator.obj`
(triangles and quads), and scene.json gives the actuator's motion as two keyframes. Geometry,
mesh and motion are those of `data_tools.scenes.dp` for one fixed draw of its parameters (each
inside the range the generator draws from, `sample_params`), so a model trained on dp data
rolls it out in distribution. Lengths in m, as the dp data.

    python experiments/examples/press/make.py [OUT]    # default: this folder
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import gmsh
import numpy as np

from data_tools.scenes import dp
from maven_jax.mesh import boundary_facets

HERE = Path(__file__).resolve().parent
# lengths in m. young and poisson are the generator's material (they shape its FEM answer, not
# the scene: a scene file has no material, the model learnt dp's range of them).
PARAMS = {"preset": "small", "lx": 0.2, "ly": 0.18, "thickness": 0.025, "hole": True,
          "hole_x": 0.056, "hole_y": 0.09, "hole_r": 0.0216, "act_x": 0.14, "act_y": 0.108,
          "act_r": 0.02, "depth": 0.024, "young": 3e6, "poisson": 0.3, "frames": 100,
          "mesh_seed": 2024}


def write_msh(path: Path, points: np.ndarray, tets: np.ndarray, clamped: np.ndarray) -> None:
    """A Gmsh 4.1 ASCII mesh through the gmsh API: the tets as the physical volume PLATE, the
    triangles `clamped` [n,3] as the physical surface CLAMPED (0-based vertex ids)."""
    gmsh.initialize(interruptible=False)
    try:
        gmsh.option.setNumber("General.Terminal", 0)
        gmsh.model.add("plate")
        gmsh.model.addDiscreteEntity(3, 1)
        gmsh.model.addDiscreteEntity(2, 1)
        gmsh.model.mesh.addNodes(3, 1, np.arange(1, len(points) + 1), points.ravel())
        gmsh.model.mesh.addElementsByType(1, 4, np.arange(1, len(tets) + 1), (tets + 1).ravel())
        tags = np.arange(len(tets) + 1, len(tets) + len(clamped) + 1)
        gmsh.model.mesh.addElementsByType(1, 2, tags, (clamped + 1).ravel())
        gmsh.model.addPhysicalGroup(3, [1], 1, name="PLATE")
        gmsh.model.addPhysicalGroup(2, [1], 2, name="CLAMPED")
        gmsh.option.setNumber("Mesh.MshFileVersion", 4.1)
        gmsh.option.setNumber("Mesh.Binary", 0)
        gmsh.write(str(path))
    finally:
        gmsh.finalize()


def write_obj(path: Path, points: np.ndarray, facets: np.ndarray, title: str) -> None:
    """A Wavefront OBJ surface: `facets` [F,4] 0-based, -1 in column 3 for a triangle."""
    lines = [f"# {title}"]
    lines += ["v " + " ".join(repr(float(c)) for c in p) for p in points]
    lines += ["f " + " ".join(str(int(v) + 1) for v in f if v >= 0) for f in facets]
    path.write_text("\n".join(lines) + "\n")


def main(out: Path = HERE) -> None:
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    spec = dp.build(PARAMS)
    pts, tets = spec.problem.x0, spec.problem.tets
    faces = boundary_facets(tets, np.zeros((0, 8), np.int64))[:, :3]
    clamped = faces[np.all(np.isin(faces, spec.handle_nodes), axis=1)]  # the face x = 0
    write_msh(out / "plate.msh", pts, tets, clamped)
    write_obj(out / "actuator.obj", spec.obstacle_pos(0.0), spec.obstacle_facets,
              "capsule actuator of experiments/examples/press (m), written by make.py")
    frames = PARAMS["frames"]
    end = spec.obstacle_pos(float(frames))[0] - spec.obstacle_pos(0.0)[0]  # rigid: any vertex
    scene = {
        "units": {"length": "m"},
        "part": {"mesh": "plate.msh", "handles": [{"set": "CLAMPED", "motion": "fixed"}]},
        "bodies": [{"name": "actuator", "mesh": "actuator.obj",
                    "motion": {"keyframes": "KEYS"}}],
    }
    keys = [{"frame": 0, "translation": [0.0, 0.0, 0.0]},
            {"frame": frames, "translation": np.round(end, 12).tolist()}]
    (out / "scene.json").write_text(scene_text(scene, keys))


def scene_text(scene: dict, keys: list[dict]) -> str:
    """scene.json (indent 2) with `keys` for the "KEYS" placeholder, one keyframe a line."""
    text = json.dumps(scene, indent=2)
    line = next(x for x in text.splitlines() if '"KEYS"' in x)
    pad = " " * (len(line) - len(line.lstrip()))
    rows = ",\n".join(f"{pad}  {json.dumps(k)}" for k in keys)
    return text.replace('"KEYS"', f"[\n{rows}\n{pad}]") + "\n"


if __name__ == "__main__":
    main(*sys.argv[1:2])
