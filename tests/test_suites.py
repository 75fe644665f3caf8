"""The real suites: every paper task builds, resets and steps at 64 and 224 px with the
documented dims, episode lengths, rewards, success signals, cameras and seeding."""

from __future__ import annotations

import imageio.v3 as iio
import mujoco
import numpy as np
import pytest

from modem.envs import PAPER_METAWORLD_TASKS, PAPER_TASKS, list_tasks, make_env
from modem.errors import ModemUserError

ALL_PAPER_TASKS = [t for tasks in PAPER_TASKS.values() for t in tasks]

# task -> (action dim, proprio dim, full state dim, episode length, reward type)
EXPECTED = {
    **{t: (4, 8, 39, 100, "sparse") for t in PAPER_METAWORLD_TASKS},
    "adroit-door": (28, 30, 39, 100, "sparse"),
    "adroit-hammer": (26, 36, 46, 125, "sparse"),
    "adroit-pen": (24, 27, 45, 50, "sparse"),
    "walker-run": (6, 24, 24, 500, "dense"),
    "quadruped-run": (12, 78, 78, 500, "dense"),
    "humanoid-walk": (21, 67, 67, 500, "dense"),
}


def upright_score(env) -> float:
    """Rank correlation between the world height of each visible geom and its image row.

    Negative when the frame is upright (higher things appear higher in the image).
    """
    renderer = env.core.renderer
    data = env.core.sim_data
    renderer._renderer.enable_segmentation_rendering()
    try:
        seg = renderer.render(data)
    finally:
        renderer._renderer.disable_segmentation_rendering()
    ids, types = seg[..., 0], seg[..., 1]
    rows, heights = [], []
    for geom in np.unique(ids[types == mujoco.mjtObj.mjOBJ_GEOM]):
        mask = (ids == geom) & (types == mujoco.mjtObj.mjOBJ_GEOM)
        if mask.sum() >= 10:
            rows.append(np.nonzero(mask)[0].mean())
            heights.append(data.geom_xpos[geom][2])
    assert len(rows) >= 4, "too few visible geoms to judge orientation"
    rank_rows = np.argsort(np.argsort(rows))
    rank_heights = np.argsort(np.argsort(heights))
    return float(np.corrcoef(rank_rows, rank_heights)[0, 1])


def test_the_paper_task_lists():
    assert len(PAPER_METAWORLD_TASKS) == 15
    assert set(ALL_PAPER_TASKS) == set(EXPECTED)
    tasks = list_tasks()
    assert all(t in tasks["metaworld"] for t in PAPER_METAWORLD_TASKS)
    assert len(tasks["metaworld"]) == 50


@pytest.mark.parametrize("size", [64, 224])
@pytest.mark.parametrize("task", ALL_PAPER_TASKS)
def test_paper_task_builds_resets_steps(task, size, output_dir):
    action_dim, proprio_dim, _, length, reward_type = EXPECTED[task]
    env = make_env(task, image_size=size, seed=1)
    spec = env.task_spec
    assert (spec.action_dim, spec.state_dim, spec.episode_length, spec.reward_type) == (
        action_dim,
        proprio_dim,
        length,
        reward_type,
    )
    obs, _ = env.reset()
    assert obs["rgb"].shape == (6, size, size) and obs["rgb"].dtype == np.uint8
    assert obs["state"].shape == (proprio_dim,) and obs["state"].dtype == np.float32
    for _ in range(2):
        obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
    assert env.observation_space.contains(obs)
    assert not terminated and not truncated and info["env_steps"] == 4
    if reward_type == "sparse":
        assert reward in (-1.0, 0.0)
    frame = obs["rgb"][3:].transpose(1, 2, 0)
    assert frame.std() > 5, "frame looks blank"
    assert not np.array_equal(obs["rgb"][:3], np.zeros_like(obs["rgb"][:3]))
    frames_dir = output_dir / "frames"
    frames_dir.mkdir(exist_ok=True)
    iio.imwrite(frames_dir / f"{task}-{size}px.png", frame)
    env.close()


@pytest.mark.parametrize("task", ALL_PAPER_TASKS)
def test_frames_are_upright(task):
    env = make_env(task, image_size=64, seed=0)
    env.reset()
    env.step(np.zeros(env.action_space.shape, dtype=np.float32))
    assert upright_score(env) < -0.3
    env.close()


@pytest.mark.parametrize("task", ["mw-assembly", "adroit-door", "adroit-hammer", "walker-run"])
def test_full_episode_length_and_rewards(task):
    _, _, state_dim, length, reward_type = EXPECTED[task]
    env = make_env(task, obs="state", seed=0)
    obs, _ = env.reset()
    assert obs["state"].shape == (state_dim,) and "rgb" not in obs
    steps, rewards = 0, set()
    while True:
        obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
        steps += 1
        rewards.add(reward)
        assert not terminated
        if truncated:
            break
    assert steps == length and info["env_steps"] == 2 * length
    if reward_type == "sparse":
        assert rewards <= {-1.0, 0.0}
    else:
        assert len(rewards) > 1
    env.close()


@pytest.mark.parametrize("task", sorted(list_tasks()["metaworld"]))
def test_every_metaworld_task_builds_in_state_mode(task):
    env = make_env(task, obs="state", seed=0)
    obs, _ = env.reset()
    obs, reward, *_ = env.step(env.action_space.sample())
    assert obs["state"].shape == (39,) and reward in (-1.0, 0.0)
    env.close()


def test_metaworld_proprio_is_hand_and_gripper_now_and_before():
    # "before" is Meta-World's previous *simulator* step, as in the reference (with action
    # repeat 2 that is the intermediate step); with repeat 1 it is the previous decision.
    env = make_env("mw-assembly", obs="rgb+state", image_size=16, seed=0, action_repeat=1)
    env.reset()
    prev = env.core.state()
    obs, *_ = env.step(np.array([1.0, 0.0, 0.0, 1.0], dtype=np.float32))
    full = env.core.state()
    np.testing.assert_array_equal(obs["state"], full[[0, 1, 2, 3, 18, 19, 20, 21]])
    np.testing.assert_allclose(obs["state"][4:], prev[0:4], atol=1e-6)
    assert obs["state"][0] > prev[0]  # moved along +x


def test_metaworld_layout_changes_between_resets():
    env = make_env("mw-pick-place", obs="state", seed=0)
    first = env.reset()[0]["state"].copy()
    second = env.reset()[0]["state"]
    assert not np.allclose(first[4:7], second[4:7])  # object position is re-randomised


def test_metaworld_scripted_policy_success_is_sticky_and_rewarded():
    from metaworld.policies import SawyerReachV3Policy

    env = make_env("mw-reach", obs="state", seed=0)
    obs, _ = env.reset()
    policy = SawyerReachV3Policy()
    rewards, successes = [], []
    for _ in range(100):
        action = np.clip(policy.get_action(obs["state"].astype(np.float64)), -1, 1)
        obs, r, _, _, info = env.step(action.astype(np.float32))
        rewards.append(r)
        successes.append(info["success"])
    first = successes.index(True)
    assert all(successes[first:])
    assert rewards[first] == 0.0 and set(rewards) <= {-1.0, 0.0}


def test_adroit_proprio_follows_the_reference():
    for task in ("door", "hammer", "pen"):
        env = make_env(f"adroit-{task}", image_size=16, seed=0)
        obs, _ = env.reset()
        obs, *_ = env.step(env.action_space.sample())
        u = env.core._env
        d = u.data
        qp, qv = d.qpos.ravel(), np.clip(d.qvel.ravel(), -1, 1)
        if task == "door":
            palm = d.site_xpos[u.grasp_site_id]
            manual = np.concatenate([qp[1:-2], palm])
        elif task == "hammer":
            palm = d.site_xpos[u.S_grasp_site_id]
            manual = np.concatenate([qp[:-6], qv[-6:], palm])
        else:
            tar = (d.site_xpos[u.tar_t_site_id] - d.site_xpos[u.tar_b_site_id]) / u.tar_length
            manual = np.concatenate([qp[:-6], tar])
        np.testing.assert_allclose(obs["state"], manual, rtol=1e-5, atol=1e-5)


def test_adroit_door_uses_the_relaxed_threshold():
    env = make_env("adroit-door", obs="state", seed=0)
    env.reset()
    core = env.core
    hinge = core._env.door_hinge_addrs
    core.sim_data.qpos[hinge] = 1.1  # relaxed (>= 1.0) yes, stock (>= 1.35) no
    mujoco.mj_forward(core._env.model, core.sim_data)
    assert core.success()
    core.sim_data.qpos[hinge] = 0.9
    mujoco.mj_forward(core._env.model, core.sim_data)
    assert not core.success()
    core.sim_data.qpos[hinge] = 1.5
    core.sim_data.qvel[:] = 0
    _, reward, _, _, info = env.step(np.zeros(28, dtype=np.float32))
    assert reward == 0.0 and info["success"]


def test_adroit_hammer_uses_the_relaxed_threshold():
    env = make_env("adroit-hammer", obs="state", seed=0)
    env.reset()
    core, u = env.core, env.core._env
    nail = mujoco.mj_name2id(u.model, mujoco.mjtObj.mjOBJ_JOINT, "nail_dir")
    adr = u.model.jnt_qposadr[nail]

    def distance_at(value: float) -> float:
        core.sim_data.qpos[adr] = value
        mujoco.mj_forward(u.model, core.sim_data)
        return float(
            np.linalg.norm(
                core.sim_data.site_xpos[u.target_obj_site_id]
                - core.sim_data.site_xpos[u.goal_site_id]
            )
        )

    values = np.linspace(-0.2, 0.2, 4001)
    dists = np.array([distance_at(v) for v in values])
    inside = values[(dists > 0.012) & (dists < 0.018)]
    assert len(inside)
    distance_at(inside[0])
    assert core.success()  # relaxed (<= 0.02) yes, stock (< 0.01) no
    far = values[(dists > 0.03)]
    distance_at(far[0])
    assert not core.success()


def test_adroit_pen_success_from_state():
    env = make_env("adroit-pen", obs="state", seed=0)
    env.reset()
    core, u = env.core, env.core._env
    d = core.sim_data
    best = (-2.0, 0.0, 0.0)
    for a in np.linspace(-np.pi, np.pi, 49):
        for b in np.linspace(-np.pi, np.pi, 49):
            d.qpos[27], d.qpos[28] = a, b
            mujoco.mj_forward(u.model, d)
            o = (d.site_xpos[u.obj_t_site_id] - d.site_xpos[u.obj_b_site_id]) / u.pen_length
            t = (d.site_xpos[u.tar_t_site_id] - d.site_xpos[u.tar_b_site_id]) / u.tar_length
            best = max(best, (float(o @ t), a, b))
    assert best[0] > 0.95
    d.qpos[27], d.qpos[28] = best[1], best[2]
    mujoco.mj_forward(u.model, d)
    assert core.success()
    d.qpos[24] += 0.2  # move the pen 20 cm away from its goal
    mujoco.mj_forward(u.model, d)
    assert not core.success()


@pytest.mark.parametrize("task", ["mw-assembly", "adroit-door", "adroit-pen", "walker-run"])
def test_same_seed_same_states_and_frames(task):
    def rollout(seed):
        env = make_env(task, image_size=32, seed=seed)
        obs, _ = env.reset()
        states, frames = [obs["state"]], [obs["rgb"]]
        rng = np.random.default_rng(0)
        for _ in range(3):
            obs, *_ = env.step(rng.uniform(-1, 1, env.action_space.shape).astype(np.float32))
            states.append(obs["state"])
            frames.append(obs["rgb"])
        full = env.core.state()
        env.close()
        return np.stack(states), np.stack(frames), full

    s1, f1, full1 = rollout(3)
    s2, f2, full2 = rollout(3)
    np.testing.assert_array_equal(s1, s2)
    np.testing.assert_array_equal(f1, f2)
    np.testing.assert_array_equal(full1, full2)
    _, f3, full3 = rollout(4)
    assert not np.array_equal(full1, full3) or not np.array_equal(f1, f3)


def test_initial_states_differ_across_seeds_and_resets():
    env_a = make_env("walker-run", obs="state", seed=0)
    env_b = make_env("walker-run", obs="state", seed=1)
    a0 = env_a.reset()[0]["state"]
    assert not np.array_equal(a0, env_b.reset()[0]["state"])
    assert not np.array_equal(a0, env_a.reset()[0]["state"])


def test_camera_override_and_bad_camera():
    env = make_env("mw-assembly", image_size=32, camera="corner3")
    assert env.task_spec.camera == "corner3"
    env.reset()
    with pytest.raises(ModemUserError, match=r"does not exist.*corner2"):
        make_env("mw-assembly", image_size=32, camera="nope")
    env = make_env("quadruped-run", image_size=32, camera=0)
    assert env.task_spec.camera == "camera 0"
    assert make_env("quadruped-run", obs="state").task_spec.camera == "camera 2"


def test_render_quality_presets_change_the_model_settings():
    fast = make_env("mw-assembly", image_size=224, render_quality="fast")
    ref = make_env("mw-assembly", image_size=224)  # auto = reference at 224
    small = make_env("mw-assembly", image_size=64)  # auto = fast below 128
    q = lambda env: env.core._env.model.vis.quality  # noqa: E731
    assert (q(fast).shadowsize, q(fast).offsamples) == (1024, 0)
    assert (q(ref).shadowsize, q(ref).offsamples) == (4096, 4)
    assert (q(small).shadowsize, q(small).offsamples) == (1024, 0)
    with pytest.raises(ModemUserError, match="render_quality"):
        make_env("mw-assembly", render_quality="ultra")


def test_image_size_larger_than_the_default_framebuffer():
    env = make_env("walker-run", image_size=512)
    obs, _ = env.reset()
    assert obs["rgb"].shape == (6, 512, 512)


@pytest.mark.parametrize("task", ["mw-assembly", "adroit-door", "walker-run"])
def test_a_diverging_simulation_ends_the_episode_and_the_next_one_runs(task):
    env = make_env(task, obs="state", seed=0)
    env.reset()
    env.core.sim_data.qvel[:] = 1e30  # MuJoCo flags the blow-up (and resets, or raises)
    zero = np.zeros(env.action_space.shape, dtype=np.float32)
    _, _, terminated, truncated, info = env.step(zero)
    assert info["unstable"] and truncated and not terminated
    obs, _ = env.reset()
    _, _, _, truncated, info = env.step(zero)
    assert not info["unstable"] and not truncated and np.all(np.isfinite(obs["state"]))
