"""Decisions every process of a multi-process run (jax.distributed) must take alike; each is a
no-op in a single process."""

from __future__ import annotations

import jax
import numpy as np
from jax.experimental import multihost_utils


def process0(flag: bool) -> bool:
    """Process 0's `flag` on every process: a decision (stop now) they must all take alike."""
    if jax.process_count() == 1:
        return flag
    return bool(multihost_utils.broadcast_one_to_all(np.bool_(flag)))


def any_process(flag: bool) -> bool:
    """True on every process when `flag` is true on any (a checkpoint one of them cannot read)."""
    if jax.process_count() == 1:
        return flag
    return bool(np.any(multihost_utils.process_allgather(np.bool_(flag))))


def sync_processes(name: str) -> None:
    """Wait until every process of a multi-process run gets here (nothing in a single one)."""
    if jax.process_count() > 1:
        multihost_utils.sync_global_devices(name)
