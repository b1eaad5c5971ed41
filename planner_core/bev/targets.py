"""Ground-truth goal heatmaps of the heatmap planners (M2a-M2d): kernels, masks, adaptive sigma,
centre patch and loss weights, built from a scene's log in the raster's own `BevFrame`.

The method (docs/design.md, "The method, as implemented"): the target for step t is a BEV heatmap whose
pixels say how good each position is as the ego's goal 2 s ahead. For M2c/M2d

    heatmap = clip(0.5 + 0.5 * positive - 0.5 * sum(negatives), 0, 1) * road_mask

with `positive` a Gaussian kernel at the ego's logged position at t + 2 s (the goal) and one
negative kernel over each other agent's logged box at t + 2 s (`box_kernels`: 1 on the box,
falling off with the distance from it), except agents driving behind the ego in its own lane
(they follow it, see `TargetBuilder.followers`). M2a/M2b keep only the positive kernel on
zeros. M2b/M2d choose the positive kernel's sigma adaptively: the largest whose core disc
misses every other agent's box at t + 2 s (`adaptive_sigma`). The relaxed
hourglass weight is 0.6 where the heatmap is exactly 0.5 (drivable, neither goal nor agent), 1
elsewhere; M2d's loss sees only the centre patch.

Pixel conventions are BevFrame's: (row, col), integer values at pixel centres. A kernel is
centred on its *goal pixel*, the pixel whose area holds the sub-pixel location (the location
rounded half up), so that pixel is exactly 1 and the kernel is symmetric on the grid; the
sub-pixel location is kept in `Target.goal_px`. Kernels are cut at the raster's border (never
wrapped), so a goal outside the raster leaves only the part of its kernel that reaches in.

Build one `TargetBuilder` per scene (it indexes the map's lanes once) and call `build` per step,
or use `build_target` / `build_target_from_raster`, which keep the last builder.
"""

from __future__ import annotations

import dataclasses
import enum
from dataclasses import dataclass, field

import numpy as np

from planner_core.bev.frame import BevConfig, BevFrame
from planner_core.bev.raster import Raster
from planner_core.bev.red_light_zone import red_light_zone
from planner_core.bev.swept_negatives import swept_negative
from planner_core.map.lanes import LaneNetwork
from planner_core.world.geometry import (box_corners, box_distance_sq, grow_boxes_along, local_to_world, world_to_local,
                                         wrap_angle)
from planner_core.world.scene import Scene

PixelBox = tuple[int, int, int, int]  # (row0, col0, row1, col1), half-open like a slice
BASE_VALUE = 0.5  # the heatmap of a drivable pixel that is neither goal nor agent
KERNEL_SCALE = 0.5  # positive and negative kernels are added with this factor
ROAD_COVERAGE_THRESHOLD = 128  # drivable_area coverage (0..255) from which a pixel counts as road


class TargetError(ValueError):
    """A target request or configuration that cannot be served; the message says what would be valid."""


class Composition(enum.Enum):
    """What the heatmap is made of."""

    GOAL_ONLY = "goal_only"  # the positive kernel on zeros (M2a, M2b)
    ROAD_AND_AGENTS = "road_and_agents"  # 0.5 base, positive and negative kernels, off-road 0 (M2c, M2d)


class SigmaRule(enum.Enum):
    FIXED = "fixed"  # TargetConfig.fixed_sigma_px
    ADAPTIVE = "adaptive"  # the largest candidate whose core disc misses every other agent's future box


class TargetLoss(enum.Enum):
    L2 = "l2"
    RELAXED_HOURGLASS = "relaxed_hourglass"


class LossRegion(enum.Enum):
    WHOLE_IMAGE = "whole_image"
    CENTRE_PATCH = "centre_patch"


@dataclass(frozen=True)
class PatchConfig:
    """The centre patch, in metres from the ego pixel along the raster's axes (the ego frame,
    x forward and y left, when the rendering frame is not rotated). Default: what the ego can
    reach in the 2 s horizon: 40 m ahead (20 m/s, 72 km/h, for 2 s), 4 m behind (braking to a
    stop leaves the goal near the ego; the margin holds its whole box), 16 m to each side (a
    right-angle turn at an intersection covers about a turning radius sideways). The patch is a
    fixed crop of the image, the same for every sample, so it batches as one mask."""

    behind_m: float = 4.0
    ahead_m: float = 40.0
    half_width_m: float = 16.0

    def __post_init__(self) -> None:
        for name in ("behind_m", "ahead_m", "half_width_m"):
            value = getattr(self, name)
            if not (np.isfinite(value) and value >= 0):
                raise TargetError(f"patch {name} must be a finite number >= 0, got {value!r}")

    def pixel_box(self, bev: BevConfig) -> PixelBox:
        """(row0, col0, row1, col1), half-open: the pixels whose centres lie in the patch,
        clipped to the image."""
        px = bev.pixel_size_m
        col0 = int(np.ceil(bev.ego_col - self.behind_m / px - 1e-9))
        col1 = int(np.floor(bev.ego_col + self.ahead_m / px + 1e-9)) + 1
        row0 = int(np.ceil(bev.ego_row - self.half_width_m / px - 1e-9))
        row1 = int(np.floor(bev.ego_row + self.half_width_m / px + 1e-9)) + 1
        h, w = bev.shape
        return max(row0, 0), max(col0, 0), min(row1, h), min(col1, w)


@dataclass(frozen=True)
class FollowerRule:
    """Who counts as driving behind the ego in its own lane (and so gets no negative kernel).

    Behind: the agent's centre now (step t) lies behind the ego's centre, ego-frame x < 0.
    Own lane, with a map that has lanes: the agent's lane now is the ego's lane or one of its
    predecessors up to `predecessor_depth` lanes back (a follower may not have crossed the lane
    joint the ego just passed). A point's lane is the lane whose centreline passes within half
    the lane's width (the median distance between its boundaries) of it, along a stretch heading
    within `max_heading_diff_rad` of the point's; the closest such lane if several
    (planner_core.map.lanes.LaneNetwork.lanes_at, the lane index the expert and the verdict
    use). Without lanes in the map, or when the ego or the agent is on none: |ego-frame y| <
    `lane_half_width_m` and heading within `max_heading_diff_rad` of the ego's.
    """

    lane_half_width_m: float = 1.75
    max_heading_diff_rad: float = np.pi / 6
    predecessor_depth: int = 2

    def __post_init__(self) -> None:
        if not (np.isfinite(self.lane_half_width_m) and self.lane_half_width_m > 0):
            raise TargetError(f"lane_half_width_m must be a positive number, got {self.lane_half_width_m!r}")
        if not 0 < self.max_heading_diff_rad <= np.pi:
            raise TargetError(f"max_heading_diff_rad must lie in (0, pi], got {self.max_heading_diff_rad!r}")
        if not (isinstance(self.predecessor_depth, int) and 0 <= self.predecessor_depth <= 10):
            raise TargetError(f"predecessor_depth must be an integer in 0..10, got {self.predecessor_depth!r}")


@dataclass(frozen=True)
class TargetConfig:
    """How one model variant's target is built. Sigmas are in pixels; `sigma_candidates_px` are
    tried largest first by the adaptive rule, whose fallback is the smallest, and each must keep
    its core disc, of radius `core_radius_sigmas` sigmas around the goal, clear of footprints
    (see adaptive_sigma). `negative_sigma_px` is how fast a negative kernel falls off outside
    its agent's box (see box_kernels)."""

    name: str
    composition: Composition
    sigma_rule: SigmaRule
    loss: TargetLoss
    loss_region: LossRegion
    fixed_sigma_px: float = 3.0
    sigma_candidates_px: tuple[float, ...] = (1.0, 2.0, 3.0, 4.0, 5.0)
    # 1 m, about the ego's half width: a goal that close to a box puts the ego's box into it (the
    # kernel is 0.61 there, 0 beyond 3 m). Not the 1.5 m of the old centred kernel: with the whole
    # box at 1, that would darken the next lane's centre beside a car to 0.38 (the old kernel: 0.47;
    # this one: 0.48).
    negative_sigma_px: float = 2.0
    horizon_s: float = 2.0
    relaxed_weight: float = 0.6
    patch: PatchConfig = field(default_factory=PatchConfig)
    followers: FollowerRule = field(default_factory=FollowerRule)
    core_radius_sigmas: float = 1.0
    # M3's additions (off for the paper's M2a-M2d): 0 beyond a stop line the log stops at for a
    # red or yellow light (planner_core.bev.red_light_zone), and negatives along the way to each
    # goal (planner_core.bev.swept_negatives, within the loss region), cut at `conflict_m`
    stop_at_red: bool = False
    swept_negatives: bool = False
    conflict_m: float = 1.0
    # An option (off in every shipped target): the goal is the ego's centre, so a goal within
    # half the ego's length of an agent's box, along the ego's heading at the goal, puts the ego's
    # body into it. Off, such a goal behind a stopped car is plain road (0.47-0.5); on, each box
    # is grown by the ego's half length along that heading before its negative kernel
    # (geometry.grow_boxes_along). Sideways the kernel's 1 m fall-off stays the ego's half width.
    # With swept_negatives the ego along the way is its centre and the points ahead of it up to its
    # front, along the way to each goal (swept_negatives.swept_distances_m).
    ego_length_negatives: bool = False

    def __post_init__(self) -> None:
        if not (isinstance(self.name, str) and self.name):
            raise TargetError(f"target config name must be a non-empty string, got {self.name!r}")
        for name, kind in (("composition", Composition), ("sigma_rule", SigmaRule), ("loss", TargetLoss),
                           ("loss_region", LossRegion), ("patch", PatchConfig), ("followers", FollowerRule)):
            if not isinstance(getattr(self, name), kind):
                raise TargetError(f"target config {name} must be a {kind.__name__}, got {getattr(self, name)!r}")
        for name in ("fixed_sigma_px", "negative_sigma_px"):
            value = getattr(self, name)
            if not (np.isfinite(value) and 0 < value <= 20):
                raise TargetError(f"{name} must lie in (0, 20] px, got {value!r}")
        cands = self.sigma_candidates_px
        if not (len(cands) >= 1 and all(np.isfinite(c) and 0 < c <= 20 for c in cands)
                and all(a < b for a, b in zip(cands, cands[1:]))):
            raise TargetError(f"sigma_candidates_px must be increasing values in (0, 20] px, got {cands!r}")
        if not (np.isfinite(self.core_radius_sigmas) and 0 < self.core_radius_sigmas <= 3):
            raise TargetError(f"core_radius_sigmas must lie in (0, 3], got {self.core_radius_sigmas!r}")
        if not (np.isfinite(self.horizon_s) and self.horizon_s > 0):
            raise TargetError(f"horizon_s must be a positive number, got {self.horizon_s!r}")
        if not 0 < self.relaxed_weight <= 1:
            raise TargetError(f"relaxed_weight must lie in (0, 1], got {self.relaxed_weight!r}")
        for name in ("stop_at_red", "swept_negatives", "ego_length_negatives"):
            if not isinstance(getattr(self, name), bool):
                raise TargetError(f"{name} must be true or false, got {getattr(self, name)!r}")
        if ((self.stop_at_red or self.swept_negatives or self.ego_length_negatives)
                and self.composition is not Composition.ROAD_AND_AGENTS):
            raise TargetError("stop_at_red, swept_negatives and ego_length_negatives need the road_and_agents "
                              f"composition (a 0.5 road to lower), got {self.composition.value}")
        if not (np.isfinite(self.conflict_m) and 0 < self.conflict_m <= 5):
            raise TargetError(f"conflict_m must lie in (0, 5] m, got {self.conflict_m!r}")

    def horizon_steps(self, dt: float) -> int:
        steps = self.horizon_s / dt
        if abs(steps - round(steps)) > 1e-6:
            raise TargetError(f"horizon {self.horizon_s} s is not a whole number of steps of {dt} s")
        return int(round(steps))


TARGET_CONFIGS: dict[str, TargetConfig] = {
    "M2a": TargetConfig("M2a", Composition.GOAL_ONLY, SigmaRule.FIXED, TargetLoss.L2, LossRegion.WHOLE_IMAGE),
    "M2b": TargetConfig("M2b", Composition.GOAL_ONLY, SigmaRule.ADAPTIVE, TargetLoss.L2, LossRegion.WHOLE_IMAGE),
    "M2c": TargetConfig("M2c", Composition.ROAD_AND_AGENTS, SigmaRule.FIXED, TargetLoss.RELAXED_HOURGLASS,
                        LossRegion.WHOLE_IMAGE),
    "M2d": TargetConfig("M2d", Composition.ROAD_AND_AGENTS, SigmaRule.ADAPTIVE, TargetLoss.RELAXED_HOURGLASS,
                        LossRegion.CENTRE_PATCH),
    # ours, beyond the paper (issue 18): M2d's target, with red lights and the way to the goal
    "M3": TargetConfig("M3", Composition.ROAD_AND_AGENTS, SigmaRule.ADAPTIVE, TargetLoss.RELAXED_HOURGLASS,
                       LossRegion.CENTRE_PATCH, stop_at_red=True, swept_negatives=True),
}


def target_config(model_id: str) -> TargetConfig:
    """The target configuration of a heatmap model id (M2a, M2b, M2c, M2d, M3)."""
    try:
        return TARGET_CONFIGS[model_id]
    except KeyError:
        raise TargetError(f"no target configuration for {model_id!r}; valid: {', '.join(TARGET_CONFIGS)}") from None


@dataclass(frozen=True)
class Target:
    """One ground-truth heatmap and its parts, all (H, W) in the raster's frame.

    heatmap float32 in [0, 1]; positive float32 in [0, 1], the goal kernel; negative float32
    >= 0, the sum of the negative kernels (above 1 where they overlap; zeros for GOAL_ONLY);
    road_mask bool (all True when the config uses none or the scene has no map); loss_weight
    float32 (relaxed_weight where heatmap == 0.5, else 1; all 1 for L2); patch the loss region's
    box (row0, col0, row1, col1), half-open, and patch_mask its (H, W) bool mask (the whole
    image unless the config uses the centre patch).
    sigma_px: the positive kernel's sigma. goal_px (2,) the goal's sub-pixel (row, col);
    goal_pixel the pixel the kernel is centred on (may lie outside the image); goal_ego_m (2,)
    the goal in the ego frame (metres). negative_agents (K,) int64 agent indices that got a
    negative kernel, negative_px (K, 2) the pixels of their boxes' centres; followers (F,) int64
    agents left out as followers; footprints_px (M, 4, 2) the (row, col) corners of every other
    valid agent's box at t + horizon (what the adaptive sigma's core disc avoids, and what the
    negative kernels cover), footprint_agents (M,).
    """

    t: int
    config: TargetConfig
    heatmap: np.ndarray
    positive: np.ndarray
    negative: np.ndarray
    road_mask: np.ndarray
    loss_weight: np.ndarray
    patch: PixelBox
    patch_mask: np.ndarray
    sigma_px: float
    goal_px: np.ndarray
    goal_pixel: tuple[int, int]
    goal_ego_m: np.ndarray
    negative_agents: np.ndarray
    negative_px: np.ndarray
    followers: np.ndarray
    footprints_px: np.ndarray
    footprint_agents: np.ndarray
    red_zone: np.ndarray

    def __post_init__(self) -> None:
        self.validate()

    def validate(self) -> None:
        shape = self.heatmap.shape
        for name, dtype in (("heatmap", np.float32), ("positive", np.float32), ("negative", np.float32),
                            ("road_mask", np.bool_), ("loss_weight", np.float32), ("patch_mask", np.bool_),
                            ("red_zone", np.bool_)):
            arr = getattr(self, name)
            if not (isinstance(arr, np.ndarray) and arr.shape == shape and arr.ndim == 2 and arr.dtype == dtype):
                got = f"{arr.dtype} {arr.shape}" if isinstance(arr, np.ndarray) else type(arr).__name__
                raise TargetError(f"target {name} must be a {shape} {np.dtype(dtype).name} array, got {got}")
        if not (self.heatmap.min(initial=0.0) >= 0.0 and self.heatmap.max(initial=0.0) <= 1.0):
            raise TargetError("target heatmap must lie in [0, 1]")
        if self.negative_px.shape != (len(self.negative_agents), 2):
            raise TargetError(f"negative_px must be ({len(self.negative_agents)}, 2), got {self.negative_px.shape}")
        if self.footprints_px.shape != (len(self.footprint_agents), 4, 2):
            raise TargetError(f"footprints_px must be ({len(self.footprint_agents)}, 4, 2), "
                              f"got {self.footprints_px.shape}")

    @property
    def shape(self) -> tuple[int, int]:
        return self.heatmap.shape

    def replace(self, **changes) -> "Target":
        return dataclasses.replace(self, **changes)


# --- kernels -------------------------------------------------------------------------------------


def kernel_radius_px(sigma_px: float) -> int:
    """Half side of a kernel's square support in whole pixels: offsets with |d| <= 3 sigma."""
    return int(np.floor(3.0 * sigma_px + 1e-9))


def splat_kernels(centres: np.ndarray, sigma_px: float, shape: tuple[int, int]) -> np.ndarray:
    """(H, W) float64: the sum of Gaussian kernels centred on integer pixels `centres` (K, 2)
    (row, col), each exp(-d^2 / (2 sigma^2)) on pixel centres within the 3-sigma square, cut
    at the image border (centres may lie outside it; nothing wraps).

    The paper prints the exponent as -d^2 / (2 pi sigma^2). We read the pi as a typo: pi belongs
    to the normaliser 1 / (2 pi sigma^2) of a 2-D Gaussian density, outside the exponent; with
    it inside, "sigma" would not be the kernel's standard deviation (that would be sigma
    sqrt(pi)), so neither the adaptive rule's sigma nor the 3-sigma cut (where the kernel would
    still be exp(-9 / (2 pi)) = 0.24, not 1e-4) would mean what the text says. The normaliser
    itself is dropped on purpose so the kernel's peak is 1 and the goal pixel reaches 1.
    """
    h, w = shape
    centres = np.asarray(centres, np.int64).reshape(-1, 2)
    r = kernel_radius_px(sigma_px)
    offsets = np.arange(-r, r + 1)
    profile = np.exp(-(offsets.astype(np.float64) ** 2) / (2.0 * sigma_px**2))  # (S,), S = 2r + 1
    rows = centres[:, :1] + offsets  # (K, S)
    cols = centres[:, 1:] + offsets
    inside = ((rows >= 0) & (rows < h))[:, :, None] & ((cols >= 0) & (cols < w))[:, None, :]  # (K, S, S)
    flat = rows[:, :, None] * w + cols[:, None, :]
    values = np.broadcast_to(profile[:, None] * profile[None, :], inside.shape)
    return np.bincount(flat[inside], weights=values[inside], minlength=h * w).reshape(h, w)


def box_kernels(corners_px: np.ndarray, sigma_px: float, shape: tuple[int, int]) -> np.ndarray:
    """(H, W) float64: the sum of one kernel per box `corners_px` (K, 4, 2) (row, col), each
    exp(-d^2 / (2 sigma^2)) on pixel centres with d the distance to the box (so 1 on the box),
    cut where d > 3 sigma, and at the image border (boxes may lie partly or wholly outside).

    The paper centres a fixed-sigma Gaussian on each agent, which covers a car but barely marks
    a 10 m truck, whose ends are as much an obstacle as its middle. The distance to the box
    sizes the kernel by the agent's footprint and keeps the Gaussian's fall-off around it; for a
    box shrunk to a point it is the paper's kernel, with a round cut instead of a square one."""
    h, w = shape
    corners_px = np.asarray(corners_px, np.float64).reshape(-1, 4, 2)
    if len(corners_px) == 0:
        return np.zeros(shape)
    reach = 3.0 * sigma_px
    low = np.floor(corners_px.min(1) - reach).astype(np.int64)  # (K, 2) each kernel's window
    size = (np.ceil(corners_px.max(1) + reach).astype(np.int64) - low).max(0) + 1  # one (rows, cols) for all
    rows = low[:, :1] + np.arange(size[0])  # (K, S0)
    cols = low[:, 1:] + np.arange(size[1])  # (K, S1)
    points = np.stack(np.broadcast_arrays(rows[:, :, None], cols[:, None, :]), -1).astype(np.float64)
    d2 = box_distance_sq(points.reshape(len(corners_px), -1, 2), corners_px).reshape(points.shape[:3])  # (K, S0, S1)
    kept = (d2 <= reach**2 + 1e-9) & ((rows >= 0) & (rows < h))[:, :, None] & ((cols >= 0) & (cols < w))[:, None, :]
    flat = rows[:, :, None] * w + cols[:, None, :]
    values = np.exp(-d2 / (2.0 * sigma_px**2))
    return np.bincount(flat[kept], weights=values[kept], minlength=h * w).reshape(h, w)


def goal_pixel_of(pixel: np.ndarray) -> np.ndarray:
    """(..., 2) int64: the pixel whose area holds each sub-pixel (row, col), halves rounded up."""
    return np.floor(np.asarray(pixel, np.float64) + 0.5).astype(np.int64)


def core_window_radius_px(config: TargetConfig) -> int:
    """Half side of the footprint window the adaptive rule looks at, centred on the goal pixel:
    it holds every pixel centre within the largest candidate's core radius of the sub-pixel goal
    (which lies within half a pixel of the goal pixel on each axis)."""
    return int(np.ceil(config.core_radius_sigmas * config.sigma_candidates_px[-1] - 1e-9))


def footprint_clearance_px(goal_px: np.ndarray, goal_pixel: np.ndarray, footprint_hits: np.ndarray) -> float:
    """Distance in pixels from the sub-pixel goal `goal_px` (2,) (row, col) to the nearest
    footprint pixel centre of `footprint_hits` (S, S) bool, the window centred on `goal_pixel`
    (see footprint_window); inf when the window holds none."""
    radius = (footprint_hits.shape[0] - 1) // 2
    hits = np.argwhere(footprint_hits) + (np.asarray(goal_pixel) - radius)  # (K, 2) image pixels
    if len(hits) == 0:
        return float("inf")
    return float(np.sqrt(((hits - np.asarray(goal_px, np.float64)) ** 2).sum(1)).min())


def adaptive_sigma(clearance_px: float, candidates: tuple[float, ...], core_radius_sigmas: float = 1.0) -> float:
    """The largest candidate sigma whose core disc, of radius `core_radius_sigmas` sigmas around
    the goal, holds no footprint pixel: core_radius_sigmas * sigma < clearance_px (a pixel on
    the disc's rim counts as inside); the smallest candidate when every disc holds one.

    The paper keeps "the largest sigma that doesn't incur collision". Collision is tested with
    the kernel's core, not its 3-sigma support: the support of sigma 5 is a square of 7.5 m half
    width, so testing it dropped sigma to 1 (a 3 x 3 px target the network cannot learn) beside
    every agent in the next lane. Beyond its 1-sigma core the kernel is below exp(-1/2) = 0.61
    of its peak, and where that tail reaches an agent, the agent's negative kernel is subtracted
    from it, so the tail never makes an agent's box a goal."""
    fitting = [s for s in candidates if core_radius_sigmas * s < clearance_px]
    return float(fitting[-1]) if fitting else float(candidates[0])


def footprint_window(frame: BevFrame, goal_pixel: np.ndarray, radius_px: int, corners: np.ndarray) -> np.ndarray:
    """(S, S) bool, S = 2 radius + 1: which pixels of the window centred on `goal_pixel` belong to
    a footprint: their centre lies inside one of the boxes `corners` (M, 4, 2) (world, the
    geometry.box_corners order), or the box's centre lies in their area (so boxes smaller than
    a pixel still count). Pixels outside the image count like any other: a box beyond the
    border still blocks a core disc it touches."""
    offsets = np.arange(-radius_px, radius_px + 1)
    size = len(offsets)
    goal_world = frame.pixel_to_world(np.asarray(goal_pixel, np.float64))
    reach = (radius_px + 1.0) * np.sqrt(2.0) * frame.config.pixel_size_m  # the window's half diagonal, and more
    centres = corners.mean(1)
    half_diagonal = np.sqrt(((corners[:, 0] - centres) ** 2).sum(-1))
    near = np.sqrt(((centres - goal_world) ** 2).sum(-1)) <= reach + half_diagonal
    corners, centres = corners[near], centres[near]
    if len(corners) == 0:
        return np.zeros((size, size), bool)
    grid = np.stack(np.meshgrid(goal_pixel[0] + offsets, goal_pixel[1] + offsets, indexing="ij"), -1)
    centres_world = frame.pixel_to_world(grid.reshape(-1, 2).astype(np.float64))  # (S*S, 2)
    origin = corners[:, 1]  # rear-left; edges to front-left (length) and to rear-right (width)
    along_l, along_w = corners[:, 0] - origin, corners[:, 2] - origin  # (M, 2)
    rel = centres_world[None] - origin[:, None]  # (M, S*S, 2)
    a = np.einsum("mpi,mi->mp", rel, along_l) / np.maximum((along_l**2).sum(-1), 1e-12)[:, None]
    b = np.einsum("mpi,mi->mp", rel, along_w) / np.maximum((along_w**2).sum(-1), 1e-12)[:, None]
    hits = ((a >= 0) & (a <= 1) & (b >= 0) & (b <= 1)).any(0).reshape(size, size)
    box_pixels = goal_pixel_of(frame.world_to_pixel(centres)) - goal_pixel + radius_px  # (M, 2) in the window
    inside = (box_pixels >= 0).all(1) & (box_pixels < size).all(1)
    hits[box_pixels[inside, 0], box_pixels[inside, 1]] = True
    return hits


# --- the builder ---------------------------------------------------------------------------------


class TargetBuilder:
    """Builds the targets of one scene; the lane network is prepared on first use and kept."""

    def __init__(self, scene: Scene) -> None:
        self.scene = scene
        self._lanes: LaneNetwork | None = None
        tracks = scene.agents
        self._corners = box_corners(tracks.x, tracks.y, tracks.yaw, tracks.length, tracks.width)  # (T, N, 4, 2)

    @property
    def lanes(self) -> LaneNetwork:
        """The scene's lane network (its map has lanes)."""
        if self._lanes is None:
            self._lanes = LaneNetwork(self.scene.map)
        return self._lanes

    def check_frame(self, t: int, config: TargetConfig) -> int:
        """The horizon in steps; raises TargetError naming the valid steps when t has no future."""
        scene = self.scene
        horizon = config.horizon_steps(scene.dt)
        last = scene.num_steps - 1 - horizon
        if isinstance(t, bool) or not isinstance(t, (int, np.integer)) or not 0 <= t <= last:
            valid = f"valid steps are 0..{last}" if last >= 0 else "no step has one"
            raise TargetError(f"step {t!r} of scene {scene.id} ({scene.num_steps} steps) has no "
                              f"{config.horizon_s:g} s future in the log; {valid}")
        return horizon

    def followers(self, t: int, frame: BevFrame, candidates: np.ndarray, rule: FollowerRule) -> np.ndarray:
        """The agents among `candidates` (indices) that drive behind the ego in its own lane at
        step t (see FollowerRule), judged from the ego pose of `frame`; agents not valid at t are
        never followers."""
        tracks = self.scene.agents
        ego_x, ego_y, ego_yaw = frame.ego_pose
        agents = candidates[tracks.valid[t, candidates]]
        if len(agents) == 0:
            return agents
        local = world_to_local(frame.ego_pose, np.stack([tracks.x[t, agents], tracks.y[t, agents]], -1))
        agent_yaw = tracks.yaw[t, agents]
        behind = local[:, 0] < 0.0
        aligned = np.abs(wrap_angle(agent_yaw - ego_yaw)) <= rule.max_heading_diff_rad
        lateral = np.abs(local[:, 1]) < rule.lane_half_width_m
        same_lane = behind & aligned & lateral  # the fallback rule, replaced per agent where lanes are known
        if self.scene.map.lanes and behind.any():
            ask = np.flatnonzero(behind)
            points = np.concatenate([[[ego_x, ego_y]], local_to_world(frame.ego_pose, local[ask])])
            lanes = self.lanes.lanes_at(points, np.concatenate([[ego_yaw], agent_yaw[ask]]),
                                        rule.max_heading_diff_rad)
            if lanes[0] is not None:
                own = self.lanes.own_lane_ids(lanes[0], rule.predecessor_depth)
                for k, lane in zip(ask, lanes[1:]):
                    if lane is not None:
                        same_lane[k] = lane in own
        return agents[same_lane]

    def build(self, t: int, frame: BevFrame, road_mask: np.ndarray | None, config: TargetConfig,
              drive: np.ndarray | None = None) -> Target:
        """The target of step t in `frame` (the raster's frame: the ego's current pose, possibly a
        closed-loop one, and any rendering rotation). `road_mask` (H, W) bool, or None when
        nothing is known about the road (every pixel counts as road). `drive` (horizon + 1, 3)
        world poses from t on replaces the log's drive: its last pose is the goal (a closed-loop
        state relabelled by the expert, planner_core.training.dagger)."""
        if not isinstance(config, TargetConfig):
            raise TargetError(f"config must be a TargetConfig, got {type(config).__name__}")
        horizon = self.check_frame(t, config)
        scene, tracks = self.scene, self.scene.agents
        shape = frame.config.shape
        if road_mask is None:
            road = np.ones(shape, bool)
        else:
            road = np.asarray(road_mask)
            if road.shape != shape:
                raise TargetError(f"road_mask must be shaped {shape} like the frame, got {road.shape}")
            road = road.astype(bool, copy=False)
        future = t + horizon

        if drive is not None and np.shape(drive) != (horizon + 1, 3):
            raise TargetError(f"drive must be ({horizon + 1}, 3) poses from step t on, got {np.shape(drive)}")
        goal_world = np.array([scene.ego.x[future], scene.ego.y[future]]) if drive is None else \
            np.asarray(drive, np.float64)[-1, :2]
        goal_px = frame.world_to_pixel(goal_world)
        goal_pixel = goal_pixel_of(goal_px)
        others = np.flatnonzero(tracks.valid[future])
        corners = self._corners[future, others]  # (M, 4, 2)
        corners_px = frame.world_to_pixel(corners).reshape(-1, 4, 2)

        if config.sigma_rule is SigmaRule.ADAPTIVE:
            hits = footprint_window(frame, goal_pixel, core_window_radius_px(config), corners)
            sigma = adaptive_sigma(footprint_clearance_px(goal_px, goal_pixel, hits), config.sigma_candidates_px,
                                   config.core_radius_sigmas)
        else:
            sigma = float(config.fixed_sigma_px)
        positive = splat_kernels(goal_pixel[None], sigma, shape)

        if config.composition is Composition.ROAD_AND_AGENTS:
            followers = self.followers(t, frame, others, config.followers)
            kept = ~np.isin(others, followers)
            negative_agents = others[kept]
            negative_px = goal_pixel_of(frame.world_to_pixel(
                np.stack([tracks.x[future, negative_agents], tracks.y[future, negative_agents]], -1)))
            negative_corners_px = corners_px[kept]
            if config.ego_length_negatives:
                goal_yaw = scene.ego.yaw[future] if drive is None else float(np.asarray(drive)[-1, 2])
                grown = grow_boxes_along(corners[kept], goal_yaw, scene.ego.length / 2.0)
                negative_corners_px = frame.world_to_pixel(grown).reshape(-1, 4, 2)
            negative = box_kernels(negative_corners_px, config.negative_sigma_px, shape)
            if config.swept_negatives:
                r0, c0, r1, c1 = loss_region_of(config, frame.config)[0]
                px = frame.config.pixel_size_m
                negative[r0:r1, c0:c1] = swept_negative(
                    frame, (r0, c0, r1, c1), self._corners[t:future + 1, negative_agents],
                    tracks.valid[t:future + 1, negative_agents], horizon, config.negative_sigma_px * px,
                    config.conflict_m, scene.ego.length / 2.0 if config.ego_length_negatives else 0.0)
            heatmap = np.clip(BASE_VALUE + KERNEL_SCALE * positive - KERNEL_SCALE * negative, 0.0, 1.0) * road
        else:
            followers = negative_agents = np.zeros(0, np.int64)
            negative_px = np.zeros((0, 2), np.int64)
            negative = np.zeros(shape)
            road = np.ones(shape, bool)
            heatmap = positive
        red_zone = np.zeros(shape, bool)
        if config.stop_at_red and scene.map.stop_lines:
            red_zone = red_light_zone(scene, t, frame, horizon, drive)
            heatmap = np.where(red_zone, 0.0, heatmap)
        heatmap = heatmap.astype(np.float32)

        patch, patch_mask = loss_region_of(config, frame.config)
        return Target(
            t=int(t), config=config, heatmap=heatmap, positive=positive.astype(np.float32),
            negative=negative.astype(np.float32), road_mask=road, loss_weight=loss_weight_of(heatmap, config),
            patch=patch, patch_mask=patch_mask, sigma_px=sigma, goal_px=goal_px,
            goal_pixel=(int(goal_pixel[0]), int(goal_pixel[1])),
            goal_ego_m=world_to_local(frame.ego_pose, goal_world), negative_agents=negative_agents.astype(np.int64),
            negative_px=negative_px.reshape(-1, 2), followers=followers.astype(np.int64),
            footprints_px=corners_px, footprint_agents=others.astype(np.int64), red_zone=red_zone,
        )


def loss_weight_of(heatmap: np.ndarray, config: TargetConfig) -> np.ndarray:
    """(H, W) float32: config.relaxed_weight where the heatmap (H, W) float32 is exactly 0.5 and
    1 elsewhere for the relaxed hourglass loss; all 1 for L2."""
    if config.loss is TargetLoss.L2:
        return np.ones(heatmap.shape, np.float32)
    return np.where(heatmap == np.float32(BASE_VALUE), np.float32(config.relaxed_weight), np.float32(1.0))


def loss_region_of(config: TargetConfig, bev: BevConfig) -> tuple[PixelBox, np.ndarray]:
    """The loss region's box (row0, col0, row1, col1), half-open, and its (H, W) bool mask: the
    centre patch, or the whole image."""
    h, w = bev.shape
    box = config.patch.pixel_box(bev) if config.loss_region is LossRegion.CENTRE_PATCH else (0, 0, h, w)
    mask = np.zeros((h, w), bool)
    mask[box[0]:box[2], box[1]:box[3]] = True
    return box, mask


def road_mask_of(raster: Raster) -> np.ndarray:
    """(H, W) bool: the raster's drivable_area channel at coverage >= ROAD_COVERAGE_THRESHOLD
    (more than half of the pixel is road)."""
    return raster.channel("drivable_area") >= ROAD_COVERAGE_THRESHOLD


_last_builder: TargetBuilder | None = None


def builder_for(scene: Scene) -> TargetBuilder:
    """A TargetBuilder for `scene`: the one made by the previous call when it was for the same
    scene object, else a new one (which is kept)."""
    global _last_builder
    if _last_builder is None or _last_builder.scene is not scene:
        _last_builder = TargetBuilder(scene)
    return _last_builder


def build_target(scene: Scene, t: int, frame: BevFrame, road_mask: np.ndarray | None,
                 config: TargetConfig) -> Target:
    """The target of step t in `frame` (see TargetBuilder.build)."""
    return builder_for(scene).build(t, frame, road_mask, config)


def build_target_from_raster(scene: Scene, t: int, raster: Raster, config: TargetConfig) -> Target:
    """The target of step t in the frame of `raster` (a planner_core.bev.raster.Raster of this scene
    at step t), with the road mask from its drivable_area channel (every pixel road when the
    scene has no map)."""
    road = None if scene.map.is_empty else road_mask_of(raster)
    return builder_for(scene).build(t, raster.frame, road, config)
