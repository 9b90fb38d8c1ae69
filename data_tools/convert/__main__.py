"""`python -m data_tools.convert {deforming_plate,cavity_grasping,series,abaqus} SRC --out DIR`.

Converts public datasets and solver output into the project's dataset format (docs/format.md);
see docs/converters.md. Errors are printed as one line naming the file and the item, exit status 1.
"""

from __future__ import annotations

import argparse
import sys

from data_tools.convert.abaqus import convert_abaqus
from data_tools.convert.cavity_grasping import convert_cavity_grasping
from data_tools.convert.common import FrameWindow, parse_splits
from data_tools.convert.deforming_plate import convert_deforming_plate
from data_tools.convert.series import FieldMap, KinematicSpec, convert_series
from maven_jax.data import DatasetError


def _units(items: list[str] | None) -> dict[str, str] | None:
    if not items:
        return None
    out = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep:
            raise DatasetError(f"--units: {item!r}: expected QUANTITY=UNIT, e.g. length=mm")
        out[key] = value
    return out


def _parser() -> argparse.ArgumentParser:
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument("--out", required=True, help="output dataset folder")
    common.add_argument("--split", nargs="+", default=None, metavar="NAME[=FRACTION]",
                        help="deforming_plate/cavity_grasping: source splits to convert "
                             "(default all); series/abaqus: output split(s), e.g. "
                             "train=0.8 valid=0.1 test=0.1 (default: all in train)")
    common.add_argument("--max-trajectories", type=int, default=None,
                        help="convert at most N trajectories (per split for public datasets)")
    common.add_argument("--start", type=int, default=0, help="first frame kept (default 0)")
    common.add_argument("--num-frames", type=int, default=None, help="frames kept (window)")
    common.add_argument("--stride", type=int, default=1, help="keep every k-th frame (default 1)")
    common.add_argument("--per-shard", type=int, default=16,
                        help="trajectories per npz shard (default 16)")
    common.add_argument("--units", nargs="+", default=None, metavar="QUANTITY=UNIT",
                        help="units recorded in meta.json, e.g. length=mm stress=MPa")
    common.add_argument("--overwrite", action="store_true",
                        help="replace an existing dataset in --out")

    solver = argparse.ArgumentParser(add_help=False)
    solver.add_argument("--stress", default=None, metavar="FIELD[:COMPONENT]",
                        help="von Mises stress: a scalar field (S_Mises), one component of a "
                             "field by name or index (S:Mises, S_Principal:Max, S:6), or a "
                             "6-component (xx yy zz + shears) or 9-component stress tensor "
                             "field, reduced to von Mises (series; abaqus: a CSV column)")
    solver.add_argument("--peeq", default=None, metavar="FIELD[:COMPONENT]",
                        help="equivalent plastic strain field (scalar or FIELD:COMPONENT)")
    solver.add_argument("--kinematic-elset", nargs="+", default=(), metavar="SET",
                        help="element/cell sets that are kinematic (rigid) bodies")
    solver.add_argument("--kinematic-nset", nargs="+", default=(), metavar="SET",
                        help="node sets whose vertices are kinematic")
    solver.add_argument("--clamp-nset", nargs="+", default=(), metavar="SET",
                        help="node sets of clamped (HANDLE) vertices")
    solver.add_argument("--node-type-field", default=None,
                        help="point field holding node types (0 NORMAL, 1 OBSTACLE, 3 HANDLE)")

    parser = argparse.ArgumentParser(prog="python -m data_tools.convert",
                                     description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="kind", required=True)
    p = sub.add_parser("deforming_plate", parents=[common],
                       help="MeshGraphNets Deforming Plate (meta.json + *.tfrecord)")
    p.add_argument("src", help="folder with meta.json and train/valid/test.tfrecord")
    p.add_argument("--actuator-hull", action="store_true",
                   help="actuator vertices in no cell get their convex hull (at rest) as "
                        "kinematic surface, checked to pass through every one of them "
                        "(default: refuse such records)")
    p = sub.add_parser("cavity_grasping", parents=[common],
                       help="GGNS Cavity Grasping pickles")
    p.add_argument("src", help="folder with *_train/_eval/_test.pkl, or one .pkl")
    p.add_argument("--tets-key", default=None,
                   help="dict key holding tissue tets (default: recover them from "
                        "tissue_mesh_edges, else build them with gmsh from the surface)")
    p.add_argument("--no-static-handles", action="store_true",
                   help="do not mark tissue vertices that never move as HANDLE")
    p.add_argument("--panda", choices=("drop", "kinematic"), default="drop",
                   help="the robot arm (panda_position/panda_triangles): dropped (default, as "
                        "GGNS does) or kept as a kinematic body; recorded in meta.json")
    p = sub.add_parser("series", parents=[common, solver],
                       help="rest mesh + VTU/VTK series, .pvd or XDMF time series")
    p.add_argument("src", nargs="+", help="one series per trajectory (.xdmf, .pvd, folder, glob)")
    p.add_argument("--rest", default=None, help="rest mesh in any meshio format")
    p.add_argument("--displacement", default=None,
                   help="displacement field name (positions = rest + field)")
    p.add_argument("--keep-points", action="store_true",
                   help="positions are the frames' points even if they never move while a "
                        "3-vector field does (default: refuse, asking for --displacement)")
    p.add_argument("--dt", type=float, default=None,
                   help="time step; frames are kept as listed (default: from the frame times, "
                        "which must be uniform)")
    p.add_argument("--resample", type=float, default=None, metavar="DT",
                   help="interpolate positions and fields linearly onto frame times t0, "
                        "t0+DT, ... (for non-uniform frame times)")
    p = sub.add_parser("abaqus", parents=[common, solver],
                       help="Abaqus .inp + one CSV per frame (label, x, y, z, fields)")
    p.add_argument("src", nargs="+", help="one .inp (CSVs <stem>*.csv beside it) or folder "
                                          "per trajectory")
    p.add_argument("--displacement", action="store_true",
                   help="CSV columns 2-4 are displacements, not current coordinates")
    p.add_argument("--dt", type=float, default=1.0,
                   help="time between frames (default 1)")
    return parser


def run(argv: list[str] | None = None):
    """Parse arguments and convert; returns the written `maven_jax.data.Dataset`."""
    args = _parser().parse_args(argv)
    window = FrameWindow(args.start, args.num_frames, args.stride)
    common = {"max_trajectories": args.max_trajectories, "window": window,
              "per_shard": args.per_shard, "overwrite": args.overwrite,
              "units": _units(args.units)}
    if args.kind == "deforming_plate":
        return convert_deforming_plate(args.src, args.out, splits=args.split,
                                       actuator_hull=args.actuator_hull, **common)
    if args.kind == "cavity_grasping":
        return convert_cavity_grasping(args.src, args.out, splits=args.split,
                                       tets_key=args.tets_key,
                                       handle_static=not args.no_static_handles,
                                       panda=args.panda, **common)
    kinematic = KinematicSpec(tuple(args.kinematic_elset), tuple(args.kinematic_nset),
                              args.node_type_field, tuple(args.clamp_nset))
    splits = parse_splits(args.split)
    if args.kind == "series":
        return convert_series(args.src, args.out, rest=args.rest,
                              fields=FieldMap(args.displacement, args.stress, args.peeq,
                                              args.keep_points),
                              kinematic=kinematic, splits=splits, dt=args.dt,
                              resample_dt=args.resample, **common)
    return convert_abaqus(args.src, args.out, displacement=args.displacement, stress=args.stress,
                          peeq=args.peeq, kinematic=kinematic, splits=splits, dt=args.dt,
                          **common)


def main(argv: list[str] | None = None) -> int:
    try:
        ds = run(argv)
    except DatasetError as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    sizes = ", ".join(f"{s}: {len(ds.split(s))}" for s in ds.splits)
    print(f"wrote {ds.root} ({sizes}); summarise with: python -m data_tools.inspect {ds.root}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
