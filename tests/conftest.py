"""Shared fixtures: a tiny Gymnasium env registered for the tests, a scriptable fake SimCore,
and a folder for artefacts a person can look at (frames)."""

from __future__ import annotations

import os
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

import modem.envs  # noqa: F401  (chooses the GL backend before anything imports mujoco)
from modem.envs.base import SimCore, SimulatorUnstable, SubStep

OUTPUT_DIR = Path(os.environ.get("MODEM_TEST_OUTPUT", "test-output"))


def pytest_configure(config):
    """Under pytest-xdist (``-n N``), each worker process gets its share of the cores as torch
    threads, so that N workers do not run N x cores threads on the machine. The processes the
    tests start (runs, sweeps, env workers, benchmarks) get the same share through
    OMP_NUM_THREADS: left at the core count, their OpenMP threads spun beside the other worker's
    and the suite took 13 min instead of about 8 on 2 cores."""
    workers = int(os.environ.get("PYTEST_XDIST_WORKER_COUNT", "0"))
    if workers > 1:
        import torch

        cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
        share = max(1, (cores or 1) // workers)
        torch.set_num_threads(share)
        os.environ["OMP_NUM_THREADS"] = str(share)
        os.environ["MKL_NUM_THREADS"] = str(share)


# test files that take minutes: collected first, so that under pytest-xdist (-n 2, one file per
# worker) they start at once beside the rest instead of last on a worker that is already busy.
# xdist's loadfile hands out files largest-first unless --no-loadscope-reorder (in pyproject's
# addopts) keeps this order: without it, these few-test files were handed out last.
LONG_FILES = ("test_learning.py",)


def pytest_collection_modifyitems(config, items):
    items.sort(key=lambda item: item.path.name not in LONG_FILES)  # stable: same order otherwise


@pytest.fixture
def demo_cache(tmp_path_factory, monkeypatch):
    """MODEM_CACHE in the session's temporary folder: demos are collected once per test session
    (shared by pytest-xdist's workers: a cache file is written under a temporary name of its
    process and renamed) and never into the user's cache."""
    base = tmp_path_factory.getbasetemp()
    if os.environ.get("PYTEST_XDIST_WORKER"):  # base is <session>/popen-gw<i>
        base = base.parent
    cache = base / "modem-cache"
    monkeypatch.setenv("MODEM_CACHE", str(cache))
    return cache


@pytest.fixture(scope="session")
def output_dir() -> Path:
    """Where tests leave frames for a person to look at (default ./test-output)."""
    OUTPUT_DIR.mkdir(parents=True, exist_ok=True)
    return OUTPUT_DIR


class PointReach(gym.Env):
    """A 2-D point that must reach the origin; renders a 32x48 image with numpy.

    Tests the ``gym:`` contract: Box obs, bounded Box actions in [-2, 2], ``info["success"]``.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}  # noqa: RUF012

    def __init__(self, render_mode: str | None = None) -> None:
        self.render_mode = render_mode
        self.observation_space = gym.spaces.Box(-10, 10, shape=(2,), dtype=np.float64)
        self.action_space = gym.spaces.Box(-2.0, 2.0, shape=(2,), dtype=np.float32)
        self.pos = np.zeros(2)
        self.last_action = np.zeros(2)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.pos = self.np_random.uniform(-5, 5, size=2)
        return self.pos.copy(), {}

    def step(self, action):
        self.last_action = np.asarray(action, dtype=np.float64)
        self.pos = np.clip(self.pos + 0.5 * self.last_action, -10, 10)
        dist = float(np.linalg.norm(self.pos))
        return self.pos.copy(), -dist, False, False, {"success": dist < 0.5}

    def render(self):
        img = np.zeros((32, 48, 3), dtype=np.uint8)
        x = int(np.clip((self.pos[0] + 10) / 20 * 47, 0, 47))
        y = int(np.clip((10 - self.pos[1]) / 20 * 31, 0, 31))
        img[y, x] = 255
        return img


gym.register("ModemTestPointReach-v0", entry_point=PointReach, max_episode_steps=40)


class DivergingPointReach(PointReach):
    """PointReach whose state becomes NaN at its 5th step (the simulator "diverges") in
    episodes reset with a seed divisible by 5 below 10**9 (training seeds, not evaluation's)."""

    def reset(self, *, seed=None, options=None):
        self.diverges = seed is not None and seed % 5 == 0 and seed < 10**9
        self.t = 0
        return super().reset(seed=seed, options=options)

    def step(self, action):
        obs, reward, terminated, truncated, info = super().step(action)
        self.t += 1
        if self.diverges and self.t >= 5:
            obs = np.full_like(obs, np.nan)
        return obs, reward, terminated, truncated, info


gym.register("ModemTestDivergingReach-v0", entry_point=DivergingPointReach, max_episode_steps=40)


class TerminatingPointReach(PointReach):
    """PointReach that ends the episode (``terminated=True``) when the point is within 1 of
    the origin, with the reward -distance."""

    def step(self, action):
        obs, _, _, truncated, info = super().step(action)
        dist = float(np.linalg.norm(self.pos))
        return obs, -dist, dist < 1.0, truncated, info


gym.register(
    "ModemTestTerminatingReach-v0", entry_point=TerminatingPointReach, max_episode_steps=40
)


class FakeCore(SimCore):
    """A core whose success, reward and instability are scripted per simulator step.

    The frame encodes the simulator step count in its pixels, so frame order is checkable.
    """

    action_dim = 3
    proprio_dim = 2
    state_dim = 5
    camera_label = "fake"

    def __init__(
        self,
        reward_type: str = "sparse",
        success_at: set[int] | None = None,
        unstable_at: int | None = None,
        size: int = 8,
    ) -> None:
        self.reward_type = reward_type  # type: ignore[assignment]
        self.success_at = success_at or set()
        self.unstable_at = unstable_at
        self.size = size
        self.sim_steps = 0
        self.actions: list[np.ndarray] = []
        self.seeds: list[int | None] = []

    def reset(self, seed: int | None) -> None:
        self.seeds.append(seed)
        self.sim_steps = 0

    def step(self, action: np.ndarray) -> SubStep:
        if self.unstable_at is not None and self.sim_steps + 1 >= self.unstable_at:
            raise SimulatorUnstable("scripted")
        self.sim_steps += 1
        self.actions.append(action.copy())
        return SubStep(reward=1.0, success=self.sim_steps in self.success_at)

    def proprio(self) -> np.ndarray:
        return np.full(2, self.sim_steps, dtype=np.float32)

    def state(self) -> np.ndarray:
        return np.full(5, self.sim_steps, dtype=np.float32)

    def render(self) -> np.ndarray:
        return np.full((self.size, self.size, 3), self.sim_steps % 256, dtype=np.uint8)


@pytest.fixture
def fake_core_cls():
    return FakeCore


def heading_for_the_origin(env) -> np.ndarray:
    """The scripted PointReach controller: half the way to the origin, in [-1, 1] (the env
    scales actions to [-2, 2])."""
    return np.clip(-env.core.state() / 2, -1, 1).astype(np.float32)


@pytest.fixture(scope="session")
def point_reach_demos():
    """A function ``(path, n, image_size=None) -> path``: ``n`` scripted PointReach demos from
    :func:`heading_for_the_origin`, state only or with ``image_size`` px frames, saved to the
    .hdf5 ``path``. The one way the tests collect PointReach demos."""
    from modem.demos.format import save_demos
    from modem.demos.sources import collect_with_policy

    def collect(path: Path, n: int, image_size: int | None = None) -> Path:
        demos = collect_with_policy(
            "gym:ModemTestPointReach-v0",
            heading_for_the_origin,
            source="scripted",
            n=n,
            image_size=image_size,
        )
        return save_demos(demos, path)

    return collect


@pytest.fixture(scope="session")
def point_state_demos(point_reach_demos, tmp_path_factory) -> str:
    """Two state-only PointReach demos as an .hdf5 path (collected once per test session)."""
    return str(point_reach_demos(tmp_path_factory.mktemp("demos") / "point.hdf5", n=2))


@pytest.fixture
def keep_torch_threads():
    """For runs with threads=1 (torch.set_num_threads): later tests get their count back."""
    import torch

    threads = torch.get_num_threads()
    yield
    torch.set_num_threads(threads)
