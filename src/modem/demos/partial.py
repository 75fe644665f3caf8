"""Collecting a demo set so that a stop loses at most the episode under way.

Each recorded episode is saved, with the ones before it, beside the output as
``<out>.partial`` (the same HDF5 format, written atomically); the same collection started
again (``modem demos collect`` with the same settings, or a training run that collects its
demos) continues from it and removes it once the whole set is saved. An MPC episode takes
minutes on a small CPU (docs/demos.md), a whole set half an hour or more.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from pathlib import Path
from typing import Any

from modem.demos.episodes import DemoSet
from modem.demos.format import load_demos, save_demos
from modem.demos.recording import ProgressFn
from modem.errors import ModemUserError


def partial_path(out: str | os.PathLike) -> Path:
    """Where the episodes of an unfinished collection into ``out`` are kept."""
    out = Path(out)
    return out.with_name(out.name + ".partial")


def _earlier_episodes(
    partial: Path, task: str, source: str, image_size: int | None, log: Callable[[str], None]
) -> DemoSet | None:
    """The stopped collection in ``partial``, where it is one of these settings (else None,
    said in the log: it is then overwritten)."""
    if not partial.is_file():
        return None
    try:
        done = load_demos(partial)
    except (ModemUserError, OSError) as err:
        log(f"demos: {partial} is unreadable ({err}); collecting afresh")
        return None
    if (done.task, done.source, done.image_size) != (task, source, image_size):
        log(f"demos: {partial} holds {done.task} from source={done.source} at image_size="
            f"{done.image_size}, not this collection; collecting afresh")  # fmt: skip
        return None
    return done


def collect_resumable(
    task: str,
    out: str | os.PathLike,
    *,
    n: int,
    source: str,
    image_size: int | None,
    seed: int = 0,
    data: str | os.PathLike | None = None,
    max_attempts: int | None = None,
    progress: ProgressFn | None = None,
    log: Callable[[str], None] = print,
    **source_kwargs: Any,
) -> DemoSet:
    """``modem.demos.sources.collect`` into ``out``, each episode kept in ``<out>.partial`` as
    it is recorded and an earlier stopped collection there continued (the sources check that
    its episodes are this collection's seeds; otherwise it starts afresh). Returns the set,
    saved at ``out``."""
    from modem.demos.sources import collect

    out = Path(out)
    partial = partial_path(out)
    done = _earlier_episodes(partial, task, source, image_size, log)
    if done is not None:
        log(f"demos: continuing from the {len(done.episodes)} episodes kept in {partial}")
    else:
        log(f"demos: each episode is kept in {partial} as it is recorded; the same command "
            "continues after a stop")  # fmt: skip

    def keep(so_far: DemoSet) -> None:
        save_demos(so_far, partial)

    demos = collect(
        task, n=n, source=source, image_size=image_size, seed=seed, data=data,
        max_attempts=max_attempts, progress=progress, done=done, on_episode=keep,
        **source_kwargs,
    )  # fmt: skip
    save_demos(demos, out)
    partial.unlink(missing_ok=True)
    return demos
