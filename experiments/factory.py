"""Build what a run is made of from its config: the simulator, the optimiser and the training
state (as the Flax ogbg_molpcba example's `create_model` / `create_optimizer` /
`create_train_state`). Training, evaluation and the benchmark all build them here."""

from __future__ import annotations

from typing import Any

import flax.struct
import jax
import jax.numpy as jnp
import ml_collections
import optax

from experiments import input_pipeline as ip
from maven_jax.contact import SearchConfig
from maven_jax.simulator import DataSpec, ModelConfig, Simulator
from maven_jax.xla import jit


@flax.struct.dataclass
class TrainState:
    """Everything a resumed run needs: step, parameters, normalisers, optimiser state, RNG key,
    and the moving average of the parameters when the run keeps one (`train.ema_decay` > 0)."""

    step: jnp.ndarray  # int32 []
    params: Any
    norm: Any
    opt_state: Any
    rng: jnp.ndarray  # uint32 [2] raw PRNG key
    ema_params: Any = None  # like params; None without train.ema_decay


def ema_update(state: TrainState, decay: float) -> TrainState:
    """The parameters' exponential moving average after this step's update, with the usual
    warm-up (decay min(decay, (1 + n) / (10 + n)) at step n) so early steps are not held back
    by the initial parameters; unchanged when the run keeps none."""
    if state.ema_params is None:
        return state
    n = state.step.astype(jnp.float32)
    d = jnp.minimum(decay, (1.0 + n) / (10.0 + n))
    ema = jax.tree_util.tree_map(lambda e, p: d * e + (1.0 - d) * p, state.ema_params,
                                 state.params)
    return state.replace(ema_params=ema)


def eval_params(state: TrainState):
    """The parameters that validation, checkpoint choice and evaluation use: the moving average
    when the run keeps one, else the trained parameters."""
    return state.params if state.ema_params is None else state.ema_params


def lr_schedule(config: ml_collections.ConfigDict) -> optax.Schedule:
    """Learning rate decaying exponentially from lr_init to lr_final over train.steps. After each
    change of the total on resume (`train.steps_changes`: (step k, total before)) it decays
    exponentially from its value at k to lr_final at the new total, so the rate stays continuous
    and the schedule is a function of the config alone (docs/training.md, "Training longer")."""
    t = config.train
    starts = [0, *(int(k) for k, _ in t.steps_changes)]
    totals = [*(int(n) for _, n in t.steps_changes), t.steps]
    value, schedules = t.lr_init, []
    for i, (start, total) in enumerate(zip(starts, totals)):
        span = max(total - start, 1)
        schedules.append(optax.exponential_decay(value, transition_steps=span,
                                                 decay_rate=t.lr_final / value))
        if i + 1 < len(starts):
            value *= (t.lr_final / value) ** ((starts[i + 1] - start) / span)
    return schedules[0] if len(schedules) == 1 else optax.join_schedules(schedules, starts[1:])


def resumed_steps_changes(saved: dict, step: int, steps: int) -> tuple:
    """`train.steps_changes` of a run resumed from checkpoint `step` (saved with the config
    `saved`) to the total `steps`: the checkpoint's, plus (step, its total) if the total changes."""
    t = saved["train"]
    changes = tuple(tuple(c) for c in t.get("steps_changes", ()))
    return changes if steps == t["steps"] else (*changes, (step, t["steps"]))


def make_optimizer(config: ml_collections.ConfigDict) -> optax.GradientTransformation:
    """Adam on `lr_schedule`."""
    return optax.adam(lr_schedule(config))


def make_simulator(config: ml_collections.ConfigDict, spec: DataSpec) -> Simulator:
    """The simulator of a run config's `model` group over the dataset's `spec`."""
    model = config.model.to_dict()
    return Simulator(ModelConfig(**dict(model, contact=SearchConfig(**model["contact"]))), spec)


def first_example(batch: ip.Batch) -> tuple:
    """(scene, sample) of the first element of a batch (for `Simulator.init`)."""
    return jax.tree_util.tree_map(lambda x: x[0], (batch.scene, batch.sample))


def run_keys(seed: int) -> tuple[jax.Array, jax.Array, jax.Array]:
    """(init, warm-up, train) PRNG keys of a run."""
    init_rng, warm_rng, train_rng = jax.random.split(jax.random.PRNGKey(seed), 3)
    return init_rng, warm_rng, train_rng


def train_state(tx: optax.GradientTransformation, variables: dict, seed: int,
                ema: bool = False) -> TrainState:
    """Step 0 of a run with the given variables: optimiser state, the run's training key and,
    with `ema`, a moving average that starts at the parameters."""
    params = variables["params"]
    return TrainState(step=jnp.int32(0), params=params, norm=variables["norm"],
                      opt_state=tx.init(params), rng=run_keys(seed)[2],
                      ema_params=jax.tree_util.tree_map(jnp.copy, params) if ema else None)


def init_state(sim: Simulator, tx: optax.GradientTransformation, batch: ip.Batch,
               seed: int, ema: bool = False) -> TrainState:
    """Fresh parameters, normalisers and optimiser state from the run seed."""
    variables = jit(sim.init)(run_keys(seed)[0], *first_example(batch))
    return train_state(tx, variables, seed, ema)


def abstract_state(sim: Simulator, tx: optax.GradientTransformation, batch: ip.Batch,
                   seed: int, ema: bool = False) -> TrainState:
    """The shapes and dtypes of `init_state` on the first local device, traced but not compiled
    nor run: what a checkpoint restore fills (evaluation, `experiments.shipped`)."""
    device = jax.sharding.SingleDeviceSharding(jax.local_devices()[0])
    shapes = jax.eval_shape(lambda: init_state(sim, tx, batch, seed, ema))
    return jax.tree_util.tree_map(
        lambda s: jax.ShapeDtypeStruct(s.shape, s.dtype, sharding=device), shapes)
