"""The learned coarse-to-fine matcher: patches, ground truth, coarse stage, the full forward at both
scales, and a short training run whose loss goes down."""

from __future__ import annotations

import dataclasses

import pytest
import torch
import torch.nn.functional as F

from dmm_align.config import compose
from dmm_align.geometry import apply_transform, backproject, pixel_grid, project
from dmm_align.models.features import ImageFeatures
from dmm_align.models.matching.coarse import CoarseMatching, overlap_circle_loss
from dmm_align.models.matching.formulations import RandomAssignment, extract_matches
from dmm_align.models.matching.matchers import FineMatches, fine_diagnostics, strongest_per_sample, use_random_fine_stage
from dmm_align.models.matching.losses import correspondence_circle_loss
from dmm_align.models.matching.patches import (
    fine_pixel_geometry,
    image_patches,
    local_ground_truth,
    network_to_original,
    pixel_point_correspondences,
)
from dmm_align.tasks import build_model
from dmm_align.types import PairBatch


def plane_batch(height: int, width: int, num_points: int = 3000, seed: int = 0) -> PairBatch:
    """A textured slanted plane seen by a 640x480 camera, the cloud being its lifted depth."""
    generator = torch.Generator().manual_seed(seed)
    intrinsics = torch.tensor([[585.0, 0, 320], [0, 585.0, 240], [0, 0, 1]])
    pixels = pixel_grid(480, 640)
    depth = (2.0 + 0.002 * pixels[:, 0]).reshape(480, 640)
    chosen = torch.randperm(pixels.shape[0], generator=generator)[:num_points]
    points = backproject(pixels[chosen], depth.reshape(-1)[chosen], intrinsics)
    image = torch.rand(1, 1, height, width, generator=generator) - 0.5
    return PairBatch(
        image=image, depth=depth[None], intrinsics=intrinsics[None],
        image_scale=torch.tensor([[width / 640, height / 480]]), points=points, lengths=torch.tensor([num_points]),
        cloud_to_image=torch.eye(4)[None], scene=["plane"], pair_id=["plane/0"], overlap=torch.ones(1),
    )


def _model(scale: str, preset: str = "matr_baseline"):
    """A freshly built preset; the seed fixes its initial weights, so a test does not depend on test order."""
    torch.manual_seed(0)
    cfg = compose("train", [f"model={preset}", f"scale={scale}", "logger=none", "paths.run_dir=/tmp/unused"])
    return build_model(cfg), cfg


def test_image_patches_cover_the_fine_map() -> None:
    feats = ImageFeatures(torch.zeros(1, 8, 30, 40), torch.zeros(1, 8, 120, 160), stride_c=8, stride_f=2)
    patches = image_patches(feats, (240, 320), patch_size=16)
    assert patches.grid == (15, 20)
    assert patches.fine_index.shape == (300, 64)
    assert torch.equal(patches.fine_index.flatten().sort().values, torch.arange(120 * 160))
    first = patches.pixels_net[patches.fine_index[0]]
    assert first.min() == 0 and first.max() == 14


def test_network_to_original_inverts_the_resize() -> None:
    scale = torch.tensor([0.5, 0.5])
    assert torch.allclose(network_to_original(torch.tensor([[0.0, 0.0]]), scale), torch.tensor([[0.5, 0.5]]))


@pytest.mark.parametrize("mutual", [False, True])
def test_local_ground_truth_is_nearest_and_thresholded(mutual: bool) -> None:
    pixel_points = torch.tensor([[[0.0, 0, 2], [0.1, 0, 2], [0.5, 0, 2]]])
    points = torch.tensor([[[0.0, 0, 2.01], [0.11, 0, 2], [0.105, 0, 2]]])
    pixels = torch.tensor([[[10.0, 10], [40, 10], [200, 10]]])
    projected = torch.tensor([[[10.0, 10], [41, 10], [40, 10]]])
    gt_col, gt_row = local_ground_truth(
        pixels, pixel_points, torch.ones(1, 3, dtype=torch.bool), points, projected,
        torch.ones(1, 3, dtype=torch.bool), mutual=mutual,
    )
    assert gt_col.tolist() == [[0, 2, 3]]  # row 2 is too far: dustbin (n = 3)
    # column 1's nearest pixel is row 1, whose nearest point is column 2: matched unless mutual is required
    assert gt_row.tolist() == ([[0, 3, 1]] if mutual else [[0, 1, 1]])


def test_coarse_selection_is_mutual_with_fallback() -> None:
    coarse = CoarseMatching(8, 8, hidden_dim=16, num_heads=2, num_blocks=1, topk=1, threshold=0.5, fallback_pairs=2)
    similarity = torch.tensor([[0.9, 0.1], [0.8, 0.2], [0.0, 0.95]])
    img_patch, node = coarse.select(similarity, torch.ones(2, dtype=torch.bool))
    assert sorted(zip(img_patch.tolist(), node.tolist())) == [(0, 0), (2, 1)]
    coarse.fallback_pairs = 3
    img_patch, node = coarse.select(similarity, torch.ones(2, dtype=torch.bool))
    assert len(node) == 3


def test_circle_loss_pulls_positives_together() -> None:
    similarity = torch.full((4, 3), 0.5, requires_grad=True)
    loss = overlap_circle_loss(similarity, torch.tensor([0, 1]), torch.tensor([0, 1]), torch.tensor([0.8, 0.5]),
                               torch.ones(3, dtype=torch.bool))
    loss.backward()
    assert torch.isfinite(loss) and similarity.grad[0, 0] < 0 and similarity.grad[0, 2] > 0


def test_both_scales_build_the_same_module_tree() -> None:
    cpu, _ = _model("cpu")
    paper, _ = _model("paper")
    cpu_params = {name: p.shape for name, p in cpu.named_parameters()}
    paper_params = {name: p.shape for name, p in paper.named_parameters()}
    assert cpu_params.keys() == paper_params.keys()
    assert [type(m).__name__ for m in cpu.modules()] == [type(m).__name__ for m in paper.modules()]
    assert sum(p.numel() for p in paper.parameters()) > 10 * sum(p.numel() for p in cpu.parameters())


@pytest.mark.parametrize("scale", ["cpu", pytest.param("paper", marks=pytest.mark.slow)])
def test_forward_at_each_scale(scale: str) -> None:
    model, cfg = _model(scale)
    batch = plane_batch(cfg.scale.image_height, cfg.scale.image_width, num_points=4000)
    model.train()
    out = model.model_step(batch, "train")
    fine = out.matching.fine
    assert isinstance(fine, FineMatches)
    num_pairs, rows, cols = fine.scores.shape
    assert rows == (cfg.scale.patch_size // cfg.scale.fine_stride) ** 2 and cols == cfg.scale.patch_points
    assert fine.topk_index.shape == (num_pairs, rows, 4) and fine.dustbin.shape == (num_pairs, rows)
    assert bool((fine.gt_col < cols).any()), "a plane seen head-on must have GT fine matches"
    assert set(out.matching.losses) == {"coarse", "fine", "fine_desc"}
    out.loss.backward()
    for component in (model.image_backbone, model.point_backbone, model.matching.coarse):
        grads = [p.grad for p in component.parameters() if p.grad is not None]
        assert grads and all(torch.isfinite(g).all() for g in grads)


@pytest.mark.parametrize("preset", ["matr_baseline", "strict_ds", "partial_ds", "partial_ds_dustbin", "chance"])
def test_eval_forward_gives_correspondences_in_original_pixels(preset: str) -> None:
    model, cfg = _model("cpu", preset)
    model.eval()
    model.matching.extraction_threshold = 0.0  # untrained features: keep every row's best entry
    if hasattr(model.matching.formulation, "threshold"):
        model.matching.formulation.threshold = -1.0
    if hasattr(model.matching.formulation, "alpha"):
        model.matching.formulation.alpha.data.fill_(-50.0)  # an untrained dustbin would win every row
    model.pose_solver.iterations = 1000
    batch = plane_batch(cfg.scale.image_height, cfg.scale.image_width)
    with torch.no_grad():
        out = model.model_step(batch, "test")
    corr = out.matching.correspondences
    assert len(corr) > 0
    assert corr.pixels[:, 0].max() < 640 and corr.pixels[:, 1].max() < 480 and corr.pixels.min() >= 0
    assert out.matching.patch_pairs is not None and out.matching.patch_pairs.is_inlier is not None
    assert out.pose.transform.shape == (1, 4, 4)


def test_ground_truth_correspondences_reproject() -> None:
    """GT fine matches of the plane are true 2D-3D correspondences in original pixels."""
    model, cfg = _model("cpu")
    model.train()
    batch = plane_batch(cfg.scale.image_height, cfg.scale.image_width, num_points=4000)
    fine = model.model_step(batch, "train").matching.fine
    pair, row = torch.nonzero(fine.gt_col < fine.scores.shape[-1], as_tuple=True)
    points = fine.points[pair, fine.gt_col[pair, row]]
    projected, _ = project(apply_transform(points, batch.cloud_to_image[0]), batch.intrinsics[0])
    assert (projected - fine.pixels[pair, row]).norm(dim=-1).median() < 8.0


@pytest.mark.slow
def test_short_training_lowers_the_loss() -> None:
    torch.manual_seed(0)
    model, cfg = _model("cpu")
    model.train()
    batch = plane_batch(cfg.scale.image_height, cfg.scale.image_width, num_points=3000)
    optimizer = torch.optim.Adam(model.parameters(), lr=1e-3)
    losses = []
    for _ in range(12):
        optimizer.zero_grad()
        loss = model.model_step(batch, "train").loss
        loss.backward()
        optimizer.step()
        losses.append(float(loss.detach()))
    assert sum(losses[-3:]) / 3 < 0.8 * sum(losses[:3]) / 3, losses


def test_fine_diagnostics_compare_top1_with_chance() -> None:
    model, _ = _model("cpu", "strict_ds")
    model.train()
    output = model.model_step(plane_batch(64, 96), "train")
    fine = output.matching.fine
    diagnostics = output.matching.diagnostics
    assert set(diagnostics) == {"fine_gt_rows", "fine_top1", "fine_top1_chance"}
    matched = fine.gt_col < fine.col_mask.shape[1]
    assert diagnostics["fine_gt_rows"].item() == pytest.approx(matched.float().mean().item())
    assert 0.0 < diagnostics["fine_top1_chance"].item() <= 1.0
    # scores that put each GT column first make top-1 exact
    num_cols = fine.col_mask.shape[1]
    one_hot = F.one_hot(fine.gt_col.clamp(max=num_cols - 1), num_cols).float()
    cheat = torch.where(matched[:, :, None], one_hot * 10, 0.0)
    perfect = fine_diagnostics(dataclasses.replace(fine, scores=cheat))
    assert perfect["fine_top1"].item() == 1.0


def test_pixel_point_correspondences_are_true_matches() -> None:
    model, cfg = _model("cpu")
    batch = plane_batch(cfg.scale.image_height, cfg.scale.image_width, num_points=4000)
    img_feats = model.image_backbone(batch.image)
    patches = image_patches(img_feats, tuple(batch.image.shape[-2:]), cfg.scale.patch_size)
    geometry = fine_pixel_geometry(batch, 0, patches)
    projected, _ = project(apply_transform(batch.points, batch.cloud_to_image[0]), batch.intrinsics[0])
    cells, point_ids = pixel_point_correspondences(geometry, batch.points, projected, 0.0375, 8.0)
    assert len(cells) > 1000  # the plane is seen whole: most points have a fine pixel within reach
    assert len(torch.unique(point_ids)) == len(point_ids)
    points = batch.points[point_ids]
    assert (projected[point_ids] - geometry.pixels[cells]).norm(dim=-1).max() < 8.0
    assert (geometry.points_cloud[cells] - points).norm(dim=-1).max() < 0.0375


def test_correspondence_circle_loss_prefers_matching_descriptors() -> None:
    generator = torch.Generator().manual_seed(0)
    points = torch.rand(64, 3, generator=generator) * 2
    pixels = torch.rand(64, 2, generator=generator) * 400
    descriptors = torch.randn(64, 16, generator=generator)
    geometry = (points + 0.001, pixels + 0.5, points, pixels)

    def loss(img: torch.Tensor, pcd: torch.Tensor) -> torch.Tensor:
        return correspondence_circle_loss(img, pcd, *geometry)

    shuffled = descriptors[torch.randperm(64, generator=generator)]
    img = descriptors.clone().requires_grad_(True)
    matched, mismatched = loss(img, descriptors), loss(descriptors, shuffled)
    assert matched < 0.5 * mismatched
    matched.backward()
    assert torch.isfinite(img.grad).all()
    # no positive (geometry too far apart): no anchor, zero loss
    far = correspondence_circle_loss(descriptors, descriptors, points, pixels, points + 1.0, pixels + 100)
    assert far.item() == 0.0


@pytest.mark.parametrize(("preset", "has_descriptor_term"), [("matr_baseline", True), ("strict_ds", False)])
def test_descriptor_term_belongs_to_the_matr_baseline(preset: str, has_descriptor_term: bool) -> None:
    model, cfg = _model("cpu", preset)
    model.train()
    output = model.model_step(plane_batch(cfg.scale.image_height, cfg.scale.image_width), "train")
    assert set(output.loss_terms) == {"coarse", "fine"} | ({"fine_desc"} if has_descriptor_term else set())
    if has_descriptor_term:
        assert output.loss_terms["fine_desc"].requires_grad and output.loss_terms["fine_desc"] > 0


@pytest.mark.parametrize("preset", ["strict_ds", "partial_ds", "partial_ds_dustbin"])
def test_sinkhorn_temperature_comes_from_config(preset: str) -> None:
    cfg = compose("train", [f"model={preset}", "model.matching.temperature=0.1", "logger=none",
                            "paths.run_dir=/tmp/unused"])
    assert build_model(cfg).matching.formulation.temperature == pytest.approx(0.1)


def test_strongest_per_sample_keeps_each_samples_top_weights() -> None:
    weights = torch.tensor([0.2, 0.9, 0.4, 0.4, 0.8, 0.1, 0.3])
    batch = torch.tensor([1, 0, 1, 1, 0, 0, 2])
    keep = strongest_per_sample(weights, batch, 2)
    # sample 0 keeps 0.9 and 0.8; sample 1 keeps the two 0.4s over 0.2 (ties: the earlier first); sample 2 has one
    assert keep.tolist() == [False, True, True, True, True, False, True]
    assert strongest_per_sample(weights, batch, 1).sum() == 3
    assert strongest_per_sample(torch.zeros(0), torch.zeros(0, dtype=torch.long), 4).shape == (0,)


def test_max_correspondences_caps_each_sample() -> None:
    model, cfg = _model("cpu", "partial_ds_dustbin")
    model.eval()
    model.matching.extraction_threshold = 0.0
    model.matching.formulation.alpha.data.fill_(-50.0)  # an untrained dustbin would win every row
    batch = plane_batch(cfg.scale.image_height, cfg.scale.image_width)
    with torch.no_grad():
        everything = model.matching(batch, model.image_backbone(batch.image),
                                    model.point_backbone(batch.points, batch.lengths)).correspondences
        model.matching.max_correspondences = 50
        capped = model.matching(batch, model.image_backbone(batch.image),
                                model.point_backbone(batch.points, batch.lengths)).correspondences
    assert len(everything) > 50 and len(capped) == 50
    assert capped.weights.min() >= everything.weights.sort(descending=True).values[49] - 1e-6


def _capped(model, batch, cap: int | None, rank_by_score: bool):
    """The eval-mode correspondences of ``model`` on ``batch`` with a cap; chance's draws restart each call."""
    model.matching.max_correspondences, model.matching.rank_by_score = cap, rank_by_score
    if isinstance(model.matching.formulation, RandomAssignment):
        model.matching.formulation._calls = 0
    with torch.no_grad():
        feats = model.image_backbone(batch.image), model.point_backbone(batch.points, batch.lengths)
        return model.matching(batch, *feats)


def test_rank_by_score_keeps_each_samples_highest_scores() -> None:
    model, cfg = _model("cpu", "strict_ds")
    model.eval()
    model.matching.extraction_threshold = 0.0
    batch = plane_batch(cfg.scale.image_height, cfg.scale.image_width)
    everything = _capped(model, batch, None, False)
    row, col, pair, weight = extract_matches(everything.fine.assignment, 0.0, model.matching.reject_dustbin_rows)
    scores = everything.fine.scores[pair, row, col]
    by_score = _capped(model, batch, 50, True).correspondences
    by_weight = _capped(model, batch, 50, False).correspondences
    assert len(weight) > 50 and len(by_score) == len(by_weight) == 50
    torch.testing.assert_close(by_score.weights.sort().values, weight[scores.topk(50).indices].sort().values)
    assert not torch.equal(by_score.weights.sort().values, by_weight.weights.sort().values)


@pytest.mark.parametrize("preset", ["matr_baseline", "chance"])
def test_rank_by_score_changes_nothing_for_mutual_topk_and_chance(preset: str) -> None:
    model, cfg = _model("cpu", preset)
    model.eval()
    model.matching.extraction_threshold = 0.0
    batch = plane_batch(cfg.scale.image_height, cfg.scale.image_width)
    assert len(_capped(model, batch, None, False).correspondences) > 20
    by_weight = _capped(model, batch, 20, False).correspondences
    by_score = _capped(model, batch, 20, True).correspondences
    assert len(by_weight) == 20
    torch.testing.assert_close(by_score.pixels, by_weight.pixels)
    torch.testing.assert_close(by_score.points, by_weight.points)


def test_train_min_overlap_filters_the_sampled_patch_pairs() -> None:
    model, cfg = _model("cpu", "partial_ds_dustbin")
    model.train()
    batch = plane_batch(cfg.scale.image_height, cfg.scale.image_width)
    feats = model.image_backbone(batch.image), model.point_backbone(batch.points, batch.lengths)
    every = model.matching(batch, *feats)
    model.matching.coarse.train_min_overlap = 0.999  # no pair overlaps this much: no fine rows, finite losses
    none = model.matching(batch, *feats)
    assert every.fine.scores.shape[0] > 0 and none.fine.scores.shape[0] == 0
    assert all(torch.isfinite(value) for value in none.losses.values())


def test_random_fine_stage_keeps_the_coarse_stage_and_picks_points_of_the_patch() -> None:
    model, cfg = _model("cpu", "strict_ds")
    model.eval()
    model.matching.extraction_threshold = 0.0  # random weights lie in (0, 1]: every row is extracted
    batch = plane_batch(cfg.scale.image_height, cfg.scale.image_width)
    with torch.no_grad():
        feats = model.image_backbone(batch.image), model.point_backbone(batch.points, batch.lengths)
        learned = model.matching(batch, *feats)
        use_random_fine_stage(model.matching, seed=0)
        chance = model.matching(batch, *feats)
    assert isinstance(model.matching.formulation, RandomAssignment)
    assert torch.equal(learned.patch_pairs.pcd_node_index, chance.patch_pairs.pcd_node_index)
    assert torch.equal(learned.patch_pairs.img_patch_index, chance.patch_pairs.img_patch_index)
    # every pixel row keeps one point, and that point is a real point of its patch pair
    fine = chance.fine
    assert len(chance.correspondences) == int(fine.col_mask.any(dim=1).sum()) * fine.scores.shape[1]
    chosen = fine.assignment.weights.argmax(dim=2)  # (P, m) column of each row
    assert bool(fine.col_mask.gather(1, chosen).all())


def test_random_fine_stage_needs_a_fine_stage() -> None:
    model, _ = _model("cpu", "oracle")
    with pytest.raises(TypeError, match="coarse-to-fine"):
        use_random_fine_stage(model.matching, seed=0)
