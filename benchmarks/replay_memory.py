"""Replay memory and sampling time for a whole run's worth of frames.

    python benchmarks/replay_memory.py                       # 100K steps at 64 and 224 px
    python benchmarks/replay_memory.py --steps 20000 --sizes 64 --in-ram

Fills an ``EpisodeBuffer`` with ``--steps`` interaction steps of Meta-World-shaped episodes
(100 steps, random uint8 frames, 8-dim proprio, 4-dim actions), frames in a disk-backed memmap in
``--dir`` (as the trainer does) unless ``--in-ram``, then times sampling a batch of 256
sub-trajectories (H=5, 2 stacked frames) into tensors. Reports the process's peak resident
memory split into anonymous memory (heap: what must fit in RAM) and file-backed pages (memmap
pages the kernel can write back and drop under pressure), the size of the frame file, fill time
and the median sampling time. Prints a table and writes JSON.
"""

from __future__ import annotations

import argparse
import json
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from modem.agent.buffer import BufferSpec, EpisodeBuffer

T, A, Q = 100, 4, 8


def rss_kb() -> dict[str, int]:
    """Current RssAnon / RssFile and the peak VmHWM of this process, in kB (Linux)."""
    fields = {}
    for line in Path("/proc/self/status").read_text().splitlines():
        key, _, value = line.partition(":")
        if key in ("RssAnon", "RssFile", "VmHWM"):
            fields[key] = int(value.split()[0])
    return fields


def bench(size: int, steps: int, folder: Path | None, repeats: int) -> dict:
    path = None if folder is None else str(folder / f"frames-{size}.npy")
    spec = BufferSpec(capacity=steps, episode_length=T, action_dim=A, state_dim=Q,
                      image_size=size, horizon=5, frames_path=path)  # fmt: skip
    buf = EpisodeBuffer(spec)
    rng = np.random.default_rng(0)
    episode_frames = rng.integers(0, 256, (T + 1, 3, size, size), dtype=np.uint8)
    peak = {"RssAnon": 0, "RssFile": 0}
    start = time.perf_counter()
    for e in range(buf.max_episodes):
        episode_frames[e % (T + 1)] ^= 0xFF  # not the same bytes every episode
        buf.add_episode(episode_frames, rng.standard_normal((T + 1, Q), dtype=np.float32),
                        rng.uniform(-1, 1, (T, A)).astype(np.float32),
                        -np.ones(T, dtype=np.float32))  # fmt: skip
        if e % 50 == 0:
            now = rss_kb()
            peak = {k: max(peak[k], now[k]) for k in peak}
    buf.flush()
    fill_s = time.perf_counter() - start
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        idx, w = buf.sample_indices(256, rng)
        batch = buf.gather(idx, w, torch.device("cpu"))
        times.append(time.perf_counter() - t0)
        now = rss_kb()
        peak = {k: max(peak[k], now[k]) for k in peak}
    assert batch.rgb is not None and batch.rgb.dtype == torch.uint8
    return {
        "image_size": size,
        "steps": len(buf),
        "frames_on": "disk (memmap)" if path else "RAM",
        "frame_file_gb": round(Path(path).stat().st_size / 1e9, 2) if path else 0.0,
        "fill_s": round(fill_s, 1),
        "sample_ms": round(1000 * statistics.median(times), 1),
        "peak_anon_gb": round(peak["RssAnon"] / 1e6, 2),
        "peak_file_backed_gb": round(peak["RssFile"] / 1e6, 2),
        "vm_hwm_gb": round(rss_kb()["VmHWM"] / 1e6, 2),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--steps", type=int, default=100_000)
    parser.add_argument("--sizes", type=int, nargs="+", default=[64, 224])
    parser.add_argument("--repeats", type=int, default=20)
    parser.add_argument("--dir", default=None, help="folder for the memmap (default: a tmp dir)")
    parser.add_argument("--in-ram", action="store_true", help="frames in RAM, not a memmap")
    parser.add_argument("--out", default="runs/benchmarks/replay_memory.json")
    args = parser.parse_args()
    rows = []
    with tempfile.TemporaryDirectory(dir=args.dir) as tmp:
        for size in args.sizes:
            row = bench(size, args.steps, None if args.in_ram else Path(tmp), args.repeats)
            rows.append(row)
            print(json.dumps(row), flush=True)
            (Path(tmp) / f"frames-{size}.npy").unlink(missing_ok=True)
    print()
    print("| px | steps | frames | frame file GB | fill s | sample ms | peak anon GB | "
          "peak file-backed GB |")  # fmt: skip
    print("|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['image_size']} | {r['steps']} | {r['frames_on']} | {r['frame_file_gb']} | "
              f"{r['fill_s']} | {r['sample_ms']} | {r['peak_anon_gb']} | "
              f"{r['peak_file_backed_gb']} |")  # fmt: skip
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(rows, indent=2))


if __name__ == "__main__":
    main()
