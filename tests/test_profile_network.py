"""The profiling tool: a traced matmul shows up as a dot op, and fused ops map to their source."""

import re

import jax
import jax.numpy as jnp
import pytest

from experiments.research import profile_network as prof


def test_a_traced_matmul_is_a_dot_op_with_its_source():
    f = jax.jit(lambda a, b: jnp.tanh(a @ b))
    args = (jnp.ones((256, 96)), jnp.ones((96, 96)))
    total = prof.op_times(f, args, calls=2)
    dots = [op for op in total if prof._DOT.match(op)]
    assert dots and all(total[op] > 0 for op in dots)
    kinds, count = prof.by_kind(total)
    assert kinds["dot"] + kinds["ynn_fusion"] == pytest.approx(sum(total[op] for op in dots))
    assert sum(kinds.values()) == pytest.approx(sum(total.values()))
    assert sum(count.values()) == len(total)
    sources = prof.op_sources(f.lower(*args).compile().as_text())
    assert any(s.startswith("f32[256,96] ") and "dot_general" in s
               for op, s in sources.items() if op in dots)


def test_training_step_parts_are_each_timed(profile_training_step, capsys):
    """`--train B --microbatch M`: every part of the training step, gradients M windows at a
    time, is timed (no timing is compared: the figures belong to docs/perf_findings.md), then
    the gradient's ops by kind."""
    profile_training_step(["--model", "maven@8x1", "--train", "2", "--microbatch", "1",
                           "--calls", "2", "--top", "3"])
    out = capsys.readouterr().out
    ms = {m.group(2): float(m.group(1))
          for m in re.finditer(r"^ *([\d.]+) ms  ([a-z +]+)$", out, re.MULTILINE)}
    parts = ("features + contact search", "network forward", "network gradient", "loss",
             "loss value and gradient", "whole training step")
    assert set(parts) <= set(ms), out
    assert all(ms[p] > 0 for p in parts), ms
    assert "training step at batch 2, microbatch 1" in out
    assert "ms of op (thread) time per call" in out and "by op kind (" in out
