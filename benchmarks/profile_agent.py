"""Where one planning call or one update spends its time: compute- or overhead-bound?

    python benchmarks/profile_agent.py                  # planning, state and 224 px, fp32
    python benchmarks/profile_agent.py --sizes 0 --threads 1
    python benchmarks/profile_agent.py --part update --sizes 224 --batch 256

``--part plan`` (default), for each input size: one planning call per action at the paper's
planner (512 samples + 5% policy rollouts, 64 elites, horizon 5, 4 iterations: Meta-World's;
the paper's networks) under ``torch.profiler`` with FLOP counting: its wall time, the time and
FLOPs of the matrix
products (``aten::addmm`` / ``mm`` / ``linear``'s kernels, the bias copy inside addmm included)
and of the convolutions, the ELU activations' time, the number of operator calls, and the
products' achieved GFLOP/s beside this machine's throughput for a product of the same shape
(512 x 512 @ 512 x 512, fp32, the same threads). A call whose products run near the machine's
product throughput is compute-bound: fewer launches or fused MLPs cannot make it much faster;
only fewer FLOPs (fewer samples, a shorter horizon, smaller networks), a cheaper activation or
lower precision can. ``--part update``: one world-model + policy update on a batch of
``--batch`` sub-trajectories (H=5) from a buffer of random episodes, the same table (backward
kernels counted with their forward kind). Timing is the median of ``--repeats`` profiled calls
after a warm-up.
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np
import torch
from torch.profiler import ProfilerActivity, profile

from agent_speed import A, random_buffer
from modem.agent.agent import AgentConfig, TDMPCAgent
from modem.agent.buffer import sample_mixed
from modem.agent.planner import PlannerConfig

MATMUL = ("aten::addmm", "aten::mm", "aten::bmm", "aten::matmul", "aten::linear")
CONV = (
    "aten::convolution",
    "aten::conv2d",
    "aten::_convolution",
    "aten::mkldnn_convolution",
    "aten::convolution_backward",
    "aten::mkldnn_convolution_backward",
)
ELU = ("aten::elu", "aten::elu_backward")


def product_throughput(threads: int, repeats: int = 20) -> float:
    """GFLOP/s of a 512 x 512 @ 512 x 512 fp32 product on this machine (median)."""
    a, b = torch.randn(512, 512), torch.randn(512, 512)
    a @ b
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        a @ b
        times.append(time.perf_counter() - start)
    return 2 * 512**3 / statistics.median(times) / 1e9


def work(part: str, size: int, batch: int):
    """The call to profile: one planning call, or one update on a fresh batch."""
    images = size > 0
    state_dim = 8 if images else 39
    agent = TDMPCAgent(action_dim=A, image_channels=6 if images else None,
                       image_size=size or None, state_dim=state_dim, device=torch.device("cpu"),
                       config=AgentConfig())  # fmt: skip
    if part == "update":
        rng = np.random.default_rng(0)
        buf = random_buffer(size, state_dim, 10, rng)
        cpu = torch.device("cpu")
        return lambda: agent.update(sample_mixed(buf, None, batch, 0.0, rng, cpu)[0])
    obs = {"state": np.zeros(state_dim, np.float32)}
    if images:
        obs["rgb"] = np.zeros((6, size, size), np.uint8)
    agent.planner.cfg = PlannerConfig(iterations=4)  # Meta-World's (the default is 6)
    return lambda: agent.act(obs, step=30_000, first=False, eval_mode=False)


def profile_part(part: str, size: int, batch: int, repeats: int) -> dict[str, float]:
    plan = work(part, size, batch)
    plan()  # warm-up
    rows = []
    for _ in range(repeats):
        with profile(activities=[ProfilerActivity.CPU], with_flops=True) as prof:
            start = time.perf_counter()
            plan()
            wall = time.perf_counter() - start
        # self time: each operator's own time, so nested calls are not counted twice; the
        # bias copy inside addmm (its output starts as the broadcast bias) counts as products
        mm_us = conv_us = elu_us = mm_flops = conv_flops = calls = 0
        for e in prof.events():
            calls += 1
            parent = e.cpu_parent.name if e.cpu_parent is not None else ""
            if e.name in MATMUL or (e.name == "aten::copy_" and parent in MATMUL):
                mm_us += e.self_cpu_time_total
                mm_flops += e.flops or 0
            elif e.name in CONV:
                conv_us += e.self_cpu_time_total
                conv_flops += e.flops or 0
            elif e.name in ELU:
                elu_us += e.self_cpu_time_total
        rows.append((wall, mm_us / 1e6, conv_us / 1e6, elu_us / 1e6, mm_flops, conv_flops, calls))
    wall, mm_s, conv_s, elu_s, mm_flops, conv_flops, calls = (
        statistics.median(c) for c in zip(*rows, strict=True)
    )
    return {"size": size, "wall_ms": wall * 1e3, "mm_ms": mm_s * 1e3, "conv_ms": conv_s * 1e3,
            "elu_ms": elu_s * 1e3, "mm_gflop": mm_flops / 1e9, "conv_gflop": conv_flops / 1e9,
            "ops": calls, "mm_gflops": mm_flops / max(mm_s, 1e-9) / 1e9}  # fmt: skip


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--part", choices=("plan", "update"), default="plan")
    parser.add_argument("--sizes", type=int, nargs="+", default=[0, 224])
    parser.add_argument("--batch", type=int, default=256, help="--part update: batch size")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--threads", type=int, default=torch.get_num_threads())
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    peak = product_throughput(args.threads)
    print(f"{args.threads} threads; a 512 x 512 @ 512 x 512 fp32 product: {peak:.0f} GFLOP/s")
    print(f"--part {args.part}" + (f", batch {args.batch}" if args.part == "update" else ""))
    print(
        f"| input | {args.part} ms | products ms (GFLOP) | products GFLOP/s | share of the "
        "product throughput | ELU ms | convolutions ms (GFLOP) | other ms | operator calls |"
    )
    print("|---|---|---|---|---|---|---|---|---|")
    for size in args.sizes:
        r = profile_part(args.part, size, args.batch, args.repeats)
        other = r["wall_ms"] - r["mm_ms"] - r["conv_ms"] - r["elu_ms"]
        print(f"| {f'{size} px' if size else 'state'} | {r['wall_ms']:.0f} "
              f"| {r['mm_ms']:.0f} ({r['mm_gflop']:.2f}) | {r['mm_gflops']:.0f} "
              f"| {r['mm_gflops'] / peak:.2f} | {r['elu_ms']:.0f} "
              f"| {r['conv_ms']:.0f} ({r['conv_gflop']:.2f}) | {other:.0f} "
              f"| {r['ops']:.0f} |")  # fmt: skip


if __name__ == "__main__":
    main()
