"""Evaluation videos (issue 12): mp4 (H.264, yuv420p) by default, GIF with video_format=gif,
written atomically; the frames read back are exactly the frames written."""

from __future__ import annotations

from pathlib import Path

import imageio.v3 as iio
import imageio_ffmpeg
import numpy as np
import pytest

from modem.config.train import TrainConfig, check
from modem.errors import ModemUserError
from modem.runner import write_video
from tiny import TINY_RUN


def read_mp4(path: Path) -> tuple[dict, list[np.ndarray]]:
    """The stream's metadata and its frames, decoded by imageio-ffmpeg's ffmpeg."""
    reader = imageio_ffmpeg.read_frames(str(path))
    meta = next(reader)
    w, h = meta["size"]
    return meta, [np.frombuffer(f, np.uint8).reshape(h, w, 3) for f in reader]


def frames_of(path: Path) -> int:
    if path.suffix == ".mp4":
        return len(read_mp4(path)[1])
    return len(iio.imread(path, index=None))


@pytest.mark.parametrize("video_format", ["mp4", "gif"])
@pytest.mark.parametrize("size", [(64, 64), (33, 47), (1, 1)])
def test_write_video_writes_every_frame(video_format, size, tmp_path):
    rng = np.random.default_rng(0)
    frames = [rng.integers(0, 256, (*size, 3), dtype=np.uint8) for _ in range(23)]
    path = write_video(frames, tmp_path / "videos" / "eval-0000100-seed", video_format)
    assert path == tmp_path / "videos" / f"eval-0000100-seed.{video_format}"
    assert [p.name for p in path.parent.iterdir()] == [path.name]  # no temporary file left
    assert frames_of(path) == len(frames)
    if video_format == "gif":
        assert iio.imread(path, index=None).shape == (len(frames), *size, 3)
    else:  # H.264 in yuv420p (browsers, slides); odd sizes are padded to even, not rescaled
        meta, _ = read_mp4(path)
        assert meta["codec"] == "h264" and meta["pix_fmt"].startswith("yuv420p")
        assert meta["size"] == (size[1] + size[1] % 2, size[0] + size[0] % 2)


def test_write_video_replaces_a_known_suffix(tmp_path):
    frames = [np.full((16, 16, 3), 128, np.uint8)] * 3
    assert write_video(frames, tmp_path / "eval-5.gif").name == "eval-5.mp4"  # default: mp4
    assert write_video(frames, tmp_path / "eval-5.mp4", "gif").name == "eval-5.gif"
    assert write_video(frames, tmp_path / "eval-1.5", "gif").name == "eval-1.5.gif"
    with pytest.raises(ValueError, match="video_format='avi'"):
        write_video(frames, tmp_path / "x", "avi")


def test_mp4_keeps_the_picture(tmp_path):
    """A smooth image survives H.264 nearly unchanged (the padding does not shift it)."""
    y, x = np.mgrid[0:33, 0:47]
    frame = np.stack([x * 5, y * 7, (x + y) * 3], axis=-1).astype(np.uint8)
    _, decoded = read_mp4(write_video([frame] * 4, tmp_path / "v"))
    err = np.abs(decoded[0][:33, :47].astype(int) - frame.astype(int)).mean()
    assert err < 6, err


def test_video_format_is_checked():
    with pytest.raises(ModemUserError, match="video_format='avi' is not allowed; use one of mp4"):
        check(TrainConfig(**TINY_RUN, video_format="avi"))


def test_image_run_writes_mp4_videos_of_the_first_episode(tmp_path, monkeypatch, capsys):
    """A tiny image run (conftest's numpy-rendered gym env, odd frame size 33, two evaluation
    episodes side by side): every evaluation writes an mp4 of all of the first episode, and
    ``modem eval video=true`` writes one and prints its path."""
    import modem.runner
    from modem.cli import main
    from modem.entry import train

    written: dict[str, int] = {}
    original = modem.runner.write_video

    def counting(frames, path, video_format="mp4"):
        out = original(frames, path, video_format)
        written[out.name] = len(frames)
        return out

    monkeypatch.setattr(modem.runner, "write_video", counting)
    cfg = TrainConfig(**{**TINY_RUN, "task": "gym:ModemTestPointReach-v0", "obs": "rgb+state",
                         "steps": 40, "seed_steps": 20, "eval_every": 20, "eval_episodes": 2,
                         "demos": 0},
                      algo="tdmpc", eval_parallel=2, image_size=33, num_channels=4, video=True,
                      run_dir=str(tmp_path / "r"))  # fmt: skip
    run = train(cfg)
    names = sorted(p.name for p in (run / "videos").iterdir())
    assert names == ["eval-0000020-seed.mp4", "eval-0000040-interact.mp4"]
    for name in names:
        assert written[name] == 20  # every step of the env's 20-step episode
        assert frames_of(run / "videos" / name) == 20
    capsys.readouterr()
    assert main(["eval", f"checkpoint={run}", "episodes=2", "video=true"]) == 0
    out = capsys.readouterr().out
    assert f"video: {run / 'eval-40.mp4'}" in out
    assert frames_of(run / "eval-40.mp4") == 20
    assert main(["eval", f"checkpoint={run}", "episodes=1", "video=true", "video_format=gif"]) == 0
    assert f"video: {run / 'eval-40.gif'}" in capsys.readouterr().out
    assert 0 < frames_of(run / "eval-40.gif") <= 20  # Pillow merges repeated frames of a GIF
