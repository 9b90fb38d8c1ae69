"""The machine a time was measured on: `device_name`, recorded beside every timing (evaluation,
simulation, the research benchmarks)."""

from __future__ import annotations

import os
import platform

import jax


def device_name() -> str:
    """The accelerator's name, or the CPU model and usable core count on a CPU backend, with
    the number of local devices when there are several (e.g. 'NVIDIA H100 80GB HBM3 (gpu)',
    'CPU Intel(R) Xeon(R) Processor, 2 cores (jax cpu, 2 devices)')."""
    devices = jax.local_devices()
    dev = devices[0]
    if dev.platform != "cpu":
        name = f"{dev.device_kind} ({dev.platform}"
    else:
        model = platform.processor() or platform.machine()
        try:
            with open("/proc/cpuinfo") as f:
                model = next((ln.split(":", 1)[1].strip() for ln in f
                              if ln.startswith("model name")), model)
        except OSError:
            pass
        name = f"CPU {model}, {len(os.sched_getaffinity(0))} cores (jax cpu"
    return name + (f", {len(devices)} devices)" if len(devices) > 1 else ")")
