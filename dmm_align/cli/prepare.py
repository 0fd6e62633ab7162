"""``dmm-align prepare``: builds a pair index from raw frames, or imports 2D3D-MATR's released pairs."""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

from dmm_align.data.errors import DataError

if TYPE_CHECKING:
    from dmm_align.data.pairs import PairParams
    from dmm_align.data.readers import FrameReader

__all__ = ["add_parser", "dataset_names", "run_prepare"]

_DESCRIPTION = """\
Build the pair index of a raw RGB-D dataset: fragments of N consecutive frames (fused, voxelized, in the
first frame's camera), each paired with query frames from a window outside it (frustum pre-filter, then
the overlap filter). Writes DIR/index.json (format "dmm-align-pairs", version 1), DIR/clouds/**/*.npy and
DIR/parts/ (finished sequences: a re-run with the same parameters reuses them and writes the same index).
The index is written last and atomically: a failed run leaves no index.

Defaults come from conf/data/<dataset>.yaml (keys reader, pairs, splits, pose_tolerance, on_bad_frame)
where present; options given here override them.

Expected layout of --root per dataset:
  7scenes     <root>/<scene>/seq-XX/frame-NNNNNN.{color.png|color.jpg,depth.png,pose.txt}, optional
              <scene>/TrainSplit.txt and TestSplit.txt (else the official split table); val = last train
              sequence of each scene with >= 2. A flat folder of frame-* files = one sequence, test only.
              Intrinsics: camera-intrinsics.txt in the sequence, scene or root folder, else 585/320/240.
              Depth uint16 mm, 65535 or 0 invalid; poses 4x4 camera-to-world.
  redkitchen  the shared 600-frame 7-Scenes sample, a flat folder (default ../shared/data/7scenes-redkitchen);
              train = frames 0-399, val = 425-599.
  synthetic   the embedded procedural benchmark in the 7-Scenes layout (generated when --root is left out).
  rgbdv2      <root>/imgs/scene_XX/NNNNN-{color,depth}.png and <root>/pc/XX.pose (one "qw qx qy qz tx ty tz"
              line per frame, camera-to-world); intrinsics 570.3/320/240; splits: train scenes 01-08,
              val 09-10, test 11-14; no overlap filter.

--split-file names the sequences of each split, as JSON: {"train": ["chess/seq-01", "scene_02"],
"test": ["redkitchen:0-199"]} (entries scene/seq, or scene for a flat folder / an RGB-D v2 scene, with an
optional inclusive frame range ":first-last"). Without it, the dataset's default splits apply.

--matr-pkl test=metadata/test-full.pkl imports 2D3D-MATR's released pairs instead (a list of dicts with
scene_name, image_file, depth_file, cloud_file (.npy), overlap, cloud_to_image); their paths are taken
relative to --root (default: the folder of the first pickle), intrinsics from
<root>/camera-intrinsics.txt, else the dataset's default. Then `dmm-align eval data=<dataset>
data.root=DIR` evaluates on exactly those pairs.

Bad input (missing or truncated image, depth of the wrong size, NaN or non-rigid pose, a bad .pose line,
an empty fragment) stops with "error: <file>: <problem>" and exit code 2, or with --on-bad-frame skip is
skipped, counted and listed at the end.
"""


def dataset_names() -> list[str]:
    """Names of the registered datasets (imports the modules that register them)."""
    import dmm_align.data.datasets  # noqa: F401  (registration side effects)
    import dmm_align.data.rgbdv2  # noqa: F401
    import dmm_align.data.sevenscenes_official  # noqa: F401
    from dmm_align.registry import AXES

    return AXES["dataset"].names()


def _overlap(text: str) -> float | None:
    if text.lower() in ("none", "null", "off"):
        return None
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number or 'none', got {text!r}") from None
    if not 0.0 <= value <= 1.0:
        raise argparse.ArgumentTypeError(f"must lie in [0, 1], got {value}")
    return value


def _split_path(text: str) -> tuple[str, Path]:
    split, sep, path = text.partition("=")
    if not sep or not split or not path:
        raise argparse.ArgumentTypeError(f"expected SPLIT=PATH (e.g. test=test-full.pkl), got {text!r}")
    return split, Path(path)


def add_parser(subparsers: Any) -> argparse.ArgumentParser:
    """Registers ``prepare`` on the ``dmm-align`` subcommand parsers."""
    parser = subparsers.add_parser(
        "prepare",
        help="build a pair index from raw frames (or import 2D3D-MATR's pairs)",
        description=_DESCRIPTION,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("dataset", choices=dataset_names(), help="dataset (layout of --root, defaults)")
    parser.add_argument("--root", type=Path, metavar="RAW", help="raw dataset folder (see above)")
    parser.add_argument("--out", type=Path, required=True, metavar="DIR", help="output folder of the index")
    add = parser.add_argument
    add("--fragment-frames", type=int, metavar="N", help="frames fused per fragment (default 25)")
    add("--fragment-stride", type=int, metavar="K", help="frames between fragment starts (default N)")
    add("--query-window", type=int, metavar="W", help="frames before / after a fragment searched (default 2N)")
    add("--query-stride", type=int, metavar="S", help="every S-th frame of the window is a candidate (default 5)")
    add("--voxel-size", type=float, metavar="M", help="fragment voxel size, metres (default 0.025)")
    add("--min-overlap", type=_overlap, default=argparse.SUPPRESS, metavar="R",
        help="drop pairs below this overlap, or 'none' (default 0.5; none for rgbdv2)")
    add("--split-file", type=Path, metavar="JSON", help="split specification (see above)")
    add("--on-bad-frame", choices=("error", "skip"), help="stop on a bad frame (default) or skip and count it")
    add("--pose-tolerance", type=float, metavar="TOL", help="rigidity tolerance of poses (default 1e-3)")
    add("--matr-pkl", type=_split_path, nargs="+", metavar="SPLIT=PATH", help="import 2D3D-MATR metadata instead")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    parser.set_defaults(func=run_prepare)
    return parser


def _dataset_config(dataset: str) -> dict[str, Any]:
    """The keys of ``conf/data/<dataset>.yaml`` that ``prepare`` uses ({} when there is no such file)."""
    from omegaconf import OmegaConf
    from omegaconf.errors import OmegaConfBaseException

    from dmm_align.paths import CONF_DIR

    path = CONF_DIR / "data" / f"{dataset}.yaml"
    if not path.is_file():
        return {}
    try:
        # Wrapped as in the composed config, so that ``${data.x}`` interpolations resolve.
        config = OmegaConf.create({"data": OmegaConf.load(path)})
    except (OmegaConfBaseException, OSError, ValueError) as error:
        raise DataError(path, f"cannot read the data config: {error}") from None
    wanted = {}
    for key in ("reader", "pairs", "splits", "pose_tolerance", "on_bad_frame"):
        if key not in config.data:
            continue
        try:
            wanted[key] = OmegaConf.to_container(config.data[key], resolve=True) if OmegaConf.is_config(
                config.data[key]
            ) else config.data[key]
        except OmegaConfBaseException as error:
            raise DataError(path, f"data.{key}: {error}") from None
    return wanted


def _build_reader(dataset: str, config: dict[str, Any]) -> FrameReader:
    from dmm_align.data.readers import FrameReader
    from dmm_align.registry import AXES

    spec = config.get("reader")
    if isinstance(spec, dict) and "_target_" in spec:
        from hydra.utils import instantiate

        reader = instantiate(spec)
    else:
        reader = AXES["dataset"].get(dataset)(**(spec or {}))
    if not isinstance(reader, FrameReader):
        built = type(reader).__name__
        raise DataError(None, f"data.reader of dataset {dataset!r} builds a {built}, not a FrameReader")
    return reader


def _read_split_file(path: Path) -> dict[str, list[str]]:
    if not path.is_file():
        raise DataError(path, "split file not found")
    try:
        spec = json.loads(path.read_text())
    except json.JSONDecodeError as error:
        raise DataError(path, f"not valid JSON: {error}") from None
    if not isinstance(spec, dict) or not all(
        isinstance(entries, list) and all(isinstance(e, str) for e in entries) for entries in spec.values()
    ):
        raise DataError(path, 'expected {"split": ["scene/seq[:first-last]", ...], ...}')
    return spec


def _pair_params(args: argparse.Namespace, config: dict[str, Any], reader: FrameReader) -> PairParams:
    from dmm_align.data.pairs import PairParams

    fields = dict(config.get("pairs") or {})
    if "min_overlap" not in fields and hasattr(reader, "default_min_overlap"):
        fields["min_overlap"] = reader.default_min_overlap
    options = {
        "fragment_frames": args.fragment_frames,
        "fragment_stride": args.fragment_stride,
        "query_window": args.query_window,
        "query_stride": args.query_stride,
        "voxel_size": args.voxel_size,
    }
    fields.update({key: value for key, value in options.items() if value is not None})
    if "min_overlap" in args:
        fields["min_overlap"] = args.min_overlap
    try:
        return PairParams(**fields)
    except TypeError as error:
        raise DataError(None, f"data.pairs: {error}") from None


def _import_matr(args: argparse.Namespace, reader: FrameReader, pose_tolerance: float, on_bad_frame: str) -> str:
    import numpy as np

    from dmm_align.data.frames import read_intrinsics
    from dmm_align.data.matr_pkl import index_from_matr_pkl

    pkl_by_split = dict(args.matr_pkl)
    if len(pkl_by_split) != len(args.matr_pkl):
        raise DataError(None, "--matr-pkl names a split twice")
    data_root = args.root if args.root is not None else next(iter(pkl_by_split.values())).resolve().parent
    intrinsics_file = Path(data_root) / "camera-intrinsics.txt"  # as for raw frames: the file beats the default
    intrinsics = reader.default_intrinsics
    if intrinsics_file.is_file() or intrinsics is None:
        intrinsics = read_intrinsics(intrinsics_file)
    started = time.perf_counter()
    index = index_from_matr_pkl(
        pkl_by_split, data_root, args.out, np.asarray(intrinsics), args.dataset, pose_tolerance,
        on_bad_frame=on_bad_frame,
    )
    counts = ", ".join(f"{split}: {len(records)}" for split, records in index.splits.items())
    total = sum(len(records) for records in index.splits.values())
    seconds = time.perf_counter() - started
    text = f"imported {total} pairs ({counts}) from 2D3D-MATR metadata in {seconds:.1f} s -> {index.path}"
    return _with_skipped(text, index.skipped)


def _with_skipped(text: str, skipped: list[str], dropped: list[str] | None = None) -> str:
    if skipped:
        listed = "\n".join(f"  {message}" for message in skipped)
        text += f"\nskipped {len(skipped)} bad frame(s), fragment(s) or entries:\n{listed}"
    if dropped:
        listed = "\n".join(f"  {message}" for message in dropped)
        text += f"\ndropped {len(dropped)} fragment(s) holding them, with the pairs they would have made:\n{listed}"
    return text


def _prepare(args: argparse.Namespace) -> str:
    from dmm_align.data.prepare import prepare_pairs
    from dmm_align.paths import resolve_path

    config = _dataset_config(args.dataset)
    reader = _build_reader(args.dataset, config)
    pose_tolerance = args.pose_tolerance
    if pose_tolerance is None:
        pose_tolerance = float(config.get("pose_tolerance", 1e-3))
    on_bad_frame = args.on_bad_frame or str(config.get("on_bad_frame", "error"))
    if args.matr_pkl:
        return _import_matr(args, reader, pose_tolerance, on_bad_frame)
    root = args.root
    if root is None:
        default = getattr(reader, "default_raw_root", None)
        root = default(resolve_path(".cache")) if default is not None else None
        if root is None:
            raise DataError(None, f"--root is required for dataset {args.dataset!r} (or give --matr-pkl)")
    splits = _read_split_file(args.split_file) if args.split_file is not None else config.get("splits")
    report = prepare_pairs(
        args.dataset, reader, Path(root), args.out, _pair_params(args, config, reader), splits,
        pose_tolerance, on_bad_frame, progress=not args.no_progress,
    )
    return _with_skipped(f"prepared {args.dataset}: {report.summary()}", report.skipped, report.dropped)


def run_prepare(args: argparse.Namespace) -> int:
    """Runs ``prepare``; prints the summary. Returns 0, or 2 with ``error: <file>: <problem>`` on bad data."""
    try:
        print(_prepare(args))
    except DataError as error:
        print(f"error: {str(error).replace(chr(10), ' ')}", file=sys.stderr)
        return 2
    return 0
