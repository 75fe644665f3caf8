"""The ``modem`` command: ``modem envs [show TASK | smoke] [key=value ...]``.

User mistakes (unknown task, bad value, missing package) print one message and exit with
status 2, without a traceback. Later issues add ``train``, ``eval``, ``demos``, ``report``.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

from modem.errors import ModemUserError

USAGE = """usage: modem <command> [args] [key=value ...]

commands:
  envs                     list tasks by suite (* = a task of the paper)
  envs show TASK [k=v ..]  save a frame and print the observation/action spec
                           keys: obs image_size frame_stack action_repeat seed camera
                                 episode_length render_quality out
  envs smoke [k=v ..]      build, reset and step one task per suite; print frames/s
                           keys: tasks image_size steps seed render_quality out

examples:
  modem envs show mw-assembly image_size=64 out=frame.png
  modem envs smoke image_size=64 steps=50
"""


def _save_png(path: Path, frame) -> None:
    import imageio.v3 as iio

    path.parent.mkdir(parents=True, exist_ok=True)
    iio.imwrite(path, frame)


def cmd_envs_list() -> int:
    from modem.envs import PAPER_TASKS, list_tasks

    paper = {t for tasks in PAPER_TASKS.values() for t in tasks}
    for suite, tasks in list_tasks().items():
        if isinstance(tasks, str):
            print(f"{suite}: not installed - {tasks}")
            continue
        print(f"{suite} ({len(tasks)} tasks)")
        names = [f"{'*' if t in paper else ' '}{t}" for t in tasks]
        width = max(len(n) for n in names) + 2
        per_line = max(1, 96 // width)
        for i in range(0, len(names), per_line):
            print("  " + "".join(n.ljust(width) for n in names[i : i + per_line]).rstrip())
    print("gym: your own env as gym:<registered Gymnasium id> (see docs/environments.md)")
    return 0


def _env_kwargs(cfg) -> dict:
    return dict(
        obs=cfg.obs,
        image_size=cfg.image_size,
        frame_stack=cfg.frame_stack,
        action_repeat=cfg.action_repeat,
        seed=cfg.seed,
        camera=cfg.camera,
        episode_length=cfg.episode_length,
        render_quality=cfg.render_quality,
    )


def cmd_envs_show(args: list[str]) -> int:
    if not args or "=" in args[0]:
        raise ModemUserError("usage: modem envs show TASK [key=value ...] (e.g. mw-assembly)")
    from modem.config import compose

    cfg = compose("envs_show", [f"task={args[0]}", *args[1:]])
    import os

    from modem.envs import make_env

    env = make_env(cfg.task, **_env_kwargs(cfg))
    spec = env.task_spec
    obs, _ = env.reset()
    print(f"task            {spec.task} ({spec.suite})")
    for key, space in env.observation_space.spaces.items():
        print(f"observation     {key}: {space.dtype} {tuple(space.shape)}")
    print(f"action          float32 {tuple(env.action_space.shape)} in [-1, 1]")
    print(
        f"episode length  {spec.episode_length} interaction steps = "
        f"{spec.env_steps_per_episode} simulator steps (action repeat {spec.action_repeat})"
    )
    reward = {"sparse": "sparse: success - 1 per step", "dense": "dense: suite reward, summed"}
    print(f"reward          {reward[spec.reward_type]}")
    if spec.has_rgb:
        out = Path(cfg.out or f"runs/frames/{spec.task}-{spec.image_size}px.png")
        _save_png(out, obs["rgb"][-3:].transpose(1, 2, 0))
        print(f"camera          {spec.camera}")
        print(f"render          MUJOCO_GL={os.environ.get('MUJOCO_GL', '?')}")
        print(f"frame saved to  {out}")
    env.close()
    return 0


def cmd_envs_smoke(args: list[str]) -> int:
    import numpy as np
    from tqdm import tqdm

    from modem.config import compose
    from modem.envs import make_env

    cfg = compose("envs_smoke", args)
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    results, strip = [], []
    for task in cfg.tasks:
        start = time.perf_counter()
        env = make_env(
            task, image_size=cfg.image_size, seed=cfg.seed, render_quality=cfg.render_quality
        )
        build_s = time.perf_counter() - start
        obs, _ = env.reset()
        rng = np.random.default_rng(cfg.seed)
        ret, success = 0.0, False
        start = time.perf_counter()
        for _ in tqdm(range(cfg.steps), desc=task, unit="step", leave=False):
            action = rng.uniform(-1, 1, env.action_space.shape).astype(np.float32)
            obs, reward, terminated, truncated, info = env.step(action)
            ret += reward
            success = info["success"]
            if terminated or truncated:
                obs, _ = env.reset()
        elapsed = time.perf_counter() - start
        strip.append(obs["rgb"][-3:].transpose(1, 2, 0))
        spec = env.task_spec
        results.append(
            dict(
                task=task,
                state_dim=spec.state_dim,
                action_dim=spec.action_dim,
                episode_length=spec.episode_length,
                reward=spec.reward_type,
                build_s=round(build_s, 2),
                steps_per_s=round(cfg.steps / elapsed, 1),
                return_=round(ret, 2),
                success=bool(success),
            )
        )
        env.close()
        print(
            f"{task:<16} state {spec.state_dim:>3}  action {spec.action_dim:>2}  "
            f"episode {spec.episode_length:>3}  {spec.reward_type:<6}  "
            f"{cfg.steps / elapsed:6.1f} steps/s ({cfg.image_size}px, "
            f"{spec.action_repeat}x repeat)  return {ret:8.2f}"
        )
    _save_png(out / "frames.png", np.concatenate(strip, axis=1))
    (out / "results.json").write_text(json.dumps(results, indent=2))
    print(f"frames: {out / 'frames.png'}  results: {out / 'results.json'}")
    return 0


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if not argv or argv[0] in ("-h", "--help", "help"):
        print(USAGE)
        return 0
    command, rest = argv[0], argv[1:]
    try:
        if command == "envs":
            if not rest or rest[0] == "list":
                return cmd_envs_list()
            if rest[0] == "show":
                return cmd_envs_show(rest[1:])
            if rest[0] == "smoke":
                return cmd_envs_smoke(rest[1:])
            raise ModemUserError(f"unknown envs command {rest[0]!r}; use list, show or smoke.")
        raise ModemUserError(f"unknown command {command!r}. Run `modem --help`.")
    except ModemUserError as exc:
        print(f"modem: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("modem: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
