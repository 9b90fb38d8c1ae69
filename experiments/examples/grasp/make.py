"""Write the cg example scene (docs/simulate.md) into this folder: a hollow cone frustum (a cup,
open at the top) whose base is glued to the table, squeezed by two box jaws closing along x.
The cup is an Abaqus deck `cup.inp` (C3D4 elements, the node set BASE), each jaw's surface a
VTU of 6 quads (`jaw_right.vtu` at +x, `jaw_left.vtu` at -x), and scene.json gives each jaw's
motion as two keyframes. Geometry, mesh and motion are those of `data_tools.scenes.cg` for one
fixed draw of its parameters (each inside the range the generator draws from, `sample_params`),
so a model trained on cg data rolls it out in distribution. Lengths in m, as the cg data.

    python experiments/examples/grasp/make.py [OUT]    # default: this folder
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import meshio
import numpy as np

from data_tools.convert.inp import flat_deck
from data_tools.scenes import cg

HERE = Path(__file__).resolve().parent
# lengths in m. young and poisson are the generator's material (they shape its FEM answer, not
# the scene: a scene file has no material, the model learnt cg's range of them).
PARAMS = {"preset": "small", "r_base": 0.07, "r_top": 0.066, "height": 0.1, "wall": 0.009,
          "jaw_height": 0.6, "squeeze": 0.25, "young": 1e6, "poisson": 0.0, "frames": 100,
          "mesh_seed": 2024}
JAWS = ("jaw_right", "jaw_left")  # the generator's order: the jaw at +x, then the one at -x


def scene_text(scene: dict, keys: dict[str, list[dict]]) -> str:
    """scene.json (indent 2) with each `keys[name]` for its placeholder, one keyframe a line."""
    text = json.dumps(scene, indent=2)
    for name, rows in keys.items():
        line = next(x for x in text.splitlines() if f'"{name}"' in x and "keyframes" in x)
        pad = " " * (len(line) - len(line.lstrip()))
        body = ",\n".join(f"{pad}  {json.dumps(k)}" for k in rows)
        text = text.replace(f'"keyframes": "{name}"', f'"keyframes": [\n{body}\n{pad}]')
    return text + "\n"


def main(out: Path = HERE) -> None:
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    spec = cg.build(PARAMS)
    pts, tets = spec.problem.x0, spec.problem.tets
    (out / "cup.inp").write_text(flat_deck(pts, tets, "C3D4", "CUP", {"BASE": spec.handle_nodes},
                                           "cg-like cup for experiments.simulate (lengths in m)",
                                           number=repr))  # as exact as float64 prints
    frames = PARAMS["frames"]
    rest, end = spec.obstacle_pos(0.0), spec.obstacle_pos(float(frames))
    facets = spec.obstacle_facets
    bodies, keys = [], {}
    for k, name in enumerate(JAWS):  # 8 vertices and 6 quads each (`box_surface`)
        ids = np.arange(8 * k, 8 * k + 8)
        quads = facets[np.all(np.isin(facets, ids), axis=1)] - 8 * k
        meshio.write(out / f"{name}.vtu", meshio.Mesh(rest[ids], [("quad", quads)]))
        move = end[ids[0]] - rest[ids[0]]  # rigid: any vertex
        bodies.append({"name": name, "mesh": f"{name}.vtu", "motion": {"keyframes": name}})
        keys[name] = [{"frame": 0, "translation": [0.0, 0.0, 0.0]},
                      {"frame": frames, "translation": np.round(move, 12).tolist()}]
    scene = {
        "units": {"length": "m"},
        "part": {"mesh": "cup.inp", "handles": [{"set": "BASE", "motion": "fixed"}]},
        "bodies": bodies,
    }
    (out / "scene.json").write_text(scene_text(scene, keys))


if __name__ == "__main__":
    main(*sys.argv[1:2])
