"""Math helpers and TD-MPC2 layers, against hand-computed values."""

from __future__ import annotations

import flax
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from seqwm_jax import math
from seqwm_jax.networks import MLP, Ensemble, NormedLinear, pad_features

BINS, VMIN, VMAX = 101, -10.0, 10.0  # the paper's support: bin width 0.2 in symlog space

# Jitted once each: eager mode would compile every primitive separately (slow on CPU).
two_hot = jax.jit(lambda x: math.two_hot(x, BINS, VMIN, VMAX))
two_hot_inv = jax.jit(lambda logits: math.two_hot_inv(logits, BINS, VMIN, VMAX))
soft_ce = jax.jit(lambda logits, t: math.soft_ce(logits, t, BINS, VMIN, VMAX))
two_hot_linear = jax.jit(lambda x: math.two_hot_linear(x, BINS, VMIN, VMAX))
two_hot_linear_inv = jax.jit(lambda logits: math.two_hot_linear_inv(logits, BINS, VMIN, VMAX))
symlog, symexp = jax.jit(math.symlog), jax.jit(math.symexp)


def test_symlog_symexp_values_and_round_trip():
    e = np.e
    x = jnp.array([-(e**2 - 1), -(e - 1), 0.0, e - 1, e**3 - 1])
    np.testing.assert_allclose(symlog(x), [-2.0, -1.0, 0.0, 1.0, 3.0], atol=1e-6)
    y = jnp.array([-1e4, -7.5, -0.3, 0.0, 1e-3, 2.0, 123.4, 1e4])
    np.testing.assert_allclose(symexp(symlog(y)), y, rtol=1e-5, atol=1e-6)


def test_two_hot_hand_computed_split():
    # symlog(x) = 1.27 -> position (1.27 + 10) / 0.2 = 56.35: bins 56 (centre 1.2) and 57
    # (centre 1.4) get 0.65 and 0.35 (0.65 * 1.2 + 0.35 * 1.4 = 1.27).
    x = jnp.expm1(jnp.array(1.27))
    th = np.asarray(two_hot(x))
    assert th.shape == (BINS,)
    centres = np.asarray(math.bin_centers(BINS, VMIN, VMAX))
    np.testing.assert_allclose(centres[[56, 57]], [1.2, 1.4],
                               atol=1e-6)
    np.testing.assert_allclose(th[56], 0.65, atol=1e-5)
    np.testing.assert_allclose(th[57], 0.35, atol=1e-5)
    assert np.count_nonzero(th > 1e-7) == 2
    # A negative value: symlog = -3.9 -> position 30.5, split evenly between bins 30 and 31.
    th = np.asarray(two_hot(-jnp.expm1(jnp.array(3.9))))
    np.testing.assert_allclose(th[[30, 31]], [0.5, 0.5], atol=1e-5)


def test_two_hot_expectation_is_exact_and_clips():
    x = jax.random.uniform(jax.random.key(0), (1000,), minval=-2e4, maxval=2e4)
    x = jnp.concatenate([x, jnp.array([0.0, 1.0, -1.0, 1e-3])])
    th = two_hot(x)
    np.testing.assert_allclose(th.sum(-1), 1.0, atol=1e-6)
    assert float(th.min()) >= 0.0
    expect = th @ math.bin_centers(BINS, VMIN, VMAX)
    np.testing.assert_allclose(expect, symlog(x), atol=2e-5)
    # Beyond the support all mass sits on the edge bin.
    big = two_hot(jnp.array([1e6, -1e6, jnp.expm1(10.0)]))
    np.testing.assert_allclose(big[0, -1], 1.0, atol=1e-6)
    np.testing.assert_allclose(big[1, 0], 1.0, atol=1e-6)
    np.testing.assert_allclose(big[2, -1], 1.0, atol=1e-5)


def test_two_hot_inv_recovers_value():
    x = jnp.array([-5000.0, -12.0, -0.7, 0.0, 0.25, 3.0, 80.0, 9000.0])
    logits = jnp.log(two_hot(x))  # -inf outside the two bins
    np.testing.assert_allclose(two_hot_inv(logits), x, rtol=2e-4,
                               atol=1e-5)


def test_linear_two_hot_is_exact_in_value_space_and_clips():
    x = jnp.array([-2e4, -61.0, -2.0, -0.3, 0.0, 1e-3, 0.3, 2.5, 80.0, 1e6])
    th = np.asarray(two_hot_linear(x))
    np.testing.assert_allclose(th.sum(-1), 1.0, atol=1e-6)
    assert th.min() >= 0.0 and np.all(np.count_nonzero(th > 1e-7, axis=-1) <= 2)
    values = np.asarray(math.symexp(math.bin_centers(BINS, VMIN, VMAX)))
    np.testing.assert_allclose(th @ values, np.clip(x, values[0], values[-1]), rtol=1e-5,
                               atol=1e-6)
    # The neighbouring bins are two_hot's: only the split between them differs.
    np.testing.assert_array_equal(th > 1e-5, np.asarray(two_hot(x)) > 1e-5)
    logits = jnp.log(jnp.asarray(th))
    np.testing.assert_allclose(two_hot_linear_inv(logits), th @ values, rtol=1e-5, atol=1e-6)


def test_a_mixture_of_targets_decodes_to_its_mean_only_in_value_space():
    # Half the samples of a state end in a collision (-2), half not (+0.3): the best
    # prediction under soft CE is the average encoding. The symlog two-hot reads it as
    # symexp(mean symlog) = -0.52, above the mean -0.85; the linear one reads the mean.
    targets = jnp.array([-2.0, 0.3])
    symlog_read = two_hot_inv(jnp.log(jnp.mean(two_hot(targets), axis=0)))
    linear_read = two_hot_linear_inv(jnp.log(jnp.mean(two_hot_linear(targets), axis=0)))
    np.testing.assert_allclose(symlog_read, math.symexp(jnp.mean(math.symlog(targets))),
                               rtol=1e-4)
    assert float(symlog_read) > -0.6
    np.testing.assert_allclose(linear_read, -0.85, rtol=1e-4)


def test_linear_soft_ce_is_minimal_at_the_target():
    target = jnp.array(-2.0)
    exact = jnp.log(two_hot_linear(target) + 1e-30)
    grad = jax.jit(jax.grad(lambda lg: math.soft_ce(lg, target, BINS, VMIN, VMAX,
                                                    linear=True)))(exact)
    np.testing.assert_allclose(grad, 0.0, atol=1e-6)


def test_soft_ce_is_minimal_at_the_target():
    target = jnp.array(2.5)
    candidates = jnp.linspace(-5.0, 10.0, 301)  # predicted values, step 0.05, 2.5 included
    logits = jnp.log(two_hot(candidates) + 1e-6)
    ce = soft_ce(logits, target)
    assert np.isclose(float(candidates[int(jnp.argmin(ce))]), 2.5, atol=1e-5)
    # The gradient w.r.t. the logits (softmax - two_hot) vanishes exactly at the target.
    exact = jnp.log(two_hot(target) + 1e-30)
    grad = jax.jit(jax.grad(soft_ce))(exact, target)
    np.testing.assert_allclose(grad, 0.0, atol=1e-6)
    # Minimum value = entropy of the two-hot target; any perturbation increases the loss.
    perturbed = exact + 0.1 * jax.random.normal(jax.random.key(1), exact.shape)
    assert float(soft_ce(perturbed, target)) > float(soft_ce(exact, target))


def test_simnorm_groups_sum_to_one():
    x = 3.0 * jax.random.normal(jax.random.key(0), (4, 5, 32))
    y = math.simnorm(x, 8)
    assert y.shape == x.shape
    groups = y.reshape(4, 5, 4, 8)
    np.testing.assert_allclose(groups.sum(-1), 1.0, atol=1e-6)
    assert float(y.min()) > 0.0
    # Each group is the softmax of its own 8 features.
    np.testing.assert_allclose(groups[0, 0, 1], jax.nn.softmax(x[0, 0, 8:16]), atol=1e-6)


def test_tanh_squash_log_prob_is_change_of_variables():
    u = jnp.array([[0.3, -1.2]])  # pre-squash sample, mean 0, log_std 0 -> eps = u
    log_prob = math.gaussian_log_prob(u, jnp.zeros_like(u))
    _, a, log_prob_a = math.tanh_squash(jnp.zeros_like(u), u, log_prob)
    normal = -0.5 * u**2 - 0.5 * np.log(2 * np.pi)
    expected = np.sum(normal - np.log(1 - np.tanh(u) ** 2 + 1e-6))
    np.testing.assert_allclose(a, np.tanh(u), atol=1e-6)
    np.testing.assert_allclose(log_prob_a[0], expected, atol=1e-4)



def test_two_distinct_heads_are_a_uniform_pair_without_replacement():
    """Over many keys every ordered pair of distinct heads appears, each about 1/(Q(Q-1))."""
    q = 5
    keys = jax.random.split(jax.random.key(0), 20_000)
    pairs = np.asarray(jax.jit(jax.vmap(lambda k: math.two_distinct_heads(k, q)))(keys))
    assert pairs.shape == (20_000, 2) and np.all(pairs[:, 0] != pairs[:, 1])
    counts = np.zeros((q, q))
    np.add.at(counts, (pairs[:, 0], pairs[:, 1]), 1)
    off_diagonal = counts[~np.eye(q, dtype=bool)] / len(pairs)
    np.testing.assert_allclose(off_diagonal, 1 / (q * (q - 1)), atol=0.01)  # 0.05 each, sd 0.0015
# ------------------------------------------------------------------ TD-MPC2 layers
def test_normed_linear_is_linear_layernorm_mish():
    layer = NormedLinear(16)
    x = jax.random.normal(jax.random.key(0), (5, 7))
    params = jax.jit(layer.init)(jax.random.key(1), x)["params"]
    assert params["Dense_0"]["kernel"].shape == (7, 16)
    assert set(params) == {"Dense_0", "LayerNorm_0"}
    h = x @ params["Dense_0"]["kernel"] + params["Dense_0"]["bias"]
    h = (h - h.mean(-1, keepdims=True)) / jnp.sqrt(h.var(-1, keepdims=True) + 1e-6)
    expected = jax.nn.mish(h * params["LayerNorm_0"]["scale"] + params["LayerNorm_0"]["bias"])
    out = jax.jit(layer.apply)({"params": params}, x)
    assert out.shape == (5, 16)
    np.testing.assert_allclose(out, expected, atol=1e-5)


def test_dropout_only_in_train_mode():
    mlp = MLP((32, 32), 8, dropout=0.5)
    x = jax.random.normal(jax.random.key(0), (6, 7))
    params = jax.jit(mlp.init)(jax.random.key(1), x)["params"]
    evaluate = jax.jit(lambda p, x: mlp.apply({"params": p}, x))
    eval_a, eval_b = evaluate(params, x), evaluate(params, x)
    np.testing.assert_array_equal(eval_a, eval_b)
    train = jax.jit(lambda p, x, k: mlp.apply({"params": p}, x, True, rngs={"dropout": k}))(
        params, x, jax.random.key(2))
    assert train.shape == eval_a.shape == (6, 8)
    assert not np.allclose(train, eval_a)
    with pytest.raises(flax.errors.InvalidRngError):  # train mode needs a dropout key
        jax.eval_shape(lambda p, x: mlp.apply({"params": p}, x, True), params, x)
    # No dropout configured: train and eval agree without any key.
    plain = MLP((32, 32), 8)
    p2 = jax.jit(plain.init)(jax.random.key(1), x)["params"]
    both = jax.jit(lambda p, x: (plain.apply({"params": p}, x, True),
                                 plain.apply({"params": p}, x)))(p2, x)
    np.testing.assert_array_equal(*both)


@pytest.mark.parametrize("hidden", [(32,), ()], ids=["hidden_first", "output_first"])
def test_input_padding_keeps_the_function_and_initial_values(hidden):
    """``input_multiple`` pads a 10-wide input to 16: the first kernel gains 6 zero rows, its
    other rows and the outputs are those without padding, and the zero rows get no gradient
    (so training keeps them zero)."""
    x = jax.random.normal(jax.random.key(0), (4, 10))
    plain, padded = MLP(hidden, 6), MLP(hidden, 6, input_multiple=8)
    first = (lambda p: p["NormedLinear_0"]["Dense_0"]) if hidden else (lambda p: p["Dense_0"])

    @jax.jit
    def run(key, x):
        p, q = plain.init(key, x)["params"], padded.init(key, x)["params"]
        loss = lambda q: jnp.sum(jnp.sin(padded.apply({"params": q}, x)))  # noqa: E731
        return p, q, plain.apply({"params": p}, x), padded.apply({"params": q}, x), \
            jax.grad(loss)(q)

    p, q, out_plain, out_padded, grads = run(jax.random.key(1), x)
    assert first(q)["kernel"].shape == (16, first(p)["kernel"].shape[1])
    np.testing.assert_array_equal(first(q)["kernel"][:10], first(p)["kernel"])
    np.testing.assert_array_equal(first(q)["kernel"][10:], 0.0)
    np.testing.assert_allclose(out_padded, out_plain, atol=1e-6)
    assert float(jnp.abs(first(grads)["kernel"][:10]).max()) > 0.0
    np.testing.assert_array_equal(first(grads)["kernel"][10:], 0.0)
    assert pad_features(x, 8).shape == (4, 16) and pad_features(x, 5) is x


def test_two_pass_layer_norm_is_flax_layer_norm():
    """``norm='two_pass'`` computes flax's LayerNorm (fast variance) with the same parameter
    tree and initial values; inputs with a large mean, where ``E[x²] − E[x]²`` cancels, agree
    to float32 rounding of the fast form (scale and bias perturbed so they count)."""
    x = 3.0 + jax.random.normal(jax.random.key(0), (5, 64))
    fast, two = MLP((64,), 8, "simnorm"), MLP((64,), 8, "simnorm", norm="two_pass")

    @jax.jit
    def run(x):
        p0, q = fast.init(jax.random.key(1), x)["params"], two.init(jax.random.key(1), x)["params"]
        p = jax.tree_util.tree_map_with_path(
            lambda path, v: v + 0.3 if "LayerNorm_0" in jax.tree_util.keystr(path) else v, p0)
        return p0, q, fast.apply({"params": p}, x), two.apply({"params": p}, x)

    p0, q, out_fast, out_two = run(x)
    assert jax.tree.structure(p0) == jax.tree.structure(q)
    for a, b in zip(jax.tree.leaves(p0), jax.tree.leaves(q), strict=True):
        np.testing.assert_array_equal(a, b)
    np.testing.assert_allclose(out_two, out_fast, atol=2e-5)
    assert float(jnp.abs(out_fast).max()) > 1e-2  # not a degenerate output


def test_split_first_layer_is_the_concatenated_layer_with_cheaper_gradients():
    """``SplitDense`` over parts ``(z, a, e)`` has the parameters, initial values and outputs
    of ``nn.Dense`` over their concatenation (padded rows included), and backpropagating to
    ``z`` alone multiplies by ``z``'s rows only: fewer matmul FLOPs than the concatenation's
    full-width input gradient."""
    from experiments.bench.hlo import matmul_flops

    z, a, e = (jax.random.normal(jax.random.key(k), (32, w)) for k, w in ((0, 16), (1, 3), (2, 64)))
    plain, split = MLP((32,), 4, input_multiple=8), MLP((32,), 4, input_multiple=8)
    p = plain.init(jax.random.key(3), jnp.concatenate([z, a, e], -1))["params"]
    q = split.init(jax.random.key(3), (z, a, e))["params"]
    for x, y in zip(jax.tree.leaves(p), jax.tree.leaves(q), strict=True):
        np.testing.assert_array_equal(x, y)
    p = jax.tree.map(lambda x: x + 0.05, p)  # non-zero padded rows: the parts never meet them
    np.testing.assert_allclose(split.apply({"params": p}, (z, a, e)),
                               plain.apply({"params": p}, jnp.concatenate([z, a, e], -1)),
                               atol=1e-5)

    def grad_flops(f):
        return matmul_flops(jax.jit(jax.grad(f)).lower(z).compile().as_text())["total"]

    concatenated = grad_flops(
        lambda z: jnp.sum(plain.apply({"params": p}, jnp.concatenate([z, a, e], -1))))
    parts = grad_flops(lambda z: jnp.sum(split.apply({"params": p}, (z, a, e))))
    assert parts < concatenated - 2 * 32 * 32 * 60  # the 67 input-gradient columns not formed


def test_mlp_and_ensemble_shapes():
    x = jnp.ones((3, 4, 10))
    enc = MLP((32,), 16, "simnorm", simnorm_dim=8)
    z = jax.jit(lambda k, x: enc.apply(enc.init(k, x), x))(jax.random.key(0), x)
    assert z.shape == (3, 4, 16)
    np.testing.assert_allclose(z.reshape(3, 4, 2, 8).sum(-1), 1.0, atol=1e-6)
    ens = Ensemble(5, (32, 32), 21, dropout=0.01)
    params = jax.jit(ens.init)(jax.random.key(0), x)
    out = jax.jit(ens.apply)(params, x)
    assert out.shape == (5, 3, 4, 21)
    np.testing.assert_array_equal(out, 0.0)  # zero-initialised heads (TD-MPC2)
    kernels = params["params"]["VmapMLP_0"]["NormedLinear_0"]["Dense_0"]["kernel"]
    assert kernels.shape == (5, 10, 32)
    assert not np.allclose(kernels[0], kernels[1])  # independent heads


def test_mish_rational_is_jax_mish():
    """``x · n/(n + 2)``, n = eˣ(eˣ + 2), is Mish: float32 values within 1e-6 relative (and
    1e-30 absolute, where both underflow) from −100 to 100 and at the extremes, gradients
    within 1e-5 and finite everywhere (the clip keeps eˣ finite), and a bf16 input gives bf16
    within bf16 rounding of float32 Mish."""
    x = jnp.concatenate([jnp.linspace(-100.0, 100.0, 20_001),
                         jnp.array([-1e30, -88.0, 8.7, 20.0, 44.0, 89.0, 1e30])])
    want, got = jax.nn.mish(x), math.mish_rational(x)
    np.testing.assert_allclose(got, want, rtol=1e-6, atol=1e-30)
    grad = jax.vmap(jax.grad(math.mish_rational))(x)
    assert bool(jnp.isfinite(grad).all())
    np.testing.assert_allclose(grad, jax.vmap(jax.grad(jax.nn.mish))(x), atol=1e-5)
    low = math.mish_rational(x[:20_001].astype(jnp.bfloat16))
    assert low.dtype == jnp.bfloat16
    np.testing.assert_allclose(low.astype(jnp.float32), want[:20_001], rtol=8e-3, atol=1e-3)


def test_rank_update_is_the_thin_matmul_as_multiply_adds():
    """``networks.rank_update(u, rows)`` is ``u @ rows`` in float32 for any batch shape and
    input dtype, and the program holds no dot (the point: it stays elementwise)."""
    from seqwm_jax.networks import rank_update

    u = jax.random.normal(jax.random.key(0), (2, 5, 3))
    rows = jax.random.normal(jax.random.key(1), (3, 7))
    want = jnp.einsum("...a,af->...f", u, rows, precision="highest")
    np.testing.assert_allclose(rank_update(u, rows), want, rtol=1e-6, atol=1e-6)
    low = rank_update(u.astype(jnp.bfloat16), rows)
    assert low.dtype == jnp.float32 and low.shape == (2, 5, 7)
    jaxpr = str(jax.make_jaxpr(rank_update)(u, rows))
    assert "dot_general" not in jaxpr, jaxpr
