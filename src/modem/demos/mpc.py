"""DMControl demonstrations from MPC that plans with the true simulator (as the paper did).

At every interaction step, MPPI samples action sequences around a warm-started mean, rolls
them out from a copy of the current MuJoCo state with ``mujoco.rollout`` (C, multi-threaded),
scores them with the task's own reward (``task.get_reward`` on the rolled-out states, at each
interaction-step boundary, times the action repeat), refits the mean to the best sequences and
executes the first action of the mean. No learned model is involved.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from modem.demos.episodes import DemoEpisode, DemoSet
from modem.demos.recording import ProgressFn, demo_set_from_env, rollout
from modem.envs import ModemEnv, make_env


@dataclass(frozen=True)
class MPPIConfig:
    """Planner settings (defaults sized for a 2-core CPU; raise samples/horizon on bigger ones)."""

    horizon: int = 8  # interaction steps planned ahead
    samples: int = 96  # action sequences per iteration
    iterations: int = 3
    elites: int = 12  # sequences the mean and std are refit to
    temperature: float = 1.0  # weights exp(temperature * (R - max R)) over the elites
    init_std: float = 0.6
    min_std: float = 0.05
    momentum: float = 0.1


class TrueSimulatorMPPI:
    """MPPI on a DMControl env's own physics; ``act()`` plans from the env's current state."""

    def __init__(self, env: ModemEnv, config: MPPIConfig, seed: int = 0) -> None:
        import mujoco
        import mujoco.rollout

        self.mujoco = mujoco
        self.env = env
        self.cfg = config
        dm_env = env.core._env
        self.task = dm_env.task
        self.physics = dm_env.physics.copy(share_model=True)  # scratch physics for rewards
        self.model = self.physics.model.ptr
        self.real_data = dm_env.physics.data.ptr
        self.sub_steps = int(dm_env._n_sub_steps) * env.task_spec.action_repeat
        self.low, self.high = env.core._low, env.core._high
        self.nu = env.action_space.shape[0]
        threads = max(1, min(os.cpu_count() or 1, 4))
        self.datas = [mujoco.MjData(self.model) for _ in range(threads)]
        self.roller = mujoco.rollout.Rollout(nthread=threads)
        self.spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
        self.rng = np.random.default_rng(seed)
        self.mean = np.zeros((config.horizon, self.nu))

    def reset(self) -> None:
        self.mean = np.zeros((self.cfg.horizon, self.nu))

    def _returns(self, sequences: np.ndarray) -> np.ndarray:
        """Predicted return of each action sequence (N, H, A) in [-1, 1] from the real state."""
        mj = self.mujoco
        n, h, _ = sequences.shape
        size = mj.mj_stateSize(self.model, self.spec)
        start = np.empty(size)
        mj.mj_getState(self.model, self.real_data, start, self.spec)
        ctrl = self.low + (sequences + 1.0) * 0.5 * (self.high - self.low)
        ctrl = np.repeat(ctrl, self.sub_steps, axis=1)  # (N, H * sub_steps, nu)
        states, _ = self.roller.rollout(
            self.model, self.datas, np.tile(start, (n, 1)), ctrl, skip_checks=False
        )
        boundary = states[:, self.sub_steps - 1 :: self.sub_steps]  # (N, H, size)
        scratch = self.physics.data.ptr
        rewards = np.empty((n, h))
        with self.physics.reset_context():
            pass  # makes dm_control's cached named views valid for the scratch copy
        for i in range(n):
            for t in range(h):
                mj.mj_setState(self.model, scratch, boundary[i, t], self.spec)
                mj.mj_forward(self.model, scratch)
                rewards[i, t] = self.task.get_reward(self.physics)
        rewards = np.nan_to_num(rewards, nan=0.0)
        return rewards.sum(axis=1) * self.env.task_spec.action_repeat

    def act(self) -> np.ndarray:
        cfg = self.cfg
        mean = self.mean.copy()
        std = np.full_like(mean, cfg.init_std)
        for _ in range(cfg.iterations):
            noise = self.rng.standard_normal((cfg.samples, *mean.shape))
            samples = np.clip(mean[None] + std[None] * noise, -1, 1)
            samples[0] = mean  # keep the current mean in the candidate set
            returns = self._returns(samples)
            elite = np.argsort(returns)[-cfg.elites :]
            score = np.exp(cfg.temperature * (returns[elite] - returns[elite].max()))
            score /= score.sum()
            new_mean = np.einsum("n,nha->ha", score, samples[elite])
            new_std = np.sqrt(np.einsum("n,nha->ha", score, (samples[elite] - new_mean[None]) ** 2))
            mean = cfg.momentum * mean + (1 - cfg.momentum) * new_mean
            std = np.clip(new_std, cfg.min_std, cfg.init_std)
        # warm start: shift by one step for the next call
        self.mean = np.concatenate([mean[1:], np.zeros((1, self.nu))])
        return mean[0].astype(np.float32)


def collect_mpc(
    task: str,
    *,
    n: int,
    image_size: int | None,
    seed: int = 0,
    progress: ProgressFn | None = None,
    episode_length: int | None = None,
    done: DemoSet | None = None,
    on_episode: Callable[[DemoSet], None] | None = None,
    **planner: Any,
) -> DemoSet:
    """``n`` episodes of ``task`` (seeds seed..seed+n-1) acted by :class:`TrueSimulatorMPPI`.

    All are kept (DMControl has no success signal); their returns are in the set's info.
    ``on_episode`` gets the set so far after each episode but the last, with the planner's
    random state in its info (``RNG_KEY``); a ``done`` set of that kind (the same seeds and
    planner) is continued from there, so that the episodes after it are the ones an
    uninterrupted collection records."""
    config = MPPIConfig(**planner)
    obs_mode = "rgb+state" if image_size else "state"
    env = make_env(
        task, obs=obs_mode, image_size=image_size or 224, seed=seed, episode_length=episode_length
    )
    mppi = TrueSimulatorMPPI(env, config, seed=seed)
    steps = env.task_spec.episode_length
    episodes: list[DemoEpisode] = []
    earlier = 0.0
    if done is not None and _continues(done, seed, config, n):
        episodes = list(done.episodes)
        mppi.rng.bit_generator.state = done.info[RNG_KEY]
        earlier = float(done.info.get("collect_seconds", 0.0))
    start = time.perf_counter()

    def demo_set(**extra: Any) -> DemoSet:
        return demo_set_from_env(
            env,
            "mpc",
            list(episodes),
            returns=[round(ep.total_return, 2) for ep in episodes],
            planner=asdict(config),
            collect_seconds=round(earlier + time.perf_counter() - start, 1),
            **extra,
        )

    for i in range(len(episodes), n):
        t0 = time.perf_counter()
        counter = {"t": 0}

        def policy(_env: ModemEnv, i: int = i, counter: dict = counter) -> np.ndarray:
            counter["t"] += 1
            if progress and counter["t"] % 25 == 0:
                progress(f"{task} mpc: episode {i + 1}/{n}, step {counter['t']}/{steps}")
            return mppi.act()

        policy.reset = mppi.reset  # type: ignore[attr-defined]
        episode, _ = rollout(env, policy, seed + i, record=True)
        assert episode is not None
        episode.info["seconds"] = round(time.perf_counter() - t0, 1)
        episodes.append(episode)
        if on_episode and len(episodes) < n:
            on_episode(demo_set(**{RNG_KEY: mppi.rng.bit_generator.state, "first_seed": seed}))
    demos = demo_set()
    env.close()
    return demos


# where a partial MPC set keeps the planner's random state for the episodes after it
RNG_KEY = "mpc_rng_state"


def _continues(done: DemoSet, seed: int, config: MPPIConfig, n: int) -> bool:
    """Whether ``done`` is a stopped collection this one continues: its episodes are those of
    seeds seed, seed+1, .. with this planner, and it kept the planner's random state."""
    seeds = [ep.seed for ep in done.episodes]
    return (
        RNG_KEY in done.info
        and done.info.get("first_seed") == seed
        and done.info.get("planner") == asdict(config)
        and seeds == list(range(seed, seed + len(seeds)))
        and len(seeds) < n
    )
