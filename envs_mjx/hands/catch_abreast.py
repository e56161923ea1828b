"""CatchAbreast: two hands side by side pass the egg sideways (Bi-DexHands
``ShadowHandCatchAbreast``).

Hands at (0, -0.55, 0.5) and (0, -1.15, 0.5), fingers along -x and tilted by +-0.3925 rad
(IsaacGym ``from_euler_zyx(0, +-0.3925, -1.57)``), floating bases. The egg starts in hand 0 at
(-0.39, -0.55, 0.54) with a random orientation; the goal is the same point shifted to hand 1,
(-0.39, -1.15, 0.54), with a random orientation. Actions: base force/torque (6) + 20 servo
targets per hand; ``base_force`` 833 N and ``base_torque`` 16.7 N m at |a| = 1 (Bi-DexHands
``transition_scale`` 0.5, ``orientation_scale`` 1 at dt = 1/60). Episode: 150 steps (2.5 s).
Reward, success, failure: ``envs_mjx.hands.egg`` (distance weight 50; failure when the egg
falls below 0.2 m or a palm drifts > 0.1 m from its spawn).
"""

from __future__ import annotations

from dataclasses import dataclass

from envs_mjx.hands import assets
from envs_mjx.hands.egg import EggTaskConfig, EggTaskEnv


@dataclass(frozen=True)
class CatchAbreastConfig(EggTaskConfig):
    """CatchAbreast options (defaults: Bi-DexHands' ShadowHandCatchAbreast.yaml)."""

    dist_reward_scale: float = 50.0
    """Weight of the distance inside the exponent."""
    base_force: float = 1.0 / 60.0 * 0.5 * 1e5
    """Base force at |a| = 1, N."""
    base_torque: float = 1.0 / 60.0 * 1.0 * 1e3
    """Base torque at |a| = 1, N m."""
    fall_height: float = 0.2
    """Failure below this egg height, m."""


class CatchAbreast(EggTaskEnv):
    """``hands_catch_abreast``: 2 agents x 26 actions, floating bases."""

    config_cls = CatchAbreastConfig
    config: CatchAbreastConfig
    default_episode_steps = 150
    placements = (
        assets.HandPlacement(
            (0.0, -0.55, 0.5), tuple(assets.euler_zyx_quat(0.0, 0.3925, -1.57)), floating=True
        ),
        assets.HandPlacement(
            (0.0, -1.15, 0.5), tuple(assets.euler_zyx_quat(0.0, -0.3925, -1.57)), floating=True
        ),
    )
    egg_pos = (-0.39, -0.55, 0.54)
    goal_pos = (-0.39, -1.15, 0.54)
