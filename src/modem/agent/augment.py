"""Image-shift augmentation (DrQ): replicate-pad by size/21 and shift by a random integer
number of pixels per sample. Applied for training only, never when acting.

The reference pads with ``F.pad(mode="replicate")`` and samples with ``grid_sample`` at exact
pixel centres, which equals cropping the padded image at an integer offset. We pad and crop
directly on uint8: exact, and no float copy of the batch. A batch of frame stacks that is a view
of its distinct frames (:mod:`modem.agent.frames`) is padded once per distinct frame and cropped
straight into the memory layout the convolutions read (channels_last): the same values and the
same random draws as shifting the stacked observations one by one (issue 48).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from modem.agent.frames import frame_stack_base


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


def random_shift_steps(
    rgb: torch.Tensor, pad: int, generator: torch.Generator | None = None
) -> torch.Tensor:
    """:func:`random_shift` of every observation of ``rgb`` [T, B, C, S, S]: the same draws
    (T*B shifts per axis, time-major, as ``random_shift(rgb.flatten(0, 1))``) and the same
    values. Each image comes out channels_last. When ``rgb`` is a frame-stack view
    (:func:`~modem.agent.frames.frame_stack_view`), each distinct frame is padded once and no
    stacked copy is made before the crops; otherwise this is ``random_shift`` itself."""
    if pad <= 0:
        return rgb
    t, b, ch, h, w = rgb.shape
    n = t * b
    dy = torch.randint(-pad, pad + 1, (n,), device=rgb.device, generator=generator)
    dx = torch.randint(-pad, pad + 1, (n,), device=rgb.device, generator=generator)
    base = frame_stack_base(rgb)
    if base is None:
        return shift_by(rgb.flatten(0, 1), dy, dx).view(rgb.shape)
    frames, k = base
    used = frames[:, : t + k - 1]  # the frames these T observations read
    c = frames.shape[2]
    p = int(max(dy.abs().max(), dx.abs().max()))
    flat = used.reshape(-1, c, h, w)
    padded = (F.pad(flat, (p,) * 4, mode="replicate") if p else flat).view(
        b, t + k - 1, c, h + 2 * p, w + 2 * p
    )
    out = torch.empty((n, ch, h, w), dtype=rgb.dtype, device=rgb.device,
                      memory_format=torch.channels_last)  # fmt: skip
    oy = (dy + p).tolist()
    ox = (dx + p).tolist()
    for i in range(n):  # observation i = (step i // b, sample i % b), as in rgb.flatten(0, 1)
        step, sample = divmod(i, b)
        stack = padded[sample, step : step + k].flatten(0, 1)  # (C, S+2p, S+2p), a view
        out[i] = stack[:, oy[i] : oy[i] + h, ox[i] : ox[i] + w]
    return out.view(t, b, ch, h, w)
