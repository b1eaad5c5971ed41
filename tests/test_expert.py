"""The expert driver on hand-built worlds, and the ExpertPlanner in closed loop on generated scenes.

Hand-built worlds: straight eastbound lanes 3.5 m wide from x = -50 to 600 m, lane 1 at y = 0
and (two-lane roads) lane 2 at y = 3.5, optionally a light on lane 1 with its stop line at
x = 200 m.
"""

from __future__ import annotations

import numpy as np
import pytest

from planner_core.map.lanes import LaneNetwork
from planner_core.models.base import NUM_WAYPOINTS, Observation
from planner_core.models.expert import ExpertPlanner
from planner_core.simulation.controls import LateralParams, lateral_step
from planner_core.simulation.expert import Expert, ExpertError, Manoeuvre, WorldView
from planner_core.sources.synthetic.families import Family
from planner_core.sources.synthetic.world import make_scene
from planner_core.world.geometry import box_corners, boxes_overlap, local_to_world, wrap_angle
from planner_core.world.scene import AgentKind, AgentStates, EgoState, LightState, MapData, Route, StopLine
from tests.handmade import straight_lane

DT = 0.1
EGO_LENGTH, EGO_WIDTH = 4.8, 1.9
STOP_LINE_X = 200.0


def agents(*boxes: tuple[float, float, float, float], kind: AgentKind = AgentKind.VEHICLE,
           size: tuple[float, float] = (4.6, 1.9)) -> AgentStates:
    """Agents from (x, y, yaw, speed) tuples, all of one kind and size."""
    a = np.array(boxes, dtype=np.float64).reshape(-1, 4)
    n = len(a)
    return AgentStates(a[:, 0], a[:, 1], a[:, 2], a[:, 3] * np.cos(a[:, 2]), a[:, 3] * np.sin(a[:, 2]),
                       np.full(n, size[0]), np.full(n, size[1]), np.ones(n, bool), np.full(n, kind, np.int8),
                       np.arange(n, dtype=np.int64))


def view(network: LaneNetwork, pose, speed: float, others: AgentStates | None = None, light: LightState | None = None,
         route: tuple[int, ...] = (1,), desired: float = 12.0) -> WorldView:
    lights = np.array([] if light is None else [light], np.int8)
    return WorldView(network, Route(route, network.lanes[route[0]].points), tuple(float(v) for v in pose),
                     float(speed), EGO_LENGTH, EGO_WIDTH, others if others is not None else AgentStates.empty(), lights,
                     desired)


def drive(network: LaneNetwork, pose, speed: float, steps: int, others=None, light=None, route=(1,),
          desired: float = 12.0) -> tuple[np.ndarray, np.ndarray]:
    """The expert in a tiny closed loop on a static world: poses (steps + 1, 3), speeds (steps + 1,)."""
    expert = Expert()
    poses, speeds = [tuple(pose)], [speed]
    for _ in range(steps):
        plan = expert.plan(view(network, poses[-1], speeds[-1], others, light, route, desired))
        poses.append(tuple(plan.poses[0]))
        speeds.append(float(plan.speeds[0]))
    return np.array(poses), np.array(speeds)


ROAD_END_X = 600.0


def road_map(two_lanes: bool = True, light: bool = False) -> MapData:
    lane1 = straight_lane(1, 0.0, x1=ROAD_END_X, left_neighbour=2 if two_lanes else None, light_id=0 if light else None)
    lanes = (lane1, straight_lane(2, 3.5, x1=ROAD_END_X, right_neighbour=1)) if two_lanes else (lane1,)
    top = 5.25 if two_lanes else 1.75
    drivable = np.array([[-50.0, -1.75], [ROAD_END_X, -1.75], [ROAD_END_X, top], [-50.0, top]])
    stops = (StopLine(np.array([[STOP_LINE_X, 1.75], [STOP_LINE_X, -1.75]]), lane_id=1, light_id=0),) if light else ()
    return MapData(lanes=lanes, drivable_areas=(drivable,), stop_lines=stops)


@pytest.fixture(scope="module")
def network() -> LaneNetwork:
    return LaneNetwork(road_map())


@pytest.fixture(scope="module")
def one_lane() -> LaneNetwork:
    return LaneNetwork(road_map(two_lanes=False))


@pytest.fixture(scope="module")
def signal_network() -> LaneNetwork:
    return LaneNetwork(road_map(two_lanes=False, light=True))


def test_plan_has_twenty_poses_ahead_at_the_planned_speeds(network):
    plan = Expert().plan(view(network, (0.0, 0.0, 0.0), 10.0))
    assert plan.poses.shape == (NUM_WAYPOINTS, 3) and plan.speeds.shape == (NUM_WAYPOINTS,)
    steps = np.diff(np.concatenate([[0.0], plan.poses[:, 0]]))
    assert np.all(steps > 0.9) and np.all(steps < 1.2)  # about 10 m/s for 0.1 s
    assert np.allclose(plan.poses[:, 1], 0.0, atol=1e-6) and np.allclose(plan.poses[:, 2], 0.0, atol=1e-6)
    assert np.all(np.abs(np.diff(np.concatenate([[10.0], plan.speeds]))) <= 0.2 + 1e-9)  # <= 2 m/s^2


def test_same_view_gives_the_same_plan(network):
    v = view(network, (10.0, 0.3, 0.02), 8.0, agents((40.0, 0.0, 0.0, 5.0)))
    a, b = Expert().plan(v), Expert().plan(v)
    assert np.array_equal(a.poses, b.poses) and np.array_equal(a.speeds, b.speeds)


def test_stops_behind_a_stopped_car_with_a_gap(one_lane):
    car_x = 70.0
    poses, speeds = drive(one_lane, (0.0, 0.0, 0.0), 10.0, 150, agents((car_x, 0.0, 0.0, 0.0)))
    gap = car_x - 4.6 / 2 - (poses[-1, 0] + EGO_LENGTH / 2)
    assert speeds[-1] < 0.05
    assert 1.5 < gap < 6.0, f"stopped {gap:.2f} m behind the car"
    assert np.all(np.diff(speeds) >= -0.6 - 1e-9)  # never harder than 6 m/s^2


def test_stops_at_a_red_stop_line(signal_network):
    poses, speeds = drive(signal_network, (120.0, 0.0, 0.0), 12.0, 150, light=LightState.RED)
    front = poses[:, 0] + EGO_LENGTH / 2
    assert front.max() < STOP_LINE_X, "crossed the red stop line"
    assert STOP_LINE_X - front[-1] < 4.0 and speeds[-1] < 0.05
    assert np.all(np.diff(speeds) >= -0.6 - 1e-9)


def test_proceeds_on_green(signal_network):
    poses, speeds = drive(signal_network, (120.0, 0.0, 0.0), 12.0, 120, light=LightState.GREEN)
    assert poses[-1, 0] + EGO_LENGTH / 2 > STOP_LINE_X + 20.0
    assert speeds.min() > 11.5


def test_yellow_stops_when_it_comfortably_can_and_goes_otherwise(signal_network):
    far = Expert().plan(view(signal_network, (130.0, 0.0, 0.0), 12.0, light=LightState.YELLOW))  # 67.6 m to go
    near = Expert().plan(view(signal_network, (185.0, 0.0, 0.0), 12.0, light=LightState.YELLOW))  # 12.6 m to go
    assert far.speeds[-1] < 12.0 - 2.0, "should brake for a yellow it can stop for"
    assert near.speeds[-1] > 11.5, "should go through a yellow it cannot stop for comfortably"


def test_keeps_the_lane_centre(network):
    poses, _ = drive(network, (0.0, 0.8, 0.0), 10.0, 80)
    y = poses[:, 1]
    assert abs(y[-1]) < 0.05
    assert y.min() > -0.1, "overshoots the centre"
    assert np.all(np.abs(wrap_angle(poses[:, 2])) < 0.2)


def test_nudges_around_a_parked_car_with_clearance_and_returns(network):
    # a car parked on the right, reaching 0.6 m into lane 1 (its right boundary is y = -1.75)
    parked_y = -1.75 + 0.6 - 1.9 / 2
    parked = agents((80.0, parked_y, 0.0, 0.0))
    poses, speeds = drive(network, (0.0, 0.0, 0.0), 10.0, 170, parked)
    ego = box_corners(poses[:, 0], poses[:, 1], poses[:, 2], EGO_LENGTH, EGO_WIDTH)
    car = box_corners(80.0, parked_y, 0.0, 4.6, 1.9)
    assert poses[-1, 0] > 80.0 + 10.0, "did not pass the parked car"
    assert not boxes_overlap(ego, car[None], margin=0.4).any(), "passed closer than 0.4 m"
    alongside = np.abs(poses[:, 0] - 80.0) < (EGO_LENGTH + 4.6) / 2
    assert poses[alongside, 1].min() > 0.15, "no lateral shift while passing"
    assert poses[alongside, 1].max() < 1.75 - EGO_WIDTH / 2 + 0.5 + 1e-6, "left its lane by more than the allowance"
    assert speeds[alongside].max() < 10.0 - 1.0, "did not slow down while passing"
    assert abs(poses[-1, 1]) < 0.1, "did not return to the lane centre"


def test_changes_lanes_for_its_route_in_three_to_five_seconds(network):
    poses, _ = drive(network, (0.0, 0.0, 0.0), 10.0, 100, route=(1, 2))
    y = poses[:, 1]
    assert abs(y[-1] - 3.5) < 0.05
    moving = np.flatnonzero((y > 0.05) & (y < 3.45))
    duration = (moving[-1] - moving[0]) * DT
    assert 2.5 <= duration <= 5.5, f"lane change took {duration:.1f} s"
    assert y.max() < 3.5 + 0.1, "overshoots the target lane"


def test_waits_for_a_gap_before_changing_lanes(network):
    beside = agents((0.0, 3.5, 0.0, 10.0))  # a car right beside the ego in the target lane
    plan = Expert().plan(view(network, (0.0, 0.0, 0.0), 10.0, beside, route=(1, 2)))
    assert plan.manoeuvre == Manoeuvre.WAIT_FOR_GAP and plan.target_lane_id == 1


def test_overtakes_a_very_slow_leader_when_the_next_lane_is_free(network):
    plan = Expert().plan(view(network, (0.0, 0.0, 0.0), 10.0, agents((30.0, 0.0, 0.0, 2.0))))
    assert plan.manoeuvre == Manoeuvre.OVERTAKE and plan.target_lane_id == 2


def test_stops_for_a_pedestrian_in_its_path(one_lane):
    ped = agents((50.0, 0.5, np.pi / 2, 0.0), kind=AgentKind.PEDESTRIAN, size=(0.6, 0.6))
    poses, speeds = drive(one_lane, (0.0, 0.0, 0.0), 10.0, 120, ped)
    assert speeds[-1] < 0.05
    assert poses[:, 0].max() + EGO_LENGTH / 2 < 50.0 - 0.3 - 1.0


def test_yields_to_a_pedestrian_about_to_walk_into_its_lane(network):
    walking = agents((45.0, -3.5, np.pi / 2, 1.4), kind=AgentKind.PEDESTRIAN, size=(0.6, 0.6))
    clear = agents((45.0, -3.5, -np.pi / 2, 1.4), kind=AgentKind.PEDESTRIAN, size=(0.6, 0.6))  # walking away
    towards = Expert().plan(view(network, (20.0, 0.0, 0.0), 8.0, walking))
    away = Expert().plan(view(network, (20.0, 0.0, 0.0), 8.0, clear))
    assert towards.speeds[-1] < away.speeds[-1] - 1.0


def test_lateral_controller_settles_without_overshoot():
    p = LateralParams()
    error, slope, trace = -3.5, 0.0, []
    for _ in range(1000):  # 10 s at 10 m/s, in steps of 0.1 m
        error, slope = lateral_step(error, slope, 10.0, 0.1, p)
        trace.append(error)
    trace = np.array(trace)
    assert abs(trace[-1]) < 0.01 and trace.max() <= 1e-9


def test_expert_planner_needs_a_map_and_a_route():
    scene = make_scene(Family.FOLLOW, 1000)
    with pytest.raises(ExpertError, match=scene.id):
        ExpertPlanner().reset(scene.replace(route=None))
    with pytest.raises(ExpertError, match="lane map"):
        ExpertPlanner().reset(scene.replace(map=MapData(), route=None, light_states=scene.light_states))


@pytest.mark.parametrize("family", list(Family), ids=lambda f: f.value)
def test_expert_planner_in_closed_loop_on_logged_agents_is_collision_free(family):
    scene = make_scene(family, 1001)
    planner = ExpertPlanner()
    planner.reset(scene)
    t0 = 10
    ego = EgoState.from_log(scene.ego, t0, 10)
    a = scene.agents
    for t in range(t0, scene.num_steps - NUM_WAYPOINTS):
        out = planner.plan(Observation(scene=scene, t=t, ego=ego))
        assert out.waypoints.shape == (NUM_WAYPOINTS, 3) and out.heatmap is None
        ego_box = box_corners(ego.x, ego.y, ego.yaw, scene.ego.length, scene.ego.width)
        others = box_corners(a.x[t], a.y[t], a.yaw[t], a.length[t], a.width[t])
        hit = boxes_overlap(ego_box[None], others) & a.valid[t]
        assert not hit.any(), f"{scene.id}: collision at step {t}"
        x, y = local_to_world(ego.pose, out.waypoints[0, :2])
        ego = ego.advanced(float(x), float(y), float(wrap_angle(ego.yaw + out.waypoints[0, 2])), float(out.speeds[0]))
    assert np.hypot(ego.x - scene.ego.x[t0], ego.y - scene.ego.y[t0]) > 5.0


def test_expert_planner_waypoints_are_in_the_ego_frame():
    scene = make_scene(Family.FOLLOW, 1000)
    planner = ExpertPlanner()
    planner.reset(scene)
    ego = EgoState.from_log(scene.ego, 10, 10)
    out = planner.plan(Observation(scene=scene, t=10, ego=ego))
    # about the current speed straight ahead, little sideways
    assert out.waypoints[0, 0] == pytest.approx(ego.speed * DT, abs=0.05)
    assert abs(out.waypoints[0, 1]) < 0.05 and abs(out.waypoints[-1, 2]) < 0.2
    assert np.all(np.diff(out.waypoints[:, 0]) >= 0.0)
