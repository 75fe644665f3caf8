"""Readers for demonstrations users already have: the reference implementation's folders and
Minari datasets. Both return a :class:`DemoSet` that ``save_demos`` writes in our format.

Both are untrusted input: the reference ``.pt`` files are read by ``torch.load(weights_only=
True)`` (no code runs) after their zip entries are checked, and every episode's arrays must agree
in length (and frames in size) before the large arrays are built; Minari HDF5 files get the
same checks as ours (:mod:`modem.demos.safety`) before Minari reads them.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from modem.demos.episodes import DemoEpisode, DemoSet, package_versions
from modem.demos.recording import RecordedEpisode, proprio_from_state, replay_recorded
from modem.demos.safety import check_memory, check_zip_sizes, checked_dataset
from modem.envs import parse_task
from modem.errors import ModemUserError
from modem.suites import SCORED_BY_SUCCESS

# re-exported: proprio_from_state lived here before modem.demos.recording (issue 12)
__all__ = ["proprio_from_state", "read_minari", "read_reference_folder"]


def _numpy_safe_globals() -> list[Any]:
    from numpy._core import multiarray

    dtype_classes = [type(np.dtype(t)) for t in (np.float32, np.float64, np.int64, np.int32, bool)]
    return [multiarray._reconstruct, multiarray.scalar, np.ndarray, np.dtype, *dtype_classes]


def _reason(exc: BaseException) -> str:
    """The line of an exception's message that says what was wrong (torch's are long)."""
    lines = [line.strip() for line in str(exc).splitlines() if line.strip()]
    for line in lines:
        if "GLOBAL" in line or "Unsupported" in line:
            return line
    return lines[0] if lines else type(exc).__name__


def _load_pt(path: Path) -> dict[str, Any]:
    """``torch.load(weights_only=True)``, also allowing plain numpy arrays (no code runs).

    Only zip-format files are read (torch checks their storages against the zip entries before
    allocating; the old format allocates what it declares), and their entries are checked
    against deflate's maximum ratio first."""
    import pickle

    import torch

    check_zip_sizes(path, "torch file")
    try:
        with torch.serialization.safe_globals(_numpy_safe_globals()):
            data = torch.load(path, weights_only=True, map_location="cpu")
    except (pickle.UnpicklingError, RuntimeError, EOFError, ValueError) as exc:
        raise ModemUserError(
            f"{path}: cannot be read as a reference demo file ({_reason(exc)})"
        ) from None
    if not isinstance(data, dict):
        raise ModemUserError(f"{path}: expected a dict, found {type(data).__name__}")
    return data


def _as_array(value: Any, dtype: Any, path: Path, key: str) -> np.ndarray:
    if hasattr(value, "numpy"):
        value = value.numpy()
    try:
        return np.asarray(value, dtype=dtype)
    except (TypeError, ValueError) as exc:
        raise ModemUserError(f"{path}: {key} is not a numeric array ({_reason(exc)})") from None


REFERENCE_KEYS = ("frames", "states", "actions", "infos")
MAX_FRAME_SIDE = 1024  # pixels; the reference renders 84-224 px frames


@dataclass
class _ReferenceEpisode:
    """One ``.pt`` file, checked; its frames are decoded only once all files are checked."""

    path: Path
    frame_files: list[Path]
    frame_size: tuple[int, int]  # (width, height)
    states: np.ndarray
    actions: np.ndarray
    success: np.ndarray
    rewards: np.ndarray


def _reference_episode(path: Path, frames_dir: Path, suite: str) -> _ReferenceEpisode:
    from PIL import Image

    data = _load_pt(path)
    needed = REFERENCE_KEYS + (() if suite in SCORED_BY_SUCCESS else ("rewards",))
    missing = [k for k in needed if k not in data]
    if missing:
        raise ModemUserError(f"{path}: missing keys {', '.join(missing)}")
    states = _as_array(data["states"], np.float32, path, "states")
    actions = _as_array(data["actions"], np.float32, path, "actions")
    if states.ndim != 2 or actions.ndim != 2 or len(actions) < 1:
        raise ModemUserError(
            f"{path}: states has shape {states.shape} and actions {actions.shape}; expected "
            "(T+1, S) and (T, A) with T >= 1"
        )
    names, infos = data["frames"], data["infos"]
    if not isinstance(names, list | tuple) or not isinstance(infos, list | tuple):
        raise ModemUserError(f"{path}: frames and infos must be lists")
    t = len(actions)
    lengths = {"states": len(states), "frames": len(names), "infos": len(infos)}
    expected = {"states": t + 1, "frames": t + 1, "infos": t}
    rewards = None
    if "rewards" in needed:
        rewards = _as_array(data["rewards"], np.float32, path, "rewards").reshape(-1)
        lengths["rewards"], expected["rewards"] = len(rewards), t
    wrong = [
        f"{k} has {lengths[k]} (expected {expected[k]})"
        for k in lengths
        if lengths[k] != expected[k]
    ]
    if wrong:
        raise ModemUserError(
            f"{path}: lengths disagree with the {t} actions: {', '.join(wrong)}; refusing to "
            "read it (the file is damaged)"
        )
    if not all(isinstance(i, dict) for i in infos):
        raise ModemUserError(f"{path}: infos must be a list of dicts")
    bad = [n for n in names if not isinstance(n, str) or Path(n).name != n or n in ("", "..")]
    if bad:
        raise ModemUserError(f"{path}: frame name {bad[0]!r} is not a file name in frames/")
    files = [frames_dir / n for n in names]
    sizes = set()
    for file in files:  # headers only: nothing is decoded yet
        try:
            with Image.open(file) as img:
                sizes.add(img.size)
        except FileNotFoundError:
            raise ModemUserError(f"{path}: frame file missing ({file})") from None
        except OSError as exc:
            raise ModemUserError(f"{file}: not an image ({_reason(exc)})") from None
        if len(sizes) > 1:
            raise ModemUserError(
                f"{path}: frames differ in size ({' and '.join(map(str, sorted(sizes)))}), "
                f"first at {file.name}"
            )
    (size,) = sizes
    if max(size) > MAX_FRAME_SIDE:
        raise ModemUserError(
            f"{path}: frames are {size[0]}x{size[1]} px, larger than {MAX_FRAME_SIDE} px"
        )
    success = np.asarray(
        [bool(i.get("success", i.get("goal_achieved", False))) for i in infos], dtype=bool
    )
    if rewards is None:  # Meta-World / Adroit: sparse rewards from the success signal
        rewards = success.astype(np.float32) - 1.0
    return _ReferenceEpisode(path, files, size, states, actions, success, rewards)


def _decode_frames(ep: _ReferenceEpisode) -> np.ndarray:
    from PIL import Image

    width, height = ep.frame_size
    frames = np.empty((len(ep.frame_files), 3, height, width), dtype=np.uint8)
    for i, file in enumerate(ep.frame_files):
        with Image.open(file) as img:
            if img.size != ep.frame_size:  # changed since the header was read
                raise ModemUserError(f"{file}: size changed while reading")
            frames[i] = np.asarray(img.convert("RGB")).transpose(2, 0, 1)
    return frames


def read_reference_folder(
    folder: str | Path, task: str, *, action_repeat: int = 2, camera: str = "reference"
) -> DemoSet:
    """Read a reference-implementation demo folder: ``*.pt`` dicts (``frames``: PNG names in
    ``frames/`` beside them, ``states`` (T+1, S), ``actions`` (T, A), ``infos`` with ``success``
    or ``goal_achieved``, ``rewards``), as the reference's ``get_demos`` does: proprio sliced
    from the states, sparse rewards ``success - 1`` for Meta-World/Adroit, the stored rewards for
    DMControl, actions clipped to [-1, 1].

    Every file is checked (lengths agree with its actions, frames exist and share one size)
    and the frames' total size is compared with the memory available before any is decoded."""
    folder = Path(folder)
    parsed = parse_task(task)
    if (folder / "demonstrations" / parsed.name).is_dir():
        folder = folder / "demonstrations" / parsed.name
    files = sorted(folder.glob("*.pt"))
    if not files:
        raise ModemUserError(f"{folder}: no *.pt demo files (reference layout <task>/*.pt)")
    checked = [_reference_episode(path, folder / "frames", parsed.suite) for path in files]
    check_memory(
        sum(len(ep.frame_files) * 3 * ep.frame_size[0] * ep.frame_size[1] for ep in checked),
        f"{folder}: the frames of {len(checked)} episodes",
    )
    episodes = []
    for ep in checked:
        episodes.append(
            DemoEpisode(
                frames=_decode_frames(ep),
                proprio=proprio_from_state(parsed.name, ep.states),
                states=ep.states,
                actions=np.clip(ep.actions, -1, 1),
                rewards=ep.rewards,
                success=ep.success,
                info={"file": ep.path.name},
            )
        )
    size = int(episodes[0].frames.shape[-1])
    return DemoSet(
        task=parsed.name,
        suite=parsed.suite,
        source="reference-folder",
        image_size=size,
        camera=camera,
        action_repeat=action_repeat,
        episodes=episodes,
        episode_length=len(episodes[0]),
        versions=package_versions(),
        info={"converted_from": str(folder)},
    )


def _hdf5_paths(group: Any, prefix: str) -> list[str]:
    """Paths of the datasets below ``group`` (groups followed only along hard links)."""
    import h5py

    out = []
    for key in group:
        path = f"{prefix}/{key}"
        if isinstance(group.get(key, getlink=True), h5py.HardLink) and isinstance(
            group[key], h5py.Group
        ):
            out += _hdf5_paths(group[key], path)
        else:
            out.append(path)  # checked_dataset refuses links and non-datasets
    return out


def _check_minari_hdf5(path: Path, label: str, indices: list[int]) -> None:
    """Our checks on the episodes of a Minari HDF5 file before Minari reads them: every array
    has the length ``total_steps`` implies and is backed by bytes on disk, and all fit in
    memory."""
    import h5py

    try:
        f = h5py.File(path, "r")
    except OSError as exc:
        raise ModemUserError(f"{label}: {path} is not an HDF5 file ({exc})") from None
    total = 0
    with f:
        for i in indices:
            name = f"episode_{i}"
            where = f"{label} ({path}): {name}"
            if not isinstance(f.get(name, getlink=True), h5py.HardLink) or not isinstance(
                f[name], h5py.Group
            ):
                raise ModemUserError(f"{where} is missing or not an episode group")
            g = f[name]
            t = g.attrs.get("total_steps")
            if t is None or np.ndim(t) != 0 or not isinstance(t, int | np.integer) or t < 1:
                raise ModemUserError(f"{where}: attribute total_steps={t!r} is not a count >= 1")
            t = int(t)
            why = f"total_steps={t}"
            keys = {k: (t,) for k in ("actions", "rewards", "terminations", "truncations")}
            keys["observations"] = (t + 1,)
            for key, rows in keys.items():
                if key not in g:
                    raise ModemUserError(f"{where} is missing {key}")
                ds = checked_dataset(g, key, where, rows=rows, why=why)
                total += ds.size * ds.dtype.itemsize
            if "infos" in g:
                for key in _hdf5_paths(g["infos"], "infos"):
                    ds = checked_dataset(g, key, where, rows=(t, t + 1), why=why, strings=True)
                    total += ds.size * ds.dtype.itemsize
    check_memory(total, f"{label}: the {len(indices)} episodes")


def _check_minari_episode(ep: Any, label: str) -> None:
    """The lengths of one episode as Minari returned it agree (before anything is stacked)."""
    where = f"{label}: episode {ep.id}"
    actions, observations = ep.actions, ep.observations
    if not isinstance(actions, np.ndarray) or not isinstance(observations, np.ndarray):
        raise ModemUserError(f"{where}: observations and actions must be arrays (Box spaces)")
    if actions.ndim != 2 or len(actions) < 1:
        raise ModemUserError(f"{where}: actions has shape {actions.shape}, expected (T, A)")
    t = len(actions)
    wrong = []
    if len(observations) != t + 1:
        wrong.append(f"observations has {len(observations)} (expected {t + 1})")
    if len(ep.rewards) != t:
        wrong.append(f"rewards has {len(ep.rewards)} (expected {t})")
    for key, value in (ep.infos or {}).items():
        if isinstance(value, np.ndarray) and len(value) not in (t, t + 1):
            wrong.append(f"infos/{key} has {len(value)} (expected {t} or {t + 1})")
    if wrong:
        raise ModemUserError(
            f"{where}: lengths disagree with the {t} actions: {', '.join(wrong)}; refusing to "
            "read it (the dataset is damaged)"
        )


def read_minari(
    dataset_id: str,
    task: str,
    *,
    image_size: int | None = 224,
    dataset_action_repeat: int = 1,
    action_repeat: int = 2,
    n: int | None = None,
) -> DemoSet:
    """Read a local Minari dataset (e.g. the D4RL Adroit human sets) into a demo set.

    Adroit datasets whose ``infos`` carry the simulator state (``qpos``, ``qvel`` and the task's
    object poses, as the D4RL conversions do) are replayed from their first state in our env to
    render frames and to apply our success rule and reward, with the subsampling rule of the
    human door replay (:func:`modem.demos.recording.replay_recorded`). Other datasets are read
    as state-only sets (observations -> state, no frames). HDF5 datasets are checked as our
    files are before Minari reads them; every episode's lengths are checked after.
    """
    try:
        import minari
    except ImportError:
        raise ModemUserError("reading Minari datasets needs `pip install minari==0.5.4`") from None
    label = f"Minari dataset {dataset_id!r}"
    try:
        dataset = minari.load_dataset(dataset_id)
    except Exception as exc:  # minari raises several types for a missing/corrupt dataset
        raise ModemUserError(f"{label} could not be loaded: {_reason(exc)}") from None
    parsed = parse_task(task)
    indices = [int(i) for i in itertools.islice(dataset.episode_indices, n)]
    if not indices:
        raise ModemUserError(f"{label} has no episodes")
    main_file = getattr(dataset.storage, "_file_path", None)  # HDF5 storage (arrow has none)
    if main_file is not None:
        _check_minari_hdf5(Path(main_file), label, indices)
    episodes_raw = []
    for ep in dataset.iterate_episodes(indices):
        _check_minari_episode(ep, label)
        episodes_raw.append(ep)
    first_infos = episodes_raw[0].infos or {}
    if parsed.suite == "adroit" and {"qpos", "qvel"} <= set(first_infos):
        recorded = []
        for ep in episodes_raw:
            init = {
                k: np.asarray(v[0])
                for k, v in (ep.infos or {}).items()
                if k != "success" and isinstance(v, np.ndarray)
            }
            recorded.append(
                RecordedEpisode(
                    init_state=init,
                    actions=ep.actions,
                    observations=ep.observations,
                    label=f"minari:{dataset_id}#{ep.id}",
                )
            )
        return replay_recorded(
            parsed.name,
            recorded,
            n=len(recorded),
            image_size=image_size,
            recorded_repeat=dataset_action_repeat,
            action_repeat=action_repeat,
            require_success=False,
            source=f"minari:{dataset_id}",
        )
    episodes = []
    for ep in episodes_raw:
        t = len(ep.actions)
        obs = _as_array(ep.observations, np.float32, Path(dataset_id), "observations")
        infos = ep.infos or {}
        success = np.asarray(infos.get("success", np.zeros(t + 1)), dtype=bool).reshape(-1)
        episodes.append(
            DemoEpisode(
                frames=None,
                proprio=proprio_from_state(parsed.name, obs),
                states=obs,
                actions=np.clip(np.asarray(ep.actions, dtype=np.float32), -1, 1),
                rewards=np.asarray(ep.rewards, dtype=np.float32),
                success=success[-t:],
                info={"minari_episode": int(ep.id)},
            )
        )
    return DemoSet(
        task=parsed.name,
        suite=parsed.suite,
        source=f"minari:{dataset_id}",
        image_size=None,
        camera="none",
        action_repeat=dataset_action_repeat,
        episodes=episodes,
        versions=package_versions(),
    )
