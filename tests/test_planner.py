"""MPPI planner on known problems, schedules and warm start."""

from __future__ import annotations

import torch
from torch import nn

from modem.agent.planner import MPPIPlanner, PlannerConfig, linear_schedule
from modem.agent.world_model import WorldModel

TARGET = torch.tensor([0.6, -0.3, 0.1])


class QuadraticModel(nn.Module):
    """Reward -||a - TARGET||^2 each step, static latent, Q = 0; pi returns ``pi_action``."""

    def __init__(self, pi_action=None):
        super().__init__()
        self.pi_action = pi_action

    def next(self, z, a):
        return z, -((a - TARGET) ** 2).sum(-1, keepdim=True)

    def q(self, z, a):
        zero = torch.zeros(z.shape[0], 1)
        return zero, zero

    def pi(self, z, std=0.0, noise=None):
        if self.pi_action is None:
            return torch.zeros(z.shape[0], 3)
        return self.pi_action.expand(z.shape[0], 3)


def test_finds_the_optimum_of_a_known_reward():
    # no policy sequences here: this (untrained) policy's zeros would dominate the first elites
    cfg = PlannerConfig(iterations=6, horizon_warmup=1, policy_fraction=0.0)
    planner = MPPIPlanner(QuadraticModel(), 3, cfg, generator=torch.Generator().manual_seed(0))
    action = planner.plan(torch.zeros(4), step=10_000, first=True, eval_mode=True)
    # the refitted mean converges to the optimum; the action is one elite drawn by score
    prev = planner._prev_mean  # (H, N=1, A)
    assert torch.allclose(prev, TARGET.expand(5, 1, 3), atol=0.05), prev
    assert torch.allclose(action, TARGET, atol=0.2), action


def test_policy_sequences_are_candidates():
    # with one iteration and few samples, random samples are far off; the policy's action is exact
    cfg = PlannerConfig(samples=40, elites=2, iterations=1, policy_fraction=0.5)
    planner = MPPIPlanner(
        QuadraticModel(pi_action=TARGET), 3, cfg, torch.Generator().manual_seed(0)
    )
    action = planner.plan(torch.zeros(4), step=0, first=True, eval_mode=True)
    assert torch.allclose(action, TARGET, atol=1e-5)


def test_training_mode_adds_exploration_noise():
    cfg = PlannerConfig(iterations=6, horizon_warmup=1)
    gen = torch.Generator().manual_seed(0)
    planner = MPPIPlanner(QuadraticModel(), 3, cfg, generator=gen)
    evals = torch.stack([planner.plan(torch.zeros(4), step=0, first=True, eval_mode=True)
                         for _ in range(5)])  # fmt: skip
    trains = torch.stack([planner.plan(torch.zeros(4), step=0, first=True, eval_mode=False)
                          for _ in range(5)])  # fmt: skip
    assert trains.std(0).mean() > evals.std(0).mean()


def test_schedules():
    cfg = PlannerConfig()
    assert [cfg.horizon_at(s) for s in (0, 6250, 12_500, 25_000, 90_000)] == [1, 2, 3, 5, 5]
    assert cfg.min_std_at(0) == 0.1 and abs(cfg.min_std_at(12_500) - 0.05) < 1e-9
    assert linear_schedule(0.75, 0.25, 50_000, 25_000) == 0.5


def test_warm_start_shifts_the_previous_mean():
    cfg = PlannerConfig(iterations=1, horizon_warmup=1, momentum=1.0)  # mean stays at the init
    planner = MPPIPlanner(QuadraticModel(), 3, cfg, torch.Generator().manual_seed(0))
    planner._prev_mean = torch.arange(15, dtype=torch.float32).view(5, 1, 3)
    planner.plan(torch.zeros(4), step=30_000, first=False, eval_mode=True)
    expected = torch.cat([torch.arange(3, 15, dtype=torch.float32).view(4, 3), torch.zeros(1, 3)])
    torch.testing.assert_close(planner._prev_mean, expected[:, None])
    planner.plan(torch.zeros(4), step=30_000, first=True, eval_mode=True)  # new episode: reset
    torch.testing.assert_close(planner._prev_mean, torch.zeros(5, 1, 3))


def test_runs_on_the_real_world_model():
    model = WorldModel(action_dim=4, image_channels=None, image_size=None, state_dim=8)
    planner = MPPIPlanner(model, 4, PlannerConfig(iterations=2))
    z = model.encode(None, torch.randn(1, 8))
    action = planner.plan(z, step=30_000, first=True, eval_mode=False)
    assert action.shape == (4,) and action.abs().max() <= 1


class PerStateTarget(QuadraticModel):
    """The optimum depends on the latent: reward -||a - z[:3]||^2."""

    def next(self, z, a):
        return z, -((a - z[:, :3]) ** 2).sum(-1, keepdim=True)


def test_batched_planning_solves_each_state_and_matches_single_planning():
    cfg = PlannerConfig(iterations=6, horizon_warmup=1, policy_fraction=0.0)
    targets = torch.tensor([[0.6, -0.3, 0.1, 0.0], [-0.5, 0.4, 0.2, 0.0]])
    planner = MPPIPlanner(PerStateTarget(), 3, cfg, torch.Generator().manual_seed(0))
    actions = planner.plan_batch(targets, step=10_000, first=True, eval_mode=True)
    assert actions.shape == (2, 3) and planner._prev_mean.shape == (5, 2, 3)
    assert torch.allclose(planner._prev_mean, targets[None, :, :3].expand(5, 2, 3), atol=0.05)
    # warm start per state; a different number of states starts from scratch
    again = planner.plan_batch(targets, step=10_000, first=False, eval_mode=True)
    assert torch.allclose(again, targets[:, :3], atol=0.2)
    single = planner.plan(targets[1], step=10_000, first=False, eval_mode=True)
    assert single.shape == (3,) and planner._prev_mean.shape == (5, 1, 3)
