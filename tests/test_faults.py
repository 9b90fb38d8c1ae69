"""Faults and hostile input at the training entry point: nothing already written is lost, and
every refusal is one line naming the file and the problem (issue 15)."""

from __future__ import annotations

import pytest

from experiments import train
from maven_jax import data


def _one_line_error(excinfo) -> str:
    msg = str(excinfo.value.code if isinstance(excinfo.value, SystemExit) else excinfo.value)
    assert "\n" not in msg and "Traceback" not in msg
    return msg


def test_train_never_generates_over_shards_without_meta(tmp_path, make_trajectory, monkeypatch):
    """What a converter killed before its last write leaves: shards, no meta.json."""
    import data_tools.generate as gen

    folder = tmp_path / "converted"
    shard = data.write_shard(folder, "train", 0, 2, [make_trajectory()])
    before = shard.read_bytes()
    monkeypatch.setattr(gen, "_run_tasks", lambda *a: pytest.fail("generated over user data"))
    with pytest.raises(SystemExit) as err:
        train.main(["--preset", "tiny", "--quiet", "--no-eval", "--run", str(tmp_path / "run"),
                    "--data", str(folder)])
    msg = _one_line_error(err)
    assert msg.startswith(f"error: {folder}: ") and shard.name in msg
    assert shard.read_bytes() == before and sorted(p.name for p in folder.iterdir()) == [
        shard.name]
