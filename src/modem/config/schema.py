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


@dataclass
class EvalConfig:
    checkpoint: str = ""  # a run directory or its checkpoint.pt
    episodes: int = 30
    video: bool = False  # an mp4 of the first episode next to the checkpoint
    video_format: str | None = None  # mp4 | gif; null = the run's video_format
    plan: bool = True  # false = the policy alone, no planning (MoDem / TD-MPC runs)
    num_envs: int | None = None  # episodes in this many environment workers; null = the run's
    # every action plus clipped Gaussian noise of this std (0 = none): what a training episode
    # with exploration noise achieves (seeding adds 0.05 to the BC policy's actions)
    noise: float = 0.0
    # the episodes' layouts: eval (the run's evaluation seeds) | training (the seeds of the
    # run's training episodes first, first + 1, ..: how the agent does where it was trained)
    # | validation (handover_validation's seeds)
    layouts: str = "eval"
    first: int = 0  # the first episode of those seeds
    # run (the controller the run's evaluation acts with) | bc (the frozen BC policy) |
    # planner (the learned planner, IBRL's choice included): runs with the handover only
    controller: str = "run"


@dataclass
class DiagnoseConfig:
    checkpoint: str = ""  # a MoDem / TD-MPC run directory or its checkpoint.pt
    states: int = 512  # demo states sampled (evenly) for the planner and Q statistics
    episodes: int = 2  # evaluation-like planner rollouts (eval seeds, no noise)


@dataclass
class DemosCollectConfig:
    task: str = "mw-assembly"  # task to demonstrate
    n: int = 5  # successful episodes to keep
    source: str | None = None  # scripted | human | expert | mpc; null = the suite's default
    image_size: int = 224  # frame size; 0 = no frames (state-only demos)
    seed: int = 0  # first episode seed (policy sources try seed, seed+1, ...)
    max_attempts: int | None = None  # episodes to try (policy sources); null = 20 * n
    data_dir: str | None = None  # folder holding hand_dapg/; null = $MODEM_DATA
    out: str | None = None  # .hdf5 path; null = runs/demos/<task>/<source>-<size>px.hdf5


@dataclass
class DemosShowConfig:
    path: str = ""  # demo file, LeRobot or reference demo folder, or local Minari dataset id
    task: str | None = None  # task of a reference folder / Minari dataset (files record theirs)
    out: str | None = None  # contact sheet PNG; null = next to the file (<name>.png)
    columns: int = 8  # frames per episode in the contact sheet
    camera: str | None = None  # LeRobot folder with several cameras: observation.images.<camera>


@dataclass
class DemosCheckConfig:
    path: str = ""  # demo file, LeRobot or reference demo folder, or local Minari dataset id
    task: str | None = None  # check against this task; null = the task recorded in the file
    allow_failed: bool = False  # accept episodes that never succeed
    camera: str | None = None  # LeRobot folder with several cameras: observation.images.<camera>


@dataclass
class DemosConvertConfig:
    path: str = ""  # LeRobot or reference demo folder, or a local Minari dataset id
    # auto (a folder with meta/info.json = lerobot, another folder = reference, else Minari)
    # | lerobot | reference | minari
    kind: str = "auto"
    task: str = ""  # the task the demos are of
    out: str = ""  # .hdf5 path to write
    image_size: int = 224  # frame size for Minari replays and LeRobot frames (0 = as recorded)
    action_repeat: int = 2  # interaction-step repeat of the reference / LeRobot demos / target
    dataset_action_repeat: int = 1  # simulator steps per recorded Minari action
    camera: str | None = None  # LeRobot folder with several cameras: observation.images.<camera>


@dataclass
class DemosExportConfig:
    path: str = ""  # demo file (.hdf5) to export
    format: str = "lerobot"  # lerobot (a LeRobotDataset v3.0 folder; H.264 videos)
    out: str = ""  # folder to write (must not exist, or be empty)
    fps: int = 30  # frames per second recorded in the folder (our files keep no clock)


@dataclass
class ReportConfig:
    paths: list[str] = field(default_factory=list)  # run directories or folders holding them
    out: str = "runs/report"  # folder for report.md, tasks.csv, suites.csv and curves/
    steps: list[int] | None = None  # steps (on the x axis) for the tables; null = 5 evenly spaced
    # the axis of steps: interaction (training + validation episodes, what a method costs in the
    # environment; the same as training for methods that do not validate) | train
    x: str = "interaction"
    # also copy each finished run's results (config.yaml, eval.csv, train.csv, complete.json;
    # no checkpoint) into this folder, as <folder>/<name of each path given>/...: small enough
    # to commit, reported the same, and a sweep copied back skips its finished runs
    archive: str | None = None


def schemas() -> dict[str, type]:
    """Every command's config schema, by config name (the one table of them)."""
    from modem.config.train import TrainConfig

    return {
        "train": TrainConfig,
        "eval": EvalConfig,
        "diagnose": DiagnoseConfig,
        "envs_show": EnvShowConfig,
        "envs_smoke": EnvSmokeConfig,
        "demos_collect": DemosCollectConfig,
        "demos_show": DemosShowConfig,
        "demos_check": DemosCheckConfig,
        "demos_convert": DemosConvertConfig,
        "demos_export": DemosExportConfig,
        "report": ReportConfig,
    }


def register_configs() -> None:
    cs = ConfigStore.instance()
    for name, node in schemas().items():
        cs.store(name=name, node=node)
