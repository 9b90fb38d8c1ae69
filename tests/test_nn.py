"""Shared network pieces against independent numpy references (jitted and not, chex.variants)."""

from __future__ import annotations

import chex
import flax.linen as flax_nn
import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from maven_jax import nn
from maven_jax.data import NodeType


class NNTest(chex.TestCase):
    @chex.variants(with_jit=True, without_jit=True)
    def test_mlp_shapes_and_concat_equivalence(self):
        mlp = nn.MLP(5, 7, 2)
        a, b = jnp.ones((4, 3)), jnp.arange(8.0).reshape(4, 2)
        params = mlp.init(jax.random.PRNGKey(0), a, b)
        out = self.variant(mlp.apply)(params, a, b)
        chex.assert_shape(out, (4, 5))
        chex.assert_type(out, jnp.float32)
        # LayerNorm output: zero mean, unit variance per row
        np.testing.assert_allclose(np.mean(out, -1), 0, atol=1e-5)
        np.testing.assert_allclose(np.var(out, -1), 1, atol=1e-3)
        # the split first layer is a Dense on the concatenation
        p = params["params"]
        x = np.concatenate([a, b], -1)
        w = np.concatenate([p["in_0"]["kernel"], p["in_1"]["kernel"]], 0)
        h = np.maximum(x @ w + p["in_bias"], 0)
        h = np.maximum(h @ p["dense_0"]["kernel"] + p["dense_0"]["bias"], 0)
        h = h @ p["dense_1"]["kernel"] + p["dense_1"]["bias"]
        h = (h - h.mean(-1, keepdims=True)) / np.sqrt(h.var(-1, keepdims=True) + 1e-6)
        np.testing.assert_allclose(out, h * p["norm"]["scale"] + p["norm"]["bias"], atol=1e-4)

    @chex.variants(with_jit=True, without_jit=True)
    def test_segment_sum_and_mean_ignore_masked_rows(self):
        rng = np.random.default_rng(0)
        data = rng.standard_normal((20, 3)).astype(np.float32)
        ids = rng.integers(0, 6, 20)
        mask = rng.uniform(size=20) > 0.4
        ref_sum = np.zeros((6, 3), np.float32)
        np.add.at(ref_sum, ids[mask], data[mask])
        cnt = np.bincount(ids[mask], minlength=6)
        got = self.variant(nn.segment_sum, static_argnums=2)(data, ids, 6, mask)
        np.testing.assert_allclose(got, ref_sum, atol=1e-6)
        mean = self.variant(nn.segment_mean, static_argnums=2)(data, ids, 6, mask)
        np.testing.assert_allclose(mean, ref_sum / np.maximum(cnt, 1)[:, None], atol=1e-6)
        # garbage in masked rows changes nothing
        noisy = np.where(mask[:, None], data, 1e6)
        np.testing.assert_allclose(nn.segment_sum(noisy, ids, 6, mask), ref_sum, atol=1e-6)

    @chex.variants(with_jit=True, without_jit=True)
    def test_masked_softmax(self):
        logits = jnp.array([[1.0, 2.0, 3.0, 50.0], [0.5, -1.0, 9.0, 9.0], [1.0, 1.0, 1.0, 1.0]])
        mask = jnp.array([[True, True, True, False], [True, False, True, True], [False] * 4])
        w = self.variant(nn.masked_softmax)(logits, mask)
        e = np.exp(np.array([1.0, 2.0, 3.0]) - 3.0)
        np.testing.assert_allclose(w[0], np.r_[e / e.sum(), 0], atol=1e-6)
        np.testing.assert_allclose(w[1].sum(), 1, atol=1e-6)
        assert float(w[1, 1]) == 0.0 and np.all(np.asarray(w[2]) == 0)
        g = jax.grad(lambda x: jnp.sum(nn.masked_softmax(x, mask) * jnp.arange(4.0)))(logits)
        assert bool(jnp.all(jnp.isfinite(g)))

    @chex.variants(with_jit=True, without_jit=True)
    def test_segment_softmax_against_a_dense_softmax_per_segment(self):
        rng = np.random.default_rng(3)
        n, s = 40, 7
        ids = rng.choice([0, 1, 2, 4, 5, 6], n)  # segment 3 has no rows
        mask = rng.uniform(size=n) > 0.3
        mask[ids == 6] = False  # segment 6 has only padding rows
        for scale in (1.0, 1e3):  # 1e3: a plain exp would overflow
            logits = (scale * rng.standard_normal((n, 2))).astype(np.float32)
            got = np.asarray(self.variant(nn.segment_softmax, static_argnums=2)(
                logits, ids, s, mask))
            # the second way: each segment as one dense row of [S, N], softmax along it
            member = (ids[None, :] == np.arange(s)[:, None]) & mask[None, :]
            for h in range(2):
                dense = np.where(member, logits[:, h][None, :], -np.inf)
                top = np.max(dense, 1, keepdims=True)
                e = np.where(member, np.exp(dense - np.where(np.isfinite(top), top, 0)), 0)
                ref = e / np.maximum(e.sum(1, keepdims=True), 1e-30)
                np.testing.assert_allclose(got[:, h], ref.sum(0), rtol=1e-5, atol=1e-7)
            sums = np.zeros((s, 2))
            np.add.at(sums, ids, got)
            np.testing.assert_allclose(sums[[0, 1, 2, 4, 5]], 1.0, rtol=1e-5)
            np.testing.assert_array_equal(sums[[3, 6]], 0.0)
            assert np.all(got[~mask] == 0.0) and np.all(np.isfinite(got))
        # garbage (inf, NaN) in padding rows changes neither the weights nor the gradient
        garbage = np.where(mask[:, None], logits, np.array([np.inf, np.nan], np.float32))
        np.testing.assert_array_equal(nn.segment_softmax(garbage, ids, s, mask), got)
        loss = lambda x: jnp.sum(nn.segment_softmax(x, ids, s, mask) * jnp.arange(2.0))
        g = jax.grad(loss)(jnp.asarray(garbage))
        assert bool(jnp.all(jnp.isfinite(g))) and np.all(np.asarray(g)[~mask] == 0.0)
        # no mask: every row is real
        full = nn.segment_softmax(logits, ids, s)
        sums = np.zeros((s, 2))
        np.add.at(sums, ids, np.asarray(full))
        np.testing.assert_allclose(sums[[0, 1, 2, 4, 5, 6]], 1.0, rtol=1e-5)


def test_node_type_one_hot():
    codes = jnp.array([NodeType.NORMAL, NodeType.HANDLE, NodeType.OBSTACLE, NodeType.NORMAL])
    np.testing.assert_array_equal(
        nn.node_type_one_hot(codes), [[1, 0, 0], [0, 0, 1], [0, 1, 0], [1, 0, 0]])


def test_normalizer_accumulates_exact_statistics():
    rng = np.random.default_rng(1)
    chunks = [(rng.normal(3.0, 2.0, (n, 4)).astype(np.float32), rng.uniform(size=n) > 0.3)
              for n in (50, 7, 200)]
    stats = nn.norm_init(4)
    update = jax.jit(nn.norm_update)
    for x, m in chunks:
        stats = update(stats, x, m)
    rows = np.concatenate([x[m] for x, m in chunks])
    assert float(stats.count) == len(rows)
    np.testing.assert_allclose(stats.mean, rows.mean(0), rtol=1e-5)
    np.testing.assert_allclose(nn.norm_std(stats), rows.std(0), rtol=1e-4)
    y = nn.normalize(stats, jnp.asarray(rows))
    np.testing.assert_allclose(np.mean(y, 0), 0, atol=1e-4)
    np.testing.assert_allclose(np.std(y, 0), 1, atol=1e-4)
    np.testing.assert_allclose(nn.denormalize(stats, y), rows, atol=1e-4)
    # masked rows normalise to 0
    assert np.all(np.asarray(nn.normalize(stats, jnp.ones((3, 4)), jnp.zeros(3, bool))) == 0)


def test_normalizer_floors():
    empty = nn.norm_init(2)
    x = jnp.array([[2.0, -1.0]])
    np.testing.assert_array_equal(nn.normalize(empty, x), x)  # identity before any data
    const = nn.norm_update(empty, jnp.array([[5.0, 0.0]] * 10))
    std = np.asarray(nn.norm_std(const))
    # a constant column gets a relative floor, an all-zero column the identity scale
    np.testing.assert_allclose(std, [nn.REL_EPSILON * 5.0, 1.0], rtol=1e-6)


def test_a_column_constant_in_the_data_is_fed_as_zero():
    # columns: constant 5 (std 0 < 1 % of 5), all 0, spread 0.2 (std 0.1 > 1 % of ~5),
    # spread 0.04 (std 0.02 < 1 % of ~5: the floor decides, not the exact 0)
    rows = jnp.array([[5.0, 0.0, 4.9, 4.98], [5.0, 0.0, 5.1, 5.02]])
    stats = nn.norm_update(nn.norm_init(4), rows)
    np.testing.assert_array_equal(nn.norm_varies(stats), [False, False, True, False])
    x = jnp.array([[5.3, 2.0, 5.3, 5.3]])  # 6 % off: 6 floors (0.05) from the mean
    np.testing.assert_allclose(nn.normalize(stats, x), [[6.0, 2.0, 3.0, 6.0]], rtol=1e-3)
    np.testing.assert_allclose(nn.normalize_input(stats, x), [[0.0, 0.0, 3.0, 0.0]], rtol=1e-3)
    # masked rows stay 0, and nothing accumulated yet is the identity, as in `normalize`
    assert np.all(np.asarray(nn.normalize_input(stats, x, jnp.zeros(1, bool))) == 0)
    np.testing.assert_array_equal(nn.normalize_input(nn.norm_init(4), x), x)


def test_noise_and_target_correction():
    rng = np.random.default_rng(2)
    frames = jnp.asarray(rng.standard_normal((3, 500, 3)).astype(np.float32))
    normal = jnp.asarray(rng.uniform(size=500) > 0.2)
    noise = nn.position_noise(jax.random.PRNGKey(0), frames[1], normal, 0.1)
    assert np.all(np.asarray(noise)[~np.asarray(normal)] == 0)
    np.testing.assert_allclose(np.std(np.asarray(noise)[np.asarray(normal)]), 0.1, rtol=0.1)
    noisy, target = nn.noisy_inputs(frames, noise)
    np.testing.assert_array_equal(noisy[0], frames[0])
    np.testing.assert_array_equal(noisy[2], frames[2])
    np.testing.assert_allclose(noisy[1], frames[1] + noise, atol=1e-6)
    # integrating the corrected target from the noisy state lands on the clean next frame
    np.testing.assert_allclose(noisy[1] + target, frames[2], atol=1e-5)


class _Residual(flax_nn.Module):
    """A processor layer for `layer_stack`: carry + tanh(Dense(carry) * context)."""

    @flax_nn.compact
    def __call__(self, carry, context):
        return carry + jnp.tanh(flax_nn.Dense(carry.shape[-1])(carry) * context), None


def test_layer_stack_unroll_changes_neither_parameters_nor_loss_nor_gradient():
    """The scan's `unroll` (0 = every layer in one iteration, 1 = a loop, 2 = a loop with a
    remainder) keeps the stacked parameters and the map; the unrolled layers "processor_i" carry
    the same parameters and give the same values."""

    class Net(flax_nn.Module):
        scan: bool
        unroll: int

        @flax_nn.compact
        def __call__(self, x, c):
            return nn.layer_stack(_Residual, 5, self.scan, x, c, unroll=self.unroll)

    x = jax.random.normal(jax.random.PRNGKey(0), (7, 4))
    c = jax.random.normal(jax.random.PRNGKey(1), (7, 4))
    results = {}
    for scan, unroll in ((True, 0), (True, 1), (True, 2), (False, 0)):
        net = Net(scan, unroll)
        params = net.init(jax.random.PRNGKey(2), x, c)["params"]
        if not scan:  # the scanned stack's parameters, one layer each
            stacked = results[(True, 1)][0]["processor"]
            params = {f"processor_{i}": jax.tree_util.tree_map(lambda a, i=i: a[i], stacked)
                      for i in range(5)}
        loss = lambda p, net=net: jnp.sum(jnp.square(net.apply({"params": p}, x, c)))
        results[(scan, unroll)] = (params, *jax.jit(jax.value_and_grad(loss))(params))
    ref_params, ref_loss, ref_grad = results[(True, 1)]
    assert jax.tree_util.tree_leaves(ref_params)[0].shape[0] == 5
    for (scan, _), (params, loss, grad) in results.items():
        np.testing.assert_allclose(float(loss), float(ref_loss), rtol=1e-6)
        if scan:
            # one key per layer either way; the initialiser's float32 transcendentals may round
            # 1 ulp apart in a loop body and outside (the tests' XLA flags, conftest.py)
            chex.assert_trees_all_close(params, ref_params, rtol=1e-6, atol=1e-7)
            chex.assert_trees_all_close(grad, ref_grad, rtol=1e-5, atol=1e-5)  # |grad| up to ~40
        else:
            unstacked = {k: jax.tree_util.tree_map(lambda a, i=i: a[i], ref_grad["processor"])
                         for i, k in enumerate(sorted(grad, key=lambda k: int(k.split("_")[1])))}
            chex.assert_trees_all_close(grad, unstacked, rtol=1e-5, atol=1e-5)
    assert float(optax.global_norm(ref_grad)) > 0


class MatmulDtypeTest(chex.TestCase):
    @chex.variants(with_jit=True, without_jit=True)
    def test_dense_multiplies_in_the_traced_matmul_dtype(self):
        """Under matmul_dtype("bfloat16") a Dense layer is the product of bfloat16-rounded operands
        accumulated in float32 (against numpy in float64 on the rounded operands), with float32
        parameters and output; outside it the float32 product."""
        x = np.random.default_rng(0).standard_normal((64, 48)).astype(np.float32)
        layer = nn.Dense(32)
        params = layer.init(jax.random.PRNGKey(0), x)
        kernel, bias = (np.asarray(params["params"][k]) for k in ("kernel", "bias"))
        rounded = lambda a: a.astype(jnp.bfloat16).astype(np.float64)
        exact, in_bf16 = x.astype(np.float64) @ kernel + bias, rounded(x) @ rounded(kernel) + bias

        def apply(name):
            @self.variant
            def f(p, x):
                with nn.matmul_dtype(name):
                    return layer.apply(p, x)
            return f(params, x)

        y32, y16 = apply("float32"), apply("bfloat16")
        chex.assert_type([y32, y16], [jnp.float32, jnp.float32])
        assert params["params"]["kernel"].dtype == jnp.float32
        np.testing.assert_allclose(y32, exact, rtol=1e-5, atol=1e-5)
        np.testing.assert_allclose(y16, in_bf16, rtol=1e-5, atol=1e-5)
        assert np.max(np.abs(np.asarray(y16) - exact)) > 1e-3  # the rounding is there
        with pytest.raises(ValueError, match="unknown matmul dtype 'float16'; known: float32, "
                                             "bfloat16"), nn.matmul_dtype("float16"):
            pass
