"""The in-memory demo types every other ``modem.demos`` module shares (numpy only).

``DemoEpisode`` / ``DemoSet`` live here rather than in :mod:`modem.demos.format` so that
validation, recording, the readers and the file format can all import them without importing
each other (issue 12: the import graph of ``modem.demos`` is acyclic).
"""

from __future__ import annotations

import contextlib
from dataclasses import dataclass, field
from typing import Any

import numpy as np


@dataclass
class DemoEpisode:
    """One demonstration: T actions, T+1 observations."""

    frames: np.ndarray | None  # uint8 (T+1, 3, H, W), or None for state-only sets
    proprio: np.ndarray  # float32 (T+1, Q)
    states: np.ndarray  # float32 (T+1, S)
    actions: np.ndarray  # float32 (T, A)
    rewards: np.ndarray  # float32 (T,)
    success: np.ndarray  # bool (T,)
    sim_states: np.ndarray | None = None  # float64 (T+1, P)
    seed: int | None = None
    info: dict[str, Any] = field(default_factory=dict)

    def __len__(self) -> int:
        return int(self.actions.shape[0])

    @property
    def succeeded(self) -> bool:
        return bool(np.any(self.success))

    @property
    def first_success(self) -> int | None:
        """Index of the first interaction step whose success signal is true (1-based)."""
        hits = np.flatnonzero(self.success)
        return int(hits[0]) + 1 if hits.size else None

    @property
    def total_return(self) -> float:
        return float(np.sum(self.rewards))


@dataclass
class DemoSet:
    """Demonstrations of one task from one source, with what is needed to check them."""

    task: str
    suite: str
    source: str
    image_size: int | None
    camera: str
    action_repeat: int
    episodes: list[DemoEpisode]
    episode_length: int | None = None
    versions: dict[str, str] = field(default_factory=dict)
    info: dict[str, Any] = field(default_factory=dict)

    @property
    def action_dim(self) -> int:
        return int(self.episodes[0].actions.shape[1])

    @property
    def proprio_dim(self) -> int:
        return int(self.episodes[0].proprio.shape[1])

    @property
    def state_dim(self) -> int:
        return int(self.episodes[0].states.shape[1])


def package_versions() -> dict[str, str]:
    """Versions of the packages a demo set's content depends on (stored with the set)."""
    from importlib import metadata

    out = {}
    for name in ("modem", "mujoco", "metaworld", "dm_control", "gymnasium-robotics", "gymnasium"):
        with contextlib.suppress(metadata.PackageNotFoundError):
            out[name] = metadata.version(name)
    return out
