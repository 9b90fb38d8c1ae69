"""Simulate a part nobody has simulated: a trained run on your own mesh and tool motion.

A trained (or shipped) run on a user's own mesh and tool motion, or on a dataset trajectory
rolled out past its stored end.

    python -m experiments.simulate [--run RUN | pretrained:NAME] [--scene scene.json] [--steps N]
    python -m experiments.simulate --from DATA:split:k [--steps N] [--kinematics hold|extrapolate]
    python -m experiments.simulate --pack RUN --name NAME        # ship a run inside the package

The run is opened by `experiments.shipped` (a run folder or `pretrained:NAME`, verified; `--pack`
ships one), the scene file or dataset trajectory read by `experiments.scene_file` into the
padded scene, initial state and scripted positions; here the run's `Simulator.rollout`, jitted,
rolls it out. Output: an XDMF time series for ParaView and a JSON summary. A scene that does not
fit the run (units, node types, size) is refused in one line.
"""

from __future__ import annotations

import argparse
import json
import shutil
import time
from pathlib import Path
from typing import NamedTuple

import jax
import numpy as np
import tqdm

from experiments import ood
from experiments.checkpoint import CheckpointError, ConfigMismatch
from experiments.device import device_name
from experiments.layout import RunError
from experiments.scene_file import (
    DEFAULT_SCENE,
    EXAMPLE_SCENES,
    KINEMATICS,
    SceneInput,
    load_scene,
)
from experiments.shipped import DEFAULT_RUN, PRETRAINED, Run, open_run, pack_run
from maven_jax.cache import enable_compilation_cache
from maven_jax.data import DatasetError
from maven_jax.io import export_trajectory
from maven_jax.simulator import State

CHUNKS = 10  # the rollout runs in this many equal pieces, so the progress bar moves


class Result(NamedTuple):
    """A rollout on the host: frames 2.. of the real vertices, per-step info, timing."""

    pos: np.ndarray  # [steps,V,3] float64, the scene's coordinates in the run's length unit
    fields: np.ndarray  # [steps,V,nf]
    finite: np.ndarray  # [steps] bool
    num_contacts: np.ndarray  # [steps] int
    contact_overflow: np.ndarray  # [steps] int
    ms_per_step: float
    compile_s: float
    ood: dict | None  # `experiments.ood.report` of the rollout (None: the run has no ranges)


def simulate(run: Run, inp: SceneInput, progress: bool = True) -> Result:
    """Roll `inp` out with the run's jitted `Simulator.rollout`, in CHUNKS equal pieces (the
    last padded by repeating its final script frame) carrying the state across, so a progress
    bar moves. `compile_s` is the first piece's call (compilation, or none for a shape compiled
    before, plus one piece); ms/step is timed after it."""
    kin = inp.kinematic_positions
    steps = len(kin)
    size = -(-steps // min(CHUNKS, steps))
    kin = np.concatenate([kin, np.repeat(kin[-1:], size * -(-steps // size) - steps, axis=0)])
    rollout = run.rollout
    variables, scene = jax.device_put((run.variables, inp.scene))
    state = inp.state  # host arrays for every piece: one argument kind, one compilation
    t0 = time.perf_counter()
    jax.block_until_ready(rollout(variables, scene, state, kin[:size]))
    compile_s = time.perf_counter() - t0
    parts = []
    t0 = time.perf_counter()
    with tqdm.tqdm(total=steps, desc="rollout", unit="step", disable=not progress) as bar:
        for start in range(0, len(kin), size):
            traj, info = jax.device_get(rollout(variables, scene, state,
                                                kin[start:start + size]))
            prev = traj.pos[-2] if size > 1 else state.pos
            state = State(prev_pos=prev, pos=traj.pos[-1], fields=traj.fields[-1])
            parts.append((traj, info))
            bar.update(min(size, steps - start))
    run_s = time.perf_counter() - t0
    rows = inp.new_id  # the file's vertex order
    cat = lambda get: np.concatenate([get(p) for p in parts])[:steps]  # noqa: E731
    finite = cat(lambda p: p[1].finite)
    report = None
    if run.ranges is not None:
        good = steps if finite.all() else int(np.argmin(finite))
        start = inp.state
        pos = np.concatenate([[start.prev_pos, start.pos], cat(lambda p: p[0].pos)[:good]])
        fields = np.concatenate([[start.fields, start.fields], cat(lambda p: p[0].fields)[:good]])
        report = ood.report(run.sim, run.variables, run.ranges, inp.scene, pos, fields)
    return Result(cat(lambda p: p[0].pos[:, rows]) + inp.origin,
                  cat(lambda p: p[0].fields[:, rows]), finite,
                  cat(lambda p: p[1].num_contacts), cat(lambda p: p[1].contact_overflow),
                  1e3 * run_s / steps, compile_s, report)


GOLDEN_NAME = "golden.npz"  # a shipped run's reference rollout of its family's example scene
GOLDEN_STEPS = 10


def golden_rollout(run: Run) -> dict[str, np.ndarray]:
    """The first GOLDEN_STEPS steps of the run's rollout of its family's example scene
    (`EXAMPLE_SCENES`): what a shipped model must keep computing (tests/test_simulate.py)."""
    inp = load_scene(EXAMPLE_SCENES[run.config.dataset], run, GOLDEN_STEPS)
    res = simulate(run, inp, progress=False)
    return {"pos": res.pos, "fields": res.fields}


def write_golden(run: Run) -> Path:
    """RUN/golden.npz from `golden_rollout`, written when a run is shipped."""
    path = run.path / GOLDEN_NAME
    np.savez(path, **{k: v.astype(np.float32) for k, v in golden_rollout(run).items()})
    return path


def check_disk(out: Path, inp: SceneInput, num_fields: int) -> None:
    """Refuse in one line, before the rollout, an output that would not fit on the disk of
    `out`: float64 positions and displacements, the fields and the contact count per vertex and
    frame, as `write_output` writes them."""
    frames = len(inp.kinematic_positions) + 2
    need = frames * inp.trajectory["mesh_pos"].shape[0] * (6 + num_fields + 1) * 8
    where = next(p for p in [out, *out.parents] if p.exists())
    free = shutil.disk_usage(where).free
    if need > free:
        raise RunError(f"{out}: the rollout's output needs about {need / 2**30:.2f} GiB, "
                       f"{free / 2**30:.2f} GiB is free on that disk; give fewer --steps or "
                       f"another --out")


def write_output(out: str | Path, run: Run, inp: SceneInput, res: Result) -> dict:
    """OUT/rollout.xdmf (+ .h5) and OUT/summary.json; returns the summary. Frames 0 and 1 are
    the input frames, then the predictions up to the first non-finite step (excluded), in the
    scene's length unit: `displacement` from rest, `position`, the run's fields, and
    `step_contacts` (contact pairs of the step into the frame; 0 for the two input frames)."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    traj, names = inp.trajectory, run.spec.fields
    good = len(res.finite) if res.finite.all() else int(np.argmin(res.finite))
    scale = 1.0 / inp.length_factor
    world = scale * np.concatenate([traj["world_pos"][:2] + inp.origin, res.pos[:good]])
    pred = {"mesh_pos": scale * (traj["mesh_pos"].astype(np.float64) + inp.origin),
            "world_pos": world,
            **{k: traj[k] for k in ("node_type", "cells_tet", "cells_hex", "obstacle_facets")}}
    for k, name in enumerate(names):
        pred[name] = np.concatenate([traj[name][:2], res.fields[:good, :, k:k + 1]])
    contacts = np.concatenate([[0, 0], res.num_contacts[:good]])
    xdmf = export_trajectory(out / "rollout.xdmf", pred, dt=run.dataset.dt,
                             frame_data={"position": world, "step_contacts": contacts})
    summary = {
        "run": str(run.path), "checkpoint_step": run.step, "model": run.config.model.name,
        "source": inp.source, "steps": len(res.finite), "frames_written": good + 2,
        "first_nonfinite_step": None if res.finite.all() else good,
        "ms_per_step": res.ms_per_step, "compile_s": res.compile_s, "device": device_name(),
        "kinematics": inp.kinematics,
        "contact_overflow_steps": int(np.sum(res.contact_overflow > 0)),
        "contact_overflow_pairs": int(np.sum(res.contact_overflow)),
        "num_contacts": res.num_contacts.tolist(),
        "units": {"length": inp.length_unit, "length_factor": inp.length_factor,
                  "run": run.dataset.meta["units"]},
        "fields": list(names), "notes": inp.notes, "xdmf": str(xdmf),
        "out_of_distribution": res.ood,
    }
    (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    return summary


def default_out(source: str) -> Path:
    """simulations/<scene folder name> or simulations/<data folder>-<split>-<k>."""
    if Path(source).exists():
        return Path("simulations") / Path(source).resolve().parent.name
    folder, split, k = source.rsplit(":", 2)
    return Path("simulations") / f"{Path(folder).name}-{split}-{k}"


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--run", default=DEFAULT_RUN,
                   help=f"run folder, or pretrained:NAME for a shipped one (default {DEFAULT_RUN})")
    p.add_argument("--scene", default=None,
                   help="scene file (JSON, docs/simulate.md); default: the example scene of "
                        "the run's family (experiments/examples/: bend for mbd, press for dp, "
                        "grasp for cg)")
    p.add_argument("--from", dest="source", default=None,
                   help="DATA:split:k: start from dataset trajectory k (its first two frames and "
                        "kinematic motion) instead of a scene file")
    p.add_argument("--steps", type=int, default=None,
                   help="rollout steps (default: the scene's, or the trajectory's stored length)")
    p.add_argument("--kinematics", choices=KINEMATICS, default="hold",
                   help="past the end of a motion or stored trajectory the kinematic vertices "
                        "hold their last position or keep their last velocity")
    p.add_argument("--out", default=None, help="output folder (default simulations/<scene>)")
    p.add_argument("--step", type=int, default=None, help="checkpoint step (default: the best)")
    p.add_argument("--pack", default=None, metavar="RUN",
                   help="pack RUN (its best or --step checkpoint) into the package as "
                        "pretrained:NAME, then stop")
    p.add_argument("--name", default=None, help="the name for --pack")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    args = p.parse_args(argv)
    enable_compilation_cache()
    try:
        if args.pack:
            if not args.name:
                raise RunError("--pack needs --name NAME")
            packed = pack_run(args.pack, args.name, args.step)
            print(f"packed: {packed} (--run {PRETRAINED}{args.name}); reference rollout: "
                  f"{write_golden(open_run(PRETRAINED + args.name))}")
            return
        if args.scene and args.source:
            raise RunError("give --scene or --from, not both")
        run = open_run(args.run, args.step)
        source = (args.source or args.scene
                  or str(EXAMPLE_SCENES.get(run.config.dataset, DEFAULT_SCENE)))
        inp = load_scene(source, run, args.steps, args.kinematics)
        out = Path(args.out or default_out(source))
        check_disk(out, inp, len(run.spec.fields))
        for note in inp.notes:
            print(note)
        res = simulate(run, inp, progress=not args.quiet)
        summary = write_output(out, run, inp, res)
    except (DatasetError, CheckpointError, ConfigMismatch, RunError) as e:
        raise SystemExit(f"error: {e}") from None
    bad = summary["first_nonfinite_step"]
    print(f"{summary['steps']} steps, {summary['ms_per_step']:.1f} ms/step on "
          f"{summary['device']}; kinematics: {inp.kinematics}; contact overflow on "
          f"{summary['contact_overflow_steps']} steps" +
          (f"; non-finite from step {bad}, frames written up to it" if bad is not None else ""))
    if res.ood is None:
        print("no out-of-distribution report: the run records no training ranges")
    elif line := ood.warning_line(res.ood):
        print(line)
    print(f"wrote {summary['xdmf']} ({summary['frames_written']} frames) and "
          f"{Path(summary['xdmf']).parent / 'summary.json'}")


if __name__ == "__main__":
    main()
