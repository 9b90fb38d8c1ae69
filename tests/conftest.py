"""Shared fixtures: a tiny valid mixed scene (hex + tet + kinematic quad and triangle), a tiny
dataset folder written with `maven_jax.data`, the session's tiny end-to-end training run and the
slow commands, and the rule that marks the slow tests.

Slow by rule: a test is marked `slow` when it uses (directly or through another fixture) one of
`SLOW_FIXTURES`: the commands that train, generate with the FEM solver or start processes; and
when it is parametrised by a registered model that is not the first of its network class
(`network_class_representatives`: the variants run the same network code with other flags).
`make test` runs everything; `make test-fast` (`-m "not slow"`) leaves those out."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pytest
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components

from maven_jax import data

SLOW_FIXTURES = {
    "shared": "the folder of the session's training run",
    "reference": "the session's tiny end-to-end run: generates, trains, evaluates",
    "train_cli": "`python -m experiments.train` in a subprocess",
    "train_main": "`experiments.train.main` in this process",
    "train_steps": "the pipeline's training steps (`experiments.train`), many, in this process",
    "fem_generate": "the ground-truth FEM generator, solving for real",
    "profile_training_step": "`profile_network --train`: a training step of a paper-size scene",
    "rollout_rate_main": "`rollout_rate`: batched rollouts of a paper-size scene",
    "bench_gpu_script": "the GPU script with a stand-in python: a process per command",
    "installed_wheel": "pip builds the package's wheel and installs it into a folder",
}


TEST_XLA_FLAGS = "--xla_cpu_use_fusion_emitters=false"


def pytest_configure(config):
    """One compilation cache per test session, in a fresh folder: the xdist workers (started
    after this, with this environment), this process and the commands the tests start reuse
    each other's compiled programs instead of compiling the same model again. One more fresh
    folder (`shared`) holds the session's reference run, for every worker.

    The tests compile for compile time, not run time (`TEST_XLA_FLAGS`,
    `jax_disable_most_optimizations`: LLVM at -O0, no expensive passes, XLA's older loop
    emitter for fusions). The programs compute the same values and compile in about half the
    time; the tests' programs are small, so running them less optimised costs little. Speed is
    measured by the scripts of docs/, never here."""
    if not hasattr(config, "workerinput"):
        config.compile_cache = tempfile.mkdtemp(prefix="maven_jax_tests_")
        config.shared = tempfile.mkdtemp(prefix="maven_jax_shared_")
        os.environ.update(JAX_COMPILATION_CACHE_DIR=config.compile_cache,
                          MAVEN_JAX_TEST_SHARED=config.shared,
                          JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0",
                          JAX_DISABLE_MOST_OPTIMIZATIONS="1",
                          XLA_FLAGS=f"{os.environ.get('XLA_FLAGS', '')} {TEST_XLA_FLAGS}".strip())
    import jax

    jax.config.update("jax_compilation_cache_dir", os.environ["JAX_COMPILATION_CACHE_DIR"])
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0)
    jax.config.update("jax_disable_most_optimizations", True)


def pytest_unconfigure(config):
    run = getattr(config, "reference_run", None)
    if run is not None:  # another worker may still be waiting for it
        run.wait()
    if hasattr(config, "compile_cache"):
        shutil.rmtree(config.compile_cache, ignore_errors=True)
        shutil.rmtree(config.shared, ignore_errors=True)


def network_class_representatives() -> list[str]:
    """The first registered model of each network class; the others are its variants (the
    same network class, other flags)."""
    from maven_jax.models import REGISTRY
    from maven_jax.simulator import model_config

    first = {}
    for name, m in REGISTRY.items():
        first.setdefault(type(m.network(model_config(name), 1)), name)
    return sorted(first.values())


def pytest_collection_modifyitems(config, items):
    """Mark `slow` every test whose fixture closure holds one of SLOW_FIXTURES or that is
    parametrised by a variant model (not in `network_class_representatives`), and put the
    tests parametrised by a registered model (`name`) in one xdist group per model: under
    `--dist loadgroup` one worker runs them all and traces and compiles that model once.
    The tests that wait for the reference run go last, so the workers run the others while
    it trains (`pytest_collection_finish`)."""
    from maven_jax.models import REGISTRY

    representatives = network_class_representatives()
    items.sort(key=_needs_reference)  # stable: the others keep their order
    for item in items:
        if SLOW_FIXTURES.keys() & set(getattr(item, "fixturenames", ())):
            item.add_marker(pytest.mark.slow)
        name = getattr(getattr(item, "callspec", None), "params", {}).get("name")
        if name in REGISTRY:
            item.add_marker(pytest.mark.xdist_group(name))
            if name not in representatives:
                item.add_marker(pytest.mark.slow)


def pytest_collection_finish(session):
    """Start the reference run in the background as soon as a selected test needs it (the
    first worker to get here starts it; `reference` waits for it)."""
    needed = any(map(_needs_reference, session.items))
    if needed and not session.config.option.collectonly:
        session.config.reference_run = start_reference(Path(os.environ["MAVEN_JAX_TEST_SHARED"]))


def _needs_reference(item) -> bool:
    return "reference" in getattr(item, "fixturenames", ())


UNIT_HEX = np.array(
    [[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0], [0, 0, 1], [1, 0, 1], [1, 1, 1], [0, 1, 1]], float
)
UNIT_TET = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], float)


def tiny_trajectory(num_frames: int = 3, seed: int = 0, stress: bool = True) -> dict:
    """19 vertices: a unit hex (0-7, vertex 0 HANDLE), a unit tet (8-11), a kinematic quad (12-15)
    and triangle (16-18). Positions move a little per frame; float64 on purpose (writer casts)."""
    rng = np.random.default_rng(seed)
    quad = np.array([[0, 0, -1], [1, 0, -1], [1, 1, -1], [0, 1, -1]], float)
    tri = np.array([[3, 0, 0], [4, 0, 0], [3, 1, 0]], float)
    mesh_pos = np.concatenate([UNIT_HEX, UNIT_TET + [2.0, 0, 0], quad, tri])
    node_type = np.zeros(len(mesh_pos), np.int64)
    node_type[0] = data.NodeType.HANDLE
    node_type[12:] = data.NodeType.OBSTACLE
    motion = 0.01 * rng.standard_normal((num_frames, len(mesh_pos), 3)).cumsum(axis=0)
    traj = {
        "mesh_pos": mesh_pos,
        "world_pos": mesh_pos + motion,
        "node_type": node_type,
        "cells_tet": np.array([[8, 9, 10, 11]]),
        "cells_hex": np.arange(8)[None],
        "obstacle_facets": np.array([[12, 13, 14, 15], [16, 17, 18, -1]]),
    }
    if stress:
        traj["stress"] = rng.uniform(0, 5, (num_frames, len(mesh_pos), 1))
    return traj


def tiny_meta(splits: dict[str, int], shards: dict[str, int], stress: bool = True) -> dict:
    """meta.json for `tiny_trajectory` data: splits {name: num_trajectories}, shards {name: n}."""
    names = [*data.REQUIRED_FIELDS, *(["stress"] if stress else [])]
    return {
        "format_version": data.FORMAT_VERSION,
        "name": "tiny",
        "units": {"length": "m", "stress": "Pa"},
        "dt": 0.1,
        "fields": {f: data.FIELDS[f] for f in names},
        "node_types": data.NODE_TYPES,
        "element_types": ["tet4", "hex8"],
        "splits": {s: {"num_trajectories": n, "num_shards": shards[s]} for s, n in splits.items()},
        "source": {"generator": "tests", "params": {}, "seed": 0},
    }


def lstsq_scripted_fit(traj: dict, script: np.ndarray) -> np.ndarray:
    """[T-1,V,3] per step, each body's (scipy connected component of cells and facets)
    least-squares affine map in rest coordinates of its kinematic vertices' motion, min-norm
    (numpy lstsq), at every vertex of the body; 0 on a body without kinematic vertices."""
    rest, kin = traj["mesh_pos"], traj["node_type"] != int(data.NodeType.NORMAL)
    v = len(rest)
    elems = [e[e >= 0] for key in ("cells_hex", "cells_tet", "obstacle_facets")
             for e in traj.get(key, np.zeros((0, 4), int))]
    rows = np.concatenate([np.full(len(e) - 1, e[0]) for e in elems])
    cols = np.concatenate([e[1:] for e in elems])
    _, body = connected_components(sp.coo_matrix((np.ones(len(rows)), (rows, cols)), (v, v)))
    out = np.zeros((len(script) - 1, v, 3))
    for b in np.unique(body):
        mine, src = body == b, (body == b) & kin
        if not src.any():
            continue
        centre = rest[src].mean(0)
        a_src = np.c_[np.ones(src.sum()), rest[src] - centre]
        a_mine = np.c_[np.ones(mine.sum()), rest[mine] - centre]
        for t in range(len(script) - 1):
            coef = np.linalg.lstsq(a_src, (script[t + 1] - script[t])[src], rcond=1e-6)[0]
            out[t, mine] = a_mine @ coef
    return out


@pytest.fixture
def tiny_dataset(tmp_path):
    """A dataset folder: train = 2 shards (3 + 2 trajectories, T = 3..7), valid = 1 shard (2)."""
    root = tmp_path / "ds"
    layout = {"train": [[0, 1, 2], [3, 4]], "valid": [[5, 6]]}
    for split, shards in layout.items():
        for i, seeds in enumerate(shards):
            trajs = [tiny_trajectory(3 + s % 5, seed=s) for s in seeds]
            data.write_shard(root, split, i, len(shards), trajs)
    counts = {s: sum(map(len, v)) for s, v in layout.items()}
    data.write_meta(root, tiny_meta(counts, {s: len(v) for s, v in layout.items()}))
    return root


@pytest.fixture
def make_trajectory():
    """`tiny_trajectory` as a fixture: make_trajectory(num_frames=3, seed=0, stress=True)."""
    return tiny_trajectory


@pytest.fixture
def make_meta():
    """`tiny_meta` as a fixture: make_meta(splits, shards, stress=True)."""
    return tiny_meta


# The tiny end-to-end training run shared by the training, faults and study tests.
ROOT = Path(__file__).resolve().parents[1]
BENCH_GPU_SCRIPT = ROOT / "experiments" / "research" / "bench_gpu.sh"
TRAIN_CLI = [sys.executable, "-m", "experiments.train", "--dataset", "mbd", "--model", "maven",
             "--preset", "tiny", "--quiet"]


def train_env(cache: Path, devices: int = 1) -> dict:
    """Environment of a training subprocess: CPU, its own compilation cache, `devices` devices."""
    env = dict(os.environ, JAX_COMPILATION_CACHE_DIR=str(cache), PYTHONUNBUFFERED="1",
               JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0", JAX_PLATFORMS="cpu")
    if devices > 1:
        env["XLA_FLAGS"] = (f"{env.get('XLA_FLAGS', '')} "
                            f"--xla_force_host_platform_device_count={devices}").strip()
    return env


def run_train(args, cache, devices=1, timeout=600) -> subprocess.CompletedProcess:
    """`python -m experiments.train` on the tiny preset with extra `args`."""
    return subprocess.run(TRAIN_CLI + args, cwd=ROOT, env=train_env(cache, devices),
                          capture_output=True, text=True, timeout=timeout)


@pytest.fixture(scope="session")
def train_cli():
    """`run_train`: a training subprocess on the tiny preset (slow by rule)."""
    return run_train


@pytest.fixture(scope="session")
def train_main():
    """`experiments.train.main`, training in this process (slow by rule)."""
    from experiments import train

    return train.main


@pytest.fixture(scope="session")
def train_steps():
    """The `experiments.train` module, whose train steps the test runs many times (slow by
    rule)."""
    from experiments import train

    return train


@pytest.fixture(scope="session")
def profile_training_step():
    """`experiments.research.profile_network.main`, given `--train B` (slow by rule)."""
    from experiments.research import profile_network

    return profile_network.main


@pytest.fixture(scope="session")
def rollout_rate_main():
    """`experiments.research.rollout_rate.main` (slow by rule)."""
    from experiments.research import rollout_rate

    return rollout_rate.main


@pytest.fixture(scope="session")
def bench_gpu_script():
    """`run(tmp_path, *args, **env) -> (process, commands)`: experiments/research/bench_gpu.sh
    with `tests/python_stand_in.py` for PY (slow by rule)."""
    stand_in = ROOT / "tests" / "python_stand_in.py"

    def run(tmp_path: Path, *args: str, **env_vars: str):
        python = tmp_path / "python"
        python.write_text(f'#!/bin/sh\nexec "{sys.executable}" "{stand_in}" "$@"\n')
        python.chmod(0o755)
        log = tmp_path / "commands.jsonl"
        log.unlink(missing_ok=True)
        env = dict(train_env(tmp_path / "xla"), PY=str(python), REQUIRE_GPU="0",
                   STAND_IN_LOG=str(log), DATA=str(tmp_path / "data"),
                   DOCS=str(tmp_path / "docs"), RUNS=str(tmp_path / "runs"), **env_vars)
        proc = subprocess.run(["bash", str(BENCH_GPU_SCRIPT), *args], cwd=ROOT, env=env,
                              capture_output=True, text=True, timeout=300)
        lines = log.read_text().splitlines() if log.exists() else []
        return proc, [json.loads(x) for x in lines]

    return run


PACKAGE_FILES = ("pyproject.toml", "README.md", "maven_jax", "experiments", "data_tools")


@pytest.fixture(scope="session")
def installed_wheel(tmp_path_factory) -> dict:
    """{"wheel": path, "site": folder}: the package's wheel, built offline by pip from a copy of
    the source (`PACKAGE_FILES`, no caches: the build writes into its source folder) with this
    environment's setuptools (the dev extra's, >= 70.1), then installed with --no-deps into
    `site`, a folder to put on PYTHONPATH (slow by rule)."""
    root = tmp_path_factory.mktemp("wheel")
    src, dist, site = root / "src", root / "dist", root / "site"
    src.mkdir()
    for name in PACKAGE_FILES:
        if (ROOT / name).is_dir():
            shutil.copytree(ROOT / name, src / name,
                            ignore=shutil.ignore_patterns("__pycache__", "*.pyc"))
        else:
            shutil.copy2(ROOT / name, src / name)

    def pip(*args: str) -> None:
        proc = subprocess.run([sys.executable, "-m", "pip", "--disable-pip-version-check",
                               "--no-input", *args], capture_output=True, text=True, timeout=300)
        hint = (" (setuptools>=70.1, a dev extra of pyproject.toml, is not installed here: make "
                ".venv)" if "bdist_wheel" in proc.stdout + proc.stderr else "")
        assert proc.returncode == 0, (f"pip {args[0]}{hint}: {proc.stdout[-2000:]}"
                                      f"{proc.stderr[-3000:]}")

    pip("wheel", "--no-deps", "--no-build-isolation", "--no-index", "-w", str(dist), str(src))
    wheels = sorted(dist.glob("maven_jax-*.whl"))
    assert len(wheels) == 1, wheels
    pip("install", "--no-deps", "--no-index", "--target", str(site), str(wheels[0]))
    return {"wheel": wheels[0], "site": site}


@pytest.fixture(scope="session")
def fem_generate():
    """The `data_tools.generate` module, whose FEM solver the test runs (slow by rule)."""
    import data_tools.generate as gen

    return gen


# What the reference run's background launcher writes when the run ends (its exit status, output).
REFERENCE_RECORD = "reference.json"
_REFERENCE_LAUNCHER = """import json, os, subprocess, sys
proc = subprocess.run(sys.argv[2:], capture_output=True, text=True)
record = {"rc": proc.returncode, "out": proc.stdout, "err": proc.stderr[-5000:]}
with open(sys.argv[1] + ".tmp", "w") as f:
    json.dump(record, f)
os.replace(sys.argv[1] + ".tmp", sys.argv[1])"""


def start_reference(shared: Path) -> subprocess.Popen | None:
    """Start the reference run (generate data/, train run/, evaluate) in the background unless
    some process of this session already has; it writes `REFERENCE_RECORD` when it ends."""
    shared.mkdir(parents=True, exist_ok=True)
    try:
        os.close(os.open(shared / "started", os.O_CREAT | os.O_EXCL))
    except FileExistsError:
        return None
    cmd = TRAIN_CLI + ["--run", str(shared / "run"), "--data", str(shared / "data")]
    return subprocess.Popen([sys.executable, "-c", _REFERENCE_LAUNCHER,
                             str(shared / REFERENCE_RECORD), *cmd],
                            cwd=ROOT, env=train_env(shared / "xla"))


@pytest.fixture(scope="session")
def shared() -> Path:
    """A folder shared by all xdist workers of this session (or this process without xdist)."""
    return Path(os.environ["MAVEN_JAX_TEST_SHARED"])


@pytest.fixture(scope="session")
def reference(shared) -> dict:
    """The uninterrupted reference run: generates data/, trains run/, evaluates; once, started
    at collection (`pytest_collection_finish`) or here."""
    start_reference(shared)
    record, deadline = shared / REFERENCE_RECORD, time.monotonic() + 1800
    while not record.exists():
        if time.monotonic() > deadline:
            pytest.fail(f"{record}: the reference run did not finish in 30 minutes")
        time.sleep(0.5)
    out = json.loads(record.read_text())
    assert out["rc"] == 0, out["err"]
    return dict(out, run=shared / "run", data=shared / "data", cache=shared / "xla")
