"""Planner faults: a plan with NaN or infinite waypoints, heatmap or goal, or parts of the wrong
shape, and a planner that raises or returns nothing, is caught by the simulator, recorded as a
planner-fault event with what was wrong, makes the ego brake, and never crashes the Rerun sink:
the recording is written and holds the faulty steps."""

from __future__ import annotations

import dataclasses
import subprocess

import numpy as np
import pytest
from real_data import rerun_executable
from rrd_query import read_contents, rows_of

from heatviz.replay import record_to_file
from heatviz.rerun_sink import ChannelMode, SinkConfig
from planner_core import simulation as sim
from planner_core.bev.frame import BevConfig
from planner_core.bev.raster import Rasterizer
from planner_core.bev.targets import target_config
from planner_core.models.base import Observation, PlanOutput
from planner_core.models.log import LogPlanner
from planner_core.models.plan_diagnostics import diagnose, drawable_heatmap
from planner_core.sources import load_scene

SHAPE = BevConfig().shape
T_BAD = 13  # the closed loop starts at step 10
STEPS = 6


def good_heatmap() -> np.ndarray:
    h = np.full(SHAPE, 0.5, np.float32)
    h[64, 60] = 1.0
    return h


def with_heatmap(plan: PlanOutput, **changes) -> PlanOutput:
    """The log's plan as a heatmap planner's: a heatmap, a goal in pixels and metres, modes."""
    parts = {"heatmap": good_heatmap(), "goal_px": np.array([64.0, 60.0]), "goal_m": plan.waypoints[-1, :2].copy(),
             "topk_goals_px": np.array([[64.0, 60.0], [60.0, 70.0]]), "topk_scores": np.array([1.0, 0.8])}
    parts.update(changes)
    return dataclasses.replace(plan, **parts)


def nan_waypoints(plan):
    return dataclasses.replace(plan, waypoints=np.full((20, 3), np.nan))


def inf_waypoints(plan):
    w = plan.waypoints.copy()
    w[5, 0] = np.inf
    return with_heatmap(dataclasses.replace(plan, waypoints=w))


def nan_heatmap(plan):
    h = good_heatmap()
    h[10:20, 10:20] = np.nan
    return with_heatmap(plan, heatmap=h)


def inf_heatmap(plan):
    h = good_heatmap()
    h[0, 0] = np.inf
    return with_heatmap(plan, heatmap=h)


def small_heatmap(plan):
    return with_heatmap(plan, heatmap=np.full((64, 64), 0.5, np.float32))


def stacked_heatmap(plan):
    return with_heatmap(plan, heatmap=np.full((2, *SHAPE), 0.5, np.float32))


def nan_goal(plan):
    return with_heatmap(plan, goal_m=np.array([np.nan, 1.0]), goal_px=np.array([np.nan, np.nan]))


def short_speeds(plan):
    return dataclasses.replace(plan, speeds=np.zeros(3))


def inf_speeds(plan):
    return dataclasses.replace(plan, speeds=np.full(20, np.inf))


def wrong_shape_waypoints(plan):
    return PlanOutput(waypoints=np.zeros((10, 3)))  # refused by PlanOutput: the planner raises


def nothing(plan):
    return None


FAULTS = {  # how the plan breaks -> what the fault event says
    nan_waypoints: "20 non-finite waypoints",
    inf_waypoints: "1 non-finite waypoints",
    nan_heatmap: "heatmap has 100 non-finite pixels",
    inf_heatmap: "heatmap has 1 non-finite pixels",
    small_heatmap: f"heatmap has shape (64, 64), expected {SHAPE}",
    stacked_heatmap: f"heatmap has shape (2, {SHAPE[0]}, {SHAPE[1]}), expected {SHAPE}",
    nan_goal: "goal_m is [nan, 1.0], not 2 finite numbers",
    short_speeds: "speeds of shape (3,), expected (20,)",
    inf_speeds: "non-finite speeds",
    wrong_shape_waypoints: "planner raised ValueError: waypoints must be (20, 3), got (10, 3)",
    nothing: "planner raised AttributeError",
}


class FaultyFrom(LogPlanner):
    """Follows the log (with a well-formed heatmap) until T_BAD, then returns `breaks(plan)`."""

    def __init__(self, breaks) -> None:
        super().__init__()
        self.breaks, self.name = breaks, breaks.__name__

    def plan(self, obs):
        plan = with_heatmap(super().plan(obs))
        return plan if obs.t < T_BAD else self.breaks(plan)


@pytest.fixture(scope="module")
def scene():
    return load_scene("follow-0001")


@pytest.mark.parametrize("breaks", list(FAULTS), ids=[f.__name__ for f in FAULTS])
def test_a_faulty_plan_is_an_event_the_ego_brakes_and_the_sink_keeps_recording(scene, tmp_path, breaks):
    path = tmp_path / f"{breaks.__name__}.rrd"
    planner = FaultyFrom(breaks)
    stats = record_to_file(scene, [planner], path, sim.SimConfig(num_steps=STEPS), SinkConfig(ChannelMode.COMPOSITE),
                           progress=False, target_config=target_config("M2d"))
    verdict = stats.verdicts[planner.name]
    assert not verdict.passed and verdict.failures[0].reason.value == "planner_fault"
    assert verdict.failures[0].t == T_BAD and FAULTS[breaks] in verdict.failures[0].message
    name = planner.name
    texts = [text[0] for _, text in rows_of(path, f"/{name}/events", "TextLog:text")]
    faults = [t for t in texts if t.startswith("[planner_fault]")]
    assert len(faults) == STEPS - (T_BAD - 10) and all(FAULTS[breaks] in t and "\n" not in t for t in faults)
    contents = read_contents(path)
    assert contents.rows_per_entity[f"/{name}/bev/raster"] == STEPS  # every step recorded, faulty ones too
    no_heatmap = breaks in (nan_heatmap, inf_heatmap, small_heatmap, stacked_heatmap, wrong_shape_waypoints, nothing)
    shown = T_BAD - 10 if no_heatmap else STEPS  # a broken heatmap is not drawn; a good one is, beside broken parts
    assert contents.rows_per_entity[f"/{name}/pred/heatmap"] == shown
    verify = subprocess.run([rerun_executable(), "rrd", "verify", str(path)], check=False, capture_output=True,
                            text=True)
    assert verify.returncode == 0, verify.stderr


def test_the_ego_brakes_from_the_first_faulty_step(scene):
    run = sim.run_scene(scene, FaultyFrom(inf_heatmap), sim.SimConfig(num_steps=12))
    speed = run.rollout.speed
    k = T_BAD - 10
    np.testing.assert_allclose(np.diff(speed[k:]), -0.4, atol=1e-9)  # 4 m/s^2 at 0.1 s steps
    assert np.isfinite(run.rollout.x).all() and np.isfinite(run.rollout.y).all()


def test_plan_fault_accepts_every_well_formed_plan(scene):
    plan = with_heatmap(LogPlanner().plan(Observation(scene=scene, t=20, ego=sim.initial_state(scene,
                                                                                                     sim.SimConfig()))))
    assert sim.plan_fault(plan, SHAPE) is None and sim.plan_fault(dataclasses.replace(plan, heatmap=None)) is None


@pytest.mark.parametrize("breaks", [nan_heatmap, inf_heatmap, small_heatmap, stacked_heatmap])
def test_diagnostics_of_a_faulty_heatmap_are_unavailable_not_a_crash(scene, breaks):
    ego = sim.initial_state(scene, sim.SimConfig())
    plan = breaks(with_heatmap(LogPlanner().plan(Observation(scene=scene, t=10, ego=ego))))
    assert drawable_heatmap(plan, SHAPE) is None
    d = diagnose(plan, Rasterizer(scene).rasterize(10, ego))
    assert d.heatmap_max is None and d.heatmap_entropy_nats is None and d.heatmap_modes is None
