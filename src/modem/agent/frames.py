"""Frame stacks as views of their distinct frames (issue 48).

A sub-trajectory of H steps with ``k`` stacked frames has H+1 observations but only H+k
distinct frames (7, not 12, at H=5 and k=2). The replay buffer gathers those once per sample,
(B, H+k, 3, S, S), and hands out the stacked observations [H+1, B, 3k, S, S] as a strided view
of them (:func:`frame_stack_view`); the augmentation reads the distinct frames back from the
view's strides (:func:`frame_stack_base`) and pads each once. Any tensor works where a view does:
the view only saves the copies.
"""

from __future__ import annotations

import torch


def frame_stack_view(frames: torch.Tensor, k: int) -> torch.Tensor:
    """Observations o_t = frames t..t+k-1 (oldest first, on channels) of ``frames`` (B, F, c,
    S, S), contiguous: a view [F-k+1, B, c*k, S, S], no copy. Do not write into it (its
    observations share frames)."""
    if not frames.is_contiguous():
        raise ValueError("frame_stack_view needs contiguous frames (B, F, c, S, S)")
    b, f, c, h, w = frames.shape
    if not 1 <= k <= f:
        raise ValueError(f"k={k} stacked frames out of {f} frames")
    s = frames.stride()
    return frames.as_strided((f - k + 1, b, c * k, h, w), (s[1], s[0], s[2], s[3], s[4]),
                             frames.storage_offset())  # fmt: skip


def frame_stack_base(rgb: torch.Tensor) -> tuple[torch.Tensor, int] | None:
    """(frames (B, F, c, S, S), k) that ``rgb`` [T, B, c*k, S, S] is a :func:`frame_stack_view`
    of (or a leading slice of one: fewer steps), read from its strides; None for any other
    layout (a plain tensor has its own memory per observation)."""
    if rgb.dim() != 5:
        return None
    t, b, ck, h, w = rgb.shape
    s0, s1, s2, s3, s4 = rgb.stride()
    if (s4, s3, s2) != (1, w, h * w) or s0 % s2 or s1 % s0 or s0 == 0:
        return None
    c = s0 // s2  # channels per frame: consecutive observations are one frame apart
    f = s1 // s0  # frames per sample
    if c == 0 or ck % c or f < t + ck // c - 1:
        return None
    frames = rgb.as_strided((b, f, c, h, w), (s1, s0, s2, s3, s4), rgb.storage_offset())
    return frames, ck // c
