"""The TD-MPC world model of MoDem (REFERENCE.md, Networks).

Encoder h (image + proprio fusion, or state only), latent dynamics d(z, a), reward R(z, a),
deterministic tanh policy pi(z) and two Q heads. Built from plain sizes (no config object), so
the same class serves every suite and image size.
"""

from __future__ import annotations

import contextlib
from dataclasses import dataclass

import torch
from torch import nn

from modem.agent.pretrained import FrozenImageEncoder


@dataclass(frozen=True)
class ModelSizes:
    """Network sizes; defaults are the paper's (about 1.6M parameters at 224 px)."""

    latent_dim: int = 50  # 100 for humanoid
    mlp_dim: int = 512  # dynamics, reward, policy and Q hidden width
    enc_dim: int = 256  # proprio encoder and fusion hidden width
    num_channels: int = 32  # conv channels


def conv_layout(image_size: int) -> list[tuple[int, int]]:
    """(kernel, stride) of each conv layer for ``image_size``.

    Conv 7/2, Conv 5/2, then as many Conv 3/2 (at most four) as keep the feature map at least
    2x2: six layers and a 2x2 map at 224 px as in MoDem, four layers at 84 px (3x3 map) as in
    TD-MPC, four at 64 px (2x2) as in TD-MPC2. The reference always used six, which collapses
    images below ~128 px.
    """
    layers = [(7, 2), (5, 2)]
    size = (image_size - 7) // 2 + 1
    size = (size - 5) // 2 + 1
    if size < 2:
        raise ValueError(f"image_size={image_size} is too small for the encoder (minimum 19)")
    for _ in range(4):
        nxt = (size - 3) // 2 + 1
        if nxt < 2:
            break
        layers.append((3, 2))
        size = nxt
    return layers


def conv_output_size(image_size: int) -> int:
    size = image_size
    for kernel, stride in conv_layout(image_size):
        size = (size - kernel) // stride + 1
    return size


CHUNK_PIXELS = 1 << 20  # pixels per image times images per chunk of the CPU conv stack


def chunk_images(image_size: int) -> int:
    """Images per chunk of the conv encoder on a CPU: 20 at 224 px, 256 at 64 px (a batch of
    up to 256 in one piece)."""
    return max(1, CHUNK_PIXELS // (image_size * image_size))


class MLP(nn.Sequential):
    """An ``nn.Sequential`` whose hidden layers can run under bf16 autocast (``bf16_hidden``,
    set by ``precision=bf16``: about 2x faster on CPUs with AMX/AVX512-BF16); its output layer
    always runs in float32, so latents, rewards and Q-values keep float32 precision."""

    bf16_hidden = False

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if not self.bf16_hidden:
            return super().forward(x)
        with torch.autocast(device_type=x.device.type, dtype=torch.bfloat16):
            for layer in list(self)[:-1]:
                x = layer(x)
        return self[-1](x.float())


def mlp(in_dim: int, hidden: int, out_dim: int) -> MLP:
    return MLP(
        nn.Linear(in_dim, hidden), nn.ELU(), nn.Linear(hidden, hidden), nn.ELU(),
        nn.Linear(hidden, out_dim),
    )  # fmt: skip


def q_head(in_dim: int, hidden: int) -> MLP:
    return MLP(
        nn.Linear(in_dim, hidden), nn.LayerNorm(hidden), nn.Tanh(),
        nn.Linear(hidden, hidden), nn.ELU(), nn.Linear(hidden, 1),
    )  # fmt: skip


class Encoder(nn.Module):
    """h(obs): images (uint8, (B, 3*frame_stack, S, S)) and/or a state vector -> latent z.

    Images: x/255, the conv stack of :func:`conv_layout` with ReLU, flatten, Linear(-> latent).
    State: Linear(Q, enc_dim), ELU, Linear(enc_dim, latent). With both, the two latents are
    summed and fused by Linear(latent, enc_dim), ELU, Linear(enc_dim, latent).
    """

    def __init__(
        self,
        *,
        image_channels: int | None,
        image_size: int | None,
        state_dim: int | None,
        sizes: ModelSizes,
        bf16: bool = False,
        frozen: FrozenImageEncoder | None = None,
    ) -> None:
        super().__init__()
        self.bf16 = bf16
        if image_channels is None and state_dim is None:
            raise ValueError("the encoder needs images, a state vector, or both")
        self.image: nn.Sequential | None = None
        self.frozen: FrozenImageEncoder | None = None
        self.frozen_head: nn.Linear | None = None
        self.state: MLP | None = None
        self.fuse: MLP | None = None
        z = sizes.latent_dim
        if image_channels is not None and frozen is not None:
            self.frozen = frozen
            self.frozen_head = nn.Linear(frozen.output_dim, z)
        elif image_channels is not None:
            assert image_size is not None
            layers: list[nn.Module] = []
            channels = image_channels
            for kernel, stride in conv_layout(image_size):
                # in place: the same values, without a new activation tensor per layer (the
                # convolution's backward needs its input, not its output)
                layers += [nn.Conv2d(channels, sizes.num_channels, kernel, stride),
                           nn.ReLU(inplace=True)]  # fmt: skip
                channels = sizes.num_channels
            out = conv_output_size(image_size)
            layers += [nn.Flatten(), nn.Linear(sizes.num_channels * out * out, z)]
            self.image = nn.Sequential(*layers)
        if state_dim is not None:
            self.state = MLP(
                nn.Linear(state_dim, sizes.enc_dim), nn.ELU(), nn.Linear(sizes.enc_dim, z)
            )
        if (self.image is not None or self.frozen is not None) and self.state is not None:
            self.fuse = MLP(nn.Linear(z, sizes.enc_dim), nn.ELU(), nn.Linear(sizes.enc_dim, z))

    def _image_latent(self, rgb: torch.Tensor) -> torch.Tensor:
        """x/255 and the conv stack, on the CPU ``chunk_images(S)`` images at a time (each chunk
        converted to float just before its convolutions: the activations stay in the caches,
        about 1.3x faster at 224 px, issue 48), then the Linear once on all of them."""
        assert self.image is not None
        convs, head = self.image[:-1], self.image[-1]
        step = chunk_images(rgb.shape[-1]) if rgb.device.type == "cpu" else max(len(rgb), 1)
        bf16 = torch.autocast(device_type=rgb.device.type, dtype=torch.bfloat16)
        with bf16 if self.bf16 else contextlib.nullcontext():  # bf16: the conv stack only
            feats = [
                convs(part.contiguous(memory_format=torch.channels_last).float().div_(255.0))
                for part in rgb.split(step)
            ]
            return head(feats[0] if len(feats) == 1 else torch.cat(feats)).float()

    def forward(
        self,
        rgb: torch.Tensor | None,
        state: torch.Tensor | None,
        image_features: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """``image_features``: precomputed frozen-encoder features instead of ``rgb``."""
        parts = []
        if self.frozen is not None:
            assert self.frozen_head is not None
            if image_features is None:
                if rgb is None:
                    raise ValueError("this encoder needs rgb input")
                image_features = self.frozen(rgb)
            parts.append(self.frozen_head(image_features))
        if self.image is not None:
            if rgb is None:
                raise ValueError("this encoder needs rgb input")
            parts.append(self._image_latent(rgb))
        if self.state is not None:
            if state is None:
                raise ValueError("this encoder needs state input")
            parts.append(self.state(state))
        z = parts[0] if len(parts) == 1 else parts[0] + parts[1]
        return self.fuse(z) if self.fuse is not None else z


class WorldModel(nn.Module):
    """Encoder, dynamics, reward, policy and two Q heads (orthogonal init, zero last layer of
    the reward and Q heads)."""

    def __init__(
        self,
        *,
        action_dim: int,
        image_channels: int | None,
        image_size: int | None,
        state_dim: int | None,
        sizes: ModelSizes = ModelSizes(),
        bf16: bool = False,
        frozen: FrozenImageEncoder | None = None,
    ) -> None:
        """``bf16``: bf16 autocast of the conv stack and of every MLP's hidden layers;
        ``frozen``: a pretrained image encoder used (frozen) instead of the conv stack."""
        super().__init__()
        z, h = sizes.latent_dim, sizes.mlp_dim
        self.sizes = sizes
        self.action_dim = action_dim
        self.encoder = Encoder(
            image_channels=image_channels,
            image_size=image_size,
            state_dim=state_dim,
            sizes=sizes,
            bf16=bf16,
            frozen=frozen,
        )
        self.dynamics = mlp(z + action_dim, h, z)
        self.reward = mlp(z + action_dim, h, 1)
        self.policy = mlp(z, h, action_dim)
        self.q1 = q_head(z + action_dim, h)
        self.q2 = q_head(z + action_dim, h)
        pretrained = set(frozen.modules()) if frozen is not None else set()
        for module in self.modules():  # the pretrained weights stay as loaded
            if module not in pretrained:
                _orthogonal_init(module)
        for head in (self.reward, *self.q_heads):
            nn.init.zeros_(head[-1].weight)
            nn.init.zeros_(head[-1].bias)
        if self.encoder.image is not None:  # NHWC convolutions: ~1.5x faster, same numbers
            self.encoder.image.to(memory_format=torch.channels_last)
        for module in self.modules():
            if isinstance(module, MLP):
                module.bf16_hidden = bf16

    def encode(
        self,
        rgb: torch.Tensor | None,
        state: torch.Tensor | None,
        image_features: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Latent z of (rgb, state); ``image_features``: the frozen encoder's features of
        ``rgb`` computed beforehand (then ``rgb`` is not needed)."""
        return self.encoder(rgb, state, image_features)

    def next(self, z: torch.Tensor, a: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """One latent step: (next latent, predicted reward (B, 1))."""
        za = torch.cat([z, a], dim=-1)
        return self.dynamics(za), self.reward(za)

    def pi(
        self, z: torch.Tensor, std: float = 0.0, noise: torch.Tensor | None = None
    ) -> torch.Tensor:
        """Deterministic policy tanh(pi(z)); with ``std`` > 0, plus clipped Gaussian noise:
        ``std`` times ``noise`` (standard normal draws shaped like the action, drawn here when
        None; the compiled paths pass theirs in, :mod:`modem.agent.compiled`), clipped to 0.3."""
        mu = torch.tanh(self.policy(z))
        if std > 0:
            noise = torch.randn_like(mu) if noise is None else noise
            mu = (mu + (noise * std).clamp(-0.3, 0.3)).clamp(-1.0, 1.0)
        return mu

    def q(self, z: torch.Tensor, a: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The two Q heads (TD-MPC's Q1, Q2)."""
        za = torch.cat([z, a], dim=-1)
        return self.q1(za), self.q2(za)

    @property
    def q_heads(self) -> list[nn.Module]:
        """The Q heads as one pair: [Q1, Q2] (the losses treat them as pairs)."""
        return [self.q1, self.q2]

    def q_all(self, z: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        """Both Q heads' values: (2, N, 1)."""
        za = torch.cat([z, a], dim=-1)
        return torch.stack([head(za) for head in self.q_heads])

    def parameter_count(self) -> int:
        return sum(p.numel() for p in self.parameters())


def _orthogonal_init(m: nn.Module) -> None:
    if isinstance(m, nn.Linear):
        nn.init.orthogonal_(m.weight)
        if m.bias is not None:
            nn.init.zeros_(m.bias)
    elif isinstance(m, nn.Conv2d):
        nn.init.orthogonal_(m.weight, nn.init.calculate_gain("relu"))
        if m.bias is not None:
            nn.init.zeros_(m.bias)
