#!/usr/bin/env bash
# Speed benchmark on a GPU machine in one short call (a few minutes): MAVEN and MGN (override
# with MODELS=...) at paper sizes on the MBD-, DP- and CG-size scenes, quick settings, no
# ground-truth solver (it runs on the CPU and is measured by `make bench`). Writes
# docs/benchmarks_gpu.json and docs/benchmarks_gpu.md with the GPU named in every record.
#
# Needs a CUDA build of jaxlib matching jax 0.10.2 in the environment, e.g.
#   .venv/bin/pip install "jax[cuda12]==0.10.2"
# (not in pyproject.toml: the project's default install is CPU-only). The script stops with a
# one-line message when jax does not see a GPU.
#
# Usage: experiments/bench_gpu.sh [extra benchmark flags], env PY=python MODELS=... SCENES=...
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PY:-.venv/bin/python}
[ -x "$PY" ] || PY=python3
"$PY" -c 'import jax, sys
backend = jax.default_backend()
if backend != "gpu":
    sys.exit(f"bench_gpu.sh: jax backend is {backend!r}, not gpu (install a CUDA jaxlib)")
print("GPU:", jax.devices()[0].device_kind)'
exec timeout "${BENCH_TIMEOUT:-540}" "$PY" -m experiments.benchmark --quick --fem-steps 0 \
  --models "${MODELS:-maven,mgn}" --scenes "${SCENES:-mbd,dp,cg}" \
  --out-json docs/benchmarks_gpu.json --out-md docs/benchmarks_gpu.md "$@"
