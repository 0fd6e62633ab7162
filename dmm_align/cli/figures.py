"""``dmm-align figure``: the paper's figures, one command each (PNG and PDF).

- ``correspondences`` (Fig. 3): one or two checkpoints' correspondences on the same test pair, green within
  the IR threshold (5 cm), red beyond;
- ``confidence`` (Fig. 1): one query 3D point's column of the matching matrix over the image, before and
  after refinement;
- ``occlusion`` (Fig. 4): IR and RR against the occlusion ratio, from ``dmm-align eval`` run folders.

The drawing is :mod:`dmm_align.figures`; this module loads checkpoints, builds their stored data and runs
one pair through the model as ``dmm-align eval`` does.
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from omegaconf import DictConfig

    from dmm_align.metrics.registration import Thresholds
    from dmm_align.models.module import RegistrationModule
    from dmm_align.types import PairBatch, StepOutput

__all__ = ["add_parser", "run_confidence", "run_correspondences", "run_occlusion"]

EXIT_BAD_INPUT = 2

_DESCRIPTION = """\
The paper's figures, one command each; each writes OUT.png and OUT.pdf.

  correspondences  Fig. 3: correspondences over the image, green / red by 3D error, two checkpoints side by side
  confidence       Fig. 1: a query 3D point's confidence over the image, before / after refinement
  occlusion        Fig. 4: IR and RR against the occlusion ratio, from `dmm-align eval` run folders

  dmm-align figure correspondences --ckpt A.ckpt --ckpt B.ckpt --index 3 --out fig3
  dmm-align figure confidence --ckpt B.ckpt --pair room_005/seq-01/f000000-q000015 --out fig1
  dmm-align figure occlusion occl/A occl/B --out fig4

`dmm-align figure <figure> --help` explains each.
"""

_PAIR_HELP = """\
The pair: a checkpoint's stored config (its `data` section) builds the data it was trained on, as
`dmm-align eval ckpt_path=...` would with that data; the pair is one of its --split pairs, named by --pair
PAIR_ID or by --index N (its position in the split, after data.max_pairs; default 0). --set data.KEY=VALUE
changes the stored data config first (repeatable), e.g. --set data.root=DIR for data prepared elsewhere,
--set data.max_pairs.test=null for every test pair, --set data.occlusion_ratio=0.4 for an occluded cloud.
The model runs as in evaluation: the protocol's RANSAC iterations (test_ransac_iterations of the stored
config), the thresholds of its metrics callback (2D3D-MATR's: IR within 5 cm, RR at RMSE < 10 cm).
"""

_CORRESPONDENCES = f"""\
Fig. 3: each checkpoint's final correspondences (the last loop round, after the hinge: those the evaluated
pose is solved from) on the same pair, one panel per checkpoint, side by side. Top: the query image; below:
the scene cloud rendered from the ground-truth view; one line per correspondence from its pixel to its 3D
point's place in the render, green when its 3D error (dmm_align.metrics.registration.correspondence_residuals:
|T_gt p - backproject(q, depth(q))|) is below the protocol's IR threshold (5 cm), red beyond it or where the
pixel has no valid depth. Titles: preset, IR (inliers / correspondences), whether PnP-RANSAC registered the
pair (RMSE < 10 cm). With several checkpoints the pair is chosen in the first one's data and looked up by
its id in the others'.

{_PAIR_HELP}
  dmm-align figure correspondences --ckpt runs/matr/checkpoints/last.ckpt \\
      --ckpt runs/dmm/checkpoints/last.ckpt --index 3 --out figures/fig3
"""

_CONFIDENCE = f"""\
Fig. 1: one query 3D point's column of the matching matrix E over the image: every pixel of the local
assignment (the fine stage's candidate patch pairs) that has the point among its top-k candidates, shaded
by the point's weight there (a pixel in several patch pairs: its largest weight), on one colour scale for
all panels. Left: round 0 (the fine stage's assignment, before refinement); right, for a model with
refinement rounds (model.loop.iterations > 0): the final round's. A star marks the point's ground-truth
projection, a cross the pixel of its largest weight.

The point: --point-index J, a fine point index of the pair (the local assignment's point_index values),
or `auto` (default): of the points the GT camera sees (in front, inside the image, within 5 cm of the
query depth), the one with the most candidate pixels in round 0. The command prints the point it drew.

{_PAIR_HELP}
  dmm-align figure confidence --ckpt runs/dmm/checkpoints/last.ckpt --index 3 --out figures/fig1
"""

_OCCLUSION = """\
Fig. 4: IR and RR (two panels, percent) against the occlusion ratio, one line per preset, from the run
folders of `dmm-align eval` runs. Each RUN_DIR is a run folder (with metrics.json) or a folder above run
folders (a multirun's sweep folder): its config.yaml gives data.occlusion_ratio and the line's label,
its metrics.json overall.IR and overall.RR. Runs of the same preset and ratio (seeds) are averaged.

The runs: data.occlusion_ratio removes that share of each cloud in balls of data.occlusion_ball_radius
(15 cm) around random cloud points (seeded per pair), before the point cap; 0 is off. An eval of a
checkpoint rebuilds the model from the checkpoint but the data from the command line (data=..., not the
checkpoint's stored data), so name the dataset the checkpoint was trained for:

  dmm-align eval -m ckpt_path=runs/dmm/checkpoints/last.ckpt data=redkitchen \\
      data.occlusion_ratio=0,0.2,0.4,0.6 hydra.sweep.dir=occl/dmm
  dmm-align eval -m ckpt_path=runs/matr/checkpoints/last.ckpt data=redkitchen \\
      data.occlusion_ratio=0,0.2,0.4,0.6 hydra.sweep.dir=occl/matr
  dmm-align figure occlusion occl/dmm occl/matr --out figures/fig4

Labels: model.name of the run's config for a preset's eval (model=...); for an eval with ckpt_path, the
preset stored in the checkpoint (else its run folder's name: runs/X/checkpoints/last.ckpt -> X), since
the run's own model.name is then the command line's default. --label OLD=NEW renames a line.
"""


def add_parser(subparsers: Any) -> argparse.ArgumentParser:
    """Registers ``figure`` and its three figures on the ``dmm-align`` subcommand parsers."""
    parser = subparsers.add_parser(
        "figure", help="the paper's figures (correspondences, confidence map, occlusion curve)",
        description=_DESCRIPTION, formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    kinds = parser.add_subparsers(dest="figure", metavar="<figure>", required=True)
    raw = argparse.RawDescriptionHelpFormatter

    corr = kinds.add_parser("correspondences", help="Fig. 3: correspondences, green / red by 3D error",
                            description=_CORRESPONDENCES, formatter_class=raw)
    corr.add_argument("--ckpt", type=Path, action="append", required=True, metavar="CKPT",
                      help="a trained checkpoint; twice for two panels side by side")
    corr.add_argument("--label", action="append", metavar="NAME",
                      help="a panel's title name, in --ckpt order (default: the checkpoint's preset)")
    corr.add_argument("--max-lines", type=int, default=400, metavar="N",
                      help="draw at most N correspondences per panel (a seeded subset; counts are over all; 0: all)")
    _add_pair_arguments(corr)
    corr.set_defaults(func=run_correspondences)

    conf = kinds.add_parser("confidence", help="Fig. 1: a query point's confidence map, before / after refinement",
                            description=_CONFIDENCE, formatter_class=raw)
    conf.add_argument("--ckpt", type=Path, required=True, metavar="CKPT", help="a trained checkpoint with a fine stage")
    conf.add_argument("--point-index", default="auto", metavar="J|auto",
                      help="the query point: a fine point index of the pair, or auto (default)")
    _add_pair_arguments(conf)
    conf.set_defaults(func=run_confidence)

    occl = kinds.add_parser("occlusion", help="Fig. 4: IR and RR against the occlusion ratio",
                            description=_OCCLUSION, formatter_class=raw)
    occl.add_argument("run_dirs", nargs="+", type=Path, metavar="RUN_DIR", help="eval run folders, or folders above them")
    occl.add_argument("--label", action="append", default=[], metavar="OLD=NEW", help="rename a line (repeatable)")
    occl.add_argument("--out", type=Path, required=True, metavar="OUT", help="writes OUT.png and OUT.pdf")
    occl.set_defaults(func=run_occlusion)
    return parser


def _add_pair_arguments(parser: argparse.ArgumentParser) -> None:
    which = parser.add_mutually_exclusive_group()
    which.add_argument("--pair", metavar="PAIR_ID", help="the pair's id (as pairs.jsonl names it)")
    which.add_argument("--index", type=int, metavar="N", help="the pair's position in the split (default 0)")
    parser.add_argument("--split", choices=("test", "val"), default="test", help="the split (default test)")
    parser.add_argument("--set", action="append", default=[], dest="sets", metavar="data.KEY=VALUE",
                        help="change the stored data config (repeatable)")
    parser.add_argument("--out", type=Path, required=True, metavar="OUT", help="writes OUT.png and OUT.pdf")


def _fail(figure: str, message: str) -> int:
    print(f"dmm-align figure {figure}: {message}", file=sys.stderr)
    return EXIT_BAD_INPUT


def _wrote(paths: list[Path]) -> None:
    print("wrote " + ", ".join(str(p) for p in paths))


# ----------------------------------------------------------------------------------------------------------
# a checkpoint on one pair


@dataclass(frozen=True)
class PairResult:
    """One checkpoint's evaluation-mode step on one pair (a batch of one).

    Attributes:
        model: the model, in eval mode.
        batch: the pair.
        output: the step's typed outputs (rounds, pose).
        thresholds: the run's protocol thresholds.
        max_depth: query depths beyond this are invalid (metres).
    """

    model: RegistrationModule
    batch: PairBatch
    output: StepOutput
    thresholds: Thresholds
    max_depth: float


def _load_model(path: Path) -> RegistrationModule:
    from dmm_align.checkpoints import CheckpointError
    from dmm_align.figures import FigureError
    from dmm_align.tasks import load_model_from_checkpoint

    if not path.is_file():
        raise FigureError(f"{path}: no such checkpoint")
    try:
        return load_model_from_checkpoint(path).eval()
    except CheckpointError as error:
        raise FigureError(str(error)) from None


def _data_config(model: RegistrationModule, sets: list[str], ckpt: Path) -> DictConfig:
    """The checkpoint's stored data config with the ``--set data.KEY=VALUE`` changes; a key it lacks is an
    error naming it (a typo would otherwise draw the unchanged data)."""
    from omegaconf import OmegaConf

    from dmm_align.figures import FigureError

    config = OmegaConf.create(model.run_config or {})
    if "data" not in config:
        raise FigureError(f"{ckpt}: the stored config has no data section: no pairs to draw")
    missing = object()
    for item in sets:
        key, sep, value = item.partition("=")
        if not sep or not key.startswith("data."):
            raise FigureError(f"--set {item!r}: expected data.KEY=VALUE")
        if OmegaConf.select(config, key, default=missing) is missing:
            keys = ", ".join(sorted(config.data.keys()))
            raise FigureError(f"--set {key}: {ckpt}'s stored data config has no key {key[5:]!r} (its keys: {keys})")
        OmegaConf.update(config, key, OmegaConf.from_dotlist([f"value={value}"]).value, merge=False)
    return config.data


class _Datasets:
    """The datasets of the checkpoints' data configs, built once per distinct config."""

    def __init__(self) -> None:
        self._built: dict[str, Any] = {}

    def dataset(self, data: DictConfig, split: str) -> Any:
        from hydra.utils import instantiate
        from omegaconf import OmegaConf

        key = OmegaConf.to_yaml(data) + split
        if key not in self._built:
            datamodule = instantiate(data, _convert_="partial")
            datamodule.setup("test")
            self._built[key] = datamodule.dataset(split)
        return self._built[key]


def _pair_position(dataset: Any, pair: str | None, index: int | None, where: str) -> int:
    """The position of the pair in the dataset's records; errors list a few valid ids."""
    from dmm_align.figures import FigureError

    ids = [record.pair_id for record in dataset.records]
    if pair is None:
        index = 0 if index is None else index
        if not 0 <= index < len(ids):
            raise FigureError(f"--index {index}: {where} has {len(ids)} pairs (0 .. {len(ids) - 1})")
        return index
    if pair not in ids:
        shown = ", ".join(ids[:5]) + (", ..." if len(ids) > 5 else "")
        raise FigureError(f"--pair {pair}: no such pair in {where} ({len(ids)} pairs: {shown})")
    return ids.index(pair)


def _thresholds(run_config: dict[str, Any]) -> tuple[Thresholds, float]:
    """The run's protocol thresholds and max depth, as its metrics callback had them (2D3D-MATR's when the
    stored config names none)."""
    from dmm_align.metrics.registration import THRESHOLD_PRESETS, get_thresholds

    metrics = ((run_config.get("callbacks") or {}).get("metrics")) or {}
    protocol = run_config.get("protocol") or {}
    thresholds = get_thresholds(metrics["thresholds"]) if metrics.get("thresholds") else THRESHOLD_PRESETS["matr"]
    max_depth = float(metrics.get("max_depth", protocol.get("max_depth_m", 6.0)))
    return thresholds, max_depth


def _run_pair(model: RegistrationModule, batch: PairBatch) -> PairResult:
    """The evaluation step on one pair, with the protocol's RANSAC iterations (as ``dmm-align eval``)."""
    import numpy as np
    import torch

    from dmm_align.figures import FigureError

    if not batch.has_ground_truth:
        raise FigureError(f"pair {batch.pair_id[0]} has no ground truth (query depth, pose): nothing to colour by")
    run_config = model.run_config or {}
    iterations = run_config.get("test_ransac_iterations")
    with_iterations = getattr(model.pose_solver, "with_iterations", None)
    if iterations is not None and with_iterations is not None:
        model.pose_solver = with_iterations(int(iterations))
    seed = int(run_config.get("seed", 0) or 0)
    torch.manual_seed(seed)
    np.random.seed(seed)
    with torch.no_grad():
        output = model.model_step(batch, "test")
    thresholds, max_depth = _thresholds(run_config)
    return PairResult(model, batch, output, thresholds, max_depth)


def _check_fine_stage(model: RegistrationModule, ckpt: Path) -> None:
    """A model without a fine stage has no matching matrix (checked before any data is built)."""
    from dmm_align.figures import FigureError
    from dmm_align.models.matching.fine import NoFine

    if isinstance(model.fine, NoFine):
        raise FigureError(f"{ckpt}: preset {model.preset_name!r} has no fine stage (model.fine is NoFine): no "
                          "matching matrix to draw")


def _pairs(ckpts: list[Path], pair: str | None, index: int | None, split: str, sets: list[str],
           needs_fine: bool = False) -> list[PairResult]:
    """Each checkpoint on the same pair: chosen in the first checkpoint's data, found by id in the others'."""
    from dmm_align.data.dataset import collate_pairs

    datasets = _Datasets()
    results = []
    for ckpt in ckpts:
        model = _load_model(ckpt)
        if needs_fine:
            _check_fine_stage(model, ckpt)
        dataset = datasets.dataset(_data_config(model, sets, ckpt), split)
        where = f"{ckpt}'s {split} split"
        position = _pair_position(dataset, pair, index, where)
        pair = dataset.records[position].pair_id  # the others look it up by id
        index = None
        results.append(_run_pair(model, collate_pairs([dataset[position]])))
    return results


# ----------------------------------------------------------------------------------------------------------
# correspondences


def _correspondence_view(result: PairResult, label: str) -> Any:
    """The panel of one checkpoint: final correspondences, their 3D errors and GT projections, the cloud's
    GT render, and a title with IR, count and registration."""
    import torch

    from dmm_align.figures import CorrespondenceView, display_image, inlier_mask
    from dmm_align.geometry.camera import project
    from dmm_align.geometry.se3 import apply_transform
    from dmm_align.metrics.registration import correspondence_residuals, evaluate_pair

    batch, output = result.batch, result.output
    corr = output.correspondences.of_sample(0).detach()
    depth, intrinsics, pose = batch.depth[0], batch.intrinsics[0], batch.cloud_to_image[0]
    errors, _ = correspondence_residuals(corr, depth, intrinsics, pose, result.max_depth)
    estimate = None if output.pose is None or not bool(output.pose.success[0]) else output.pose.transform[0]
    metrics = evaluate_pair(corr, depth, intrinsics, pose, batch.points_of(0), estimate, result.thresholds,
                            max_depth=result.max_depth)
    projections, _ = project(apply_transform(corr.points, pose), intrinsics)
    cloud, z = project(apply_transform(batch.points_of(0), pose), intrinsics)
    height, width = depth.shape
    inside = (z > 0) & (cloud[:, 0] >= 0) & (cloud[:, 0] < width) & (cloud[:, 1] >= 0) & (cloud[:, 1] < height)
    inliers = int(inlier_mask(errors.numpy(), result.thresholds.inlier_m).sum())
    if estimate is None:
        registered = "not registered (RANSAC found no pose)"
    else:
        registered = f"{'registered' if metrics.rr_hit else 'not registered'} (RMSE {100 * metrics.rmse:.1f} cm)"
    title = f"{label}\nIR {100 * metrics.ir:.1f}% ({inliers}/{len(corr)}), {registered}"
    return CorrespondenceView(
        display_image(batch.image[0]), (height, width), corr.pixels.numpy(), errors.numpy(),
        projections.numpy(), cloud[inside].numpy(), z[inside].to(torch.float64).numpy(), title,
    )


def run_correspondences(args: argparse.Namespace) -> int:
    from dmm_align.data.errors import DataError
    from dmm_align.figures import FigureError, correspondence_figure, save_figure

    labels = list(args.label or [])
    if len(labels) > len(args.ckpt):
        return _fail("correspondences", f"{len(labels)} --label for {len(args.ckpt)} --ckpt")
    if args.max_lines < 0:
        return _fail("correspondences", "--max-lines must be >= 0")
    try:
        results = _pairs(args.ckpt, args.pair, args.index, args.split, args.sets)
        labels += [r.model.preset_name for r in results[len(labels):]]
        views = [_correspondence_view(r, label) for r, label in zip(results, labels, strict=True)]
        figure = correspondence_figure(views, results[0].thresholds.inlier_m, args.max_lines or None)
        figure.suptitle(f"{results[0].batch.pair_id[0]} ({args.split})", fontsize=9)
        paths = save_figure(figure, args.out)
    except (FigureError, DataError, OSError) as error:
        return _fail("correspondences", str(error))
    for view in views:
        print(view.title.replace("\n", ": "))
    _wrote(paths)
    return 0


# ----------------------------------------------------------------------------------------------------------
# confidence


def _choose_point(result: PairResult, requested: str) -> tuple[int, Any, int]:
    """The query point (fine index), its cloud-frame coordinates and its candidate pixels in round 0."""
    from dmm_align.figures import FigureError, candidate_points, candidate_rows, pick_point, visible_points

    batch, assignment = result.batch, result.output.rounds[0].assignment
    counts = candidate_rows(assignment, 0)
    index, points = candidate_points(assignment, 0)
    if requested == "auto":
        visible, _ = visible_points(points, batch.cloud_to_image[0], batch.intrinsics[0], batch.depth[0])
        point = pick_point(counts, dict(zip(index.tolist(), visible.tolist(), strict=True)))
    else:
        try:
            point = int(requested)
        except ValueError:
            raise FigureError(f"--point-index {requested!r}: expected a fine point index or auto") from None
        if point not in counts:
            top = sorted(counts, key=lambda p: (-counts[p], p))[:5]
            shown = ", ".join(f"{p} ({counts[p]} pixels)" for p in top)
            raise FigureError(f"--point-index {point}: no candidate of any pixel of pair {batch.pair_id[0]} "
                              f"({len(counts)} candidate points; the most frequent: {shown})")
    return point, points[index.tolist().index(point)], counts[point]


def _confidence_views(result: PairResult, point: int, coords: Any, label: str) -> list[Any]:
    """Round 0 and, with refinement rounds, the final round."""
    import numpy as np

    from dmm_align.figures import ConfidenceView, display_image, grid_step, point_column, visible_points

    batch, rounds = result.batch, result.output.rounds
    height, width = batch.depth.shape[-2:]
    first = rounds[0].assignment
    cell = grid_step(first.pixels[first.pair_batch == 0].reshape(-1, 2).double().numpy())
    visible, gt = visible_points(coords[None], batch.cloud_to_image[0], batch.intrinsics[0], batch.depth[0])
    gt_pixel = gt[0].double().numpy()
    chosen = [rounds[0]] + ([rounds[-1]] if result.model.loop.iterations > 0 else [])
    views = []
    for loop_round in chosen:
        pixels, weights = point_column(loop_round.assignment, 0, point)
        if loop_round.index == 0:
            stage = "round 0, before refinement" if len(chosen) > 1 else "round 0 (no refinement round)"
        else:
            stage = f"round {loop_round.index}, after refinement"
        if len(weights):
            peak = pixels[int(np.argmax(weights))]
            detail = (f"{len(weights)} pixels, peak {weights.max():.2f} at "
                      f"{float(np.linalg.norm(peak - gt_pixel)):.0f} px from GT")
        else:
            detail = "no pixel keeps it among its candidates"
        views.append(ConfidenceView(display_image(batch.image[0]), (int(height), int(width)), pixels, weights, cell,
                                    gt_pixel, f"{label}: {stage}\n{detail}"))
    if not bool(visible[0]):
        print(f"note: point {point} is not visible under the GT pose (its GT projection is marked anyway)")
    return views


def run_confidence(args: argparse.Namespace) -> int:
    from dmm_align.data.errors import DataError
    from dmm_align.figures import FigureError, confidence_figure, save_figure

    try:
        (result,) = _pairs([args.ckpt], args.pair, args.index, args.split, args.sets, needs_fine=True)
        if result.output.rounds[0].assignment is None:  # a fine stage of another kind that returned none
            raise FigureError(f"{args.ckpt}: preset {result.model.preset_name!r} produced no local assignment: "
                              "no matching matrix to draw")
        point, coords, count = _choose_point(result, str(args.point_index))
        views = _confidence_views(result, point, coords, result.model.preset_name)
        figure = confidence_figure(views)
        figure.suptitle(f"{result.batch.pair_id[0]} ({args.split}), point {point}", fontsize=9)
        paths = save_figure(figure, args.out)
    except (FigureError, DataError, OSError) as error:
        return _fail("confidence", str(error))
    print(f"point {point} (candidate of {count} pixels in round 0)")
    for view in views:
        print(view.title.replace("\n", ": "))
    _wrote(paths)
    return 0


# ----------------------------------------------------------------------------------------------------------
# occlusion


def run_occlusion(args: argparse.Namespace) -> int:
    from dmm_align.figures import FigureError, collect_occlusion_runs, occlusion_figure, save_figure

    rename = {}
    for item in args.label:
        old, sep, new = item.partition("=")
        if not sep or not old or not new:
            return _fail("occlusion", f"--label {item!r}: expected OLD=NEW")
        rename[old] = new
    try:
        runs = collect_occlusion_runs(args.run_dirs, rename)
        paths = save_figure(occlusion_figure(runs), args.out)
    except (FigureError, OSError) as error:
        return _fail("occlusion", str(error))
    for label in dict.fromkeys(run.label for run in runs):
        ratios = sorted({run.ratio for run in runs if run.label == label})
        print(f"{label}: occlusion ratios {', '.join(f'{r:g}' for r in ratios)}")
    _wrote(paths)
    return 0
