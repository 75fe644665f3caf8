"""Reading LeRobotDataset folders (codebase v3.0 and v2.1) into a :class:`DemoSet`.

The layout (lerobot's ``lerobot-dataset-v3`` docs, ``src/lerobot/datasets/`` of
huggingface/lerobot)::

    meta/info.json       codebase_version, fps, features (dtype, shape), totals, path templates
    v3.0: data/chunk-000/file-000.parquet           rows of many episodes
          videos/<video key>/chunk-000/file-000.mp4 frames of many episodes, one file per camera
          meta/episodes/chunk-000/file-000.parquet  per episode: length, dataset_from/to_index,
                                                    videos/<key>/from/to_timestamp, file indices
          meta/tasks.parquet, meta/stats.json
    v2.1: data/chunk-000/episode_000000.parquet     one file per episode
          videos/chunk-000/<video key>/episode_000000.mp4
          meta/episodes.jsonl, meta/tasks.jsonl, meta/episodes_stats.jsonl

A LeRobot row is (o_t, a_t, r_t): ``observation.*`` before the action, ``next.*`` after it.
An episode of N rows becomes N - 1 of our steps: its N observations are o_0 .. o_T, the action
(and reward) of its last row are dropped, since nothing records what they led to; the success
(or done) flag of that last row is kept on the last step. :mod:`modem.demos.lerobot_export`
writes our o_T as such a last row, so a set goes through a folder unchanged.

Folders are untrusted input. Before anything is decoded, the features in info.json are checked
against the task (one line naming both sizes), the path templates may only name their own
fields, every parquet file's footer is checked against info.json and the episodes table (rows,
column types and widths), what the rows and frames will take is compared with the bytes on disk
and the memory available, and every video's header with the feature's frame size.
"""

from __future__ import annotations

import importlib
import json
import math
import re
import string
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from modem.demos.episodes import DemoEpisode, DemoSet, package_versions
from modem.demos.safety import MAX_COMPRESSION_RATIO, SMALL_BYTES, check_memory
from modem.errors import ModemUserError

__all__ = ["is_lerobot_folder", "lerobot_tasks", "need", "read_lerobot"]

INFO = "meta/info.json"
VERSIONS = ("v2.1", "v3.0")
INSTALL = "pip install 'modem[lerobot]' (scripts/install.sh installs it by default)"
MAX_META_BYTES = 64 << 20  # info.json, *.jsonl: far more than any real dataset's
MAX_WIDTH = 1 << 16  # values per row of a vector feature
MAX_FRAME_SIDE = 4096  # pixels
FRAME_TOLERANCE = 0.25  # of a frame period: a frame's timestamp vs its row's
TEMPLATE_FIELDS = {
    ("v3.0", "data"): {"chunk_index", "file_index"},
    ("v3.0", "video"): {"video_key", "chunk_index", "file_index"},
    ("v2.1", "data"): {"episode_chunk", "episode_index"},
    ("v2.1", "video"): {"video_key", "episode_chunk", "episode_index"},
}
IMAGE_KEY = re.compile(r"observation\.(image|images\.[A-Za-z0-9_.-]+)")
SCALARS = ("timestamp", "frame_index", "episode_index", "index", "task_index")


def need(module: str) -> Any:
    """``pyarrow``, ``pyarrow.parquet`` or ``av``, or one line saying how to install them."""
    try:
        return importlib.import_module(module)
    except ImportError:
        raise ModemUserError(
            f"LeRobot datasets need pyarrow and av ({module} is missing): {INSTALL}"
        ) from None


def is_lerobot_folder(path: str | Path) -> bool:
    return (Path(path) / INFO).is_file()


def _read_text(path: Path, what: str) -> str:
    if not path.is_file():
        raise ModemUserError(f"{path}: missing ({what})")
    size = path.stat().st_size
    if size > MAX_META_BYTES:
        raise ModemUserError(
            f"{path}: {size} bytes, more than the {MAX_META_BYTES >> 20} MiB a {what} can hold; "
            "refusing to read it"
        )
    return path.read_text(encoding="utf-8", errors="replace")


def _json(path: Path, what: str) -> Any:
    try:
        return json.loads(_read_text(path, what))
    except ValueError as exc:
        raise ModemUserError(f"{path}: not JSON ({exc})") from None


def _jsonl(path: Path, what: str) -> list[dict]:
    out = []
    for n, line in enumerate(_read_text(path, what).splitlines(), 1):
        if not line.strip():
            continue
        try:
            item = json.loads(line)
        except ValueError as exc:
            raise ModemUserError(f"{path}: line {n} is not JSON ({exc})") from None
        if not isinstance(item, dict):
            raise ModemUserError(f"{path}: line {n} is not a JSON object")
        out.append(item)
    return out


def _count(value: Any, where: str, *, minimum: int = 0) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
        raise ModemUserError(f"{where}={value!r} is not a whole number >= {minimum}")
    return value


@dataclass(frozen=True)
class Feature:
    key: str
    dtype: str
    shape: tuple[int, ...]

    @property
    def width(self) -> int:
        return math.prod(self.shape)


@dataclass(frozen=True)
class Info:
    """meta/info.json, checked."""

    root: Path
    version: str
    fps: float
    total_episodes: int
    total_frames: int
    chunks_size: int
    data_path: str
    video_path: str | None
    features: dict[str, Feature]

    def where(self, key: str = "") -> str:
        return f"{self.root / INFO}" + (f": {key}" if key else "")


def _feature(key: str, spec: Any, where: str) -> Feature:
    if not isinstance(spec, dict) or not isinstance(spec.get("dtype"), str):
        raise ModemUserError(f"{where}: features[{key!r}] has no dtype")
    shape = spec.get("shape")
    if not isinstance(shape, list | tuple) or not shape:
        raise ModemUserError(f"{where}: features[{key!r}] has shape {shape!r}, expected a list")
    dims = tuple(_count(n, f"{where}: features[{key!r}].shape", minimum=1) for n in shape)
    return Feature(key, spec["dtype"], dims)


def _template(value: Any, version: str, kind: str, where: str) -> str:
    """A path template that names only its own fields (``{chunk_index:03d}``, ...)."""
    allowed = TEMPLATE_FIELDS[(version, kind)]
    if not isinstance(value, str) or value.startswith("/") or ".." in value.split("/"):
        raise ModemUserError(f"{where}: {kind}_path={value!r} is not a relative path template")
    try:
        fields = list(string.Formatter().parse(value))
    except ValueError as exc:
        raise ModemUserError(f"{where}: {kind}_path={value!r} is not a template ({exc})") from None
    for _, name, spec, conversion in fields:
        if name is None:
            continue
        if name not in allowed or conversion or not re.fullmatch(r"(0?\d{0,2}d)?", spec or ""):
            raise ModemUserError(
                f"{where}: {kind}_path={value!r} uses {{{name}}}; only "
                f"{', '.join(sorted(allowed))} (as integers) are allowed"
            )
    return value


def read_info(root: Path) -> Info:
    raw = _json(root / INFO, "LeRobot info.json")
    where = f"{root / INFO}"
    if not isinstance(raw, dict):
        raise ModemUserError(f"{where}: not a JSON object")
    version = raw.get("codebase_version")
    if version not in VERSIONS:
        raise ModemUserError(
            f"{where}: codebase_version={version!r}; modem reads LeRobot datasets of "
            f"{' and '.join(VERSIONS)} (convert older ones with lerobot's own scripts)"
        )
    fps = raw.get("fps")
    if isinstance(fps, bool) or not isinstance(fps, int | float) or not 0 < fps <= 10_000:
        raise ModemUserError(f"{where}: fps={fps!r} is not a frame rate")
    features = raw.get("features")
    if not isinstance(features, dict):
        raise ModemUserError(f"{where}: features is missing")
    video_path = raw.get("video_path")
    has_video = any(isinstance(f, dict) and f.get("dtype") == "video" for f in features.values())
    return Info(
        root=root,
        version=version,
        fps=float(fps),
        total_episodes=_count(raw.get("total_episodes"), f"{where}: total_episodes", minimum=1),
        total_frames=_count(raw.get("total_frames"), f"{where}: total_frames", minimum=1),
        chunks_size=_count(raw.get("chunks_size", 1000), f"{where}: chunks_size", minimum=1),
        data_path=_template(raw.get("data_path"), version, "data", where),
        video_path=_template(video_path, version, "video", where) if has_video else None,
        features={k: _feature(k, v, where) for k, v in features.items()},
    )


# -- what the dataset must hold for the task ---------------------------------------------------
@dataclass(frozen=True)
class Layout:
    """The features read: vectors (action, state), optional next.*, the chosen camera."""

    action: Feature
    state: Feature
    reward: Feature | None
    success: Feature | None  # next.success, else next.done
    camera: Feature | None


def _vector(info: Info, key: str, expected: int, name: str, task: str) -> Feature:
    feature = info.features.get(key)
    if feature is None:
        raise ModemUserError(f"{info.where()}: the dataset has no {key} feature")
    if len(feature.shape) != 1 or feature.dtype not in ("float32", "float64"):
        raise ModemUserError(
            f"{info.where(key)} is {feature.dtype} {list(feature.shape)}, expected float32 [N]"
        )
    if feature.width != expected:
        raise ModemUserError(
            f"{info.root}: {key} has {feature.width} values per row, {task}'s {name} has "
            f"{expected}; these demos are not of {task}"
        )
    return feature


def _scalar(info: Info, key: str, dtypes: tuple[str, ...]) -> Feature | None:
    feature = info.features.get(key)
    if feature is None:
        return None
    if feature.width != 1 or feature.dtype not in dtypes:
        raise ModemUserError(
            f"{info.where(key)} is {feature.dtype} {list(feature.shape)}, expected one "
            f"{' or '.join(dtypes)} per row"
        )
    return feature


def camera_keys(info: Info) -> list[str]:
    return sorted(
        k for k, f in info.features.items() if f.dtype in ("video", "image") and IMAGE_KEY.match(k)
    )


def _camera(info: Info, camera: str | None) -> Feature | None:
    keys = camera_keys(info)
    if camera:
        names = {k: k.removeprefix("observation.images.") for k in keys}
        chosen = [k for k, name in names.items() if camera in (k, name)]
        if not chosen:
            raise ModemUserError(
                f"{info.root}: no camera {camera!r}; it has {', '.join(keys) or 'none'}"
            )
        keys = chosen
    if not keys:
        return None
    if len(keys) > 1:
        raise ModemUserError(
            f"{info.root} has cameras {', '.join(keys)}: pick one with camera=<name>"
        )
    feature = info.features[keys[0]]
    if feature.dtype != "video":
        raise ModemUserError(
            f"{info.where(keys[0])} is stored as images; modem reads cameras stored as video"
        )
    if len(feature.shape) != 3 or feature.shape[2] != 3 or max(feature.shape) > MAX_FRAME_SIDE:
        raise ModemUserError(
            f"{info.where(keys[0])} has shape {list(feature.shape)}, expected [height, width, 3] "
            f"of at most {MAX_FRAME_SIDE} px"
        )
    if info.video_path is None:
        raise ModemUserError(f"{info.where()}: video_path is missing")
    return feature


def layout(info: Info, task: str, camera: str | None) -> Layout:
    from modem.demos.validate import task_dims

    dims = task_dims(task)
    return Layout(
        action=_vector(info, "action", dims.action_dim, "action", dims.task),
        state=_vector(info, "observation.state", dims.state_dim, "state", dims.task),
        reward=_scalar(info, "next.reward", ("float32", "float64")),
        success=_scalar(info, "next.success", ("bool",)) or _scalar(info, "next.done", ("bool",)),
        camera=_camera(info, camera),
    )


# -- episodes -------------------------------------------------------------------------------
@dataclass(frozen=True)
class EpisodeRef:
    """Where one episode lies: its rows' file, and its frames' file and start in it."""

    index: int
    length: int
    data_file: Path
    video_file: Path | None
    video_from: float  # seconds into video_file of the episode's first frame


def _fill(template: str, **fields: Any) -> str:
    return template.format(**fields)


def _episodes_v30(info: Info, lay: Layout) -> list[EpisodeRef]:
    pq = need("pyarrow.parquet")
    files = sorted((info.root / "meta" / "episodes").glob("chunk-*/file-*.parquet"))
    if not files:
        raise ModemUserError(f"{info.root}: no meta/episodes/chunk-*/file-*.parquet")
    cam = lay.camera.key if lay.camera else None
    columns = ["episode_index", "length", "data/chunk_index", "data/file_index"]
    if cam is not None:
        columns += [f"videos/{cam}/{c}" for c in ("chunk_index", "file_index", "from_timestamp")]
    rows = sum(_parquet_file(f).metadata.num_rows for f in files)
    if rows != info.total_episodes:
        raise ModemUserError(
            f"{info.root}: meta/episodes holds {rows} episodes, meta/info.json declares "
            f"total_episodes={info.total_episodes}; refusing to read it (damaged or crafted)"
        )
    _check_backed(rows * len(columns) * 8, files, f"{info.root}: meta/episodes ({rows} rows)")
    table: dict[str, list] = {c: [] for c in columns}
    for file in files:
        schema = _parquet_file(file).schema_arrow
        missing = [c for c in columns if c not in schema.names]
        if missing:
            raise ModemUserError(f"{file}: missing columns {', '.join(missing)}")
        for c in columns:
            if schema.field(c).type.num_fields or not _is_number(schema.field(c).type):
                raise ModemUserError(f"{file}: column {c} is {schema.field(c).type}, not numbers")
        part = pq.read_table(file, columns=columns)
        for c in columns:
            table[c] += part.column(c).to_pylist()
    out = []
    for i in range(rows):
        where = f"{info.root}: meta/episodes row {i}"
        get = {c: table[c][i] for c in columns}
        index = _count(get["episode_index"], f"{where}: episode_index")
        chunk = _count(get["data/chunk_index"], f"{where}: data/chunk_index")
        number = _count(get["data/file_index"], f"{where}: data/file_index")
        data = info.root / _fill(info.data_path, chunk_index=chunk, file_index=number)
        video, start = None, 0.0
        if cam is not None:
            vchunk = _count(get[f"videos/{cam}/chunk_index"], f"{where}: video chunk_index")
            vnumber = _count(get[f"videos/{cam}/file_index"], f"{where}: video file_index")
            start = get[f"videos/{cam}/from_timestamp"]
            if not isinstance(start, int | float) or not 0 <= start < 1e9:
                raise ModemUserError(f"{where}: videos/{cam}/from_timestamp={start!r}")
            video = info.root / _fill(
                info.video_path or "", video_key=cam, chunk_index=vchunk, file_index=vnumber
            )
        length = _count(get["length"], f"{where}: length", minimum=1)
        out.append(EpisodeRef(index, length, data, video, float(start)))
    return out


def _episodes_v21(info: Info, lay: Layout) -> list[EpisodeRef]:
    items = _jsonl(info.root / "meta" / "episodes.jsonl", "LeRobot episodes.jsonl")
    if len(items) != info.total_episodes:
        raise ModemUserError(
            f"{info.root}: meta/episodes.jsonl holds {len(items)} episodes, meta/info.json "
            f"declares total_episodes={info.total_episodes}; refusing to read it"
        )
    out = []
    for n, item in enumerate(items, 1):
        where = f"{info.root}: meta/episodes.jsonl line {n}"
        index = _count(item.get("episode_index"), f"{where}: episode_index")
        chunk = index // info.chunks_size
        fields = {"episode_chunk": chunk, "episode_index": index}
        data = info.root / _fill(info.data_path, **fields)
        video = None
        if lay.camera is not None:
            video = info.root / _fill(info.video_path or "", video_key=lay.camera.key, **fields)
        length = _count(item.get("length"), f"{where}: length", minimum=1)
        out.append(EpisodeRef(index, length, data, video, 0.0))
    return sorted(out, key=lambda e: e.index)


def episode_refs(info: Info, lay: Layout) -> list[EpisodeRef]:
    refs = (_episodes_v30 if info.version == "v3.0" else _episodes_v21)(info, lay)
    if len({r.index for r in refs}) != len(refs):
        raise ModemUserError(f"{info.root}: an episode_index is listed twice")
    total = sum(r.length for r in refs)
    if total != info.total_frames:
        raise ModemUserError(
            f"{info.root}: the episodes' lengths add up to {total} frames, meta/info.json "
            f"declares total_frames={info.total_frames}; refusing to read it (damaged or crafted)"
        )
    if any(r.length < 2 for r in refs):
        raise ModemUserError(f"{info.root}: an episode has fewer than 2 rows (no step)")
    return refs


# -- rows -----------------------------------------------------------------------------------
def _parquet_file(path: Path) -> Any:
    pq = need("pyarrow.parquet")
    if not path.is_file():
        raise ModemUserError(f"{path}: missing (named by the dataset's metadata)")
    try:
        return pq.ParquetFile(path)
    except Exception as exc:  # pyarrow raises ArrowInvalid, OSError, ... for a damaged file
        raise ModemUserError(f"{path}: not a parquet file ({exc})") from None


def _is_number(kind: Any) -> bool:
    pa = need("pyarrow")
    t = pa.types
    return t.is_integer(kind) or t.is_floating(kind) or t.is_boolean(kind)


def _column_width(file: Any, path: Path, feature: Feature) -> None:
    """The column of ``feature`` holds numbers, ``feature.width`` of them in every row: from the
    schema (fixed-size lists) or the footer's value counts (variable lists), before reading."""
    pa = need("pyarrow")
    schema = file.schema_arrow
    if feature.key not in schema.names:
        raise ModemUserError(f"{path}: missing column {feature.key}")
    kind = schema.field(feature.key).type
    rows = file.metadata.num_rows
    where = f"{path}: column {feature.key}"
    if feature.width == 1 and _is_number(kind):
        return
    if not (pa.types.is_list(kind) or pa.types.is_fixed_size_list(kind)) or not _is_number(
        kind.value_type
    ):
        raise ModemUserError(f"{where} is {kind}, expected lists of numbers")
    if pa.types.is_fixed_size_list(kind):
        width = str(kind.list_size)
        fits = kind.list_size == feature.width
    else:  # the footer counts the values of every row group's column chunk
        meta = file.metadata
        paths = [meta.schema.column(i).path for i in range(meta.num_columns)]
        leaves = [i for i, p in enumerate(paths) if p.startswith(f"{feature.key}.")]
        values = sum(
            meta.row_group(g).column(i).num_values
            for g in range(meta.num_row_groups)
            for i in leaves
        )
        width = f"{values / max(rows, 1):g}"
        fits = values == rows * feature.width
    if not fits:
        raise ModemUserError(
            f"{where} holds {width} values per row, meta/info.json says {feature.width}; "
            "refusing to read it (the file is damaged or crafted)"
        )


def _row_columns(lay: Layout) -> list[Feature]:
    vectors = [lay.action, lay.state, lay.reward, lay.success]
    scalars = [Feature(k, "int64", (1,)) for k in ("episode_index", "frame_index")]
    return [f for f in vectors if f is not None] + scalars


def check_rows(info: Info, lay: Layout, refs: list[EpisodeRef]) -> int:
    """Check every data file's footer (rows, columns, widths) before reading; the bytes the
    rows will take are returned after they are checked against the bytes on disk."""
    files = sorted({r.data_file for r in refs})
    rows = 0
    for path in files:
        file = _parquet_file(path)
        for feature in _row_columns(lay):
            _column_width(file, path, feature)
        rows += file.metadata.num_rows
    if rows != info.total_frames:
        raise ModemUserError(
            f"{info.root}: the data files hold {rows} rows, meta/info.json declares "
            f"total_frames={info.total_frames}; refusing to read them (damaged or crafted)"
        )
    nbytes = rows * sum(f.width * 8 for f in _row_columns(lay))
    _check_backed(nbytes, files, f"{info.root}: the data files ({rows} rows)")
    return nbytes


def _check_backed(nbytes: int, files: list[Path], what: str) -> None:
    """Refuse tables whose rows would take more than deflate's ratio of their files' bytes, or
    more than the memory available."""
    stored = sum(f.stat().st_size for f in files)
    if nbytes > MAX_COMPRESSION_RATIO * stored + SMALL_BYTES:
        raise ModemUserError(
            f"{what} would take {nbytes} bytes but store {stored}; refusing to read them "
            "(damaged or crafted)"
        )
    check_memory(nbytes, what)


def _values(table: Any, feature: Feature, path: Path) -> np.ndarray:
    """A column as (rows, width) (or (rows,)) numbers, every row's length checked."""
    pa = need("pyarrow")
    column = table.column(feature.key).combine_chunks()
    if column.null_count:
        raise ModemUserError(f"{path}: column {feature.key} has missing values")
    if feature.width == 1 and not pa.types.is_nested(column.type):
        return column.to_numpy(zero_copy_only=False)
    if pa.types.is_list(column.type):
        lengths = column.value_lengths().to_numpy(zero_copy_only=False)
        if np.any(lengths != feature.width):
            raise ModemUserError(
                f"{path}: column {feature.key} has rows of {sorted(set(lengths.tolist()))[:3]} "
                f"values, meta/info.json says {feature.width}"
            )
    flat = column.flatten().to_numpy(zero_copy_only=False)
    return flat.reshape(len(column), feature.width) if feature.width > 1 else flat


def read_rows(lay: Layout, refs: list[EpisodeRef]) -> dict[int, dict[str, np.ndarray]]:
    """Every episode's columns (by feature key), its rows in frame order."""
    pq = need("pyarrow.parquet")
    out: dict[int, dict[str, np.ndarray]] = {}
    by_file: dict[Path, list[EpisodeRef]] = {}
    for ref in refs:
        by_file.setdefault(ref.data_file, []).append(ref)
    features = _row_columns(lay)
    for path, group in by_file.items():
        table = pq.read_table(path, columns=[f.key for f in features])
        columns = {f.key: _values(table, f, path) for f in features}
        episode = columns["episode_index"].astype(np.int64)
        for ref in group:
            rows = np.flatnonzero(episode == ref.index)
            order = rows[np.argsort(columns["frame_index"][rows], kind="stable")]
            frames = columns["frame_index"][order]
            if len(order) != ref.length or np.any(frames != np.arange(ref.length)):
                raise ModemUserError(
                    f"{path}: episode {ref.index} has {len(order)} rows (frame_index "
                    f"{frames[:1].tolist()}..), its metadata says {ref.length} from 0"
                )
            out[ref.index] = {k: v[order] for k, v in columns.items()}
    return out


# -- frames ---------------------------------------------------------------------------------
def _open_video(ref: EpisodeRef, camera: Feature, fps: float) -> Any:
    av = need("av")
    path = ref.video_file
    if path is None or not path.is_file():
        raise ModemUserError(f"{path}: missing (episode {ref.index}'s {camera.key} video)")
    try:
        container = av.open(str(path))
    except Exception as exc:  # av raises its own error types for damaged files
        raise ModemUserError(f"{path}: not a video ({exc})") from None
    if not container.streams.video:
        container.close()
        raise ModemUserError(f"{path}: holds no video stream")
    stream = container.streams.video[0]
    height, width = camera.shape[:2]
    if (stream.height, stream.width) != (height, width):
        container.close()
        raise ModemUserError(
            f"{path}: frames are {stream.width}x{stream.height} px, meta/info.json says "
            f"{width}x{height}; refusing to decode it"
        )
    declared = int(stream.frames or 0)
    needed = round(ref.video_from * fps) + ref.length
    if declared and declared < needed:
        container.close()
        raise ModemUserError(
            f"{path}: holds {declared} frames, episode {ref.index} needs frames up to {needed}"
        )
    return container


def _square(frame: Any, size: int | None) -> np.ndarray:
    """A decoded frame as uint8 (3, size, size): the centre square, resized (bilinear)."""
    from PIL import Image

    img = frame.to_image()
    side = min(img.size)
    if img.size[0] != img.size[1]:
        left, top = (img.size[0] - side) // 2, (img.size[1] - side) // 2
        img = img.crop((left, top, left + side, top + side))
    if size and size != side:
        img = img.resize((size, size), Image.BILINEAR)
    return np.asarray(img.convert("RGB")).transpose(2, 0, 1)


def decode_episode(ref: EpisodeRef, camera: Feature, fps: float, size: int | None) -> np.ndarray:
    """The episode's frames (length, 3, size, size): the frame at ``from + i / fps`` for row i."""
    side = size or min(camera.shape[:2])
    out = np.empty((ref.length, 3, side, side), dtype=np.uint8)
    seen = np.zeros(ref.length, dtype=bool)
    with _open_video(ref, camera, fps) as container:
        stream = container.streams.video[0]
        if ref.video_from > 0:
            container.seek(int(ref.video_from / stream.time_base), stream=stream, backward=True)
        for frame in container.decode(stream):
            if frame.time is None:
                continue
            position = (frame.time - ref.video_from) * fps
            i = round(position)
            if i >= ref.length:
                break
            if i < 0 or abs(position - i) > FRAME_TOLERANCE:
                continue
            if (frame.height, frame.width) != tuple(camera.shape[:2]):
                raise ModemUserError(f"{ref.video_file}: frame size changed while decoding")
            out[i] = _square(frame, size)
            seen[i] = True
    if not seen.all():
        first = int(np.flatnonzero(~seen)[0])
        raise ModemUserError(
            f"{ref.video_file}: no frame at {ref.video_from + first / fps:.3f} s (row {first} "
            f"of episode {ref.index}); the video is shorter than its episode's rows"
        )
    return out


# -- the set --------------------------------------------------------------------------------
def lerobot_tasks(root: Path) -> list[str]:
    """The task strings of a folder's tasks table (meta/tasks.parquet or tasks.jsonl)."""
    if (root / "meta" / "tasks.parquet").is_file():
        path = root / "meta" / "tasks.parquet"
        file = _parquet_file(path)
        names = file.schema_arrow.names
        column = next((c for c in ("task", "__index_level_0__") if c in names), None)
        if column is None or file.metadata.num_rows > 10_000:
            return []
        if not need("pyarrow").types.is_string(file.schema_arrow.field(column).type):
            return []
        return [str(t) for t in file.read(columns=[column]).column(column).to_pylist()]
    if (root / "meta" / "tasks.jsonl").is_file():
        items = _jsonl(root / "meta" / "tasks.jsonl", "LeRobot tasks.jsonl")
        return [str(i["task"]) for i in items if isinstance(i.get("task"), str)]
    return []


def _outcomes(
    columns: dict[str, np.ndarray], lay: Layout, suite: str, where: str
) -> tuple[np.ndarray, np.ndarray]:
    """Rewards and success of the T = N - 1 steps (the last row's success kept on step T-1)."""
    from modem.suites import SCORED_BY_SUCCESS

    n = len(columns["frame_index"])
    success = np.zeros(n - 1, dtype=bool)
    if lay.success is not None:
        flags = columns[lay.success.key].astype(bool)
        success = flags[:-1].copy()
        success[-1] |= flags[-1]
    if lay.reward is not None:
        rewards = columns[lay.reward.key][:-1].astype(np.float32)
    elif suite in SCORED_BY_SUCCESS:
        rewards = success.astype(np.float32) - 1.0
    else:
        raise ModemUserError(
            f"{where}: has no next.reward feature, and {suite} tasks are scored by their reward"
        )
    return rewards, success


def read_lerobot(
    folder: str | Path,
    task: str,
    *,
    camera: str | None = None,
    image_size: int | None = None,
    action_repeat: int = 2,
) -> DemoSet:
    """Read a LeRobotDataset folder (v3.0 or v2.1) as demos of ``task``: ``action`` ->
    actions, ``observation.state`` -> state (proprio from it, as for the reference folders),
    the video of ``observation.images.<camera>`` -> frames (centre square, resized to
    ``image_size``; None: kept), ``next.reward`` -> rewards (else sparse ``success - 1``),
    ``next.success`` (else ``next.done``) -> success. An episode of N rows gives N - 1 steps."""
    from modem.demos.recording import proprio_from_state
    from modem.envs import parse_task

    root = Path(folder)
    parsed = parse_task(task)
    info = read_info(root)
    lay = layout(info, parsed.name, camera)
    refs = episode_refs(info, lay)
    nbytes = check_rows(info, lay, refs)
    if lay.camera is not None:
        side = image_size or min(lay.camera.shape[:2])
        nbytes += sum(r.length for r in refs) * 3 * side * side
    check_memory(nbytes, f"{root}: the {len(refs)} episodes")
    rows = read_rows(lay, refs)
    episodes = []
    for ref in refs:
        columns = rows[ref.index]
        states = columns[lay.state.key].astype(np.float32)
        actions = columns[lay.action.key][:-1].astype(np.float32)
        if not (np.all(np.isfinite(states)) and np.all(np.isfinite(actions))):
            raise ModemUserError(f"{ref.data_file}: episode {ref.index} has NaN or inf values")
        rewards, success = _outcomes(columns, lay, parsed.suite, str(root))
        frames = None
        if lay.camera is not None:
            frames = decode_episode(ref, lay.camera, info.fps, image_size)
        episodes.append(
            DemoEpisode(
                frames=frames,
                proprio=proprio_from_state(parsed.name, states),
                states=states,
                actions=np.clip(actions, -1, 1),
                rewards=rewards,
                success=success,
                info={"lerobot_episode": ref.index},
            )
        )
    cam = lay.camera.key.removeprefix("observation.images.") if lay.camera else "none"
    return DemoSet(
        task=parsed.name,
        suite=parsed.suite,
        source="lerobot",
        image_size=int(episodes[0].frames.shape[-1]) if lay.camera else None,
        camera=cam,
        action_repeat=action_repeat,
        episodes=episodes,
        versions=package_versions(),
        info={"converted_from": str(root), "codebase_version": info.version, "fps": info.fps},
    )
