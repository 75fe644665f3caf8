"""Image-shift augmentation equals the reference's pad + grid_sample, on uint8."""

from __future__ import annotations

import torch
import torch.nn.functional as F

from modem.agent.augment import random_shift, shift_by, shift_pad


def reference_shift(x: torch.Tensor, pad: int, shift: torch.Tensor) -> torch.Tensor:
    """The reference's RandomShiftsAug with a given integer shift (B, 1, 1, 2) in [0, 2*pad]."""
    n, _, h, _ = x.size()
    x = F.pad(x, (pad,) * 4, "replicate")
    eps = 1.0 / (h + 2 * pad)
    arange = torch.linspace(-1.0 + eps, 1.0 - eps, h + 2 * pad, dtype=x.dtype)[:h]
    arange = arange.unsqueeze(0).repeat(h, 1).unsqueeze(2)
    base_grid = torch.cat([arange, arange.transpose(1, 0)], dim=2)
    base_grid = base_grid.unsqueeze(0).repeat(n, 1, 1, 1)
    grid = base_grid + shift.to(x.dtype) * 2.0 / (h + 2 * pad)
    return F.grid_sample(x, grid, padding_mode="zeros", align_corners=False)


def test_matches_the_reference_implementation():
    torch.manual_seed(0)
    pad = shift_pad(64)
    images = torch.randint(0, 256, (16, 6, 64, 64), dtype=torch.uint8)
    shift = torch.randint(0, 2 * pad + 1, (16, 1, 1, 2))
    expected = reference_shift(images.float(), pad, shift)
    # grid (x, y) order: shift[..., 0] moves columns, shift[..., 1] rows
    ours = shift_by(images, shift[:, 0, 0, 1] - pad, shift[:, 0, 0, 0] - pad)
    assert ours.dtype == torch.uint8
    # equal up to grid_sample's float rounding (< 0.01 of one grey level)
    torch.testing.assert_close(ours.float(), expected, atol=1e-2, rtol=0)


def test_random_shift_keeps_shape_and_content():
    images = torch.randint(0, 256, (8, 3, 32, 32), dtype=torch.uint8)
    out = random_shift(images, 4, generator=torch.Generator().manual_seed(1))
    assert out.shape == images.shape and out.dtype == torch.uint8
    assert not torch.equal(out, images)
    assert torch.equal(random_shift(images, 0), images)
    assert shift_pad(224) == 10 and shift_pad(84) == 4
