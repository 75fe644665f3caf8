"""The on-disk demo format: one HDF5 file per demo set, in robomimic's layout.

::

    <file>.hdf5
      attrs: format="modem.demos", format_version, task, suite, source, image_size, camera,
             action_repeat, action_dim, proprio_dim, state_dim, episode_length,
             created, versions (JSON), info (JSON)
      data/demo_<i>/                      attrs: num_samples (T), seed, info (JSON)
        obs/rgb      uint8   (T+1, 3, H, W)   one frame per step (stacks are rebuilt on use)
        obs/proprio  float32 (T+1, Q)         the `state` input next to images
        obs/state    float32 (T+1, S)         the full low-dimensional observation
        states       float64 (T+1, P)         MuJoCo physics state (qpos, qvel, act), optional
        actions      float32 (T, A)           in [-1, 1]
        rewards      float32 (T,)
        success      bool    (T,)             the task's success signal after each step

Frames are gzip-compressed per frame (chunk (1, 3, H, W)), which keeps five 224 px Meta-World
episodes at a few tens of MB. Why HDF5 in robomimic's layout rather than Minari: one file,
readable by h5py alone (no dataset registry, no environment spec serialisation), and the layout
robot-learning tools already parse (``data/demo_<i>/obs/<key>``, ``actions``, ``rewards``,
``states``). Minari datasets are read by :mod:`modem.demos.readers`.
"""

from __future__ import annotations

import contextlib
import json
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from modem.errors import ModemUserError

FORMAT = "modem.demos"
FORMAT_VERSION = 1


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
    from importlib import metadata

    out = {}
    for name in ("modem", "mujoco", "metaworld", "dm_control", "gymnasium-robotics", "gymnasium"):
        with contextlib.suppress(metadata.PackageNotFoundError):
            out[name] = metadata.version(name)
    return out


def save_demos(demos: DemoSet, path: str | Path) -> Path:
    """Write ``demos`` to ``path`` (.hdf5) atomically (a temporary file, then a rename)."""
    import h5py

    if not demos.episodes:
        raise ModemUserError("refusing to save an empty demo set")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    with h5py.File(tmp, "w") as f:
        f.attrs.update(
            format=FORMAT,
            format_version=FORMAT_VERSION,
            task=demos.task,
            suite=demos.suite,
            source=demos.source,
            image_size=demos.image_size or 0,
            camera=demos.camera,
            action_repeat=demos.action_repeat,
            action_dim=demos.action_dim,
            proprio_dim=demos.proprio_dim,
            state_dim=demos.state_dim,
            episode_length=demos.episode_length or 0,
            created=time.strftime("%Y-%m-%dT%H:%M:%S%z"),
            versions=json.dumps(demos.versions or package_versions()),
            info=json.dumps(demos.info),
        )
        data = f.create_group("data")
        for i, ep in enumerate(demos.episodes):
            g = data.create_group(f"demo_{i}")
            g.attrs["num_samples"] = len(ep)
            g.attrs["seed"] = -1 if ep.seed is None else int(ep.seed)
            g.attrs["info"] = json.dumps(ep.info)
            obs = g.create_group("obs")
            if ep.frames is not None:
                obs.create_dataset(
                    "rgb",
                    data=ep.frames,
                    chunks=(1, *ep.frames.shape[1:]),
                    compression="gzip",
                    compression_opts=4,
                )
            obs.create_dataset("proprio", data=ep.proprio.astype(np.float32))
            obs.create_dataset("state", data=ep.states.astype(np.float32))
            if ep.sim_states is not None:
                g.create_dataset("states", data=ep.sim_states.astype(np.float64))
            g.create_dataset("actions", data=ep.actions.astype(np.float32))
            g.create_dataset("rewards", data=ep.rewards.astype(np.float32))
            g.create_dataset("success", data=ep.success.astype(bool))
    tmp.replace(path)
    return path


REQUIRED_EPISODE_KEYS = ("obs/proprio", "obs/state", "actions", "rewards", "success")


def _resize_frames(frames: np.ndarray, size: int) -> np.ndarray:
    from PIL import Image

    if frames.shape[-1] == size and frames.shape[-2] == size:
        return frames
    out = np.empty((frames.shape[0], 3, size, size), dtype=np.uint8)
    for i, frame in enumerate(frames):
        img = Image.fromarray(np.ascontiguousarray(frame.transpose(1, 2, 0)))
        out[i] = np.asarray(img.resize((size, size), Image.BILINEAR)).transpose(2, 0, 1)
    return out


def load_demos(
    path: str | Path,
    *,
    image_size: int | None = None,
    max_episodes: int | None = None,
    task: str | None = None,
) -> DemoSet:
    """Read a demo set; frames are resized (bilinear) when ``image_size`` differs. With
    ``task``, the set is also checked against that task's env (dims, lengths, values, success)
    and any problem raises :class:`ModemUserError` naming the file."""
    demos = _read(Path(path), image_size, max_episodes)
    if task is not None:
        from modem.demos.check import validate

        validate(demos, task, origin=str(path))
    return demos


def _read(path: Path, image_size: int | None, max_episodes: int | None) -> DemoSet:
    import h5py

    if not path.is_file():
        raise ModemUserError(f"demo file not found: {path}")
    try:
        f = h5py.File(path, "r")
    except OSError as exc:
        raise ModemUserError(f"{path}: not an HDF5 file ({exc})") from None
    with f:
        if f.attrs.get("format") != FORMAT:
            raise ModemUserError(
                f"{path}: not a modem demo file (attribute format={f.attrs.get('format')!r}); "
                "reference-format folders and Minari datasets are converted with "
                "`modem demos convert`."
            )
        if int(f.attrs["format_version"]) > FORMAT_VERSION:
            raise ModemUserError(
                f"{path}: format version {f.attrs['format_version']} is newer than this modem "
                f"reads ({FORMAT_VERSION}); upgrade modem."
            )
        if "data" not in f or not len(f["data"]):
            raise ModemUserError(f"{path}: holds no episodes (missing data/demo_<i>)")
        names = sorted(f["data"], key=lambda n: int(n.split("_")[-1]))
        episodes = []
        for name in names[:max_episodes]:
            g = f["data"][name]
            missing = [k for k in REQUIRED_EPISODE_KEYS if k not in g]
            if missing:
                raise ModemUserError(f"{path}: data/{name} is missing {', '.join(missing)}")
            frames = g["obs/rgb"][()] if "obs/rgb" in g else None
            if frames is not None and image_size is not None:
                frames = _resize_frames(frames, image_size)
            seed = int(g.attrs.get("seed", -1))
            episodes.append(
                DemoEpisode(
                    frames=frames,
                    proprio=g["obs/proprio"][()],
                    states=g["obs/state"][()],
                    actions=g["actions"][()],
                    rewards=g["rewards"][()],
                    success=g["success"][()].astype(bool),
                    sim_states=g["states"][()] if "states" in g else None,
                    seed=None if seed < 0 else seed,
                    info=json.loads(g.attrs.get("info", "{}")),
                )
            )
        stored_size = int(f.attrs["image_size"]) or None
        return DemoSet(
            task=str(f.attrs["task"]),
            suite=str(f.attrs["suite"]),
            source=str(f.attrs["source"]),
            image_size=image_size if (image_size and stored_size) else stored_size,
            camera=str(f.attrs["camera"]),
            action_repeat=int(f.attrs["action_repeat"]),
            episodes=episodes,
            episode_length=int(f.attrs["episode_length"]) or None,
            versions=json.loads(f.attrs.get("versions", "{}")),
            info=json.loads(f.attrs.get("info", "{}")),
        )
