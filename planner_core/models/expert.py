"""The expert as a Planner: the rule-based driver of planner_core/simulation/expert.py in closed-loop replay.

It sees the logged agents and lights at the current step and the simulated ego, and plans as the
world simulator's ego driver does; on a procedural scene it reproduces the log where the ego
has not been moved off it.
"""

from __future__ import annotations

import numpy as np

from planner_core.map.lanes import LaneNetwork
from planner_core.models.base import Observation, PlanOutput
from planner_core.models.log import world_poses_to_ego
from planner_core.simulation.expert import Expert, ExpertConfig, ExpertError, WorldView, agents_at
from planner_core.world.scene import Scene

MIN_DESIRED_SPEED_MPS = 8.0


def desired_speed_of(scene: Scene) -> float:
    """The speed the expert aims for: the fastest the logged ego went (at least 8 m/s), which on
    procedural scenes is the ego driver's own desired speed once it got there."""
    return float(max(MIN_DESIRED_SPEED_MPS, np.max(scene.ego.speed)))


class ExpertPlanner:
    """Planner protocol around Expert. Built per scene in `reset` (lane geometry, desired speed)."""

    name = "expert"
    follows_plan_exactly = True  # a reference: its plans are feasible by construction, landed on as they are

    def __init__(self, config: ExpertConfig = ExpertConfig()) -> None:
        self.expert = Expert(config)
        self._scene_id: str | None = None
        self._network: LaneNetwork | None = None
        self._desired_speed = MIN_DESIRED_SPEED_MPS

    def reset(self, scene: Scene) -> None:
        self.expert.reset()
        if scene.map.is_empty or not scene.map.lanes:
            raise ExpertError(f"scene {scene.id}: the expert needs a lane map, and this scene has none")
        if scene.route is None:
            raise ExpertError(f"scene {scene.id}: the expert needs a route, and this scene has none")
        self._scene_id = scene.id
        self._network = LaneNetwork(scene.map)
        self._desired_speed = desired_speed_of(scene)

    def plan(self, obs: Observation) -> PlanOutput:
        scene = obs.scene
        if self._scene_id != scene.id or self._network is None:
            self.reset(scene)
        view = WorldView(
            network=self._network,
            route=scene.route,
            ego_pose=obs.ego.pose,
            ego_speed=obs.ego.speed,
            ego_length=scene.ego.length,
            ego_width=scene.ego.width,
            agents=agents_at(scene.agents, obs.t),
            light_states=scene.light_states[obs.t],
            desired_speed_mps=self._desired_speed,
        )
        try:
            plan = self.expert.plan(view)
        except ExpertError as err:
            raise ExpertError(f"scene {scene.id}, step {obs.t}: {err}") from None
        return PlanOutput(waypoints=world_poses_to_ego(obs.ego.pose, plan.poses), speeds=plan.speeds)
