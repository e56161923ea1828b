"""Over: hand 0 throws the egg over to hand 1 (Bi-DexHands ``ShadowHandOver``).

Two fixed-base hands 1 m apart face each other palm up (hand 0 at (0, 0, 0.5), hand 1 at
(0, -1, 0.5) turned by pi about z); the egg starts on hand 0's fingers at (0, -0.39, 0.54)
(+-1 cm, random orientation) and must reach the goal over hand 1's palm at (0, -0.64, 0.54)
(random orientation). Actions: 20 servo targets per hand (fixed bases). Episode: 75 steps
(1.25 s at 60 Hz). Reward, success, failure: see ``envs_mjx.hands.egg`` (distance weight 50,
failure when the egg falls below 0.2 m). Bi-DexHands also draws the joints' reset positions
within 0.2 of their half range (``reset_dof_noise``).
"""

from __future__ import annotations

from dataclasses import dataclass

from envs_mjx.hands import assets
from envs_mjx.hands.egg import EggTaskConfig, EggTaskEnv


@dataclass(frozen=True)
class OverConfig(EggTaskConfig):
    """Over options (defaults: Bi-DexHands' ShadowHandOver.yaml)."""

    dist_reward_scale: float = 50.0
    """Weight of the distance inside the exponent."""
    reset_dof_noise: float = 0.2
    """Joint-position noise at reset (fraction of the half range)."""
    reset_object_noise: float = 0.01
    """Egg position noise at reset, m."""
    fall_height: float = 0.2
    """Failure below this egg height, m."""


class Over(EggTaskEnv):
    """``hands_over``: 2 agents x 20 actions, fixed bases."""

    config_cls = OverConfig
    config: OverConfig
    default_episode_steps = 75
    placements = (
        assets.HandPlacement((0.0, 0.0, 0.5), (1.0, 0.0, 0.0, 0.0), floating=False),
        assets.HandPlacement(
            (0.0, -1.0, 0.5), tuple(assets.euler_zyx_quat(0.0, 0.0, 3.1415)), floating=False
        ),
    )
    egg_pos = (0.0, -0.39, 0.54)
    goal_pos = (0.0, -0.64, 0.54)
