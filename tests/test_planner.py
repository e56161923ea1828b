"""The sequential MPPI planner (paper §4.2, App. A): CPU, tiny sizes.

Two kinds of world model: ``Bowl``, a hand-built WorldModel-compatible object whose reward
peaks at a known action sequence (cheap to compile: most semantic tests use it), and the real
:class:`WorldModel` (its folded fast path) with randomised output heads.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from seqwm_jax import math as sm
from seqwm_jax.config import PlannerConfig, WorldModelConfig
from seqwm_jax.planner import PlannerState, filter_noise, init_planner_state, plan, refit_to_elites
from seqwm_jax.world_model import EnvSpec, WorldModel

H, A = 3, 2
TRACES = {"n": 0}  # Bowl.encode runs only while plan is being traced


@pytest.fixture(scope="module", autouse=True)
def _fast_compiles():
    """Tiny sizes: XLA's optimisations cost far more compile time than they save at run time
    (about half the compile time of every planner variant here). Restored afterwards."""
    prev = jax.config.read("jax_disable_most_optimizations")
    jax.config.update("jax_disable_most_optimizations", True)
    yield
    jax.config.update("jax_disable_most_optimizations", prev)


@dataclass(frozen=True)
class BowlCfg:
    latent_dim: int
    message_mode: str = "seq"


@dataclass(frozen=True)
class Bowl:
    """z is a one-hot clock over the horizon; R(z_h, a) = -scale ||a - target_h||^2 (+ the
    message's sum times ``msg_gain``), Q = 0, the actor is uniform noise. The best sequence is
    ``target`` (params, per agent)."""

    cfg: BowlCfg
    spec: EnvSpec
    scale: float = 10.0
    msg_gain: float = 0.0

    def encode(self, p, obs):
        TRACES["n"] += 1
        z = jax.nn.one_hot(0, self.cfg.latent_dim)
        return jnp.broadcast_to(z, (*obs.shape[:-1], self.cfg.latent_dim))

    def next(self, p, z, a, e):
        return jnp.roll(z, 1, axis=-1) + 0.0 * a[..., :1]

    def reward(self, p, z, a, e):
        d = jnp.sum(jnp.square(a[..., None, :] - p["target"]), -1)           # (..., H)
        r = -self.scale * jnp.sum(z[..., : self.cfg.latent_dim - 1] * d, -1)
        return (r + self.msg_gain * jnp.sum(e, -1))[..., None]

    def to_scalar(self, logits):
        return logits[..., 0]

    def pi(self, p, z, e, key):
        a = jax.random.uniform(key, (*z.shape[:-1], self.spec.action_size), minval=-1.0,
                               maxval=1.0)
        return a, {"mean": jnp.zeros_like(a)}

    def q_value(self, critic, z, a, e, key, reduce="avg"):
        return jnp.zeros(z.shape[:-1])


TARGET = np.array([[0.5, -0.3], [0.7, 0.1], [-0.6, 0.2]], np.float32)  # a*_h, h = 0..2


def bowl(n=3, msg_gain=0.0):
    wm = Bowl(BowlCfg(H + 1), EnvSpec(n, 4, A, 100), msg_gain=msg_gain)
    params = {"target": jnp.asarray(np.stack([TARGET] * n)), "critic": jnp.zeros((n, 1))}
    return wm, params, jnp.zeros((n, 4))


def bcfg(**kw):
    base = dict(horizon=H, iterations=6, num_samples=128, num_pi_trajs=8, num_elites=16)
    return PlannerConfig(**{**base, **kw})


# ------------------------------------------------------------------ the real world model
WM = WorldModel(WorldModelConfig(latent_dim=16, mlp_dim=32, num_enc_layers=1, num_q=3,
                                 num_bins=11), EnvSpec(2, 6, A, 100))
CFG = PlannerConfig(horizon=H, iterations=5, num_samples=64, num_pi_trajs=4, num_elites=8,
                    kl_threshold=1.0, exec_drop_prob=0.3)


def make_team(wm=WM):
    """Random team params (numpy, no compile), with non-zero reward/critic heads (WorldModel
    starts them at zero, which would make every value equal)."""
    rng = np.random.default_rng(0)

    def draw(path, s):
        name = getattr(path[-1], "key", "")
        if name == "kernel":
            return jnp.asarray(rng.normal(0.0, s.shape[-2] ** -0.5, s.shape), jnp.float32)
        if name == "scale":
            return jnp.asarray(1.0 + 0.1 * rng.normal(size=s.shape), jnp.float32)
        return jnp.asarray(0.1 * rng.normal(size=s.shape), jnp.float32)

    shapes = jax.eval_shape(wm.init_team, jax.random.key(0))
    return jax.tree_util.tree_map_with_path(draw, shapes)


@pytest.fixture(scope="module")
def team():
    return make_team()


def ignore_messages(params, wm=WM):
    """Zeroes the message rows of every module's first layer: agents ignore messages."""
    d_z, a_dim = wm.cfg.latent_dim, wm.spec.action_size

    def zero(path, x):
        names = [getattr(k, "key", None) for k in path]
        if "NormedLinear_0" not in names or names[-1] != "kernel" or names[0] == "encoder":
            return x
        start = d_z if names[0] == "actor" else d_z + a_dim
        return x.at[..., start:, :].set(0.0)

    return jax.tree_util.tree_map_with_path(zero, params)


def two_steps(wm, cfg, params, obs, key=0, **kw):
    """Plans two control steps (the second sees caches) and returns both outputs."""
    k1, k2 = jax.random.split(jax.random.key(key))
    st = init_planner_state(wm, cfg)
    out1 = plan(wm, cfg, params, st, obs, k1, 0.99, **kw)
    out2 = plan(wm, cfg, params, out1[1], obs, k2, 0.99, **kw)
    return out1, out2


# ------------------------------------------------------------------ tests
def test_converges_to_known_optimum_and_more_iterations_help():
    wm, params, obs = bowl()
    keys = jax.random.split(jax.random.key(0), 24)
    errors = {}
    for k in (1, 6):
        cfg = bcfg(iterations=k)
        st = init_planner_state(wm, cfg)
        acts, _, info = jax.vmap(partial(plan, wm, cfg, params, st, obs),
                                 in_axes=(0, None))(keys, 0.99)
        assert acts.shape == (24, 3, A)
        assert np.all(np.asarray(info.iterations) == k)
        errors[k] = float(jnp.mean(jnp.abs(acts - TARGET[0])))
    assert errors[6] < 0.1, errors
    assert errors[6] < 0.5 * errors[1], errors


def test_filter_matches_float64_difference_equation():
    rng = np.random.default_rng(0)
    x = rng.standard_normal((5, 64, 3)).astype(np.float32)
    for ratio in (0.05, 0.2, 0.4):
        t = np.tan(np.pi * ratio)
        beta = (1 - t) / (1 + t)
        assert sm.butterworth_beta(ratio) == pytest.approx(beta)
        # App. A.2: bilinear transform of H(s) = w_c / (s + w_c), at rest on x[0].
        ref = np.zeros(x.shape, np.float64)
        xp, yp = x[:, 0].astype(np.float64), x[:, 0].astype(np.float64)
        for h in range(x.shape[1]):
            ref[:, h] = 0.5 * (1 - beta) * (x[:, h] + xp) + beta * yp
            xp, yp = x[:, h].astype(np.float64), ref[:, h]
        got = np.asarray(filter_noise(jnp.asarray(x), ratio, axis=1))
        np.testing.assert_allclose(got, ref, atol=2e-5)
        np.testing.assert_allclose(sm.lowpass_filter(jnp.asarray(x), beta, axis=1), ref,
                                   atol=2e-5)
        const = np.asarray(filter_noise(jnp.full((64, 2), 0.7), ratio, axis=0))
        np.testing.assert_allclose(const, 0.7, atol=1e-5)  # steady-state (DC) gain 1
        # -3 dB at the cutoff: a long sinusoid at f_c comes out scaled by 1/sqrt(2).
        steps = np.arange(2048)
        sine = np.sin(2 * np.pi * ratio * steps)[:, None]
        out = np.asarray(filter_noise(jnp.asarray(sine, jnp.float32), ratio, axis=0))[1024:]
        assert np.sqrt(2 * np.mean(out**2)) == pytest.approx(2**-0.5, abs=0.01)
    np.testing.assert_array_equal(filter_noise(jnp.asarray(x), None, axis=1), x)


def test_filter_removes_energy_above_cutoff():
    ratio, length = 0.2, 512
    noise = jax.random.normal(jax.random.key(0), (256, length))
    out = filter_noise(noise, ratio, axis=1)
    freqs = np.fft.rfftfreq(length)                          # cycles / sample = f / f_s
    power = lambda s: np.mean(np.abs(np.fft.rfft(np.asarray(s), axis=1)) ** 2, 0)  # noqa: E731
    p_in, p_out = power(noise), power(out)
    high, low = freqs > 0.3, freqs < 0.05
    assert p_out[high].sum() < 0.2 * p_in[high].sum()        # attenuated above the cutoff
    assert p_out[low].sum() > 0.8 * p_in[low].sum()          # passed well below it


def test_refit_to_elites_is_eq8():
    # Five one-step sequences; a NaN value must never be an elite.
    actions = jnp.asarray([[[0.1]], [[0.8]], [[-0.9]], [[0.4]], [[-0.2]]])  # (N=5, H=1, A=1)
    values = jnp.asarray([1.0, 3.0, jnp.nan, 2.0, 0.0])
    # τ = 0: the two elites (0.8 and 0.4) weigh the same.
    mean, std, elite = refit_to_elites(actions, values, 2, 0.0, 0.05, 2.0)
    np.testing.assert_allclose(elite, [3.0, 2.0])
    np.testing.assert_allclose(mean, [[0.6]], rtol=1e-6)
    np.testing.assert_allclose(std, [[0.2]], rtol=1e-5)
    # τ = 1: weights e^0 and e^-1; σ below min_std is clipped up to it.
    mean, std, _ = refit_to_elites(actions, values, 2, 1.0, 0.05, 2.0)
    w = np.array([1.0, np.exp(-1.0)]) / (1.0 + np.exp(-1.0))
    np.testing.assert_allclose(mean, [[w @ [0.8, 0.4]]], rtol=1e-6)
    _, std, _ = refit_to_elites(actions, values, 2, 50.0, 0.05, 2.0)
    np.testing.assert_allclose(std, [[0.05]])


def test_kl_early_stop():
    wm, params, obs = bowl()
    for eta, expect in ((1e9, 1), (0.0, 6), (None, 6)):
        cfg = bcfg(kl_threshold=eta)
        _, _, info = plan(wm, cfg, params, init_planner_state(wm, cfg), obs,
                          jax.random.key(0), 0.99)
        np.testing.assert_array_equal(info.iterations, [expect] * 3)
        assert np.all(np.isfinite(info.kl))


def test_exec_drop_uses_cache():
    wm, params, obs = bowl()
    pred = np.tril(np.ones((3, 3)), -1).astype(bool)         # [i, j]: j precedes i
    order = jnp.array([2, 0, 1])
    pos = np.argsort(np.asarray(order))
    pred_perm = pos[None, :] < pos[:, None]

    (_, _, i1), (_, s2, i2) = two_steps(wm, bcfg(exec_drop_prob=1.0), params, obs)
    assert not np.any(i1.used_cache) and not np.any(i1.received)  # nothing cached yet
    np.testing.assert_array_equal(i2.dropped, pred)
    np.testing.assert_array_equal(i2.used_cache, pred)        # every successor uses a cache
    np.testing.assert_array_equal(i2.received, pred)
    np.testing.assert_array_equal(s2.cache_valid, 1.0)

    (_, _, i1), (_, _, i2) = two_steps(wm, bcfg(exec_drop_prob=0.0), params, obs)
    for info in (i1, i2):
        assert not np.any(info.used_cache) and not np.any(info.dropped)
        np.testing.assert_array_equal(info.received, pred)    # fresh from the predecessors

    _, (_, _, i2) = two_steps(wm, bcfg(exec_drop_prob=1.0, use_cache=False), params, obs,
                              order=order)
    assert not np.any(i2.used_cache) and not np.any(i2.received)   # dropped, no cache: empty
    np.testing.assert_array_equal(i2.dropped, pred_perm)

    _, (_, _, i2) = two_steps(wm, bcfg(exec_drop_prob=0.0, mode="blocking_free"), params, obs,
                              order=order)
    np.testing.assert_array_equal(i2.used_cache, pred_perm)   # blocking-free reads caches


def test_broadcast_is_the_plan_rolled_through_the_model():
    wm, params, obs = bowl()
    _, state, info = plan(wm, bcfg(), params, init_planner_state(wm, bcfg()), obs,
                          jax.random.key(0), 0.99)
    np.testing.assert_allclose(info.broadcast_action[:, :H], state.mean)
    np.testing.assert_allclose(info.broadcast_latent[0], np.roll(np.eye(H + 1), 1, axis=1))
    np.testing.assert_array_equal(state.cache_latent, info.broadcast_latent)


def test_blocking_free_matches_sequential_when_messages_are_ignored(team):
    params = ignore_messages(team)
    obs = jax.random.normal(jax.random.key(3), (2, 6))
    out = {}
    for mode in ("sequential", "blocking_free"):
        cfg = dataclasses.replace(CFG, mode=mode)
        out[mode] = two_steps(WM, cfg, params, obs, key=4, train=True)
    for step in (0, 1):
        (a_s, s_s, i_s), (a_b, s_b, i_b) = out["sequential"][step], out["blocking_free"][step]
        np.testing.assert_allclose(a_s, a_b, atol=2e-4)
        np.testing.assert_allclose(s_s.mean, s_b.mean, atol=2e-4)
        np.testing.assert_array_equal(i_s.iterations, i_b.iterations)
    # ... and the messages do matter when they are not ignored.
    a_full = two_steps(WM, CFG, team, obs, key=4, train=True)[1][0]
    assert not np.allclose(a_full[1], out["sequential"][1][0][1], atol=1e-3)


def test_vmap_over_teams_matches_single_calls_with_kl_freeze(team):
    b = 6
    obs = jax.random.normal(jax.random.key(5), (b, 2, 6))
    keys = jax.random.split(jax.random.key(6), b)
    st = init_planner_state(WM, CFG, batch_shape=(b,))
    st = st.replace(mean=0.3 * jax.random.normal(jax.random.key(7), st.mean.shape))
    batched = jax.vmap(partial(plan, WM, CFG, train=True),
                       in_axes=(None, 0, 0, 0, None))(team, st, obs, keys, 0.99)
    iters = np.asarray(batched[2].iterations)
    assert len(np.unique(iters)) > 1, iters                  # the freeze is exercised
    for t in range(b):
        st_t = jax.tree.map(lambda x: x[t], st)  # noqa: B023
        single = plan(WM, CFG, team, st_t, obs[t], keys[t], 0.99, train=True)
        np.testing.assert_array_equal(single[2].iterations, iters[t])
        for got, want in zip(jax.tree.leaves(single), jax.tree.leaves(batched), strict=True):
            np.testing.assert_allclose(got, want[t], atol=2e-4, rtol=1e-4)


ENSEMBLE_WM = WorldModel(dataclasses.replace(WM.cfg, num_reward_heads=3), WM.spec)
# WM pads its inputs to multiples of 8, the default (observation 6 -> 8, actor 54 -> 56; the
# folded per-sample [z, a] 18 -> 24), with the padded kernel rows random here: the fold must
# not depend on them. The unpadded networks fold too.
UNPADDED_WM = WorldModel(dataclasses.replace(WM.cfg, input_pad_multiple=1), WM.spec)
# First layers as one matmul per input (networks.SplitDense), the fold's kernels sliced alike.
SPLIT_WM = WorldModel(dataclasses.replace(WM.cfg, split_first_layer=True), WM.spec)
# WM and ENSEMBLE_WM run the dynamics with the reward heads, and the two critic heads, as
# stacked networks (the default); these run every network on its own.
UNSTACKED_WM = WorldModel(dataclasses.replace(WM.cfg, stack_planner_networks=False), WM.spec)
UNSTACKED_ENSEMBLE_WM = WorldModel(dataclasses.replace(ENSEMBLE_WM.cfg,
                                                       stack_planner_networks=False), WM.spec)
# Hidden activations in bf16: the fold and the stacking round differently, so to bf16's
# precision (8 bits of mantissa) only.
BF16_WM = WorldModel(dataclasses.replace(WM.cfg, activation_dtype="bfloat16"), WM.spec)
# The stacked first layers with one matmul over the joined [z, a] (the others add the
# action's rows as multiply-adds, the default).
JOINED_ACTION_ENSEMBLE_WM = WorldModel(dataclasses.replace(ENSEMBLE_WM.cfg,
                                                           fuse_action_rows=False), WM.spec)
JOINED_ACTION_BF16_WM = WorldModel(dataclasses.replace(BF16_WM.cfg, fuse_action_rows=False),
                                   WM.spec)
# A hand's action width (20 columns: 20 multiply-adds per hidden unit, unrolled).
WIDE_ACTION_WM = WorldModel(WM.cfg, EnvSpec(2, 6, 20, 100))


@pytest.mark.parametrize("wm,pessimism", [(WM, 0.0), (ENSEMBLE_WM, 1.5), (UNPADDED_WM, 0.0),
                                          (SPLIT_WM, 0.0), (UNSTACKED_WM, 0.0),
                                          (UNSTACKED_ENSEMBLE_WM, 1.5), (BF16_WM, 0.0),
                                          (JOINED_ACTION_ENSEMBLE_WM, 1.5),
                                          (JOINED_ACTION_BF16_WM, 0.0),
                                          (WIDE_ACTION_WM, 0.0)],
                         ids=["one_reward_head", "pessimistic_reward_heads", "unpadded_inputs",
                              "split_first_layer", "unstacked", "unstacked_reward_heads",
                              "bf16_activations", "joined_action_rows_reward_heads",
                              "joined_action_rows_bf16", "wide_actions"])
def test_folded_fast_path_equals_public_methods(wm, pessimism):
    """The shared-input folding computes the same functions as WorldModel's methods, with
    the paper's single reward head, with a pessimistic ensemble of heads, with unpadded
    network inputs (the others are padded, the default), with split first layers and with
    every planner network on its own (one head, and the pessimistic ensemble; the others
    stack them, the default), with bf16 activations (to bf16's rounding), and with the
    stacked first layers' action rows in one matmul over the joined ``[z, a]`` (the others
    add them as multiply-adds, ``fuse_action_rows``, the default), and with a hand's 20
    action columns."""
    from seqwm_jax.folding import folded_model, generic_model
    from seqwm_jax.planner import _actor_rollouts, _broadcast, _sequence_values

    d_m = wm.msg_size
    p = jax.tree.map(lambda x: x[1], make_team(wm))
    obs = jax.random.normal(jax.random.key(8), (6,))
    e = jax.random.uniform(jax.random.key(9), (H + 1, d_m))
    acts = jax.random.uniform(jax.random.key(10), (16, H, wm.spec.action_size), minval=-1,
                              maxval=1)
    k = jax.random.key(11)

    @jax.jit
    def run(p, obs, e, acts):
        out = []
        for make in (folded_model, generic_model):
            m = make(wm, p, obs, e, k, pessimism)
            out.append((_sequence_values(m, acts, 0.9, k), _actor_rollouts(m, 4, H, k),
                        _broadcast(m, acts[0], k)))
        return out

    fast, slow = run(p, obs, e, acts)
    assert float(jnp.std(fast[0])) > 1e-3                   # the values are not degenerate
    # bf16: the two paths round apart by up to ~0.06 on values of spread ~0.9 (either Mish
    # form); a wrong fold moves them by the spread.
    atol, rtol = (8e-2, 3e-2) if wm.cfg.activation_dtype == "bfloat16" else (1e-4, 1e-4)
    for f, s in zip(jax.tree.leaves(fast), jax.tree.leaves(slow), strict=True):
        np.testing.assert_allclose(f, s, atol=atol, rtol=rtol)
    if pessimism:  # and the penalty is there: the pessimistic values lie below the mixture's
        plain = jax.jit(lambda p: _sequence_values(generic_model(wm, p, obs, e, k), acts,
                                                   0.9, k))(p)
        assert float(jnp.min(plain - fast[0])) > 1e-3


def _weights_cast_in_loops(closed_jaxpr) -> list[tuple[int, ...]]:
    """Shapes of the loop-invariant arrays (ndim >= 2: weights) that a ``while`` or ``scan``
    body converts to bf16, each trip; invariance is followed through calls and the ops it
    feeds (a reshaped or concatenated kernel is still a kernel)."""
    from jax.extend.core import Literal, jaxprs_in_params

    found = []

    def walk(jaxpr, invariant):
        for eqn in jaxpr.eqns:
            ins = [v for v in eqn.invars if not isinstance(v, Literal)]
            if eqn.primitive.name == "convert_element_type" and ins[0] in invariant \
                    and ins[0].aval.ndim >= 2 and eqn.params["new_dtype"] == jnp.bfloat16:
                found.append(tuple(ins[0].aval.shape))
            if eqn.primitive.name in ("while", "scan"):
                body, n = ((eqn.params["body_jaxpr"], eqn.params["body_nconsts"])
                           if eqn.primitive.name == "while"
                           else (eqn.params["jaxpr"], eqn.params["num_consts"]))
                walk(body.jaxpr, set(body.jaxpr.invars[:n]))
            else:
                for sub in jaxprs_in_params(eqn.params):
                    if len(sub.invars) == len(eqn.invars):
                        walk(sub, {s for s, v in zip(sub.invars, eqn.invars, strict=True)
                                   if isinstance(v, Literal) or v in invariant})
            if ins and all(v in invariant for v in ins):
                invariant.update(eqn.outvars)

    walk(closed_jaxpr.jaxpr, set())
    return found


@pytest.mark.parametrize("wm", [BF16_WM, dataclasses.replace(
    BF16_WM, cfg=dataclasses.replace(BF16_WM.cfg, stack_planner_networks=False))],
    ids=["stacked", "unstacked"])
def test_bf16_planner_casts_weights_outside_its_loops(wm):
    """With bf16 activations every weight the MPPI loop multiplies by is cast once per agent
    and control step, before the loops: the drawn critic heads' weights are per team in a
    batched planner, and XLA left their converts inside the loop (docs/PERFORMANCE.md,
    forty-second session). Checked on the program handed to XLA; the loops do convert
    activations (the samples change every trip)."""
    team = make_team(wm)
    st = init_planner_state(wm, CFG)
    jaxpr = jax.make_jaxpr(lambda t, s, o, k: plan(wm, CFG, t, s, o, k, 0.99))(
        team, st, jnp.zeros((2, 6)), jax.random.key(0))
    assert _weights_cast_in_loops(jaxpr) == []


def _feature_joins(closed_jaxpr, widths: set[int]) -> int:
    """How many ``concatenate`` or ``pad`` ops, anywhere in the program (loop bodies and
    calls included), write rows of features ``(rows, width)`` with a width in ``widths`` (the
    message trajectories, ``(H+1, n, d_z + A)``, are not rows)."""
    from jax.extend.core import jaxprs_in_params

    def count(jaxpr):
        n = 0
        for eqn in jaxpr.eqns:
            if eqn.primitive.name in ("concatenate", "pad"):
                shape = eqn.outvars[0].aval.shape
                n += len(shape) == 2 and shape[-1] in widths
            n += sum(count(sub) for sub in jaxprs_in_params(eqn.params))
        return n

    return count(closed_jaxpr.jaxpr)


def test_fused_action_rows_join_no_sample_inputs():
    """With ``fuse_action_rows`` (the default) no per-sample ``[z, a]`` (nor ``a`` alone) is
    concatenated or padded for the stacked networks' first layers, in the model steps and
    the critic alike: the action's rows are multiply-adds, so no such array is written
    between kernels. Without it they are joined (at the widths of WM's inputs: [z, a] 18,
    padded 24; a padded 8)."""
    widths = {18, 24, 8}
    joined = dataclasses.replace(WM, cfg=dataclasses.replace(WM.cfg, fuse_action_rows=False))

    def joins(wm):
        jaxpr = jax.make_jaxpr(lambda t, s, o, k: plan(wm, CFG, t, s, o, k, 0.99))(
            make_team(wm), init_planner_state(wm, CFG), jnp.zeros((2, 6)), jax.random.key(0))
        return _feature_joins(jaxpr, widths)

    assert joins(joined) >= 3 and joins(WM) == 0, (joins(joined), joins(WM))


def test_traces_once():
    wm, params, obs = bowl()
    cfg = bcfg(iterations=2)
    st = init_planner_state(wm, cfg)
    before = TRACES["n"]
    st = plan(wm, cfg, params, st, obs, jax.random.key(0), 0.99)[1]
    traced = TRACES["n"] - before
    assert traced > 0
    for i in range(4):  # new values of every traced argument: no retrace
        st = plan(wm, cfg, params, st, obs + i, jax.random.key(i), 0.9 + 0.01 * i)[1]
    assert TRACES["n"] - before == traced


def test_shape_errors_name_the_problem(team):
    st = init_planner_state(WM, CFG)
    key = jax.random.key(0)
    with pytest.raises(ValueError, match=r"obs .*\(2, 6\).*got \(3, 6\)"):
        plan(WM, CFG, team, st, jnp.zeros((3, 6)), key, 0.99)
    three = jax.tree.map(lambda x: jnp.concatenate([x, x[:1]]), team)
    with pytest.raises(ValueError, match=r"leading agent axis of size num_agents=2"):
        plan(WM, CFG, three, st, jnp.zeros((2, 6)), key, 0.99)
    with pytest.raises(ValueError, match=r"state.mean has shape"):
        plan(WM, CFG, team, init_planner_state(WM, dataclasses.replace(CFG, horizon=4)),
             jnp.zeros((2, 6)), key, 0.99)
    with pytest.raises(ValueError, match=r"order must be an integer permutation of shape"):
        plan(WM, CFG, team, st, jnp.zeros((2, 6)), key, 0.99, order=jnp.arange(3))
    with pytest.raises(ValueError, match=r"single PRNG key"):
        plan(WM, CFG, team, st, jnp.zeros((2, 6)), jax.random.split(key, 2), 0.99)
    assert isinstance(st, PlannerState)


def test_sequence_values_is_the_objective_mppi_maximises():
    # Bowl: the target sequence scores 0; a constant offset δ costs scale·|δ|² per step,
    # discounted from the second step on (Eq. 6 with Q = 0).
    from seqwm_jax.message import empty
    from seqwm_jax.planner import sequence_values

    wm, params, obs = bowl()
    p = jax.tree.map(lambda x: x[0], params)
    msg = empty(3, wm.cfg.latent_dim, A, (H + 1,))
    target = jnp.asarray(TARGET)
    plans = jnp.stack([target, target + 0.1, target - 0.2])
    values = sequence_values(wm, p, obs[0], msg, plans, 0.9, jax.random.key(0))
    per_step = -wm.scale * np.array([0.0, 2 * 0.1**2, 2 * 0.2**2])
    np.testing.assert_allclose(np.asarray(values), per_step * (1 + 0.9 + 0.81), rtol=1e-5)


def test_value_optimism_adds_half_the_head_disagreement_and_only_in_training(team):
    from seqwm_jax.message import empty
    from seqwm_jax.planner import optimistic_value, sequence_values

    pair = jnp.array([[1.0, -2.0], [3.0, -1.0]])
    np.testing.assert_allclose(optimistic_value(pair, 0.0), [2.0, -1.5])
    np.testing.assert_allclose(optimistic_value(pair, 1.0), [3.0, -1.0])  # the larger head

    p = jax.tree.map(lambda x: x[0], team)
    msg = empty(2, WM.cfg.latent_dim, A, (H + 1,))
    acts = jax.random.uniform(jax.random.key(3), (16, H, A), minval=-1, maxval=1)
    obs, key = jax.random.normal(jax.random.key(4), (6,)), jax.random.key(5)
    v0, v1, v2 = (sequence_values(WM, p, obs, msg, acts, 0.9, key, optimism=k)
                  for k in (0.0, 1.0, 2.0))
    bonus = np.asarray(v1 - v0)
    assert bonus.min() >= -1e-6 and bonus.max() > 1e-4  # the random heads disagree
    np.testing.assert_allclose(v2 - v0, 2 * bonus, atol=1e-5)

    optimistic = dataclasses.replace(CFG, value_optimism=1.0)
    st = init_planner_state(WM, CFG)
    o = jnp.zeros((2, 6))
    greedy = plan(WM, CFG, team, st, o, key, 0.99)[0]
    np.testing.assert_array_equal(plan(WM, optimistic, team, st, o, key, 0.99)[0], greedy)
    explored = plan(WM, optimistic, team, st, o, key, 0.99, train=True)[0]
    assert not np.allclose(explored, plan(WM, CFG, team, st, o, key, 0.99, train=True)[0])
    with pytest.raises(ValueError, match="value_optimism"):
        dataclasses.replace(CFG, value_optimism=-0.5)
