"""ModemEnv's shared semantics, on a scripted fake simulator (fast, no MuJoCo)."""

from __future__ import annotations

import numpy as np
import pytest

from modem.envs.base import ModemEnv, TaskSpec
from modem.errors import ModemUserError


def make(core, *, obs="rgb+state", frame_stack=2, action_repeat=2, episode_length=5, seed=7):
    spec = TaskSpec(
        task="fake",
        suite="test",
        obs=obs,
        image_size=core.size,
        frame_stack=frame_stack,
        action_repeat=action_repeat,
        episode_length=episode_length,
        action_dim=core.action_dim,
        state_dim=core.proprio_dim if "rgb" in obs else core.state_dim,
        reward_type=core.reward_type,
        camera="fake",
        seed=seed,
    )
    return ModemEnv(core, spec)


@pytest.mark.parametrize("obs", ["rgb+state", "rgb", "state"])
def test_spaces_and_dtypes(fake_core_cls, obs):
    env = make(fake_core_cls(), obs=obs, frame_stack=3)
    o, info = env.reset()
    assert set(o) == set(env.observation_space.spaces)
    assert env.observation_space.contains(o)
    if "rgb" in obs:
        assert o["rgb"].dtype == np.uint8 and o["rgb"].shape == (9, 8, 8)
    if obs == "rgb+state":
        assert o["state"].dtype == np.float32 and o["state"].shape == (2,)  # proprio
    if obs == "state":
        assert "rgb" not in o and o["state"].shape == (5,)  # full state
    assert env.action_space.dtype == np.float32
    assert np.all(env.action_space.low == -1) and np.all(env.action_space.high == 1)
    assert info == {
        "success": False,
        "success_now": False,
        "env_steps": 0,
        "unstable": False,
        "absorbing": False,
    }


def test_episode_length_counts_interaction_steps_and_never_terminates(fake_core_cls):
    core = fake_core_cls(success_at={1, 2, 3})  # succeeds immediately: still no termination
    env = make(core, action_repeat=3, episode_length=4)
    env.reset()
    flags = []
    for _ in range(4):
        _, _, terminated, truncated, info = env.step(np.zeros(3))
        flags.append((terminated, truncated))
    assert flags == [(False, False)] * 3 + [(False, True)]
    assert core.sim_steps == 12 and info["env_steps"] == 12
    with pytest.raises(RuntimeError, match="reset"):
        env.step(np.zeros(3))


def test_action_repeat_applies_the_same_clipped_action(fake_core_cls):
    core = fake_core_cls()
    env = make(core, action_repeat=2)
    env.reset()
    env.step(np.array([0.5, 2.0, -3.0]))
    assert len(core.actions) == 2
    for a in core.actions:
        np.testing.assert_array_equal(a, np.array([0.5, 1.0, -1.0], dtype=np.float32))


def test_sparse_reward_is_success_minus_one_and_success_is_sticky(fake_core_cls):
    # success on simulator steps 4 (end of interaction step 2) and 5 (mid step 3 only)
    core = fake_core_cls(success_at={4, 5})
    env = make(core, action_repeat=2, episode_length=4)
    env.reset()
    rewards, sticky, now = [], [], []
    for _ in range(4):
        _, r, _, _, info = env.step(np.zeros(3))
        rewards.append(r)
        sticky.append(info["success"])
        now.append(info["success_now"])
    # the signal of the last simulator step of each interaction step counts (as the reference)
    assert rewards == [-1.0, 0.0, -1.0, -1.0]
    assert now == [False, True, False, False]
    assert sticky == [False, True, True, True]
    env.reset()
    _, _, _, _, info = env.step(np.zeros(3))
    assert info["success"] is False  # reset clears it


def test_dense_reward_sums_over_repeats(fake_core_cls):
    env = make(fake_core_cls(reward_type="dense"), action_repeat=3)
    env.reset()
    _, r, _, _, _ = env.step(np.zeros(3))
    assert r == 3.0


def test_frame_stack_is_newest_last_and_reset_repeats_first_frame(fake_core_cls):
    env = make(fake_core_cls(), frame_stack=3, action_repeat=2)
    o, _ = env.reset()
    assert [int(o["rgb"][3 * i, 0, 0]) for i in range(3)] == [0, 0, 0]
    o, *_ = env.step(np.zeros(3))
    assert [int(o["rgb"][3 * i, 0, 0]) for i in range(3)] == [0, 0, 2]
    o, *_ = env.step(np.zeros(3))
    assert [int(o["rgb"][3 * i, 0, 0]) for i in range(3)] == [0, 2, 4]
    o, *_ = env.step(np.zeros(3))
    assert [int(o["rgb"][3 * i, 0, 0]) for i in range(3)] == [2, 4, 6]
    o, _ = env.reset()
    assert [int(o["rgb"][3 * i, 0, 0]) for i in range(3)] == [0, 0, 0]


def test_first_reset_uses_the_make_seed_then_the_continuing_rng(fake_core_cls):
    core = fake_core_cls()
    env = make(core, seed=7)
    env.reset()
    env.reset()
    env.reset(seed=3)
    assert core.seeds == [7, None, 3]


def test_simulator_instability_ends_the_episode_with_a_flag(fake_core_cls):
    env = make(fake_core_cls(unstable_at=3), action_repeat=2, episode_length=10)
    env.reset()
    _, _, _, truncated, info = env.step(np.zeros(3))
    assert not truncated and not info["unstable"]
    _, r, terminated, truncated, info = env.step(np.zeros(3))
    assert info["unstable"] and truncated and not terminated and r == -1.0
    env.reset()  # and the next episode runs


def test_bad_actions_are_rejected_with_a_clear_message(fake_core_cls):
    env = make(fake_core_cls())
    env.reset()
    with pytest.raises(ModemUserError, match=r"shape \(2,\).*expects \(3,\)"):
        env.step(np.zeros(2))
    with pytest.raises(ModemUserError, match="NaN"):
        env.step(np.array([0.0, np.nan, 0.0]))
