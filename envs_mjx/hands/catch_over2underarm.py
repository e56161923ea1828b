"""CatchOver2Underarm: hand 0 throws the egg from above to hand 1, which catches it palm up
(Bi-DexHands ``ShadowHandCatchOver2Underarm``).

Hand 0 at (0, 0, 0.5) turned ``from_euler_zyx(1.57 + 0.1, 3.14, 0)`` (fingers up), hand 1
at (0, -0.8, 0.5) turned by pi about z (palm up, fingers toward hand 0); floating bases. The
egg starts at (0, 0.05, 1.0) with a random orientation, the goal is over hand 1's palm at
(0, -0.4, 0.55) (random orientation). Actions: base force/torque (6) + 20 servo targets;
``base_force`` 167 N, ``base_torque`` 33 N m at |a| = 1 (``transition_scale`` 0.1,
``orientation_scale`` 2; the task's yaml is not in the upstream repository, these values come
from a fork of it). Episode: 75 steps (1.25 s). Reward, success, failure:
``envs_mjx.hands.egg`` (distance weight 20; failure when the egg falls below 0.3 m or a palm
drifts > 0.1 m from its spawn).
"""

from __future__ import annotations

from dataclasses import dataclass

from envs_mjx.hands import assets
from envs_mjx.hands.egg import EggTaskConfig, EggTaskEnv


@dataclass(frozen=True)
class CatchOver2UnderarmConfig(EggTaskConfig):
    """CatchOver2Underarm options (defaults after Bi-DexHands)."""

    dist_reward_scale: float = 20.0
    """Weight of the distance inside the exponent."""
    base_force: float = 1.0 / 60.0 * 0.1 * 1e5
    """Base force at |a| = 1, N."""
    base_torque: float = 1.0 / 60.0 * 2.0 * 1e3
    """Base torque at |a| = 1, N m."""
    fall_height: float = 0.3
    """Failure below this egg height, m."""


class CatchOver2Underarm(EggTaskEnv):
    """``hands_catch_over2underarm``: 2 agents x 26 actions, floating bases."""

    config_cls = CatchOver2UnderarmConfig
    config: CatchOver2UnderarmConfig
    default_episode_steps = 75
    placements = (
        assets.HandPlacement(
            (0.0, 0.0, 0.5), tuple(assets.euler_zyx_quat(1.57 + 0.1, 3.14, 0.0)), floating=True
        ),
        assets.HandPlacement(
            (0.0, -0.8, 0.5), tuple(assets.euler_zyx_quat(0.0, 0.0, 3.1415)), floating=True
        ),
    )
    egg_pos = (0.0, 0.05, 1.0)
    goal_pos = (0.0, -0.4, 0.55)
