"""Orbax checkpoints of everything a run needs to resume (no pickle).

A checkpoint is one orbax step directory under ``<run_dir>/checkpoints/<env_step>/`` holding the
training-state pytree (parameters, target critics, optimizer states, replay buffer, env and
planner states, PRNG keys as raw key data, counters) and a JSON ``meta`` item (counters and the
config). Orbax writes each step to a temporary directory and renames it when complete, so a run
killed mid-save leaves the previous checkpoint intact and no half-written one is ever restored.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from typing import Any

import jax
import numpy as np
import orbax.checkpoint as ocp


class CheckpointError(ValueError):
    """A checkpoint is missing, corrupt, or does not match the run that loads it."""


def _manager(run_dir: str, max_to_keep: int = 2) -> ocp.CheckpointManager:
    options = ocp.CheckpointManagerOptions(max_to_keep=max_to_keep, create=True)
    return ocp.CheckpointManager(os.path.abspath(os.path.join(run_dir, "checkpoints")),
                                 options=options)


def _flat(tree: Any) -> dict[str, Any]:
    """Non-empty leaves by path name. Orbax cannot store zero-size arrays (``mjx.Data`` has
    several); they carry no data, so restore takes them from the target's structure."""
    leaves = jax.tree_util.tree_flatten_with_path(tree)[0]
    return {_leaf_name(k).replace("/", "__"): v for k, v in leaves if np.size(v) > 0}


def save(run_dir: str, step: int, state: Any, meta: dict[str, Any]) -> None:
    """Saves ``state`` (a pytree of arrays) and JSON ``meta`` as checkpoint ``step``; blocks."""
    mgr = _manager(run_dir)
    mgr.save(step, args=ocp.args.Composite(state=ocp.args.StandardSave(_flat(state)),
                                           meta=ocp.args.JsonSave(meta)), force=True)
    mgr.wait_until_finished()
    mgr.close()


def latest_step(run_dir: str) -> int | None:
    """The newest complete checkpoint step in ``run_dir``, or None."""
    if not os.path.isdir(os.path.join(run_dir, "checkpoints")):
        return None
    mgr = _manager(run_dir)
    step = mgr.latest_step()
    mgr.close()
    return step


def _leaf_name(keys: tuple[Any, ...]) -> str:
    """A path through a pytree as ``a/b/0``: orbax's metadata and the live tree spell
    dataclass fields differently (dict keys vs attributes), so compare names only."""
    parts = []
    for k in keys:
        for attr in ("key", "name", "idx"):
            if hasattr(k, attr):
                parts.append(str(getattr(k, attr)))
                break
        else:
            parts.append(str(k))
    return "/".join(parts)


def _check_matches(path: str, stored: Any, target: Any, partial: bool = False) -> None:
    """Raises :class:`CheckpointError` naming the first leaf whose structure/shape/dtype differ
    (``partial``: the checkpoint may hold leaves the target does not ask for)."""
    stored_leaves = dict(jax.tree_util.tree_flatten_with_path(stored)[0])
    target_leaves = dict(jax.tree_util.tree_flatten_with_path(target)[0])
    fmt = _leaf_name
    if not stored_leaves:
        raise CheckpointError(f"checkpoint {path} has no readable state (corrupt metadata?)")
    missing = set(map(fmt, target_leaves)) - set(map(fmt, stored_leaves))
    extra = set() if partial else set(map(fmt, stored_leaves)) - set(map(fmt, target_leaves))
    if missing or extra:
        raise CheckpointError(
            f"checkpoint {path} does not match this run: missing {sorted(missing)[:5]}, "
            f"unexpected {sorted(extra)[:5]}")
    stored_by_name = {fmt(k): v for k, v in stored_leaves.items()}
    for key, want in target_leaves.items():
        got = stored_by_name[fmt(key)]
        got_shape, want_shape = tuple(got.shape), tuple(np.shape(want))
        if got_shape != want_shape or np.dtype(got.dtype) != np.dtype(want.dtype):
            raise CheckpointError(
                f"checkpoint {path} does not match this run at {fmt(key)}: stored "
                f"{got_shape} {got.dtype}, expected {want_shape} {want.dtype} "
                "(different config or task?)")


def restore(run_dir: str, target: Any, step: int | None = None,
            only: Sequence[str] | None = None) -> tuple[Any, dict[str, Any]]:
    """Restores checkpoint ``step`` (default: latest) into the structure of ``target``.

    ``only`` names top-level fields of ``target`` (e.g. ``("agent", "env_steps")``): just
    those are read, and the rest of ``target`` is returned as given. Readers of the
    parameters use it, so a checkpoint stays readable by them when other parts of the state
    change layout.

    Raises :class:`CheckpointError` naming the directory and the mismatch when the checkpoint
    is absent, unreadable, or shaped differently from ``target``.
    """
    step = latest_step(run_dir) if step is None else step
    if step is None:
        raise CheckpointError(f"no checkpoint found under {os.path.join(run_dir, 'checkpoints')}")
    mgr = _manager(run_dir)
    path = os.path.abspath(os.path.join(run_dir, "checkpoints", str(step)))  # orbax: absolute
    try:
        stored = ocp.StandardCheckpointer().metadata(os.path.join(path, "state")).item_metadata
        stored = stored.tree if hasattr(stored, "tree") else stored
    except Exception as err:  # orbax raises many types for unreadable metadata
        mgr.close()
        raise CheckpointError(f"checkpoint {path} is unreadable: {err}") from err
    flat_target = _flat(target)
    if only is not None:
        flat_target = {k: v for k, v in flat_target.items()
                       if any(k == f or k.startswith(f"{f}__") for f in only)}
    _check_matches(path, stored, flat_target, partial=only is not None)
    if only is None:
        item = ocp.args.StandardRestore(flat_target)
    else:
        item = ocp.args.PyTreeRestore(
            flat_target, restore_args=ocp.checkpoint_utils.construct_restore_args(flat_target),
            partial_restore=True)
    try:
        out = mgr.restore(step, args=ocp.args.Composite(state=item, meta=ocp.args.JsonRestore()))
    except Exception as err:
        raise CheckpointError(f"checkpoint {path} is corrupt or unreadable: {err}") from err
    finally:
        mgr.close()
    leaves, treedef = jax.tree_util.tree_flatten_with_path(target)
    names = [_leaf_name(k).replace("/", "__") for k, _ in leaves]
    values = [out.state[n] if n in out.state else v for n, (_, v) in zip(names, leaves,
                                                                          strict=True)]
    return jax.tree_util.tree_unflatten(treedef, values), dict(out.meta)
