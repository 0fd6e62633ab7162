"""The `none` option of each axis passes its input through unchanged."""

from __future__ import annotations

import torch

from dmm_align.models.identity import NoDistillation, NoHinge, NoImageBackbone, NoPointBackbone, NoRefinement
from dmm_align.types import Correspondences, MatchingOutput, PairBatch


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


def test_backbones_none_give_no_features() -> None:
    batch = _batch()
    assert NoImageBackbone()(batch.image) is None
    assert NoPointBackbone()(batch.points, batch.lengths) is None


def test_refinement_none_is_identity() -> None:
    matching = MatchingOutput(_correspondences())
    assert NoRefinement()(matching, _batch()) is matching


def test_hinge_none_passes_correspondences() -> None:
    correspondences = _correspondences()
    out = NoHinge()(correspondences, _batch())
    assert out.correspondences is correspondences
    assert out.pose is None and out.state is None and out.losses == {}


def test_distillation_none_has_no_loss() -> None:
    assert NoDistillation()(_batch(), None, NoHinge()(_correspondences(), _batch())) == {}


def test_none_options_have_no_parameters() -> None:
    for module in (NoImageBackbone(), NoPointBackbone(), NoRefinement(), NoHinge(), NoDistillation()):
        assert sum(p.numel() for p in module.parameters()) == 0
