"""The datasets of the ``dataset`` axis: one :class:`FrameReader` each, with its defaults."""

from __future__ import annotations

from pathlib import Path

from dmm_align.data.readers import SevenScenesReader
from dmm_align.paths import resolve_path
from dmm_align.registry import AXES

__all__ = ["SyntheticRooms", "RedKitchenSample"]


@AXES["dataset"].register("synthetic")
class SyntheticRooms(SevenScenesReader):
    """The embedded benchmark: procedural rooms rendered into the 7-Scenes layout on first use.

    Args:
        generator: keyword arguments of :class:`dmm_align.data.synthetic.SyntheticConfig`.
        intrinsics: unused fallback (the generator writes ``camera-intrinsics.txt``).
    """

    def __init__(self, generator: dict | None = None, intrinsics: list[list[float]] | None = None) -> None:
        super().__init__(intrinsics)
        self.generator = dict(generator or {})

    def default_raw_root(self, cache_dir: Path, progress: bool = True) -> Path:
        """The generated frames under ``cache_dir``, generated first if missing (``progress``: a bar over frames)."""
        from dmm_align.data.synthetic import SyntheticConfig, ensure_synthetic_benchmark

        return ensure_synthetic_benchmark(SyntheticConfig.from_mapping(self.generator), Path(cache_dir), progress)


@AXES["dataset"].register("redkitchen")
class RedKitchenSample(SevenScenesReader):
    """The shared 600-frame 7-Scenes redkitchen sample (a flat folder of frames).

    Train = pairs within frames 0-399, val = frames 425-599; the 25-frame gap keeps neighbouring frames out
    of both splits.
    """

    def __init__(
        self,
        intrinsics: list[list[float]] | None = None,
        default_root: str = "../shared/data/7scenes-redkitchen",
        train_frames: tuple[int, int] = (0, 399),
        val_frames: tuple[int, int] = (425, 599),
    ) -> None:
        super().__init__(intrinsics)
        self.default_root = default_root
        self.train_frames = tuple(train_frames)
        self.val_frames = tuple(val_frames)

    def default_raw_root(self, cache_dir: Path, progress: bool = True) -> Path | None:
        """The shared sample's folder (nothing is generated: ``cache_dir`` and ``progress`` are unused)."""
        return resolve_path(self.default_root)

    def default_splits(self, root: Path) -> dict[str, list[str]]:
        key = self.find_sequences(root)[0].key
        (t0, t1), (v0, v1) = self.train_frames, self.val_frames
        return {"train": [f"{key}:{t0}-{t1}"], "val": [f"{key}:{v0}-{v1}"]}
