"""The observation/step semantics that every suite shares (REFERENCE.md, Units and Observations).

A suite adapter is a :class:`SimCore`: it steps its simulator once per call and knows its task's
success rule, proprio vector, low-dimensional state and camera. :class:`ModemEnv` wraps any core
into the one ``gymnasium.Env`` the rest of the project uses: action repeat, sparse or dense reward,
sticky success, a fixed episode length without early termination, and stacked uint8 frames.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections import deque
from dataclasses import dataclass
from typing import Any, ClassVar, Literal

import gymnasium as gym
import numpy as np

from modem.errors import ModemUserError

ObsMode = Literal["rgb+state", "rgb", "state"]
OBS_MODES: tuple[str, ...] = ("rgb+state", "rgb", "state")
RewardType = Literal["sparse", "dense"]


class SimulatorUnstable(RuntimeError):
    """The physics diverged (NaN/inf state or a MuJoCo instability warning)."""


def instability_warnings(data: Any) -> int:
    """How often MuJoCo flagged bad qpos/qvel/qacc in ``data`` (it then resets the state
    silently, so a finite observation alone does not show the blow-up)."""
    import mujoco

    kinds = (mujoco.mjtWarning.mjWARN_BADQPOS, mujoco.mjtWarning.mjWARN_BADQVEL)
    kinds += (mujoco.mjtWarning.mjWARN_BADQACC,)
    return sum(int(data.warning[k].number) for k in kinds)


@dataclass(frozen=True)
class SubStep:
    """What one simulator step of a core reports."""

    reward: float  # the suite's own reward for this simulator step (used when dense)
    success: bool  # the task's success rule on the state after this step
    terminated: bool = False  # only user envs (gym:) may end an episode early


class SimCore(ABC):
    """One simulator instance of one task. ``step`` advances one simulator (control) step."""

    action_dim: int
    proprio_dim: int
    state_dim: int
    reward_type: RewardType
    camera_label: str  # human-readable camera description, for `modem envs show`

    @abstractmethod
    def reset(self, seed: int | None) -> None:
        """Start a new episode; ``seed`` reseeds the task's randomness when given."""

    def set_initial_state(self, state: dict[str, np.ndarray]) -> None:
        """Put the simulator in a recorded initial state (after ``reset``); optional."""
        raise ModemUserError(f"{type(self).__name__} cannot start from a recorded state")

    def physics_state(self) -> np.ndarray | None:
        """The simulator's physics state (qpos, qvel, act) as float64, if it has one."""
        return None

    @abstractmethod
    def step(self, action: np.ndarray) -> SubStep:
        """Apply ``action`` (float32 in [-1, 1]) for one simulator step."""

    @abstractmethod
    def proprio(self) -> np.ndarray:
        """Proprioceptive vector (float32, ``proprio_dim``) of the current state."""

    @abstractmethod
    def state(self) -> np.ndarray:
        """Full low-dimensional observation (float32, ``state_dim``) of the current state."""

    @abstractmethod
    def render(self) -> np.ndarray:
        """Current frame, uint8 (H, W, 3), upright, at the size the core was built for."""

    def close(self) -> None:  # noqa: B027 - optional hook
        """Release renderer and simulator resources."""


class MujocoCore(SimCore):
    """A core over one MuJoCo simulation (``sim_data``) rendered by one ``FrameRenderer``."""

    renderer: Any = None  # modem.envs.rendering.FrameRenderer, or None without images
    _env: Any  # the suite's env object; closed with the core

    @property
    @abstractmethod
    def sim_data(self) -> Any:
        """The simulator's ``mujoco.MjData`` (for rendering, tests and state inspection)."""

    def physics_state(self) -> np.ndarray:
        d = self.sim_data
        return np.concatenate([d.qpos, d.qvel, d.act]).astype(np.float64)

    def render(self) -> np.ndarray:
        if self.renderer is None:
            raise RuntimeError("this env was built without images (obs='state')")
        return self.renderer.render(self.sim_data)

    def close(self) -> None:
        if self.renderer is not None:
            self.renderer.close()
        self._env.close()


@dataclass(frozen=True)
class TaskSpec:
    """Everything a consumer (agent, buffer, logger) needs to know about an environment."""

    task: str  # our task name, e.g. "mw-assembly"
    suite: str  # "metaworld" | "adroit" | "dmcontrol" | "gym"
    obs: str  # observation mode, one of OBS_MODES
    image_size: int
    frame_stack: int
    action_repeat: int
    episode_length: int  # interaction steps (agent decisions) per episode
    action_dim: int
    state_dim: int  # size of obs["state"]: proprio for images, full state for obs="state"
    reward_type: str  # "sparse" (success - 1 per step) or "dense" (suite reward, summed)
    camera: str
    seed: int

    @property
    def has_rgb(self) -> bool:
        return "rgb" in self.obs

    @property
    def has_state(self) -> bool:
        return "state" in self.obs

    @property
    def env_steps_per_episode(self) -> int:
        return self.episode_length * self.action_repeat


class ModemEnv(gym.Env):
    """A suite core with MoDem's observation layout and episode semantics.

    Observation: ``gymnasium.spaces.Dict`` with ``rgb`` uint8 (3*frame_stack, H, W), frames
    stacked on channels with the newest last, and/or ``state`` float32. Reward per interaction
    step: sparse tasks give ``success_now - 1`` (0 when solved, -1 otherwise, as the reference
    code); dense tasks give the sum of the suite's rewards over the repeated simulator steps.
    ``info["success"]`` is true once the task succeeded at any interaction step of the episode;
    ``info["success_now"]`` is the instantaneous signal. Episodes last ``episode_length``
    interaction steps (``truncated`` then), or end early with ``info["unstable"] = True`` when
    the simulator diverges. The suites never terminate; a user env (``gym:``) that returns
    ``terminated=True`` enters the absorbing terminal state for the steps left: the simulator is
    not stepped again, every later step returns the terminal observation (frames: the last one
    repeated), reward 0 (a terminal state's value, whatever ``reward``) and ``terminated=True``,
    until the truncation. So every episode has the same length, as the replay needs; a step
    after termination still counts as an interaction step (``info["absorbing"]`` is True on
    those).
    """

    metadata: ClassVar[dict[str, Any]] = {"render_modes": ["rgb_array"]}

    def __init__(self, core: SimCore, spec: TaskSpec) -> None:
        super().__init__()
        self.core = core
        self.task_spec = spec
        self.render_mode = "rgb_array" if spec.has_rgb else None
        spaces: dict[str, gym.Space] = {}
        if spec.has_rgb:
            size = spec.image_size
            spaces["rgb"] = gym.spaces.Box(
                0, 255, shape=(3 * spec.frame_stack, size, size), dtype=np.uint8
            )
        if spec.has_state:
            spaces["state"] = gym.spaces.Box(
                -np.inf, np.inf, shape=(spec.state_dim,), dtype=np.float32
            )
        self.observation_space = gym.spaces.Dict(spaces)
        self.action_space = gym.spaces.Box(-1.0, 1.0, shape=(spec.action_dim,), dtype=np.float32)
        self._frames: deque[np.ndarray] = deque(maxlen=spec.frame_stack)
        self._t = 0
        self._success = False
        self._done = True
        self._terminated = False  # a user env ended the episode: absorbing until truncation
        self._next_seed: int | None = spec.seed

    # -- gymnasium API ----------------------------------------------------------------------
    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        super().reset(seed=seed)
        if seed is None:  # first reset uses the seed given to make_env
            seed, self._next_seed = self._next_seed, None
        self.core.reset(seed)
        if options and options.get("initial_state") is not None:
            self.core.set_initial_state(options["initial_state"])
        self._t = 0
        self._success = False
        self._done = False
        self._terminated = False
        self._env_steps = 0
        if self.task_spec.has_rgb:
            frame = self._frame()
            self._frames.clear()
            for _ in range(self.task_spec.frame_stack):
                self._frames.append(frame)
        info = {"success": False, "success_now": False, "env_steps": 0, "unstable": False,
                "absorbing": False}  # fmt: skip
        self._last_obs = self._observation()
        return self._last_obs, info

    def step(
        self, action: np.ndarray
    ) -> tuple[dict[str, np.ndarray], float, bool, bool, dict[str, Any]]:
        if self._done:
            raise RuntimeError("step() called on a finished episode; call reset() first.")
        action = np.asarray(action, dtype=np.float32)
        if action.shape != self.action_space.shape:
            raise ModemUserError(
                f"action has shape {action.shape}; {self.task_spec.task} expects "
                f"{self.action_space.shape}."
            )
        if not np.all(np.isfinite(action)):
            raise ModemUserError(f"action contains NaN or inf: {action}")
        action = np.clip(action, -1.0, 1.0)
        if self._terminated:  # the absorbing terminal state: nothing is simulated
            return self._absorbing_step()

        dense_reward = 0.0
        sub = SubStep(reward=0.0, success=False)
        unstable = False
        for _ in range(self.task_spec.action_repeat):
            try:
                sub = self.core.step(action)
            except SimulatorUnstable:
                unstable = True
                break
            dense_reward += sub.reward
            if sub.terminated:
                break
        self._t += 1
        success_now = bool(sub.success) and not unstable
        self._success = self._success or success_now
        if self.task_spec.reward_type == "sparse":
            reward = float(success_now) - 1.0
        else:
            reward = float(dense_reward)
        terminated = bool(sub.terminated) and not unstable
        truncated = unstable or self._t >= self.task_spec.episode_length
        self._done = truncated
        self._terminated = terminated
        self._env_steps = self._t * self.task_spec.action_repeat
        if self.task_spec.has_rgb and not unstable:
            self._frames.append(self._frame())
        info = {
            "success": self._success,
            "success_now": success_now,
            "env_steps": self._env_steps,
            "unstable": unstable,
            "absorbing": False,
        }
        self._last_obs = self._observation()
        return self._last_obs, reward, terminated, truncated, info

    def _absorbing_step(self) -> tuple[dict[str, np.ndarray], float, bool, bool, dict[str, Any]]:
        """One step in the absorbing terminal state (see the class docstring)."""
        self._t += 1
        truncated = self._t >= self.task_spec.episode_length
        self._done = truncated
        if self.task_spec.has_rgb:
            self._frames.append(self._frames[-1])
            self._last_obs = {**self._last_obs, "rgb": np.concatenate(self._frames, axis=0)}
        obs = {k: v.copy() for k, v in self._last_obs.items()}
        info = {
            "success": self._success,
            "success_now": False,
            "env_steps": self._env_steps,  # the simulator's steps: none since termination
            "unstable": False,
            "absorbing": True,
        }
        return obs, 0.0, True, truncated, info

    def render(self) -> np.ndarray:
        """The current frame as uint8 (H, W, 3)."""
        return self.core.render()

    def close(self) -> None:
        self.core.close()

    # -- helpers ----------------------------------------------------------------------------
    def _frame(self) -> np.ndarray:
        return np.ascontiguousarray(self.core.render().transpose(2, 0, 1))

    def _observation(self) -> dict[str, np.ndarray]:
        obs: dict[str, np.ndarray] = {}
        if self.task_spec.has_rgb:
            obs["rgb"] = np.concatenate(self._frames, axis=0)
        if self.task_spec.has_state:
            vec = self.core.proprio() if self.task_spec.has_rgb else self.core.state()
            obs["state"] = np.asarray(vec, dtype=np.float32)
        return obs
