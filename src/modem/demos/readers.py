"""Readers for demonstrations users already have: the reference implementation's folders and
Minari datasets. Both return a :class:`DemoSet` that ``save_demos`` writes in our format.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from modem.demos.format import DemoEpisode, DemoSet, package_versions
from modem.envs import parse_task
from modem.errors import ModemUserError


def proprio_from_state(task: str, states: np.ndarray) -> np.ndarray:
    """The proprio vector of ``task`` from its full low-dimensional observations (..., S)."""
    parsed = parse_task(task)
    if parsed.suite == "metaworld":
        from modem.envs.metaworld import proprio_from_state as mw

        return mw(states)
    if parsed.suite == "adroit":
        from modem.envs.adroit import proprio_from_state as adroit

        return adroit(parsed.native, states)
    return np.asarray(states, dtype=np.float32)


def _numpy_safe_globals() -> list[Any]:
    from numpy._core import multiarray

    dtype_classes = [type(np.dtype(t)) for t in (np.float32, np.float64, np.int64, np.int32, bool)]
    return [multiarray._reconstruct, multiarray.scalar, np.ndarray, np.dtype, *dtype_classes]


def _load_pt(path: Path) -> dict[str, Any]:
    """``torch.load(weights_only=True)``, also allowing plain numpy arrays (no code runs)."""
    import pickle

    import torch

    try:
        with torch.serialization.safe_globals(_numpy_safe_globals()):
            data = torch.load(path, weights_only=True, map_location="cpu")
    except (pickle.UnpicklingError, RuntimeError, EOFError) as exc:
        raise ModemUserError(f"{path}: cannot be read as a reference demo file ({exc})") from None
    if not isinstance(data, dict):
        raise ModemUserError(f"{path}: expected a dict, found {type(data).__name__}")
    return data


def _as_array(value: Any, dtype: Any) -> np.ndarray:
    if hasattr(value, "numpy"):
        value = value.numpy()
    return np.asarray(value, dtype=dtype)


REFERENCE_KEYS = ("frames", "states", "actions", "infos")


def read_reference_folder(
    folder: str | Path, task: str, *, action_repeat: int = 2, camera: str = "reference"
) -> DemoSet:
    """Read a reference-implementation demo folder: ``*.pt`` dicts (``frames``: PNG names in
    ``frames/`` beside them, ``states`` (T+1, S), ``actions`` (T, A), ``infos`` with ``success``
    or ``goal_achieved``, ``rewards``), as the reference's ``get_demos`` does: proprio sliced
    from the states, sparse rewards ``success - 1`` for Meta-World/Adroit, the stored rewards for
    DMControl, actions clipped to [-1, 1]."""
    from PIL import Image

    folder = Path(folder)
    parsed = parse_task(task)
    if (folder / "demonstrations" / parsed.name).is_dir():
        folder = folder / "demonstrations" / parsed.name
    files = sorted(folder.glob("*.pt"))
    if not files:
        raise ModemUserError(f"{folder}: no *.pt demo files (reference layout <task>/*.pt)")
    frames_dir = folder / "frames"
    episodes = []
    for path in files:
        data = _load_pt(path)
        missing = [k for k in REFERENCE_KEYS if k not in data]
        if missing:
            raise ModemUserError(f"{path}: missing keys {', '.join(missing)}")
        try:
            frames = np.stack(
                [
                    np.asarray(Image.open(frames_dir / name).convert("RGB"))
                    for name in data["frames"]
                ]
            ).transpose(0, 3, 1, 2)
        except FileNotFoundError as exc:
            raise ModemUserError(f"{path}: frame file missing ({exc.filename})") from None
        states = _as_array(data["states"], np.float32)
        actions = np.clip(_as_array(data["actions"], np.float32), -1, 1)
        success = np.asarray(
            [bool(i.get("success", i.get("goal_achieved", False))) for i in data["infos"]]
        )
        if parsed.suite in ("metaworld", "adroit"):
            rewards = success.astype(np.float32) - 1.0
        else:
            rewards = _as_array(data["rewards"], np.float32)
        episodes.append(
            DemoEpisode(
                frames=frames.astype(np.uint8),
                proprio=proprio_from_state(parsed.name, states),
                states=states,
                actions=actions,
                rewards=rewards,
                success=success,
                info={"file": path.name},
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
    human door replay (:func:`modem.demos.sources.replay_recorded`). Other datasets are read as
    state-only sets (observations -> state, no frames).
    """
    try:
        import minari
    except ImportError:
        raise ModemUserError("reading Minari datasets needs `pip install minari==0.5.4`") from None
    try:
        dataset = minari.load_dataset(dataset_id)
    except Exception as exc:  # minari raises several types for a missing/corrupt dataset
        raise ModemUserError(f"Minari dataset {dataset_id!r} could not be loaded: {exc}") from None
    parsed = parse_task(task)
    episodes_raw = list(dataset.iterate_episodes())[:n]
    if not episodes_raw:
        raise ModemUserError(f"Minari dataset {dataset_id!r} has no episodes")
    first_infos = episodes_raw[0].infos or {}
    if parsed.suite == "adroit" and {"qpos", "qvel"} <= set(first_infos):
        from modem.demos.sources import RecordedEpisode, replay_recorded

        recorded = []
        for ep in episodes_raw:
            init = {k: np.asarray(v[0]) for k, v in ep.infos.items() if k != "success"}
            recorded.append(
                RecordedEpisode(
                    init_state=init,
                    actions=np.asarray(ep.actions),
                    observations=np.asarray(ep.observations),
                    label=f"minari:{dataset_id}#{ep.id}",
                )
            )
        demos = replay_recorded(
            parsed.name,
            recorded,
            n=len(recorded),
            image_size=image_size,
            recorded_repeat=dataset_action_repeat,
            action_repeat=action_repeat,
            require_success=False,
            source=f"minari:{dataset_id}",
        )
        return demos
    episodes = []
    for ep in episodes_raw:
        obs = np.asarray(ep.observations, dtype=np.float32)
        success = np.asarray(ep.infos.get("success", np.zeros(len(ep.actions) + 1)), dtype=bool)
        episodes.append(
            DemoEpisode(
                frames=None,
                proprio=proprio_from_state(parsed.name, obs),
                states=obs,
                actions=np.clip(np.asarray(ep.actions, dtype=np.float32), -1, 1),
                rewards=np.asarray(ep.rewards, dtype=np.float32),
                success=success[-len(ep.actions) :],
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
