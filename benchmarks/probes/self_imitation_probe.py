"""Would the frozen BC policy gain from the run's own successes (issue 11, docs/results.md
section 5, "Self-imitation")? An offline probe on finished MoDem runs.

    python benchmarks/probes/self_imitation_probe.py RUN_DIR... [--updates 1000]

For each run (a finished ``modem train`` run directory that still holds its
``checkpoint.pt``, with the replay; the archived runs under docs/results/runs keep only their
logs), the BC policy as phase 1 left it is fitted ``--updates`` more BC steps (a fresh Adam,
the run's batch size and learning rate, uniform over the episodes of the pool, then over
their steps) on

- ``demos``: the demonstrations alone (the control: what more BC steps give by themselves),
- ``demos+successes``: the demonstrations and every training episode of the run that ended
  in success (seeding and phase 3, either controller, exploration noise included): success-
  filtered self-imitation (Oh et al. 2018's SIL; the filtered BC of Chen et al. 2021),

and each of the three policies (``bc`` = phase 1's, unchanged) is evaluated alone (no planning)
on the run's own evaluation layouts. The run directory is copied to a temporary folder
first, so nothing in it changes. Prints one JSON line per run and the means.
"""

from __future__ import annotations

import argparse
import csv
import json
import shutil
import statistics
import sys
import tempfile
from pathlib import Path

import numpy as np
import torch

from modem.agent.buffer import EpisodeBuffer, concat_batches
from modem.agent.losses import Batch
from modem.entry import read_config
from modem.runlog import load_checkpoint
from modem.runner import eval_episodes, make_eval_envs
from modem.trainer import Trainer


def successful_episodes(run_dir: Path) -> list[bool]:
    """Whether each training episode (seeding and phase 3, in replay order) succeeded."""
    with open(run_dir / "train.csv") as f:
        return [
            float(row["episode_success"]) > 0
            for row in csv.DictReader(f)
            if row["phase"] in ("seed", "interact") and row.get("episode_success")
        ]


def bc_batch(
    pool: list[tuple[EpisodeBuffer, int]], size: int, rng: np.random.Generator, device
) -> Batch:
    """``size`` (o_0, a_0) samples: an episode of the pool uniformly, then a step of it."""
    pick = rng.integers(0, len(pool), size)
    parts = []
    for buffer in {id(b): b for b, _ in pool}.values():
        rows = [i for i in range(size) if pool[pick[i]][0] is buffer]
        if rows:
            length = buffer.spec.episode_length
            steps = rng.integers(0, length, len(rows))
            idx = np.array([pool[pick[i]][1] * length for i in rows]) + steps
            parts.append(buffer.gather(idx, np.ones(len(idx), np.float32), device, 1))
    return concat_batches(parts)


def probe(run_dir: Path, updates: int) -> dict[str, float | int | str]:
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp) / "run"
        shutil.copytree(run_dir, work, ignore=shutil.ignore_patterns("tb", "*.mp4", "*.gif"))
        cfg = read_config(work)
        trainer = Trainer(cfg, work, log=lambda _: None, resume=True)
        trainer.load_state_dict(load_checkpoint(work / "checkpoint.pt"))
        agent, replay, demos = trainer.agent, trainer.replay, trainer.demo_buffer
        if agent.bc_model is None or demos is None:
            raise SystemExit(f"{run_dir}: no BC policy of phase 1 in its checkpoint")
        success = successful_episodes(work)
        if len(success) != replay.num_episodes:  # a dropped (unstable) episode shifts them
            raise SystemExit(
                f"{run_dir}: {len(success)} logged episodes, {replay.num_episodes} kept"
            )
        demo_pool = [(demos, e) for e in range(demos.num_episodes)]
        own = [(replay, e) for e, ok in enumerate(success) if ok]
        envs = make_eval_envs(cfg)
        result: dict[str, float | int | str] = {"run": str(run_dir), "successes": len(own),
                                                "episodes": len(success)}  # fmt: skip
        for name, pool in (("bc", None), ("demos", demo_pool), ("demos+successes",
                                                                demo_pool + own)):  # fmt: skip
            agent.model.load_state_dict(agent.bc_model.state_dict())
            if pool is not None:
                agent.bc_optim = torch.optim.Adam(
                    [*agent.model.encoder.parameters(), *agent.model.policy.parameters()],
                    lr=cfg.lr,
                )
                rng = np.random.default_rng(0)
                for _ in range(updates):
                    agent.bc_update(bc_batch(pool, cfg.batch_size, rng, trainer.device))
            values = eval_episodes(
                agent, envs, cfg, 0, cfg.eval_episodes, plan=False, log=lambda _: None
            ).successes
            result[name] = float(np.mean(values))
        trainer.close()
        return result


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("runs", nargs="+", type=Path)
    parser.add_argument("--updates", type=int, default=1000, help="BC steps of each fit")
    args = parser.parse_args(argv)
    if args.updates < 1:
        parser.error(f"--updates {args.updates}: use 1 or more")
    torch.set_num_threads(1)
    rows = []
    for run in args.runs:
        rows.append(probe(run, args.updates))
        print(json.dumps(rows[-1]), flush=True)
    for key in ("bc", "demos", "demos+successes"):
        print(f"mean {key}: {statistics.mean(float(r[key]) for r in rows):.3f} ({len(rows)} runs)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
