"""The remedies of issue 11, each on its own: policy-centred planning, the handover schedule,
the BC-centred planner, IBRL's choice (acting and TD target), the TD3+BC term and its
encoder variant, freezing during model pretraining, and their config checks."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
import torch
from torch import nn

from batches import random_batch
from modem.agent.agent import AgentConfig, AnchorConfig, TDMPCAgent
from modem.agent.losses import LossWeights, policy_loss, tdmpc_loss
from modem.agent.planner import MPPIPlanner, PlannerConfig
from modem.agent.world_model import ModelSizes
from modem.config.train import TrainConfig, check
from modem.errors import ModemUserError
from modem.runner import EvalEpisodes
from tiny import TINY_RUN

SIZES = ModelSizes(latent_dim=16, mlp_dim=64, enc_dim=32, num_channels=8)


def make_agent(anchor: AnchorConfig | None = None, **planner) -> TDMPCAgent:
    cfg = AgentConfig(
        sizes=SIZES,
        planner=PlannerConfig(samples=64, elites=8, iterations=2, **planner),
        anchor=anchor or AnchorConfig(),
    )
    return TDMPCAgent(action_dim=2, image_channels=None, image_size=None, state_dim=3, config=cfg)


class ConstantPolicy(nn.Module):
    """A latent model whose policy always outputs ``action`` (plus its clipped noise), with a
    static latent, zero reward and Q = 0."""

    def __init__(self, action: torch.Tensor):
        super().__init__()
        self.action = action

    def next(self, z, a):
        return z, torch.zeros(z.shape[0], 1)

    def q(self, z, a):
        zero = torch.zeros(z.shape[0], 1)
        return zero, zero

    def pi(self, z, std=0.0, noise=None):
        mu = self.action.expand(z.shape[0], -1)
        if std > 0:
            noise = torch.randn_like(mu) if noise is None else noise
            mu = (mu + (noise * std).clamp(-0.3, 0.3)).clamp(-1, 1)
        return mu


# -- policy-centred sampling (MoDem-V2) ------------------------------------------------------
def test_policy_centred_samples_are_policy_rollouts_with_small_noise():
    centre = torch.tensor([0.5, -0.2])
    cfg = PlannerConfig(samples=2000, elites=16, iterations=1, centre="policy", centre_std=0.1)
    planner = MPPIPlanner(ConstantPolicy(centre), 2, cfg, torch.Generator().manual_seed(0))
    torch.manual_seed(0)
    samples = planner.policy_rollouts(torch.zeros(1, 4), cfg.samples, 3, cfg.centre_std)
    assert samples.shape == (3, 1, 2000, 2)
    assert torch.allclose(samples.mean(dim=2), centre.expand(3, 1, 2), atol=0.01)
    assert torch.allclose(samples.std(dim=2), torch.full((3, 1, 2), 0.1), atol=0.01)
    # the planned action is one of those samples: near the policy, never N(0, 2) far away
    planner.record_stats = True
    for _ in range(10):
        action = planner.plan(torch.zeros(4), step=0, first=True, eval_mode=True)
        assert (action - centre).abs().max() <= 0.3 + 1e-6
    assert planner.last_stats["chosen_from_policy"] == 1.0


def test_the_default_planner_samples_around_zero_with_std_two():
    centre = torch.tensor([0.5, -0.2])
    cfg = PlannerConfig(samples=512, elites=64, iterations=1, policy_fraction=0.0)
    planner = MPPIPlanner(ConstantPolicy(centre), 2, cfg, torch.Generator().manual_seed(0))
    planner.record_stats = True
    planner.plan(torch.zeros(4), step=0, first=True, eval_mode=True)
    assert planner.last_stats["elite_from_policy"] == 0.0
    assert planner.last_stats["value_std"] == 0.0  # Q = 0 and reward = 0: every value equal


# -- the handover schedule and the BC-centred planner ----------------------------------------
def test_mix_schedule_values():
    anchor = AnchorConfig(mix_start=1000, mix_steps=4000)
    assert anchor.planner_probability(0) == 0.0
    assert anchor.planner_probability(1000) == 0.0
    assert anchor.planner_probability(3000) == pytest.approx(0.5)
    assert anchor.planner_probability(5000) == 1.0
    assert anchor.planner_probability(10**6) == 1.0
    assert AnchorConfig().planner_probability(0) == 1.0  # off: always the learned planner
    assert not AnchorConfig().needs_bc_model


def test_before_the_handover_every_action_is_the_bc_centred_planners():
    agent = make_agent(AnchorConfig(mix_start=1000, mix_steps=1000, bc_centre_std=0.05))
    bc = agent.snapshot_bc()
    with torch.no_grad():  # a BC policy with a clear constant action
        bc.policy[-1].weight.zero_()
        bc.policy[-1].bias.copy_(torch.tensor([1.0, -0.5]))
    target = torch.tanh(torch.tensor([1.0, -0.5]))
    obs = [{"state": np.random.default_rng(i).normal(size=3).astype(np.float32)} for i in range(6)]
    actions = agent.act_batch(obs, step=500, first=True, eval_mode=True)
    assert np.abs(actions - target.numpy()).max() <= 0.3  # candidates: BC action + 0.05 noise
    assert agent.last_decision["bc_centred"] == 1.0
    # after the handover the learned (untrained) planner acts: far from the BC action
    actions = agent.act_batch(obs, step=5000, first=True, eval_mode=True)
    assert agent.last_decision["bc_centred"] == 0.0
    assert np.abs(actions - target.numpy()).max() > 0.3


def test_bc_centred_planner_prefers_the_higher_q_candidate():
    agent = make_agent(AnchorConfig(mix_steps=1, bc_centre_std=0.3))
    agent.model.q = lambda z, a: (a[:, :1], a[:, :1])  # Q rises with the first action dim
    z = torch.zeros(200, SIZES.latent_dim)
    bc_action = torch.zeros(200, 2)
    out = agent.bc_centred(z, bc_action, step=0, eval_mode=True)
    assert out[:, 0].mean() > 0.2  # elites are the candidates with the larger first dim
    assert out[:, 1].abs().mean() < 0.3


# -- IBRL ------------------------------------------------------------------------------------
def test_ibrl_takes_the_action_with_the_higher_target_q():
    agent = make_agent(AnchorConfig(ibrl=True))
    bc = agent.snapshot_bc()
    with torch.no_grad():
        bc.policy[-1].weight.zero_()
        bc.policy[-1].bias.copy_(torch.tensor([3.0, 3.0]))  # tanh -> ~(0.995, 0.995)
    obs = [{"state": np.zeros(3, np.float32)}]
    agent.target.q = lambda z, a: (a.sum(-1, keepdim=True),) * 2  # larger actions are better
    action = agent.act_batch(obs, step=0, first=True, eval_mode=True)
    assert np.allclose(action, np.tanh(3.0)) and agent.last_decision["ibrl_bc"] == 1.0
    agent.target.q = lambda z, a: (-a.sum(-1, keepdim=True),) * 2  # now smaller are better
    action = agent.act_batch(obs, step=0, first=True, eval_mode=True)
    assert not np.allclose(action, np.tanh(3.0)) and agent.last_decision["ibrl_bc"] == 0.0


def test_ibrl_bootstrap_takes_the_better_of_policy_and_bc_action():
    agent = make_agent()
    bc = agent.snapshot_bc()
    with torch.no_grad():
        bc.policy[-1].weight.zero_()
        bc.policy[-1].bias.fill_(20.0)  # BC action = (1, 1): the best under this Q
    target = agent.target
    target.q_all = lambda z, a: torch.stack([a.sum(-1, keepdim=True)] * 2)
    b = random_batch(h=3, b=8)._replace(reward=torch.zeros(3, 8))
    w = LossWeights()
    # the online Q heads start at zero, so the value loss is sum_t rho^t 2 td_t^2
    _, _, _, logs = tdmpc_loss(agent.model, target, b, w, bc_model=bc)
    rho = sum(w.rho**t for t in range(3))
    assert logs["value_loss"] == pytest.approx(2 * (w.gamma * 2.0) ** 2 * rho, rel=1e-4)
    _, _, _, plain = tdmpc_loss(agent.model, target, b, w)  # pi(z') is worse than (1, 1)
    assert plain["value_loss"] < logs["value_loss"]


# -- the BC terms ----------------------------------------------------------------------------
def test_td3bc_term_reaches_only_the_policy_and_pulls_it_to_the_demo_actions():
    agent = make_agent()
    model = agent.model
    b = random_batch(h=3, b=16)
    _, _, latents, _ = tdmpc_loss(model, agent.target, b)
    demo = (latents[0][:8], b.action[0, :8])
    model.zero_grad(set_to_none=True)
    loss, logs = policy_loss(model, latents, demo=demo, bc_weight=1.0)
    loss.backward()
    grads = {n for n, p in model.named_parameters() if p.grad is not None}
    assert grads and all(n.startswith("policy.") for n in grads)
    assert {"policy_q_loss", "policy_bc_loss"} <= set(logs)
    # many steps of the BC-weighted loss fit the demo actions (Q is zero-initialised: flat)
    optim = torch.optim.Adam(model.policy.parameters(), lr=1e-2)
    before = logs["policy_bc_loss"]
    for _ in range(200):
        loss, logs = policy_loss(model, latents, demo=demo, bc_weight=1.0)
        optim.zero_grad()
        loss.backward()
        optim.step()
    assert logs["policy_bc_loss"] < 0.1 * before


def test_update_with_frozen_encoder_and_policy_trains_only_the_rest():
    agent = make_agent()
    before = {k: v.clone() for k, v in agent.model.state_dict().items()}
    b = random_batch(h=3, b=16)
    for _ in range(3):
        agent.update(b, n_demo=8, train_encoder=False, train_policy=False)
    after = agent.model.state_dict()
    for k, v in before.items():
        same = torch.equal(after[k], v)
        assert same == (k.startswith(("encoder.", "policy."))), k
    # and the encoder trains again afterwards (Adam keeps no stale state for it)
    agent.update(b, n_demo=8)
    assert not torch.equal(agent.model.state_dict()["encoder.state.0.weight"],
                           before["encoder.state.0.weight"])  # fmt: skip


# -- config ----------------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("changes", "message"),
    [
        ({"plan_centre": "bc"}, "plan_centre='bc' is not allowed"),
        ({"plan_centre_std": 0.0}, "plan_centre_std=0.0 is not allowed"),
        ({"bc_weight": -1.0}, "bc_weight=-1.0 is not allowed"),
        ({"mix_start": -5, "mix_steps": 10}, "mix_start=-5 is not allowed"),
        ({"algo": "tdmpc", "demos": 0, "ibrl": True}, "ibrl need(s) the BC policy of phase 1"),
        ({"algo": "tdmpc-demos", "freeze_pretrain": True}, "freeze_pretrain need(s)"),
        ({"algo": "tdmpc-demos", "bc_weight": 0.4}, "bc_weight > 0 needs demo batches"),
        ({"mix_unit": "hour"}, "mix_unit='hour' is not allowed"),
        ({"handover_validation": -1}, "handover_validation=-1 is not allowed"),
        ({"handover_validation_alpha": 0.1}, "is a part of handover_validation: set"),
        ({"handover_validation_keep": "best"}, "is a part of handover_validation: set"),
        ({"handover_validation_cost": "lean"}, "is a part of handover_validation: set"),
        ({"handover_validation_cost": "cheap"}, "handover_validation_cost='cheap' is not allowed"),
        (
            {
                "handover_validation": 5,
                "mix_steps": 100,
                "bc_centre_std": 0.0,
                "handover_validation_keep": "first",
            },
            "handover_validation_keep='first' is not allowed; use last or best",
        ),
        ({"handover_validation": 5}, "handover_validation=5 chooses between the frozen BC"),
        (
            {
                "handover_validation": 5,
                "mix_steps": 100,
                "bc_centre_std": 0.0,
                "handover_validation_alpha": 0.0,
            },
            "handover_validation_alpha=0.0 is not allowed: it is the level of the test",
        ),
        (
            {"handover_validation": 5, "mix_steps": 100, "bc_centre_std": 0.1},
            "validates the BC controller once, which is right only for one that does not change",
        ),
    ],
)
def test_remedy_config_errors(changes, message):
    with pytest.raises(ModemUserError, match=message.replace("(", r"\(").replace(")", r"\)")):
        check(replace(TrainConfig(), **changes))


def test_paper_defaults_have_every_remedy_off():
    cfg = TrainConfig()
    assert not cfg.freeze_pretrain and cfg.plan_centre == "zero" and not cfg.ibrl
    assert cfg.bc_weight == 0.0 and cfg.mix_steps == 0 and cfg.handover_validation == 0


def test_with_bc_centre_std_zero_the_bc_policy_itself_acts_before_the_handover():
    agent = make_agent(AnchorConfig(mix_start=100, mix_steps=100, bc_centre_std=0.0, ibrl=True))
    bc = agent.snapshot_bc()
    obs = [{"state": np.random.default_rng(i).normal(size=3).astype(np.float32)} for i in range(4)]
    with torch.no_grad():
        expected = bc.pi(bc.encode(None, torch.from_numpy(np.stack([o["state"] for o in obs]))))
    actions = agent.act_batch(obs, step=50, first=True, eval_mode=True)
    assert np.array_equal(actions, expected.numpy())  # exactly the BC policy in evaluation
    noisy = agent.act_batch(obs, step=50, first=True, eval_mode=False)
    assert 0 < np.abs(noisy - expected.numpy()).max() < 0.6  # plus exploration noise


@pytest.mark.parametrize("bc_noise, expected_std", [(None, 0.1), (0.05, 0.05), (0.0, 0.0)])
def test_bc_noise_sets_the_bc_controllers_training_noise(bc_noise, expected_std):
    """None: the planner's min_std schedule (0.1 at its start); a number: that std; evaluation
    stays noise-free."""
    anchor = AnchorConfig(mix_start=100, mix_steps=100, bc_centre_std=0.0, bc_noise=bc_noise)
    agent = make_agent(anchor, min_std_start=0.1, min_std_end=0.1)
    bc = agent.snapshot_bc()
    rng = np.random.default_rng(0)
    obs = [{"state": rng.normal(size=3).astype(np.float32) * 0.1} for _ in range(2000)]
    with torch.no_grad():
        clean = bc.pi(bc.encode(None, torch.from_numpy(np.stack([o["state"] for o in obs]))))
    noisy = agent.act_batch(obs, step=50, first=True, eval_mode=False)
    assert np.std(noisy - clean.numpy()) == pytest.approx(expected_std, abs=0.005)
    assert np.array_equal(agent.act_batch(obs, step=50, first=True, eval_mode=True), clean.numpy())


def test_bad_bc_noise_is_refused():
    with pytest.raises(ModemUserError, match=r"bc_noise=2\.0 is not allowed"):
        check(TrainConfig(bc_noise=2.0))


def test_remedies_anchored_sets_the_bundle_under_your_own_settings():
    from modem.config.train import apply_preset

    cfg = apply_preset(TrainConfig(remedies="anchored", steps=6000, seed_steps=1000), set())
    assert cfg.freeze_pretrain and cfg.plan_centre == "policy" and cfg.ibrl
    assert cfg.bc_weight == 10.0 and cfg.bc_centre_std == 0.0
    assert cfg.mix_steps == 5000 and cfg.mix_unit == "episode"  # over the rest of the run
    check(cfg)
    mine = apply_preset(TrainConfig(remedies="anchored", bc_weight=2.5, mix_steps=7),
                        {"remedies", "bc_weight", "mix_steps"})  # fmt: skip
    assert mine.bc_weight == 2.5 and mine.mix_steps == 7 and mine.ibrl
    with pytest.raises(ModemUserError, match="remedies='best' is not allowed"):
        apply_preset(TrainConfig(remedies="best"), {"remedies"})
    with pytest.raises(ModemUserError, match="remedies=anchored is for algo=modem"):
        apply_preset(TrainConfig(remedies="anchored", algo="tdmpc"), {"remedies", "algo"})
    best = apply_preset(TrainConfig(remedies="validated-best", steps=6000, seed_steps=1000), set())
    assert best == replace(cfg, remedies="validated-best", handover_validation=20,
                           handover_validation_keep="best",
                           handover_validation_cost="lean")  # fmt: skip
    check(best)
    # the retired bundles: a new run refuses them in one line; their runs keep their names
    from modem.config.train import KNOWN_REMEDIES

    for name in ("evidence", "guarded", "vetted", "validated"):
        with pytest.raises(ModemUserError, match=f"remedies={name} is retired.*validated-best"):
            apply_preset(TrainConfig(remedies=name), {"remedies"})
        assert name in KNOWN_REMEDIES


# -- in the trainer --------------------------------------------------------------------------
TINY = {**TINY_RUN, "eval_episodes": 2}


def test_freeze_pretrain_keeps_the_bc_policy_through_phase_2(tmp_path, demo_cache):
    from tqdm import tqdm

    from modem.trainer import Trainer

    trainer = Trainer(TrainConfig(**TINY, freeze_pretrain=True), tmp_path / "r")
    trainer.phase_1_pretrain_policy()
    bc = {k: v.clone() for k, v in trainer.agent.model.state_dict().items()}
    with tqdm(disable=True) as bar:
        trainer.phase_2_seed(bar)
    after = trainer.agent.model.state_dict()
    for k, v in bc.items():
        assert torch.equal(after[k], v) == k.startswith(("encoder.", "policy.")), k
    # so the policy after phase 2 evaluates exactly as the BC policy did
    saved = torch.load(tmp_path / "r" / "checkpoint.pt", weights_only=True)
    assert all(torch.equal(saved["bc_model"][k], v) for k, v in bc.items())


def test_an_anchored_run_trains_logs_and_resumes(tmp_path, demo_cache):
    import csv

    from modem.config.train import apply_preset
    from modem.entry import evaluate_checkpoint, resume_run, train

    # the handover drawn per decision (the bundle draws per episode): its two phase-3 episodes
    # then show the clock in their shares of BC actions (~0.75, ~0.25), not one draw each
    keys = {"remedies", "mix_unit"}
    cfg = TrainConfig(**TINY, remedies="anchored", mix_unit="step", run_dir=str(tmp_path / "r"))
    cfg = apply_preset(cfg, keys)
    assert cfg.mix_steps == 200
    run = train(cfg, frozenset(keys))
    with (run / "eval.csv").open() as f:
        evals = list(csv.DictReader(f))
    # right after phase 2 the BC policy itself acts: the same episodes as its own evaluation
    assert evals[0]["phase"] == "bc" and evals[1]["phase"] == "seed"
    assert evals[1]["return"] == evals[0]["return"]
    with (run / "train.csv").open() as f:
        rows = [r for r in csv.DictReader(f) if r["bc_action_share"]]
    shares = [float(r["bc_action_share"]) for r in rows]
    assert shares and shares[0] > shares[-1]  # the handover: fewer BC actions as it goes
    # IBRL's picks of the BC action over the acting controller's: a share of each episode
    # that bc_action_share includes
    for r in rows:
        assert 0 <= float(r["ibrl_bc_share"]) <= float(r["bc_action_share"]) <= 1
    assert resume_run(run) == run  # complete: nothing to do, and the bc_model loads
    assert 0 <= evaluate_checkpoint(run, episodes=1)["success"] <= 1


def test_mix_per_episode_keeps_one_controller_for_the_whole_episode():
    agent = make_agent(AnchorConfig(mix_start=0, mix_steps=200, bc_centre_std=0.0,
                                    mix_unit="episode"))  # fmt: skip
    agent.snapshot_bc()
    obs = [{"state": np.zeros(3, np.float32)} for _ in range(64)]
    agent.act_batch(obs, step=100, first=True, eval_mode=True)  # p(planner) = 0.5
    drawn = agent._episode_bc.clone()
    assert 0 < drawn.float().mean() < 1
    for t in range(1, 5):  # later steps of the episode: the same split, whatever p is now
        agent.act_batch(obs, step=100 + 40 * t, first=False, eval_mode=True)
        assert torch.equal(agent._episode_bc, drawn)
        assert agent.last_decision["bc_centred"] == float(drawn.float().mean())
    agent.act_batch(obs, step=300, first=True, eval_mode=True)  # a new episode: p = 1
    assert agent.last_decision["bc_centred"] == 0.0


def test_validation_handover_deploys_the_better_controller_and_trains_on_the_clock():
    from modem.agent.handover import ValidationHandover

    rule = ValidationHandover(episodes=4, alpha=1.0)  # alpha=1: more successes suffice
    assert rule.planner_probability(0.7, eval_mode=True) == 0.0  # nothing measured: BC
    assert rule.planner_probability(0.7, eval_mode=False) == 0.7  # training: the clock
    rule.bc, rule.planner = (0.5, -60.0), (0.75, -70.0)  # more successes: the planner
    assert rule.planner_probability(0.0, eval_mode=True) == 1.0
    rule.planner = (0.5, -50.0)  # a tie in success: BC, whatever the return
    assert rule.planner_probability(1.0, eval_mode=True) == 0.0
    rule.planner = (0.25, -20.0)  # fewer successes: BC, whatever the return
    assert rule.planner_probability(1.0, eval_mode=True) == 0.0
    rule.forced = "planner"  # a validation of the planner acts with it
    assert rule.planner_probability(0.0, eval_mode=True) == 1.0
    rule.forced = None
    copy = ValidationHandover(episodes=4)
    copy.load_state_dict(rule.state_dict())
    assert (copy.bc, copy.planner) == (rule.bc, rule.planner)
    assert copy.eval_columns()["deployed_planner"] == 0.0
    with pytest.raises(ValueError, match="episodes=0"):
        ValidationHandover(episodes=0)
    with pytest.raises(ValueError, match="alpha=0"):
        ValidationHandover(alpha=0.0)


def test_keep_best_deploys_the_best_validated_planner_so_far():
    from modem.agent.handover import ValidationHandover

    rule = ValidationHandover(episodes=20, keep="best", bc=(0.40, -90.0))
    assert rule.planner_probability(0.0, eval_mode=True) == 0.0  # nothing kept yet: BC
    deployed = []
    for step, planner in ((1000, 0.45), (2000, 0.85), (3000, 0.25), (4000, 0.70), (5000, 0.85)):
        rule.planner = (planner, -80.0)
        deployed.append((rule.consider(step), rule.best_step))
        assert rule.planner_probability(0.0, eval_mode=True) == float(step >= 2000)
    # 0.45: not ahead beyond noise; 0.85 kept; 0.25 and 0.70 (ahead of BC, p 0.03) below it;
    # 0.85 again: as high, and newer, so it replaces the kept one
    assert deployed == [(False, None), (True, 2000), (False, 2000), (False, 2000), (True, 5000)]
    columns = rule.eval_columns()
    assert columns["deployed_planner"] == 1.0 and columns["deployed_step"] == 5000.0
    assert columns["deployed_validation"] == 0.85
    copy = ValidationHandover(episodes=20, keep="best")
    copy.load_state_dict(rule.state_dict())
    assert (copy.best, copy.best_step) == ((0.85, -80.0), 5000)
    last = ValidationHandover(episodes=20, bc=(0.40, -90.0), planner=(0.25, -80.0))
    assert not last.consider(3000) and "deployed_step" not in last.eval_columns()
    assert last.planner_probability(0.0, eval_mode=True) == 0.0  # keep=last: the current one
    old = {"bc": (0.4, -90.0), "planner": (0.5, -80.0)}  # a checkpoint from before the setting
    copy.load_state_dict(old)
    assert copy.best is None and copy.best_step is None
    with pytest.raises(ValueError, match="keep='first'"):
        ValidationHandover(keep="first")


def test_keep_best_evaluates_with_the_kept_weights_and_trains_with_its_own(tmp_path, demo_cache):
    import torch

    from modem.agent.handover import ValidationHandover
    from modem.trainer import Trainer

    cfg = TrainConfig(**TINY, handover_validation=2, handover_validation_keep="best",
                      mix_steps=200, bc_centre_std=0.0)  # fmt: skip
    trainer = Trainer(cfg, tmp_path / "r")
    gate, model = trainer.agent.gate, trainer.agent.model
    assert isinstance(gate, ValidationHandover) and gate.keep == "best"
    own = {k: v.clone() for k, v in model.state_dict().items()}
    kept = {k: v + 1.0 if v.is_floating_point() else v for k, v in own.items()}
    target = {k: v.clone() for k, v in trainer.agent.target.state_dict().items()}
    trainer.deployed_weights = {"model": kept, "target": target}
    with trainer.deployed_planner(gate):  # no planner kept yet: the agent's own weights
        assert all(torch.equal(v, own[k]) for k, v in model.state_dict().items())
    gate.best, gate.best_step = (0.5, -80.0), 100
    with trainer.deployed_planner(gate):
        assert all(torch.equal(v, kept[k]) for k, v in model.state_dict().items())
    assert all(torch.equal(v, own[k]) for k, v in model.state_dict().items())  # back
    saved = trainer.state_dict()
    assert saved["deployed_weights"] is trainer.deployed_weights


def test_a_validated_run_saved_before_the_test_reads_as_the_plain_comparison():
    from modem.config.train import from_dict, to_dict

    saved = to_dict(TrainConfig(handover_validation=20, mix_steps=100, bc_centre_std=0.0))
    assert saved["handover_validation_alpha"] == 0.2  # saved now: the test at 0.2
    assert from_dict(saved).handover_validation_alpha == 0.2
    del saved["handover_validation_alpha"]  # saved before the setting: the plain comparison
    assert from_dict(saved).handover_validation_alpha == 1.0
    assert from_dict(to_dict(TrainConfig())).handover_validation_alpha == 0.2  # not validated


def test_validation_hands_over_only_where_the_planner_is_ahead_beyond_noise():
    from math import comb

    from modem.agent.handover import ValidationHandover, planner_p_value

    def tail(k_planner: int, k_bc: int, n: int, m: int | None = None) -> float:
        """P(planner count >= k_planner | both margins): n planner, m BC episodes."""
        m = n if m is None else m
        k = k_planner + k_bc
        top = min(n, k) + 1
        return sum(comb(n, x) * comb(m, k - x) for x in range(k_planner, top)) / comb(n + m, k)

    for k_planner, k_bc in ((9, 8), (10, 5), (13, 8), (15, 5), (20, 16), (3, 3), (2, 9)):
        p = planner_p_value(k_planner / 20, k_bc / 20, 20)
        assert p == pytest.approx(tail(k_planner, k_bc, 20))  # the planner's side of the test
    for k_planner, k_bc in ((9, 30), (11, 45), (13, 45), (4, 60)):  # BC on 100 layouts
        p = planner_p_value(k_planner / 20, k_bc / 100, 20, 100)
        assert p == pytest.approx(tail(k_planner, k_bc, 20, 100))
    # coffee-push seed 3's 3K: the planner 0.55, the BC policy 0.45 on 20 layouts (p 0.38: BC)
    assert not ValidationHandover(episodes=20, bc=(0.45, 0.0), planner=(0.55, 0.0)).planner_better()
    assert planner_p_value(0.45, 0.40, 20) == pytest.approx(0.5)  # one success more: noise
    rule = ValidationHandover(episodes=20)  # alpha 0.2
    rule.bc = (0.40, -90.0)
    for planner, deployed in ((0.45, 0.0), (0.55, 0.0), (0.65, 1.0), (0.90, 1.0), (0.40, 0.0)):
        rule.planner = (planner, -80.0)
        assert rule.planner_probability(0.0, eval_mode=True) == deployed, planner
        assert rule.eval_columns()["deployed_planner"] == deployed
        assert rule.eval_columns()["validation_p"] == pytest.approx(rule.p_value())
    strict = ValidationHandover(episodes=20, alpha=0.05, bc=rule.bc, planner=(0.65, -80.0))
    assert strict.p_value() == pytest.approx(0.10, abs=0.01)  # the planner at 0.2, BC at 0.05
    assert not strict.planner_better()
    plain = ValidationHandover(episodes=20, alpha=1.0, bc=rule.bc, planner=(0.45, -80.0))
    assert plain.planner_better()  # alpha=1: one success more suffices
    assert math.isnan(ValidationHandover().p_value())  # nothing measured yet


def test_a_validated_run_validates_before_each_evaluation_and_acts_with_the_better(
    tmp_path, demo_cache
):
    import csv

    from modem.agent.handover import planner_p_value
    from modem.config.train import apply_preset
    from modem.entry import train
    from modem.runlog import load_checkpoint, read_config
    from modem.runner import validation_episode_seed
    from tiny import rows

    keys = {"remedies", "handover_validation"}
    cfg = TrainConfig(**TINY, remedies="anchored", handover_validation=2,
                      run_dir=str(tmp_path / "r"))  # fmt: skip
    lines: list[str] = []
    run = train(apply_preset(cfg, keys), frozenset(keys), log=lines.append)
    with (run / "eval.csv").open() as f:
        evals = list(csv.DictReader(f))
    assert evals[0]["phase"] == "bc" and evals[0]["validation_bc"] == ""  # BC: no validation
    later = evals[1:]
    assert later and all(r["validation_planner"] != "" for r in later)
    bc_level = float(evals[0]["success"])
    for r in later:  # each evaluation acts with the controller its validation chose
        val_bc, val_pl = float(r["validation_bc"]), float(r["validation_planner"])
        p = planner_p_value(val_pl, val_bc, 2)  # both on the same 2 layouts
        assert float(r["validation_p"]) == pytest.approx(p)
        ahead = val_pl > val_bc and p <= 0.2
        assert float(r["deployed_planner"]) == float(ahead)
        assert round(val_bc * 2, 6).is_integer()
        if not ahead:  # the frozen BC policy on the evaluation seeds: its level
            assert float(r["success"]) == bc_level
    assert len({r["validation_bc"] for r in later}) == 1  # the frozen BC policy: measured once
    assert sum("validation at step" in line for line in lines) == len(later)
    summary = next(line for line in lines if line.startswith("eval success: BC policy"))
    acted = "the planner" if float(later[-1]["deployed_planner"]) else "the BC policy"
    assert (
        f"last (step {later[-1]['step']}) {float(later[-1]['success']):.2f} with {acted}" in summary
    )
    assert all("over 2 episodes" in line for line in lines if "validation at step" in line)
    gate = load_checkpoint(run / "checkpoint.pt")["handover_gate"]
    assert gate["bc"][0] == float(later[0]["validation_bc"])
    assert gate["planner"][0] == float(later[-1]["validation_planner"])
    assert validation_episode_seed(1, 0) not in (1_000_003, 10**9 + 1000)  # seeds of their own
    # the budget (issue 47): each evaluation row counts the validation run right before it (2
    # BC episodes once, 2 planner episodes each time) and every evaluation episode, 100 steps
    # each on mw-reach (and 2 evaluation episodes)
    length = 100
    for i, r in enumerate(later):
        assert int(r["validation_steps"]) == (2 + 2 * (i + 1)) * length
        assert int(r["interaction_steps"]) == int(r["step"]) + int(r["validation_steps"])
    per_eval = TINY["eval_episodes"] * length
    assert [int(r["eval_steps"]) for r in evals] == [per_eval * (i + 1) for i in range(len(evals))]
    assert evals[0]["validation_steps"] == "0" and evals[0]["interaction_steps"] == "0"
    train_rows = [r for r in rows(run / "train.csv") if r.get("phase") == "interact"]
    last_val = max(int(r["validation_steps"]) for r in later if int(r["step"]) < 300)
    assert int(train_rows[-1]["interaction_steps"]) == int(train_rows[-1]["step"]) + last_val
    assert "budget 300 training + " in summary
    assert f"= {300 + int(later[-1]['validation_steps'])} interaction steps" in summary
    # a run from before these columns: counted from its validation columns, the same numbers
    from modem.budget import STEP_COLUMNS, run_budget
    from modem.report import read_run

    logged = run_budget(run)
    assert not any(b["reconstructed"] for b in logged)
    old = tmp_path / "old"
    old.mkdir()
    (old / "config.yaml").write_text((run / "config.yaml").read_text())
    with (old / "eval.csv").open("w", newline="") as f:
        kept = [c for c in evals[0] if c not in STEP_COLUMNS]
        writer = csv.DictWriter(f, fieldnames=kept, extrasaction="ignore")
        writer.writeheader()
        writer.writerows(evals)
    counted = run_budget(old)
    assert all(b["reconstructed"] for b in counted)
    assert [{k: v for k, v in b.items() if k != "reconstructed"} for b in counted] == [
        {k: v for k, v in b.items() if k != "reconstructed"} for b in logged
    ]
    total = read_run(old, x="interaction")
    assert list(total.steps) == [int(r["interaction_steps"]) for r in later]
    assert list(read_run(old, x="train").steps) == [int(r["step"]) for r in later]
    # resuming a checkpoint saved before the counters counts them from eval.csv
    from modem.trainer import Trainer

    state = load_checkpoint(run / "checkpoint.pt")
    saved = {k: v for k, v in state["progress"].items() if k not in ("validation_steps",
                                                                       "eval_steps")}  # fmt: skip
    resumed = Trainer(read_config(run), run, log=lambda _: None, resume=True)
    progress = resumed.restore_progress(saved)
    resumed.close()
    assert (progress.validation_steps, progress.eval_steps) == (
        state["progress"]["validation_steps"], state["progress"]["eval_steps"])  # fmt: skip
    # modem eval repeats the validation: the frozen BC policy acts without noise or draws
    from modem.entry import evaluate_checkpoint

    quiet = {"log": lambda _: None, "layouts": "validation"}
    bc = evaluate_checkpoint(run, episodes=3, controller="bc", **quiet)
    assert (bc["success"], bc["return"]) == pytest.approx(tuple(gate["bc"]))
    planner = evaluate_checkpoint(run, episodes=2, controller="planner", **quiet)
    assert planner["controller"] == "planner" and 0.0 <= planner["success"] <= 1.0
    with pytest.raises(ModemUserError, match="controller='both' is not allowed"):
        evaluate_checkpoint(run, episodes=1, controller="both")
    with pytest.raises(ModemUserError, match="controller=bc and plan=false are two choices"):
        evaluate_checkpoint(run, episodes=1, controller="bc", plan=False)


def test_a_validated_image_run_validates_on_pixels_and_eval_repeats_it(tmp_path, point_reach_demos):
    """Validation episodes observe what evaluation's do: the quick preset's rule
    (`remedies=validated-best`) on image input (PointReach, 32 px frames and state) validates
    before every evaluation after phase 1, saves its gate, and `modem eval
    layouts=validation controller=bc` repeats the BC side from the checkpoint."""
    from modem.config.train import apply_preset
    from modem.entry import evaluate_checkpoint, train
    from modem.runlog import load_checkpoint
    from tiny import rows

    demos = point_reach_demos(tmp_path / "demos.hdf5", n=2, image_size=32)
    keys = {"remedies", "handover_validation", "handover_validation_cost"}  # at every evaluation
    pixels = {"task": "gym:ModemTestPointReach-v0", "obs": "rgb+state", "steps": 200}
    cfg = TrainConfig(**{**TINY, **pixels}, remedies="validated-best", handover_validation=2,
                      handover_validation_cost="full", demo_dir=str(demos),
                      demo_source="scripted", image_size=32, num_channels=4,
                      run_dir=str(tmp_path / "r"))  # fmt: skip
    cfg = apply_preset(cfg, keys)
    assert cfg.handover_validation_keep == "best"
    lines: list[str] = []
    run = train(cfg, frozenset(keys), log=lines.append)
    evals = rows(run / "eval.csv")
    assert [r["phase"] for r in evals] == ["bc", "seed", "interact"]
    # a gym: task is judged by its return: validation compares returns (Welch's test)
    validations = [line for line in lines if line.startswith("validation at step")]
    assert len(validations) == 2 and all("(alpha 0.2, return)" in v for v in validations)
    kept = [v for v in validations if "planner of step" in v]  # the kept planner, by its return
    assert all("(validated return " in v for v in kept)
    later = evals[1:]
    assert all(r["validation_planner"] != "" and r["validation_bc"] != "" for r in later)
    assert all(float(r["deployed_planner"]) in (0.0, 1.0) for r in later)
    gate = load_checkpoint(run / "checkpoint.pt")["handover_gate"]
    quiet = {"log": lambda _: None, "layouts": "validation"}
    bc = evaluate_checkpoint(run, episodes=2, controller="bc", **quiet)
    assert (bc["success"], bc["return"]) == pytest.approx(tuple(gate["bc"]))


def test_evaluating_never_changes_training(tmp_path, demo_cache):
    """Validation runs the planner on episodes of its own, and evaluation draws from streams
    of its own: a validated run trains exactly as the bundle without validation does (the
    same episodes and losses, row for row), as does one that evaluates more often."""
    import csv

    from modem.config.train import apply_preset
    from modem.entry import train

    def training(name: str, **settings) -> list[dict]:
        settings = {"remedies": "anchored", **settings}
        cfg = TrainConfig(**{**TINY, **settings}, run_dir=str(tmp_path / name))
        keys = set(settings)
        run = train(apply_preset(cfg, keys), frozenset(keys), log=lambda _: None)
        with (run / "train.csv").open() as f:
            rows = list(csv.DictReader(f))
        # the budget column counts the validation episodes too: not training
        return [{k: v for k, v in r.items() if k not in ("steps_per_s", "interaction_steps")}
                for r in rows]  # fmt: skip

    anchored = training("anchored")
    assert any(r["phase"] == "interact" and r["value_loss"] for r in anchored)
    assert training("validated", remedies="anchored", handover_validation=2) == anchored
    kept = training("kept", remedies="anchored", handover_validation=2,
                    handover_validation_keep="best")  # fmt: skip
    assert kept == anchored
    assert training("evaluates-often", eval_every=TINY["eval_every"] // 2) == anchored
    from modem.runlog import load_checkpoint

    with (tmp_path / "kept" / "eval.csv").open() as f:
        evals = [r for r in csv.DictReader(f) if r["phase"] != "bc"]
    assert evals and all("deployed_step" in r for r in evals)
    saved = load_checkpoint(tmp_path / "kept" / "checkpoint.pt")
    deployed = [r for r in evals if float(r["deployed_planner"]) == 1.0]
    assert (saved["deployed_weights"] is not None) == bool(deployed)
    for r in deployed:  # the kept planner is one whose validation the test put ahead
        assert float(r["deployed_validation"]) > float(r["validation_bc"])


def test_modem_eval_of_a_keep_best_run_acts_with_the_kept_planner(tmp_path, demo_cache,
                                                                  monkeypatch):  # fmt: skip
    """controller=run: the kept planner's weights, as the run's evaluation; controller=planner:
    the current ones, as its validation."""
    import torch

    import modem.entry
    from modem.config.train import apply_preset
    from modem.entry import evaluate_checkpoint, train
    from modem.runlog import load_checkpoint

    keys = {"remedies", "handover_validation", "handover_validation_keep"}
    cfg = TrainConfig(**TINY, remedies="anchored", handover_validation=1,
                      handover_validation_keep="best", run_dir=str(tmp_path / "r"))  # fmt: skip
    run = train(apply_preset(cfg, keys), frozenset(keys), log=lambda _: None)
    state = load_checkpoint(run / "checkpoint.pt")
    kept = {k: v + 1.0 if v.is_floating_point() else v for k, v in state["model"].items()}
    state["deployed_weights"] = {"model": kept, "target": state["target"]}
    state["handover_gate"] = {**state["handover_gate"], "best": (1.0, 0.0), "best_step": 100}
    torch.save(state, run / "checkpoint.pt")
    seen = []

    def recorded(agent, *args, **kwargs):
        seen.append({k: v.clone() for k, v in agent.model.state_dict().items()})
        return EvalEpisodes([0.0], [0.0], [], 100)

    monkeypatch.setattr(modem.entry, "eval_episodes", recorded)
    quiet = {"log": lambda _: None}
    evaluate_checkpoint(run, episodes=1, **quiet)
    evaluate_checkpoint(run, episodes=1, controller="planner", **quiet)
    assert all(torch.equal(v, kept[k]) for k, v in seen[0].items())
    assert all(torch.equal(v, state["model"][k]) for k, v in seen[1].items())


def test_eval_controller_bc_is_the_frozen_bc_policy_in_an_ibrl_run(tmp_path, demo_cache):
    """An IBRL run without the handover (mix_steps=0, bc_centre_std 0.1): controller=bc
    acts with the frozen BC policy's own actions, so on the evaluation seeds it gives the
    phase-1 evaluation exactly (the BC policy it froze), not IBRL's choice or BC-centred
    candidates; controller=planner is the learned planner with IBRL's choice."""
    import csv

    from modem.entry import evaluate_checkpoint, train

    cfg = TrainConfig(**TINY, ibrl=True, run_dir=str(tmp_path / "r"))
    assert cfg.mix_steps == 0 and cfg.bc_centre_std > 0
    run = train(cfg)
    with (run / "eval.csv").open() as f:
        bc_row = next(csv.DictReader(f))
    assert bc_row["phase"] == "bc"
    quiet = {"log": lambda _: None}
    bc = evaluate_checkpoint(run, episodes=cfg.eval_episodes, controller="bc", **quiet)
    assert (bc["success"], bc["return"]) == pytest.approx(
        (float(bc_row["success"]), float(bc_row["return"]))
    )
    # the agent modem eval builds: with act_frozen_bc its action is the frozen BC policy's
    from modem.agent.build import build_eval_agent
    from modem.config.train import derive
    from modem.runlog import load_checkpoint, read_config
    from modem.runner import make_eval_envs

    saved = read_config(run)
    env = make_eval_envs(replace(saved, eval_episodes=1))[0]
    d = derive(saved, env.task_spec.suite, env.task_spec.episode_length)
    state_dict = load_checkpoint(run / "checkpoint.pt")
    agent = build_eval_agent(saved, d, env, torch.device("cpu"), state_dict)
    obs, _ = env.reset(seed=0)
    agent.act_frozen_bc = True
    acted = agent.act(obs, step=300, first=True, eval_mode=True)
    rgb, state = agent._obs_tensors(obs)
    frozen = agent.bc_model.pi(agent.bc_model.encode(rgb, state))[0].detach().numpy()
    np.testing.assert_array_equal(acted, frozen)
    learned = agent.model.pi(agent.model.encode(rgb, state))[0].detach().numpy()
    assert not np.array_equal(learned, frozen)  # the learned policy moved on: a real check
    env.close()
