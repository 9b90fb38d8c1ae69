"""Shared network pieces: MLPs with LayerNorm, masked segment aggregators, online Gaussian
normalisers (MeshGraphNets convention), training noise with the MGN target correction, one-hot,
and the precision of the networks' matrix products (`matmul_dtype`, `Dense`).

Everything here is a pure function of pytrees (or a small flax module) and works under jit/vmap.
"""

from __future__ import annotations

import contextlib
import contextvars
import functools
from typing import NamedTuple

import chex
import flax.linen as nn
import jax
import jax.numpy as jnp

from maven_jax.types import NodeType

STD_EPSILON = 1e-8
REL_EPSILON = 1e-2
MAX_COUNT = 1e8  # rows after which a normaliser stops accumulating (MGN: 1e6 calls)

# What the Dense layers multiply in: "float32", or "bfloat16" (operands rounded to bfloat16,
# products accumulated and returned in float32: tensor-core speed on a GPU). Parameters,
# biases, LayerNorm, aggregations and normalisers stay float32 either way.
MATMUL_DTYPES = ("float32", "bfloat16")
_MATMUL_DTYPE = contextvars.ContextVar("maven_jax_matmul_dtype", default="float32")


@contextlib.contextmanager
def matmul_dtype(name: str):
    """Trace the `Dense` layers called inside in `name` (one of MATMUL_DTYPES)."""
    if name not in MATMUL_DTYPES:
        raise ValueError(f"unknown matmul dtype {name!r}; known: {', '.join(MATMUL_DTYPES)}")
    token = _MATMUL_DTYPE.set(name)
    try:
        yield
    finally:
        _MATMUL_DTYPE.reset(token)


def uses_matmul_dtype(call):
    """Decorate a network's `__call__` (under `nn.compact`) to trace its layers in the
    module's `matmul_dtype` attribute."""

    @functools.wraps(call)
    def wrapped(self, *args, **kwargs):
        with matmul_dtype(self.matmul_dtype):
            return call(self, *args, **kwargs)

    return wrapped


def _dot_general(lhs, rhs, dimension_numbers, precision=None, preferred_element_type=None):
    """`lax.dot_general` in the traced matmul dtype (float32 results)."""
    if _MATMUL_DTYPE.get() == "bfloat16":
        return jax.lax.dot_general(lhs.astype(jnp.bfloat16), rhs.astype(jnp.bfloat16),
                                   dimension_numbers, precision,
                                   preferred_element_type=jnp.float32)
    return jax.lax.dot_general(lhs, rhs, dimension_numbers, precision,
                               preferred_element_type=preferred_element_type)


Dense = functools.partial(nn.Dense, dot_general=_dot_general)  # every network's dense layer


class MLP(nn.Module):
    """`num_hidden` ReLU layers of width `hidden`, a linear output, LayerNorm on the output.

    Takes several inputs and applies the first layer as a sum of per-input projections, which is
    the same map as a Dense on their concatenation without materialising it.
    """

    features: int
    hidden: int
    num_hidden: int = 2
    layer_norm: bool = True

    @nn.compact
    def __call__(self, *inputs: jnp.ndarray) -> jnp.ndarray:
        width = self.hidden if self.num_hidden else self.features
        x = sum(
            Dense(width, use_bias=False, name=f"in_{i}")(a) for i, a in enumerate(inputs)
        ) + self.param("in_bias", nn.initializers.zeros, (width,))
        for i in range(self.num_hidden):
            x = nn.relu(x)
            last = i == self.num_hidden - 1
            x = Dense(self.features if last else self.hidden, name=f"dense_{i}")(x)
        return nn.LayerNorm(name="norm")(x) if self.layer_norm else x


def layer_stack(layer: type[nn.Module], length: int, scan: bool, carry, context,
                name: str = "processor", unroll: int = 0, **kwargs):
    """`length` processor layers carry -> layer(**kwargs)(carry, context)[0], called inside a
    parent's compact method: one `nn.scan` over stacked parameters named `name`, or unrolled
    layers "<name>_0".. (the same map, for checks and profiling). A network with several stacks
    gives each its own name.

    `unroll` is the number of layers per iteration of the scan's loop (0 = all of them, so no
    loop is left). Without a loop the gradient keeps each layer's residuals in buffers of their
    own instead of slicing them in and out of stacked ones, which makes a training step faster
    (docs/training.md); 1 keeps compile time flat in depth. The parameters and the map are the
    same for every value."""
    if scan:
        stack = nn.scan(layer, variable_axes={"params": 0}, split_rngs={"params": True},
                        in_axes=nn.broadcast, length=length,
                        unroll=length if unroll <= 0 else min(unroll, length))
        return stack(name=name, **kwargs)(carry, context)[0]
    for i in range(length):
        carry, _ = layer(name=f"{name}_{i}", **kwargs)(carry, context)
    return carry


class FFN(nn.Module):
    """Transformer feed-forward block: Dense(hidden) -> ReLU -> Dense(features)."""

    features: int
    hidden: int

    @nn.compact
    def __call__(self, x: jnp.ndarray) -> jnp.ndarray:
        return Dense(self.features)(nn.relu(Dense(self.hidden)(x)))


class Decoder(nn.Module):
    """Vertex latents -> normalised Δx [V,3] and, only when the dataset has fields, Δfields [V,nf]
    (a scene without stress carries no stress head)."""

    hidden: int
    num_fields: int
    num_hidden: int = 2

    @nn.compact
    def __call__(self, h: jnp.ndarray) -> tuple[jnp.ndarray, jnp.ndarray]:
        dx = MLP(3, self.hidden, self.num_hidden, layer_norm=False, name="pos_head")(h)
        if not self.num_fields:
            return dx, jnp.zeros((h.shape[0], 0), h.dtype)
        field_head = MLP(self.num_fields, self.hidden, self.num_hidden, layer_norm=False,
                         name="field_head")
        return dx, field_head(h)


def segment_sum(data: jnp.ndarray, segment_ids: jnp.ndarray, num_segments: int,
                mask: jnp.ndarray | None = None) -> jnp.ndarray:
    """Sum rows of `data` [N,...] into `num_segments` bins; rows with mask False add nothing."""
    chex.assert_equal_shape_prefix((data, segment_ids), 1)
    if mask is not None:
        data = data * mask.reshape(mask.shape + (1,) * (data.ndim - mask.ndim)).astype(data.dtype)
    return jax.ops.segment_sum(data, segment_ids, num_segments=num_segments)


def segment_mean(data: jnp.ndarray, segment_ids: jnp.ndarray, num_segments: int,
                 mask: jnp.ndarray | None = None) -> jnp.ndarray:
    """Mean of the unmasked rows per bin (0 for an empty bin)."""
    ones = jnp.ones(data.shape[:1], data.dtype)
    total = segment_sum(data, segment_ids, num_segments, mask)
    count = segment_sum(ones, segment_ids, num_segments, mask)
    return total / jnp.maximum(count, 1.0).reshape((-1,) + (1,) * (data.ndim - 1))


def masked_softmax(logits: jnp.ndarray, mask: jnp.ndarray, axis: int = -1) -> jnp.ndarray:
    """Softmax over the slots where mask is True; masked slots get exactly 0 (all-masked -> 0)."""
    logits = jnp.where(mask, logits, -jnp.inf)
    top = jnp.max(logits, axis=axis, keepdims=True)
    e = jnp.where(mask, jnp.exp(logits - jnp.where(jnp.isfinite(top), top, 0.0)), 0.0)
    total = jnp.sum(e, axis=axis, keepdims=True)
    return e / jnp.where(total > 0, total, 1.0)


def segment_softmax(logits: jnp.ndarray, segment_ids: jnp.ndarray, num_segments: int,
                    mask: jnp.ndarray | None = None) -> jnp.ndarray:
    """Softmax of `logits` [N,...] over the rows that share a segment id (attention over each
    receiver's incoming edges), per trailing entry; rows with mask [N] False get exactly 0.

    The per-segment maximum is subtracted first (no overflow at any scale) and is a constant
    for the gradient; a segment without real rows yields no NaN. Masked logits never reach an
    exp, so their values (even inf/NaN) change neither the weights nor the gradient.
    """
    chex.assert_equal_shape_prefix((logits, segment_ids), 1)
    keep = (jnp.ones(logits.shape[:1], bool) if mask is None else mask.astype(bool))
    keep = keep.reshape(keep.shape + (1,) * (logits.ndim - 1))
    top = jax.ops.segment_max(jnp.where(keep, logits, -jnp.inf), segment_ids,
                              num_segments=num_segments)
    top = jax.lax.stop_gradient(jnp.where(jnp.isfinite(top), top, 0.0))
    e = jnp.where(keep, jnp.exp(jnp.where(keep, logits - top[segment_ids], 0.0)), 0.0)
    total = jax.ops.segment_sum(e, segment_ids, num_segments=num_segments)[segment_ids]
    return e / jnp.where(total > 0, total, 1.0)


def node_type_one_hot(node_type: jnp.ndarray) -> jnp.ndarray:
    """[V] codes -> [V,3] one-hot over `NodeType` in its order (NORMAL, OBSTACLE, HANDLE)."""
    return jnp.stack([node_type == int(t) for t in NodeType], axis=-1).astype(jnp.float32)


class NormStats(NamedTuple):
    """Accumulated Gaussian statistics of a feature: row count, mean and sum of squared
    deviations (Chan's parallel update, stable in float32)."""

    count: jnp.ndarray  # [] float32
    mean: jnp.ndarray  # [D]
    m2: jnp.ndarray  # [D]


def norm_init(dim: int) -> NormStats:
    """Empty statistics of a D-dimensional feature (identity transform until updated)."""
    return NormStats(jnp.zeros((), jnp.float32), jnp.zeros((dim,), jnp.float32),
                     jnp.zeros((dim,), jnp.float32))


def norm_update(stats: NormStats, x: jnp.ndarray, mask: jnp.ndarray | None = None) -> NormStats:
    """Merge the rows of x [...,D] where mask [...] is True; frozen once MAX_COUNT rows are in."""
    chex.assert_axis_dimension(x, -1, stats.mean.shape[0])
    x = x.reshape(-1, x.shape[-1]).astype(jnp.float32)
    m = (jnp.ones(x.shape[:1], jnp.float32) if mask is None
         else mask.reshape(-1).astype(jnp.float32))
    nb = jnp.sum(m)
    bmean = jnp.sum(x * m[:, None], 0) / jnp.maximum(nb, 1.0)
    bm2 = jnp.sum(jnp.square(x - bmean) * m[:, None], 0)
    n = stats.count + nb
    delta = bmean - stats.mean
    frac = nb / jnp.maximum(n, 1.0)
    merged = NormStats(n, stats.mean + delta * frac, stats.m2 + bm2 + delta**2 * stats.count * frac)
    keep = stats.count >= MAX_COUNT
    return jax.tree_util.tree_map(lambda old, new: jnp.where(keep, old, new), stats, merged)


def _spread(stats: NormStats) -> tuple[jnp.ndarray, jnp.ndarray, jnp.ndarray]:
    """(standard deviation, its floor, RMS) per column, as accumulated."""
    var = stats.m2 / jnp.maximum(stats.count, 1.0)
    rms = jnp.sqrt(var + stats.mean**2)
    return jnp.sqrt(var), jnp.maximum(STD_EPSILON, REL_EPSILON * rms), rms


def norm_std(stats: NormStats) -> jnp.ndarray:
    """Standard deviation, floored at REL_EPSILON x the feature's RMS (and the MGN epsilon);
    1 while nothing was accumulated and for a feature that was exactly 0 throughout.

    The floors matter for features that are constant in the data (rest volumes of a uniform
    mesh, the normal of a fixed plane): without them float32 rounding noise would be amplified
    to O(1) inputs, and a translated scene would not give the same prediction.
    """
    std, floor, rms = _spread(stats)
    return jnp.where((stats.count > 0) & (rms > 0), jnp.maximum(std, floor), 1.0)


def norm_varies(stats: NormStats) -> jnp.ndarray:
    """[D] True for a column whose spread in the data reached the floor of `norm_std` (and
    for every column while nothing was accumulated); False for one constant in the data."""
    std, floor, _ = _spread(stats)
    return (stats.count == 0) | (std >= floor)


def normalize(stats: NormStats, x: jnp.ndarray, mask: jnp.ndarray | None = None) -> jnp.ndarray:
    """(x - mean) / std; rows with mask False become 0 (they carry no information)."""
    y = (x - stats.mean) / norm_std(stats)
    return y if mask is None else jnp.where(mask[..., None], y, 0.0)


def normalize_input(stats: NormStats, x: jnp.ndarray,
                    mask: jnp.ndarray | None = None) -> jnp.ndarray:
    """`normalize` for a network input, with the columns constant in the data (`norm_varies`
    False) set to 0. Such a column was about 0 on every training row, so the network learned
    nothing from it, while at the floor's scale each 1 % that a rollout departs from it (a hex's
    volume, which plastic flow keeps in the training data) would reach the network as one more
    standard deviation."""
    return jnp.where(norm_varies(stats), normalize(stats, x, mask), 0.0)


def denormalize(stats: NormStats, y: jnp.ndarray) -> jnp.ndarray:
    """Inverse of `normalize`."""
    return y * norm_std(stats) + stats.mean


def position_noise(rng: jax.Array, pos: jnp.ndarray, mask: jnp.ndarray, std: float) -> jnp.ndarray:
    """Gaussian noise [V,3] of `std` on the vertices where mask is True (NORMAL), zero elsewhere."""
    noise = std * jax.random.normal(rng, pos.shape, pos.dtype)
    return jnp.where(mask[..., None], noise, 0.0)


def noisy_inputs(world_pos: jnp.ndarray, noise: jnp.ndarray) -> tuple[jnp.ndarray, jnp.ndarray]:
    """MGN training noise on frame t with the target correction.

    world_pos [3,V,3] = frames t-1, t, t+1. The model sees x̃^t = x^t + n (so its velocity input
    x̃^t - x^{t-1} and its geometry carry the noise); the target becomes x^{t+1} - x̃^t, so a model
    trained on it steers a perturbed state back onto the data (correction factor 1, right for a
    first-order position update). Returns (noisy frames [3,V,3], target Δx [V,3]).
    """
    chex.assert_shape(world_pos, (3, None, 3))
    chex.assert_equal_shape((noise, world_pos[1]))
    noisy = world_pos.at[1].add(noise)
    return noisy, noisy[2] - noisy[1]


