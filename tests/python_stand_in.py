"""Stands in for `python` where a test checks a shell script's commands without running them
(tests/test_bench_gpu.py): `-c CODE ARGS` runs CODE; `-m MODULE ARGS` checks ARGS with MODULE's
own command-line parser, appends one JSON line {"module", "args"} to $STAND_IN_LOG and exits 0,
or exits with the parser's one-line error. Nothing is trained, generated or timed.

- `experiments.train`: `train.parse_args` (the config overrides applied and checked); "args"
  also holds the config; the --run folder gets a metrics.json naming the command, where a
  finished run's metrics would be.
- `experiments.research.benchmark`: its `parse_args` (the model and scene names checked).
- other modules: their `main` up to its `ArgumentParser.parse_args`; for
  `experiments.research.train_rate` the `experiments.train` commands it would run are parsed
  as above too ("args" gets "train_commands": their configs)."""

from __future__ import annotations

import argparse
import importlib
import json
import os
import runpy
import sys
from pathlib import Path


class _Parsed(Exception):
    """Raised by the patched `ArgumentParser.parse_args` with the parsed namespace."""


def _train_config(args: list[str]) -> dict:
    from experiments import train

    a, config = train.parse_args(args)
    return {"args": vars(a), "config": config.to_dict()}


def _main_namespace(module: str, args: list[str]) -> argparse.Namespace:
    parse = argparse.ArgumentParser.parse_args

    def stop(self, argv=None, namespace=None):
        raise _Parsed(parse(self, argv, namespace))

    argparse.ArgumentParser.parse_args = stop
    sys.argv = [module, *args]
    try:
        runpy.run_module(module, run_name="__main__", alter_sys=True)
    except _Parsed as parsed:
        return parsed.args[0]
    finally:
        argparse.ArgumentParser.parse_args = parse
    sys.exit(f"{module}: exited without parsing its arguments")


def check(module: str, args: list[str]) -> dict:
    if module == "experiments.train":
        out = _train_config(args)
        run = Path(out["args"]["run"])
        run.mkdir(parents=True, exist_ok=True)
        (run / "metrics.json").write_text(json.dumps({"command": [module, *args]}))
        return out
    if module == "experiments.research.benchmark":
        _, a = importlib.import_module(f"{module}.__main__").parse_args(args)
        return vars(a)
    out = vars(_main_namespace(module, args))
    if module == "experiments.research.train_rate":
        from experiments.research import train_rate

        data = out["data"] or Path("data") / out["dataset"]
        out["train_commands"] = {side: _train_config(train_rate.train_command(
            out["dataset"], out["model"], out["preset"], out["steps"], data,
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
