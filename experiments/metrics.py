"""The rollout error metric (docs/metrics.md; the paper's appendix "Metric").

Per frame: RMSE over NORMAL vertices of the Euclidean distance between predicted and true values,
sqrt(mean_v ||ŷ_v - y_v||²) (a scalar field is the 1-vector case). Dataset error: the sum over
trajectories and frames of the per-frame RMSE divided by the total number of frames. "50" uses the
first 50 rollout steps of each trajectory, "ALL" all of them. Reported x10³ as in the paper.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import chex
import jax.numpy as jnp
import numpy as np

from maven_jax.types import PHYSICAL_FIELDS

SCALE = 1e3
REPORTED = ("pos", *PHYSICAL_FIELDS)  # the error fields of a metrics file, in table order
SHORT = 50  # the "50" rollout horizon of the paper's tables


def frame_rmse(pred, true, mask) -> jnp.ndarray:
    """Per-frame RMSE [T] of pred/true [T,V,D] over the vertices where mask [V] is True."""
    chex.assert_equal_shape((pred, true))
    chex.assert_rank(pred, 3)
    chex.assert_shape(mask, (pred.shape[1],))
    m = jnp.asarray(mask, jnp.float32)
    sq = jnp.sum(jnp.square(jnp.asarray(pred, jnp.float32) - jnp.asarray(true, jnp.float32)), -1)
    return jnp.sqrt(jnp.sum(sq * m, axis=-1) / jnp.maximum(jnp.sum(m), 1.0))


def dataset_error(per_frame: Sequence[np.ndarray], horizon: int | None = None) -> float:
    """Σ_i Σ_{j<=H} RMSE_ij / Σ_i min(T_i, H) over trajectories i (H = horizon, None = all)."""
    frames = [np.asarray(e, np.float64)[:horizon] for e in per_frame]
    total = sum(f.size for f in frames)
    if total == 0:
        raise ValueError("dataset_error: no frames")
    return float(sum(f.sum() for f in frames) / total)


def summarize(per_field: Mapping[str, Sequence[np.ndarray]]) -> dict:
    """{"rmse_50": {field: x10³}, "rmse_all": {field: x10³}} from per-trajectory frame RMSEs."""
    return {
        "rmse_50": {k: SCALE * dataset_error(v, SHORT) for k, v in per_field.items()},
        "rmse_all": {k: SCALE * dataset_error(v) for k, v in per_field.items()},
    }
