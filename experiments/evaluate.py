"""Evaluate a run: `python -m experiments.evaluate --run DIR [--data OTHER]` -> metrics + pictures.

Full autoregressive rollouts of a split (`experiments.rollouts`: vmapped per size bucket, started
from the first two true frames, kinematic vertices on their script), errors per docs/metrics.md
with the spread over trajectories, and the model-free predictors on the same frames (constant
velocity, the scripted fit) with the model's ratio to the better of them. ms/step is timed after
compilation on single-trajectory rollouts (what a user calling `Simulator.rollout` pays).
Rollouts that went non-finite are left out of the RMSE and counted.
The metrics file holds the errors x10³ in dataset units; the printed table shows them in the
dataset's unit (meta.json `units`) at a scale that puts each column's largest value in
[1, 1000): an SI prefix for m and Pa (0.0035 m -> 3.50 mm, 9,367 Pa -> 9.37 kPa), a power of
ten for other units and strains.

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
from experiments import metrics, ood, plots, rollouts
from experiments.checkpoint import CheckpointError, ConfigMismatch
from experiments.configs import DEFAULTS, dataset_family, get_config, known
from experiments.device import device_name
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
from maven_jax.xla import jit

TIMED_ROLLOUTS = 3  # single-trajectory rollouts timed for ms/step
REFERENCE_LABELS = {"baseline": "const.vel.", "scripted_fit": "fit alone"}  # rollouts.MODEL_FREE


UNIT_KEYS = {"pos": "length", "stress": "stress"}  # meta.json `units` key of a field; peeq: none
_PREFIXES = {-9: "n", -6: "µ", -3: "m", 0: "", 3: "k", 6: "M", 9: "G"}
_POWERS = {v: k for k, v in _PREFIXES.items()}
_SI_BASES = ("Pa", "m")  # units rescaled with an SI prefix (mm -> µm, Pa -> kPa, ...)


def _column_unit(values: list[float], unit: str | None) -> tuple[float, str]:
    """(divisor, unit label) printing a column of errors given x10³ in `unit` (None: a
    dimensionless field) so its largest value lies in [1, 1000): an SI prefix on m and Pa
    (between n and G), a power of ten otherwise ("10^-3 unknown")."""
    big = max((abs(v) for v in values if np.isfinite(v) and v != 0), default=metrics.SCALE)
    exp = 3 * int(np.floor(np.log10(big / metrics.SCALE) / 3))
    power, base = 0, None
    for name in _SI_BASES:
        if unit and unit.endswith(name) and unit[:-len(name)] in _POWERS:
            base, power = name, _POWERS[unit[:-len(name)]]
    if base is not None:
        exp = min(max(exp + power, min(_PREFIXES)), max(_PREFIXES)) - power
        label = _PREFIXES[exp + power] + base
    else:
        label = " ".join(p for p in (f"10^{exp}" if exp else "", unit or "") if p)
    return metrics.SCALE * 10.0 ** exp, label


def _cell(v: float | None, std: float | None) -> str:
    """`v` to three significant digits (no exponent, at most six decimals), `± std` to as many
    decimals; "n/a" for no value."""
    if v is None:
        return "n/a"
    digits = 2 - int(np.floor(np.log10(abs(v)))) if np.isfinite(v) and v != 0 else 2
    text = [f"{x:,.{min(6, max(0, digits))}f}" for x in (v, std) if x is not None]
    return " ± ".join(text)


def format_table(rows: list[dict], units: dict[str, str] | None = None) -> str:
    """Paper-Table-1-like text table: one row per (model, rollout) and a column per field.

    The rows hold errors x10³ in dataset units (metrics.json); each column is printed in the
    dataset unit of its field (`units`: meta.json `units`; a missing one reads "unknown") at
    the scale `_column_unit` picks, named in the header, and sized to its widest entry.
    """
    units = units or {}
    fields = [f for f in metrics.REPORTED if any(f in r["rmse_all"] for r in rows)]
    header = ["Model", "Rollout"]
    body = [[r["model"], label] for r in rows for label in ("50", "ALL")]
    for f in fields:
        values = [r[k].get(f) for r in rows for k in ("rmse_50", "rmse_all")]
        unit = units.get(UNIT_KEYS[f], "unknown") if f in UNIT_KEYS else None
        div, label = _column_unit([v for v in values if v is not None], unit)
        header.append(f"{f.capitalize()} [{label}]" if label else f.capitalize())
        cells = iter(body)
        for r in rows:
            for key in ("rmse_50", "rmse_all"):
                v, std = r[key].get(f), r.get(f"{key}_std", {}).get(f)
                next(cells).append(_cell(None if v is None else v / div,
                                         None if std is None else std / div))
    widths = [max(len(line[i]) for line in [header, *body]) for i in range(len(header))]

    def line(entries: list[str]) -> str:
        return "  ".join(c.ljust(w) if i < 2 else c.rjust(w)
                         for i, (c, w) in enumerate(zip(entries, widths)))

    head = line(header)
    return "\n".join([f"Rollout RMSE (mean ± std over trajectories), {rows[0]['dataset']}",
                      head, "-" * len(head), *map(line, body)])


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
    rollout = jit(sim.rollout)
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
    """Mean and spread over trajectories of the model and of each model-free predictor
    (`rollouts.MODEL_FREE`), the better of those per field and horizon, and the model's ratio
    to it (< 1: the model earns its keep)."""
    good = [e for e in errors.model if e is not None]
    if good:
        summary = {**metrics.summarize(_by_field(good)), **rollouts.spread(good)}
    else:
        names = ("pos", *field_names)
        summary = {k: dict.fromkeys(names) for k in ("rmse_50", "rmse_all")}
    summary.update(summarize_model_free(errors.model_free))
    for horizon in ("50", "all"):
        key = f"rmse_{horizon}"
        summary[f"ratio_{horizon}"] = {f: None if summary[key].get(f) is None
                                       else summary[key][f] / max(v, 1e-12)
                                       for f, v in summary[f"best_model_free_{key}"].items()}
    summary["first_frame_pos"] = [  # error of the first predicted frame (the one-step floor)
        None if e is None else metrics.SCALE * float(e["pos"][0]) for e in errors.model]
    summary["per_trajectory"] = [
        None if e is None else {f: metrics.SCALE * metrics.dataset_error([v]) for f, v in e.items()}
        for e in errors.model]
    return summary


def summarize_model_free(model_free: dict) -> dict:
    """`{name}_rmse_50`, `{name}_rmse_all` (+ `_std`) of each model-free predictor
    (`rollouts.model_free_errors`), and `best_model_free_rmse_50` / `_all`: the better of them,
    field by field."""
    summary = {}
    for name, per_traj in model_free.items():
        free = {**metrics.summarize(_by_field(per_traj)), **rollouts.spread(per_traj)}
        summary.update({f"{name}_{k}": v for k, v in free.items()})
    for key in ("rmse_50", "rmse_all"):
        summary[f"best_model_free_{key}"] = {
            f: min(summary[f"{name}_{key}"][f] for name in model_free)
            for f in summary[f"baseline_{key}"]}
    return summary


def evaluate_model_free(data: str | Path, split: str = "test", progress: bool = True) -> dict:
    """The model-free predictors on a dataset split (no run needed): its metrics-file entries,
    with the dataset, split and trajectory count."""
    ds = Dataset(data)
    family = dataset_family(ds.meta)
    config = get_config(family if family in known("dataset") else DEFAULTS["dataset"])
    spec = ip.data_spec(config, ds.fields)
    try:
        episodes = ip.load_episodes(ds.split(split), spec, progress=progress)
    except ValueError as e:
        raise DatasetError(f"{ds.root}: {e}") from None
    return {"dataset": family, "data": str(Path(ds.root).absolute()), "split": split,
            "num_trajectories": len(episodes),
            **summarize_model_free(rollouts.model_free_errors(episodes, spec.fields))}


def _by_field(per_traj) -> dict[str, list[np.ndarray]]:
    return {f: [e[f] for e in per_traj] for f in per_traj[0]}


def evaluated_episodes(config, ds: Dataset, spec, sim, progress: bool = True) -> list:
    """The evaluated split of `ds` as padded episodes (DatasetError naming the folder), with
    contact slots grown past the run's where a frame of this split has more pairs (slots are a
    static size, not a parameter: every frame's pairs fit, none is dropped)."""
    try:
        episodes = ip.run_episodes(config, ds.split(config.eval.split), spec,
                                   sim.model.hierarchy, limit=config.eval.max_trajectories,
                                   progress=progress)
    except ValueError as e:
        raise DatasetError(f"{ds.root}: {e}") from None
    capacity = config.data.contact_capacity
    return ip.with_capacity(episodes, ip.fit_capacity(episodes, sim, progress=progress,
                                                      minimum=capacity)) if capacity else episodes


def rollout_split(sim, variables, episodes, fields, progress: bool = True):
    """(rollouts, errors of model and constant velocity) of every episode."""
    with tqdm.tqdm(total=1, desc=f"rollouts ({len(episodes)} trajectories)",
                   disable=not progress) as bar:
        outs = rollouts.run_rollouts(sim, variables, episodes)
        errors = rollouts.rollout_errors(episodes, outs, fields)
        bar.update(1)
    return outs, errors


def _reference_rows(result: dict) -> list[dict]:
    """The model-free predictors' entries of a metrics dict as `format_table` rows."""
    return [{"model": label, "dataset": result["dataset"],
             **{k[len(name) + 1:]: v for k, v in result.items() if k.startswith(f"{name}_rmse")}}
            for name, label in REFERENCE_LABELS.items()]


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
    print(format_table([result, *_reference_rows(result)], ds.meta["units"]))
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
    ranges = ood.run_ranges(run_dir, sim, config, ds, spec, progress)
    if data is not None:
        other = Dataset(data)
        check_compatible(ds, other, spec, config.eval.split)
        ds = other
    episodes = evaluated_episodes(config, ds, spec, sim, progress)
    outs, errors = rollout_split(sim, variables, episodes, spec.fields, progress)
    ms_per_step, compile_s = time_rollouts(sim, variables, episodes)
    overflow = [o.contact_overflow for o in outs]
    report = ood.merge([ood.report(sim, variables, ranges, ep.scene,
                                   *ood.rollout_positions(ep, out))
                        for ep, out in zip(episodes, outs)])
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
        "out_of_distribution": report,
        "baseline": "constant velocity (positions), constant fields",
        "scripted_fit": "each body moved by the affine fit of its kinematic vertices' motion "
                        "(positions), constant fields",
    }
    i = config.eval.plot_trajectory
    saved = outs[i] if data is None and i < len(outs) else None
    write_results(run_dir, result, data, config, ds, spec, saved)
    if line := ood.warning_line(report):
        print(line)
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
    p.add_argument("--model-free", action="store_true",
                   help="only the model-free predictors (constant velocity, the scripted fit) "
                        "on the test split of --data (no run): prints their table and, with "
                        "--out, writes their metrics entries there")
    p.add_argument("--out", default=None, help="JSON file for --model-free")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    args = p.parse_args(argv)
    enable_compilation_cache()
    try:
        if args.model_free:
            if args.data is None:
                p.error("--model-free needs --data DIR")
            result = evaluate_model_free(args.data, progress=not args.quiet)
            print(format_table(_reference_rows(result), Dataset(args.data).meta["units"]))
            if args.out:
                Path(args.out).write_text(json.dumps(result, indent=2) + "\n")
            return
        run = args.run or default_run_dir(args.dataset, args.model)
        evaluate_run(run, args.step, progress=not args.quiet, data=args.data)
    except (DatasetError, CheckpointError, ConfigMismatch, RunError) as e:
        raise SystemExit(f"error: {e}") from None


if __name__ == "__main__":
    main()
