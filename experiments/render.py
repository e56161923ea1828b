"""Renders a rollout recorded by ``experiments.rollout`` with MuJoCo's offscreen renderer.

For episode ``I`` of ``ROLLOUT.npz`` it writes into ``DIR``:

  <task>_ep<I>_strip.png  ``F`` frames evenly spaced over the episode (time, step, success);
  <task>_ep<I>.mp4        with ``--video``: the episode in real time, every control step up to
                          ``MAX_FPS`` frames per second (a .gif without imageio-ffmpeg);
  <task>_ep<I>_fig4.png   PushBox only, after the paper's Fig. 4: the frames, top-down box and
                          robot trajectories, and robot/box x, y velocities, speeds and yaws.

The scene is rebuilt from the task and its options, each recorded state is set (``qpos``,
mocap poses) and ``mj_forward``-ed, and a free camera framing the whole scene renders it through
MuJoCo's EGL context (headless: NVIDIA, or Mesa's llvmpipe software device on a CPU box).

Usage:
  python -m experiments.render ROLLOUT.npz --out-dir DIR [--episode I] [--frames 6] [--video]
"""

from __future__ import annotations

import argparse
import importlib.util
import os
import time
from collections.abc import Sequence

import imageio.v3 as iio
import matplotlib
import mujoco
import numpy as np
from mujoco.egl import GLContext

import envs_mjx
from envs_mjx.pushbox import ARENA_X, ARENA_Y, BOX_HALF
from seqwm_jax.config import Config, env_overrides
from seqwm_jax.logger import save_figure

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402  (after selecting the headless backend)

ELEVATION = -60.0  # degrees: an oblique view from above
MAX_FPS = 30  # videos skip control steps above this rate (gif players slow < 20 ms frames)


class Renderer:
    """Offscreen RGB rendering of one model through a headless EGL context."""

    def __init__(self, model: mujoco.MjModel, width: int, height: int):
        model.vis.global_.offwidth = max(model.vis.global_.offwidth, width)
        model.vis.global_.offheight = max(model.vis.global_.offheight, height)
        self.model, self.viewport = model, mujoco.MjrRect(0, 0, width, height)
        self.gl = GLContext(width, height)
        self.gl.make_current()
        self.context = mujoco.MjrContext(model, mujoco.mjtFontScale.mjFONTSCALE_150)
        mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN, self.context)
        self.scene = mujoco.MjvScene(model, maxgeom=10_000)
        self.option = mujoco.MjvOption()

    def render(self, data: mujoco.MjData, camera: mujoco.MjvCamera) -> np.ndarray:
        mujoco.mjv_updateScene(self.model, data, self.option, None, camera,
                               mujoco.mjtCatBit.mjCAT_ALL, self.scene)
        mujoco.mjr_render(self.viewport, self.scene, self.context)
        rgb = np.empty((self.viewport.height, self.viewport.width, 3), np.uint8)
        mujoco.mjr_readPixels(rgb, None, self.viewport, self.context)
        return rgb[::-1]

    def close(self) -> None:
        self.context.free()
        self.gl.free()


def set_state(model: mujoco.MjModel, data: mujoco.MjData, ep: dict[str, np.ndarray],
              t: int) -> None:
    """Loads recorded state ``t`` of the episode into ``data`` and recomputes the kinematics."""
    data.qpos[:], data.qvel[:] = ep["qpos"][t], ep["qvel"][t]
    data.mocap_pos[:], data.mocap_quat[:] = ep["mocap_pos"][t], ep["mocap_quat"][t]
    mujoco.mj_forward(model, data)


def scene_points(model: mujoco.MjModel, data: mujoco.MjData) -> np.ndarray:
    """Points to frame: the corners of the walls (vertical planes) where the scene has any,
    else the corners of every non-plane geom's bounding box."""
    walls, boxes = [], []
    for g in range(model.ngeom):
        pos, rot = data.geom_xpos[g], data.geom_xmat[g].reshape(3, 3)
        if model.geom_type[g] == mujoco.mjtGeom.mjGEOM_PLANE:
            if abs(rot[2, 2]) < 0.5:
                walls.append(corners(pos, rot, np.zeros(3), [*model.geom_size[g, :2], 0.0]))
        else:
            center, half = model.geom_aabb[g, :3], model.geom_aabb[g, 3:]
            boxes.append(corners(pos, rot, center, half))
    return np.concatenate(walls or boxes)


def corners(pos: np.ndarray, rot: np.ndarray, center: np.ndarray, half) -> np.ndarray:
    """The 8 world corners of a box given in a geom's frame (``center``, half sizes)."""
    signs = np.array([[a, b, c] for a in (-1, 1) for b in (-1, 1) for c in (-1, 1)])
    return pos + (center + signs * np.asarray(half)) @ rot.T


def framing_camera(points: np.ndarray, model: mujoco.MjModel, aspect: float,
                   margin: float = 1.08) -> mujoco.MjvCamera:
    """A free camera at ``ELEVATION`` whose view contains all ``points``, looking across the
    longer horizontal side of their box (that axis, x or y, then runs to the right)."""
    lo, hi = points.min(0), points.max(0)
    cam = mujoco.MjvCamera()
    cam.type = mujoco.mjtCamera.mjCAMERA_FREE
    wide_x = hi[0] - lo[0] >= hi[1] - lo[1]
    cam.lookat[:], cam.azimuth, cam.elevation = (lo + hi) / 2, 90 if wide_x else 180, ELEVATION
    az, el = np.deg2rad(cam.azimuth), np.deg2rad(ELEVATION)
    forward = np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
    right = np.cross(forward, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    up = np.cross(right, forward)
    rel = points - cam.lookat
    tan_v = np.tan(np.deg2rad(model.vis.global_.fovy) / 2)
    need = np.maximum(np.abs(rel @ right) / (aspect * tan_v), np.abs(rel @ up) / tan_v)
    cam.distance = margin * float(np.max(need - rel @ forward))
    return cam


def load_episode(path: str, episode: int) -> tuple[dict[str, np.ndarray], dict]:
    """Episode ``episode`` of a rollout file, cut at its end, and the file's metadata."""
    with np.load(path) as z:
        meta = {k: z[k].item() for k in ("task", "dt", "env_steps")}
        meta["env_options"] = tuple(str(o) for o in z["env_options"])
        length = int(z["alive"][episode].sum())
        ep = {k: z[k][episode, : length + 1]
              for k in ("qpos", "qvel", "mocap_pos", "mocap_quat")}
        ep["success"] = np.concatenate([[0.0], z["success"][episode, :length]])
    return ep, meta


def render_steps(env, ep: dict[str, np.ndarray], steps: Sequence[int], width: int,
                 height: int) -> list[np.ndarray]:
    """RGB images of the recorded states ``steps``, all through one camera framing them all."""
    model, data = env.mj_model, mujoco.MjData(env.mj_model)
    points = []
    for t in steps:
        set_state(model, data, ep, t)
        points.append(scene_points(model, data))
    camera = framing_camera(np.concatenate(points), model, width / height)
    renderer = Renderer(model, width, height)
    images = []
    for t in steps:
        set_state(model, data, ep, t)
        images.append(renderer.render(data, camera))
    renderer.close()
    return images


def run_label(meta: dict) -> str:
    steps = meta["env_steps"]
    return f"{meta['task']}, " + (f"{steps} env steps" if steps >= 0 else "random parameters")


def frame_title(letter: str, t: int, dt: float, success: float) -> str:
    return f"{letter}   t = {t * dt:.1f} s (step {t})" + ("   success" if success else "")


def show_frames(axes, images, steps, ep, dt) -> None:
    """The frames lettered A, B, ... with their time, step and (in green) success."""
    for i, (ax, img, t) in enumerate(zip(axes, images, steps, strict=True)):
        ax.imshow(img)
        ax.set_axis_off()
        ok = ep["success"][t] > 0
        ax.set_title(frame_title(chr(65 + i), t, dt, ok), fontsize=9,
                     color="green" if ok else "black")


def save_strip(path: str, images, steps, ep, meta) -> None:
    """The frames side by side in one PNG."""
    h, w = images[0].shape[:2]
    fig, axes = plt.subplots(1, len(images), figsize=(2.6 * len(images) * w / h, 2.9))
    show_frames(np.atleast_1d(axes), images, steps, ep, meta["dt"])
    fig.suptitle(run_label(meta), fontsize=10)
    fig.tight_layout()
    save_figure(fig, path, dpi=150)
    plt.close(fig)


def save_video(stem: str, images, period: float) -> str:
    """Writes an mp4 (imageio-ffmpeg installed) or a gif playing in real time (``period``: s
    between frames); returns the path."""
    if importlib.util.find_spec("imageio_ffmpeg"):
        path = stem + ".mp4"
        iio.imwrite(path, np.stack(images), fps=1.0 / period, codec="libx264")
    else:
        path = stem + ".gif"
        iio.imwrite(path, np.stack(images), duration=1000 * period, loop=0)
    return path


def pushbox_tracks(env, ep: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Per-step (x, y, yaw) poses and (vx, vy, wz) velocities of the box and each robot,
    ``(T+1, 1 + n, 3)``, box first."""
    m = env.mj_model
    box = [m.joint(f"box_{s}").id for s in ("x", "y", "yaw")]
    qadr = np.vstack([m.jnt_qposadr[box], env.robots.qadr])
    vadr = np.vstack([m.jnt_dofadr[box], env.robots.vadr])
    return {"pose": ep["qpos"][:, qadr], "vel": ep["qvel"][:, vadr]}


def save_fig4(path: str, env, ep, meta, images, steps) -> None:
    """The paper's Fig. 4 layout: frames on top; trajectories (left) and velocities (right)."""
    m = env.mj_model
    colors = [m.geom_rgba[m.geom("box_geom").id][:3]] + [
        m.geom_rgba[m.geom(f"robot{i}_trunk").id][:3] for i in range(env.num_agents)]
    tracks = pushbox_tracks(env, ep)
    h, w = images[0].shape[:2]
    fig = plt.figure(figsize=(2.6 * len(images) * w / h, 8.0), layout="constrained")
    grid = fig.add_gridspec(2, 1, height_ratios=[1, 2.2])
    top = grid[0].subgridspec(1, len(images))
    show_frames([fig.add_subplot(top[i]) for i in range(len(images))], images, steps, ep,
                meta["dt"])
    bottom = grid[1].subgridspec(2, 3, width_ratios=[1.6, 1, 1])
    plot_trajectories(fig.add_subplot(bottom[:, 0]), env, ep, tracks["pose"], colors, steps)
    first = fig.add_subplot(bottom[0, 1])
    axes = [first] + [fig.add_subplot(bottom[k // 2, 1 + k % 2], sharex=first)
                      for k in (1, 2, 3)]
    plot_velocities(axes, tracks, colors, steps, meta["dt"])
    fig.suptitle(run_label(meta), fontsize=11)
    save_figure(fig, path, dpi=130)
    plt.close(fig)


def plot_trajectories(ax, env, ep, pose: np.ndarray, colors, steps) -> None:
    """Top view: arena, target, box and robot paths with the frames' poses lettered."""
    plot_arena(ax, env, ep)
    names = ["box"] + [f"robot {i + 1}" for i in range(env.num_agents)]
    for j, (c, name) in enumerate(zip(colors, names, strict=True)):
        ax.plot(pose[:, j, 0], pose[:, j, 1], color=c, label=name, lw=2 if j else 3)
        ax.plot(pose[steps, j, 0], pose[steps, j, 1], "o", color=c, ms=4)
    for i, t in enumerate(steps):
        plot_box_outline(ax, pose[t, 0], colors[0])
        ax.annotate(chr(65 + i), pose[t, 0, :2], xytext=(4, 4), textcoords="offset points",
                    fontsize=8)
    ax.legend(loc="upper left", fontsize=8)
    ax.set(xlabel="x (m)", ylabel="y (m)", title="trajectories (top view)", aspect="equal")


def plot_velocities(axes, tracks, colors, steps, dt: float) -> None:
    """v_x, v_y, speed and yaw of the box and each robot against time, frames marked."""
    pose, vel = tracks["pose"], tracks["vel"]
    time_s = np.arange(len(pose)) * dt
    panels = [("$v_x$ (m/s)", vel[..., 0]), ("$v_y$ (m/s)", vel[..., 1]),
              ("speed (m/s)", np.hypot(vel[..., 0], vel[..., 1])),
              ("yaw (rad)", np.unwrap(pose[..., 2], axis=0))]
    for k, (ax, (label, values)) in enumerate(zip(axes, panels, strict=True)):
        for j, c in enumerate(colors):
            ax.plot(time_s, values[:, j], color=c, lw=1.5 if j else 2.5)
        for i, t in enumerate(steps):
            ax.axvline(t * dt, color="0.7", lw=0.8, ls="--")
            ax.text(t * dt, 1.0, chr(65 + i), transform=ax.get_xaxis_transform(),
                    fontsize=7, ha="center", va="bottom")
        ax.set(xlabel="t (s)" if k >= 2 else None, ylabel=label)
        ax.grid(alpha=0.3)


def plot_arena(ax, env, ep) -> None:
    """The PushBox arena walls and the success disc around the target."""
    (x0, x1), (y0, y1) = ARENA_X, ARENA_Y
    ax.plot([x0, x1, x1, x0, x0], [y0, y0, y1, y1, y0], color="0.3", lw=1.5)
    target = ep["mocap_pos"][0, env.mj_model.body("target").mocapid[0], :2]
    ax.add_patch(plt.Circle(target, env.config.success_radius, color="green", alpha=0.3))
    ax.plot(*target, "x", color="green")


def plot_box_outline(ax, pose: np.ndarray, color) -> None:
    """The box's footprint at ``pose`` (x, y, yaw)."""
    c, s = np.cos(pose[2]), np.sin(pose[2])
    square = np.array([[1, 1], [-1, 1], [-1, -1], [1, -1], [1, 1]]) * BOX_HALF
    xy = square @ np.array([[c, s], [-s, c]]) + pose[:2]
    ax.plot(xy[:, 0], xy[:, 1], color=color, lw=0.8, alpha=0.6)


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("rollout")
    parser.add_argument("--out-dir", required=True)
    parser.add_argument("--episode", type=int, default=0)
    parser.add_argument("--frames", type=int, default=6)
    parser.add_argument("--video", action="store_true")
    parser.add_argument("--width", type=int, default=640)
    parser.add_argument("--height", type=int, default=480)
    args = parser.parse_args(argv)

    ep, meta = load_episode(args.rollout, args.episode)
    overrides = env_overrides(Config(env_options=meta["env_options"]))
    env = envs_mjx.make(meta["task"], auto_reset=False, **overrides)
    os.makedirs(args.out_dir, exist_ok=True)
    stem = os.path.join(args.out_dir, f"{meta['task']}_ep{args.episode}")
    length = len(ep["qpos"]) - 1
    steps = np.linspace(0, length, args.frames).round().astype(int).tolist()

    start = time.perf_counter()
    images = render_steps(env, ep, steps, args.width, args.height)
    save_strip(stem + "_strip.png", images, steps, ep, meta)
    print(f"{stem}_strip.png: {len(steps)} frames in {time.perf_counter() - start:.1f} s")
    if meta["task"] == "pushbox":
        save_fig4(stem + "_fig4.png", env, ep, meta, images, steps)
        print(f"{stem}_fig4.png")
    if args.video:
        start = time.perf_counter()
        stride = max(1, round(1 / (MAX_FPS * meta["dt"])))
        video = render_steps(env, ep, range(0, length + 1, stride), args.width, args.height)
        path = save_video(stem, video, stride * meta["dt"])
        print(f"{path}: {len(video)} frames in {time.perf_counter() - start:.1f} s")


if __name__ == "__main__":
    main()
