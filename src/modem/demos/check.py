"""``modem demos check``: the problems of a demo file, a LeRobot or reference folder or a Minari
dataset.

The validation itself lives in :mod:`modem.demos.validate` (shared with ``load_demos`` and
training's demo loading); its names are re-exported here.
"""

from __future__ import annotations

from pathlib import Path

from modem.demos.inputs import TaskNeeded, read_any
from modem.demos.validate import TaskDims, find_problems, task_dims, validate
from modem.errors import ModemUserError

__all__ = ["TaskDims", "check_file", "find_problems", "task_dims", "validate"]


def check_file(
    path: str | Path,
    task: str | None = None,
    *,
    require_success: bool = True,
    camera: str | None = None,
) -> list[str]:
    """Problems of the demos at ``path`` (prefixed with ``path``), an empty list when valid.

    ``path`` is a demo file, a LeRobot or reference-format folder or a Minari dataset id, read as
    ``modem demos convert`` reads it (Minari replays without frames: their frames would be our
    own renders). What stops it being read at all (missing, damaged, or declaring more data
    than it stores) is the one problem returned; a reference folder or Minari id whose task is
    not known raises :class:`~modem.demos.inputs.TaskNeeded` asking for ``task=``."""
    try:
        demos = read_any(path, task, verb="check", image_size=None, camera=camera)
    except TaskNeeded:
        raise
    except ModemUserError as exc:
        return [str(exc)]
    dims = task_dims(task or demos.task)
    return [f"{path}: {p}" for p in find_problems(demos, dims, require_success=require_success)]
