"""`maven_jax.xla`: the compiler options of the project's jits, their fallbacks, and that a
function compiled with them computes what `jax.jit` computes."""

from __future__ import annotations

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from maven_jax import xla


@pytest.fixture
def fresh_options(monkeypatch):
    """`compiler_options` decided again under the test's monkeypatches, and again after it."""
    xla.compiler_options.cache_clear()
    yield monkeypatch
    xla.compiler_options.cache_clear()


def _mlp(w1, w2, x):
    """A narrow two-layer MLP with a reduction over 3 components: the shapes YNNPACK took."""
    h = jax.nn.relu(x @ w1)
    return jnp.sum((h @ w2).reshape(x.shape[0], -1, 3) ** 2, -1)


def _inputs():
    rng = np.random.default_rng(0)
    return (jnp.asarray(rng.normal(size=(24, 32)), jnp.float32),
            jnp.asarray(rng.normal(size=(32, 12)), jnp.float32),
            jnp.asarray(rng.normal(size=(512, 24)), jnp.float32))


def test_jit_computes_what_jax_jit_computes_and_without_ynn_fusions():
    """The same values to float32 round-off; jax.jit's program hands work to YNNPACK, this one's
    does not (this XLA knows the option: the CPU default of jax >= 0.10.2)."""
    args = _inputs()
    assert xla.compiler_options() == xla.CPU_OPTIONS
    got, want = xla.jit(_mlp)(*args), jax.jit(_mlp)(*args)
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5)
    assert "__ynn_fusion" in jax.jit(_mlp).lower(*args).compile().as_text()
    assert "__ynn_fusion" not in xla.jit(_mlp).lower(*args).compile().as_text()


def test_a_nested_jit_takes_the_outer_options():
    """jax refuses compiler options on a jit inside another; `jit` is then the plain jit."""
    inner = xla.jit(lambda x: 2.0 * x)
    outer = xla.jit(lambda x: inner(x) + 1.0)
    assert float(outer(jnp.float32(3.0))) == 7.0
    assert float(jax.jit(lambda x: inner(x))(jnp.float32(3.0))) == 6.0


def test_an_option_this_xla_does_not_know_is_left_out(fresh_options):
    fresh_options.setattr(xla, "CPU_OPTIONS", {"xla_cpu_no_such_option_anywhere": ""})
    assert xla.compiler_options() == {}
    assert float(xla.jit(lambda x: x + 1.0)(jnp.float32(1.0))) == 2.0


def test_the_users_xla_flags_win(fresh_options):
    """An option the user sets in XLA_FLAGS is not overridden."""
    fresh_options.setenv("XLA_FLAGS", "--xla_cpu_experimental_ynn_fusion_type=dot")
    assert "xla_cpu_experimental_ynn_fusion_type" not in xla.compiler_options()


def test_xla_defaults_on_request(fresh_options):
    fresh_options.setenv(xla.DEFAULTS_ENV, "1")
    assert xla.compiler_options() == {}


@pytest.mark.slow  # compiles and times two rollouts of a benchmark scene
def test_the_paired_timing_script_writes_both_programs_rows(tmp_path):
    """`experiments.research.xla_options`: per (model, scene) both medians, their ratio, and the
    two rollouts within round-off of each other."""
    from experiments.research import xla_options

    out = tmp_path / "xla.json"
    result = xla_options.main(["--models", "mgn@8x1", "--scenes", "mbd", "--steps", "2",
                               "--repeats", "1", "--out", str(out)])
    assert json.loads(out.read_text()) == result
    (row,) = result["rows"]
    assert row["speedup"] == pytest.approx(row["ms_per_step_defaults"]
                                           / row["ms_per_step_options"])
    assert 0.0 <= row["max_abs_dpos"] < 1e-3
    assert result["options"] == xla.CPU_OPTIONS
