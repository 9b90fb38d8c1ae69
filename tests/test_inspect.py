"""`python -m data_tools.inspect`: summary numbers against values computed from the test scenes."""

from __future__ import annotations

import json
import re
import subprocess
import sys

import numpy as np
import pytest

from data_tools import inspect
from maven_jax import data

SEEDS = {"train": [0, 1, 2, 3, 4], "valid": [5, 6]}  # layout of the tiny_dataset fixture


def test_summary_values(tiny_dataset, make_trajectory):
    s = inspect.summarize(tiny_dataset)
    assert s["name"] == "tiny" and s["source"]["generator"] == "tests"
    assert s["fields"] == [*data.REQUIRED_FIELDS, "stress"]
    for name, seeds in SEEDS.items():
        trajs = [make_trajectory(3 + k % 5, seed=k) for k in seeds]
        split = s["splits"][name]
        assert split["trajectories"] == len(seeds)
        steps = [len(t["world_pos"]) for t in trajs]
        assert split["sizes"]["steps"] == [min(steps), pytest.approx(np.mean(steps)), max(steps)]
        # unit hex: 6 faces, unit tet: 4 faces (disjoint), plus one kinematic quad and triangle
        assert split["sizes"]["facets"] == [12, 12, 12]
        assert split["sizes"]["boundary facets"] == [10, 10, 10]
        assert split["sizes"]["kinematic facets"] == [2, 2, 2]
        assert split["sizes"]["vertices"] == [19, 19, 19]
        stress = np.concatenate([t["stress"].astype(np.float32).ravel() for t in trajs])
        assert split["ranges"]["stress"] == [float(stress.min()), float(stress.max())]
        n = len(seeds)
        assert split["node_types"] == {"NORMAL": 11 * n, "OBSTACLE": 7 * n, "HANDLE": n}
        steps = []  # |x^{t+1} - x^t| of each NORMAL vertex at every step, one by one
        for t in trajs:
            wp = t["world_pos"].astype(np.float32)
            steps += [float(np.sqrt(np.sum((wp[k + 1, v] - wp[k, v]) ** 2)))
                      for k in range(len(wp) - 1) for v in np.flatnonzero(t["node_type"] == 0)]
        assert split["step_motion"] == pytest.approx(
            [np.median(steps), np.mean(steps), np.max(steps)], rel=1e-5)


def test_cli_table_and_limit(tiny_dataset, capsys):
    assert inspect.main([str(tiny_dataset), "--limit", "1"]) == 0
    out = capsys.readouterr().out
    assert re.search(r"^train\s+5\s+2$", out, re.M), out
    assert re.search(r"^valid\s+2\s+1$", out, re.M), out
    assert "[train] per scene (first 1)" in out
    assert re.search(r"^steps\s+3\s+3\.0\s+3$", out, re.M), out  # only seed 0: T = 3
    assert re.search(r"^\[train\] per-step motion of NORMAL vertices \(m\): median \S+, "
                     r"mean \S+, max \S+$", out, re.M), out


def test_cli_module_json(tiny_dataset):
    run = [sys.executable, "-m", "data_tools.inspect", str(tiny_dataset), "--json"]
    done = subprocess.run(run, capture_output=True, text=True, timeout=120, check=True)
    assert json.loads(done.stdout)["splits"]["valid"]["sizes"]["steps"] == [3, 3.5, 4]


def test_cli_reports_broken_dataset(tiny_dataset, capsys):
    shard = data.shard_path(tiny_dataset, "valid", 0, 1)
    shard.write_bytes(shard.read_bytes()[:100])
    assert inspect.main([str(tiny_dataset)]) == 1
    assert f"error: {shard}: truncated or corrupt shard" in capsys.readouterr().err


def test_cli_refuses_a_negative_limit(tiny_dataset, capsys):
    with pytest.raises(SystemExit) as err:
        inspect.main([str(tiny_dataset), "--limit", "-1"])
    assert err.value.code == 2 and "--limit must be 0 or more, got -1" in capsys.readouterr().err


def test_cli_refuses_trajectories_too_short_to_train_on(tmp_path, make_trajectory, make_meta,
                                                        capsys):
    trajs = [make_trajectory(3), make_trajectory(2)]  # the second written past write_shard
    np.savez(data.shard_path(tmp_path, "train", 0, 1),
             **{f"{k:04d}.{f}": np.asarray(v, data.FIELDS[f]["dtype"])
                for k, t in enumerate(trajs) for f, v in t.items()})
    data.write_meta(tmp_path, make_meta({"train": 2}, {"train": 1}))
    assert inspect.main([str(tmp_path)]) == 1
    err = capsys.readouterr().err.splitlines()[-1]  # after the progress bar
    assert err == (f"error: {data.shard_path(tmp_path, 'train', 0, 1)}: trajectory 1: field "
                   f"world_pos: 2 frames: a learned step needs at least 3 (t-1, t, t+1)")
