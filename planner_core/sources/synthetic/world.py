"""The world simulator: a Layout becomes a logged Scene.

Every 0.1 s the expert plans for the ego from what is there at that step (the same WorldView the
closed-loop ExpertPlanner builds from the log), the ego moves to the plan's first pose, and the
traffic and pedestrians step with the ego as one of the boxes they react to. All updates of a
step read the state at that step (simultaneous update). Same layout -> identical arrays.

The expert of an evaluation scene (seeds 0000-0999) is the default ExpertConfig, the same one
the closed-loop `expert` planner drives with. A training scene's expert (seeds 1000-9999) draws
how close it lets a slow leader come before it pulls out (`overtake_lookahead_m`, see
`training_expert`): with the default 45 m the expert leaves its lane at once, so the logs never
showed a learned planner what to do with a slow car close ahead in its lane, the state it gets
into in closed loop when it pulls out late (issue 17, cause 3).
"""

from __future__ import annotations

import math
import zlib

import numpy as np

from planner_core.map.lanes import LaneNetwork
from planner_core.simulation.expert import Expert, ExpertConfig, WorldView
from planner_core.sources.synthetic import traffic
from planner_core.sources.synthetic.families import SCENE_DT_S, SCENE_STEPS, Family, build_layout
from planner_core.sources.synthetic.layout import Layout
from planner_core.sources.synthetic.suites import is_training_seed, parse_scene_id
from planner_core.sources.synthetic.suites import scene_id as format_scene_id
from planner_core.world.geometry import polyline_arclength, resample_polyline
from planner_core.world.scene import AgentKind, AgentStates, EgoTrack, Route, Scene, Tracks

SOURCE = "synthetic"
TRAINING_OVERTAKE_LOOKAHEAD_M = (12.0, ExpertConfig().overtake_lookahead_m)


class WorldError(ValueError):
    """A layout the world simulator cannot run."""


def route_polyline(network: LaneNetwork, lane_ids: tuple[int, ...], spacing_m: float = 1.0) -> np.ndarray:
    """A polyline (P, 2) along the route's lanes; where the route steps into a neighbour lane it
    crosses over diagonally in the middle of that stretch."""
    pieces = []
    start_s = 0.0
    for i, lane_id in enumerate(lane_ids):
        geom = network.lanes[lane_id]
        nxt = lane_ids[i + 1] if i + 1 < len(lane_ids) else None
        end_s = geom.length
        lane = network.raw[lane_id]
        crossing = nxt is not None and nxt in (lane.left_neighbour, lane.right_neighbour)
        if crossing:
            end_s = start_s + 0.4 * max(geom.length - start_s, 0.0)
        s = polyline_arclength(geom.points)
        keep = (s >= start_s - 1e-9) & (s <= end_s + 1e-9)
        if keep.sum() >= 1:
            pieces.append(geom.points[keep])
        if crossing:
            start_s = min(end_s + min(20.0, 0.4 * max(geom.length - start_s, 0.0)), network.lanes[nxt].length)
        else:
            start_s = 0.0
    points = np.concatenate(pieces)
    keep = np.concatenate([[True], np.linalg.norm(np.diff(points, axis=0), axis=-1) > 1e-6])
    return resample_polyline(points[keep], spacing_m)


def training_expert(seed: int) -> ExpertConfig:
    """The expert of the training scene with this seed: the default but for the distance at which
    it starts to overtake a slow leader, uniform over TRAINING_OVERTAKE_LOOKAHEAD_M. Drawn from a
    stream of its own, so the layout (the rest of the scene) is the same as with the default."""
    rng = np.random.default_rng([zlib.crc32(b"training-expert"), int(seed)])
    return ExpertConfig(overtake_lookahead_m=float(rng.uniform(*TRAINING_OVERTAKE_LOOKAHEAD_M)))


def expert_for_seed(seed: int) -> ExpertConfig:
    """The expert that drives the ego of the procedural scene with this seed (module docstring)."""
    return training_expert(seed) if is_training_seed(seed) else ExpertConfig()


def simulate_layout(layout: Layout, scene_id: str, expert_config: ExpertConfig = ExpertConfig()) -> Scene:
    """Run the layout for SCENE_STEPS steps of SCENE_DT_S with the ego driven by an expert of
    `expert_config`; deterministic given the layout and the config."""
    network = LaneNetwork(layout.map)
    num_steps, dt = SCENE_STEPS, SCENE_DT_S
    lights = layout.lights.states(num_steps, dt)
    route_ids = tuple(layout.ego.route)
    unknown = [i for i in route_ids if i not in network.lanes]
    if not route_ids or unknown:
        raise WorldError(f"layout {scene_id}: ego route {route_ids} names lanes missing from the map: {unknown}")
    route = Route(route_ids, route_polyline(network, route_ids))
    start = network.chain((route_ids[0],))
    xy, heading = start.pose(np.array([layout.ego.s0_m]), np.array([0.0]))
    ego = traffic.Box(float(xy[0, 0]), float(xy[0, 1]), float(heading[0]), float(layout.ego.speed_mps),
                      float(layout.ego.length_m), float(layout.ego.width_m))

    vehicles = tuple(traffic.init_vehicle(network, spawn) for spawn in layout.vehicles)
    parked = tuple(traffic.Box(p.x, p.y, p.yaw, 0.0, p.length_m, p.width_m) for p in layout.parked)
    pedestrians = tuple(traffic.init_pedestrian(spawn) for spawn in layout.pedestrians)
    n_v, n_p, n_q = len(vehicles), len(parked), len(pedestrians)
    n = n_v + n_p + n_q
    kind = np.array([AgentKind.VEHICLE] * (n_v + n_p) + [AgentKind.PEDESTRIAN] * n_q, np.int8)
    track_ids = np.arange(n, dtype=np.int64)
    rows = {name: np.zeros((num_steps, n)) for name in Tracks.FLOAT_FIELDS}
    valid = np.zeros((num_steps, n), bool)
    ego_log = np.zeros((num_steps, 4))

    expert = Expert(expert_config)
    params = traffic.TrafficParams()
    for t in range(num_steps):
        time_s = t * dt
        occ = traffic.occupancy(network, vehicles, (ego,) + parked, pedestrians, time_s)
        _record(t, time_s, vehicles, occ.vehicle_poses, parked, pedestrians, rows, valid)
        ego_log[t] = (ego.x, ego.y, ego.yaw, ego.speed)
        if t == num_steps - 1:
            break
        view = WorldView(network, route, (ego.x, ego.y, ego.yaw), ego.speed, ego.length, ego.width,
                         AgentStates(*(rows[k][t] for k in Tracks.FLOAT_FIELDS), valid[t], kind,
                                     track_ids).valid_only(), lights[t],
                         float(layout.ego.desired_speed_mps))
        plan = expert.plan(view)
        vehicles = traffic.step_vehicles(network, vehicles, occ, lights[t], t, dt, params)
        pedestrians = tuple(traffic.step_pedestrian(p, time_s, dt, occ) for p in pedestrians)
        x, y, yaw = plan.poses[0]
        ego = traffic.Box(float(x), float(y), float(yaw), float(plan.speeds[0]), ego.length, ego.width)

    for name in Tracks.FLOAT_FIELDS:  # keep invalid entries finite and tidy
        rows[name][~valid] = 0.0
    tracks = Tracks(**rows, valid=valid, kind=kind, track_ids=track_ids)
    ego_track = EgoTrack(ego_log[:, 0].copy(), ego_log[:, 1].copy(), np.ascontiguousarray(ego_log[:, 2]),
                         ego_log[:, 3].copy(), float(layout.ego.length_m), float(layout.ego.width_m))
    return Scene(scene_id, SOURCE, layout.category, dt, layout.map, tracks, ego_track, route, lights,
                 speed_limit_mps=float(layout.speed_limit_mps))


def _record(t: int, time_s: float, vehicles, vehicle_poses: np.ndarray, parked, pedestrians, rows, valid) -> None:
    col = 0
    for v, (x, y, yaw) in zip(vehicles, vehicle_poses):
        if v.active:
            _put(rows, valid, t, col, x, y, yaw, v.speed * math.cos(yaw), v.speed * math.sin(yaw), v.length, v.width)
        col += 1
    for b in parked:
        _put(rows, valid, t, col, b.x, b.y, b.yaw, 0.0, 0.0, b.length, b.width)
        col += 1
    for p in pedestrians:
        if traffic.pedestrian_present(p, time_s):
            x, y, yaw, vx, vy = traffic.pedestrian_pose(p)
            size = traffic.PEDESTRIAN_SIZE_M
            _put(rows, valid, t, col, x, y, yaw, vx, vy, size, size)
        col += 1


def _put(rows, valid, t, col, x, y, yaw, vx, vy, length, width) -> None:
    for name, value in zip(Tracks.FLOAT_FIELDS, (x, y, yaw, vx, vy, length, width)):
        rows[name][t, col] = value
    valid[t, col] = True


def make_scene(family: Family, seed: int) -> Scene:
    """The procedural scene `<family>-<seed>`."""
    return simulate_layout(build_layout(family, seed), format_scene_id(family, seed), expert_for_seed(seed))


def make_scene_from_id(scene_id: str) -> Scene:
    """The procedural scene a scene id names, e.g. "nudge-0007"."""
    parsed = parse_scene_id(scene_id)
    return make_scene(parsed.family, parsed.seed)
