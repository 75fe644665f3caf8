"""Which suite a task name belongs to, and whether its episodes are scored by success, from the
name alone: no suite is imported, so config checks, reward defaults and reports can ask."""

from __future__ import annotations

# the suites whose episodes report success (Meta-World, Adroit): their runs are scored by it,
# with sparse rewards by default; DMControl episodes never succeed, and a gym: task may not
# report it, so those are scored by return
SCORED_BY_SUCCESS: tuple[str, ...] = ("metaworld", "adroit")


def suite_of(task: str) -> str:
    """``"metaworld"`` (``mw-``), ``"adroit"`` (``adroit-``), ``"gym"`` (``gym:``), else
    ``"dmcontrol"``; surrounding spaces do not matter, nor does case outside a ``gym:`` id
    (as ``envs.registry.parse_task`` reads names; it also checks that the task exists)."""
    raw = task.strip()
    if raw.startswith("gym:"):
        return "gym"
    name = raw.lower()
    if name.startswith("mw-"):
        return "metaworld"
    if name.startswith("adroit-"):
        return "adroit"
    return "dmcontrol"


def scored_by_success(task: str) -> bool:
    """Whether the task's episodes report success (Meta-World, Adroit), so that a run is
    judged by its success rate rather than its return."""
    return suite_of(task) in SCORED_BY_SUCCESS
