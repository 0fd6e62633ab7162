"""The `none` option of each axis passes its input through unchanged."""

from __future__ import annotations

import torch

from dmm_align.models.base import HingeInput, TeacherInput
from dmm_align.models.features import PairFeatures
from dmm_align.models.identity import NoHinge, NoImageBackbone, NoPointBackbone, NoRefinement, NoTeacher
from dmm_align.types import Correspondences, PairBatch


def _batch() -> PairBatch:
    return PairBatch(
        image=torch.zeros(1, 1, 8, 8),
        depth=torch.ones(1, 8, 8),
        intrinsics=torch.eye(3)[None],
        image_scale=torch.ones(1, 2),
        points=torch.randn(5, 3),
        lengths=torch.tensor([5]),
        cloud_to_image=torch.eye(4)[None],
        scene=["s"],
        pair_id=["p"],
        overlap=torch.ones(1),
    )


def _correspondences() -> Correspondences:
    return Correspondences(torch.rand(4, 2), torch.rand(4, 3), torch.rand(4), torch.zeros(4, dtype=torch.long))


def _hinge_input(correspondences: Correspondences, pose_needed: bool) -> HingeInput:
    return HingeInput(_batch(), PairFeatures(None, None), None, correspondences, None, pose_needed)


def test_backbones_none_give_no_features() -> None:
    batch = _batch()
    assert NoImageBackbone()(batch.image) is None
    assert NoPointBackbone()(batch.points, batch.lengths) is None


def test_refinement_none_is_identity() -> None:
    assignment = object()
    out = NoRefinement()(assignment, None, _batch(), PairFeatures(None, None))
    assert out.assignment is assignment and out.losses == {}


def test_hinge_none_passes_correspondences_and_solves_no_unread_pose() -> None:
    correspondences = _correspondences()
    out = NoHinge()(_hinge_input(correspondences, pose_needed=False))
    assert out.correspondences is correspondences
    assert out.pose is None and out.losses == {} and out.offsets_3d is None and out.log_sigma is None


def test_hinge_none_pose_is_ransac_without_gradient() -> None:
    """When a later stage reads the round's pose, NoHinge solves it with PnP-RANSAC (no gradient)."""
    intrinsics = torch.tensor([[500.0, 0, 320], [0, 500.0, 240], [0, 0, 1]])
    generator = torch.Generator().manual_seed(0)
    points = torch.rand(50, 3, generator=generator) * torch.tensor([2.0, 2.0, 1.0]) + torch.tensor([-1.0, -1.0, 3.0])
    pixels = (points @ intrinsics.T)[:, :2] / points[:, 2:]
    weights = torch.ones(50, requires_grad=True)
    correspondences = Correspondences(pixels, points, weights, torch.zeros(50, dtype=torch.long))
    batch = PairBatch(**{**_batch().__dict__, "intrinsics": intrinsics[None]})
    out = NoHinge(iterations=200)(HingeInput(batch, PairFeatures(None, None), None, correspondences, None, True))
    assert out.pose is not None and out.pose.source == "ransac" and bool(out.pose.success[0])
    torch.testing.assert_close(out.pose.transform[0], torch.eye(4), atol=1e-3, rtol=0)
    assert not out.pose.transform.requires_grad


def test_teacher_none_has_no_loss_and_reads_no_state() -> None:
    assert NoTeacher.needs_state is False
    assert NoTeacher()(TeacherInput(_batch(), PairFeatures(None, None), None, None, None, None)).losses == {}


def test_none_options_have_no_parameters() -> None:
    for module in (NoImageBackbone(), NoPointBackbone(), NoRefinement(), NoHinge(), NoTeacher()):
        assert sum(p.numel() for p in module.parameters()) == 0
