"""Checkpoints: exact round trip of a training-state pytree, last K + best retention, config
mismatches refused by name, and a process killed while saving leaves only complete checkpoints."""

import json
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

from experiments import checkpoint
from experiments.checkpoint import (
    FILES_NAME,
    Checkpointer,
    CheckpointError,
    ConfigMismatch,
    config_differences,
)
from experiments.configs import ADDED_KEYS, config_from_dict, get_config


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
        ck.save(7, _state(7), valid_score=1.5)
    with Checkpointer(tmp_path, config) as ck:
        assert ck.latest_step() == 7
        restored = ck.restore(7, _state(0))
    _assert_trees_equal(restored, _state(7))
    assert isinstance(restored["opt_state"][0], optax.ScaleByAdamState)


SCORES = {1: 5.0, 2: 1.0, 3: 4.0, 4: 3.0, 5: 6.0, 6: 2.0}  # validation rollout errors


def test_keeps_last_k_and_the_best(tmp_path):
    config = get_config("mbd", "maven", "tiny").to_dict()
    with Checkpointer(tmp_path, config, keep=2) as ck:
        for step, score in SCORES.items():
            ck.save(step, _state(step), score)
        assert ck.all_steps() == [2, 5, 6]  # last two + the lowest validation rollout error
        assert ck.best_step() == 2
        _assert_trees_equal(ck.restore(2, _state(0)), _state(2))
    stored = json.loads((tmp_path / "6" / "metrics" / "metrics").read_text())
    assert stored == {"valid_score": 2.0}  # named as in the training log


def test_checkpoints_that_stored_the_score_as_valid_loss_still_rank(tmp_path, monkeypatch):
    """Steps 1-3 saved as the code before the rename saved them (the score under `valid_loss`),
    4-6 as now: one ranking over both, as if all had one name, and the old ones restore."""
    config = get_config("mbd", "maven", "tiny").to_dict()
    with monkeypatch.context() as m:
        m.setattr(checkpoint, "VALID_KEY", "valid_loss")
        with Checkpointer(tmp_path, config, keep=2) as ck:
            for step in (1, 2, 3):
                ck.save(step, _state(step), SCORES[step])
    assert json.loads((tmp_path / "2" / "metrics" / "metrics").read_text()) == {"valid_loss": 1.0}
    with Checkpointer(tmp_path, config, keep=2) as ck:
        assert ck.best_step() == 2
        for step in (4, 5, 6):
            ck.save(step, _state(step), SCORES[step])
        assert ck.all_steps() == [2, 5, 6] and ck.best_step() == 2
    with Checkpointer(tmp_path, config, keep=2) as ck:
        assert ck.best_step() == 2
        _assert_trees_equal(ck.restore(2, _state(0)), _state(2))


def test_config_mismatch_is_refused_by_name(tmp_path):
    config = get_config("mbd", "maven", "tiny")
    with Checkpointer(tmp_path, config.to_dict()) as ck:
        ck.save(1, _state(1), 1.0)
    other = get_config("mbd", "maven", "tiny")
    other.model.latent = 32
    other.train.lr_init = 3e-4
    other.train.steps = 60  # a new total is not a mismatch (a resume continues to it)
    with Checkpointer(tmp_path, other.to_dict()) as ck, pytest.raises(ConfigMismatch) as err:
        ck.restore(1, _state(0))
    assert str(err.value).endswith("config: model.latent: checkpoint 16, now 32; "
                                   "train.lr_init: checkpoint 0.0001, now 0.0003")
    cadence = get_config("mbd", "maven", "tiny")
    cadence.train.checkpoint_every = 3  # does not change results: accepted
    cadence.eval.max_trajectories = 2
    cadence.train.steps, cadence.train.steps_changes = 60, ((1, 30),)  # the learning-rate rule
    assert config_differences(config.to_dict(), cadence.to_dict()) == []
    with Checkpointer(tmp_path, cadence.to_dict()) as ck:
        _assert_trees_equal(ck.restore(1, _state(0)), _state(1))


def test_a_config_written_before_a_key_existed_reads_it_as_it_was_trained():
    """A run or checkpoint config from before `ADDED_KEYS` existed: no scripted fit (although
    mbd's default now has it), the looped scan, float32 products, 1-hidden-layer processor MLPs,
    every scene in its own padding bucket, the whole batch's gradient at once."""
    old = get_config("mbd", "maven", "tiny").to_dict()
    for key in ADDED_KEYS:
        group, leaf = key.split(".")
        del old[group][leaf]
    config = config_from_dict(old)
    assert (config.model.scripted_fit, config.model.scan_unroll, config.model.matmul_dtype,
            config.model.processor_mlp_layers, config.data.max_buckets,
            config.train.microbatch) == (False, 1, "float32", 1, 0, 0)
    assert get_config("mbd", "maven", "tiny").model.scripted_fit  # what a new run gets
    assert config_differences(old, config.to_dict()) == []
    now = get_config("mbd", "maven", "tiny").to_dict()
    assert config_differences(old, now) == ["data.max_buckets: checkpoint 0, now 3",
                                            "model.scripted_fit: checkpoint False, now True"]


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


def _flip_byte(path, offset):
    raw = bytearray(path.read_bytes())
    raw[offset % len(raw)] ^= 0x01
    path.write_bytes(bytes(raw))


DAMAGE = {
    "flip_data": lambda d: [_flip_byte(p, k * 37) for k, p in enumerate(
        sorted((d / "state").rglob("d/*")))],
    "no_metadata": lambda d: (d / "state" / "_METADATA").unlink(),
    "no_state": lambda d: __import__("shutil").rmtree(d / "state"),
    "no_config": lambda d: __import__("shutil").rmtree(d / "config"),
    "bad_json": lambda d: (d / "config" / "metadata").write_text("{not json"),
    "no_checksums": lambda d: __import__("shutil").rmtree(d / "checksums"),
    "config_edit": lambda d: (d / "config" / "metadata").write_text(
        (d / "config" / "metadata").read_text().replace('"x": 1', '"x": 2')),
}


@pytest.mark.parametrize("damage", sorted(DAMAGE))
def test_damaged_latest_checkpoint_falls_back_to_the_newest_intact(tmp_path, damage):
    config = {"x": 1}
    with Checkpointer(tmp_path, config) as ck:
        for step in (1, 2):
            ck.save(step, _state(step), valid_score=1.0)
    DAMAGE[damage](tmp_path / "2")
    said = []
    with Checkpointer(tmp_path, config) as ck:
        with pytest.raises(CheckpointError) as err:
            ck.restore(2, _state(0))
        assert str(err.value).startswith(f"{tmp_path / '2'}: ") and "\n" not in str(err.value)
        step, state, saved = ck.restore_latest(_state(0), say=said.append)
    assert step == 1 and len(said) == 1 and str(tmp_path / "2") in said[0]
    assert saved == config
    _assert_trees_equal(state, _state(1))
    assert (tmp_path / "damaged-2").is_dir() and not (tmp_path / "2").exists()  # kept aside
    with Checkpointer(tmp_path, config) as ck:
        assert ck.all_steps() == [1]
        ck.save(2, _state(2))  # training goes on past the damaged step
        _assert_trees_equal(ck.restore(2, _state(0)), _state(2))
    DAMAGE[damage](tmp_path / "1")
    (tmp_path / "2").rename(tmp_path / "spare")
    with Checkpointer(tmp_path, config) as ck, pytest.raises(CheckpointError,
                                                             match="no intact checkpoint"):
        ck.restore_latest(_state(0), say=said.append)


def test_a_byte_flip_in_any_file_is_refused_before_orbax_reads_it(tmp_path, monkeypatch):
    """4 offsets in every file of the checkpoint: each flip is refused by files.json, naming the
    file, and orbax is never asked to decode the damaged bytes."""
    big = lambda seed: dict(_state(seed), w=jax.random.normal(jax.random.PRNGKey(seed), (256, 64)))
    with Checkpointer(tmp_path, {"x": 1}) as ck:
        ck.save(1, big(1))
    folder = tmp_path / "1"
    files = sorted(p for p in folder.rglob("*") if p.is_file())
    assert folder / FILES_NAME in files and any(p.stat().st_size > 40_000 for p in files)
    for path in files:
        original = path.read_bytes()
        for offset in np.linspace(0, len(original) - 1, 4).astype(int):
            _flip_byte(path, int(offset))
            with Checkpointer(tmp_path, {"x": 1}) as ck, monkeypatch.context() as m:
                for method in ("restore", "item_metadata"):  # Failed is not an Exception
                    m.setattr(ck.manager, method, lambda *a, **k: pytest.fail("orbax read"))
                for load in (lambda: ck.restore(1, big(0)), lambda: ck.restore_raw(1)):
                    with pytest.raises(CheckpointError) as err:
                        load()
                    name = path.relative_to(folder).as_posix()
                    assert str(err.value) in (f"{folder}: {name} damaged (its SHA-256 differs "
                                              f"from the one saved)",
                                              f"{folder / FILES_NAME}: damaged (not the list of "
                                              f"files written)"), (name, str(err.value))
            path.write_bytes(original)
    with Checkpointer(tmp_path, {"x": 1}) as ck:
        raw = ck.restore_raw(1)
    for key in ("w", "rng", "step"):
        np.testing.assert_array_equal(np.asarray(raw[key]), np.asarray(big(1)[key]))


def test_a_checkpoint_without_its_file_list_is_verified_by_its_arrays(tmp_path):
    """Saved before files.json existed (or killed between orbax's rename and the list): it
    restores, and an array whose checksum differs is still refused by name."""
    with Checkpointer(tmp_path, {"x": 1}) as ck:
        ck.save(1, _state(1))
    (tmp_path / "1" / FILES_NAME).unlink()
    with Checkpointer(tmp_path, {"x": 1}) as ck:
        _assert_trees_equal(ck.restore(1, _state(0)), _state(1))
    stored = tmp_path / "1" / "checksums" / "metadata"
    sums = json.loads(stored.read_text())
    sums["arrays"]["params.w"] = "0" * 64
    stored.write_text(json.dumps(sums))
    with Checkpointer(tmp_path, {"x": 1}) as ck:
        for load in (lambda: ck.restore(1, _state(0)), lambda: ck.restore_raw(1)):
            with pytest.raises(CheckpointError, match=r"/1: 1 arrays differ from their "
                                                      r"checksums \(first: params\.w\)$"):
                load()


def test_a_file_missing_from_the_list_is_named(tmp_path):
    with Checkpointer(tmp_path, {"x": 1}) as ck:
        ck.save(1, _state(1))
        (tmp_path / "1" / "checksums" / "metadata").unlink()
        with pytest.raises(CheckpointError, match=r"/1: checksums/metadata missing$"):
            ck.restore(1, _state(0))


FULL_DISK = textwrap.dedent("""
    import resource, signal, sys, jax.numpy as jnp
    from experiments.checkpoint import Checkpointer, CheckpointError
    ck = Checkpointer(sys.argv[1], {"x": 1})
    ck.save(1, {"big": jnp.ones(100_000)})
    state = {"big": jnp.arange(100_000) * 1.37,  # many arrays, as a model has: many writer
             **{f"w{i}": jnp.full((64, 64), i, jnp.float32) for i in range(60)}}  # tasks fail
    signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # writes past the limit fail with EFBIG
    resource.setrlimit(resource.RLIMIT_FSIZE, (1000, resource.RLIM_INFINITY))
    try:
        ck.save(2, state)
    except CheckpointError as e:
        resource.setrlimit(resource.RLIMIT_FSIZE, (-1, -1))
        print(e)
""")


def test_missing_step_and_a_failed_save_are_one_line(tmp_path):
    proc = subprocess.run([sys.executable, "-c", FULL_DISK, str(tmp_path)], capture_output=True,
                          text=True, timeout=120, cwd=os.path.dirname(os.path.dirname(__file__)))
    assert proc.stdout.startswith(f"{tmp_path / '2'}: cannot save checkpoint"), proc.stderr
    assert len(proc.stdout.splitlines()) == 1
    assert proc.stderr == ""  # nothing from orbax's failed writer tasks, during or at exit
    with Checkpointer(tmp_path, {"x": 1}) as ck:
        assert ck.all_steps() == [1]
        np.testing.assert_array_equal(np.asarray(ck.restore_raw(1)["big"]), np.ones(100_000))
        with pytest.raises(CheckpointError, match=r"no checkpoint at step 999; have \[1\]"):
            ck.restore(999, {"big": jnp.ones(100_000)})


def test_a_state_with_nan_is_never_saved(tmp_path):
    state = _state(1)
    state["params"]["w"] = state["params"]["w"].at[0, 0].set(jnp.nan)
    with Checkpointer(tmp_path, {"x": 1}) as ck:
        with pytest.raises(CheckpointError, match="not saved: 1 arrays hold NaN/inf"):
            ck.save(1, state)
        assert ck.all_steps() == []


def test_a_checkpoint_from_before_checksums_still_restores(tmp_path):
    """Saved by the earlier Checkpointer (items state + config only): restored unverified."""
    import orbax.checkpoint as ocp

    handlers = {"state": ocp.StandardCheckpointHandler(), "config": ocp.JsonCheckpointHandler()}
    with ocp.CheckpointManager(tmp_path, item_handlers=handlers) as manager:
        manager.save(3, args=ocp.args.Composite(state=ocp.args.StandardSave(_state(3)),
                                                config=ocp.args.JsonSave({"x": 1})))
        manager.wait_until_finished()
    with Checkpointer(tmp_path, {"x": 1}) as ck:
        _assert_trees_equal(ck.restore(3, _state(0)), _state(3))


def test_a_run_state_restores_into_its_abstract_shapes(tmp_path):
    """`factory.abstract_state` (what `load_run` restores into: init traced, neither compiled nor
    run) describes the state a run saves: a real `TrainState` (with its moving average) comes
    back equal."""
    from test_simulator import SMALL, TINY_DATA, make_case, random_variables, tiny_trajectory

    from experiments import factory
    from experiments import input_pipeline as ip
    from maven_jax.scene import stack_scenes
    from maven_jax.simulator import Simulator, model_config

    config = get_config("mbd", "maven", "tiny")
    sim = Simulator(model_config("maven", **SMALL), TINY_DATA)
    scene, sample = make_case(tiny_trajectory())
    batch = ip.Batch(stack_scenes([scene]), jax.tree_util.tree_map(lambda x: x[None], sample))
    tx = factory.make_optimizer(config)
    state = factory.train_state(tx, random_variables(sim, scene, sample, seed=3), seed=5, ema=True)
    abstract = factory.abstract_state(sim, tx, batch, seed=5, ema=True)
    device = jax.local_devices()[0]
    for leaf in jax.tree_util.tree_leaves(abstract):
        assert isinstance(leaf, jax.ShapeDtypeStruct) and leaf.sharding.device_set == {device}
    with Checkpointer(tmp_path, config.to_dict()) as ck:
        ck.save(4, state, valid_score=1.0)
    with Checkpointer(tmp_path, config.to_dict()) as ck:
        _assert_trees_equal(ck.restore(4, abstract), state)
