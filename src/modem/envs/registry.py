"""Task names (the reference implementation's) and per-suite defaults."""

from __future__ import annotations

import difflib
from dataclasses import dataclass

from modem.errors import ModemUserError, SuiteNotInstalledError
from modem.suites import scored_by_success

SUITES: tuple[str, ...] = ("metaworld", "adroit", "dmcontrol", "gym")

# Episode length in interaction steps (REFERENCE.md, Units).
EPISODE_LENGTH = {"metaworld": 100, "dmcontrol": 500}
ADROIT_EPISODE_LENGTH = {"door": 100, "hammer": 125, "pen": 50}

# The tasks the paper reports. REFERENCE.md names no Meta-World list; these are the 15 tasks of
# the paper's medium / hard / very hard groups (difficulty split of Seo et al. 2022), see
# docs/environments.md.
PAPER_TASKS: dict[str, tuple[str, ...]] = {
    "metaworld-medium": (
        "mw-basketball",
        "mw-box-close",
        "mw-coffee-push",
        "mw-peg-insert-side",
        "mw-sweep-into",
    ),
    "metaworld-hard": (
        "mw-assembly",
        "mw-hand-insert",
        "mw-pick-out-of-hole",
        "mw-pick-place",
        "mw-push",
    ),
    "metaworld-very-hard": (
        "mw-disassemble",
        "mw-pick-place-wall",
        "mw-shelf-place",
        "mw-stick-pull",
        "mw-stick-push",
    ),
    "adroit": ("adroit-door", "adroit-hammer", "adroit-pen"),
    "dmcontrol": ("humanoid-walk", "quadruped-run", "walker-run"),
}
# First word of DMControl task names, to say "install dm_control" rather than "unknown task".
DMC_DOMAINS = frozenset(
    [
        "acrobot",
        "cartpole",
        "cheetah",
        "cup",
        "dog",
        "finger",
        "fish",
        "hopper",
        "humanoid",
        "lqr",
        "manipulator",
        "pendulum",
        "point",
        "quadruped",
        "reacher",
        "stacker",
        "swimmer",
        "walker",
    ]
)
PAPER_METAWORLD_TASKS = tuple(
    t for group, tasks in PAPER_TASKS.items() if group.startswith("metaworld") for t in tasks
)


@dataclass(frozen=True)
class ParsedTask:
    suite: str
    name: str  # our name, normalised
    native: str  # the suite's own id: Meta-World env name, Adroit task, DMC name, gym id


def _suite_tasks(suite: str) -> list[str]:
    if suite == "metaworld":
        from modem.envs import metaworld

        return metaworld.task_names()
    if suite == "adroit":
        from modem.envs import adroit

        return adroit.task_names()
    if suite == "dmcontrol":
        from modem.envs import dmcontrol

        return dmcontrol.task_names()
    return []


def list_tasks(suite: str | None = None) -> dict[str, list[str] | str]:
    """Task names by suite; a suite whose package is missing maps to its install hint."""
    out: dict[str, list[str] | str] = {}
    for s in SUITES[:3] if suite is None else (suite,):
        try:
            out[s] = _suite_tasks(s)
        except SuiteNotInstalledError as exc:
            out[s] = str(exc)
    return out


def _all_known() -> list[str]:
    names: list[str] = []
    for tasks in list_tasks().values():
        if isinstance(tasks, list):
            names += tasks
    return names


def _unknown(task: str, candidates: list[str] | None = None) -> ModemUserError:
    pool = candidates if candidates is not None else _all_known()
    close = difflib.get_close_matches(task, pool, n=5, cutoff=0.6)
    hint = f" Did you mean: {', '.join(close)}?" if close else ""
    return ModemUserError(
        f"unknown task {task!r}.{hint} Run `modem envs` for the list, or use "
        "gym:<registered Gymnasium id> for your own environment."
    )


def parse_task(task: str) -> ParsedTask:
    """Map a task name to its suite; raise with close matches when it does not exist."""
    if not isinstance(task, str) or not task.strip():
        raise ModemUserError("task must be a non-empty string, e.g. task=mw-assembly.")
    raw = task.strip()
    if raw.startswith("gym:"):
        env_id = raw[4:]
        if not env_id:
            raise ModemUserError("gym: needs a registered Gymnasium id, e.g. gym:MyRobot-v0.")
        return ParsedTask("gym", raw, env_id)
    name = raw.lower().replace("_", "-")
    if name.startswith("mw-"):
        tasks = _suite_tasks("metaworld")
        if name not in tasks:
            raise _unknown(name, tasks)
        return ParsedTask("metaworld", name, name[3:])
    if name.startswith("adroit-"):
        if name[7:] not in ADROIT_EPISODE_LENGTH:
            raise _unknown(name, [f"adroit-{t}" for t in ADROIT_EPISODE_LENGTH])
        return ParsedTask("adroit", name, name[7:])
    try:
        dmc = _suite_tasks("dmcontrol")
    except SuiteNotInstalledError:
        dmc = None
    if dmc is not None and name in dmc:
        return ParsedTask("dmcontrol", name, name)
    if dmc is None and name.split("-")[0] in DMC_DOMAINS:
        from modem.envs.dmcontrol import INSTALL_HINT

        raise SuiteNotInstalledError(f"{name} is a DMControl task. {INSTALL_HINT}")
    raise _unknown(name)


def suite_reward_type(task: str) -> str:
    """The reward ``task`` gets when ``reward`` is not set, from its name alone (no suite is
    imported): ``"sparse"`` (success - 1 per step) for Meta-World and Adroit, ``"dense"`` for
    DMControl and gym: tasks."""
    return "sparse" if scored_by_success(task) else "dense"


def default_episode_length(parsed: ParsedTask) -> int | None:
    """Interaction steps per episode; None for gym: tasks (taken from the env's spec)."""
    if parsed.suite == "adroit":
        return ADROIT_EPISODE_LENGTH[parsed.native]
    return EPISODE_LENGTH.get(parsed.suite)
