"""Evaluate a run: `python -m experiments.evaluate --run DIR [--data OTHER]` -> metrics + pictures.

Full autoregressive rollouts of a split (`experiments.rollouts`: vmapped per size bucket, started
from the first two true frames, kinematic vertices on their script), errors per docs/metrics.md,
the spread over trajectories, the constant-velocity reference on the same frames. ms/step is timed
after compilation on single-trajectory rollouts (what a user calling `Simulator.rollout` pays).
Rollouts that went non-finite are left out of the RMSE and counted.

`--data OTHER` evaluates the run on another dataset folder of the same family (fresh scenes) and
writes `RUN/metrics-<OTHER name>.json`, never `RUN/metrics.json`; a folder whose family, units,
fields or node types do not fit the run is refused in one line.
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
from experiments import metrics, plots, rollouts
from experiments.benchmark.timing import device_name
from experiments.checkpoint import CheckpointError, ConfigMismatch
from experiments.configs import DEFAULTS, dataset_family
from experiments.layout import (
    CHECKPOINT_DIR,
    LOG_NAME,
    RunError,
    default_run_dir,
    load_run,
    metrics_path,
    rollout_path,
    trained_data_dir,
)
from maven_jax.cache import enable_compilation_cache
from maven_jax.data import Dataset, DatasetError

TIMED_ROLLOUTS = 3  # single-trajectory rollouts timed for ms/step


def format_table(rows: list[dict]) -> str:
    """Paper-Table-1-like text table: one row per (model, rollout) and a column per field."""
    fields = [f for f in metrics.REPORTED if any(f in r["rmse_all"] for r in rows)]
    head = f"{'Model':<10} {'Rollout':<8}" + "".join(f"{f.capitalize():>20}" for f in fields)
    lines = [f"Rollout RMSE (x10^3, mean ± std over trajectories), {rows[0]['dataset']}", head,
             "-" * len(head)]
    for r in rows:
        for label, key in (("50", "rmse_50"), ("ALL", "rmse_all")):
            std = r.get(f"{key}_std", {})
            cells = "".join(f"{_fmt(r[key].get(f), std.get(f)):>20}" for f in fields)
            lines.append(f"{r['model']:<10} {label:<8}{cells}")
    return "\n".join(lines)


def _fmt(v, std=None) -> str:
    if v is None:
        return "n/a"
    return f"{v:,.2f}" if std is None else f"{v:,.1f} ± {std:,.1f}"


def check_compatible(trained: Dataset, other: Dataset, spec, split: str) -> None:
    """Refuse (DatasetError, one line) a dataset the run cannot be evaluated on."""
    where = str(other.root)
    family, other_family = dataset_family(trained.meta), dataset_family(other.meta)
    if other_family != family:
        raise DatasetError(f"{where}: {other_family} data ({other.meta['name']!r}), the run "
                           f"was trained on {family} data")
    if other.meta["units"] != trained.meta["units"]:
        raise DatasetError(f"{where}: units {other.meta['units']}, the run was trained on "
                           f"{trained.meta['units']}")
    missing = [f for f in spec.fields if f not in other.fields]
    if missing:
        raise DatasetError(f"{where}: no field {', '.join(missing)}, which the run predicts")
    if split not in other.splits:
        raise DatasetError(f"{where}: no split {split!r} (has {', '.join(other.splits)})")


def time_rollouts(sim, variables, episodes) -> tuple[float, float]:
    """(ms per step, compile s) of single-trajectory rollouts of the first episodes."""
    rollout = jax.jit(sim.rollout)
    compiled, compile_s, run_s, steps = {}, 0.0, 0.0, 0
    for ep in episodes[:TIMED_ROLLOUTS]:
        n = ep.num_frames - 2
        args = jax.device_put((variables, ep.scene, rollouts.initial_state(ep),
                               rollouts.scripted_positions(ep, n)))
        key = (ep.scene.bucket, n)
        if key not in compiled:
            t0 = time.perf_counter()
            compiled[key] = rollout.lower(*args).compile()
            compile_s += time.perf_counter() - t0
        t0 = time.perf_counter()
        jax.block_until_ready(compiled[key](*args))
        run_s, steps = run_s + time.perf_counter() - t0, steps + n
    return 1e3 * run_s / max(steps, 1), compile_s


def summarize(errors: rollouts.Errors, field_names) -> dict:
    """Mean (docs/metrics.md) and spread over trajectories of the model and of constant velocity."""
    good = [e for e in errors.model if e is not None]
    if good:
        summary = {**metrics.summarize(_by_field(good)), **rollouts.spread(good)}
    else:
        names = ("pos", *field_names)
        summary = {k: dict.fromkeys(names) for k in ("rmse_50", "rmse_all")}
    base = {**metrics.summarize(_by_field(errors.baseline)), **rollouts.spread(errors.baseline)}
    summary.update({f"baseline_{k}": v for k, v in base.items()})
    summary["first_frame_pos"] = [  # error of the first predicted frame (the one-step floor)
        None if e is None else metrics.SCALE * float(e["pos"][0]) for e in errors.model]
    summary["per_trajectory"] = [
        None if e is None else {f: metrics.SCALE * metrics.dataset_error([v]) for f, v in e.items()}
        for e in errors.model]
    return summary


def _by_field(per_traj) -> dict[str, list[np.ndarray]]:
    return {f: [e[f] for e in per_traj] for f in per_traj[0]}


def evaluated_episodes(config, ds: Dataset, spec, sim, progress: bool = True) -> list:
    """The evaluated split of `ds` as padded episodes (DatasetError naming the folder)."""
    try:
        return ip.run_episodes(config, ds.split(config.eval.split), spec, sim.model.hierarchy,
                               limit=config.eval.max_trajectories, progress=progress)
    except ValueError as e:
        raise DatasetError(f"{ds.root}: {e}") from None


def rollout_split(sim, variables, episodes, fields, progress: bool = True):
    """(rollouts, errors of model and constant velocity) of every episode."""
    with tqdm.tqdm(total=1, desc=f"rollouts ({len(episodes)} trajectories)",
                   disable=not progress) as bar:
        outs = rollouts.run_rollouts(sim, variables, episodes)
        errors = rollouts.rollout_errors(episodes, outs, fields)
        bar.update(1)
    return outs, errors


def write_results(run_dir: Path, result: dict, data: Path | None, config, ds: Dataset, spec,
                  saved: rollouts.Rollout | None) -> tuple[Path, list[Path]]:
    """Write the metrics file, the saved rollout and (own data only) the pictures; print the
    table. Returns (metrics path, picture paths)."""
    if saved is not None:
        path = rollout_path(run_dir, config.eval.split, config.eval.plot_trajectory, "npz")
        path.parent.mkdir(exist_ok=True)
        np.savez(path, pos=saved.pos, fields=saved.fields, finite=saved.finite)
    path = metrics_path(run_dir, data)
    path.write_text(json.dumps(result, indent=2) + "\n")
    reference = {"model": "const.vel.", **{k[len("baseline_"):]: v for k, v in result.items()
                                           if k.startswith("baseline_")}}
    print(format_table([result, reference]))
    split = ds.split(config.eval.split)
    pictures = plots.draw_run(run_dir, split, config, spec) if data is None else []
    print(f"metrics: {path}\ncheckpoints: {run_dir / CHECKPOINT_DIR}\n"
          f"training log: {run_dir / LOG_NAME}" +
          ("\npictures: " + ", ".join(map(str, pictures)) if pictures else ""))
    return path, pictures


def evaluate_run(run_dir: str | Path, step: int | None = None, progress: bool = True,
                 data: str | Path | None = None) -> dict:
    """Roll out the test split (of the run's data or of `data`), write the metrics file and
    pictures, print the table."""
    run_dir = Path(run_dir)
    trained, moved = trained_data_dir(run_dir, data)
    data = None if moved else data  # the run's own dataset in a new folder: its own metrics
    config, ds, spec, sim, variables, step = load_run(run_dir, step, trained)
    if data is not None:
        other = Dataset(data)
        check_compatible(ds, other, spec, config.eval.split)
        ds = other
    episodes = evaluated_episodes(config, ds, spec, sim, progress)
    outs, errors = rollout_split(sim, variables, episodes, spec.fields, progress)
    ms_per_step, compile_s = time_rollouts(sim, variables, episodes)
    overflow = [o.contact_overflow for o in outs]
    result = {
        "dataset": config.dataset,
        "model": config.model.name,
        "num_params": int(sim.num_params(variables)),
        **summarize(errors, spec.fields),
        "ms_per_step": ms_per_step,
        "device": device_name(),
        "preset": config.preset,
        "checkpoint_step": int(step),
        "data": str(Path(ds.root).absolute()),
        "split": config.eval.split,
        "num_trajectories": len(episodes),
        "nonfinite_rollouts": sum(e is None for e in errors.model),
        "rmse_excludes_nonfinite": True,
        "contact_overflow_steps": int(sum(np.sum(o > 0) for o in overflow)),
        "contact_overflow_pairs": int(sum(np.sum(o) for o in overflow)),
        "compile_s": compile_s,
        "baseline": "constant velocity (positions), constant fields",
    }
    i = config.eval.plot_trajectory
    saved = outs[i] if data is None and i < len(outs) else None
    write_results(run_dir, result, data, config, ds, spec, saved)
    return result


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--run", default=None, help="run folder written by experiments.train "
                                               "(default: that of --dataset and --model)")
    p.add_argument("--dataset", default=DEFAULTS["dataset"], help="see --run")
    p.add_argument("--model", default=DEFAULTS["model"], help="see --run")
    p.add_argument("--step", type=int, default=None,
                   help="checkpoint step (default: the best by validation rollout error)")
    p.add_argument("--data", default=None,
                   help="another dataset folder of the same family; writes "
                        "RUN/metrics-<folder name>.json instead of RUN/metrics.json")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    args = p.parse_args(argv)
    enable_compilation_cache()
    try:
        run = args.run or default_run_dir(args.dataset, args.model)
        evaluate_run(run, args.step, progress=not args.quiet, data=args.data)
    except (DatasetError, CheckpointError, ConfigMismatch, RunError) as e:
        raise SystemExit(f"error: {e}") from None


if __name__ == "__main__":
    main()
