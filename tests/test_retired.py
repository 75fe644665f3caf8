"""Retired settings and bundles (issue 49): gone from the code, the help and the README; the
runs made with them still report and evaluate, and refuse to resume in one line."""

from __future__ import annotations

import re
import shutil
from dataclasses import fields
from pathlib import Path

import pytest
from omegaconf import OmegaConf

from modem.config.retired import RETIRED_REMEDIES, RETIRED_SETTINGS, used_retired
from modem.config.train import REMEDIES, TrainConfig, from_dict, to_dict
from modem.errors import ModemUserError
from tiny import TINY_RUN

ROOT = Path(__file__).resolve().parents[1]
ARCHIVE = ROOT / "docs" / "results" / "runs"
# the one line of src/ that names a retired setting outside modem.config.retired: a checkpoint
# key, kept so that older checkpoints load
CHECKPOINT_KEY_LINE = 'CHECKPOINT_KEY = "handover_gate"'


def _mentions(text: str, name: str) -> bool:
    return re.search(rf"(?<![\w.]){re.escape(name)}(?!\w)", text) is not None


def test_retired_settings_are_gone_from_the_code_the_help_and_the_readme():
    from modem.cli import command_help

    assert not {f.name for f in fields(TrainConfig)} & set(RETIRED_SETTINGS)
    assert not set(REMEDIES) & set(RETIRED_REMEDIES)
    sources = [p for p in (ROOT / "src").rglob("*.py") if p.name != "retired.py"]
    assert sources
    for path in sources:
        lines = [line for line in path.read_text().splitlines() if CHECKPOINT_KEY_LINE not in line]
        text = "\n".join(lines)
        named = [name for name in RETIRED_SETTINGS if _mentions(text, name)]
        assert not named, f"{path.relative_to(ROOT)} names retired settings {named}"
    help_text = command_help(("train",))
    readme = (ROOT / "README.md").read_text()
    for name in RETIRED_SETTINGS:
        assert not _mentions(help_text, name) and not _mentions(readme, name), name
    for bundle in RETIRED_REMEDIES:
        named = re.compile(rf"remedies={bundle}(?![\w-])")
        assert not named.search(help_text) and not named.search(readme), bundle


def test_the_help_lists_the_research_settings_apart_and_at_most_60_in_its_main_part():
    from modem.cli import command_help

    text = command_help(("train",))
    main, research = text.split("\nresearch settings", 1)
    research = research.split("\nthe baselines' own settings", 1)[0]
    keys = re.compile(r"^  ([a-z_]+)=", re.MULTILINE)
    assert len(keys.findall(main)) <= 60
    assert {"freeze_pretrain", "ibrl", "handover_validation", "bc_weight"} <= set(
        keys.findall(research)
    )
    assert "remedies" in keys.findall(main) and "task" in keys.findall(main)


def test_a_setting_retired_on_the_command_line_says_so():
    from modem.config import compose

    with pytest.raises(ModemUserError, match=r"handover_evidence .* was retired on 2026-12-23"):
        compose("train", ["handover_evidence=true"])


def archived_pair(tmp_path: Path, name: str, retired: str, other: str):
    """Copies of run ``name`` of the archived sweeps ``retired`` and ``other`` under
    tmp_path/runs: the retired run's path and saved config, and each MoDem run's report label."""
    from modem.report import find_runs, method_labels

    for sweep in (retired, other):
        shutil.copytree(ARCHIVE / sweep / name, tmp_path / "runs" / sweep / name)
    run = tmp_path / "runs" / retired / name
    saved = OmegaConf.to_container(OmegaConf.load(run / "config.yaml"))
    runs = find_runs([tmp_path / "runs"])
    labels = {r.path: label for r, label in zip(runs, method_labels(runs), strict=True)
              if r.algo != "bc-policy"}  # fmt: skip
    return run, saved, labels


def test_an_archived_run_of_a_retired_bundle_still_reports(tmp_path):
    """Copies of two archived runs of one task and seed, one made with remedies=vetted
    (handover_evidence and its parts), one with remedies=anchored: modem report reads both,
    names each by its bundle, and a new run refuses the retired one's settings."""
    from modem.report import write_report

    name = "seed=1,task=mw-reach-wall"
    vetted, saved, labels = archived_pair(tmp_path, name, "quick-vetted", "heldout2-quick")
    assert "handover_evidence" in used_retired(saved)
    assert labels == {
        vetted: "modem remedies=vetted",
        tmp_path / "runs" / "heldout2-quick" / name: "modem remedies=anchored",
    }
    write_report([str(tmp_path / "runs")], tmp_path / "out", x="interaction")
    assert "modem remedies=vetted" in (tmp_path / "out" / "report.md").read_text()
    with pytest.raises(ModemUserError, match="this run used handover_evidence, a setting retired"):
        from_dict(saved)


def test_a_run_with_retired_settings_evaluates_and_refuses_to_resume(tmp_path, demo_cache):
    """A run whose config.yaml carries retired settings (as one made before 2026-12-23 does):
    modem eval and modem diagnose read it, saying what they ignore; resuming it refuses in one
    line."""
    from modem.diagnose import diagnose
    from modem.entry import evaluate_checkpoint, train

    cfg = TrainConfig(**{**TINY_RUN, "steps": 200}, run_dir=str(tmp_path / "r"))
    run = train(cfg, log=lambda _: None)
    saved = {**to_dict(cfg), "mix_draw": "systematic", "conservative": 0.5, "q_pairs": 1}
    OmegaConf.save(OmegaConf.create(saved), run / "config.yaml")
    lines: list[str] = []
    result = evaluate_checkpoint(run, episodes=1, log=lines.append)
    assert 0.0 <= result["success"] <= 1.0
    assert any("used mix_draw, conservative, retired since" in line for line in lines)
    lines.clear()
    assert diagnose(run, states=10, episodes=0, log=lines.append)["step"] == 200
    assert any("used mix_draw, conservative, retired since" in line for line in lines)
    with pytest.raises(ModemUserError, match="used mix_draw, a setting retired on 2026-12-23"):
        train(TrainConfig(resume=str(run)), log=lambda _: None)


def test_an_archived_run_of_the_retired_guard_still_reports(tmp_path):
    """remedies=anchored-guard (handover_guard, retired the day it was made): its archived runs
    report under the bundle's name, and a new run refuses the setting."""
    name = "seed=1,task=mw-soccer"
    guarded, saved, labels = archived_pair(tmp_path, name, "heldout-guard", "quick-utd2")
    assert used_retired(saved) == ["handover_guard"]
    assert labels == {
        guarded: "modem remedies=anchored-guard",
        tmp_path / "runs" / "quick-utd2" / name: "modem remedies=anchored",
    }
    with pytest.raises(ModemUserError, match="this run used handover_guard, a setting retired"):
        from_dict(saved)
