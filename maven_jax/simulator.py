"""The learned simulator: features -> model -> denormalise -> integrate, loss and jitted rollout.

This module is the contract the training pipeline and user code rely on (docs/design.md,
"Models and simulator"). Everything is a pure function of (variables, scene, arrays): one step
runs inside one jit with static shapes, contacts and geometry recomputed on device every step.

    sim = Simulator(model_config("maven"), DataSpec(fields=("stress",), ...))
    variables = sim.init(rng, scene, sample)
    traj, info = jax.jit(sim.rollout)(variables, scene, initial_state, kinematic_positions)
"""

from __future__ import annotations

import dataclasses
from typing import Any, NamedTuple

import chex
import jax
import jax.numpy as jnp
import numpy as np

from maven_jax import features as feat
from maven_jax.contact import (
    DEFAULT_SEARCH,
    ContactPairs,
    SearchConfig,
    find_facet_contacts,
    find_world_edges,
)
from maven_jax.data import NodeType
from maven_jax.maven import AGGREGATORS, Maven, MavenInputs
from maven_jax.mgn import MeshGraphNet, MgnInputs
from maven_jax.nn import (
    NormStats,
    denormalize,
    noisy_inputs,
    norm_init,
    norm_update,
    normalize,
    position_noise,
)
from maven_jax.scene import Scene

FIELDS = ("stress", "peeq")  # optional physical fields, order fixed
MODELS = ("maven", "mgn", "fignet", "maven_a", "maven_b", "maven_c")
_NODE_MODELS = ("mgn", "maven_c")


class ModelConfig(NamedTuple):
    """Static model settings. `model_config(name)` gives each model's defaults."""

    name: str = "maven"  # one of MODELS
    latent: int = 96  # 128 for mgn
    layers: int = 15
    mlp_layers: int = 2  # hidden layers per MLP, LayerNorm on outputs (MGN convention)
    processor_mlp_layers: int = 1  # hidden layers of the MAVEN/FIGNet processor MLPs (~3.1M)
    aggregator: str = "paper"  # | "equivariant"
    scan_layers: bool = True  # nn.scan over processor layers (compile time flat in depth)
    contact: SearchConfig = DEFAULT_SEARCH  # broad phase of the contact search


def model_config(name: str, **overrides) -> ModelConfig:
    """The paper's configuration of a model (latent 128 for MGN, 96 otherwise), with overrides."""
    if name not in MODELS:
        raise ValueError(f"unknown model {name!r}; known: {', '.join(MODELS)}")
    return ModelConfig(name=name, **{"latent": 128 if name == "mgn" else 96, **overrides})


@dataclasses.dataclass(frozen=True)
class DataSpec:
    """What a dataset provides and needs (paper Table 4)."""

    fields: tuple[str, ...] = ()  # subset of FIELDS present in the data, in FIELDS order
    input_fields: tuple[str, ...] = ()  # fields fed as inputs
    r_facet: float = 0.0  # facet contact radius r_F
    r_world: float = 0.0  # world-edge radius r_W (node baselines)
    noise_std: float = 0.0  # training noise on positions

    def __post_init__(self):
        if tuple(f for f in FIELDS if f in self.fields) != tuple(self.fields):
            raise ValueError(f"fields {self.fields} must be a subset of {FIELDS} in that order")
        if not set(self.input_fields) <= set(self.fields):
            raise ValueError(f"input_fields {self.input_fields} must be among fields {self.fields}")


class Sample(NamedTuple):
    """One training example (time t) of one padded scene."""

    world_pos: jnp.ndarray  # [3,V,3] frames t-1, t, t+1 (kinematic rows of t+1 are the script)
    fields: jnp.ndarray  # [2,V,nf] frames t, t+1 in DataSpec.fields order


class State(NamedTuple):
    """Rollout state."""

    prev_pos: jnp.ndarray  # [V,3]
    pos: jnp.ndarray  # [V,3]
    fields: jnp.ndarray  # [V,nf]


class Trajectory(NamedTuple):
    """Predicted frames 1..T of a rollout."""

    pos: jnp.ndarray  # [T,V,3]
    fields: jnp.ndarray  # [T,V,nf]


class RolloutInfo(NamedTuple):
    """Per-step diagnostics of a rollout."""

    finite: jnp.ndarray  # [T] bool: every real vertex position and field finite
    contact_overflow: jnp.ndarray  # [T] int32 contact pairs that did not fit (0 = exact)
    num_contacts: jnp.ndarray  # [T] int32 contact pairs found
    first_bad_vertex: jnp.ndarray  # [T] int32 first real vertex with a non-finite position or
    #                                field at that step, -1 when the step is finite


Raw = dict[str, tuple[jnp.ndarray, jnp.ndarray]]  # feature name -> (values [...,D], mask [...])


def _frozen(variables) -> dict[str, NormStats]:
    """Normaliser statistics without gradient: they are accumulated, never trained."""
    return jax.lax.stop_gradient(variables["norm"])


def first_nonfinite(info: RolloutInfo) -> tuple[int, int] | None:
    """(step, vertex) where a rollout first went non-finite, from its `RolloutInfo` (host);
    None when every step is finite."""
    finite = np.asarray(info.finite)
    if finite.all():
        return None
    step = int(np.argmin(finite))
    return step, int(np.asarray(info.first_bad_vertex)[step])


def _normal(scene: Scene) -> jnp.ndarray:
    return scene.vertex_mask & (scene.node_type == int(NodeType.NORMAL))


@dataclasses.dataclass(frozen=True)
class Simulator:
    """A model (`ModelConfig`) on a dataset (`DataSpec`); all methods are pure."""

    config: ModelConfig
    spec: DataSpec

    def __post_init__(self):
        if self.config.name not in MODELS:
            raise ValueError(f"unknown model {self.config.name!r}; known: {', '.join(MODELS)}")
        if self.config.aggregator not in AGGREGATORS:
            raise ValueError(f"unknown aggregator {self.config.aggregator!r}; "
                             f"known: {', '.join(AGGREGATORS)}")

    @property
    def node_based(self) -> bool:
        return self.config.name in _NODE_MODELS

    @property
    def model(self):
        c, nf = self.config, len(self.spec.fields)
        if self.node_based:
            return MeshGraphNet(c.latent, c.layers, c.mlp_layers, nf, c.scan_layers)
        return Maven(c.latent, c.layers, c.mlp_layers, c.processor_mlp_layers, nf, c.aggregator,
                     c.scan_layers,
                     use_cells=c.name != "fignet", geometric_weights=c.name != "maven_a")

    # ------------------------------------------------------------ features

    def _input_fields(self, fields: jnp.ndarray) -> jnp.ndarray:
        cols = [self.spec.fields.index(f) for f in self.spec.input_fields]
        return fields[:, cols]

    def capacity(self, scene: Scene) -> int:
        """Static pair slots of this model's contact search in `scene` (0: nothing to search)."""
        return scene.world_capacity if self.node_based else scene.contact_capacity

    def contacts(self, scene: Scene, pos) -> ContactPairs | None:
        """This model's contact search at positions pos [V,3]: world edges for the node models,
        facet pairs for the element models; None (nothing traced) when the scene cannot touch."""
        if not self.capacity(scene):
            return None
        if self.node_based:
            return find_world_edges(scene, pos, self.spec.r_world, scene.world_capacity,
                                    self.config.contact)
        return find_facet_contacts(scene, pos, self.spec.r_facet, scene.contact_capacity,
                                   self.config.contact)

    def _raw(self, scene: Scene, prev_pos, pos, next_pos, fields) -> tuple[Raw, Any]:
        """Raw features of one step and the structure the model needs besides them."""
        scene = jax.tree_util.tree_map(jnp.asarray, scene)  # a closed-over scene holds numpy
        vmask = scene.vertex_mask
        vertex = feat.vertex_features(scene, prev_pos, pos, self._input_fields(fields))
        scripted = feat.scripted_features(scene, pos, next_pos)
        pairs = self.contacts(scene, pos)
        if self.node_based:
            parts = [vertex, scripted]
            if self.config.name == "maven_c":
                parts.append(feat.vertex_geometry(scene, *feat.element_features(scene, pos)))
            s, r, m = feat.mesh_edges(scene)
            raw = {"vertex": (jnp.concatenate(parts, -1), vmask),
                   "mesh_edge": (feat.mesh_edge_features(scene, pos, s, r, m), m)}
            if pairs is not None:
                raw["world_edge"] = (feat.world_edge_features(pos, pairs), pairs.mask)
            return raw, (s, r, m, pairs)
        geom = feat.step_geometry(scene, pos)
        raw = {
            "vertex": (vertex, vmask),
            "scripted": (scripted, feat.is_scripted(scene)),
            "cell": (geom.cell, scene.cell_mask),
            "facet": (geom.facet, scene.facet_mask),
            "cell_vec": (geom.cell_vec, geom.cell_vmask & scene.cell_mask[:, None]),
            "facet_vec": (geom.facet_vec, geom.facet_vmask & scene.facet_mask[:, None]),
            "cell_facet": (geom.cell_facet, scene.cell_facet_mask & scene.cell_mask[:, None]),
        }
        if pairs is not None:
            raw["contact"] = (feat.contact_features(geom, pairs), pairs.mask)
        return raw, (geom, pairs)

    def _model_inputs(self, norm: dict[str, NormStats], scene: Scene, raw: Raw, extra) -> tuple:
        """Normalised model arguments: (MgnInputs,) or (scene, MavenInputs)."""
        n = {k: normalize(norm[k], x, m) for k, (x, m) in raw.items()}
        if self.node_based:
            s, r, m, pairs = extra
            return MgnInputs(n["vertex"], n["mesh_edge"], s, r, m, n.get("world_edge"), pairs),
        geom, pairs = extra
        geom = geom._replace(cell_vec=n["cell_vec"], facet_vec=n["facet_vec"],
                             cell_facet=n["cell_facet"])
        cell, facet = n["cell"], n["facet"]
        if self.config.name == "maven_b":
            cell, facet = jnp.zeros_like(cell), jnp.zeros_like(facet)
        return scene, MavenInputs(n["vertex"], cell, facet,
                                      feat.facet_scripted(geom, n["scripted"]), geom,
                                      n.get("contact"), pairs)

    def network_inputs(self, variables, scene: Scene, prev_pos, pos, next_pos, fields):
        """(the `model.apply` arguments of one step, its contact pairs): features, contact search
        and normalisation, i.e. everything of a step before the network."""
        raw, extra = self._raw(scene, prev_pos, pos, next_pos, fields)
        return self._model_inputs(_frozen(variables), scene, raw, extra), extra[-1]

    def _forward(self, variables, scene: Scene, prev_pos, pos, next_pos, fields):
        """Normalised prediction [V, 3+nf] of one step and its contact pairs."""
        args, pairs = self.network_inputs(variables, scene, prev_pos, pos, next_pos, fields)
        dx, df = self.model.apply({"params": variables["params"]}, *args)
        return jnp.concatenate([dx, df], -1), pairs

    # ------------------------------------------------------------ public API

    def init(self, rng: jax.Array, scene: Scene, sample: Sample) -> dict:
        """{"params": model parameters, "norm": empty normaliser statistics} (jitted inside)."""
        self._check(scene, sample)
        return jax.jit(self._init)(rng, scene, sample)

    def _init(self, rng: jax.Array, scene: Scene, sample: Sample) -> dict:
        wp = sample.world_pos
        raw, extra = self._raw(scene, wp[0], wp[1], wp[2], sample.fields[0])
        norm = {k: norm_init(x.shape[-1]) for k, (x, _) in raw.items()}
        norm["target"] = norm_init(3 + len(self.spec.fields))
        args = self._model_inputs(norm, scene, raw, extra)
        params = self.model.init(rng, *args)["params"]
        return {"params": params, "norm": norm}

    def _training_step_inputs(self, scene: Scene, sample: Sample, rng):
        normal = _normal(scene)
        noise = position_noise(rng, sample.world_pos[1], normal, self.spec.noise_std)
        frames, target_dx = noisy_inputs(sample.world_pos, noise)
        target = jnp.concatenate([target_dx, sample.fields[1] - sample.fields[0]], -1)
        return frames, target, normal

    def update_normalizers(self, norm: dict, scene: Scene, sample: Sample, rng) -> dict:
        """Accumulate every normaliser on this (noisy) sample, as MGN does while training."""
        self._check(scene, sample)
        frames, target, normal = self._training_step_inputs(scene, sample, rng)
        raw, _ = self._raw(scene, frames[0], frames[1], frames[2], sample.fields[0])
        new = {k: norm_update(norm[k], x, m) for k, (x, m) in raw.items()}
        new["target"] = norm_update(norm["target"], target, normal)
        return new

    def update_normalizers_batch(self, norm: dict, scenes: Scene, samples: Sample, rngs) -> dict:
        """`update_normalizers` folded over a leading batch axis (same result as one by one)."""
        def body(n, xs):
            return self.update_normalizers(n, *xs), None

        return jax.lax.scan(body, norm, (scenes, samples, rngs))[0]

    def loss(self, variables, scene: Scene, sample: Sample, rng) -> tuple[jnp.ndarray, dict]:
        """One-step MSE on normalised targets over NORMAL vertices (sum over components, mean
        over vertices), with training noise and the MGN target correction."""
        self._check(scene, sample)
        frames, target, normal = self._training_step_inputs(scene, sample, rng)
        pred, pairs = self._forward(variables, scene, frames[0], frames[1], frames[2],
                                    sample.fields[0])
        t = normalize(_frozen(variables)["target"], target)
        err = jnp.sum(jnp.square(pred - t), -1)
        w = normal.astype(jnp.float32)
        denom = jnp.maximum(jnp.sum(w), 1.0)
        loss = jnp.sum(err * w) / denom
        aux = {
            "loss_pos": jnp.sum(jnp.sum(jnp.square(pred[:, :3] - t[:, :3]), -1) * w) / denom,
            "num_contacts": jnp.int32(0) if pairs is None else pairs.count,
            "contact_overflow": jnp.int32(0) if pairs is None else pairs.overflow,
        }
        return loss, aux

    def step(self, variables, scene: Scene, state: State, next_kinematic: jnp.ndarray):
        """One rollout step: predict, denormalise, integrate; kinematic vertices take
        `next_kinematic`, clamped ones stay where the script puts them, padding stays."""
        pred, pairs = self._forward(variables, scene, state.prev_pos, state.pos, next_kinematic,
                                    state.fields)
        delta = denormalize(_frozen(variables)["target"], pred)
        normal = _normal(scene)[:, None]
        scripted = feat.is_scripted(scene)[:, None]
        pos = jnp.where(normal, state.pos + delta[:, :3],
                        jnp.where(scripted, next_kinematic, state.pos))
        fields = jnp.where(normal, state.fields + delta[:, 3:], state.fields)
        bad = scene.vertex_mask & ~(jnp.all(jnp.isfinite(pos), -1)
                                    & jnp.all(jnp.isfinite(fields), -1))
        info = RolloutInfo(~jnp.any(bad),
                           jnp.int32(0) if pairs is None else pairs.overflow,
                           jnp.int32(0) if pairs is None else pairs.count,
                           jnp.where(jnp.any(bad), jnp.argmax(bad), -1).astype(jnp.int32))
        return State(state.pos, pos, fields), info

    def rollout(self, variables, scene: Scene, initial_state: State,
                kinematic_positions: jnp.ndarray) -> tuple[Trajectory, RolloutInfo]:
        """Pure rollout through `lax.scan`: kinematic_positions [T,V,3] are the positions of
        frames 1..T (only kinematic rows are read); returns predicted frames 1..T and per-step
        `RolloutInfo`. jit- and vmap-able."""
        chex.assert_equal_shape((initial_state.pos, initial_state.prev_pos))
        chex.assert_shape(kinematic_positions, (None, *initial_state.pos.shape))

        def body(state, next_kin):
            state, info = self.step(variables, scene, state, next_kin)
            return state, (Trajectory(state.pos, state.fields), info)

        _, (traj, info) = jax.lax.scan(body, initial_state, kinematic_positions)
        return traj, info

    def num_params(self, variables) -> int:
        """Number of trainable parameters."""
        return sum(int(x.size) for x in jax.tree_util.tree_leaves(variables["params"]))

    def _check(self, scene: Scene, sample: Sample):
        v = scene.node_type.shape[-1]
        chex.assert_shape(sample.world_pos, (3, v, 3))
        chex.assert_shape(sample.fields, (2, v, len(self.spec.fields)))
