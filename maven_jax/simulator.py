"""The learned simulator: features -> model -> denormalise -> integrate, loss and jitted rollout.

This module is the contract the training pipeline and user code rely on (docs/design.md,
"Models and simulator"). Everything is a pure function of (variables, scene, arrays): one step
runs inside one jit with static shapes, contacts and geometry recomputed on device every step.
It knows no model by name: the model (`maven_jax.models.REGISTRY[config.name]`) names its contact
search, its raw features and its network; normalisers, noise, targets, loss, integration and
rollout are the same for every model.

    sim = Simulator(model_config("maven"), DataSpec(fields=("stress",), ...))
    variables = sim.init(rng, scene, sample)
    traj, info = jit(sim.rollout)(variables, scene, initial_state, kinematic_positions)

(`maven_jax.xla.jit`: `jax.jit` with the project's compiler options; `jax.jit` works too.)
"""

from __future__ import annotations

import dataclasses
from typing import Any, NamedTuple

import chex
import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from maven_jax import features as feat
from maven_jax.contact import ContactPairs, find_facet_contacts, find_world_edges
from maven_jax.models import REGISTRY, get_model
from maven_jax.models.base import Model, ModelConfig, Raw, Step
from maven_jax.nn import (
    NormStats,
    denormalize,
    noisy_inputs,
    norm_init,
    norm_update,
    normalize,
    normalize_input,
    position_noise,
)
from maven_jax.scene import Scene
from maven_jax.types import PHYSICAL_FIELDS, NodeType
from maven_jax.xla import jit

TARGETS = ("velocity", "acceleration", "fit")  # see ModelConfig.target
# Each contact search: (function, DataSpec radius, Scene capacity attribute).
_SEARCHES = {"facets": (find_facet_contacts, "r_facet", "contact_capacity"),
             "world_edges": (find_world_edges, "r_world", "world_capacity")}


def model_config(name: str, **overrides) -> ModelConfig:
    """The paper's configuration of a registered model (its latent and depth), with overrides."""
    m = get_model(name)
    return ModelConfig(name=name, **{"latent": m.latent, "layers": m.layers, **overrides})


@dataclasses.dataclass(frozen=True)
class DataSpec:
    """What a dataset provides and needs (paper Table 4)."""

    fields: tuple[str, ...] = ()  # subset of PHYSICAL_FIELDS in the data, in that order
    input_fields: tuple[str, ...] = ()  # fields fed as inputs
    r_facet: float = 0.0  # facet contact radius r_F
    r_world: float = 0.0  # world-edge radius r_W (node baselines)
    noise_std: float = 0.0  # training noise on positions
    noise_history: float = 0.0  # share of that noise also on frame t-1: 0 = MGN (the velocity
    #                             input carries all of it), 1 = a clean velocity input
    noise_random_scale: bool = False  # each sample's std is noise_std x u, u ~ U(0, 1): the
    #                                   model also sees nearly clean inputs and can learn, from
    #                                   how rough the geometry is, how far to trust the velocity
    augment_rotation: bool = False  # each training sample's scene turned by a uniformly random
    #                                 rotation: a model that reads world-frame vectors then sees
    #                                 every orientation, not only the dataset's

    def __post_init__(self):
        if tuple(f for f in PHYSICAL_FIELDS if f in self.fields) != tuple(self.fields):
            raise ValueError(f"fields {self.fields} must be a subset of {PHYSICAL_FIELDS} in "
                             "that order")
        if not set(self.input_fields) <= set(self.fields):
            raise ValueError(f"input_fields {self.input_fields} must be among fields {self.fields}")


class Sample(NamedTuple):
    """One training example (time t) of one padded scene; with k pushforward frames the window
    starts k frames earlier (`Simulator.loss` rolls the model over them first)."""

    world_pos: jnp.ndarray  # [3+k,V,3] frames t-1-k .. t+1 (kinematic rows of t+1: the script)
    fields: jnp.ndarray  # [2+k,V,nf] frames t-k .. t+1 in DataSpec.fields order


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


def scene_origin(scene: Scene) -> jnp.ndarray:
    """[3] the rest position of vertex 0 (real in every scene with vertices): the origin
    `Simulator.loss` and `Simulator.rollout` compute in. A vertex, not a mean: no reduction,
    so every compiled layout (one device or several) gets the same bits."""
    return jnp.asarray(scene.mesh_pos)[0]


def _shift(scene: Scene, x: jnp.ndarray, by: jnp.ndarray) -> jnp.ndarray:
    """x [...,V,3] moved by `by` [3] on the real vertices (padding stays 0)."""
    return jnp.where(jnp.asarray(scene.vertex_mask)[:, None], x + by, x)


def centred(scene: Scene, positions: jnp.ndarray) -> tuple[Scene, jnp.ndarray, jnp.ndarray]:
    """(scene with rest positions, positions [...,V,3], origin [3]) in coordinates relative to
    the scene's own rest vertex 0 (`scene_origin`). Features are differences of positions, so
    this changes no result; but a part placed far from the origin (assembly coordinates a metre
    off) keeps float32's precision in what is integrated step after step, so it gives the
    answer it gives at the origin."""
    origin = jax.lax.stop_gradient(scene_origin(scene))
    scene = jax.tree_util.tree_map(jnp.asarray, scene)
    return (scene.replace(mesh_pos=_shift(scene, scene.mesh_pos, -origin)),
            _shift(scene, positions, -origin), origin)


def random_rotation(rng: jax.Array) -> jnp.ndarray:
    """[3,3] a rotation drawn uniformly from SO(3): the matrix of a unit quaternion whose four
    components are standard normal before normalising (Shoemake 1992)."""
    q = jax.random.normal(rng, (4,))
    w, x, y, z = q / jnp.linalg.norm(q)
    return jnp.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def _normal(scene: Scene) -> jnp.ndarray:
    return scene.vertex_mask & (scene.node_type == int(NodeType.NORMAL))


@dataclasses.dataclass(frozen=True)
class Simulator:
    """A model (`ModelConfig`) on a dataset (`DataSpec`); all methods are pure."""

    config: ModelConfig
    spec: DataSpec

    def __post_init__(self):
        get_model(self.config.name).check(self.config)
        if self.config.target not in TARGETS:
            raise ValueError(f"unknown target {self.config.target!r}; known: {', '.join(TARGETS)}")

    @property
    def model(self) -> Model:
        """The registered model this simulator runs."""
        return REGISTRY[self.config.name]

    @property
    def network(self) -> nn.Module:
        """The model's flax module: `network.apply(params, scene, inputs)` -> (Δx, Δfields)."""
        return self.model.network(self.config, len(self.spec.fields))

    # ------------------------------------------------------------ features

    def _input_fields(self, fields: jnp.ndarray) -> jnp.ndarray:
        cols = [self.spec.fields.index(f) for f in self.spec.input_fields]
        return fields[:, cols]

    def capacity(self, scene: Scene) -> int:
        """Static pair slots of this model's contact search in `scene` (0: nothing to search)."""
        search = _SEARCHES.get(self.model.search)
        return getattr(scene, search[2]) if search else 0

    def contacts(self, scene: Scene, pos) -> ContactPairs | None:
        """This model's contact search at positions pos [V,3] (facet pairs or world edges, as
        the model names); None (nothing traced) when the scene cannot touch."""
        capacity = self.capacity(scene)
        if not capacity:
            return None
        find, radius, _ = _SEARCHES[self.model.search]
        return find(scene, pos, getattr(self.spec, radius), capacity, self.config.contact)

    def _raw(self, scene: Scene, prev_pos, pos, next_pos, fields) -> tuple[Step, Raw, Any]:
        """(the step handed to the model, with its contact search done; the model's raw feature
        groups; the structure it needs besides them)."""
        scene = jax.tree_util.tree_map(jnp.asarray, scene)  # a closed-over scene holds numpy
        fit = feat.scripted_fit(scene, pos, next_pos) if self.config.scripted_fit else None
        step = Step(scene, prev_pos, pos, next_pos, self._input_fields(fields),
                    self.contacts(scene, pos), fit)
        return (step, *self.model.features(step, self.config))

    def _network_args(self, norm: dict[str, NormStats], step: Step, raw: Raw,
                      structure) -> tuple:
        """(scene, the model's normalised inputs): the `network.apply` arguments."""
        n = {k: normalize_input(norm[k], x, m) for k, (x, m) in raw.items()}
        return step.scene, self.model.inputs(step, n, structure)

    def network_inputs(self, variables, scene: Scene, prev_pos, pos, next_pos, fields):
        """(the `network.apply` arguments of one step, its contact pairs): features, contact
        search and normalisation, i.e. everything of a step before the network."""
        step, raw, structure = self._raw(scene, prev_pos, pos, next_pos, fields)
        return self._network_args(_frozen(variables), step, raw, structure), step.pairs

    def _forward(self, variables, scene: Scene, prev_pos, pos, next_pos, fields):
        """Normalised prediction [V, 3+nf] of one step and its contact pairs."""
        args, pairs = self.network_inputs(variables, scene, prev_pos, pos, next_pos, fields)
        dx, df = self.network.apply({"params": variables["params"]}, *args)
        v, nf = pos.shape[0], len(self.spec.fields)
        chex.assert_shape([dx, df], [(v, 3), (v, nf)])
        return jnp.concatenate([dx, df], -1), pairs

    # ------------------------------------------------------------ public API

    def init(self, rng: jax.Array, scene: Scene, sample: Sample) -> dict:
        """{"params": model parameters, "norm": empty normaliser statistics} (jitted inside)."""
        self._check(scene, sample)
        return jit(self._init)(rng, scene, sample)

    def _init(self, rng: jax.Array, scene: Scene, sample: Sample) -> dict:
        wp = sample.world_pos
        step, raw, structure = self._raw(scene, wp[0], wp[1], wp[2], sample.fields[0])
        norm = {k: norm_init(x.shape[-1]) for k, (x, _) in raw.items()}
        norm["target"] = norm_init(3 + len(self.spec.fields))
        params = self.network.init(rng, *self._network_args(norm, step, raw, structure))["params"]
        return {"params": params, "norm": norm}

    def _augmented(self, scene: Scene, sample: Sample, rng) -> tuple[Scene, Sample]:
        """The scene and its frames turned together by `random_rotation` of `rng`'s third
        stream about the coordinate origin, with `DataSpec.augment_rotation`; else as given."""
        if not self.spec.augment_rotation:
            return scene, sample
        r = random_rotation(jax.random.fold_in(rng, 2))
        scene = jax.tree_util.tree_map(jnp.asarray, scene)
        return (scene.replace(mesh_pos=scene.mesh_pos @ r.T),
                sample._replace(world_pos=sample.world_pos @ r.T))

    def _training_step_inputs(self, scene: Scene, sample: Sample, rng):
        normal = _normal(scene)
        noise = position_noise(rng, sample.world_pos[1], normal, self.spec.noise_std)
        if self.spec.noise_random_scale:
            noise = noise * jax.random.uniform(jax.random.fold_in(rng, 1), (), noise.dtype)
        frames, target_dx = noisy_inputs(sample.world_pos, noise)
        frames = frames.at[0].add(self.spec.noise_history * noise)
        target_dx = target_dx - self._reference_dx(scene, frames[0], frames[1], frames[2])
        target = jnp.concatenate([target_dx, sample.fields[1] - sample.fields[0]], -1)
        return frames, target, normal

    def _reference_dx(self, scene: Scene, prev_pos, pos, next_pos) -> jnp.ndarray:
        """[V,3] what the network's Δx is a correction to (`ModelConfig.target`): 0, the last
        velocity, or each body's scripted fit of the step."""
        if self.config.target == "acceleration":
            return pos - prev_pos
        if self.config.target == "fit":
            return feat.scripted_fit(jax.tree_util.tree_map(jnp.asarray, scene), pos, next_pos)
        return jnp.zeros_like(pos)

    def update_normalizers(self, norm: dict, scene: Scene, sample: Sample, rng) -> dict:
        """Accumulate every normaliser on this (noisy) sample, as MGN does while training (the
        last window of a pushforward sample: true frames only)."""
        self._check(scene, sample)
        scene, sample = self._augmented(scene, Sample(sample.world_pos[-3:], sample.fields[-2:]),
                                        rng)
        frames, target, normal = self._training_step_inputs(scene, sample, rng)
        _, raw, _ = self._raw(scene, frames[0], frames[1], frames[2], sample.fields[0])
        new = {k: norm_update(norm[k], x, m) for k, (x, m) in raw.items()}
        new["target"] = norm_update(norm["target"], target, normal)
        return new

    def update_normalizers_batch(self, norm: dict, scenes: Scene, samples: Sample, rngs) -> dict:
        """`update_normalizers` folded over a leading batch axis (same result as one by one)."""
        def body(n, xs):
            return self.update_normalizers(n, *xs), None

        return jax.lax.scan(body, norm, (scenes, samples, rngs))[0]

    def pushforward(self, variables, scene: Scene, sample: Sample) -> Sample:
        """The last window of `sample` with frames t-1, t (and fields t) replaced by the model's
        own rollout over the k earlier frames, without gradient (the pushforward trick,
        Brandstetter et al. 2022): the trained step starts from the errors the model makes."""
        k = sample.world_pos.shape[0] - 3
        if k == 0:
            return sample
        frozen = jax.lax.stop_gradient(variables)
        state = State(sample.world_pos[0], sample.world_pos[1], sample.fields[0])
        state, _ = jax.lax.scan(lambda s, nxt: (self.step(frozen, scene, s, nxt)[0], None),
                                state, sample.world_pos[2:2 + k])
        state = jax.lax.stop_gradient(state)
        return Sample(jnp.stack([state.prev_pos, state.pos, sample.world_pos[-1]]),
                      jnp.stack([state.fields, sample.fields[-1]]))

    def loss(self, variables, scene: Scene, sample: Sample, rng) -> tuple[jnp.ndarray, dict]:
        """One-step MSE on normalised targets over NORMAL vertices (sum over components, mean
        over vertices), with training noise and the MGN target correction, after `pushforward`
        when the sample holds earlier frames, on the scene turned at random with
        `DataSpec.augment_rotation`."""
        self._check(scene, sample)
        scene, world_pos, _ = centred(scene, sample.world_pos)
        scene, sample = self._augmented(scene, sample._replace(world_pos=world_pos), rng)
        sample = self.pushforward(variables, scene, sample)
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
        dx = delta[:, :3] + self._reference_dx(scene, state.prev_pos, state.pos, next_kinematic)
        pos = jnp.where(normal, state.pos + dx,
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
        `RolloutInfo`. jit- and vmap-able. Computed in coordinates relative to the scene's rest
        vertex 0 (`centred`): the same trajectory wherever the scene sits."""
        chex.assert_equal_shape((initial_state.pos, initial_state.prev_pos))
        chex.assert_shape(kinematic_positions, (None, *initial_state.pos.shape))
        scene, start, origin = centred(scene, jnp.stack([initial_state.prev_pos,
                                                         initial_state.pos]))

        def body(state, next_kin):
            state, info = self.step(variables, scene, state, next_kin)
            return state, (Trajectory(state.pos, state.fields), info)

        _, (traj, info) = jax.lax.scan(body, State(start[0], start[1], initial_state.fields),
                                       _shift(scene, kinematic_positions, -origin))
        # kinematic vertices are exactly where the script puts them (no round trip)
        pos = jnp.where(feat.is_scripted(scene)[:, None], kinematic_positions,
                        _shift(scene, traj.pos, origin))
        return traj._replace(pos=pos), info

    def num_params(self, variables) -> int:
        """Number of trainable parameters."""
        return sum(int(x.size) for x in jax.tree_util.tree_leaves(variables["params"]))

    def _check(self, scene: Scene, sample: Sample):
        v = scene.node_type.shape[-1]
        k = sample.world_pos.shape[0] - 3
        chex.assert_shape(sample.world_pos, (3 + max(k, 0), v, 3))
        chex.assert_shape(sample.fields, (2 + k, v, len(self.spec.fields)))
