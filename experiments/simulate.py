"""Simulate a part nobody has simulated: a trained run on your own mesh and tool motion.

A trained (or shipped) run on a user's own mesh and tool motion, or on a dataset trajectory
rolled out past its stored end.

    python -m experiments.simulate [--run RUN | pretrained:NAME] [--scene scene.json] [--steps N]
    python -m experiments.simulate --from DATA:split:k [--steps N] [--kinematics hold|extrapolate]
    python -m experiments.simulate --pack RUN --name NAME        # ship a run inside the package

The run is opened by `experiments.shipped` (a run folder or `pretrained:NAME`, verified; `--pack`
ships one), the scene file or dataset trajectory read by `experiments.scene_file` into the
padded scene, initial state and scripted positions; here the run's `Simulator.rollout`, jitted,
rolls it out piece by piece (`Rollout`), each piece written as it comes (`Output`): memory is
bounded by one piece, not by the step count. Output: an XDMF time series for ParaView and a
JSON summary. A scene that does not fit the run (units, node types, size), or whose output would
not fit on the disk, is refused in one line before the rollout starts.
"""

from __future__ import annotations

import argparse
import json
import shutil
import time
from collections.abc import Iterator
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
    piece_steps,
)
from experiments.shipped import DEFAULT_RUN, PRETRAINED, Run, open_run, pack_run
from maven_jax.cache import enable_compilation_cache
from maven_jax.data import DatasetError
from maven_jax.io import TrajectoryWriter
from maven_jax.simulator import State


class Steps(NamedTuple):
    """Steps of a rollout on the host: their frames of the real vertices, per-step info."""

    pos: np.ndarray  # [n,V,3] float64, the scene's coordinates in the run's length unit
    fields: np.ndarray  # [n,V,nf]
    finite: np.ndarray  # [n] bool
    num_contacts: np.ndarray  # [n] int
    contact_overflow: np.ndarray  # [n] int


# A rollout on the host: `Steps`' fields over every step (frames 2..), then its ms/step, the
# first piece's seconds (compile_s) and `ood`, the `experiments.ood.report` of the rollout (None:
# the run has no ranges).
Result = NamedTuple("Result", [*Steps.__annotations__.items(), ("ms_per_step", float),
                               ("compile_s", float), ("ood", "dict | None")])


class Rollout:
    """The run's jitted `Simulator.rollout` of `inp`, piece by piece: iterating gives each
    piece's `Steps` (`piece_steps` steps: CHUNKS equal pieces, at most PIECE_STEPS each, so a
    progress bar moves and a long rollout holds one piece at a time; the last padded by
    repeating its final script frame, so one shape compiles), the state carried across. The
    scripted positions are made per piece too (`Script.piece`). After a piece with a non-finite
    step the rollout stops (every later step would be too). `compile_s`: the first piece's
    first call (compilation, or none for a shape compiled before, plus one piece);
    `ms_per_step`: the rollout calls after it, the host's work between them (writing, the
    out-of-distribution report) left out. `steps` counts the steps rolled out so far, `ood` is
    the `experiments.ood` report of them (None: the run has no ranges, or no finite step)."""

    def __init__(self, run: Run, inp: SceneInput, progress: bool = True) -> None:
        self.run, self.inp, self.progress = run, inp, progress
        self.size = piece_steps(len(inp.kinematic_positions), len(inp.new_id))
        self.compile_s, self.run_s, self.steps = 0.0, 0.0, 0
        self._report = (None if run.ranges is None else
                        ood.RolloutReport(run.sim, run.variables, run.ranges, inp.scene))

    @property
    def ms_per_step(self) -> float:
        return 1e3 * self.run_s / max(self.steps, 1)

    @property
    def ood(self) -> dict | None:
        return None if self._report is None else self._report.result()

    def __iter__(self) -> Iterator[Steps]:
        inp, size, rollout = self.inp, self.size, self.run.rollout
        kin, steps = inp.kinematic_positions, len(inp.kinematic_positions)
        variables, scene = jax.device_put((self.run.variables, inp.scene))
        state = inp.state  # host arrays for every piece: one argument kind, one compilation
        first = kin.piece(0, size)
        t0 = time.perf_counter()
        jax.block_until_ready(rollout(variables, scene, state, first))
        self.compile_s = time.perf_counter() - t0
        if self._report is not None:
            self._report.add(np.stack([state.prev_pos, state.pos]),
                             np.stack([state.fields, state.fields]))
        rows = inp.new_id  # the file's vertex order
        with tqdm.tqdm(total=steps, desc="rollout", unit="step",
                       disable=not self.progress) as bar:
            for start in range(0, steps, size):
                script = first if start == 0 else kin.piece(start, size)
                t0 = time.perf_counter()
                traj, info = jax.device_get(rollout(variables, scene, state, script))
                self.run_s += time.perf_counter() - t0
                prev = traj.pos[-2] if size > 1 else state.pos
                state = State(prev_pos=prev, pos=traj.pos[-1], fields=traj.fields[-1])
                n = min(size, steps - start)
                finite = info.finite[:n]
                if self._report is not None:
                    good = n if finite.all() else int(np.argmin(finite))
                    self._report.add(traj.pos[:good], traj.fields[:good])
                self.steps += n
                bar.update(n)
                yield Steps(traj.pos[:n, rows] + inp.origin, traj.fields[:n, rows], finite,
                            info.num_contacts[:n], info.contact_overflow[:n])
                if not finite.all():
                    break


def simulate(run: Run, inp: SceneInput, progress: bool = True) -> Result:
    """`Rollout` of `inp`, every step held in memory (a short rollout; a long one is written
    piece by piece by `simulate_to`)."""
    roll = Rollout(run, inp, progress)
    parts = list(roll)
    cat = lambda k: np.concatenate([p[k] for p in parts])  # noqa: E731
    return Result(*(cat(k) for k in range(len(Steps._fields))), roll.ms_per_step,
                  roll.compile_s, roll.ood)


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


FRAME_BYTES = 4096  # per frame, beyond its arrays: its XML in the .xdmf (1.2 kB) and its six
#                    datasets' HDF5 headers (2.4 kB; examples/bend, 100 to 100,000 frames)


def output_bytes(inp: SceneInput, num_fields: int) -> int:
    """About the size of `write_output`'s files: per vertex and frame float64 displacements,
    positions, the fields and the contact count and an int32 node type, per frame FRAME_BYTES,
    and the rest mesh once."""
    traj = inp.trajectory
    frames = len(inp.kinematic_positions) + 2
    vertices = traj["mesh_pos"].shape[0]
    mesh = 8 * (3 * vertices + sum(traj[k].size for k in ("cells_tet", "cells_hex",
                                                          "obstacle_facets")))
    return frames * (vertices * ((6 + num_fields + 1) * 8 + 4) + FRAME_BYTES) + mesh


def check_disk(out: Path, inp: SceneInput, num_fields: int) -> None:
    """Refuse in one line, before the rollout, an output that would not fit on the disk of
    `out` (`output_bytes`)."""
    need = output_bytes(inp, num_fields)
    where = next(p for p in [out, *out.parents] if p.exists())
    free = shutil.disk_usage(where).free
    if need > free:
        raise RunError(f"{out}: the rollout's output needs about {need / 2**30:.2f} GiB, "
                       f"{free / 2**30:.2f} GiB is free on that disk; give fewer --steps or "
                       f"another --out")


class Output:
    """OUT/rollout.xdmf (+ .h5) and OUT/summary.json of a rollout, written piece by piece:
    `add` each piece's `Steps` as they come (the frames go to the file at once, frames 0 and 1
    the input frames, up to the first non-finite step, excluded), `finish` writes the summary.
    Frames in the scene's length unit: `displacement` from rest, `position`, the run's fields,
    and `step_contacts` (contact pairs of the step into the frame; 0 for the input frames)."""

    def __init__(self, out: str | Path, run: Run, inp: SceneInput) -> None:
        self.out, self.run, self.inp = Path(out), run, inp
        self.out.mkdir(parents=True, exist_ok=True)
        traj = inp.trajectory
        self.scale = 1.0 / inp.length_factor
        rest = {"mesh_pos": self.scale * (traj["mesh_pos"].astype(np.float64) + inp.origin),
                **{k: traj[k] for k in ("node_type", "cells_tet", "cells_hex",
                                        "obstacle_facets")}}
        self.writer = TrajectoryWriter(self.out / "rollout.xdmf", rest, run.dataset.dt)
        self.names = run.spec.fields
        self.frames = 0
        self.first_nonfinite: int | None = None
        self.num_contacts: list[int] = []
        self.overflow_steps = self.overflow_pairs = 0
        self._write(self.scale * (traj["world_pos"][:2] + inp.origin),
                    {name: traj[name][:2] for name in self.names}, np.zeros(2, np.int64))

    def _write(self, world: np.ndarray, fields: dict, contacts: np.ndarray) -> None:
        self.writer.append(world, fields,
                           frame_data={"position": world, "step_contacts": contacts})
        self.frames += len(world)

    def add(self, steps: Steps) -> None:
        """The next steps of the rollout."""
        self.num_contacts += steps.num_contacts.tolist()
        self.overflow_steps += int(np.sum(steps.contact_overflow > 0))
        self.overflow_pairs += int(np.sum(steps.contact_overflow))
        if self.first_nonfinite is not None:
            return
        good = len(steps.finite) if steps.finite.all() else int(np.argmin(steps.finite))
        if good:
            self._write(self.scale * steps.pos[:good],
                        {name: steps.fields[:good, :, k:k + 1]
                         for k, name in enumerate(self.names)}, steps.num_contacts[:good])
        if good < len(steps.finite):
            self.first_nonfinite = self.frames - 2

    def finish(self, ms_per_step: float, compile_s: float, report: dict | None) -> dict:
        """Close the files, write OUT/summary.json; returns the summary."""
        self.writer.close()
        run, inp = self.run, self.inp
        summary = {
            "run": str(run.path), "checkpoint_step": run.step, "model": run.config.model.name,
            "source": inp.source, "steps": len(inp.kinematic_positions),
            "frames_written": self.frames, "first_nonfinite_step": self.first_nonfinite,
            "ms_per_step": ms_per_step, "compile_s": compile_s, "device": device_name(),
            "kinematics": inp.kinematics,
            "contact_overflow_steps": self.overflow_steps,
            "contact_overflow_pairs": self.overflow_pairs,
            "num_contacts": self.num_contacts,
            "units": {"length": inp.length_unit, "length_factor": inp.length_factor,
                      "run": run.dataset.meta["units"]},
            "fields": list(self.names), "notes": inp.notes, "xdmf": str(self.writer.path),
            "out_of_distribution": report,
        }
        (self.out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
        return summary


def write_output(out: str | Path, run: Run, inp: SceneInput, res: Result) -> dict:
    """OUT/rollout.xdmf (+ .h5) and OUT/summary.json of a rollout held in memory (`simulate`;
    see `Output`); returns the summary."""
    output = Output(out, run, inp)
    output.add(Steps(*res[:len(Steps._fields)]))
    return output.finish(res.ms_per_step, res.compile_s, res.ood)


def simulate_to(out: str | Path, run: Run, inp: SceneInput, progress: bool = True
                ) -> tuple[dict, dict | None]:
    """The rollout of `inp` written to `out` piece by piece as it goes (`Rollout`, `Output`):
    memory bounded by a piece, not by the step count. Returns (summary, the OOD report)."""
    roll = Rollout(run, inp, progress)
    output = Output(out, run, inp)
    try:
        for steps in roll:
            output.add(steps)
    finally:
        output.writer.close()  # the files end with the frames written (an interrupted run too)
    report = roll.ood
    return output.finish(roll.ms_per_step, roll.compile_s, report), report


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
                   help="rollout steps (default: the scene's, or the trajectory's stored "
                        "length); any number: the rollout is written piece by piece, its "
                        "memory that of one piece; refused in one line when its output would "
                        "not fit on the disk (the estimate given)")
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
        summary, report = simulate_to(out, run, inp, progress=not args.quiet)
    except (DatasetError, CheckpointError, ConfigMismatch, RunError) as e:
        raise SystemExit(f"error: {e}") from None
    bad = summary["first_nonfinite_step"]
    print(f"{summary['steps']} steps, {summary['ms_per_step']:.1f} ms/step on "
          f"{summary['device']}; kinematics: {inp.kinematics}; contact overflow on "
          f"{summary['contact_overflow_steps']} steps" +
          (f"; non-finite from step {bad}, frames written up to it" if bad is not None else ""))
    if report is None:
        print("no out-of-distribution report: " + ("the run records no training ranges"
                                                   if run.ranges is None else
                                                   "the first step is non-finite"))
    elif line := ood.warning_line(report):
        print(line)
    print(f"wrote {summary['xdmf']} ({summary['frames_written']} frames) and "
          f"{Path(summary['xdmf']).parent / 'summary.json'}")


if __name__ == "__main__":
    main()
