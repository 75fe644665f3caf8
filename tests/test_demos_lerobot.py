"""Issue 52: LeRobotDataset folders (v3.0, v2.1) read by every ``modem demos`` verb and written
by ``modem demos export``. The fixtures are written by hand from lerobot's documented layout
(``lerobot-dataset-v3``, ``src/lerobot/datasets/``), not by our exporter."""

from __future__ import annotations

import json
import sys
from fractions import Fraction
from pathlib import Path

import numpy as np
import pytest

pa = pytest.importorskip("pyarrow")
pq = pytest.importorskip("pyarrow.parquet")
av = pytest.importorskip("av")

from modem.cli import main  # noqa: E402
from modem.demos.check import check_file  # noqa: E402
from modem.demos.format import load_demos, save_demos  # noqa: E402
from modem.demos.inputs import TaskNeeded, input_kind, read_any  # noqa: E402
from modem.demos.lerobot import need, read_lerobot  # noqa: E402
from modem.demos.lerobot_export import export_lerobot  # noqa: E402
from modem.errors import ModemUserError  # noqa: E402

sys.path.insert(0, str(Path(__file__).parent))
from test_demos import synthetic_set  # noqa: E402

TASK, A, S = "mw-assembly", 4, 39
FPS, ROWS, H, W = 10, 101, 32, 48  # 101 rows = 100 steps (mw-assembly's length)


def level(ep: int, i: int) -> int:
    return 30 + (i % 50) * 3 + ep * 5


def frame(ep: int, i: int) -> np.ndarray:
    """(H, W, 3): one grey level per row; the 8 px margins outside the centre square brighter."""
    img = np.full((H, W, 3), level(ep, i), dtype=np.uint8)
    img[:, :8] += 60
    img[:, -8:] += 60
    return img


def write_mp4(path: Path, frames: list[np.ndarray]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    with av.open(str(path), mode="w") as out:
        stream = out.add_stream("libx264", rate=FPS)
        stream.width, stream.height, stream.pix_fmt = W, H, "yuv420p"
        stream.options = {"crf": "10"}
        for k, img in enumerate(frames):
            f = av.VideoFrame.from_ndarray(img, format="rgb24")
            f.pts, f.time_base = k, Fraction(1, FPS)
            out.mux(stream.encode(f))
        out.mux(stream.encode())


def rows(ep: int, n: int = ROWS) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(ep)
    success = np.arange(n) >= 60
    return {
        "observation.state": rng.standard_normal((n, S)).astype(np.float32),
        "action": rng.uniform(-1, 1, (n, A)).astype(np.float32),
        "next.reward": success.astype(np.float32) - 1,
        "next.success": success,
        "next.done": np.arange(n) == n - 1,
    }


def arrow(values: dict[str, np.ndarray], ep: int, start: int, keys: list[str]) -> dict:
    """A data table's columns: vectors as (variable) lists, as datasets writes them."""
    n = len(values["action"])
    out = {k: pa.array(values[k].tolist()) for k in ("observation.state", "action")}
    out.update({k: pa.array(values[k]) for k in keys})
    out["timestamp"] = pa.array((np.arange(n) / FPS).astype(np.float32))
    out["frame_index"] = pa.array(np.arange(n))
    out["episode_index"] = pa.array(np.full(n, ep))
    out["index"] = pa.array(start + np.arange(n))
    out["task_index"] = pa.array(np.zeros(n, dtype=np.int64))
    return out


def feature_specs(cameras: list[str], keys: list[str]) -> dict:
    specs = {
        "observation.state": {"dtype": "float32", "shape": [S], "names": None},
        "action": {"dtype": "float32", "shape": [A], "names": None},
    }
    for cam in cameras:
        specs[f"observation.images.{cam}"] = {
            "dtype": "video",
            "shape": [H, W, 3],
            "names": ["height", "width", "channels"],
            "info": {"video.fps": FPS, "video.codec": "h264", "video.pix_fmt": "yuv420p"},
        }
    for key in keys:
        specs[key] = {"dtype": "bool" if key != "next.reward" else "float32", "shape": [1]}
    for key in ("timestamp", "frame_index", "episode_index", "index", "task_index"):
        specs[key] = {"dtype": "float32" if key == "timestamp" else "int64", "shape": [1]}
    return specs


def write_v30(root: Path, episodes: int = 2, task: str = TASK) -> Path:
    """A v3.0 folder: one data file, one video file, episodes and tasks tables."""
    keys = ["next.reward", "next.success", "next.done"]
    tables, frames, starts = [], [], []
    for ep in range(episodes):
        starts.append(ep * ROWS)
        tables.append(pa.table(arrow(rows(ep), ep, ep * ROWS, keys)))
        frames += [frame(ep, i) for i in range(ROWS)]
    (root / "data/chunk-000").mkdir(parents=True)
    pq.write_table(pa.concat_tables(tables), root / "data/chunk-000/file-000.parquet")
    write_mp4(root / "videos/observation.images.top/chunk-000/file-000.mp4", frames)
    cam = "videos/observation.images.top"
    episodes_table = {
        "episode_index": list(range(episodes)),
        "tasks": [[task]] * episodes,
        "length": [ROWS] * episodes,
        "data/chunk_index": [0] * episodes,
        "data/file_index": [0] * episodes,
        "dataset_from_index": starts,
        "dataset_to_index": [s + ROWS for s in starts],
        f"{cam}/chunk_index": [0] * episodes,
        f"{cam}/file_index": [0] * episodes,
        f"{cam}/from_timestamp": [s / FPS for s in starts],
        f"{cam}/to_timestamp": [(s + ROWS) / FPS for s in starts],
        "meta/episodes/chunk_index": [0] * episodes,
        "meta/episodes/file_index": [0] * episodes,
    }
    (root / "meta/episodes/chunk-000").mkdir(parents=True)
    pq.write_table(pa.table(episodes_table), root / "meta/episodes/chunk-000/file-000.parquet")
    pq.write_table(pa.table({"task_index": [0], "task": [task]}), root / "meta/tasks.parquet")
    info = {
        "codebase_version": "v3.0",
        "robot_type": "sim",
        "total_episodes": episodes,
        "total_frames": episodes * ROWS,
        "total_tasks": 1,
        "chunks_size": 1000,
        "fps": FPS,
        "splits": {"train": f"0:{episodes}"},
        "data_path": "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
        "video_path": "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4",
        "features": feature_specs(["top"], keys),
    }
    (root / "meta/info.json").write_text(json.dumps(info))
    return root


def write_v21(root: Path, episodes: int = 2) -> Path:
    """A v2.1 folder: a parquet and an mp4 per episode and camera, jsonl metadata; next.done
    but no next.reward or next.success; two cameras."""
    keys = ["next.done"]
    for ep in range(episodes):
        path = root / f"data/chunk-000/episode_{ep:06d}.parquet"
        path.parent.mkdir(parents=True, exist_ok=True)
        values = rows(ep)
        values["next.done"] = values["next.success"]  # done when the task is solved
        pq.write_table(pa.table(arrow(values, ep, ep * ROWS, keys)), path)
        for cam in ("front", "wrist"):
            path = root / f"videos/chunk-000/observation.images.{cam}/episode_{ep:06d}.mp4"
            write_mp4(path, [frame(ep, i) for i in range(ROWS)])
    meta = root / "meta"
    meta.mkdir()
    lines = [{"episode_index": ep, "tasks": ["assemble"], "length": ROWS} for ep in range(episodes)]
    (meta / "episodes.jsonl").write_text("\n".join(json.dumps(x) for x in lines))
    (meta / "tasks.jsonl").write_text(json.dumps({"task_index": 0, "task": "assemble"}))
    (meta / "episodes_stats.jsonl").write_text("")
    info = {
        "codebase_version": "v2.1",
        "total_episodes": episodes,
        "total_frames": episodes * ROWS,
        "total_chunks": 1,
        "total_videos": 2 * episodes,
        "chunks_size": 1000,
        "fps": FPS,
        "data_path": "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet",
        "video_path": "videos/chunk-{episode_chunk:03d}/{video_key}/"
        "episode_{episode_index:06d}.mp4",
        "features": feature_specs(["front", "wrist"], keys),
    }
    (meta / "info.json").write_text(json.dumps(info))
    return root


def assert_frames_of(demos, size: int) -> None:
    for ep, episode in enumerate(demos.episodes):
        assert episode.frames.shape == (ROWS, 3, size, size)
        means = episode.frames.reshape(ROWS, -1).mean(axis=1)
        # the centre square only (the bright margins are cropped), row i's frame at row i
        expected = [level(ep, i) for i in range(ROWS)]
        np.testing.assert_allclose(means, expected, atol=3)


# -- reading --------------------------------------------------------------------------------
def test_reads_a_v30_folder(tmp_path):
    root = write_v30(tmp_path / "ds")
    demos = read_lerobot(root, TASK, image_size=16)
    assert (demos.task, demos.source, demos.camera, demos.image_size) == (
        TASK,
        "lerobot",
        "top",
        16,
    )
    assert len(demos.episodes) == 2
    for ep, episode in enumerate(demos.episodes):
        want = rows(ep)
        assert len(episode) == ROWS - 1  # the last row's action is dropped
        np.testing.assert_array_equal(episode.actions, want["action"][:-1])
        np.testing.assert_array_equal(episode.states, want["observation.state"])
        np.testing.assert_array_equal(episode.rewards, want["next.reward"][:-1])
        np.testing.assert_array_equal(episode.success, want["next.success"][:-1])
        assert episode.proprio.shape == (ROWS, 8)  # sliced from the state, as reference folders
    assert_frames_of(demos, 16)
    assert check_file(root) == []  # the task is the folder's one task string


def test_reads_a_v21_folder_with_done_as_success_and_a_chosen_camera(tmp_path):
    root = write_v21(tmp_path / "ds")
    with pytest.raises(ModemUserError, match=r"cameras observation.images.front, observation"):
        read_lerobot(root, TASK)
    demos = read_lerobot(root, TASK, camera="wrist")
    assert demos.camera == "wrist" and demos.image_size == H  # the centre square, kept
    for ep, episode in enumerate(demos.episodes):
        success = rows(ep)["next.success"][:-1]
        np.testing.assert_array_equal(episode.success, success)  # from next.done
        np.testing.assert_array_equal(episode.rewards, success - 1.0)  # sparse: success - 1
        np.testing.assert_array_equal(episode.actions, rows(ep)["action"][:-1])
    assert_frames_of(demos, H)
    with pytest.raises(TaskNeeded, match=r"LeRobot dataset \(its tasks: assemble\): name the task"):
        check_file(root, camera="front")
    assert check_file(root, TASK, camera="front") == []


def test_the_last_rows_success_is_kept(tmp_path):
    """An episode that ends on success (gym recordings end there) still reads as successful."""
    root = write_v30(tmp_path / "ds", episodes=1)
    path = root / "data/chunk-000/file-000.parquet"
    table = pq.read_table(path)
    success = np.zeros(ROWS, dtype=bool)
    success[-1] = True
    table = table.set_column(table.schema.get_field_index("next.success"), "next.success",
                             pa.array(success))  # fmt: skip
    pq.write_table(table, path)
    episode = read_lerobot(root, TASK, image_size=0).episodes[0]
    assert episode.success.sum() == 1 and episode.success[-1]


def test_cli_reads_a_lerobot_folder(tmp_path, capsys):
    root = write_v30(tmp_path / "ds")
    assert input_kind(root) == "lerobot"
    out = tmp_path / "d.hdf5"
    assert main(["demos", "convert", str(root), f"task={TASK}", f"out={out}", "image_size=24"]) == 0
    demos = load_demos(out, task=TASK)  # valid for the task
    assert demos.image_size == 24 and demos.source == "lerobot"
    assert main(["demos", "check", str(root)]) == 0
    assert main(["demos", "show", str(root)]) == 0
    assert "contact sheet" in capsys.readouterr().out and (tmp_path / "ds.png").is_file()


def test_a_task_of_another_size_is_refused_naming_both_sizes(tmp_path):
    root = write_v30(tmp_path / "ds")
    with pytest.raises(ModemUserError) as err:
        read_lerobot(root, "adroit-door")
    assert "action has 4 values per row, adroit-door's action has 28" in str(err.value)
    assert "\n" not in str(err.value)
    info = json.loads((root / "meta/info.json").read_text())
    info["features"]["observation.state"]["shape"] = [6]
    (root / "meta/info.json").write_text(json.dumps(info))
    with pytest.raises(ModemUserError, match=r"observation.state has 6 values per row, "
                       "mw-assembly's state has 39"):  # fmt: skip
        read_lerobot(root, TASK)


# -- crafted folders ------------------------------------------------------------------------
def edit_info(root: Path, **changes) -> None:
    info = json.loads((root / "meta/info.json").read_text())
    info.update(changes)
    (root / "meta/info.json").write_text(json.dumps(info))


def test_info_declaring_a_billion_frames_is_refused(tmp_path, monkeypatch):
    import modem.demos.lerobot as lerobot

    decoded = []
    monkeypatch.setattr(lerobot, "decode_episode", lambda *a: decoded.append(a))
    root = write_v30(tmp_path / "ds")
    edit_info(root, total_frames=10**9)
    with pytest.raises(ModemUserError, match="declares total_frames=1000000000"):
        read_lerobot(root, TASK)
    # the episodes table agreeing with it: the data files' footers do not
    eps = root / "meta/episodes/chunk-000/file-000.parquet"
    table = pq.read_table(eps)
    lengths = pa.array([10**9 - ROWS, ROWS])
    pq.write_table(table.set_column(table.schema.get_field_index("length"), "length", lengths), eps)
    with pytest.raises(ModemUserError, match=r"the data files hold 202 rows, meta/info.json "
                       "declares total_frames=1000000000"):  # fmt: skip
        read_lerobot(root, TASK)
    assert not decoded


def test_rows_beyond_what_the_files_store_are_refused(tmp_path, monkeypatch):
    """Parquet's run-length encoding lets a small file declare many rows: what they would take
    is bounded by the bytes on disk (here with the ratio and headroom set to 1 and 0)."""
    import modem.demos.lerobot as lerobot

    root = write_v30(tmp_path / "ds")
    monkeypatch.setattr(lerobot, "MAX_COMPRESSION_RATIO", 1)
    monkeypatch.setattr(lerobot, "SMALL_BYTES", 0)
    with pytest.raises(
        ModemUserError, match=r"the data files \(202 rows\) would take 75952 bytes but store"
    ):
        read_lerobot(root, TASK)


def test_parquet_with_the_wrong_widths_is_refused(tmp_path):
    root = write_v30(tmp_path / "ds")
    path = root / "data/chunk-000/file-000.parquet"
    table = pq.read_table(path)
    wide = pa.array(np.zeros((len(table), 7), dtype=np.float32).tolist())  # 7 values, not 4
    pq.write_table(table.set_column(table.schema.get_field_index("action"), "action", wide), path)
    with pytest.raises(ModemUserError, match=r"column action holds 7 values per row, "
                       "meta/info.json says 4"):  # fmt: skip
        read_lerobot(root, TASK)
    ragged = [[0.0] * (4 if i % 2 else 5) for i in range(len(table))]  # 4.5 on average
    pq.write_table(table.set_column(table.schema.get_field_index("action"), "action",
                                    pa.array(ragged)), path)  # fmt: skip
    with pytest.raises(ModemUserError, match=r"column action holds 4.5 values per row"):
        read_lerobot(root, TASK)
    fixed = pa.FixedSizeListArray.from_arrays(pa.array(np.zeros(len(table) * 3, np.float32)), 3)
    pq.write_table(table.set_column(table.schema.get_field_index("action"), "action", fixed), path)
    with pytest.raises(ModemUserError, match="column action holds 3 values per row"):
        read_lerobot(root, TASK)


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ({"codebase_version": "v1.6"}, "codebase_version='v1.6'; modem reads"),
        ({"data_path": "../../etc/{chunk_index}.parquet"}, "is not a relative path template"),
        ({"video_path": "videos/{video_key.__class__}/x.mp4"}, "uses {video_key.__class__}"),
        ({"fps": "fast"}, "fps='fast' is not a frame rate"),
        ({"total_episodes": 3}, "meta/episodes holds 2 episodes, meta/info.json declares"),
    ],
)
def test_crafted_info_is_refused(tmp_path, change, message):
    root = write_v30(tmp_path / "ds")
    edit_info(root, **change)
    with pytest.raises(ModemUserError, match=message.replace("(", r"\(").replace("{", r"\{")):
        read_lerobot(root, TASK)


def test_a_video_of_another_size_is_refused_before_decoding(tmp_path):
    root = write_v30(tmp_path / "ds")
    info = json.loads((root / "meta/info.json").read_text())
    info["features"]["observation.images.top"]["shape"] = [64, 64, 3]
    (root / "meta/info.json").write_text(json.dumps(info))
    with pytest.raises(ModemUserError, match=r"frames are 48x32 px, meta/info.json says 64x64"):
        read_lerobot(root, TASK)


def test_missing_packages_name_the_extra(monkeypatch):
    monkeypatch.setitem(sys.modules, "av", None)
    with pytest.raises(ModemUserError, match=r"need pyarrow and av \(av is missing\): pip "
                       r"install 'modem\[lerobot\]'"):  # fmt: skip
        need("av")


# -- writing --------------------------------------------------------------------------------
def smooth_set(size: int = 32):
    demos = synthetic_set(size=size)
    x = np.arange(size)
    for ep in demos.episodes:
        for i in range(len(ep.frames)):
            img = 40 + x[:, None] + x[None, :] + i  # a gradient, moving
            ep.frames[i] = np.broadcast_to(img.clip(0, 255).astype(np.uint8), (3, size, size))
    return demos


def test_export_then_convert_returns_the_same_set(tmp_path):
    demos = smooth_set()
    out = export_lerobot(demos, tmp_path / "ds", fps=20)
    back = read_lerobot(out, TASK)
    assert back.image_size == 32 and back.camera == "corner2"
    for a, b in zip(demos.episodes, back.episodes, strict=True):
        np.testing.assert_array_equal(a.actions, b.actions)
        np.testing.assert_array_equal(a.states, b.states)
        np.testing.assert_array_equal(a.rewards, b.rewards)
        np.testing.assert_array_equal(a.success, b.success)
        error = np.abs(a.frames.astype(int) - b.frames.astype(int))
        assert error.mean() < 2 and error.max() < 40, (error.mean(), error.max())
    assert not list(tmp_path.glob("*.tmp"))


def test_export_writes_what_lerobot_reads(tmp_path):
    """The v3.0 layout lerobot's loader reads: info.json, tables and an H.264 video whose frame k
    is at k / fps s (lerobot checks timestamps within 1e-4 s)."""
    demos = smooth_set()
    root = export_lerobot(demos, tmp_path / "ds", fps=20)
    info = json.loads((root / "meta/info.json").read_text())
    assert info["codebase_version"] == "v3.0" and info["total_frames"] == 202
    assert info["features"]["observation.images.corner2"]["dtype"] == "video"
    assert info["features"]["action"]["shape"] == [4]
    data = pq.read_table(root / "data/chunk-000/file-000.parquet")
    assert data.schema.field("action").type == pa.list_(pa.float32(), 4)
    assert pq.ParquetFile(root / "data/chunk-000/file-000.parquet").metadata.num_row_groups == 2
    np.testing.assert_allclose(data.column("timestamp").to_numpy()[:3], [0, 0.05, 0.1])
    assert data.column("next.done").to_pylist().count(True) == 2
    eps = pq.read_table(root / "meta/episodes/chunk-000/file-000.parquet").to_pydict()
    assert eps["dataset_from_index"] == [0, 101] and eps["length"] == [101, 101]
    assert eps["videos/observation.images.corner2/from_timestamp"] == [0, 101 / 20]
    assert "stats/action/mean" in eps
    tasks = pq.read_table(root / "meta/tasks.parquet")
    assert json.loads(tasks.schema.metadata[b"pandas"])["index_columns"] == ["task"]
    stats = json.loads((root / "meta/stats.json").read_text())
    assert np.asarray(stats["observation.images.corner2"]["mean"]).shape == (3, 1, 1)
    assert set(stats["action"]) >= {"min", "max", "mean", "std", "count", "q01", "q99"}
    with av.open(str(root / "videos/observation.images.corner2/chunk-000/file-000.mp4")) as c:
        assert c.streams.video[0].codec_context.name == "h264"
        times = [f.time for f in c.decode(video=0)]
    assert len(times) == 202
    np.testing.assert_allclose(times, np.arange(202) / 20, atol=1e-4)


def test_cli_export_and_convert_a_state_only_set(tmp_path, capsys):
    demos = synthetic_set()
    for ep in demos.episodes:
        ep.frames = None
    path = save_demos(demos, tmp_path / "d.hdf5")
    out = tmp_path / "ds"
    assert main(["demos", "export", str(path), "format=lerobot", f"out={out}"]) == 0
    assert json.loads((out / "meta/info.json").read_text())["video_path"] is None
    assert main(["demos", "export", str(path), f"out={out}"]) == 2  # exists
    assert main(["demos", "export", str(path), "format=minari", "out=x"]) == 2
    assert "format='minari' is not known" in capsys.readouterr().err
    back = tmp_path / "back.hdf5"
    assert main(["demos", "convert", str(out), f"task={TASK}", f"out={back}"]) == 0
    converted = read_any(back)
    assert converted.image_size is None and converted.episodes[0].frames is None
    np.testing.assert_array_equal(converted.episodes[1].actions, demos.episodes[1].actions)
