"""Training end to end on a tiny generated dataset (real MAVEN, latent 16, 2 layers, 30 steps).

One reference run (generation + training + evaluation, as `make train` does) is shared by the
tests below (across pytest-xdist workers too). Against it:
- a run killed with SIGKILL mid-training and resumed reaches the same parameters and losses;
- the same run data-parallel over 2 CPU devices gives the same loss curve;
- a resume with a different config is refused, naming the key.
"""

import json
import math
import signal
import subprocess
import time
from pathlib import Path

import jax
import numpy as np
import pytest
from conftest import ROOT, TRAIN_CLI, lstsq_scripted_fit, run_train, train_env

from experiments import evaluate, factory, layout, train
from experiments.checkpoint import Checkpointer
from experiments.configs import get_config
from maven_jax.data import Dataset
from maven_jax.simulator import DataSpec

# 2 devices vs 1: the batch mean is reduced in another order. Measured over 30 steps: loss
# curves within 3e-7 relative with XLA's default fusions; compiled without YNNPACK fusions
# (`maven_jax.xla`) one step of 30 is 1.4e-5 apart, the others within 4e-6 (Adam scales the
# round-off up), so the bound is 1e-4. Parameters: within 2e-5 absolute, the largest gap in a
# bias that feeds a softmax (its gradient is zero up to round-off, which Adam's normalisation
# scales up to lr-sized steps); everything else within 1e-6.
DP_LOSS_RTOL = 1e-4
DP_PARAM_ATOL = 5e-5


def _train_losses(run: Path) -> dict[int, float]:
    return {e["step"]: e["loss"] for e in layout.read_log(run / layout.LOG_NAME) if "loss" in e}


def _final_state(run: Path):
    config = json.loads((run / layout.CONFIG_NAME).read_text())
    with Checkpointer(run / "checkpoints", config) as ck:
        return ck.latest_step(), ck.restore_raw(ck.latest_step())


def test_cli_rejects_unknown_names(capsys):
    for args, known in ((["--dataset", "xyz"], "mbd, dp, cg"),
                        (["--model", "gnn"], "maven, mgn, fignet, maven_a, maven_b, maven_c"),
                        (["--config.train.stepz=3"], "unknown key 'train.stepz'"),
                        (["--config.train.microbatch=3"], "divide train.batch_size (8), got 3")):
        with pytest.raises(SystemExit):
            train.parse_args(args)
        assert known in capsys.readouterr().err
    args, config = train.parse_args(["--steps", "7", "--config.model.latent=24"])
    assert (config.train.steps, config.model.latent) == (7, 24)
    assert args.run == Path("runs/mbd-maven") and args.data == Path("data/mbd")


def test_the_gpu_preset_multiplies_in_bfloat16_and_the_cpu_presets_in_float32():
    dtype = lambda preset: factory.make_simulator(get_config("mbd", "maven", preset),
                                                  DataSpec()).config.matmul_dtype
    assert (dtype("paper"), dtype("small"), dtype("tiny")) == ("bfloat16", "float32", "float32")


def test_learning_rate_decays_from_1e_4_to_1e_5():
    """With a constant gradient every Adam step has size lr(t) (bias-corrected m/sqrt(v) = 1)."""
    config = get_config("mbd", "maven", "tiny")
    tx = factory.make_optimizer(config)
    params = np.zeros(1, np.float32)
    state = tx.init(params)
    sizes = []
    for _ in range(config.train.steps + 1):
        update, state = tx.update(np.ones(1, np.float32), state, params)
        sizes.append(-float(update[0]))
    assert sizes[0] == pytest.approx(1e-4, rel=1e-4)
    assert sizes[-1] == pytest.approx(1e-5, rel=1e-4)
    assert all(a > b for a, b in zip(sizes, sizes[1:]))


def test_a_changed_total_continues_the_rate_from_the_resumed_step():
    """Killed at step 5 of 10 and resumed to 20: the rate follows the 10-step decay up to step 5,
    then decays exponentially from there to lr_final at 20; extended again at 12 to 30 the same
    from step 12. A resume from a checkpoint of the extended run (step 15, same total) rebuilds
    its schedule from the recorded changes, and a run that never changed is the plain decay."""
    lr = lambda c: np.array([float(factory.lr_schedule(c)(s)) for s in range(31)])
    plain = get_config("mbd", "maven", "tiny")
    plain.train.steps = 10
    lr0, lr1 = plain.train.lr_init, plain.train.lr_final
    decay = lambda a, t: a * (lr1 / a) ** t  # a at t = 0, lr_final at t = 1
    s = np.arange(31)
    np.testing.assert_allclose(lr(plain), decay(lr0, s / 10), rtol=1e-5)
    extended = get_config("mbd", "maven", "tiny")
    extended.train.steps = 20
    extended.train.steps_changes = factory.resumed_steps_changes(plain.to_dict(), 5, 20)
    at5 = decay(lr0, 0.5)
    want = np.where(s < 5, decay(lr0, s / 10), decay(at5, (s - 5) / 15))
    np.testing.assert_allclose(lr(extended)[:21], want[:21], rtol=1e-5)
    again = get_config("mbd", "maven", "tiny")  # resumed from step 15 of the extended run
    again.train.steps = 20
    again.train.steps_changes = factory.resumed_steps_changes(extended.to_dict(), 15, 20)
    np.testing.assert_array_equal(lr(again), lr(extended))
    longer = get_config("mbd", "maven", "tiny")
    longer.train.steps = 30
    longer.train.steps_changes = factory.resumed_steps_changes(extended.to_dict(), 12, 30)
    at12 = decay(at5, 7 / 15)
    want = np.where(s < 12, want, decay(at12, (s - 12) / 18))
    np.testing.assert_allclose(lr(longer), want, rtol=1e-5)
    assert lr(longer)[30] == pytest.approx(lr1, rel=1e-5)


def test_end_to_end_generates_trains_and_evaluates(reference):
    run = reference["run"]
    assert "generating mbd" in reference["out"] and "metrics:" in reference["out"]
    assert (reference["data"] / "meta.json").exists()
    m = json.loads((run / "metrics.json").read_text())
    for key in ("dataset", "model", "num_params", "rmse_50", "rmse_all", "ms_per_step",
                "device"):
        assert key in m
    assert (m["dataset"], m["model"]) == ("mbd", "maven")
    assert set(m["rmse_50"]) == set(m["rmse_all"]) == {"pos", "stress", "peeq"}
    values = [*m["rmse_50"].values(), *m["rmse_all"].values(), m["ms_per_step"]]
    assert all(math.isfinite(v) and v > 0 for v in values)
    assert m["num_params"] > 0 and m["nonfinite_rollouts"] == 0
    # the model-free predictors on the same frames: the scripted fit recomputed by numpy lstsq
    # from the test data, the better of the two and the model's ratio to it
    test = Dataset(reference["data"]).split("test")
    per_frame = []
    for i in range(len(test)):
        traj = test[i]
        wp, normal = traj["world_pos"].astype(np.float64), traj["node_type"] == 0
        pred = wp[1] + np.cumsum(lstsq_scripted_fit(traj, wp[1:]), 0)
        per_frame.append(np.sqrt(np.mean(np.sum((pred - wp[2:]) ** 2, -1)[:, normal], 1)))
    expected = 1e3 * np.concatenate(per_frame).mean()
    assert m["scripted_fit_rmse_all"]["pos"] == pytest.approx(expected, rel=1e-4)
    for h in ("50", "all"):
        best = {f: min(m[f"baseline_rmse_{h}"][f], m[f"scripted_fit_rmse_{h}"][f])
                for f in m[f"rmse_{h}"]}
        assert m[f"best_model_free_rmse_{h}"] == pytest.approx(best)
        assert m[f"ratio_{h}"] == pytest.approx({f: m[f"rmse_{h}"][f] / best[f] for f in best})
    free = evaluate.evaluate_model_free(reference["data"], progress=False)  # without the run
    assert free["num_trajectories"] == len(test)
    keys = [k for k in m if k.startswith(("baseline_rmse", "scripted_fit_rmse", "best_model_free"))]
    assert sorted(k for k in free if "rmse" in k) == sorted(keys)
    for k in keys:
        assert free[k] == pytest.approx(m[k]), k
    losses = _train_losses(run)
    assert sorted(losses) == list(range(1, 31)) and all(map(math.isfinite, losses.values()))
    assert sorted(int(p.name) for p in (run / "checkpoints").iterdir()) == [10, 20, 30]
    # the first predicted frame's error, recomputed from the saved rollout and the test data
    truth = Dataset(reference["data"]).split("test")[0]
    with np.load(run / "rollouts/test_0000.npz") as z:
        pred = z["pos"][0, :truth["world_pos"].shape[1]]
    normal = truth["node_type"] == 0
    first = np.sqrt(np.mean(np.sum((pred - truth["world_pos"][2]) ** 2, -1)[normal]))
    assert m["first_frame_pos"][0] == pytest.approx(1e3 * first, rel=1e-4)
    for name in ("plots/loss.png", "plots/error_test_0000.png", "rollouts/test_0000.xdmf"):
        assert (run / name).stat().st_size > 0


def test_data_only_makes_the_dataset_training_would_and_trains_nothing(reference, tmp_path):
    """`make data` is `train --data-only`: the same generator settings, so the same dataset."""
    data = tmp_path / "data"
    proc = run_train(["--data-only", "--data", str(data), "--run", str(tmp_path / "run")],
                     reference["cache"])
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip().endswith(f"dataset: {data}")
    assert Dataset(data).fingerprint() == Dataset(reference["data"]).fingerprint()
    assert not (tmp_path / "run").exists()
    again = run_train(["--data-only", "--data", str(data)], reference["cache"])
    assert again.returncode == 0 and "generating" not in again.stdout


def test_sigkill_then_resume_matches_uninterruptedrun_train(reference, tmp_path):
    run = tmp_path / "run"
    args = ["--run", str(run), "--data", str(reference["data"]), "--no-eval",
            "--config.train.checkpoint_every=5"]
    proc = subprocess.Popen(TRAIN_CLI + args, cwd=ROOT, env=train_env(reference["cache"]),
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    deadline = time.time() + 400
    while not (run / "checkpoints" / "5").exists() and proc.poll() is None:
        assert time.time() < deadline, "no checkpoint within the time limit"
        time.sleep(0.02)
    proc.send_signal(signal.SIGKILL)
    _, err = proc.communicate()
    assert proc.returncode == -signal.SIGKILL, err.decode()[-3000:]
    killed_at, _ = _final_state(run)
    assert killed_at < 30

    resumed = run_train(args + ["--resume"], reference["cache"])
    assert resumed.returncode == 0, resumed.stderr[-3000:]
    assert f"resumed {run} from step {killed_at}" in resumed.stdout
    step, state = _final_state(run)
    ref_step, ref_state = _final_state(reference["run"])
    assert step == ref_step == 30
    # Same seed, same batches, same compiled step: identical up to float32 round-off.
    flat, ref_flat = (jax.tree_util.tree_leaves(s) for s in (state, ref_state))
    assert len(flat) == len(ref_flat)
    for a, b in zip(flat, ref_flat):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-6, atol=1e-7)
    assert _train_losses(run) == pytest.approx(_train_losses(reference["run"]), rel=1e-6)


def test_two_devices_give_the_single_device_loss_curve(reference, tmp_path):
    run = tmp_path / "run2dev"
    proc = run_train(["--run", str(run), "--data", str(reference["data"]), "--no-eval"],
                reference["cache"], devices=2)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert json.loads((run / layout.RUN_NAME).read_text())["devices"] == 2
    two, one = _train_losses(run), _train_losses(reference["run"])
    assert sorted(two) == sorted(one)
    np.testing.assert_allclose([two[s] for s in sorted(two)], [one[s] for s in sorted(one)],
                               rtol=DP_LOSS_RTOL)
    _, state = _final_state(run)
    _, ref_state = _final_state(reference["run"])
    for a, b in zip(jax.tree_util.tree_leaves(state["params"]),
                    jax.tree_util.tree_leaves(ref_state["params"])):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-4, atol=DP_PARAM_ATOL)


def test_resume_refuses_another_config_or_a_missing_flag(reference, tmp_path):
    run = tmp_path / "copy"
    subprocess.run(["cp", "-r", str(reference["run"]), str(run)], check=True)
    proc = run_train(["--run", str(run), "--data", str(reference["data"]), "--resume",
                 "--config.model.latent=8"], reference["cache"])
    assert proc.returncode != 0
    assert "model.latent: checkpoint 16, now 8" in proc.stderr
    proc = run_train(["--run", str(run), "--data", str(reference["data"])], reference["cache"])
    assert proc.returncode != 0 and "pass --resume" in proc.stderr
    # refused before any data work: a missing data directory is neither generated nor read
    missing = tmp_path / "no_data"
    proc = run_train(["--run", str(run), "--data", str(missing)], reference["cache"])
    assert proc.returncode != 0 and "pass --resume" in proc.stderr and not missing.exists()


@pytest.mark.parametrize("dataset", ["dp", "cg"])
def test_dp_and_cg_train_end_to_end_like_mbd(tmp_path, dataset, train_cli):
    """`make train DATASET=dp|cg` works the same way: generate, fit the contact capacity, train
    (the gradient 2 scenes at a time, as the `small` preset takes it), checkpoint, evaluate
    (tiny preset, 4 steps; one padding bucket per split, so one training step compiles)."""
    args = ["--dataset", dataset, "--steps", "4", "--run", str(tmp_path / "run"), "--data",
            str(tmp_path / "data"), "--config.train.microbatch=2", "--config.data.max_buckets=1"]
    proc = train_cli(args, tmp_path / "xla", timeout=900)  # its --dataset replaces mbd
    assert proc.returncode == 0, proc.stderr[-3000:]
    m = json.loads((tmp_path / "run" / "metrics.json").read_text())
    assert m["dataset"] == dataset and m["nonfinite_rollouts"] == 0
    assert all(math.isfinite(v) for v in m["rmse_all"].values())
    assert ("stress" in m["rmse_all"]) == (dataset == "dp")  # cg has no field head
    config = json.loads((tmp_path / "run" / "config.json").read_text())
    assert config["data"]["contact_capacity"] > 0  # fitted from the generated training data
    assert config["train"]["microbatch"] == 2


def test_ema_update_closed_form():
    """Constant parameters c from an average that starts at 0: after n steps the average is
    c (1 - prod_k d_k) with d_k = min(decay, (1 + k) / (10 + k)); no average: unchanged."""
    c = {"w": np.full((2, 3), 2.5, np.float32), "b": np.float32(-1.0)}
    zero = jax.tree_util.tree_map(np.zeros_like, c)
    state = factory.TrainState(step=np.int32(0), params=c, norm={}, opt_state=(), rng=np.zeros(2),
                               ema_params=zero)
    decay, n = 0.95, 40
    for k in range(n):
        state = factory.ema_update(state, decay).replace(step=np.int32(k + 1))
    left = np.prod([min(decay, (1 + k) / (10 + k)) for k in range(n)])
    for got, want in zip(jax.tree_util.tree_leaves(state.ema_params), jax.tree_util.tree_leaves(c)):
        np.testing.assert_allclose(got, want * (1 - left), rtol=1e-5)
    plain = state.replace(ema_params=None)
    assert factory.ema_update(plain, decay) is plain and factory.eval_params(plain) is c


def test_ema_run_trains_alike_and_evaluates_the_average(reference, tmp_path):
    """`train.ema_decay` changes nothing in training (the reference loss curve), checkpoints the
    average beside the parameters, and `load_run` (evaluation) returns the average."""
    run = tmp_path / "ema"
    proc = run_train(["--run", str(run), "--data", str(reference["data"]), "--no-eval",
                      "--config.train.ema_decay=0.9"], reference["cache"])
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert _train_losses(run) == pytest.approx(_train_losses(reference["run"]), rel=1e-6)
    step, raw = _final_state(run)
    _, *_, variables, best = layout.load_run(run, step=step, data_dir=reference["data"])
    assert best == step
    for got, ema in zip(*(jax.tree_util.tree_leaves(t) for t in
                          (variables["params"], raw["ema_params"]))):
        np.testing.assert_array_equal(np.asarray(got), np.asarray(ema))
    gap = max(float(np.max(np.abs(np.asarray(e) - np.asarray(p)))) for e, p in zip(
        jax.tree_util.tree_leaves(raw["ema_params"]), jax.tree_util.tree_leaves(raw["params"])))
    assert gap > 1e-6  # the average is not the last parameters (lr 1e-4: they differ by ~5e-5)
