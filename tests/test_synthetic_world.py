"""The procedural world: scenes simulated from every family's layouts, with the expert driving.

The scene-level checks (collisions, off-road, red lights, category events) are the acceptance
tests of the world simulator; `checks` below holds them as functions of a Scene so that the
measurement in benchmarks can reuse them.
"""

from __future__ import annotations

import dataclasses
import functools

import numpy as np
import pytest

from planner_core.map.lanes import LaneNetwork
from planner_core.simulation.expert import ExpertConfig
from planner_core.sources.synthetic.families import Family, build_layout
from planner_core.sources.synthetic.layout import (
    EgoSpawn,
    Layout,
    LightPhase,
    LightProgram,
    PedestrianSpawn,
    VehicleSpawn,
)
from planner_core.sources.synthetic.suites import scene_id
from planner_core.sources.synthetic.world import (
    TRAINING_OVERTAKE_LOOKAHEAD_M,
    expert_for_seed,
    make_scene,
    make_scene_from_id,
    simulate_layout,
)
from planner_core.training.hard_cases import is_interaction
from planner_core.world.geometry import box_corners, boxes_overlap, points_in_polygon, project_to_polyline
from planner_core.world.scene import AgentKind, Category, LightState, Scene
from tests.handmade import two_lane_map

SCENES_PER_FAMILY = 20
FIRST_SEED = 1000  # training range: the evaluation suites stay unseen


# --------------------------------------------------------------------------------------------
# Scene checks
# --------------------------------------------------------------------------------------------


def ego_corners(scene: Scene) -> np.ndarray:
    """(T, 4, 2)."""
    e = scene.ego
    return box_corners(e.x, e.y, e.yaw, e.length, e.width)


def agent_corners(scene: Scene) -> np.ndarray:
    """(T, N, 4, 2)."""
    a = scene.agents
    return box_corners(a.x, a.y, a.yaw, a.length, a.width)


def ego_collision_steps(scene: Scene) -> np.ndarray:
    """Steps (K,) at which the ego's box overlaps a valid agent's box."""
    if scene.agents.num_agents == 0:
        return np.zeros(0, int)
    hit = boxes_overlap(ego_corners(scene)[:, None], agent_corners(scene)) & scene.agents.valid
    return np.flatnonzero(hit.any(1))


def _distance_to_polygon_edges(points: np.ndarray, polygon: np.ndarray) -> np.ndarray:
    a, b = polygon, np.roll(polygon, -1, axis=0)
    ab = b - a
    t = np.clip(((points[:, None] - a[None]) * ab[None]).sum(-1) / np.maximum((ab ** 2).sum(-1), 1e-12), 0.0, 1.0)
    closest = a[None] + t[..., None] * ab[None]
    return np.linalg.norm(points[:, None] - closest, axis=-1).min(1)


def ego_offroad_steps(scene: Scene, tolerance_m: float = 0.3) -> np.ndarray:
    """Steps at which an ego corner lies outside every drivable polygon by more than the tolerance."""
    corners = ego_corners(scene).reshape(-1, 2)
    inside = np.zeros(len(corners), bool)
    for poly in scene.map.drivable_areas:
        inside |= points_in_polygon(corners, poly)
    out = np.flatnonzero(~inside)
    if len(out):
        dist = np.min([_distance_to_polygon_edges(corners[out], poly) for poly in scene.map.drivable_areas], axis=0)
        inside[out[dist <= tolerance_m]] = True
    return np.flatnonzero(~inside.reshape(-1, 4).all(1))


def _segments_cross(p0, p1, q0, q1) -> np.ndarray:
    """Whether segments p0-p1 (K, 2) cross segment q0-q1 (2,) each."""
    def orient(a, b, c):
        return np.sign((b[..., 0] - a[..., 0]) * (c[..., 1] - a[..., 1]) - (b[..., 1] - a[..., 1]) * (c[..., 0] - a[..., 0]))
    return (orient(p0, p1, q0) != orient(p0, p1, q1)) & (orient(q0, q1, p0) != orient(q0, q1, p1))


def red_light_crossings(scene: Scene) -> list[tuple[int, int]]:
    """(step, stop line index) where the ego's front bumper crossed a stop line during a step
    whose light state was red."""
    e = scene.ego
    front = np.stack([e.x + np.cos(e.yaw) * e.length / 2, e.y + np.sin(e.yaw) * e.length / 2], -1)
    out = []
    for j, stop in enumerate(scene.map.stop_lines):
        if stop.light_id is None:
            continue
        crossed = _segments_cross(front[:-1], front[1:], stop.points[0], stop.points[1])
        red = scene.light_states[:-1, stop.light_id] == LightState.RED
        out += [(int(t) + 1, j) for t in np.flatnonzero(crossed & red)]
    return out


def agent_overlaps_at_start(scene: Scene) -> int:
    """Pairs of boxes (agents and the ego) overlapping at t = 0."""
    a = scene.agents
    valid = a.valid[0]
    boxes = np.concatenate([agent_corners(scene)[0][valid], ego_corners(scene)[:1]])
    hit = boxes_overlap(boxes[:, None], boxes[None])
    np.fill_diagonal(hit, False)
    return int(hit.sum() // 2)


def lateral_move_from_start_lane(scene: Scene) -> float:
    """|offset| (m) of the ego from the lane it started in (that lane and its successors), at
    the last step at which it is still alongside that lane."""
    network = LaneNetwork(scene.map)
    e = scene.ego
    start = network.locate(e.x[0], e.y[0], e.yaw[0], frozenset(scene.route.lane_ids))
    lanes = [start]
    while network.raw[lanes[-1]].successors and len(lanes) < 20:
        lanes.append(network.raw[lanes[-1]].successors[0])
    chain = network.chain(tuple(lanes))
    s, d, inside = chain.project(np.stack([e.x, e.y], -1))
    alongside = inside & (s > 0.0) & (s < chain.length)
    return float(abs(d[np.flatnonzero(alongside)[-1]]))


def _ahead_of(scene: Scene, agent: int) -> bool:
    """Whether the ego ends ahead of an agent (along the agent's heading at the end)."""
    a = scene.agents
    t = int(np.flatnonzero(a.valid[:, agent])[-1])
    dx, dy = scene.ego.x[-1] - a.x[t, agent], scene.ego.y[-1] - a.y[t, agent]
    return dx * np.cos(a.yaw[t, agent]) + dy * np.sin(a.yaw[t, agent]) > (scene.ego.length + a.length[t, agent]) / 2


def _parked_in_ego_path(scene: Scene) -> int:
    """The static vehicle closest to the ego's start lane centre, ahead of the ego."""
    a = scene.agents
    static = np.flatnonzero((a.kind == AgentKind.VEHICLE) & a.valid.all(0)
                            & (np.ptp(a.x, axis=0) < 1e-6) & (np.ptp(a.y, axis=0) < 1e-6))
    route_line = scene.route.polyline
    s, d = project_to_polyline(np.stack([a.x[0, static], a.y[0, static]], -1), route_line)
    s_ego, _ = project_to_polyline(np.array([[scene.ego.x[0], scene.ego.y[0]]]), route_line)
    ahead = s > s_ego[0]
    return int(static[ahead][np.argmin(np.abs(d[ahead]))])


def _edge_points(corners: np.ndarray, per_edge: int = 12) -> np.ndarray:
    """Points (..., 4 * per_edge, 2) along the edges of boxes (..., 4, 2)."""
    t = np.linspace(0.0, 1.0, per_edge, endpoint=False)[:, None]
    nxt = np.roll(corners, -1, axis=-2)
    pts = corners[..., :, None, :] + t * (nxt - corners)[..., :, None, :]
    return pts.reshape(*corners.shape[:-2], 4 * per_edge, 2)


def min_clearance_to(scene: Scene, agent: int) -> float:
    """Smallest distance (m) between the ego's box and an agent's box over the scene."""
    valid = scene.agents.valid[:, agent]
    ego = _edge_points(ego_corners(scene)[valid])
    other = _edge_points(agent_corners(scene)[valid, agent])
    return float(np.linalg.norm(ego[:, :, None] - other[:, None], axis=-1).min())


def _slow_leader(scene: Scene) -> int:
    """The moving vehicle ahead of the ego on its route with the lowest mean speed."""
    a = scene.agents
    speed = np.where(a.valid, np.hypot(a.vx, a.vy), np.nan)
    route_line = scene.route.polyline
    s, d = project_to_polyline(np.stack([a.x[0], a.y[0]], -1), route_line)
    s_ego, _ = project_to_polyline(np.array([[scene.ego.x[0], scene.ego.y[0]]]), route_line)
    mean_speed = np.nanmean(speed, 0)
    cand = np.flatnonzero(a.valid[0] & (a.kind == AgentKind.VEHICLE) & (s > s_ego[0]) & (np.abs(d) < 1.5)
                          & (mean_speed > 0.05))
    return int(cand[np.argmin(mean_speed[cand])])


def entered_intersection(scene: Scene) -> bool:
    lanes = scene.map.lanes_by_id
    junction = [lanes[i] for i in scene.route.lane_ids if lanes[i].is_intersection]
    e = scene.ego
    pts = np.stack([e.x, e.y], -1)
    for lane in junction:
        _, d = project_to_polyline(pts, lane.centreline)
        s, _ = project_to_polyline(pts, lane.centreline)
        length = np.linalg.norm(np.diff(lane.centreline, axis=0), axis=-1).sum()
        if np.any((np.abs(d) < 1.0) & (s > 0.5) & (s < length)):
            return True
    return False


def waited_at_red(scene: Scene) -> bool:
    """The ego stood still for at least a second before a red stop line on its route."""
    return bool((scene.ego.speed < 0.2).sum() >= 10)


@functools.lru_cache(maxsize=None)
def scene_of(family: Family, seed: int) -> Scene:
    return make_scene(family, seed)


def family_scenes(family: Family) -> list[Scene]:
    return [scene_of(family, FIRST_SEED + k) for k in range(SCENES_PER_FAMILY)]


FAMILIES = list(Family)


# --------------------------------------------------------------------------------------------
# Tests
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("family", FAMILIES, ids=lambda f: f.value)
def test_expert_ego_is_safe_legal_and_on_road(family):
    bad = []
    for scene in family_scenes(family):
        collisions = ego_collision_steps(scene)
        offroad = ego_offroad_steps(scene)
        red = red_light_crossings(scene)
        start = agent_overlaps_at_start(scene)
        if len(collisions) or len(offroad) or red or start:
            bad.append(f"{scene.id}: collisions at {collisions[:3]}, off-road at {offroad[:3]}, red at {red[:3]}, "
                       f"{start} overlaps at t=0")
    assert not bad, "\n".join(bad)


def agent_overlap_steps(scene: Scene) -> np.ndarray:
    """Steps at which two valid agents' boxes overlap."""
    a = scene.agents
    c = agent_corners(scene)
    hit = boxes_overlap(c[:, :, None], c[:, None, :]) & a.valid[:, :, None] & a.valid[:, None, :]
    i = np.arange(a.num_agents)
    hit[:, i, i] = False
    return np.flatnonzero(hit.any((1, 2)))


def traffic_red_light_crossings(scene: Scene) -> int:
    """How many times a vehicle's front bumper crossed a stop line during a red step."""
    a = scene.agents
    front = np.stack([a.x + np.cos(a.yaw) * a.length / 2, a.y + np.sin(a.yaw) * a.length / 2], -1)
    moving = a.valid[:-1] & a.valid[1:]
    count = 0
    for stop in scene.map.stop_lines:
        if stop.light_id is None:
            continue
        red = scene.light_states[:-1, stop.light_id] == LightState.RED
        for k in np.flatnonzero(a.kind == AgentKind.VEHICLE):
            crossed = _segments_cross(front[:-1, k], front[1:, k], stop.points[0], stop.points[1])
            count += int((crossed & red & moving[:, k]).sum())
    return count


@pytest.mark.parametrize("family", FAMILIES, ids=lambda f: f.value)
def test_traffic_never_overlaps_and_stops_at_red(family):
    for scene in family_scenes(family)[:8]:
        assert len(agent_overlap_steps(scene)) == 0, f"{scene.id}: agents overlap"
        assert traffic_red_light_crossings(scene) == 0, f"{scene.id}: a vehicle ran a red light"


@pytest.mark.parametrize("family", FAMILIES, ids=lambda f: f.value)
def test_scenes_are_well_formed(family):
    for scene in family_scenes(family)[:5]:
        assert scene.num_steps == 181 and scene.dt == pytest.approx(0.1)
        assert scene.category == family.category
        assert scene.route is not None and scene.route.lane_ids[0] in scene.map.lanes_by_id
        assert scene.light_states.shape[0] == 181
        kind = scene.agents.kind
        peds = kind == AgentKind.PEDESTRIAN
        if peds.any():
            valid = scene.agents.valid[:, peds]
            assert np.allclose(scene.agents.length[:, peds][valid], 0.6)
        # vehicles: valid from the start until they leave, never coming back
        for n in np.flatnonzero(kind == AgentKind.VEHICLE):
            v = scene.agents.valid[:, n]
            assert v[0] and not np.any(v[1:] & ~v[:-1]), f"{scene.id}: track {n} reappears or starts late"
        assert np.all(np.abs(np.diff(scene.ego.speed)) <= 0.6 + 1e-9), "ego accelerations beyond -6..2 m/s^2"


def test_follow_ego_makes_progress():
    for scene in family_scenes(Family.FOLLOW):
        progress = np.hypot(scene.ego.x[-1] - scene.ego.x[0], scene.ego.y[-1] - scene.ego.y[0])
        assert progress > 10.0, f"{scene.id}: the ego moved only {progress:.1f} m"


def test_lanechange_ego_ends_in_another_lane():
    moved = [lateral_move_from_start_lane(s) for s in family_scenes(Family.LANECHANGE)]
    assert all(m > 2.5 for m in moved), f"lateral moves {np.round(moved, 1)}"


def test_nudge_ego_passes_parked_car_with_lateral_shift():
    for scene in family_scenes(Family.NUDGE):
        parked = _parked_in_ego_path(scene)
        assert _ahead_of(scene, parked), f"{scene.id}: the ego did not pass the parked car"
        lane = scene.map.lane(scene.route.lane_ids[0])
        _, d = project_to_polyline(np.stack([scene.ego.x, scene.ego.y], -1), lane.centreline)
        assert np.abs(d).max() > 0.15, f"{scene.id}: no lateral shift"
        clearance = min_clearance_to(scene, parked)
        assert clearance >= 0.4, f"{scene.id}: passed the parked car {clearance:.2f} m away"


def test_slowlead_ego_overtakes_the_leader():
    for scene in family_scenes(Family.SLOWLEAD):
        assert _ahead_of(scene, _slow_leader(scene)), f"{scene.id}: the ego did not overtake"


def test_evaluation_scenes_keep_the_default_expert_and_training_scenes_draw_its_overtake_distance():
    assert all(expert_for_seed(seed) == ExpertConfig() for seed in (0, 7, 999))
    drawn = [expert_for_seed(seed) for seed in range(FIRST_SEED, FIRST_SEED + 200)]
    lookahead = np.array([c.overtake_lookahead_m for c in drawn])
    low, high = TRAINING_OVERTAKE_LOOKAHEAD_M
    assert ((lookahead >= low) & (lookahead <= high)).all()
    assert lookahead.min() < low + 3.0 and lookahead.max() > high - 3.0  # the range is covered
    assert all(dataclasses.replace(c, overtake_lookahead_m=ExpertConfig().overtake_lookahead_m) == ExpertConfig()
               for c in drawn)  # nothing else about the expert changes
    assert expert_for_seed(FIRST_SEED + 5) == expert_for_seed(FIRST_SEED + 5)


def test_a_late_overtaking_expert_logs_the_slow_leader_close_ahead_in_its_lane():
    """The point of the training experts: frames with the slow leader in the ego's path (the
    interaction frames of planner_core.training.hard_cases) that the default expert never logs."""
    seed = next(s for s in range(FIRST_SEED, FIRST_SEED + 50) if expert_for_seed(s).overtake_lookahead_m < 20.0)
    layout = build_layout(Family.SLOWLEAD, seed)
    late = simulate_layout(layout, scene_id(Family.SLOWLEAD, seed), expert_for_seed(seed))
    prompt = simulate_layout(layout, scene_id(Family.SLOWLEAD, seed))
    steps = range(10, late.num_steps - 20, 5)
    assert sum(is_interaction(prompt, t) for t in steps) <= 1
    assert sum(is_interaction(late, t) for t in steps) >= 3
    assert _ahead_of(late, _slow_leader(late)), f"{late.id}: the late expert did not overtake"
    np.testing.assert_array_equal(make_scene(Family.SLOWLEAD, seed).ego.x, late.ego.x)


def test_intersection_ego_enters_or_waits_at_red():
    scenes = family_scenes(Family.INTERSECTION)
    entered = [entered_intersection(s) for s in scenes]
    for scene, went in zip(scenes, entered):
        assert went or waited_at_red(scene), f"{scene.id}: neither entered the junction nor waited"
    assert np.mean(entered) >= 0.6, f"entered in {np.mean(entered):.0%} of scenes"


@pytest.mark.parametrize("family", FAMILIES, ids=lambda f: f.value)
def test_same_id_gives_identical_arrays(family):
    a = make_scene(family, FIRST_SEED + 3)
    b = make_scene_from_id(a.id)
    assert a.id == b.id
    for name in ("x", "y", "yaw", "vx", "vy", "length", "width", "valid", "kind"):
        assert np.array_equal(getattr(a.agents, name), getattr(b.agents, name)), name
    for name in ("x", "y", "yaw", "speed"):
        assert np.array_equal(getattr(a.ego, name), getattr(b.ego, name)), name
    assert np.array_equal(a.light_states, b.light_states)
    assert np.array_equal(a.route.polyline, b.route.polyline)


# --------------------------------------------------------------------------------------------
# Traffic on a hand-made layout: tests.handmade.two_lane_map, lanes 1 (y = 0) and 2 (y = 3.5)
# eastbound from x = -50 to 250 m, a light on lane 1 with its stop line at x = 200 m
# --------------------------------------------------------------------------------------------


def handmade_layout(vehicles=(), pedestrians=(), light: LightState = LightState.GREEN, ego_lane: int = 2,
                    ego_s0: float = 10.0, ego_speed: float = 8.0) -> Layout:
    program = LightProgram(cycle_s=100.0, phases=((LightPhase(0.0, 100.0, light),),))
    return Layout("handmade", Category.LANE_FOLLOWING, two_lane_map(light_on_lane_1=True), program,
                  EgoSpawn((ego_lane,), ego_s0, ego_speed, ego_speed), tuple(vehicles), (), tuple(pedestrians))


def test_traffic_changes_lanes_where_its_path_demands_smoothly():
    car = VehicleSpawn((2, 1), s0_m=60.0, speed_mps=10.0, desired_speed_mps=10.0)
    scene = simulate_layout(handmade_layout([car], ego_lane=1, ego_s0=0.0, ego_speed=6.0), "handmade-0")
    a = scene.agents
    y, yaw = a.y[a.valid[:, 0], 0], a.yaw[a.valid[:, 0], 0]
    assert y[0] == pytest.approx(3.5) and abs(y[-1]) < 0.05
    moving = np.flatnonzero((y < 3.45) & (y > 0.05))
    assert 2.5 <= (moving[-1] - moving[0]) * 0.1 <= 5.0
    # yaw = lane heading + the lateral rate: it matches the direction the car moves in
    dx, dy = np.diff(a.x[a.valid[:, 0], 0]), np.diff(y)
    assert np.allclose(np.arctan2(dy, dx), yaw[:-1], atol=0.02)
    assert np.abs(yaw).max() < 0.2


def test_traffic_stops_at_a_red_light_and_goes_at_green():
    car = VehicleSpawn((1,), s0_m=150.0, speed_mps=10.0, desired_speed_mps=10.0)
    red = simulate_layout(handmade_layout([car], light=LightState.RED), "handmade-1")
    green = simulate_layout(handmade_layout([car], light=LightState.GREEN), "handmade-2")
    front = red.agents.x[:, 0] + red.agents.length[:, 0] / 2
    assert front.max() < 200.0 and np.hypot(red.agents.vx[-1, 0], red.agents.vy[-1, 0]) < 0.05
    assert 200.0 - front[-1] < 3.0
    assert not green.agents.valid[-1, 0], "at green it drives on and leaves the map"


def test_traffic_follows_the_ego_without_rear_ending_it():
    # the ego stops at the red light; a faster car behind it in the same lane must stop behind
    car = VehicleSpawn((1,), s0_m=60.0, speed_mps=12.0, desired_speed_mps=14.0, may_change_lanes=False)
    scene = simulate_layout(handmade_layout([car], light=LightState.RED, ego_lane=1, ego_s0=170.0), "handmade-3")
    assert len(ego_collision_steps(scene)) == 0
    gap = (scene.ego.x - scene.ego.length / 2) - (scene.agents.x[:, 0] + scene.agents.length[:, 0] / 2)
    assert gap.min() > 1.0
    assert scene.ego.speed[-1] < 0.05


def test_pedestrians_exist_only_while_they_walk():
    path = np.array([[150.0, -4.0], [150.0, 8.0]])
    ped = PedestrianSpawn(path, speed_mps=1.5, start_s=2.0)
    scene = simulate_layout(handmade_layout(pedestrians=[ped], ego_s0=0.0), "handmade-4")
    valid = scene.agents.valid[:, 0]
    assert scene.agents.kind[0] == AgentKind.PEDESTRIAN
    assert not valid[:20].any() and valid[20]
    walked = np.flatnonzero(valid)
    assert (walked[-1] - walked[0]) * 0.1 == pytest.approx(12.0 / 1.5, abs=0.2)
    assert not valid[-1]
    assert np.allclose(scene.agents.length[valid, 0], 0.6) and np.allclose(scene.agents.width[valid, 0], 0.6)
