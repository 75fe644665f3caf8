"""What validation costs (issue 47): handover_validation_cost=lean (validate every 2nd
evaluation where the training episodes make a win possible, stop once the decision is made),
the recommended bundle's, and its budget."""

from __future__ import annotations

import pytest

from modem.agent.handover import VALIDATION_COSTS, ValidationHandover
from modem.config.train import TrainConfig, check
from modem.errors import ModemUserError
from modem.runner import EvalEpisodes
from tiny import TINY_RUN

TINY = {**TINY_RUN, "eval_episodes": 2}


def lean(**kw) -> ValidationHandover:
    return ValidationHandover(episodes=20, keep="best", **{**VALIDATION_COSTS["lean"], **kw})


def test_futility_stops_only_where_no_outcome_of_the_rest_could_deploy_the_planner():
    gate = lean(pilot=0)
    gate.bc = (0.5, 0.0)
    # 10 / 20 against 10 / 20 is no win; 15 / 20 passes at alpha 0.2 (p ~ 0.05)
    assert gate.futile(0, 10)  # at most 10 / 20
    assert not gate.futile(5, 10)  # 15 / 20 still possible
    assert gate.stop_after(0, 10) and not gate.stop_after(5, 10)
    assert not gate.stop_after(0, 7)  # not at a stage's end
    gate.best = (0.9, 0.0)  # a kept snapshot at 18 / 20: 17 / 20 could no longer replace it
    assert gate.futile(7, 10) and not gate.futile(8, 10)
    assert gate.stop_after(20, 20)  # all N run


def test_the_pilot_stops_unless_it_beats_the_bc_policys_validation():
    gate = lean(stage=0)
    gate.bc = (0.4, 0.0)
    assert gate.stop_after(2, 5)  # 0.4: not above
    assert not gate.stop_after(3, 5)  # 0.6
    gate.planner, gate.planner_episodes = (0.4, 0.0), 5
    assert gate.stopped_early and not gate.planner_better() and not gate.consider(100)


def test_lean_validates_every_second_evaluation_where_the_training_episodes_allow_a_win():
    gate = lean()
    assert [gate.validates_now() for _ in range(2)] == [False, False]  # no planner episodes
    for success in (1, 1, 0, 1, 0):
        gate.record_training(bc=False, success=bool(success))
    for success in (1, 0, 0, 1, 0, 1, 0):  # the BC controller's last 5: 0.4
        gate.record_training(bc=True, success=bool(success))
    assert list(gate.bc_train) == [0.0, 1.0, 0.0, 1.0, 0.0] and gate.screen_passes()  # 0.6
    assert [gate.validates_now() for _ in range(4)] == [True, False, True, False]
    gate.record_training(bc=True, success=True)  # BC 0.6: the planner is not 0.1 ahead
    assert not gate.screen_passes() and not gate.validates_now() and not gate.validates_now()
    state = gate.state_dict()
    again = lean()
    again.load_state_dict(state)
    assert (again.evaluations, list(again.bc_train)) == (gate.evaluations, list(gate.bc_train))
    full = ValidationHandover(episodes=20)
    assert all(full.validates_now() for _ in range(3))  # full: every evaluation
    assert full.layouts_first() == 0 and lean().layouts_first() == 0
    fresh = lean()
    fresh.rounds = 2
    assert fresh.layouts_first() == 40  # each round on layouts of its own


def test_bad_validation_cost_settings_say_what_to_do():
    with pytest.raises(ModemUserError, match="handover_validation_cost='cheap' is not allowed"):
        check(TrainConfig(handover_validation_cost="cheap"))
    with pytest.raises(ModemUserError, match="set handover_validation=N too"):
        check(TrainConfig(handover_validation_cost="lean"))


def test_a_lean_validation_runs_in_stages_and_stops_once_decided(tmp_path, demo_cache,
                                                                  monkeypatch):  # fmt: skip
    import modem.trainer
    from modem.trainer import Trainer

    cfg = TrainConfig(**TINY, handover_validation=20, handover_validation_keep="best",
                      handover_validation_cost="lean", mix_steps=200,
                      bc_centre_std=0.0)  # fmt: skip
    trainer = Trainer(cfg, tmp_path / "r", log=lambda _: None)
    gate = trainer.agent.gate
    calls = []

    def fake_eval(agent, envs, cfg, step, episodes, *, layouts, first, **_):
        calls.append((gate.forced, first, episodes))
        wins = 0.5 if gate.forced == "bc" else 0.2
        return EvalEpisodes([wins] * episodes, [-50.0] * episodes, [], 100 * episodes)

    monkeypatch.setattr(modem.trainer, "eval_episodes", fake_eval)
    trainer.validate(100, gate)
    assert calls == []  # no planner episodes yet
    for _ in range(5):
        gate.record_training(bc=False, success=True)
    trainer.validate(200, gate)  # the 2nd evaluation: not due
    assert calls == [] and trainer.progress.validation_steps == 0
    trainer.validate(300, gate)  # BC once, then a pilot of 5 that does not beat it
    assert calls == [("bc", 0, 20), ("planner", 0, 5)]
    assert gate.planner_episodes == 5 and not gate.deploys_planner()
    assert trainer.progress.validation_steps == 2500
    assert gate.eval_columns()["validated"] == 1.0


def test_the_recommended_bundle_validates_lean_and_old_runs_read_as_they_ran():
    """remedies=validated-best (the quick preset's) pays the lean rule's cost; a run saved
    before the setting existed read the full rule, and reads as it ran."""
    from modem.config.train import apply_preset, from_dict, to_dict

    cfg = apply_preset(TrainConfig(remedies="validated-best"), {"remedies"})
    assert cfg.handover_validation_cost == "lean"
    assert apply_preset(TrainConfig(preset="quick"), {"preset"}).handover_validation_cost == "lean"
    assert apply_preset(TrainConfig(remedies="validated-best", handover_validation_cost="full"),
                        {"remedies", "handover_validation_cost"}
                        ).handover_validation_cost == "full"  # fmt: skip
    saved = to_dict(cfg)
    del saved["handover_validation_cost"]
    assert from_dict(saved).handover_validation_cost == "full"


def test_validation_by_return_is_welchs_test_on_the_mean_returns():
    """metric=return (DMControl, gym: tasks): the planner deploys where its mean return is
    higher beyond noise (one-sided Welch t-test at alpha)."""
    from modem.agent.handover import return_p_value

    assert return_p_value((100.0, 10.0, 20), (50.0, 10.0, 20)) < 1e-6
    assert return_p_value((50.0, 10.0, 20), (100.0, 10.0, 20)) > 1 - 1e-6
    assert return_p_value((51.0, 10.0, 20), (50.0, 10.0, 20)) > 0.3  # within noise
    assert return_p_value((60.0, 0.0, 5), (50.0, 0.0, 5)) == 0.0  # no spread at all
    gate = ValidationHandover(episodes=20, keep="best", metric="return")
    gate.bc, gate.bc_std = (0.0, 50.0), 10.0
    gate.planner, gate.planner_std, gate.planner_episodes = (0.0, 58.0), 10.0, 20
    assert gate.p_value() < 0.2 and gate.consider(100) and gate.best_std == 10.0
    assert gate.deploys_planner()
    gate.planner, gate.planner_std = (0.0, 55.0), 10.0  # ahead of BC, below the kept one
    assert gate.planner_better() and not gate.consider(200) and gate.best_step == 100
    assert not gate.futile(0, 10)  # returns are unbounded: never futile
    gate.pilot = 5
    assert gate.pilot_trails([50.0] * 5) and not gate.pilot_trails([51.0] * 5)
    for ret in (10.0, 30.0):
        gate.record_training(bc=False, success=False, episode_return=ret)
    gate.screen = 5
    gate.record_training(bc=False, success=False, episode_return=60.0)
    gate.record_training(bc=True, success=False, episode_return=50.0)
    assert gate.screen_passes()  # 60 >= 50 (no margin on returns)


def test_a_run_saved_with_the_retired_validation_as_training_reads_and_refuses_to_run(tmp_path):
    """handover_validation_train (retired 2026-12-23): at its off value a saved run reads as
    if it never existed; one that used it reads for report and eval, and resuming it says
    why not in one line."""
    from modem.config.train import from_dict, to_dict
    from modem.runlog import read_config

    saved = to_dict(TrainConfig())
    assert from_dict({**saved, "handover_validation_train": False}) == TrainConfig()
    used = {**saved, "handover_validation_train": True}
    with pytest.raises(ModemUserError, match="used handover_validation_train, a setting retired"):
        from_dict(used)
    assert from_dict(used, retired="drop") == TrainConfig()
    from omegaconf import OmegaConf

    OmegaConf.save(OmegaConf.create(used), tmp_path / "config.yaml")
    assert read_config(tmp_path, retired="drop") == TrainConfig()
    with pytest.raises(ModemUserError, match="resumes only with a checkout from before"):
        read_config(tmp_path)
