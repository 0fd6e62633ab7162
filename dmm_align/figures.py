"""The paper's figures as matplotlib Figures: correspondences (Fig. 3), a query point's confidence map
(Fig. 1) and the occlusion curve (Fig. 4).

The drawing functions are pure: arrays in, a :class:`~matplotlib.figure.Figure` out, attached to an Agg
canvas (no pyplot, no global backend state, no display needed); :func:`save_figure` writes PNG and PDF. The
helpers between model outputs and arrays (:func:`point_column`, :func:`candidate_rows`, ...) read a
:class:`~dmm_align.models.matching.fine.LocalAssignment` and the batch; :func:`collect_occlusion_runs` reads
``dmm-align eval`` run folders. ``dmm-align figure`` (:mod:`dmm_align.cli.figures`) runs a checkpoint and
calls these.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.collections import LineCollection
from matplotlib.colors import to_rgba
from matplotlib.figure import Figure
from torch import Tensor

from dmm_align.geometry.camera import project, sample_depth
from dmm_align.geometry.se3 import apply_transform

if TYPE_CHECKING:
    from dmm_align.models.matching.fine import LocalAssignment

__all__ = [
    "CORRECT_COLOR",
    "WRONG_COLOR",
    "ConfidenceView",
    "CorrespondenceView",
    "FigureError",
    "OcclusionRun",
    "candidate_points",
    "candidate_rows",
    "collect_occlusion_runs",
    "confidence_figure",
    "confidence_grid",
    "correspondence_figure",
    "display_image",
    "grid_step",
    "inlier_mask",
    "occlusion_figure",
    "pick_point",
    "point_column",
    "save_figure",
    "visible_points",
]

CORRECT_COLOR = "#1a9850"
"""Lines of correspondences within the inlier threshold (Fig. 3's green)."""
WRONG_COLOR = "#d73027"
"""Lines of correspondences beyond it (Fig. 3's red)."""


class FigureError(ValueError):
    """An input a figure cannot be drawn from (a missing file, an unknown pair, a model without a fine
    stage); the message names the file or key."""


# ----------------------------------------------------------------------------------------------------------
# shared


def display_image(image: Tensor | np.ndarray) -> np.ndarray:
    """A network input image for display: (h, w) grayscale or (h, w, 3) RGB in [0, 1].

    The data pipeline mean-subtracts each channel (:func:`dmm_align.data.dataset.network_image`), so the
    image is stretched back to [0, 1] by its own range.

    Args:
        image: (C, h, w) with C = 1 or 3, or (h, w).
    """
    array = image.detach().cpu().numpy() if isinstance(image, Tensor) else np.asarray(image)
    array = array.astype(np.float64)
    if array.ndim == 3:
        array = array[0] if array.shape[0] == 1 else np.moveaxis(array, 0, -1)
    low, high = float(np.nanmin(array)), float(np.nanmax(array))
    return (array - low) / (high - low) if high > low else np.zeros_like(array)


def _new_figure(width: float, height: float) -> Figure:
    """A Figure on an Agg canvas (PNG; ``savefig`` picks the PDF backend for .pdf)."""
    figure = Figure(figsize=(width, height), layout="constrained")
    FigureCanvasAgg(figure)
    return figure


def _show_image(ax: Any, image: np.ndarray, original_size: tuple[int, int], y_offset: float = 0.0) -> None:
    """Draws a display image over the original-resolution pixel frame: the image may be at the network's
    resolution, and ``extent`` stretches it so that original pixel coordinates land where they belong."""
    height, width = original_size
    cmap = "gray" if image.ndim == 2 else None
    ax.imshow(image, cmap=cmap, vmin=0.0, vmax=1.0, extent=(0, width, y_offset + height, y_offset),
              interpolation="bilinear")


def save_figure(figure: Figure, out: str | Path, dpi: int = 200) -> list[Path]:
    """Writes ``<out>.png`` and ``<out>.pdf`` (a .png / .pdf suffix of ``out`` is replaced); returns both.

    Example:
        >>> save_figure(occlusion_figure([OcclusionRun("a", 0.0, 0.5, 0.8, Path("."))]), "/tmp/fig4")  # doctest: +SKIP
    """
    out = Path(out)
    if out.suffix.lower() in (".png", ".pdf"):
        out = out.with_suffix("")
    out.parent.mkdir(parents=True, exist_ok=True)
    paths = [out.with_name(out.name + ".png"), out.with_name(out.name + ".pdf")]
    for path in paths:
        figure.savefig(path, dpi=dpi)
    return paths


# ----------------------------------------------------------------------------------------------------------
# Fig. 3: correspondences


@dataclass(frozen=True)
class CorrespondenceView:
    """One panel of the correspondence figure: the query image above, the scene cloud rendered from the
    ground-truth view below, a line per correspondence from its pixel to its 3D point's place in the render.

    Attributes:
        image: (h, w) or (h, w, 3) display image in [0, 1] (:func:`display_image`), any resolution.
        original_size: (H, W) of the original image: the frame of every pixel coordinate below.
        pixels: (K, 2) correspondences' pixels (x, y), original resolution.
        errors: (K,) their 3D errors in metres (inf where the pixel has no valid depth).
        projections: (K, 2) GT projections of their 3D points (where the line ends in the render); None: dots
            on the image only.
        cloud_pixels: (M, 2) GT projections of the scene cloud, drawn as the render; None: no render.
        cloud_depth: (M,) their camera depths (the render's colours).
        title: the panel's title.
    """

    image: np.ndarray
    original_size: tuple[int, int]
    pixels: np.ndarray
    errors: np.ndarray
    projections: np.ndarray | None = None
    cloud_pixels: np.ndarray | None = None
    cloud_depth: np.ndarray | None = None
    title: str = ""


def inlier_mask(errors: np.ndarray, threshold_m: float = 0.05) -> np.ndarray:
    """(K,) bool: the 3D error is below ``threshold_m`` (inf and NaN, no valid depth, are not).

    Example:
        >>> inlier_mask(np.array([0.03, 0.08, np.inf])).tolist()
        [True, False, False]
    """
    errors = np.asarray(errors, dtype=np.float64)
    return np.isfinite(errors) & (errors < threshold_m)


def _subsample(count: int, limit: int | None, seed: int) -> np.ndarray:
    """Indices of at most ``limit`` of ``count`` items, sorted; a fixed seed, so the same figure redraws."""
    if limit is None or count <= limit:
        return np.arange(count)
    return np.sort(np.random.default_rng(seed).choice(count, size=limit, replace=False))


def correspondence_figure(
    views: Sequence[CorrespondenceView],
    threshold_m: float = 0.05,
    max_lines: int | None = 400,
    seed: int = 0,
    panel_width: float = 4.5,
) -> Figure:
    """Fig. 3: correspondences of one or more models side by side, green within ``threshold_m`` of the GT
    (3D error), red beyond.

    Each panel has one axes: the image over the original pixel frame (rows 0..H) and, below it, the cloud's
    GT render (rows H + gap .. 2H + gap) when ``cloud_pixels`` is given. Every correspondence is a dot on its
    pixel; with ``projections``, also a line from the pixel to where its 3D point lies in the render (a
    correct match draws a line that goes straight down). The lines are one
    :class:`~matplotlib.collections.LineCollection` per panel (the dots a ``PathCollection``), coloured
    :data:`CORRECT_COLOR` / :data:`WRONG_COLOR`.

    Args:
        views: the panels, left to right.
        threshold_m: the inlier threshold (the protocol's IR threshold: 5 cm in 2D3D-MATR's).
        max_lines: draw at most this many correspondences per panel (a seeded subset; None: all); the
            titles' counts are the caller's, over all of them.
        seed: seed of that subset.
        panel_width: inches per panel.
    """
    if not views:
        raise FigureError("correspondence_figure needs at least one view")
    height, width = views[0].original_size
    has_render = any(v.cloud_pixels is not None or v.projections is not None for v in views)
    gap = 0.04 * height
    total = 2 * height + gap if has_render else height
    figure = _new_figure(panel_width * len(views), panel_width * total / width + 0.6)
    axes = figure.subplots(1, len(views), squeeze=False)[0]
    for ax, view in zip(axes, views, strict=True):
        _draw_correspondences(ax, view, threshold_m, max_lines, seed, height + gap if has_render else 0.0)
        ax.set_xlim(0, width)
        ax.set_ylim(total, 0)
        ax.set_axis_off()
        ax.set_title(view.title, fontsize=9)
    return figure


def _draw_correspondences(ax: Any, view: CorrespondenceView, threshold_m: float, max_lines: int | None,
                          seed: int, render_offset: float) -> None:
    """One panel: the image, the cloud's render below it, lines and dots coloured by :func:`inlier_mask`."""
    _show_image(ax, view.image, view.original_size)
    if view.cloud_pixels is not None and len(view.cloud_pixels):
        depth = np.ones(len(view.cloud_pixels)) if view.cloud_depth is None else np.asarray(view.cloud_depth)
        order = np.argsort(-depth)  # far first: nearer points are drawn over them
        cloud = np.asarray(view.cloud_pixels)[order]
        ax.scatter(cloud[:, 0], cloud[:, 1] + render_offset, c=depth[order], cmap="viridis_r", s=1.2,
                   linewidths=0, rasterized=True)
    pixels = np.asarray(view.pixels, dtype=np.float64).reshape(-1, 2)
    if len(view.errors) != len(pixels):
        raise FigureError(f"{len(pixels)} correspondences but {len(view.errors)} errors")
    keep = _subsample(len(pixels), max_lines, seed)
    colors = np.array([to_rgba(CORRECT_COLOR), to_rgba(WRONG_COLOR)])[(~inlier_mask(view.errors, threshold_m)).astype(int)]
    pixels, colors = pixels[keep], colors[keep]
    if view.projections is not None and len(keep):
        ends = np.asarray(view.projections, dtype=np.float64).reshape(-1, 2)[keep] + np.array([0.0, render_offset])
        ax.add_collection(LineCollection(np.stack([pixels, ends], axis=1), colors=colors, linewidths=0.6, alpha=0.8))
    ax.scatter(pixels[:, 0], pixels[:, 1], c=colors if len(keep) else None, s=4, linewidths=0)


# ----------------------------------------------------------------------------------------------------------
# Fig. 1: one query point's column of E


@dataclass(frozen=True)
class ConfidenceView:
    """One panel of the confidence figure: a query 3D point's column of the matching matrix over the image.

    Attributes:
        image: (h, w) or (h, w, 3) display image in [0, 1], any resolution.
        original_size: (H, W) of the original image: the frame of the pixels.
        pixels: (R, 2) pixels (x, y) of the rows that have the point among their candidates.
        weights: (R,) the point's weight in each of those rows.
        cell: side of one fine pixel in original pixels (the heat map's cell; :func:`grid_step`).
        gt_pixel: (2,) the point's GT projection, marked with a star; None: unmarked.
        title: the panel's title.
    """

    image: np.ndarray
    original_size: tuple[int, int]
    pixels: np.ndarray
    weights: np.ndarray
    cell: float
    gt_pixel: np.ndarray | None = None
    title: str = ""


def _flat_candidates(assignment: LocalAssignment, sample: int) -> tuple[Tensor, Tensor, Tensor]:
    """The sample's real top-k candidates, flattened: (E,) fine point index, (E,) weight, (E, 2) pixel.

    A candidate is real where its logit is finite and its row is real (padding: ``-inf``, see
    :func:`~dmm_align.models.matching.formulations.topk_candidates`)."""
    pairs = assignment.pair_batch == sample
    index = assignment.topk_index[pairs]  # (P_b, m, k) columns
    num_rows, k = index.shape[1:]
    point = assignment.point_index[pairs].gather(1, index.flatten(1)).reshape(index.shape)  # fine point ids
    real = torch.isfinite(assignment.topk_logits[pairs]) & assignment.row_mask[pairs][..., None]
    pixels = assignment.pixels[pairs][:, :, None, :].expand(-1, num_rows, k, 2)
    return point[real], assignment.topk_weights[pairs][real].detach(), pixels[real].detach()


def candidate_points(assignment: LocalAssignment, sample: int) -> tuple[Tensor, Tensor]:
    """The fine points that are a candidate of some row of the sample, and their coordinates.

    Returns:
        index: (U,) sorted fine point indices (``LocalAssignment.point_index`` values).
        points: (U, 3) their coordinates in the cloud frame.
    """
    pairs = assignment.pair_batch == sample
    point_index, points = assignment.point_index[pairs], assignment.points[pairs]
    chosen, _, _ = _flat_candidates(assignment, sample)
    index = torch.unique(chosen)
    # a point's coordinates from any column that holds it: all its columns hold the same coordinates, so
    # which duplicate the scatter keeps does not matter
    flat_index, flat_points = point_index.reshape(-1), points.reshape(-1, 3)
    column = torch.zeros(int(flat_index.max()) + 1 if flat_index.numel() else 1, dtype=torch.long)
    column[flat_index] = torch.arange(len(flat_index))
    return index, flat_points[column[index]]


def candidate_rows(assignment: LocalAssignment, sample: int) -> dict[int, int]:
    """Per fine point of the sample, how many distinct pixels have it among their top-k candidates."""
    chosen, _, pixels = _flat_candidates(assignment, sample)
    pairs = torch.unique(torch.cat([chosen[:, None].to(pixels), pixels], dim=1), dim=0)
    points, counts = torch.unique(pairs[:, 0].long(), return_counts=True)
    return dict(zip(points.tolist(), counts.tolist(), strict=True))


def point_column(assignment: LocalAssignment, sample: int, point: int) -> tuple[np.ndarray, np.ndarray]:
    """The point's column of E over the image: every row of the sample's patch pairs that has fine point
    ``point`` among its top-k candidates, with the point's weight there.

    A pixel seen in several patch pairs (its image patch paired with several nodes whose point patches
    share the point) keeps its largest weight: each patch pair's rows are a distribution of their own, and
    summing them would exceed 1.

    Returns:
        pixels: (R, 2) distinct pixels (x, y), original resolution.
        weights: (R,) the point's weight in each.
    """
    chosen, weights, pixels = _flat_candidates(assignment, sample)
    hit = chosen == point
    pixels, weights = pixels[hit].double().cpu().numpy(), weights[hit].double().cpu().numpy()
    if not len(pixels):
        return pixels.reshape(0, 2), weights
    unique, inverse = np.unique(pixels, axis=0, return_inverse=True)
    best = np.zeros(len(unique))
    np.maximum.at(best, inverse.reshape(-1), weights)
    return unique, best


def visible_points(points: Tensor, cloud_to_image: Tensor, intrinsics: Tensor, depth: Tensor,
                   tolerance_m: float = 0.05) -> tuple[Tensor, Tensor]:
    """Which cloud points the query camera sees under the ground truth, and where.

    Args:
        points: (N, 3) cloud-frame points.
        cloud_to_image: (4, 4) GT transform.
        intrinsics: (3, 3), original resolution.
        depth: (H, W) query depth (metres, 0 = invalid), original resolution.
        tolerance_m: a point is visible when its camera depth is within this of the query depth at its
            projection (not hidden behind a nearer surface).

    Returns:
        visible: (N,) bool, in front of the camera, inside the image and on the observed surface.
        pixels: (N, 2) GT projections (x, y).
    """
    camera = apply_transform(points.to(cloud_to_image), cloud_to_image)
    pixels, z = project(camera, intrinsics.to(camera))
    height, width = depth.shape
    inside = (z > 0) & (pixels[:, 0] >= 0) & (pixels[:, 0] <= width - 1) & (pixels[:, 1] >= 0) & (pixels[:, 1] <= height - 1)
    observed = sample_depth(depth, pixels).to(z)
    return inside & (observed > 0) & ((observed - z).abs() < tolerance_m), pixels


def pick_point(counts: dict[int, int], visible: dict[int, bool]) -> int:
    """``auto``: the GT-visible point with the most candidate rows (ties: the smaller index).

    Example:
        >>> pick_point({3: 5, 7: 9, 8: 9}, {3: True, 7: False, 8: True})
        8
    """
    ranked = sorted((-count, point) for point, count in counts.items() if visible.get(point, False))
    if not ranked:
        raise FigureError("no candidate point of the local assignment is visible under the GT pose; pass "
                          "--point-index J")
    return ranked[0][1]


def grid_step(pixels: np.ndarray, default: float = 8.0) -> float:
    """The spacing of a regular pixel grid (the fine feature map's cells, in original pixels): the smallest
    positive gap between distinct x or y coordinates; ``default`` when there is none (a single pixel).

    Example:
        >>> grid_step(np.array([[2.0, 2.0], [6.0, 2.0], [2.0, 10.0]]))
        4.0
    """
    gaps = []
    for axis in range(2):
        values = np.unique(np.round(np.asarray(pixels, dtype=np.float64)[:, axis], 3)) if len(pixels) else np.array([])
        steps = np.diff(values)
        steps = steps[steps > 1e-6]
        if len(steps):
            gaps.append(float(steps.min()))
    return min(gaps) if gaps else default


def confidence_grid(pixels: np.ndarray, weights: np.ndarray, original_size: tuple[int, int], cell: float) -> np.ndarray:
    """The heat map: (ceil(H / cell), ceil(W / cell)) cells of side ``cell`` over the original image, each
    the largest weight of the pixels inside it; NaN where none (drawn transparent).

    Example:
        >>> grid = confidence_grid(np.array([[1.0, 1.0], [5.0, 1.0]]), np.array([0.2, 0.9]), (4, 8), 4.0)
        >>> grid.tolist()
        [[0.2, 0.9]]
    """
    height, width = original_size
    grid = np.full((math.ceil(height / cell), math.ceil(width / cell)), np.nan)
    if len(pixels):
        cols = np.clip((np.asarray(pixels)[:, 0] // cell).astype(int), 0, grid.shape[1] - 1)
        rows = np.clip((np.asarray(pixels)[:, 1] // cell).astype(int), 0, grid.shape[0] - 1)
        filled = np.zeros(grid.shape)
        np.maximum.at(filled, (rows, cols), np.asarray(weights, dtype=np.float64))
        hit = np.zeros(grid.shape, dtype=bool)
        hit[rows, cols] = True
        grid[hit] = filled[hit]
    return grid


def confidence_figure(views: Sequence[ConfidenceView], panel_width: float = 4.5, cmap: str = "inferno") -> Figure:
    """Fig. 1: a query point's confidence over the image, one panel per view (before / after refinement),
    on one colour scale (0 to the largest weight of all panels) so that the panels compare.

    Each panel: the image, the heat map of :func:`confidence_grid` (cells without the point among their
    candidates transparent), a star on the point's GT projection and a cross on the pixel of its largest
    weight.
    """
    if not views:
        raise FigureError("confidence_figure needs at least one view")
    height, width = views[0].original_size
    top = max((float(np.max(v.weights)) for v in views if len(v.weights)), default=1.0) or 1.0
    figure = _new_figure(panel_width * len(views) + 0.8, panel_width * height / width + 0.6)
    axes = figure.subplots(1, len(views), squeeze=False)[0]
    mappable = None
    for ax, view in zip(axes, views, strict=True):
        _show_image(ax, view.image, view.original_size)
        grid = confidence_grid(view.pixels, view.weights, view.original_size, view.cell)
        cells_h, cells_w = grid.shape
        mappable = ax.imshow(np.ma.masked_invalid(grid), cmap=cmap, vmin=0.0, vmax=top, alpha=0.75,
                             extent=(0, cells_w * view.cell, cells_h * view.cell, 0), interpolation="nearest")
        if len(view.weights):
            peak = view.pixels[int(np.argmax(view.weights))]
            ax.plot([peak[0]], [peak[1]], marker="x", color="cyan", markersize=7, markeredgewidth=1.5, linestyle="none")
        if view.gt_pixel is not None:
            ax.plot([view.gt_pixel[0]], [view.gt_pixel[1]], marker="*", color="lime", markeredgecolor="black",
                    markersize=12, linestyle="none")
        ax.set_xlim(0, width)
        ax.set_ylim(height, 0)
        ax.set_axis_off()
        ax.set_title(view.title, fontsize=9)
    figure.colorbar(mappable, ax=list(axes), shrink=0.8, label="weight in E")
    return figure


# ----------------------------------------------------------------------------------------------------------
# Fig. 4: the occlusion curve


@dataclass(frozen=True)
class OcclusionRun:
    """One ``dmm-align eval`` run of the occlusion sweep.

    Attributes:
        label: the line it belongs to (the preset).
        ratio: its ``data.occlusion_ratio``.
        ir: overall IR in [0, 1] (None: not reported).
        rr: overall RR in [0, 1] (None: not reported).
        folder: the run folder.
    """

    label: str
    ratio: float
    ir: float | None
    rr: float | None
    folder: Path


def _run_folders(paths: Iterable[Path]) -> list[Path]:
    """The run folders under each path: the path itself when it holds metrics.json, else every folder
    below it that does (a Hydra multirun folder, a sweep)."""
    folders: list[Path] = []
    for path in paths:
        if not path.exists():
            raise FigureError(f"{path}: no such run folder")
        if (path / "metrics.json").is_file():
            folders.append(path)
            continue
        found = sorted(p.parent for p in path.rglob("metrics.json"))
        if not found:
            raise FigureError(f"{path}: no metrics.json in it or below it (not a finished `dmm-align eval` run)")
        folders.extend(found)
    return list(dict.fromkeys(folders))


def _checkpoint_label(ckpt: str, cache: dict[str, str]) -> str:
    """The preset stored in a checkpoint (``model.name`` of its config), else its run folder's name
    (``runs/X/checkpoints/last.ckpt`` -> X): an eval of a checkpoint rebuilds the model from the checkpoint,
    so the run's own ``model.name`` is the command line's default, not the evaluated preset."""
    if ckpt not in cache:
        from dmm_align.checkpoints import CONFIG_KEY, CheckpointError, read_checkpoint

        label = None
        try:
            model = (read_checkpoint(Path(ckpt)).get(CONFIG_KEY) or {}).get("model")
            label = model.get("name") if isinstance(model, dict) else None
        except (CheckpointError, OSError):  # a moved or unreadable checkpoint: its path still names the line
            label = None
        path = Path(ckpt)
        fallback = path.parent.parent.name if path.parent.name == "checkpoints" else path.stem
        cache[ckpt] = str(label or fallback)
    return cache[ckpt]


def collect_occlusion_runs(paths: Sequence[str | Path], rename: dict[str, str] | None = None,
                           checkpoint_label: Callable[[str, dict[str, str]], str] = _checkpoint_label) -> list[OcclusionRun]:
    """Reads the runs of an occlusion sweep: per run folder, ``config.yaml`` (``data.occlusion_ratio``, the
    label) and ``metrics.json`` (``overall.IR`` / ``overall.RR``, via
    :func:`~dmm_align.metrics.report.read_metrics_json`).

    The label is ``model.name`` for a preset's eval, the checkpoint's stored preset for an eval with
    ``ckpt_path`` (:func:`_checkpoint_label`); ``rename`` maps labels to the legend's names. Runs on several
    datasets (``data.name``) get the dataset in their label.

    Raises:
        FigureError: naming the folder or file: none found, a config without ``data.occlusion_ratio``, an
            unreadable metrics.json.
    """
    import yaml

    from dmm_align.metrics.report import read_metrics_json

    rows: list[tuple[str, str | None, float, dict[str, Any], Path]] = []
    cache: dict[str, str] = {}
    for folder in _run_folders([Path(p) for p in paths]):
        config_path = folder / "config.yaml"
        if not config_path.is_file():
            raise FigureError(f"{folder}: no config.yaml beside metrics.json (its occlusion ratio is unknown)")
        config = yaml.safe_load(config_path.read_text(encoding="utf-8")) or {}
        data = config.get("data") or {}
        if "occlusion_ratio" not in data:
            raise FigureError(f"{config_path}: no data.occlusion_ratio (written before the option existed?)")
        try:
            metrics = read_metrics_json(folder / "metrics.json")
        except (OSError, ValueError) as error:
            raise FigureError(f"{folder / 'metrics.json'}: unreadable: {error}") from None
        ckpt = config.get("ckpt_path")
        label = checkpoint_label(str(ckpt), cache) if ckpt else str((config.get("model") or {}).get("name", "model"))
        rows.append((label, data.get("name"), float(data["occlusion_ratio"]), metrics["overall"], folder))
    several = len({dataset for _, dataset, _, _, _ in rows}) > 1
    rename = rename or {}
    runs = []
    for label, dataset, ratio, overall, folder in rows:
        name = rename.get(label, label)
        runs.append(OcclusionRun(f"{name} ({dataset})" if several else name, ratio, overall.get("IR"), overall.get("RR"), folder))
    return runs


def _curve(runs: Sequence[OcclusionRun], metric: str) -> tuple[np.ndarray, np.ndarray]:
    """(ratios, mean value in percent) of one line: runs of the same ratio (seeds) averaged, NaN where the
    metric is missing (a gap in the line)."""
    by_ratio: dict[float, list[float]] = {}
    for run in runs:
        value = getattr(run, metric)
        by_ratio.setdefault(run.ratio, []).append(math.nan if value is None else 100.0 * float(value))
    ratios = np.array(sorted(by_ratio))
    return ratios, np.array([float(np.mean(by_ratio[r])) for r in ratios])


def occlusion_figure(runs: Sequence[OcclusionRun], width: float = 8.0, height: float = 3.2) -> Figure:
    """Fig. 4: IR and RR (two panels, percent) against the occlusion ratio, one line per label, in the
    order of first appearance; runs with the same label and ratio (several seeds) are averaged."""
    if not runs:
        raise FigureError("occlusion_figure needs at least one run")
    figure = _new_figure(width, height)
    axes = figure.subplots(1, 2, squeeze=False)[0]
    labels = list(dict.fromkeys(run.label for run in runs))
    for ax, metric, name in zip(axes, ("ir", "rr"), ("IR (%)", "RR (%)"), strict=True):
        for label in labels:
            ratios, values = _curve([r for r in runs if r.label == label], metric)
            ax.plot(ratios, values, marker="o", label=label)
        ax.set_xlabel("occlusion ratio")
        ax.set_ylabel(name)
        ax.grid(True, alpha=0.3)
    ratios = sorted({run.ratio for run in runs})
    for ax in axes:
        ax.set_xticks(ratios)
    axes[1].legend(fontsize=8)
    return figure
