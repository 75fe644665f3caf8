"""Headless backend choice, in fresh interpreters (the choice happens before `import mujoco`)."""

from __future__ import annotations

import os
import subprocess
import sys

from modem.envs.rendering import backend_help, resolve_quality

SNIPPET = """
import os, modem.envs
from modem.envs import make_env
env = make_env("walker-run", image_size=16)
env.reset()
print("BACKEND", os.environ.get("MUJOCO_GL"))
"""


def run_python(code: str, **env_overrides: str) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if k not in ("MUJOCO_GL", "PYOPENGL_PLATFORM")}
    env.update(env_overrides)
    return subprocess.run(
        [sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120
    )


def test_a_backend_is_chosen_by_itself():
    proc = run_python(SNIPPET)
    assert proc.returncode == 0, proc.stderr
    assert "BACKEND egl" in proc.stdout or "BACKEND osmesa" in proc.stdout


def test_osmesa_works_when_asked_for():
    proc = run_python(SNIPPET, MUJOCO_GL="osmesa", PYOPENGL_PLATFORM="osmesa")
    assert proc.returncode == 0, proc.stderr
    assert "BACKEND osmesa" in proc.stdout


def test_a_broken_backend_gives_one_clear_message():
    # mujoco imported first, with MUJOCO_GL unset and no display: no backend can work
    code = (
        "import sys, mujoco\nfrom modem.cli import main\n"
        "sys.exit(main(['envs', 'show', 'walker-run', 'image_size=16']))"
    )
    proc = run_python(code, DISPLAY="")
    assert proc.returncode == 2
    assert "could not render" in proc.stderr and "libegl1" in proc.stderr
    assert "imported before" in proc.stderr
    assert "Traceback" not in proc.stderr


def test_help_text_names_the_packages():
    text = backend_help("boom")
    assert "libegl1 libegl-mesa0 libgl1-mesa-dri" in text and "libosmesa6" in text
    assert "boom" in text


def test_auto_quality():
    assert resolve_quality("auto", 224) == "reference"
    assert resolve_quality("auto", 64) == "fast"
    assert resolve_quality("fast", 224) == "fast"
