"""Where demonstrations come from: scripted (Meta-World), human and expert (Adroit), mpc
(DMControl, planning with the true simulator), and trained checkpoints (trainer issue).

Every source records through :class:`~modem.demos.recording.EpisodeRecorder` on a
:func:`modem.envs.make_env` env, so demos have exactly the observation layout, rewards and
success rule the agent sees.
Policy sources are deterministic given the episode seed: candidate seeds are first tried
without rendering (fast), and only successful ones are replayed with frames.

The policy and MPC sources hand each recorded episode to ``on_episode`` (the set so far) and
continue from a set of ``done`` episodes: :mod:`modem.demos.partial` saves the one and reads
the other back, so that a stopped collection loses at most the episode under way.
"""

from __future__ import annotations

import os
import time
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from modem.demos.episodes import DemoSet
from modem.demos.recording import (
    EpisodeRecorder,
    Policy,
    ProgressFn,
    RecordedEpisode,
    demo_set_from_env,
    recording_env,
    replay_recorded,
    rollout,
)
from modem.envs import ModemEnv, make_env, parse_task
from modem.errors import ModemUserError

# re-exported: these lived here before modem.demos.recording (issue 12)
__all__ = [
    "EpisodeRecorder",
    "Policy",
    "ProgressFn",
    "RecordedEpisode",
    "collect",
    "collect_with_policy",
    "default_source",
    "demo_set_from_env",
    "replay_recorded",
    "rollout",
]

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
    done: DemoSet | None = None,
    on_episode: Callable[[DemoSet], None] | None = None,
    **env_kwargs: Any,
) -> DemoSet:
    """Try seeds ``seed, seed+1, ...`` without rendering; replay the first ``n`` successful
    ones (all, if ``require_success`` is False) with frames and record them. Episodes of
    ``done`` (an earlier, stopped collection of the same seeds) are kept instead of recorded
    again; ``on_episode`` gets the set so far after each recorded episode."""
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
    env = recording_env(task, image_size, **env_kwargs)
    episodes = list(done.episodes) if done is not None else []
    if [ep.seed for ep in episodes] != chosen[: len(episodes)]:  # not these seeds' episodes
        episodes = []
    earlier = float(done.info.get("collect_seconds", 0.0)) if episodes and done else 0.0

    def demo_set() -> DemoSet:
        return demo_set_from_env(
            env,
            source,
            list(episodes),
            attempts=tried,
            successes=len(chosen),
            success_rate=len(chosen) / tried,
            collect_seconds=round(earlier + time.perf_counter() - start, 1),
        )

    for s in chosen[len(episodes) :]:
        episode, ok = rollout(env, policy, s, record=True)
        assert episode is not None
        if require_success and not ok:
            raise RuntimeError(f"{task}: seed {s} succeeded without rendering but not with it")
        episodes.append(episode)
        if progress:
            progress(f"{task}: recorded {len(episodes)}/{n}")
        if on_episode and len(episodes) < n:
            on_episode(demo_set())
    demos = demo_set()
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


# -- Adroit human demonstrations, replayed ---------------------------------------------------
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
    done: DemoSet | None = None,
    on_episode: Callable[[DemoSet], None] | None = None,
    **source_kwargs: Any,
) -> DemoSet:
    """Collect ``n`` successful demonstrations of ``task`` from ``source`` (default per suite).

    ``done`` / ``on_episode``: continue a stopped collection / see each recorded episode (the
    scripted, expert and mpc sources; the human replays take seconds and start afresh)."""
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
            task, n=n, image_size=image_size, seed=seed, progress=progress, done=done,
            on_episode=on_episode, **source_kwargs,
        )  # fmt: skip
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
        done=done,
        on_episode=on_episode,
    )
