"""Dataset folder: round trip, atomic writes, laziness, and one bad-input test per error."""

from __future__ import annotations

import json
import zipfile

import numpy as np
import pytest

from maven_jax import data


def _stored(traj: dict) -> dict:
    """What a trajectory should read back as: float32 / int32, facets of width 4."""
    return {k: np.asarray(v, data.FIELDS[k]["dtype"]) for k, v in traj.items()}


def test_round_trip(tiny_dataset, make_trajectory):
    ds = data.Dataset(tiny_dataset)
    assert ds.splits == ("train", "valid")
    assert ds.fields == (*data.REQUIRED_FIELDS, "stress")
    assert ds.dt == pytest.approx(0.1)
    train = ds.split("train")
    assert len(train) == 5 and len(ds.split("valid")) == 2
    for seed, traj in enumerate(train):
        want = _stored(make_trajectory(3 + seed % 5, seed=seed))
        assert traj.keys() == want.keys()
        for k in want:
            assert traj[k].dtype == want[k].dtype, k
            np.testing.assert_array_equal(traj[k], want[k], err_msg=k)
    np.testing.assert_array_equal(train[-1]["world_pos"], train[4]["world_pos"])
    with pytest.raises(IndexError):
        train[5]


def test_open_shards_are_bounded(tmp_path, make_trajectory, make_meta):
    for i in range(3):
        data.write_shard(tmp_path, "train", i, 3, [make_trajectory(seed=i)])
    data.write_meta(tmp_path, make_meta({"train": 3}, {"train": 3}))
    with data.Dataset(tmp_path) as ds:
        split = ds.split("train")
        first = [t["world_pos"] for t in split]
        assert len(split._open) == 2  # LRU of open shards
    assert len(split._open) == 0
    for i, t in enumerate(split):  # reopens after close
        np.testing.assert_array_equal(t["world_pos"], first[i])


def test_reader_accepts_width3_facets_and_absent_tables(tmp_path, make_trajectory, make_meta):
    traj = make_trajectory(stress=False)
    hex_only = {k: v for k, v in traj.items() if k != "cells_tet"}
    hex_only["cells_hex"] = hex_only["cells_hex"].astype(np.uint8)
    hex_only["node_type"] = np.where(np.arange(19) // 4 == 2, data.NodeType.HANDLE,
                                     traj["node_type"])  # the tet's vertices, now in no cell
    tri_only = dict(traj, obstacle_facets=traj["obstacle_facets"][1:, :3])
    data.write_shard(tmp_path, "train", 0, 1, [hex_only, tri_only])
    data.write_meta(tmp_path, make_meta({"train": 2}, {"train": 1}, stress=False))
    a, b = data.Dataset(tmp_path).split("train")
    assert a["cells_tet"].shape == (0, 4) and a["cells_tet"].dtype == np.int32
    assert a["cells_hex"].dtype == np.int32
    np.testing.assert_array_equal(b["obstacle_facets"], [[16, 17, 18, -1]])


def _fail_midway(good):
    yield good
    raise RuntimeError("disk full")


@pytest.mark.parametrize("bad", ["raises", "invalid"])
def test_atomic_write_keeps_previous_file(tmp_path, make_trajectory, bad):
    path = data.write_shard(tmp_path, "train", 0, 1, [make_trajectory(seed=1)])
    before = path.read_bytes()
    good = make_trajectory(seed=2)
    if bad == "raises":
        with pytest.raises(RuntimeError, match="disk full"):
            data.write_shard(tmp_path, "train", 0, 1, _fail_midway(good))
    else:
        broken = dict(good, world_pos=np.full_like(good["world_pos"], np.nan))
        with pytest.raises(data.DatasetError, match=rf"{path.name}: trajectory 1: field world_pos"):
            data.write_shard(tmp_path, "train", 0, 1, [good, broken])
    assert path.read_bytes() == before
    assert [p.name for p in tmp_path.iterdir()] == [path.name]


def _write_raw(root, trajectories, meta):
    """Write a shard with plain np.savez (no validation) plus meta.json: a second writer."""
    arrays = {f"{k:04d}.{f}": v for k, t in enumerate(trajectories) for f, v in t.items()}
    np.savez(data.shard_path(root, "train", 0, 1), **arrays)
    (root / data.META_NAME).write_text(json.dumps(meta))
    return data.shard_path(root, "train", 0, 1)


def _set(field, index, value):
    def mutate(t):
        t[field] = t[field].copy()
        t[field][index] = value

    return mutate


def _replace(field, fn):
    def mutate(t):
        t[field] = fn(t[field])

    return mutate


def _drop(field):
    return lambda t: t.pop(field)


BAD_TRAJECTORIES = {
    # name: (mutation of trajectory 1, field named in the error, problem named in the error)
    "index too large": (_set("cells_hex", (0, 3), 19), "cells_hex", "out of range"),
    "negative index": (_set("cells_tet", (0, 1), -1), "cells_tet", "out of range"),
    "negative facet": (_set("obstacle_facets", (1, 3), -2), "obstacle_facets", "out of range"),
    "cell on kinematic": (_set("cells_tet", (0, 0), 12), "cells_tet", "node type OBSTACLE"),
    "facet on deformable": (
        _set("obstacle_facets", (0, 0), 5),
        "obstacle_facets",
        "node type NORMAL",
    ),
    "repeated vertex": (_set("cells_hex", (0, 1), 0), "cells_hex", "repeated vertex"),
    "wrong shape": (_replace("mesh_pos", lambda a: a[:, :2]), "mesh_pos", "wrong shape"),
    "wrong width": (_replace("cells_hex", lambda a: a[:, :6]), "cells_hex", "wrong shape"),
    "wrong dtype": (
        _replace("world_pos", lambda a: a.astype(np.float64)),
        "world_pos",
        "wrong dtype float64",
    ),
    "float index": (
        _replace("cells_tet", lambda a: a.astype(np.float32)),
        "cells_tet",
        "wrong dtype float32",
    ),
    "nan": (_set("world_pos", (1, 2, 0), np.nan), "world_pos", "non-finite"),
    "inf": (_set("stress", (0, 0, 0), np.inf), "stress", "non-finite"),
    "inverted tet": (
        _replace("cells_tet", lambda a: a[:, [1, 0, 2, 3]]),
        "cells_tet",
        "non-positive rest volume",
    ),
    "flat tet": (_set("mesh_pos", (11, 2), 0.0), "cells_tet", "non-positive rest volume"),
    "inverted hex": (
        _replace("cells_hex", lambda a: a[:, [4, 5, 6, 7, 0, 1, 2, 3]]),
        "cells_hex",
        "non-positive rest volume",
    ),
    "T mismatch": (_replace("stress", lambda a: a[:-1]), "stress", "T mismatch"),
    "V mismatch": (_replace("node_type", lambda a: a[:-1]), "node_type", "V mismatch"),
    "unknown node type": (_set("node_type", 3, 2), "node_type", "unknown code 2"),
    "missing field": (_drop("stress"), "stress", "missing"),
    "undeclared field": (lambda t: t.update(peeq=t["stress"]), "peeq", "not declared"),
    "no cells": (
        lambda t: t.update(cells_tet=t["cells_tet"][:0], cells_hex=t["cells_hex"][:0]),
        "cells_tet",
        "no cells",
    ),
    # issue 15: finite values that would still train on garbage, and gaps in validation
    "finite 1e30": (_set("world_pos", (1, 2, 0), 1e30), "world_pos", "magnitude 1e+30 exceeds"),
    "far away": (_set("world_pos", (0, 2, 1), 5e4), "world_pos", "exceeds 10000 scene sizes (4)"),
    "huge stress": (_set("stress", (1, 4, 0), 1e20), "stress", "magnitude 1e+20 exceeds"),
    "huge scene": (  # volumes 1e27: their squares overflow float32 in the normalisers
        lambda t: t.update(mesh_pos=t["mesh_pos"] * 1e9, world_pos=t["world_pos"] * 1e9),
        "cells_tet",
        "rest volume 1.67e+26 exceeds 1e+15",
    ),
    "inverted in frame 0": (
        _replace("world_pos", lambda a: np.where(  # hex mirrored in z at frame 0 only
            (np.arange(len(a))[:, None, None] == 0) & (np.arange(19)[:, None] < 8)
            & (np.arange(3) == 2), -a, a)),
        "cells_hex",
        "non-positive volume in world frame 0",
    ),
    "NORMAL in no cell": (
        lambda t: t.update(cells_tet=t["cells_tet"][:0]),
        "node_type",
        "4 NORMAL vertices in no cell (first: vertex 8)",
    ),
    "duplicated cell": (
        _replace("cells_tet", lambda a: a[[0, 0]]),
        "cells_tet",
        "1 duplicated cells (first: row 0",
    ),
}


@pytest.mark.parametrize("case", BAD_TRAJECTORIES)
def test_bad_trajectory(tmp_path, make_trajectory, make_meta, case):
    mutate, field, problem = BAD_TRAJECTORIES[case]
    good, bad = (_stored(make_trajectory(seed=s)) for s in (0, 1))
    mutate(bad)
    path = _write_raw(tmp_path, [good, bad], make_meta({"train": 2}, {"train": 1}))
    split = data.Dataset(tmp_path).split("train")
    assert split[0]["mesh_pos"].shape == (19, 3)
    with pytest.raises(data.DatasetError) as err:
        split[1]
    msg = str(err.value)
    assert msg.startswith(f"{path}: trajectory 1: field {field}: "), msg
    assert problem in msg, msg


def test_undeclared_element_type(tmp_path, make_trajectory, make_meta):
    meta = make_meta({"train": 1}, {"train": 1})
    meta["element_types"] = ["hex8"]
    path = _write_raw(tmp_path, [_stored(make_trajectory())], meta)
    with pytest.raises(data.DatasetError, match="element type tet4 not in meta") as err:
        data.Dataset(tmp_path).split("train")[0]
    assert str(err.value).startswith(f"{path}: trajectory 0: field cells_tet: ")


def _meta_case(mutate):
    def apply(meta):
        meta = json.loads(json.dumps(meta))
        mutate(meta)
        return meta

    return apply


BAD_META = {
    **{
        f"missing {k}": (_meta_case(lambda m, k=k: m.pop(k)), f"missing meta key '{k}'")
        for k in data.META_KEYS
    },
    "unknown element type": (
        _meta_case(lambda m: m["element_types"].append("wedge6")),
        "unknown element type 'wedge6'",
    ),
    "format version": (_meta_case(lambda m: m.update(format_version=2)), "format_version 2"),
    "bad dt": (_meta_case(lambda m: m.update(dt=0)), "dt: expected a positive number"),
    "infinite dt": (_meta_case(lambda m: m.update(dt=float("inf"))), "dt: expected a positive"),
    "unit a number": (
        _meta_case(lambda m: m["units"].update(length=1)),
        'units: length: expected a unit name like "mm", got 1',
    ),
    "unit an object": (
        _meta_case(lambda m: m["units"].update(stress={"a": 1})),
        "units: stress: expected a unit name",
    ),
    "unknown field": (
        _meta_case(lambda m: m["fields"].update(temp=m["fields"]["stress"])),
        "unknown field 'temp'",
    ),
    "field spec": (
        _meta_case(lambda m: m["fields"]["world_pos"].update(dtype="float64")),
        "fields: world_pos is",
    ),
    "missing required field": (
        _meta_case(lambda m: m["fields"].pop("node_type")),
        "missing required field 'node_type'",
    ),
    "node types": (_meta_case(lambda m: m["node_types"].update(HANDLE=2)), "node_types"),
    "split size": (
        _meta_case(lambda m: m["splits"]["train"].update(num_trajectories=3)),
        "meta says num_trajectories 3, its 1 shards hold 2",
    ),
    "shard count": (
        _meta_case(lambda m: m["splits"]["train"].update(num_shards=2)),
        "meta says 2 shards",
    ),
    "no source": (_meta_case(lambda m: m.update(source={"seed": 1})), "source: expected"),
}


@pytest.mark.parametrize("case", BAD_META)
def test_bad_meta(tmp_path, make_trajectory, make_meta, case):
    mutate, problem = BAD_META[case]
    trajs = [_stored(make_trajectory(seed=s)) for s in (0, 1)]
    _write_raw(tmp_path, trajs, mutate(make_meta({"train": 2}, {"train": 1})))
    with pytest.raises(data.DatasetError) as err:
        data.Dataset(tmp_path).split("train")
    msg = str(err.value)
    assert msg.startswith(f"{tmp_path / data.META_NAME}: "), msg
    assert problem in msg, msg


def test_write_meta_validates(tmp_path, make_meta):
    meta = make_meta({"train": 1}, {"train": 1})
    del meta["units"]
    with pytest.raises(data.DatasetError, match="missing meta key 'units'"):
        data.write_meta(tmp_path, meta)
    assert not list(tmp_path.iterdir())


def test_truncated_meta(tiny_dataset):
    path = tiny_dataset / data.META_NAME
    path.write_text(path.read_text()[:40])
    with pytest.raises(data.DatasetError, match=rf"{path}: truncated or corrupt JSON"):
        data.Dataset(tiny_dataset)
    path.unlink()
    with pytest.raises(data.DatasetError, match=rf"{path}: cannot read meta.json"):
        data.Dataset(tiny_dataset)


def test_truncated_shard(tiny_dataset):
    path = data.shard_path(tiny_dataset, "train", 1, 2)
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    ds = data.Dataset(tiny_dataset)
    assert len(ds.split("valid")) == 2  # other splits still load: shards open lazily per split
    with pytest.raises(data.DatasetError, match=rf"{path}: truncated or corrupt shard"):
        ds.split("train")


def test_corrupt_member(tiny_dataset):
    path = data.shard_path(tiny_dataset, "train", 1, 2)
    with zipfile.ZipFile(path) as zf:
        assert "0001.world_pos.npy" in zf.namelist()
    split = data.Dataset(tiny_dataset).split("train")
    target = split[4]["world_pos"].tobytes()
    split.close()
    raw = bytearray(path.read_bytes())
    at = raw.find(target) + len(target) // 2
    assert at > len(target) // 2
    raw[at] ^= 0xFF
    path.write_bytes(bytes(raw))
    split = data.Dataset(tiny_dataset).split("train")
    np.testing.assert_array_equal(split[3]["world_pos"].shape, (6, 19, 3))
    with pytest.raises(data.DatasetError) as err:
        split[4]
    msg = str(err.value)
    assert msg.startswith(f"{path}: trajectory 1: field world_pos: corrupt data"), msg


def test_written_files_follow_the_umask(tmp_path, make_trajectory, make_meta):
    import os

    old = os.umask(0o027)
    try:
        shard = data.write_shard(tmp_path, "train", 0, 1, [make_trajectory()])
        meta = data.write_meta(tmp_path, make_meta({"train": 1}, {"train": 1}))
    finally:
        os.umask(old)
    assert shard.stat().st_mode & 0o777 == meta.stat().st_mode & 0o777 == 0o640


def test_too_short_to_train_on_is_refused(tmp_path, make_trajectory, make_meta):
    """1-2 frames give no training sample (t-1, t, t+1) and no rollout: refused on both sides."""
    with pytest.raises(data.DatasetError, match="trajectory 0: field world_pos: 2 frames"):
        data.write_shard(tmp_path / "w", "train", 0, 1, [make_trajectory(num_frames=2)])
    trajs = [_stored(make_trajectory(num_frames=n, seed=n)) for n in (3, 2)]
    path = _write_raw(tmp_path, trajs, make_meta({"train": 2}, {"train": 1}))
    split = data.Dataset(tmp_path).split("train")
    assert len(split[0]["world_pos"]) == 3
    with pytest.raises(data.DatasetError) as err:
        split[1]
    assert str(err.value) == (f"{path}: trajectory 1: field world_pos: 2 frames: a learned step "
                              f"needs at least 3 (t-1, t, t+1)")


# --------------------------------------------------------------------------- hostile files


def _npy_header(shape, dtype="<f4") -> bytes:
    import io

    buf = io.BytesIO()
    np.lib.format.write_array_header_1_0(buf, {"descr": dtype, "fortran_order": False,
                                               "shape": shape})
    return buf.getvalue()


def _good_dataset(root, make_trajectory, make_meta):
    data.write_shard(root, "train", 0, 1, [make_trajectory()])
    data.write_meta(root, make_meta({"train": 1}, {"train": 1}))
    return data.shard_path(root, "train", 0, 1)


def _replace_member(shard, field, header: bytes, body, compress=zipfile.ZIP_STORED):
    """Rewrite `shard` with member 0000.<field>.npy = header + body (body: bytes or a count of
    zero bytes written in 1 MiB chunks)."""
    with zipfile.ZipFile(shard) as zf:
        keep = {n: zf.read(n) for n in zf.namelist() if n != f"0000.{field}.npy"}
    with zipfile.ZipFile(shard, "w", compress) as zf:
        for n, raw in keep.items():
            zf.writestr(n, raw)
        with zf.open(f"0000.{field}.npy", "w", force_zip64=True) as f:
            f.write(header)
            if isinstance(body, bytes):
                f.write(body)
            else:
                for _ in range(body >> 20):
                    f.write(bytes(1 << 20))


def test_claimed_shard_count_is_bounded_by_the_files(tmp_path, make_trajectory, make_meta):
    import time

    _good_dataset(tmp_path, make_trajectory, make_meta)
    meta = json.loads((tmp_path / data.META_NAME).read_text())
    meta["splits"]["train"]["num_shards"] = 10**9
    (tmp_path / data.META_NAME).write_text(json.dumps(meta))
    t0 = time.perf_counter()
    with pytest.raises(data.DatasetError, match="meta says 1000000000 shards; missing") as err:
        data.Dataset(tmp_path)
    assert time.perf_counter() - t0 < 1.0 and len(str(err.value)) < 400


def test_deflate_bomb_is_refused_before_it_inflates(tmp_path, make_trajectory, make_meta):
    """64 MiB of zeros deflate to ~64 KiB: refused from the zip directory, nothing inflated."""
    import tracemalloc

    shard = _good_dataset(tmp_path, make_trajectory, make_meta)
    _replace_member(shard, "stress", _npy_header((3, 19 << 20 >> 2, 1)), 64 << 20,
                    zipfile.ZIP_DEFLATED)
    assert shard.stat().st_size < 1 << 20
    tracemalloc.start()
    try:
        with pytest.raises(data.DatasetError, match=r"claims \d+ bytes from \d+ \(more than 100:1"):
            data.Dataset(tmp_path).split("train")[0]
        assert tracemalloc.get_traced_memory()[1] < 16 << 20
    finally:
        tracemalloc.stop()


def test_petabyte_header_is_refused_before_allocating(tmp_path, make_trajectory, make_meta):
    shard = _good_dataset(tmp_path, make_trajectory, make_meta)
    _replace_member(shard, "world_pos", _npy_header((2**48, 19, 3)), bytes(100))
    with pytest.raises(data.DatasetError) as err:
        data.Dataset(tmp_path).split("train")[0]
    assert str(err.value).startswith(f"{shard}: trajectory 0: field world_pos: corrupt data "
                                     f"(header claims shape [281474976710656, 19, 3]")


@pytest.mark.parametrize("kind", ["dev_zero", "fifo"])
def test_non_regular_files_are_refused(tmp_path, make_trajectory, make_meta, kind):
    import os

    shard = _good_dataset(tmp_path, make_trajectory, make_meta)
    shard.unlink()
    if kind == "dev_zero":
        shard.symlink_to("/dev/zero")
    else:
        os.mkfifo(shard)
    ds = data.Dataset(tmp_path)
    with pytest.raises(data.DatasetError, match=f"^{shard}: not a regular file"):
        ds.split("train")
    with pytest.raises(data.DatasetError, match=f"^{shard}: not a regular file"):
        ds.fingerprint()
    meta = tmp_path / data.META_NAME
    meta.unlink()
    os.mkfifo(meta)
    with pytest.raises(data.DatasetError, match=f"^{meta}: not a regular file"):
        data.Dataset(tmp_path)


@pytest.mark.parametrize(("text", "problem"), [
    (b"\xff\xfe{}", "not UTF-8 text (byte 0)"),
    (b"[" * 100_000 + b"]" * 100_000, "JSON nested too deeply"),
])
def test_meta_that_is_not_json_text(tmp_path, text, problem):
    (tmp_path / data.META_NAME).write_bytes(text)
    with pytest.raises(data.DatasetError) as err:
        data.Dataset(tmp_path)
    assert str(err.value) == f"{tmp_path / data.META_NAME}: {problem}"


def test_fingerprint_follows_the_arrays_not_the_folder(tiny_dataset, tmp_path):
    import shutil

    copy = tmp_path / "copy"
    shutil.copytree(tiny_dataset, copy)
    assert data.Dataset(copy).fingerprint() == data.Dataset(tiny_dataset).fingerprint()
    split = data.Dataset(copy).split("valid")
    trajs = list(split)
    split.close()
    trajs[1]["world_pos"][-1, 0, 0] += 0.5
    data.write_shard(copy, "valid", 0, 1, trajs)
    assert data.Dataset(copy).fingerprint() != data.Dataset(tiny_dataset).fingerprint()
