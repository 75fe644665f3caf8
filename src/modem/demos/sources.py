"""Where demonstrations come from: scripted (Meta-World), human and expert (Adroit), mpc
(DMControl, planning with the true simulator), and trained checkpoints (trainer issue).

Every source records through :class:`EpisodeRecorder` on a :func:`modem.envs.make_env` env, so
demos have exactly the observation layout, rewards and success rule the agent sees.
Policy sources are deterministic given the episode seed: candidate seeds are first tried
without rendering (fast), and only successful ones are replayed with frames.
"""

from __future__ import annotations

import os
import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from modem.demos.format import DemoEpisode, DemoSet, package_versions
from modem.envs import ModemEnv, make_env, parse_task
from modem.envs.registry import default_episode_length
from modem.errors import ModemUserError

# A policy reads the env (env.core.state(), ...) and returns an action; if it has a ``reset()``
# method, that is called at the start of every episode.
Policy = Callable[[ModemEnv], np.ndarray]
ProgressFn = Callable[[str], None]

DEFAULT_SOURCE = {"metaworld": "scripted", "dmcontrol": "mpc"}
ADROIT_DEFAULT_SOURCE = {"door": "human", "hammer": "expert", "pen": "expert"}


def default_source(task: str) -> str:
    parsed = parse_task(task)
    if parsed.suite == "adroit":
        return ADROIT_DEFAULT_SOURCE[parsed.native]
    if parsed.suite in DEFAULT_SOURCE:
        return DEFAULT_SOURCE[parsed.suite]
    raise ModemUserError(f"{task}: no built-in demo source for {parsed.suite} tasks")


def data_dir(explicit: str | os.PathLike | None = None) -> Path:
    """The folder holding ``hand_dapg/``: ``explicit`` (config ``data_dir=``) or $MODEM_DATA."""
    value = explicit or os.environ.get("MODEM_DATA")
    if not value:
        raise ModemUserError(
            "Adroit human/expert demos need the hand_dapg files: set MODEM_DATA=/path/to/data "
            "(or data_dir=/path/to/data), a folder holding hand_dapg/ with door-v0_demos.pickle "
            "and <task>-v0.pickle from the public aravindr93/hand_dapg repository."
        )
    path = Path(value).expanduser()
    if not (path / "hand_dapg").is_dir():
        raise ModemUserError(f"{path} has no hand_dapg/ folder (from MODEM_DATA or data_dir)")
    return path / "hand_dapg"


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
        obs, reward, terminated, truncated, info = env.step(action)
        if recorder:
            recorder.add(action, obs, reward, info)
        success = info["success"]
        if terminated or truncated:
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


def collect_with_policy(
    task: str,
    policy: Policy,
    *,
    source: str,
    n: int,
    image_size: int | None,
    seed: int = 0,
    max_attempts: int | None = None,
    progress: ProgressFn | None = None,
    require_success: bool = True,
    **env_kwargs: Any,
) -> DemoSet:
    """Try seeds ``seed, seed+1, ...`` without rendering; replay the first ``n`` successful
    ones (all, if ``require_success`` is False) with frames and record them."""
    max_attempts = max_attempts or 20 * n
    probe = make_env(task, obs="state", **env_kwargs)
    chosen: list[int] = []
    tried = 0
    start = time.perf_counter()
    for s in range(seed, seed + max_attempts):
        _, ok = rollout(probe, policy, s, record=False)
        tried += 1
        if ok or not require_success:
            chosen.append(s)
        if progress:
            progress(f"{task}: tried {tried} seeds, {len(chosen)}/{n} successful")
        if len(chosen) == n:
            break
    probe.close()
    if len(chosen) < n:
        raise ModemUserError(
            f"{task}: the {source} source succeeded in {len(chosen)} of {tried} episodes; "
            f"{n} successful ones were asked for. Raise max_attempts or lower n."
        )
    obs_mode = "rgb+state" if image_size else "state"
    env = make_env(task, obs=obs_mode, image_size=image_size or 224, **env_kwargs)
    episodes = []
    for s in chosen:
        episode, ok = rollout(env, policy, s, record=True)
        assert episode is not None
        if require_success and not ok:
            raise RuntimeError(f"{task}: seed {s} succeeded without rendering but not with it")
        episodes.append(episode)
        if progress:
            progress(f"{task}: recorded {len(episodes)}/{n}")
    demos = demo_set_from_env(
        env,
        source,
        episodes,
        attempts=tried,
        successes=len(chosen),
        success_rate=len(chosen) / tried,
        collect_seconds=round(time.perf_counter() - start, 1),
    )
    env.close()
    return demos


# -- Meta-World: scripted expert policies ------------------------------------------------------
def metaworld_scripted_policy(task: str) -> Policy:
    from metaworld.policies import ENV_POLICY_MAP

    name = parse_task(task).native
    policy = ENV_POLICY_MAP[f"{name}-v3"]()

    def act(env: ModemEnv) -> np.ndarray:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # "Constant(s) may be too high" on every call
            action = policy.get_action(env.core.state().astype(np.float64))
        return np.clip(action, -1, 1)

    return act


# -- Adroit: DAPG expert policies ------------------------------------------------------------
def adroit_expert_policy(task: str, data: str | os.PathLike | None = None) -> Policy:
    from modem.demos.legacy import load_dapg_policy

    name = parse_task(task).native
    expert = load_dapg_policy(data_dir(data) / f"{name}-v0.pickle")

    def act(env: ModemEnv) -> np.ndarray:
        return np.clip(expert.act(env.core.state()), -1, 1)

    return act


# -- Recorded simulator-rate episodes (Adroit human demos, D4RL/Minari), replayed ------------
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
        from modem.demos.readers import proprio_from_state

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
    obs_mode = "rgb+state" if image_size else "state"
    env = make_env(task, obs=obs_mode, image_size=image_size or 224, **env_kwargs)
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


def replay_human_door(
    n: int,
    *,
    image_size: int | None,
    data: str | os.PathLike | None = None,
    progress: ProgressFn | None = None,
) -> DemoSet:
    """The 25 hand_dapg door human demos (simulator rate), replayed from their initial states
    with :func:`replay_recorded`; the first ``n`` that succeed under our rule are kept."""
    from modem.demos.legacy import load_human_demos

    raw = load_human_demos(data_dir(data) / "door-v0_demos.pickle")
    recorded = [
        RecordedEpisode(
            init_state=d["init_state_dict"],
            actions=np.asarray(d["actions"]),
            observations=np.asarray(d["observations"]),
            label=f"door-v0_demos[{i}]",
        )
        for i, d in enumerate(raw)
    ]
    return replay_recorded(
        "adroit-door", recorded, n=n, image_size=image_size, source="human", progress=progress
    )


def source_success_rate(
    task: str, source: str | None = None, *, episodes: int = 50, seed: int = 0, data=None
) -> float:
    """Fraction of ``episodes`` (seeds seed..seed+episodes-1, no rendering) in which a policy
    source (scripted, expert) succeeds at some step."""
    source = source or default_source(task)
    if source == "scripted":
        policy = metaworld_scripted_policy(task)
    elif source == "expert":
        policy = adroit_expert_policy(task, data)
    else:
        raise ModemUserError(f"source_success_rate is for policy sources, not {source}")
    env = make_env(task, obs="state")
    wins = sum(rollout(env, policy, s, record=False)[1] for s in range(seed, seed + episodes))
    env.close()
    return wins / episodes


SOURCES = ("scripted", "human", "expert", "mpc", "checkpoint")


def collect(
    task: str,
    *,
    n: int = 5,
    source: str | None = None,
    image_size: int | None = 224,
    seed: int = 0,
    data: str | os.PathLike | None = None,
    max_attempts: int | None = None,
    progress: ProgressFn | None = None,
    **source_kwargs: Any,
) -> DemoSet:
    """Collect ``n`` successful demonstrations of ``task`` from ``source`` (default per suite)."""
    parsed = parse_task(task)
    source = source or default_source(task)
    if source not in SOURCES:
        raise ModemUserError(f"source={source!r} is not allowed; use one of {', '.join(SOURCES)}")
    if n < 1:
        raise ModemUserError(f"n={n} is not allowed; collect at least 1 demonstration")
    allowed = {
        "scripted": ("metaworld",),
        "human": ("adroit",),
        "expert": ("adroit",),
        "mpc": ("dmcontrol",),
        "checkpoint": ("metaworld", "adroit", "dmcontrol", "gym"),
    }[source]
    if parsed.suite not in allowed or (source == "human" and parsed.native != "door"):
        what = "adroit-door" if source == "human" else " and ".join(allowed) + " tasks"
        raise ModemUserError(f"source={source} is for {what}, not {task}")
    if source == "scripted":
        policy = metaworld_scripted_policy(task)
    elif source == "expert":
        policy = adroit_expert_policy(task, data)
    elif source == "human":
        return replay_human_door(n, image_size=image_size, data=data, progress=progress)
    elif source == "mpc":
        from modem.demos.mpc import collect_mpc

        return collect_mpc(
            task, n=n, image_size=image_size, seed=seed, progress=progress, **source_kwargs
        )
    else:
        raise ModemUserError(
            "source=checkpoint needs the trainer (issue 4): it will roll out a trained agent's "
            "checkpoint; until then use the scripted, human, expert or mpc sources."
        )
    return collect_with_policy(
        task,
        policy,
        source=source,
        n=n,
        image_size=image_size,
        seed=seed,
        max_attempts=max_attempts,
        progress=progress,
    )
