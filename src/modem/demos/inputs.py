"""What every ``modem demos`` verb reads: a demo file in our format, a LeRobotDataset folder
(``meta/info.json``), a reference-format folder (the MoDem reference's per-episode ``.pt``
files) or a local Minari dataset id, told apart as ``modem demos convert`` tells them apart
(issue 12: check and show read what convert reads).
"""

from __future__ import annotations

import re
import shlex
from pathlib import Path

from modem.demos.episodes import DemoSet
from modem.demos.format import load_demos
from modem.errors import ModemUserError

# a Minari dataset id: [namespace/]name-v<version>, e.g. D4RL/door/human-v2
MINARI_ID = re.compile(r"[A-Za-z0-9_.-]+(/[A-Za-z0-9_.-]+)*-v\d+")
KINDS = ("file", "lerobot", "reference", "minari")


class TaskNeeded(ModemUserError):
    """A reference folder or Minari id was given without the task it holds demos of."""


def input_kind(path: str | Path) -> str:
    """``lerobot`` for a folder holding ``meta/info.json``, ``reference`` for another folder,
    ``minari`` for a Minari id that is not a path here, else ``file`` (our HDF5 format; a
    missing file is reported by the reader)."""
    p = Path(path)
    if p.is_dir():
        return "lerobot" if (p / "meta" / "info.json").is_file() else "reference"
    if not p.exists() and MINARI_ID.fullmatch(str(path)) and p.suffix not in (".hdf5", ".h5"):
        return "minari"
    return "file"


def reference_tasks(folder: Path) -> list[str]:
    """Names of the episode folders in a reference-format folder: ``demonstrations/<task>/``
    holding ``*.pt`` files, or ``folder`` itself when it holds them."""
    root = folder / "demonstrations"
    if root.is_dir():
        return [d.name for d in sorted(root.iterdir()) if d.is_dir() and any(d.glob("*.pt"))]
    return [folder.name] if any(folder.glob("*.pt")) else []


def _the_one_task(names: list[str]) -> str | None:
    """The task name of a folder's one task, where it is a task here; else None."""
    from modem.envs import parse_task

    if len(names) != 1:
        return None
    try:
        return parse_task(names[0]).name
    except ModemUserError:
        return None


def _task_of_folder(folder: Path, verb: str) -> str:
    names = reference_tasks(folder)
    if not names:
        raise ModemUserError(
            f"{folder} is a folder without reference demos (no *.pt files in it or in "
            "demonstrations/<task>/); give a .hdf5 demo file or a reference-format folder"
        )
    task = _the_one_task(names)
    if task is not None:
        return task
    q = shlex.quote(str(folder))
    which = f" (it holds {', '.join(names)})" if len(names) > 1 else ""
    raise TaskNeeded(
        f"{folder} is a reference-format demo folder{which}: name its task, "
        f"`modem demos {verb} {q} task=T`, or convert it, "
        f"`modem demos convert {q} task=T out=demos.hdf5`"
    )


def _task_of_lerobot(folder: Path, verb: str) -> str:
    """The task of a LeRobot folder whose one task string is a task name here (as our export
    writes it), else :class:`TaskNeeded`."""
    from modem.demos.lerobot import lerobot_tasks

    names = lerobot_tasks(folder)
    task = _the_one_task(names)
    if task is not None:
        return task
    q = shlex.quote(str(folder))
    which = f" (its tasks: {'; '.join(n[:60] for n in names[:3])})" if names else ""
    raise TaskNeeded(
        f"{folder} is a LeRobot dataset{which}: name the task it demonstrates, "
        f"`modem demos {verb} {q} task=T`, or convert it, "
        f"`modem demos convert {q} task=T out=demos.hdf5`"
    )


def read_any(
    path: str | Path,
    task: str | None = None,
    *,
    verb: str = "check",
    image_size: int | None = 224,
    action_repeat: int = 2,
    dataset_action_repeat: int = 1,
    camera: str | None = None,
) -> DemoSet:
    """The demo set at ``path``, whatever its kind (see :func:`input_kind`), read as
    ``modem demos convert`` reads it. ``task`` is needed for a Minari id, for a reference
    folder whose task is not its folder name and for a LeRobot folder whose task is not a task
    name here; ``verb`` names the command in the messages that ask for it. ``image_size`` is
    the frame size of Minari replays (None: no frames); LeRobot frames keep their recorded size
    (the centre square), ``camera`` picks one of several."""
    kind = input_kind(path)
    if kind == "file":
        return load_demos(path)
    if kind == "lerobot":
        from modem.demos.lerobot import read_lerobot

        folder = Path(path)
        return read_lerobot(
            folder,
            task or _task_of_lerobot(folder, verb),
            camera=camera,
            action_repeat=action_repeat,
        )
    if kind == "reference":
        from modem.demos.readers import read_reference_folder

        folder = Path(path)
        return read_reference_folder(
            folder, task or _task_of_folder(folder, verb), action_repeat=action_repeat
        )
    if not task:
        q = shlex.quote(str(path))
        raise TaskNeeded(
            f"{path} is a Minari dataset id: name its task, `modem demos {verb} {q} task=T`, "
            f"or convert it, `modem demos convert {q} task=T out=demos.hdf5`"
        )
    from modem.demos.readers import read_minari

    return read_minari(
        str(path),
        task,
        image_size=image_size,
        dataset_action_repeat=dataset_action_repeat,
        action_repeat=action_repeat,
    )
