"""The ``modem`` command: ``train``, ``eval``, ``diagnose``, ``sweep``, ``report``, ``envs``,
``demos`` (see ``modem --help``).

User mistakes (unknown task, bad value, missing package) print one message and exit with
status 2, without a traceback.
"""

from __future__ import annotations

import json
import os
import re
import signal
import sys
import time
from pathlib import Path

from modem.errors import ModemUserError, Preempted

USAGE = """usage: modem <command> [args] [key=value ...]

commands:
  train [k=v ..]           train MoDem (or algo=tdmpc|tdmpc-demos|bc|bc-frozen|dapg|ferm);
                           resume=RUN_DIR continues
                           e.g. task=mw-assembly seed=1 demos=5 steps=100000 image_size=224
                                preset=quick (CPU-sized) | quick-rgb (the same on 64 px) | paper
                                (default), obs=state, device=auto
  eval checkpoint=PATH [episodes=30] [video=true] [video_format=gif] [plan=false] [noise=0]
       [layouts=training first=N | layouts=validation] [controller=bc|planner]
                           evaluate a run's checkpoint: success and return with 95% CIs;
                           plan=false: the policy alone, without planning; noise: every
                           action plus clipped Gaussian noise of this std (as in training);
                           layouts=training: on the layouts of training episodes N, N+1, ..;
                           validation: handover_validation's layouts; controller=bc|planner:
                           the frozen BC policy or the planner of a run with the handover
  diagnose checkpoint=PATH [states=512] [episodes=2]
                           a MoDem / TD-MPC checkpoint on its demos: BC error, latent drift
                           since phase 1, planner statistics, Q of demo vs planned actions
  sweep k=a,b [k=v ..] [jobs=N] [name=NAME] [launcher=local|sequential|submitit-local|slurm]
                           one train run per combination (Hydra multirun) in runs/sweeps/NAME;
                           the same command again continues the sweep
  report RUN_DIR... [out=runs/report] [steps=[10000,50000,100000]] [archive=DIR]
         [x=interaction|train]
                           tables (per task, per suite IQM, 95% bootstrap CIs) and curves;
                           archive=DIR: also copy finished runs' logs (no checkpoints) there;
                           x: steps counted with validation episodes (default) or without
  envs                     list tasks by suite (* = a task of the paper)
  envs show TASK [k=v ..]  save a frame and print the observation/action spec
                           keys: obs image_size frame_stack action_repeat seed camera
                                 episode_length render_quality out
  envs smoke [k=v ..]      build, reset and step one task per suite; print frames/s
                           keys: tasks image_size steps seed render_quality out
  demos collect task=T [k=v ..]
                           collect n successful demonstrations into one .hdf5 file
                           keys: n source(scripted|human|expert|mpc) image_size seed
                                 max_attempts data_dir out
  demos show PATH [task=T] [out=sheet.png] [columns=8]
                           per-episode table and a contact sheet of the frames
  demos check PATH [task=T] [allow_failed=true]
                           validate demos against their task (exit 1 on problems);
                           PATH: a demo file, a LeRobot or reference demo folder or a Minari id
  demos convert PATH task=T out=FILE [kind=lerobot|reference|minari] [image_size=..]
                           convert a LeRobotDataset folder (v3.0, v2.1; camera=..), a
                           reference demo folder or a local Minari dataset
  demos export FILE format=lerobot out=DIR [fps=30]
                           write a demo file as a LeRobotDataset v3.0 folder

examples:
  modem envs show mw-assembly image_size=64 out=frame.png
  modem envs smoke image_size=64 steps=50
  modem demos collect task=mw-assembly n=5 image_size=224
  modem demos convert path/to/lerobot-dataset task=mw-assembly out=assembly.hdf5
  MODEM_DATA=/path/to/data modem demos collect task=adroit-door source=human
"""


HELP_FLAGS = ("-h", "--help")

# `modem <command> --help`: the config whose keys a command takes, and the keys it takes as
# positional arguments instead (named in its usage, not listed again); None = no settings
COMMAND_SETTINGS: dict[tuple[str, ...], tuple[str, tuple[str, ...]] | None] = {
    ("train",): ("train", ()),
    ("eval",): ("eval", ()),
    ("diagnose",): ("diagnose", ()),
    ("sweep",): ("train", ("run_dir", "resume")),
    ("report",): ("report", ("paths",)),
    ("envs",): None,
    ("envs", "list"): None,
    ("envs", "show"): ("envs_show", ("task",)),
    ("envs", "smoke"): ("envs_smoke", ()),
    ("demos",): None,
    ("demos", "collect"): ("demos_collect", ()),
    ("demos", "show"): ("demos_show", ("path",)),
    ("demos", "check"): ("demos_check", ("path",)),
    ("demos", "convert"): ("demos_convert", ("path",)),
    ("demos", "export"): ("demos_export", ("path",)),
}
SETTINGS_INTRO = {
    "train": "settings (key=default; null = the default for this suite / algo;\n"
    "docs/training.md explains presets, phases and remedies):",
    "sweep": "sweep options: jobs=N (runs at a time), name=NAME (runs/sweeps/NAME),\n"
    "  launcher=local|sequential|submitit-local|slurm, root=runs/sweeps; hydra.* settings go\n"
    "  to Hydra (docs/training.md: SLURM)\n\n"
    "settings of every run (key=a,b sweeps over values; key=default):",
}


def _usage_blocks(words: tuple[str, ...]) -> list[str]:
    """The entries of USAGE's command list whose command starts with ``words``."""
    listing = USAGE.split("commands:\n", 1)[1].split("\nexamples:", 1)[0]
    blocks: list[list[str]] = []
    for line in listing.splitlines():
        if line.startswith("  ") and not line.startswith("   "):
            blocks.append([line])
        elif blocks and line.strip():
            blocks[-1].append(line)
    out = []
    for first, *more in blocks:
        if tuple(first.split()[: len(words)]) != words:
            continue
        command, *what = re.split(r"\s{2,}", first.strip(), maxsplit=1)
        indent = min((len(m) - len(m.lstrip()) for m in more), default=0)
        body = [*what, *(m[indent:] for m in more)]
        out.append("\n".join([f"usage: modem {command}", *(f"  {line}" for line in body)]))
    return out


def command_help(words: tuple[str, ...]) -> str:
    """``modem <words> --help``: the command's usage, then every key it takes with its default
    and its documentation (the comments of its config schema)."""
    from modem.config import settings_help

    name = " ".join(words)
    parts = _usage_blocks(words)
    settings = COMMAND_SETTINGS[words]
    if settings is None:
        subcommands = [w[1] for w in COMMAND_SETTINGS if len(w) == 2 and w[0] == words[0]]
        if len(words) == 1 and subcommands:
            parts.append(f"`modem {name} <{'|'.join(subcommands)}> --help` lists its settings")
    else:
        config, positional = settings
        intro = SETTINGS_INTRO.get(name) or SETTINGS_INTRO.get(config)
        parts.append(intro or "settings (key=default):")
        parts[-1] += "\n" + settings_help(config, hide=positional)
    return "\n\n".join(parts)


def _help_words(command: str, rest: list[str]) -> tuple[str, ...] | None:
    """The command words of ``modem <command> <rest>`` for its help, or None if unknown."""
    if rest and (command, rest[0]) in COMMAND_SETTINGS:
        return (command, rest[0])
    return (command,) if (command,) in COMMAND_SETTINGS else None


def _print_help(text: str) -> int:
    try:
        print(text, flush=True)
    except BrokenPipeError:  # `modem train --help | head`: the reader has what it wanted
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
    return 0


def _progress(message: str) -> None:
    end = "\r" if sys.stderr.isatty() else "\n"
    print(f"  {message}\x1b[K" if end == "\r" else f"  {message}", end=end, file=sys.stderr)


def _positional(args: list[str], usage: str) -> tuple[str, list[str]]:
    if not args or "=" in args[0]:
        raise ModemUserError(f"usage: {usage}")
    return args[0], args[1:]


PATH_KEYS = ("checkpoint", "resume", "run_dir", "demo_dir", "data_dir", "out")


def quote_paths(args: list[str]) -> list[str]:
    """Path settings whose value holds characters of Hydra's override grammar (a sweep's run
    dir ``runs/sweeps/s/seed=1,task=mw-reach``) are passed to Hydra quoted, as a plain string."""
    out = []
    for item in args:
        key, sep, value = item.partition("=")
        special = any(c in value for c in "=,[]{}()'\" ")
        if sep and key in PATH_KEYS and special and not value.startswith(("'", '"')):
            value = "'" + value.replace("\\", "\\\\").replace("'", "\\'") + "'"
            item = f"{key}={value}"
        out.append(item)
    return out


def cmd_train(args: list[str]) -> int:
    from omegaconf import OmegaConf

    from modem.config import compose
    from modem.config.train import from_dict
    from modem.entry import train

    cfg = compose("train", quote_paths(args))
    values = OmegaConf.to_container(cfg, resolve=True)
    user_keys = frozenset(a.partition("=")[0] for a in args)
    train(from_dict(values), user_keys)
    return 0


def cmd_eval(args: list[str]) -> int:
    from modem.config import compose
    from modem.entry import evaluate_checkpoint

    cfg = compose("eval", quote_paths(args))
    if not cfg.checkpoint:
        raise ModemUserError(
            "usage: modem eval checkpoint=RUN_DIR_OR_FILE [episodes=30] [plan=false]"
        )
    result = evaluate_checkpoint(
        Path(cfg.checkpoint),
        cfg.episodes,
        cfg.video,
        plan=cfg.plan,
        video_format=cfg.video_format,
        num_envs=cfg.num_envs,
        noise=cfg.noise,
        layouts=cfg.layouts,
        first=cfg.first,
        controller=cfg.controller,
    )
    if "video" in result:
        print(f"video: {result['video']}")
    return 0


def cmd_diagnose(args: list[str]) -> int:
    from modem.config import compose
    from modem.diagnose import diagnose

    cfg = compose("diagnose", quote_paths(args))
    if not cfg.checkpoint:
        raise ModemUserError(
            "usage: modem diagnose checkpoint=RUN_DIR_OR_FILE [states=512] [episodes=2]"
        )
    diagnose(Path(cfg.checkpoint), states=cfg.states, episodes=cfg.episodes)
    return 0


def cmd_sweep(args: list[str]) -> int:
    from modem.sweep import run_sweep

    run_sweep(args)
    return 0


def cmd_report(args: list[str]) -> int:
    from modem.config import compose
    from modem.report import archive_runs, write_report

    # a path may hold "=" (sweep run dirs are named key=value,...): existing paths are paths
    paths = [a for a in args if "=" not in a or Path(a).exists()]
    if not paths:
        raise ModemUserError("usage: modem report RUN_DIR... [out=DIR] [steps=[1000,5000]]")
    cfg = compose("report", [a for a in args if a not in paths])
    out = Path(cfg.out)
    print(write_report(paths, out, list(cfg.steps) if cfg.steps else None, cfg.x))
    print(f"report: {out / 'report.md'}")
    if cfg.archive:
        archived, unfinished = archive_runs(paths, Path(cfg.archive))
        print(f"archive: {len(archived)} finished runs' results into {cfg.archive}")
        for run_dir in unfinished:
            print(f"  not archived (unfinished): {run_dir}")
    return 0


def cmd_demos_collect(args: list[str]) -> int:
    from modem.config import compose
    from modem.demos.partial import collect_resumable
    from modem.demos.show import episode_table
    from modem.demos.sources import default_source

    cfg = compose("demos_collect", args)
    source = cfg.source or default_source(cfg.task)
    size = cfg.image_size or None
    name = f"{source}-{size}px" if size else f"{source}-state"
    out = Path(cfg.out or f"runs/demos/{cfg.task}/{name}.hdf5")
    start = time.perf_counter()
    demos = collect_resumable(
        cfg.task,
        out,
        n=cfg.n,
        source=source,
        image_size=size,
        seed=cfg.seed,
        data=cfg.data_dir,
        max_attempts=cfg.max_attempts,
        progress=_progress,
        log=lambda line: print(line, file=sys.stderr),
    )
    if sys.stderr.isatty():
        print(file=sys.stderr)
    print(episode_table(demos))
    rate = demos.info.get("success_rate")
    rate_text = f", source success rate {rate:.0%}" if rate is not None else ""
    print(
        f"saved {out} ({out.stat().st_size / 1e6:.1f} MB) in "
        f"{time.perf_counter() - start:.0f} s{rate_text}"
    )
    return 0


def cmd_demos_show(args: list[str]) -> int:
    from modem.config import compose
    from modem.demos.inputs import read_any
    from modem.demos.show import contact_sheet, default_sheet_path, episode_table

    path, rest = _positional(args, "modem demos show PATH [task=T] [out=sheet.png]")
    cfg = compose("demos_show", [f"path={path}", *rest])
    demos = read_any(cfg.path, cfg.task, verb="show", camera=cfg.camera)
    print(episode_table(demos))
    sheet = contact_sheet(demos, cfg.out or default_sheet_path(cfg.path), cfg.columns)
    print(f"contact sheet: {sheet}" if sheet else "no frames in this set (state-only)")
    return 0


def cmd_demos_check(args: list[str]) -> int:
    from modem.config import compose
    from modem.demos.check import check_file

    path, rest = _positional(args, "modem demos check PATH [task=T] [allow_failed=true]")
    cfg = compose("demos_check", [f"path={path}", *rest])
    problems = check_file(
        cfg.path, cfg.task, require_success=not cfg.allow_failed, camera=cfg.camera
    )
    for problem in problems:
        print(f"modem: check failed: {problem}", file=sys.stderr)
    if problems:
        return 1
    print(f"{cfg.path}: ok")
    return 0


def cmd_demos_convert(args: list[str]) -> int:
    from modem.config import compose
    from modem.demos.format import save_demos
    from modem.demos.inputs import input_kind
    from modem.demos.readers import read_minari, read_reference_folder
    from modem.demos.show import episode_table

    path, rest = _positional(args, "modem demos convert PATH task=T out=FILE")
    cfg = compose("demos_convert", [f"path={path}", *rest])
    if not cfg.task or not cfg.out:
        raise ModemUserError("demos convert needs task=T and out=FILE")
    kind = cfg.kind
    if kind == "auto":
        kind = input_kind(cfg.path)
        if kind == "file":
            raise ModemUserError(
                f"{cfg.path} is not a folder or a Minari dataset id; convert reads LeRobot and "
                "reference folders and Minari datasets (a demo file in our format needs no "
                "conversion)"
            )
    if kind == "lerobot":
        from modem.demos.lerobot import read_lerobot

        demos = read_lerobot(
            cfg.path,
            cfg.task,
            camera=cfg.camera,
            image_size=cfg.image_size or None,
            action_repeat=cfg.action_repeat,
        )
    elif kind == "reference":
        demos = read_reference_folder(cfg.path, cfg.task, action_repeat=cfg.action_repeat)
    elif kind == "minari":
        demos = read_minari(
            cfg.path,
            cfg.task,
            image_size=cfg.image_size or None,
            dataset_action_repeat=cfg.dataset_action_repeat,
            action_repeat=cfg.action_repeat,
        )
    else:
        raise ModemUserError(
            f"kind={kind!r} is not allowed; use auto, lerobot, reference or minari"
        )
    out = save_demos(demos, cfg.out)
    print(episode_table(demos))
    print(f"saved {out}")
    return 0


def cmd_demos_export(args: list[str]) -> int:
    from modem.config import compose
    from modem.demos.format import load_demos

    path, rest = _positional(args, "modem demos export FILE format=lerobot out=DIR")
    cfg = compose("demos_export", [f"path={path}", *rest])
    if cfg.format != "lerobot":
        raise ModemUserError(f"format={cfg.format!r} is not known; use format=lerobot")
    if not cfg.out:
        raise ModemUserError("demos export needs out=DIR (a new folder)")
    from modem.demos.lerobot_export import export_lerobot

    demos = load_demos(cfg.path)
    out = export_lerobot(demos, cfg.out, fps=cfg.fps)
    frames = sum(len(ep) + 1 for ep in demos.episodes)
    print(f"saved {out}: LeRobotDataset v3.0, {len(demos.episodes)} episodes, {frames} frames")
    return 0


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


def cmd_envs_show(args: list[str]) -> int:
    if not args or "=" in args[0]:
        raise ModemUserError("usage: modem envs show TASK [key=value ...] (e.g. mw-assembly)")
    from modem.config import compose

    cfg = compose("envs_show", [f"task={args[0]}", *args[1:]])
    import os

    from modem.envs import env_kwargs, make_env

    env = make_env(
        cfg.task, **env_kwargs(cfg, camera=cfg.camera, episode_length=cfg.episode_length)
    )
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
    from modem.progress import is_terminal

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
        quiet = not is_terminal(sys.stderr)  # no carriage-return bar in a log file
        for _ in tqdm(range(cfg.steps), desc=task, unit="step", leave=False, disable=quiet):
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
    if hasattr(signal, "SIGXFSZ"):  # a file-size limit (ulimit -f) fails a write, as a full
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # disk does, instead of killing us
    if argv and argv[0] == "help" and len(argv) > 1:  # modem help train = modem train --help
        argv = [*argv[1:], "--help"]
    if not argv or argv[0] in ("-h", "--help", "help"):
        return _print_help(USAGE)
    command, rest = argv[0], argv[1:]
    words = _help_words(command, rest)
    if words is not None and any(a in HELP_FLAGS for a in rest):
        return _print_help(command_help(words))
    try:
        if command == "envs":
            if not rest or rest[0] == "list":
                return cmd_envs_list()
            if rest[0] == "show":
                return cmd_envs_show(rest[1:])
            if rest[0] == "smoke":
                return cmd_envs_smoke(rest[1:])
            raise ModemUserError(f"unknown envs command {rest[0]!r}; use list, show or smoke.")
        if command == "train":
            return cmd_train(rest)
        if command == "eval":
            return cmd_eval(rest)
        if command == "diagnose":
            return cmd_diagnose(rest)
        if command == "report":
            return cmd_report(rest)
        if command == "sweep":
            return cmd_sweep(rest)
        if command == "demos":
            commands = {
                "collect": cmd_demos_collect,
                "show": cmd_demos_show,
                "check": cmd_demos_check,
                "convert": cmd_demos_convert,
                "export": cmd_demos_export,
            }
            if not rest or rest[0] not in commands:
                given = repr(rest[0]) if rest else "nothing"
                raise ModemUserError(
                    f"demos needs one of {', '.join(commands)} (got {given}); see modem --help"
                )
            return commands[rest[0]](rest[1:])
        raise ModemUserError(f"unknown command {command!r}. Run `modem --help`.")
    except ModemUserError as exc:
        print(f"modem: error: {exc}", file=sys.stderr)
        return 2
    except Preempted as stop:  # checkpointed: a cluster's requeue (or you) resumes it
        print(f"modem: {stop}", file=sys.stderr)
        return 128 + stop.signum
    except KeyboardInterrupt:
        print("modem: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
