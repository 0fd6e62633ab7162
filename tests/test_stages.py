"""The step as its stages: two samples per batch, inference without ground truth, the loop's rounds, and a
stand-in option per axis (tests/stand_ins.py) that changes the output through the config alone."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from dmm_align.config import compose
from dmm_align.geometry.pnp import solve_pnp_ransac
from dmm_align.metrics.registration import evaluate_step
from dmm_align.models.loop import LoopRound
from dmm_align.models.matching.fine import LocalAssignment
from dmm_align.tasks import build_model
from dmm_align.types import StepOutput
from stage_inputs import TINY_SCALE, two_plane_batch

# untrained tiny weights: keep every row's best entry, a cheap RANSAC
BASE = [*TINY_SCALE, "model.extraction.threshold=-1", "model.coarse.fallback_pairs=24",
        "protocol.ransac_iterations=300", "model.hinge.iterations=300", "logger=none", "paths.run_dir=/tmp/unused"]


def _model(preset: str = "matr_baseline", *overrides: str):
    torch.manual_seed(0)
    return build_model(compose("train", [f"model={preset}", *BASE, *overrides]))


def _step(model, stage: str = "test", batch=None) -> StepOutput:
    batch = two_plane_batch() if batch is None else batch
    model.train(stage == "train")
    if stage == "train":
        return model.model_step(batch, stage)
    with torch.no_grad():
        return model.model_step(batch, stage)


def test_two_samples_run_through_every_stage() -> None:
    out = _step(_model())
    assert isinstance(out.assignment, LocalAssignment) and len(out.rounds) == 1
    assert set(out.coarse.pairs.batch_index.tolist()) == {0, 1}
    assert torch.equal(out.assignment.pair_batch, out.coarse.pairs.batch_index)
    assert set(out.correspondences.batch_index.tolist()) == {0, 1}
    assert out.pose.transform.shape == (2, 4, 4) and out.pose.source == "ransac"
    # each sample's pixels lie where its own patch pairs are: the pairs of sample 1 are not sample 0's
    for b in (0, 1):
        rows = out.assignment.pair_batch == b
        assert torch.isin(out.correspondences.of_sample(b).pixels[:, 0], out.assignment.pixels[rows][..., 0]).all()
    metrics = evaluate_step(out)
    assert [m.pair_id for m in metrics] == ["plane/0", "plane/1"]
    assert all(m.num_correspondences > 0 and m.pir is not None for m in metrics)


def test_training_step_solves_no_pose_when_nothing_reads_it() -> None:
    out = _step(_model(), "train")
    assert out.pose is None and out.rounds[0].hinge.pose is None and out.rounds[0].state is None
    assert set(out.loss_terms) == {"coarse", "fine", "fine_desc"} and out.loss.requires_grad


@pytest.mark.parametrize("iterations", [0, 2])
def test_a_batch_without_ground_truth_runs_every_stage(iterations: int) -> None:
    model = _model("partial_ds_dustbin", f"model.loop.iterations={iterations}", "model.extraction.reject_dustbin_rows=false")
    out = _step(model, batch=two_plane_batch().without_ground_truth())
    assert out.coarse.ground_truth is None and out.assignment.gt_col is None and out.assignment.gt_row is None
    assert out.patch_pairs is not None and out.patch_pairs.is_inlier is None
    assert out.diagnostics == {} and len(out.rounds) == iterations + 1
    assert out.pose is not None and out.pose.transform.shape == (2, 4, 4) and len(out.correspondences) > 0


def test_training_without_ground_truth_is_a_clear_error() -> None:
    with pytest.raises(ValueError, match="query depth and GT poses"):
        _step(_model(), "train", two_plane_batch().without_ground_truth())


@pytest.mark.parametrize("iterations", [0, 1, 2])
def test_loop_rounds_recompute_the_pose(iterations: int) -> None:
    """Round r < L solves its pose from its own correspondences and renders its state; refinement runs L times."""
    model = _model("matr_baseline", f"model.loop.iterations={iterations}",
                   "model.refinement._target_=stand_ins.SecondCandidateRefinement")
    out = _step(model)
    assert [r.index for r in out.rounds] == list(range(iterations + 1))
    batch = two_plane_batch()
    for loop_round in out.rounds[:-1]:
        assert isinstance(loop_round, LoopRound) and loop_round.state is not None
        pose = loop_round.hinge.pose
        for b in range(2):
            corr = loop_round.correspondences.of_sample(b)
            expected, _ = solve_pnp_ransac(corr.pixels, corr.points, batch.intrinsics[b], iterations=300,
                                           reprojection_error=8.0, confidence=0.99, seed=0)
            assert bool(pose.success[b]) == (expected is not None)
            if expected is not None:
                torch.testing.assert_close(pose.transform[b], expected.to(pose.transform))
        torch.testing.assert_close(loop_round.state.transform, pose.transform)
    # the last round's pose is the evaluated one (the pose solver's): the hinge solves none for it
    assert out.rounds[-1].hinge.pose is None and out.rounds[-1].state is None
    if iterations >= 1:  # the refinement swapped the candidates: round 1 extracts other points than round 0
        assert not torch.equal(out.rounds[0].correspondences.points, out.rounds[1].correspondences.points)
    if iterations == 2:  # swapped twice: round 2 is round 0 again, from a different pose
        torch.testing.assert_close(out.rounds[2].correspondences.points, out.rounds[0].correspondences.points)


STAND_INS = {
    "image_backbone": ("FlippedImageBackbone", []),
    "point_backbone": ("NoisyPointBackbone", []),
    "coarse": ("FirstPairsCoarse", []),
    "fine": ("NegatedLocalMatching", []),
    "fine.formulation": ("ReversedStrictDS", []),
    "extraction": ("FirstSampleExtraction", []),
    "refinement": ("SecondCandidateRefinement", ["model.loop.iterations=1"]),
    "hinge": ("ShiftedPixelsHinge", []),
    "geometry": ("ZeroConfidenceGeometry", ["model.loop.iterations=1"]),
    "teacher": ("FeatureNormTeacher", ["+model.loss_weights.stand_in=1.0"]),
    "pose_solver": ("IdentityPoseSolver", []),
}


def _signature(out: StepOutput) -> tuple:
    """What a stand-in may change: the correspondences, the pose, the states' confidences, the losses."""
    states = tuple(r.state.confidence.sum().item() for r in out.rounds if r.state is not None)
    terms = tuple(sorted((k, round(v.item(), 5)) for k, v in out.loss_terms.items()))
    pose = None if out.pose is None else out.pose.transform.sum().item()
    return out.correspondences.pixels.sum().item(), out.correspondences.points.sum().item(), len(out.correspondences), pose, states, terms


@pytest.mark.parametrize("axis", list(STAND_INS))
def test_a_stand_in_of_each_axis_changes_the_output(axis: str) -> None:
    """A new option of any axis is one class and one config entry; the stand-in runs end to end."""
    cls, extra = STAND_INS[axis]
    preset = "strict_ds" if axis == "fine.formulation" else "matr_baseline"
    stage = "train" if axis == "teacher" else "test"
    reference = _step(_model(preset, *extra), stage)
    stand_in = _model(preset, *extra, f"model.{axis}._target_=stand_ins.{cls}")
    assert type(eval(f"stand_in.{axis}")).__name__ == cls  # noqa: S307 (an attribute path of the test's own)
    out = _step(stand_in, stage)
    assert _signature(out) != _signature(reference), f"the {axis} stand-in changed nothing"


def test_refinement_losses_sum_over_the_rounds() -> None:
    model = _model("matr_baseline", "model.loop.iterations=2", "model.refinement._target_=stand_ins.SecondCandidateRefinement",
                   "+model.loss_weights.stand_in_refinement=1.0")
    out = _step(model, "train")
    per_round = [r.losses["stand_in_refinement"] for r in out.rounds[1:]]
    assert len(per_round) == 2 and out.rounds[0].losses == {}
    torch.testing.assert_close(out.loss_terms["stand_in_refinement"], per_round[0] + per_round[1])


def test_a_failed_pose_is_flagged_in_the_state() -> None:
    """Round 0's RANSAC fails on untrained correspondences of sample 1 when it gets too few of them; the state
    says so instead of passing the identity on as an estimate."""
    model = _model("matr_baseline", "model.loop.iterations=1", "model.extraction._target_=stand_ins.FirstSampleExtraction")
    out = _step(model)
    state = out.rounds[0].state
    assert state.success is not None and state.success.tolist() == out.rounds[0].hinge.pose.success.tolist()
    assert not bool(state.success[1])  # sample 1 has no correspondence: no pose
    assert (state.confidence >= 0).all() and (state.confidence <= 1).all()


def test_the_encoder_takes_the_loaders_point_graph_only_when_it_is_its_own() -> None:
    from dmm_align.data.dataset import PairCollate
    from dmm_align.models.features import PyramidRecipe
    from dmm_align.models.point.ops import build_pyramid_from

    model = _model().eval()
    batch = two_plane_batch()
    own = model.pyramid_recipe()
    assert isinstance(own, PyramidRecipe) and PairCollate().pyramid is None
    with torch.no_grad():
        built_here = model.encode(batch).pcd
        loaders = dataclasses.replace(batch, pcd_pyramid=build_pyramid_from(own, batch.points, batch.lengths))
        assert loaders.to("cpu").pcd_pyramid.recipe == own
        taken = model.encode(loaders).pcd
        assert taken.pyramid is loaders.pcd_pyramid
        stale = dataclasses.replace(own, neighbor_limits=tuple(n + 1 for n in own.neighbor_limits))
        other = dataclasses.replace(batch, pcd_pyramid=build_pyramid_from(stale, batch.points, batch.lengths))
        rebuilt = model.encode(other).pcd
    assert torch.equal(taken.feats_f, built_here.feats_f) and torch.equal(taken.feats_c, built_here.feats_c)
    assert rebuilt.pyramid is not other.pcd_pyramid and rebuilt.pyramid.recipe == own
    assert torch.equal(rebuilt.feats_f, built_here.feats_f)
