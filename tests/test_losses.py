"""TD-MPC, policy and BC losses on hand-made batches."""

from __future__ import annotations

import copy

import pytest
import torch

from batches import random_batch
from modem.agent.losses import (
    LossWeights,
    bc_loss,
    ema_update,
    policy_loss,
    tdmpc_loss,
)
from modem.agent.world_model import ModelSizes, WorldModel

SIZES = ModelSizes(latent_dim=8, mlp_dim=32, enc_dim=16, num_channels=4)


def make_model(images=False):
    torch.manual_seed(0)
    return WorldModel(
        action_dim=2,
        image_channels=6 if images else None,
        image_size=32 if images else None,
        state_dim=3,
        sizes=SIZES,
    )


@pytest.mark.parametrize("images", [False, True])
def test_tdmpc_loss_shapes_and_gradients(images):
    model = make_model(images)
    target = copy.deepcopy(model)
    loss, prio, latents, logs = tdmpc_loss(model, target, random_batch(images=images))
    assert loss.ndim == 0 and prio.shape == (5,) and len(latents) == 4
    assert torch.all(prio >= 0) and not prio.requires_grad
    loss.backward()
    assert all(p.grad is None for p in target.parameters())  # target gets no gradient
    assert model.dynamics[0].weight.grad.abs().sum() > 0
    assert {"consistency_loss", "reward_loss", "value_loss"} <= set(logs)


def test_value_and_reward_terms_by_hand():
    # fresh model: R and Q output 0, so reward loss = sum_t rho^t r_t^2 and the TD target is
    # r_t + gamma * 0; value loss = sum_t rho^t * 2 * r_t^2
    model = make_model()
    batch = random_batch(h=2, b=4)
    _, prio, _, logs = tdmpc_loss(model, copy.deepcopy(model), batch)
    r = batch.reward
    expected_reward = (r[0] ** 2 + 0.5 * r[1] ** 2).mean()
    assert logs["reward_loss"] == pytest.approx(float(expected_reward), rel=1e-5)
    assert logs["value_loss"] == pytest.approx(2 * float(expected_reward), rel=1e-5)
    torch.testing.assert_close(prio, 2 * (r[0].abs() + 0.5 * r[1].abs()))


def test_importance_weights_scale_the_loss():
    model = make_model()
    target = copy.deepcopy(model)
    ones = tdmpc_loss(model, target, random_batch())[0]
    double = tdmpc_loss(model, target, random_batch(weight=torch.full((5,), 2.0)))[0]
    assert float(double) == pytest.approx(2 * float(ones), rel=1e-5)


def test_gradient_is_divided_by_the_horizon(monkeypatch):
    model = make_model()
    target = copy.deepcopy(model)
    loss, *_ = tdmpc_loss(model, target, random_batch(h=3))
    loss.backward()
    scaled = model.dynamics[0].weight.grad.clone()
    model.zero_grad()
    monkeypatch.setattr(torch.Tensor, "register_hook", lambda self, hook: None)
    loss, *_ = tdmpc_loss(model, target, random_batch(h=3))
    loss.backward()
    torch.testing.assert_close(scaled, model.dynamics[0].weight.grad / 3)


def test_losses_are_clamped():
    model = make_model()
    batch = random_batch()._replace(reward=torch.full((3, 5), 1e4))
    _, prio, _, logs = tdmpc_loss(model, copy.deepcopy(model), batch, LossWeights())
    assert float(prio.max()) <= 1e4
    assert logs["total_loss"] <= 2 * 1e4 + 0.5 * 1e4 + 0.1 * 1e4


def test_policy_loss_only_trains_the_policy():
    model = make_model()
    latents = [torch.randn(5, 8) for _ in range(3)]
    loss, _ = policy_loss(model, latents)
    loss.backward()
    assert model.policy[0].weight.grad is not None
    assert model.q1[0].weight.grad is None and model.dynamics[0].weight.grad is None
    assert all(p.requires_grad for p in model.q1.parameters())  # unfrozen afterwards


def test_bc_loss_is_mse_to_demo_actions_and_decreases():
    model = make_model()
    batch = random_batch(h=4, b=16)
    opt = torch.optim.Adam([*model.encoder.parameters(), *model.policy.parameters()], lr=1e-2)
    first = None
    for _ in range(300):
        loss, logs = bc_loss(model, batch)
        first = first if first is not None else logs["bc_loss"]
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert logs["bc_loss"] < 0.25 * first


def test_ema_update():
    model = make_model()
    target = copy.deepcopy(model)
    with torch.no_grad():
        for p in model.parameters():
            p.add_(1.0)
    before = [p.clone() for p in target.parameters()]
    ema_update(model, target, 0.01)
    for b, p, m in zip(before, target.parameters(), model.parameters(), strict=True):
        torch.testing.assert_close(p, 0.99 * b + 0.01 * m)


def test_batched_policy_loss_equals_the_per_step_sum():
    model = make_model()
    with torch.no_grad():  # fresh Q heads output zero; give them weights so the test bites
        for head in (model.q1, model.q2):
            head[-1].weight.normal_()
    latents = [torch.randn(5, 8) for _ in range(4)]
    loss, _ = policy_loss(model, latents, rho=0.5, std=0.0)
    expected = sum(
        -(0.5**t) * torch.min(*model.q(z, model.pi(z))).mean() for t, z in enumerate(latents)
    )
    assert abs(float(expected)) > 1e-3
    torch.testing.assert_close(loss, expected)
