"""Pose solvers: correspondences of a batch -> one cloud-to-image pose per sample."""

from __future__ import annotations

from abc import ABC, abstractmethod

import torch
from torch import Tensor

from dmm_align.geometry.pnp import solve_pnp_ransac
from dmm_align.registry import AXES
from dmm_align.types import Correspondences, PoseEstimate

__all__ = ["PoseSolver", "RansacP3P"]


class PoseSolver(torch.nn.Module, ABC):
    """Interface of the ``pose_solver`` axis.

    Attributes:
        source: name recorded in :attr:`PoseEstimate.source` ("ransac", "dpnp", ...).
    """

    source: str = "unknown"

    @abstractmethod
    def forward(
        self,
        correspondences: Correspondences,
        intrinsics: Tensor,
        batch_size: int,
        iterations: int | None = None,
    ) -> PoseEstimate:
        """Estimates one pose per sample.

        Args:
            correspondences: K packed correspondences of the batch (pixels at the original resolution).
            intrinsics: (B, 3, 3) camera matrices at the original resolution.
            batch_size: B; samples without correspondences still get a (failed) pose.
            iterations: overrides the solver's iteration budget for this call (e.g. a cheaper validation
                RANSAC); solvers without one ignore it.

        Returns:
            (B, 4, 4) transforms in the correspondences' dtype and device; identity where ``success`` is
            False.
        """


@AXES["pose_solver"].register("ransac_p3p")
class RansacP3P(PoseSolver):
    """OpenCV PnP-RANSAC with P3P minimal samples, the test-time protocol of 2D3D-MATR. Not differentiable.

    Correspondences with weight <= 0 are left out; a sample with fewer than four left, or on which OpenCV
    fails, gets the identity and ``success`` False.

    Args:
        iterations: RANSAC iterations.
        reprojection_error: inlier threshold in pixels.
        confidence: RANSAC confidence.
        seed: OpenCV RNG seed set before each sample's call.

    Example:
        >>> solver = RansacP3P(iterations=1000)
        >>> pose = solver(Correspondences.empty(), torch.eye(3)[None], batch_size=1)
        >>> pose.success.tolist(), pose.source
        ([False], 'ransac')
    """

    source = "ransac"

    def __init__(
        self,
        iterations: int = 50000,
        reprojection_error: float = 8.0,
        confidence: float = 0.99,
        seed: int = 0,
    ) -> None:
        super().__init__()
        self.iterations = int(iterations)
        self.reprojection_error = float(reprojection_error)
        self.confidence = float(confidence)
        self.seed = int(seed)

    def with_iterations(self, iterations: int) -> RansacP3P:
        """A copy with another iteration count (e.g. a cheaper validation solver)."""
        return RansacP3P(iterations, self.reprojection_error, self.confidence, self.seed)

    def extra_repr(self) -> str:
        return (
            f"iterations={self.iterations}, reprojection_error={self.reprojection_error}, "
            f"confidence={self.confidence}, seed={self.seed}"
        )

    @torch.no_grad()
    def forward(
        self,
        correspondences: Correspondences,
        intrinsics: Tensor,
        batch_size: int,
        iterations: int | None = None,
    ) -> PoseEstimate:
        iterations = self.iterations if iterations is None else int(iterations)
        dtype, device = correspondences.points.dtype, correspondences.points.device
        transforms = torch.eye(4, dtype=dtype, device=device).repeat(batch_size, 1, 1)
        success = torch.zeros(batch_size, dtype=torch.bool, device=device)
        num_inliers = torch.zeros(batch_size, dtype=torch.long, device=device)
        keep = correspondences.weights > 0
        for b in range(batch_size):
            mask = keep & (correspondences.batch_index == b)
            transform, inliers = solve_pnp_ransac(
                correspondences.pixels[mask],
                correspondences.points[mask],
                intrinsics[b],
                iterations=iterations,
                reprojection_error=self.reprojection_error,
                confidence=self.confidence,
                seed=self.seed,
            )
            if transform is None:
                continue
            transforms[b] = transform.to(dtype=dtype, device=device)
            success[b] = True
            num_inliers[b] = int(inliers.sum())
        return PoseEstimate(transforms, success, source=self.source, num_inliers=num_inliers)
