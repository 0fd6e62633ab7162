"""``prepare``: builds a pair index from raw RGB-D sequences with the shared pair construction.

Re-running is incremental: each (sequence, frame range) is written to ``parts/`` when done, with a
fingerprint of its input files (size and modification time of every colour and depth image, and the poses),
and a later run with the same parameters reuses it while the fingerprint holds, so a killed ``prepare``
resumes where it stopped and a frame repaired or damaged since is read again.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import re
import time
from dataclasses import asdict, dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree
from tqdm.auto import tqdm

from dmm_align.data.errors import DataError
from dmm_align.data.frames import Frame, check_depth_matches, read_depth, read_gray
from dmm_align.data.index import PairIndex, PairRecord, write_json_atomic
from dmm_align.data.pairs import (
    PairParams,
    frustum_share,
    fragment_starts,
    fuse_fragment,
    measure_overlap,
    query_candidates,
)
from dmm_align.data.readers import FrameReader
from dmm_align.data.sevenscenes import BadFrameLog, Sequence

__all__ = ["SplitUnit", "PrepareReport", "resolve_splits", "prepare_pairs"]

_RANGE = re.compile(r"^(?P<key>[^:]+?)(?::(?P<first>\d+)-(?P<last>\d+))?$")


@dataclass(frozen=True)
class SplitUnit:
    """The frames of one sequence that go to one split.

    Attributes:
        split: split name.
        sequence: the sequence.
        frame_range: inclusive (first, last) frame numbers, None for all frames.
    """

    split: str
    sequence: Sequence
    frame_range: tuple[int, int] | None

    def key(self, params: PairParams) -> str:
        text = json.dumps([self.sequence.key, self.frame_range, params.key()])
        return hashlib.sha1(text.encode()).hexdigest()[:16]


@dataclass(frozen=True)
class PrepareReport:
    """What ``prepare`` did: the index, the pair counts, its time and what it skipped."""

    index: PairIndex
    seconds: float
    reused_units: int
    skipped: list[str]
    dropped: list[str] = dataclasses.field(default_factory=list)

    def summary(self) -> str:
        counts = ", ".join(f"{split}: {len(records)}" for split, records in self.index.splits.items())
        text = f"{sum(len(r) for r in self.index.splits.values())} pairs ({counts}) in {self.seconds:.1f} s -> {self.index.path}"
        if self.reused_units:
            text += f"; reused {self.reused_units} finished sequence part(s)"
        if self.skipped:
            text += f"; skipped {len(self.skipped)} bad frame(s)"
        if self.dropped:
            text += f"; dropped {len(self.dropped)} fragment(s) holding them, with the pairs they would have made"
        return text


def resolve_splits(
    sequences: list[Sequence], spec: dict[str, list[str]] | None, root: Path
) -> list[SplitUnit]:
    """Assigns sequences (or frame ranges of them) to splits.

    Args:
        sequences: the sequences found under the raw root.
        spec: split -> entries ``scene/seq`` or ``scene`` (a flat folder), optionally with an inclusive
            frame range ``:first-last``. None reads ``<root>/splits.json`` when present, and otherwise puts
            every sequence into ``test``.
        root: the raw root.

    Returns:
        The units, in split then sequence order.
    """
    if spec is None:
        split_file = Path(root) / "splits.json"
        if split_file.is_file():
            try:
                spec = json.loads(split_file.read_text())
            except json.JSONDecodeError as error:
                raise DataError(split_file, f"not valid JSON: {error}") from None
        else:
            return [SplitUnit("test", sequence, None) for sequence in sequences]
    by_key = {sequence.key: sequence for sequence in sequences}
    units = []
    for split, entries in spec.items():
        for entry in entries:
            match = _RANGE.match(str(entry))
            key = match.group("key") if match else str(entry)
            if key not in by_key:
                raise DataError(
                    Path(root), f"split {split!r} names sequence {key!r}, which is not there; found: {', '.join(by_key)}"
                )
            frame_range = (int(match.group("first")), int(match.group("last"))) if match.group("first") else None
            units.append(SplitUnit(split, by_key[key], frame_range))
    return units


@lru_cache(maxsize=64)
def _cached_depth(path: Path, depth_scale: float) -> np.ndarray:
    return read_depth(path, depth_scale)


@lru_cache(maxsize=64)
def _image_shape(path: Path) -> tuple[int, int]:
    return read_gray(path).shape[:2]


def _png_size(path: Path) -> tuple[int, int] | None:
    """(H, W) from a PNG header without decoding the image; None when ``path`` is no readable PNG."""
    try:
        with Path(path).open("rb") as handle:
            header = handle.read(24)
    except OSError:
        return None
    if len(header) < 24 or header[:8] != b"\x89PNG\r\n\x1a\n" or header[12:16] != b"IHDR":
        return None
    return int.from_bytes(header[20:24], "big"), int.from_bytes(header[16:20], "big")


@lru_cache(maxsize=4096)
def _frame_size(color_file: Path, depth_file: Path) -> tuple[int, int]:
    """(H, W) of a frame, after checking that its depth image has its colour image's size."""
    image_shape = _png_size(color_file) or _image_shape(color_file)
    depth_shape = _png_size(depth_file) or _image_shape(depth_file)
    if depth_shape != image_shape:
        raise DataError(
            depth_file,
            f"depth is {depth_shape[1]}x{depth_shape[0]} but its image {Path(color_file).name} is "
            f"{image_shape[1]}x{image_shape[0]}",
        )
    return image_shape


def _cloud_path(out_dir: Path, unit: SplitUnit, params: PairParams, first: int) -> Path:
    return out_dir / "clouds" / unit.key(params) / f"fragment-{first:06d}.npy"


def _pairs_of_unit(
    unit: SplitUnit,
    frames: list[Frame],
    intrinsics: np.ndarray,
    params: PairParams,
    out_dir: Path,
    bad_frames: BadFrameLog,
    progress: tqdm,
) -> list[PairRecord]:
    records = []
    by_number = {frame.index: frame for frame in frames}
    numbers = [frame.index for frame in frames]
    for start in fragment_starts(numbers, params):
        progress.update(1)
        wanted = range(start, start + params.fragment_frames)
        missing = [number for number in wanted if number not in by_number]
        if missing:  # a frame of it was skipped as bad: the fragment is dropped, the others keep their frames
            bad_frames.drop(f"{unit.sequence.path}: fragment of frames {start}-{wanted[-1]} dropped "
                            f"(frame(s) {', '.join(map(str, missing))} skipped)")
            continue
        fragment = [by_number[number] for number in wanted]
        try:
            for frame in fragment:
                _frame_size(frame.color_file, frame.depth_file)
            cloud = fuse_fragment(fragment, intrinsics, params)
        except DataError as error:
            bad_frames.handle(error)
            bad_frames.drop(f"{unit.sequence.path}: fragment of frames {start}-{wanted[-1]} dropped ({error.problem})")
            continue
        cloud_file = _cloud_path(out_dir, unit, params, fragment[0].index)
        cloud_file.parent.mkdir(parents=True, exist_ok=True)
        np.save(cloud_file, cloud)
        tree = cKDTree(cloud)
        probe = cloud[:: max(1, len(cloud) // 2000)]
        for number in query_candidates(start, numbers[0], numbers[-1], params):
            if number not in by_number:
                continue
            query = by_number[number]
            cloud_to_image = np.linalg.inv(query.pose) @ fragment[0].pose
            try:
                image_size = _frame_size(query.color_file, query.depth_file)
            except DataError as error:
                bad_frames.handle(error)
                continue
            if frustum_share(probe, cloud_to_image, intrinsics, image_size, params.max_depth) < params.min_frustum_share:
                continue
            try:
                depth = _cached_depth(query.depth_file, params.depth_scale)
                overlap = measure_overlap(depth, intrinsics, tree, cloud_to_image, params)
                if params.min_overlap is not None and overlap < params.min_overlap:
                    continue
                check_depth_matches(depth, query.depth_file, _image_shape(query.color_file), query.color_file)
            except DataError as error:
                bad_frames.handle(error)
                continue
            records.append(
                PairRecord(
                    pair_id=f"{unit.sequence.key}/f{fragment[0].index:06d}-q{query.index:06d}",
                    scene_name=unit.sequence.scene,
                    image_file=query.color_file,
                    depth_file=query.depth_file,
                    cloud_file=cloud_file,
                    overlap=overlap,
                    cloud_to_image=cloud_to_image,
                    intrinsics=intrinsics,
                    depth_scale=params.depth_scale,
                    fragment_frames=(fragment[0].index, fragment[-1].index),
                    query_frame=query.index,
                )
            )
    return records


def inputs_fingerprint(frames: list[Frame]) -> str:
    """A fingerprint of a unit's input files: each frame's number, its images' sizes and modification times,
    and its pose. Reading the files' bytes would cost as much as preparing them again."""
    digest = hashlib.sha1()
    for frame in frames:
        digest.update(str(frame.index).encode())
        for path in (frame.color_file, frame.depth_file):
            stat = Path(path).stat()
            digest.update(f"{path}:{stat.st_size}:{stat.st_mtime_ns}".encode())
        digest.update(np.ascontiguousarray(frame.pose, dtype=np.float64).tobytes())
    return digest.hexdigest()


def prepare_pairs(
    dataset: str,
    reader: FrameReader,
    raw_root: Path,
    out_dir: Path,
    params: PairParams,
    splits: dict[str, list[str]] | None = None,
    pose_tolerance: float = 1e-2,
    on_bad_frame: str = "error",
    progress: bool = True,
) -> PrepareReport:
    """Builds (or completes) the pair index of a raw dataset in ``out_dir``.

    Args:
        dataset: dataset name recorded in the index.
        reader: how the raw dataset is laid out.
        raw_root: raw frames (see :func:`find_sequences`).
        out_dir: output folder (created).
        params: pair construction parameters.
        splits: split specification (see :func:`resolve_splits`).
        pose_tolerance: rigidity tolerance of poses.
        on_bad_frame: ``error`` raises on the first bad frame; ``skip`` counts and reports it.
        progress: show a progress bar.

    Returns:
        The report; the index is written last, atomically, so a failed run never leaves a partial index.

    Raises:
        DataError: on a bad frame (``on_bad_frame=error``), or when no pair passes the pair construction (the
            message says how many fragments and bad frames there were).
    """
    started = time.perf_counter()
    for cache in (_cached_depth, _image_shape, _frame_size):  # files may have changed since the last call
        cache.cache_clear()
    raw_root, out_dir = Path(raw_root).resolve(), Path(out_dir).resolve()
    bad_frames = BadFrameLog(on_bad_frame)
    if splits is None:
        splits = reader.default_splits(raw_root)
    units = resolve_splits(reader.find_sequences(raw_root), splits, raw_root)
    frames_of = {}
    for unit in units:
        frames = reader.list_frames(unit.sequence, pose_tolerance, bad_frames)
        if unit.frame_range is not None:
            first, last = unit.frame_range
            frames = [f for f in frames if first <= f.index <= last]
        frames_of[unit] = frames
    total = sum(len(fragment_starts([f.index for f in frames], params)) for frames in frames_of.values())
    split_records: dict[str, list[PairRecord]] = {unit.split: [] for unit in units}
    reused = 0
    with tqdm(total=total, desc=f"prepare {dataset}", unit="fragment", disable=not progress) as bar:
        for unit in units:
            part_file = out_dir / "parts" / f"{unit.key(params)}.json"
            frame_numbers = [frame.index for frame in frames_of[unit]]
            fingerprint = inputs_fingerprint(frames_of[unit])
            part = json.loads(part_file.read_text()) if part_file.is_file() else None
            if part is not None and part.get("frames") == frame_numbers and part.get("inputs") == fingerprint:
                records = [PairRecord.from_json(e, raw_root, out_dir, str(part_file)) for e in part["records"]]
                for item in part.get("skipped", []):  # replayed: raises again under on_bad_frame=error
                    bad_frames.handle(DataError(item["path"], item["problem"]))
                for message in part.get("dropped", []):
                    bad_frames.drop(message)
                bar.update(len(fragment_starts(frame_numbers, params)))
                reused += 1
            else:
                intrinsics = reader.intrinsics(unit.sequence)
                first_skip, first_drop = len(bad_frames.skipped), len(bad_frames.dropped)
                records = _pairs_of_unit(unit, frames_of[unit], intrinsics, params, out_dir, bad_frames, bar)
                write_json_atomic(
                    part_file,
                    {"unit": unit.sequence.key, "frame_range": unit.frame_range, "frames": frame_numbers,
                     "inputs": fingerprint, "records": [r.to_json(raw_root, out_dir) for r in records],
                     "skipped": [{"path": None if e.path is None else str(e.path), "problem": e.problem}
                                 for e in bad_frames.skipped[first_skip:]],
                     "dropped": bad_frames.dropped[first_drop:]},
                )
            split_records[unit.split].extend(records)
    skipped = list(dict.fromkeys(str(error) for error in bad_frames.skipped))  # a bad query is met once per fragment
    dropped = list(dict.fromkeys(bad_frames.dropped))
    if not any(split_records.values()):
        raise DataError(raw_root, (
            f"no pair passed the pair construction ({total} fragment(s) in {len(units)} sequence part(s), "
            f"{len(skipped)} bad frame(s) skipped, {len(dropped)} fragment(s) dropped, minimum overlap "
            f"{params.min_overlap}); nothing was written "
            "to the index"
        ))
    index = PairIndex(dataset, raw_root, out_dir, {"pairs": asdict(params)}, split_records, skipped, dropped)
    index.write()
    return PrepareReport(index, time.perf_counter() - started, reused, skipped, dropped)
