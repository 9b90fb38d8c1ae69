"""The rollout-rate probe: each batch's figures follow from its own timing and the step's FLOPs."""

import json

import pytest

from experiments import rollouts
from experiments.research import rollout_rate
from experiments.research.benchmark import timing


def test_each_batch_is_timed_and_its_rates_agree(rollout_rate_main, tmp_path, capsys,
                                                 monkeypatch):
    """Each B is rolled out as B trajectories in one call, and the JSON's figures agree with
    each other and with the step's FLOPs."""
    monkeypatch.setitem(timing.MATMUL_SHAPES, timing.LIMIT_PROBE, (64, 64, 64))  # a quick probe
    rolled, batched = [], rollouts.batched_rollout

    def spied(sim):
        roll = batched(sim)

        def call(variables, scenes, states, kin):
            rolled.append((scenes.node_type.shape[0], kin.shape[:2]))
            return roll(variables, scenes, states, kin)

        return call

    monkeypatch.setattr(rollouts, "batched_rollout", spied)
    out = tmp_path / "rate.json"
    rollout_rate_main(["--models", "maven@8x1", "--batches", "1,2", "--steps", "2",
                       "--repeats", "1", "--out", str(out)])
    result = json.loads(out.read_text())
    model = result["models"]["maven@8x1"]
    assert set(model["batches"]) == {"1", "2"}
    for b, r in model["batches"].items():
        steps = int(b) * 2
        assert r["ms_per_trajectory_step"] == pytest.approx(r["ms_per_call"] / steps)
        assert r["gflops"] == pytest.approx(model["gflop_per_step"] * steps
                                            / (r["ms_per_call"] / 1e3))
        assert r["gain_over_one"] == pytest.approx(
            model["batches"]["1"]["ms_per_trajectory_step"] / r["ms_per_trajectory_step"])
    assert model["batches"]["1"]["gain_over_one"] == 1.0
    assert model["gflop_per_step"] > 0 and result["device"]
    # a warm-up and `--repeats` timed calls per batch, each with B trajectories of 2 steps
    assert rolled == [(1, (1, 2))] * 2 + [(2, (2, 2))] * 2
    assert "maven@8x1 B=2:" in capsys.readouterr().out


def test_batches_must_start_at_one(capsys):
    with pytest.raises(SystemExit):
        rollout_rate.main(["--batches", "2,4"])
    assert "--batches must start at 1" in capsys.readouterr().err
