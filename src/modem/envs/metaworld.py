"""Meta-World v3 tasks (``mw-<name>``), as in the reference's ``tasks/metaworld.py``."""

from __future__ import annotations

import numpy as np

from modem.envs.base import MujocoCore, SimulatorUnstable, SubStep, instability_warnings
from modem.envs.rendering import FrameRenderer
from modem.errors import SuiteNotInstalledError

INSTALL_HINT = "Meta-World tasks need the `metaworld` package: pip install 'metaworld==3.1.1'"

# The MoDem camera: `corner2` moved to (0.75, 0.075, 0.7). Meta-World's cameras are defined for
# renderers that returned the raw bottom-up GL buffer (mujoco-py, which the reference used): with
# modern MuJoCo they come out upside down, so we flip rows, which reproduces the reference frames.
DEFAULT_CAMERA = "corner2"
MODEM_CAMERA_POS = (0.75, 0.075, 0.7)


def _env_classes() -> dict:
    try:
        from metaworld.env_dict import ALL_V3_ENVIRONMENTS_GOAL_OBSERVABLE
    except ImportError as exc:
        raise SuiteNotInstalledError(f"{INSTALL_HINT} ({exc})") from exc
    return ALL_V3_ENVIRONMENTS_GOAL_OBSERVABLE


def task_names() -> list[str]:
    suffix = "-v3-goal-observable"
    return sorted("mw-" + key[: -len(suffix)] for key in _env_classes() if key.endswith(suffix))


def proprio_from_state(state: np.ndarray) -> np.ndarray:
    """Proprio from Meta-World observations (..., 39): hand xyz + gripper now and before."""
    state = np.asarray(state)
    return np.concatenate([state[..., 0:4], state[..., 18:22]], axis=-1).astype(np.float32)


class MetaWorldCore(MujocoCore):
    """One Meta-World v3 goal-observable env. Proprio (8) = hand xyz + gripper of the current and
    the previous step (``obs[0:4]``, ``obs[18:22]``); state = the full 39-dim observation."""

    reward_type = "sparse"
    proprio_dim = 8
    state_dim = 39

    def __init__(
        self,
        name: str,
        *,
        seed: int,
        max_env_steps: int,
        image_size: int | None,
        camera: str | None,
        quality: str,
    ) -> None:
        import mujoco

        env_cls = _env_classes()[f"{name}-v3-goal-observable"]
        self._env = env_cls(seed=seed)
        self._env._freeze_rand_vec = False  # else every reset has the same object layout
        # Draw layouts from the env's own seeded generator, not the global numpy one (which
        # Meta-World uses by default and ignores reset(seed=...)): same seed, same episodes.
        self._env.seeded_rand_vec = True
        self._env.seed(seed)
        # Meta-World raises once its path length is exceeded; our wrapper owns the time limit.
        self._env.max_path_length = max_env_steps + 1
        self.action_dim = int(self._env.action_space.shape[0])
        self._obs = np.zeros(self.state_dim, dtype=np.float64)
        camera = camera or DEFAULT_CAMERA
        self.camera_label = camera
        model = self._env.model
        if camera == DEFAULT_CAMERA:
            cam_id = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, camera)
            model.cam_pos[cam_id] = MODEM_CAMERA_POS
            self.camera_label = f"{camera} moved to {MODEM_CAMERA_POS} (MoDem)"
        if image_size is not None:
            self.renderer = FrameRenderer(
                model, image_size, camera, quality=quality, flip_vertical=True
            )

    def reset(self, seed: int | None) -> None:
        if seed is not None:
            self._env.seed(seed)
        obs, _ = self._env.reset()
        self._obs = obs

    def step(self, action: np.ndarray) -> SubStep:
        warnings_before = instability_warnings(self._env.data)
        obs, reward, _, _, info = self._env.step(action)
        if instability_warnings(self._env.data) > warnings_before:
            raise SimulatorUnstable("MuJoCo reported bad qpos/qvel/qacc and reset the state")
        if not np.all(np.isfinite(obs)):
            raise SimulatorUnstable("Meta-World observation is not finite")
        self._obs = obs
        return SubStep(reward=float(reward), success=bool(info["success"]))

    def proprio(self) -> np.ndarray:
        return proprio_from_state(self._obs)

    def state(self) -> np.ndarray:
        return self._obs.astype(np.float32)

    @property
    def sim_data(self):
        return self._env.data
