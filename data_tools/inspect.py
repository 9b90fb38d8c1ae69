"""`python -m data_tools.inspect DIR`: summary of a dataset folder.

Prints splits, trajectories and shards, per-scene sizes (vertices, tet / hex cells, facets) as
min / mean / max, steps, value ranges of the stored float fields, node-type counts and where the
data came from. Every trajectory is read through `maven_jax.data`, so the command also validates
the whole dataset as training reads it (`--limit N` reads only the first N of each split).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
from tqdm import tqdm

from maven_jax.data import FIELDS, Dataset, DatasetError, NodeType
from maven_jax.mesh import build_topology

SIZES = (
    "vertices",
    "tet cells",
    "hex cells",
    "facets",
    "boundary facets",
    "kinematic facets",
    "steps",
)


def _scene_sizes(traj: dict[str, np.ndarray]) -> dict[str, int]:
    """Sizes of one scene; facets are all unique facets (interior, boundary, kinematic)."""
    v = traj["mesh_pos"].shape[0]
    topo = build_topology(traj["cells_tet"], traj["cells_hex"], traj["obstacle_facets"], v)
    return {
        "vertices": v,
        "tet cells": traj["cells_tet"].shape[0],
        "hex cells": traj["cells_hex"].shape[0],
        "facets": topo.num_facets,
        "boundary facets": int(np.sum(topo.facet_boundary & ~topo.facet_kinematic)),
        "kinematic facets": int(np.sum(topo.facet_kinematic)),
        "steps": traj["world_pos"].shape[0],
    }


def summarize(root: str | Path, limit: int | None = None) -> dict:
    """Read (and validate) a dataset and return its summary as a JSON-able dict."""
    ds = Dataset(root)
    float_fields = [f for f in ds.fields if FIELDS[f]["dtype"].startswith("float")]
    splits = {}
    for name in ds.splits:
        split = ds.split(name)
        n = len(split) if limit is None else min(limit, len(split))
        sizes = {k: [] for k in SIZES}
        ranges = {f: [np.inf, -np.inf] for f in float_fields}
        types = {t.name: 0 for t in NodeType}
        motion = []
        for i in tqdm(range(n), desc=f"inspect {name}", unit="traj", leave=False):
            traj = split[i]
            normal = traj["node_type"] == int(NodeType.NORMAL)
            motion.append(np.linalg.norm(np.diff(traj["world_pos"][:, normal], axis=0), axis=-1)
                          .ravel())
            for k, s in _scene_sizes(traj).items():
                sizes[k].append(s)
            for f in float_fields:
                ranges[f] = [
                    min(ranges[f][0], float(traj[f].min())),
                    max(ranges[f][1], float(traj[f].max())),
                ]
            codes, counts = np.unique(traj["node_type"], return_counts=True)
            for c, k in zip(codes, counts, strict=True):
                types[NodeType(int(c)).name] += int(k)
        splits[name] = {
            "trajectories": len(split),
            "shards": len(split.paths),
            "read": n,
            "sizes": {
                k: [min(v), float(np.mean(v)), max(v)] if v else None for k, v in sizes.items()
            },
            "ranges": ranges if n else {},
            # |x^{t+1} - x^t| of NORMAL vertices over all steps (length unit): the scale that
            # training noise is compared with (docs/training.md)
            "step_motion": _median_mean_max(np.concatenate(motion)) if n else None,
            "node_types": types,
        }
        split.close()
    meta = ds.meta
    return {
        "root": str(ds.root),
        "name": meta["name"],
        "format_version": meta["format_version"],
        "dt": meta["dt"],
        "units": meta["units"],
        "element_types": meta["element_types"],
        "fields": list(ds.fields),
        "source": meta["source"],
        "splits": splits,
    }


def _median_mean_max(x: np.ndarray) -> list[float] | None:
    return [float(np.median(x)), float(np.mean(x)), float(np.max(x))] if x.size else None


def _table(rows: list[list[str]]) -> str:
    widths = [max(len(r[c]) for r in rows) for c in range(len(rows[0]))]
    return "\n".join(
        "  ".join(x.ljust(w) for x, w in zip(r, widths, strict=True)).rstrip() for r in rows
    )


def _g(x: float) -> str:
    return f"{x:.4g}"


def format_summary(s: dict) -> str:
    """Human-readable tables of a `summarize` result."""
    src = dict(s["source"])
    origin = " ".join(f"{k}={src.pop(k)}" for k in ("generator", "converter", "seed") if k in src)
    lines = [
        f"dataset  {s['name']}  (format {s['format_version']})  {s['root']}",
        f"source   {origin}  params={json.dumps(src.get('params', {}), sort_keys=True)}",
        f"units    {', '.join(f'{k}={v}' for k, v in s['units'].items())}   dt={s['dt']}",
        f"elements {', '.join(s['element_types'])}   fields {', '.join(s['fields'])}",
        "",
        _table(
            [["split", "trajectories", "shards"]]
            + [[n, str(v["trajectories"]), str(v["shards"])] for n, v in s["splits"].items()]
        ),
    ]
    for name, v in s["splits"].items():
        read = "" if v["read"] == v["trajectories"] else f" (first {v['read']})"
        lines += ["", f"[{name}] per scene{read}: min / mean / max"]
        rows = [["", "min", "mean", "max"]]
        rows += [[k, str(x[0]), f"{x[1]:.1f}", str(x[2])] for k, x in v["sizes"].items() if x]
        lines.append(_table(rows))
        if v["ranges"]:
            lines += ["", f"[{name}] value ranges"]
            lines.append(
                _table(
                    [["field", "min", "max"]]
                    + [[f, _g(a), _g(b)] for f, (a, b) in v["ranges"].items()]
                )
            )
        if v["step_motion"]:
            med, mean, top = map(_g, v["step_motion"])
            lines += ["", f"[{name}] per-step motion of NORMAL vertices "
                      f"({s['units'].get('length', '')}): median {med}, mean {mean}, max {top}"]
        lines += ["", f"[{name}] node types (vertices, all scenes)"]
        lines.append(_table([list(v["node_types"]), [str(c) for c in v["node_types"].values()]]))
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m data_tools.inspect",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("root", help="dataset folder (with meta.json)")
    parser.add_argument("--limit", type=int, default=None, help="read at most N per split")
    parser.add_argument("--json", action="store_true", help="print the summary as JSON")
    args = parser.parse_args(argv)
    if args.limit is not None and args.limit < 0:
        parser.error(f"--limit must be 0 or more, got {args.limit}")
    try:
        summary = summarize(args.root, args.limit)
    except DatasetError as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    print(json.dumps(summary, indent=2) if args.json else format_summary(summary))
    return 0


if __name__ == "__main__":
    sys.exit(main())
