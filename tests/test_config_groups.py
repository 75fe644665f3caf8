"""The baselines' settings groups (``dapg.<key>``, ``ferm.<key>``): saved only for their own
runs, set the Hydra way on the command line, and run directories from before the groups (flat
``dapg_*`` / ``ferm_*`` keys in every config.yaml) still resume and appear in ``modem report``."""

from __future__ import annotations

import csv
from dataclasses import asdict, replace
from pathlib import Path

import pytest
import yaml

from modem.cli import main
from modem.config.train import (
    GROUPS,
    DapgConfig,
    FermConfig,
    TrainConfig,
    flat_dict,
    from_dict,
    resolve,
    to_dict,
)
from modem.entry import resume_run, train
from modem.errors import ModemUserError
from modem.report import write_report
from modem.runner import Runner
from tiny import Killed

TASK = "gym:ModemTestPointReach-v0"  # registered by conftest
MODEM_RUN = dict(
    task=TASK, obs="state", demos=2, demo_source="scripted", steps=120, seed_steps=40,
    pretrain_updates=5, bc_updates=10, batch_size=8, samples=8, elites=2, iterations=1,
    mlp_dim=16, enc_dim=8, latent_dim=4, horizon=2, eval_every=40, eval_episodes=1,
    eval_parallel=1, checkpoint_every=40, tensorboard=False, horizon_warmup=40,
    demo_fraction_steps=100, threads=1,
)  # fmt: skip
DAPG_RUN = dict(
    task=TASK, algo="dapg", obs="state", demos=0, steps=100, eval_every=100, eval_episodes=1,
    checkpoint_every=100, tensorboard=False, threads=1,
) | {"dapg.trajectories": 5, "dapg.workers": 1}  # fmt: skip


@pytest.fixture(autouse=True)
def _threads(keep_torch_threads):
    """The runs here use threads=1 (conftest.keep_torch_threads restores the count)."""


def old_layout(values: dict) -> dict:
    """A config.yaml as written before the groups: every run listed every flat key."""
    values = dict(values)
    for group, cls in GROUPS.items():
        settings = values.pop(group, None) or asdict(cls())
        values.update({f"{group}_{k}": v for k, v in settings.items()})
    return values


def test_a_run_saves_only_its_own_algos_group():
    assert not set(GROUPS) & set(to_dict(TrainConfig()))  # MoDem: neither group
    dapg = to_dict(TrainConfig(algo="dapg", obs="state"))
    assert "dapg" in dapg and "ferm" not in dapg
    assert dapg["dapg"] == asdict(DapgConfig())
    assert not any(k.startswith(("dapg_", "ferm_")) for k in dapg)
    ferm = to_dict(TrainConfig(algo="ferm"))
    assert "ferm" in ferm and "dapg" not in ferm


def test_groups_round_trip_and_flatten():
    cfg = TrainConfig(algo="ferm", ferm=FermConfig(lr=5e-4, hidden=64))
    assert from_dict(to_dict(cfg)) == cfg
    flat = flat_dict(cfg)
    assert flat["ferm.lr"] == 5e-4 and flat["ferm.hidden"] == 64 and "ferm" not in flat
    assert from_dict(flat) == cfg  # <group>.<key> entries are read too


def test_the_old_flat_layout_is_mapped():
    cfg = TrainConfig(algo="dapg", obs="state", dapg=DapgConfig(step_size=0.1, workers=1))
    old = old_layout(to_dict(cfg))
    assert old["dapg_step_size"] == 0.1 and "ferm_lr" in old
    assert from_dict(old) == cfg
    modem = old_layout(to_dict(TrainConfig()))
    assert from_dict(modem) == TrainConfig()
    with pytest.raises(ModemUserError, match=r"unknown dapg settings in the saved config: "
                       r"dapg.bogus"):  # fmt: skip
        from_dict({**old, "dapg_bogus": 1})


def test_group_settings_on_the_command_line():
    cfg = resolve(["algo=dapg", "obs=state", "dapg.step_size=0.1", "dapg.workers=1"])
    assert cfg.dapg == DapgConfig(step_size=0.1, workers=1)
    with pytest.raises(ModemUserError, match=r"grouped now: use dapg\.step_size"):
        resolve(["algo=dapg", "obs=state", "dapg_step_size=0.1"])
    with pytest.raises(ModemUserError, match=r"bad value for dapg\.step_size: 'fast'"):
        resolve(["algo=dapg", "obs=state", "dapg.step_size=fast"])
    with pytest.raises(ModemUserError, match=r"dapg\.gamma=1\.5 is not allowed"):
        resolve(["algo=dapg", "obs=state", "dapg.gamma=1.5"])
    with pytest.raises(ModemUserError, match=r"unknown setting 'ferm\.nope'"):
        resolve(["algo=ferm", "ferm.nope=1"])


@pytest.fixture(scope="module")
def point_demos(point_state_demos) -> str:
    return point_state_demos  # conftest: two state-only PointReach demos


def rewrite_as_old(run: Path) -> None:
    path = run / "config.yaml"
    values = yaml.safe_load(path.read_text())
    path.write_text(yaml.safe_dump(old_layout(values)))


def test_old_run_directories_resume_and_report(point_demos, tmp_path, monkeypatch):
    # a MoDem run killed after its second checkpoint, then its config rewritten in the old layout
    modem = tmp_path / "old-modem"
    cfg = from_dict({**MODEM_RUN, "demo_dir": point_demos, "run_dir": str(modem)})
    count = {"n": 0}
    original = Runner.checkpoint

    def checkpoint_then_die(self):
        original(self)
        count["n"] += 1
        if count["n"] == 2:
            raise Killed

    with monkeypatch.context() as m:
        m.setattr(Runner, "checkpoint", checkpoint_then_die)
        with pytest.raises(Killed):
            train(cfg, log=lambda _: None)
    rewrite_as_old(modem)
    assert "dapg_step_size" in (modem / "config.yaml").read_text()
    resume_run(modem, log=lambda _: None)
    with (modem / "eval.csv").open() as f:
        assert [int(r["step"]) for r in csv.DictReader(f)] == [0, 40, 80, 120]
    # a complete DAPG run in the old layout, with a non-default DAPG setting
    dapg = tmp_path / "old-dapg"
    train(replace(from_dict(DAPG_RUN), run_dir=str(dapg)), log=lambda _: None)
    rewrite_as_old(dapg)
    resume_run(dapg, log=lambda _: None)  # complete: read, nothing to do
    assert main(["eval", f"checkpoint={dapg}", "episodes=1"]) == 0
    text = write_report([str(tmp_path)], tmp_path / "report")
    assert "dapg" in text and "modem" in text
    with (tmp_path / "report" / "tasks.csv").open() as f:
        methods = {r["method"] for r in csv.DictReader(f)}
    assert any(m.startswith("dapg") for m in methods)
    assert any(m.startswith("modem") for m in methods)
