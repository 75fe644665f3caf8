"""Image-shift augmentation (DrQ): replicate-pad by size/21 and shift by a random integer
number of pixels per sample. Applied for training only, never when acting.

The reference pads with ``F.pad(mode="replicate")`` and samples with ``grid_sample`` at exact
pixel centres, which equals cropping the padded image at an integer offset. We pad and crop
directly on uint8: exact, and no float copy of the batch.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F


def shift_pad(image_size: int) -> int:
    """The reference's padding: int(size / 21), i.e. 10 px at 224, 3 px at 64."""
    return int(image_size / 21)


def shift_by(images: torch.Tensor, dy: torch.Tensor, dx: torch.Tensor) -> torch.Tensor:
    """Shift image b of ``images`` (B, C, H, W) so that output[y, x] = input[y + dy[b], x +
    dx[b]], reading outside the image as the nearest edge pixel (replicate padding).

    Pads once (replicate, on the input dtype), then copies one crop per image: no per-pixel
    index tensors, no float copy.
    """
    b, _, h, w = images.shape
    pad = int(max(dy.abs().max(), dx.abs().max())) if b else 0
    padded = F.pad(images, (pad,) * 4, mode="replicate") if pad else images
    out = torch.empty_like(images)
    oy = (dy + pad).tolist()
    ox = (dx + pad).tolist()
    for i in range(b):
        out[i] = padded[i, :, oy[i] : oy[i] + h, ox[i] : ox[i] + w]
    return out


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
