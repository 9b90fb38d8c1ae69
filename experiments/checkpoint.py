"""Checkpoints of a training run with orbax: state pytree + the run's config, atomic, last K + best.

Each checkpoint `RUN/checkpoints/<step>/` holds `state` (parameters, optimiser state,
normalisers, step, RNG key: any pytree of arrays) and `config` (the flattened run config as
JSON). orbax writes into a temporary folder and renames it when complete, so a process killed
mid-save leaves the previous checkpoints intact and the partial one is never listed. Retention:
the last `keep` checkpoints plus the one with the lowest validation loss.
"""

from __future__ import annotations

from pathlib import Path

import jax
import orbax.checkpoint as ocp

from experiments.configs import RESUMABLE_KEYS, flatten

VALID_KEY = "valid_loss"


class ConfigMismatch(ValueError):
    """A checkpoint was made with a different config than the one asked for."""


def config_differences(saved: dict, current: dict, ignore=RESUMABLE_KEYS) -> list[str]:
    """'key: checkpoint X, now Y' for every flattened key that differs (ignoring `ignore`)."""
    a, b = flatten(saved), flatten(current)
    skip = lambda k: any(k == p or k.startswith(p + ".") for p in ignore)
    return [f"{k}: checkpoint {a.get(k, '<absent>')!r}, now {b.get(k, '<absent>')!r}"
            for k in sorted(set(a) | set(b)) if not skip(k) and a.get(k) != b.get(k)]


def _best_metric(metrics) -> float:
    return float(metrics[VALID_KEY])


class Checkpointer:
    """orbax CheckpointManager over `directory` for one run config (a dict, e.g. ConfigDict
    `.to_dict()`)."""

    def __init__(self, directory: str | Path, config: dict, keep: int = 3):
        self.directory = Path(directory).absolute()
        self.config = config
        policy = ocp.checkpoint_managers.AnyPreservationPolicy([
            ocp.checkpoint_managers.LatestN(n=keep),
            ocp.checkpoint_managers.BestN(get_metric_fn=_best_metric, reverse=True, n=1,
                                          keep_checkpoints_without_metrics=False),
        ])
        options = ocp.CheckpointManagerOptions(
            preservation_policy=policy, best_fn=_best_metric, best_mode="min",
            enable_async_checkpointing=False, create=True)
        handlers = {"state": ocp.StandardCheckpointHandler(),
                    "config": ocp.JsonCheckpointHandler()}
        self.manager = ocp.CheckpointManager(self.directory, options=options,
                                             item_handlers=handlers)

    def save(self, step: int, state, valid_loss: float | None = None) -> None:
        """Save `state` at `step` (blocking; the folder appears only when complete)."""
        metrics = None if valid_loss is None else {VALID_KEY: float(valid_loss)}
        self.manager.save(step, args=ocp.args.Composite(
            state=ocp.args.StandardSave(state), config=ocp.args.JsonSave(self.config)),
            metrics=metrics, force=True)
        self.manager.wait_until_finished()

    def latest_step(self) -> int | None:
        return self.manager.latest_step()

    def best_step(self) -> int | None:
        return self.manager.best_step()

    def all_steps(self) -> list[int]:
        return sorted(self.manager.all_steps())

    def saved_config(self, step: int) -> dict:
        return self.manager.restore(step, args=ocp.args.Composite(
            config=ocp.args.JsonRestore()))["config"]

    def check_config(self, step: int) -> None:
        """Raise ConfigMismatch naming every differing key between checkpoint and this run."""
        diffs = config_differences(self.saved_config(step), self.config)
        if diffs:
            raise ConfigMismatch(f"checkpoint {self.directory / str(step)} does not match this "
                                 f"run's config: " + "; ".join(diffs))

    def restore(self, step: int, target):
        """Restore the state at `step` into the structure, dtypes and shardings of `target`."""
        self.check_config(step)
        abstract = jax.tree_util.tree_map(ocp.utils.to_shape_dtype_struct, target)
        return self.manager.restore(step, args=ocp.args.Composite(
            state=ocp.args.StandardRestore(abstract)))["state"]

    def restore_raw(self, step: int):
        """The saved state at `step` as plain nested containers of arrays on the first local
        device, whatever mesh saved it (no model or target needed: inspection, comparisons)."""
        device = jax.sharding.SingleDeviceSharding(jax.local_devices()[0])
        meta = self.manager.item_metadata(step)["state"]
        abstract = jax.tree_util.tree_map(
            lambda m: jax.ShapeDtypeStruct(m.shape, m.dtype, sharding=device), meta)
        return self.manager.restore(step, args=ocp.args.Composite(
            state=ocp.args.StandardRestore(abstract)))["state"]

    def close(self) -> None:
        self.manager.close()

    def __enter__(self) -> Checkpointer:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
