"""End-to-end learning on a real task, on CPU in a few minutes: the paper's MoDem (quick
preset with remedies=none, state input) must end clearly above the success of its own BC
policy, which phase 1 evaluates. (The quick preset's remedies=anchored is measured in
docs/results.md section 5; tests/test_anchor.py checks its mechanics end to end.)"""

from __future__ import annotations

import csv

import pytest

from modem.config.train import TrainConfig
from modem.entry import train

pytestmark = pytest.mark.usefixtures("demo_cache")  # conftest: demo cache per session


def test_modem_rises_above_its_bc_policy_on_drawer_close(tmp_path):
    # evaluations after phases 1 and 2 and at the end only (eval_every=steps), to save time.
    # 2000 steps: on this seed 0.55 (BC) -> 0.90 (1K) -> 1.00 (2K) -> 0.85 (3K); docs/results.md
    # section 1 has 0.83 [0.5, 1] at 2K over 3 seeds
    overrides = dict(steps=2000, eval_every=2000, tensorboard=False, run_dir=str(tmp_path / "run"),
                     remedies="none")  # fmt: skip
    cfg = TrainConfig(preset="quick", task="mw-drawer-close", **overrides)
    run = train(cfg, frozenset({"preset", "task", *overrides}))
    with (run / "eval.csv").open() as f:
        evals = list(csv.DictReader(f))
    assert evals[0]["phase"] == "bc" and evals[-1]["step"] == "2000"
    bc, final = float(evals[0]["success"]), float(evals[-1]["success"])
    episodes = int(evals[-1]["episodes"])
    assert episodes >= 20
    # 20 evaluation episodes: a gain of 0.25 is beyond the noise of either estimate
    assert final >= 0.8 and final >= bc + 0.25, f"BC policy {bc:.2f}, MoDem {final:.2f}"
