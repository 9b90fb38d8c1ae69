"""The contract every model implements, so that `maven_jax.simulator.Simulator` runs any of them
without knowing which.

A model is a registered `Model` (an entry of `maven_jax.models.REGISTRY`) that says
- its `name` and paper defaults (`latent`, `layers`);
- which contact search it needs (`search`: facet pairs, world edges or none), which the
  simulator runs and hands back inside the `Step`;
- which mesh hierarchy its scenes must carry (`hierarchy`: a `maven_jax.hierarchy.RULES` rule,
  built once per mesh on the host by `make_scene`; None for a flat model, whose scenes carry
  none);
- the raw feature groups it needs from a step (`features`: name -> (values, mask); the simulator
  keeps one online normaliser per group, so group names are part of a checkpoint);
- how the normalised groups become its network's inputs (`inputs`), and the network itself
  (`network`): a flax module called as `network(scene, inputs)` that returns normalised
  (Δx [V,3], Δfields [V,nf]).

Everything model-independent (normalisers, training noise, targets, loss, integration, rollout)
stays in the simulator. The layout follows graphcast's `predictor_base` (one interface, the
wrappers around it) and LagrangeBench's `models/base.py` (features, noise and integration kept
out of every model).
"""

from __future__ import annotations

import abc
import dataclasses
from typing import Any, NamedTuple

import flax.linen as nn
import jax.numpy as jnp

from maven_jax.contact import DEFAULT_SEARCH, ContactPairs, SearchConfig
from maven_jax.hierarchy import RULES
from maven_jax.nn import MATMUL_DTYPES
from maven_jax.scene import Scene

SEARCHES = ("facets", "world_edges", "none")  # what `Model.search` may name
Raw = dict[str, tuple[jnp.ndarray, jnp.ndarray]]  # feature group -> (values [...,D], mask [...])


class ModelConfig(NamedTuple):
    """Static model settings. `maven_jax.simulator.model_config(name)` gives a model's defaults."""

    name: str = "maven"  # a key of maven_jax.models.REGISTRY
    latent: int = 96  # 128 for mgn
    layers: int = 15
    mlp_layers: int = 2  # hidden layers per MLP, LayerNorm on outputs (MGN convention)
    processor_mlp_layers: int = 1  # hidden layers of the MAVEN/FIGNet processor MLPs (~3.1M)
    aggregator: str = "paper"  # | "equivariant"
    weights: str = "softmax"  # | "centred": MAVEN's vertex weights (`maven.WEIGHTS`)
    disaggregation: str = "mean"  # | "sum": MAVEN's Eq. 10 (`maven.DISAGGREGATIONS`)
    weight_heads: int = 1  # MAVEN's sets of vertex weights per element (1: the paper's Eq. 6)
    element_messages: bool = False  # MAVEN's Eqs. 7 and 10 sum per-slot messages, an MLP of
    #   the vertex's (element's) latent and that slot's centroid -> vertex vectors, instead of
    #   the latents themselves (not in the paper)
    element_state: bool = False  # MAVEN's cell and facet latents carried from layer to layer,
    #   updated by residuals as MGN's edge latents are, instead of re-built each layer from the
    #   encoded elements (not in the paper)
    element_moments: bool = False  # MAVEN's Eq. 7 also takes the first moment sum_k d_k (x) h_k
    #   of the vertex latents over the element (d_k its centroid -> vertex vectors) and Eq. 10
    #   gives each vertex sum_j d_j P_j(h_e) by its own d (not in the paper)
    element_vectors: bool = False  # MAVEN's cell and facet inputs also carry their centroid ->
    #   vertex vectors, current and rest, in canonical slot order (what MGN's edges carry as
    #   x_s - x_r and X_s - X_r, per element; the paper's Eq. 2 has the scalars only)
    element_strain: bool = False  # MAVEN's cell and facet inputs also carry their Green strain
    #   (`geometry.green_strain`: from the least-squares map of the rest element onto the current
    #   one), the quantity a finite element computes its stress from (not in the paper)
    contact_gap: bool = False  # MAVEN's face-face contact inputs also carry the two signed
    #   centroid-to-plane distances of each pair (`features.contact_gaps`; not in the paper)
    scan_layers: bool = True  # nn.scan over processor layers (stacked parameters)
    scan_unroll: int = 0  # layers per iteration of that scan's loop (`nn.layer_stack`): 0 = all
    #   (no loop: a faster training step), 1 = compile time flat in depth
    matmul_dtype: str = "float32"  # | "bfloat16": the networks' matrix products in bfloat16 with
    #   float32 accumulation (`maven_jax.nn.matmul_dtype`; everything else stays float32)
    contact: SearchConfig = DEFAULT_SEARCH  # broad phase of the contact search
    target: str = "velocity"  # what the network predicts for NORMAL vertices (see TARGETS):
    #   "velocity": x^{t+1} - x^t (paper Table 4, first-order update);
    #   "acceleration": x^{t+1} - 2x^t + x^{t-1}, the correction to constant velocity (MGN's
    #   second-order update; an all-zero output is constant-velocity extrapolation);
    #   "fit": x^{t+1} - x^t minus each body's scripted fit of the step (`features.scripted_fit`),
    #   the correction to the model-free scripted-fit predictor (a zero correction is that
    #   predictor, so the network refines it instead of relearning it)
    scripted_fit: bool = False  # add each body's affine fit of the scripted motion to the
    #   vertex inputs (`maven_jax.features.scripted_fit`: the clamps' motion, body-wide)


def network_settings(config: ModelConfig, num_fields: int) -> dict[str, Any]:
    """The settings every network takes, as keyword arguments (so that no two ints can swap)."""
    c = config
    return dict(latent=c.latent, layers=c.layers, mlp_layers=c.mlp_layers, num_fields=num_fields,
                scan_layers=c.scan_layers, scan_unroll=c.scan_unroll, matmul_dtype=c.matmul_dtype)


class Step(NamedTuple):
    """What the simulator hands a model for one step: raw positions and inputs, no statistics."""

    scene: Scene
    prev_pos: jnp.ndarray  # [V,3] frame t-1
    pos: jnp.ndarray  # [V,3] frame t
    next_pos: jnp.ndarray  # [V,3] frame t+1 (only kinematic rows are meaningful)
    input_fields: jnp.ndarray  # [V,n_in] the dataset's input fields at t (paper Table 4)
    pairs: ContactPairs | None  # result of the model's `search`; None when nothing can touch
    scripted_fit: jnp.ndarray | None = None  # [V,3] when ModelConfig.scripted_fit


@dataclasses.dataclass(frozen=True)
class Model(abc.ABC):
    """One registered model: its name, defaults, contact search and the three hooks below."""

    name: str
    description: str  # one line, shown by listings
    latent: int  # paper width (Table 3)
    search: str  # one of SEARCHES
    layers: int = 15  # paper depth
    hierarchy: str | None = None  # coarse levels its scenes need (maven_jax.hierarchy.RULES)

    def __post_init__(self):
        if self.search not in SEARCHES:
            raise ValueError(f"{self.name}: unknown search {self.search!r}; known: {SEARCHES}")
        if self.hierarchy is not None and self.hierarchy not in RULES:
            raise ValueError(f"{self.name}: unknown hierarchy {self.hierarchy!r}; known: {RULES}")

    def check(self, config: ModelConfig) -> None:
        """Refuse settings this model cannot build (ValueError); a model with options of its
        own extends this."""
        if config.name != self.name:
            raise ValueError(f"config for model {config.name!r} given to {self.name!r}")
        if config.matmul_dtype not in MATMUL_DTYPES:
            raise ValueError(f"unknown matmul_dtype {config.matmul_dtype!r}; known: "
                             f"{', '.join(MATMUL_DTYPES)}")

    @abc.abstractmethod
    def features(self, step: Step, config: ModelConfig) -> tuple[Raw, Any]:
        """(raw feature groups, structure the network needs besides them) of one step, as
        `config` (this model's) asks for them."""

    @abc.abstractmethod
    def inputs(self, step: Step, normalised: dict[str, jnp.ndarray], structure: Any) -> Any:
        """The network's inputs (a pytree) from the step, its normalised feature groups and the
        structure `features` returned."""

    @abc.abstractmethod
    def network(self, config: ModelConfig, num_fields: int) -> nn.Module:
        """The flax module, called as `network(scene, inputs)` -> normalised (Δx, Δfields)."""
