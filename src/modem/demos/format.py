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

import json
import os
import re
import time
from pathlib import Path
from typing import Any

import numpy as np

from modem.demos.episodes import DemoEpisode, DemoSet, package_versions
from modem.demos.safety import check_memory, checked_dataset
from modem.demos.validate import validate
from modem.errors import ModemUserError

__all__ = ["DemoEpisode", "DemoSet", "load_demos", "package_versions", "save_demos"]

FORMAT = "modem.demos"
FORMAT_VERSION = 1


def save_demos(demos: DemoSet, path: str | Path) -> Path:
    """Write ``demos`` to ``path`` (.hdf5) atomically (a temporary file, then a rename)."""
    import h5py

    if not demos.episodes:
        raise ModemUserError("refusing to save an empty demo set")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    # one temporary name per process: two runs that collect the same cache at once (a sweep
    # with jobs=2) must not write into one file; the later rename wins, both are complete
    tmp = path.with_name(f"{path.name}.{os.getpid()}.tmp")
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
    and any problem raises :class:`ModemUserError` naming the file.

    Every dataset's shape is checked against its episode's ``num_samples`` and the file's
    dims before it is read (and its size against the bytes stored), so a damaged or crafted
    file is refused in one line naming file, episode and dataset instead of being allocated.
    """
    demos = _read(Path(path), image_size, max_episodes)
    if task is not None:
        validate(demos, task, origin=str(path))
    return demos


EPISODE_NAME = re.compile(r"demo_(\d+)")


def _int_attr(
    attrs: Any, key: str, where: str, *, default: int | None = None, minimum: int = 0
) -> int:
    value = attrs.get(key, default)
    if value is None:
        raise ModemUserError(f"{where}: attribute {key} is missing")
    number = None
    if np.ndim(value) == 0 and isinstance(value, int | np.integer | float | np.floating):
        number = int(value) if float(value).is_integer() else None
    if number is None or number < minimum:
        raise ModemUserError(
            f"{where}: attribute {key}={value!r} is not a whole number >= {minimum}"
        )
    return number


def _str_attr(attrs: Any, key: str, where: str) -> str:
    value = attrs.get(key)
    if not isinstance(value, str):
        raise ModemUserError(f"{where}: attribute {key} is missing or not a string")
    return value


def _json_attr(attrs: Any, key: str, where: str) -> dict:
    raw = attrs.get(key, "{}")
    try:
        value = json.loads(raw)
    except (TypeError, ValueError):
        value = None
    if not isinstance(value, dict):
        raise ModemUserError(f"{where}: attribute {key} is not a JSON object")
    return value


def _require_hard_link(group: Any, key: str, where: str) -> None:
    import h5py

    if not isinstance(group.get(key, getlink=True), h5py.HardLink):
        raise ModemUserError(f"{where}: {key} is a link to elsewhere; refusing to follow it")


def _episode_datasets(g: Any, where: str, attrs: dict[str, int | None]) -> dict[str, Any]:
    """The datasets of episode group ``g``, each checked against ``num_samples`` and the file's
    dims before anything is read."""
    missing = [k for k in REQUIRED_EPISODE_KEYS if k not in g]
    if missing:
        raise ModemUserError(f"{where} is missing {', '.join(missing)}")
    _require_hard_link(g, "obs", where)
    t = _int_attr(g.attrs, "num_samples", where)
    if t < 1:
        raise ModemUserError(f"{where}: num_samples={t}; an episode needs at least one step")
    size = attrs["image_size"]
    expected: dict[str, tuple[tuple[int | None, ...], str]] = {
        "actions": ((t, attrs["action_dim"]), "action_dim"),
        "rewards": ((t,), ""),
        "success": ((t,), ""),
        "obs/proprio": ((t + 1, attrs["proprio_dim"]), "proprio_dim"),
        "obs/state": ((t + 1, attrs["state_dim"]), "state_dim"),
        "obs/rgb": ((t + 1, 3, size, size), "image_size"),
        "states": ((t + 1, None), ""),
    }
    out = {}
    for key, (shape, dim) in expected.items():
        if key not in g:
            continue
        why = f"num_samples={t}" + (f" and {dim}={attrs[dim]}" if dim and attrs[dim] else "")
        out[key] = checked_dataset(g, key, where, shape, why)
    return out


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
        version = _int_attr(f.attrs, "format_version", str(path))
        if version > FORMAT_VERSION:
            raise ModemUserError(
                f"{path}: format version {version} is newer than this modem "
                f"reads ({FORMAT_VERSION}); upgrade modem."
            )
        if "data" not in f or not isinstance(f["data"], h5py.Group) or not len(f["data"]):
            raise ModemUserError(f"{path}: holds no episodes (missing data/demo_<i>)")
        _require_hard_link(f, "data", str(path))
        # dims the datasets must match (0 or missing: not recorded, so not checked)
        attrs = {
            key: _int_attr(f.attrs, key, str(path), default=0) or None
            for key in ("image_size", "action_dim", "proprio_dim", "state_dim")
        }
        names = list(f["data"])
        bad = [n for n in names if not EPISODE_NAME.fullmatch(n)]
        if bad:
            raise ModemUserError(f"{path}: data/{bad[0]} is not named demo_<i>")
        names.sort(key=lambda n: int(n.split("_")[-1]))
        groups = []  # first every episode's datasets are checked, then they are read
        for name in names[:max_episodes]:
            where = f"{path}: data/{name}"
            _require_hard_link(f["data"], name, where)
            g = f["data"][name]
            if not isinstance(g, h5py.Group):
                raise ModemUserError(f"{where} is not an episode group")
            groups.append((where, g, _episode_datasets(g, where, attrs)))
        check_memory(
            sum(d.size * d.dtype.itemsize for _, _, ds in groups for d in ds.values()),
            f"{path}: the {len(groups)} episodes",
        )
        episodes = []
        for where, g, ds in groups:
            frames = ds["obs/rgb"][()] if "obs/rgb" in ds else None
            if frames is not None and image_size is not None:
                frames = _resize_frames(frames, image_size)
            seed = _int_attr(g.attrs, "seed", where, default=-1, minimum=-1)
            episodes.append(
                DemoEpisode(
                    frames=frames,
                    proprio=ds["obs/proprio"][()],
                    states=ds["obs/state"][()],
                    actions=ds["actions"][()],
                    rewards=ds["rewards"][()],
                    success=ds["success"][()].astype(bool),
                    sim_states=ds["states"][()] if "states" in ds else None,
                    seed=None if seed < 0 else seed,
                    info=_json_attr(g.attrs, "info", where),
                )
            )
        stored_size = attrs["image_size"]
        return DemoSet(
            task=_str_attr(f.attrs, "task", str(path)),
            suite=_str_attr(f.attrs, "suite", str(path)),
            source=_str_attr(f.attrs, "source", str(path)),
            image_size=image_size if (image_size and stored_size) else stored_size,
            camera=_str_attr(f.attrs, "camera", str(path)),
            action_repeat=_int_attr(f.attrs, "action_repeat", str(path)),
            episodes=episodes,
            episode_length=_int_attr(f.attrs, "episode_length", str(path), default=0) or None,
            versions=_json_attr(f.attrs, "versions", str(path)),
            info=_json_attr(f.attrs, "info", str(path)),
        )
