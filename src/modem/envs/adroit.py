"""Adroit door, hammer and pen (``adroit-<task>``) on gymnasium-robotics' ``AdroitHand*-v1``.

The reference ran the mj_envs v0 tasks. We use the maintained v1 port and compute what the
reference changed from the simulator state ourselves: the relaxed success thresholds
(REFERENCE.md, Observations) and the proprio vector of the reference's ``tasks/adroit.py``.
"""

from __future__ import annotations

import contextlib
import io
import warnings

import numpy as np

from modem.envs.base import MujocoCore, SimulatorUnstable, SubStep, instability_warnings
from modem.envs.rendering import CameraPose, FrameRenderer
from modem.errors import ModemUserError, SuiteNotInstalledError

INSTALL_HINT = (
    "Adroit tasks need the `gymnasium-robotics` package: pip install 'gymnasium-robotics==1.4.2'"
)
TASKS = ("door", "hammer", "pen")
_GYM_IDS = {"door": "AdroitHandDoor-v1", "hammer": "AdroitHandHammer-v1", "pen": "AdroitHandPen-v1"}

# Relaxed success thresholds of the reference (stock v1 thresholds in comments).
DOOR_HINGE_MIN = 1.0  # stock: >= 1.35 rad
HAMMER_NAIL_MAX = 0.02  # stock: < 0.01 m
PEN_DIST_MAX = 0.075  # stock: < 0.075
PEN_ORIENTATION_MIN = 0.95  # stock: > 0.95 (the reference only removed pen-drop termination)

# `view_1` exists only in the pen model; door and hammer get the same world pose (all three
# models place the hand base at the same spot), so every Adroit task is seen from view_1.
VIEW_1 = CameraPose(
    pos=(-0.8, -0.8, 0.8),
    xmat=(
        0.50039816, 0.49999984, -0.70682518,
        -0.85341232, 0.147267, -0.49999984,
        -0.14590781, 0.85341232, 0.50039816,
    ),
    fovy=45.0,
)  # fmt: skip
DEFAULT_CAMERA = "view_1"


def _make(task: str):
    try:
        import gymnasium as gym

        # Its import prints a notice about the *Dense* v1 rewards, which we do not use.
        with contextlib.redirect_stderr(io.StringIO()):
            import gymnasium_robotics
    except ImportError as exc:
        raise SuiteNotInstalledError(f"{INSTALL_HINT} ({exc})") from exc
    gym.register_envs(gymnasium_robotics)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # v1 "reward functions were updated" notice
        return gym.make(_GYM_IDS[task]).unwrapped


def task_names() -> list[str]:
    return [f"adroit-{t}" for t in TASKS]


def proprio_from_state(task: str, state: np.ndarray) -> np.ndarray:
    """The reference's proprio slices of the Adroit observation (..., D) for door/hammer/pen."""
    state = np.asarray(state)
    if task == "door":
        parts = [state[..., :27], state[..., 29:32]]
    elif task == "hammer":
        parts = [state[..., :36]]
    else:
        parts = [state[..., :24], state[..., -9:-6]]
    return np.concatenate(parts, axis=-1).astype(np.float32)


class AdroitCore(MujocoCore):
    """Proprio as in the reference (door 30 = 27 hand joints + palm xyz; hammer 36 = 27 hand
    joints + 6 clipped hammer velocities + palm xyz; pen 27 = 24 hand joints + target
    orientation); state = the env's full observation (door 39, hammer 46, pen 45)."""

    reward_type = "sparse"

    def __init__(
        self, task: str, *, image_size: int | None, camera: str | None, quality: str
    ) -> None:
        self.task = task
        self._env = _make(task)
        self.action_dim = int(self._env.action_space.shape[0])
        self.state_dim = int(self._env.observation_space.shape[0])
        self.proprio_dim = {"door": 30, "hammer": 36, "pen": 27}[task]
        self._obs = np.zeros(self.state_dim)
        camera = camera or DEFAULT_CAMERA
        model = self._env.model
        import mujoco

        has_camera = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, camera) >= 0
        cam: str | CameraPose = camera
        self.camera_label = camera
        if camera == DEFAULT_CAMERA and not has_camera:
            cam = VIEW_1
            self.camera_label = "view_1 (pen's view_1 pose, defined by modem)"
        if image_size is not None:
            self.renderer = FrameRenderer(model, image_size, cam, quality=quality)

    def reset(self, seed: int | None) -> None:
        obs, _ = self._env.reset(seed=seed)
        self._obs = obs

    def set_initial_state(self, state: dict[str, np.ndarray]) -> None:
        """``state`` as hand_dapg records it (``get_env_state()``: qpos, qvel and the task's
        object poses, e.g. door_body_pos)."""
        keys = tuple(self._env._state_space.spaces)
        missing = [k for k in keys if k not in state]
        if missing:
            raise ModemUserError(f"adroit-{self.task} initial state lacks {', '.join(missing)}")
        self._env.set_env_state({k: np.asarray(state[k], dtype=np.float64) for k in keys})
        self._obs = self._env._get_obs()

    def initial_state(self) -> dict[str, np.ndarray]:
        state = self._env.get_env_state()
        return {k: np.asarray(state[k]).copy() for k in self._env._state_space.spaces}

    def step(self, action: np.ndarray) -> SubStep:
        warnings_before = instability_warnings(self._env.data)
        obs, reward, _, _, _ = self._env.step(action)
        if instability_warnings(self._env.data) > warnings_before:
            raise SimulatorUnstable("MuJoCo reported bad qpos/qvel/qacc and reset the state")
        if not np.all(np.isfinite(obs)):
            raise SimulatorUnstable(f"adroit-{self.task} observation is not finite")
        self._obs = obs
        return SubStep(reward=float(reward), success=self.success())

    def success(self) -> bool:
        """The relaxed success rule of the reference, from the simulator state."""
        env, data = self._env, self._env.data
        if self.task == "door":
            return bool(data.qpos[env.door_hinge_addrs] >= DOOR_HINGE_MIN)
        if self.task == "hammer":
            nail = data.site_xpos[env.target_obj_site_id]
            goal = data.site_xpos[env.goal_site_id]
            return bool(np.linalg.norm(nail - goal) <= HAMMER_NAIL_MAX)
        obj_pos = data.xpos[env.obj_body_id]
        desired = data.site_xpos[env.eps_ball_site_id]
        obj_orien = (data.site_xpos[env.obj_t_site_id] - data.site_xpos[env.obj_b_site_id]) / (
            env.pen_length
        )
        tar_orien = (data.site_xpos[env.tar_t_site_id] - data.site_xpos[env.tar_b_site_id]) / (
            env.tar_length
        )
        return bool(
            np.linalg.norm(obj_pos - desired) <= PEN_DIST_MAX
            and float(np.dot(obj_orien, tar_orien)) >= PEN_ORIENTATION_MIN
        )

    def proprio(self) -> np.ndarray:
        return proprio_from_state(self.task, self._obs)

    def state(self) -> np.ndarray:
        return np.asarray(self._obs, dtype=np.float32)

    @property
    def sim_data(self):
        return self._env.data
