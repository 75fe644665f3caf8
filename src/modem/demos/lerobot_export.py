"""Writing a demo set as a LeRobotDataset v3.0 folder that lerobot loads.

::

    <out>/meta/info.json                 codebase_version "v3.0", fps, features, totals, templates
    <out>/meta/stats.json                min, max, mean, std, count, q01 .. q99 per feature
    <out>/meta/tasks.parquet             task_index, task (the task's name, e.g. mw-assembly)
    <out>/meta/episodes/chunk-000/file-000.parquet   per episode: length, row and video ranges
    <out>/data/chunk-000/file-000.parquet            one row per observation, a row group each
    <out>/videos/observation.images.<camera>/chunk-000/file-000.mp4   H.264, yuv420p

Episode i of T steps becomes T + 1 rows: row t holds o_t (``observation.state`` = our
``obs/state``, the frame), a_t (``action``) and what followed it (``next.reward``,
``next.success``, ``next.done``); the last row holds o_T with a_{T-1} repeated and the last
step's reward and success (``next.done`` true), which :func:`modem.demos.lerobot.read_lerobot`
drops again. Seeds, physics states and per-episode info are not carried.
"""

from __future__ import annotations

import json
import os
import re
import shutil
from fractions import Fraction
from pathlib import Path
from typing import Any

import numpy as np

from modem.demos.episodes import DemoEpisode, DemoSet
from modem.demos.lerobot import need
from modem.errors import ModemUserError

__all__ = ["export_lerobot"]

CHUNK = "chunk-000/file-000"
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
QUANTILES = (0.01, 0.10, 0.50, 0.90, 0.99)
STATS_FRAMES = 200  # frames sampled (evenly) for the image statistics
CRF = 18  # H.264 quality: visually lossless, a few levels of error per pixel
SCALAR_FEATURES = {
    "next.reward": "float32",
    "next.success": "bool",
    "next.done": "bool",
    "timestamp": "float32",
    "frame_index": "int64",
    "episode_index": "int64",
    "index": "int64",
    "task_index": "int64",
}


def camera_key(demos: DemoSet) -> str:
    """``observation.images.<name>``: the camera's name up to its first other character
    (``corner2 moved to (..)`` -> ``corner2``), else ``camera``."""
    name = re.match(r"[A-Za-z0-9_-]*", demos.camera or "").group()
    return f"observation.images.{name or 'camera'}"


def episode_rows(ep: DemoEpisode) -> dict[str, np.ndarray]:
    """The T + 1 rows of one episode (without the index columns)."""
    t = len(ep)
    return {
        "observation.state": ep.states.astype(np.float32),
        "action": np.concatenate([ep.actions, ep.actions[-1:]]).astype(np.float32),
        "next.reward": np.append(ep.rewards, ep.rewards[-1]).astype(np.float32),
        "next.success": np.append(ep.success, ep.success[-1]).astype(bool),
        "next.done": np.arange(t + 1) == t,
    }


def features(demos: DemoSet, fps: int) -> dict[str, dict[str, Any]]:
    out: dict[str, dict[str, Any]] = {
        "observation.state": {
            "dtype": "float32",
            "shape": [demos.state_dim],
            "names": [f"state_{i}" for i in range(demos.state_dim)],
        },
        "action": {
            "dtype": "float32",
            "shape": [demos.action_dim],
            "names": [f"action_{i}" for i in range(demos.action_dim)],
        },
    }
    frames = demos.episodes[0].frames
    if frames is not None:
        height, width = (int(n) for n in frames.shape[2:])
        out[camera_key(demos)] = {
            "dtype": "video",
            "shape": [height, width, 3],
            "names": ["height", "width", "channels"],
            "info": {
                "video.height": height,
                "video.width": width,
                "video.codec": "h264",
                "video.pix_fmt": "yuv420p",
                "video.is_depth_map": False,
                "video.fps": fps,
                "video.channels": 3,
                "has_audio": False,
            },
        }
    for key, dtype in SCALAR_FEATURES.items():
        out[key] = {"dtype": dtype, "shape": [1], "names": None}
    return out


def _stats(values: np.ndarray) -> dict[str, list]:
    """lerobot's statistics of a (rows, ...) array over its rows; frames (rows, 3, H, W) per
    channel, shaped (3, 1, 1) as lerobot's."""
    x = values.astype(np.float64)
    shape: tuple[int, ...] = (-1,)
    if x.ndim == 4:
        x = x.transpose(1, 0, 2, 3).reshape(x.shape[1], -1).T
        shape = (-1, 1, 1)
    out = {"min": x.min(0), "max": x.max(0), "mean": x.mean(0), "std": x.std(0)}
    for q in QUANTILES:
        out[f"q{round(q * 100):02d}"] = np.quantile(x, q, axis=0)
    result = {k: v.reshape(shape).tolist() for k, v in out.items()}
    result["count"] = [len(values)]
    return result


def _columns(demos: DemoSet) -> tuple[dict[str, np.ndarray], list[int]]:
    """Every row of the set (episodes one after another) and each episode's row count."""
    parts: dict[str, list[np.ndarray]] = {}
    lengths = []
    for i, ep in enumerate(demos.episodes):
        rows = episode_rows(ep)
        n = len(ep) + 1
        rows["frame_index"] = np.arange(n)
        rows["episode_index"] = np.full(n, i)
        lengths.append(n)
        for key, value in rows.items():
            parts.setdefault(key, []).append(value)
    columns = {k: np.concatenate(v) for k, v in parts.items()}
    total = len(columns["frame_index"])
    columns["index"] = np.arange(total)
    columns["task_index"] = np.zeros(total, dtype=np.int64)
    return columns, lengths


def _table(columns: dict[str, np.ndarray], fps: int) -> Any:
    pa = need("pyarrow")
    arrays = {}
    for key in ("observation.state", "action"):
        value = columns[key]
        arrays[key] = pa.FixedSizeListArray.from_arrays(
            pa.array(value.reshape(-1), pa.float32()), value.shape[1]
        )
    arrays["timestamp"] = pa.array((columns["frame_index"] / fps).astype(np.float32))
    for key, dtype in SCALAR_FEATURES.items():
        if key != "timestamp":
            arrays[key] = pa.array(columns[key].astype(dtype))
    return pa.table(arrays)


def _write_data(root: Path, columns: dict[str, np.ndarray], lengths: list[int], fps: int) -> None:
    """One parquet file, one row group per episode (as lerobot writes them)."""
    pq = need("pyarrow.parquet")
    table = _table(columns, fps)
    path = root / DATA_PATH.format(chunk_index=0, file_index=0)
    path.parent.mkdir(parents=True, exist_ok=True)
    with pq.ParquetWriter(path, table.schema) as writer:
        start = 0
        for n in lengths:
            writer.write_table(table.slice(start, n))
            start += n


def _write_video(path: Path, episodes: list[DemoEpisode], fps: int) -> None:
    """Every episode's frames one after another in one H.264 mp4, frame k at k / fps s."""
    av = need("av")
    height, width = episodes[0].frames.shape[2:]
    if height % 2 or width % 2:
        raise ModemUserError(
            f"frames are {width}x{height} px; H.264 (yuv420p) needs even sizes: convert the "
            "set with an even image_size first"
        )
    path.parent.mkdir(parents=True, exist_ok=True)
    with av.open(str(path), mode="w") as container:
        stream = container.add_stream("libx264", rate=fps)
        stream.width, stream.height, stream.pix_fmt = int(width), int(height), "yuv420p"
        stream.options = {"crf": str(CRF), "g": "2", "bf": "0"}
        stream.codec_context.time_base = Fraction(1, fps)
        k = 0
        for ep in episodes:
            for image in ep.frames:
                frame = av.VideoFrame.from_ndarray(
                    np.ascontiguousarray(image.transpose(1, 2, 0)), format="rgb24"
                )
                frame.pts = k
                frame.time_base = Fraction(1, fps)
                container.mux(stream.encode(frame))
                k += 1
        container.mux(stream.encode())


def _episodes_table(
    demos: DemoSet, columns: dict[str, np.ndarray], lengths: list[int], fps: int
) -> Any:
    pa = need("pyarrow")
    ends = np.cumsum(lengths)
    starts = ends - np.asarray(lengths)
    cam = camera_key(demos) if demos.episodes[0].frames is not None else None
    rows: dict[str, list] = {
        "episode_index": list(range(len(lengths))),
        "tasks": [[demos.task]] * len(lengths),
        "length": lengths,
        "data/chunk_index": [0] * len(lengths),
        "data/file_index": [0] * len(lengths),
        "dataset_from_index": starts.tolist(),
        "dataset_to_index": ends.tolist(),
    }
    if cam is not None:
        rows[f"videos/{cam}/chunk_index"] = [0] * len(lengths)
        rows[f"videos/{cam}/file_index"] = [0] * len(lengths)
        rows[f"videos/{cam}/from_timestamp"] = (starts / fps).tolist()
        rows[f"videos/{cam}/to_timestamp"] = (ends / fps).tolist()
    rows["meta/episodes/chunk_index"] = [0] * len(lengths)
    rows["meta/episodes/file_index"] = [0] * len(lengths)
    for a, b in zip(starts, ends, strict=True):
        for key, stats in _all_stats(demos, columns, slice(a, b), fps).items():
            for name, value in stats.items():
                rows.setdefault(f"stats/{key}/{name}", []).append(value)
    return pa.table(rows)


def _all_stats(
    demos: DemoSet, columns: dict[str, np.ndarray], rows: slice, fps: int
) -> dict[str, dict[str, list]]:
    """Statistics of every feature over ``rows`` (frames: at most STATS_FRAMES of them)."""
    out = {k: _stats(columns[k][rows]) for k in ("observation.state", "action")}
    if demos.episodes[0].frames is not None:
        frames = np.concatenate([ep.frames for ep in demos.episodes])[rows]
        step = max(1, len(frames) // STATS_FRAMES)
        out[camera_key(demos)] = _stats(frames[::step].astype(np.float32) / 255)
        out[camera_key(demos)]["count"] = [len(frames)]
    for key in SCALAR_FEATURES:
        value = columns["frame_index"][rows] / fps if key == "timestamp" else columns[key][rows]
        out[key] = _stats(value.reshape(-1, 1))
    return out


def _write_tasks(root: Path, task: str) -> None:
    """meta/tasks.parquet as pandas writes it (the task string is the index, as lerobot reads
    it with ``pd.read_parquet``), without needing pandas."""
    pa, pq = need("pyarrow"), need("pyarrow.parquet")
    pandas_meta = {
        "index_columns": ["task"],
        "column_indexes": [
            {
                "name": None,
                "field_name": None,
                "pandas_type": "unicode",
                "numpy_type": "object",
                "metadata": {"encoding": "UTF-8"},
            }
        ],
        "columns": [
            {
                "name": "task_index",
                "field_name": "task_index",
                "pandas_type": "int64",
                "numpy_type": "int64",
                "metadata": None,
            },
            {
                "name": "task",
                "field_name": "task",
                "pandas_type": "unicode",
                "numpy_type": "object",
                "metadata": None,
            },
        ],
        "creator": {"library": "pyarrow", "version": pa.__version__},
        "pandas_version": "2.2.3",
    }
    table = pa.table({"task_index": pa.array([0], pa.int64()), "task": pa.array([task])})
    table = table.replace_schema_metadata({"pandas": json.dumps(pandas_meta)})
    pq.write_table(table, root / "meta" / "tasks.parquet")


def _info(demos: DemoSet, total: int, fps: int) -> dict[str, Any]:
    has_video = demos.episodes[0].frames is not None
    return {
        "codebase_version": "v3.0",
        "robot_type": demos.suite,
        "total_episodes": len(demos.episodes),
        "total_frames": total,
        "total_tasks": 1,
        "chunks_size": 1000,
        "data_files_size_in_mb": 100,
        "video_files_size_in_mb": 200,
        "fps": fps,
        "splits": {"train": f"0:{len(demos.episodes)}"},
        "data_path": DATA_PATH,
        "video_path": VIDEO_PATH if has_video else None,
        "features": features(demos, fps),
    }


def _write(root: Path, demos: DemoSet, fps: int) -> None:
    columns, lengths = _columns(demos)
    (root / "meta" / "episodes" / "chunk-000").mkdir(parents=True)
    _write_data(root, columns, lengths, fps)
    if demos.episodes[0].frames is not None:
        key = camera_key(demos)
        path = root / VIDEO_PATH.format(video_key=key, chunk_index=0, file_index=0)
        _write_video(path, demos.episodes, fps)
    pq = need("pyarrow.parquet")
    pq.write_table(
        _episodes_table(demos, columns, lengths, fps),
        root / "meta" / "episodes" / f"{CHUNK}.parquet",
    )
    _write_tasks(root, demos.task)
    every = slice(0, len(columns["index"]))
    stats = _all_stats(demos, columns, every, fps)
    (root / "meta" / "stats.json").write_text(json.dumps(stats, indent=2))
    info = _info(demos, len(columns["index"]), fps)
    (root / "meta" / "info.json").write_text(json.dumps(info, indent=4))


def export_lerobot(demos: DemoSet, out: str | Path, *, fps: int = 30) -> Path:
    """Write ``demos`` as a LeRobotDataset v3.0 folder at ``out`` (which must not exist or be
    empty), atomically: a temporary folder beside it, then a rename."""
    out = Path(out)
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise ModemUserError(f"{out} already exists and is not empty; give a new out=DIR")
    if not demos.episodes:
        raise ModemUserError("refusing to export an empty demo set")
    if not 0 < fps <= 1000:
        raise ModemUserError(f"fps={fps} is not a frame rate (1 .. 1000)")
    need("pyarrow")
    if demos.episodes[0].frames is not None:
        need("av")
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f"{out.name}.{os.getpid()}.tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    try:
        _write(tmp, demos, fps)
        if out.exists():
            out.rmdir()
        tmp.rename(out)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return out
