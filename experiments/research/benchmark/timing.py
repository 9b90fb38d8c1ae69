"""Timing and counting on this machine: compile with XLA's FLOPs and memory, synchronised
medians, the dense-matmul probe, a step's FLOPs, a step split into its parts (the device's name
is the pipeline's `experiments.device`)."""

from __future__ import annotations

import statistics
import time
from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp

from experiments import input_pipeline as ip
from experiments import rollouts
from maven_jax.simulator import Simulator
from maven_jax.xla import jit

# Dense-matmul probe shapes (m, k, n): MAVEN's layer shapes and the large square compute limit.
MATMUL_SHAPES = {"layer_4096x384x96": (4096, 384, 96), "layer_2000x192x96": (2000, 192, 96),
                 "square_8192x1024x1024": (8192, 1024, 1024)}
LIMIT_PROBE = "square_8192x1024x1024"


class Compiled(NamedTuple):
    """A lowered + compiled function with what XLA says about it."""

    fn: Callable
    compile_s: float
    flops: float
    peak_mem_mb: float


def compile_fn(fn: Callable, *args, donate_argnums=()) -> Compiled:
    """jit + lower + compile `fn` for `args`; wall time, XLA FLOPs and peak memory."""
    t0 = time.perf_counter()
    compiled = jit(fn, donate_argnums=donate_argnums).lower(*args).compile()
    compile_s = time.perf_counter() - t0
    cost = compiled.cost_analysis()
    cost = cost[0] if isinstance(cost, list | tuple) else cost
    mem = compiled.memory_analysis()
    peak = (mem.argument_size_in_bytes + mem.output_size_in_bytes + mem.temp_size_in_bytes
            - mem.alias_size_in_bytes) if mem is not None else float("nan")
    return Compiled(compiled, compile_s, float(cost.get("flops", float("nan"))), peak / 2**20)


def median_time(fn: Callable, *args, repeats: int = 5, warmup: int = 1) -> float:
    """Median wall seconds of fn(*args) over `repeats` runs (after `warmup`), synchronised."""
    for _ in range(warmup):
        jax.block_until_ready(fn(*args))
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def matmul_probe(shape: tuple[int, int, int]) -> Callable[[], float]:
    """A compiled float32 `a @ w` of shape (m, k, n); calling the result times one run and
    returns its GFLOP/s (2mkn / seconds)."""
    m, k, n = shape
    ka, kw = jax.random.split(jax.random.PRNGKey(0))
    a = jax.random.normal(ka, (m, k), jnp.float32)
    w = jax.random.normal(kw, (k, n), jnp.float32)
    c = compile_fn(lambda a, w: a @ w, a, w)
    jax.block_until_ready(c.fn(a, w))

    def rate() -> float:
        t0 = time.perf_counter()
        jax.block_until_ready(c.fn(a, w))
        return 2.0 * m * k * n / (time.perf_counter() - t0) / 1e9

    return rate


def matmul_throughput(shapes: dict[str, tuple[int, int, int]] = MATMUL_SHAPES,
                      repeats: int = 5) -> dict[str, float]:
    """GFLOP/s of a plain jitted float32 `a @ w` per probe shape (m, k, n): median of repeats."""
    out = {}
    for name, shape in shapes.items():
        rate = matmul_probe(shape)
        out[name] = statistics.median(rate() for _ in range(repeats))
    return out


def paired_times(fn: Callable, args, probe: Callable[[], float],
                 repeats: int) -> tuple[list[float], list[float]]:
    """Wall seconds of `repeats` synchronised calls fn(*args) (after one warm-up), each right
    after one `probe()`: (call seconds, probe GFLOP/s), pairwise from the same moment."""
    jax.block_until_ready(fn(*args))
    times, rates = [], []
    for _ in range(repeats):
        rates.append(probe())
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - t0)
    return times, rates


def step_flops(sim: Simulator, ep: ip.Episode) -> float:
    """FLOPs of one step, from XLA's cost analysis of the step compiled with its layers unrolled
    (it counts a while-loop body, a layer scan with `scan_unroll=1`, once), on abstract
    parameters: exact for any arrangement of layers (one stack, HCMT's stages, HOOD's levels)."""
    unrolled = Simulator(sim.config._replace(scan_layers=False), sim.spec)
    variables = jax.eval_shape(unrolled.init, jax.random.PRNGKey(0), ep.scene, ip.sample_at(ep, 1))
    return compile_fn(unrolled.step, variables, ep.scene, rollouts.initial_state(ep),
                      ep.world_pos[2]).flops


def network_inputs(sim: Simulator, variables: dict, ep: ip.Episode):
    """The normalised model arguments of the first rollout step (what the network consumes)."""
    state, nxt = rollouts.initial_state(ep), ep.world_pos[2]
    inputs = lambda v, scene, *a: sim.network_inputs(v, scene, *a)[0]
    return jit(inputs)(variables, ep.scene, state.prev_pos, state.pos, nxt, state.fields)


def rollout_inputs(ep: ip.Episode, steps: int):
    """(initial state, scripted positions [steps, V, 3]) of a `steps`-step rollout of `ep`."""
    return (rollouts.initial_state(ep),
            rollouts.scripted_positions(ep._replace(world_pos=ep.world_pos[:steps + 2]), steps))


def split_ms(sim: Simulator, variables: dict, ep: ip.Episode, repeats: int) -> dict[str, float]:
    """ms of the step's parts, each jitted alone on the first step's inputs: geometry, contact
    search, and the network (encoders, the message-passing layers, decoder)."""
    pos = jnp.asarray(ep.world_pos[1])
    out = {}
    for part, fn in (("geometry", sim.model.geometry), ("contact", sim.contacts)):
        if part == "contact" and not sim.capacity(ep.scene):
            out[part] = 0.0
            continue
        c = compile_fn(fn, ep.scene, pos)
        out[part] = 1e3 * median_time(c.fn, ep.scene, pos, repeats=repeats)
    args = network_inputs(sim, variables, ep)
    net = compile_fn(lambda p, a: sim.network.apply({"params": p}, *a), variables["params"], args)
    out["message_passing"] = 1e3 * median_time(net.fn, variables["params"], args,
                                               repeats=repeats)
    return out
