"""Recording episodes from a :class:`ModemEnv`, shared by every demo source and reader.

:class:`EpisodeRecorder` / :func:`rollout` record an episode with exactly the observation
layout, rewards and success rule the agent sees; :func:`replay_recorded` replays episodes
recorded elsewhere (hand_dapg human demos, D4RL/Minari) from their initial states;
:func:`proprio_from_state` slices a task's proprio vector from its full state. Sources
(:mod:`modem.demos.sources`, :mod:`modem.demos.mpc`) and readers
(:mod:`modem.demos.readers`) import this module, never each other (issue 12).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from modem.demos.episodes import DemoEpisode, DemoSet, package_versions
from modem.envs import ModemEnv, make_env, parse_task
from modem.envs.registry import default_episode_length
from modem.errors import ModemUserError

# A policy reads the env (env.core.state(), ...) and returns an action; if it has a ``reset()``
# method, that is called at the start of every episode.
Policy = Callable[[ModemEnv], np.ndarray]
ProgressFn = Callable[[str], None]


def proprio_from_state(task: str, states: np.ndarray) -> np.ndarray:
    """The proprio vector of ``task`` from its full low-dimensional observations (..., S)."""
    parsed = parse_task(task)
    if parsed.suite == "metaworld":
        from modem.envs.metaworld import proprio_from_state as mw

        return mw(states)
    if parsed.suite == "adroit":
        from modem.envs.adroit import proprio_from_state as adroit

        return adroit(parsed.native, states)
    return np.asarray(states, dtype=np.float32)


class EpisodeRecorder:
    """Collects one episode from a ModemEnv: the newest frame, proprio, full state and physics
    state after reset and after every step."""

    def __init__(self, env: ModemEnv) -> None:
        self.env = env
        self._parts: dict[str, list] = {}

    def _observe(self, obs: dict[str, np.ndarray]) -> None:
        core = self.env.core
        if "rgb" in obs:
            self._parts["frames"].append(obs["rgb"][-3:].copy())
        self._parts["proprio"].append(core.proprio().copy())
        self._parts["states"].append(core.state().copy())
        physics = core.physics_state()
        if physics is not None:
            self._parts["sim_states"].append(physics)

    def start(self, obs: dict[str, np.ndarray]) -> None:
        self._parts = {k: [] for k in ("frames", "proprio", "states", "sim_states")}
        self._parts.update(actions=[], rewards=[], success=[])
        self._observe(obs)

    def add(self, action: np.ndarray, obs: dict, reward: float, info: dict) -> None:
        self._parts["actions"].append(np.clip(action, -1, 1).astype(np.float32))
        self._parts["rewards"].append(reward)
        self._parts["success"].append(bool(info["success_now"]))
        self._observe(obs)

    def finish(self, seed: int | None = None, **info: Any) -> DemoEpisode:
        p = self._parts
        return DemoEpisode(
            frames=np.stack(p["frames"]) if p["frames"] else None,
            proprio=np.stack(p["proprio"]).astype(np.float32),
            states=np.stack(p["states"]).astype(np.float32),
            actions=np.stack(p["actions"]),
            rewards=np.asarray(p["rewards"], dtype=np.float32),
            success=np.asarray(p["success"], dtype=bool),
            sim_states=np.stack(p["sim_states"]) if p["sim_states"] else None,
            seed=seed,
            info=info,
        )


def recording_env(task: str, image_size: int | None, **env_kwargs: Any) -> ModemEnv:
    """The env demos are recorded in: frames + state at ``image_size``, or state only (None)."""
    obs_mode = "rgb+state" if image_size else "state"
    return make_env(task, obs=obs_mode, image_size=image_size or 224, **env_kwargs)


def rollout(
    env: ModemEnv, policy: Policy, seed: int, record: bool
) -> tuple[DemoEpisode | None, bool]:
    """Run one episode from ``reset(seed=seed)``; returns (episode if recorded, succeeded)."""
    obs, _ = env.reset(seed=seed)
    if callable(getattr(policy, "reset", None)):
        policy.reset()  # type: ignore[attr-defined]
    recorder = EpisodeRecorder(env) if record else None
    if recorder:
        recorder.start(obs)
    success = False
    while True:
        action = np.asarray(policy(env), dtype=np.float32)
        obs, reward, _, truncated, info = env.step(action)
        if recorder:
            recorder.add(action, obs, reward, info)
        success = info["success"]
        if truncated:  # a terminated user env is absorbing until then: full-length episodes
            break
    return (recorder.finish(seed=seed) if recorder else None), bool(success)


def demo_set_from_env(
    env: ModemEnv, source: str, episodes: list[DemoEpisode], **info: Any
) -> DemoSet:
    spec = env.task_spec
    return DemoSet(
        task=spec.task,
        suite=spec.suite,
        source=source,
        image_size=spec.image_size if spec.has_rgb else None,
        camera=spec.camera,
        action_repeat=spec.action_repeat,
        episodes=episodes,
        episode_length=spec.episode_length,
        versions=package_versions(),
        info=info,
    )


@dataclass
class RecordedEpisode:
    """An episode recorded elsewhere: initial simulator state, actions and observations."""

    init_state: dict[str, np.ndarray]
    actions: np.ndarray  # (T, A), one per recorded control step
    observations: np.ndarray  # (T or T+1, S), the observation before each action
    label: str


def replay_recorded(
    task: str,
    recorded: list[RecordedEpisode],
    *,
    n: int,
    image_size: int | None,
    recorded_repeat: int = 1,
    action_repeat: int = 2,
    require_success: bool = True,
    source: str = "human",
    progress: ProgressFn | None = None,
) -> DemoSet:
    """Replay recorded episodes from their initial states in our env and record them.

    Actions are replayed open-loop at the recorded rate, exactly as recorded (clipped to [-1, 1],
    as the env does), for the task's episode length. Subsampling rule for k = action_repeat /
    recorded_repeat: keep every k-th observation (the state after recorded steps 0, k, 2k, ...);
    the action of interaction step i is the mean of the k recorded actions it covers; its reward
    and success are those after its last recorded step. Each replay is compared with the
    recorded observations (proprio max/mean |difference|, and the door hinge for the door).
    """
    if action_repeat % recorded_repeat:
        raise ModemUserError(
            f"action_repeat={action_repeat} is not a multiple of the recorded {recorded_repeat}"
        )
    start = time.perf_counter()
    k = action_repeat // recorded_repeat
    parsed = parse_task(task)
    length = default_episode_length(parsed)
    if length is None:
        raise ModemUserError(f"{task}: replaying recorded episodes needs a suite task")
    steps = length * k

    def compare(replayed: np.ndarray, observed: np.ndarray) -> dict[str, float]:
        m = min(len(replayed), len(observed))
        diff = np.abs(
            proprio_from_state(task, replayed[:m]) - proprio_from_state(task, observed[:m])
        )
        out = {
            "proprio_max_abs_dev": round(float(diff.max()), 4),
            "proprio_mean_abs_dev": round(float(diff.mean()), 4),
        }
        if parsed.name == "adroit-door":  # observation[28] is the door hinge angle
            hinge = np.abs(replayed[:m, 28] - observed[:m, 28])
            out["door_hinge_max_abs_dev"] = round(float(hinge.max()), 4)
        return out

    def replay(ep: RecordedEpisode, env: ModemEnv) -> DemoEpisode:
        actions = np.clip(np.asarray(ep.actions, dtype=np.float32), -1, 1)
        if len(actions) < steps:  # hold the last action (never needed for the door demos)
            actions = np.concatenate([actions, np.repeat(actions[-1:], steps - len(actions), 0)])
        obs, _ = env.reset(seed=0, options={"initial_state": ep.init_state})
        recorder = EpisodeRecorder(env)
        recorder.start(obs)
        for t in range(steps):
            obs, reward, _, _, info = env.step(actions[t])
            recorder.add(actions[t], obs, reward, info)
        full = recorder.finish(seed=None)
        return DemoEpisode(
            frames=None if full.frames is None else full.frames[::k],
            proprio=full.proprio[::k],
            states=full.states[::k],
            actions=full.actions.reshape(length, k, -1).mean(axis=1),
            rewards=full.rewards[k - 1 :: k],
            success=full.success[k - 1 :: k],
            sim_states=None if full.sim_states is None else full.sim_states[::k],
            info={"replayed": ep.label, **compare(full.states, ep.observations)},
        )

    env_kwargs = dict(action_repeat=recorded_repeat, episode_length=steps)
    probe = make_env(task, obs="state", **env_kwargs)
    chosen, deviations, succeeded = [], {}, 0
    for i, ep in enumerate(recorded):
        episode = replay(ep, probe)
        deviations[ep.label] = {k_: v for k_, v in episode.info.items() if k_ != "replayed"}
        succeeded += episode.succeeded
        if episode.succeeded or not require_success:
            chosen.append(i)
        if progress:
            progress(f"{task} {source}: replayed {i + 1}/{len(recorded)}, {len(chosen)} successful")
    probe.close()
    if len(chosen) < n:
        raise ModemUserError(
            f"{task}: {len(chosen)} of {len(recorded)} {source} episodes succeed on replay; "
            f"{n} were asked for."
        )
    env = recording_env(task, image_size, **env_kwargs)
    episodes = []
    for i in chosen[:n]:
        episodes.append(replay(recorded[i], env))
        if progress:
            progress(f"{task} {source}: recorded {len(episodes)}/{n}")
    demos = DemoSet(
        task=parsed.name,
        suite=parsed.suite,
        source=source,
        image_size=image_size,
        camera=env.task_spec.camera,
        action_repeat=action_repeat,
        episodes=episodes,
        episode_length=length,
        versions=package_versions(),
        info={
            "attempts": len(recorded),
            "successes": succeeded,
            "success_rate": succeeded / len(recorded),
            "replay_deviation": deviations,
            "collect_seconds": round(time.perf_counter() - start, 1),
            "subsampling": f"every {k}-th observation; action = mean of the {k} recorded actions",
        },
    )
    env.close()
    return demos
