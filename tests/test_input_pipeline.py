"""Input pipeline: episodes equal the stored trajectories, batches share a bucket and are a pure
function of (seed, stream, step), every window is drawn, the prefetch thread is transparent."""

import itertools
import threading

import jax
import numpy as np
import pytest

from experiments import input_pipeline as ip
from experiments.configs import get_config
from maven_jax import data
from maven_jax import scene as scene_lib
from maven_jax.contact import find_facet_contacts, find_world_edges
from maven_jax.meshgen import hex_box
from maven_jax.simulator import Simulator, model_config


def box_trajectory(num_frames: int, seed: int) -> dict:
    """A 2x2x3 hex box (bottom clamped) squeezed by a kinematic plate; stress grows with time."""
    rng = np.random.default_rng(seed)
    pts, hexes = hex_box((2, 2, 3), size=(1.0, 1.0, 1.5))
    n = len(pts)
    plate = np.array([[-0.5, -0.5, 1.6], [1.5, -0.5, 1.6], [1.5, 1.5, 1.6], [-0.5, 1.5, 1.6]])
    mesh = np.concatenate([pts, plate])
    node_type = np.zeros(len(mesh), np.int32)
    node_type[:n][pts[:, 2] == 0] = data.NodeType.HANDLE
    node_type[n:] = data.NodeType.OBSTACLE
    s = np.linspace(0.0, rng.uniform(0.05, 0.15), num_frames)[:, None]
    world = np.repeat(mesh[None], num_frames, 0)
    world[:, :n, 2] *= 1.0 - s
    world[:, n:, 2] -= 1.6 * s
    return {
        "mesh_pos": mesh, "world_pos": world, "node_type": node_type, "cells_hex": hexes,
        "obstacle_facets": np.array([[n, n + 1, n + 2, n + 3]]),
        "stress": np.repeat(100.0 * s[:, :, None], len(mesh), 1),
    }


@pytest.fixture
def two_bucket_dataset(tmp_path, make_trajectory, make_meta):
    """train: 3 small mixed scenes (19 vertices, T=4..6) + 2 hex boxes (40 vertices, T=5, 8)."""
    root = tmp_path / "ds"
    train = [make_trajectory(4 + k, seed=k) for k in range(3)]
    train += [box_trajectory(5, 0), box_trajectory(8, 1)]
    data.write_shard(root, "train", 0, 1, train)
    meta = make_meta({"train": len(train)}, {"train": 1})
    meta["element_types"] = ["tet4", "hex8"]
    data.write_meta(root, meta)
    return data.Dataset(root)


def _episodes(ds, dataset="mbd"):
    spec = ip.data_spec(get_config(dataset, "maven", "tiny"), ds.fields)
    return spec, ip.load_episodes(ds.split("train"), spec, progress=False)


def test_episodes_equal_stored_trajectories(two_bucket_dataset):
    spec, episodes = _episodes(two_bucket_dataset)
    assert spec.fields == ("stress",) and spec.input_fields == ("stress",)  # no peeq stored
    split = two_bucket_dataset.split("train")
    assert len(episodes) == len(split) == 5
    assert len({ep.scene.bucket for ep in episodes}) == 2
    for ep, traj in zip(episodes, split):
        v = traj["mesh_pos"].shape[0]
        assert ep.num_vertices == v and int(ep.scene.vertex_mask.sum()) == v
        np.testing.assert_array_equal(ep.world_pos[:, :v], traj["world_pos"])
        np.testing.assert_array_equal(ep.fields[:, :v], traj["stress"])
        assert not ep.world_pos[:, v:].any() and not ep.fields[:, v:].any()
        sample = ip.sample_at(ep, 2)
        np.testing.assert_array_equal(sample.world_pos[:, :v], traj["world_pos"][1:4])
        np.testing.assert_array_equal(sample.fields[:, :v], traj["stress"][2:4])
    with pytest.raises(ValueError, match="outside"):
        ip.sample_at(episodes[0], episodes[0].num_frames - 1)


def test_a_bucket_limit_pads_scenes_to_a_shared_bucket(two_bucket_dataset):
    spec, apart = _episodes(two_bucket_dataset)
    merged = ip.load_episodes(two_bucket_dataset.split("train"), spec, progress=False,
                              max_buckets=1)
    bucket = scene_lib.Bucket(*np.max([ep.scene.bucket for ep in apart], axis=0).tolist())
    assert {ep.scene.bucket for ep in merged} == {bucket}
    for ep, own, traj in zip(merged, apart, two_bucket_dataset.split("train")):
        np.testing.assert_array_equal(ep.world_pos[:, :own.world_pos.shape[1]], own.world_pos)
        np.testing.assert_array_equal(ep.fields[:, :own.fields.shape[1]], own.fields)
        assert not ep.world_pos[:, own.world_pos.shape[1]:].any()
        want = scene_lib.scene_from_trajectory(traj, bucket)
        jax.tree_util.tree_map(np.testing.assert_array_equal, ep.scene, want)
    batch = ip.BatchSampler(merged, batch_size=8, seed=3).batch(0)  # any windows stack
    assert batch.scene.node_type.shape == (8, bucket.vertices)


def test_batches_share_a_bucket_and_are_reproducible(two_bucket_dataset):
    _, episodes = _episodes(two_bucket_dataset)
    split = two_bucket_dataset.split("train")
    sampler = ip.BatchSampler(episodes, batch_size=8, seed=3)
    again = ip.BatchSampler(episodes, batch_size=8, seed=3)
    for step in range(20):
        windows = sampler.windows(step)
        assert len({episodes[i].scene.bucket for i, _ in windows}) == 1
        np.testing.assert_array_equal(windows, again.windows(step))
        batch = sampler.batch(step)
        assert batch.scene.node_type.shape[0] == 8 and batch.sample.world_pos.shape[:2] == (8, 3)
        for b, (i, t) in enumerate(windows):
            v = split[int(i)]["mesh_pos"].shape[0]
            np.testing.assert_array_equal(batch.sample.world_pos[b, :, :v],
                                          split[int(i)]["world_pos"][t - 1:t + 2])
    streams = [sampler.windows(0, stream) for stream in range(3)]
    assert not all(np.array_equal(streams[0], s) for s in streams[1:])
    assert not np.array_equal(sampler.windows(0), ip.BatchSampler(episodes, 8, 4).windows(0))


def test_every_window_is_drawn_in_proportion(two_bucket_dataset):
    _, episodes = _episodes(two_bucket_dataset)
    frames = [t["world_pos"].shape[0] for t in two_bucket_dataset.split("train")]
    want = {(i, t) for i, n in enumerate(frames) for t in range(1, n - 1)}
    sampler = ip.BatchSampler(episodes, batch_size=8, seed=0)
    drawn = np.concatenate([sampler.windows(s) for s in range(400)])
    assert {tuple(map(int, w)) for w in drawn} == want
    small = sum(n - 2 for n in frames[:3]) / len(want)  # share of windows in the small bucket
    assert np.mean(drawn[:, 0] < 3) == pytest.approx(small, abs=0.06)


def test_node_types_outside_the_dataset_config_are_refused(two_bucket_dataset):
    spec, _ = _episodes(two_bucket_dataset)
    with pytest.raises(ValueError, match="trajectory 0: node types HANDLE"):
        ip.load_episodes(two_bucket_dataset.split("train"), spec, ("NORMAL", "OBSTACLE"),
                         progress=False)


def test_prefetcher_yields_in_order_and_reraises():
    with ip.Prefetcher(lambda s: s * s, 3, 10, depth=2, place=lambda x: -x) as it:
        assert list(it) == [(s, -s * s) for s in range(3, 10)]

    def broken(step):
        if step == 5:
            raise RuntimeError("bad shard")
        return step

    with ip.Prefetcher(broken, 3, 10) as it:
        got = []
        with pytest.raises(RuntimeError, match="bad shard"):
            for item in it:
                got.append(item)
        assert got == [(3, 3), (4, 4)]


def test_prefetcher_close_stops_the_thread_early():
    before = threading.active_count()
    it = ip.Prefetcher(lambda s: s, 0, 10**9, depth=2)
    assert [s for s, _ in itertools.islice(iter(it), 3)] == [0, 1, 2]
    it.close()
    assert not it._thread.is_alive() and threading.active_count() == before


def _reference_max_pairs(episodes, spec, node_based):
    """(most pairs, most candidates) over every frame by a plain per-frame loop at a capacity far
    above any count (a second path: no lax.map, no chunking)."""
    top, cands = 0, 0
    for ep in episodes:
        if not ep.scene.has_contact:
            continue
        for pos in ep.world_pos:
            if node_based:
                c = find_world_edges(ep.scene, pos, spec.r_world, 4096)
            else:
                c = find_facet_contacts(ep.scene, pos, spec.r_facet, 4096)
            assert int(c.overflow) == 0
            top, cands = max(top, int(jax.device_get(c.count))), max(cands, int(c.candidates))
    return top, cands


@pytest.mark.parametrize("node_based", [False, True])
def test_capacity_fitted_to_the_data(two_bucket_dataset, node_based):
    spec, episodes = _episodes(two_bucket_dataset)
    sim = Simulator(model_config("mgn" if node_based else "maven", latent=8, layers=1), spec)
    top, cands = _reference_max_pairs(episodes, spec, node_based)
    assert cands >= top > 0
    assert ip.max_contacts(episodes, sim, progress=False) == (top, cands, 0)
    cap = ip.fit_capacity(episodes, sim, progress=False)
    need = max(top, cands / sim.config.contact.candidate_factor)
    assert cap == scene_lib.bucket_size(int(np.ceil(ip.CAPACITY_MARGIN * need)))
    if not node_based:  # 2 x the deformable contact facets is far more than the data needs
        assert cap < min(ep.scene.contact_capacity for ep in episodes if ep.scene.has_contact)
    fitted = ip.with_capacity(episodes, cap)
    assert all(ep.scene.contact_capacity == cap for ep in fitted if ep.scene.has_contact)
    assert ip.max_contacts(fitted, sim, progress=False) == (top, cands, 0)
    # a capacity below the data's count overflows; fitting then grows it until the counts are
    # exact, and ends where it ends from ample slots (never at the overflowing capacity)
    tight = ip.with_capacity(episodes, max(top // 4, 1))
    assert ip.max_contacts(tight, sim, progress=False)[2] > 0
    assert ip.fit_capacity(tight, sim, progress=False) == cap
    assert ip.fit_capacity(tight, sim, progress=False, minimum=4 * cap) == 4 * cap


def test_only_the_episodes_that_overflowed_are_searched_again(two_bucket_dataset, monkeypatch):
    spec, episodes = _episodes(two_bucket_dataset)
    sim = Simulator(model_config("maven", latent=8, layers=1), spec)
    cap = ip.fit_capacity(episodes, sim, progress=False)
    rows = ip.episode_contacts(episodes, sim, progress=False)
    touching = np.flatnonzero(rows[:, 0])
    assert len(touching) >= 2 and not rows[:, 2].any()
    tight = list(episodes)
    tight[touching[0]] = ip.with_capacity([episodes[touching[0]]], max(rows[touching[0], 0] // 4,
                                                                       1))[0]
    searched = []
    real = ip.episode_contacts
    monkeypatch.setattr(ip, "episode_contacts",
                        lambda eps, *a: searched.append(len(eps)) or real(eps, *a))
    assert ip.fit_capacity(tight, sim, progress=False) == cap  # as from ample slots
    assert searched[0] == len(episodes) and set(searched[1:]) == {1}


@pytest.mark.parametrize("model", ["maven", "mgn"])
def test_every_contact_of_a_generated_cg_grasp_fits(fem_generate, model):
    """A generated cg grasp (the cone in the jaws: thousands of facet pairs and world edges a
    frame) overflows the scene's default slots; the fitted capacity holds every pair of every
    frame, the same count as a search with 4x the slots (no frame loses a pair)."""
    from experiments.configs import get_config
    from experiments.factory import make_simulator

    traj, _, failures = fem_generate.make_trajectory("cg", "tiny", 0, "train", 0, steps=8)
    assert failures == []
    config = get_config("cg", model, "tiny")
    spec = ip.data_spec(config, ())
    sim = make_simulator(config, spec)
    ep = ip.make_episode(traj, spec)
    assert ip.max_contacts([ep], sim, progress=False)[2] > 0  # the default overflows
    cap = ip.fit_capacity([ep], sim, progress=False)
    pairs, _, over = ip.max_contacts(ip.with_capacity([ep], cap), sim, progress=False)
    assert over == 0 and pairs <= cap
    assert ip.max_contacts(ip.with_capacity([ep], 4 * cap), sim, progress=False)[0] == pairs
