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
