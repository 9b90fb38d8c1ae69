"""The XLA compiler options of every jitted function of the project (one place).

On the CPU, XLA hands dots and reductions, with the elementwise work around them, to YNNPACK
("YNN fusions"). For the narrow [rows, 32-128] products and the short reductions over
coordinates and element slots of these models, those fusions run about 2x slower than XLA's own
loops (docs/perf_findings.md, "The rollout on the CPU without YNNPACK fusions"), so `jit`
compiles without them. The option is experimental: an XLA that does not know it refuses it, and
then `jit` compiles with the defaults. An option the user puts in `XLA_FLAGS` wins, and
`MAVEN_JAX_XLA_DEFAULTS=1` in the environment keeps all of XLA's defaults; other backends get
no option.

    from maven_jax.xla import jit
    traj, info = jit(sim.rollout)(variables, scene, initial_state, kinematic_positions)
"""

from __future__ import annotations

import functools
import os
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp

# XLA DebugOptions field -> value, on the CPU backend
CPU_OPTIONS = {"xla_cpu_experimental_ynn_fusion_type": ""}
DEFAULTS_ENV = "MAVEN_JAX_XLA_DEFAULTS"  # "1": compile with XLA's defaults


@functools.cache
def compiler_options() -> dict[str, Any]:
    """The options `jit` compiles with on this backend: CPU_OPTIONS on a CPU whose XLA accepts
    them (one tiny compile decides) without its own setting of them in `XLA_FLAGS`; else {}."""
    if jax.default_backend() != "cpu" or os.environ.get(DEFAULTS_ENV) == "1":
        return {}
    flags = os.environ.get("XLA_FLAGS", "")
    options = {k: v for k, v in CPU_OPTIONS.items() if f"--{k}" not in flags}
    try:
        jax.jit(lambda x: x + 1, compiler_options=options).lower(jnp.zeros(())).compile()
    except jax.errors.JaxRuntimeError:  # an XLA without these options
        return {}
    return options


class _Jitted:
    """`jax.jit(fn, **kwargs)` with `compiler_options()`, built at the first use (so importing a
    module that jits at definition does not start a backend); attributes (`lower`, `eval_shape`,
    ...) go to it. Called inside another jit (traced arguments), where jax takes no compiler
    options, it is the plain `jax.jit(fn, **kwargs)`: the outer jit's options apply."""

    def __init__(self, fn: Callable, kwargs: dict):
        functools.update_wrapper(self, fn)
        self._fn, self._kwargs, self._jitted, self._nested = fn, kwargs, None, None

    def _get(self):
        if self._jitted is None:
            self._jitted = jax.jit(self._fn, compiler_options=compiler_options() or None,
                                   **self._kwargs)
        return self._jitted

    def __call__(self, *args, **kwargs):
        if any(isinstance(x, jax.core.Tracer) for x in jax.tree_util.tree_leaves((args, kwargs))):
            if self._nested is None:
                self._nested = jax.jit(self._fn, **self._kwargs)
            return self._nested(*args, **kwargs)
        return self._get()(*args, **kwargs)

    def __getattr__(self, name: str):
        return getattr(self._get(), name)


def jit(fn: Callable, **kwargs) -> Callable:
    """`jax.jit(fn, **kwargs)` compiled with `compiler_options()`; a decorator as well
    (`functools.partial(jit, static_argnames=...)`)."""
    return _Jitted(fn, kwargs)
