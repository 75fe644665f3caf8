"""DeepMind Control Suite tasks (``<domain>-<task>``, e.g. ``walker-run``, ``cup-catch``)."""

from __future__ import annotations

import numpy as np

from modem.envs.base import MujocoCore, SimulatorUnstable, SubStep
from modem.envs.rendering import FrameRenderer
from modem.errors import SuiteNotInstalledError

INSTALL_HINT = "DMControl tasks need the `dm_control` package: pip install 'dm_control==1.0.28'"
DOMAIN_ALIASES = {"ball_in_cup": "cup"}  # the reference's names (`cup-catch`)
CAMERA_BY_DOMAIN = {"quadruped": 2}  # REFERENCE.md: camera 0, quadruped camera 2


def _suite():
    try:
        from dm_control import suite
    except ImportError as exc:
        raise SuiteNotInstalledError(f"{INSTALL_HINT} ({exc})") from exc
    return suite


def _task_name(domain: str, task: str) -> str:
    return f"{DOMAIN_ALIASES.get(domain, domain)}-{task}".replace("_", "-").lower()


def task_table() -> dict[str, tuple[str, str]]:
    """Our task name -> (dm_control domain, task)."""
    return {_task_name(d, t): (d, t) for d, t in _suite().ALL_TASKS}


def task_names() -> list[str]:
    return sorted(task_table())


class DMControlCore(MujocoCore):
    """Dense reward; proprio = state = all observation features of the task, concatenated."""

    reward_type = "dense"

    def __init__(
        self,
        name: str,
        *,
        seed: int,
        image_size: int | None,
        camera: str | int | None,
        quality: str,
    ) -> None:
        suite = _suite()
        domain, task = task_table()[name]
        # Our wrapper owns the episode length, so the suite's own time limit is switched off.
        self._env = suite.load(
            domain,
            task,
            task_kwargs={"random": seed, "time_limit": float("inf")},
            visualize_reward=False,
        )
        spec = self._env.action_spec()
        self._low = spec.minimum.astype(np.float64)
        self._high = spec.maximum.astype(np.float64)
        self.action_dim = int(spec.shape[0])
        self.state_dim = self.proprio_dim = int(
            sum(int(np.prod(v.shape)) for v in self._env.observation_spec().values())
        )
        self._seed_base = seed
        self._obs = np.zeros(self.state_dim, dtype=np.float32)
        if camera is None:
            camera = CAMERA_BY_DOMAIN.get(domain, 0)
        elif isinstance(camera, str) and camera.isdigit():
            camera = int(camera)
        self.camera_label = f"camera {camera}" if isinstance(camera, int) else camera
        if image_size is not None:
            self.renderer = FrameRenderer(
                self._env.physics.model.ptr, image_size, camera, quality=quality
            )

    @staticmethod
    def _flatten(observation: dict) -> np.ndarray:
        return np.concatenate(
            [np.asarray(v, dtype=np.float32).ravel() for v in observation.values()]
        )

    def reset(self, seed: int | None) -> None:
        if seed is not None:
            self._env.task.random.seed(seed)
        self._obs = self._flatten(self._env.reset().observation)

    def step(self, action: np.ndarray) -> SubStep:
        from dm_control.rl.control import PhysicsError

        scaled = self._low + (action.astype(np.float64) + 1.0) * 0.5 * (self._high - self._low)
        try:
            time_step = self._env.step(scaled)
        except PhysicsError as exc:
            raise SimulatorUnstable(str(exc)) from exc
        obs = self._flatten(time_step.observation)
        if not np.all(np.isfinite(obs)):
            raise SimulatorUnstable("DMControl observation is not finite")
        self._obs = obs
        return SubStep(reward=float(time_step.reward or 0.0), success=False)

    def proprio(self) -> np.ndarray:
        return self._obs

    def state(self) -> np.ndarray:
        return self._obs

    @property
    def sim_data(self):
        return self._env.physics.data.ptr
