"""Agent-wise world models and the message channel (paper §4.1; SPEC §2.1).

What crosses between agents, and what does not: predictions flow only from predecessors to
successors (``seq``), nowhere (``dec``) or everywhere (``cen``); no gradient crosses the channel.
Three agents, tiny sizes, every function jitted once per message mode.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import FAST_COMPILE

from seqwm_jax import agent as A
from seqwm_jax import math, message
from seqwm_jax.config import UpdateConfig, WorldModelConfig
from seqwm_jax.losses import reward_loss
from seqwm_jax.types import Batch
from seqwm_jax.world_model import EnvSpec, WorldModel, agent_params

SPEC = EnvSpec(num_agents=3, obs_size=5, action_size=2, episode_length=40)
UCFG = UpdateConfig(batch_size=8, horizon=3, lr=1e-3)
H, B = UCFG.horizon, UCFG.batch_size


def model_cfg(mode: str) -> WorldModelConfig:
    return WorldModelConfig(latent_dim=16, mlp_dim=32, num_q=2, num_bins=21, message_mode=mode)


@functools.cache
def fns(mode: str):
    """Jitted team rollout and (seq) per-agent losses with their gradient."""
    wm = WorldModel(model_cfg(mode), SPEC)

    def losses(team, msg_team, batch, order, i, key):
        """Agent i's losses: its params from ``team``, messages built with ``msg_team``."""
        msgs = A.build_messages(wm, UCFG, msg_team, batch, order, key)
        p = agent_params(team, i)
        out = A.agent_losses(wm, UCFG, p, p["critic"], jnp.ones(()), batch, i, msgs, order,
                             key)
        return out["model_loss"] + out["actor_loss"], out

    def rollout(params, obs0, act, order):
        return A.team_rollout(wm, params, obs0, act, order)

    # One compiled program for values and gradients w.r.t. both the agent's parameters and the
    # parameters that built its messages (their sum is the gradient when the two are tied).
    return {"wm": wm, "rollout": jax.jit(rollout, compiler_options=FAST_COMPILE),
            "losses": jax.jit(jax.value_and_grad(losses, argnums=(0, 1), has_aux=True),
                              compiler_options=FAST_COMPILE),
            "raw_rollout": rollout}


@pytest.fixture(scope="module")
def team():
    # Message mode does not change parameter shapes: one team serves every mode.
    # Run once: compiled without backend optimisation (1.6 s against 8.6 s on 2 cores).
    return jax.jit(WorldModel(model_cfg("seq"), SPEC).init_team,
                   compiler_options=FAST_COMPILE)(jax.random.key(0))


@pytest.fixture(scope="module")
def batch():
    k = jax.random.split(jax.random.key(1), 3)
    t = UCFG.horizon + UCFG.n_step - 1
    return Batch(obs=jax.random.normal(k[0], (t + 1, B, 3, 5)),
                 action=jax.random.uniform(k[1], (t, B, 3, 2), minval=-1, maxval=1),
                 reward=jax.random.normal(k[2], (t, B)), terminated=jnp.zeros((t, B)),
                 truncated=jnp.zeros((t, B)))


def changed(batch: Batch, agent: int) -> Batch:
    """The batch with agent ``agent``'s observations and actions replaced (host-side numpy:
    no compilation)."""
    obs, act = np.array(batch.obs), np.array(batch.action)
    obs[:, :, agent] = np.cos(3.0 * obs[:, :, agent] + 1.0)
    act[:, :, agent] = -0.9 * act[:, :, agent]
    return batch.replace(obs=jnp.asarray(obs), action=jnp.asarray(act))


def predictions(mode, team, batch, order):
    latents, logits = fns(mode)["rollout"](team, batch.obs[0], batch.action[:H],
                                           jnp.asarray(order))
    return np.asarray(latents), np.asarray(logits)


def same_agent(a, b, i) -> bool:
    return all(np.array_equal(x[:, :, i], y[:, :, i]) for x, y in zip(a, b, strict=True))


def perturb(team, agent: int, scale: float = 0.05):
    """Agent ``agent``'s parameters shifted by a fixed pattern (numpy, no compilation)."""
    def bump(x):
        x = np.array(x)
        x[agent] += scale * np.sin(np.arange(x[agent].size) * 1.7 + 0.3).reshape(x[agent].shape)
        return jnp.asarray(x)
    return jax.tree.map(bump, team)


# ------------------------------------------------------------------ message flow
@pytest.mark.parametrize("order", [(0, 1, 2), (2, 0, 1)])
def test_seq_predictions_depend_on_predecessors_only(team, batch, order):
    base = predictions("seq", team, batch, order)
    first, middle, last = order
    # A successor's data leaves its predecessors' predictions unchanged.
    after = predictions("seq", team, changed(batch, last), order)
    assert same_agent(base, after, first) and same_agent(base, after, middle)
    assert not same_agent(base, after, last)
    # A predecessor's data changes every successor's predictions (through the message).
    after = predictions("seq", team, changed(batch, first), order)
    assert not same_agent(base, after, middle) and not same_agent(base, after, last)
    # Step 0's latent is the agent's own encoding: no message enters the encoder.
    np.testing.assert_array_equal(base[0][0, :, middle], after[0][0, :, middle])


def test_dec_nothing_crosses_and_cen_everything_does(team, batch):
    order = (0, 1, 2)
    base = predictions("dec", team, batch, order)
    after = predictions("dec", team, changed(batch, 0), order)
    assert same_agent(base, after, 1) and same_agent(base, after, 2)
    assert not same_agent(base, after, 0)
    base = predictions("cen", team, batch, order)
    after = predictions("cen", team, changed(batch, 2), order)  # the "last" agent
    assert not same_agent(base, after, 0) and not same_agent(base, after, 1)


def test_visible_slots_follow_the_order():
    wm = fns("seq")["wm"]
    order = jnp.array([1, 2, 0])
    np.testing.assert_array_equal(A.visible_slots(wm, order, 1), [0, 0, 0])
    np.testing.assert_array_equal(A.visible_slots(wm, order, 2), [0, 1, 0])
    np.testing.assert_array_equal(A.visible_slots(wm, order, 0), [0, 1, 1])
    np.testing.assert_array_equal(A.visible_slots(fns("cen")["wm"], order, 0), [0, 1, 1])
    np.testing.assert_array_equal(A.visible_slots(fns("dec")["wm"], order, 0), [0, 0, 0])


def test_message_slots_hold_predicted_latents_and_actions(team, batch):
    """build_messages (training) writes exactly the team rollout's predictions, slot j =
    (ẑ^j_{t+1}, a^j_t); the policy slots hold (D(z, â, e), â) with â in [-1, 1]."""
    wm, order = fns("seq")["wm"], jnp.array([1, 2, 0])
    msgs = jax.jit(lambda p, b, k: A.build_messages(wm, UCFG, p, b, order, k))(
        team, batch, jax.random.key(3))
    latents, _ = predictions("seq", team, batch, order)
    np.testing.assert_allclose(msgs.rollout.latent, latents[1:], atol=1e-6)
    np.testing.assert_array_equal(msgs.rollout.action, batch.action[:H])
    np.testing.assert_array_equal(msgs.rollout.mask, 1.0)
    num_pi = A.num_policy_times(UCFG.horizon, UCFG.n_step)
    assert msgs.policy.latent.shape == (num_pi, B, 3, 16)
    np.testing.assert_allclose(msgs.policy.latent.reshape(num_pi, B, 3, 2, 8).sum(-1), 1.0,
                               atol=1e-5)  # SimNorm-ed predicted latents
    assert float(jnp.max(jnp.abs(msgs.policy.action))) <= 1.0


def test_receive_drops_slots_and_zeroes_their_content():
    n, d, a = 3, 4, 2
    full = message.Message(jnp.ones((50, 40, n, d)), jnp.ones((50, 40, n, a)),
                           jnp.ones((50, 40, n)))
    msgs = A.TeamMessages(full, full)
    visible = jnp.array([1.0, 0.0, 1.0])
    roll, _ = jax.jit(lambda m, k: A.receive(m, visible, k, 0.3))(msgs, jax.random.key(0))
    np.testing.assert_array_equal(roll.mask[..., 1], 0.0)
    kept = float(roll.mask[..., [0, 2]].mean())
    assert abs(kept - 0.7) < 0.03
    np.testing.assert_array_equal(roll.latent[..., 0], roll.mask)  # dropped slots are zero
    np.testing.assert_array_equal(roll.action[..., 1], roll.mask)


# ------------------------------------------------------- no gradient across agents
def test_gradient_wrt_other_agents_is_exactly_zero(team, batch):
    order, key = jnp.array([0, 1, 2]), jax.random.key(4)
    (_, out), (g_own, g_msg) = fns("seq")["losses"](team, team, batch, order, 2, key)
    assert float(out["model_loss"]) > 0  # the last agent reads both others' messages
    g = jax.tree.map(jnp.add, g_own, g_msg)  # total gradient with messages built from `team`
    for j in (0, 1):
        assert all(np.all(np.asarray(x[j]) == 0.0) for x in jax.tree.leaves(g)), j
    assert any(np.any(np.asarray(x[2]) != 0.0) for x in jax.tree.leaves(g))
    assert all(np.all(np.asarray(x) == 0.0) for x in jax.tree.leaves(g_msg))


def test_gradient_isolation_comes_from_the_channel(team, batch, monkeypatch):
    """The previous test can fail: without the channel's stop_gradient, agent 2's predictions
    do have a gradient w.r.t. its predecessors' parameters."""
    order = jnp.array([0, 1, 2])

    def last_agent_prediction(params):
        latents, logits = fns("seq")["raw_rollout"](params, batch.obs[0], batch.action[:H],
                                                    order)
        return jnp.sum(latents[1:, :, 2] ** 2) + jnp.sum(logits[:, :, 2] ** 2)

    def as_input_without_sg(msg):
        m = msg.mask[..., None]
        slots = jnp.concatenate([msg.latent * m, msg.action * m], axis=-1)
        return jnp.concatenate([slots.reshape(*slots.shape[:-2], -1), msg.mask], axis=-1)

    monkeypatch.setattr(message, "as_input", as_input_without_sg)
    g = jax.jit(jax.grad(last_agent_prediction))(team)  # fresh trace, leaky channel
    assert any(np.any(np.asarray(x[0]) != 0.0) for x in jax.tree.leaves(g["dynamics"]))


# --------------------------------------------- other agents' parameters: only via e
def test_perturbing_another_agent_changes_nothing_in_dec(team, batch):
    """dec: agent i's predictions ignore everybody else's parameters (its update too: see
    test_update.py)."""
    bumped = perturb(team, 0)
    base = predictions("dec", team, batch, (0, 1, 2))
    after = predictions("dec", bumped, batch, (0, 1, 2))
    assert same_agent(base, after, 1) and same_agent(base, after, 2)
    assert not same_agent(base, after, 0)


def test_perturbing_a_predecessor_acts_only_through_the_message(team, batch):
    order, key = jnp.array([0, 1, 2]), jax.random.key(6)
    losses = lambda *a: fns("seq")["losses"](*a)[0][1]  # noqa: E731
    bumped = perturb(team, 0)
    base = losses(team, team, batch, order, 2, key)
    through_msg = losses(bumped, bumped, batch, order, 2, key)
    fixed_msg = losses(bumped, team, batch, order, 2, key)  # messages from the old params
    assert not np.isclose(base["model_loss"], through_msg["model_loss"], rtol=0, atol=0)
    for name in base:
        np.testing.assert_array_equal(base[name], fixed_msg[name], err_msg=name)
    # A successor's parameters reach nobody before it.
    bumped_last = perturb(team, 2)
    for i in (0, 1):
        a = losses(team, team, batch, order, i, key)
        b = losses(bumped_last, bumped_last, batch, order, i, key)
        for name in a:
            np.testing.assert_array_equal(a[name], b[name], err_msg=f"agent {i} {name}")


def test_q_value_uses_two_distinct_random_heads():
    """q_value evaluates only two heads; the values equal the all-heads Q at a uniformly drawn
    pair of distinct heads (mean for 'avg', min for 'min')."""
    wm = WorldModel(WorldModelConfig(latent_dim=16, mlp_dim=32, num_q=5, num_bins=21), SPEC)
    critic = jax.jit(wm.init)(jax.random.key(0))["critic"]
    rng = np.random.default_rng(0)  # heads start at zero (TD-MPC2): make them differ
    critic = jax.tree.map(lambda x: jnp.asarray(x + 0.3 * rng.standard_normal(x.shape),
                                                jnp.float32), critic)
    z = jax.nn.softmax(jax.random.normal(jax.random.key(1), (6, 16)))
    a = jnp.zeros((6, 2))
    e = jnp.zeros((6, wm.msg_size))

    @jax.jit
    def evaluate(critic, keys):
        draw = jax.vmap(lambda k: jnp.stack([wm.q_value(critic, z, a, e, k, "avg"),
                                             wm.q_value(critic, z, a, e, k, "min")]))
        return wm.to_scalar(wm.Q(critic, z, a, e)), draw(keys)  # (5, 6), (K, 2, 6)

    every, values = map(np.asarray, evaluate(critic, jax.random.split(jax.random.key(2), 100)))
    seen = set()
    for avg, low in values:
        pairs = [(i, j) for i in range(5) for j in range(i + 1, 5)
                 if np.allclose(avg, (every[i] + every[j]) / 2, rtol=1e-5, atol=1e-5)]
        assert len(pairs) == 1
        i, j = pairs[0]  # the same heads through two programs: float32 rounding apart
        np.testing.assert_allclose(low, np.minimum(every[i], every[j]), rtol=1e-5, atol=1e-5)
        seen.add(pairs[0])
    assert len(seen) == 10  # every pair of distinct heads gets drawn


@pytest.mark.parametrize("space", ["symlog", "value"])
def test_the_two_hot_space_reads_its_own_encoding(space):
    # Reward and Q heads read and train in one space: a head whose softmax is the encoding
    # of y reads y, and its soft CE there is at its minimum (the encoding's entropy).
    cfg = WorldModelConfig(latent_dim=16, mlp_dim=32, num_q=2, num_bins=21, two_hot_space=space)
    wm = WorldModel(cfg, SPEC)
    encode = math.two_hot_linear if space == "value" else math.two_hot
    y = jnp.array([-61.0, -2.0, 0.3, 25.0])
    target = encode(y, cfg.num_bins, cfg.vmin, cfg.vmax)
    logits = jnp.log(target + 1e-30)
    np.testing.assert_allclose(jax.jit(wm.to_scalar)(logits), y, rtol=1e-4)
    entropy = -jnp.sum(jnp.where(target > 0, target * jnp.log(target), 0.0), axis=-1)
    np.testing.assert_allclose(jax.jit(wm.soft_ce)(logits, y), entropy, atol=1e-5)


def test_reward_heads_mix_into_the_reward_and_their_spread_is_the_pessimism():
    """Several reward heads: ``reward`` is their mixture (its expected bin is the mean of
    theirs), ``reward_value`` subtracts beta times their spread, and the reward loss trains
    each head on the same targets."""
    cfg = WorldModelConfig(latent_dim=16, mlp_dim=32, num_q=2, num_bins=21, num_reward_heads=3)
    wm = WorldModel(cfg, SPEC)
    p = jax.jit(wm.init, compiler_options=FAST_COMPILE)(jax.random.key(0))
    rng = np.random.default_rng(0)  # heads start at zero (TD-MPC2): make them differ
    p["reward"] = jax.tree.map(lambda x: jnp.asarray(x + 0.3 * rng.standard_normal(x.shape),
                                                     jnp.float32), p["reward"])
    z = jax.nn.softmax(jax.random.normal(jax.random.key(1), (4, 6, 16)))
    a, e = jnp.zeros((4, 6, 2)), jnp.zeros((4, 6, wm.msg_size))
    target = jnp.linspace(-2.0, 1.0, 24).reshape(4, 6)

    @functools.partial(jax.jit, compiler_options=FAST_COMPILE)
    def evaluate(p):
        heads = wm.reward_heads(p, z, a, e)
        loss = reward_loss(wm, heads, target, 1.0)
        return (heads, wm.reward(p, z, a, e), wm.reward_value(p, z, a, e),
                wm.reward_value(p, z, a, e, pessimism=2.0), loss)

    heads, mixture, mean_value, pessimistic, loss = evaluate(p)
    assert heads.shape == (3, 4, 6, 21) and mixture.shape == (4, 6, 21)
    centre = lambda logits: jnp.sum(jax.nn.softmax(logits) * math.bin_centers(21, -10, 10), -1)  # noqa: E731
    np.testing.assert_allclose(centre(mixture), centre(heads).mean(0), atol=1e-5)
    spread = np.std(np.asarray(wm.to_scalar(heads)), axis=0)
    assert spread.min() > 1e-3
    np.testing.assert_allclose(pessimistic, mean_value - 2.0 * spread, rtol=1e-5)
    per_head = [float(jnp.mean(wm.soft_ce(h, target))) for h in heads]
    np.testing.assert_allclose(loss, np.mean(per_head), rtol=1e-5)
