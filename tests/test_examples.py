"""The example scenes of experiments/examples/ (one per family: bend for mbd, press for dp, grasp
for cg; docs/simulate.md): each is the scene its family's generator builds for the fixed draw in
its make.py, rewritten byte for byte by that script; the dp and cg ones read by
`scene_file.load_scene` against a run of their family give the generator's vertices, node
types, cells, surfaces and tool motion, and its own frames 0 and 1 (the FEM's); and the wheel
ships them with the shipped runs, so that the installed package simulates from any folder."""

from __future__ import annotations

import importlib.util
import json
import os
import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest
from conftest import ROOT

import experiments
from data_tools import generate
from data_tools.families import FAMILIES
from data_tools.scenes import cg, dp
from data_tools.scenes.common import simulate
from experiments import input_pipeline as ip
from experiments import scene_file, shipped
from experiments.configs import get_config
from experiments.factory import make_simulator
from maven_jax import data
from maven_jax.data import Dataset, NodeType

EXAMPLES = {"mbd": "bend", "dp": "press", "cg": "grasp"}  # family: its example folder
GENERATORS = {"dp": dp, "cg": cg}


def make_script(name: str):
    """experiments/examples/NAME/make.py as a module (its PARAMS and main(out))."""
    path = scene_file.EXAMPLES_DIR / name / "make.py"
    spec = importlib.util.spec_from_file_location(f"examples_{name}_make", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_every_family_has_an_example_scene_inside_the_package():
    """EXAMPLE_SCENES names one scene file per generator family, in the experiments package
    (what the wheel ships as package data); the default scene is mbd's, the default run's."""
    package = Path(experiments.__file__).resolve().parent
    assert set(scene_file.EXAMPLE_SCENES) == set(FAMILIES)
    for family, path in scene_file.EXAMPLE_SCENES.items():
        assert path == package / "examples" / EXAMPLES[family] / "scene.json"
        assert path.is_file(), path
    assert scene_file.DEFAULT_SCENE == scene_file.EXAMPLE_SCENES["mbd"]


@pytest.mark.parametrize("name", sorted(EXAMPLES.values()))
def test_make_rewrites_the_committed_example_byte_for_byte(name, tmp_path):
    """Each example's make.py, run into an empty folder, writes exactly the committed files."""
    make_script(name).main(tmp_path)
    folder = scene_file.EXAMPLES_DIR / name
    committed = sorted(p.name for p in folder.iterdir() if p.is_file() and p.name != "make.py")
    assert sorted(p.name for p in tmp_path.iterdir()) == committed
    for file in committed:
        assert (tmp_path / file).read_bytes() == (folder / file).read_bytes(), file


@pytest.mark.parametrize("family", sorted(GENERATORS))
def test_example_parameters_are_ones_the_generator_draws(family):
    """Each number of the example's draw lies inside what the family's `sample_params` draws
    at the small preset (300 draws), and each flag or choice is one it draws."""
    params = make_script(EXAMPLES[family]).PARAMS
    draws = [GENERATORS[family].sample_params(np.random.default_rng(s), "small")
             for s in range(300)]
    assert set(params) == set(draws[0])
    for key, value in params.items():
        seen = [d[key] for d in draws]
        if key == "mesh_seed":
            continue
        if isinstance(value, (bool, str)) or key == "poisson" and family == "cg":
            assert value in seen, key
        else:
            assert min(seen) <= value <= max(seen), (key, value, min(seen), max(seen))


def template_dataset(family: str, out: Path) -> Path:
    """A dataset folder of `family` as its generator writes it (shards, then meta.json by
    `data_tools.generate`), of one training trajectory: a small-preset draw's first 2 load steps
    at the draw's own speed (the tool still clear of the part: the FEM takes no Newton step;
    seed 2, whose cg draw's jaws start clear of its cone, as the grasp example's do)."""
    mod = GENERATORS[family]
    seed = generate.trajectory_seed(2, "train", 0, 0)
    params = mod.sample_params(np.random.default_rng(seed), "small")
    traj, info = simulate(mod.build(params)._replace(num_frames=2))
    assert info["iterations"] == [0, 0], info  # clear of the part: frames 0..2 at rest
    data.write_shard(out, "train", 0, 1, [traj], element_types=list(mod.ELEMENT_TYPES))
    splits = {"train": 1, "valid": 0, "test": 0}
    run = {"family": family, "preset": "small", "seed": 2, "splits": splits, "steps": None}
    generate._write_dataset_meta(out, mod, run, {"infos": {"train/0": dict(info, params=params)},
                                                 "failures": []})
    return out


@pytest.fixture(scope="module")
def family_runs(tmp_path_factory):
    """run(family) -> a `shipped.Run` of that family as `load_scene` reads it: the tiny
    preset's MAVEN (untrained: loading a scene needs the config, data spec, simulator and the
    training data's sizes, not the parameters) on a `template_dataset` of the family (a draw of
    the small preset: the examples' size)."""
    cache = {}

    def run(family: str) -> shipped.Run:
        if family not in cache:
            ds = Dataset(template_dataset(family, tmp_path_factory.mktemp(family)))
            config = get_config(family, "maven", "tiny")
            spec = ip.data_spec(config, ds.fields)
            cache[family] = shipped.Run(ds.root, config, ds, spec, make_simulator(config, spec),
                                        None, 0, shipped.size_stats(ds.split("train")), None,
                                        None)
        return cache[family]

    return run


@pytest.mark.parametrize("family", sorted(GENERATORS))
def test_example_scene_is_the_generator_scene(family, family_runs):
    """press (dp) and grasp (cg) read by `load_scene` against a run of their family: every
    vertex, node type, tet and obstacle facet of the generator's scene for the make.py draw,
    the tool on the generator's path at every frame (the scene's steps: its last keyframe),
    and frames 0 and 1 (positions and fields) those the generator's FEM solves; the prepared
    kinematic positions (canonical vertex order) are the same path."""
    gen = GENERATORS[family].build(make_script(EXAMPLES[family]).PARAMS)
    truth, _ = simulate(gen._replace(num_frames=1))  # the generator's frames 0 and 1
    run = family_runs(family)
    inp = scene_file.load_scene(scene_file.EXAMPLE_SCENES[family], run)
    traj, frames = inp.trajectory, gen.num_frames
    world = inp.kinematic_positions.frames(0, frames + 1)  # every frame, made when asked for
    assert inp.length_factor == 1.0 and inp.length_unit == "m"
    assert world.shape == (frames + 1, *truth["mesh_pos"].shape)
    assert inp.kinematic_positions.shape[0] == frames - 1
    np.testing.assert_array_equal(traj["node_type"], truth["node_type"])
    assert np.sum(traj["node_type"] == NodeType.HANDLE) == len(gen.handle_nodes) > 0
    np.testing.assert_allclose(traj["mesh_pos"] + inp.origin, truth["mesh_pos"], atol=1e-7)
    for key in ("cells_tet", "cells_hex", "obstacle_facets"):  # the same rows, in any order
        rows = lambda a: sorted(map(tuple, np.asarray(a).tolist()))  # noqa: E731
        assert rows(traj[key]) == rows(truth[key]), key
    np.testing.assert_allclose(traj["world_pos"][:2] + inp.origin, truth["world_pos"], atol=1e-7)
    np.testing.assert_array_equal(world[:3], traj["world_pos"])
    for name in run.spec.fields:
        np.testing.assert_allclose(traj[name][:2], truth[name], atol=1e-6)
    tool = traj["node_type"] == NodeType.OBSTACLE
    path = np.stack([gen.obstacle_pos(float(t)) for t in range(frames + 1)])
    np.testing.assert_allclose(world[:, tool] + inp.origin, path, atol=1e-7)
    rows = inp.new_id[np.flatnonzero(tool)]
    np.testing.assert_allclose(np.asarray(inp.kinematic_positions)[:, rows] + inp.origin,
                               path[2:], atol=1e-7)
    moved = np.linalg.norm(path[-1] - path[0], axis=-1)
    assert moved.min() > 0.01  # m: the tool really travels (dp 25 mm down, cg 17 mm a jaw)


def test_the_wheel_ships_the_examples_and_simulates_from_any_folder(installed_wheel,
                                                                    tmp_path):
    """The built wheel holds every file of experiments/examples/ and experiments/pretrained/;
    installed alone (--no-deps, on PYTHONPATH) `python -m experiments.simulate --steps 2`
    with no scene runs from an unrelated folder on the installed example and run."""
    names = set(zipfile.ZipFile(installed_wheel["wheel"]).namelist())
    for folder in ("examples", "pretrained"):
        files = [p.relative_to(ROOT).as_posix() for p in (ROOT / "experiments" / folder).rglob("*")
                 if p.is_file() and "__pycache__" not in p.parts]
        assert files, folder
        missing = sorted(set(files) - names)
        assert not missing, missing
    site = installed_wheel["site"]
    cwd = tmp_path / "elsewhere"
    cwd.mkdir()
    env = dict(os.environ, PYTHONPATH=str(site), JAX_PLATFORMS="cpu")
    where = subprocess.run(
        [sys.executable, "-c", "import data_tools, experiments, maven_jax; print(*[m.__file__ "
         "for m in (data_tools, experiments, maven_jax)], sep='\\n')"],
        cwd=cwd, env=env, capture_output=True, text=True, timeout=120)
    assert where.returncode == 0, where.stderr[-2000:]
    assert all(Path(f).resolve().is_relative_to(site.resolve())
               for f in where.stdout.split()), where.stdout
    proc = subprocess.run([sys.executable, "-m", "experiments.simulate", "--steps", "2",
                           "--out", "out", "--quiet"], cwd=cwd, env=env, capture_output=True,
                          text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    summary = json.loads((cwd / "out" / "summary.json").read_text())
    assert summary["steps"] == 2 and summary["frames_written"] == 4
    assert summary["first_nonfinite_step"] is None
    scene = Path(summary["source"]).resolve()
    assert scene == (site / "experiments" / "examples" / "bend" / "scene.json").resolve()
    assert (cwd / "out" / "rollout.xdmf").is_file() and (cwd / "out" / "rollout.h5").is_file()
