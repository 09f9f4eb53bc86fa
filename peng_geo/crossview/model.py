"""ConvNeXt encoders for cross-view retrieval, in plain torch with timm's parameter names.

timm cannot be installed beside this project's torch, so :class:`ConvNeXt` re-implements timm's ``ConvNeXt``
(``convnext_tiny`` by default: depths 3-3-9-3, widths 96-192-384-768) with the same module tree, so a timm or
Sample4Geo state dict converted to safetensors loads by key: ``stem.0`` (4x4 patchify conv), ``stem.1``
(LayerNorm2d), ``stages.<i>.downsample.{0,1}`` (LayerNorm2d, 2x2 stride-2 conv; stages 1-3),
``stages.<i>.blocks.<j>.{conv_dw, norm, mlp.fc1, mlp.fc2, gamma}``, ``head.norm`` (LayerNorm2d after global average
pooling) and ``head.fc`` (only when the embedding is narrower or wider than the last stage: a linear projection; the
768-d ConvNeXt-T embedding has none, as timm's ``num_classes=0``).

:class:`CrossViewModel` holds two encoders without weight sharing, ``street`` and ``satellite`` (state-dict keys
``street.<timm key>``, ``satellite.<timm key>``), and the learnable InfoNCE temperature ``logit_scale`` (as
Sample4Geo). Embeddings are L2-normalised, so a dot product is the cosine similarity.

Shapes: images are float tensors (B, 3, H, W) in [0, 1] (RGB); ImageNet mean/std normalisation happens inside.
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from typing import Any

import torch
import torch.nn.functional as F
from torch import nn

from peng_geo.errors import CrossViewError

# depths, widths (timm's definitions); "cpu_small" is ours: a 4-stage ConvNeXt small enough to train on a CPU core.
ARCHS: dict[str, tuple[tuple[int, ...], tuple[int, ...]]] = {
    "convnext_tiny": ((3, 3, 9, 3), (96, 192, 384, 768)),
    "convnext_nano": ((2, 2, 8, 2), (80, 160, 320, 640)),
    "convnext_pico": ((2, 2, 6, 2), (64, 128, 256, 512)),
    "convnext_femto": ((2, 2, 6, 2), (48, 96, 192, 384)),
    "convnext_atto": ((2, 2, 6, 2), (40, 80, 160, 320)),
    "cpu_small": ((1, 1, 2, 1), (24, 48, 96, 192)),
}
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


@dataclass(frozen=True)
class ModelSpec:
    """Everything that decides what a checkpoint's embeddings mean (stored in its metadata).

    ``street_size`` and ``satellite_size`` are (width, height) of the encoder inputs; ``heading_aligned``: the
    satellite tile is rotated so that the street view's heading points up (then the index holds tiles at
    ``rotations`` headings, and a query's compass heading picks one); otherwise tiles stay north up."""

    arch: str = "convnext_tiny"
    embed_dim: int = 768
    street_size: tuple[int, int] = (128, 96)
    satellite_size: tuple[int, int] = (128, 128)
    heading_aligned: bool = True
    extra: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.arch not in ARCHS:
            raise CrossViewError(f"unknown cross-view architecture {self.arch!r}; known: {sorted(ARCHS)}")
        if int(self.embed_dim) < 1:
            raise CrossViewError(f"embed_dim must be >= 1, got {self.embed_dim}")
        for name in ("street_size", "satellite_size"):
            w, h = (int(v) for v in getattr(self, name))
            if w < 32 or h < 32:
                raise CrossViewError(f"{name} must be at least 32 x 32 pixels (ConvNeXt downsamples 32x), got "
                                     f"{w} x {h}")
            object.__setattr__(self, name, (w, h))

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["street_size"], d["satellite_size"] = list(self.street_size), list(self.satellite_size)
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "ModelSpec":
        known = {"arch", "embed_dim", "street_size", "satellite_size", "heading_aligned", "extra"}
        return cls(**{k: (tuple(v) if k.endswith("_size") else v) for k, v in d.items() if k in known})


class LayerNorm2d(nn.LayerNorm):
    """LayerNorm over the channels of a (B, C, H, W) tensor (timm's ``LayerNorm2d``)."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = x.permute(0, 2, 3, 1)
        x = F.layer_norm(x, self.normalized_shape, self.weight, self.bias, self.eps)
        return x.permute(0, 3, 1, 2)


class Mlp(nn.Module):
    def __init__(self, dim: int, hidden: int) -> None:
        super().__init__()
        self.fc1 = nn.Linear(dim, hidden)
        self.act = nn.GELU()
        self.fc2 = nn.Linear(hidden, dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.fc2(self.act(self.fc1(x)))


class ConvNeXtBlock(nn.Module):
    """Depthwise 7x7 conv, LayerNorm, MLP (4x), layer scale ``gamma``, residual (timm's ``ConvNeXtBlock``)."""

    def __init__(self, dim: int, ls_init_value: float = 1e-6, drop_path: float = 0.0) -> None:
        super().__init__()
        self.conv_dw = nn.Conv2d(dim, dim, kernel_size=7, padding=3, groups=dim)
        self.norm = nn.LayerNorm(dim, eps=1e-6)
        self.mlp = Mlp(dim, 4 * dim)
        self.gamma = nn.Parameter(torch.full((dim,), float(ls_init_value)))
        self.drop_path = float(drop_path)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        shortcut = x
        x = self.conv_dw(x).permute(0, 2, 3, 1)
        x = self.mlp(self.norm(x)).permute(0, 3, 1, 2)
        x = x * self.gamma.reshape(1, -1, 1, 1)
        if self.training and self.drop_path > 0:
            keep = 1.0 - self.drop_path
            x = x * x.new_empty(x.shape[0], 1, 1, 1).bernoulli_(keep) / keep
        return x + shortcut


class ConvNeXtStage(nn.Module):
    def __init__(self, in_dim: int, out_dim: int, depth: int, downsample: bool, drop_path: float) -> None:
        super().__init__()
        self.downsample = (nn.Sequential(LayerNorm2d(in_dim, eps=1e-6), nn.Conv2d(in_dim, out_dim, 2, stride=2))
                           if downsample else nn.Identity())
        self.blocks = nn.Sequential(*[ConvNeXtBlock(out_dim, drop_path=drop_path) for _ in range(depth)])

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.blocks(self.downsample(x))


class Head(nn.Module):
    """Global average pool, LayerNorm (``head.norm``), optional projection (``head.fc``)."""

    def __init__(self, dim: int, embed_dim: int) -> None:
        super().__init__()
        self.norm = LayerNorm2d(dim, eps=1e-6)
        self.fc = nn.Linear(dim, embed_dim) if embed_dim != dim else nn.Identity()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self.norm(x.mean(dim=(2, 3), keepdim=True)).flatten(1)
        return self.fc(x)


class ConvNeXt(nn.Module):
    """One encoder: image (B, 3, H, W) in [0, 1] -> embedding (B, embed_dim), L2-normalised."""

    def __init__(self, arch: str = "convnext_tiny", embed_dim: int = 768, drop_path: float = 0.0) -> None:
        super().__init__()
        if arch not in ARCHS:
            raise CrossViewError(f"unknown cross-view architecture {arch!r}; known: {sorted(ARCHS)}")
        depths, dims = ARCHS[arch]
        self.stem = nn.Sequential(nn.Conv2d(3, dims[0], kernel_size=4, stride=4), LayerNorm2d(dims[0], eps=1e-6))
        self.stages = nn.Sequential(*[ConvNeXtStage(dims[max(i - 1, 0)], dims[i], depths[i], i > 0, drop_path)
                                      for i in range(len(depths))])
        self.head = Head(dims[-1], embed_dim)
        self.register_buffer("mean", torch.tensor(IMAGENET_MEAN).reshape(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(IMAGENET_STD).reshape(1, 3, 1, 1), persistent=False)
        self.apply(_init_weights)

    def features(self, x: torch.Tensor) -> torch.Tensor:
        return self.stages(self.stem((x - self.mean) / self.std))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.normalize(self.head(self.features(x)), dim=-1)


def _init_weights(m: nn.Module) -> None:
    # timm's: truncated normal (std 0.02) for convs and linears, zero biases.
    if isinstance(m, (nn.Conv2d, nn.Linear)):
        nn.init.trunc_normal_(m.weight, std=0.02)
        if m.bias is not None:
            nn.init.zeros_(m.bias)


class CrossViewModel(nn.Module):
    """Street and satellite encoders (no weight sharing) and the InfoNCE temperature."""

    def __init__(self, spec: ModelSpec | None = None, drop_path: float = 0.0) -> None:
        super().__init__()
        self.spec = spec or ModelSpec()
        self.street = ConvNeXt(self.spec.arch, self.spec.embed_dim, drop_path)
        self.satellite = ConvNeXt(self.spec.arch, self.spec.embed_dim, drop_path)
        self.logit_scale = nn.Parameter(torch.tensor(math.log(1 / 0.07)))

    def embed_street(self, x: torch.Tensor) -> torch.Tensor:
        return self.street(x)

    def embed_satellite(self, x: torch.Tensor) -> torch.Tensor:
        return self.satellite(x)

    def logits(self, street: torch.Tensor, satellite: torch.Tensor) -> torch.Tensor:
        """(B, B) scaled cosine similarities of L2-normalised embeddings; the scale is capped at 100 (as CLIP)."""
        return self.logit_scale.exp().clamp(max=100.0) * street @ satellite.T


def infonce_loss(logits: torch.Tensor) -> torch.Tensor:
    """Symmetric InfoNCE: cross-entropy of each street row over the satellites and each satellite column over the
    streets, the positives on the diagonal."""
    target = torch.arange(logits.shape[0], device=logits.device)
    return 0.5 * (F.cross_entropy(logits, target) + F.cross_entropy(logits.T, target))


def choose_device(device: str = "auto") -> torch.device:
    """``"auto"``: CUDA when present, else CPU; ``"cpu"``, ``"cuda"``, ``"cuda:1"`` as given (CUDA checked)."""
    if device in (None, "", "auto"):
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    dev = torch.device(device)
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise CrossViewError(f"device {device!r} was asked for but CUDA is not available here; use 'cpu' or 'auto'")
    return dev


def count_parameters(module: nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())
