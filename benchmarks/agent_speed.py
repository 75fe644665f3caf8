"""Agent speed: world-model update, BC iteration and planning time, paper-size networks.

    python benchmarks/agent_speed.py                    # state, 64, 84 and 224 px, batch 256
    python benchmarks/agent_speed.py --sizes 0 64 --repeats 5 --device cpu
    python benchmarks/agent_speed.py --sizes 64 --batch 32 --precision fp32 --frozen resnet18
    python benchmarks/agent_speed.py --sizes 0 64 --precision fp32 --compile both
    python benchmarks/agent_speed.py --sizes 64 --batch 128 --precision fp32 --threads 1

Per input size: median milliseconds (after one warm-up) of (a) sampling a batch of 256
sub-trajectories (H=5) from a prioritised buffer holding 20 episodes of 100 steps, (b) one
world-model + policy update on it, (c) one BC iteration (sampling (o_0, a_0) + step); and
planning time per action at 4/6/8 MPPI iterations (512 samples, 64 elites). Peak RSS of the
process is printed at the end. ``--replay-device device``: (a) from a copy of the buffer on
``--device`` (what ``replay_device=cuda`` samples from), the host's gather timed beside it.
Size 0 means state input (Meta-World's 39-dim state). Prints a table, writes JSON.

``--frozen resnet18|resnet34|resnet50|tiny``: image inputs use a frozen ResNet of random weights
(``encoder=frozen:<path>``; images are resized to 224 px for it) instead of the conv encoder, and
the update is timed twice more: as it is (the ResNet runs once on the batch and its features
serve model, target and BC model) and with every network running its own copy of the ResNet
(the update before issue 12); their ratio is printed. ``tiny`` is the tests' ResNet (one basic
block per stage, width 8).

``--compile`` (= ``on``): the agent with ``compile=true`` (``modem.agent.compiled``: the update's
losses and the planner's inner loop compiled; CUDA graphs on a GPU); ``both``: each row eager,
then compiled. A compiled row adds the seconds its first update and first planning call took
(compilation, once per graph and process) and times the rest as usual after that warm-up.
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


def timed(fn, repeats: int, first: list[float] | None = None) -> float:
    """Median ms of ``repeats`` calls after a warm-up call (its seconds appended to ``first``)."""
    return timed_alternately([fn], repeats, first)[0]


def timed_alternately(fns, repeats: int, first: list[float] | None = None) -> list[float]:
    """Median ms of each of ``fns``, called in turn ``repeats`` times after a warm-up call of
    each (their seconds appended to ``first``): taking turns keeps a changing machine load out
    of their ratio."""

    def sync() -> None:  # GPU work is asynchronous: time it to completion
        if torch.cuda.is_available():
            torch.cuda.synchronize()

    def once(fn) -> float:
        sync()
        start = time.perf_counter()
        fn()
        sync()
        return time.perf_counter() - start

    warm = [once(fn) for fn in fns]  # warm-up (compilation, with compile=true)
    if first is not None:
        first.extend(warm)
    times = [[once(fn) for fn in fns] for _ in range(repeats)]
    return [1000 * statistics.median(column) for column in zip(*times, strict=True)]


FROZEN_ARCHS = {**{k: (*v, 64) for k, v in ARCHITECTURES.items()}, "tiny": (False, (1,) * 4, 8)}


def unshared_update(agent: TDMPCAgent, batch) -> None:
    """The update as before issue 12: model, target (and BC model) each run their own ResNet."""
    with mock.patch.object(agent_module, "frozen_image_features", lambda model, batch: None):
        agent.update(batch)


def random_buffer(size: int, state_dim: int, episodes: int, rng) -> EpisodeBuffer:
    """A prioritised buffer of ``episodes`` random T-step episodes (frames at ``size`` px, or
    none for 0), shaped like Meta-World's."""
    spec = BufferSpec(capacity=episodes * T, episode_length=T, action_dim=A, state_dim=state_dim,
                      image_size=size or None, horizon=5)  # fmt: skip
    buf = EpisodeBuffer(spec)
    for _ in range(episodes):
        frames = None
        if size:
            frames = rng.integers(0, 256, (T + 1, 3, size, size), dtype=np.uint8)
        buf.add_episode(frames, rng.standard_normal((T + 1, state_dim), dtype=np.float32),
                        rng.uniform(-1, 1, (T, A)).astype(np.float32),
                        rng.standard_normal(T).astype(np.float32))  # fmt: skip
    return buf


def bench_size(
    size: int,
    batch: int,
    repeats: int,
    device: torch.device,
    precision: str = "fp32",
    frozen: str | None = None,
    compiles: tuple[bool, ...] = (False,),
    replay_device: str = "host",
) -> list[dict]:
    """One row per setting of ``compiles`` (eager, compiled, or both: timed taking turns).
    ``replay_device=device``: batches come from a copy of the buffer on ``device`` (the
    host's sampling is timed beside it)."""
    rng = np.random.default_rng(0)
    images = size > 0
    state_dim = 8 if images else 39
    host_buf = buf = random_buffer(size, state_dim, 20, rng)
    if replay_device == "device":  # the same episodes, gathered on the device
        buf = EpisodeBuffer(host_buf.spec, storage=device)
        buf.load_state_dict(host_buf.state_dict())
    frozen = frozen if images else None
    encoder = FrozenImageEncoder(ResNet(*FROZEN_ARCHS[frozen]), 2) if frozen else None
    # compile= only when on: older commits (timed by speed_vs_commit.py) lack the key
    agents = [
        TDMPCAgent(action_dim=A, image_channels=6 if images else None, image_size=size or None,
                   state_dim=state_dim, device=device, frozen=encoder,
                   config=AgentConfig(precision=precision,
                                      **({"compile": True} if compile else {})))
        for compile in compiles
    ]  # fmt: skip

    def sample(horizon=None):
        return sample_mixed(buf, None, batch, 0.0, rng, device, horizon)[0]

    obs = {"state": np.zeros(state_dim, np.float32)}
    if images:
        obs["rgb"] = np.zeros((6, size, size), np.uint8)
    first_update: list[float] = []
    first_plan: list[float] = []
    sample_ms = timed(sample, repeats)
    host_ms = None
    if buf is not host_buf:
        host_ms = timed(lambda: sample_mixed(host_buf, None, batch, 0.0, rng, device), repeats)
    update_ms = timed_alternately(
        [lambda a=a: a.update(sample()) for a in agents], repeats, first_update
    )
    bc_ms = timed_alternately([lambda a=a: a.bc_update(sample(horizon=1)) for a in agents], repeats)
    plan_ms: dict[int, list[float]] = {}
    for iterations in (4, 6, 8):
        for a in agents:
            a.planner.cfg = PlannerConfig(iterations=iterations)
        plan_ms[iterations] = timed_alternately(
            [lambda a=a: a.act(obs, step=30_000, first=False, eval_mode=False) for a in agents],
            repeats, first_plan,
        )  # fmt: skip
    rows = []
    for i, (agent, compile) in enumerate(zip(agents, compiles, strict=True)):
        row = {
            "input": (f"{size} px" if images else "state")
            + (f" frozen {frozen}" if frozen else "")
            + ("" if precision == "fp32" else " bf16")
            + (" compiled" if compile else ""),
            "params": agent.model.parameter_count(),
            "sample_ms": sample_ms,
            **({"sample_host_ms": host_ms} if host_ms is not None else {}),
            "update_ms": update_ms[i],
            "bc_ms": bc_ms[i],
            "plan_ms": {k: v[i] for k, v in plan_ms.items()},
        }
        if frozen and not compile:  # (the unshared ResNets would be compiled into the loss)
            row["update_unshared_ms"] = timed(lambda a=agent: unshared_update(a, sample()), repeats)
        if compile:  # the first calls, compilation included
            row["first_update_s"] = first_update[i]
            row["first_plan_s"] = first_plan[i]
        rows.append(row)
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", nargs="+", type=int, default=[0, 64, 84, 224])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--batch", type=int, default=256)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--precision", nargs="+", default=["fp32", "bf16"])
    parser.add_argument("--frozen", choices=sorted(FROZEN_ARCHS), default=None)
    parser.add_argument("--compile", nargs="?", const="on", default="off",
                        choices=("off", "on", "both"))  # fmt: skip
    parser.add_argument("--out", default="runs/benchmarks/agent_speed.json")
    parser.add_argument("--threads", type=int, default=None, help="torch threads (default: all)")
    parser.add_argument("--replay-device", choices=("host", "device"), default="host",
                        help="device: batches gathered from a copy of the buffer on --device "
                        "(the host's gather is timed beside it)")  # fmt: skip
    args = parser.parse_args()
    if args.threads is not None:
        torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, device {device}")
    print("| input | params | sample ms | update ms | BC iteration ms | plan ms (4/6/8 it) |")
    print("|---|---|---|---|---|---|")
    rows = []
    compiles = {"off": (False,), "on": (True,), "both": (False, True)}[args.compile]
    for size in args.sizes:
        for precision in args.precision:
            for r in bench_size(
                size, args.batch, args.repeats, device, precision, args.frozen, compiles,
                args.replay_device,
            ):  # fmt: skip
                rows.append(r)
                plans = " / ".join(f"{v:.0f}" for v in r["plan_ms"].values())
                print(
                    f"| {r['input']} | {r['params']:,} | {r['sample_ms']:.0f} "
                    f"| {r['update_ms']:.0f} | {r['bc_ms']:.0f} | {plans} |",
                    flush=True,
                )
                if "sample_host_ms" in r:
                    print(f"({r['input']}: sample {r['sample_ms']:.1f} ms from the copy on "
                          f"{device}, {r['sample_host_ms']:.1f} ms from the host arrays)",
                          flush=True)  # fmt: skip
                if "first_update_s" in r:
                    print(
                        f"({r['input']}: first update {r['first_update_s']:.1f} s, first "
                        f"planning call {r['first_plan_s']:.1f} s, compilation included)",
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
