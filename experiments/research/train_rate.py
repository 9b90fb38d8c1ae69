"""Paired training rates of one `experiments.train` command under two sets of overrides.

Both run alternately on one machine; steps/s are read from each run's log.

    python -m experiments.research.train_rate --before model.scan_unroll=1 [--after ...] [--pairs 3]
        [--before-env NAME=VALUE ...] [--after-env NAME=VALUE ...]
        [--steps 60] [--dataset mbd] [--model maven] [--preset small] [--data data/mbd]
        [--runs runs/train_rate]
        [--out docs/train_rate.json]

(`--before-env MAVEN_JAX_XLA_DEFAULTS=1`: the before runs compile with XLA's own defaults,
`maven_jax.xla`.)

Runs before, after, before, after, ... (`--pairs` of each) so that a drift in the machine's
speed falls on both sides, each a fresh process training `--steps` steps without evaluation.
A run's rate is the median steps/s of its logged intervals after the first (which holds the
compilation; validation is not training time either, `experiments.train`). Writes the JSON
with every run's rate, both medians and their ratio, the commands and the machine.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shlex
import shutil
import statistics
import subprocess
import sys
import time
from pathlib import Path

from experiments.configs import DEFAULTS, check_name, known
from experiments.layout import LOG_NAME, default_data_dir, read_log


def train_command(dataset: str, model: str, preset: str, steps: int, data: Path, run: Path,
                  overrides: list[str]) -> list[str]:
    """One timed run: `steps` steps of the preset, logged every 10, no evaluation."""
    return ["-m", "experiments.train", "--dataset", dataset, "--model", model,
            "--preset", preset, "--steps", str(steps), "--data", str(data), "--run", str(run),
            "--no-eval",
            "--quiet", "--config.train.log_every=10", f"--config.train.checkpoint_every={steps}",
            *[f"--config.{o}" for o in overrides]]


def run_rate(run: Path) -> float:
    """Median steps/s of a finished run's logged intervals, the first one (compile) left out."""
    rates = [e["steps_per_s"] for e in read_log(run / LOG_NAME) if "steps_per_s" in e][1:]
    if not rates:
        raise SystemExit(f"{run / LOG_NAME}: fewer than two logged training intervals; "
                         "pass more --steps")
    return statistics.median(rates)


def device() -> str:
    """The device the runs trained on, asked of a child process: this one leaves the
    accelerator to the runs (a GPU backend here would take their memory)."""
    code = "from experiments.device import device_name; print(device_name())"
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          check=True).stdout.strip()


def parse_args(argv=None) -> argparse.Namespace:
    """The command line, checked; `data` filled with the dataset's default folder."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--before", nargs="*", default=[], metavar="KEY=VALUE",
                   help="config overrides of the 'before' runs (without --config.)")
    p.add_argument("--after", nargs="*", default=[], metavar="KEY=VALUE",
                   help="config overrides of the 'after' runs (default: none, the defaults)")
    p.add_argument("--before-env", nargs="*", default=[], metavar="NAME=VALUE",
                   help="environment variables set for the 'before' runs")
    p.add_argument("--after-env", nargs="*", default=[], metavar="NAME=VALUE",
                   help="environment variables set for the 'after' runs")
    p.add_argument("--pairs", type=int, default=3)
    p.add_argument("--steps", type=int, default=60)
    p.add_argument("--dataset", default=DEFAULTS["dataset"], help=f"one of {known('dataset')}")
    p.add_argument("--model", default=DEFAULTS["model"])
    p.add_argument("--preset", default=DEFAULTS["preset"], help=f"one of {known('preset')}")
    p.add_argument("--data", type=Path, help="dataset folder (default data/DATASET)")
    p.add_argument("--runs", type=Path, default=Path("runs/train_rate"))
    p.add_argument("--out", type=Path, default=Path("docs/train_rate.json"))
    a = p.parse_args(argv)
    try:
        check_name("dataset", a.dataset)
        check_name("model", a.model)
        check_name("preset", a.preset)
    except ValueError as e:
        raise SystemExit(str(e)) from None
    if a.steps < 20 or a.pairs < 1:
        raise SystemExit("--steps must be at least 20 (two logged intervals) and --pairs >= 1")
    a.data = a.data or default_data_dir(a.dataset)
    for name in ("before_env", "after_env"):
        bad = [e for e in getattr(a, name) if "=" not in e or e.startswith("=")]
        if bad:
            raise SystemExit(f"--{name.replace('_', '-')} {bad[0]!r}: give NAME=VALUE")
        setattr(a, name, dict(e.split("=", 1) for e in getattr(a, name)))
    return a


def main(argv=None) -> None:
    a = parse_args(argv)
    sides = {"before": a.before, "after": a.after}
    envs = {"before": a.before_env, "after": a.after_env}
    rates = {side: [] for side in sides}
    commands = {side: shlex.join([*(f"{k}={v}" for k, v in envs[side].items()),
                                  Path(sys.executable).name, *train_command(
        a.dataset, a.model, a.preset, a.steps, a.data, a.runs / side, o)])
        for side, o in sides.items()}
    for i in range(a.pairs):
        for side, overrides in sides.items():
            run = a.runs / f"{side}{i}"
            shutil.rmtree(run, ignore_errors=True)
            t0 = time.perf_counter()
            cmd = train_command(a.dataset, a.model, a.preset, a.steps, a.data, run, overrides)
            done = subprocess.run([sys.executable, *cmd], env={**os.environ, **envs[side]})
            if done.returncode:
                raise SystemExit(f"{run}: training exited with {done.returncode}")
            rates[side].append(run_rate(run))
            print(f"pair {i} {side}: {rates[side][-1]:.3f} steps/s "
                  f"({time.perf_counter() - t0:.0f} s wall)", flush=True)
    median = {side: statistics.median(r) for side, r in rates.items()}
    result = {
        "dataset": a.dataset, "model": a.model, "preset": a.preset, "steps": a.steps,
        "pairs": a.pairs,
        "before": {"overrides": a.before, "env": a.before_env, "command": commands["before"],
                   "steps_per_s": rates["before"], "median": median["before"]},
        "after": {"overrides": a.after, "env": a.after_env, "command": commands["after"],
                  "steps_per_s": rates["after"], "median": median["after"]},
        "speedup": median["after"] / median["before"],
        "pairs_faster": sum(b > f for f, b in zip(rates["before"], rates["after"])),
        "machine": f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores",
        "device": device(),
        "date": time.strftime("%Y-%m-%d %H:%M"),
    }
    a.out.parent.mkdir(parents=True, exist_ok=True)
    a.out.write_text(json.dumps(result, indent=1) + "\n")
    print(f"before {median['before']:.3f}, after {median['after']:.3f} steps/s: "
          f"{result['speedup']:.2f}x ({result['pairs_faster']} of {a.pairs} pairs faster); "
          f"wrote {a.out}")


if __name__ == "__main__":
    main()
