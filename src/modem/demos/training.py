"""The demonstrations of a training run: found in ``demo_dir`` or the cache (collected there when
missing), checked against the run's task and observations, and added to a replay buffer."""

from __future__ import annotations

import os
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING

from modem.config.train import TrainConfig
from modem.demos.format import DemoSet, load_demos
from modem.demos.validate import validate
from modem.errors import ModemUserError

if TYPE_CHECKING:
    from modem.agent.buffer import EpisodeBuffer


def demo_cache_path(cfg: TrainConfig, source: str) -> Path:
    """Where a run's demos are read from (and collected into when missing): ``demo_dir`` (a
    .hdf5 file, or a folder), else ``$MODEM_CACHE`` (default ~/.cache/modem) ``/demos``."""
    root = Path(cfg.demo_dir or os.environ.get("MODEM_CACHE", "~/.cache/modem")).expanduser()
    if cfg.demo_dir and root.suffix == ".hdf5":
        return root
    if not cfg.demo_dir:
        root = root / "demos"
    name = f"{source}-{cfg.image_size}px" if "rgb" in cfg.obs else f"{source}-state"
    return root / cfg.task / f"{name}.hdf5"


def load_training_demos(cfg: TrainConfig, log: Callable[[str], None] = print) -> DemoSet | None:
    """The demos of the run: from ``demo_dir`` or the cache, collected there when missing."""
    if cfg.demos == 0:
        return None
    from modem.demos.partial import collect_resumable
    from modem.demos.sources import default_source

    source = cfg.demo_source or default_source(cfg.task)
    path = demo_cache_path(cfg, source)
    size = cfg.image_size if "rgb" in cfg.obs else None
    if path.is_file():
        demos = load_demos(path, image_size=size, max_episodes=cfg.demos)
        if len(demos.episodes) >= cfg.demos:
            log(f"demos: {cfg.demos} from {path}")
            return _checked(demos, cfg, path)
    log(f"demos: collecting {cfg.demos} with source={source} into {path}")
    demos = collect_resumable(
        cfg.task, path, n=cfg.demos, source=source, image_size=size, data=cfg.data_dir, log=log
    )
    return _checked(demos, cfg, path)


def _checked(demos: DemoSet, cfg: TrainConfig, path: Path) -> DemoSet:
    validate(demos, cfg.task, origin=str(path))
    if "rgb" in cfg.obs and demos.episodes[0].frames is None:
        raise ModemUserError(f"{path} has no frames, but obs={cfg.obs} needs images")
    return demos


def add_demos(buffer: EpisodeBuffer, demos: DemoSet, obs: str) -> None:
    """Every demo episode into ``buffer``, with the observations ``obs`` uses."""
    for ep in demos.episodes:
        states = ep.states if obs == "state" else ep.proprio
        frames = ep.frames if "rgb" in obs else None
        buffer.add_episode(frames, states if "state" in obs else None, ep.actions, ep.rewards)
