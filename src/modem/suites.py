"""Which suite a task name belongs to, and whether its episodes are scored by success, from the
name alone: no suite is imported, so config checks, reward defaults and reports can ask."""

from __future__ import annotations

# the suites whose episodes report success (Meta-World, Adroit): their runs are scored by it,
# with sparse rewards by default; DMControl episodes never succeed, and a gym: task may not
# report it, so those are scored by return
SCORED_BY_SUCCESS: tuple[str, ...] = ("metaworld", "adroit")


def suite_of(task: str) -> str:
    """``"metaworld"`` (``mw-``), ``"adroit"`` (``adroit-``), ``"gym"`` (``gym:``), else
    ``"dmcontrol"``; case and surrounding spaces do not matter. It does not check that the
    task exists (``envs.registry.parse_task`` does)."""
    name = task.strip().lower()
    if name.startswith("mw-"):
        return "metaworld"
    if name.startswith("adroit-"):
        return "adroit"
    if name.startswith("gym:"):
        return "gym"
    return "dmcontrol"


def scored_by_success(task: str) -> bool:
    """Whether the task's episodes report success (Meta-World, Adroit), so that a run is
    judged by its success rate rather than its return."""
    return suite_of(task) in SCORED_BY_SUCCESS
