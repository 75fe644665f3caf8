"""A frozen pretrained visual encoder: ResNet-18/34/50 from an R3M checkpoint or a
torchvision-style state dict (the paper's BC + R3M baseline and "pretrained representation"
ablation; REFERENCE.md, Baselines and ablations).

The weights cannot be downloaded at run time: the user gives a path (``encoder=frozen:<path>``).

- R3M (github.com/facebookresearch/r3m; its README links ``r3m_18`` / ``r3m_34`` / ``r3m_50``
  folders holding ``model.pt`` and ``config.yaml``): ``torch.load(model.pt)["r3m"]`` is the
  state dict of a DataParallel-wrapped R3M module, keys ``module.convnet.<torchvision ResNet
  keys>`` (its ``fc`` is an identity) plus ``module.lang_enc.*`` / ``module.lang_rew.*``, which
  are dropped. The path may be the folder or the ``model.pt`` file.
- torchvision (``torchvision.models.resnet18(weights=...).state_dict()`` saved with
  ``torch.save``): keys ``conv1.weight``, ``bn1.*``, ``layer1.0.conv1.weight``, ...; ``fc.*`` is
  dropped. A ``{"state_dict": ...}`` or ``{"model": ...}`` wrapper is unwrapped.

The architecture (basic or bottleneck blocks, blocks per stage, width) is read from the keys, so
ResNet-18/34/50 (and small test networks of the same layout) load with strict key and shape
checks. Files are read with ``torch.load(weights_only=True)``: no code is unpickled.

A run reads its file once: :func:`check_resnet_file` (called by the config check, to fail before
any work) keeps what it read in a one-entry cache, which the next :func:`load_resnet` of the
same unchanged file takes (see ``_PENDING``).

Preprocessing as R3M's forward: uint8 pixels / 255, resized so the short side is 256 and
centre-cropped to 224 unless the image is already 224 x 224, then ImageNet normalisation
(mean 0.485 0.456 0.406, std 0.229 0.224 0.225). Each frame of a stack is encoded on its own and
the features are concatenated (oldest first), as the frame-stacked image input of MoDem.
"""

from __future__ import annotations

import re
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import nn

from modem.errors import ModemUserError

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
R3M_URL = "https://github.com/facebookresearch/r3m (README: pretrained models r3m_18/34/50)"


# -- a torchvision-compatible ResNet (torchvision itself is not a dependency) -----------------
class BasicBlock(nn.Module):
    expansion = 1

    def __init__(self, inplanes: int, planes: int, stride: int) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(inplanes, planes, 3, stride, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(planes)
        self.conv2 = nn.Conv2d(planes, planes, 3, 1, 1, bias=False)
        self.bn2 = nn.BatchNorm2d(planes)
        self.downsample = _downsample(inplanes, planes * self.expansion, stride)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        out = F.relu(self.bn1(self.conv1(x)))
        out = self.bn2(self.conv2(out))
        identity = x if self.downsample is None else self.downsample(x)
        return F.relu(out + identity)


class Bottleneck(nn.Module):
    expansion = 4

    def __init__(self, inplanes: int, planes: int, stride: int) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(inplanes, planes, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(planes)
        self.conv2 = nn.Conv2d(planes, planes, 3, stride, 1, bias=False)  # stride on the 3x3
        self.bn2 = nn.BatchNorm2d(planes)
        self.conv3 = nn.Conv2d(planes, planes * self.expansion, 1, bias=False)
        self.bn3 = nn.BatchNorm2d(planes * self.expansion)
        self.downsample = _downsample(inplanes, planes * self.expansion, stride)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        out = F.relu(self.bn1(self.conv1(x)))
        out = F.relu(self.bn2(self.conv2(out)))
        out = self.bn3(self.conv3(out))
        identity = x if self.downsample is None else self.downsample(x)
        return F.relu(out + identity)


def _downsample(inplanes: int, outplanes: int, stride: int) -> nn.Sequential | None:
    if stride == 1 and inplanes == outplanes:
        return None
    return nn.Sequential(
        nn.Conv2d(inplanes, outplanes, 1, stride, bias=False), nn.BatchNorm2d(outplanes)
    )


class ResNet(nn.Module):
    """torchvision's ResNet without its classifier: (B, 3, H, W) float -> (B, feature_dim)."""

    def __init__(self, bottleneck: bool, blocks: tuple[int, ...], width: int = 64) -> None:
        super().__init__()
        block = Bottleneck if bottleneck else BasicBlock
        self.conv1 = nn.Conv2d(3, width, 7, 2, 3, bias=False)
        self.bn1 = nn.BatchNorm2d(width)
        inplanes = width
        for i, count in enumerate(blocks):
            planes = width * 2**i
            layers = []
            for j in range(count):
                layers.append(block(inplanes, planes, 2 if (j == 0 and i > 0) else 1))
                inplanes = planes * block.expansion
            setattr(self, f"layer{i + 1}", nn.Sequential(*layers))
        self.num_stages = len(blocks)
        self.feature_dim = inplanes

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = F.max_pool2d(F.relu(self.bn1(self.conv1(x))), 3, 2, 1)
        for i in range(self.num_stages):
            x = getattr(self, f"layer{i + 1}")(x)
        return torch.flatten(F.adaptive_avg_pool2d(x, 1), 1)


ARCHITECTURES = {  # name -> (bottleneck, blocks per stage), as torchvision's resnet18/34/50
    "resnet18": (False, (2, 2, 2, 2)),
    "resnet34": (False, (3, 4, 6, 3)),
    "resnet50": (True, (3, 4, 6, 3)),
}


def architecture_name(bottleneck: bool, blocks: tuple[int, ...], width: int) -> str:
    for name, arch in ARCHITECTURES.items():
        if arch == (bottleneck, blocks) and width == 64:
            return name
    kind = "bottleneck" if bottleneck else "basic"
    return f"resnet({kind}, blocks {list(blocks)}, width {width})"


# -- loading ----------------------------------------------------------------------------------
def _fail(path: Path, why: str) -> ModemUserError:
    return ModemUserError(
        f"encoder=frozen:{path}: {why}. Give an R3M model.pt (or its folder; download from "
        f"{R3M_URL}) or a torchvision ResNet state dict saved with torch.save(model.state_dict())."
    )


def _weights_file(path: str | Path) -> Path:
    """The checkpoint file of ``path`` (an R3M folder means its ``model.pt``)."""
    path = Path(path).expanduser()
    return path / "model.pt" if path.is_dir() else path


def read_resnet_state_dict(path: str | Path) -> tuple[dict[str, torch.Tensor], str]:
    """The ResNet weights in ``path`` with torchvision key names, and the format they came in
    ("r3m" or "torchvision"). Always reads the file (no cache)."""
    path = _weights_file(path)
    if not path.is_file():
        raise _fail(path, "no such file")
    try:
        raw = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # corrupt, not a torch file, or it holds code objects
        why = f"not a readable weights-only torch file ({type(exc).__name__}: {exc})"
        raise _fail(path, why) from None
    if not isinstance(raw, dict):
        raise _fail(path, f"holds a {type(raw).__name__}, not a state dict")
    fmt = "torchvision"
    if "r3m" in raw and isinstance(raw["r3m"], dict):
        raw, fmt = raw["r3m"], "r3m"
    else:
        for key in ("state_dict", "model"):
            if key in raw and isinstance(raw[key], dict):
                raw = raw[key]
                break
    state: dict[str, torch.Tensor] = {}
    for key, value in raw.items():
        if not isinstance(value, torch.Tensor):
            continue
        name = key.removeprefix("module.")
        if fmt == "r3m":
            if not name.startswith("convnet."):
                continue  # lang_enc / lang_rew: R3M's language heads
            name = name.removeprefix("convnet.")
        if name.startswith("fc."):
            continue  # the classifier (torchvision) is not part of the encoder
        state[name] = value
    if "conv1.weight" not in state or "layer1.0.conv1.weight" not in state:
        raise _fail(path, "has no ResNet weights (keys conv1.weight, layer1.0.conv1.weight)")
    return state, fmt


def infer_architecture(state: dict[str, torch.Tensor]) -> tuple[bool, tuple[int, ...], int]:
    """(bottleneck, blocks per stage, width) of a torchvision-style ResNet state dict."""
    bottleneck = "layer1.0.conv3.weight" in state
    counts: dict[int, int] = {}
    for key in state:
        match = re.match(r"layer(\d+)\.(\d+)\.", key)
        if match:
            stage, block = int(match.group(1)), int(match.group(2))
            counts[stage] = max(counts.get(stage, 0), block + 1)
    blocks = tuple(counts[s] for s in sorted(counts))
    return bottleneck, blocks, int(state["conv1.weight"].shape[0])


# What check_resnet_file read, for the next load_resnet: {(resolved file, mtime_ns, size, inode):
# (state dict, format)}, at most one entry. It holds one checkpoint's ResNet weights (float32:
# ~45 MB for ResNet-18, ~94 MB for ResNet-50) from the config check until the agent is built;
# load_resnet takes the entry out (and drops a stale one), so nothing stays held after that.
# A file changed in between (new mtime, size or inode) is read again.
_PENDING: dict[tuple[str, int, int, int], tuple[dict[str, torch.Tensor], str]] = {}


def _file_key(path: Path) -> tuple[str, int, int, int] | None:
    """(resolved path, mtime_ns, size, inode) of the file ``path``; None if it is not one."""
    try:
        st = path.stat()
    except OSError:
        return None
    return str(path.resolve()), st.st_mtime_ns, st.st_size, st.st_ino


def check_resnet_file(path: str | Path) -> None:
    """Raise ModemUserError unless ``path`` holds ResNet weights (read as
    :func:`read_resnet_state_dict` does). The weights read are kept for the next
    :func:`load_resnet` of the same unchanged file, so a run reads its checkpoint once; a
    second check of that file reads nothing."""
    file = _weights_file(path)
    key = _file_key(file)
    if key is not None and key in _PENDING:
        return
    weights = read_resnet_state_dict(path)
    _PENDING.clear()
    if key is not None and _file_key(file) == key:  # unchanged while it was read
        _PENDING[key] = weights


def _take_resnet_state_dict(path: str | Path) -> tuple[dict[str, torch.Tensor], str]:
    """:func:`read_resnet_state_dict`, served from what :func:`check_resnet_file` kept when it
    is the same unchanged file; the cache is empty afterwards either way."""
    key = _file_key(_weights_file(path))
    cached = _PENDING.pop(key, None) if key is not None else None
    _PENDING.clear()
    return cached if cached is not None else read_resnet_state_dict(path)


def load_resnet(path: str | Path) -> tuple[ResNet, str]:
    """A frozen (eval-mode, no-grad) ResNet from ``path``, and a one-line description. The
    file is read unless :func:`check_resnet_file` just read it (unchanged since)."""
    state, fmt = _take_resnet_state_dict(path)
    bottleneck, blocks, width = infer_architecture(state)
    net = ResNet(bottleneck, blocks, width)
    missing, unexpected = net.load_state_dict(state, strict=False)
    missing = [k for k in missing if not k.endswith("num_batches_tracked")]
    if missing or unexpected:
        raise _fail(
            Path(path),
            f"keys do not match a ResNet: missing {missing[:5]}, unexpected {unexpected[:5]}",
        )
    net.eval().requires_grad_(False)
    name = architecture_name(bottleneck, blocks, width)
    return net, f"{name} ({fmt} format, {net.feature_dim}-dim features) from {path}"


# -- the encoder module -----------------------------------------------------------------------
class FrozenImageEncoder(nn.Module):
    """uint8 frame stacks (B, 3k, S, S) -> concatenated per-frame features (B, k * F).

    The ResNet never trains: its parameters are frozen, it stays in eval mode (BatchNorm uses
    its stored statistics) whatever ``train()`` is called with, and it runs without autograd.
    """

    def __init__(self, resnet: ResNet, frame_stack: int) -> None:
        super().__init__()
        self.resnet = resnet.eval().requires_grad_(False)
        self.frame_stack = frame_stack
        self.output_dim = resnet.feature_dim * frame_stack
        self.register_buffer("mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1), False)
        self.register_buffer("std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1), False)

    def train(self, mode: bool = True) -> FrozenImageEncoder:
        super().train(mode)
        self.resnet.eval()
        return self

    def preprocess(self, frames: torch.Tensor) -> torch.Tensor:
        """uint8 (N, 3, S, S) -> normalised float (N, 3, 224, 224) as R3M does."""
        x = frames.float() / 255.0
        if x.shape[-2:] != (224, 224):
            h, w = x.shape[-2:]
            scale = 256 / min(h, w)
            size = (round(h * scale), round(w * scale))
            x = F.interpolate(x, size=size, mode="bilinear", align_corners=False, antialias=True)
            top, left = (size[0] - 224) // 2, (size[1] - 224) // 2
            x = x[..., top : top + 224, left : left + 224]
        return (x - self.mean) / self.std

    @torch.no_grad()
    def frame_features(self, frames: torch.Tensor, chunk: int = 64) -> torch.Tensor:
        """Features (N, F) of single frames (N, 3, S, S), ``chunk`` frames at a time."""
        parts = range(0, len(frames), chunk)
        return torch.cat([self.resnet(self.preprocess(frames[i : i + chunk])) for i in parts])

    def forward(self, rgb: torch.Tensor) -> torch.Tensor:
        b, c, h, w = rgb.shape
        frames = rgb.reshape(b * self.frame_stack, c // self.frame_stack, h, w)
        return self.frame_features(frames).reshape(b, self.output_dim)


def frozen_encoder_path(encoder: str) -> str | None:
    """The checkpoint path of ``encoder=frozen:<path>``; None for the learned conv encoder."""
    return encoder.partition(":")[2] if encoder.startswith("frozen:") else None
