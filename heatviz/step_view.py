"""What the viewers show for one planner at one step, computed once from its StepRecord.

The Rerun sink (heatviz.rerun_sink), the viser scene (heatviz.viser_scene) and the exported
frames (heatviz.export.layers) draw the same layers: the heatmap where it can be drawn, the
region it is shown on, the chosen goal and the alternatives, the plan and the log's future in the
world, M1's cost map and candidates, the agents at the step, the plan's diagnostics. `step_view`
checks and converts each once; the viewers only place and colour what it holds.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np

from planner_core.bev.frame import BevFrame
from planner_core.models.log import log_future_world
from planner_core.models.plan_diagnostics import PlanDiagnostics, diagnose, drawable_heatmap, goal_region, search_mask
from planner_core.simulation.loop import StepRecord
from planner_core.world.geometry import local_to_world
from planner_core.world.scene import AgentStates, Scene


def plan_line(record: StepRecord) -> np.ndarray | None:
    """(P + 1, 2) world polyline from the ego through the plan's waypoints; None for a faulty
    plan (its event says so, nothing to draw)."""
    if not np.isfinite(record.plan.waypoints).all():
        return None
    plan_world = local_to_world(record.ego.pose, record.plan.waypoints[:, :2])
    return np.concatenate([[[record.ego.x, record.ego.y]], plan_world])


def log_future_line(scene: Scene, t: int) -> np.ndarray:
    """(P + 1, 2) world polyline of the logged ego from step t through its 2 s future."""
    future_world, _ = log_future_world(scene, t)
    return np.concatenate([[[scene.ego.x[t], scene.ego.y[t]]], future_world[:, :2]])


def chosen_goal_px(plan) -> np.ndarray | None:
    """The plan's goal (row, col) in raster pixels, None where it has none or a faulty one."""
    if plan.goal_px is not None and np.shape(plan.goal_px) == (2,) and np.isfinite(plan.goal_px).all():
        return np.asarray(plan.goal_px, np.float64)
    return None


def top_modes_px(plan) -> tuple[np.ndarray, np.ndarray]:
    """The top-k alternative goals (K, 2) as (row, col) raster pixels and their scores (K,)
    (NaN where the plan gives none); K = 0 where there are none or they are malformed."""
    modes = np.asarray(plan.topk_goals_px if plan.topk_goals_px is not None else np.zeros((0, 2)), np.float64)
    if not (modes.ndim == 2 and modes.shape[1] == 2 and len(modes) and np.isfinite(modes).all()):
        return np.zeros((0, 2)), np.zeros(0)
    scores = plan.topk_scores if plan.topk_scores is not None else np.full(len(modes), np.nan)
    return modes, np.asarray(scores, np.float64)


@dataclass(frozen=True)
class CostMapReasoning:
    """What M1 weighed at one step (PlanOutput.extras): its cost map (H, W), every lattice
    candidate's waypoints (K, 20, 2) as (row, col) pixels, their costs (K,) and the index of the
    chosen (cheapest) one."""

    cost_map: np.ndarray
    candidates_px: np.ndarray
    costs: np.ndarray
    chosen: int


def cost_map_reasoning(plan, shape: tuple[int, int] | None) -> CostMapReasoning | None:
    """The plan's cost map and candidates where it has them, finite and of the raster's shape
    (`shape`, where known); None otherwise (every planner but M1)."""
    extras = plan.extras or {}
    cost_map = extras.get("cost_map")
    if cost_map is None or cost_map.ndim != 2 or (shape is not None and cost_map.shape != tuple(shape)) \
            or not np.isfinite(cost_map).all():
        return None
    candidates = np.asarray(extras.get("candidates_px", np.zeros((0, 0, 2))), np.float64)
    costs = np.asarray(extras.get("candidate_costs", np.zeros(0)), np.float64)
    if candidates.ndim != 3 or len(candidates) != len(costs) or not np.isfinite(candidates).all():
        candidates, costs = np.zeros((0, 0, 2)), np.zeros(0)
    chosen = int(extras.get("chosen_candidate", np.argmin(costs) if len(costs) else -1))
    return CostMapReasoning(np.asarray(cost_map, np.float32), candidates, costs, chosen)


@dataclass(frozen=True)
class StepView:
    """One planner's step as the viewers draw it.

    frame: the raster's BevFrame (None without a raster); heatmap (H, W) where it can be drawn
    (finite, of the raster's shape; None otherwise: a faulty plan's event says why),
    searched (H, W) bool the box its argmax searched (the heatmap models' loss region, where their
    output was trained) and goal_region (H, W) bool the road in that box, where it is shown by
    default; goal_px (2,) the chosen goal (row, col)
    or None; modes_px (K, 2) and mode_scores (K,) the alternatives; plan_world (21, 2) the ego and
    the plan's waypoints in the world, None for a faulty plan; log_future_world (21, 2) the
    logged ego from t through its 2 s future; agents every agent at t (the log's, or the
    simulated ones of a reactive run) with its validity; cost_map M1's reasoning or None.
    `diagnostics` are computed when first read."""

    record: StepRecord
    frame: BevFrame | None
    heatmap: np.ndarray | None
    searched: np.ndarray | None
    goal_region: np.ndarray | None
    goal_px: np.ndarray | None
    modes_px: np.ndarray
    mode_scores: np.ndarray
    plan_world: np.ndarray | None
    log_future_world: np.ndarray
    agents: AgentStates
    cost_map: CostMapReasoning | None

    @property
    def goal_value(self) -> float | None:
        """The heatmap's value at the chosen goal's pixel, where both exist and it is inside."""
        if self.heatmap is None or self.goal_px is None:
            return None
        row, col = np.round(self.goal_px).astype(int)
        inside = 0 <= row < self.heatmap.shape[0] and 0 <= col < self.heatmap.shape[1]
        return float(self.heatmap[row, col]) if inside else None

    @functools.cached_property
    def diagnostics(self) -> PlanDiagnostics:
        return diagnose(self.record.plan, self.record.raster, self.record.target)


def step_view(scene: Scene, record: StepRecord) -> StepView:
    """The view of `record`, a step of a run on `scene`."""
    raster, plan = record.raster, record.plan
    shape = raster.frame.config.shape if raster is not None else None
    heatmap = drawable_heatmap(plan, shape)
    searched = search_mask(plan, heatmap.shape) if heatmap is not None else None
    region = goal_region(plan, raster, heatmap.shape) if heatmap is not None else None
    modes, scores = top_modes_px(plan)
    agents = record.agents if record.agents is not None else scene.agents.at(record.t)
    return StepView(record=record, frame=raster.frame if raster is not None else None, heatmap=heatmap,
                    searched=searched, goal_region=region, goal_px=chosen_goal_px(plan), modes_px=modes,
                    mode_scores=scores, plan_world=plan_line(record), log_future_world=log_future_line(scene, record.t),
                    agents=agents, cost_map=cost_map_reasoning(plan, shape))
