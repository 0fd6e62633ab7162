"""A pose for a user's own data: :func:`register` (image + point cloud + intrinsics + model -> camera pose).

No query depth and no ground truth are needed. The inputs become network input exactly as the model's
training data did, read from the checkpoint's stored config (``model.run_config["data"]``):

- image: read and normalized by the data pipeline's own code (:class:`dmm_align.data.dataset.PairDataset`:
  grayscale or RGB read, area resize to ``data.image_height`` x ``data.image_width``, [0, 1], mean
  removed). An array is written to a lossless temporary PNG first, so it takes the same reader as a file.
- cloud: the training clouds are fused fragments voxel-downsampled with open3d at ``data.pairs.voxel_size``
  (2.5 cm, the pair construction's grid), then a random subset of at most ``data.point_cap`` points
  (:func:`dmm_align.data.transforms.cap_points`). A cloud is downsampled the same way, unless it is already
  at that resolution: when open3d's downsampling would keep at least ``ALREADY_VOXELIZED_KEEP`` (60 %) of
  its points, it is used as given. The 23 prepared redkitchen fragments keep 70-98 % (so a prepared pair's
  cloud reaches the network unchanged, as in evaluation); the same 25 frames fused at 2 cm keep 48 %, at
  1.5 cm 29 %, at 5 mm 4 % (``data.pairs.fusion_pixel_stride`` 2). ``scale.voxel_size`` (5 cm at
  ``scale=cpu``) is not a preprocessing step: it is the point backbone's level-0 voxel, which sets its
  kernel radii and coarser grids; the backbone takes the cloud as given (``voxelize_input: false``).
- batch: :func:`dmm_align.data.dataset.collate_pairs`, then :meth:`PairBatch.without_ground_truth`.

Then ``RegistrationModule.model_step(batch, "test")`` (model in eval mode, no gradients) runs every stage and
the protocol's PnP-RANSAC (``test_ransac_iterations`` of the stored config, as ``dmm-align eval``). Given the
same cloud points, the result equals ``dmm-align eval``'s for that pair: the same preprocessing code, the
same deterministic stages, and the same RANSAC seed (the solver seeds OpenCV's RNG before each call). The
only random step is the point cap: evaluation draws test pair ``i``'s subset with
``np.random.default_rng([data.seed, i, 0])``; pass ``seed=[data.seed, i, 0]`` to reproduce it exactly.

Warnings (in :attr:`Registration.warnings`, and logged) flag inputs far from the training data:

- extent: the cloud's bounding-box diagonal outside [0.5 x the 5th, 2 x the 95th percentile] of the
  training clouds' (from the calibration file); without one, outside [20 voxels, 2 x data.pairs.max_depth];
- density: the median nearest-neighbour spacing of the cloud after downsampling (before the cap) above
  2 x the training clouds' 95th percentile; without a calibration file above 1.5 voxels (the training
  fragments' spacing is 0.6-0.75 voxels);
- image: an aspect ratio more than 5 % from the network input's (it is resized anisotropically), or a
  principal point outside the image (intrinsics of another resolution?);
- fewer than 100 points after downsampling (the pair construction's smallest fragment), or a point cap
  (``max_points``) above the training cap.

Confidence: P(registered | RANSAC inliers) from ``<ckpt>.calibration.json`` (:mod:`dmm_align.calibration`),
or None ("uncalibrated").
"""

from __future__ import annotations

import logging
import tempfile
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import cv2
import numpy as np
import torch

from dmm_align.calibration import Calibration, calibration_path, file_sha256, read_calibration
from dmm_align.data.errors import DataError

if TYPE_CHECKING:
    from dmm_align.models.module import RegistrationModule
    from dmm_align.types import PairBatch

__all__ = [
    "Registration",
    "RegisteredCorrespondences",
    "InputSettings",
    "register",
    "load_registration_model",
    "resolve_calibration",
    "read_intrinsics_file",
    "read_cloud_file",
    "prepare_image",
    "prepare_cloud",
    "build_inference_batch",
    "cloud_diagonal",
    "cloud_spacing",
    "rotation_to_quaternion",
    "save_visualization",
    "ALREADY_VOXELIZED_KEEP",
]

log = logging.getLogger(__name__)

ALREADY_VOXELIZED_KEEP = 0.6
"""A cloud that voxel-downsampling would keep at least this share of is used as given."""

CLOUD_SUFFIXES = (".npy", ".ply", ".pcd")


# ---------------------------------------------------------------------------------------------------------
# results


@dataclass(frozen=True, eq=False)
class RegisteredCorrespondences:
    """The correspondences the pose was solved from (weight > 0), as numpy arrays.

    Attributes:
        pixels: (K, 2) pixel coordinates (x, y) in the original image.
        points: (K, 3) points in the cloud frame.
        weights: (K,) the extraction's confidence.
        inliers: (K,) bool, RANSAC inliers of the returned pose (all False without a pose).
    """

    pixels: np.ndarray
    points: np.ndarray
    weights: np.ndarray
    inliers: np.ndarray

    def __len__(self) -> int:
        return int(self.pixels.shape[0])


@dataclass(frozen=True, eq=False)
class Registration:
    """The camera pose of one image in one cloud.

    Attributes:
        transform: (4, 4) float64 cloud-to-camera transform (x_cam = R x_cloud + t); identity without a pose.
        quaternion: (4,) rotation R as (w, x, y, z), w >= 0.
        translation: (3,) t, metres (the cloud's units).
        success: whether RANSAC returned a pose.
        num_inliers: RANSAC inliers of the pose.
        inlier_ratio: num_inliers / num_correspondences (0 without correspondences).
        num_correspondences: correspondences RANSAC ran on.
        confidence: P(registered | num_inliers) from the calibration; None when uncalibrated.
        correspondences: the correspondences and their inlier flags.
        calibration: where the confidence came from (the calibration file), or "uncalibrated".
        warnings: inputs far from the training data, and similar notes.
        num_points: cloud points given to the network (after downsampling and the cap).
        image_size: (H, W) of the input image.
    """

    transform: np.ndarray
    quaternion: np.ndarray
    translation: np.ndarray
    success: bool
    num_inliers: int
    inlier_ratio: float
    num_correspondences: int
    confidence: float | None
    correspondences: RegisteredCorrespondences
    calibration: str = "uncalibrated"
    warnings: tuple[str, ...] = ()
    num_points: int = 0
    image_size: tuple[int, int] = (0, 0)

    def to_json(self) -> dict[str, Any]:
        """A JSON-ready summary (without the per-correspondence arrays)."""
        return {
            "success": bool(self.success),
            "transform": np.asarray(self.transform, dtype=np.float64).round(9).tolist(),
            "quaternion_wxyz": [round(float(v), 9) for v in self.quaternion],
            "translation": [round(float(v), 9) for v in self.translation],
            "num_inliers": int(self.num_inliers),
            "num_correspondences": int(self.num_correspondences),
            "inlier_ratio": round(float(self.inlier_ratio), 6),
            "confidence": None if self.confidence is None else round(float(self.confidence), 6),
            "calibration": self.calibration,
            "num_points": int(self.num_points),
            "image_size": list(self.image_size),
            "warnings": list(self.warnings),
        }


@dataclass(frozen=True)
class InputSettings:
    """How the model's training data was preprocessed (from ``run_config``)."""

    image_size: tuple[int, int]
    grayscale: bool
    point_cap: int | None
    voxel_size: float
    max_depth: float
    ransac_iterations: int | None

    @staticmethod
    def from_run_config(run_config: dict[str, Any] | None) -> InputSettings:
        from dmm_align.data.pairs import PairParams

        if not run_config or "data" not in run_config:
            raise ValueError("the model carries no run config (model.run_config['data']): build it with "
                             "dmm_align.tasks.build_model or load it from a dmm-align checkpoint")
        data = run_config["data"]
        pairs = {**asdict(PairParams()), **(data.get("pairs") or {})}
        cap = data.get("point_cap")
        iterations = run_config.get("test_ransac_iterations")
        return InputSettings(
            image_size=(int(data.get("image_height", 480)), int(data.get("image_width", 640))),
            grayscale=bool(data.get("grayscale", True)),
            point_cap=None if cap is None else int(cap),
            voxel_size=float(pairs["voxel_size"]),
            max_depth=float(pairs["max_depth"]),
            ransac_iterations=None if iterations is None else int(iterations),
        )


# ---------------------------------------------------------------------------------------------------------
# inputs


def read_intrinsics_file(path: str | Path) -> np.ndarray:
    """Reads intrinsics: a 3x3 matrix (whitespace separated) or 4 numbers ``fx fy cx cy``; (3, 3) float64."""
    path = Path(path)
    if not path.is_file():
        raise DataError(path, "intrinsics file not found")
    try:
        values = np.loadtxt(path, dtype=np.float64, ndmin=1)
    except (ValueError, UnicodeDecodeError) as error:
        raise DataError(path, f"cannot parse intrinsics (a 3x3 matrix or 'fx fy cx cy'): {error}") from None
    if values.size == 4:
        fx, fy, cx, cy = values.reshape(-1)
        matrix = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
    elif values.size == 9 and values.ndim == 2 and values.shape == (3, 3):
        matrix = values
    else:
        raise DataError(path, f"intrinsics must be a 3x3 matrix or 4 numbers 'fx fy cx cy', got {values.size} "
                              f"number(s) in shape {values.shape}")
    return check_intrinsics(matrix, path)


def check_intrinsics(matrix: Any, where: str | Path = "intrinsics") -> np.ndarray:
    """A finite (3, 3) camera matrix with positive focal lengths and bottom row (0, 0, 1)."""
    try:
        matrix = np.asarray(matrix, dtype=np.float64)
    except (TypeError, ValueError):
        raise DataError(where, "intrinsics must be a (3, 3) array of numbers") from None
    if matrix.shape != (3, 3):
        raise DataError(where, f"intrinsics must be a (3, 3) matrix, got shape {matrix.shape}")
    if not np.isfinite(matrix).all():
        raise DataError(where, "intrinsics contain NaN or inf")
    if matrix[0, 0] <= 0 or matrix[1, 1] <= 0:
        raise DataError(where, f"focal lengths must be positive, got fx={matrix[0, 0]:g}, fy={matrix[1, 1]:g}")
    if not np.allclose(matrix[2], [0.0, 0.0, 1.0]):
        raise DataError(where, f"the third row of a camera matrix is 0 0 1, got {matrix[2].tolist()}")
    return matrix


def _check_cloud_array(points: Any, where: str | Path) -> np.ndarray:
    try:
        points = np.asarray(points)
    except (TypeError, ValueError):
        raise DataError(where, "point cloud must be an (N, 3) array of numbers") from None
    if points.dtype == object or not np.issubdtype(points.dtype, np.number):
        raise DataError(where, f"point cloud must be an (N, 3) array of numbers, got dtype {points.dtype}")
    if points.ndim != 2 or points.shape[1] < 3:
        raise DataError(where, f"point cloud must be an (N, 3) array, got shape {points.shape}")
    if len(points) == 0:
        raise DataError(where, "point cloud is empty")
    points = points[:, :3].astype(np.float32)
    if not np.isfinite(points).all():
        raise DataError(where, f"point cloud contains NaN or inf ({int((~np.isfinite(points)).any(1).sum())} points)")
    return points


def read_cloud_file(path: str | Path) -> np.ndarray:
    """Reads an (N, 3) float32 cloud from .npy (as the data pipeline), .ply or .pcd (open3d)."""
    from dmm_align.data.dataset import load_cloud

    path = Path(path)
    if not path.is_file():
        raise DataError(path, "point cloud file not found")
    suffix = path.suffix.lower()
    if suffix == ".npy":
        return _check_cloud_array(load_cloud(path), path)  # the data pipeline's reader and checks
    if suffix not in (".ply", ".pcd"):
        raise DataError(path, f"unsupported point cloud format {suffix or '(no suffix)'!r}; use .ply, .pcd or .npy")
    import open3d as o3d

    if path.stat().st_size == 0:
        raise DataError(path, "point cloud file is empty")
    verbosity = o3d.utility.get_verbosity_level()
    o3d.utility.set_verbosity_level(o3d.utility.VerbosityLevel.Error)
    try:
        cloud = o3d.io.read_point_cloud(str(path), format=suffix[1:], remove_nan_points=False,
                                        remove_infinite_points=False)
    except (RuntimeError, ValueError) as error:
        raise DataError(path, f"cannot read the point cloud: {error}") from None
    finally:
        o3d.utility.set_verbosity_level(verbosity)
    points = np.asarray(cloud.points)
    if len(points) == 0:
        raise DataError(path, "point cloud is empty or cannot be read (no points decoded)")
    return _check_cloud_array(points, path)


def _decoded_image(image: str | Path | np.ndarray, grayscale: bool) -> np.ndarray:
    """The image decoded by the data pipeline's readers, as training decodes its frames.

    An array goes through a lossless PNG first: OpenCV's grayscale decoding of a colour file and its RGB-to-gray
    conversion of an array round differently, and the pose must not depend on which of the two a user gave.
    """
    from dmm_align.data.frames import read_color, read_gray

    if isinstance(image, (str, Path)):
        path = Path(image)
        if not path.is_file():
            raise DataError(path, "image file not found")
        return read_gray(path) if grayscale else read_color(path)
    array = np.asarray(image)
    if array.dtype != np.uint8:
        raise DataError("image array", f"expected a uint8 image (H, W) or (H, W, 3) RGB, got dtype {array.dtype}")
    if array.ndim == 3 and array.shape[2] == 1:
        array = array[..., 0]
    if not (array.ndim == 2 or (array.ndim == 3 and array.shape[2] == 3)) or min(array.shape[:2]) < 1:
        raise DataError("image array", f"expected (H, W) or (H, W, 3) RGB, got shape {array.shape}")
    with tempfile.TemporaryDirectory(prefix="dmm-align-register-") as tmp:
        path = Path(tmp) / "image.png"
        if not cv2.imwrite(str(path), array if array.ndim == 2 else cv2.cvtColor(array, cv2.COLOR_RGB2BGR)):
            raise DataError(path, "cannot write the image array to a temporary PNG")
        return read_gray(path) if grayscale else read_color(path)


def prepare_image(image: str | Path | np.ndarray, settings: InputSettings) -> tuple[np.ndarray, tuple[int, int]]:
    """The network input of an image, by the data pipeline's code (:func:`dmm_align.data.dataset.network_image`).

    Returns:
        (C, h, w) float32 network input and (H, W) of the original.
    """
    from dmm_align.data.dataset import network_image

    decoded = _decoded_image(image, settings.grayscale)
    return network_image(decoded, settings.image_size), (int(decoded.shape[0]), int(decoded.shape[1]))


def cloud_diagonal(points: np.ndarray) -> float:
    """Bounding-box diagonal of a cloud, metres."""
    return float(np.linalg.norm(points.max(axis=0) - points.min(axis=0))) if len(points) else 0.0


def cloud_spacing(points: np.ndarray, max_queries: int = 20000) -> float:
    """Median nearest-neighbour distance (over at most ``max_queries`` points, a fixed subset)."""
    from scipy.spatial import cKDTree

    if len(points) < 2:
        return float("inf")
    queries = points
    if len(points) > max_queries:
        queries = points[np.random.default_rng(0).choice(len(points), max_queries, replace=False)]
    distances, _ = cKDTree(points).query(queries, k=2)
    return float(np.median(distances[:, 1]))


@dataclass(frozen=True)
class PreparedCloud:
    """A cloud as the network gets it, and what was done to it."""

    points: np.ndarray
    num_input: int
    num_voxelized: int
    downsampled: bool
    spacing_m: float
    diagonal_m: float


def prepare_cloud(
    points: np.ndarray, settings: InputSettings, max_points: int | None, rng: np.random.Generator
) -> PreparedCloud:
    """Voxel-downsamples (unless already at the training resolution) and caps a cloud (see the module doc)."""
    import open3d as o3d

    from dmm_align.data.transforms import cap_points

    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points.astype(np.float64)))
    voxelized = np.asarray(cloud.voxel_down_sample(settings.voxel_size).points, dtype=np.float32)
    downsampled = len(voxelized) < ALREADY_VOXELIZED_KEEP * len(points)
    if downsampled:
        # a canonical order, as the pair construction writes its fragments
        kept = voxelized[np.lexsort(voxelized.T[::-1])]
    else:
        kept = points
    spacing, diagonal = cloud_spacing(kept), cloud_diagonal(kept)
    capped = cap_points(kept, max_points, rng)
    return PreparedCloud(np.ascontiguousarray(capped, dtype=np.float32), len(points), len(kept), downsampled,
                         spacing, diagonal)


def _input_warnings(
    cloud: PreparedCloud, original: tuple[int, int], intrinsics: np.ndarray, settings: InputSettings,
    calibration: Calibration | None, max_points: int | None,
) -> list[str]:
    notes = []
    voxel = settings.voxel_size
    reference = None if calibration is None else calibration.reference_clouds
    if reference is not None:
        low, high = 0.5 * reference.diagonal_m[0], 2.0 * reference.diagonal_m[2]
        rule = f"the training clouds' {reference.diagonal_m[0]:.2f}-{reference.diagonal_m[2]:.2f} m (5-95 %)"
        sparse = 2.0 * reference.spacing_m[2]
        sparse_rule = f"2 x the training clouds' 95th percentile {reference.spacing_m[2] * 100:.1f} cm"
    else:
        low, high = 20 * voxel, 2 * settings.max_depth
        rule = f"20 voxels to 2 x data.pairs.max_depth (no calibration file with training-cloud statistics)"
        sparse = 1.5 * voxel
        sparse_rule = f"1.5 x the training voxel {voxel * 100:.1f} cm"
    if not low <= cloud.diagonal_m <= high:
        notes.append(
            f"cloud extent (bounding-box diagonal {cloud.diagonal_m:.2f} m) is far from the training data's: "
            f"outside {low:.2f}-{high:.2f} m ({rule}); is it in metres?"
        )
    if len(cloud.points) >= 2 and cloud.spacing_m > sparse:
        notes.append(
            f"cloud is sparser than the training data: median point spacing {cloud.spacing_m * 100:.1f} cm "
            f"after downsampling, above {sparse * 100:.1f} cm ({sparse_rule})"
        )
    if len(cloud.points) < 100:
        notes.append(f"cloud has only {len(cloud.points)} point(s) after downsampling (training fragments: >= 100)")
    height, width = original
    net_h, net_w = settings.image_size
    aspect, net_aspect = width / height, net_w / net_h
    if abs(aspect / net_aspect - 1.0) > 0.05:
        notes.append(
            f"image aspect ratio {width}x{height} ({aspect:.2f}) differs from the network input's "
            f"{net_w}x{net_h} ({net_aspect:.2f}); it is resized anisotropically, as the data pipeline does"
        )
    cx, cy = intrinsics[0, 2], intrinsics[1, 2]
    if not (0 <= cx <= width and 0 <= cy <= height):
        notes.append(
            f"principal point ({cx:g}, {cy:g}) lies outside the {width}x{height} image: the intrinsics must be "
            "at the image's own resolution"
        )
    if max_points is not None and settings.point_cap is not None and max_points > settings.point_cap:
        notes.append(f"max_points {max_points} exceeds the training point cap {settings.point_cap}")
    return notes


def build_inference_batch(
    image: np.ndarray, original: tuple[int, int], intrinsics: np.ndarray, points: np.ndarray,
    settings: InputSettings, name: str = "user",
) -> PairBatch:
    """One pair as the DataModule collates it (:func:`collate_pairs`), without GT (no depth, no pose)."""
    from dmm_align.data.dataset import PairSample, collate_pairs

    height, width = settings.image_size
    scale = np.array([width / original[1], height / original[0]], dtype=np.float32)
    sample = PairSample(
        image=torch.from_numpy(np.ascontiguousarray(image)),
        depth=torch.zeros(0),  # placeholders: dropped by without_ground_truth() below
        intrinsics=torch.from_numpy(intrinsics.astype(np.float32)),
        image_scale=torch.from_numpy(scale),
        points=torch.from_numpy(np.ascontiguousarray(points)),
        cloud_to_image=torch.eye(4),
        scene=name,
        pair_id=name,
        overlap=float("nan"),
    )
    return collate_pairs([sample]).without_ground_truth()


def rotation_to_quaternion(rotation: np.ndarray) -> np.ndarray:
    """(w, x, y, z) of a rotation matrix, w >= 0."""
    from scipy.spatial.transform import Rotation

    x, y, z, w = Rotation.from_matrix(np.asarray(rotation, dtype=np.float64)).as_quat()
    quaternion = np.array([w, x, y, z])
    return -quaternion if w < 0 else quaternion


# ---------------------------------------------------------------------------------------------------------
# model and calibration


def load_registration_model(path: str | Path) -> RegistrationModule:
    """A model from a dmm-align checkpoint; errors (missing, unreadable, foreign file) name the file."""
    from dmm_align.checkpoints import CheckpointError
    from dmm_align.tasks import load_model_from_checkpoint

    path = Path(path)
    try:
        return load_model_from_checkpoint(path)
    except CheckpointError as error:
        raise DataError(path, f"cannot load the checkpoint: {str(error).removeprefix(f'{path}: ')}") from None


def resolve_calibration(
    calibration: Calibration | str | Path | bool | None, checkpoint: Path | None
) -> tuple[Calibration | None, str, list[str]]:
    """The calibration to use, its label, and notes. ``None`` = the checkpoint's file when present."""
    if calibration is False:
        return None, "uncalibrated", []
    if isinstance(calibration, Calibration):
        return calibration, "given", []
    if calibration is None or calibration is True:
        if checkpoint is None:
            return None, "uncalibrated", []
        path = calibration_path(checkpoint)
        if not path.is_file():
            return None, "uncalibrated", []
    else:
        path = Path(calibration)
    loaded = read_calibration(path)
    notes = []
    if checkpoint is not None and loaded.checkpoint_sha256:
        if file_sha256(checkpoint) != loaded.checkpoint_sha256:
            notes.append(f"{path} was fitted on another version of {checkpoint.name} (SHA-256 differs): "
                         "confidence left uncalibrated; rerun scripts/calibrate_register.py")
            return None, "uncalibrated", notes
    return loaded, str(path), notes


def _device(device: str | torch.device | None, model: RegistrationModule) -> torch.device:
    if device is None:
        return next(model.parameters(), torch.zeros(0)).device
    return torch.device(device)


# ---------------------------------------------------------------------------------------------------------
# the function


def register(
    image: str | Path | np.ndarray,
    cloud: str | Path | np.ndarray,
    K: str | Path | np.ndarray,
    model: RegistrationModule | str | Path,
    *,
    calibration: Calibration | str | Path | bool | None = None,
    device: str | torch.device | None = None,
    max_points: int | None = None,
    seed: int | Sequence[int] = 0,
) -> Registration:
    """Estimates the camera pose of ``image`` in ``cloud`` (see the module docstring for the preprocessing).

    Args:
        image: an image file, or a uint8 (H, W) grayscale / (H, W, 3) RGB array.
        cloud: a point-cloud file (.ply, .pcd, .npy), or an (N, 3) array, in metres.
        K: (3, 3) camera matrix at the image's own resolution (or an intrinsics file: 3x3 or fx fy cx cy).
        model: a :class:`RegistrationModule` (with its ``run_config``), or a checkpoint path.
        calibration: a :class:`Calibration`, a calibration file, False for none; None (default) reads
            ``<ckpt>.calibration.json`` when ``model`` is a checkpoint path and the file exists.
        device: where the network runs (default: the model's device; CPU for a checkpoint path). A given
            device moves the model there.
        max_points: cap on the cloud's points (default: the training cap, ``data.point_cap``).
        seed: seed of the random point cap (``np.random.default_rng(seed)``).

    Returns:
        The :class:`Registration`; a failed registration (too few correspondences, RANSAC failed) has
        ``success`` False, the identity transform and confidence 0 (None when uncalibrated).

    Raises:
        DataError: bad input (missing or unreadable file, wrong intrinsics, empty or NaN cloud, a bad
            checkpoint or calibration); the message names the file and the problem.
    """
    from dmm_align.geometry.pnp import solve_pnp_ransac

    if device is not None and torch.device(device).type == "cuda" and not torch.cuda.is_available():
        raise DataError(None, "device cuda: no CUDA device is available to torch (use cpu)")
    intrinsics = read_intrinsics_file(K) if isinstance(K, (str, Path)) else check_intrinsics(K)
    if isinstance(cloud, (str, Path)):
        points = read_cloud_file(cloud)
    else:
        points = _check_cloud_array(cloud, "cloud array")
    checkpoint = None
    if isinstance(model, (str, Path)):
        checkpoint = Path(model)
        model = load_registration_model(checkpoint)
        if device is None:
            device = "cpu"
    settings = InputSettings.from_run_config(model.run_config)
    network_image, original = prepare_image(image, settings)
    calib, calib_label, notes = resolve_calibration(calibration, checkpoint)
    if max_points is not None and max_points < 1:
        raise DataError(None, f"max_points must be a positive number of points, got {max_points}")
    cap = settings.point_cap if max_points is None else int(max_points)
    prepared = prepare_cloud(points, settings, cap, np.random.default_rng(seed))
    notes += _input_warnings(prepared, original, intrinsics, settings, calib, max_points)
    for note in notes:
        log.warning(note)
    target = _device(device, model)
    if device is not None:
        model.to(target)
    batch = build_inference_batch(network_image, original, intrinsics, prepared.points, settings).to(target)

    solver = model.pose_solver
    with_iterations = getattr(solver, "with_iterations", None)
    was_training = model.training
    try:
        if settings.ransac_iterations is not None and with_iterations is not None:
            model.pose_solver = with_iterations(settings.ransac_iterations)  # as `dmm-align eval`
        model.eval()
        with torch.no_grad():
            output = model.model_step(batch, "test")
        used_solver = model.pose_solver
    finally:
        model.pose_solver = solver
        model.train(was_training)

    pose = output.pose
    found = output.correspondences.detach()
    keep = found.weights > 0
    pixels = found.pixels[keep].cpu().double().numpy()
    cloud_points = found.points[keep].cpu().double().numpy()
    weights = found.weights[keep].cpu().double().numpy()
    success = bool(pose.success[0])
    transform = pose.transform[0].detach().cpu().double().numpy()
    num_inliers = int(pose.num_inliers[0]) if pose.num_inliers is not None else 0
    inliers = np.zeros(len(pixels), dtype=bool)
    if success:
        inliers = _inlier_mask(used_solver, pixels, cloud_points, intrinsics, transform, solve_pnp_ransac)
    count = len(pixels)
    confidence = None if calib is None else calib.probability(num_inliers, success)
    return Registration(
        transform=transform,
        quaternion=rotation_to_quaternion(transform[:3, :3]),
        translation=transform[:3, 3].copy(),
        success=success,
        num_inliers=num_inliers,
        inlier_ratio=num_inliers / count if count else 0.0,
        num_correspondences=count,
        confidence=confidence,
        correspondences=RegisteredCorrespondences(pixels, cloud_points, weights, inliers),
        calibration=calib_label,
        warnings=tuple(notes),
        num_points=len(prepared.points),
        image_size=original,
    )


def _inlier_mask(solver: Any, pixels: np.ndarray, points: np.ndarray, intrinsics: np.ndarray,
                 transform: np.ndarray, solve: Any) -> np.ndarray:
    """The RANSAC inlier flags of the returned pose.

    The pose solver reports only their number; for the protocol's solver (``RansacP3P``) the same call with
    the same seed is repeated to get the flags (deterministic, so it returns the same pose). Other solvers:
    the correspondences within the solver's reprojection threshold (8 px) under the pose.
    """
    params = ("iterations", "reprojection_error", "confidence", "seed")
    if all(hasattr(solver, name) for name in params):
        again, mask = solve(pixels, points, intrinsics, iterations=solver.iterations,
                            reprojection_error=solver.reprojection_error, confidence=solver.confidence,
                            seed=solver.seed)
        if again is not None and np.allclose(again.numpy(), transform, atol=1e-5):
            return mask.numpy()
    threshold = float(getattr(solver, "reprojection_error", 8.0))
    camera = points @ transform[:3, :3].T + transform[:3, 3]
    projected = camera @ intrinsics.T
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = projected[:, :2] / projected[:, 2:3]
        error = np.linalg.norm(uv - pixels, axis=1)
    return (camera[:, 2] > 0) & (error < threshold)


def save_visualization(image: str | Path | np.ndarray, registration: Registration, path: str | Path) -> Path:
    """Draws the correspondences over the image (RANSAC inliers green, the others red) into ``path``."""
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    from dmm_align.data.frames import read_color

    path = Path(path)
    picture = read_color(Path(image)) if isinstance(image, (str, Path)) else np.asarray(image)
    height, width = picture.shape[:2]
    figure = plt.figure(figsize=(width / 100, height / 100 + 0.4), dpi=100)
    axes = figure.add_axes((0, 0, 1, height / (height + 40)))
    axes.imshow(picture, cmap="gray" if picture.ndim == 2 else None)
    found = registration.correspondences
    inliers = found.inliers
    for mask, colour, label in ((~inliers, "#e0301e", "other"), (inliers, "#2ca02c", "RANSAC inlier")):
        if mask.any():
            axes.scatter(found.pixels[mask, 0], found.pixels[mask, 1], s=14, c=colour, edgecolors="white",
                         linewidths=0.4, label=f"{label} ({int(mask.sum())})")
    axes.set_xlim(0, width)
    axes.set_ylim(height, 0)
    axes.axis("off")
    if len(found):
        axes.legend(loc="lower right", fontsize=8, framealpha=0.7)
    confidence = "uncalibrated" if registration.confidence is None else f"confidence {registration.confidence:.2f}"
    state = "RANSAC pose" if registration.success else "registration failed"
    figure.text(0.01, 1 - 0.3 * 40 / (height + 40), f"{state}: {registration.num_inliers} / "
                f"{registration.num_correspondences} inliers, {confidence}", fontsize=9, va="top")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        figure.savefig(path)
    except (OSError, ValueError) as error:
        raise DataError(path, f"cannot write the visualization: {error}") from None
    finally:
        plt.close(figure)
    return path
