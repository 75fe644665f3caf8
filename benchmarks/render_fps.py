"""Rendered frames/s of one task at one size, and which OpenGL renderer drew them.

    MUJOCO_GL=egl python benchmarks/render_fps.py --task mw-assembly --size 224 --frames 50

Prints one line of JSON: ``MUJOCO_GL``, the GL renderer and vendor strings (an NVIDIA GPU's
name, or Mesa's ``llvmpipe`` for the CPU's software rasteriser), the render quality and the
median frames/s over 3 blocks of ``--frames`` renders of the reset state (simulation excluded),
and writes it to ``--out`` when given. ``benchmarks/gpu_check.sh`` runs it once with the GPU's
EGL and once with Mesa's (the CPU's); ``benchmarks/env_fps.py`` is the table over tasks.
"""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path

from env_fps import frames_per_s  # the median of 3 blocks of renders, as env_fps measures
from modem.envs import make_env


def gl_strings() -> dict[str, str]:
    """GL_RENDERER and GL_VENDOR of the current context (MuJoCo's, after a render)."""
    try:
        from OpenGL import GL

        return {name.lower(): GL.glGetString(getattr(GL, f"GL_{name}")).decode()
                for name in ("RENDERER", "VENDOR")}  # fmt: skip
    except Exception as exc:  # no current context, or PyOpenGL without this platform
        return {"renderer": f"unknown ({type(exc).__name__})", "vendor": "unknown"}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--task", default="mw-assembly")
    parser.add_argument("--size", type=int, default=224)
    parser.add_argument("--quality", default="auto", help="render_quality: auto|fast|reference")
    parser.add_argument("--frames", type=int, default=50, help="renders per timing block")
    parser.add_argument("--label", default="", help="a name for this row (e.g. gpu-egl)")
    parser.add_argument("--out", default=None)
    args = parser.parse_args()
    env = make_env(args.task, image_size=args.size, render_quality=args.quality)
    env.reset(seed=0)
    env.core.render()  # the context exists (and is current) from here on
    row = {"label": args.label, "task": args.task, "size": args.size, "quality": args.quality,
           "mujoco_gl": os.environ.get("MUJOCO_GL"), **gl_strings(),
           "frames_per_s": round(frames_per_s(env, args.frames), 1)}  # fmt: skip
    env.close()
    print(json.dumps(row), flush=True)
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(json.dumps(row, indent=2))


if __name__ == "__main__":
    main()
