"""How much a run's answer depends on the orientation of the part: the same scene turned.

    python -m experiments.research.orientation [--run pretrained:mbd-maven] [--scene FILE]
                                               [--angles 90,180] [--axis z] [--out FILE.json]

Each turned scene is the scene file's trajectory (rest mesh, input frames and scripted motion,
made piece by piece) rotated about the scene's centre of rest positions, set up as
`experiments.simulate` sets up a scene (`scene_file.prepare`) and rolled out by the same
`simulate.simulate`. Its rollout, turned
back, is compared with the rollout of the scene as given: an orientation-independent model gives
0 (up to float32 round-off). Also printed: the part's RMS displacement over the rollout (what the
difference is a share of) and the out-of-distribution warning `simulate` would print.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from experiments import ood
from experiments.research.provenance import ROOT, command
from experiments.scene_file import EXAMPLE_SCENES, load_scene, prepare
from experiments.shipped import DEFAULT_RUN, open_run
from experiments.simulate import simulate
from maven_jax.cache import enable_compilation_cache
from maven_jax.types import NodeType

AXES = {"x": 0, "y": 1, "z": 2}


def rotation(degrees: float, axis: str) -> np.ndarray:
    """[3,3] float64 rotation by `degrees` about the coordinate axis `axis` (right-handed)."""
    a = np.deg2rad(degrees)
    c, s = np.cos(a), np.sin(a)
    i, j = (AXES[axis] + 1) % 3, (AXES[axis] + 2) % 3  # the plane it turns, in cyclic order
    r = np.eye(3)
    r[i, i], r[i, j], r[j, i], r[j, j] = c, -s, s, c
    return r


def turned(inp, run, r: np.ndarray):
    """`inp` (a `scene_file.SceneInput`) with its trajectory and scripted frames rotated by `r`
    about its rest centroid, set up for the rollout again."""
    centre = inp.trajectory["mesh_pos"].astype(np.float64).mean(0)
    turn = lambda x: ((x.astype(np.float64) - centre) @ r.T + centre).astype(np.float32)  # noqa: E731
    traj = {**inp.trajectory, **{k: turn(inp.trajectory[k]) for k in ("mesh_pos", "world_pos")}}
    script = inp.kinematic_positions
    scene, state, kin, new_id = prepare(traj, lambda a, b: turn(script.frames(a, b)),
                                        len(script), run, inp.source)
    return inp._replace(scene=scene, state=state, kinematic_positions=kin, trajectory=traj,
                        new_id=new_id), centre


def measure(run, inp, degrees: float, axis: str) -> dict:
    """The turned scene's rollout against the scene's own: RMSE and max of the position
    difference (turned back) over every vertex and step, in the run's length unit."""
    base = simulate(run, inp, progress=False)
    r = rotation(degrees, axis)
    other, centre = turned(inp, run, r)
    res = simulate(run, other, progress=False)
    origin = inp.origin
    back = (res.pos - origin - centre) @ r + centre + origin
    diff = np.linalg.norm(back - base.pos, axis=-1)
    normal = inp.trajectory["node_type"].reshape(-1) == int(NodeType.NORMAL)
    rest = inp.trajectory["mesh_pos"].astype(np.float64) + origin
    disp = np.linalg.norm(base.pos[:, normal] - rest[normal], axis=-1)
    warning = ood.warning_line(res.ood) if res.ood is not None else None
    return {"degrees": degrees, "axis": axis, "steps": len(base.finite),
            "rmse": float(np.sqrt(np.mean(diff ** 2))), "max": float(diff.max()),
            "part_rms_displacement": float(np.sqrt(np.mean(disp ** 2))),
            "out_of_distribution_warning": warning or None,
            "finite": bool(res.finite.all() and base.finite.all())}


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--run", default=DEFAULT_RUN, help=f"run folder or pretrained:NAME "
                                                      f"(default {DEFAULT_RUN})")
    p.add_argument("--scene", default=None,
                   help="scene file (default: the example scene of the run's family)")
    p.add_argument("--steps", type=int, default=None, help="rollout steps (default: the scene's)")
    p.add_argument("--angles", default="90", help="comma-separated angles in degrees")
    p.add_argument("--axis", choices=tuple(AXES), default="z")
    p.add_argument("--out", default=None, help="write the rows to this JSON file")
    a = p.parse_args(argv)
    enable_compilation_cache()
    run = open_run(a.run)
    scene = a.scene or str(EXAMPLE_SCENES[run.config.dataset])
    inp = load_scene(scene, run, a.steps)
    unit = run.dataset.meta["units"].get("length", "")
    rows = [measure(run, inp, float(d), a.axis) for d in a.angles.split(",")]
    for row in rows:
        print(f"turned {row['degrees']:g} deg about {row['axis']}: RMSE {row['rmse']:.4f} {unit} "
              f"(max {row['max']:.3f}) against the part's RMS displacement "
              f"{row['part_rms_displacement']:.3f} {unit}; "
              f"{row['out_of_distribution_warning'] or 'no out-of-distribution warning'}")
    if a.out:
        shown = Path(scene).resolve()
        shown = shown.relative_to(ROOT) if shown.is_relative_to(ROOT) else shown
        record = {"run": a.run, "scene": str(shown), "unit": unit, "rows": rows,
                  "command": command("experiments.research.orientation", argv)}
        Path(a.out).write_text(json.dumps(record, indent=2) + "\n")


if __name__ == "__main__":
    main()
