"""JAX's persistent compilation cache for the project's command-line programs (train, evaluate,
the generator and its workers; the library itself never sets it): a step, a rollout or a solver
kernel of one shape compiles once per machine instead of once per process."""

from __future__ import annotations

import os
from pathlib import Path

import jax

DEFAULT_DIR = Path.home() / ".cache" / "maven_jax" / "xla"


def enable_compilation_cache(min_compile_s: float | None = None) -> None:
    """Cache compiled programs in `$JAX_COMPILATION_CACHE_DIR` (JAX's own variable) or
    ~/.cache/maven_jax/xla; with `min_compile_s`, also programs that compiled that fast."""
    if not os.environ.get("JAX_COMPILATION_CACHE_DIR"):
        jax.config.update("jax_compilation_cache_dir", str(DEFAULT_DIR))
    if min_compile_s is not None:
        jax.config.update("jax_persistent_cache_min_compile_time_secs", min_compile_s)
