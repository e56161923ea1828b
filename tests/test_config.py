"""Config validation (SPEC §6): a misspelled or out-of-range option raises a ValueError that
names it."""

import pytest

from seqwm_jax.config import Config, TrainConfig, env_overrides, preset


@pytest.mark.parametrize("override, named", [
    ({"planner.iteratons": 2}, "planner.iteratons"),  # misspelled nested field
    ({"trian.num_envs": 2}, "trian.num_envs"),  # misspelled section
    ({"train.num_envs": 0}, "TrainConfig.num_envs"),
    ({"train.num_seeds": 0}, "TrainConfig.num_seeds"),
    ({"train.matmul_precision": "bf16"}, "TrainConfig.matmul_precision"),
    ({"planner.cutoff_ratio": 0.7}, "PlannerConfig.cutoff_ratio"),
    ({"planner.num_elites": 10_000}, "PlannerConfig.num_elites"),
    ({"model.message_mode": "broadcast"}, "message_mode"),
    ({"model.two_hot_space": "linear"}, "WorldModelConfig.two_hot_space"),
    ({"model.num_reward_heads": 0}, "WorldModelConfig.num_reward_heads"),
    ({"model.input_pad_multiple": 0}, "WorldModelConfig.input_pad_multiple"),
    ({"model.activation_dtype": "float16"}, "WorldModelConfig.activation_dtype"),
    ({"planner.reward_pessimism": -1.0}, "PlannerConfig.reward_pessimism"),
    ({"planner.reward_pessimism": 1.0}, "WorldModelConfig.num_reward_heads"),  # needs 2+ heads
])
def test_bad_option_names_the_field(override, named):
    with pytest.raises(ValueError, match=named.replace(".", r"\.")):
        preset("smoke").with_(**override)


def test_unknown_preset_lists_the_valid_ones():
    with pytest.raises(ValueError, match="valid presets: \\['default', 'smoke'\\]"):
        preset("tiny")


def test_env_options_parse_literals_and_reject_bad_syntax():
    cfg = Config(env_options=("n_agents=3", "mode=hard"))
    assert env_overrides(cfg) == {"n_agents": 3, "mode": "hard"}
    with pytest.raises(ValueError, match="NAME=VALUE"):
        Config(env_options=("n_agents",))


def test_valid_overrides_land_in_a_new_frozen_config():
    base = preset("smoke")
    cfg = base.with_(**{"train.num_seeds": 3, "train.matmul_precision": "BF16_BF16_F32"})
    assert (cfg.train.num_seeds, cfg.train.matmul_precision) == (3, "BF16_BF16_F32")
    assert base.train.num_seeds == TrainConfig().num_seeds == 1  # the original is unchanged


def test_a_saved_config_keeps_the_shapes_it_was_trained_with():
    """A run saved before ``input_pad_multiple`` (``layer_norm``, ``stack_planner_networks``,
    ``mish``, ``fuse_action_rows``) existed trained unpadded networks (flax's LayerNorm,
    unstacked planner networks, ``jax.nn.mish``, joined ``[z, a]``), so loading its config.json
    gives 1 ('fast', False, 'tanh_softplus', False), not today's default; a saved value is
    kept."""
    from seqwm_jax.train import config_from_json, config_to_json

    saved = config_to_json(preset("smoke"))
    assert config_from_json(saved) == preset("smoke")
    for field, today, saved_before in (("input_pad_multiple", 8, 1),
                                       ("layer_norm", "two_pass", "fast"),
                                       ("stack_planner_networks", True, False),
                                       ("mish", "rational", "tanh_softplus"),
                                       ("fuse_action_rows", True, False)):
        del saved["model"][field]
        assert getattr(preset("smoke").model, field) == today, field
        assert getattr(config_from_json(saved).model, field) == saved_before, field
