"""Our agent against the MoDem reference (facebookresearch/modem), timed alternately in one run.

    git clone https://github.com/facebookresearch/modem /tmp/modem
    python benchmarks/reference_speed.py --reference /tmp/modem                 # 224 px
    python benchmarks/reference_speed.py --reference /tmp/modem --sizes 64 --repeats 3 --threads 1

The reference is imported from ``--reference`` at run time (nothing of it is copied here) and
adapted to the CPU without editing its files (:func:`import_reference` lists every patch). Both
agents get the same work: the reference's Meta-World config (``cfgs/config.yaml`` +
``cfgs/suite/mw.yaml``: the paper's networks, batch ``--batch``, horizon 5, frame stack 2,
8-dim proprio state, action dim 4), a buffer of 20 random episodes of 100 steps plus a demo
buffer of 5, and the reference's demo share at the end of its schedule (25% of each batch).
Per input size and round (reference, ours fp32, ours bf16; ``--rounds`` alternating rounds),
the median milliseconds of ``--repeats`` timed calls after a warm-up of

- update: sampling a mixed batch + one world-model + policy update + the priority write-back
  (reference: ``TDMPC.update(buffer, step, demo_buffer)``);
- BC iteration: sampling a demo batch + one behaviour-cloning step of encoder + policy
  (reference: one iteration of ``TDMPC.init_bc``, its policy pretraining);
- plan: one action of MPPI planning at Meta-World's 4 iterations, 512 samples, 64 elites
  (reference: ``TDMPC.plan``; ours: ``TDMPCAgent.act``).

Then each side's peak RSS (GB), from one subprocess per side and size that builds it and runs
each call once (``--no-rss`` skips it). Prints the table with the ratio reference / ours per
row, writes JSON (``--out``). Below 135 px the reference's six stride-2 convolutions collapse
the feature map, so there its encoder keeps only the first layers that ours uses at that size
(:func:`modem.agent.world_model.conv_layout`); at 224 px both are the paper's six-layer stack.
"""

from __future__ import annotations

import argparse
import contextlib
import copy
import importlib
import io
import itertools
import json
import resource
import statistics
import subprocess
import sys
import types
import warnings
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Protocol

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from agent_speed import timed

T, A = 100, 4  # Meta-World: 100 steps per episode (after action repeat), 4-dim actions
STATE_DIM = 8  # the reference's Meta-World proprio state (tasks/metaworld.py)
REPLAY_EPISODES, DEMOS = 20, 5
PLAN_STEP = 30_000  # past the horizon warm-up (25K) and the seed steps (5K) on both sides
UPDATE_STEP = 1_000_000  # the reference's default update step: the end of every schedule
DEMO_FRACTION = 0.25  # the reference's demo_schedule linear(0.5, 0.25, 50000) at that step
REFERENCE_MIN_SIZE = 135  # smallest image its six convolutions leave at least 1x1
GET_IT = "git clone https://github.com/facebookresearch/modem"


# -- the reference, found, configured and adapted to the CPU ---------------------------------
def find_reference(path: str | None) -> tuple[Path, Path] | None:
    """(code root holding ``algorithm/``, ``cfgs`` folder) of a MoDem reference checkout, or
    None. The code sits at the checkout's top level or under ``src/``."""
    if not path:
        return None
    top = Path(path).expanduser()
    for root in (top, top / "src"):
        tdmpc = root / "algorithm" / "tdmpc.py"
        if not (tdmpc.is_file() and (root / "algorithm" / "helper.py").is_file()):
            continue
        if "class TDMPC" not in tdmpc.read_text(errors="replace"):
            continue
        for cfgs in (root / "cfgs", top / "cfgs"):
            if (cfgs / "config.yaml").is_file() and (cfgs / "suite" / "mw.yaml").is_file():
                return root, cfgs
    return None


def reference_config(cfgs: Path, size: int, batch: int):
    """The reference's Meta-World config (an OmegaConf DictConfig, as its train.py builds it
    with ``suite=mw``) plus what its env factory would fill in for a ``size`` px task."""
    from omegaconf import OmegaConf

    cfg = OmegaConf.load(cfgs / "config.yaml")
    cfg.pop("defaults", None)
    cfg = OmegaConf.merge(cfg, OmegaConf.load(cfgs / "suite" / "mw.yaml"))
    cfg.task, cfg.domain = "mw-assembly", "mw"
    cfg.img_size, cfg.batch_size = size, batch
    cfg.obs_shape = [3 * cfg.frame_stack, size, size]
    cfg.action_shape, cfg.action_dim, cfg.state_dim = [A], A, STATE_DIM
    # its buffers hold 2 * train_steps + 1 steps: enough for the 20 episodes of this benchmark
    cfg.train_steps = REPLAY_EPISODES * T // 2
    if cfg.episode_length != T:
        raise SystemExit(f"reference Meta-World episode_length {cfg.episode_length}, not {T}")
    return cfg


class _CpuTorch(types.ModuleType):
    """``torch`` as the reference's modules see it: ``torch.device("cuda...")`` is the CPU."""

    def __init__(self) -> None:
        super().__init__("torch")

    def __getattr__(self, name: str):
        return getattr(torch, name)

    @staticmethod
    def device(*args, **kwargs):
        if args and str(args[0]).startswith("cuda"):
            return torch.device("cpu")
        return torch.device(*args, **kwargs)


def _import_or_stub(name: str, attrs: dict[str, object]) -> None:
    """Import ``name``; when it is not installed, a stub module with ``attrs`` (only for
    imports the benchmarked path never calls)."""
    try:
        importlib.import_module(name)
    except ModuleNotFoundError:
        parent, _, child = name.rpartition(".")
        stub = types.ModuleType(name)
        stub.__dict__.update(attrs)
        sys.modules[name] = stub
        if parent:
            _import_or_stub(parent, {})
            setattr(sys.modules[parent], child, stub)


def _one_iteration(iterable, *args, **kwargs) -> Iterator:
    """``tqdm`` inside the reference's ``init_bc``: its loop runs one BC iteration per call."""
    return itertools.islice(iterable, 1)


PATCHES = [
    "torch.Tensor.cuda -> returns the tensor itself (it is on the CPU already)",
    "torch.nn.Module.cuda -> returns the module itself",
    "algorithm.helper.torch and algorithm.tdmpc.torch -> torch with device('cuda') = cpu "
    "(TDMPC.device, ReplayBuffer._get_obs's torch.empty(device=...))",
    "algorithm.tdmpc.tqdm -> one item of its iterable (init_bc = one BC iteration per call)",
    "algorithm.helper.enc -> below 135 px, the first conv layers of its stack only (as ours)",
    "stub modules for tqdm / PIL.Image only where they are not installed (both unused here)",
]


def import_reference(root: Path) -> tuple[types.ModuleType, types.ModuleType]:
    """``algorithm.tdmpc`` and ``algorithm.helper`` of the checkout at ``root``, patched for
    the CPU (:data:`PATCHES`). The reference is torch 1.11-era CUDA code; nothing else of it
    needs a change on torch 2.x: its agent path imports only numpy, torch, tqdm and PIL."""
    _import_or_stub("tqdm", {"tqdm": _one_iteration})
    _import_or_stub("PIL.Image", {})  # helper.get_demos reads demo frames with it
    torch.Tensor.cuda = lambda self, *args, **kwargs: self
    torch.nn.Module.cuda = lambda self, *args, **kwargs: self
    sys.path.insert(0, str(root))
    helper = importlib.import_module("algorithm.helper")
    tdmpc = importlib.import_module("algorithm.tdmpc")
    helper.torch = tdmpc.torch = _CpuTorch()
    tdmpc.tqdm = _one_iteration
    helper.enc = _encoder_for_small_images(helper)
    return tdmpc, helper


def _encoder_for_small_images(helper: types.ModuleType) -> Callable:
    """The reference's ``enc`` unchanged from 135 px up; below, its stack cut to the first
    ``len(conv_layout(size))`` convolutions (+ ReLU), then its Flatten and a Linear to the
    latent."""
    from modem.agent.world_model import conv_layout

    original = helper.enc

    def enc(cfg):
        if cfg.img_size >= REFERENCE_MIN_SIZE:
            return original(cfg)
        at_224 = copy.deepcopy(cfg)
        at_224.img_size = 224
        full = original(at_224)
        keep = 1 + 2 * len(conv_layout(cfg.img_size))  # NormalizeImg, then (Conv2d, ReLU) pairs
        layers = list(full.children())[:keep]
        c = 3 * cfg.frame_stack
        out = helper._get_out_shape((c, cfg.img_size, cfg.img_size), layers)
        flat = int(np.prod(out))
        return torch.nn.Sequential(*layers, helper.Flatten(), torch.nn.Linear(flat, cfg.latent_dim))

    return enc


# -- the same random data for both sides -----------------------------------------------------
def episodes(size: int, n: int, seed: int) -> Iterator[tuple[np.ndarray, ...]]:
    """``n`` episodes of (frames uint8 (T+1, 3, S, S), states (T+1, 8), actions (T, 4),
    rewards (T,)), the same for a given seed."""
    rng = np.random.default_rng(seed)
    for _ in range(n):
        yield (
            rng.integers(0, 256, (T + 1, 3, size, size), dtype=np.uint8),
            rng.standard_normal((T + 1, STATE_DIM), dtype=np.float32),
            rng.uniform(-1, 1, (T, A)).astype(np.float32),
            rng.standard_normal(T).astype(np.float32),
        )


class Side(Protocol):
    """One agent with its buffers: the calls that are timed, and its parameter count."""

    name: str
    params: int

    def update(self) -> None: ...

    def bc(self) -> None: ...

    def plan(self) -> None: ...


class ReferenceSide:
    def __init__(self, tdmpc, helper, cfgs: Path, size: int, batch: int) -> None:
        self.name = "reference"
        cfg = reference_config(cfgs, size, batch)
        torch.manual_seed(0)
        np.random.seed(0)
        with contextlib.redirect_stdout(io.StringIO()):  # it prints its parameter count
            self.agent = tdmpc.TDMPC(cfg)
        self.agent.device = torch.device("cpu")  # its torch.device("cuda"), made in __init__
        self.params = sum(p.numel() for p in self.agent.model.parameters())
        # as its train.py: the replay buffer shares the agent's config, the demo buffer a copy
        self.replay = helper.ReplayBuffer(cfg)
        self.demos = helper.ReplayBuffer(copy.deepcopy(cfg))
        with warnings.catch_warnings():  # torch.tensor(tensor) in ReplayBuffer.add
            warnings.simplefilter("ignore", UserWarning)
            for buf, n, seed in ((self.replay, REPLAY_EPISODES, 1), (self.demos, DEMOS, 2)):
                for frames, states, actions, rewards in episodes(size, n, seed):
                    buf.add(helper.Episode.from_trajectory(cfg, frames, states, actions, rewards))
        self.batch = batch
        self.step = UPDATE_STEP
        self.obs = np.zeros((3 * cfg.frame_stack, size, size), np.uint8)
        self.state = np.zeros(STATE_DIM, np.float32)

    def update(self) -> None:
        self.agent.update(self.replay, self.step, self.demos)
        self.step += 1  # its EMA runs on every other step (update_freq 2)

    def bc(self) -> None:
        self.demos.cfg.batch_size = self.batch  # update() sets it to the demo share
        self.agent.init_bc(self.demos)

    def plan(self) -> None:
        self.agent.plan(self.obs, self.state, eval_mode=False, step=PLAN_STEP, t0=False)


class OursSide:
    def __init__(self, size: int, batch: int, frame_stack: int, precision: str) -> None:
        from modem.agent.agent import AgentConfig, TDMPCAgent
        from modem.agent.buffer import BufferSpec, EpisodeBuffer, sample_mixed
        from modem.agent.planner import PlannerConfig

        self.name = "ours" if precision == "fp32" else f"ours {precision}"
        device = torch.device("cpu")
        config = AgentConfig(precision=precision, planner=PlannerConfig(iterations=4))
        self.agent = TDMPCAgent(action_dim=A, image_channels=3 * frame_stack, image_size=size,
                                state_dim=STATE_DIM, device=device, config=config)  # fmt: skip
        self.params = self.agent.model.parameter_count()
        shape = dict(episode_length=T, action_dim=A, state_dim=STATE_DIM, image_size=size,
                     horizon=5, frame_stack=frame_stack)  # fmt: skip
        self.replay = EpisodeBuffer(BufferSpec(capacity=REPLAY_EPISODES * T, **shape))
        self.demos = EpisodeBuffer(BufferSpec(capacity=DEMOS * T, **shape))
        for buf, n, seed in ((self.replay, REPLAY_EPISODES, 1), (self.demos, DEMOS, 2)):
            for episode in episodes(size, n, seed):
                buf.add_episode(*episode)
        rng = np.random.default_rng(0)
        self.sample = lambda replay, demos, fraction, horizon=None: sample_mixed(
            replay, demos, batch, fraction, rng, device, horizon
        )
        self.obs = {
            "state": np.zeros(STATE_DIM, np.float32),
            "rgb": np.zeros((3 * frame_stack, size, size), np.uint8),
        }

    def update(self) -> None:  # as the trainer's updates()
        batch, idx = self.sample(self.replay, self.demos, DEMO_FRACTION)
        n_demo = len(idx.get("demos", ()))
        priorities, _ = self.agent.update(batch, n_demo=n_demo)
        if "demos" in idx:
            self.demos.update_priorities(idx["demos"], priorities[:n_demo])
        self.replay.update_priorities(idx["replay"], priorities[n_demo:])

    def bc(self) -> None:  # as the trainer's phase 1: (o_0, a_0) of demo samples
        batch, _ = self.sample(None, self.demos, 1.0, horizon=1)
        self.agent.bc_update(batch)

    def plan(self) -> None:
        self.agent.act(self.obs, step=PLAN_STEP, first=False, eval_mode=False)


QUANTITIES = (("update", "update"), ("bc", "BC iteration"), ("plan", "plan per action, 4 it"))


def time_side(side: Side, repeats: int) -> dict[str, float]:
    return {key: timed(getattr(side, key), repeats) for key, _ in QUANTITIES}


# -- peak RSS: one side per subprocess -------------------------------------------------------
def _rss_gb() -> float:
    """This process's peak RSS: VmHWM (ru_maxrss would carry the parent's peak over fork +
    exec on Linux, so a subprocess of a big parent reports the parent's)."""
    status = Path("/proc/self/status")
    if status.exists():
        for line in status.read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) * 1024 / 1e9  # kB
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024 / 1e9  # KiB on Linux


def rss_child(args: argparse.Namespace, root: Path, cfgs: Path) -> None:
    """Build one side at one size, run each timed call once, print its peak RSS as JSON."""
    tdmpc, helper = import_reference(root)  # both sides import the same modules
    import modem.agent.agent  # noqa: F401

    before = _rss_gb()
    size = args.sizes[0]
    if args.rss_side == "reference":
        side: Side = ReferenceSide(tdmpc, helper, cfgs, size, args.batch)
    else:
        side = OursSide(size, args.batch, reference_config(cfgs, size, args.batch).frame_stack,
                        "fp32")  # fmt: skip
    for key, _ in QUANTITIES:
        getattr(side, key)()
    print(json.dumps({"peak_rss_gb": _rss_gb(), "after_imports_gb": before}))


def peak_rss(args: argparse.Namespace, side: str, size: int) -> dict[str, float]:
    cmd = [sys.executable, str(Path(__file__).resolve()), "--reference", args.reference,
           "--sizes", str(size), "--batch", str(args.batch), "--threads", str(args.threads),
           "--rss-side", side]  # fmt: skip
    proc = subprocess.run(cmd, capture_output=True, text=True)
    if proc.returncode != 0:
        raise SystemExit(f"peak RSS of {side} at {size} px failed:\n{proc.stderr[-3000:]}")
    return json.loads(proc.stdout.strip().splitlines()[-1])


# -- the run ---------------------------------------------------------------------------------
def per_round(values: list[float]) -> str:
    return " / ".join(f"{v:.0f}" for v in values)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--reference", help=f"a checkout of facebookresearch/modem ({GET_IT})")
    parser.add_argument("--sizes", nargs="+", type=int, default=[224], help="image sizes, px")
    parser.add_argument("--batch", type=int, default=256)
    parser.add_argument("--repeats", type=int, default=3, help="timed calls per quantity")
    parser.add_argument("--rounds", type=int, default=2, help="alternating rounds (>= 2)")
    parser.add_argument("--threads", type=int, default=2, help="torch CPU threads")
    parser.add_argument("--bf16", action=argparse.BooleanOptionalAction, default=True,
                        help="also time ours with precision=bf16")  # fmt: skip
    parser.add_argument("--rss", action=argparse.BooleanOptionalAction, default=True,
                        help="measure each side's peak RSS in a subprocess")  # fmt: skip
    parser.add_argument("--out", default="runs/benchmarks/reference_speed.json")
    parser.add_argument("--rss-side", choices=["reference", "ours"], help=argparse.SUPPRESS)
    args = parser.parse_args()
    if min(args.sizes) < 32:
        parser.error(
            f"--sizes {min(args.sizes)}: image sizes from 32 px (both agents are image-based)"
        )
    found = find_reference(args.reference)
    if found is None:
        what = (f"{args.reference!r} is not a MoDem reference checkout (it needs "
                "algorithm/tdmpc.py and cfgs/suite/mw.yaml)" if args.reference
                else "--reference PATH is required")  # fmt: skip
        print(f"reference_speed.py: {what}: pass --reference PATH, a checkout of "
              f"facebookresearch/modem (get one with `{GET_IT}`)", file=sys.stderr)  # fmt: skip
        sys.exit(2)
    root, cfgs = found
    torch.set_num_threads(args.threads)
    if args.rss_side:
        rss_child(args, root, cfgs)
        return
    tdmpc, helper = import_reference(root)
    commit = subprocess.run(["git", "-C", str(root), "rev-parse", "--short", "HEAD"],
                            capture_output=True, text=True).stdout.strip()  # fmt: skip
    print(f"reference {root} ({commit or 'not a git checkout'}), torch {torch.__version__}, "
          f"{torch.get_num_threads()} threads, CPU, batch {args.batch}, "
          f"{args.rounds} alternating rounds of {args.repeats} repeats")  # fmt: skip
    result: dict = {"reference": str(root), "commit": commit, "torch": torch.__version__,
                    "threads": args.threads, "batch": args.batch, "repeats": args.repeats,
                    "rounds": args.rounds, "patches": PATCHES, "sizes": []}  # fmt: skip
    for size in args.sizes:
        frame_stack = reference_config(cfgs, size, args.batch).frame_stack
        sides: list[Side] = [ReferenceSide(tdmpc, helper, cfgs, size, args.batch),
                             OursSide(size, args.batch, frame_stack, "fp32")]  # fmt: skip
        if args.bf16:
            sides.append(OursSide(size, args.batch, frame_stack, "bf16"))
        times: dict[str, list[dict[str, float]]] = {s.name: [] for s in sides}
        for _ in range(args.rounds):
            for side in sides:
                times[side.name].append(time_side(side, args.repeats))
        entry = {"size": size, "frame_stack": frame_stack,
                 "params": {s.name: s.params for s in sides}, "ms": times,
                 "reference_encoder_cut": size < REFERENCE_MIN_SIZE}  # fmt: skip
        if args.rss:
            entry["rss"] = {name: peak_rss(args, name, size) for name in ("reference", "ours")}
        result["sizes"].append(entry)
        del sides

    bf16 = " ours bf16 ms | reference / ours bf16 |" if args.bf16 else ""
    print(f"| px | quantity | reference ms (per round) | ours ms (per round) | "
          f"reference / ours |{bf16}")  # fmt: skip
    print("|---|---|---|---|---|" + ("---|---|" if args.bf16 else ""))
    for entry in result["sizes"]:
        ms, px = entry["ms"], f"{entry['size']}" + (" *" if entry["reference_encoder_cut"] else "")
        entry["ratio"] = {}
        for key, label in QUANTITIES:
            ref = [r[key] for r in ms["reference"]]
            ours = [r[key] for r in ms["ours"]]
            ratio = statistics.median(ref) / statistics.median(ours)
            entry["ratio"][key] = {"ours": ratio}
            line = f"| {px} | {label} | {per_round(ref)} | {per_round(ours)} | {ratio:.2f} |"
            if args.bf16:
                low = [r[key] for r in ms["ours bf16"]]
                entry["ratio"][key]["ours bf16"] = statistics.median(ref) / statistics.median(low)
                line += f" {per_round(low)} | {entry['ratio'][key]['ours bf16']:.2f} |"
            print(line)
        if "rss" in entry:
            ref_gb, ours_gb = (entry["rss"][n]["peak_rss_gb"] for n in ("reference", "ours"))
            ref_up, ours_up = (entry["rss"][n]["peak_rss_gb"] - entry["rss"][n]["after_imports_gb"]
                               for n in ("reference", "ours"))  # fmt: skip
            print(f"| {px} | peak RSS GB (growth after imports) | {ref_gb:.2f} (+{ref_up:.2f}) "
                  f"| {ours_gb:.2f} (+{ours_up:.2f}) | {ref_gb / ours_gb:.2f} |"
                  + (" | |" if args.bf16 else ""))  # fmt: skip
    for entry in result["sizes"]:
        params = ", ".join(f"{k} {v:,}" for k, v in entry["params"].items())
        print(f"{entry['size']} px parameters: {params}")
    if any(e["reference_encoder_cut"] for e in result["sizes"]):
        print(
            f"* below {REFERENCE_MIN_SIZE} px the reference's encoder keeps only the conv "
            "layers ours has at that size (its six collapse the map); 224 px is unchanged"
        )
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
