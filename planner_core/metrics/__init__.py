"""Driving metrics of a closed-loop rollout, its events, and the pass/fail verdict per scene.

Everything here is a pure function of a `Rollout` (the simulated ego and the agents it drove
among, as arrays over the K closed-loop steps; `rollout`) and the `Scene` it came from (map,
route, lights, the ego's log):
- `series`: per-step metrics, each a `Series` of values (K,) and a validity mask (K,) that is
  False where the metric is undefined (no map, no route, no agent in view), registered by name
  in `STEP_METRICS`;
- `incidents`: collisions and red-light violations;
- `events` and `monitor`: what the online monitor reports step by step as the run goes;
- `verdict`: pass or fail per scene with its reasons, and the score.

Conventions follow nuPlan and L5Kit: collisions are typed front / side / rear by the side of the
ego that overlaps the agent most, at fault unless rear or the ego stands still, counted once per
agent; the closed-loop score multiplies (no at-fault collision, drivable-area compliance, making
progress) into a weighted mean of (progress, time to collision, comfort). Everything public is
importable from `planner_core.metrics` itself.
"""

from planner_core.metrics.events import (
    Event,
    EventKind,
    EventLevel,
)
from planner_core.metrics.incidents import (
    Collision,
    CollisionType,
    RedLightViolation,
    collision_type,
    collisions,
    red_light_violations,
)
from planner_core.metrics.monitor import (
    WINDOW_STEPS,
    MonitorState,
    StepMetrics,
    monitor_step,
    rollout_events,
)
from planner_core.metrics.rollout import (
    PER_STEP_FIELDS,
    Rollout,
)
from planner_core.metrics.series import (
    GOAL_JUMP_M,
    LOG_DIVERGENCE_M,
    LOG_DIVERGENCE_S,
    OFF_ROAD_TOLERANCE_M,
    OFF_ROUTE_DISTANCE_M,
    STEP_METRICS,
    STOPPED_SPEED_MPS,
    STUCK_DURATION_S,
    STUCK_SPEED_MPS,
    TTC_HORIZON_S,
    Series,
    StepMetricFn,
    UnknownMetricError,
    acceleration,
    compute_metric,
    diverged_time,
    divergence_steps,
    goal_jump,
    jerk,
    lateral_acceleration,
    log_distance,
    map_checks_unavailable,
    min_agent_distance,
    off_road_distance,
    off_route,
    progress,
    route_distance,
    route_frame,
    speed,
    step_metric,
    stuck_time,
    time_to_collision,
    yaw_rate,
)
from planner_core.metrics.verdict import (
    COMFORT_SMOOTHING_STEPS,
    LANE_FOLLOWING_PROGRESS,
    MIN_PROGRESS_RATIO,
    TTC_THRESHOLD_S,
    ComfortLimits,
    FailReason,
    Failure,
    SceneResult,
    ScoreWeights,
    closed_loop_score,
    comfort_ok,
    evaluate_rollout,
    progress_ratio,
)

__all__ = [
    "PER_STEP_FIELDS",
    "Rollout",
    "EventKind",
    "EventLevel",
    "Event",
    "OFF_ROAD_TOLERANCE_M",
    "OFF_ROUTE_DISTANCE_M",
    "STUCK_SPEED_MPS",
    "STUCK_DURATION_S",
    "GOAL_JUMP_M",
    "STOPPED_SPEED_MPS",
    "TTC_HORIZON_S",
    "LOG_DIVERGENCE_M",
    "LOG_DIVERGENCE_S",
    "Series",
    "StepMetricFn",
    "STEP_METRICS",
    "step_metric",
    "UnknownMetricError",
    "compute_metric",
    "speed",
    "acceleration",
    "jerk",
    "yaw_rate",
    "lateral_acceleration",
    "min_agent_distance",
    "time_to_collision",
    "route_frame",
    "route_distance",
    "progress",
    "off_road_distance",
    "off_route",
    "stuck_time",
    "log_distance",
    "divergence_steps",
    "diverged_time",
    "map_checks_unavailable",
    "goal_jump",
    "CollisionType",
    "Collision",
    "collision_type",
    "collisions",
    "RedLightViolation",
    "red_light_violations",
    "StepMetrics",
    "MonitorState",
    "WINDOW_STEPS",
    "monitor_step",
    "rollout_events",
    "TTC_THRESHOLD_S",
    "MIN_PROGRESS_RATIO",
    "LANE_FOLLOWING_PROGRESS",
    "COMFORT_SMOOTHING_STEPS",
    "ComfortLimits",
    "ScoreWeights",
    "FailReason",
    "Failure",
    "SceneResult",
    "comfort_ok",
    "progress_ratio",
    "closed_loop_score",
    "evaluate_rollout",
]
