"""TD-MPC and behaviour-cloning objectives as pure functions of (model, batch).

They return the loss to back-propagate and detached scalars for logging; the trainer does the
backward pass, gradient clipping, optimiser steps and the EMA (REFERENCE.md, Losses). The
tensors of ``tdmpc_loss`` and ``policy_loss`` come from ``tdmpc_terms`` and ``policy_terms``:
tensors in, tensors out, randomness passed in, which ``compile=true`` compiles
(:mod:`modem.agent.compiled`).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import NamedTuple

import torch
import torch.nn.functional as F

from modem.agent.world_model import WorldModel


class Batch(NamedTuple):
    """A batch of sub-trajectories of length H (time first).

    rgb:    uint8 [H+1, B, C, S, S] stacked frames o_0..o_H (already augmented), or None;
            from the buffer, a view of each sample's H+k distinct frames
            (:mod:`modem.agent.frames`): read it, never write into it
    state:  float32 [H+1, B, Q], or None
    action: float32 [H, B, A]
    reward: float32 [H, B]
    weight: float32 [B] importance weights (ones without prioritised replay)
    """

    rgb: torch.Tensor | None
    state: torch.Tensor | None
    action: torch.Tensor
    reward: torch.Tensor
    weight: torch.Tensor

    @property
    def horizon(self) -> int:
        return int(self.action.shape[0])


@dataclass(frozen=True)
class LossWeights:
    """REFERENCE.md: consistency 2, reward 0.5, value 0.1, rho 0.5, gamma 0.99, clamp 1e4."""

    consistency: float = 2.0
    reward: float = 0.5
    value: float = 0.1
    rho: float = 0.5
    gamma: float = 0.99
    clamp: float = 1e4
    policy_std: float = 0.05  # noise of pi(z') in the TD target (TD-MPC: min_std)


def frozen_image_features(model: WorldModel, batch: Batch) -> torch.Tensor | None:
    """The frozen image encoder's features of o_0..o_H, [H+1, B, F], computed once (no grad);
    None without a frozen encoder or images.

    The online model, its EMA target and the BC model hold equal ResNets (deep copies that
    never train: no gradient, no optimiser, and the EMA of equal weights leaves them equal), so
    these features serve all three (``tdmpc_loss(image_features=...)``): one ResNet pass per
    update instead of one per network and time step."""
    frozen = model.encoder.frozen
    if frozen is None or batch.rgb is None:
        return None
    steps, b = batch.rgb.shape[:2]
    return frozen(batch.rgb.flatten(0, 1)).view(steps, b, frozen.output_dim)


def _encode_steps(
    model: WorldModel, batch: Batch, steps: slice, image_features: torch.Tensor | None = None
) -> torch.Tensor:
    """Encode o_t for t in ``steps``: [T, B, Z]. State inputs (and precomputed frozen-encoder
    ``image_features`` [H+1, B, F] of all steps) go in one pass; images one time step at a
    time, so that only B frames at a time are ever converted to float."""
    rgb = batch.rgb[steps] if batch.rgb is not None else None
    state = batch.state[steps] if batch.state is not None else None
    if image_features is not None:
        feats = image_features[steps]
        flat_state = None if state is None else state.flatten(0, 1)
        z = model.encode(None, flat_state, feats.flatten(0, 1))
        return z.view(feats.shape[0], -1, z.shape[-1])
    if rgb is None:
        assert state is not None
        z = model.encode(None, state.flatten(0, 1))
        return z.view(state.shape[0], -1, z.shape[-1])
    return torch.stack(
        [model.encode(rgb[t], None if state is None else state[t]) for t in range(len(rgb))]
    )


def policy_noise(rows: int, action_dim: int, std: float, like: torch.Tensor) -> torch.Tensor | None:
    """Standard normal draws (rows, A) for ``WorldModel.pi(z, std, noise)`` from the global
    generator, as ``pi`` would draw them itself (None when ``std`` is 0: no noise, no draw);
    drawn outside the pure functions so that their compiled and eager forms get the same."""
    if std <= 0:
        return None
    return torch.randn(rows, action_dim, device=like.device, dtype=like.dtype)


def scalars(stats: dict[str, torch.Tensor]) -> dict[str, float]:
    """0-d tensors -> Python floats, in one device-to-host copy."""
    return dict(zip(stats, torch.stack(list(stats.values())).tolist(), strict=True))


def tdmpc_loss(
    model: WorldModel,
    target: WorldModel,
    batch: Batch,
    w: LossWeights = LossWeights(),
    *,
    bc_model: WorldModel | None = None,
    image_features: torch.Tensor | None = None,
    terms: Callable[..., tuple] | None = None,
) -> tuple[torch.Tensor, torch.Tensor, list[torch.Tensor], dict[str, float]]:
    """The TD-MPC world-model loss.

    Returns (loss, priorities [B], latents z_0..z_H detached for the policy loss, logs).
    The loss is weighted by ``batch.weight`` and its gradient is scaled by 1/H.

    ``bc_model`` (IBRL's bootstrap): the next action of the TD target is whichever of pi(z')
    and the frozen BC policy's action has the higher target min-Q.

    ``image_features`` (:func:`frozen_image_features`): the frozen image encoder's features of
    o_0..o_H, used by every network here instead of running its own copy of the ResNet.

    ``terms``: the function computing the tensors, :func:`tdmpc_terms` (default) or its
    compiled form (:mod:`modem.agent.compiled`); this wrapper draws its noise and does the
    rest (the 1/H gradient scale, the logs as floats).
    """
    h, b, a = batch.action.shape
    noise = policy_noise(h * b, a, w.policy_std, batch.action)
    loss, priority, latents, stats = (terms or tdmpc_terms)(
        model, target, batch, w, bc_model=bc_model, image_features=image_features,
        pi_noise=noise,
    )  # fmt: skip
    if loss.requires_grad:
        loss.register_hook(lambda grad: grad * (1.0 / h))
    return loss, priority, latents, scalars(stats)


def tdmpc_terms(
    model: WorldModel,
    target: WorldModel,
    batch: Batch,
    w: LossWeights,
    *,
    bc_model: WorldModel | None,
    image_features: torch.Tensor | None,
    pi_noise: torch.Tensor | None,
) -> tuple[torch.Tensor, torch.Tensor, list[torch.Tensor], dict[str, torch.Tensor]]:
    """The tensors of :func:`tdmpc_loss`: (loss, priorities [B], latents z_0..z_H detached,
    its logs as 0-d tensors). Tensors in, tensors out, no hooks and no random draws
    (``pi_noise`` [H*B, A]: the noise of pi(z') in the TD target, or None without noise), so
    that it can be compiled (:mod:`modem.agent.compiled`)."""
    horizon = batch.horizon
    feats = image_features
    with torch.no_grad():
        next_online = _encode_steps(model, batch, slice(1, None), feats)  # z'_t = h(o_{t+1})
        next_target = _encode_steps(target, batch, slice(1, None), feats)  # h_target(o_{t+1})
        flat_next = next_online.flatten(0, 1)
        next_pi = model.pi(flat_next, w.policy_std, pi_noise)
        pairs = len(model.q_heads) // 2  # each pair bootstraps from its own target pair
        q_next = _pair_min(target.q_all(flat_next, next_pi))  # (pairs, N, 1)
        if bc_model is not None:
            bc_z = _encode_steps(bc_model, batch, slice(1, None), feats)
            bc_next = bc_model.pi(bc_z.flatten(0, 1))
            q_next = torch.maximum(q_next, _pair_min(target.q_all(flat_next, bc_next)))
        td_target = batch.reward + w.gamma * q_next.view(pairs, horizon, -1)  # (P, H, B)

    z = _encode_steps(model, batch, slice(0, 1), feats)[0]
    rollout = [z]  # z_0..z_H; the latent rollout first, then every head once on all steps
    for t in range(horizon):
        rollout.append(model.dynamics(torch.cat([rollout[-1], batch.action[t]], dim=-1)))
    za = torch.cat([torch.stack(rollout[:-1]), batch.action], dim=-1)  # [H, B, Z+A]
    r_hat = model.reward(za).squeeze(-1)  # [H, B]
    q = torch.stack([head(za).squeeze(-1) for head in model.q_heads])  # [2P, H, B]
    rho = w.rho ** torch.arange(horizon, device=za.device, dtype=za.dtype)[:, None]  # [H, 1]
    errors = F.mse_loss(torch.stack(rollout[1:]), next_target, reduction="none").mean(-1)
    consistency = (rho * errors).sum(0)
    reward_loss = (rho * (r_hat - batch.reward) ** 2).sum(0)
    q_error = q - td_target.repeat_interleave(2, dim=0)  # head k's target: its pair's
    value_loss = (rho * q_error.pow(2).sum(0)).sum(0)  # summed over heads (MoDem-V2 sums ACs)
    priority = (rho * q_error.abs().sum(0)).sum(0) / pairs  # one pair's scale
    latents = [z.detach() for z in rollout]

    total = (
        w.consistency * consistency.clamp(max=w.clamp)
        + w.reward * reward_loss.clamp(max=w.clamp)
        + w.value * value_loss.clamp(max=w.clamp)
    )
    loss = (total * batch.weight).mean()
    stats = {
        "consistency_loss": consistency.detach().mean(),
        "reward_loss": reward_loss.detach().mean(),
        "value_loss": value_loss.detach().mean(),
        "total_loss": total.detach().mean(),
        "weighted_loss": loss.detach(),
        # the critic against the range of values: Q of the replayed actions and its targets
        "value_mean": q.detach().mean(),
        "target_mean": td_target.mean(),
    }
    return loss, priority.detach().clamp(max=w.clamp), latents, stats


def policy_loss(
    model: WorldModel,
    latents: list[torch.Tensor],
    rho: float = 0.5,
    std: float = 0.05,
    *,
    demo: tuple[torch.Tensor, torch.Tensor] | None = None,
    bc_weight: float = 0.0,
    terms: Callable[..., tuple] | None = None,
) -> tuple[torch.Tensor, dict[str, float]]:
    """-sum_t rho^t min(Q1, Q2)(sg(z_t), pi(sg(z_t))) (with more pairs of Q heads: the mean over
    pairs of each pair's min), with the Q heads frozen: only the policy receives gradients.
    ``std``: exploration noise of pi, as the reference code.

    ``demo`` = (latents z_0 of the demo samples, their actions) with ``bc_weight`` > 0: TD3+BC
    (Fujimoto & Gu 2021): the Q term divided by its batch mean magnitude (no gradient through
    the divisor), plus ``bc_weight`` times the BC error ||pi(z_demo) - a_demo||^2.

    ``terms``: :func:`policy_terms` (default) or its compiled form; this wrapper freezes the
    Q heads around it and draws its noise."""
    q_params = [p for head in model.q_heads for p in head.parameters()]
    rows = sum(z.shape[0] for z in latents)
    noise = policy_noise(rows, model.action_dim, std, latents[0])
    for p in q_params:
        p.requires_grad_(False)
    try:
        loss, stats = (terms or policy_terms)(
            model, latents, rho, std, demo=demo, bc_weight=bc_weight, noise=noise
        )
    finally:
        for p in q_params:
            p.requires_grad_(True)
    return loss, scalars(stats)


def policy_terms(
    model: WorldModel,
    latents: list[torch.Tensor],
    rho: float,
    std: float,
    *,
    demo: tuple[torch.Tensor, torch.Tensor] | None,
    bc_weight: float,
    noise: torch.Tensor | None,
) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """The tensors of :func:`policy_loss` (its loss and logs as 0-d tensors), with the noise of
    pi (``noise`` [T*B, A], or None) passed in; the Q heads must be frozen by the caller."""
    z = torch.cat(latents)  # one batched pass over all steps: (T*B, Z)
    q = _pair_min(model.q_all(z, model.pi(z, std, noise))).mean(0)  # mean over pairs of the min
    per_step = q.view(len(latents), -1).mean(dim=1)  # (T,)
    weights = rho ** torch.arange(len(latents), device=z.device, dtype=z.dtype)
    loss = -(weights * per_step).sum()
    stats: dict[str, torch.Tensor] = {}
    if demo is not None and bc_weight > 0:
        scale = q.detach().abs().mean().clamp(min=1e-6)
        bc_error = F.mse_loss(model.pi(demo[0]), demo[1])
        stats = {"policy_q_loss": loss.detach(), "policy_bc_loss": bc_error.detach()}
        loss = loss / scale + bc_weight * bc_error
    return loss, {"policy_loss": loss.detach(), **stats}


def bc_loss(
    model: WorldModel, batch: Batch, image_features: torch.Tensor | None = None
) -> tuple[torch.Tensor, dict[str, float]]:
    """Behaviour cloning of encoder + policy: MSE of pi(h(o_0)) to the demo action a_0 (a
    Gaussian log-likelihood with fixed std), on the first step of each sample as the reference
    does (one encoder pass per iteration). ``image_features`` (B, F): precomputed features of
    a frozen image encoder standing in for ``batch.rgb``."""
    if image_features is not None:
        state = batch.state[0] if batch.state is not None else None
        z = model.encoder(None, state, image_features)
    else:
        z = _encode_steps(model, batch, slice(0, 1))[0]
    loss = F.mse_loss(model.pi(z), batch.action[0])
    return loss, {"bc_loss": float(loss.detach())}


def _pair_min(q: torch.Tensor) -> torch.Tensor:
    """min(Q1, Q2) of each pair of heads: (2P, N, 1) -> (P, N, 1)."""
    return q.view(q.shape[0] // 2, 2, *q.shape[1:]).min(dim=1).values


@torch.no_grad()
def ema_update(model: WorldModel, target: WorldModel, tau: float) -> None:
    """target <- (1 - tau) * target + tau * model, for all parameters."""
    for p, pt in zip(model.parameters(), target.parameters(), strict=True):
        pt.lerp_(p, tau)
