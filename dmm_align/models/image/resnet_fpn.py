"""ResNet-FPN image encoder of 2D3D-MATR (GroupNorm + LeakyReLU basic blocks, top-down FPN decoder).

Encoder: a 7x7 stride-2 stem (1/2), then three stages of two basic blocks at 1/2, 1/4 and 1/8 with widths
``channels = (c0, c1, c2)`` (128 / 256 / 512 in 2D3D-MATR). Decoder (the reference's ``decoder*``):

- ``head_c``: 1x1 conv c2 -> coarse_dim on the 1/8 stage: ``feats_c``;
- 1/4: lateral 1x1 c1 -> coarse_dim + bilinear-upsampled ``feats_c``, fused by
  3x3 conv+GN+act (coarse_dim) and 3x3 conv (coarse_dim -> c1);
- 1/2: lateral 1x1 c0 -> c1 of the 1/2 stage + upsampled 1/4 latent, fused to c0 the same way;
- stem lateral 1x1 c0 -> c0 + the 1/2 latent, bilinearly upsampled to full resolution when
  ``fine_stride == 1``, fused by 3x3 conv+GN+act and 3x3 conv (c0), then ``out_proj`` 1x1 c0 -> fine_dim.

With ``channels=(128, 256, 512)``, ``coarse_dim=512``, ``fine_dim=128``, ``fine_stride=1`` this is the
2D3D-MATR image backbone. Widths are arguments only: the module tree is the same at every scale.

``train_precision="bfloat16"`` runs the encoder under bfloat16 autocast while training and returns float32
features; evaluation and inference compute in ``precision`` (float32 unless set). On a CPU with native
bfloat16 arithmetic (AVX512-BF16 or AMX) the encoder's forward and backward at ``scale=cpu`` take about 60 %
of their float32 time (oneDNN's bfloat16 convolutions); elsewhere bfloat16 is emulated and slower, so
``"auto"`` takes bfloat16 only for CPU inputs on such a CPU, float32 otherwise. Inference stays float32 by
default because a fixed checkpoint's registrations are not stable under bfloat16 features: RANSAC on
slightly moved correspondences flips near-threshold pairs (``benchmarks/results/speedup_equality.md``).
"""

from __future__ import annotations

import functools
from collections.abc import Sequence
from typing import Literal

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from dmm_align.models.features import ImageFeatures
from dmm_align.registry import AXES

__all__ = ["ConvNormAct", "BasicBlock", "ResNetFPN", "Precision", "native_cpu_bfloat16"]

Precision = Literal["float32", "bfloat16", "auto"]


@functools.cache
def native_cpu_bfloat16() -> bool:
    """Whether this CPU computes bfloat16 natively (AVX512-BF16 or AMX-BF16), not by emulation."""
    capabilities = torch.cpu.get_capabilities()
    return bool(capabilities.get("avx512_bf16") or capabilities.get("amx_bf16"))


def _groups(num_channels: int, max_groups: int) -> int:
    """Largest divisor of ``num_channels`` not above ``max_groups``."""
    return max(g for g in range(1, min(max_groups, num_channels) + 1) if num_channels % g == 0)


class ConvNormAct(nn.Sequential):
    """Conv2d ("same" padding) -> optional GroupNorm -> optional LeakyReLU.

    The convolution has a bias only when no normalization follows.
    """

    def __init__(
        self,
        in_channels: int,
        out_channels: int,
        kernel_size: int,
        stride: int = 1,
        norm: bool = True,
        activation: bool = True,
        norm_groups: int = 32,
        negative_slope: float = 0.2,
    ) -> None:
        layers: list[nn.Module] = [
            nn.Conv2d(in_channels, out_channels, kernel_size, stride, padding=kernel_size // 2, bias=not norm)
        ]
        if norm:
            layers.append(nn.GroupNorm(_groups(out_channels, norm_groups), out_channels))
        if activation:
            layers.append(nn.LeakyReLU(negative_slope))
        super().__init__(*layers)


class BasicBlock(nn.Module):
    """ResNet basic block: two 3x3 conv+GN (act after the first), a 3x3 conv+GN shortcut when strided."""

    def __init__(
        self,
        in_channels: int,
        out_channels: int,
        stride: int = 1,
        norm_groups: int = 32,
        negative_slope: float = 0.2,
    ) -> None:
        super().__init__()
        common = {"norm_groups": norm_groups, "negative_slope": negative_slope}
        self.conv1 = ConvNormAct(in_channels, out_channels, 3, stride, **common)
        self.conv2 = ConvNormAct(out_channels, out_channels, 3, 1, activation=False, **common)
        self.shortcut = (
            ConvNormAct(in_channels, out_channels, 3, stride, activation=False, **common)
            if stride != 1 or in_channels != out_channels
            else nn.Identity()
        )
        self.act = nn.LeakyReLU(negative_slope)

    def forward(self, x: Tensor) -> Tensor:
        """(B, C_in, H, W) -> (B, C_out, H / stride, W / stride)."""
        return self.act(self.conv2(self.conv1(x)) + self.shortcut(x))


def _upsample(x: Tensor, size: Sequence[int]) -> Tensor:
    return F.interpolate(x, size=tuple(size), mode="bilinear", align_corners=True)


@AXES["image_backbone"].register("resnet_fpn")
class ResNetFPN(nn.Module):
    """ResNet-FPN image encoder returning 1/8 coarse and 1/2 (or full-resolution) fine feature maps.

    Args:
        in_channels: 1 (grayscale, as 2D3D-MATR) or 3.
        channels: widths (c0, c1, c2) of the 1/2, 1/4 and 1/8 stages (the stem has c0).
        coarse_dim: width of ``feats_c`` (and of the 1/4 decoder level).
        fine_dim: width of ``feats_f``.
        fine_stride: 2 (decode to 1/2, CPU-friendly) or 1 (full resolution, as 2D3D-MATR).
        precision: the encoder's arithmetic in evaluation and inference: ``"float32"``, ``"bfloat16"``
            (autocast; features returned in float32) or ``"auto"`` (bfloat16 for CPU inputs on a CPU with
            native bfloat16, else float32).
        train_precision: the same while training (``self.training``); None: ``precision``.
        norm_groups: GroupNorm groups (at most; reduced to a divisor of narrow widths).
        negative_slope: LeakyReLU slope.

    Example:
        >>> import torch
        >>> net = ResNetFPN(1, channels=(32, 64, 128), coarse_dim=64, fine_dim=64)
        >>> out = net(torch.zeros(1, 1, 64, 96))
        >>> tuple(out.feats_c.shape), tuple(out.feats_f.shape)
        ((1, 64, 8, 12), (1, 64, 32, 48))
    """

    def __init__(
        self,
        in_channels: int = 1,
        channels: Sequence[int] = (128, 256, 512),
        coarse_dim: int = 512,
        fine_dim: int = 128,
        fine_stride: int = 2,
        precision: Precision = "float32",
        train_precision: Precision | None = None,
        norm_groups: int = 32,
        negative_slope: float = 0.2,
    ) -> None:
        super().__init__()
        if fine_stride not in (1, 2):
            raise ValueError(f"fine_stride must be 1 or 2, got {fine_stride}")
        for name, value in (("precision", precision), ("train_precision", train_precision)):
            if value not in ("float32", "bfloat16", "auto") and not (name == "train_precision" and value is None):
                raise ValueError(f"{name} must be 'float32', 'bfloat16' or 'auto', got {value!r}")
        if len(channels) != 3:
            raise ValueError(f"channels must have 3 widths (1/2, 1/4, 1/8), got {list(channels)}")
        c0, c1, c2 = (int(c) for c in channels)
        self.in_channels = in_channels
        self.fine_stride = fine_stride
        self.precision = precision
        self.train_precision = precision if train_precision is None else train_precision
        self.coarse_dim = coarse_dim
        self.fine_dim = fine_dim
        common = {"norm_groups": norm_groups, "negative_slope": negative_slope}

        self.stem = ConvNormAct(in_channels, c0, 7, 2, **common)  # 1/2
        self.stage1 = nn.Sequential(BasicBlock(c0, c0, 1, **common), BasicBlock(c0, c0, 1, **common))  # 1/2
        self.stage2 = nn.Sequential(BasicBlock(c0, c1, 2, **common), BasicBlock(c1, c1, 1, **common))  # 1/4
        self.stage3 = nn.Sequential(BasicBlock(c1, c2, 2, **common), BasicBlock(c2, c2, 1, **common))  # 1/8

        self.head_c = ConvNormAct(c2, coarse_dim, 1, norm=False, activation=False)
        self.lateral2 = ConvNormAct(c1, coarse_dim, 1, norm=False, activation=False)
        self.fuse2 = nn.Sequential(
            ConvNormAct(coarse_dim, coarse_dim, 3, **common),
            ConvNormAct(coarse_dim, c1, 3, norm=False, activation=False),
        )
        self.lateral1 = ConvNormAct(c0, c1, 1, norm=False, activation=False)
        self.fuse1 = nn.Sequential(
            ConvNormAct(c1, c1, 3, **common),
            ConvNormAct(c1, c0, 3, norm=False, activation=False),
        )
        self.lateral_stem = ConvNormAct(c0, c0, 1, norm=False, activation=False)
        self.fuse_f = nn.Sequential(
            ConvNormAct(c0, c0, 3, **common),
            ConvNormAct(c0, c0, 3, norm=False, activation=False),
        )
        self.out_proj = ConvNormAct(c0, fine_dim, 1, norm=False, activation=False)

    def compute_dtype(self, device: torch.device, training: bool) -> torch.dtype:
        """The dtype the encoder computes in for inputs on ``device``, training or not."""
        precision = self.train_precision if training else self.precision
        if precision == "bfloat16":
            return torch.bfloat16
        if precision == "auto" and device.type == "cpu" and native_cpu_bfloat16():
            return torch.bfloat16
        return torch.float32

    def forward(self, image: Tensor) -> ImageFeatures:
        """Encodes images.

        Args:
            image: (B, in_channels, h, w) network input, h and w divisible by 8.

        Returns:
            :class:`ImageFeatures` with float32 ``feats_c`` (B, coarse_dim, h/8, w/8) and ``feats_f``
            (B, fine_dim, h/fine_stride, w/fine_stride).
        """
        if image.ndim != 4 or image.shape[1] != self.in_channels:
            raise ValueError(f"expected (B, {self.in_channels}, h, w) images, got {tuple(image.shape)}")
        height, width = image.shape[-2:]
        if height % 8 or width % 8:
            raise ValueError(f"image size must be divisible by 8, got {height}x{width}")
        dtype = self.compute_dtype(image.device, self.training)
        if dtype == torch.float32:
            feats_c, feats_f = self._encode(image)
        else:
            with torch.autocast(device_type=image.device.type, dtype=dtype):
                feats_c, feats_f = self._encode(image)
        return ImageFeatures(
            feats_c=feats_c.float(), feats_f=feats_f.float(), stride_c=8, stride_f=self.fine_stride
        )

    def _encode(self, image: Tensor) -> tuple[Tensor, Tensor]:
        """(B, in_channels, h, w) -> coarse (B, coarse_dim, h/8, w/8), fine (B, fine_dim, h/s, w/s) maps."""
        height, width = image.shape[-2:]
        feats_stem = self.stem(image)  # (B, c0, h/2, w/2)
        feats_2 = self.stage1(feats_stem)  # (B, c0, h/2, w/2)
        feats_4 = self.stage2(feats_2)  # (B, c1, h/4, w/4)
        feats_8 = self.stage3(feats_4)  # (B, c2, h/8, w/8)

        feats_c = self.head_c(feats_8)  # (B, coarse_dim, h/8, w/8)
        # top-down: (B, c1, h/4, w/4), then (B, c0, h/2, w/2)
        latent_4 = self.fuse2(self.lateral2(feats_4) + _upsample(feats_c, feats_4.shape[-2:]))
        latent_2 = self.fuse1(self.lateral1(feats_2) + _upsample(latent_4, feats_2.shape[-2:]))
        latent_f = self.lateral_stem(feats_stem) + latent_2
        if self.fine_stride == 1:
            latent_f = _upsample(latent_f, (height, width))  # (B, c0, h, w)
        feats_f = self.out_proj(self.fuse_f(latent_f))  # (B, fine_dim, h/s, w/s)
        return feats_c, feats_f
