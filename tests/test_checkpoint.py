"""Checkpoints: exact round trip of a training-state pytree, last K + best retention, config
mismatches refused by name, and a process killed while saving leaves only complete checkpoints."""

import os
import signal
import subprocess
import sys
import textwrap
import time

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from experiments.checkpoint import Checkpointer, ConfigMismatch, config_differences
from experiments.configs import get_config


def _state(seed: int):
    params = {"w": jax.random.normal(jax.random.PRNGKey(seed), (4, 3)), "b": jnp.zeros(3)}
    tx = optax.adam(1e-3)
    opt = tx.init(params)
    grads = jax.tree_util.tree_map(jnp.ones_like, params)
    _, opt = tx.update(grads, opt, params)  # non-trivial moments
    return {"step": jnp.int32(seed), "params": params, "opt_state": opt,
            "rng": jax.random.PRNGKey(seed + 100)}


def _assert_trees_equal(a, b):
    assert jax.tree_util.tree_structure(a) == jax.tree_util.tree_structure(b)
    for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def test_round_trip_is_exact(tmp_path):
    config = get_config("mbd", "maven", "tiny").to_dict()
    with Checkpointer(tmp_path, config) as ck:
        ck.save(7, _state(7), valid_loss=1.5)
    with Checkpointer(tmp_path, config) as ck:
        assert ck.latest_step() == 7
        restored = ck.restore(7, _state(0))
    _assert_trees_equal(restored, _state(7))
    assert isinstance(restored["opt_state"][0], optax.ScaleByAdamState)


def test_keeps_last_k_and_the_best(tmp_path):
    config = get_config("mbd", "maven", "tiny").to_dict()
    losses = {1: 5.0, 2: 1.0, 3: 4.0, 4: 3.0, 5: 6.0, 6: 2.0}
    with Checkpointer(tmp_path, config, keep=2) as ck:
        for step, loss in losses.items():
            ck.save(step, _state(step), loss)
        assert ck.all_steps() == [2, 5, 6]  # last two + the lowest validation loss
        assert ck.best_step() == 2
        _assert_trees_equal(ck.restore(2, _state(0)), _state(2))


def test_config_mismatch_is_refused_by_name(tmp_path):
    config = get_config("mbd", "maven", "tiny")
    with Checkpointer(tmp_path, config.to_dict()) as ck:
        ck.save(1, _state(1), 1.0)
    other = get_config("mbd", "maven", "tiny")
    other.model.latent = 32
    other.train.lr_init = 3e-4
    with Checkpointer(tmp_path, other.to_dict()) as ck, pytest.raises(ConfigMismatch) as err:
        ck.restore(1, _state(0))
    assert "model.latent: checkpoint 16, now 32" in str(err.value)
    assert "train.lr_init" in str(err.value)
    cadence = get_config("mbd", "maven", "tiny")
    cadence.train.checkpoint_every = 3  # does not change results: accepted
    cadence.eval.max_trajectories = 2
    assert config_differences(config.to_dict(), cadence.to_dict()) == []
    with Checkpointer(tmp_path, cadence.to_dict()) as ck:
        _assert_trees_equal(ck.restore(1, _state(0)), _state(1))


SAVER = textwrap.dedent("""
    import sys, jax.numpy as jnp
    from experiments.checkpoint import Checkpointer
    ck = Checkpointer(sys.argv[1], {"x": 1}, keep=100)
    for step in range(1, 10**6):
        ck.save(step, {"big": jnp.full((4_000_000,), float(step)), "step": jnp.int32(step)})
""")


def test_kill_while_saving_leaves_complete_checkpoints(tmp_path):
    proc = subprocess.Popen([sys.executable, "-c", SAVER, str(tmp_path)],
                            cwd=os.path.dirname(os.path.dirname(__file__)),
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.time() + 120
        while not (tmp_path / "2").exists() and time.time() < deadline:
            time.sleep(0.02)
        time.sleep(0.15)  # most likely in the middle of writing the next one
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait()
    with Checkpointer(tmp_path, {"x": 1}, keep=100) as ck:
        steps = ck.all_steps()
        assert steps and steps == list(range(1, len(steps) + 1))
        for step in steps:
            raw = ck.restore_raw(step)
            assert int(raw["step"]) == step and np.all(np.asarray(raw["big"]) == step)
