"""The error that bfloat16 matrix products cost a trained model, on its test rollouts.

The network's products in float32 and in bfloat16 (`model.matmul_dtype`), both against the truth.

    python -m experiments.research.mixed_precision --runs RUN[,RUN...]
        [--out docs/mixed_precision.json]

Each run is rolled out on its own test split twice from the same checkpoint (the best by
validation rollout error), once per matmul dtype; the rest of the network (parameters,
LayerNorm, aggregations, normalisers) is float32 both times. On a CPU the bfloat16 products are
emulated (XLA rounds the operands), so the errors are those a GPU's bfloat16 tensor cores give;
the speed is not. Writes per run and field the RMSE-50 and RMSE-ALL (x10³, docs/metrics.md) of
both and their ratio, and the mean ratio over runs.
"""

from __future__ import annotations

import argparse
import json
import statistics
from pathlib import Path

from experiments import evaluate
from experiments.checkpoint import CheckpointError, ConfigMismatch
from experiments.layout import RunError, load_run
from maven_jax.data import DatasetError
from maven_jax.nn import MATMUL_DTYPES
from maven_jax.simulator import Simulator


def run_errors(run: Path, progress: bool = True) -> dict:
    """{dtype: {"rmse_50": {field: x}, "rmse_all": ...}} of one run's test rollouts."""
    config, ds, spec, sim, variables, step = load_run(run)
    episodes = evaluate.evaluated_episodes(config, ds, spec, sim, progress)
    out = {"run": str(run), "model": config.model.name, "seed": config.train.seed,
           "checkpoint_step": int(step), "num_trajectories": len(episodes)}
    for dtype in MATMUL_DTYPES:
        s = Simulator(sim.config._replace(matmul_dtype=dtype), spec)
        _, errors = evaluate.rollout_split(s, variables, episodes, spec.fields, progress)
        summary = evaluate.summarize(errors, spec.fields)
        out[dtype] = {k: summary[k] for k in ("rmse_50", "rmse_all")}
        out[dtype]["nonfinite_rollouts"] = sum(e is None for e in errors.model)
    out["ratio"] = {k: {f: out["bfloat16"][k][f] / out["float32"][k][f]
                        for f in out["float32"][k]} for k in ("rmse_50", "rmse_all")}
    return out


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--runs", required=True, help="comma list of run folders")
    p.add_argument("--out", type=Path, default=Path("docs/mixed_precision.json"))
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    a = p.parse_args(argv)
    results = []
    try:
        for run in a.runs.split(","):
            results.append(run_errors(Path(run), not a.quiet))
            pos = {k: [results[-1][d][k]["pos"] for d in MATMUL_DTYPES]
                   for k in ("rmse_50", "rmse_all")}
            print(f"{run}: pos RMSE-50 {pos['rmse_50'][0]:.1f} -> {pos['rmse_50'][1]:.1f}, "
                  f"ALL {pos['rmse_all'][0]:.1f} -> {pos['rmse_all'][1]:.1f} "
                  f"(float32 -> bfloat16)", flush=True)
    except (DatasetError, CheckpointError, ConfigMismatch, RunError) as e:
        raise SystemExit(f"error: {e}") from None
    mean_ratio = {k: {f: statistics.mean(r["ratio"][k][f] for r in results)
                      for f in results[0]["ratio"][k]} for k in ("rmse_50", "rmse_all")}
    a.out.parent.mkdir(parents=True, exist_ok=True)
    a.out.write_text(json.dumps({"runs": results, "mean_ratio": mean_ratio}, indent=1) + "\n")
    print(f"mean bfloat16 / float32 ratio, pos: 50 steps {mean_ratio['rmse_50']['pos']:.3f}, "
          f"whole rollout {mean_ratio['rmse_all']['pos']:.3f}; wrote {a.out}")


if __name__ == "__main__":
    main()
