"""A random TD-MPC batch for the agent and loss tests (2-dim actions, 3-dim state, 32 px)."""

from __future__ import annotations

import torch

from modem.agent.losses import Batch


def random_batch(h: int = 3, b: int = 5, *, images: bool = False, seed: int = 1,
                 weight: torch.Tensor | None = None) -> Batch:  # fmt: skip
    g = torch.Generator().manual_seed(seed)
    return Batch(
        rgb=torch.randint(0, 256, (h + 1, b, 6, 32, 32), dtype=torch.uint8, generator=g)
        if images
        else None,
        state=torch.randn(h + 1, b, 3, generator=g),
        action=torch.rand(h, b, 2, generator=g) * 2 - 1,
        reward=torch.randn(h, b, generator=g),
        weight=torch.ones(b) if weight is None else weight,
    )
