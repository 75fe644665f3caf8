"""Image-shift augmentation (DrQ): replicate-pad by size/21 and shift by a random integer
number of pixels per sample. Applied for training only, never when acting.

The reference pads with ``F.pad(mode="replicate")`` and samples with ``grid_sample`` at exact
pixel centres, which equals cropping the padded image at an integer offset. We gather with
clamped indices (clamping the index *is* replicate padding), directly on uint8: exact, and no
float copy of the padded batch.
"""

from __future__ import annotations

import torch


def shift_pad(image_size: int) -> int:
    """The reference's padding: int(size / 21), i.e. 10 px at 224, 3 px at 64."""
    return int(image_size / 21)


def shift_by(images: torch.Tensor, dy: torch.Tensor, dx: torch.Tensor) -> torch.Tensor:
    """Shift image b of ``images`` (B, C, H, W) so that output[y, x] = input[y + dy[b], x +
    dx[b]], reading outside the image as the nearest edge pixel (replicate padding)."""
    b, c, h, w = images.shape
    dev = images.device
    rows = (torch.arange(h, device=dev)[None] + dy[:, None]).clamp(0, h - 1)[:, None, :, None]
    cols = (torch.arange(w, device=dev)[None] + dx[:, None]).clamp(0, w - 1)[:, None, None, :]
    bi = torch.arange(b, device=dev)[:, None, None, None]
    ci = torch.arange(c, device=dev)[None, :, None, None]
    return images[bi, ci, rows, cols]


def random_shift(
    images: torch.Tensor, pad: int, generator: torch.Generator | None = None
) -> torch.Tensor:
    """Shift each image of ``images`` (B, C, H, W), any dtype, by -pad..pad pixels per axis."""
    if pad <= 0:
        return images
    b = images.shape[0]
    dy = torch.randint(-pad, pad + 1, (b,), device=images.device, generator=generator)
    dx = torch.randint(-pad, pad + 1, (b,), device=images.device, generator=generator)
    return shift_by(images, dy, dx)
