"""Human-readable views of a demo set: a per-episode table and a contact sheet of frames."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from modem.demos.episodes import DemoSet
from modem.demos.inputs import input_kind


def episode_table(demos: DemoSet) -> str:
    lines = [
        f"task {demos.task} ({demos.suite}), source {demos.source}, "
        f"{len(demos.episodes)} episodes, image size {demos.image_size or '-'}, "
        f"camera {demos.camera}, action repeat {demos.action_repeat}",
        f"{'episode':>7}  {'length':>6}  {'return':>9}  {'success':>7}  {'first success':>13}"
        "  seed",
    ]
    for i, ep in enumerate(demos.episodes):
        first = ep.first_success
        lines.append(
            f"{i:>7}  {len(ep):>6}  {ep.total_return:>9.2f}  {('yes' if ep.succeeded else 'no'):>7}"
            f"  {('-' if first is None else first):>13}  {'-' if ep.seed is None else ep.seed}"
        )
    succ = sum(ep.succeeded for ep in demos.episodes)
    mean_return = np.mean([ep.total_return for ep in demos.episodes])
    lines.append(f"success {succ}/{len(demos.episodes)}, mean return {mean_return:.2f}")
    return "\n".join(lines)


def contact_sheet(demos: DemoSet, path: str | Path, columns: int = 8) -> Path | None:
    """A PNG grid: one row per episode, ``columns`` frames evenly spaced in time."""
    import imageio.v3 as iio

    rows = []
    for ep in demos.episodes:
        if ep.frames is None:
            return None
        idx = np.linspace(0, len(ep.frames) - 1, columns).round().astype(int)
        rows.append(np.concatenate([ep.frames[i].transpose(1, 2, 0) for i in idx], axis=1))
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    iio.imwrite(path, np.concatenate(rows, axis=0))
    return path


def default_sheet_path(path: str | Path) -> Path:
    """Where ``modem demos show`` puts the contact sheet of ``path`` when no ``out=`` is given:
    beside a demo file (``<name>.png``) or a folder (``<folder>.png``); for a Minari
    id, ``runs/demos/<id with / as _>.png``."""
    kind = input_kind(path)
    if kind == "minari":
        return Path("runs/demos") / (str(path).replace("/", "_") + ".png")
    p = Path(path)
    folder = kind in ("reference", "lerobot")
    return p.parent / (p.name + ".png") if folder else p.with_suffix(".png")
