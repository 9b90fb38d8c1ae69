"""The rollout-rate probe: each batch's figures follow from its own timing and the step's FLOPs."""

import json

import numpy as np
import pytest

from experiments.research import rollout_rate
from experiments.research.benchmark import timing


def test_copies_stack_a_tree_on_a_new_axis():
    tree = {"a": np.arange(3), "b": (np.ones((2, 2)),)}
    out = rollout_rate.copies(tree, 4)
    assert out["a"].shape == (4, 3) and out["b"][0].shape == (4, 2, 2)
    np.testing.assert_array_equal(out["a"][3], tree["a"])


def test_each_batch_is_timed_and_its_rates_agree(rollout_rate_main, tmp_path, capsys,
                                                 monkeypatch):
    monkeypatch.setitem(timing.MATMUL_SHAPES, timing.LIMIT_PROBE, (64, 64, 64))  # a quick probe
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
    assert "maven@8x1 B=2:" in capsys.readouterr().out


def test_batches_must_start_at_one(capsys):
    with pytest.raises(SystemExit):
        rollout_rate.main(["--batches", "2,4"])
    assert "--batches must start at 1" in capsys.readouterr().err
