"""What the scripts that read finished runs' logs share (controller_episodes.py,
handover_replay.py, value_trace.py): their command line and the run directories it names."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from modem.report import run_dirs


def log_parser(doc: str, *, window: int, window_help: str) -> argparse.ArgumentParser:
    """A parser with the run directories (positional) and ``--window``; ``doc``'s first line
    describes the script."""
    parser = argparse.ArgumentParser(description=doc.splitlines()[0])
    parser.add_argument("runs", nargs="+", type=Path, help="run directories or folders of them")
    parser.add_argument("--window", type=int, default=window, help=window_help)
    return parser


def found_runs(paths: list[Path]) -> list[Path]:
    """Every run directory at or under ``paths``; when there is none, says so on stderr (the
    caller then exits with 2)."""
    found = [d for p in paths for d in run_dirs(p)]
    if not found:
        print(f"no run directory (config.yaml and eval.csv) under {paths}", file=sys.stderr)
    return found


def windowed_runs(doc: str, argv: list[str] | None) -> tuple[argparse.Namespace, list[Path]]:
    """The command line of a probe that tables runs by windows of interaction steps (default
    4000; < 1 is refused), and the run directories it names (none: said on stderr)."""
    parser = log_parser(doc, window=4000, window_help="interaction steps per row")
    args = parser.parse_args(argv)
    if args.window < 1:
        parser.error(f"--window {args.window}: use a number of steps >= 1")
    return args, found_runs(args.runs)
