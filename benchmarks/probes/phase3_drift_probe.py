"""What moves the BC policy in the first phase-3 updates (issue 11, docs/results.md section 5).

    python benchmarks/probes/phase3_drift_probe.py                       # quick preset, coffee-push
    python benchmarks/probes/phase3_drift_probe.py task=mw-shelf-place updates=100

Runs phases 1 and 2 of a MoDem run (``preset=quick``, ``freeze_pretrain=true`` so that phase 2
leaves the BC policy as it is; any ``key=value`` of ``modem train`` overrides), then, from that
same state, ``updates`` phase-3 updates on the fixed buffers (50% demos) for each variant:
every part training (the paper), the encoder frozen, the policy frozen, and TD3+BC weights.
Prints the policy's BC action error on demo states and the demo-latent drift from the phase-1
encoder after 0, 10, 25, 50, 100, 200 updates.
"""

from __future__ import annotations

import copy
import sys
import tempfile
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

from modem.agent.buffer import sample_mixed
from modem.config.train import resolve
from modem.trainer import Trainer

VARIANTS = {
    "every part trains (the paper)": {},
    "encoder frozen, policy trains": {"train_encoder": False},
    "policy frozen, encoder trains": {"train_policy": False},
    "bc_weight=0.4": {"bc": 0.4},
    "bc_weight=2.5": {"bc": 2.5},
    "bc_weight=10": {"bc": 10.0},
    "bc_weight=40": {"bc": 40.0},
}
CHECKPOINTS = (10, 25, 50, 100, 200)


def main() -> None:
    args = [a for a in sys.argv[1:] if not a.startswith("updates=")]
    updates = int(next((a[8:] for a in sys.argv[1:] if a.startswith("updates=")), 200))
    defaults = ["preset=quick", "task=mw-coffee-push", "seed=1", "threads=1", "tensorboard=false",
                "freeze_pretrain=true", "plan_centre=policy"]  # fmt: skip
    given = {a.partition("=")[0] for a in args}
    cfg = resolve([d for d in defaults if d.partition("=")[0] not in given] + args)
    torch.set_num_threads(cfg.threads or 1)
    with tempfile.TemporaryDirectory() as tmp:
        trainer = Trainer(cfg, Path(tmp) / "run", log=lambda message: None)
        trainer.phase_1_pretrain_policy()
        from tqdm import tqdm

        with tqdm(disable=True) as bar:
            trainer.phase_2_seed(bar)
        demo = trainer.demo_buffer
        assert demo is not None

        def measure(agent) -> tuple[float, float]:
            b, _ = sample_mixed(None, demo, 500, 1.0, np.random.default_rng(0), trainer.device, 1)
            with torch.no_grad():
                rgb = None if b.rgb is None else b.rgb[0]
                state = None if b.state is None else b.state[0]
                z = agent.model.encode(rgb, state)
                zb = agent.bc_model.encode(rgb, state)
                err = float(((agent.model.pi(z) - b.action[0]) ** 2).mean())
                drift = float((z - zb).norm(dim=1).mean() / zb.norm(dim=1).mean())
            return err, drift

        steps = [c for c in CHECKPOINTS if c <= updates]
        print(f"{cfg.task}, after phase 2: eval success {trainer.last_eval.get('success')}")
        print("BC action error / drift after N phase-3 updates")
        print("| variant | 0 | " + " | ".join(map(str, steps)) + " |")
        print("|---|" + "---|" * (len(steps) + 1))
        for name, v in VARIANTS.items():
            agent = copy.deepcopy(trainer.agent)
            anchor = replace(agent.cfg.anchor, bc_weight=v.get("bc", 0.0))
            agent.cfg = replace(agent.cfg, anchor=anchor)
            rng = np.random.default_rng(1)
            out = [measure(agent)]
            for i in range(updates):
                batch, idx = sample_mixed(trainer.replay, demo, cfg.batch_size, 0.5, rng,
                                          trainer.device)  # fmt: skip
                agent.update(batch, n_demo=len(idx["demos"]),
                             train_encoder=v.get("train_encoder", True),
                             train_policy=v.get("train_policy", True))  # fmt: skip
                if i + 1 in steps:
                    out.append(measure(agent))
            cells = " | ".join(f"{e:.3f} / {d:.2f}" for e, d in out)
            print(f"| {name} | {cells} |", flush=True)


if __name__ == "__main__":
    main()
