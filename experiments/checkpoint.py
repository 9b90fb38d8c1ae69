"""Checkpoints of a training run with orbax: state pytree + the run's config, atomic, last K + best.

Each checkpoint `RUN/checkpoints/<step>/` holds `state` (parameters, optimiser state,
normalisers, step, RNG key: any pytree of arrays), `config` (the flattened run config as
JSON) and `checksums` (SHA-256 of every saved array and of the config), and beside them
`files.json` (SHA-256 of every file orbax wrote). orbax writes into a temporary folder and
renames it when complete, so a process killed mid-save leaves the previous checkpoints intact and
the partial one is never listed. Every restore first compares the files with `files.json`, so
damaged bytes never reach orbax's decoders (a flipped bit in compressed data can crash them),
then recomputes the array checksums, and raises `CheckpointError` (one line) on a damaged or
incomplete checkpoint;
`restore_latest` then falls back to the newest intact one. Retention: the last `keep`
checkpoints plus the one with the lowest validation score (the rollout error that `save` is
given, `experiments.rollouts.selection_score`, stored in orbax's metrics as `valid_score`, the
name of the same number in the training log).
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import logging
import re
import sys
import threading
import warnings
from collections.abc import Callable
from pathlib import Path

import jax
import numpy as np
import orbax.checkpoint as ocp

from experiments.configs import ADDED_KEYS, RESUMABLE_KEYS, flatten
from experiments.processes import any_process, sync_processes

VALID_KEY = "valid_score"
# The name checkpoints written before the rename stored their score under (the whole-rollout
# error then, never the one-step validation loss the training log calls `valid_loss`); read so
# that they still rank.
OLD_VALID_KEY = "valid_loss"
FILES_NAME = "files.json"


class ConfigMismatch(ValueError):
    """A checkpoint was made with a different config than the one asked for."""


class CheckpointError(RuntimeError):
    """A checkpoint is missing, damaged or cannot be written; the message names it."""


def _leaf_name(path) -> str:
    """'params.w', 'opt_state.0.mu.b': the same name for a target pytree and orbax metadata."""
    return ".".join(str(getattr(k, "key", getattr(k, "name", getattr(k, "idx", k))))
                    for k in path)


def _host_arrays(tree) -> dict[str, np.ndarray]:
    """{leaf name: host copy} of every array in `tree`."""
    return {_leaf_name(path): np.ascontiguousarray(jax.device_get(leaf))
            for path, leaf in jax.tree_util.tree_flatten_with_path(tree)[0]}


def array_checksums(tree) -> dict[str, str]:
    """{leaf name: SHA-256 of dtype, shape and bytes} of every array in `tree`."""
    out = {}
    for name, a in _host_arrays(tree).items():
        h = hashlib.sha256(f"{a.dtype.str}{a.shape}".encode())
        h.update(a.tobytes())
        out[name] = h.hexdigest()
    return out


def nonfinite_leaves(tree) -> list[str]:
    """Names of the float arrays of `tree` holding NaN or inf."""
    return [name for name, a in _host_arrays(tree).items()
            if a.dtype.kind == "f" and not np.all(np.isfinite(a))]


def _file_checksum(path: Path) -> str:
    h = hashlib.sha256()
    with path.open("rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _json_checksum(value) -> str:
    return hashlib.sha256(json.dumps(value, sort_keys=True).encode()).hexdigest()


def _file_list(sums: dict[str, str]) -> dict:
    """The content of files.json: the files' SHA-256 and one of the list itself, so a damaged
    list is told apart from a damaged file."""
    return {"sha256": sums, "list_sha256": _json_checksum(sums)}


def _first_line(e: BaseException) -> str:
    """A one-line description of an exception raised inside orbax / tensorstore: the OS error
    when there is one ("No space left on device"), else the start of its first line."""
    os_error = re.search(r"([^:\[\]\"]+) \[os_error_code", str(e))
    text = getattr(e, "strerror", None) or (os_error and os_error.group(1).strip())
    return (text or next(iter(str(e).strip().splitlines()), "") or "unreadable")[:200]


@contextlib.contextmanager
def _quiet_orbax():
    """Silence orbax's absl log lines (tracebacks from its writer threads on a failed save):
    the caller reports the failure in one line."""
    logger = logging.getLogger("absl")
    level = logger.level
    logger.setLevel(logging.CRITICAL)
    try:
        yield
    finally:
        logger.setLevel(level)


def _silence_failed_writes() -> None:
    """After a failed save, for the rest of the process: orbax's writer tasks that failed with
    it are never awaited, and asyncio logs each when it is collected, and callbacks into its
    closed event loop raise at exit (hundreds of lines after the one-line error). The process
    is about to stop with that error, so these go nowhere."""
    for name in ("asyncio", "absl"):  # absl: its writer threads log after the save returned
        logging.getLogger(name).setLevel(logging.CRITICAL + 1)
    sys.unraisablehook = lambda *_: None
    threading.excepthook = lambda *_: None
    warnings.filterwarnings("ignore", message="coroutine .* was never awaited")


def config_differences(saved: dict, current: dict, ignore=RESUMABLE_KEYS) -> list[str]:
    """'key: checkpoint X, now Y' for every flattened key that differs (ignoring `ignore`)."""
    a, b = ({**ADDED_KEYS, **flatten(c)} for c in (saved, current))
    skip = lambda k: any(k == p or k.startswith(p + ".") for p in ignore)
    return [f"{k}: checkpoint {a.get(k, '<absent>')!r}, now {b.get(k, '<absent>')!r}"
            for k in sorted(set(a) | set(b)) if not skip(k) and a.get(k) != b.get(k)]


def _best_metric(metrics) -> float:
    """The score a checkpoint is ranked by, under its name now or the one before the rename."""
    return float(metrics[VALID_KEY] if VALID_KEY in metrics else metrics[OLD_VALID_KEY])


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
                    "config": ocp.JsonCheckpointHandler(),
                    "checksums": ocp.JsonCheckpointHandler()}
        self.manager = ocp.CheckpointManager(self.directory, options=options,
                                             item_handlers=handlers)

    def save(self, step: int, state, valid_score: float | None = None) -> None:
        """Save `state` at `step` with its checksums and the validation rollout error it is ranked
        by (lower is better; None: kept only as one of the last `keep`), blocking: the folder
        appears only when complete. A state with NaN/inf or a failed write (e.g. out of space)
        raises CheckpointError in one line, so every checkpoint on disk is finite and complete."""
        bad = nonfinite_leaves(state)
        if bad:
            raise CheckpointError(f"{self.directory / str(step)}: not saved: {len(bad)} arrays "
                                  f"hold NaN/inf (first: {bad[0]})")
        metrics = None if valid_score is None else {VALID_KEY: float(valid_score)}
        sums = {"arrays": array_checksums(state), "config": _json_checksum(self.config)}
        try:
            with _quiet_orbax():
                self.manager.save(step, args=ocp.args.Composite(
                    state=ocp.args.StandardSave(state), config=ocp.args.JsonSave(self.config),
                    checksums=ocp.args.JsonSave(sums)), metrics=metrics, force=True)
                self.manager.wait_until_finished()
        except Exception as e:  # noqa: BLE001 - orbax/tensorstore raise many kinds
            _silence_failed_writes()
            raise CheckpointError(f"{self.directory / str(step)}: cannot save checkpoint "
                                  f"({_first_line(e)}); the earlier checkpoints are intact"
                                  ) from None
        if jax.process_index() == 0:
            self._write_file_list(step)
        sync_processes(f"checkpoint {step} file list written")

    def _write_file_list(self, step: int) -> None:
        """files.json: {path relative to the step folder: SHA-256} of every file orbax wrote,
        written to a temporary name and renamed (a checkpoint without it is one saved before
        it existed, or one whose save was killed in between: verified by its arrays only)."""
        folder = self.directory / str(step)
        sums = {p.relative_to(folder).as_posix(): _file_checksum(p)
                for p in sorted(folder.rglob("*")) if p.is_file()}
        tmp = folder / f".{FILES_NAME}.tmp"
        try:
            tmp.write_text(json.dumps(_file_list(sums), indent=0))
            tmp.replace(folder / FILES_NAME)
        except OSError as e:
            tmp.unlink(missing_ok=True)
            raise CheckpointError(f"{folder / FILES_NAME}: cannot write ({e.strerror}); the "
                                  f"checkpoint is kept, verified by its arrays only") from None

    def latest_step(self) -> int | None:
        return self.manager.latest_step()

    def best_step(self) -> int | None:
        return self.manager.best_step()

    def all_steps(self) -> list[int]:
        return sorted(self.manager.all_steps())

    def _item(self, step: int, name: str, args):
        """Restore one item of checkpoint `step`; CheckpointError if it is missing or damaged."""
        self._folder(step)
        try:
            return self.manager.restore(step, args=ocp.args.Composite(**{name: args}))[name]
        except Exception as e:  # noqa: BLE001 - orbax/tensorstore raise many kinds
            # its unawaited reads would each log a traceback; the one line below says it all
            logging.getLogger("asyncio").setLevel(logging.CRITICAL)
            raise CheckpointError(f"{self.directory / str(step)}: {name} missing or damaged "
                                  f"({_first_line(e)})") from None

    def _folder(self, step: int) -> Path:
        """The folder of checkpoint `step`; CheckpointError naming the steps there are if none."""
        if step not in self.manager.all_steps():
            raise CheckpointError(f"{self.directory}: no checkpoint at step {step}; have "
                                  f"{self.all_steps()}")
        return self.directory / str(step)

    def _verify_files(self, step: int) -> Path:
        """The folder of `step` once every file listed in its files.json has its saved SHA-256
        (nothing to compare for a checkpoint without files.json); CheckpointError naming the
        first missing or differing file."""
        folder = self._folder(step)
        listing = folder / FILES_NAME
        if not listing.exists():
            return folder
        try:
            stored = json.loads(listing.read_text())
            sums = stored["sha256"]
            intact = isinstance(sums, dict) and _file_list(sums) == stored
        except (OSError, ValueError, KeyError, TypeError, AttributeError):
            intact = False
        if not intact:
            raise CheckpointError(f"{listing}: damaged (not the list of files written)")
        for name, want in sorted(sums.items()):
            path = folder / name
            if not path.is_file():
                raise CheckpointError(f"{folder}: {name} missing")
            if _file_checksum(path) != want:
                raise CheckpointError(f"{folder}: {name} damaged (its SHA-256 differs from the "
                                      f"one saved)")
        return folder

    def _checksums(self, step: int) -> dict | None:
        """The stored checksums of `step` (None for a checkpoint saved before they existed,
        i.e. one whose _CHECKPOINT_METADATA lists no checksums item), its files verified."""
        folder = self._verify_files(step)
        if not (folder / "checksums").exists():
            try:
                items = json.loads((folder / "_CHECKPOINT_METADATA").read_text())["item_handlers"]
                legacy = "checksums" not in items
            except (OSError, ValueError, KeyError, TypeError):
                legacy = False
            if legacy:
                return None
            raise CheckpointError(f"{folder}: checksums missing")
        sums = self._item(step, "checksums", ocp.args.JsonRestore())
        if not isinstance(sums, dict) or not isinstance(sums.get("arrays"), dict):
            raise CheckpointError(f"{self.directory / str(step)}: checksums damaged")
        return sums

    def _saved_config(self, step: int, sums: dict | None) -> dict:
        """The config stored with `step`, checked against its checksum in `sums`."""
        config = self._item(step, "config", ocp.args.JsonRestore())
        if not isinstance(config, dict) or (sums and sums.get("config") !=
                                            _json_checksum(config)):
            raise CheckpointError(f"{self.directory / str(step)}: config damaged (checksum "
                                  f"differs)")
        return config

    def _verified(self, step: int, abstract, sums: dict | None):
        """Restore the state of `step` into `abstract` and compare every array's checksum."""
        state = self._item(step, "state", ocp.args.StandardRestore(abstract))
        if sums is not None:
            have = array_checksums(state)
            bad = sorted(k for k in set(have) | set(sums["arrays"])
                         if have.get(k) != sums["arrays"].get(k))
            if bad:
                raise CheckpointError(f"{self.directory / str(step)}: {len(bad)} arrays differ "
                                      f"from their checksums (first: {bad[0]})")
        return state

    def restore(self, step: int, target):
        """Restore the state at `step` into the structure, dtypes and shardings of `target`;
        ConfigMismatch (naming every differing key) for another config, CheckpointError for a
        missing or damaged one. The files are verified and the checksums read once."""
        return self._restore(step, target)[0]

    def _restore(self, step: int, target):
        """(state, the config saved with it) of `restore`."""
        sums = self._checksums(step)
        saved = self._saved_config(step, sums)
        diffs = config_differences(saved, self.config)
        if diffs:
            raise ConfigMismatch(f"checkpoint {self.directory / str(step)} does not match this "
                                 f"run's config: " + "; ".join(diffs))
        abstract = jax.tree_util.tree_map(ocp.utils.to_shape_dtype_struct, target)
        return self._verified(step, abstract, sums), saved

    def restore_latest(self, target, say: Callable[[str], None] = print):
        """(step, state, the config saved with it) of the newest intact checkpoint (the config:
        what a resume continues, e.g. its `train.steps`). Each damaged newer one is moved aside
        to `damaged-<step>` (kept, never listed again) with one line through `say`.
        CheckpointError when none is intact, ConfigMismatch as in `restore`. With several
        processes a checkpoint that any of them cannot read is skipped by all, and process 0
        alone moves it."""
        skipped = []
        for step in reversed(self.all_steps()):
            try:
                (state, saved), error = self._restore(step, target), None
            except CheckpointError as e:
                state, saved, error = None, None, e
            if not any_process(error is not None):
                return step, state, saved
            if jax.process_index() == 0:
                aside = self.directory / f"damaged-{step}"
                k = 0
                while aside.exists():
                    k += 1
                    aside = self.directory / f"damaged-{step}-{k}"
                (self.directory / str(step)).rename(aside)
                why = error or f"{self.directory / str(step)}: damaged on another process"
                say(f"warning: {why}; moved to {aside.name}, trying the previous checkpoint")
            sync_processes(f"checkpoint {step} moved aside")
            self.manager.reload()
            skipped.append(step)
        raise CheckpointError(f"{self.directory}: no intact checkpoint (damaged steps {skipped},"
                              f" moved aside); remove the folder or choose another --run")

    def restore_raw(self, step: int):
        """The saved state at `step` as plain nested containers of arrays on the first local
        device, whatever mesh saved it (no model or target needed: inspection, comparisons),
        verified against its checksums."""
        device = jax.sharding.SingleDeviceSharding(jax.local_devices()[0])
        sums = self._checksums(step)  # the files verified before orbax reads its metadata
        try:
            meta = self.manager.item_metadata(step)["state"]
        except Exception as e:  # noqa: BLE001
            raise CheckpointError(f"{self.directory / str(step)}: state metadata missing or "
                                  f"damaged ({_first_line(e)})") from None
        abstract = jax.tree_util.tree_map(
            lambda m: jax.ShapeDtypeStruct(m.shape, m.dtype, sharding=device), meta)
        return self._verified(step, abstract, sums)

    def close(self) -> None:
        self.manager.close()

    def __enter__(self) -> Checkpointer:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
