"""`python -m experiments.research.benchmark [--quick]` (`make bench [QUICK=1]`): the command
line; `--report-only` rewrites the page from its JSON (after the study's rows changed)."""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence
from pathlib import Path

import jax

from experiments.research.benchmark import report
from experiments.research.benchmark.records import Options, parse_model, run
from experiments.research.benchmark.scenes import SCENES
from maven_jax.models import REGISTRY

# --quick: every paper-size model on mbd, the small preset and the Pareto front's MAVEN on mbd,
# MAVEN and MGN on dp, MAVEN on cg, the defaults (MAVEN 32 x 3, MGN 42 x 3) on every family (the
# page's speed against error); short repeats.
QUICK = dict(rollout_steps=5, repeats=5, train_steps=1,
             jobs=(("maven", "mbd"), ("maven@48x4", "mbd"), ("maven@32x3", "mbd"), ("mgn", "mbd"),
                   ("mgn@42x3", "mbd"), ("fignet", "mbd"), ("gt", "mbd"), ("hcmt", "mbd"),
                   ("hood", "mbd"), ("maven", "dp"), ("mgn", "dp"), ("maven@32x3", "dp"),
                   ("mgn@42x3", "dp"), ("maven", "cg"), ("maven@32x3", "cg"), ("mgn@42x3", "cg")))


def parse_args(argv: Sequence[str] | None = None) -> tuple[Options, argparse.Namespace]:
    p = argparse.ArgumentParser(prog="python -m experiments.research.benchmark",
                                description="Speed benchmark of the learned simulators.")
    p.add_argument("--quick", action="store_true",
                   help="short repeats on the jobs " + ", ".join(f"{m} on {s}"
                                                                 for m, s in QUICK["jobs"]))
    p.add_argument("--models", help="comma list of NAME or NAME@LATENTxLAYERS (e.g. maven@48x4); "
                                    "with --scenes replaces the default (model, scene) jobs")
    p.add_argument("--scenes", help=f"comma list among {', '.join(SCENES)}")
    p.add_argument("--rollout-steps", type=int)
    p.add_argument("--repeats", type=int)
    p.add_argument("--train-steps", type=int)
    p.add_argument("--fem-steps", type=int,
                   help="time the ground-truth solver's first N load steps (default: the whole "
                        "trajectory; 0: skip the solver)")
    p.add_argument("--latent", type=int, help="override every model's width")
    p.add_argument("--layers", type=int, help="override every model's depth")
    p.add_argument("--out-json", type=Path, default=Path("docs/benchmarks.json"))
    p.add_argument("--out-md", type=Path, default=Path("docs/benchmarks.md"))
    p.add_argument("--report-only", action="store_true",
                   help="rewrite --out-md from --out-json and the docs/study.json beside it "
                        "(the speed against error), measuring nothing")
    a = p.parse_args(argv)
    base = Options()._asdict() | (QUICK if a.quick else {})
    if a.models or a.scenes:
        models = tuple(a.models.split(",")) if a.models else tuple(REGISTRY)
        scenes = tuple(a.scenes.split(",")) if a.scenes else tuple(SCENES)
        for m in models:
            try:
                parse_model(m)
            except ValueError as err:
                p.error(str(err))
        bad = [n for n in scenes if n not in SCENES]
        if bad:
            p.error(f"unknown scene {bad[0]!r}; known: {', '.join(SCENES)}")
        base["jobs"] = tuple((m, s) for s in scenes for m in models)
    given = {k: getattr(a, k) for k in ("rollout_steps", "repeats", "train_steps", "fem_steps",
                                        "latent", "layers") if getattr(a, k) is not None}
    return Options(**(base | given)), a


def main(argv: Sequence[str] | None = None) -> dict:
    argv = sys.argv[1:] if argv is None else list(argv)
    opts, a = parse_args(argv)
    if a.report_only:
        result = json.loads(a.out_json.read_text())
        report.write_outputs(result, None, a.out_md)
        print(f"wrote {a.out_md} from {a.out_json}")
        return result
    jax.config.update("jax_enable_compilation_cache", False)  # cold compiles: honest compile_s
    command = " ".join(["python -m experiments.research.benchmark", *argv])
    result = run(opts, a.out_json, a.out_md, command)
    print(f"wrote {a.out_json} and {a.out_md}")
    return result


if __name__ == "__main__":
    main()
