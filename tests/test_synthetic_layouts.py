"""Procedural layouts: map geometry and topology, spawns, signal plans, scene ids and suites."""

from __future__ import annotations

import dataclasses
import functools

import numpy as np
import pytest

from planner_core.sources.synthetic import roads
from planner_core.sources.synthetic.families import SCENE_DT_S, SCENE_STEPS, Family, LayoutError, build_layout
from planner_core.sources.synthetic.layout import Layout
from planner_core.sources.synthetic.suites import (
    EVAL_SEEDS,
    SUITES,
    TRAIN_SEEDS,
    SceneIdError,
    SuiteIdError,
    SyntheticSceneId,
    example_ids,
    family_category,
    is_training_seed,
    parse_scene_id,
    suite_ids,
)
from planner_core.world.geometry import (
    box_corners,
    boxes_overlap,
    interpolate_polyline,
    points_in_polygon,
    polyline_arclength,
    project_to_polyline,
    wrap_angle,
)
from planner_core.world.scene import EgoTrack, LightState, Route, Scene, Tracks

FAMILIES = tuple(Family)
SEEDS = tuple(range(20))
CASES = [(f, s) for f in FAMILIES for s in SEEDS]
CASE_IDS = [f"{f.value}-{s:04d}" for f, s in CASES]


@functools.lru_cache(maxsize=None)
def layout_of(family: Family, seed: int) -> Layout:
    return build_layout(family, seed)


def lane_length(lane) -> float:
    return float(polyline_arclength(lane.centreline)[-1])


def lane_widths(lane) -> np.ndarray:
    return np.linalg.norm(lane.left_boundary - lane.right_boundary, axis=-1)


def start_heading(line: np.ndarray) -> float:
    d = line[1] - line[0]
    return float(np.arctan2(d[1], d[0]))


def end_heading(line: np.ndarray) -> float:
    d = line[-1] - line[-2]
    return float(np.arctan2(d[1], d[0]))


def assert_valid_chain(layout: Layout, lane_ids: tuple[int, ...]) -> None:
    lanes = layout.map.lanes_by_id
    for prev, nxt in zip(lane_ids[:-1], lane_ids[1:]):
        lane = lanes[prev]
        assert nxt in lane.successors or nxt in (lane.left_neighbour, lane.right_neighbour), (prev, nxt)


def route_length_ahead(layout: Layout, lane_ids: tuple[int, ...], s0: float) -> float:
    """Distance along a lane path from s0, counting a lane change as progress along the new lane."""
    lanes = layout.map.lanes_by_id
    total = lane_length(lanes[lane_ids[0]]) - s0
    for prev, nxt in zip(lane_ids[:-1], lane_ids[1:]):
        total += lane_length(lanes[nxt])
        if nxt not in lanes[prev].successors:
            total -= lane_length(lanes[prev])  # the neighbour runs alongside the lane left
    return total


def initial_boxes(layout: Layout) -> np.ndarray:
    """(N, 4, 2) corners of the ego, the moving and parked vehicles and the pedestrians already
    walking at t = 0."""
    lanes = layout.map.lanes_by_id
    boxes = []
    movers = [(layout.ego.route, layout.ego.s0_m, layout.ego.length_m, layout.ego.width_m)]
    movers += [(v.lane_path, v.s0_m, v.length_m, v.width_m) for v in layout.vehicles]
    for path, s0, length, width in movers:
        p, yaw = interpolate_polyline(lanes[path[0]].centreline, np.array([s0]))
        boxes.append(box_corners(p[0, 0], p[0, 1], yaw[0], length, width))
    boxes += [box_corners(p.x, p.y, p.yaw, p.length_m, p.width_m) for p in layout.parked]
    boxes += [box_corners(p.path[0, 0], p.path[0, 1], start_heading(p.path), 0.6, 0.6)
              for p in layout.pedestrians if p.start_s == 0.0]
    return np.stack(boxes)


def ego_pose(layout: Layout) -> tuple[float, float, float]:
    lane = layout.map.lanes_by_id[layout.ego.route[0]]
    p, yaw = interpolate_polyline(lane.centreline, np.array([layout.ego.s0_m]))
    return float(p[0, 0]), float(p[0, 1]), float(yaw[0])


def assert_same(a, b, where: str = "layout") -> None:
    if dataclasses.is_dataclass(a):
        assert type(a) is type(b), where
        for f in dataclasses.fields(a):
            assert_same(getattr(a, f.name), getattr(b, f.name), f"{where}.{f.name}")
    elif isinstance(a, np.ndarray):
        assert isinstance(b, np.ndarray) and a.dtype == b.dtype and np.array_equal(a, b), where
    elif isinstance(a, (tuple, list)):
        assert len(a) == len(b), where
        for i, (x, y) in enumerate(zip(a, b)):
            assert_same(x, y, f"{where}[{i}]")
    else:
        assert a == b, where


# ------------------------------------------------------------------------------------------
# Map geometry and topology, every family
# ------------------------------------------------------------------------------------------


@pytest.mark.parametrize("family,seed", CASES, ids=CASE_IDS)
def test_layout_makes_a_valid_scene(family: Family, seed: int) -> None:
    layout = layout_of(family, seed)
    assert layout.family == family.value and layout.category == family.category
    x, y, yaw = ego_pose(layout)
    ego = EgoTrack(*(np.full(SCENE_STEPS, v) for v in (x, y, yaw, layout.ego.speed_mps)))
    lanes = layout.map.lanes_by_id
    polyline = np.concatenate([lanes[i].centreline for i in layout.ego.route])
    scene = Scene(f"{family.value}-{seed:04d}", "synthetic", layout.category, SCENE_DT_S, layout.map,
                  Tracks.empty(SCENE_STEPS), ego, Route(layout.ego.route, polyline),
                  layout.lights.states(SCENE_STEPS, SCENE_DT_S))
    assert scene.num_steps == SCENE_STEPS
    assert len({lane.id for lane in layout.map.lanes}) == len(layout.map.lanes)
    assert all(isinstance(lane.id, int) for lane in layout.map.lanes)


@pytest.mark.parametrize("family,seed", CASES, ids=CASE_IDS)
def test_lane_geometry_is_consistent(family: Family, seed: int) -> None:
    layout = layout_of(family, seed)
    lanes = layout.map.lanes_by_id
    for lane in layout.map.lanes:
        widths = lane_widths(lane)
        assert widths.min() >= 3.0 - 1e-6 and widths.max() <= 3.8 + 1e-6, (lane.id, widths.min(), widths.max())
        spacing = np.linalg.norm(np.diff(lane.centreline, axis=0), axis=-1)
        assert spacing.max() <= 1.0 + 1e-6 and spacing.min() >= 0.2, (lane.id, spacing.min(), spacing.max())
        # the centreline runs midway between its boundaries
        np.testing.assert_allclose(lane.centreline, (lane.left_boundary + lane.right_boundary) / 2, atol=1e-6)
        # left is left: the left boundary lies on the positive side of the driving direction
        _, d = project_to_polyline(lane.left_boundary[::10], lane.centreline)
        assert (d > 0).all(), lane.id
        for succ_id in lane.successors:
            succ = lanes[succ_id]
            assert np.linalg.norm(succ.centreline[0] - lane.centreline[-1]) < 0.01, (lane.id, succ_id)
            assert np.linalg.norm(succ.left_boundary[0] - lane.left_boundary[-1]) < 0.01, (lane.id, succ_id)
            turn = wrap_angle(start_heading(succ.centreline) - end_heading(lane.centreline))
            assert abs(turn) < 0.06, (lane.id, succ_id, turn)


@pytest.mark.parametrize("family,seed", CASES, ids=CASE_IDS)
def test_neighbours_are_parallel_at_lane_width_spacing(family: Family, seed: int) -> None:
    layout = layout_of(family, seed)
    lanes = layout.map.lanes_by_id
    for lane in layout.map.lanes:
        for other_id, side in ((lane.left_neighbour, 1.0), (lane.right_neighbour, -1.0)):
            if other_id is None:
                continue
            other = lanes[other_id]
            assert (other.right_neighbour if side > 0 else other.left_neighbour) == lane.id
            expected = (lane_widths(lane).mean() + lane_widths(other).mean()) / 2.0
            _, d = project_to_polyline(other.centreline[1:-1:5], lane.centreline)
            np.testing.assert_allclose(d, side * expected, atol=0.02, err_msg=f"lanes {lane.id}, {other_id}")
            # same direction: headings agree
            _, h_lane = interpolate_polyline(lane.centreline, np.array([lane_length(lane) / 2]))
            _, h_other = interpolate_polyline(other.centreline, np.array([lane_length(other) / 2]))
            assert abs(wrap_angle(h_lane[0] - h_other[0])) < 0.05


@pytest.mark.parametrize("family,seed", CASES, ids=CASE_IDS)
def test_every_lane_lies_on_the_drivable_area(family: Family, seed: int) -> None:
    layout = layout_of(family, seed)
    points = np.concatenate([
        np.concatenate([line[::6], line[-1:]])
        for lane in layout.map.lanes for line in (lane.left_boundary, lane.right_boundary, lane.centreline)
    ])
    inside = np.zeros(len(points), bool)
    for polygon in layout.map.drivable_areas:
        lo, hi = polygon.min(0), polygon.max(0)
        candidates = ~inside & (points >= lo).all(1) & (points <= hi).all(1)
        if candidates.any():
            inside[candidates] = points_in_polygon(points[candidates], polygon)
    assert inside.all(), points[~inside][:5]


# ------------------------------------------------------------------------------------------
# Spawns
# ------------------------------------------------------------------------------------------


@pytest.mark.parametrize("family,seed", CASES, ids=CASE_IDS)
def test_routes_are_valid_and_long_enough(family: Family, seed: int) -> None:
    layout = layout_of(family, seed)
    assert_valid_chain(layout, layout.ego.route)
    assert 0.0 <= layout.ego.s0_m <= lane_length(layout.map.lanes_by_id[layout.ego.route[0]])
    assert route_length_ahead(layout, layout.ego.route, layout.ego.s0_m) >= 300.0
    assert 0.0 <= layout.ego.speed_mps <= layout.ego.desired_speed_mps <= 15.0 + 1e-9
    for vehicle in layout.vehicles:
        assert_valid_chain(layout, vehicle.lane_path)
        assert 0.0 <= vehicle.s0_m <= lane_length(layout.map.lanes_by_id[vehicle.lane_path[0]])
        assert vehicle.speed_mps >= 0.0 and vehicle.desired_speed_mps > 0.0


@pytest.mark.parametrize("family,seed", CASES, ids=CASE_IDS)
def test_initial_boxes_do_not_overlap(family: Family, seed: int) -> None:
    boxes = initial_boxes(layout_of(family, seed))
    overlap = boxes_overlap(boxes[:, None], boxes[None, :], margin=0.3)
    np.fill_diagonal(overlap, False)
    assert not overlap.any(), np.argwhere(overlap)[:3]


@pytest.mark.parametrize("family,seed", CASES, ids=CASE_IDS)
def test_leaders_in_the_same_lane_start_at_a_safe_headway(family: Family, seed: int) -> None:
    layout = layout_of(family, seed)
    lanes = layout.map.lanes_by_id
    movers = [(layout.ego.route, layout.ego.s0_m, layout.ego.speed_mps, layout.ego.length_m)]
    movers += [(v.lane_path, v.s0_m, v.speed_mps, v.length_m) for v in layout.vehicles]
    for path, s0, speed, length in movers:
        offsets, station = {path[0]: -s0}, lane_length(lanes[path[0]]) - s0
        for prev, nxt in zip(path[:-1], path[1:]):
            if nxt not in lanes[prev].successors:
                break
            offsets[nxt] = station
            station += lane_length(lanes[nxt])
        for other_path, other_s0, _, other_length in movers:
            ahead = offsets.get(other_path[0], -np.inf) + other_s0
            if other_path is path or ahead <= 0:
                continue
            assert ahead - (length + other_length) / 2 >= 2.0 * speed + 6.0 - 1e-6, (path, other_path)


def test_same_seed_gives_identical_layout() -> None:
    for family in FAMILIES:
        assert_same(build_layout(family, 3), build_layout(family, 3), family.value)


def test_different_seeds_differ() -> None:
    for family in FAMILIES:
        poses = {tuple(np.round(ego_pose(layout_of(family, s)), 6)) for s in SEEDS}
        assert len(poses) == len(SEEDS), family
        first_lanes = {layout_of(family, s).map.lanes[0].centreline.tobytes() for s in SEEDS}
        assert len(first_lanes) == len(SEEDS), family


def test_bad_family_or_seed_is_refused() -> None:
    with pytest.raises(LayoutError, match="follow"):
        build_layout("follow", 1)  # type: ignore[arg-type]
    with pytest.raises(LayoutError, match="non-negative"):
        build_layout(Family.FOLLOW, -1)


# ------------------------------------------------------------------------------------------
# Signal plans
# ------------------------------------------------------------------------------------------


def _go(states: np.ndarray) -> np.ndarray:
    return (states == LightState.GREEN) | (states == LightState.YELLOW)


@pytest.mark.parametrize("family,seed", CASES, ids=CASE_IDS)
def test_signals_never_give_two_approaches_go_at_once(family: Family, seed: int) -> None:
    layout = layout_of(family, seed)
    program = layout.lights
    if program.num_lights == 0:
        return
    cycle = program.states(int(np.ceil(program.cycle_s / 0.05)) + 1, 0.05)
    assert (cycle != LightState.UNKNOWN).all()
    assert _go(cycle).sum(1).max() <= 1
    for j in range(program.num_lights):
        assert {LightState.RED, LightState.YELLOW, LightState.GREEN} <= set(cycle[:, j].tolist())
    states = program.states(SCENE_STEPS, SCENE_DT_S)
    assert _go(states).sum(1).max() <= 1


@pytest.mark.parametrize("family,seed", CASES, ids=CASE_IDS)
def test_pedestrians_walk_only_while_every_light_is_red(family: Family, seed: int) -> None:
    layout = layout_of(family, seed)
    for ped in layout.pedestrians:
        walk_s = float(polyline_arclength(ped.path)[-1]) / ped.speed_mps
        times = np.linspace(ped.start_s, ped.start_s + walk_s, 20)
        cycle_t = np.mod(times + layout.lights.offset_s, layout.lights.cycle_s)
        for phases in layout.lights.phases:
            for phase in phases:
                if phase.state != LightState.RED:
                    assert not ((cycle_t >= phase.start_s) & (cycle_t < phase.end_s)).any()
        if ped.crosswalk_index is not None:
            crosswalk = layout.map.crosswalks[ped.crosswalk_index]
            assert points_in_polygon(ped.path, crosswalk).all()


def test_protected_cycle_timings() -> None:
    cycle = roads.ProtectedCycle((0, 1, 2, 3), roads.SignalTiming(7.0, 2.5, 2.0), walk_s=10.0)
    assert cycle.cycle_s == pytest.approx(4 * 11.5 + 10.0 + 2.0)
    program = cycle.program(offset_s=0.0)
    states = program.states(int(cycle.cycle_s / 0.1), 0.1)
    walk = (np.arange(len(states)) * 0.1 >= cycle.walk_start_s) & (np.arange(len(states)) * 0.1 < cycle.walk_end_s)
    assert (states[walk] == LightState.RED).all()
    assert (states[:70, 0] == LightState.GREEN).all() and (states[:70, 1:] == LightState.RED).all()
    windows = cycle.walk_windows(offset_s=cycle.walk_start_s + 3.0, duration_s=18.0)
    assert windows[0] == pytest.approx((-3.0, 7.0))
    assert all(b - a == pytest.approx(10.0) for a, b in windows)


# ------------------------------------------------------------------------------------------
# Family-specific situations
# ------------------------------------------------------------------------------------------


def _ego_lane_near(layout: Layout, point: np.ndarray):
    """The ego route lane whose centreline passes closest to `point`, and the lateral offset."""
    lanes = layout.map.lanes_by_id
    best = None
    for lane_id in layout.ego.route:
        s, d = project_to_polyline(point[None], lanes[lane_id].centreline)
        if 0.0 <= s[0] <= lane_length(lanes[lane_id]) and (best is None or abs(d[0]) < abs(best[1])):
            best = (lanes[lane_id], float(d[0]))
    return best


@pytest.mark.parametrize("seed", SEEDS)
def test_nudge_parked_car_intrudes_into_the_ego_lane(seed: int) -> None:
    layout = layout_of(Family.NUDGE, seed)
    car = layout.parked[0]
    lane, _ = _ego_lane_near(layout, np.array([car.x, car.y]))
    corners = box_corners(car.x, car.y, car.yaw, car.length_m, car.width_m)
    _, d = project_to_polyline(corners, lane.centreline)
    half_width = lane_widths(lane).mean() / 2.0
    intrusion = d.max() + half_width
    assert 0.5 <= intrusion <= 0.9, intrusion
    assert d.max() < 0  # on the right of the lane centre
    assert 3.5 - 1e-9 <= 2 * half_width <= 3.8 + 1e-9
    assert lane.left_neighbour is not None
    ego = np.array(ego_pose(layout)[:2])
    assert 40.0 <= np.linalg.norm(np.array([car.x, car.y]) - ego) <= 80.0 + 1.0
    # no moving vehicle starts in the left lane next to the parked car
    lanes = layout.map.lanes_by_id
    for v in layout.vehicles:
        p, _ = interpolate_polyline(lanes[v.lane_path[0]].centreline, np.array([v.s0_m]))
        if v.lane_path[0] == lane.left_neighbour:
            assert np.linalg.norm(p[0] - [car.x, car.y]) > 30.0


@pytest.mark.parametrize("seed", SEEDS)
def test_lanechange_ego_lane_ends_or_route_switches_lane(seed: int) -> None:
    layout = layout_of(Family.LANECHANGE, seed)
    lanes = layout.map.lanes_by_id
    route = layout.ego.route
    switches = [i for i, (a, b) in enumerate(zip(route[:-1], route[1:])) if b not in lanes[a].successors]
    assert len(switches) == 1
    start = lanes[route[0]]
    assert route[1] in (start.left_neighbour, start.right_neighbour)
    ends_at = lane_length(start) - layout.ego.s0_m
    assert not start.successors or switches  # if the lane goes on, the route still leaves it
    if not start.successors:
        assert 80.0 - 1.0 <= ends_at <= 150.0 + 1.0


@pytest.mark.parametrize("seed", SEEDS)
def test_slowlead_has_a_slow_leader_ahead_in_the_ego_lane(seed: int) -> None:
    layout = layout_of(Family.SLOWLEAD, seed)
    ego_lane = layout.map.lanes_by_id[layout.ego.route[0]]
    leaders = [v for v in layout.vehicles if v.lane_path[0] == layout.ego.route[0] and v.s0_m > layout.ego.s0_m]
    nearest = min(leaders, key=lambda v: v.s0_m)
    assert 2.0 <= nearest.speed_mps <= 4.0 and not nearest.may_change_lanes
    assert 30.0 - 1.0 <= nearest.s0_m - layout.ego.s0_m <= 60.0 + 1.0
    assert 10.0 <= layout.ego.desired_speed_mps <= 14.0
    assert ego_lane.left_neighbour is not None


@pytest.mark.parametrize("seed", SEEDS)
def test_intersection_route_crosses_a_signalised_junction(seed: int) -> None:
    layout = layout_of(Family.INTERSECTION, seed)
    lanes = layout.map.lanes_by_id
    crossing = [lanes[i] for i in layout.ego.route if lanes[i].is_intersection]
    assert len(crossing) == 1 and crossing[0].light_id is not None
    approach = lanes[layout.ego.route[layout.ego.route.index(crossing[0].id) - 1]]
    assert approach.light_id == crossing[0].light_id
    stops = [s for s in layout.map.stop_lines if s.lane_id == approach.id]
    assert len(stops) == 1 and stops[0].light_id == approach.light_id
    # the stop line sits across the end of the approach lane, clear of every crosswalk
    np.testing.assert_allclose(stops[0].points.mean(0), approach.centreline[-1], atol=1e-6)
    for crosswalk in layout.map.crosswalks:
        assert not points_in_polygon(approach.centreline[-12:], crosswalk).any()


def test_intersection_lights_reach_every_state_across_seeds() -> None:
    seen = set()
    for seed in SEEDS:
        layout = layout_of(Family.INTERSECTION, seed)
        light = layout.map.lanes_by_id[next(i for i in layout.ego.route if layout.map.lanes_by_id[i].is_intersection)].light_id
        seen |= set(layout.lights.states(SCENE_STEPS, SCENE_DT_S)[:60, light].tolist())
    assert {LightState.RED, LightState.YELLOW, LightState.GREEN} <= seen
    assert any(layout_of(Family.INTERSECTION, s).pedestrians for s in SEEDS)


# ------------------------------------------------------------------------------------------
# Scene ids and suites
# ------------------------------------------------------------------------------------------


def test_scene_ids_round_trip() -> None:
    for family in Family:
        for seed in (0, 7, 999, 1000, 9999):
            text = f"{family.value}-{seed:04d}"
            parsed = parse_scene_id(text)
            assert parsed == SyntheticSceneId(family, seed) and str(parsed) == text
            assert parsed.is_training == (seed >= 1000)
    for text in example_ids():
        parse_scene_id(text)
    assert [parse_scene_id(i).family for i in example_ids()] == list(Family)
    for family in Family:
        assert {parse_scene_id(i).family for i in example_ids(family)} == {family}
        assert family_category(family) == family.category


@pytest.mark.parametrize("bad", ["nudge-7", "nudges-0007", "Nudge-0007", "nudge_0007", "", "paper-50x", "nudge-00070"])
def test_bad_scene_ids_say_what_is_valid(bad: str) -> None:
    with pytest.raises(SceneIdError) as info:
        parse_scene_id(bad)
    message = str(info.value)
    assert "\n" not in message and repr(bad) in message
    assert all(f.value in message for f in Family)
    rest = message.replace(repr(bad), "")  # a suite is no scene id: none is offered as one
    assert not any(name in rest for name in SUITES)
    assert "heatviz list" in message


@pytest.mark.parametrize("typo, meant", [("nudge-7", "nudge-0007"), ("nudges-0007", "nudge-0007"),
                                         ("Nudge-0007", "nudge-0007"), ("nudge_0007", "nudge-0007"),
                                         ("intersectoin-0012", "intersection-0012")])
def test_a_mistyped_scene_id_names_the_id_it_most_likely_means(typo: str, meant: str) -> None:
    with pytest.raises(SceneIdError, match=f"did you mean '{meant}'\\?"):
        parse_scene_id(typo)


def test_a_suite_given_as_a_scene_id_says_how_suites_run() -> None:
    with pytest.raises(SuiteIdError) as info:
        parse_scene_id("paper-50")
    assert info.value.suite == "paper-50" and str(info.value) == (
        "'paper-50' is a suite, not a scene id: give one of its scenes, e.g. follow-0000 (`heatviz list --suite "
        "paper-50` lists them), or run the suite with `heatviz eval --suite paper-50`")


def test_unknown_suite_is_refused() -> None:
    with pytest.raises(SceneIdError, match="paper-50.*heatviz list"):
        suite_ids("paper-5")
    with pytest.raises(KeyError) as info:
        suite_ids("paper-5")
    assert str(info.value).startswith("unknown suite 'paper-5'")


def test_paper_suite_has_the_paper_category_counts() -> None:
    ids = suite_ids("paper-50")
    assert len(ids) == len(set(ids)) == 50
    families = [parse_scene_id(i).family for i in ids]
    counts = {f: families.count(f) for f in Family}
    assert counts == {Family.FOLLOW: 8, Family.LANECHANGE: 13, Family.INTERSECTION: 11, Family.NUDGE: 9,
                      Family.SLOWLEAD: 9}
    categories = [f.category.value for f in families]
    assert categories.count("flexibility") == 18
    assert suite_ids("paper-50") == ids  # fixed order


def test_collision_suite_is_balanced() -> None:
    ids = suite_ids("collision-1000")
    assert len(ids) == len(set(ids)) == 1000
    families = [parse_scene_id(i).family for i in ids]
    assert all(families.count(f) == 200 for f in Family)


def test_suites_never_use_training_seeds() -> None:
    assert set(EVAL_SEEDS).isdisjoint(TRAIN_SEEDS)
    assert min(TRAIN_SEEDS) == 1000 and max(TRAIN_SEEDS) == 9999 and max(EVAL_SEEDS) == 999
    for name in SUITES:
        for text in suite_ids(name):
            seed = parse_scene_id(text).seed
            assert seed in EVAL_SEEDS and not is_training_seed(seed)
    assert is_training_seed(1000) and not is_training_seed(999) and not is_training_seed(10000)


# ------------------------------------------------------------------------------------------
# Road builders
# ------------------------------------------------------------------------------------------


def test_arc_path_matches_the_circle() -> None:
    radius, length = 50.0, 0.5 * np.pi * 50.0  # a quarter circle to the left
    path = roads.arc_path(1.0, 2.0, 0.0, length, radius)
    x, y, yaw = path.end_pose()
    assert (x, y, yaw) == pytest.approx((1.0 + radius, 2.0 + radius, np.pi / 2))
    points, _ = path.sample(np.linspace(0.0, length, 50))
    np.testing.assert_allclose(np.linalg.norm(points - [1.0, 2.0 + radius], axis=1), radius, atol=1e-9)
    # the lane 3 m to the left runs on the inner circle: shorter by 3 m per radian
    assert path.offset_length(0.0, length, 3.0) == pytest.approx(0.5 * np.pi * (radius - 3.0))


def test_bend_path_is_straight_arc_straight() -> None:
    path = roads.bend_path(0.0, 0.0, 0.0, 20.0, 40.0, -np.pi / 2, 30.0)
    x, y, yaw = path.end_pose()
    assert (x, y, yaw) == pytest.approx((20.0 + 40.0, -40.0 - 30.0, -np.pi / 2))


def test_lane_drop_ends_the_rightmost_lane_and_narrows_the_road() -> None:
    builder = roads.MapBuilder()
    spec = roads.RoadSpec(roads.straight_path(0.0, 0.0, 0.0, 200.0), (3.5, 3.4), (80.0, 120.0),
                          right_lane_ends_at_m=120.0)
    road = roads.build_road(builder, spec)
    lanes = builder.build().lanes_by_id
    assert road.forward[0][2] is None and not lanes[road.forward[0][1]].successors
    assert lanes[road.forward[0][1]].left_neighbour == road.forward[1][1]
    assert lanes[road.forward[0][1]].centreline[-1] == pytest.approx([120.0, -(3.4 + 1.75)])
    areas = builder.build().drivable_areas
    on_road = lambda x, y: any(points_in_polygon(np.array([[x, y]]), a)[0] for a in areas)  # noqa: E731
    assert on_road(100.0, -5.15) and on_road(170.0, -1.7) and not on_road(170.0, -5.15)


@pytest.mark.parametrize("kwargs, message", [
    (dict(forward_widths_m=(2.8,)), r"width 2.80 m is outside \[3.0, 3.8\]"),
    (dict(forward_widths_m=(3.5,), right_lane_ends_at_m=50.0), "needs a second forward lane"),
    (dict(forward_widths_m=(3.5, 3.5), right_lane_ends_at_m=50.0), "must be an inner section bound"),
])
def test_bad_road_specs_are_refused(kwargs, message) -> None:
    with pytest.raises(roads.RoadError, match=message):
        roads.RoadSpec(roads.straight_path(0.0, 0.0, 0.0, 100.0), **kwargs)
