"""Arena builders and observation features shared by the Multi-Quad tasks.

Walls that bound an arena are MuJoCo planes (half-spaces: nothing can tunnel through them, one
plane-box contact group per robot); walls with openings are boxes on a mocap body so the opening
can be moved per episode without recompiling. Features are vectorised over the agent axis.
"""

from __future__ import annotations

from collections.abc import Sequence

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from envs_mjx.base import wrap_angle

WALL_HALF_HEIGHT = 0.4
WALL_RGBA = (0.55, 0.55, 0.6, 1.0)
ROBOT_RGBA = (
    (0.85, 0.2, 0.2, 1.0),
    (0.2, 0.35, 0.85, 1.0),
    (0.2, 0.7, 0.3, 1.0),
    (0.85, 0.6, 0.1, 1.0),
    (0.6, 0.2, 0.7, 1.0),
)


def new_spec(name: str, extent: float = 6.0) -> mujoco.MjSpec:
    """An empty scene: visual floor (no contacts unless paired), a light and a top camera."""
    spec = mujoco.MjSpec()
    spec.modelname = name
    spec.worldbody.add_geom(
        name="floor",
        type=mujoco.mjtGeom.mjGEOM_PLANE,
        size=[2 * extent, 2 * extent, 0.1],
        rgba=[0.85, 0.85, 0.8, 1.0],
        contype=0,
        conaffinity=0,
    )
    spec.worldbody.add_light(pos=[extent / 2, 0, 6.0], dir=[0, 0, -1],
                              type=mujoco.mjtLightType.mjLIGHT_DIRECTIONAL)
    spec.worldbody.add_camera(name="top", pos=[extent / 2, 0, 2.2 * extent], quat=[1, 0, 0, 0])
    return spec


def add_wall_plane(
    spec: mujoco.MjSpec, name: str, point: Sequence[float], normal: Sequence[float],
    half_length: float,
) -> str:
    """A vertical wall through ``point`` (x, y) whose free side faces ``normal`` (x, y)."""
    quat = np.zeros(4)
    mujoco.mju_quatZ2Vec(quat, np.array([normal[0], normal[1], 0.0]))
    # The plane's local x lands vertical or horizontal depending on the normal: give the
    # height to whichever local axis is vertical (visual only; ±y walls used to stand 2L tall).
    local_x = np.zeros(3)
    mujoco.mju_rotVecQuat(local_x, np.array([1.0, 0.0, 0.0]), quat)
    vertical_x = abs(local_x[2]) > 0.5
    size = [WALL_HALF_HEIGHT, half_length] if vertical_x else [half_length, WALL_HALF_HEIGHT]
    spec.worldbody.add_geom(
        name=name,
        type=mujoco.mjtGeom.mjGEOM_PLANE,
        pos=[point[0], point[1], WALL_HALF_HEIGHT],
        quat=quat.tolist(),
        # Plane size is visual only (collision is the infinite half-space).
        size=[*size, 0.05],
        rgba=list(WALL_RGBA),
        contype=0,
        conaffinity=0,
    )
    return name


def add_box_geom(
    body: mujoco.MjsBody, name: str, center: Sequence[float], half: Sequence[float]
) -> str:
    """A wall segment: box with half-sizes ``half`` (x, y) centred at ``center`` (x, y)."""
    body.add_geom(
        name=name,
        type=mujoco.mjtGeom.mjGEOM_BOX,
        pos=[center[0], center[1], WALL_HALF_HEIGHT],
        size=[half[0], half[1], WALL_HALF_HEIGHT],
        rgba=list(WALL_RGBA),
        contype=0,
        conaffinity=0,
    )
    return name


def yaw_of_quat(q: jax.Array) -> jax.Array:
    """Yaw of a (w, x, y, z) quaternion ``(..., 4)`` -> ``(...)``."""
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return jnp.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


def to_agent_frame(vec: jax.Array, yaw: jax.Array, ego: bool) -> jax.Array:
    """Rotates world vectors ``(N, K, 2)`` into each agent's frame (yaw ``(N,)``) if ``ego``."""
    if not ego:
        return vec
    c, s = jnp.cos(yaw)[:, None], jnp.sin(yaw)[:, None]
    return jnp.stack([c * vec[..., 0] + s * vec[..., 1], -s * vec[..., 0] + c * vec[..., 1]], -1)


def point_features(points: jax.Array, pose: jax.Array, ego: bool) -> jax.Array:
    """Per agent, (x, y, distance) of points relative to the agent.

    Args:
      points: ``(K, 2)`` shared or ``(N, K, 2)`` per-agent world points.
      pose: ``(N, 3)`` agent poses.
    Returns:
      ``(N, K * 3)``.
    """
    n = pose.shape[0]
    points = jnp.broadcast_to(points, (n, *points.shape[-2:]))
    rel = to_agent_frame(points - pose[:, None, :2], pose[:, 2], ego)
    dist = jnp.linalg.norm(rel, axis=-1, keepdims=True)
    return jnp.concatenate([rel, dist], -1).reshape(n, -1)


def pose_features(poses: jax.Array, pose: jax.Array, ego: bool) -> jax.Array:
    """Per agent, (x, y, yaw, distance, sin, cos) of objects' relative poses.

    Args:
      poses: ``(K, 3)`` shared or ``(N, K, 3)`` per-agent object poses (x, y, yaw).
      pose: ``(N, 3)`` agent poses.
    Returns:
      ``(N, K * 6)``; yaw is relative to the agent's yaw when ``ego`` (else absolute).
    """
    n = pose.shape[0]
    poses = jnp.broadcast_to(poses, (n, *poses.shape[-2:]))
    rel = to_agent_frame(poses[..., :2] - pose[:, None, :2], pose[:, 2], ego)
    yaw = wrap_angle(poses[..., 2] - pose[:, None, 2]) if ego else poses[..., 2]
    dist = jnp.linalg.norm(rel, axis=-1)
    feats = jnp.stack([rel[..., 0], rel[..., 1], yaw, dist, jnp.sin(yaw), jnp.cos(yaw)], -1)
    return feats.reshape(n, -1)


def own_pose_features(pose: jax.Array, ego: bool) -> jax.Array:
    """Without ego-centric observations the agent needs its own world pose: ``(N, 4)``
    (x, y, sin yaw, cos yaw); with them nothing: ``(N, 0)``."""
    if ego:
        return jnp.zeros((pose.shape[0], 0), pose.dtype)
    return jnp.stack([pose[:, 0], pose[:, 1], jnp.sin(pose[:, 2]), jnp.cos(pose[:, 2])], -1)


def others_index(n: int) -> np.ndarray:
    """``(n, n-1)`` indices of the other agents, in order, for each agent."""
    return np.array([[j for j in range(n) if j != i] for i in range(n)], np.int32).reshape(n, n - 1)


def pair_distances(xy: jax.Array) -> jax.Array:
    """Distances of the unordered agent pairs ``(N*(N-1)/2,)`` from positions ``(N, 2)``."""
    i, j = np.triu_indices(xy.shape[0], k=1)
    return jnp.linalg.norm(xy[i] - xy[j], axis=-1)


def vector_features(vec: jax.Array, yaw: jax.Array, ego: bool) -> jax.Array:
    """Per agent, (x, y, norm) of world vectors ``(K, 2)`` (or ``(N, K, 2)``) expressed in each
    agent's frame (``yaw`` ``(N,)``) when ``ego``: ``(N, K * 3)``."""
    n = yaw.shape[0]
    vec = to_agent_frame(jnp.broadcast_to(vec, (n, *vec.shape[-2:])), yaw, ego)
    norm = jnp.linalg.norm(vec, axis=-1, keepdims=True)
    return jnp.concatenate([vec, norm], -1).reshape(n, -1)


def rotate(vec: jax.Array, yaw: jax.Array) -> jax.Array:
    """Rotates ``(..., 2)`` vectors by ``yaw`` (broadcast)."""
    c, s = jnp.cos(yaw), jnp.sin(yaw)
    return jnp.stack([c * vec[..., 0] - s * vec[..., 1], s * vec[..., 0] + c * vec[..., 1]], -1)
