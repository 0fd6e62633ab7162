"""Procedural "synthetic rooms" benchmark written in the 7-Scenes on-disk layout.

Each room is a closed shell (floor, ceiling, four walls) with furniture-like primitives (tables, chairs,
cabinets, shelves, lamps, ...), textured with view-consistent procedural patterns and rendered on the CPU
with open3d's ``RaycastingScene`` along a smooth camera path. The output reads like raw 7-Scenes::

    <out>/splits.json                        {"train": ["room_000/seq-01", ...], "val": [...], "test": [...]}
    <out>/synthetic.json                     generation parameters, key, format version (written last)
    <out>/<room>/camera-intrinsics.txt       3x3 K, one per room
    <out>/<room>/seq-01/frame-NNNNNN.color.png   8-bit RGB (stored BGR by OpenCV, as usual)
    <out>/<room>/seq-01/frame-NNNNNN.depth.png   uint16 millimetres, 0 = no depth
    <out>/<room>/seq-01/frame-NNNNNN.pose.txt    4x4 camera-to-world, metres, OpenCV camera axes

A room belongs to one split with its one sequence ``seq-01`` (val and test rooms are unseen in training, as
RGB-D Scenes V2 splits scenes) or, with ``shared_rooms``, to every split with one sequence each
(``seq-01`` train, ``seq-02`` val, ``seq-03`` test: other camera paths through the same part of the room,
as 7-Scenes splits the overlapping sequences of each scene).

The world frame is z-up with the room spanning ``[0, W] x [0, D] x [0, H]``. Depth and colour are
pixel-registered (the same rays), and pixel ``(x, y)`` is the ray through the pixel centre at integer
coordinates, as :mod:`dmm_align.geometry.camera` assumes. Every random draw comes from a numpy Generator
seeded by ``(seed, room, stream[, frame])``, so equal configs give byte-identical files.
"""

from __future__ import annotations

import colorsys
import dataclasses
import functools
import hashlib
import json
import os
import shutil
import tempfile
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import open3d as o3d
from tqdm import tqdm

__all__ = [
    "FORMAT_VERSION",
    "SEQUENCE_NAME",
    "SPLIT_SEQUENCES",
    "SPLITS",
    "DEPTH_SCALE",
    "PATTERNS",
    "SyntheticConfig",
    "Material",
    "RoomPrimitive",
    "Room",
    "build_room",
    "camera_path",
    "build_raycasting_scene",
    "render_frame",
    "room_rng",
    "room_names",
    "split_sequences",
    "generate_synthetic_benchmark",
    "ensure_synthetic_benchmark",
]

FORMAT_VERSION = 1
SEQUENCE_NAME = "seq-01"
SPLITS = ("train", "val", "test")
SPLIT_SEQUENCES = {"train": "seq-01", "val": "seq-02", "test": "seq-03"}  # the sequences of a shared room
DEPTH_SCALE = 1000.0  # depth PNG units per metre
PATTERNS = ("checker", "stripes", "bricks", "tiles", "wood", "noise", "dots")

_REFERENCE_SIZE = (640, 480)
_REFERENCE_INTRINSICS = (585.0, 585.0, 320.0, 240.0)
_INTRINSIC_FIELDS = ("fx", "fy", "cx", "cy")
_WALL_BAND = 0.55  # tall furniture stands within this distance of a wall
_CAMERA_WALL_CLEARANCE = 0.3  # extra distance between the camera region and the wall band
_LOW_FURNITURE_MAX_HEIGHT = 1.05  # furniture outside the wall band stays below the camera
_CAMERA_MIN_CLEARANCE = 0.15  # minimum distance from the camera centre to any surface
_SHELL_THICKNESS = 0.1
_MISS_ID = np.iinfo(np.uint32).max
_LIGHT_KEY = (np.array([0.35, 0.25, 0.9]) / np.linalg.norm([0.35, 0.25, 0.9])).astype(np.float32)
_LIGHT_FILL = (np.array([-0.5, -0.7, -0.3]) / np.linalg.norm([-0.5, -0.7, -0.3])).astype(np.float32)


# --------------------------------------------------------------------------------------------------
# Configuration
# --------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class SyntheticConfig:
    """Generation parameters; the defaults are the default benchmark.

    ``fx, fy, cx, cy`` are the intrinsics of the rendered images. Use :meth:`with_image_size` (or
    :meth:`from_mapping` without intrinsic keys) to change the image size with scaled intrinsics.

    Attributes:
        seed: master seed; rooms and frames draw from Generators seeded by (seed, room, stream, frame).
        rooms_per_split: number of rooms in (train, val, test) only, each with one sequence ``seq-01``.
        shared_rooms: number of rooms in every split, with one sequence per split
            (:data:`SPLIT_SEQUENCES`); their val and test paths start where the training path starts. They
            are numbered first (``room_000``, ...); a shared room's ``seq-01`` holds what a train-only room
            of the same number would.
        frames_per_room: frames of each sequence.
        image_width: image width in pixels.
        image_height: image height in pixels.
        fx: focal length along x in pixels.
        fy: focal length along y in pixels.
        cx: principal point x in pixels.
        cy: principal point y in pixels.
        min_primitives: minimum number of furniture primitives per room (shell not counted).
        room_size_min: smallest room extent (x, y, z) in metres.
        room_size_max: largest room extent (x, y, z) in metres.
        camera_height: range of the camera height in metres.
        camera_speed: speed of the camera's orbit in metres per frame (slow radial and height
            oscillations add a few millimetres per frame).
        depth_noise: Gaussian depth noise in metres at 1 m; the std grows as ``depth_noise * z**2``.
        min_depth: depths below this (metres) are dropped to 0.
        max_depth: depths beyond this (metres) are dropped to 0.
        hole_fraction: mean fraction of pixels dropped by random blobs per frame.
        grazing_angle_deg: pixels whose incidence angle exceeds this are dropped.
        edge_threshold: relative depth jump to a neighbour that marks a depth discontinuity (dropped).
        color_noise: std of the per-pixel colour noise in 8-bit levels.
    """

    seed: int = 0
    rooms_per_split: tuple[int, int, int] = (4, 1, 2)
    shared_rooms: int = 0
    frames_per_room: int = 60
    image_width: int = 640
    image_height: int = 480
    fx: float = 585.0
    fy: float = 585.0
    cx: float = 320.0
    cy: float = 240.0
    min_primitives: int = 10
    room_size_min: tuple[float, float, float] = (3.0, 3.0, 2.4)
    room_size_max: tuple[float, float, float] = (6.0, 6.0, 3.0)
    camera_height: tuple[float, float] = (1.2, 1.8)
    camera_speed: float = 0.008
    depth_noise: float = 0.0015
    min_depth: float = 0.2
    max_depth: float = 6.0
    hole_fraction: float = 0.02
    grazing_angle_deg: float = 80.0
    edge_threshold: float = 0.05
    color_noise: float = 1.5

    def __post_init__(self) -> None:
        # Hydra and JSON hand over lists and ints where floats are meant: normalise the types, so that
        # the config stays hashable and equal values give the same key().
        for field in dataclasses.fields(self):
            value = getattr(self, field.name)
            if field.type == "int":
                value = int(value)
            elif field.type == "float":
                value = float(value)
            elif field.type.startswith("tuple[int"):
                value = tuple(int(item) for item in value)
            elif field.type.startswith("tuple[float"):
                value = tuple(float(item) for item in value)
            object.__setattr__(self, field.name, value)
        self._validate()

    def _validate(self) -> None:
        rooms = self.rooms_per_split
        if len(rooms) != 3 or min(rooms) < 0:
            raise ValueError(f"rooms_per_split must be 3 non-negative counts: {rooms}")
        if self.shared_rooms < 0 or self.num_rooms < 1:
            raise ValueError(f"need at least one room: rooms_per_split {rooms}, shared_rooms {self.shared_rooms}")
        if self.frames_per_room < 1:
            raise ValueError(f"frames_per_room must be >= 1, got {self.frames_per_room}")
        if self.image_width < 8 or self.image_height < 8:
            raise ValueError(f"image size too small: {self.image_width}x{self.image_height}")
        if not (0 <= self.cx < self.image_width and 0 <= self.cy < self.image_height):
            raise ValueError(
                f"principal point ({self.cx}, {self.cy}) lies outside the "
                f"{self.image_width}x{self.image_height} image; use SyntheticConfig.with_image_size() "
                "to scale the intrinsics"
            )
        if len(self.room_size_min) != 3 or len(self.room_size_max) != 3:
            raise ValueError("room_size_min and room_size_max must have 3 entries (x, y, z)")
        if any(lo > hi for lo, hi in zip(self.room_size_min, self.room_size_max)):
            raise ValueError(f"room_size_min {self.room_size_min} exceeds room_size_max {self.room_size_max}")
        if min(self.room_size_min[:2]) < 3.0:
            raise ValueError("rooms narrower than 3 m leave no free space for the camera")
        low, high = self.camera_height
        lowest, highest = _LOW_FURNITURE_MAX_HEIGHT + _CAMERA_MIN_CLEARANCE, self.room_size_min[2] - 0.3
        if not lowest <= low <= high <= highest:
            raise ValueError(
                f"camera_height {self.camera_height} must lie within [{lowest}, {highest:.2f}] m "
                "(above the free-standing furniture, below the lowest ceiling)"
            )
        if not (0 <= self.min_depth < self.max_depth):
            raise ValueError(f"need 0 <= min_depth < max_depth, got {self.min_depth}, {self.max_depth}")
        if not 0 <= self.hole_fraction < 0.5:
            raise ValueError(f"hole_fraction must be in [0, 0.5), got {self.hole_fraction}")

    @property
    def num_rooms(self) -> int:
        """Total number of rooms over all splits."""
        return self.shared_rooms + sum(self.rooms_per_split)

    def intrinsics(self) -> np.ndarray:
        """Returns the (3, 3) camera matrix K."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    def key(self) -> str:
        """Short stable hash of the fields and :data:`FORMAT_VERSION` (12 hex characters)."""
        fields = dataclasses.asdict(self)
        if not self.shared_rooms:  # benchmarks generated before the field existed keep their key
            del fields["shared_rooms"]
        payload = json.dumps({"format_version": FORMAT_VERSION, **fields}, sort_keys=True)
        return hashlib.sha1(payload.encode("utf-8")).hexdigest()[:12]

    def with_image_size(self, width: int, height: int) -> SyntheticConfig:
        """Returns a copy rendering ``width x height`` images, with the intrinsics scaled accordingly."""
        scale_x, scale_y = width / self.image_width, height / self.image_height
        return dataclasses.replace(
            self,
            image_width=width,
            image_height=height,
            fx=self.fx * scale_x,
            fy=self.fy * scale_y,
            cx=self.cx * scale_x,
            cy=self.cy * scale_y,
        )

    @classmethod
    def from_mapping(cls, mapping: Mapping[str, Any]) -> SyntheticConfig:
        """Builds a config from a plain or Hydra/OmegaConf mapping.

        Missing keys keep their defaults. When the mapping sets the image size but none of
        ``fx, fy, cx, cy``, the 7-Scenes intrinsics (585, 585, 320, 240 at 640x480) are scaled to it.
        A ``_target_`` key is ignored.

        Raises:
            ValueError: on a key that is not a field (the message names it).
        """
        values = {str(name): value for name, value in mapping.items() if name != "_target_"}
        known = {field.name for field in dataclasses.fields(cls)}
        unknown = sorted(set(values) - known)
        if unknown:
            raise ValueError(f"unknown SyntheticConfig key(s) {unknown}; known keys: {sorted(known)}")
        resized = "image_width" in values or "image_height" in values
        if resized and not any(name in values for name in _INTRINSIC_FIELDS):
            width = int(values.get("image_width", _REFERENCE_SIZE[0]))
            height = int(values.get("image_height", _REFERENCE_SIZE[1]))
            values.update(_scaled_reference_intrinsics(width, height))
        return cls(**values)


def _scaled_reference_intrinsics(width: int, height: int) -> dict[str, float]:
    scale_x, scale_y = width / _REFERENCE_SIZE[0], height / _REFERENCE_SIZE[1]
    fx, fy, cx, cy = _REFERENCE_INTRINSICS
    return {"fx": fx * scale_x, "fy": fy * scale_y, "cx": cx * scale_x, "cy": cy * scale_y}


# --------------------------------------------------------------------------------------------------
# Scene description
# --------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Material:
    """A procedural texture: ``pattern`` mixes ``color_a`` and ``color_b`` over surface coordinates.

    Attributes:
        pattern: one of :data:`PATTERNS`.
        color_a: (3,) RGB in [0, 1].
        color_b: (3,) RGB in [0, 1].
        scale: pattern period in metres.
        angle: rotation of the pattern in its surface plane, radians.
        seed: seed of the per-cell colour jitter and the value noise.
    """

    pattern: str
    color_a: tuple[float, float, float]
    color_b: tuple[float, float, float]
    scale: float
    angle: float
    seed: int


@dataclass(frozen=True, eq=False)
class RoomPrimitive:
    """One textured mesh of a room.

    Attributes:
        name: what it is, e.g. ``"floor"``, ``"table_0/top"``.
        mesh: triangle mesh in world coordinates.
        material: its texture.
        mapping: how surface coordinates are taken: ``"box"`` (planar along the dominant local axis),
            ``"cylinder"`` or ``"sphere"`` (angle around the local z axis times radius, and height).
        local_from_world: (4, 4) transform into the primitive's own frame, where textures live.
        is_shell: True for floor, ceiling and walls.
    """

    name: str
    mesh: o3d.geometry.TriangleMesh
    material: Material
    mapping: str
    local_from_world: np.ndarray
    is_shell: bool = False


@dataclass(frozen=True, eq=False)
class Room:
    """A room: its size, its primitives and the free region the camera moves in.

    Attributes:
        size: (3,) extent (x, y, z) in metres; the room spans [0, size].
        primitives: shell first, then furniture.
        camera_region: (xmin, xmax, ymin, ymax) of the free floor area the camera moves above.
    """

    size: np.ndarray
    primitives: list[RoomPrimitive]
    camera_region: tuple[float, float, float, float]

    @property
    def furniture(self) -> list[RoomPrimitive]:
        """The primitives that are not part of the shell."""
        return [primitive for primitive in self.primitives if not primitive.is_shell]


@dataclass
class _Part:
    """A primitive of a furniture item, in the item frame (origin on the floor, front = +y)."""

    name: str
    mesh: o3d.geometry.TriangleMesh
    material: Material
    mapping: str
    local_from_item: np.ndarray


@dataclass
class _Item:
    """A furniture item: parts plus its half extents (x, y) in the item frame."""

    kind: str
    parts: list[_Part]
    half_extent: tuple[float, float]
    tall: bool


def _translation(offset: np.ndarray | tuple[float, float, float]) -> np.ndarray:
    transform = np.eye(4)
    transform[:3, 3] = offset
    return transform


def _rotation_z(angle: float) -> np.ndarray:
    transform = np.eye(4)
    cos, sin = np.cos(angle), np.sin(angle)
    transform[:2, :2] = [[cos, -sin], [sin, cos]]
    return transform


def _box_part(name: str, size: tuple[float, float, float], bottom_center: tuple[float, float, float],
              material: Material) -> _Part:
    """A box of ``size`` whose bottom face is centred at ``bottom_center``; local frame at its corner."""
    mesh = o3d.geometry.TriangleMesh.create_box(*size)
    corner = np.asarray(bottom_center) - np.array([size[0] / 2, size[1] / 2, 0.0])
    item_from_local = _translation(corner)
    mesh.transform(item_from_local)
    return _Part(name, mesh, material, "box", np.linalg.inv(item_from_local))


def _cylinder_part(name: str, radius: float, height: float, bottom_center: tuple[float, float, float],
                   material: Material) -> _Part:
    """An upright cylinder standing on ``bottom_center``; local frame at its bottom centre."""
    mesh = o3d.geometry.TriangleMesh.create_cylinder(radius=radius, height=height, resolution=24)
    mesh.translate((0.0, 0.0, height / 2))
    item_from_local = _translation(bottom_center)
    mesh.transform(item_from_local)
    return _Part(name, mesh, material, "cylinder", np.linalg.inv(item_from_local))


def _sphere_part(name: str, radius: float, center: tuple[float, float, float], material: Material) -> _Part:
    mesh = o3d.geometry.TriangleMesh.create_sphere(radius=radius, resolution=12)
    item_from_local = _translation(center)
    mesh.transform(item_from_local)
    return _Part(name, mesh, material, "sphere", np.linalg.inv(item_from_local))


def _random_color(rng: np.random.Generator, saturation: tuple[float, float], value: tuple[float, float]
                  ) -> np.ndarray:
    """An RGB colour in [0, 1] with a random hue and saturation/value drawn from the given ranges."""
    return np.array(colorsys.hsv_to_rgb(rng.uniform(0, 1), rng.uniform(*saturation), rng.uniform(*value)))


def _random_material(rng: np.random.Generator, patterns: tuple[str, ...], scale: tuple[float, float]
                     ) -> Material:
    """Draws a pattern from ``patterns`` with a base colour and a contrasting second colour."""
    pattern = str(rng.choice(patterns))
    color_a = _random_color(rng, (0.15, 0.75), (0.35, 0.95))
    color_b = _random_color(rng, (0.05, 0.8), (0.1, 0.95))
    if np.abs(color_a - color_b).sum() < 0.4:  # keep the pattern visible
        color_b = np.clip(1.0 - color_a * 0.8, 0.0, 1.0)
    return Material(
        pattern=pattern,
        color_a=tuple(float(c) for c in color_a),
        color_b=tuple(float(c) for c in color_b),
        scale=float(rng.uniform(*scale)),
        angle=float(rng.choice([0.0, np.pi / 4, np.pi / 2, rng.uniform(0, np.pi)])),
        seed=int(rng.integers(0, 2**31)),
    )


def _shell_primitives(size: np.ndarray, rng: np.random.Generator) -> list[RoomPrimitive]:
    """Floor, ceiling and four walls as slabs just outside the room volume (overlapping at corners)."""
    width, depth, height = size
    t = _SHELL_THICKNESS
    slabs = {  # name -> (corner, extent)
        "floor": ((-t, -t, -t), (width + 2 * t, depth + 2 * t, t)),
        "ceiling": ((-t, -t, height), (width + 2 * t, depth + 2 * t, t)),
        "wall_south": ((-t, -t, -t), (width + 2 * t, t, height + 2 * t)),
        "wall_north": ((-t, depth, -t), (width + 2 * t, t, height + 2 * t)),
        "wall_west": ((-t, -t, -t), (t, depth + 2 * t, height + 2 * t)),
        "wall_east": ((width, -t, -t), (t, depth + 2 * t, height + 2 * t)),
    }
    floor_material = _random_material(rng, ("tiles", "wood", "checker"), (0.25, 0.6))
    ceiling_material = _random_material(rng, ("tiles", "noise"), (0.4, 0.8))
    wall_materials = [_random_material(rng, ("bricks", "stripes", "tiles", "noise", "dots"), (0.15, 0.5))
                      for _ in range(2)]
    primitives = []
    for name, (corner, extent) in slabs.items():
        mesh = o3d.geometry.TriangleMesh.create_box(*extent)
        world_from_local = _translation(corner)
        mesh.transform(world_from_local)
        if name == "floor":
            material = floor_material
        elif name == "ceiling":
            material = ceiling_material
        else:  # opposite walls share a material, so the room has two wall looks
            material = wall_materials[name in ("wall_west", "wall_east")]
        primitives.append(RoomPrimitive(name, mesh, material, "box", np.linalg.inv(world_from_local), True))
    return primitives


# Furniture builders: each returns an item in its own frame (origin at the footprint centre on the floor).


def _table(rng: np.random.Generator) -> _Item:
    width, depth, height = rng.uniform(0.8, 1.6), rng.uniform(0.6, 1.0), rng.uniform(0.7, 0.78)
    top = _random_material(rng, ("wood", "noise", "checker"), (0.1, 0.4))
    legs = _random_material(rng, ("stripes", "noise"), (0.05, 0.15))
    thickness, radius = 0.04, rng.uniform(0.02, 0.04)
    parts = [_box_part("top", (width, depth, thickness), (0, 0, height - thickness), top)]
    for i, (sx, sy) in enumerate([(-1, -1), (-1, 1), (1, -1), (1, 1)]):
        foot = (sx * (width / 2 - 0.08), sy * (depth / 2 - 0.08), 0.0)
        parts.append(_cylinder_part(f"leg_{i}", radius, height - thickness, foot, legs))
    for i in range(int(rng.integers(1, 4))):  # small objects standing on the table
        x = rng.uniform(-width / 2 + 0.15, width / 2 - 0.15)
        y = rng.uniform(-depth / 2 + 0.15, depth / 2 - 0.15)
        material = _random_material(rng, PATTERNS, (0.03, 0.12))
        shape = rng.integers(3)
        if shape == 0:
            radius = rng.uniform(0.05, 0.12)
            parts.append(_sphere_part(f"object_{i}", radius, (x, y, height + radius), material))
        elif shape == 1:
            parts.append(_cylinder_part(f"object_{i}", rng.uniform(0.03, 0.08), rng.uniform(0.08, 0.25),
                                        (x, y, height), material))
        else:
            size = (rng.uniform(0.1, 0.25), rng.uniform(0.1, 0.2), rng.uniform(0.04, 0.2))
            parts.append(_box_part(f"object_{i}", size, (x, y, height), material))
    return _Item("table", parts, (width / 2, depth / 2), tall=False)


def _chair(rng: np.random.Generator) -> _Item:
    width, seat_height, back_height = rng.uniform(0.4, 0.5), rng.uniform(0.42, 0.48), rng.uniform(0.85, 1.0)
    frame = _random_material(rng, ("wood", "stripes", "noise"), (0.05, 0.2))
    cushion = _random_material(rng, ("checker", "dots", "noise", "stripes"), (0.04, 0.12))
    back = (width, 0.04, back_height - seat_height)
    parts = [_box_part("seat", (width, width, 0.05), (0, 0, seat_height - 0.05), cushion),
             _box_part("back", back, (0, -width / 2 + 0.02, seat_height), frame)]
    for i, (sx, sy) in enumerate([(-1, -1), (-1, 1), (1, -1), (1, 1)]):
        foot = (sx * (width / 2 - 0.03), sy * (width / 2 - 0.03), 0.0)
        parts.append(_box_part(f"leg_{i}", (0.035, 0.035, seat_height - 0.05), foot, frame))
    return _Item("chair", parts, (width / 2, width / 2), tall=False)


def _stool(rng: np.random.Generator) -> _Item:
    radius, height = rng.uniform(0.15, 0.3), rng.uniform(0.3, 0.6)
    material = _random_material(rng, PATTERNS, (0.05, 0.2))
    parts = [_cylinder_part("body", radius, height, (0, 0, 0), material)]
    if rng.random() < 0.5:
        ball = rng.uniform(0.08, 0.15)
        material = _random_material(rng, PATTERNS, (0.03, 0.1))
        parts.append(_sphere_part("ball", ball, (0, 0, height + ball), material))
    return _Item("stool", parts, (radius, radius), tall=False)


def _crate(rng: np.random.Generator) -> _Item:
    size = (rng.uniform(0.4, 1.2), rng.uniform(0.4, 0.9), rng.uniform(0.3, 0.6))
    parts = [_box_part("body", size, (0, 0, 0), _random_material(rng, PATTERNS, (0.08, 0.3)))]
    if rng.random() < 0.6:
        lid = (size[0] * rng.uniform(0.4, 0.8), size[1] * rng.uniform(0.4, 0.8), rng.uniform(0.05, 0.3))
        parts.append(_box_part("box", lid, (0, 0, size[2]), _random_material(rng, PATTERNS, (0.04, 0.15))))
    return _Item("crate", parts, (size[0] / 2, size[1] / 2), tall=False)


def _sofa(rng: np.random.Generator) -> _Item:
    width, depth = rng.uniform(1.4, 2.2), rng.uniform(0.8, 0.95)
    fabric = _random_material(rng, ("checker", "stripes", "noise", "dots"), (0.06, 0.2))
    arms = _random_material(rng, ("noise", "stripes", "wood"), (0.05, 0.2))
    parts = [_box_part("seat", (width - 0.3, depth - 0.2, 0.42), (0, 0.1, 0), fabric),
             _box_part("back", (width, 0.2, 0.85), (0, -depth / 2 + 0.1, 0), arms),
             _box_part("arm_0", (0.15, depth - 0.2, 0.62), (-width / 2 + 0.075, 0.1, 0), arms),
             _box_part("arm_1", (0.15, depth - 0.2, 0.62), (width / 2 - 0.075, 0.1, 0), arms)]
    return _Item("sofa", parts, (width / 2, depth / 2), tall=False)


def _cabinet(rng: np.random.Generator) -> _Item:
    width, depth, height = rng.uniform(0.6, 1.4), rng.uniform(0.35, 0.5), rng.uniform(0.8, 2.0)
    body = _random_material(rng, ("wood", "noise", "stripes", "checker"), (0.1, 0.4))
    doors = _random_material(rng, PATTERNS, (0.05, 0.25))
    parts = [_box_part("body", (width, depth, height), (0, 0, 0), body)]
    count = int(rng.integers(1, 4))
    door_width = (width - 0.04 * (count + 1)) / count
    for i in range(count):
        x = -width / 2 + 0.04 + door_width / 2 + i * (door_width + 0.04)
        door = (door_width, 0.02, height - 0.12)
        parts.append(_box_part(f"door_{i}", door, (x, depth / 2 + 0.01, 0.06), doors))
    return _Item("cabinet", parts, (width / 2, depth / 2 + 0.02), tall=height > _LOW_FURNITURE_MAX_HEIGHT)


def _shelf(rng: np.random.Generator) -> _Item:
    width, depth, height = rng.uniform(0.6, 1.2), rng.uniform(0.28, 0.4), rng.uniform(1.2, 2.0)
    wood = _random_material(rng, ("wood", "noise"), (0.1, 0.4))
    board = 0.025
    parts = [_box_part("side_0", (board, depth, height), (-width / 2 + board / 2, 0, 0), wood),
             _box_part("side_1", (board, depth, height), (width / 2 - board / 2, 0, 0), wood),
             _box_part("back", (width, board, height), (0, -depth / 2 + board / 2, 0), wood)]
    levels = int(rng.integers(3, 6))
    inner = width - 2 * board
    for level in range(levels):
        z = level * (height - board) / (levels - 1)
        parts.append(_box_part(f"board_{level}", (inner, depth - board, board), (0, board / 2, z), wood))
        if level == levels - 1:
            continue
        x = -inner / 2
        for book in range(int(rng.integers(0, 4))):  # rows of books, each row one primitive
            row_width = rng.uniform(0.1, 0.3)
            if x + row_width > inner / 2:
                break
            row_height = min(rng.uniform(0.15, 0.3), (height - board) / (levels - 1) - board - 0.02)
            material = _random_material(rng, ("stripes",), (0.02, 0.05))
            parts.append(_box_part(f"books_{level}_{book}", (row_width, depth * 0.7, row_height),
                                   (x + row_width / 2, 0.0, z + board), material))
            x += row_width + rng.uniform(0.02, 0.15)
    return _Item("shelf", parts, (width / 2, depth / 2), tall=True)


def _lamp(rng: np.random.Generator) -> _Item:
    height, shade_radius = rng.uniform(1.3, 1.7), rng.uniform(0.12, 0.2)
    metal = _random_material(rng, ("stripes", "noise"), (0.05, 0.1))
    shade = _random_material(rng, ("dots", "stripes", "checker", "noise"), (0.04, 0.1))
    parts = [_cylinder_part("base", 0.15, 0.03, (0, 0, 0), metal),
             _cylinder_part("pole", 0.015, height - 0.2, (0, 0, 0.03), metal),
             _cylinder_part("shade", shade_radius, 0.25, (0, 0, height - 0.25), shade)]
    return _Item("lamp", parts, (0.2, 0.2), tall=True)


_WALL_ITEMS: tuple[Callable[[np.random.Generator], _Item], ...] = (_cabinet, _shelf, _lamp, _cabinet, _sofa)
_FREE_ITEMS: tuple[Callable[[np.random.Generator], _Item], ...] = (_table, _chair, _stool, _crate, _table)


def _world_footprint(half_extent: tuple[float, float], center: np.ndarray, yaw: float) -> np.ndarray:
    """Axis-aligned (xmin, xmax, ymin, ymax) of a rotated rectangle."""
    cos, sin = abs(np.cos(yaw)), abs(np.sin(yaw))
    half_x = half_extent[0] * cos + half_extent[1] * sin
    half_y = half_extent[0] * sin + half_extent[1] * cos
    return np.array([center[0] - half_x, center[0] + half_x, center[1] - half_y, center[1] + half_y])


def _overlaps(footprint: np.ndarray, others: list[np.ndarray], margin: float = 0.08) -> bool:
    return any(footprint[0] < other[1] + margin and other[0] < footprint[1] + margin
               and footprint[2] < other[3] + margin and other[2] < footprint[3] + margin for other in others)


def _wall_pose(rng: np.random.Generator, item: _Item, size: np.ndarray) -> tuple[np.ndarray, float] | None:
    """Places an item with its back (-y) against a random wall; None when it does not fit.

    Only tall items must stay within the wall band; low ones may reach under the camera region.
    """
    half_width, half_depth = item.half_extent
    if item.tall and 2 * half_depth > _WALL_BAND:
        return None
    wall = int(rng.integers(4))
    length = size[0] if wall in (0, 2) else size[1]
    if length < 2 * half_width + 0.1:
        return None
    along = rng.uniform(half_width + 0.05, length - half_width - 0.05)
    offset = half_depth + 0.01
    center = {0: (along, offset), 1: (size[0] - offset, along), 2: (along, size[1] - offset),
              3: (offset, along)}[wall]
    yaw = {0: 0.0, 1: np.pi / 2, 2: np.pi, 3: -np.pi / 2}[wall]
    return np.array(center), yaw


def _free_pose(rng: np.random.Generator, item: _Item, size: np.ndarray) -> tuple[np.ndarray, float] | None:
    """Places a low item anywhere on the floor with a random yaw."""
    yaw = float(rng.uniform(-np.pi, np.pi))
    half = _world_footprint(item.half_extent, np.zeros(2), yaw)[[1, 3]]
    if np.any(size[:2] < 2 * half + 0.2):
        return None
    center = np.array([rng.uniform(half[0] + 0.1, size[0] - half[0] - 0.1),
                       rng.uniform(half[1] + 0.1, size[1] - half[1] - 0.1)])
    return center, yaw


def _poster(rng: np.random.Generator, size: np.ndarray, index: int) -> RoomPrimitive:
    """A thin textured panel hanging on a wall (a picture or a poster), beyond the camera's reach."""
    width, height = rng.uniform(0.4, 1.2), rng.uniform(0.3, 0.9)
    material = _random_material(rng, PATTERNS, (0.03, 0.2))
    panel = _box_part("panel", (width, 0.015, height), (0, 0.0075, 0), material)
    item = _Item("poster", [panel], (width / 2, 0.0075), tall=True)
    pose = None
    while pose is None:
        pose = _wall_pose(rng, item, size)
    center, yaw = pose
    z = rng.uniform(0.9, max(size[2] - height - 0.2, 0.95))
    return _place(item, center, yaw, z, f"poster_{index}")[0]


def _place(item: _Item, center: np.ndarray, yaw: float, z: float, prefix: str) -> list[RoomPrimitive]:
    """Moves an item's parts into the world."""
    world_from_item = _translation((center[0], center[1], z)) @ _rotation_z(yaw)
    item_from_world = np.linalg.inv(world_from_item)
    primitives = []
    for part in item.parts:
        mesh = o3d.geometry.TriangleMesh(part.mesh)
        mesh.transform(world_from_item)
        primitives.append(RoomPrimitive(f"{prefix}/{part.name}", mesh, part.material, part.mapping,
                                        part.local_from_item @ item_from_world))
    return primitives


def build_room(rng: np.random.Generator, config: SyntheticConfig) -> Room:
    """Builds one room: shell, furniture along the walls and on the floor, posters on the walls.

    Tall furniture stands within the wall band; everything else stays below the camera height range, so
    the camera region (the floor area inside the wall band plus a clearance) is free at camera height.

    Args:
        rng: the room's generator (see :func:`room_rng`).
        config: generation parameters (room size range, ``min_primitives``).

    Returns:
        The room, with at least ``config.min_primitives`` furniture primitives.
    """
    size = rng.uniform(config.room_size_min, config.room_size_max)
    primitives = _shell_primitives(size, rng)
    footprints: list[np.ndarray] = []
    counts = {"wall": int(rng.integers(4, 8)), "free": int(rng.integers(3, 6))}
    furniture_count, attempts, item_index = 0, 0, 0
    while attempts < 300 and (max(counts.values()) > 0 or furniture_count < config.min_primitives):
        attempts += 1
        pending = [kind for kind, count in counts.items() if count > 0] or list(counts)
        along_wall = rng.choice(pending) == "wall"
        builders = _WALL_ITEMS if along_wall else _FREE_ITEMS
        item = builders[int(rng.integers(len(builders)))](rng)
        pose = (_wall_pose if along_wall else _free_pose)(rng, item, size)
        if pose is None or (item.tall and not along_wall):
            continue
        footprint = _world_footprint(item.half_extent, *pose)
        if _overlaps(footprint, footprints):
            continue
        footprints.append(footprint)
        placed = _place(item, pose[0], pose[1], 0.0, f"{item.kind}_{item_index}")
        primitives.extend(placed)
        furniture_count += len(placed)
        item_index += 1
        counts["wall" if along_wall else "free"] -= 1
    for index in range(int(rng.integers(1, 4)) + max(0, config.min_primitives - furniture_count)):
        primitives.append(_poster(rng, size, index))
    margin = _WALL_BAND + _CAMERA_WALL_CLEARANCE
    region = (margin, float(size[0]) - margin, margin, float(size[1]) - margin)
    return Room(size=size, primitives=primitives, camera_region=region)


# --------------------------------------------------------------------------------------------------
# Camera path
# --------------------------------------------------------------------------------------------------


def _look_rotation(forward: np.ndarray, roll: np.ndarray) -> np.ndarray:
    """OpenCV camera-to-world rotations (x right, y down, z forward) in a z-up world.

    Args:
        forward: (N, 3) unit viewing directions (never vertical).
        roll: (N,) rotation about the viewing direction, radians.

    Returns:
        (N, 3, 3) rotations whose columns are the camera axes in world coordinates.
    """
    up = np.array([0.0, 0.0, 1.0])
    right = np.cross(forward, up)
    right /= np.linalg.norm(right, axis=-1, keepdims=True)
    down = np.cross(forward, right)
    cos, sin = np.cos(roll)[:, None], np.sin(roll)[:, None]
    right, down = cos * right + sin * down, -sin * right + cos * down
    return np.stack([right, down, forward], axis=-1)


def _oscillation(rng: np.random.Generator, frames: np.ndarray, amplitude: float,
                 period: tuple[float, float]) -> np.ndarray:
    """A sinusoid over frame indices with random phase and a period (in frames) from ``period``."""
    return amplitude * np.sin(2 * np.pi * frames / rng.uniform(*period) + rng.uniform(0, 2 * np.pi))


def _orbit_of(poses: np.ndarray, center: np.ndarray) -> tuple[float, float]:
    """(direction +-1, start angle) of a path's orbit about ``center``: from its (N, 4, 4) poses."""
    angles = np.unwrap(np.arctan2(poses[:, 1, 3] - center[1], poses[:, 0, 3] - center[0]))
    return (1.0 if angles[-1] >= angles[0] else -1.0), float(angles[0])


def camera_path(rng: np.random.Generator, room: Room, num_frames: int, config: SyntheticConfig,
                follow: np.ndarray | None = None) -> np.ndarray:
    """A smooth 7-Scenes-like camera trajectory inside the room's free region.

    The camera orbits the room centre on a wobbling ellipse inside ``room.camera_region`` at
    ``config.camera_speed`` metres per frame (plus slow radial oscillations), looks towards the centre
    with slow yaw, pitch and roll oscillations (looking slightly down), and its height varies slowly
    within ``config.camera_height``. Motion per frame does not depend on ``num_frames``.

    Args:
        rng: the path's generator.
        room: the room.
        num_frames: number of poses.
        config: generation parameters.
        follow: (M, 4, 4) poses of another path in the room: this one starts at the orbit angle where that
            one starts and moves the same way round, so the two see mostly the same part of the room (its
            radius, height and gaze oscillations are drawn anew).

    Returns:
        (num_frames, 4, 4) camera-to-world poses.
    """
    xmin, xmax, ymin, ymax = room.camera_region
    center = np.array([(xmin + xmax) / 2, (ymin + ymax) / 2])
    half = np.array([(xmax - xmin) / 2, (ymax - ymin) / 2])
    frames = np.arange(num_frames, dtype=np.float64)
    radius_scale = 0.7 + _oscillation(rng, frames, 0.15, (200, 400))
    direction, start = rng.choice([-1.0, 1.0]), rng.uniform(0, 2 * np.pi)  # drawn either way: the later
    if follow is not None:  # draws, and so the oscillations, do not depend on ``follow``
        direction, start = _orbit_of(follow, center)
    orbit_rate = config.camera_speed / (0.7 * half.mean()) * direction
    orbit = start + orbit_rate * frames + _oscillation(rng, frames, 0.15, (300, 500))
    position_xy = center + radius_scale[:, None] * half * np.stack([np.cos(orbit), np.sin(orbit)], axis=-1)
    low, high = config.camera_height
    height = (low + high) / 2 + _oscillation(rng, frames, (high - low) / 2 * 0.8, (250, 450))

    to_center = center - position_xy
    yaw = np.arctan2(to_center[:, 1], to_center[:, 0]) + _oscillation(rng, frames, 0.25, (200, 400))
    pitch = rng.uniform(-0.55, -0.25) + _oscillation(rng, frames, 0.08, (100, 250))
    roll = _oscillation(rng, frames, 0.03, (100, 300))
    forward = np.stack([np.cos(pitch) * np.cos(yaw), np.cos(pitch) * np.sin(yaw), np.sin(pitch)], axis=-1)

    poses = np.tile(np.eye(4), (num_frames, 1, 1))
    poses[:, :3, :3] = _look_rotation(forward, roll)
    poses[:, :3, 3] = np.concatenate([position_xy, height[:, None]], axis=-1)
    return poses


# --------------------------------------------------------------------------------------------------
# Rendering
# --------------------------------------------------------------------------------------------------


def build_raycasting_scene(room: Room) -> o3d.t.geometry.RaycastingScene:
    """Adds the room's primitives to a raycasting scene; geometry id ``i`` is ``room.primitives[i]``."""
    scene = o3d.t.geometry.RaycastingScene()
    for index, primitive in enumerate(room.primitives):
        geometry_id = scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(primitive.mesh))
        if geometry_id != index:
            raise RuntimeError(f"raycasting scene gave geometry id {geometry_id} to primitive {index}")
    return scene


def _rotate(vectors: np.ndarray, rotation: np.ndarray) -> np.ndarray:
    """``vectors @ rotation.T`` for (N, 3) x (3, 3).

    einsum instead of BLAS: OpenBLAS threads spinning next to open3d's worker threads made these
    per-pixel products up to 100x slower on a busy 2-core machine.
    """
    return np.einsum("ij,kj->ik", vectors, rotation.astype(vectors.dtype))


@functools.lru_cache(maxsize=4)
def _pixel_directions(width: int, height: int, fx: float, fy: float, cx: float, cy: float) -> np.ndarray:
    """(H * W, 3) camera-frame ray directions through the pixel centres, with unit z (read-only)."""
    columns, rows = np.meshgrid(np.arange(width, dtype=np.float64), np.arange(height, dtype=np.float64))
    directions = np.stack([(columns - cx) / fx, (rows - cy) / fy, np.ones_like(columns)], axis=-1)
    directions = directions.reshape(-1, 3)
    directions.setflags(write=False)
    return directions


@functools.lru_cache(maxsize=4)
def _pixel_direction_norms(width: int, height: int, fx: float, fy: float, cx: float, cy: float) -> np.ndarray:
    """(H * W,) float32 lengths of :func:`_pixel_directions` (equal in every frame: rotations keep them)."""
    norms = np.linalg.norm(_pixel_directions(width, height, fx, fy, cx, cy), axis=-1).astype(np.float32)
    norms.setflags(write=False)
    return norms


def _camera_rays(pose: np.ndarray, config: SyntheticConfig) -> np.ndarray:
    """World-frame rays through the pixel centres, directions scaled to unit z in the camera frame.

    Args:
        pose: (4, 4) camera-to-world.
        config: image size and intrinsics.

    Returns:
        (H * W, 6) float32 rays (origin, direction), row-major over pixels; a hit's ``t`` is its z-depth.
    """
    directions_cam = _pixel_directions(config.image_width, config.image_height, config.fx, config.fy,
                                       config.cx, config.cy)
    rays = np.empty((len(directions_cam), 6), dtype=np.float32)
    rays[:, :3] = pose[:3, 3]
    rays[:, 3:] = _rotate(directions_cam, pose[:3, :3])
    return rays


def _hash_unit(cells_u: np.ndarray, cells_v: np.ndarray, seed: int) -> np.ndarray:
    """Deterministic pseudo-random values in [0, 1) for integer lattice cells (splitmix64-style)."""
    mixed = (cells_u.astype(np.int64).view(np.uint64) * np.uint64(0x9E3779B97F4A7C15)) ^ (
        cells_v.astype(np.int64).view(np.uint64) * np.uint64(0xC2B2AE3D27D4EB4F)) ^ np.uint64(seed)
    mixed = (mixed ^ (mixed >> np.uint64(31))) * np.uint64(0xBF58476D1CE4E5B9)
    mixed = (mixed ^ (mixed >> np.uint64(29))) * np.uint64(0x94D049BB133111EB)
    mixed = mixed ^ (mixed >> np.uint64(32))
    return (mixed >> np.uint64(11)).astype(np.float64) / float(2**53)


def _value_noise(u: np.ndarray, v: np.ndarray, seed: int, octaves: int = 3) -> np.ndarray:
    """Fractal value noise in [0, 1] over the plane (bilinear with smoothstep)."""
    total, weight_sum = np.zeros_like(u), 0.0
    for octave in range(octaves):
        frequency, weight = 2.0**octave, 0.5**octave
        su, sv = u * frequency, v * frequency
        cell_u, cell_v = np.floor(su), np.floor(sv)
        fu, fv = su - cell_u, sv - cell_v
        fu, fv = fu * fu * (3 - 2 * fu), fv * fv * (3 - 2 * fv)
        octave_seed = seed + 7919 * octave
        corners = [_hash_unit(cell_u + du, cell_v + dv, octave_seed) for du in (0, 1) for dv in (0, 1)]
        bottom = corners[0] * (1 - fu) + corners[2] * fu
        top = corners[1] * (1 - fu) + corners[3] * fu
        total += weight * (bottom * (1 - fv) + top * fv)
        weight_sum += weight
    return total / weight_sum


def _pattern_albedo(material: Material, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Colour of a material at surface coordinates.

    Args:
        material: the texture.
        u: (M,) first surface coordinate in metres.
        v: (M,) second surface coordinate in metres (height on vertical faces).

    Returns:
        (M, 3) RGB albedo in [0, 1].
    """
    color_a = np.asarray(material.color_a, dtype=np.float32)
    color_b = np.asarray(material.color_b, dtype=np.float32)
    scale, seed = material.scale, material.seed
    if material.pattern in ("checker", "stripes", "dots", "noise"):  # rotated patterns
        cos, sin = np.cos(material.angle), np.sin(material.angle)
        u, v = cos * u - sin * v, sin * u + cos * v
    if material.pattern == "checker":
        cells_u, cells_v = np.floor(u / scale), np.floor(v / scale)
        mix = ((cells_u + cells_v) % 2).astype(np.float64)
        mix = mix * (0.8 + 0.2 * _hash_unit(cells_u, cells_v, seed))
    elif material.pattern == "stripes":
        mix = ((u / scale) % 1.0 < 0.45).astype(np.float64)
    elif material.pattern == "dots":
        local_u, local_v = (u / scale) % 1.0 - 0.5, (v / scale) % 1.0 - 0.5
        mix = (local_u**2 + local_v**2 < 0.09).astype(np.float64)
    elif material.pattern == "noise":
        mix = np.clip(1.6 * (_value_noise(u / scale, v / scale, seed) - 0.5) + 0.5, 0.0, 1.0)
    elif material.pattern == "bricks":
        brick_height, brick_length, mortar = scale * 0.5, scale, 0.08
        row = np.floor(v / brick_height)
        along = u / brick_length + 0.5 * (row % 2)
        column = np.floor(along)
        in_mortar = ((v / brick_height) % 1.0 < mortar) | (along % 1.0 < mortar * brick_height / brick_length)
        jitter = 0.3 * _hash_unit(row, column, seed)
        return np.where(in_mortar[:, None], color_b * 0.5 + 0.5, color_a * (0.85 + jitter[:, None]))
    elif material.pattern == "tiles":
        cells_u, cells_v = np.floor(u / scale), np.floor(v / scale)
        grout = ((u / scale) % 1.0 < 0.05) | ((v / scale) % 1.0 < 0.05)
        mix = np.where(grout, 1.0, 0.5 * _hash_unit(cells_u, cells_v, seed))
    elif material.pattern == "wood":
        grain = v / scale + 2.0 * _value_noise(u / (3 * scale), v / scale, seed, octaves=2)
        mix = (0.5 + 0.5 * np.sin(2 * np.pi * grain)) ** 2 * 0.8
    else:
        raise ValueError(f"unknown pattern {material.pattern!r}; known: {PATTERNS}")
    return np.clip((1 - mix)[:, None] * color_a + mix[:, None] * color_b, 0.0, 1.0)


def _surface_coordinates(primitive: RoomPrimitive, points: np.ndarray, normals: np.ndarray
                         ) -> tuple[np.ndarray, np.ndarray]:
    """Texture coordinates of hit points in the primitive's own frame (view-independent).

    Args:
        primitive: the hit primitive.
        points: (M, 3) world hit points.
        normals: (M, 3) world face normals of the hit triangles.

    Returns:
        u, v: (M,) surface coordinates in metres.
    """
    transform = primitive.local_from_world.astype(np.float32)
    rotation, translation = transform[:3, :3], transform[:3, 3]
    local = _rotate(points, rotation) + translation
    local_normals = np.abs(_rotate(normals, rotation))
    if primitive.mapping == "box":
        axis = np.argmax(local_normals, axis=-1)  # one axis per triangle, hence per face
        u = np.where(axis == 0, local[:, 1], local[:, 0])
        v = np.where(axis == 2, local[:, 1], local[:, 2])
        return u, v
    radius = np.linalg.norm(local[:, :2], axis=-1)
    around = np.arctan2(local[:, 1], local[:, 0]) * np.maximum(radius, 1e-3)
    if primitive.mapping == "cylinder":  # caps keep planar coordinates
        cap = local_normals[:, 2] > 0.5
        return np.where(cap, local[:, 0], around), np.where(cap, local[:, 1], local[:, 2])
    return around, local[:, 2]


def _shading(normals: np.ndarray, ray_normal_cos: np.ndarray) -> np.ndarray:
    """View-independent Lambertian shading with a key and a fill light plus ambient.

    Args:
        normals: (M, 3) face normals.
        ray_normal_cos: (M,) cosine between ray and normal; only its sign (the side seen) is used.

    Returns:
        (M,) shading factors in (0, 1.05].
    """
    side = np.where(ray_normal_cos > 0, np.float32(-1.0), np.float32(1.0))  # the normal facing the camera
    key = np.clip(side * np.einsum("ij,j->i", normals, _LIGHT_KEY), 0.0, None)
    fill = np.clip(side * np.einsum("ij,j->i", normals, _LIGHT_FILL), 0.0, None)
    return 0.35 + 0.5 * key + 0.2 * fill


def _albedo(room: Room, geometry_ids: np.ndarray, points: np.ndarray, normals: np.ndarray) -> np.ndarray:
    """Per-ray albedo from each hit primitive's material (black for misses).

    Args:
        room: the room whose primitives the ids index.
        geometry_ids: (M,) hit geometry ids.
        points: (M, 3) hit points.
        normals: (M, 3) hit face normals.

    Returns:
        (M, 3) albedo in [0, 1].
    """
    # Sorting the rays by primitive once turns every primitive's rays into one contiguous slice.
    order = np.argsort(geometry_ids, kind="stable")
    bounds = np.searchsorted(geometry_ids[order], np.arange(len(room.primitives) + 1))
    sorted_points, sorted_normals = points[order], normals[order]
    sorted_albedo = np.zeros((len(geometry_ids), 3), dtype=np.float32)
    for primitive, start, stop in zip(room.primitives, bounds[:-1], bounds[1:]):
        if start == stop:
            continue
        u, v = _surface_coordinates(primitive, sorted_points[start:stop], sorted_normals[start:stop])
        sorted_albedo[start:stop] = _pattern_albedo(primitive.material, u, v)
    albedo = np.empty_like(sorted_albedo)
    albedo[order] = sorted_albedo
    return albedo


def _blob_mask(rng: np.random.Generator, height: int, width: int, fraction: float) -> np.ndarray:
    """Random smooth blobs covering about ``fraction`` of the image: (H, W) bool."""
    if fraction <= 0:
        return np.zeros((height, width), dtype=bool)
    cell = max(4, width // 24)
    coarse = rng.standard_normal((height // cell + 2, width // cell + 2), dtype=np.float32)
    field = cv2.resize(coarse, (width, height), interpolation=cv2.INTER_CUBIC)
    frame_fraction = rng.uniform(0.0, 2.0 * fraction)
    threshold = np.quantile(field[::3, ::3], 1.0 - frame_fraction)  # a subsample is precise enough
    return field > threshold


def _depth_edges(depth: np.ndarray, threshold: float) -> np.ndarray:
    """Pixels next to a relative depth jump above ``threshold``, dilated by one pixel: (H, W) bool."""
    padded = np.pad(depth, 1, mode="edge")
    neighbours = [padded[1:-1, :-2], padded[1:-1, 2:], padded[:-2, 1:-1], padded[2:, 1:-1]]
    jump = np.max([np.abs(depth - neighbour) for neighbour in neighbours], axis=0)
    edges = (jump > threshold * depth).astype(np.uint8)
    return cv2.dilate(edges, np.ones((3, 3), np.uint8)).astype(bool)


def _sensor_depth(depth: np.ndarray, incidence_cos: np.ndarray, rng: np.random.Generator,
                  config: SyntheticConfig) -> np.ndarray:
    """Kinect-like depth: noise growing with z^2, millimetre quantisation and holes.

    Args:
        depth: (H, W) clean z-depth in metres (inf where nothing was hit).
        incidence_cos: (H, W) |cos| of the angle between ray and surface normal.
        rng: the frame's generator.
        config: noise, range and hole parameters.

    Returns:
        (H, W) uint16 depth in millimetres, 0 where invalid.
    """
    valid = np.isfinite(depth)
    clean = np.where(valid, depth, np.float32(0.0))
    sigma = np.float32(config.depth_noise) * clean**2
    noisy = clean + rng.standard_normal(clean.shape, dtype=np.float32) * sigma
    valid &= (noisy >= config.min_depth) & (noisy <= config.max_depth)
    valid &= incidence_cos >= np.cos(np.deg2rad(config.grazing_angle_deg))
    valid &= ~_depth_edges(np.where(np.isfinite(depth), depth, np.float32(1e3)), config.edge_threshold)
    valid &= ~_blob_mask(rng, *depth.shape, config.hole_fraction)
    millimetres = np.clip(np.round(noisy * DEPTH_SCALE), 0, np.iinfo(np.uint16).max)
    return np.where(valid, millimetres, 0).astype(np.uint16)


def render_frame(scene: o3d.t.geometry.RaycastingScene, room: Room, pose: np.ndarray, config: SyntheticConfig,
                 rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Renders one pixel-registered colour and depth image (all rays in one ``cast_rays`` call).

    Args:
        scene: from :func:`build_raycasting_scene` for ``room``.
        room: the room.
        pose: (4, 4) camera-to-world.
        config: image size, intrinsics, sensor parameters.
        rng: the frame's generator (depth noise, holes, colour noise).

    Returns:
        rgb: (H, W, 3) uint8.
        depth: (H, W) uint16 millimetres, 0 = invalid.
    """
    height, width = config.image_height, config.image_width
    rays = _camera_rays(pose, config)
    hits = scene.cast_rays(o3d.core.Tensor(rays))
    t_hit = hits["t_hit"].numpy()
    geometry_ids = hits["geometry_ids"].numpy()
    normals = hits["primitive_normals"].numpy()
    hit = geometry_ids != _MISS_ID
    directions = rays[:, 3:]
    points = rays[:, :3] + np.where(hit, t_hit, np.float32(0.0))[:, None] * directions

    albedo = _albedo(room, np.where(hit, geometry_ids, len(room.primitives)), points, normals)
    direction_norms = _pixel_direction_norms(width, height, config.fx, config.fy, config.cx, config.cy)
    ray_normal_cos = np.einsum("ij,ij->i", normals, directions) / direction_norms
    color = albedo * (_shading(normals, ray_normal_cos) * np.float32(255.0))[:, None]
    noise = rng.standard_normal((height, width, 3), dtype=np.float32) * np.float32(config.color_noise)
    rgb = np.clip(np.rint(color.reshape(height, width, 3) + noise), 0, 255).astype(np.uint8)

    incidence_cos = np.abs(ray_normal_cos).reshape(height, width)
    depth = np.where(hit, t_hit, np.float32(np.inf)).reshape(height, width)
    return rgb, _sensor_depth(depth, incidence_cos, rng, config)


# --------------------------------------------------------------------------------------------------
# Writing the benchmark
# --------------------------------------------------------------------------------------------------


def room_rng(config: SyntheticConfig, room_index: int, stream: int, frame: int | None = None
             ) -> np.random.Generator:
    """The generator of one room's stream: 0 its geometry; for its sequence ``seq-0<k+1>``, 1 + 2k the
    camera path and 2 + 2k the frames (with ``frame``)."""
    entropy = [config.seed, room_index, stream] + ([] if frame is None else [frame])
    return np.random.default_rng(np.random.SeedSequence(entropy))


def room_names(config: SyntheticConfig) -> dict[str, list[str]]:
    """Scene folder names per split: the shared rooms, then the split's own; numbered consecutively over
    shared, train, val, test."""
    shared = [f"room_{index:03d}" for index in range(config.shared_rooms)]
    names, start = {}, config.shared_rooms
    for split, count in zip(SPLITS, config.rooms_per_split):
        names[split] = shared + [f"room_{index:03d}" for index in range(start, start + count)]
        start += count
    return names


def split_sequences(config: SyntheticConfig) -> dict[str, list[str]]:
    """``"<room>/<sequence>"`` per split, as splits.json lists them."""
    return {
        split: [f"{name}/{SPLIT_SEQUENCES[split] if index < config.shared_rooms else SEQUENCE_NAME}"
                for index, name in enumerate(names)]
        for split, names in room_names(config).items()
    }


def _format_matrix(matrix: np.ndarray) -> str:
    """Rows of tab-separated numbers in 7-Scenes style (scientific notation, 9 decimals)."""
    return "".join("\t".join(f"{value + 0.0:.9e}" for value in row) + "\n" for row in matrix)


def _write_image(path: Path, image: np.ndarray) -> None:
    if not cv2.imwrite(str(path), image):
        raise OSError(f"could not write {path}")


def _clear_camera_path(scene: o3d.t.geometry.RaycastingScene, rng: np.random.Generator, room: Room,
                       config: SyntheticConfig, follow: np.ndarray | None = None) -> np.ndarray:
    """Draws camera paths (following ``follow``, see :func:`camera_path`) until one keeps its distance from
    every surface."""
    for _ in range(20):
        poses = camera_path(rng, room, config.frames_per_room, config, follow)
        centers = o3d.core.Tensor(poses[:, :3, 3].astype(np.float32))
        if scene.compute_distance(centers).numpy().min() >= _CAMERA_MIN_CLEARANCE:
            return poses
    raise RuntimeError("no camera path kept clear of the furniture; widen room_size_min")


def _room_sequences(config: SyntheticConfig) -> list[list[str]]:
    """The sequences of each room, by room index: a shared room's three, then ``seq-01`` for the others."""
    return [list(SPLIT_SEQUENCES.values()) if index < config.shared_rooms else [SEQUENCE_NAME]
            for index in range(config.num_rooms)]


def _write_sequence(sequence_dir: Path, k: int, scene: o3d.t.geometry.RaycastingScene, room: Room,
                    room_index: int, config: SyntheticConfig, on_frame: Callable[[], None],
                    follow: np.ndarray | None = None) -> tuple[np.ndarray, list[float]]:
    """Renders and writes the room's ``k``-th sequence (its path following ``follow``, see
    :func:`camera_path`); returns its (N, 4, 4) poses and valid-depth fractions."""
    poses = _clear_camera_path(scene, room_rng(config, room_index, 1 + 2 * k), room, config, follow)
    sequence_dir.mkdir(parents=True)
    valid_fraction = []
    for frame, pose in enumerate(poses):
        rgb, depth = render_frame(scene, room, pose, config, room_rng(config, room_index, 2 + 2 * k, frame))
        stem = f"frame-{frame:06d}"
        _write_image(sequence_dir / f"{stem}.color.png", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
        _write_image(sequence_dir / f"{stem}.depth.png", depth)
        (sequence_dir / f"{stem}.pose.txt").write_text(_format_matrix(pose))
        valid_fraction.append(float(np.mean(depth > 0)))
        on_frame()
    return poses, valid_fraction


def _write_room(room_dir: Path, room_index: int, sequences: list[str], config: SyntheticConfig,
                on_frame: Callable[[], None]) -> dict[str, Any]:
    """Builds one room, renders and writes its ``sequences``; returns its summary for synthetic.json."""
    room = build_room(room_rng(config, room_index, 0), config)
    scene = build_raycasting_scene(room)
    room_dir.mkdir(parents=True)
    (room_dir / "camera-intrinsics.txt").write_text(_format_matrix(config.intrinsics()))
    steps, valid_fraction, training_path = [], [], None
    for k, sequence in enumerate(sequences):
        # a shared room's val and test paths follow its training path, as 7-Scenes sequences overlap
        poses, valid = _write_sequence(room_dir / sequence, k, scene, room, room_index, config, on_frame,
                                       training_path)
        if k == 0:
            training_path = poses
        steps.extend(np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=-1).tolist())
        valid_fraction.extend(valid)
    return {
        "room_size": [round(float(extent), 6) for extent in room.size],
        "num_primitives": len(room.primitives),
        "num_furniture_primitives": len(room.furniture),
        "num_frames": len(valid_fraction),
        "mean_step_m": round(float(np.mean(steps)) if steps else 0.0, 6),
        "mean_valid_depth_fraction": round(float(np.mean(valid_fraction)), 6),
    }


def generate_synthetic_benchmark(config: SyntheticConfig, out_dir: Path, progress: bool = True) -> Path:
    """Generates the benchmark into ``out_dir`` (see the module docstring for the layout).

    ``synthetic.json`` is written last, so its presence marks a complete benchmark.

    Args:
        config: generation parameters.
        out_dir: target folder; must not exist or be empty.
        progress: show a progress bar over frames.

    Returns:
        ``out_dir``.

    Raises:
        FileExistsError: when ``out_dir`` exists and is not an empty folder.
    """
    out_dir = Path(out_dir)
    if out_dir.exists() and (not out_dir.is_dir() or any(out_dir.iterdir())):
        raise FileExistsError(f"{out_dir} exists and is not an empty folder")
    out_dir.mkdir(parents=True, exist_ok=True)
    splits = split_sequences(config)
    sequences = _room_sequences(config)
    total = sum(map(len, sequences)) * config.frames_per_room
    rooms: dict[str, Any] = {}
    with tqdm(total=total, desc="synthetic rooms", unit="frame", disable=not progress) as bar:
        for room_index, room_sequences in enumerate(sequences):
            name = f"room_{room_index:03d}"
            rooms[name] = _write_room(out_dir / name, room_index, room_sequences, config, lambda: bar.update(1))
    (out_dir / "splits.json").write_text(json.dumps(splits, indent=2) + "\n")
    metadata = {
        "format_version": FORMAT_VERSION,
        "key": config.key(),
        "config": dataclasses.asdict(config),
        "depth_scale": DEPTH_SCALE,
        "depth_invalid": 0,
        "pose": "camera-to-world, metres, OpenCV camera axes (x right, y down, z forward), world z up",
        "intrinsics": config.intrinsics().tolist(),
        "splits": splits,
        "rooms": rooms,
    }
    (out_dir / "synthetic.json").write_text(json.dumps(metadata, indent=2, sort_keys=True) + "\n")
    return out_dir


def ensure_synthetic_benchmark(config: SyntheticConfig, cache_dir: Path, progress: bool = True) -> Path:
    """Returns ``cache_dir / f"synthetic-{config.key()}"``, generating it on first use.

    Generation writes into a temporary sibling folder (``.synthetic-<key>.tmp-*``) that is renamed into
    place when complete; a folder counts as complete when it holds ``synthetic.json``. An interrupted
    run leaves only its temporary folder behind, which is never mistaken for a benchmark (and may be
    deleted). When two processes race, the first rename wins and the other's copy is discarded.

    Args:
        config: generation parameters.
        cache_dir: parent folder of cached benchmarks (created if missing).
        progress: show a progress bar while generating.

    Returns:
        The benchmark folder.

    Raises:
        FileExistsError: when the target folder exists without ``synthetic.json`` (not made by this
            function; delete it to regenerate).
    """
    cache_dir = Path(cache_dir)
    target = cache_dir / f"synthetic-{config.key()}"
    if (target / "synthetic.json").is_file():
        return target
    if target.exists():
        raise FileExistsError(f"{target} holds no synthetic.json (incomplete); delete it to regenerate")
    cache_dir.mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(prefix=f".{target.name}.tmp-", dir=cache_dir))
    try:
        generate_synthetic_benchmark(config, staging, progress=progress)
        try:
            os.rename(staging, target)
        except OSError:
            if not (target / "synthetic.json").is_file():
                raise
    finally:
        if staging.exists():
            shutil.rmtree(staging, ignore_errors=True)
    return target
