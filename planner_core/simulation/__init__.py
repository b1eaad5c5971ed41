"""The closed loop: observe, plan, monitor and step (`loop`), its settings (`config`), the ego's
step (`ego`, through the `tracker` every learned planner drives with), the other agents
(`agents`: the log's or reactive ones), the rule-based `expert` and the rules of motion it shares
with the procedural traffic (`controls`), and the one ego perturbation the OOD starts, the
training augmentation and the viewers share (`perturb`). The loop's public names are importable
from `planner_core.simulation` itself: `from planner_core import simulation as sim`.
"""

from planner_core.simulation.agents import (
    ReactiveAgents,
    ReactiveState,
    SimulatedTracks,
)
from planner_core.simulation.config import (
    AgentsMode,
    EgoModel,
    KinematicLimits,
    PlannerDrive,
    SimConfig,
    SimConfigError,
    max_closed_loop_steps,
    resolve_num_steps,
)
from planner_core.simulation.ego import (
    brake,
    braking_plan,
    current_curvature,
    ego_step,
    follows_plan_exactly,
    plan_fault,
    step,
)
from planner_core.simulation.loop import (
    JudgedRun,
    SceneRun,
    StepRecord,
    advance,
    initial_state,
    observe,
    plan_step,
    run,
    run_scene,
)

__all__ = [
    "SimConfigError",
    "EgoModel",
    "AgentsMode",
    "KinematicLimits",
    "PlannerDrive",
    "SimConfig",
    "max_closed_loop_steps",
    "resolve_num_steps",
    "plan_fault",
    "current_curvature",
    "brake",
    "step",
    "follows_plan_exactly",
    "ego_step",
    "braking_plan",
    "ReactiveState",
    "ReactiveAgents",
    "SimulatedTracks",
    "StepRecord",
    "initial_state",
    "observe",
    "plan_step",
    "advance",
    "run",
    "SceneRun",
    "JudgedRun",
    "run_scene",
]
