"""DMM-Align: closed-loop 2D-3D registration with dual-role diffusion."""

__version__ = "0.1.0"
