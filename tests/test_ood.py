"""The out-of-distribution report (`experiments.ood`): the training ranges against a numpy pass
over the same raw features (a second method), a training scene reported as inside, and the same
scene turned 90°, scaled 3x or with a 5x faster tool flagged; evaluation writes the report."""

from __future__ import annotations

import json

import jax
import numpy as np
import pytest
from scipy.spatial.transform import Rotation
from test_simulator import random_variables

from experiments import input_pipeline as ip
from experiments import ood
from experiments.research.benchmark import scenes
from maven_jax.simulator import Simulator, model_config


def _episode(traj, spec):
    return ip.with_capacity([ip.make_episode(traj, spec)], 256)[0]


@pytest.fixture(scope="module")
def case():
    spec = scenes.data_spec("mbd")
    traj = scenes.mbd_scene(10, (1, 2, 4), (2.0, 6.0, 20.0)).traj
    sim = Simulator(model_config("maven", latent=8, layers=1), spec)
    ep = _episode(traj, spec)
    variables = random_variables(sim, ep.scene, ip.sample_at(ep, 1))
    norm = variables["norm"]
    for t in range(1, ep.num_frames - 1):
        norm = jax.jit(sim.update_normalizers)(norm, ep.scene, ip.sample_at(ep, t),
                                               jax.random.PRNGKey(t))
    variables = {"params": variables["params"], "norm": norm}
    return sim, spec, traj, ep, variables, ood.training_ranges(sim, [ep])


def test_training_ranges_equal_a_numpy_pass_over_the_raw_features(case):
    sim, _, _, ep, _, ranges = case
    lo, hi, speed = {}, {}, []
    for t in range(1, ep.num_frames - 1):
        w = ep.world_pos
        _, raw, _ = sim._raw(ep.scene, w[t - 1], w[t], w[t + 1], ep.fields[t])
        for k, (x, m) in raw.items():
            rows = np.asarray(x).reshape(-1, x.shape[-1])[np.asarray(m).reshape(-1)]
            lo[k] = np.minimum(lo.get(k, np.inf), rows.min(0))
            hi[k] = np.maximum(hi.get(k, -np.inf), rows.max(0))
        kin = np.asarray(ep.scene.node_type) != 0
        speed.append(np.linalg.norm(w[t + 1] - w[t], axis=-1)[kin & np.asarray(
            ep.scene.vertex_mask)].max())
    assert set(ranges["groups"]) == set(lo) >= {"vertex", "cell", "facet", "contact"}
    for k in lo:
        np.testing.assert_allclose(ranges["groups"][k]["min"], lo[k], rtol=1e-6, err_msg=k)
        np.testing.assert_allclose(ranges["groups"][k]["max"], hi[k], rtol=1e-6, err_msg=k)
    np.testing.assert_allclose(ranges["tool_speed"], [min(speed), max(speed)], rtol=1e-6)
    assert 0 < ranges["contacts"][0] <= ranges["contacts"][1]


def _report(case, traj):
    sim, spec, _, _, variables, ranges = case
    ep = _episode(traj, spec)
    return ood.report(sim, variables, ranges, ep.scene, ep.world_pos, ep.fields, ep.num_frames)


def test_the_training_scene_is_inside_and_turned_scaled_or_faster_scenes_are_flagged(case):
    _, spec, traj, _, _, _ = case
    same = _report(case, traj)
    assert all(g["share_outside"] == 0 for g in same["groups"].values())
    assert ood.warnings(same) == [] and ood.warning_line(same) is None
    turn = Rotation.from_euler("z", 90, degrees=True).as_matrix().astype(np.float32)
    turned = {**traj, "mesh_pos": traj["mesh_pos"] @ turn.T,
              "world_pos": traj["world_pos"] @ turn.T}
    scaled = {**traj, "mesh_pos": 3 * traj["mesh_pos"], "world_pos": 3 * traj["world_pos"]}
    kin = traj["node_type"] != 0
    fast = {**traj, "world_pos": traj["world_pos"].copy()}
    fast["world_pos"][:, kin] = traj["world_pos"][:1, kin] + 5 * (
        traj["world_pos"][:, kin] - traj["world_pos"][:1, kin])
    for name, t in (("turned", turned), ("scaled", scaled), ("fast", fast)):
        assert ood.warnings(_report(case, t)), name
    assert any(w.startswith("tool speed") for w in ood.warnings(_report(case, fast)))
    assert "cell_vec inputs" in ood.warning_line(_report(case, turned))


def test_evaluation_writes_the_report_and_its_ranges(reference):
    """The reference run's evaluation (of its own test split, which it trained beside) wrote
    the report next to the errors and kept the ranges with the run."""
    metrics = json.loads((reference["run"] / "metrics.json").read_text())
    rep = metrics["out_of_distribution"]
    assert set(rep) >= {"groups", "contacts", "tool_speed", "flagged_trajectories"}
    ranges = ood.read_ranges(reference["run"])
    assert set(rep["groups"]) == set(ranges["groups"])
    assert all(0 <= g["share_outside"] <= 1 for g in rep["groups"].values())
