"""The bird's-eye-view grid: its size and resolution, and the one object owning world<->pixel.

Pixel coordinates are (row, col) with integer values at pixel centres; (u, v) = (col, row) is
the order OpenCV draws in. The ego sits at `ego_pixel` and heads along +col (right); the ego's
left (+y) points up (-row).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from planner_core.world.geometry import local_to_world, world_to_local, wrap_angle


@dataclass(frozen=True)
class BevConfig:
    """Grid geometry. Defaults: 128x128 px at 0.5 m/px, ego at (0.25, 0.5) of the image
    (column 32, row 64): 48 m ahead, 16 m behind, 32 m to each side."""

    height_px: int = 128
    width_px: int = 128
    pixel_size_m: float = 0.5
    ego_fraction_col: float = 0.25
    ego_fraction_row: float = 0.5

    def __post_init__(self) -> None:
        if self.height_px < 8 or self.width_px < 8:
            raise ValueError(f"BEV size must be at least 8x8 px, got {self.height_px}x{self.width_px}")
        if not self.pixel_size_m > 0:
            raise ValueError(f"pixel_size_m must be positive, got {self.pixel_size_m}")
        for name in ("ego_fraction_col", "ego_fraction_row"):
            if not 0.0 <= getattr(self, name) < 1.0:
                raise ValueError(f"{name} must lie in [0, 1), got {getattr(self, name)}")

    @property
    def shape(self) -> tuple[int, int]:
        return self.height_px, self.width_px

    @property
    def ego_col(self) -> float:
        return self.ego_fraction_col * self.width_px

    @property
    def ego_row(self) -> float:
        return self.ego_fraction_row * self.height_px

    def pixel_to_raster_m(self, pixels, stack=np.stack):
        """Pixels (..., 2) (row, col) -> metres (..., 2) in the raster's own axes, from the ego:
        x = (col - ego_col) px along +col, y = (ego_row - row) px towards row 0 (the ego frame
        when the rendering frame is not rotated). The pixel <-> metre formula the networks (on
        tensors, `stack=torch.stack`), the batches and the viewers share; `BevFrame.uv_from_world`
        writes the same convention as the affine matrix the rasterizer warps with, with the ego's
        world pose and the rendering rotation added."""
        px = self.pixel_size_m
        return stack([(pixels[..., 1] - self.ego_col) * px, (self.ego_row - pixels[..., 0]) * px], -1)

    def raster_m_to_pixel(self, xy, stack=np.stack):
        """The inverse of `pixel_to_raster_m`: metres (..., 2) -> float pixels (..., 2) (row, col)."""
        px = self.pixel_size_m
        return stack([self.ego_row - xy[..., 1] / px, self.ego_col + xy[..., 0] / px], -1)

    def frame(self, ego_pose: tuple[float, float, float], rotation_offset_rad: float = 0.0) -> "BevFrame":
        return BevFrame(self, tuple(float(v) for v in ego_pose), float(rotation_offset_rad))


@dataclass(frozen=True)
class BevFrame:
    """The grid placed in the world at one ego pose. `rotation_offset_rad` turns the rendering
    frame about the ego (training augmentation): the map rotates, the ego's pixel stays put."""

    config: BevConfig
    ego_pose: tuple[float, float, float]
    rotation_offset_rad: float = 0.0

    @property
    def frame_yaw(self) -> float:
        """World yaw of the raster's +col axis."""
        return float(wrap_angle(self.ego_pose[2] + self.rotation_offset_rad))

    @property
    def uv_from_world(self) -> np.ndarray:
        """(3, 3) affine matrix: world (x, y, 1) -> pixel (u, v, 1) = (col, row, 1): the world
        point in the frame's axes, then BevConfig.raster_m_to_pixel."""
        x0, y0, _ = self.ego_pose
        c, s = np.cos(self.frame_yaw), np.sin(self.frame_yaw)
        k = 1.0 / self.config.pixel_size_m
        # local = R(-yaw) (p - p0); u = ego_col + k * local_x; v = ego_row - k * local_y
        m = np.array([[k * c, k * s, 0.0], [k * s, -k * c, 0.0], [0.0, 0.0, 1.0]])
        m[0, 2] = self.config.ego_col - (m[0, 0] * x0 + m[0, 1] * y0)
        m[1, 2] = self.config.ego_row - (m[1, 0] * x0 + m[1, 1] * y0)
        return m

    @property
    def world_from_uv(self) -> np.ndarray:
        return np.linalg.inv(self.uv_from_world)

    def world_to_uv(self, points: np.ndarray) -> np.ndarray:
        """World points (..., 2) -> pixel (..., 2) as (u, v) = (col, row), float."""
        m = self.uv_from_world
        return np.asarray(points, dtype=np.float64) @ m[:2, :2].T + m[:2, 2]

    def world_to_pixel(self, points: np.ndarray) -> np.ndarray:
        """World points (..., 2) -> pixel (..., 2) as (row, col), float."""
        return self.world_to_uv(points)[..., ::-1]

    def pixel_to_world(self, pixels: np.ndarray) -> np.ndarray:
        """Pixel (..., 2) as (row, col) -> world points (..., 2)."""
        m = self.world_from_uv
        uv = np.asarray(pixels, dtype=np.float64)[..., ::-1]
        return uv @ m[:2, :2].T + m[:2, 2]

    def ego_to_pixel(self, points_ego: np.ndarray) -> np.ndarray:
        """Ego-frame points (..., 2) (x forward, y left) -> pixel (row, col)."""
        return self.world_to_pixel(local_to_world(self.ego_pose, points_ego))

    def pixel_to_ego(self, pixels: np.ndarray) -> np.ndarray:
        return world_to_local(self.ego_pose, self.pixel_to_world(pixels))
