"""Imports 2D3D-MATR's released pair metadata into a dmm-align pair index.

2D3D-MATR ships its pairs as pickles (``{train,val,test}-full.pkl`` for 7-Scenes, ``{subset}.pkl`` for
RGB-D Scenes v2): a list of dicts with ``scene_name``, ``image_file``, ``depth_file``, ``cloud_file``
(an .npy of (N, 3) points), ``overlap`` and ``cloud_to_image`` (4x4), the paths relative to one data
folder. :func:`index_from_matr_pkl` turns them into ``<out>/index.json`` so that
``dmm-align eval data=7scenes data.root=<out>`` evaluates on exactly the released pairs.

The pickles are read with a restricted unpickler that only rebuilds numpy arrays and plain Python
containers, so a file cannot run code when loaded.
"""

from __future__ import annotations

import os
import pickle
from pathlib import Path
from typing import Any

import numpy as np

from dmm_align.data.errors import DataError
from dmm_align.data.frames import check_rigid
from dmm_align.data.index import PairIndex, PairRecord
from dmm_align.data.sevenscenes import BadFrameLog

__all__ = ["MATR_KEYS", "read_matr_pkl", "index_from_matr_pkl"]

MATR_KEYS = ("scene_name", "image_file", "depth_file", "cloud_file", "overlap", "cloud_to_image")
"""Keys every 2D3D-MATR metadata entry must have."""

_NUMPY_NAMES = {"_reconstruct", "ndarray", "dtype", "scalar", "_frombuffer"}
_SAFE_GLOBALS = {
    ("_codecs", "encode"), ("collections", "OrderedDict"), ("builtins", "set"), ("builtins", "frozenset")
}


class _NumpyUnpickler(pickle.Unpickler):
    """Rebuilds numpy arrays / scalars and builtin containers only."""

    def find_class(self, module: str, name: str) -> Any:
        if module.startswith("numpy.core"):  # pickles written by numpy 1.x
            module = "numpy._core" + module[len("numpy.core") :]
        numpy_ok = module.split(".")[0] == "numpy" and (name in _NUMPY_NAMES or module == "numpy.dtypes")
        if numpy_ok or (module, name) in _SAFE_GLOBALS:
            return super().find_class(module, name)
        raise pickle.UnpicklingError(f"refers to {module}.{name}, which a metadata file has no reason to contain")


def read_matr_pkl(path: Path) -> list[dict[str, Any]]:
    """Loads one metadata pickle and checks that it is a list of dicts.

    Raises:
        DataError: naming the file (and the entry index) when it is missing, unreadable or malformed.
    """
    path = Path(path)
    if not path.is_file():
        raise DataError(path, "metadata file not found")
    try:
        with path.open("rb") as handle:
            entries = _NumpyUnpickler(handle, encoding="latin1").load()
    except (pickle.UnpicklingError, EOFError, ValueError, AttributeError, ImportError, IndexError) as error:
        raise DataError(path, f"cannot read the metadata pickle: {error}") from None
    if not isinstance(entries, (list, tuple)):
        raise DataError(path, f"expected a list of pair dicts, got {type(entries).__name__}")
    for i, entry in enumerate(entries):
        if not isinstance(entry, dict):
            raise DataError(path, f"entry {i}: expected a dict, got {type(entry).__name__}")
    return list(entries)


def _record(
    entry: dict[str, Any], where: str, split: str, i: int, data_root: Path, intrinsics: np.ndarray,
    pose_tolerance: float, check_files: bool,
) -> PairRecord:
    missing = [key for key in MATR_KEYS if key not in entry]
    if missing:
        raise DataError(where, f"entry lacks {', '.join(missing)} (has {', '.join(map(str, entry))})")
    files = {}
    for key in ("image_file", "depth_file", "cloud_file"):
        value = entry[key]
        if not isinstance(value, (str, os.PathLike)) or not str(value):
            raise DataError(where, f"{key} must be a path, got {value!r}")
        files[key] = data_root / value
        if check_files and not files[key].is_file():
            raise DataError(files[key], f"{key} of {where} not found under {data_root}")
    if Path(files["cloud_file"]).suffix != ".npy":
        raise DataError(where, f"cloud_file must be an .npy file, got {entry['cloud_file']!r}")
    try:
        overlap = float(entry["overlap"])
    except (TypeError, ValueError):
        raise DataError(where, f"overlap must be a number, got {entry['overlap']!r}") from None
    if not 0.0 <= overlap <= 1.0:
        raise DataError(where, f"overlap must lie in [0, 1], got {overlap}")
    try:
        transform = np.asarray(entry["cloud_to_image"], dtype=np.float64)
    except (TypeError, ValueError):
        raise DataError(where, "cloud_to_image is not a numeric 4x4 matrix") from None
    transform = check_rigid(transform, f"{where} cloud_to_image", pose_tolerance)
    return PairRecord(
        pair_id=f"{entry['scene_name']}/{split}-{i:06d}",
        scene_name=str(entry["scene_name"]),
        image_file=files["image_file"],
        depth_file=files["depth_file"],
        cloud_file=files["cloud_file"],
        overlap=overlap,
        cloud_to_image=transform,
        intrinsics=intrinsics,
    )


def index_from_matr_pkl(
    pkl_by_split: dict[str, Path],
    data_root: Path,
    out_dir: Path,
    intrinsics: np.ndarray,
    dataset: str,
    pose_tolerance: float = 1e-3,
    check_files: bool = True,
    on_bad_frame: str = "error",
) -> PairIndex:
    """Writes ``out_dir/index.json`` listing 2D3D-MATR's released pairs.

    Image, depth and cloud paths are taken relative to ``data_root``; the index stores the clouds
    relative to ``out_dir`` (with ``..`` where needed), so nothing is copied. Pair ids are
    ``<scene_name>/<split>-<entry index>``. Every entry is checked before anything is written.

    Args:
        pkl_by_split: split name -> metadata pickle.
        data_root: folder the pickles' paths are relative to.
        out_dir: folder of the new index (created).
        intrinsics: (3, 3) camera matrix of every query image.
        dataset: dataset name recorded in the index.
        pose_tolerance: rigidity tolerance of ``cloud_to_image``.
        check_files: require the image, depth and cloud files to exist.
        on_bad_frame: ``error`` raises on the first bad entry; ``skip`` leaves it out and lists it in
            ``PairIndex.skipped``.

    Returns:
        The written index.

    Raises:
        DataError: naming the pickle and the entry index (or the missing file).
    """
    data_root, out_dir = Path(data_root).resolve(), Path(out_dir).resolve()
    intrinsics = np.asarray(intrinsics, dtype=np.float64)
    if intrinsics.shape != (3, 3) or not np.isfinite(intrinsics).all():
        raise DataError(None, f"intrinsics must be a finite 3x3 matrix, got {intrinsics.tolist()}")
    bad_entries = BadFrameLog(on_bad_frame)
    splits: dict[str, list[PairRecord]] = {}
    for split, pkl in pkl_by_split.items():
        pkl = Path(pkl).resolve()
        records = splits.setdefault(split, [])
        for i, entry in enumerate(read_matr_pkl(pkl)):
            try:
                where = f"{pkl} [{i}]"
                records.append(_record(entry, where, split, i, data_root, intrinsics, pose_tolerance, check_files))
            except DataError as error:
                bad_entries.handle(error)
    params = {"source": "2d3d-matr-pkl", "pkl": {split: str(Path(p).resolve()) for split, p in pkl_by_split.items()}}
    skipped = [str(error) for error in bad_entries.skipped]
    index = PairIndex(dataset, data_root, out_dir, params, splits, skipped)
    index.write()
    return index
