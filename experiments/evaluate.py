"""Evaluate a run: `python -m experiments.evaluate --run DIR` -> `RUN/metrics.json` + pictures.

Full autoregressive rollouts on the test split with the simulator's jitted `lax.scan` rollout,
started from the first two true frames, kinematic vertices following their scripted positions.
Errors per SPEC §4 (`experiments.metrics`), ms/step timed after compilation over whole rollouts
(one compile per bucket: every rollout runs the split's longest horizon, extra steps are cut
off), the number of rollouts that went non-finite (left out of the RMSE, counted) and the steps
with a contact-capacity overflow.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import jax
import numpy as np
import tqdm

from experiments import input_pipeline as ip
from experiments import metrics, plots
from experiments.checkpoint import Checkpointer
from experiments.configs import config_from_dict
from experiments.train import (
    CONFIG_NAME,
    LOG_NAME,
    RUN_NAME,
    enable_compilation_cache,
    init_state,
    make_optimizer,
    make_simulator,
)
from maven_jax.data import Dataset, NodeType
from maven_jax.simulator import State

METRICS_NAME = "metrics.json"
ROLLOUT_DIR = "rollouts"


def device_name() -> str:
    """E.g. 'cpu (2 devices)' or 'NVIDIA H100 80GB HBM3 (1 device)'."""
    devices = jax.local_devices()
    kind = devices[0].device_kind if devices[0].platform != "cpu" else "cpu"
    return f"{kind} ({len(devices)} device{'s' * (len(devices) > 1)})"


def initial_state(episode: ip.Episode) -> State:
    """Rollout start: frames 0 and 1 of the trajectory (positions, fields at frame 1)."""
    return State(prev_pos=episode.world_pos[0], pos=episode.world_pos[1],
                 fields=episode.fields[1])


def scripted_positions(episode: ip.Episode, num_steps: int) -> np.ndarray:
    """[num_steps,Vp,3] positions of frames 2.. (kinematic rows are the script), padded past the
    end by repeating the last frame."""
    future = episode.world_pos[2:]
    extra = num_steps - future.shape[0]
    return np.concatenate([future, np.repeat(future[-1:], extra, axis=0)]) if extra else future


def normal_mask(scene) -> np.ndarray:
    """[Vp] bool: real NORMAL vertices (where the error is measured)."""
    return np.asarray(scene.vertex_mask) & (np.asarray(scene.node_type) == int(NodeType.NORMAL))


def constant_velocity(episode: ip.Episode, num_steps: int) -> tuple[np.ndarray, np.ndarray]:
    """Reference rollout without a model: NORMAL vertices keep their last velocity, kinematic
    ones follow the script, fields stay at frame 1. Anchors what a learned error is worth."""
    normal = normal_mask(episode.scene)[:, None]
    script = scripted_positions(episode, num_steps)
    prev, pos = episode.world_pos[0], episode.world_pos[1]
    out = []
    for k in range(num_steps):
        prev, pos = pos, np.where(normal, 2 * pos - prev, script[k])
        out.append(pos)
    return np.stack(out), np.repeat(episode.fields[1:2], num_steps, axis=0)


def frame_errors(episode: ip.Episode, pos, fields, field_names) -> dict[str, np.ndarray]:
    """Per-frame RMSE {"pos": [T-2], field: [T-2]} of a rollout against the trajectory."""
    mask = normal_mask(episode.scene)
    steps = episode.num_frames - 2
    out = {"pos": np.asarray(metrics.frame_rmse(pos[:steps], episode.world_pos[2:], mask))}
    for k, name in enumerate(field_names):
        out[name] = np.asarray(metrics.frame_rmse(fields[:steps, :, k:k + 1],
                                                  episode.fields[2:, :, k:k + 1], mask))
    return out


def format_table(rows: list[dict]) -> str:
    """Paper-Table-1-like text table: one row per (model, rollout) and a column per field."""
    fields = [f for f in ("pos", "stress", "peeq") if any(f in r["rmse_all"] for r in rows)]
    head = f"{'Model':<10} {'Rollout':<8}" + "".join(f"{f.capitalize():>14}" for f in fields)
    lines = [f"Rollout RMSE (x10^3), {rows[0]['dataset']}", head, "-" * len(head)]
    for r in rows:
        for label, key in (("50", "rmse_50"), ("ALL", "rmse_all")):
            cells = "".join(f"{_fmt(r[key].get(f)):>14}" for f in fields)
            lines.append(f"{r['model']:<10} {label:<8}{cells}")
    return "\n".join(lines)


def _fmt(v) -> str:
    return "n/a" if v is None else f"{v:,.2f}"


def load_run(run_dir: Path, step: int | None = None):
    """(config, simulator, spec, variables, step) of a run's best (or given) checkpoint."""
    config = config_from_dict(json.loads((run_dir / CONFIG_NAME).read_text()))
    data_dir = Path(json.loads((run_dir / RUN_NAME).read_text())["data"])
    ds = Dataset(data_dir)
    spec = ip.data_spec(config, ds.fields)
    sim = make_simulator(config, spec)
    ckpt = Checkpointer(run_dir / "checkpoints", config.to_dict(), keep=config.train.keep)
    step = ckpt.best_step() if step is None else step
    if step is None:
        raise SystemExit(f"{run_dir}: no checkpoint to evaluate")
    template_eps = ip.load_episodes(ds.split("train"), spec, config.data.node_types,
                                    config.data.contact_factor, limit=1, progress=False,
                                    capacity=config.data.contact_capacity)
    template = ip.make_batch(template_eps, np.array([[0, 1]]))
    state = ckpt.restore(step, init_state(sim, make_optimizer(config), template,
                                          config.train.seed))
    ckpt.close()
    return config, ds, spec, sim, {"params": state.params, "norm": state.norm}, step


def evaluate_run(run_dir: str | Path, step: int | None = None, progress: bool = True) -> dict:
    """Roll out the test split, write RUN/metrics.json and pictures, print the table."""
    run_dir = Path(run_dir)
    config, ds, spec, sim, variables, step = load_run(run_dir, step)
    episodes = ip.load_episodes(ds.split(config.eval.split), spec, config.data.node_types,
                                config.data.contact_factor, limit=config.eval.max_trajectories,
                                progress=progress, capacity=config.data.contact_capacity)
    horizon = max(ep.num_frames for ep in episodes) - 2
    rollout = jax.jit(sim.rollout)
    compiled, compile_s = {}, 0.0
    per_field: dict[str, list[np.ndarray]] = {}
    baseline: dict[str, list[np.ndarray]] = {}
    run_s, run_steps, nonfinite, overflow_steps, overflow_pairs = 0.0, 0, 0, 0, 0
    out_dir = run_dir / ROLLOUT_DIR
    out_dir.mkdir(exist_ok=True)
    for i, ep in enumerate(tqdm.tqdm(episodes, desc="rollouts", disable=not progress)):
        args = (variables, ep.scene, initial_state(ep), scripted_positions(ep, horizon))
        args = jax.device_put(args)
        if ep.scene.bucket not in compiled:
            t0 = time.perf_counter()
            compiled[ep.scene.bucket] = rollout.lower(*args).compile()
            compile_s += time.perf_counter() - t0
        t0 = time.perf_counter()
        traj, info = jax.block_until_ready(compiled[ep.scene.bucket](*args))
        run_s += time.perf_counter() - t0
        run_steps += horizon
        steps = ep.num_frames - 2
        pos, fields = np.asarray(traj.pos), np.asarray(traj.fields)
        finite = np.asarray(info.finite)[:steps]
        overflow = np.asarray(info.contact_overflow)[:steps]
        overflow_steps += int(np.sum(overflow > 0))
        overflow_pairs += int(np.sum(overflow))
        if i == config.eval.plot_trajectory:
            np.savez(out_dir / f"{config.eval.split}_{i:04d}.npz", pos=pos[:steps],
                     fields=fields[:steps], finite=finite)
        for name, err in frame_errors(ep, *constant_velocity(ep, steps), spec.fields).items():
            baseline.setdefault(name, []).append(err)
        if not finite.all():
            nonfinite += 1
            continue
        for name, err in frame_errors(ep, pos, fields, spec.fields).items():
            per_field.setdefault(name, []).append(err)
    if per_field:
        summary = metrics.summarize(per_field)
    else:
        names = ("pos", *spec.fields)
        summary = {"rmse_50": dict.fromkeys(names), "rmse_all": dict.fromkeys(names)}
    result = {
        "dataset": config.dataset,
        "model": config.model.name,
        "num_params": int(sim.num_params(variables)),
        **summary,
        "ms_per_step": 1e3 * run_s / max(run_steps, 1),
        "device": device_name(),
        "preset": config.preset,
        "checkpoint_step": int(step),
        "split": config.eval.split,
        "num_trajectories": len(episodes),
        "nonfinite_rollouts": nonfinite,
        "rmse_excludes_nonfinite": True,
        "contact_overflow_steps": overflow_steps,
        "contact_overflow_pairs": overflow_pairs,
        "rollout_steps": horizon,
        "compile_s": compile_s,
        "baseline": "constant velocity (positions), constant fields",
        **{f"baseline_{k}": v for k, v in metrics.summarize(baseline).items()},
    }
    (run_dir / METRICS_NAME).write_text(json.dumps(result, indent=2) + "\n")
    reference = {"model": "const.vel.", "rmse_50": result["baseline_rmse_50"],
                 "rmse_all": result["baseline_rmse_all"]}
    print(format_table([result, reference]))
    pictures = plots.draw_run(run_dir, ds.split(config.eval.split), config, spec)
    print(f"metrics: {run_dir / METRICS_NAME}\ncheckpoints: {run_dir / 'checkpoints'}\n"
          f"training log: {run_dir / LOG_NAME}\npictures: " + ", ".join(map(str, pictures)))
    return result


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--run", required=True, help="run folder written by experiments.train")
    p.add_argument("--step", type=int, default=None, help="checkpoint step (default: best)")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    args = p.parse_args(argv)
    enable_compilation_cache()
    evaluate_run(args.run, args.step, progress=not args.quiet)


if __name__ == "__main__":
    main()
