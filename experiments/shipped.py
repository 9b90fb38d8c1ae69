"""Runs for `experiments.simulate`: a run folder, or one shipped inside the package
(`pretrained:NAME`), opened through the verified checkpoint path; `--pack` ships a run.

A shipped run is the folder `experiments/pretrained/NAME/` (package data): the best checkpoint
only, its config, metrics and run record, a template dataset (one training trajectory, 3 frames:
what restoring needs) and the training split's size statistics, which a scene's size check
(`experiments.scene_file.check_size`) reads. Opening, packing and naming runs live here, apart
from the scene reading and the rollout, so that either can change without the other.
"""

from __future__ import annotations

import json
import re
import shutil
from pathlib import Path
from typing import Any, NamedTuple

import jax
import numpy as np

from experiments import ood
from experiments.layout import (
    CHECKPOINT_DIR,
    CONFIG_NAME,
    METRICS_NAME,
    RUN_NAME,
    RunError,
    load_run,
)
from maven_jax import data
from maven_jax.data import META_NAME, Dataset, NodeType
from maven_jax.xla import jit

PRETRAINED = "pretrained:"
PRETRAINED_DIR = Path(__file__).resolve().parent / "pretrained"
DEFAULT_RUN = PRETRAINED + "mbd-maven"
PACKED_DATA = "dataset"  # a packed run's template dataset: one training trajectory, 3 frames
STATS_NAME = "training.json"  # a packed run's training-size statistics (`size_stats`)
_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]*$")


class Run(NamedTuple):
    """A trained run read back through the verified checkpoint path (`layout.load_run`)."""

    path: Path
    config: Any
    dataset: Dataset  # its training data (a packed run: the one template trajectory)
    spec: Any
    sim: Any
    variables: dict
    step: int
    stats: dict  # `size_stats` of its training split
    rollout: Any  # jit(sim.rollout), kept so that scenes of one shape compile once
    ranges: dict | None  # its training inputs' ranges (`experiments.ood`); None: not recorded


def shipped_models() -> list[str]:
    """Names of the runs shipped in the package (`--run pretrained:NAME`)."""
    if not PRETRAINED_DIR.is_dir():
        return []
    return sorted(p.name for p in PRETRAINED_DIR.iterdir()
                  if _NAME.match(p.name) and (p / CONFIG_NAME).is_file())


def resolve_run(run: str | Path) -> Path:
    """The folder of `run`: a run folder, or `pretrained:NAME` for a shipped one (RunError
    listing the shipped names when there is none of that name)."""
    text = str(run)
    if not text.startswith(PRETRAINED):
        return Path(text)
    name = text[len(PRETRAINED):]
    if name not in shipped_models():
        raise RunError(f"{text}: no shipped model of that name (shipped: "
                       f"{', '.join(shipped_models()) or 'none yet'}); pass --run RUN_DIR")
    return PRETRAINED_DIR / name


def size_stats(split) -> dict:
    """[min, max] over a split's trajectories of the deformable vertex count and of the rest
    bounding-box diagonal of the deformable bodies (dataset length unit)."""
    verts, extents = [], []
    for traj in split:
        x = traj["mesh_pos"][traj["node_type"] != NodeType.OBSTACLE]
        verts.append(len(x))
        extents.append(float(np.linalg.norm(x.max(0) - x.min(0))))
    return {"deformable_vertices": [min(verts), max(verts)], "extent": [min(extents),
                                                                         max(extents)]}


def open_run(run: str | Path, step: int | None = None) -> Run:
    """A run folder or `pretrained:NAME`, its best (or given) checkpoint restored and verified."""
    path = resolve_run(run)
    packed = path / PACKED_DATA
    data_dir = packed if (packed / META_NAME).is_file() else None
    config, ds, spec, sim, variables, step = load_run(path, step, data_dir)
    stats_file = path / STATS_NAME
    stats = (json.loads(stats_file.read_text()) if stats_file.is_file()
             else size_stats(ds.split("train")))
    ranges = (ood.read_ranges(path) if data_dir is not None  # packed: only what was shipped
              else ood.run_ranges(path, sim, config, ds, spec, progress=False))
    return Run(path, config, ds, spec, sim, variables, int(step), stats, jit(sim.rollout),
               ranges)


def _first_frames(traj: dict, frames: int) -> dict:
    return {k: v[:frames] if k in ("world_pos", *data.OPTIONAL_FIELDS) else v
            for k, v in traj.items()}


def pack_run(run_dir: str | Path, name: str, step: int | None = None,
             dest: str | Path = PRETRAINED_DIR) -> Path:
    """Copy a trained run into `dest/name` with only its best (or given) checkpoint, its config,
    metrics and run record, a template dataset (the first training trajectory cut to 3 frames:
    what restoring needs) and the training split's size statistics; then read it back through
    `open_run` and compare every parameter. It is written under a temporary name and renamed
    when complete, so a failed pack never shows as a shipped model. Returns the new folder."""
    if not _NAME.match(name):
        raise RunError(f"--name {name!r}: letters, digits, '.', '_', '-' only")
    run_dir, final = Path(run_dir), Path(dest) / name
    if final.exists():
        raise RunError(f"{final}: already exists; remove it or choose another --name")
    source = open_run(run_dir, step)
    train = source.dataset.split("train")
    out = Path(dest) / f".{name}.tmp"
    if out.exists():
        shutil.rmtree(out)
    out.mkdir(parents=True)
    for item in (CONFIG_NAME, RUN_NAME, METRICS_NAME, ood.RANGES_NAME):
        if (run_dir / item).is_file():
            shutil.copy2(run_dir / item, out / item)
    shutil.copytree(run_dir / CHECKPOINT_DIR / str(source.step),
                    out / CHECKPOINT_DIR / str(source.step))
    meta = dict(source.dataset.meta, splits={"train": {"num_trajectories": 1, "num_shards": 1}})
    data.write_shard(out / PACKED_DATA, "train", 0, 1, [_first_frames(train[0], data.MIN_FRAMES)],
                     element_types=meta["element_types"])
    data.write_meta(out / PACKED_DATA, meta)
    stats = {**size_stats(train), "data": source.dataset.meta["name"],
             "units": source.dataset.meta["units"], "dt": source.dataset.dt}
    (out / STATS_NAME).write_text(json.dumps(stats, indent=2) + "\n")
    packed = open_run(out)
    same = jax.tree_util.tree_all(jax.tree_util.tree_map(
        lambda a, b: bool(np.array_equal(a, b)), source.variables, packed.variables))
    if not same:
        raise RunError(f"{out}: the packed checkpoint does not restore to the run's parameters"
                       f" (left there for inspection)")
    out.rename(final)
    return final
