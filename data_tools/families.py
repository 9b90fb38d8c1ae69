"""The generator's facts that the pipeline reads too, with no numpy or FEM import: the scene
families, the splits, the split sizes per preset, and each family's units and stored fields."""

FAMILIES = ("mbd", "dp", "cg")
SPLITS = ("train", "valid", "test")
# (train, valid, test) trajectories per preset; small: >= 10 test trajectories so that a test
# error is more than noise (docs/training.md), ~6,600 load steps (docs/generator.md: timings).
DEFAULT_SPLITS = {"tiny": (2, 1, 1), "small": (48, 6, 12), "paper": (800, 100, 100)}
UNITS = {
    "mbd": {"length": "mm", "stress": "MPa", "time": "load step"},
    "dp": {"length": "m", "stress": "Pa", "time": "load step"},
    "cg": {"length": "m", "stress": "Pa", "time": "load step"},
}
# The per-vertex output fields each family's scene stores (besides positions): what its solver
# computes, and what a model of that dataset predicts (`experiments.configs.DATASETS`).
OUTPUTS = {"mbd": ("stress", "peeq"), "dp": ("stress",), "cg": ()}
