"""ResNet-FPN image encoder: shapes, gradients, module tree across scales."""

from __future__ import annotations

import pytest
import torch

from dmm_align.models.features import ImageFeatures
from dmm_align.models.image import ResNetFPN
from dmm_align.registry import AXES

TINY = {"channels": (16, 32, 64), "coarse_dim": 32, "fine_dim": 16}
CPU = {"channels": (32, 64, 128), "coarse_dim": 64, "fine_dim": 64}
PAPER = {"channels": (128, 256, 512), "coarse_dim": 512, "fine_dim": 128}


@pytest.mark.parametrize("in_channels", [1, 3])
@pytest.mark.parametrize("size", [(64, 96), (120, 160)])
@pytest.mark.parametrize("widths", [TINY, CPU], ids=["tiny", "cpu"])
def test_output_shapes(in_channels: int, size: tuple[int, int], widths: dict) -> None:
    torch.manual_seed(0)
    net = ResNetFPN(in_channels, **widths).eval()
    height, width = size
    with torch.no_grad():
        out = net(torch.randn(2, in_channels, height, width))
    assert isinstance(out, ImageFeatures)
    assert out.feats_c.shape == (2, widths["coarse_dim"], height // 8, width // 8)
    assert out.feats_f.shape == (2, widths["fine_dim"], height // 2, width // 2)
    assert (out.stride_c, out.stride_f) == (8, 2)
    assert (out.dim_c, out.dim_f) == (widths["coarse_dim"], widths["fine_dim"])
    assert torch.isfinite(out.feats_c).all() and torch.isfinite(out.feats_f).all()


def test_full_resolution_fine_features() -> None:
    net = ResNetFPN(1, fine_stride=1, **TINY).eval()
    with torch.no_grad():
        out = net(torch.randn(1, 1, 48, 64))
    assert out.feats_f.shape == (1, TINY["fine_dim"], 48, 64)
    assert out.feats_c.shape == (1, TINY["coarse_dim"], 6, 8)
    assert out.stride_f == 1


def test_gradient_reaches_stem() -> None:
    torch.manual_seed(0)
    net = ResNetFPN(1, **TINY)
    image = torch.randn(1, 1, 32, 48, requires_grad=True)
    out = net(image)
    (out.feats_c.square().mean() + out.feats_f.square().mean()).backward()
    stem_grad = net.stem[0].weight.grad
    assert stem_grad is not None and stem_grad.abs().sum() > 0
    assert image.grad is not None and image.grad.abs().sum() > 0
    assert all(p.grad is not None for p in net.parameters())


def test_same_module_tree_at_both_scales() -> None:
    cpu = dict(ResNetFPN(1, **CPU).named_parameters())
    paper = dict(ResNetFPN(1, **PAPER).named_parameters())
    assert list(cpu) == list(paper)
    assert any(cpu[name].shape != paper[name].shape for name in cpu)
    modules = [[name for name, _ in ResNetFPN(1, **widths).named_modules()] for widths in (CPU, PAPER)]
    assert modules[0] == modules[1]


def test_rejects_bad_sizes() -> None:
    net = ResNetFPN(1, **TINY)
    with pytest.raises(ValueError, match="divisible by 8"):
        net(torch.zeros(1, 1, 30, 40))
    with pytest.raises(ValueError, match="expected"):
        net(torch.zeros(1, 3, 32, 32))
    with pytest.raises(ValueError, match="fine_stride"):
        ResNetFPN(1, fine_stride=4)


def test_registered() -> None:
    assert AXES["image_backbone"].get("resnet_fpn") is ResNetFPN


def test_bfloat16_encoder_returns_float32_features_near_the_float32_ones() -> None:
    torch.manual_seed(0)
    net = ResNetFPN(1, **TINY).eval()
    image = torch.randn(1, 1, 64, 96)
    with torch.no_grad():
        exact = net(image)
        net.precision = "bfloat16"
        rounded = net(image)
        net.train_precision = "bfloat16"
        assert torch.equal(net.train()(image).feats_f, rounded.feats_f)
    for name in ("feats_c", "feats_f"):
        a, b = getattr(exact, name), getattr(rounded, name)
        assert b.dtype == torch.float32
        # bfloat16 keeps 8 bits of mantissa: a few parts in a thousand per operation
        assert (a - b).norm() / a.norm() < 0.05, name
        assert not torch.equal(a, b), name


def test_auto_precision_takes_bfloat16_only_on_a_cpu_that_has_it(monkeypatch: pytest.MonkeyPatch) -> None:
    from dmm_align.models.image import resnet_fpn

    net = ResNetFPN(1, train_precision="auto", **TINY)
    cpu, gpu = torch.device("cpu"), torch.device("cuda")
    for native in (True, False):
        monkeypatch.setattr(resnet_fpn, "native_cpu_bfloat16", lambda native=native: native)
        assert net.compute_dtype(cpu, training=True) == (torch.bfloat16 if native else torch.float32)
        assert net.compute_dtype(gpu, training=True) == torch.float32
        assert net.compute_dtype(cpu, training=False) == torch.float32  # evaluation: precision
    default = ResNetFPN(1, **TINY)  # the class default: float32 both ways
    assert default.compute_dtype(cpu, True) == default.compute_dtype(cpu, False) == torch.float32
    with pytest.raises(ValueError, match="train_precision must be"):
        ResNetFPN(1, train_precision="half", **TINY)
