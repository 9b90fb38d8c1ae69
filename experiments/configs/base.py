"""All experiment defaults in one place: datasets (paper Table 4), models (paper Table 3), presets.

`get_config(dataset, model, preset)` returns an `ml_collections.ConfigDict`; `apply_overrides`
applies command-line `--config.a.b=value` strings to it (type-checked by ConfigDict).

Presets:
- `paper`: the paper's budget (1M steps, batch 8, hidden/layers of Table 3); a GPU-scale run,
  with bfloat16 matrix products (`model.matmul_dtype`; measured in docs/training.md; on a CPU,
  where XLA emulates them, pass `--config.model.matmul_dtype=float32`).
- `small`: what trains to a meaningful result on two CPU cores in about 10-20 minutes on the
  `small` generated dataset (sizes chosen by measuring, see docs/training.md).
- `tiny`: seconds; used by the tests (latent 16, 2 layers, a generated `tiny` dataset).
"""

from __future__ import annotations

import ast

import ml_collections

from data_tools.families import DEFAULT_SPLITS, OUTPUTS, SPLITS
from maven_jax.contact import DEFAULT_SEARCH
from maven_jax.models import REGISTRY

# Paper Table 4: outputs (besides Δx), inputs, radii, node types. The output fields are those
# each family's ground-truth scene stores (`data_tools.families`). The training noise is not
# the paper's (mbd 0.1 mm, dp 3 mm, cg 10 mm) but of the order of the generated data's median
# per-step motion of its NORMAL vertices (`python -m data_tools.inspect`: mbd 0.018 mm, dp
# 0.118 mm, cg 0.051 mm): the paper's is 6-200x that motion, and the noise the network learns
# to undo then buries the motion it should predict (measured in docs/training.md).
DATASETS = {
    "mbd": dict(fields=OUTPUTS["mbd"], input_fields=OUTPUTS["mbd"], r_facet=0.3,
                r_world=1.0, noise_std=0.01, node_types=("NORMAL", "OBSTACLE", "HANDLE")),
    "dp": dict(fields=OUTPUTS["dp"], input_fields=OUTPUTS["dp"], r_facet=0.01, r_world=0.03,
               noise_std=1e-4, node_types=("NORMAL", "OBSTACLE", "HANDLE")),
    "cg": dict(fields=OUTPUTS["cg"], input_fields=OUTPUTS["cg"], r_facet=0.05, r_world=0.1,
               noise_std=5e-5, node_types=("NORMAL", "OBSTACLE", "HANDLE")),  # base on the table
}

# Whether the vertex inputs carry each body's affine fit of its scripted motion
# (`model.scripted_fit`, `maven_jax.features.scripted_fit`; not in the paper): on where a
# deformable body is driven by moving kinematic vertices of its own (the mbd bar's clamp;
# measured in docs/training.md), off where a deformable body's own kinematic vertices stay fixed
# (dp's clamped face, cg's base on the table) and the motion comes from separate rigid bodies
# (actuator, jaws), so the fit is 0 on the deformable body.
SCRIPTED_FIT = {"mbd": True, "dp": False, "cg": False}
# Where the fit is on, the network also predicts the correction to it (`model.target` "fit": a
# zero correction is the model-free scripted-fit predictor; measured in docs/training.md).
TARGET = {name: "fit" if fit else "velocity" for name, fit in SCRIPTED_FIT.items()}

# MAVEN's readings of the paper's Eqs. 6 and 10 (`model.weights`, `model.disaggregation`:
# `maven_jax.models.maven.WEIGHTS`, `DISAGGREGATIONS`) and its element inputs
# (`model.element_vectors`) per dataset. On the tet families the centred weights, the plain sum
# and the element vectors had the lowest validation and test errors of the screen (study rows
# `maven+fix*`, docs/study.md); mbd keeps the softmax and mean it was measured with.
_SOFTMAX_MEAN = dict(weights="softmax", disaggregation="mean", element_vectors=False)
_CENTRED_SUM_VECTORS = dict(weights="centred", disaggregation="sum", element_vectors=True)
MAVEN_READINGS = {"mbd": _SOFTMAX_MEAN, "dp": _CENTRED_SUM_VECTORS, "cg": _CENTRED_SUM_VECTORS}

# Padding buckets per split (`maven_jax.scene.merge_buckets`): each compiles its own training
# step and rollout. Generated dp scenes fall into 12 buckets on the training split; merged into
# 3 they pad 3 % more than apart (docs/training.md).
MAX_BUCKETS = 3

# Paper Table 3 (MAVEN hidden 96 x 15 layers, MGN 128 x 15), from the model registry.
MODELS = {name: dict(latent=m.latent, layers=m.layers) for name, m in REGISTRY.items()}

# The `small` preset's training steps per dataset: a dp or cg scene has 1,000-1,300 vertices
# and 6,000-10,000 facets (mbd: 820 and 1,368), so a step costs several mbd steps; on dp the
# validation score was at its best by step 100 (docs/training.md).
SMALL_STEPS = {"mbd": 1000, "dp": 400, "cg": 400}

# The `small` preset's pushforward frames per dataset (`train.pushforward`: the trained step
# starts from the model's own rollout of k earlier frames): on mbd, with the correction to the
# scripted fit as the target, 2 frames are what brought the 3-seed mean below the fit alone
# over the first 50 steps (docs/training.md); dp and cg not yet measured with it.
SMALL_PUSHFORWARD = {"mbd": 2, "dp": 0, "cg": 0}

# Per preset: model size as (latent divisor, layers), training budget (steps, or steps per
# dataset), the generator preset of its dataset (split sizes:
# `data_tools.families.DEFAULT_SPLITS`) and the scenes per gradient chunk (`train.microbatch`:
# on a CPU 2 at a time keep the reverse pass in cache, docs/perf_findings.md; a GPU takes the
# whole batch at once; `tiny`, whose tests compare loss curves across devices, too). Learning
# rate: Adam, exponential decay lr[0] -> lr[1] over the run (paper: 1e-4 -> 1e-5 over 1M steps). The
# `small` preset (MAVEN 32 x 3, 1,000 steps at 1e-3 -> 1e-4) is what the measurements in
# docs/training.md chose for two CPU cores: the checkpoint is picked by validation rollout error.
PRESETS = {
    "paper": dict(latent_div=1, layers=15, steps=1_000_000, lr=(1e-4, 1e-5), norm_warmup=1000,
                  checkpoint_every=10_000, log_every=100, valid_batches=16, gen="paper",
                  matmul_dtype="bfloat16", microbatch=0, pushforward=0),
    "small": dict(latent_div=3, layers=3, steps=SMALL_STEPS, pushforward=SMALL_PUSHFORWARD,
                  lr=(1e-3, 1e-4), norm_warmup=20,
                  checkpoint_every=100, log_every=10, valid_batches=4, gen="small",
                  matmul_dtype="float32", microbatch=2),
    "tiny": dict(latent_div=6, layers=2, steps=30, lr=(1e-4, 1e-5), norm_warmup=2,
                 checkpoint_every=10, log_every=1, valid_batches=1, gen="tiny",
                 matmul_dtype="float32", microbatch=0, pushforward=0),
}


# Dataset names whose family is known (generator names are "<family>-<preset>").
CONVERTED_FAMILY = {"deforming_plate": "dp", "cavity_grasping": "cg"}


def dataset_family(meta: dict) -> str:
    """The scene family of a dataset from its meta.json name ('mbd-small' -> 'mbd',
    'deforming_plate' -> 'dp'); any other name is a family of its own."""
    name = meta["name"]
    return CONVERTED_FAMILY.get(name, name.split("-")[0])


def known(kind: str) -> tuple[str, ...]:
    """Known names of `kind` in ("dataset", "model", "preset")."""
    return tuple({"dataset": DATASETS, "model": MODELS, "preset": PRESETS}[kind])


def check_name(kind: str, name: str) -> str:
    """Return `name` or raise a one-line ValueError listing the known names."""
    if name not in known(kind):
        raise ValueError(f"unknown {kind} {name!r}; known: {', '.join(known(kind))}")
    return name


def _of_dataset(value, dataset: str):
    """A preset's setting for `dataset`: its entry where the preset gives one per dataset."""
    return value[dataset] if isinstance(value, dict) else value


# What a command line without --dataset / --model / --preset means.
DEFAULTS = {"dataset": "mbd", "model": "maven", "preset": "small"}


def get_config(dataset: str = DEFAULTS["dataset"], model: str = DEFAULTS["model"],
               preset: str = DEFAULTS["preset"]) -> ml_collections.ConfigDict:
    """The full configuration of one run (dataset x model x preset)."""
    spec = DATASETS[check_name("dataset", dataset)]
    arch = MODELS[check_name("model", model)]
    p = PRESETS[check_name("preset", preset)]
    latent = arch["latent"] // p["latent_div"]
    return ml_collections.ConfigDict({
        "dataset": dataset,
        "preset": preset,
        "model": {
            "name": model,
            "latent": latent,
            "layers": p["layers"],
            "mlp_layers": 2,
            "processor_mlp_layers": 1,
            "aggregator": "paper",
            **MAVEN_READINGS[dataset],
            "weight_heads": 1,
            "element_messages": False,
            "element_state": False,
            "element_moments": False,
            "element_strain": False,
            "contact_gap": False,
            "scan_layers": True,
            "scan_unroll": 0,
            "matmul_dtype": p["matmul_dtype"],
            "target": TARGET[dataset],
            "scripted_fit": SCRIPTED_FIT[dataset],
            "contact": DEFAULT_SEARCH._asdict(),
        },
        "data": dict(spec, noise_history=0.0, noise_random_scale=False, augment_rotation=False,
                     contact_factor=2.0, contact_capacity=0, max_buckets=MAX_BUCKETS),
        "train": {
            "steps": _of_dataset(p["steps"], dataset),
            "batch_size": 8,
            "lr_init": p["lr"][0],
            "lr_final": p["lr"][1],
            "seed": 0,
            "norm_warmup": p["norm_warmup"],
            "checkpoint_every": p["checkpoint_every"],
            "keep": 3,
            "log_every": p["log_every"],
            "valid_batches": p["valid_batches"],
            "valid_rollouts": 0,  # validation trajectories rolled out per checkpoint (0 = all)
            "minutes": 0.0,  # wall-clock training budget (0 = none): stops early, checkpointed
            # model-rolled frames before each trained step (0 = plain one-step)
            "pushforward": _of_dataset(p["pushforward"], dataset),
            "ema_decay": 0.0,  # > 0: validate, choose and evaluate a moving average of the params
            "microbatch": p["microbatch"],  # scenes per gradient chunk (0 = all at once)
            "prefetch": 2,
            "steps_changes": (),  # ((step, total before), ...): each resume that changed steps
        },
        "eval": {
            "split": "test",
            "max_trajectories": 0,
            "plot_trajectory": 0,
            "plot_frames": 4,
        },
        "generate": dict(zip(SPLITS, DEFAULT_SPLITS[p["gen"]]),
                         preset=p["gen"], seed=0, workers=2),
    })


# Keys added after runs were first written, each with the value that a run written before it
# existed was trained with: `config_from_dict` and the checkpoint check read an absent key so.
ADDED_KEYS = {"model.scripted_fit": False, "model.scan_unroll": 1,
              "model.matmul_dtype": "float32", "model.processor_mlp_layers": 1,
              "train.steps_changes": (), "data.max_buckets": 0,
              "train.microbatch": 0, "model.weights": "softmax", "model.disaggregation": "mean",
              "model.element_vectors": False, "data.augment_rotation": False,
              "model.weight_heads": 1, "model.element_messages": False,
              "model.element_state": False, "model.element_moments": False,
              "model.element_strain": False, "model.contact_gap": False}

# Keys that may change between a checkpoint and a resumed run: those that do not affect the
# result beyond float round-off (`model.scan_unroll` and `train.microbatch` change the order of
# sums only), and the total `train.steps` (`--resume --steps N`, N at least the checkpoint's step)
# with its record `train.steps_changes`, which `factory.lr_schedule` continues from the resumed
# step (`factory.resumed_steps_changes`; docs/training.md, "Training longer").
RESUMABLE_KEYS = ("train.checkpoint_every", "train.keep", "train.log_every", "train.prefetch",
                  "train.minutes", "model.scan_unroll", "train.microbatch", "eval", "generate",
                  "train.steps", "train.steps_changes")


def _parse_value(text: str):
    """Python literal if it parses ('3', '1e-4', 'True', '(1, 2)'), else the raw string."""
    try:
        return ast.literal_eval(text)
    except (ValueError, SyntaxError):
        return text


def apply_overrides(config: ml_collections.ConfigDict, overrides) -> ml_collections.ConfigDict:
    """Apply `a.b=value` strings (the part after `--config.`); unknown keys are an error."""
    for item in overrides:
        key, sep, text = item.partition("=")
        if not sep:
            raise ValueError(f"override {item!r}: expected --config.KEY=VALUE")
        *parents, leaf = key.split(".")
        node = config
        for name in parents:
            if name not in node or not isinstance(node[name], ml_collections.ConfigDict):
                raise ValueError(f"override {item!r}: unknown config group {name!r}")
            node = node[name]
        if leaf not in node:
            raise ValueError(f"override {item!r}: unknown key {key!r}; "
                             f"known here: {', '.join(sorted(node.keys()))}")
        value = _parse_value(text)
        if isinstance(node[leaf], tuple) and isinstance(value, str):
            value = tuple(v for v in value.split(",") if v)
        if isinstance(node[leaf], tuple) and isinstance(value, list):
            value = tuple(value)
        node[leaf] = value
    return config


def flatten(config: ml_collections.ConfigDict | dict, prefix: str = "") -> dict:
    """{"a.b": value} of a nested config (tuples as lists, as in JSON)."""
    out = {}
    for key, value in (config.items() if hasattr(config, "items") else []):
        name = f"{prefix}{key}"
        if isinstance(value, dict | ml_collections.ConfigDict):
            out.update(flatten(value, f"{name}."))
        else:
            out[name] = list(value) if isinstance(value, tuple | list) else value
    return out


def config_from_dict(d: dict) -> ml_collections.ConfigDict:
    """Rebuild a config saved as JSON (lists back to tuples where the defaults have tuples)."""
    base = get_config(d["dataset"], d["model"]["name"], d["preset"])
    items = [f"{k}={v!r}" for k, v in {**ADDED_KEYS, **flatten(d)}.items()]
    return apply_overrides(base, items)
