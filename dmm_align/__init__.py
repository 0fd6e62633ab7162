"""DMM-Align: closed-loop 2D-3D registration with dual-role diffusion."""

__version__ = "0.1.0"

__all__ = ["__version__", "register", "Registration"]


def __getattr__(name: str):
    """``dmm_align.register`` and ``dmm_align.Registration``, imported on first use (they import torch)."""
    if name in ("register", "Registration"):
        import importlib

        return getattr(importlib.import_module("dmm_align.inference"), name)
    raise AttributeError(f"module 'dmm_align' has no attribute {name!r}")
