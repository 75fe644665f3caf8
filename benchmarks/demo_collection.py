"""Collect demo sets with the default (or given) sources and report, per task: source success
rate, collection time, episode returns and size on disk at each image size.

    MODEM_DATA=/path/to/data python benchmarks/demo_collection.py --sizes 224 64
    python benchmarks/demo_collection.py --tasks walker-run --sizes 224 --n 5

Writes the sets to --out (default runs/demos/<task>/<source>-<size>px.hdf5), a Markdown table to
stdout and JSON next to the sets. Sizes listed in --resize-only are not collected again but
written by resizing the first size's frames on load (for slow sources such as mpc).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from modem.demos.format import load_demos, save_demos
from modem.demos.sources import collect, default_source
from modem.envs import PAPER_METAWORLD_TASKS


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--tasks", nargs="+", default=list(PAPER_METAWORLD_TASKS))
    parser.add_argument("--source", default=None, help="default: the suite's default source")
    parser.add_argument("--sizes", nargs="+", type=int, default=[224, 64])
    parser.add_argument("--resize-only", nargs="*", type=int, default=[])
    parser.add_argument("--n", type=int, default=5)
    parser.add_argument("--out", default="runs/demos")
    parser.add_argument("--json", default=None)
    args = parser.parse_args()

    print("| task | source | source success | size | collect s | MB | first success | returns |")
    print("|---|---|---|---|---|---|---|---|")
    rows = []
    for task in args.tasks:
        source = args.source or default_source(task)
        first_path = None
        for size in args.sizes:
            path = Path(args.out) / task / f"{source}-{size}px.hdf5"
            start = time.perf_counter()
            if size in args.resize_only and first_path is not None:
                demos = load_demos(first_path, image_size=size)
            else:
                demos = collect(task, n=args.n, source=source, image_size=size)
            save_demos(demos, path)
            seconds = time.perf_counter() - start
            first_path = first_path or path
            row = {
                "task": task,
                "source": source,
                "size": size,
                "resized": size in args.resize_only,
                "success_rate": demos.info.get("success_rate"),
                "attempts": demos.info.get("attempts"),
                "seconds": round(seconds, 1),
                "mb": round(path.stat().st_size / 1e6, 2),
                "first_success": [ep.first_success for ep in demos.episodes],
                "returns": [round(ep.total_return, 1) for ep in demos.episodes],
            }
            rows.append(row)
            rate = row["success_rate"]
            rate_text = "-" if rate is None else f"{rate:.0%} of {row['attempts']}"
            label = f"{size} (resized)" if row["resized"] else str(size)
            print(
                f"| {task} | {source} | {rate_text} | {label}"
                f" | {row['seconds']:.0f} | {row['mb']:.1f} | {row['first_success']} "
                f"| {row['returns']} |",
                flush=True,
            )
    out = Path(args.json or Path(args.out) / f"collection-{int(time.time())}.json")
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(rows, indent=2))


if __name__ == "__main__":
    main()
