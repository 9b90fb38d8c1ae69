"""Where the network's time goes: its `jax.profiler` trace on a benchmark scene, per fused op.

A trace of MAVEN's (or MGN's) jitted network, summed per fused XLA op.

    python -m experiments.research.profile_network [--model maven] [--scene mbd] [--calls 5]
                                                   [--top 20] [--train B [--microbatch M]]

Prints the ms per call of the `--top` fused ops (with the HLO op they belong to, from the
compiled module's metadata) and the share of the dot fusions (`ynn_fusion`, `dot`) in the sum,
then the `--top` op kinds (an op's name without its numeric suffix) with time, share and count.
Times are thread time: ops of the two cores overlap, so shares are the meaningful figure.
With `--train B` it profiles the network's gradient over a batch of B windows instead of one
forward call, after the median ms of the training step's parts (features and contact search,
the network's forward and gradient, the loss's value and gradient, the whole jitted step).
"""

from __future__ import annotations

import argparse
import collections
import gzip
import json
import re
import tempfile
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import optax

from experiments import factory, train
from experiments import input_pipeline as ip
from experiments.research.benchmark import records, scenes, timing
from maven_jax.xla import jit

_DOT = re.compile(r"^(ynn_fusion|dot)(\.\d+)?$")
_RUNTIME = ("ThunkExecutor", "$", "Pjit", "Slinky", "CommonPjRt", "ParseArguments", "Handle",
            "end: ")


def op_times(fn, args, calls: int) -> collections.Counter:
    """Microseconds per call of every traced XLA op of `fn(*args)` (after one warm-up call)."""
    jax.block_until_ready(fn(*args))
    with tempfile.TemporaryDirectory() as d:
        jax.profiler.start_trace(d, create_perfetto_trace=True)
        for _ in range(calls):
            jax.block_until_ready(fn(*args))
        jax.profiler.stop_trace()
        trace = json.load(gzip.open(next(Path(d).rglob("*.trace.json.gz"))))
    events = trace["traceEvents"] if isinstance(trace, dict) else trace
    total = collections.Counter()
    for e in events:
        if e.get("ph") == "X" and not e["name"].startswith(_RUNTIME):
            total[e["name"]] += e.get("dur", 0) / calls
    return total


def by_kind(total: collections.Counter) -> tuple[collections.Counter, collections.Counter]:
    """(microseconds, op count) per op kind: an op's name without its numeric suffix
    (`ynn_fusion.380` and `ynn_fusion` are both `ynn_fusion`)."""
    us, count = collections.Counter(), collections.Counter()
    for op, t in total.items():
        kind = re.sub(r"[._]?\d+$", "", op)
        us[kind] += t
        count[kind] += 1
    return us, count


def op_sources(hlo_text: str) -> dict[str, str]:
    """Fused op name -> its output type and the jax op path in its metadata
    (e.g. `f32[1536,96] processor/facet_update/in_0/dot_general`)."""
    out = {}
    for m in re.finditer(r"%([\w.\-]+) = (\S+?)(?:\{[\d,]*\})? [^\n]*?op_name=\"([^\"]+)\"",
                         hlo_text):
        out[m.group(1)] = f"{m.group(2)} {m.group(3).split('closed_call/')[-1]}"
    return out


def train_parts(sim, variables: dict, ep: ip.Episode, batch_size: int, repeats: int,
                microbatch: int = 0):
    """({part: median ms}, the network's jitted gradient, its args) of the training step on
    `batch_size` windows of `ep`, gradients taken `microbatch` windows at a time as the training
    step takes them (`train.microbatched_value_and_grad`): where a step's time goes, each part
    jitted alone."""
    windows = np.array([[0, 1 + t % (ep.num_frames - 2)] for t in range(batch_size)])
    batch = jax.device_put(ip.make_batch([ep], windows))
    rng = jax.random.PRNGKey(0)
    inputs = jit(jax.vmap(lambda scene, s: sim.network_inputs(
        variables, scene, s.world_pos[0], s.world_pos[1], s.world_pos[2], s.fields[0])[0]))
    x = inputs(batch.scene, batch.sample)
    forward = lambda p, x: jax.vmap(lambda xi: sim.network.apply({"params": p}, *xi))(x)
    net = jit(forward)
    summed = lambda p, x: (sum(jnp.sum(o) for o in forward(p, x)),
                           jnp.zeros(jax.tree_util.tree_leaves(x)[0].shape[0]))
    net_grad = jit(lambda p, x: train.microbatched_value_and_grad(summed, p, x, microbatch)[1])
    loss = lambda p: train._batch_loss(sim, p, variables["norm"], batch, rng)[0]
    loss_grad = lambda p: train._batch_value_and_grad(sim, p, variables["norm"], batch, rng,
                                                      microbatch)
    tx = optax.adam(1e-4)
    step = train.make_train_step(sim, tx, microbatch=microbatch)
    state = [factory.train_state(tx, jax.tree_util.tree_map(jnp.copy, variables), seed=0)]

    def whole_step():  # the step donates its state: carry the new one
        state[0], metrics = step(state[0], batch)
        return metrics

    params = variables["params"]
    parts = {"features + contact search": (inputs, batch.scene, batch.sample),
             "network forward": (net, params, x), "network gradient": (net_grad, params, x),
             "loss": (jit(loss), params),
             "loss value and gradient": (jit(loss_grad), params),
             "whole training step": (whole_step,)}
    ms = {k: 1e3 * timing.median_time(fn, *a, repeats=repeats) for k, (fn, *a) in parts.items()}
    return ms, net_grad, (params, x)


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--model", default="maven", help="NAME or NAME@LATENTxLAYERS")
    p.add_argument("--scene", default="mbd", choices=tuple(scenes.SCENES))
    p.add_argument("--calls", type=int, default=5)
    p.add_argument("--top", type=int, default=20)
    p.add_argument("--train", type=int, default=0, metavar="B",
                   help="profile the training step's network gradient over B windows")
    p.add_argument("--microbatch", type=int, default=0, metavar="M",
                   help="with --train: gradients M windows at a time (train.microbatch)")
    a = p.parse_args(argv)
    sim = records.simulator(a.model, a.scene)
    ep = scenes.fitted_episode(sim, scenes.SCENES[a.scene]())
    variables = scenes.init_variables(sim, ep)
    if a.train:
        ms, net, args = train_parts(sim, variables, ep, a.train, a.calls, a.microbatch)
        print(f"{a.model} on {a.scene}, training step at batch {a.train}, microbatch "
              f"{a.microbatch} (median of {a.calls}):")
        for part, t in ms.items():
            print(f"{t:8.1f} ms  {part}")
    else:
        args = (variables["params"], timing.network_inputs(sim, variables, ep))
        net = jit(lambda params, x: sim.network.apply({"params": params}, *x))
    total = op_times(net, args, a.calls)
    sources = op_sources(net.lower(*args).compile().as_text())
    dots = sum(us for op, us in total.items() if _DOT.match(op))
    print(f"{a.model} on {a.scene}: {sum(total.values()) / 1e3:.1f} ms of op (thread) time per "
          f"call, {100 * dots / sum(total.values()):.0f} % in dot fusions")
    for op, us in total.most_common(a.top):
        print(f"{us / 1e3:8.2f} ms  {op:<32} {sources.get(op, '')[:80]}")
    kinds, count = by_kind(total)
    print(f"by op kind ({len(total)} ops):")
    for kind, us in kinds.most_common(a.top):
        print(f"{us / 1e3:8.1f} ms  {100 * us / sum(total.values()):4.0f} %  {count[kind]:5d} ops  "
              f"{kind}")


if __name__ == "__main__":
    main()
