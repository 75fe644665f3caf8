"""Agent speed: world-model update, BC iteration and planning time, paper-size networks.

    python benchmarks/agent_speed.py                    # state, 64, 84 and 224 px, batch 256
    python benchmarks/agent_speed.py --sizes 0 64 --repeats 5 --device cpu
    python benchmarks/agent_speed.py --sizes 64 --batch 32 --precision fp32 --frozen resnet18

Per input size: median milliseconds (after one warm-up) of (a) sampling a batch of 256
sub-trajectories (H=5) from a prioritised buffer holding 20 episodes of 100 steps, (b) one
world-model + policy update on it, (c) one BC iteration (sampling (o_0, a_0) + step); and
planning time per action at 4/6/8 MPPI iterations (512 samples, 64 elites). Peak RSS of the
process is printed at the end. Size 0 means state input (Meta-World's 39-dim state). Prints a
table, writes JSON.

``--frozen resnet18|resnet34|resnet50|tiny``: image inputs use a frozen ResNet of random weights
(``encoder=frozen:<path>``; images are resized to 224 px for it) instead of the conv encoder, and
the update is timed twice more: as it is (the ResNet runs once on the batch and its features
serve model, target and BC model) and with every network running its own copy of the ResNet
(the update before issue 12); their ratio is printed. ``tiny`` is the tests' ResNet (one basic
block per stage, width 8).
"""

from __future__ import annotations

import argparse
import json
import resource
import statistics
import time
from pathlib import Path
from unittest import mock

import numpy as np
import torch

from modem.agent import agent as agent_module
from modem.agent.agent import AgentConfig, TDMPCAgent
from modem.agent.buffer import BufferSpec, EpisodeBuffer, sample_mixed
from modem.agent.planner import PlannerConfig
from modem.agent.pretrained import ARCHITECTURES, FrozenImageEncoder, ResNet

T, A = 100, 4


def timed(fn, repeats: int) -> float:
    def sync() -> None:  # GPU work is asynchronous: time it to completion
        if torch.cuda.is_available():
            torch.cuda.synchronize()

    fn()  # warm-up
    times = []
    for _ in range(repeats):
        sync()
        start = time.perf_counter()
        fn()
        sync()
        times.append(time.perf_counter() - start)
    return 1000 * statistics.median(times)


FROZEN_ARCHS = {**{k: (*v, 64) for k, v in ARCHITECTURES.items()}, "tiny": (False, (1,) * 4, 8)}


def unshared_update(agent: TDMPCAgent, batch) -> None:
    """The update as before issue 12: model, target (and BC model) each run their own ResNet."""
    with mock.patch.object(agent_module, "frozen_image_features", lambda model, batch: None):
        agent.update(batch)


def bench_size(
    size: int,
    batch: int,
    repeats: int,
    device: torch.device,
    precision: str = "fp32",
    frozen: str | None = None,
) -> dict:
    rng = np.random.default_rng(0)
    images = size > 0
    state_dim = 8 if images else 39
    spec = BufferSpec(capacity=20 * T, episode_length=T, action_dim=A, state_dim=state_dim,
                      image_size=size or None, horizon=5)  # fmt: skip
    buf = EpisodeBuffer(spec)
    for _ in range(20):
        frames = None
        if images:
            frames = rng.integers(0, 256, (T + 1, 3, size, size), dtype=np.uint8)
        buf.add_episode(frames, rng.standard_normal((T + 1, state_dim), dtype=np.float32),
                        rng.uniform(-1, 1, (T, A)).astype(np.float32),
                        rng.standard_normal(T).astype(np.float32))  # fmt: skip
    frozen = frozen if images else None
    encoder = FrozenImageEncoder(ResNet(*FROZEN_ARCHS[frozen]), 2) if frozen else None
    agent = TDMPCAgent(action_dim=A, image_channels=6 if images else None,
                       image_size=size or None, state_dim=state_dim, device=device,
                       config=AgentConfig(precision=precision), frozen=encoder)  # fmt: skip

    def sample(horizon=None):
        return sample_mixed(buf, None, batch, 0.0, rng, device, horizon)[0]

    obs = {"state": np.zeros(state_dim, np.float32)}
    if images:
        obs["rgb"] = np.zeros((6, size, size), np.uint8)
    row = {
        "input": (f"{size} px" if images else "state")
        + (f" frozen {frozen}" if frozen else "")
        + ("" if precision == "fp32" else " bf16"),
        "params": agent.model.parameter_count(),
        "sample_ms": timed(sample, repeats),
        "update_ms": timed(lambda: agent.update(sample()), repeats),
        "bc_ms": timed(lambda: agent.bc_update(sample(horizon=1)), repeats),
        "plan_ms": {},
    }
    if frozen:
        row["update_unshared_ms"] = timed(lambda: unshared_update(agent, sample()), repeats)
    for iterations in (4, 6, 8):
        agent.planner.cfg = PlannerConfig(iterations=iterations)
        row["plan_ms"][iterations] = timed(
            lambda: agent.act(obs, step=30_000, first=False, eval_mode=False), repeats
        )
    return row


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", nargs="+", type=int, default=[0, 64, 84, 224])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--batch", type=int, default=256)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--precision", nargs="+", default=["fp32", "bf16"])
    parser.add_argument("--frozen", choices=sorted(FROZEN_ARCHS), default=None)
    parser.add_argument("--out", default="runs/benchmarks/agent_speed.json")
    args = parser.parse_args()
    device = torch.device(args.device)
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, device {device}")
    print("| input | params | sample ms | update ms | BC iteration ms | plan ms (4/6/8 it) |")
    print("|---|---|---|---|---|---|")
    rows = []
    for size in args.sizes:
        for precision in args.precision:
            r = bench_size(size, args.batch, args.repeats, device, precision, args.frozen)
            rows.append(r)
            plans = " / ".join(f"{v:.0f}" for v in r["plan_ms"].values())
            print(
                f"| {r['input']} | {r['params']:,} | {r['sample_ms']:.0f} | {r['update_ms']:.0f} "
                f"| {r['bc_ms']:.0f} | {plans} |",
                flush=True,
            )
    for r in rows:
        if "update_unshared_ms" in r:
            print(
                f"{r['input']}: update {r['update_ms']:.0f} ms with shared frozen features, "
                f"{r['update_unshared_ms']:.0f} ms with one ResNet per network: "
                f"{r['update_unshared_ms'] / r['update_ms']:.2f}x faster"
            )
    peak_gb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1e6
    print(f"peak RSS {peak_gb:.2f} GB")
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    result = {"rows": rows, "peak_rss_gb": peak_gb, "batch": args.batch}
    out.write_text(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
