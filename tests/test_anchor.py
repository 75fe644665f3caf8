"""The remedies of issue 11, each on its own: policy-centred planning, the handover schedule,
the BC-centred planner, IBRL's choice (acting and TD target), the TD3+BC term and its
encoder variant, freezing during model pretraining, and their config checks."""

from __future__ import annotations

import math
from collections import deque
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


@pytest.mark.parametrize("std_w, bc_wins", [(0.0, False), (-10.0, True)])
def test_ibrl_with_an_ensemble_compares_the_planners_value_of_every_head(std_w, bc_wins):
    weights = dict(value_min_w=0.0, value_mean_w=1.0, value_std_w=std_w)
    planner = PlannerConfig(samples=64, elites=8, iterations=2, **weights)
    cfg = AgentConfig(sizes=SIZES, q_pairs=2, planner=planner, anchor=AnchorConfig(ibrl=True))
    agent = TDMPCAgent(action_dim=2, image_channels=None, image_size=None, state_dim=3, config=cfg)
    bc = agent.snapshot_bc()
    with torch.no_grad():
        bc.policy[-1].weight.zero_()
        bc.policy[-1].bias.copy_(torch.tensor([3.0, 3.0]))  # tanh -> ~(0.995, 0.995)

    def q_all(z, a):  # the BC action: 0 on every head; any other: mean 1, but the heads disagree
        bc_like = (a.sum(-1, keepdim=True) > 1.9).float()
        spread = torch.tensor([1.0, -1.0, 1.0, -1.0])[:, None, None]
        return (1 - bc_like) * (1 + spread)  # (4, N, 1)

    agent.target.q_all = q_all
    obs = [{"state": np.zeros(3, np.float32)}]
    action = agent.act_batch(obs, step=0, first=True, eval_mode=True)
    assert np.allclose(action, np.tanh(3.0)) == bc_wins
    assert agent.last_decision["ibrl_bc"] == float(bc_wins)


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


def test_ibrl_bootstrap_false_keeps_the_rule_in_acting_only(monkeypatch):
    import modem.agent.agent as agent_module

    seen = []
    real = agent_module.tdmpc_loss

    def spy(*args, bc_model=None, **kwargs):
        seen.append(bc_model)
        return real(*args, bc_model=bc_model, **kwargs)

    monkeypatch.setattr(agent_module, "tdmpc_loss", spy)
    for bootstrap in (True, False):
        agent = make_agent(AnchorConfig(ibrl=True, ibrl_bootstrap=bootstrap))
        agent.snapshot_bc()
        agent.update(random_batch(h=3, b=8))
        assert (seen[-1] is agent.bc_model) == bootstrap  # the TD target's BC proposal
        assert agent.cfg.anchor.needs_bc_model  # acting still compares with the BC action
    with pytest.raises(ModemUserError, match="ibrl_bootstrap=false"):
        check(TrainConfig(ibrl_bootstrap=False))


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


@pytest.mark.parametrize("bc_batch, rows", [("demos", 4), ("all", 16)])
def test_bc_batch_chooses_the_rows_of_the_policys_bc_term(bc_batch, rows):
    agent = make_agent(AnchorConfig(bc_weight=1.0, bc_batch=bc_batch))
    b = random_batch(h=3, b=16)
    with torch.no_grad():  # the BC error the update logs, before its steps change anything
        pi = agent.model.pi(agent.model.encode(None, b.state[0]))
        expected = torch.nn.functional.mse_loss(pi[:rows], b.action[0, :rows])
    _, logs = agent.update(b, n_demo=4)
    assert logs["policy_bc_loss"] == pytest.approx(float(expected), rel=1e-5)


def test_encoder_bc_term_reaches_the_encoder_not_the_dynamics():
    agent = make_agent()
    model = agent.model
    b = random_batch(h=3, b=16)

    def grads(**kw):
        model.zero_grad(set_to_none=True)
        loss, *_ = tdmpc_loss(model, agent.target, b, **kw)
        loss.backward()
        return {n: p.grad.clone() for n, p in model.named_parameters() if p.grad is not None}

    plain = grads()
    with_bc = grads(bc_rows=8, bc_weight=1.0)
    assert not torch.allclose(with_bc["encoder.state.0.weight"], plain["encoder.state.0.weight"])
    for name in ("dynamics.0.weight", "reward.0.weight", "q1.0.weight"):
        assert torch.allclose(with_bc[name], plain[name])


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
        ({"algo": "tdmpc-demos", "bc_weight": 0.4}, "bc_weight > 0 need(s) demo batches"),
        ({"oversample": False, "bc_encoder": 1.0}, "bc_encoder > 0 need(s) demo batches"),
        ({"q_pairs": 0}, "q_pairs=0 is not allowed"),
        ({"bc_batch": "replay", "bc_weight": 1.0}, "bc_batch='replay' is not allowed"),
        ({"bc_batch": "all"}, "which bc_weight=0 turns off: set bc_weight > 0 too"),
        ({"conservative": -1.0}, "conservative=-1.0 is not allowed"),
        ({"mix_unit": "hour"}, "mix_unit='hour' is not allowed"),
        ({"value_std_w": -10.0}, "value_std_w=-10.0 needs an ensemble"),
        ({"handover_gate": True}, "handover_gate=true gates the per-episode handover"),
        ({"handover_gate": True, "mix_steps": 100}, "it needs mix_steps > 0 and mix_unit=episode"),
        ({"handover_evidence": True, "mix_steps": 100}, "handover_evidence=true drives the"),
        ({"handover_validation": -1}, "handover_validation=-1 is not allowed"),
        ({"handover_validation_alpha": 0.1}, "the level of handover_validation's test: set"),
        ({"handover_validation_bc": 100}, "sizes the BC side of handover_validation: set"),
        ({"handover_validation_bc": -1}, "handover_validation_bc=-1 is not allowed"),
        ({"handover_validation_keep": "best"}, "picks the planner that handover_validation"),
        ({"handover_validation_retest": True}, "validates the kept planner again: it needs"),
        (
            {
                "handover_validation": 5,
                "mix_steps": 100,
                "bc_centre_std": 0.0,
                "handover_validation_keep": "first",
            },
            "handover_validation_keep='first' is not allowed: use last",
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
        (
            {
                "handover_validation": 5,
                "handover_gate": True,
                "mix_steps": 100,
                "mix_unit": "episode",
            },
            "handover_validation=5 and handover_gate=true are two rules",
        ),
        (
            {
                "handover_evidence": True,
                "handover_gate": True,
                "mix_steps": 100,
                "mix_unit": "episode",
            },
            "two rules for the same handover",
        ),
        (
            {"handover_evidence": True, "mix_steps": 100, "mix_unit": "episode", "num_envs": 2},
            "handover_evidence=true needs num_envs=1",
        ),
        ({"handover_bc_all": True}, "set handover_evidence=true too"),
        ({"mix_draw": "even"}, "mix_draw='even' is not allowed; use random or systematic"),
        ({"mix_draw": "systematic", "mix_steps": 100}, "mix_draw=systematic spreads the"),
        ({"handover_training": "clock"}, "set handover_evidence=true too, or leave"),
        ({"handover_explore": 0.0}, "set handover_evidence=true too, or leave handover_ex"),
        (
            {
                "handover_evidence": True,
                "mix_steps": 100,
                "mix_unit": "episode",
                "handover_explore": 0.6,
            },
            "handover_explore=0.6 is each controller's least share",
        ),
        (
            {
                "handover_evidence": True,
                "mix_steps": 100,
                "mix_unit": "episode",
                "handover_training": "both",
            },
            "handover_training='both' is not allowed; use evidence or clock",
        ),
        (
            {
                "handover_bc_all": True,
                "handover_evidence": True,
                "mix_steps": 100,
                "mix_unit": "episode",
                "bc_centre_std": 0.0,
            },
            "set bc_noise (a fixed std, e.g. 0.05)",
        ),
        (
            {
                "handover_bc_all": True,
                "handover_evidence": True,
                "mix_steps": 100,
                "mix_unit": "episode",
                "bc_centre_std": 0.1,
                "bc_noise": 0.05,
            },
            "right only for a BC controller that does not change: bc_centre_std=0",
        ),
    ],
)
def test_remedy_config_errors(changes, message):
    with pytest.raises(ModemUserError, match=message.replace("(", r"\(").replace(")", r"\)")):
        check(replace(TrainConfig(), **changes))


def test_paper_defaults_have_every_remedy_off():
    cfg = TrainConfig()
    assert not cfg.freeze_pretrain and cfg.plan_centre == "zero" and not cfg.ibrl
    assert cfg.bc_weight == cfg.bc_encoder == 0.0 and cfg.mix_steps == 0
    assert cfg.q_pairs == 1 and (cfg.value_min_w, cfg.value_mean_w, cfg.value_std_w) == (1, 0, 0)
    assert not cfg.value_clip and cfg.conservative == 0.0 and cfg.bc_batch == "demos"


def test_value_clip_takes_its_range_from_the_tasks_rewards():
    from types import SimpleNamespace

    from modem.agent.build import loss_weights

    clipped = replace(TrainConfig(), value_clip=True)
    sparse = SimpleNamespace(task="mw-coffee-push", reward_type="sparse")
    # gamma 0.99, rewards -1 or 0 per step
    assert loss_weights(clipped, sparse).value_range == pytest.approx((-100.0, 0.0))
    assert loss_weights(TrainConfig(), sparse).value_range is None
    with pytest.raises(ModemUserError, match="walker-run has dense rewards"):
        loss_weights(clipped, SimpleNamespace(task="walker-run", reward_type="dense"))


# -- the ensemble (MoDem-V2) -----------------------------------------------------------------
def test_an_ensemble_has_zero_initialised_pairs_of_heads():
    agent = make_agent()
    model = type(agent.model)(action_dim=2, image_channels=None, image_size=None, state_dim=3,
                              sizes=SIZES, q_pairs=3)  # fmt: skip
    assert len(model.q_heads) == 6
    q = model.q_all(torch.randn(7, SIZES.latent_dim), torch.rand(7, 2))
    assert q.shape == (6, 7, 1) and torch.count_nonzero(q) == 0
    assert "q_extra.0.0.weight" in model.state_dict()  # extra pairs only: old keys unchanged
    one_pair = agent.model.state_dict()
    assert not any(k.startswith("q_extra") for k in one_pair)


class HeadsModel(nn.Module):
    """Static latent, zero reward, Q head k = ``values[k]`` everywhere."""

    def __init__(self, values):
        super().__init__()
        self.values = torch.tensor(values).view(-1, 1, 1)
        self.q_heads = [None] * len(values)

    def next(self, z, a):
        return z, torch.zeros(z.shape[0], 1)

    def pi(self, z, std=0.0, noise=None):
        return torch.zeros(z.shape[0], 2)

    def q(self, z, a):
        return self.q_all(z, a)[0], self.q_all(z, a)[1]

    def q_all(self, z, a):
        return self.values.expand(-1, z.shape[0], 1)


def test_ensemble_value_weights_min_mean_std():
    values = [1.0, 2.0, 3.0, 6.0]
    t = torch.tensor(values)
    z, actions = torch.zeros(5, 4), torch.zeros(1, 5, 2)
    for weights in ((1.0, 0.0, 0.0), (0.0, 1.0, -10.0), (0.5, 0.5, 0.0)):
        cfg = PlannerConfig(value_min_w=weights[0], value_mean_w=weights[1],
                            value_std_w=weights[2], gamma=1.0)  # fmt: skip
        value = MPPIPlanner(HeadsModel(values), 2, cfg).value(z, actions, 1)
        expected = weights[0] * t.min() + weights[1] * t.mean() + weights[2] * t.std()
        assert torch.allclose(value, expected.expand(5, 1)), weights


def test_each_pair_bootstraps_from_its_own_target_pair():
    cfg = AgentConfig(sizes=SIZES, q_pairs=2)
    agent = TDMPCAgent(action_dim=2, image_channels=None, image_size=None, state_dim=3, config=cfg)
    agent.target.q_all = lambda z, a: (
        torch.tensor([1.0, 3.0, -2.0, 5.0]).view(4, 1, 1).expand(4, z.shape[0], 1)
    )
    b = random_batch(h=2, b=4)._replace(reward=torch.zeros(2, 4))
    w = LossWeights()
    _, _, _, logs = tdmpc_loss(agent.model, agent.target, b, w)
    # online heads output 0: pair 1's target is gamma * 1, pair 2's gamma * -2; 2 heads each
    per_step = 2 * (w.gamma * 1.0) ** 2 + 2 * (w.gamma * 2.0) ** 2
    assert logs["value_loss"] == pytest.approx(per_step * (1 + w.rho), rel=1e-5)
    # the policy loss freezes every head, extra pairs included
    _, _, latents, _ = tdmpc_loss(agent.model, agent.target, b, w)
    agent.model.zero_grad(set_to_none=True)
    policy_loss(agent.model, latents)[0].backward()
    assert all(p.grad is None for h in agent.model.q_heads for p in h.parameters())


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
    # the retired bundles: a new run refuses them in one line; their settings stay readable
    from modem.config.train import RETIRED_REMEDIES

    for name in ("evidence", "guarded", "vetted", "validated"):
        with pytest.raises(ModemUserError, match=f"remedies={name} is retired.*validated-best"):
            apply_preset(TrainConfig(remedies=name), {"remedies"})
        check(replace(cfg, remedies=name, **RETIRED_REMEDIES[name]))  # an old run resumes
    # one default for the explore share: the config's, the agent's and the rule's
    from modem.agent.handover import EvidenceHandover

    assert TrainConfig.handover_explore == AnchorConfig.handover_explore == EvidenceHandover.explore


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


# -- the handover gate (ours) ----------------------------------------------------------------
def test_the_handover_gate_closes_while_the_planner_trails_bc():
    from modem.agent.handover import HandoverGate

    gate = HandoverGate(window=3, min_episodes=2, floor=0.5)
    assert gate.planner_probability(0.8, eval_mode=True) == 0.8  # no evidence: the schedule
    for r in (-50.0, -40.0):
        gate.record(bc=True, episode_return=r)
    gate.record(bc=False, episode_return=-90.0)
    assert not gate.closed  # one planner episode is not enough
    gate.record(bc=False, episode_return=-80.0)
    assert gate.closed  # planner mean -85 < BC mean -45
    assert gate.planner_probability(0.8, eval_mode=True) == 0.0  # evaluation: the BC policy
    assert gate.planner_probability(0.8, eval_mode=False) == 0.5  # training: at most floor
    assert gate.planner_probability(0.3, eval_mode=False) == 0.3
    for r in (-10.0, -10.0, -10.0):  # the planner catches up: the window keeps the last 3
        gate.record(bc=False, episode_return=r)
    assert list(gate.planner_returns) == [-10.0, -10.0, -10.0] and not gate.closed
    assert gate.planner_probability(0.8, eval_mode=True) == 0.8
    again = HandoverGate(window=3, min_episodes=2)
    again.load_state_dict(gate.state_dict())
    assert again.state_dict() == gate.state_dict() and again.closed == gate.closed


def test_a_closed_gate_makes_the_agent_evaluate_with_the_bc_policy():
    agent = make_agent(AnchorConfig(mix_start=0, mix_steps=10, bc_centre_std=0.0,
                                    mix_unit="episode", handover_gate=True))  # fmt: skip
    agent.snapshot_bc()
    obs = {"state": np.zeros(3, np.float32)}
    for bc, ret in ((True, -20.0), (False, -90.0)) * 5:  # training episodes: BC is better
        agent._episode_bc = torch.tensor([bc])
        agent.record_episode(ret)
    assert agent.gate.closed
    obs_batch = [obs] * 32
    agent.act_batch(obs_batch, step=1000, first=True, eval_mode=True)  # schedule says p = 1
    assert agent.last_decision["bc_centred"] == 1.0
    agent.act_batch(obs_batch, step=1000, first=True, eval_mode=False)  # training: about half
    assert 0.2 < agent.last_decision["bc_centred"] < 0.8
    for _ in range(10):  # the planner's next 10 episodes (its window) return more: open
        agent._episode_bc = torch.tensor([False])
        agent.record_episode(-5.0)
    agent.act_batch(obs_batch, step=1000, first=True, eval_mode=True)
    assert agent.last_decision["bc_centred"] == 0.0


def test_the_evidence_handover_follows_the_better_controller():
    from modem.agent.handover import EvidenceHandover

    rule = EvidenceHandover(window=4, min_episodes=2, explore=0.2)
    assert rule.p_better() is None  # no evidence: BC in evaluation, schedule or explore in training
    assert rule.planner_probability(0.05, eval_mode=True) == 0.0
    assert rule.planner_probability(0.05, eval_mode=False) == 0.2
    assert rule.planner_probability(0.6, eval_mode=False) == 0.6
    for r in (-50.0, -40.0):
        rule.record(bc=True, episode_return=r)
    for r in (-100.0, -90.0):
        rule.record(bc=False, episode_return=r)
    # planner -95 +- 5, BC -45 +- 5 (sample std 7.07 each): z = -50 / 7.07 = -7.07
    assert rule.p_better() == pytest.approx(0.5 * math.erfc(50 / 7.0710678 / math.sqrt(2)))
    assert rule.planner_probability(1.0, eval_mode=True) == 0.0  # the schedule plays no part
    assert rule.planner_probability(1.0, eval_mode=False) == 0.2  # the floor: BC stays measured
    for r in (-10.0, -12.0, -8.0, -10.0):  # the planner's next 4 (its window) return more
        rule.record(bc=False, episode_return=r)
    assert list(rule.planner_returns) == [-10.0, -12.0, -8.0, -10.0]
    assert rule.p_better() > 0.99
    assert rule.planner_probability(0.0, eval_mode=True) == 1.0  # sooner than the clock
    assert rule.planner_probability(0.0, eval_mode=False) == 0.8
    rule.bc_returns = deque([-10.0, -10.0])
    rule.planner_returns = deque([-10.0, -10.0])
    assert rule.p_better() == 0.5 and rule.planner_probability(0.0, eval_mode=True) == 0.0
    again = EvidenceHandover(window=4, min_episodes=2)
    again.load_state_dict(rule.state_dict())
    assert again.state_dict() == rule.state_dict() and again.p_better() == rule.p_better()
    assert rule.log_values() == {"handover_p_better": 0.5}
    with pytest.raises(ValueError, match="min_episodes=1"):
        EvidenceHandover(min_episodes=1)


def test_the_evidence_can_keep_every_bc_episode():
    from modem.agent.handover import EvidenceHandover

    windowed, every = EvidenceHandover(window=3), EvidenceHandover(window=3, keep_all_bc=True)
    for rule in (windowed, every):
        for r in (-10.0, -20.0, -30.0, -40.0, -50.0):
            rule.record(bc=True, episode_return=r)
            rule.record(bc=False, episode_return=r + 1.0)
    assert list(windowed.bc_returns) == [-30.0, -40.0, -50.0]
    assert list(every.bc_returns) == [-10.0, -20.0, -30.0, -40.0, -50.0]  # all the BC side
    assert list(every.planner_returns) == [-29.0, -39.0, -49.0]  # the planner keeps its window
    again = EvidenceHandover(window=3, keep_all_bc=True)
    again.load_state_dict(every.state_dict())
    assert list(again.bc_returns) == list(every.bc_returns)
    agent = make_agent(AnchorConfig(mix_start=0, mix_steps=10_000, bc_centre_std=0.0,
                                    mix_unit="episode", handover_evidence=True,
                                    handover_bc_all=True))  # fmt: skip
    assert agent.gate.keep_all_bc
    cfg = replace(TrainConfig(), handover_bc_all=True, handover_evidence=True, mix_steps=100,
                  mix_unit="episode", bc_centre_std=0.0, bc_noise=0.05)  # fmt: skip
    check(cfg)  # accepted


def test_the_clock_training_keeps_the_schedule_and_the_evidence_picks_evaluation():
    from modem.agent.handover import EvidenceHandover

    rule = EvidenceHandover(window=4, min_episodes=2, explore=0.2, training="clock")
    assert rule.planner_probability(0.6, eval_mode=True) == 0.0  # no evidence: BC evaluates
    for scheduled, share in ((0.0, 0.2), (0.6, 0.6), (1.0, 0.8)):  # the clock, in [0.2, 0.8]
        assert rule.planner_probability(scheduled, eval_mode=False) == share
    for r in (-50.0, -40.0):
        rule.record(bc=True, episode_return=r)
    for r in (-100.0, -90.0):
        rule.record(bc=False, episode_return=r)
    assert rule.p_better() < 0.01  # BC is the better one: it evaluates, the clock still trains
    assert rule.planner_probability(0.9, eval_mode=True) == 0.0
    assert rule.planner_probability(0.9, eval_mode=False) == 0.8
    for r in (-10.0, -12.0, -8.0, -10.0):
        rule.record(bc=False, episode_return=r)
    assert rule.p_better() > 0.99  # the planner is: it evaluates, training is not matched to p
    assert rule.planner_probability(0.3, eval_mode=True) == 1.0
    assert rule.planner_probability(0.3, eval_mode=False) == 0.3
    with pytest.raises(ValueError, match="training='often'"):
        EvidenceHandover(training="often")
    agent = make_agent(AnchorConfig(mix_start=0, mix_steps=10_000, bc_centre_std=0.0,
                                    mix_unit="episode", handover_evidence=True,
                                    handover_training="clock"))  # fmt: skip
    assert agent.gate.training == "clock"
    agent.snapshot_bc()
    obs_batch = [{"state": np.zeros(3, np.float32)}] * 64
    for bc, ret in ((True, -90.0), (False, -20.0), (True, -80.0), (False, -25.0)) * 3:
        agent._episode_bc = torch.tensor([bc])
        agent.record_episode(ret)
    agent.act_batch(obs_batch, step=1, first=True, eval_mode=True)  # the planner evaluates
    assert agent.last_decision["bc_centred"] == 0.0
    agent.act_batch(obs_batch, step=1, first=True, eval_mode=False)  # schedule ~0: 0.2 planner
    assert 0.6 < agent.last_decision["bc_centred"] < 0.95
    cfg = replace(TrainConfig(), handover_evidence=True, handover_training="clock",
                  mix_steps=100, mix_unit="episode")  # fmt: skip
    check(cfg)  # accepted


def test_vetted_trains_on_the_clock_exactly_and_evaluates_the_favoured_controller():
    from modem.agent.handover import EvidenceHandover

    rule = EvidenceHandover(window=4, min_episodes=2, explore=0.0, training="clock")
    for scheduled in (0.0, 0.3, 0.97, 1.0):  # training: the schedule's share, to 1
        assert rule.planner_probability(scheduled, eval_mode=False) == scheduled
    assert rule.planner_probability(1.0, eval_mode=True) == 0.0  # no evidence yet: BC
    for bc, ret in ((True, -50.0), (False, -100.0), (True, -40.0), (False, -90.0)):
        rule.record(bc=bc, episode_return=ret)
    assert rule.planner_probability(1.0, eval_mode=True) == 0.0  # BC is the better one
    assert rule.planner_probability(1.0, eval_mode=False) == 1.0  # the clock still trains
    for r in (-10.0, -12.0, -8.0, -10.0):
        rule.record(bc=False, episode_return=r)
    assert rule.planner_probability(0.4, eval_mode=True) == 1.0  # now the planner evaluates
    assert rule.planner_probability(0.4, eval_mode=False) == 0.4

    anchor = dict(mix_start=0, mix_steps=10_000, bc_centre_std=0.0, mix_unit="episode")
    agent = make_agent(AnchorConfig(**anchor, handover_evidence=True, handover_training="clock",
                                    handover_explore=0.0))  # fmt: skip
    assert agent.gate.explore == 0.0
    agent.snapshot_bc()
    for bc, ret in ((True, -20.0), (False, -90.0), (True, -25.0), (False, -80.0)) * 3:
        agent._episode_bc = torch.tensor([bc])
        agent.record_episode(ret)
    obs_batch = [{"state": np.zeros(3, np.float32)}] * 64
    agent.act_batch(obs_batch, step=10_000, first=True, eval_mode=True)  # BC is the better one
    assert agent.last_decision["bc_centred"] == 1.0
    agent.act_batch(obs_batch, step=10_000, first=True, eval_mode=False)  # the clock: planner
    assert agent.last_decision["bc_centred"] == 0.0
    agent.act_batch(obs_batch, step=0, first=True, eval_mode=False)  # the clock at 0: BC
    assert agent.last_decision["bc_centred"] == 1.0


def test_the_agent_acts_with_the_controller_the_evidence_favours():
    agent = make_agent(AnchorConfig(mix_start=0, mix_steps=10_000, bc_centre_std=0.0,
                                    mix_unit="episode", handover_evidence=True))  # fmt: skip
    agent.snapshot_bc()
    obs_batch = [{"state": np.zeros(3, np.float32)}] * 64
    agent.act_batch(obs_batch, step=5000, first=True, eval_mode=True)  # schedule 0.5, no evidence
    assert agent.last_decision["bc_centred"] == 1.0
    for bc, ret in ((True, -90.0), (False, -20.0), (True, -80.0), (False, -25.0)) * 3:
        agent._episode_bc = torch.tensor([bc])
        agent.record_episode(ret)
    agent.act_batch(obs_batch, step=1, first=True, eval_mode=True)  # schedule ~0: the planner
    assert agent.last_decision["bc_centred"] == 0.0
    agent.act_batch(obs_batch, step=1, first=True, eval_mode=False)  # training: 0.8 planner
    assert 0.05 < agent.last_decision["bc_centred"] < 0.4


def test_an_evidence_run_logs_its_probability_and_keeps_its_evidence(tmp_path, demo_cache):
    import csv

    from modem.config.train import apply_preset
    from modem.entry import train
    from modem.runlog import load_checkpoint

    keys = {"remedies", "handover_evidence", "handover_bc_all", "bc_noise"}
    cfg = TrainConfig(**TINY, remedies="anchored", handover_evidence=True, handover_bc_all=True,
                      bc_noise=0.05, run_dir=str(tmp_path / "r"))  # fmt: skip
    run = train(apply_preset(cfg, keys), frozenset(keys))
    with (run / "train.csv").open() as f:
        rows = [r for r in csv.DictReader(f) if r["phase"] == "interact"]
    p_better = [float(r["handover_p_better"]) for r in rows]  # nan: no evidence yet
    assert p_better and all(math.isnan(p) or 0.0 <= p <= 1.0 for p in p_better)
    assert {r["bc_episode"] for r in rows} <= {"0.0", "1.0"}  # which controller acted each
    state = load_checkpoint(run / "checkpoint.pt")
    evidence = state["handover_gate"]
    assert len(evidence["bc"]) + len(evidence["planner"]) == len(rows)  # one return per episode

    # modem eval / diagnose build the agent with the run's evidence: evaluation acts with the
    # controller the run's own evaluation chose (before, a fresh rule without evidence: BC)
    from modem.agent.build import build_eval_agent
    from modem.config.train import derive
    from modem.runlog import read_config
    from modem.runner import make_eval_envs

    saved = read_config(run)
    env = make_eval_envs(replace(saved, eval_episodes=1))[0]
    d = derive(saved, env.task_spec.suite, env.task_spec.episode_length)
    agent = build_eval_agent(saved, d, env, torch.device("cpu"), state)
    assert agent.gate.state_dict() == evidence
    for planner_return, p_eval in ((1.0, 1.0), (-1.0, 0.0)):  # planner better, then worse
        state["handover_gate"] = {"bc": [0.0, 0.1] * 3, "planner": [planner_return, 0.1] * 3}
        agent = build_eval_agent(saved, d, env, torch.device("cpu"), state)
        assert agent.gate.planner_probability(0.0, eval_mode=True) == p_eval
    env.close()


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
    with pytest.raises(ValueError, match="bc_episodes=0"):
        ValidationHandover(bc_episodes=0)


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


def test_retest_pools_the_kept_planners_validations_on_fresh_layouts():
    """keep=best with retest: each round validates on layouts of its own; the kept snapshot's
    record pools its validations, a newer planner replaces it where it does at least as well
    on this round's layouts, and the snapshot is deployed only while its pooled record passes
    the test against the BC policy."""
    from modem.agent.handover import ValidationHandover

    rule = ValidationHandover(episodes=20, keep="best", retest=True, bc=(0.40, -90.0))
    seen = []

    def round_(step: int, planner: float, kept: float | None) -> None:
        seen.append(rule.layouts_first())  # the trainer validates on these layouts
        rule.planner = (planner, -80.0)
        rule.kept_now = None if kept is None else (kept, -85.0)
        kept_new = rule.consider(step)
        assert rule.best is not None
        seen.append((kept_new, rule.best_step, round(rule.best[0], 3), rule.best_episodes,
                     rule.planner_probability(0.0, eval_mode=True)))  # fmt: skip

    round_(1000, 0.85, None)  # ahead of BC (17 / 20 against 8 / 20): kept and deployed
    round_(2000, 0.50, 0.45)  # not ahead; the kept one pools 0.85 and 0.45: 0.65 over 40
    round_(3000, 0.70, 0.35)  # ahead (p 0.055) and above the kept one's 0.35 this round
    round_(4000, 0.45, 0.30)  # pooled 0.50 over 40 against BC's 0.40: p 0.32, BC again
    round_(5000, 0.70, 0.75)  # pooled 35 / 60 (p 0.12) is deployed again; 0.70 < 0.75 stays
    assert seen == [
        0, (True, 1000, 0.85, 20, 1.0),
        20, (False, 1000, 0.65, 40, 1.0),
        40, (True, 3000, 0.70, 20, 1.0),
        60, (False, 3000, 0.50, 40, 0.0),
        80, (False, 3000, 0.583, 60, 1.0),
    ]  # fmt: skip
    columns = rule.eval_columns()
    assert columns["deployed_episodes"] == 60.0 and columns["retest_kept"] == 0.75
    copy = ValidationHandover(episodes=20, keep="best", retest=True)
    copy.load_state_dict(rule.state_dict())
    assert (copy.best, copy.best_episodes, copy.rounds) == (rule.best, 60, 5)
    assert copy.layouts_first() == 100
    plain = ValidationHandover(episodes=20, keep="best")  # without retest: the same layouts
    plain.load_state_dict({"bc": (0.4, -90.0), "planner": (0.85, -80.0), "best": (0.85, -80.0),
                           "best_step": 1000})  # fmt: skip
    assert plain.best_episodes == 20 and plain.layouts_first() == 0
    assert "retest_kept" not in plain.eval_columns()
    with pytest.raises(ValueError, match="needs keep='best'"):
        ValidationHandover(retest=True)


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


def test_retest_validates_the_kept_weights_beside_the_planners_on_this_rounds_layouts(
    tmp_path, demo_cache, monkeypatch
):
    import torch

    import modem.trainer
    from modem.trainer import Trainer

    cfg = TrainConfig(**TINY, handover_validation=2, handover_validation_keep="best",
                      handover_validation_retest=True, mix_steps=200,
                      bc_centre_std=0.0)  # fmt: skip
    trainer = Trainer(cfg, tmp_path / "r")
    gate, model = trainer.agent.gate, trainer.agent.model
    assert gate.retest and gate.keep == "best"
    own = {k: v.clone() for k, v in model.state_dict().items()}
    kept = {k: v + 1.0 if v.is_floating_point() else v for k, v in own.items()}
    target = {k: v.clone() for k, v in trainer.agent.target.state_dict().items()}
    calls = []

    def fake_eval(agent, envs, cfg, step, episodes, *, layouts, first, **_):
        weights = "kept" if torch.equal(next(iter(model.state_dict().values())),
                                        next(iter(kept.values()))) else "own"  # fmt: skip
        calls.append((gate.forced, weights, layouts, first, episodes))
        wins = {"bc": 0.0, "own": 1.0, "kept": 0.5}["bc" if gate.forced == "bc" else weights]
        return EvalEpisodes([wins] * episodes, [-50.0] * episodes, [], 100 * episodes)

    monkeypatch.setattr(modem.trainer, "eval_episodes", fake_eval)
    trainer.validate(100, gate)  # round 0: BC and the planner; nothing kept yet
    assert calls == [("bc", "own", "validation", 0, 2), ("planner", "own", "validation", 0, 2)]
    assert gate.best == (1.0, -50.0) and trainer.deployed_weights is not None
    trainer.deployed_weights = {"model": kept, "target": target}  # a snapshot unlike training's
    calls.clear()
    trainer.validate(200, gate)  # round 1: the planner, then the kept one, on layouts 2-3
    assert calls == [("planner", "own", "validation", 2, 2),
                     ("planner", "kept", "validation", 2, 2)]  # fmt: skip
    assert gate.kept_now == (0.5, -50.0)
    assert gate.best_step == 200 and gate.best_episodes == 2  # the planner did better: replaced
    assert all(torch.equal(v, own[k]) for k, v in model.state_dict().items())  # back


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
    # coffee-push seed 3's 3K: the planner 0.55, the BC policy 0.45 on 20 layouts (p 0.38: BC);
    # were BC's 0.30 (its evaluated level) measured on 100, the same planner is ahead
    wide = ValidationHandover(episodes=20, bc_episodes=100, bc=(0.30, 0.0), planner=(0.55, 0.0))
    assert wide.n_bc == 100 and wide.p_value() == pytest.approx(tail(11, 30, 20, 100))
    assert wide.planner_better() and wide.p_value() < 0.05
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

    keys = {"remedies", "handover_validation", "handover_validation_bc"}
    cfg = TrainConfig(**TINY, remedies="anchored", handover_validation=2,
                      handover_validation_bc=3, run_dir=str(tmp_path / "r"))  # fmt: skip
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
        p = planner_p_value(val_pl, val_bc, 2, 3)  # the BC policy on 3 layouts, the planner on 2
        assert float(r["validation_p"]) == pytest.approx(p)
        ahead = val_pl > val_bc and p <= 0.2
        assert float(r["deployed_planner"]) == float(ahead)
        assert round(val_bc * 3, 6).is_integer()
        if not ahead:  # the frozen BC policy on the evaluation seeds: its level
            assert float(r["success"]) == bc_level
    assert len({r["validation_bc"] for r in later}) == 1  # the frozen BC policy: measured once
    assert sum("validation at step" in line for line in lines) == len(later)
    summary = next(line for line in lines if line.startswith("eval success: BC policy"))
    acted = "the planner" if float(later[-1]["deployed_planner"]) else "the BC policy"
    assert (
        f"last (step {later[-1]['step']}) {float(later[-1]['success']):.2f} with {acted}" in summary
    )
    assert all("over 2 / 3 episodes" in line for line in lines if "validation at step" in line)
    gate = load_checkpoint(run / "checkpoint.pt")["handover_gate"]
    assert gate["bc"][0] == float(later[0]["validation_bc"])
    assert gate["planner"][0] == float(later[-1]["validation_planner"])
    assert validation_episode_seed(1, 0) not in (1_000_003, 10**9 + 1000)  # seeds of their own
    # the budget (issue 47): each evaluation row counts the validation run right before it (3
    # BC episodes once, 2 planner episodes each time) and every evaluation episode, 100 steps
    # each on mw-reach (and 2 evaluation episodes)
    length = 100
    for i, r in enumerate(later):
        assert int(r["validation_steps"]) == (3 + 2 * (i + 1)) * length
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
    retested = training("retested", remedies="anchored", handover_validation=2,
                        handover_validation_keep="best",
                        handover_validation_retest=True)  # fmt: skip
    assert retested == anchored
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


def test_a_gated_run_logs_the_gate_and_keeps_its_evidence_in_the_checkpoint(tmp_path, demo_cache):
    import csv

    from modem.config.train import apply_preset
    from modem.entry import train
    from modem.runlog import load_checkpoint

    keys = {"remedies", "handover_gate"}
    cfg = TrainConfig(**TINY, remedies="anchored", handover_gate=True, run_dir=str(tmp_path / "r"))
    run = train(apply_preset(cfg, keys), frozenset(keys))
    with (run / "train.csv").open() as f:
        closed = [r["handover_gate_closed"] for r in csv.DictReader(f) if r["phase"] == "interact"]
    assert closed and set(closed) <= {"0.0", "1.0"}
    gate = load_checkpoint(run / "checkpoint.pt")["handover_gate"]
    assert len(gate["bc"]) + len(gate["planner"]) == len(closed)  # one return per episode (< 10)


# -- systematic draws of the episodes' controllers (ours) ------------------------------------
def test_systematic_draws_follow_the_running_sum_to_within_one_episode():
    from modem.agent.handover import SystematicDraws

    rng = np.random.default_rng(0)
    for _ in range(20):
        draws = SystematicDraws(offset=float(rng.random()))
        total, planner = 0.0, 0
        for p in rng.random(60):
            planner += sum(draws.planner_episodes(float(p)))
            total += p
            assert math.floor(total) <= planner <= math.ceil(total)
    # each episode's own chance is its P(planner): over the offsets, episode k of a constant
    # p = 0.3 goes to the planner for 30% of them
    chosen = [SystematicDraws(offset=u).planner_episodes(0.3, 5) for u in np.arange(1000) / 1000]
    assert np.mean(chosen, axis=0) == pytest.approx([0.3] * 5, abs=0.002)  # a 1/1000 grid
    assert SystematicDraws(offset=0.5).planner_episodes(0.0, 3) == [False] * 3
    assert SystematicDraws(offset=0.5).planner_episodes(1.0, 3) == [True] * 3
    again = SystematicDraws(offset=0.0)
    again.load_state_dict(draws.state_dict())
    assert again == draws
    one, two = SystematicDraws.from_seed(1), SystematicDraws.from_seed(2)
    assert one == SystematicDraws.from_seed(1) != two
    with pytest.raises(ValueError, match=r"offset=1\.0"):
        SystematicDraws(offset=1.0)
    with pytest.raises(ValueError, match=r"p_planner=1\.5"):
        draws.planner_episodes(1.5)


def test_the_agent_draws_training_episodes_systematically_and_evaluation_at_random():
    anchor = AnchorConfig(mix_start=0, mix_steps=200, bc_centre_std=0.0, mix_unit="episode",
                          mix_draw="systematic")  # fmt: skip
    agent = make_agent(anchor)
    agent.snapshot_bc()
    obs = {"state": np.zeros(3, np.float32)}
    expected = replace(agent.episode_draws)  # a copy that the agent does not advance
    for _ in range(40):  # P(planner) = 0.5 at step 100: every other episode
        agent.act_batch([obs], step=100, first=True, eval_mode=False)
        planner = expected.planner_episodes(0.5)[0]
        assert agent.bc_acted_episode == (not planner)
        agent.act_batch([obs], step=150, first=False, eval_mode=False)
        assert agent.bc_acted_episode == (not planner)  # one controller to the episode's end
    assert agent.episode_draws.total == pytest.approx(20.0)
    # evaluation keeps independent draws from the agent's generator, and leaves the sum alone
    total = agent.episode_draws.total
    agent.act_batch([obs] * 64, step=100, first=True, eval_mode=True)
    assert 0.2 < agent.last_decision["bc_centred"] < 0.8
    assert agent.episode_draws.total == total
    # N environments: one draw each, in order
    agent.act_batch([obs] * 4, step=100, first=True, eval_mode=False)
    assert agent.episode_draws.total == pytest.approx(total + 2.0)
    assert agent.last_decision["bc_centred"] == 0.5
    assert make_agent(replace(anchor, mix_draw="random")).episode_draws is None


def test_a_systematic_run_keeps_its_draws_in_the_checkpoint(tmp_path, demo_cache):
    import csv

    from modem.config.train import apply_preset
    from modem.entry import train
    from modem.runlog import load_checkpoint

    keys = {"remedies", "mix_draw"}
    cfg = TrainConfig(**TINY, remedies="anchored", mix_draw="systematic",
                      run_dir=str(tmp_path / "r"))  # fmt: skip
    cfg = apply_preset(cfg, keys)
    run = train(cfg, frozenset(keys))
    with (run / "train.csv").open() as f:
        bc = [float(r["bc_episode"]) for r in csv.DictReader(f) if r["phase"] == "interact"]
    draws = load_checkpoint(run / "checkpoint.pt")["episode_draws"]
    assert 0.0 <= draws["offset"] < 1.0
    p_sum = draws["total"]  # the clock's P(planner) summed over the training episodes
    assert bc and math.floor(p_sum) <= len(bc) - sum(bc) <= math.ceil(p_sum)
