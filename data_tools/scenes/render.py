"""Pictures of generated scenes: rest and deformed state, surface coloured by stress.

`python -m data_tools.scenes.render --out docs/img` solves trajectory train[0] of a `small`
dataset with seed 0 per family and writes `gen_{family}.png`. Matplotlib only (no ParaView).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from mpl_toolkits.mplot3d.art3d import Poly3DCollection  # noqa: E402

from maven_jax.data import NodeType  # noqa: E402
from maven_jax.mesh import boundary_facets  # noqa: E402


def _polys(x, facets):
    return [x[f[f >= 0]] for f in facets]


def render_trajectory(traj: dict, path, title: str, field: str = "stress", frame: int = -1,
                      unit: str = ""):
    """Two 3D panels (rest, frame) of the deformable surface coloured by `field` (or by
    displacement magnitude when the trajectory has no such field); kinematic surfaces grey."""
    surf = boundary_facets(traj["cells_tet"], traj["cells_hex"])
    obst = traj["obstacle_facets"]
    if field in traj:
        values = traj[field][..., 0]
        label = f"{'von Mises stress' if field == 'stress' else field} {unit}".strip()
    else:
        values = np.linalg.norm(traj["world_pos"] - traj["world_pos"][:1], axis=-1)
        label = f"displacement {unit}".strip()
    vmax = float(values[frame].max()) or 1.0
    cmap = plt.get_cmap("viridis")
    fig = plt.figure(figsize=(12, 5))
    x_all = traj["world_pos"]
    deform = traj["node_type"] != NodeType.OBSTACLE
    lo = x_all[:, deform].min(axis=(0, 1))
    hi = x_all[:, deform].max(axis=(0, 1))
    for k, (t, name) in enumerate(((0, "rest"), (frame, f"frame {frame % len(x_all)}"))):
        ax = fig.add_subplot(1, 2, k + 1, projection="3d")
        x = x_all[t]
        face_val = np.array([values[t][f[f >= 0]].mean() for f in surf])
        ax.add_collection3d(Poly3DCollection(
            _polys(x, surf), facecolors=cmap(face_val / vmax), edgecolors="k", linewidths=0.1))
        if len(obst):
            ax.add_collection3d(Poly3DCollection(
                _polys(x, obst), facecolors=(0.6, 0.6, 0.6, 0.25), edgecolors=(0.3, 0.3, 0.3, 0.4),
                linewidths=0.2))
        span = (hi - lo).max() * 0.55
        mid = 0.5 * (hi + lo)
        ax.set_xlim(mid[0] - span, mid[0] + span)
        ax.set_ylim(mid[1] - span, mid[1] + span)
        ax.set_zlim(mid[2] - span, mid[2] + span)
        ax.set_box_aspect((1, 1, 1))
        ax.view_init(elev=12 if span > 5 * np.ptp(x[deform][:, 1]) else 22, azim=-70)
        ax.set_title(name)
    sm = plt.cm.ScalarMappable(cmap=cmap, norm=plt.Normalize(0, vmax))
    fig.colorbar(sm, ax=fig.axes, shrink=0.7, label=label)
    fig.suptitle(title)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return Path(path)


def main(argv=None) -> int:
    from data_tools.families import UNITS
    from data_tools.generate import family_module, trajectory_seed
    from data_tools.scenes.common import simulate

    p = argparse.ArgumentParser(prog="python -m data_tools.scenes.render")
    p.add_argument("--out", default="docs/img")
    p.add_argument("--families", default="mbd,dp,cg")
    p.add_argument("--preset", default="small")
    p.add_argument("--seed", type=int, default=0)
    a = p.parse_args(argv)
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    for fam in a.families.split(","):
        mod = family_module(fam)
        rng = np.random.default_rng(trajectory_seed(a.seed, "train", 0, 0))
        spec = mod.build(mod.sample_params(rng, a.preset))
        # Stress is always rendered, also for families whose datasets do not store it (cg).
        spec = spec._replace(outputs=tuple(set(spec.outputs) | {"stress"}))
        traj, info = simulate(spec)
        title = f"{fam}: {len(info['iterations'])} load steps, dataset seed {a.seed}, train[0]"
        unit = f"[{UNITS[fam]['stress']}]"
        print(render_trajectory(traj, out / f"gen_{fam}.png", title, "stress", unit=unit))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
