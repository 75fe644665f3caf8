"""Validation of demo sets against their task: shapes, values, lengths, success.

Shared by :func:`modem.demos.format.load_demos` (``task=``), :mod:`modem.demos.check` and
training's demo loading; it imports only :mod:`modem.demos.episodes` (and the env lazily).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from modem.demos.episodes import DemoSet
from modem.errors import ModemUserError


@dataclass(frozen=True)
class TaskDims:
    """What a demo set of a task must match (from the task's env)."""

    task: str
    action_dim: int
    proprio_dim: int
    state_dim: int
    episode_length: int
    reward_type: str


def task_dims(task: str) -> TaskDims:
    from modem.envs import make_env

    env = make_env(task, obs="state")
    dims = TaskDims(
        task=env.task_spec.task,
        action_dim=env.core.action_dim,
        proprio_dim=env.core.proprio_dim,
        state_dim=env.core.state_dim,
        episode_length=env.task_spec.episode_length,
        reward_type=env.task_spec.reward_type,
    )
    env.close()
    return dims


def find_problems(demos: DemoSet, dims: TaskDims, *, require_success: bool = True) -> list[str]:
    """Everything wrong with ``demos`` for ``dims``, one line per problem (empty = valid)."""
    out: list[str] = []
    if demos.task != dims.task:
        out.append(f"recorded for task {demos.task!r}, checked against {dims.task!r}")
    for i, ep in enumerate(demos.episodes):
        where = f"data/demo_{i}"
        t = ep.actions.shape[0] if ep.actions.ndim == 2 else -1
        expected = {
            "actions": (t, dims.action_dim),
            "obs/proprio": (t + 1, dims.proprio_dim),
            "obs/state": (t + 1, dims.state_dim),
            "rewards": (t,),
            "success": (t,),
        }
        arrays = {
            "actions": ep.actions,
            "obs/proprio": ep.proprio,
            "obs/state": ep.states,
            "rewards": ep.rewards,
            "success": ep.success,
        }
        if ep.frames is not None:
            size = demos.image_size or ep.frames.shape[-1]
            expected["obs/rgb"] = (t + 1, 3, size, size)
            arrays["obs/rgb"] = ep.frames
            if ep.frames.dtype != np.uint8:
                out.append(f"{where}: obs/rgb has dtype {ep.frames.dtype}, expected uint8")
        if ep.sim_states is not None and ep.sim_states.shape[0] != t + 1:
            out.append(f"{where}: states has {ep.sim_states.shape[0]} rows, expected {t + 1}")
        for key, shape in expected.items():
            if arrays[key].shape != shape:
                out.append(f"{where}: {key} has shape {arrays[key].shape}, expected {shape}")
        for key in ("actions", "obs/proprio", "obs/state", "rewards"):
            if not np.all(np.isfinite(arrays[key])):
                out.append(f"{where}: {key} contains NaN or inf")
        finite = np.isfinite(ep.actions)
        if np.any(np.abs(ep.actions[finite]) > 1 + 1e-6):
            worst = float(np.abs(ep.actions[finite]).max())
            out.append(f"{where}: actions outside [-1, 1] (max |a| = {worst:.3g})")
        if demos.episode_length and t != demos.episode_length:
            out.append(
                f"{where}: {t} steps, but the set says episode_length={demos.episode_length}"
            )
        elif t != dims.episode_length:
            out.append(f"{where}: {t} steps, but {dims.task} episodes have {dims.episode_length}")
        if require_success and dims.reward_type == "sparse" and not ep.succeeded:
            out.append(f"{where}: the episode never succeeds (failed demonstration)")
    return out


def validate(demos: DemoSet, task: str, *, origin: str = "demos") -> None:
    """Raise :class:`ModemUserError` listing the problems of ``demos`` for ``task``."""
    problems = find_problems(demos, task_dims(task))
    if problems:
        shown = "\n  ".join(problems[:10])
        more = f"\n  ... and {len(problems) - 10} more" if len(problems) > 10 else ""
        raise ModemUserError(f"{origin} do not fit {task}:\n  {shown}{more}")
