"""The profiling tool: a traced matmul shows up as a dot op, and fused ops map to their source."""

import jax
import jax.numpy as jnp

from experiments import profile_network as prof


def test_a_traced_matmul_is_a_dot_op_with_its_source():
    f = jax.jit(lambda a, b: jnp.tanh(a @ b))
    args = (jnp.ones((256, 96)), jnp.ones((96, 96)))
    total = prof.op_times(f, args, calls=2)
    dots = [op for op in total if prof._DOT.match(op)]
    assert dots and all(total[op] > 0 for op in dots)
    sources = prof.op_sources(f.lower(*args).compile().as_text())
    assert any(s.startswith("f32[256,96] ") and "dot_general" in s
               for op, s in sources.items() if op in dots)
