"""The fused KPConv aggregation (``kpconv_aggregate.c``): built with the system C compiler at first use, called
through ctypes, with a PyTorch autograd function around it.

The library is compiled once per source, compiler and CPU (``cc -O3 -march=native``, about a second) into
``DMM_ALIGN_NATIVE_DIR`` (default ``<repository>/.cache/native``, or a temporary folder where that is not
writable), written to a temporary name and renamed, so concurrent processes never load a partial file. Where no
compiler is found or the build fails, :func:`native_available` is False and KPConv keeps its PyTorch path; the
reason is logged once.
"""

from __future__ import annotations

import ctypes
import functools
import hashlib
import logging
import os
import platform
import shutil
import subprocess
import tempfile
from pathlib import Path

import torch
from torch import Tensor

from dmm_align.paths import REPO_ROOT

__all__ = ["native_available", "kpconv_aggregate", "SOURCE"]

log = logging.getLogger(__name__)

SOURCE = Path(__file__).with_name("kpconv_aggregate.c")
_FLAGS = ("-O3", "-march=native", "-fno-math-errno", "-shared", "-fPIC", "-pthread")
_INT64_P = ctypes.POINTER(ctypes.c_int64)
_FLOAT_P = ctypes.POINTER(ctypes.c_float)
_SIGNATURE = [_FLOAT_P, _FLOAT_P, _FLOAT_P, _INT64_P, _FLOAT_P, ctypes.c_float, ctypes.c_int64, ctypes.c_int64,
              ctypes.c_int64, ctypes.c_int64, ctypes.c_int64, ctypes.c_int64, ctypes.c_int, _FLOAT_P]
LANES = 16
"""The kernel points are padded to a multiple of this many (one AVX-512 float32 vector) with far points."""
MAX_KERNEL_POINTS = 64
MAX_THREADS = 64  # the C side's limit; more torch threads than this run the kernel on 64
_ERRORS = {1: f"1 to {MAX_KERNEL_POINTS} kernel points", 2: f"1 to {MAX_THREADS} threads",
           3: "the per-thread gradient buffers could not be allocated"}
_FAR = 1.0e6  # a padding kernel point's distance: its influence is 0 at any sigma below it


def _cpu_model() -> str:
    """The CPU's model name and feature flags (``-march=native`` code is only loaded on the CPU it was built for)."""
    try:
        lines = Path("/proc/cpuinfo").read_text().splitlines()
    except OSError:
        return platform.processor()
    wanted = [line for line in lines if line.startswith(("model name", "flags"))][:2]
    return "\n".join(wanted)


def _library_dir() -> Path:
    """Where built libraries are kept: ``DMM_ALIGN_NATIVE_DIR``, the repository's ``.cache``, or a temporary folder."""
    configured = os.environ.get("DMM_ALIGN_NATIVE_DIR")
    for candidate in ([Path(configured)] if configured else []) + [REPO_ROOT / ".cache" / "native"]:
        try:
            candidate.mkdir(parents=True, exist_ok=True)
            if os.access(candidate, os.W_OK):
                return candidate
        except OSError:
            continue
    return Path(tempfile.gettempdir()) / "dmm-align-native"


def _build(compiler: str, target: Path) -> None:
    """Compiles :data:`SOURCE` into ``target`` (atomically). Raises ``RuntimeError`` with the compiler's message."""
    target.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=target.parent) as scratch:
        partial = Path(scratch) / target.name
        done = subprocess.run([compiler, *_FLAGS, str(SOURCE), "-o", str(partial), "-lm"],
                              capture_output=True, text=True, check=False)
        if done.returncode != 0:
            raise RuntimeError(f"{compiler} failed on {SOURCE.name}: {done.stderr.strip()[-2000:]}")
        os.replace(partial, target)


@functools.cache
def _library() -> ctypes.CDLL | None:
    """The loaded library, building it when needed; None (logged once) where it cannot be built or loaded."""
    if os.environ.get("DMM_ALIGN_NATIVE", "1") == "0":
        log.info("DMM_ALIGN_NATIVE=0: KPConv uses its PyTorch path")
        return None
    compiler = os.environ.get("CC") or shutil.which("cc") or shutil.which("gcc") or shutil.which("clang")
    if compiler is None:
        log.warning("no C compiler found (set CC): KPConv uses its PyTorch path, slower on a CPU")
        return None
    try:
        version = subprocess.run([compiler, "--version"], capture_output=True, text=True, check=False).stdout
    except OSError as error:
        log.warning("C compiler %s does not run (%s): KPConv uses its PyTorch path", compiler, error)
        return None
    key = hashlib.sha256("\n".join([SOURCE.read_text(), compiler, version, " ".join(_FLAGS), _cpu_model()]).encode())
    target = _library_dir() / f"kpconv_aggregate-{key.hexdigest()[:16]}.so"
    try:
        if not target.exists():
            _build(compiler, target)
        library = ctypes.CDLL(str(target))
    except (OSError, RuntimeError) as error:
        log.warning("the fused KPConv could not be built or loaded (%s): KPConv uses its PyTorch path", error)
        return None
    for name in ("kpconv_aggregate_forward", "kpconv_aggregate_backward"):
        function = getattr(library, name)
        function.argtypes = _SIGNATURE
        function.restype = ctypes.c_int
    return library


def native_available() -> bool:
    """Whether the fused KPConv aggregation is built and loaded (building it on the first call)."""
    return _library() is not None


def _float_p(tensor: Tensor) -> ctypes._Pointer:
    return ctypes.cast(tensor.data_ptr(), _FLOAT_P)


def _call(name: str, values: Tensor, q_points: Tensor, s_points: Tensor, neighbors: Tensor, kernel_t: Tensor,
          kernel_size: int, sigma: float, out: Tensor) -> None:
    """Runs one of the library's functions on contiguous CPU tensors; raises on a nonzero return code."""
    library = _library()
    if library is None:
        raise RuntimeError("the fused KPConv is not available (native_available() is False)")
    num_queries, num_neighbors = neighbors.shape
    code = getattr(library, name)(
        _float_p(values), _float_p(q_points), _float_p(s_points), ctypes.cast(neighbors.data_ptr(), _INT64_P),
        _float_p(kernel_t), float(sigma), num_queries, s_points.shape[0], num_neighbors, kernel_size,
        kernel_t.shape[1], values.shape[-1], min(max(1, torch.get_num_threads()), MAX_THREADS), _float_p(out),
    )
    if code != 0:
        raise RuntimeError(f"{name}: {_ERRORS.get(code, f'error code {code}')}")


class _KPConvAggregate(torch.autograd.Function):
    """(N, C) support features -> (M, K, C) kernel-point aggregation; the gradient in the features only (the
    influences depend on the points, which, as in the PyTorch path, get none)."""

    @staticmethod
    def forward(ctx, s_feats: Tensor, q_points: Tensor, s_points: Tensor, neighbors: Tensor, kernel_t: Tensor,
                kernel_size: int, sigma: float) -> Tensor:
        out = s_feats.new_empty(neighbors.shape[0], kernel_size, s_feats.shape[1])
        _call("kpconv_aggregate_forward", s_feats, q_points, s_points, neighbors, kernel_t, kernel_size, sigma, out)
        ctx.save_for_backward(q_points, s_points, neighbors, kernel_t)
        ctx.kernel_size = kernel_size
        ctx.sigma = sigma
        ctx.num_support = s_feats.shape[0]
        return out

    @staticmethod
    def backward(ctx, grad_out: Tensor) -> tuple[Tensor | None, None, None, None, None, None, None]:
        if not ctx.needs_input_grad[0]:
            return None, None, None, None, None, None, None
        q_points, s_points, neighbors, kernel_t = ctx.saved_tensors
        grad_out = grad_out.contiguous()
        grad_feats = grad_out.new_empty(ctx.num_support, grad_out.shape[2])
        _call("kpconv_aggregate_backward", grad_out, q_points, s_points, neighbors, kernel_t, ctx.kernel_size,
              ctx.sigma, grad_feats)
        return grad_feats, None, None, None, None, None, None


def kpconv_aggregate(s_feats: Tensor, q_points: Tensor, s_points: Tensor, neighbors: Tensor, kernel: Tensor,
                     sigma: float) -> Tensor:
    """``sum_h max(0, 1 - |(s_h - q) - x_k| / sigma) * s_feats[h]`` per query and kernel point, fused.

    The values of :func:`dmm_align.models.point.kpconv.kernel_influence` contracted with the gathered
    neighbour features (``torch.bmm`` in the PyTorch path), to float32 rounding: the influences are computed
    from the offsets directly, not by expanding the squared distance.

    Args:
        s_feats: (N, C) float32 CPU support features.
        q_points: (M, 3) query points.
        s_points: (N, 3) support points.
        neighbors: (M, H) neighbour indices, padded with N.
        kernel: (K, 3) kernel points (K <= 64).
        sigma: influence distance.

    Returns:
        (M, K, C) aggregated features.
    """
    if s_feats.device.type != "cpu" or s_feats.dtype != torch.float32:
        raise ValueError(f"kpconv_aggregate takes float32 CPU features, got {s_feats.dtype} on {s_feats.device}")
    if neighbors.shape[0] != q_points.shape[0] or s_points.shape[0] != s_feats.shape[0]:
        raise ValueError(f"kpconv_aggregate: {tuple(neighbors.shape)} neighbours for {q_points.shape[0]} queries, "
                         f"{s_feats.shape[0]} features for {s_points.shape[0]} support points")
    num_kernel = kernel.shape[0]
    if not 1 <= num_kernel <= MAX_KERNEL_POINTS:
        raise ValueError(f"kpconv_aggregate takes 1 to {MAX_KERNEL_POINTS} kernel points, got {num_kernel}")
    padded = -(-num_kernel // LANES) * LANES
    kernel_t = torch.full((3, padded), _FAR, dtype=torch.float32)  # (3, KP), x / y / z rows
    kernel_t[:, :num_kernel] = kernel.detach().to(torch.float32).t()
    points = [t.detach().to(torch.float32).contiguous() for t in (q_points, s_points)]
    index = neighbors.to(torch.int64).contiguous()
    return _KPConvAggregate.apply(s_feats.contiguous(), *points, index, kernel_t, num_kernel, float(sigma))
