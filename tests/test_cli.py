"""The `modem` command: listing, show, smoke, and one-line errors for user mistakes."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import imageio.v3 as iio
import pytest

from modem.cli import main


def test_envs_lists_tasks_by_suite(capsys):
    assert main(["envs"]) == 0
    out = capsys.readouterr().out
    for header in ("metaworld (50 tasks)", "adroit (3 tasks)", "dmcontrol ("):
        assert header in out
    assert "*mw-assembly" in out and "*adroit-door" in out and "*walker-run" in out
    assert "gym:" in out


def test_envs_show_saves_a_frame_and_prints_the_spec(tmp_path, capsys):
    out_png = tmp_path / "frame.png"
    assert main(["envs", "show", "adroit-door", "image_size=32", f"out={out_png}"]) == 0
    text = capsys.readouterr().out
    assert "rgb: uint8 (6, 32, 32)" in text and "state: float32 (30,)" in text
    assert "float32 (28,)" in text
    assert "100 interaction steps = 200 simulator steps" in text
    assert "sparse" in text and str(out_png) in text
    assert iio.imread(out_png).shape == (32, 32, 3)


def test_envs_show_state_only(capsys):
    assert main(["envs", "show", "walker-run", "obs=state"]) == 0
    text = capsys.readouterr().out
    assert "state: float32 (24,)" in text and "dense" in text and "frame saved" not in text


def test_envs_smoke_writes_results(tmp_path, capsys):
    args = ["envs", "smoke", "tasks=[mw-assembly,walker-run]", "steps=3", "image_size=16"]
    assert main([*args, f"out={tmp_path}"]) == 0
    results = json.loads((tmp_path / "results.json").read_text())
    assert [r["task"] for r in results] == ["mw-assembly", "walker-run"]
    assert all(r["steps_per_s"] > 0 for r in results)
    assert iio.imread(tmp_path / "frames.png").shape == (16, 32, 3)
    assert "steps/s" in capsys.readouterr().out


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["envs", "show", "mw-asembly"], "Did you mean: mw-assembly"),
        (["envs", "show", "walker-run", "image_size=abc"], "bad value for image_size: 'abc'"),
        (["envs", "show", "walker-run", "imagesize=64"], "unknown setting 'imagesize'"),
        (["envs", "show", "walker-run", "obs=pixels"], "obs='pixels' is not allowed"),
        (["envs", "show", "walker-run", "image_size"], "not a key=value setting"),
        (["envs", "show"], "usage: modem envs show TASK"),
        (["envs", "smoke", "steps=many"], "bad value for steps: 'many'"),
        (["envs", "frobnicate"], "unknown envs command"),
        (["fly"], "unknown command 'fly'"),
    ],
)
def test_user_mistakes_exit_2_with_one_message(argv, message, capsys):
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert message in err
    assert "Traceback" not in err and err.startswith("modem: error:")


def test_console_entry_point_runs():
    exe = os.path.join(os.path.dirname(sys.executable), "modem")
    proc = subprocess.run([exe, "--help"], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0 and "envs show TASK" in proc.stdout
    proc = subprocess.run([exe, "envs", "show", "nope-nope"], capture_output=True, text=True)
    assert proc.returncode == 2 and "Traceback" not in proc.stderr


def test_sweep_run_dirs_are_accepted_as_paths():
    from modem.cli import quote_paths
    from modem.config import compose

    path = "runs/sweeps/s/bc_weight=2.5,task=mw-reach"
    (arg,) = quote_paths([f"checkpoint={path}"])
    assert compose("eval", [arg]).checkpoint == path
    assert quote_paths(["episodes=3", "checkpoint=runs/a"]) == ["episodes=3", "checkpoint=runs/a"]
    (arg,) = quote_paths(["resume=runs/it's=1"])
    assert compose("train", [arg]).resume == "runs/it's=1"


def test_unknown_setting_suggests_close_keys_and_points_to_help(capsys):
    assert main(["train", "eval_episode=3"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and len(err) < 200  # one line, not the list of all ~100 keys
    assert "unknown setting 'eval_episode'" in err and "Did you mean: eval_episodes" in err
    assert "`modem train --help` lists every setting" in err
    assert main(["train", "frobnicate=2"]) == 2  # nothing close: the pointer alone
    err = capsys.readouterr().err
    assert "Did you mean" not in err and "modem train --help" in err and len(err) < 200
    assert main(["demos", "collect", "sources=human"]) == 2
    err = capsys.readouterr().err
    assert "Did you mean: source?" in err and "`modem demos collect --help`" in err


def test_train_help_lists_every_key_with_its_default_and_doc(capsys):
    from modem.config import setting_fields
    from modem.config.train import TrainConfig

    assert main(["train", "--help"]) == 0
    out = capsys.readouterr().out
    assert out.startswith("usage: modem train [k=v ..]")
    for key in setting_fields(TrainConfig):  # settings groups too: dapg.<key>, ferm.<key>
        assert f"\n  {key}=" in out, key
    assert "\n  steps=100000                  interaction steps, seeding included\n" in out
    assert "\n  video_format=mp4              mp4 (H.264, plays in browsers) | gif\n" in out
    assert "\n  reward=null\n" in out and "\n  copy_target_after_bc=true " in out
    assert "\n  # demonstrations\n" in out  # the schema's section comments, in source order
    assert max(len(line) for line in out.splitlines()) <= 100


@pytest.mark.parametrize(
    ("argv", "usage", "keys", "not_keys"),
    [
        (["eval", "-h"], "usage: modem eval checkpoint=PATH", ["episodes=30", "video=false"], []),
        (["demos", "collect", "--help"], "usage: modem demos collect task=T",
         ["n=5  ", "source=null", "max_attempts=null"], []),
        (["demos", "check", "x.hdf5", "--help"], "usage: modem demos check PATH",
         ["allow_failed=false"], ["path="]),
        (["envs", "show", "--help"], "usage: modem envs show TASK", ["camera=null"], ["task="]),
        (["diagnose", "--help"], "usage: modem diagnose", ["states=512"], []),
        (["report", "-h"], "usage: modem report RUN_DIR", ["out=runs/report"], ["paths="]),
        (["sweep", "--help"], "usage: modem sweep k=a,b", ["task=mw-assembly", "jobs=N"],
         ["run_dir=", "resume="]),
        (["help", "train"], "usage: modem train", ["seed=1"], []),
        (["demos", "--help"], "usage: modem demos convert PATH", ["modem demos <collect"], []),
    ],
)  # fmt: skip
def test_help_after_a_command_prints_its_usage_and_keys(argv, usage, keys, not_keys, capsys):
    assert main(argv) == 0
    out = capsys.readouterr().out
    assert usage in out
    for key in keys:
        assert key in out, key
    for key in not_keys:  # positional arguments are in the usage line, not listed as keys
        assert f"\n  {key}" not in out, key


def test_help_through_the_console_entry_point():
    exe = os.path.join(os.path.dirname(sys.executable), "modem")
    proc = subprocess.run([exe, "demos", "collect", "--help"], capture_output=True, text=True)
    assert proc.returncode == 0 and proc.stderr == ""
    assert "not a key=value setting" not in proc.stdout and "image_size=224" in proc.stdout
