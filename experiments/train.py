"""Train a learned simulator: `python -m experiments.train --dataset mbd --model maven --run DIR`.

Generates the dataset with the ground-truth generator when `--data` is missing or empty, trains
(one jitted step: value_and_grad of the batch-mean of a vmapped per-scene loss, taken
`train.microbatch` scenes at a time, Adam with an exponential decay lr_init -> lr_final over the
run, donated state), checkpoints, then evaluates on the test split and draws the pictures. Data
parallel over all devices: the batch axis is sharded over a 1-D device mesh, the state
replicated; XLA inserts the gradient all-reduce.

Several processes (machines) train one run with `jax.distributed` when asked (`--distributed`,
`--coordinator`, `--num-processes`, `--process-id`; `init_distributed`): the mesh spans every
process's devices, each process builds only its rows of the global batch, every process saves
the (orbax) checkpoints together and validates on its own copy of the state, and process 0 alone
writes the run's other files (config.json, run.json, the log) and holds its lock. The test-split
evaluation is then a single-process step of its own (`python -m experiments.evaluate`).

Before the first step the normalisers are warmed up on `train.norm_warmup` batches (as in
MeshGraphNets, which accumulates statistics before updating parameters) and then kept fixed.
Everything a step uses is a pure function of (seed, step), so `--resume` reproduces an
uninterrupted run exactly. `--resume --steps N` continues a run to a new total N (at least the
checkpoint's step): the learning rate then decays exponentially from its value at the resumed
step to lr_final at step N, and the config records the change (`train.steps_changes`), so a
later resume rebuilds the same schedule (`factory.lr_schedule`; docs/training.md).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import optax
import tqdm

from data_tools.families import UNITS
from experiments import evaluate, rollouts
from experiments import input_pipeline as ip
from experiments.checkpoint import Checkpointer, CheckpointError, ConfigMismatch
from experiments.configs import (
    DEFAULTS,
    apply_overrides,
    check_name,
    dataset_family,
    get_config,
    known,
)
from experiments.factory import (
    TrainState,
    ema_update,
    eval_params,
    init_state,
    lr_schedule,
    make_optimizer,
    make_simulator,
    resumed_steps_changes,
    run_keys,
)
from experiments.layout import (
    CHECKPOINT_DIR,
    CONFIG_NAME,
    LOG_NAME,
    RUN_NAME,
    JsonlLog,
    RunError,
    default_data_dir,
    default_run_dir,
    lock_run,
    read_log,
)
from experiments.processes import process0, sync_processes
from maven_jax.cache import enable_compilation_cache
from maven_jax.data import META_NAME, Dataset, DatasetError, atomic_write
from maven_jax.simulator import DataSpec, Simulator
from maven_jax.xla import jit

POSITIVE_TRAIN_KEYS = ("steps", "batch_size", "log_every", "checkpoint_every", "keep")
WARMUP_STREAM, TRAIN_STREAM, VALID_STREAM = 1, 0, 2


def _scene_losses(sim: Simulator, params, norm, chunk):
    """Per-scene losses and aux of a (scenes, samples, noise keys) chunk, vmapped over scenes."""
    return jax.vmap(lambda scene, sample, key: sim.loss({"params": params, "norm": norm}, scene,
                                                        sample, key))(*chunk)


def _batch_loss(sim: Simulator, params, norm, batch: ip.Batch, rng):
    """Mean over the batch of the per-scene loss (vmapped), and the batch-mean aux scalars."""
    keys = jax.random.split(rng, batch.sample.world_pos.shape[0])
    losses, aux = _scene_losses(sim, params, norm, (batch.scene, batch.sample, keys))
    return jnp.mean(losses), jax.tree_util.tree_map(jnp.mean, aux)


def microbatched_value_and_grad(fn, params, batch, microbatch: int = 0):
    """((value, aux), gradient) of `fn(params, batch) -> (value, aux)`, where `value` is a sum
    over the leading (scene) axis of `batch` and `aux` has that axis first, taken `microbatch`
    scenes at a time.

    0 (or the batch size) differentiates the whole batch at once; otherwise `microbatch` must
    divide the batch, and a `lax.scan` over B / microbatch chunks sums the chunks' values and
    gradients and concatenates their aux: the same result up to float round-off, with one
    chunk's activations live at a time instead of the whole batch's, which on a CPU keeps the
    reverse pass in cache (docs/perf_findings.md). Chunk j holds scenes j, j + B/m, ...: with
    the batch axis sharded over devices in contiguous blocks, every chunk still spans them all."""
    size = jax.tree_util.tree_leaves(batch)[0].shape[0]
    grad_fn = jax.value_and_grad(fn, has_aux=True)
    if not microbatch or microbatch == size:
        return grad_fn(params, batch)
    if size % microbatch:
        raise ValueError(f"train.microbatch {microbatch} does not divide the batch of {size}")
    count = size // microbatch
    chunks = jax.tree_util.tree_map(
        lambda x: jnp.swapaxes(x.reshape(microbatch, count, *x.shape[1:]), 0, 1), batch)

    def body(total, chunk):
        (value, aux), grads = grad_fn(params, chunk)
        return jax.tree_util.tree_map(jnp.add, total, (value, grads)), aux

    first = jax.tree_util.tree_map(lambda x: x[0], chunks)
    zeros = jax.tree_util.tree_map(jnp.zeros_like, (jax.eval_shape(fn, params, first)[0], params))
    (value, grads), aux = jax.lax.scan(body, zeros, chunks)
    # aux [count, microbatch, ...] back to the batch's scene order
    aux = jax.tree_util.tree_map(lambda x: jnp.swapaxes(x, 0, 1).reshape(size, *x.shape[2:]),
                                 aux)
    return (value, aux), grads


def _batch_value_and_grad(sim: Simulator, params, norm, batch: ip.Batch, rng,
                          microbatch: int = 0):
    """((loss, aux), gradient) of `_batch_loss` (the same per-scene noise keys), taken
    `microbatch` scenes at a time (`microbatched_value_and_grad`)."""
    size = batch.sample.world_pos.shape[0]
    keys = jax.random.split(rng, size)

    def summed(p, chunk):
        losses, aux = _scene_losses(sim, p, norm, chunk)
        return jnp.sum(losses), aux

    (loss, aux), grads = microbatched_value_and_grad(
        summed, params, (batch.scene, batch.sample, keys), microbatch)
    mean = lambda x: x / size
    return ((mean(loss), jax.tree_util.tree_map(jnp.mean, aux)),
            jax.tree_util.tree_map(mean, grads))


def make_train_step(sim: Simulator, tx: optax.GradientTransformation, ema_decay: float = 0.0,
                    microbatch: int = 0):
    """Jitted (state, batch) -> (state, metrics); the input state's buffers are donated. The
    gradient is taken `microbatch` scenes at a time (`_batch_value_and_grad`); the parameters'
    moving average (`ema_decay`) follows each update when the state keeps one."""

    def step(state: TrainState, batch: ip.Batch):
        rng = jax.random.fold_in(state.rng, state.step)
        (loss, aux), grads = _batch_value_and_grad(sim, state.params, state.norm, batch, rng,
                                                   microbatch)
        updates, opt_state = tx.update(grads, state.opt_state, state.params)
        params = optax.apply_updates(state.params, updates)
        metrics = {"loss": loss, "grad_norm": optax.global_norm(grads), "aux": aux}
        state = ema_update(state.replace(params=params, opt_state=opt_state), ema_decay)
        return state.replace(step=state.step + 1), metrics

    return jit(step, donate_argnums=0)


def make_warmup_step(sim: Simulator):
    """Jitted (norm, batch, rng) -> norm: accumulate normaliser statistics over a batch."""

    def warm(norm, batch: ip.Batch, rng):
        keys = jax.random.split(rng, batch.sample.world_pos.shape[0])
        body = lambda n, x: (sim.update_normalizers(n, *x), None)
        return jax.lax.scan(body, norm, (batch.scene, batch.sample, keys))[0]

    return jit(warm)


def make_valid_loss(sim: Simulator):
    """Jitted (state, batch) -> mean one-step loss; `sim` should have noise_std = 0."""
    return jit(lambda state, batch: _batch_loss(sim, eval_params(state), state.norm, batch,
                                                jax.random.PRNGKey(0))[0])


def _scalars(metrics: dict) -> dict:
    """Flat {name: float} of the step metrics (scalar aux leaves only)."""
    out = {"loss": float(metrics["loss"]), "grad_norm": float(metrics["grad_norm"])}
    aux = metrics["aux"]
    if isinstance(aux, dict):
        out.update({f"aux/{k}": float(v) for k, v in aux.items() if np.ndim(v) == 0})
    return out


def ensure_dataset(config: ml_collections.ConfigDict, data_dir: Path) -> None:
    """Generate the config's dataset into `data_dir` with the ground-truth generator if absent:
    only into a missing or empty folder, or one the generator started (else DatasetError).
    The generator is imported here, so that training on existing data never loads the solver."""
    if (data_dir / META_NAME).exists():
        return
    from data_tools.generate import check_out_folder, generate

    check_out_folder(data_dir)

    g = config.generate
    print(f"no dataset at {data_dir}: generating {config.dataset} ({g.preset} preset, "
          f"{g.train}/{g.valid}/{g.test} trajectories, {g.workers} workers)", flush=True)
    generate(config.dataset, str(data_dir), g.train, g.valid, g.test, g.seed, g.workers, g.preset)


def check_data(config: ml_collections.ConfigDict, run_dir: Path, data_dir: Path,
               resuming: bool, other_data: bool = False) -> str:
    """Refuse a dataset whose meta.json name or length unit contradicts the dataset config, or
    (on resume, unless `other_data`) one other than the run was trained on. Returns the
    dataset's identity (`Dataset.fingerprint`)."""
    ds = Dataset(data_dir)
    meta_path = data_dir / META_NAME
    name, length = ds.meta["name"], ds.meta["units"].get("length")
    family = dataset_family(ds.meta)
    if family in UNITS and family != config.dataset:
        raise DatasetError(f"{meta_path}: dataset '{name}' is {family} data, not "
                           f"{config.dataset}; pass --dataset {family}")
    want = UNITS[config.dataset]["length"]
    if length not in (None, "unknown", want):
        raise DatasetError(f"{meta_path}: units length {length!r}, but --dataset "
                           f"{config.dataset} has its radii and noise in {want!r}")
    identity = ds.fingerprint()
    if not resuming or other_data:
        return identity
    try:
        before = json.loads((run_dir / RUN_NAME).read_text())
        old_path, old_id = Path(before["data"]), before.get("data_fingerprint")
    except (OSError, ValueError, TypeError, KeyError) as e:
        raise RunError(f"{run_dir / RUN_NAME}: unreadable ({e}), so the dataset of this run "
                       f"is unknown; pass --other-data to resume on {data_dir}") from None
    same = identity == old_id if old_id else old_path == data_dir.absolute()
    if not same:
        raise RunError(f"{run_dir} was trained on {old_path}; {data_dir} holds another dataset "
                       f"(its fingerprint differs); pass --other-data to resume on it anyway")
    if old_path != data_dir.absolute():
        print(f"note: the dataset moved from {old_path} to {data_dir} (same fingerprint)",
              flush=True)
    return identity


def check_finite(scalars: dict, step: int, ckpt: Checkpointer) -> None:
    """Stop (RunError) when the loss or gradient norm is NaN/inf, naming what was kept."""
    bad = [f"{k} {scalars[k]}" for k in ("loss", "grad_norm") if not math.isfinite(scalars[k])]
    if bad:
        last = ckpt.latest_step()
        kept = ("no checkpoint was saved" if last is None else
                f"the last good checkpoint is {ckpt.directory / str(last)}")
        raise RunError(f"{ckpt.directory.parent}: step {step}: {', '.join(bad)}: training "
                       f"stopped; {kept}")


@dataclasses.dataclass
class Trainer:
    """The pieces of one run, built from its config and dataset."""

    config: ml_collections.ConfigDict
    spec: DataSpec
    sim: Simulator
    tx: optax.GradientTransformation
    sampler: ip.BatchSampler
    valid: list
    valid_episodes: list  # validation trajectories rolled out to choose checkpoints
    sharding: jax.sharding.NamedSharding  # the global batch over every process's devices
    rows: np.ndarray  # the rows of each global batch this process builds (`ip.process_rows`)

    @classmethod
    def build(cls, config, data_dir: Path, devices=None, progress: bool = True) -> Trainer:
        ds = Dataset(data_dir)
        spec = ip.data_spec(config, ds.fields)
        sim = make_simulator(config, spec)
        load = lambda split, cap: ip.run_episodes(config, ds.split(split), spec,
                                                  sim.model.hierarchy, progress=progress,
                                                  capacity=cap)  # whole: see docs/design.md
        t = config.train
        train_eps = load("train", config.data.contact_capacity)
        valid_eps = load("valid", config.data.contact_capacity)
        if not config.data.contact_capacity:  # every training and validation frame fits
            config.data.contact_capacity = ip.fit_capacity(train_eps + valid_eps, sim,
                                                           progress=progress)
            train_eps = ip.with_capacity(train_eps, config.data.contact_capacity)
            valid_eps = ip.with_capacity(valid_eps, config.data.contact_capacity)
        sampler = ip.BatchSampler(train_eps, t.batch_size, t.seed, t.pushforward)
        valid_sampler = ip.BatchSampler(valid_eps, t.batch_size, t.seed)
        valid = [valid_sampler.batch(k, VALID_STREAM) for k in range(t.valid_batches)]
        valid_eps = valid_eps[:t.valid_rollouts] if t.valid_rollouts else valid_eps
        sharding = ip.batch_sharding(devices)
        n = sharding.mesh.size
        if t.batch_size % n:
            raise ValueError(f"train.batch_size {t.batch_size} is not divisible by the {n} "
                             f"devices of the data-parallel mesh")
        return cls(config, spec, sim, make_optimizer(config), sampler, valid, valid_eps, sharding,
                   ip.process_rows(sharding, t.batch_size))

    def local_batch(self, step: int, stream: int = TRAIN_STREAM) -> ip.Batch:
        """This process's rows of batch `step` of `stream`, on the host."""
        return self.sampler.batch(step, stream, self.rows)

    def place(self, local: ip.Batch) -> ip.Batch:
        """The global batch from every process's `local_batch`."""
        return ip.place(local, self.sharding)

    def start_state(self) -> TrainState:
        """Step 0 of the run (fresh parameters), replicated over the data-parallel mesh."""
        t = self.config.train
        state = init_state(self.sim, self.tx, self.sampler.batch(0), t.seed, t.ema_decay > 0)
        return ip.place(state, ip.replicated(self.sharding))

    def warm_up(self, state: TrainState, progress: bool = True) -> TrainState:
        """Accumulate normaliser statistics on `train.norm_warmup` batches of their own stream."""
        warm = make_warmup_step(self.sim)
        norm = state.norm
        key = run_keys(self.config.train.seed)[1]
        for k in tqdm.trange(self.config.train.norm_warmup, desc="normaliser warm-up",
                             disable=not progress, leave=False):
            batch = self.place(self.local_batch(k, WARMUP_STREAM))
            norm = warm(norm, batch, jax.random.fold_in(key, k))
        return state.replace(norm=norm)


def train(config: ml_collections.ConfigDict, run_dir: str | Path, data_dir: str | Path,
          resume: bool = False, progress: bool = True, devices=None,
          other_data: bool = False, keep_steps: bool = False) -> TrainState:
    """Train one run into `run_dir` (checkpoints, log, config); return the final state.
    `run_dir` is locked meanwhile; `other_data` lets a resume use another dataset folder. A
    resume trains to `train.steps`, or with `keep_steps` to the resumed checkpoint's total.
    In a multi-process run every process calls this with the same arguments."""
    run_dir, data_dir = Path(run_dir), Path(data_dir)
    primary = jax.process_index() == 0  # writes the side files, holds the lock, reports
    say = print if primary else lambda *a, **k: None
    progress = progress and primary
    if run_dir.exists() and not run_dir.is_dir():
        raise RunError(f"{run_dir}: exists and is not a folder; choose another --run")
    run_dir.mkdir(parents=True, exist_ok=True)
    lock = lock_run(run_dir) if primary else None  # held until the end or the process ends
    t = config.train
    ckpt = Checkpointer(run_dir / CHECKPOINT_DIR, config.to_dict(), keep=t.keep)
    latest = ckpt.latest_step()
    if latest is not None and not resume:  # before any data is generated, loaded or searched
        raise SystemExit(f"{run_dir} already has checkpoints (last step {latest}); pass --resume "
                         f"to continue it or choose another --run")
    if latest is not None and not keep_steps and t.steps < latest:
        raise RunError(f"{ckpt.directory / str(latest)}: the run is at step {latest}, past "
                       f"train.steps {t.steps} (--steps); pass --steps {latest} or more")
    sync_processes("run folder checked")  # connected now, before process 0 may generate data
    if primary:
        ensure_dataset(config, data_dir)
    sync_processes("dataset ready")
    data_id = check_data(config, run_dir, data_dir, latest is not None, other_data)
    trainer = Trainer.build(config, data_dir, devices, progress)  # fills data.contact_capacity
    ckpt.config = config.to_dict()  # what checkpoints store and resumes compare, now complete
    state = trainer.start_state()
    if latest is not None:  # newest intact checkpoint, before config.json / run.json change
        latest, state, saved = ckpt.restore_latest(state, say=lambda m: say(m, file=sys.stderr))
        before = saved["train"]["steps"]
        if keep_steps:
            t.steps = before
        t.steps_changes = resumed_steps_changes(saved, latest, t.steps)
        ckpt.config = config.to_dict()  # later checkpoints record the schedule trained on
        trainer.tx = make_optimizer(config)  # the same optimiser state, the resumed schedule
        change = "" if t.steps == before else (
            f"; train.steps {before} -> {t.steps}: the learning rate decays from "
            f"{float(lr_schedule(config)(latest)):.3g} to lr_final {t.lr_final:g} at step "
            f"{t.steps}")
        say(f"resumed {run_dir} from step {latest}{change}", flush=True)
    else:
        state = trainer.warm_up(state, progress)
    if primary:
        atomic_write(run_dir / CONFIG_NAME, config.to_json(indent=2) + "\n")
        run_info = {"data": str(data_dir.absolute()), "data_fingerprint": data_id,
                    "command": sys.argv, "devices": trainer.sharding.mesh.size,
                    "processes": jax.process_count()}
        atomic_write(run_dir / RUN_NAME, json.dumps(run_info, indent=2) + "\n")
    start = int(state.step)
    log = JsonlLog(run_dir / LOG_NAME, keep_until=start if latest is not None else None,
                   writer=primary)
    step_fn = make_train_step(trainer.sim, trainer.tx, t.ema_decay, t.microbatch)
    valid_sim = make_simulator(config, dataclasses.replace(trainer.spec, noise_std=0.0))
    valid_fn = make_valid_loss(valid_sim)
    mesh = ip.local_sharding(trainer.sharding)  # validation: each process alone, same result
    valid_batches = [jax.device_put(b, mesh) for b in trainer.valid]
    valid_rollout = rollouts.batched_rollout(valid_sim)
    model_free = rollouts.model_free_errors(trainer.valid_episodes, trainer.spec.fields)
    reference = rollouts.best_model_free(model_free)
    valid_model_free = {}  # logged beside each validation: "valid_rollout[_50]_<predictor>"
    for name, per_traj in model_free.items():
        err = rollouts.position_errors(per_traj)
        valid_model_free.update({f"valid_rollout_{name}": err["rmse_all"],
                                 f"valid_rollout_50_{name}": err["rmse_50"]})
    lr = lr_schedule(config)

    def validate(state: TrainState, done: int, train_s: float) -> None:
        """One-step loss and rollout error on the validation split; the checkpoint is kept by
        the rollout error on both horizons relative to the better model-free predictor
        (`rollouts.selection_score`; one-step loss does not rank rollouts). Every process
        computes it on its own replica of the state; all of them save the checkpoint."""
        mine = ip.local_replica(state, mesh)
        valid_loss = float(np.mean([valid_fn(mine, b) for b in valid_batches]))
        variables = {"params": eval_params(mine), "norm": mine.norm}
        eps = trainer.valid_episodes
        err = rollouts.position_errors(rollouts.model_errors(
            eps, rollouts.run_rollouts(valid_sim, variables, eps, valid_rollout),
            trainer.spec.fields))
        score = rollouts.selection_score(err, reference)
        log.write(step=done, valid_loss=valid_loss, valid_rollout=err["rmse_all"],
                  valid_rollout_50=err["rmse_50"], valid_score=score, **valid_model_free,
                  train_s=train_s)
        ckpt.save(done, state, score)

    budget_s = 60.0 * t.minutes if t.minutes else float("inf")
    train_s = previous_train_seconds(read_log(log.path), start) if latest is not None else 0.0
    mark, last_step, last_log_s = time.perf_counter(), start, train_s
    prefetch = ip.Prefetcher(trainer.local_batch, start, t.steps, t.prefetch, trainer.place)
    bar = tqdm.tqdm(total=t.steps, initial=start, desc="train", disable=not progress)
    with prefetch as batches, bar:
        for step, batch in batches:
            state, metrics = step_fn(state, batch)
            done = step + 1
            out_of_time = bool(t.minutes) and process0(train_s + time.perf_counter() - mark
                                                       >= budget_s)
            if done % t.log_every == 0 or done == t.steps or out_of_time:
                scalars = _scalars(jax.device_get(metrics))
                check_finite(scalars, done, ckpt)
                now = time.perf_counter()
                train_s, mark = train_s + now - mark, now
                rate = (done - last_step) / max(train_s - last_log_s, 1e-9)
                last_step, last_log_s = done, train_s
                log.write(step=done, lr=float(lr(step)), steps_per_s=rate, train_s=train_s,
                          **scalars)
                bar.set_postfix(loss=f"{scalars['loss']:.4g}", steps_per_s=f"{rate:.2f}")
            if done % t.checkpoint_every == 0 or done == t.steps or out_of_time:
                train_s += time.perf_counter() - mark
                validate(state, done, train_s)
                mark = time.perf_counter()  # validation time is not training time
            bar.update(1)
            if out_of_time:
                say(f"stopped at step {done}: the {t.minutes:g}-minute training budget is "
                    f"spent", flush=True)
                break
    log.close()
    if start == t.steps and latest is None:
        validate(state, t.steps, train_s)
    ckpt.close()
    if lock is not None:
        lock.close()
    return state


def init_distributed(args: argparse.Namespace) -> bool:
    """`jax.distributed.initialize` when asked (--distributed, --coordinator, --num-processes or
    --process-id): the flags given, and for those not given what JAX itself reads (a Slurm or
    Open MPI job, JAX_COORDINATOR_ADDRESS, JAX_COORDINATOR_PORT, JAX_LOCAL_DEVICE_IDS; see
    docs/distributed.md). Before anything touches a device; nothing when not asked. True if done."""
    asked = (args.distributed or args.coordinator is not None or args.num_processes is not None
             or args.process_id is not None)
    if asked:
        jax.distributed.initialize(coordinator_address=args.coordinator,
                                   num_processes=args.num_processes, process_id=args.process_id)
    return asked


def previous_train_seconds(entries: list[dict], step: int) -> float:
    """Training seconds spent up to `step` by earlier processes of a resumed run (from its log)."""
    return max((e["train_s"] for e in entries if "train_s" in e and e["step"] <= step),
               default=0.0)


def parse_args(argv=None) -> tuple[argparse.Namespace, ml_collections.ConfigDict]:
    """CLI -> (args, config). Unknown `--config.KEY=VALUE` arguments are config overrides."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    for kind in ("dataset", "model", "preset"):
        p.add_argument(f"--{kind}", default=DEFAULTS[kind],
                       help=f"one of {', '.join(known(kind))} (default {DEFAULTS[kind]})")
    p.add_argument("--steps", type=int, default=None,
                   help="training steps (train.steps; default: the preset's); with --resume the "
                        "run's new total, at least its checkpoint's step (not given: the run's "
                        "own total)")
    p.add_argument("--minutes", type=float, default=None,
                   help="wall-clock training budget in minutes (train.minutes; validation and "
                        "compilation not counted): training stops at the first of --steps and "
                        "--minutes, and the learning-rate schedule still spans --steps")
    p.add_argument("--run", default=None, help="run folder (default runs/DATASET-MODEL)")
    p.add_argument("--data", default=None, help="dataset folder (default data/DATASET); "
                                                "generated when missing or empty")
    p.add_argument("--resume", action="store_true",
                   help="continue from the last checkpoint; with a new --steps to that total, the "
                        "learning rate decaying from its value there to lr_final at the new total")
    p.add_argument("--other-data", action="store_true",
                   help="let --resume continue on a dataset other than the run's")
    p.add_argument("--no-eval", action="store_true",
                   help="skip evaluation and pictures (always skipped on several processes)")
    p.add_argument("--data-only", action="store_true",
                   help="generate the dataset when missing (as training would), then stop "
                        "(one process: the flags for several are not used)")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    d = p.add_argument_group(
        "several processes (jax.distributed; docs/distributed.md)",
        "Every process runs the same command; process 0 writes the run's files; evaluate "
        "afterwards in one process (experiments.evaluate). "
        "A flag not given is taken from the environment as JAX reads it: a Slurm job step "
        "(SLURM_JOB_ID, SLURM_STEP_NODELIST, SLURM_NTASKS, SLURM_PROCID, SLURM_LOCALID), an "
        "Open MPI job (OMPI_MCA_orte_hnp_uri, OMPI_COMM_WORLD_SIZE, OMPI_COMM_WORLD_RANK, "
        "OMPI_COMM_WORLD_LOCAL_RANK), JAX_COORDINATOR_ADDRESS, JAX_COORDINATOR_PORT, "
        "JAX_LOCAL_DEVICE_IDS.")
    d.add_argument("--distributed", action="store_true",
                   help="train with jax.distributed even when none of the flags below is given "
                        "(all from the environment, e.g. under srun)")
    d.add_argument("--coordinator", metavar="HOST:PORT", default=None,
                   help="process 0's address and a free port on it, the same for every process")
    d.add_argument("--num-processes", metavar="N", type=int, default=None,
                   help="number of processes")
    d.add_argument("--process-id", metavar="I", type=int, default=None,
                   help="this process, 0 .. N-1")
    args, rest = p.parse_known_args(argv)
    if args.num_processes is not None and args.num_processes < 1:
        p.error(f"--num-processes must be at least 1, got {args.num_processes}")
    n, i = args.num_processes, args.process_id
    if i is not None and (i < 0 or (n is not None and i >= n)):
        p.error(f"--process-id must be in 0 .. N-1 (--num-processes N), got {i}")
    bad = [a for a in rest if not a.startswith("--config.")]
    if bad:
        p.error(f"unrecognised arguments: {' '.join(bad)}")
    try:
        check_name("dataset", args.dataset)
        check_name("model", args.model)
        config = get_config(args.dataset, args.model, args.preset)
        apply_overrides(config, [a[len("--config."):] for a in rest])
    except (ValueError, TypeError) as e:
        p.error(str(e))
    if args.steps is not None:
        config.train.steps = args.steps
    if args.minutes is not None:
        config.train.minutes = args.minutes
    args.keep_steps = args.steps is None and not any(
        a.startswith("--config.train.steps=") for a in rest)
    if config.train.steps_changes:
        p.error("train.steps_changes is the record --resume keeps of changes of --steps; it is "
                "not set by hand")
    for key in POSITIVE_TRAIN_KEYS:
        if not config.train[key] >= 1:
            p.error(f"train.{key} must be at least 1, got {config.train[key]}")
    if not 0.0 <= config.train.ema_decay < 1.0:
        p.error(f"train.ema_decay must be in [0, 1), got {config.train.ema_decay}")
    if config.train.microbatch < 0 or (config.train.microbatch
                                       and config.train.batch_size % config.train.microbatch):
        p.error(f"train.microbatch must be 0 or divide train.batch_size "
                f"({config.train.batch_size}), got {config.train.microbatch}")
    args.run = Path(args.run or default_run_dir(args.dataset, args.model))
    args.data = Path(args.data or default_data_dir(args.dataset))
    return args, config


def main(argv=None) -> None:
    args, config = parse_args(argv)
    enable_compilation_cache()
    if args.data_only:
        try:
            ensure_dataset(config, args.data)
        except DatasetError as e:
            raise SystemExit(f"error: {e}") from None
        print(f"dataset: {args.data}")
        return
    distributed = init_distributed(args)
    try:
        train(config, args.run, args.data, resume=args.resume, progress=not args.quiet,
              other_data=args.other_data, keep_steps=args.keep_steps)
    except (ConfigMismatch, DatasetError, CheckpointError, RunError) as e:
        raise SystemExit(f"error: {e}") from None
    except OSError as e:  # out of space, permissions: what was written before is kept
        raise SystemExit(f"error: {e.filename or args.run}: {e.strerror}") from None
    if jax.process_index() != 0:
        return
    print(f"checkpoints: {args.run / CHECKPOINT_DIR}\ntraining log: {args.run / LOG_NAME}")
    if args.no_eval:
        return
    if distributed:  # orbax would wait for every process of the job at each restore
        print(f"evaluate it in one process: python -m experiments.evaluate --run {args.run}")
        return
    evaluate.evaluate_run(args.run, progress=not args.quiet)


if __name__ == "__main__":
    main()
