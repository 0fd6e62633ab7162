"""The pair index: a versioned JSON file listing the pairs of each split.

Layout of a prepared folder::

    <root>/index.json            # this index (format "dmm-align-pairs", version 1)
    <root>/clouds/.../*.npy      # fused fragments, float32 (N, 3), in the first fragment frame's camera
    <root>/parts/*.json          # per-sequence results, reused when ``prepare`` runs again

Each record follows the fields of 2D3D-MATR's released metadata (``scene_name``, ``image_file``,
``depth_file``, ``cloud_file``, ``overlap``, ``cloud_to_image``) plus ``pair_id``, ``intrinsics`` and
the frames it was built from. ``image_file`` / ``depth_file`` are relative to ``raw_root``;
``cloud_file`` is relative to the index folder.
"""

from __future__ import annotations

import json
import os
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from dmm_align.data.errors import DataError

__all__ = ["PairRecord", "PairIndex", "INDEX_FORMAT", "INDEX_VERSION", "write_json_atomic"]

INDEX_FORMAT = "dmm-align-pairs"
INDEX_VERSION = 1
_RECORD_KEYS = ("pair_id", "scene_name", "image_file", "depth_file", "cloud_file", "overlap", "cloud_to_image", "intrinsics")


@dataclass(frozen=True)
class PairRecord:
    """One image / point-cloud pair, paths resolved to absolute when loaded.

    Attributes:
        pair_id: unique id, ``<scene>/<seq>/f<first>-q<query>``.
        scene_name: scene the pair belongs to (the per-scene metrics key).
        image_file, depth_file: query colour and depth images.
        cloud_file: the fragment cloud, an .npy of (N, 3) points.
        overlap: the pair's overlap.
        cloud_to_image: (4, 4) ground-truth cloud-to-camera transform.
        intrinsics: (3, 3) camera matrix of the query image.
        depth_scale: raw depth units per metre.
        fragment_frames: first and last frame numbers of the fragment (-1 when unknown).
        query_frame: frame number of the query (-1 when unknown).
    """

    pair_id: str
    scene_name: str
    image_file: Path
    depth_file: Path
    cloud_file: Path
    overlap: float
    cloud_to_image: np.ndarray
    intrinsics: np.ndarray
    depth_scale: float = 1000.0
    fragment_frames: tuple[int, int] = (-1, -1)
    query_frame: int = -1

    def to_json(self, raw_root: Path, index_root: Path) -> dict[str, Any]:
        return {
            "pair_id": self.pair_id,
            "scene_name": self.scene_name,
            "image_file": os.path.relpath(self.image_file, raw_root),
            "depth_file": os.path.relpath(self.depth_file, raw_root),
            "cloud_file": os.path.relpath(self.cloud_file, index_root),
            "overlap": round(float(self.overlap), 6),
            "cloud_to_image": np.asarray(self.cloud_to_image, dtype=np.float64).round(9).tolist(),
            "intrinsics": np.asarray(self.intrinsics, dtype=np.float64).tolist(),
            "depth_scale": self.depth_scale,
            "fragment_frames": list(self.fragment_frames),
            "query_frame": self.query_frame,
        }

    @staticmethod
    def from_json(entry: dict[str, Any], raw_root: Path, index_root: Path, where: str) -> PairRecord:
        missing = [key for key in _RECORD_KEYS if key not in entry]
        if missing:
            raise DataError(where, f"pair record lacks {', '.join(missing)}")
        return PairRecord(
            pair_id=str(entry["pair_id"]),
            scene_name=str(entry["scene_name"]),
            image_file=raw_root / entry["image_file"],
            depth_file=raw_root / entry["depth_file"],
            cloud_file=index_root / entry["cloud_file"],
            overlap=float(entry["overlap"]),
            cloud_to_image=np.asarray(entry["cloud_to_image"], dtype=np.float64),
            intrinsics=np.asarray(entry["intrinsics"], dtype=np.float64),
            depth_scale=float(entry.get("depth_scale", 1000.0)),
            fragment_frames=tuple(entry.get("fragment_frames", (-1, -1))),
            query_frame=int(entry.get("query_frame", -1)),
        )


def write_json_atomic(path: Path, payload: Any) -> None:
    """Writes JSON to a temporary sibling, then renames it into place: never a half-written file."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    tmp.write_text(json.dumps(payload, indent=1, sort_keys=False))
    os.replace(tmp, path)


@dataclass(frozen=True)
class PairIndex:
    """The pairs of every split of one prepared dataset.

    Attributes:
        dataset: dataset name.
        raw_root: folder the image and depth paths are relative to.
        root: folder of the index (clouds are relative to it).
        params: the pair construction parameters used.
        splits: split name -> records.
        skipped: frames or fragments skipped under ``on_bad_frame=skip``, as messages.
        dropped: fragments dropped because a frame of them was skipped, as messages.
    """

    dataset: str
    raw_root: Path
    root: Path
    params: dict[str, Any]
    splits: dict[str, list[PairRecord]]
    skipped: list[str] = field(default_factory=list)
    dropped: list[str] = field(default_factory=list)

    @property
    def path(self) -> Path:
        return self.root / "index.json"

    def write(self) -> Path:
        payload = {
            "format": INDEX_FORMAT,
            "version": INDEX_VERSION,
            "dataset": self.dataset,
            "raw_root": str(self.raw_root),
            "params": self.params,
            "num_pairs": {split: len(records) for split, records in self.splits.items()},
            "skipped": self.skipped,
            "dropped": self.dropped,
            "splits": {
                split: [r.to_json(self.raw_root, self.root) for r in records] for split, records in self.splits.items()
            },
        }
        write_json_atomic(self.path, payload)
        return self.path

    @staticmethod
    def read(root: Path, raw_root: Path | None = None) -> PairIndex:
        """Reads ``<root>/index.json``; ``raw_root`` overrides the recorded raw folder (a moved dataset)."""
        root = Path(root)
        path = root / "index.json"
        if not path.is_file():
            raise DataError(path, "pair index not found: run `dmm-align prepare` for this folder first")
        try:
            payload = json.loads(path.read_text())
        except json.JSONDecodeError as error:
            raise DataError(path, f"not valid JSON: {error}") from None
        if payload.get("format") != INDEX_FORMAT:
            raise DataError(path, f"not a dmm-align pair index (format {payload.get('format')!r})")
        if payload.get("version") != INDEX_VERSION:
            raise DataError(path, f"index version {payload.get('version')} is not supported (expected {INDEX_VERSION})")
        raw = Path(raw_root) if raw_root is not None else Path(payload["raw_root"])
        splits = {
            split: [PairRecord.from_json(e, raw, root, f"{path} [{split}][{i}]") for i, e in enumerate(entries)]
            for split, entries in payload["splits"].items()
        }
        return PairIndex(
            payload["dataset"], raw, root, payload.get("params", {}), splits, payload.get("skipped", []),
            payload.get("dropped", []),
        )

    def records(self, split: str) -> list[PairRecord]:
        if split not in self.splits:
            raise DataError(self.path, f"no split {split!r}; the index has {', '.join(self.splits) or 'none'}")
        return self.splits[split]
