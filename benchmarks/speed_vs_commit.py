"""The default path's speed against an earlier commit, measured alternately in one run.

    python benchmarks/speed_vs_commit.py --baseline 15c1e28 --sizes 0 64 --rounds 2
    python benchmarks/speed_vs_commit.py --baseline c46641d --sizes 64 224 --batch 128 --threads 1

Checks ``--baseline`` out into a temporary git worktree, then runs ``agent_speed.py`` (fp32,
the paper's network and planner sizes) with that checkout's ``src`` and with this one's,
alternating ``--rounds`` times, and prints each round's update / BC / plan milliseconds and
the ratio this / baseline (1.00 = the same speed; below 1 = faster now). Absolute figures move
with the machine's load; the ratios of one run are what to quote.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def run_speed(
    src: Path, sizes: list[str], repeats: int, batch: int, out: Path, threads: int | None = None
) -> dict:
    env = {**os.environ, "PYTHONPATH": str(src)}
    cmd = [sys.executable, str(ROOT / "benchmarks" / "agent_speed.py"), "--sizes", *sizes,
           "--precision", "fp32", "--repeats", str(repeats), "--batch", str(batch),
           "--out", str(out)]  # fmt: skip
    if threads is not None:  # both sides alike: torch's threads and OpenMP's
        env["OMP_NUM_THREADS"] = str(threads)
        cmd += ["--threads", str(threads)]
    subprocess.run(cmd, env=env, check=True, stdout=subprocess.DEVNULL)
    return json.loads(out.read_text())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--baseline", required=True, help="a commit (e.g. the last release)")
    parser.add_argument("--sizes", nargs="+", default=["0", "64"])
    parser.add_argument("--rounds", type=int, default=2)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--batch", type=int, default=256)
    parser.add_argument("--threads", type=int, default=None,
                        help="torch / OpenMP threads of both sides (default: all)")  # fmt: skip
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        base = Path(tmp) / "baseline"
        subprocess.run(["git", "-C", str(ROOT), "worktree", "add", "--detach", str(base),
                        args.baseline], check=True, capture_output=True)  # fmt: skip
        try:
            results: dict[str, list[dict]] = {"baseline": [], "this": []}
            for _ in range(args.rounds):
                for name, src in (("baseline", base / "src"), ("this", ROOT / "src")):
                    out = Path(tmp) / f"{name}.json"
                    results[name].append(
                        run_speed(src, args.sizes, args.repeats, args.batch, out, args.threads)
                    )
        finally:
            subprocess.run(["git", "-C", str(ROOT), "worktree", "remove", "--force", str(base)],
                           check=False, capture_output=True)  # fmt: skip
    threads = "all" if args.threads is None else args.threads
    print(f"baseline {args.baseline} vs this checkout, {args.rounds} alternating rounds, "
          f"batch {args.batch}, {args.repeats} repeats, threads {threads}")  # fmt: skip
    print("| input | quantity | baseline ms (per round) | this ms (per round) | this / baseline |")
    print("|---|---|---|---|---|")
    for i, row in enumerate(results["this"][0]["rows"]):
        for key, label in (("update_ms", "update"), ("bc_ms", "BC iteration"),
                           ("plan_ms", "plan, 4 it")):  # fmt: skip

            def value(r, key=key, i=i):
                v = r["rows"][i][key]
                return v["4"] if isinstance(v, dict) else v

            b = [value(r) for r in results["baseline"]]
            t = [value(r) for r in results["this"]]
            ratio = statistics.median(t) / statistics.median(b)
            print(f"| {row['input']} | {label} | {' / '.join(f'{x:.0f}' for x in b)} | "
                  f"{' / '.join(f'{x:.0f}' for x in t)} | {ratio:.2f} |")  # fmt: skip


if __name__ == "__main__":
    main()
