"""The gym:<id> contract, on the PointReach env that conftest registers."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

from modem.envs import make_env
from modem.errors import ModemUserError

TASK = "gym:ModemTestPointReach-v0"


def test_observation_layout_and_resize():
    env = make_env(TASK, image_size=16, frame_stack=3)
    spec = env.task_spec
    assert spec.suite == "gym" and spec.reward_type == "dense"
    assert spec.episode_length == 20  # max_episode_steps 40 // action_repeat 2
    obs, _ = env.reset()
    assert obs["rgb"].shape == (9, 16, 16) and obs["rgb"].dtype == np.uint8
    assert obs["state"].shape == (2,) and obs["state"].dtype == np.float32
    assert env.observation_space.contains(obs)


def test_actions_are_rescaled_to_the_env_bounds_and_rewards_summed():
    env = make_env(TASK, obs="state", action_repeat=2)
    obs, _ = env.reset()
    start = obs["state"].astype(np.float64)
    obs, reward, *_ = env.step(np.array([1.0, -0.5], dtype=np.float32))
    inner = env.core._env.unwrapped
    np.testing.assert_allclose(inner.last_action, [2.0, -1.0])
    np.testing.assert_allclose(obs["state"], np.clip(start + 2 * 0.5 * np.array([2, -1]), -10, 10))
    mid = np.clip(start + 0.5 * np.array([2, -1]), -10, 10)
    assert reward == pytest.approx(-np.linalg.norm(mid) - np.linalg.norm(obs["state"]), rel=1e-5)


def test_success_from_info_is_sticky():
    env = make_env(TASK, obs="state", action_repeat=1, episode_length=40)
    obs, _ = env.reset()
    successes = []
    for _ in range(40):
        direction = -np.clip(obs["state"], -2, 2) / 2  # toward the origin, in [-1, 1]
        obs, _, _, truncated, info = env.step(direction.astype(np.float32))
        successes.append(info["success"])
        if truncated:
            break
    assert successes[-1] and not successes[0]


def test_a_terminated_episode_is_absorbing_until_its_full_length():
    """terminated=True from a user env: the simulator is not stepped again, and the steps left
    give the terminal observation (the last frame repeated), reward 0, terminated=True, until
    the truncation at episode_length; success and the simulator step count stay as they were."""
    env = make_env("gym:ModemTestTerminatingReach-v0", obs="rgb+state", image_size=16,
                   action_repeat=1, episode_length=40)  # fmt: skip
    obs, _ = env.reset(seed=3)
    inner = env.core._env.unwrapped
    steps = []
    for _ in range(40):
        direction = -np.clip(obs["state"], -2, 2) / 2
        obs, reward, terminated, truncated, info = env.step(direction.astype(np.float32))
        steps.append((obs, reward, terminated, truncated, info))
        if truncated:
            break
    assert len(steps) == 40 and steps[-1][3]
    end = next(i for i, s in enumerate(steps) if s[2])  # the real termination
    assert 0 < end < 39 and not steps[end][4]["absorbing"] and steps[end][1] < 0
    terminal, frame = steps[end][0], steps[end][0]["rgb"][-3:]
    last_action = inner.last_action.copy()
    for obs, reward, terminated, _truncated, info in steps[end + 1 :]:
        assert terminated and info["absorbing"] and reward == 0.0
        assert info["env_steps"] == end + 1 and info["success"] == steps[end][4]["success"]
        np.testing.assert_array_equal(obs["state"], terminal["state"])
        np.testing.assert_array_equal(obs["rgb"][-3:], frame)
    np.testing.assert_array_equal(steps[-1][0]["rgb"], np.concatenate([frame] * 2))
    np.testing.assert_array_equal(inner.last_action, last_action)  # never stepped again
    assert not any(s[3] for s in steps[:-1])
    with pytest.raises(RuntimeError, match="reset"):
        env.step(np.zeros(2, np.float32))
    obs, _ = env.reset(seed=4)  # a new episode simulates again
    _, reward, terminated, *_ = env.step(np.zeros(2, np.float32))
    assert not terminated and reward < 0


def test_sparse_reward_option():
    env = make_env(TASK, obs="state", reward="sparse")
    env.reset()
    _, reward, *_ = env.step(np.zeros(2, dtype=np.float32))
    assert reward in (-1.0, 0.0)


def test_unregistered_id_says_how_to_register():
    with pytest.raises(ModemUserError, match="Register it first"):
        make_env("gym:NoSuchEnv-v0")


class Unbounded(gym.Env):
    observation_space = gym.spaces.Box(-1, 1, shape=(1,))
    action_space = gym.spaces.Box(-np.inf, np.inf, shape=(1,))

    def reset(self, *, seed=None, options=None):
        return np.zeros(1), {}


class NoLimit(Unbounded):
    action_space = gym.spaces.Box(-1, 1, shape=(1,))


class BadRender(NoLimit):
    metadata = {"render_modes": ["rgb_array"]}  # noqa: RUF012

    def __init__(self, render_mode=None):
        self.render_mode = render_mode

    def render(self):
        return np.zeros((8, 8), dtype=np.float32)


gym.register("ModemTestUnbounded-v0", entry_point=Unbounded, max_episode_steps=10)
gym.register("ModemTestNoLimit-v0", entry_point=NoLimit)
gym.register("ModemTestBadRender-v0", entry_point=BadRender, max_episode_steps=10)


def test_contract_violations_have_clear_messages():
    with pytest.raises(ModemUserError, match="bounded Box"):
        make_env("gym:ModemTestUnbounded-v0", obs="state")
    with pytest.raises(ModemUserError, match="episode_length=N"):
        make_env("gym:ModemTestNoLimit-v0", obs="state")
    assert make_env("gym:ModemTestNoLimit-v0", obs="state", episode_length=5)
    with pytest.raises(ModemUserError, match=r"uint8 \(H, W, 3\)"):
        make_env("gym:ModemTestBadRender-v0", image_size=16).reset()
