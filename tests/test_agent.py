"""The agent's update, BC step, EMA schedule and acting."""

from __future__ import annotations

import numpy as np
import torch

from batches import random_batch
from modem.agent.agent import AgentConfig, TDMPCAgent
from modem.agent.planner import PlannerConfig
from modem.agent.world_model import ModelSizes

SMALL = AgentConfig(
    sizes=ModelSizes(latent_dim=16, mlp_dim=64, enc_dim=32, num_channels=8),
    planner=PlannerConfig(samples=64, elites=8, iterations=2),
)


def agent(images: bool) -> TDMPCAgent:
    return TDMPCAgent(
        action_dim=2,
        image_channels=6 if images else None,
        image_size=32 if images else None,
        state_dim=3,
        config=SMALL,
    )


def batch(images: bool, h=3, b=32):
    fixed = random_batch(h, b, images=images, seed=0)
    return fixed._replace(reward=fixed.reward.clamp(-1, 1))


def test_updates_reduce_the_loss_on_a_fixed_batch():
    a = agent(images=False)
    fixed = batch(False)
    first = a.update(fixed)[1]
    for _ in range(199):
        priorities, logs = a.update(fixed)
    # the reward head regresses a fixed target; value/consistency targets move with the model
    assert logs["reward_loss"] < 0.6 * first["reward_loss"]
    assert logs["weighted_loss"] < first["weighted_loss"]
    assert priorities.shape == (32,) and np.all(priorities >= 0)
    assert a.updates == 200


def test_target_follows_by_ema_every_second_update():
    a = agent(images=False)
    before = a.target.dynamics[0].weight.clone()
    a.update(batch(False))
    assert torch.equal(a.target.dynamics[0].weight, before)  # update 1: no EMA
    a.update(batch(False))
    assert not torch.equal(a.target.dynamics[0].weight, before)  # update 2: EMA
    assert not any(p.requires_grad for p in a.target.parameters())


def test_bc_update_and_augmentation_on_images():
    a = agent(images=True)
    b = batch(True, b=8)
    aug = a.augment(b)
    assert aug.rgb.shape == b.rgb.shape and not torch.equal(aug.rgb, b.rgb)
    first = a.bc_update(b)["bc_loss"]
    for _ in range(30):
        logs = a.bc_update(b)
    assert logs["bc_loss"] < first
    no_aug = TDMPCAgent(action_dim=2, image_channels=6, image_size=32, state_dim=3,
                        config=AgentConfig(sizes=SMALL.sizes, augment=False))  # fmt: skip
    assert torch.equal(no_aug.augment(b).rgb, b.rgb)


def test_act_plans_or_uses_the_policy():
    a = agent(images=True)
    obs = {"rgb": np.zeros((6, 32, 32), np.uint8), "state": np.zeros(3, np.float32)}
    planned = a.act(obs, step=0, first=True, eval_mode=True)
    policy = a.act(obs, step=0, first=True, eval_mode=True, plan=False)
    assert planned.shape == policy.shape == (2,) and planned.dtype == np.float32
    noisy = a.act(obs, step=0, first=True, eval_mode=False, plan=False, policy_std=0.05)
    assert np.abs(noisy - policy).max() <= 0.3 + 1e-6
