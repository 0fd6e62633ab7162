"""The paper's figures (:mod:`dmm_align.figures`, ``dmm-align figure``): the drawing functions on hand-made
arrays, the occlusion curve from hand-written run folders, and one end-to-end run of the correspondence and
confidence figures on the golden checkpoint."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml
from matplotlib.collections import LineCollection, PathCollection
from matplotlib.colors import to_rgba

from dmm_align.cli.main import main
from dmm_align.figures import (
    CORRECT_COLOR,
    WRONG_COLOR,
    ConfidenceView,
    CorrespondenceView,
    FigureError,
    candidate_points,
    candidate_rows,
    collect_occlusion_runs,
    confidence_figure,
    confidence_grid,
    correspondence_figure,
    grid_step,
    inlier_mask,
    occlusion_figure,
    pick_point,
    point_column,
    save_figure,
    visible_points,
)
from dmm_align.metrics.report import write_metrics_json

ROOT = Path(__file__).resolve().parents[1]
GOLDEN_CKPT = ROOT / "tests" / "fixtures" / "golden" / "partial_ds_dustbin_b2c118d.ckpt"
GREEN, RED = np.array(to_rgba(CORRECT_COLOR)), np.array(to_rgba(WRONG_COLOR))


def _assert_written(paths: list[Path] | tuple[Path, ...], minimum: int = 2000) -> None:
    for path in paths:
        assert path.is_file(), path
        assert path.stat().st_size > minimum, f"{path}: {path.stat().st_size} bytes"
    png = next(p for p in paths if p.suffix == ".png")
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    pdf = next(p for p in paths if p.suffix == ".pdf")
    assert pdf.read_bytes()[:5] == b"%PDF-"


# ----------------------------------------------------------------------------------------------------------
# correspondences


def test_inlier_mask_splits_at_the_threshold() -> None:
    assert inlier_mask(np.array([0.03, 0.08, np.inf, np.nan, 0.0499])).tolist() == [True, False, False, False, True]
    assert inlier_mask(np.array([0.03, 0.08]), threshold_m=0.1).tolist() == [True, True]


def _view(errors: list[float]) -> CorrespondenceView:
    pixels = np.array([[10.0 + 20 * i, 30.0] for i in range(len(errors))])
    return CorrespondenceView(
        image=np.random.default_rng(0).random((12, 16)), original_size=(48, 64), pixels=pixels,
        errors=np.array(errors), projections=pixels + np.array([1.0, 2.0]),
        cloud_pixels=np.array([[5.0, 5.0], [20.0, 40.0]]), cloud_depth=np.array([1.0, 2.0]), title="preset",
    )


def test_correspondence_lines_are_green_within_5_cm_and_red_beyond(tmp_path: Path) -> None:
    figure = correspondence_figure([_view([0.03, 0.08, float("inf")]), _view([0.08])])
    left, right = figure.axes
    lines = [c for c in left.collections if isinstance(c, LineCollection)]
    assert len(lines) == 1
    colors = lines[0].get_colors()
    np.testing.assert_allclose(colors[:, :3], np.stack([GREEN, RED, RED])[:, :3])
    # the dots on the pixels carry the same colours, the render's scatter is the other PathCollection
    dots = [c for c in left.collections if isinstance(c, PathCollection)][-1]
    np.testing.assert_allclose(dots.get_facecolors()[:, :3], np.stack([GREEN, RED, RED])[:, :3])
    # each line ends at its 3D point's projection in the render, drawn below the image (H + gap)
    segment = lines[0].get_segments()[0]
    np.testing.assert_allclose(segment[0], [10.0, 30.0])
    assert segment[1][1] > 48 + 2
    right_lines = next(c for c in right.collections if isinstance(c, LineCollection))
    np.testing.assert_allclose(right_lines.get_colors()[:, :3], RED[None, :3])
    assert left.get_title() == "preset"
    _assert_written(save_figure(figure, tmp_path / "fig3.png"))


def test_correspondence_figure_caps_the_lines_and_checks_lengths() -> None:
    view = _view([0.01] * 50)
    figure = correspondence_figure([view], max_lines=7)
    lines = next(c for c in figure.axes[0].collections if isinstance(c, LineCollection))
    assert len(lines.get_segments()) == 7
    bad = CorrespondenceView(view.image, view.original_size, view.pixels, view.errors[:3])
    with pytest.raises(FigureError, match="50 correspondences but 3 errors"):
        correspondence_figure([bad])
    with pytest.raises(FigureError):
        correspondence_figure([])


# ----------------------------------------------------------------------------------------------------------
# confidence


@dataclass
class _Assignment:
    """The fields of a LocalAssignment the confidence helpers read (2 patch pairs, 2 rows, k = 2)."""

    pair_batch: torch.Tensor
    pixels: torch.Tensor
    point_index: torch.Tensor
    points: torch.Tensor
    topk_index: torch.Tensor
    topk_logits: torch.Tensor
    topk_weights: torch.Tensor
    row_mask: torch.Tensor


def _assignment() -> _Assignment:
    inf = float("inf")
    return _Assignment(
        pair_batch=torch.tensor([0, 0, 1]),
        # pair 1 repeats pair 0's first pixel: an image patch paired with two nodes
        pixels=torch.tensor([[[4.0, 4.0], [12.0, 4.0]], [[4.0, 4.0], [4.0, 12.0]], [[0.0, 0.0], [8.0, 8.0]]]),
        # fine point ids of each column; 9 = padding
        point_index=torch.tensor([[5, 6, 9], [5, 7, 8], [1, 2, 9]]),
        points=torch.tensor([[[0.0, 0, 2], [0.1, 0, 2], [0, 0, 0]], [[0.0, 0, 2], [0.2, 0, 2], [0.3, 0, 2]],
                             [[1.0, 0, 2], [1.1, 0, 2], [0, 0, 0]]]),
        topk_index=torch.tensor([[[0, 1], [1, 0]], [[0, 2], [1, 0]], [[0, 1], [1, 0]]]),
        topk_logits=torch.tensor([[[1.0, 0.5], [1.0, 0.5]], [[1.0, 0.2], [1.0, -inf]], [[1.0, 0.5], [1.0, 0.5]]]),
        topk_weights=torch.tensor([[[0.2, 0.1], [0.7, 0.3]], [[0.6, 0.1], [0.5, 0.0]], [[0.9, 0.1], [0.9, 0.1]]]),
        row_mask=torch.tensor([[True, True], [True, False], [True, True]]),
    )


def test_point_column_keeps_each_pixels_largest_weight() -> None:
    assignment = _assignment()
    pixels, weights = point_column(assignment, 0, 5)  # type: ignore[arg-type]
    # pixel (4, 4): 0.2 in pair 0 and 0.6 in pair 1; pixel (12, 4): 0.3; pair 1's second row is padding
    assert pixels.tolist() == [[4.0, 4.0], [12.0, 4.0]]
    np.testing.assert_allclose(weights, [0.6, 0.3])
    assert point_column(assignment, 0, 1)[0].shape == (0, 2)  # point 1 belongs to sample 1
    counts = candidate_rows(assignment, 0)  # type: ignore[arg-type]
    assert counts == {5: 2, 6: 2, 8: 1}
    index, points = candidate_points(assignment, 0)  # type: ignore[arg-type]
    assert index.tolist() == [5, 6, 8]
    np.testing.assert_allclose(points.numpy(), [[0.0, 0, 2], [0.1, 0, 2], [0.3, 0, 2]])


def test_pick_point_takes_the_visible_point_with_most_rows() -> None:
    assert pick_point({5: 2, 6: 2, 8: 1}, {5: False, 6: True, 8: True}) == 6
    with pytest.raises(FigureError, match="--point-index"):
        pick_point({5: 2}, {5: False})


def test_visible_points_needs_the_observed_surface() -> None:
    intrinsics = torch.tensor([[10.0, 0, 8], [0, 10.0, 8], [0, 0, 1]])
    depth = torch.full((16, 16), 2.0)
    points = torch.tensor([[0.0, 0, 2.0], [0.0, 0, 3.0], [0.0, 0, -2.0], [5.0, 0, 2.0]])
    visible, pixels = visible_points(points, torch.eye(4), intrinsics, depth)
    assert visible.tolist() == [True, False, False, False]  # on the surface / hidden / behind / outside
    np.testing.assert_allclose(pixels[0].numpy(), [8.0, 8.0])


def test_confidence_grid_and_figure(tmp_path: Path) -> None:
    pixels = np.array([[2.0, 2.0], [6.0, 2.0], [6.0, 10.0]])
    assert grid_step(pixels) == 4.0
    grid = confidence_grid(pixels, np.array([0.2, 0.9, 0.5]), (12, 16), 4.0)
    assert grid.shape == (3, 4)
    assert grid[0, 0] == 0.2 and grid[0, 1] == 0.9 and grid[2, 1] == 0.5
    assert np.isnan(grid).sum() == 9
    image = np.random.default_rng(0).random((6, 8))
    before = ConfidenceView(image, (12, 16), pixels, np.array([0.2, 0.9, 0.5]), 4.0, np.array([6.0, 2.0]), "before")
    after = ConfidenceView(image, (12, 16), pixels[:1], np.array([0.4]), 4.0, np.array([6.0, 2.0]), "after")
    figure = confidence_figure([before, after])
    panels = [ax for ax in figure.axes if ax.get_title() in ("before", "after")]
    assert len(panels) == 2
    heat = panels[0].get_images()[1]
    assert heat.get_clim() == (0.0, 0.9)  # one colour scale over both panels
    _assert_written(save_figure(figure, tmp_path / "fig1"))


# ----------------------------------------------------------------------------------------------------------
# occlusion


def _write_run(folder: Path, name: str, ratio: float, ir: float, rr: float, ckpt: str | None = None) -> None:
    folder.mkdir(parents=True)
    config = {"model": {"name": name}, "data": {"name": "synthetic", "occlusion_ratio": ratio}, "seed": 0,
              "ckpt_path": ckpt}
    (folder / "config.yaml").write_text(yaml.safe_dump(config))
    overall = {"IR": ir, "FMR": 0.5, "RR": rr, "PIR": None, "RRE_deg": 1.0, "RTE_m": 0.05}
    summary = {"overall": overall, "per_scene": {"room": {**overall, "num_pairs": 4}}, "num_pairs": 4,
               "num_failed": 0, "thresholds": {"preset": "matr"}, "pose_source": "ransac", "correspondences": None}
    write_metrics_json(folder / "metrics.json", summary, split="test")


def test_occlusion_figure_from_run_folders(tmp_path: Path) -> None:
    _write_run(tmp_path / "occl" / "a" / "0", "dmm_align", 0.0, 0.6, 0.9)
    _write_run(tmp_path / "occl" / "a" / "1", "dmm_align", 0.4, 0.4, 0.7)
    _write_run(tmp_path / "occl" / "b" / "0", "ignored", 0.0, 0.5, 0.8,
               ckpt=str(tmp_path / "gone" / "matr_run" / "checkpoints" / "last.ckpt"))
    _write_run(tmp_path / "occl" / "b" / "1", "ignored", 0.4, 0.2, 0.3,
               ckpt=str(tmp_path / "gone" / "matr_run" / "checkpoints" / "last.ckpt"))
    runs = collect_occlusion_runs([tmp_path / "occl" / "a", tmp_path / "occl" / "b"], {"matr_run": "2D3D-MATR"})
    # a checkpoint's eval is labelled by the checkpoint (here gone: its run folder's name), not model.name
    assert sorted({r.label for r in runs}) == ["2D3D-MATR", "dmm_align"]
    figure = occlusion_figure(runs)
    ir_axes, rr_axes = figure.axes[:2]
    lines = {line.get_label(): line.get_xydata() for line in ir_axes.get_lines()}
    np.testing.assert_allclose(lines["dmm_align"], [[0.0, 60.0], [0.4, 40.0]])
    np.testing.assert_allclose(lines["2D3D-MATR"], [[0.0, 50.0], [0.4, 20.0]])
    rr = {line.get_label(): line.get_xydata() for line in rr_axes.get_lines()}
    np.testing.assert_allclose(rr["dmm_align"][:, 1], [90.0, 70.0])
    assert rr_axes.get_ylabel() == "RR (%)"

    out = tmp_path / "figs" / "fig4"
    assert main(["figure", "occlusion", str(tmp_path / "occl"), "--label", "matr_run=2D3D-MATR", "--out", str(out)]) == 0
    _assert_written([out.with_suffix(".png"), out.with_suffix(".pdf")])


def test_occlusion_errors_name_the_folder(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["figure", "occlusion", str(tmp_path / "missing"), "--out", str(tmp_path / "f")]) == 2
    assert "missing: no such run folder" in capsys.readouterr().err
    (tmp_path / "empty").mkdir()
    assert main(["figure", "occlusion", str(tmp_path / "empty"), "--out", str(tmp_path / "f")]) == 2
    assert "no metrics.json" in capsys.readouterr().err
    _write_run(tmp_path / "old", "p", 0.0, 0.5, 0.5)
    config = yaml.safe_load((tmp_path / "old" / "config.yaml").read_text())
    del config["data"]["occlusion_ratio"]
    (tmp_path / "old" / "config.yaml").write_text(yaml.safe_dump(config))
    with pytest.raises(FigureError, match="no data.occlusion_ratio"):
        collect_occlusion_runs([tmp_path / "old"])
    assert main(["figure", "occlusion", str(tmp_path / "old"), "--label", "bad", "--out", str(tmp_path / "f")]) == 2


def test_help_shows_an_example(capsys: pytest.CaptureFixture[str]) -> None:
    for kind in ("correspondences", "confidence", "occlusion"):
        with pytest.raises(SystemExit):
            main(["figure", kind, "--help"])
        assert f"dmm-align figure {kind} " in capsys.readouterr().out


# ----------------------------------------------------------------------------------------------------------
# end to end on the golden checkpoint


def _synthetic_cache() -> Path:
    """The repository's data cache, where the golden checkpoint's synthetic data is generated on first use;
    skips when it is not there yet (generating it takes minutes)."""
    from dmm_align.data.synthetic import SyntheticConfig

    cache = ROOT / ".cache"
    if not (cache / f"synthetic-{SyntheticConfig.from_mapping({}).key()}" / "synthetic.json").is_file():
        pytest.skip(f"the synthetic benchmark is not generated under {cache} (the first `dmm-align eval "
                    "data=synthetic` generates it)")
    return cache


def test_figures_of_the_golden_checkpoint(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    cache = _synthetic_cache()
    common = ["--index", "1", "--set", f"data.cache_dir={cache}", "--set", "data.max_pairs.test=4"]
    out = tmp_path / "fig3"
    ckpt = str(GOLDEN_CKPT)
    assert main(["figure", "correspondences", "--ckpt", ckpt, "--ckpt", ckpt, "--label", "first", *common,
                 "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "first: IR " in printed and "partial_ds_dustbin: IR " in printed
    _assert_written([out.with_suffix(".png"), out.with_suffix(".pdf")], minimum=20_000)

    out = tmp_path / "fig1"
    assert main(["figure", "confidence", "--ckpt", ckpt, *common, "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "round 0 (no refinement round)" in printed and printed.startswith("point ")
    _assert_written([out.with_suffix(".png"), out.with_suffix(".pdf")], minimum=20_000)

    # errors: an unknown pair lists valid ids, a key the stored data config lacks, a point no pixel has
    assert main(["figure", "confidence", "--ckpt", ckpt, "--pair", "nope", "--set", f"data.cache_dir={cache}",
                 "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "--pair nope: no such pair" in err and "room_" in err
    assert main(["figure", "confidence", "--ckpt", ckpt, "--set", "data.no_such_key=1", "--out", str(out)]) == 2
    assert "has no key 'no_such_key'" in capsys.readouterr().err
    assert main(["figure", "confidence", "--ckpt", ckpt, *common, "--point-index", "999999", "--out", str(out)]) == 2
    assert "no candidate of any pixel" in capsys.readouterr().err


def test_missing_checkpoint_is_named(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    missing = tmp_path / "nope.ckpt"
    assert main(["figure", "correspondences", "--ckpt", str(missing), "--out", str(tmp_path / "f")]) == 2
    assert f"{missing}: no such checkpoint" in capsys.readouterr().err


def test_a_checkpoint_without_fine_stage_has_no_confidence_map(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from dmm_align.checkpoints import CONFIG_KEY, CONFIG_VERSION, CONFIG_VERSION_KEY
    from dmm_align.config import compose
    from dmm_align.tasks import build_model

    model = build_model(compose("eval", ["model=oracle", "logger=none", f"paths.run_dir={tmp_path}"]))
    ckpt = tmp_path / "oracle.ckpt"
    torch.save({CONFIG_KEY: model.run_config, CONFIG_VERSION_KEY: CONFIG_VERSION, "state_dict": model.state_dict()}, ckpt)
    assert main(["figure", "confidence", "--ckpt", str(ckpt), "--out", str(tmp_path / "f")]) == 2
    assert "has no fine stage (model.fine is NoFine)" in capsys.readouterr().err
