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
from dmm_align.models.features import PairFeatures
from dmm_align.models.matching.extraction import BestPerRow, strongest_per_sample
from dmm_align.models.matching.fine import LocalAssignment, LocalMatching, fine_diagnostics
from dmm_align.models.matching.formulations import RandomAssignment, extract_matches
from dmm_align.models.matching.losses import correspondence_circle_loss
from dmm_align.models.matching.patches import (
    fine_pixel_geometry,
    image_patches,
    ground_truth_from_mask,
    local_correspondence_mask,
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


def _model(scale: str, preset: str = "matr_baseline", *overrides: str):
    """A freshly built preset; the seed fixes its initial weights, so a test does not depend on test order."""
    torch.manual_seed(0)
    cfg = compose("train", [f"model={preset}", f"scale={scale}", "logger=none", "paths.run_dir=/tmp/unused", *overrides])
    return build_model(cfg), cfg


# untrained features: keep every row's best entry (an untrained dustbin would win every row)
KEEP_EVERY_ROW = {
    "matr_baseline": ["model.extraction.threshold=-1.0"],
    "chance": ["model.extraction.threshold=0.0"],
    "partial_ds_dustbin": ["model.extraction.threshold=0.0", "model.fine.formulation.init_alpha=-50.0"],
}


def _keep_every_row(preset: str) -> list[str]:
    return KEEP_EVERY_ROW.get(preset, ["model.extraction.threshold=0.0"])


def _stages(model, batch: PairBatch):
    """(features, coarse matches, local assignment) of ``batch`` without gradients."""
    with torch.no_grad():
        feats = model.encode(batch)
        coarse = model.coarse(batch, feats)
        return feats, coarse, model.fine(batch, feats, coarse)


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
    mask, dist_3d = local_correspondence_mask(
        pixels, pixel_points, torch.ones(1, 3, dtype=torch.bool), points, projected, torch.ones(1, 3, dtype=torch.bool)
    )
    assert mask.flatten(1).any(1).item()  # the pair has a corresponding entry: a correct pair for PIR
    gt_col, gt_row = ground_truth_from_mask(mask, dist_3d, mutual=mutual)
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
    fine = out.assignment
    assert isinstance(fine, LocalAssignment)
    num_pairs, rows, cols = fine.scores.shape
    assert rows == (cfg.scale.patch_size // cfg.scale.fine_stride) ** 2 and cols == cfg.scale.patch_points
    assert fine.topk_index.shape == (num_pairs, rows, 4) and fine.dustbin.shape == (num_pairs, rows)
    assert bool((fine.gt_col < cols).any()), "a plane seen head-on must have GT fine matches"
    assert set(out.loss_terms) == {"coarse", "fine", "fine_desc"}
    out.loss.backward()
    for component in (model.image_backbone, model.point_backbone, model.coarse):
        grads = [p.grad for p in component.parameters() if p.grad is not None]
        assert grads and all(torch.isfinite(g).all() for g in grads)


@pytest.mark.parametrize("preset", ["matr_baseline", "strict_ds", "partial_ds", "partial_ds_dustbin", "chance"])
def test_eval_forward_gives_correspondences_in_original_pixels(preset: str) -> None:
    model, cfg = _model("cpu", preset, *_keep_every_row(preset), "protocol.ransac_iterations=1000")
    model.eval()
    batch = plane_batch(cfg.scale.image_height, cfg.scale.image_width)
    with torch.no_grad():
        out = model.model_step(batch, "test")
    corr = out.correspondences
    assert len(corr) > 0
    assert corr.pixels[:, 0].max() < 640 and corr.pixels[:, 1].max() < 480 and corr.pixels.min() >= 0
    assert out.patch_pairs is not None and out.patch_pairs.is_inlier is not None
    assert out.pose.transform.shape == (1, 4, 4)


def test_ground_truth_correspondences_reproject() -> None:
    """GT fine matches of the plane are true 2D-3D correspondences in original pixels."""
    model, cfg = _model("cpu")
    model.train()
    batch = plane_batch(cfg.scale.image_height, cfg.scale.image_width, num_points=4000)
    fine = model.model_step(batch, "train").assignment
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
    fine = output.assignment
    diagnostics = output.diagnostics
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



def test_the_descriptor_loss_reuses_the_coarse_ground_truths_matches() -> None:
    model, cfg = _model("cpu", "matr_baseline")
    model.train()
    batch = plane_batch(cfg.scale.image_height, cfg.scale.image_width)
    torch.manual_seed(0)
    with torch.no_grad():
        feats = model.encode(batch)
        ground_truth = model.coarse(batch, feats).ground_truth
    assert len(ground_truth.matches) == batch.batch_size
    matches = ground_truth.matches[0]
    assert matches.found_with(cfg.protocol.patch_3d_m, cfg.protocol.patch_2d_px)
    cells, points = pixel_point_correspondences(
        ground_truth.pixels[0], feats.pcd.points_f, matches.projected, matches.distance_3d, matches.distance_2d,
    )
    assert torch.equal(cells, matches.cells) and torch.equal(points, matches.points)
    # without the shared matches the fine stage finds the same ones itself: the same loss
    fine = model.fine
    torch.manual_seed(1)
    reused = fine._descriptor_loss(batch, feats, ground_truth)
    torch.manual_seed(1)
    found = fine._descriptor_loss(batch, feats, dataclasses.replace(ground_truth, matches=()))
    assert torch.equal(reused, found) and reused > 0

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
    cfg = compose("train", [f"model={preset}", "model.fine.formulation.temperature=0.1", "logger=none",
                            "paths.run_dir=/tmp/unused"])
    assert build_model(cfg).fine.formulation.temperature == pytest.approx(0.1)


def test_strongest_per_sample_keeps_each_samples_top_weights() -> None:
    weights = torch.tensor([0.2, 0.9, 0.4, 0.4, 0.8, 0.1, 0.3])
    batch = torch.tensor([1, 0, 1, 1, 0, 0, 2])
    keep = strongest_per_sample(weights, batch, 2)
    # sample 0 keeps 0.9 and 0.8; sample 1 keeps the two 0.4s over 0.2 (ties: the earlier first); sample 2 has one
    assert keep.tolist() == [False, True, True, True, True, False, True]
    assert strongest_per_sample(weights, batch, 1).sum() == 3
    assert strongest_per_sample(torch.zeros(0), torch.zeros(0, dtype=torch.long), 4).shape == (0,)


def test_max_correspondences_caps_each_sample() -> None:
    model, cfg = _model("cpu", "partial_ds_dustbin", *_keep_every_row("partial_ds_dustbin"))
    model.eval()
    batch = plane_batch(cfg.scale.image_height, cfg.scale.image_width)
    _, _, assignment = _stages(model, batch)
    everything = BestPerRow(threshold=0.0)(assignment, batch)
    capped = BestPerRow(threshold=0.0, max_correspondences=50)(assignment, batch)
    assert len(everything) > 50 and len(capped) == 50
    assert capped.weights.min() >= everything.weights.sort(descending=True).values[49] - 1e-6


def test_rank_by_score_keeps_each_samples_highest_scores() -> None:
    model, cfg = _model("cpu", "strict_ds", "model.extraction.threshold=0.0")
    model.eval()
    batch = plane_batch(cfg.scale.image_height, cfg.scale.image_width)
    _, _, assignment = _stages(model, batch)
    row, col, pair, weight = extract_matches(assignment.plan, 0.0, model.extraction.reject_dustbin_rows)
    scores = assignment.scores[pair, row, col]
    by_score = BestPerRow(0.0, max_correspondences=50, rank_by_score=True)(assignment, batch)
    by_weight = BestPerRow(0.0, max_correspondences=50, rank_by_score=False)(assignment, batch)
    assert len(weight) > 50 and len(by_score) == len(by_weight) == 50
    torch.testing.assert_close(by_score.weights.sort().values, weight[scores.topk(50).indices].sort().values)
    assert not torch.equal(by_score.weights.sort().values, by_weight.weights.sort().values)


def test_slice_extraction_equals_the_full_plan_rule() -> None:
    """Unrefined, the extraction from the top-k slice gives the full plan's rule (:func:`extract_matches`)."""
    model, cfg = _model("cpu", "partial_ds_dustbin", "model.fine.formulation.init_alpha=-4.0",
                        "model.fine.formulation.temperature=0.02")  # peaked rows: some beat the dustbin
    model.eval()
    batch = plane_batch(cfg.scale.image_height, cfg.scale.image_width)
    _, _, assignment = _stages(model, batch)
    for veto, mutual in ((True, False), (False, True), (True, True)):
        row, col, pair, weight = extract_matches(assignment.plan, 0.0, veto, mutual)
        corr = BestPerRow(0.0, reject_dustbin_rows=veto, mutual=mutual)(assignment, batch)
        assert len(corr) == len(row) > 0
        torch.testing.assert_close(corr.pixels, assignment.pixels[pair, row])
        torch.testing.assert_close(corr.points, assignment.points[pair, col])
        torch.testing.assert_close(corr.weights, weight)


@pytest.mark.parametrize("preset", ["matr_baseline", "chance"])
def test_rank_by_score_changes_nothing_for_mutual_topk_and_chance(preset: str) -> None:
    model, cfg = _model("cpu", preset, "model.extraction.threshold=0.0")
    model.eval()
    batch = plane_batch(cfg.scale.image_height, cfg.scale.image_width)
    _, _, assignment = _stages(model, batch)
    assert len(BestPerRow(0.0)(assignment, batch)) > 20
    by_weight = BestPerRow(0.0, max_correspondences=20)(assignment, batch)
    by_score = BestPerRow(0.0, max_correspondences=20, rank_by_score=True)(assignment, batch)
    assert len(by_weight) == 20
    torch.testing.assert_close(by_score.pixels, by_weight.pixels)
    torch.testing.assert_close(by_score.points, by_weight.points)


def test_train_min_overlap_filters_the_sampled_patch_pairs() -> None:
    model, cfg = _model("cpu", "partial_ds_dustbin")
    strict, _ = _model("cpu", "partial_ds_dustbin", "model.coarse.train_min_overlap=0.999")
    batch = plane_batch(cfg.scale.image_height, cfg.scale.image_width)
    outputs = []
    for candidate in (model, strict):  # no pair overlaps 0.999: no fine rows, finite losses
        candidate.train()
        outputs.append(candidate.model_step(batch, "train"))
    every, none = outputs
    assert every.assignment.scores.shape[0] > 0 and none.assignment.scores.shape[0] == 0
    assert all(torch.isfinite(value) for value in none.loss_terms.values())


def _chance_fine(fine: LocalMatching, seed: int = 0) -> LocalMatching:
    """The fine stage with the formulation replaced by chance, other settings as ``fine``'s."""
    return LocalMatching(
        RandomAssignment(seed), fine.num_candidates, fine.distance_3d, fine.distance_2d, fine.gt_mutual,
    )


def test_random_fine_stage_keeps_the_coarse_stage_and_picks_points_of_the_patch() -> None:
    model, cfg = _model("cpu", "strict_ds", "model.extraction.threshold=0.0")
    model.eval()
    batch = plane_batch(cfg.scale.image_height, cfg.scale.image_width)
    feats, coarse, learned = _stages(model, batch)
    with torch.no_grad():
        chance = _chance_fine(model.fine)(batch, feats, coarse)
    assert torch.equal(learned.patch_pairs.pcd_node_index, chance.patch_pairs.pcd_node_index)
    assert torch.equal(learned.patch_pairs.img_patch_index, chance.patch_pairs.img_patch_index)
    # every pixel row keeps one point, and that point is a real point of its patch pair
    correspondences = model.extraction(chance, batch)
    assert len(correspondences) == int(chance.col_mask.any(dim=1).sum()) * chance.scores.shape[1]
    chosen = chance.plan.weights.argmax(dim=2)  # (P, m) column of each row
    assert bool(chance.col_mask.gather(1, chosen).all())


def test_chance_is_reproducible_per_pair() -> None:
    """Chance on a pair draws the same points whether the pair comes alone or after another pair."""
    model, cfg = _model("cpu", "chance", "model.extraction.threshold=0.0")
    model.eval()
    first = plane_batch(cfg.scale.image_height, cfg.scale.image_width, seed=0)
    second = dataclasses.replace(plane_batch(cfg.scale.image_height, cfg.scale.image_width, seed=1), pair_id=["plane/1"])
    alone = model.extraction(_stages(model, second)[2], second)
    _stages(model, first)  # an earlier call must not change the draws
    again = model.extraction(_stages(model, second)[2], second)
    torch.testing.assert_close(alone.points, again.points)
    other_pair = dataclasses.replace(second, pair_id=["plane/2"])
    moved = model.extraction(_stages(model, other_pair)[2], other_pair)
    assert not torch.equal(moved.points, alone.points)
