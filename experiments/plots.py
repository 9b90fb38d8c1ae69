"""Pictures of a run (matplotlib, no display): loss curves, error maps, XDMF export for ParaView.

- `plot_losses`: training loss per logged step and validation loss per checkpoint (log scale).
- `plot_error_frames`: for a few frames of one test rollout, ground truth (top) and prediction
  (bottom) drawn as the deformable bodies' boundary facets, the prediction coloured by per-vertex
  position error (the paper's error maps); kinematic surfaces in light grey.
- `export_rollout`: the rollout with error fields as XDMF through `maven_jax.io.export_trajectory`.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from mpl_toolkits.mplot3d.art3d import Poly3DCollection  # noqa: E402

from experiments.layout import LOG_NAME, PLOT_DIR, read_log, rollout_path  # noqa: E402
from maven_jax.io import export_trajectory  # noqa: E402
from maven_jax.mesh import boundary_facets  # noqa: E402


def plot_losses(log: Sequence[dict], out: str | Path, title: str = "") -> Path:
    """Training/validation loss curves from the entries of a training log and, beside them, the
    validation rollout error that chooses the checkpoint (with the model-free predictors')."""
    train = [(e["step"], e["loss"]) for e in log if "loss" in e]
    valid = [(e["step"], e["valid_loss"]) for e in log if "valid_loss" in e]
    rollout = [(e["step"], e["valid_rollout"], e.get("valid_rollout_baseline", np.nan),
                e.get("valid_rollout_scripted_fit", np.nan))
               for e in log if "valid_rollout" in e]
    fig, (ax, ax_r) = plt.subplots(1, 2, figsize=(11, 4))
    if rollout:
        steps, err, base, fit = (np.asarray(v) for v in zip(*rollout))
        ax_r.plot(steps, err, "o-", lw=1.5, label="model")
        ax_r.plot(steps, base, "--", color="0.5", label="constant velocity")
        ax_r.plot(steps, fit, ":", color="0.3", label="scripted fit")
        ax_r.set_yscale("log")
        ax_r.set_xlabel("step")
        ax_r.set_ylabel("validation rollout pos RMSE (x10³)")
        ax_r.grid(alpha=0.3)
        ax_r.legend()
    if train:
        steps, loss = (np.asarray(v) for v in zip(*train))
        ax.plot(steps, loss, lw=0.8, alpha=0.4, label="train (noisy inputs)")
        width = max(1, len(loss) // 20)
        if width > 1:
            smooth = np.convolve(loss, np.ones(width) / width, mode="valid")
            ax.plot(steps[width - 1:], smooth, lw=1.5, color="C0", label=f"train, mean of {width}")
    if valid:
        ax.plot(*zip(*valid), "o-", lw=1.5, label="validation (no noise)")
    ax.set_yscale("log")
    ax.set_xlabel("step")
    ax.set_ylabel("one-step MSE (normalised)")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(out, dpi=120)
    plt.close(fig)
    return Path(out)


def _polys(pos: np.ndarray, facets: np.ndarray) -> list[np.ndarray]:
    return [pos[f[f >= 0]] for f in facets]


def plot_error_frames(traj: dict, pred_pos: np.ndarray, frames: Sequence[int],
                      out: str | Path, title: str = "") -> Path:
    """Truth vs prediction at `frames` (indices into the trajectory), coloured by position error.

    `pred_pos` [T,V,3] covers the same frames as `traj["world_pos"]`.
    """
    true_pos = np.asarray(traj["world_pos"])
    surface = boundary_facets(traj.get("cells_tet"), traj.get("cells_hex"))
    obstacle = np.asarray(traj.get("obstacle_facets", np.zeros((0, 4), np.int32)))
    error = np.linalg.norm(pred_pos - true_pos, axis=-1)  # [T,V]
    face_error = lambda e: np.array([e[f[f >= 0]].mean() for f in surface])
    vmax = max(float(error[list(frames)].max()), 1e-12)
    cmap, norm = plt.get_cmap("viridis"), plt.Normalize(0.0, vmax)
    lo, hi = true_pos.reshape(-1, 3).min(0), true_pos.reshape(-1, 3).max(0)
    fig = plt.figure(figsize=(3.2 * len(frames), 6.4))
    for col, t in enumerate(frames):
        for row, (pos, label) in enumerate(((true_pos[t], "truth"), (pred_pos[t], "prediction"))):
            ax = fig.add_subplot(2, len(frames), row * len(frames) + col + 1, projection="3d")
            colors = (cmap(norm(face_error(error[t]))) if row else "lightsteelblue")
            ax.add_collection3d(Poly3DCollection(_polys(pos, surface), facecolors=colors,
                                                 edgecolors="k", linewidths=0.1))
            if len(obstacle):
                ax.add_collection3d(Poly3DCollection(_polys(pos, obstacle), facecolors="0.8",
                                                     edgecolors="none", alpha=0.3))
            ax.set_xlim(lo[0], hi[0])
            ax.set_ylim(lo[1], hi[1])
            ax.set_zlim(lo[2], hi[2])
            ax.set_box_aspect(np.maximum(hi - lo, 1e-3 * (hi - lo).max()))
            ax.set_axis_off()
            ax.set_title(f"{label}, frame {t}", fontsize=9)
    fig.colorbar(plt.cm.ScalarMappable(norm=norm, cmap=cmap), ax=fig.axes, shrink=0.5,
                 label="position error")
    fig.suptitle(title)
    fig.savefig(out, dpi=110, bbox_inches="tight")
    plt.close(fig)
    return Path(out)


def full_prediction(traj: dict, pos: np.ndarray, fields: np.ndarray,
                    field_names: Sequence[str]) -> dict:
    """A rollout of T-2 steps (positions, fields) prefixed with the two given frames, cut to V."""
    num_v = traj["mesh_pos"].shape[0]
    pred = {"world_pos": np.concatenate([traj["world_pos"][:2], pos[:, :num_v]])}
    for k, name in enumerate(field_names):
        pred[name] = np.concatenate([traj[name][:2], fields[:, :num_v, k:k + 1]])
    return pred


def export_rollout(path: str | Path, traj: dict, pred: dict, dt: float = 1.0) -> Path:
    """XDMF of truth + prediction with per-vertex error fields (for ParaView)."""
    return export_trajectory(path, traj, predicted=pred, dt=dt)


def draw_run(run_dir: str | Path, split, config, spec) -> list[Path]:
    """All pictures of an evaluated run into RUN/plots (and the XDMF next to the rollout)."""
    run_dir = Path(run_dir)
    out = run_dir / PLOT_DIR
    out.mkdir(exist_ok=True)
    name = f"{config.dataset} / {config.model.name} ({config.preset})"
    paths = [plot_losses(read_log(run_dir / LOG_NAME), out / "loss.png", name)]
    i = config.eval.plot_trajectory
    saved = rollout_path(run_dir, config.eval.split, i, "npz")
    if not saved.exists():
        return paths
    with np.load(saved, allow_pickle=False) as z:
        pos, fields, finite = z["pos"], z["fields"], z["finite"]
    traj = split[i]
    pred = full_prediction(traj, pos, fields, spec.fields)
    good = 2 + int(np.argmin(finite)) if not finite.all() else len(pred["world_pos"])
    if good > 2:
        frames = np.linspace(2, good - 1, config.eval.plot_frames).round().astype(int)
        paths.append(plot_error_frames(traj, pred["world_pos"], np.unique(frames).tolist(),
                                       out / f"error_{config.eval.split}_{i:04d}.png", name))
    paths.append(export_rollout(rollout_path(run_dir, config.eval.split, i, "xdmf"), traj, pred,
                                float(split.meta["dt"])))
    return paths
