"""experiments.research.train_rate: the rate read from a run's log and the timed command."""

from __future__ import annotations

import json

import pytest

from experiments.layout import LOG_NAME
from experiments.research import train_rate


def _log(run, lines):
    run.mkdir()
    (run / LOG_NAME).write_text("".join(json.dumps(x) + "\n" for x in lines))


def test_the_rate_is_the_median_after_the_compiling_interval(tmp_path):
    _log(tmp_path / "r", [{"step": 10, "steps_per_s": 0.3, "loss": 1.0},
                          {"step": 20, "steps_per_s": 2.0, "loss": 1.0},
                          {"step": 20, "valid_loss": 1.0, "train_s": 9.0},
                          {"step": 30, "steps_per_s": 4.0, "loss": 1.0},
                          {"step": 40, "steps_per_s": 2.5, "loss": 1.0}])
    assert train_rate.run_rate(tmp_path / "r") == 2.5


def test_a_run_with_one_interval_is_refused_by_name(tmp_path):
    _log(tmp_path / "r", [{"step": 10, "steps_per_s": 0.3, "loss": 1.0}])
    with pytest.raises(SystemExit, match=r"r/train_log.jsonl: fewer than two logged"):
        train_rate.run_rate(tmp_path / "r")


def test_the_command_trains_without_evaluation_and_applies_the_overrides(tmp_path):
    cmd = train_rate.train_command("mbd", "maven", "small", 40, tmp_path / "d", tmp_path / "r",
                                   ["model.scan_unroll=1"])
    assert cmd[:2] == ["-m", "experiments.train"] and "--no-eval" in cmd
    assert cmd[cmd.index("--steps") + 1] == "40" and cmd[cmd.index("--preset") + 1] == "small"
    assert "--config.model.scan_unroll=1" in cmd and "--config.train.checkpoint_every=40" in cmd
