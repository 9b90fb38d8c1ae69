"""Write the example scene of `make simulate` (docs/simulate.md) into this folder: an mbd-like
bar (Abaqus deck with node sets), the die surface (VTU quads) and scene.json with the clamp's
motion as keyframes. The geometry and clamp path are those of `data_tools.scenes.mbd` for one
fixed draw of its parameters, so a model trained on mbd data can roll it out.

    python experiments/examples/bend/make.py [OUT]    # default: this folder
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import meshio
import numpy as np
from scipy.spatial.transform import Rotation

from data_tools.convert.inp import flat_deck
from data_tools.scenes import mbd

HERE = Path(__file__).resolve().parent
PARAMS = {"preset": "small", "a": 180.0, "b_over_a": 0.2, "c_over_a": 0.2, "stretch": 0.009,
          "wrap_stretch": 0.002, "wrap_fraction": 0.85, "stretch_frames_fraction": 0.2,
          "frames": 99}
KEY_EVERY = 3  # a keyframe every this many frames (linear / slerp in between)


def rigid_fit(rest: np.ndarray, moved: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(rotation vector in degrees, translation) moving `rest` onto `moved` about the rest
    centroid (Kabsch; the mbd clamp face moves rigidly, so the fit is exact)."""
    c, m = rest.mean(0), moved.mean(0)
    rot, _ = Rotation.align_vectors(moved - m, rest - c)
    return np.rad2deg(rot.as_rotvec()), m - c


def main(out: Path = HERE) -> None:
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    spec = mbd.build(PARAMS)
    pts, hexes = spec.problem.x0, spec.problem.hexes
    handles = spec.handle_nodes
    length = mbd.PRESETS["small"]["length"]
    fixed = handles[pts[handles, 0] < length / 2]
    clamp = handles[pts[handles, 0] > length / 2]
    (out / "bar.inp").write_text(flat_deck(pts, hexes, "C3D8R", "BAR",
                                           {"FIXED": fixed, "CLAMP": clamp},
                                           "mbd-like bar for experiments.simulate (lengths in mm)"))
    die = spec.obstacle_pos(0.0)
    meshio.write(out / "die.vtu", meshio.Mesh(die, [("quad", spec.obstacle_facets)]))
    keys = []
    frames = PARAMS["frames"]
    for t in [*range(0, frames, KEY_EVERY), frames]:
        disp = spec.prescribed(float(t)).reshape(-1, 3)[len(fixed):]
        rot, trans = rigid_fit(pts[clamp], pts[clamp] + disp)
        keys.append({"frame": t, "translation": np.round(trans, 6).tolist(),
                     "rotation": np.round(rot, 6).tolist()})
    scene = {
        "units": {"length": "mm"},
        "part": {"mesh": "bar.inp", "handles": [
            {"set": "FIXED", "motion": "fixed"},
            {"set": "CLAMP", "motion": {"keyframes": "KEYS"}}]},
        "bodies": [{"name": "die", "mesh": "die.vtu", "motion": "fixed"}],
    }
    rows = ",\n".join(f"            {json.dumps(k)}" for k in keys)
    one_per_line = f"[\n{rows}\n          ]"
    text = json.dumps(scene, indent=2).replace('"KEYS"', one_per_line)
    (out / "scene.json").write_text(text + "\n")


if __name__ == "__main__":
    main(*sys.argv[1:2])
