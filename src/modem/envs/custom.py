"""Your own environment: ``task=gym:<registered Gymnasium id>``.

The contract (docs/environments.md):

- ``gymnasium.make(id, render_mode="rgb_array")`` builds it; ``render()`` returns uint8 (H, W, 3).
  Frames are resized to ``image_size`` x ``image_size`` (square) with bilinear filtering.
- The action space is a bounded ``Box``; the agent acts in [-1, 1] and we rescale linearly to the
  bounds.
- The observation is a ``Box`` (flattened to float32 ``state``) or a ``Dict`` of ``Box`` (its
  values flattened and concatenated in key order). The same vector is the proprio input when
  images are used, unless ``info["proprio"]`` or a ``proprio()`` method on the unwrapped env
  gives a smaller one.
- Success: ``info["success"]`` (or ``info["is_success"]``, the gymnasium-robotics key); without
  either, success is always False and the run is judged by return.
- Reward: the env's own reward, summed over repeated steps (``reward=sparse`` in make_env's
  ``reward`` argument gives success - 1 instead).
- Episode length: ``episode_length`` if given, else ``spec.max_episode_steps // action_repeat``.
  Its own truncation is ignored; ``terminated=True`` ends the simulation, and the episode
  stays in the absorbing terminal state until its length (:class:`~modem.envs.base.ModemEnv`).
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np

from modem.envs.base import SimCore, SimulatorUnstable, SubStep
from modem.errors import ModemUserError


def _flatten(obs: Any) -> np.ndarray:
    if isinstance(obs, dict):
        return np.concatenate([np.asarray(obs[k], dtype=np.float32).ravel() for k in sorted(obs)])
    return np.asarray(obs, dtype=np.float32).ravel()


def _resize(frame: np.ndarray, size: int) -> np.ndarray:
    if frame.shape[0] == size and frame.shape[1] == size:
        return frame
    from PIL import Image

    return np.asarray(Image.fromarray(frame).resize((size, size), Image.BILINEAR))


class GymCore(SimCore):
    camera_label = "env.render()"

    def __init__(self, env_id: str, *, image_size: int | None, reward_type: str) -> None:
        try:
            kwargs = {"render_mode": "rgb_array"} if image_size else {}
            self._env = gym.make(env_id, **kwargs)
        except gym.error.Error as exc:
            raise ModemUserError(
                f"gym:{env_id}: gymnasium could not make it ({exc}). Register it first "
                "(gymnasium.register, or import the module that does), or check the id."
            ) from exc
        space = self._env.action_space
        if not isinstance(space, gym.spaces.Box) or not (
            np.all(np.isfinite(space.low)) and np.all(np.isfinite(space.high))
        ):
            raise ModemUserError(f"gym:{env_id}: action space must be a bounded Box, got {space}.")
        self._low = space.low.astype(np.float64)
        self._high = space.high.astype(np.float64)
        self._act_shape = space.shape
        self.action_dim = int(np.prod(space.shape))
        self.spec_max_steps = self._env.spec.max_episode_steps if self._env.spec else None
        self.reward_type = reward_type  # type: ignore[assignment]
        self._image_size = image_size
        self._obs: Any = None
        self._info: dict[str, Any] = {}
        probe, _ = self._env.reset(seed=0)
        self._obs = probe
        self.state_dim = int(_flatten(probe).shape[0])
        self.proprio_dim = int(self.proprio().shape[0])

    def reset(self, seed: int | None) -> None:
        self._obs, self._info = self._env.reset(seed=seed)

    def step(self, action: np.ndarray) -> SubStep:
        scaled = self._low.ravel() + (action.astype(np.float64) + 1.0) * 0.5 * (
            self._high.ravel() - self._low.ravel()
        )
        obs, reward, terminated, _, info = self._env.step(
            scaled.reshape(self._act_shape).astype(self._env.action_space.dtype)
        )
        if not np.all(np.isfinite(_flatten(obs))):
            raise SimulatorUnstable("observation is not finite")
        self._obs, self._info = obs, info
        success = bool(info.get("success", info.get("is_success", False)))
        return SubStep(reward=float(reward), success=success, terminated=bool(terminated))

    def proprio(self) -> np.ndarray:
        if "proprio" in self._info:
            return np.asarray(self._info["proprio"], dtype=np.float32).ravel()
        unwrapped = self._env.unwrapped
        if callable(getattr(unwrapped, "proprio", None)):
            return np.asarray(unwrapped.proprio(), dtype=np.float32).ravel()
        return self.state()

    def state(self) -> np.ndarray:
        return _flatten(self._obs)

    def render(self) -> np.ndarray:
        if self._image_size is None:
            raise RuntimeError("this env was built without images (obs='state')")
        frame = self._env.render()
        if not (
            isinstance(frame, np.ndarray)
            and frame.dtype == np.uint8
            and frame.ndim == 3
            and frame.shape[2] == 3
        ):
            got = getattr(frame, "shape", type(frame).__name__)
            raise ModemUserError(f"render() of a gym: task must return uint8 (H, W, 3), got {got}.")
        return _resize(frame, self._image_size)

    def close(self) -> None:
        self._env.close()
