"""Stands in for `python` where a test checks a shell script's commands without running them
(tests/test_bench_gpu.py): `-c CODE ARGS` runs CODE; `-m MODULE ARGS` checks ARGS with MODULE's
own `parse_args` (the checks its `main` makes before any work), appends one JSON line
{"module", "args"} to $STAND_IN_LOG and exits 0, or exits with the parser's one-line error.
Nothing is trained, generated or timed.

- `experiments.train`: "args" also holds the config (the overrides applied); the --run folder
  gets a metrics.json naming the command, where a finished run's metrics would be.
- `experiments.research.train_rate`: the `experiments.train` commands it would run are parsed
  too ("args" gets "train_commands": their configs)."""

from __future__ import annotations

import argparse
import importlib
import json
import os
import sys
from pathlib import Path

# The module whose `parse_args` checks each command line (a package's is in its __main__).
PARSERS = {"experiments.research.benchmark": "experiments.research.benchmark.__main__"}


def _train_config(args: list[str]) -> dict:
    from experiments import train

    a, config = train.parse_args(args)
    return {"args": vars(a), "config": config.to_dict()}


def check(module: str, args: list[str]) -> dict:
    if module == "experiments.train":
        out = _train_config(args)
        run = Path(out["args"]["run"])
        run.mkdir(parents=True, exist_ok=True)
        (run / "metrics.json").write_text(json.dumps({"command": [module, *args]}))
        return out
    parsed = importlib.import_module(PARSERS.get(module, module)).parse_args(args)
    if isinstance(parsed, tuple):  # the namespace beside the benchmark's options, a shard
        parsed = next(x for x in parsed if isinstance(x, argparse.Namespace))
    out = vars(parsed)
    if module == "experiments.research.train_rate":
        from experiments.research import train_rate

        out["train_commands"] = {side: _train_config(train_rate.train_command(
            out["dataset"], out["model"], out["preset"], out["steps"], out["data"],
            out["runs"] / side, out[side])[2:])["config"] for side in ("before", "after")}
    return out


def main(argv: list[str]) -> None:
    if argv[0] == "-c":
        sys.argv = ["-c", *argv[2:]]
        exec(compile(argv[1], "<string>", "exec"), {"__name__": "__main__"})
        return
    if argv[0] != "-m":
        sys.exit(f"python_stand_in: expected -c or -m, got {argv[0]!r}")
    entry = {"module": argv[1], "args": check(argv[1], argv[2:])}
    with open(os.environ["STAND_IN_LOG"], "a") as log:
        log.write(json.dumps(entry, default=str) + "\n")


if __name__ == "__main__":
    main(sys.argv[1:])
