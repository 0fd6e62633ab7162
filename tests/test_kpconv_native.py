"""The fused KPConv aggregation (``dmm_align/models/point/kpconv_aggregate.c``) against the PyTorch path."""

from __future__ import annotations

import logging
from pathlib import Path

import pytest
import torch

from dmm_align.models.point import KPConv, KPConvFPN, kernel_points, radius_neighbors
from dmm_align.models.point import native
from dmm_align.models.point.kpconv import kernel_influence
from dmm_align.models.point.ops import gather_padded

needs_native = pytest.mark.skipif(not native.native_available(), reason="no C compiler here: the fused KPConv is not built")


def _cloud(num_points: int, seed: int) -> torch.Tensor:
    generator = torch.Generator().manual_seed(seed)
    return torch.rand(num_points, 3, generator=generator) * 0.4


def _neighbors(queries: torch.Tensor, support: torch.Tensor, radius: float, cap: int) -> torch.Tensor:
    return radius_neighbors(queries, torch.tensor([len(queries)]), support, torch.tensor([len(support)]), radius, cap)


def _torch_aggregate(feats, q_points, s_points, neighbors, kernel, sigma):
    """The PyTorch path's (M, K, C) aggregation: influences times gathered features."""
    influence, _ = kernel_influence(q_points, s_points, neighbors, kernel, sigma)
    return torch.bmm(influence, gather_padded(feats, neighbors))


@needs_native
@pytest.mark.parametrize("channels", [1, 8, 13])
@pytest.mark.parametrize("num_kernel", [1, 15, 17])
def test_fused_aggregation_matches_the_pytorch_path_with_its_gradient(channels: int, num_kernel: int) -> None:
    support = _cloud(300, 0)
    queries = support[::3]  # a strided layer's queries: fewer than the support points
    neighbors = _neighbors(queries, support, 0.08, 20)
    neighbors[:5, -3:] = len(support)  # more padding in the first rows
    kernel = kernel_points(num_kernel, 0.08)
    feats = torch.randn(len(support), channels, requires_grad=True)
    expected = _torch_aggregate(feats, queries, support, neighbors, kernel, 0.06)
    fused = native.kpconv_aggregate(feats, queries, support, neighbors, kernel, 0.06)
    assert fused.shape == (len(queries), num_kernel, channels)
    torch.testing.assert_close(fused, expected, rtol=1e-5, atol=1e-5)
    grad_out = torch.randn_like(expected)
    (grad_expected,) = torch.autograd.grad(expected, feats, grad_out)
    (grad_fused,) = torch.autograd.grad(fused, feats, grad_out)
    torch.testing.assert_close(grad_fused, grad_expected, rtol=1e-5, atol=1e-5)


@needs_native
def test_fused_aggregation_is_deterministic_per_thread_count() -> None:
    support = _cloud(2000, 1)
    neighbors = _neighbors(support, support, 0.05, 30)
    kernel = kernel_points(15, 0.05)
    feats = torch.randn(len(support), 8, requires_grad=True)
    grad_out = torch.randn(len(support), 15, 8)
    threads = torch.get_num_threads()
    results = {}
    try:
        for count in (1, 3, 3):
            torch.set_num_threads(count)
            out = native.kpconv_aggregate(feats, support, support, neighbors, kernel, 0.04)
            (grad,) = torch.autograd.grad(out, feats, grad_out)
            results.setdefault(count, []).append((out, grad))
    finally:
        torch.set_num_threads(threads)
    (one_out, one_grad), = results[1]
    (three_out, three_grad), (again_out, again_grad) = results[3]
    assert torch.equal(three_out, one_out)  # each query is summed by one thread, in one order
    assert torch.equal(three_out, again_out) and torch.equal(three_grad, again_grad)
    torch.testing.assert_close(three_grad, one_grad, rtol=1e-5, atol=1e-5)  # per-thread buffers, summed in order


@needs_native
def test_more_torch_threads_than_the_kernel_takes_still_run() -> None:
    support = _cloud(200, 6)
    neighbors = _neighbors(support, support, 0.1, 12)
    kernel = kernel_points(15, 0.1)
    feats = torch.randn(len(support), 4, requires_grad=True)
    threads = torch.get_num_threads()
    try:
        torch.set_num_threads(1)
        expected = native.kpconv_aggregate(feats, support, support, neighbors, kernel, 0.08)
        torch.set_num_threads(native.MAX_THREADS + 6)
        many = native.kpconv_aggregate(feats, support, support, neighbors, kernel, 0.08)
        (grad,) = torch.autograd.grad(many, feats, torch.ones_like(many))
    finally:
        torch.set_num_threads(threads)
    assert torch.equal(many, expected) and torch.isfinite(grad).all()


@needs_native
def test_fused_kpconv_matches_the_pytorch_kpconv() -> None:
    torch.manual_seed(0)
    support = _cloud(400, 2)
    neighbors = _neighbors(support, support, 0.1, 24)
    reference = KPConv(6, 5, 15, radius=0.1, sigma=0.08, fused=False)
    fused = KPConv(6, 5, 15, radius=0.1, sigma=0.08, fused=True)
    fused.load_state_dict(reference.state_dict())
    feats = torch.randn(len(support), 6, requires_grad=True)
    outputs = [conv(feats, support, support, neighbors) for conv in (reference, fused)]
    torch.testing.assert_close(outputs[1], outputs[0], rtol=1e-5, atol=1e-6)
    grads = [torch.autograd.grad(out.square().sum(), [feats, conv.weights]) for out, conv in zip(outputs, (reference, fused))]
    for fused_grad, reference_grad in zip(grads[1], grads[0]):
        torch.testing.assert_close(fused_grad, reference_grad, rtol=1e-4, atol=1e-5)


@needs_native
def test_fused_encoder_matches_the_pytorch_encoder() -> None:
    torch.manual_seed(0)
    points = _cloud(3000, 3) * 4.0
    lengths = torch.tensor([3000])
    reference = KPConvFPN(init_dim=16, fine_dim=32, voxel_size=0.05, neighbor_limits=(24, 24, 24, 24), fused_kpconv=False)
    fused = KPConvFPN(init_dim=16, fine_dim=32, voxel_size=0.05, neighbor_limits=(24, 24, 24, 24), fused_kpconv=True)
    fused.load_state_dict(reference.state_dict())
    pyramid = reference.build_pyramid(points, lengths)
    outputs = [net(points, lengths, pyramid) for net in (reference, fused)]
    torch.testing.assert_close(outputs[1].feats_f, outputs[0].feats_f, rtol=1e-4, atol=1e-4)
    torch.testing.assert_close(outputs[1].feats_c, outputs[0].feats_c, rtol=1e-4, atol=1e-4)
    for out in outputs:
        (out.feats_f.square().mean() + out.feats_c.square().mean()).backward()
    # the max-pools and leaky ReLUs route a gradient by which side of a kink an activation falls: rounding-level
    # changes of the activations (1e-6 relative; the PyTorch path against itself with its first weights moved
    # by 1e-6) move the weights' gradients by up to about 3e-3 of their norm, an error in the kernel by far more
    for (name, expected), actual in zip(reference.named_parameters(), fused.parameters()):
        assert (actual.grad - expected.grad).norm() <= 1e-2 * expected.grad.norm(), name


def test_without_the_library_kpconv_falls_back_or_says_why(monkeypatch: pytest.MonkeyPatch) -> None:
    support = _cloud(100, 4)
    neighbors = _neighbors(support, support, 0.1, 12)
    feats = torch.randn(len(support), 4)
    expected = KPConv(4, 3, 15, radius=0.1, sigma=0.08, fused=False)
    monkeypatch.setenv("DMM_ALIGN_NATIVE", "0")
    native._library.cache_clear()
    try:
        assert not native.native_available()
        auto = KPConv(4, 3, 15, radius=0.1, sigma=0.08)
        auto.load_state_dict(expected.state_dict())
        assert torch.equal(auto(feats, support, support, neighbors), expected(feats, support, support, neighbors))
        forced = KPConv(4, 3, 15, radius=0.1, sigma=0.08, fused=True)
        with pytest.raises(RuntimeError, match="could not be built"):
            forced(feats, support, support, neighbors)
        with pytest.raises(RuntimeError, match="not available"):
            native.kpconv_aggregate(feats, support, support, neighbors, kernel_points(15, 0.1), 0.08)
    finally:
        native._library.cache_clear()


def test_a_failed_build_is_logged_and_leaves_the_pytorch_path(monkeypatch: pytest.MonkeyPatch, tmp_path: Path,
                                                              caplog: pytest.LogCaptureFixture) -> None:
    compiler = tmp_path / "cc"
    compiler.write_text("#!/bin/sh\necho 'cc: no such target' >&2\nexit 1\n")
    compiler.chmod(0o755)
    monkeypatch.setenv("CC", str(compiler))
    monkeypatch.setenv("DMM_ALIGN_NATIVE_DIR", str(tmp_path / "built"))
    native._library.cache_clear()
    try:
        with caplog.at_level(logging.WARNING, logger="dmm_align.models.point.native"):
            assert not native.native_available()
        assert "could not be built" in caplog.text and "no such target" in caplog.text
        assert not list((tmp_path / "built").glob("*.so"))  # nothing partial left to load next time
    finally:
        native._library.cache_clear()


def test_fused_aggregation_rejects_what_it_does_not_take() -> None:
    support = _cloud(50, 5)
    neighbors = _neighbors(support, support, 0.1, 8)
    kernel = kernel_points(15, 0.1)
    with pytest.raises(ValueError, match="float32 CPU"):
        native.kpconv_aggregate(torch.randn(50, 4, dtype=torch.float64), support, support, neighbors, kernel, 0.08)
    with pytest.raises(ValueError, match="queries"):
        native.kpconv_aggregate(torch.randn(50, 4), support[:10], support, neighbors, kernel, 0.08)
    with pytest.raises(ValueError, match="kernel points"):
        native.kpconv_aggregate(torch.randn(50, 4), support, support, neighbors, torch.zeros(65, 3), 0.08)
    with pytest.raises(ValueError, match=r"fused=True\) takes float32"):
        KPConv(4, 3, 15, radius=0.1, sigma=0.08, fused=True)(torch.randn(50, 4).double(), support, support, neighbors)
