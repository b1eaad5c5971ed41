"""The learned models (M0, M1, M2a-M2d, M3) behind the Planner interface.

`LearnedPlanner` turns a Raster into the network's input (channels checked against the ones the
model was trained on, uint8 coverage scaled to [0, 1]), runs it on the CPU and returns a
PlanOutput in the ego frame: waypoints, the heatmap and its argmax goal (pixels and metres, via
the raster's BevFrame) and top-k goals for the heatmap models, the cheapest lattice candidate
and the cost map (extras["cost_map"]) for M1 with every candidate it weighed
(extras["candidates_px"] (K, 20, 2) (row, col), ["candidate_costs"] (K,), ["chosen_candidate"]
the plan's index), the regressed waypoints for M0. The heatmap models also answer "waypoints
for this goal" (the second stage on a goal the caller picks).
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import torch

from planner_core.bev.raster import Raster, RasterConfig, Rasterizer
from planner_core.models.base import Observation, PlanOutput
from planner_core.models.costmap import CostMapPlanner
from planner_core.models.goal_selection import ARGMAX, GoalSelection
from planner_core.models.heatmap import GoalHeatmapModel
from planner_core.models.regression import RegressionPlanner
from planner_core.models.zoo import Network
from planner_core.training.checkpoint import CheckpointInfo, check_channels, load_checkpoint
from planner_core.world.scene import Scene


class PlannerInputError(ValueError):
    """An observation or request a learned planner cannot serve."""


def raster_tensor(raster: Raster) -> torch.Tensor:
    """(1, C, H, W) float32 in [0, 1], channels-last memory."""
    x = torch.from_numpy(np.ascontiguousarray(raster.data)).float().div_(255.0)[None]
    return x.contiguous(memory_format=torch.channels_last)


def raster_to_ego(poses: np.ndarray, rotation_rad: float) -> np.ndarray:
    """Poses (..., 3) or points (..., 2) in raster metres -> the ego frame: the raster frame is
    the ego frame turned by rotation_rad, so p_ego = R(rotation) p_raster, yaw_ego = yaw_raster +
    rotation."""
    if rotation_rad == 0.0:
        return poses.astype(np.float64)
    c, s = np.cos(rotation_rad), np.sin(rotation_rad)
    x, y = poses[..., 0], poses[..., 1]
    xy = [c * x - s * y, s * x + c * y]
    if poses.shape[-1] == 3:
        xy.append(np.arctan2(np.sin(poses[..., 2] + rotation_rad), np.cos(poses[..., 2] + rotation_rad)))
    return np.stack(xy, -1).astype(np.float64)


class LearnedPlanner:
    """A trained network as a Planner. `channels` are the raster channels it was trained on."""

    def __init__(self, network: Network, model_id: str, channels: tuple[str, ...],
                 info: CheckpointInfo | None = None, goal_selection: GoalSelection | None = None) -> None:
        """goal_selection: how a heatmap model picks its goal; None for the checkpoint's own
        (CheckpointInfo.goal_selection: the argmax unless its sidecar names another rule)."""
        self.network = network.eval().to(memory_format=torch.channels_last)  # the input's layout
        self.model_id = model_id
        self.name = model_id  # what recordings call it; a checkpoint given by path is named by its file
        self.channels = tuple(channels)
        self.info = info
        if goal_selection is None:
            goal_selection = info.goal_selection if info is not None else ARGMAX
        if not isinstance(goal_selection, GoalSelection):
            raise PlannerInputError(f"goal_selection must be a GoalSelection, got {goal_selection!r}")
        if not goal_selection.is_argmax and not isinstance(network, GoalHeatmapModel):
            raise PlannerInputError(f"{model_id} has no heatmap: goal selection options ({goal_selection.describe()}) "
                                    "apply to the heatmap models M2a-M2d and M3 only")
        self.goal_selection = goal_selection
        self._previous_goal_world: np.ndarray | None = None  # for hysteresis

    @classmethod
    def from_checkpoint(cls, path: str | Path, model_id: str | None = None,
                        goal_selection: GoalSelection | None = None) -> "LearnedPlanner":
        network, info = load_checkpoint(path, model_id)
        return cls(network, info.model_id, info.raster_channels, info, goal_selection)

    @property
    def has_heatmap(self) -> bool:
        return isinstance(self.network, GoalHeatmapModel)

    def reset(self, scene: Scene) -> None:
        self._previous_goal_world = None  # the networks keep no state; hysteresis keeps last step's goal

    def _input(self, raster) -> torch.Tensor:
        if not isinstance(raster, Raster):
            raise PlannerInputError(f"{self.name} plans from a raster; give the simulator a Rasterizer "
                                    f"(got {type(raster).__name__})")
        if self.info is not None:
            check_channels(self.info, raster.channel_names)
        elif raster.channel_names != self.channels:
            check_channels_plain(self.name, self.channels, raster.channel_names)
        return raster_tensor(raster)

    def plan(self, obs: Observation) -> PlanOutput:
        start = time.perf_counter()
        raster = obs.raster
        x = self._input(raster)
        rotation = float(raster.frame.rotation_offset_rad)
        net = self.network
        speed = torch.tensor([float(obs.ego.speed)])
        with torch.no_grad():
            if isinstance(net, GoalHeatmapModel):
                previous = None
                if self._previous_goal_world is not None:
                    previous = torch.tensor(np.array(raster.frame.world_to_pixel(self._previous_goal_world))[None]).float()
                out = net.infer(x, speed=speed, selection=self.goal_selection, previous_goal_px=previous)
                plan = self._heatmap_plan(raster, out, start)
                if self.goal_selection.hysteresis > 0.0:
                    self._previous_goal_world = np.asarray(raster.frame.pixel_to_world(plan.goal_px), np.float64)
                return plan
            if isinstance(net, CostMapPlanner):
                out = net.infer(x, speed, torch.tensor([rotation]))
                waypoints = raster_to_ego(out.waypoints[0].numpy(), rotation)
                goal_px = out.goal_px[0].numpy().astype(np.float64)
                return PlanOutput(
                    waypoints=waypoints, speeds=out.speeds[0].numpy().astype(np.float64),
                    goal_px=goal_px, goal_m=waypoints[-1, :2].copy(),
                    topk_goals_px=out.topk_px[0].numpy().astype(np.float64),
                    topk_scores=out.topk_scores[0].numpy().astype(np.float64),
                    extras={"cost_map": out.cost_map[0].numpy().astype(np.float32),
                            "candidates_px": out.candidates_px[0].numpy().astype(np.float32),
                            "candidate_costs": out.costs[0].numpy().astype(np.float32),
                            "chosen_candidate": out.chosen[0].numpy().astype(np.int64)},
                    inference_s=time.perf_counter() - start,
                )
            assert isinstance(net, RegressionPlanner)
            waypoints = raster_to_ego(net.infer(x, speed)[0].numpy(), rotation)
        return PlanOutput(waypoints=waypoints, goal_px=raster.frame.ego_to_pixel(waypoints[-1, :2]),
                          goal_m=waypoints[-1, :2].copy(), inference_s=time.perf_counter() - start)

    def _heatmap_plan(self, raster: Raster, out, start: float) -> PlanOutput:
        rotation = float(raster.frame.rotation_offset_rad)
        goal_px = out.goal_px[0].numpy().astype(np.float64)
        return PlanOutput(
            waypoints=raster_to_ego(out.waypoints[0].numpy(), rotation),
            heatmap=out.heatmap[0].numpy().astype(np.float32),
            goal_px=goal_px, goal_m=raster_to_ego(raster.frame.config.pixel_to_raster_m(goal_px), rotation),
            topk_goals_px=out.topk_px[0].numpy().astype(np.float64),
            topk_scores=out.topk_scores[0].numpy().astype(np.float64),
            search_box=tuple(int(v) for v in self.network.config.goal_search_box),
            inference_s=time.perf_counter() - start,
        )

    def plan_for_goal(self, raster: Raster, goal_px: np.ndarray, speed: float) -> PlanOutput:
        """The plan of a heatmap model with its second stage run on `goal_px` (2,) (row, col),
        a goal the caller picks (the debugger's what-if probe), from the ego's `speed` (m/s);
        heatmap and top-k as usual."""
        if not self.has_heatmap:
            raise PlannerInputError(f"{self.name} has no goal-conditioned second stage; "
                                    "only the heatmap models M2a-M2d and M3 take a goal")
        goal = np.array(goal_px, np.float64)  # a copy: callers may pass views (negative strides)
        if goal.shape != (2,) or not np.isfinite(goal).all():
            raise PlannerInputError(f"goal_px must be a finite (row, col) pair, got {goal_px!r}")
        start = time.perf_counter()
        x = self._input(raster)
        if not np.isfinite(speed) or speed < 0:
            raise PlannerInputError(f"speed must be a finite number >= 0 (m/s), got {speed!r}")
        out = self.network.infer(x, torch.from_numpy(goal[None]).float(), torch.tensor([float(speed)]))
        return self._heatmap_plan(raster, out, start)

    def waypoints_for_goal(self, raster: Raster, goal_px: np.ndarray, speed: float) -> np.ndarray:
        """(20, 3) ego-frame waypoints that reach `goal_px` (row, col) from `speed` (see plan_for_goal)."""
        return self.plan_for_goal(raster, goal_px, speed).waypoints


def raster_config_for(planner: object, default: RasterConfig) -> RasterConfig:
    """The raster a planner sees: a checkpoint's own (the one it was trained on), else `default`."""
    info = getattr(planner, "info", None)
    return info.raster_config if isinstance(info, CheckpointInfo) else default


class Rasterizers:
    """One Rasterizer per raster configuration the planners of one scene need, built on first use."""

    def __init__(self, scene: Scene, default: RasterConfig = RasterConfig()) -> None:
        self.scene, self.default = scene, default
        self._by_config: dict[RasterConfig, Rasterizer] = {}

    def for_planner(self, planner: object) -> Rasterizer:
        config = raster_config_for(planner, self.default)
        if config not in self._by_config:
            self._by_config[config] = Rasterizer(self.scene, config)
        return self._by_config[config]


def check_channels_plain(model_id: str, expected: tuple[str, ...], got: tuple[str, ...]) -> None:
    from planner_core.training.checkpoint import RasterChannelError

    raise RasterChannelError(f"{model_id} expects raster channels [{', '.join(expected)}], got [{', '.join(got)}]")
