"""Visual backend ``dinov2``: frozen DINOv2 patch tokens from an intermediate layer (as FoundPose).

The input is resized to 224 x 224 = 16 x 14 px, so every one of the 16 x 16 patches is one
token; tokens of block ``layer`` (1-based; the final LayerNorm applied, as DINOv2's
``get_intermediate_layers(norm=True)``) form a (B, D, 16, 16) map.

Weights never download at run time. ``BackendConfig.dinov2_checkpoint`` is either
- a ``.pth`` state dict as released by facebookresearch/dinov2
  (``dinov2_<arch>_pretrain.pth``), loaded into the compact ViT below, whose parameter
  names match the release; or
- a local torch-hub directory (a clone of facebookresearch/dinov2 with ``hubconf.py``)
  holding that ``.pth`` file (top level or ``checkpoints/``): built with
  ``torch.hub.load(dir, "dinov2_<arch>", source="local", pretrained=False)``.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

from bopbench.core.errors import BackendError

from ..config import BackendConfig
from .base import VisualBackend, check_images

RELEASE_URL = "https://dl.fbaipublicfiles.com/dinov2/dinov2_{arch}/dinov2_{arch}{reg}_pretrain.pth"
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


@dataclass(frozen=True)
class ViTSpec:
    """Architecture of a DINOv2 ViT (patch 14)."""

    embed_dim: int
    depth: int
    num_heads: int
    ffn: str = "mlp"  # "mlp" | "swiglu"
    num_register_tokens: int = 0
    img_size: int = 518  # the released position embeddings are for 37 x 37 patches
    patch_size: int = 14


_BASE = {
    "vits14": ViTSpec(384, 12, 6),
    "vitb14": ViTSpec(768, 12, 12),
    "vitl14": ViTSpec(1024, 24, 16),
    "vitg14": ViTSpec(1536, 40, 24, ffn="swiglu"),
}
ARCHS: dict[str, ViTSpec] = {**_BASE}
for _k, _s in _BASE.items():
    ARCHS[_k + "_reg"] = ViTSpec(_s.embed_dim, _s.depth, _s.num_heads, _s.ffn, num_register_tokens=4)


class _Attention(nn.Module):
    def __init__(self, dim: int, heads: int):
        super().__init__()
        self.heads = heads
        self.qkv = nn.Linear(dim, 3 * dim)
        self.proj = nn.Linear(dim, dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        B, N, C = x.shape
        q, k, v = self.qkv(x).reshape(B, N, 3, self.heads, C // self.heads).permute(2, 0, 3, 1, 4)
        x = F.scaled_dot_product_attention(q, k, v)
        return self.proj(x.transpose(1, 2).reshape(B, N, C))


class _Mlp(nn.Module):
    def __init__(self, dim: int):
        super().__init__()
        self.fc1 = nn.Linear(dim, 4 * dim)
        self.fc2 = nn.Linear(4 * dim, dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.fc2(F.gelu(self.fc1(x)))


class _SwiGLU(nn.Module):
    def __init__(self, dim: int):
        super().__init__()
        hidden = (int(4 * dim * 2 / 3) + 7) // 8 * 8
        self.w12 = nn.Linear(dim, 2 * hidden)
        self.w3 = nn.Linear(hidden, dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        a, b = self.w12(x).chunk(2, dim=-1)
        return self.w3(F.silu(a) * b)


class _LayerScale(nn.Module):
    def __init__(self, dim: int):
        super().__init__()
        self.gamma = nn.Parameter(torch.ones(dim))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x * self.gamma


class _Block(nn.Module):
    def __init__(self, dim: int, heads: int, ffn: str):
        super().__init__()
        self.norm1 = nn.LayerNorm(dim, eps=1e-6)
        self.attn = _Attention(dim, heads)
        self.ls1 = _LayerScale(dim)
        self.norm2 = nn.LayerNorm(dim, eps=1e-6)
        self.mlp = _SwiGLU(dim) if ffn == "swiglu" else _Mlp(dim)
        self.ls2 = _LayerScale(dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = x + self.ls1(self.attn(self.norm1(x)))
        return x + self.ls2(self.mlp(self.norm2(x)))


class _PatchEmbed(nn.Module):
    def __init__(self, patch: int, dim: int):
        super().__init__()
        self.proj = nn.Conv2d(3, dim, kernel_size=patch, stride=patch)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.proj(x).flatten(2).transpose(1, 2)


class DinoViT(nn.Module):
    """A DINOv2 vision transformer whose state-dict names match the facebookresearch release."""

    def __init__(self, spec: ViTSpec):
        super().__init__()
        self.spec = spec
        self.patch_size = spec.patch_size
        self.num_register_tokens = spec.num_register_tokens
        d = spec.embed_dim
        n = (spec.img_size // spec.patch_size) ** 2
        self.patch_embed = _PatchEmbed(spec.patch_size, d)
        self.cls_token = nn.Parameter(torch.zeros(1, 1, d))
        self.pos_embed = nn.Parameter(torch.zeros(1, n + 1, d))
        if spec.num_register_tokens:
            self.register_tokens = nn.Parameter(torch.zeros(1, spec.num_register_tokens, d))
        self.mask_token = nn.Parameter(torch.zeros(1, d))
        self.blocks = nn.ModuleList([_Block(d, spec.num_heads, spec.ffn) for _ in range(spec.depth)])
        self.norm = nn.LayerNorm(d, eps=1e-6)
        nn.init.trunc_normal_(self.pos_embed, std=0.02)
        nn.init.normal_(self.cls_token, std=1e-6)

    @property
    def n_blocks(self) -> int:
        return len(self.blocks)

    def _pos_embed(self, h: int, w: int) -> torch.Tensor:
        pos = self.pos_embed.float()
        n = pos.shape[1] - 1
        side = int(math.sqrt(n))
        if h == side and w == side:
            return pos
        grid = pos[:, 1:].reshape(1, side, side, -1).permute(0, 3, 1, 2)
        # DINOv2 interpolates with a +0.1 offset on the scale factor (its floating-point fix).
        grid = F.interpolate(grid, scale_factor=((h + 0.1) / side, (w + 0.1) / side), mode="bicubic")
        grid = grid[:, :, :h, :w].permute(0, 2, 3, 1).reshape(1, h * w, -1)
        return torch.cat([pos[:, :1], grid], dim=1)

    def _tokens(self, x: torch.Tensor) -> torch.Tensor:
        B, _, H, W = x.shape
        h, w = H // self.patch_size, W // self.patch_size
        t = torch.cat([self.cls_token.expand(B, -1, -1), self.patch_embed(x)], dim=1)
        t = t + self._pos_embed(h, w).to(t.dtype)
        if self.num_register_tokens:
            t = torch.cat([t[:, :1], self.register_tokens.expand(B, -1, -1), t[:, 1:]], dim=1)
        return t

    def get_intermediate_layers(self, x: torch.Tensor, n=1, reshape: bool = False, return_class_token: bool = False, norm: bool = True):
        """As DINOv2: outputs of the last ``n`` blocks (int) or of blocks ``n`` (0-based list)."""
        take = set(range(len(self.blocks) - n, len(self.blocks)) if isinstance(n, int) else n)
        t = self._tokens(x)
        outs = []
        for i, blk in enumerate(self.blocks):
            t = blk(t)
            if i in take:
                outs.append(self.norm(t) if norm else t)
        skip = 1 + self.num_register_tokens
        patches = [o[:, skip:] for o in outs]
        if reshape:
            B, _, H, W = x.shape
            patches = [p.reshape(B, H // self.patch_size, W // self.patch_size, -1).permute(0, 3, 1, 2) for p in patches]
        if return_class_token:
            return tuple(zip(patches, [o[:, 0] for o in outs]))
        return tuple(patches)


def _weights_file(directory: Path, arch: str) -> Path | None:
    base, _, reg = arch.partition("_")
    name = f"dinov2_{base}{'_reg4' if reg else ''}_pretrain.pth"
    for cand in (directory / name, directory / "checkpoints" / name):
        if cand.is_file():
            return cand
    return None


def _missing(path: str, arch: str, detail: str) -> BackendError:
    base, _, reg = arch.partition("_")
    url = RELEASE_URL.format(arch=base, reg="_reg4" if reg else "")
    return BackendError(
        f"backends.dinov2_checkpoint: {detail} (looked for {path!r}). DINOv2 weights are not downloaded at run "
        f"time: get them from the facebookresearch/dinov2 release ({url}) and set backends.dinov2_checkpoint "
        "to the .pth file, or to a local clone of github.com/facebookresearch/dinov2 holding it."
    )


def _load_state(path: Path) -> dict:
    state = torch.load(path, map_location="cpu", weights_only=True)
    for key in ("model", "teacher", "state_dict"):
        if isinstance(state, dict) and key in state and isinstance(state[key], dict):
            state = state[key]
    return {k.removeprefix("backbone."): v for k, v in state.items()}


def load_dinov2(checkpoint: str, arch: str) -> nn.Module:
    """Build a frozen DINOv2 ``arch`` (e.g. ``vitl14``, ``vitg14_reg``) from a local checkpoint.

    Raises BackendError (naming the path and the release URL) when the weights are missing,
    the arch unknown, or the checkpoint does not fit the arch.
    """
    if arch not in ARCHS:
        raise BackendError(f"backends.dinov2_arch: unknown DINOv2 arch {arch!r}; known: {', '.join(sorted(ARCHS))}")
    if not checkpoint:
        raise _missing(checkpoint, arch, "no checkpoint configured")
    path = Path(checkpoint).expanduser()
    if path.is_dir():
        weights = _weights_file(path, arch)
        if weights is None:
            raise _missing(str(path), arch, f"directory {path} holds no DINOv2 {arch} weights file")
        if (path / "hubconf.py").is_file():
            model = torch.hub.load(str(path), f"dinov2_{arch}", source="local", pretrained=False)
        else:
            model = DinoViT(ARCHS[arch])
        path = weights
    elif path.is_file():
        model = DinoViT(ARCHS[arch])
    else:
        raise _missing(str(path), arch, "checkpoint not found")
    try:
        model.load_state_dict(_load_state(path), strict=True)
    except RuntimeError as exc:
        raise BackendError(f"{path}: not a DINOv2 {arch} checkpoint ({str(exc).splitlines()[0]})") from exc
    return model


class DinoV2Backend(VisualBackend):
    """DINOv2 patch tokens of one block as a dense (B, D, 16, 16) map over a 224 px input."""

    name = "dinov2"
    patch_stride = 14
    input_size = 224

    def __init__(self, model: nn.Module, layer: int, device: str = "cpu"):
        """``model``: a DINOv2 ViT (``DinoViT`` or the torch-hub one); ``layer``: 1-based block index."""
        n_blocks = len(model.blocks)
        if not 1 <= int(layer) <= n_blocks:
            raise BackendError(f"backends.dinov2_layer: {layer} is out of range 1..{n_blocks} for this model")
        self.device = torch.device(device)
        self.model = model.to(self.device).eval()
        for p in self.model.parameters():
            p.requires_grad_(False)
        self.layer = int(layer)
        self.dim = int(model.pos_embed.shape[-1])
        self._mean = torch.tensor(IMAGENET_MEAN, device=self.device).view(1, 3, 1, 1)
        self._std = torch.tensor(IMAGENET_STD, device=self.device).view(1, 3, 1, 1)

    @classmethod
    def from_config(cls, cfg: BackendConfig) -> "DinoV2Backend":
        return cls(load_dinov2(cfg.dinov2_checkpoint, cfg.dinov2_arch), cfg.dinov2_layer, cfg.device)

    @torch.no_grad()
    def dense_features(self, images: np.ndarray) -> torch.Tensor:
        """(B, H, W, 3) uint8 RGB -> (B, D, 16, 16) float32 (input resized to 224 x 224)."""
        images = check_images(images, "dinov2")
        x = torch.from_numpy(np.ascontiguousarray(images)).to(self.device).permute(0, 3, 1, 2).float() / 255.0
        if x.shape[-2:] != (self.input_size, self.input_size):
            x = F.interpolate(x, size=(self.input_size, self.input_size), mode="bilinear", align_corners=False, antialias=True)
        x = (x - self._mean) / self._std
        (tokens,) = self.model.get_intermediate_layers(x, n=[self.layer - 1], reshape=True, norm=True)
        return tokens.float().cpu().contiguous()
