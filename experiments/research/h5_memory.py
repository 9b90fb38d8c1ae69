"""The memory of writing a long rollout's HDF5 file, in HDF5's default file format and in the
1.8 format `maven_jax.io` writes: why a 100,000-step `simulate` grew with its step count.

    python -m experiments.research.h5_memory [--frames 100000] [--vertices 820] [--every 10000]
                                             [--out docs/h5_memory.json]

Each format gets a fresh process (so one's heap does not carry into the other), which writes
FRAMES frames as meshio's XDMF writer does: one dataset per frame and field (`data0`, `data1`,
...), DATASETS_PER_FRAME of them, VERTICES x 3 float64 each, into the file's root group. The
resident memory (Linux /proc/self/statm) is read every EVERY frames.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import h5py
import numpy as np
import tqdm

from experiments.research.provenance import ROOT, command, record
from maven_jax.io import H5_LIBVER

DATASETS_PER_FRAME = 6  # what `experiments.simulate` writes of examples/bend: displacement,
#                         node_type, stress, peeq, position, step_contacts
CODE = ("experiments/research/h5_memory.py",)
# the name in the docs: h5py's libver low bound (the 1.8 format: `maven_jax.io`'s)
FORMATS = {"default": "earliest", "1.8": H5_LIBVER[0]}


def rss_mib() -> float:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20


def write(path: str, libver: str, frames: int, vertices: int, every: int) -> list[list[float]]:
    """[[frames written, resident MiB], ...] of one file written frame by frame."""
    data = np.random.default_rng(0).normal(size=(vertices, 3))
    curve = [[0, rss_mib()]]
    with h5py.File(path, "w", libver=(libver, H5_LIBVER[1])) as f:
        for k in tqdm.trange(frames, desc=f"libver {libver}", unit="frame", mininterval=2):
            for j in range(DATASETS_PER_FRAME):
                f.create_dataset(f"data{DATASETS_PER_FRAME * k + j}", data=data)
            if (k + 1) % every == 0:
                f.flush()
                curve.append([k + 1, rss_mib()])
    return curve


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--frames", type=int, default=100_000)
    p.add_argument("--vertices", type=int, default=820, help="examples/bend's vertex count")
    p.add_argument("--every", type=int, default=10_000)
    p.add_argument("--out", default=str(ROOT / "docs" / "h5_memory.json"))
    p.add_argument("--libver", choices=sorted(FORMATS.values()), help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.libver:  # the child process of one format: its curve on stdout
        with tempfile.TemporaryDirectory() as tmp:
            curve = write(str(Path(tmp) / "frames.h5"), args.libver, args.frames,
                          args.vertices, args.every)
        print(json.dumps(curve))
        return
    result = {"frames": args.frames, "vertices": args.vertices,
              "datasets_per_frame": DATASETS_PER_FRAME, "h5py": h5py.__version__,
              "hdf5": h5py.version.hdf5_version, "curves_mib": {},
              "provenance": record(CODE, command("experiments.research.h5_memory", argv))}
    for name, libver in FORMATS.items():
        out = subprocess.run([sys.executable, "-m", "experiments.research.h5_memory",
                              "--libver", libver, "--frames", str(args.frames), "--vertices",
                              str(args.vertices), "--every", str(args.every)],
                             check=True, stdout=subprocess.PIPE, text=True).stdout
        curve = json.loads(out.strip().splitlines()[-1])
        result["curves_mib"][name] = curve
        print(f"{name} format: {curve[0][1]:.0f} MiB at the start, {curve[-1][1]:.0f} MiB after "
              f"{curve[-1][0]:,} frames")
    Path(args.out).write_text(json.dumps(result, indent=2) + "\n")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
