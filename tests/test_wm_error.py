"""experiments/wm_error.py: the measured errors see exactly what each message mode passes."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import FAST_COMPILE

from experiments.wm_error import open_loop_predictions, prediction_errors
from seqwm_jax.agent import make_agent
from seqwm_jax.config import preset
from seqwm_jax.types import Batch
from seqwm_jax.world_model import EnvSpec

SPEC = EnvSpec(num_agents=2, obs_size=6, action_size=2, episode_length=50)
H, B = 4, 16


def _batch(key, first_agent_actions=None):
    k_obs, k_act, k_rew = jax.random.split(key, 3)
    action = jax.random.uniform(k_act, (H, B, 2, 2), minval=-1, maxval=1)
    if first_agent_actions is not None:
        action = action.at[:, :, 0].set(first_agent_actions)
    return Batch(obs=jax.random.normal(k_obs, (H + 1, B, 2, 6)), action=action,
                 reward=jax.random.normal(k_rew, (H, B)), terminated=jnp.zeros((H, B)),
                 truncated=jnp.zeros((H, B)))


@pytest.mark.parametrize("mode", ["seq", "dec"])
def test_the_second_agent_sees_the_first_agents_actions_only_through_seq(mode):
    cfg = preset("smoke").with_(**{"model.message_mode": mode})
    wm, agent = make_agent(cfg, SPEC, jax.random.key(0))
    key, order = jax.random.key(1), jnp.arange(2)
    errors = jax.jit(prediction_errors, static_argnums=(0, 1))  # one compile for both calls
    base = errors(wm, cfg.update, agent.params, _batch(key), order, key)
    moved = errors(wm, cfg.update, agent.params, _batch(key, first_agent_actions=-0.9),
                   order, key)
    assert base["reward"].shape == base["dynamics"].shape == (2, H)
    # Position 0 rolls out with its own (changed) actions in every mode. (Dynamics only: the
    # reward head starts zero-initialised, so a fresh model's reward error is just |r|.)
    assert not np.allclose(base["dynamics"][0], moved["dynamics"][0])
    second_changed = not np.allclose(base["dynamics"][1], moved["dynamics"][1], atol=0, rtol=0)
    assert second_changed == (mode == "seq"), (mode, base["dynamics"][1], moved["dynamics"][1])


def test_several_reward_heads_report_their_spread():
    cfg = preset("smoke").with_(**{"model.num_reward_heads": 3})
    wm, agent = make_agent(cfg, SPEC, jax.random.key(0))
    rng = np.random.default_rng(0)  # the heads start at zero: make them differ
    params = {**agent.params, "reward": jax.tree.map(
        lambda x: x + 0.3 * rng.standard_normal(x.shape).astype(np.float32),
        agent.params["reward"])}
    key = jax.random.key(1)
    pred = jax.jit(open_loop_predictions, static_argnums=(0, 1), compiler_options=FAST_COMPILE)(
        wm, cfg.update, params, _batch(key), jnp.arange(2), key)
    assert pred["reward_spread"].shape == pred["reward"].shape == (2, H, B)
    assert float(pred["reward_spread"].min()) > 0.0
