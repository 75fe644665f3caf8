"""Typed configs (Hydra structured configs). Each field's comment is its documentation.

Derived values are computed once by the code that consumes a config; configs are read-only.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from hydra.core.config_store import ConfigStore


@dataclass
class EnvConfig:
    task: str = "mw-assembly"  # mw-<name> | adroit-<task> | <domain>-<task> | gym:<id>
    obs: str = "rgb+state"  # rgb+state | rgb | state
    image_size: int = 224  # square frame size in pixels
    frame_stack: int = 2  # frames stacked on channels, newest last
    action_repeat: int = 2  # simulator steps per interaction step
    seed: int = 0  # seeds the task at the first reset
    camera: str | None = None  # camera name or id; null = the reference camera of the suite
    episode_length: int | None = None  # interaction steps; null = suite default
    render_quality: str = "auto"  # auto | reference | fast


@dataclass
class EnvShowConfig(EnvConfig):
    out: str | None = None  # PNG path for the frame; null = runs/frames/<task>-<size>px.png


def _default_smoke_tasks() -> list[str]:
    return ["mw-assembly", "adroit-door", "walker-run"]


@dataclass
class EnvSmokeConfig:
    tasks: list[str] = field(default_factory=_default_smoke_tasks)  # tasks to run
    image_size: int = 64  # frame size
    steps: int = 20  # interaction steps per task, random actions
    seed: int = 0
    render_quality: str = "auto"
    out: str = "runs/smoke"  # folder for the frame strip and results.json


def register_configs() -> None:
    cs = ConfigStore.instance()
    cs.store(name="envs_show", node=EnvShowConfig)
    cs.store(name="envs_smoke", node=EnvSmokeConfig)
