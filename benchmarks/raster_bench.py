"""How fast the BEV rasterizer draws a frame, against a naive per-frame baseline.

`measure_raster(scene, start, steps, repeats)` times `Rasterizer.rasterize` over the logged ego
states of steps [start, start + steps) and the same for `NaiveRasterizer`, which draws every map
polygon and line directly in the BEV frame each frame (no cached map) and produces the same
channels. `make_bench_scene(num_agents, seed)` builds a hand-made map (a four-lane road crossed
by a two-lane one at a signalised junction, crosswalks, a drivable polygon per road) with
`num_agents` vehicles and pedestrians moving through it. Importing this module runs nothing.
"""

from __future__ import annotations

import time

import numpy as np

from planner_core.bev.raster import (
    LIGHT_CHANNELS,
    AgentBoxes,
    MapGeometry,
    Raster,
    RasterConfig,
    Rasterizer,
    channel_names,
    draw_ego_history,
    draw_polylines,
    fill_polygons,
    light_lane_indices,
)
from planner_core.map.route import route_lane_ids
from planner_core.world.geometry import offset_polyline
from planner_core.world.scene import (
    AgentKind,
    Category,
    EgoState,
    EgoTrack,
    Lane,
    LightState,
    MapData,
    Route,
    Scene,
    Tracks,
)


class NaiveRasterizer:
    """The baseline: same channels and box drawing as `Rasterizer`, but every map polygon and
    polyline is drawn in the BEV frame on every frame, with no cached map image."""

    def __init__(self, scene: Scene, config: RasterConfig = RasterConfig()) -> None:
        self.scene, self.config = scene, config
        self.channel_names = channel_names(config)
        self.geometry = MapGeometry.from_map(scene.map)
        self.agent_boxes = AgentBoxes.of(scene.agents)
        self._route_lanes = self.geometry.lane_indices(route_lane_ids(scene))

    def rasterize(self, t: int, ego: EgoState, rotation_offset_rad: float = 0.0) -> Raster:
        cfg, geo = self.config, self.geometry
        frame = cfg.bev.frame(ego.pose, rotation_offset_rad)
        k = cfg.history_steps + 1
        data = np.zeros((len(self.channel_names),) + cfg.bev.shape, np.uint8)
        self.agent_boxes.draw(data[:k], t, frame, cfg.history_steps)
        draw_ego_history(data[k:2 * k], ego, self.scene.ego.length, self.scene.ego.width, frame, cfg.history_steps)
        drivable, boundaries, centrelines, crosswalks, red, yellow, green, route = data[2 * k:]
        width_m = cfg.bev.pixel_size_m
        fill_polygons(drivable, frame, geo.drivable_areas, np.arange(len(geo.drivable_areas)))
        fill_polygons(drivable, frame, geo.lane_areas, np.arange(len(geo.lane_areas)))
        draw_polylines(boundaries, frame, geo.boundaries, np.arange(len(geo.boundaries)), width_m)
        draw_polylines(centrelines, frame, geo.centrelines, np.arange(len(geo.centrelines)), width_m)
        fill_polygons(crosswalks, frame, geo.crosswalks, np.arange(len(geo.crosswalks)))
        lights = light_lane_indices(geo, self.scene.light_states[t])
        for image, state in zip((red, yellow, green), LIGHT_CHANNELS):
            fill_polygons(image, frame, geo.lane_areas, lights[state])
        fill_polygons(route, frame, geo.lane_areas, self._route_lanes)
        return Raster(data, self.channel_names, frame)


def _time_frames(rasterizer, states: list[tuple[int, EgoState]], repeats: int) -> np.ndarray:
    """Seconds per frame (repeats * len(states),) after one warm-up pass."""
    for t, ego in states:
        rasterizer.rasterize(t, ego)
    times = []
    for _ in range(repeats):
        for t, ego in states:
            t0 = time.perf_counter()
            rasterizer.rasterize(t, ego)
            times.append(time.perf_counter() - t0)
    return np.array(times)


def measure_raster(scene: Scene, start: int = 0, steps: int = 100, repeats: int = 3,
                   config: RasterConfig = RasterConfig()) -> dict:
    """Per-frame times (ms) of the cached rasterizer and of the naive baseline on the logged ego
    states of steps [start, start + steps), and how many agent boxes each frame drew.

    median/p90 are over all timed frames; `*_best_median_ms` first takes each frame's fastest of
    the repeats, which filters out time slices lost to other processes on a shared machine."""
    stop = min(start + steps, scene.num_steps)
    if not 0 <= start < stop:
        raise ValueError(f"start must lie in [0, {scene.num_steps}) with steps >= 1, got start={start}, steps={steps}")
    states = [(t, EgoState.from_log(scene.ego, t, config.history_steps)) for t in range(start, stop)]
    t0 = time.perf_counter()
    fast = Rasterizer(scene, config)
    build_ms = 1e3 * (time.perf_counter() - t0)
    naive = NaiveRasterizer(scene, config)
    ours, base = 1e3 * _time_frames(fast, states, repeats), 1e3 * _time_frames(naive, states, repeats)
    k = config.history_steps + 1
    tracks = scene.agents
    in_view = []
    for t, ego in states:
        frame = config.bev.frame(ego.pose)
        steps_drawn = [s for s in range(t, t - k, -1) if s >= 0]
        pix = frame.world_to_pixel(np.stack([tracks.x[steps_drawn], tracks.y[steps_drawn]], -1))
        h, w = config.bev.shape
        inside = (pix[..., 0] >= 0) & (pix[..., 0] < h) & (pix[..., 1] >= 0) & (pix[..., 1] < w)
        in_view.append(int((inside & tracks.valid[steps_drawn]).sum()))
    return {
        "scene": scene.id,
        "frames": len(states),
        "repeats": repeats,
        "agents": tracks.num_agents,
        "boxes_in_view_per_frame": float(np.mean(in_view)),
        "build_ms": build_ms,
        "median_ms": float(np.median(ours)),
        "p90_ms": float(np.percentile(ours, 90)),
        "naive_median_ms": float(np.median(base)),
        "naive_p90_ms": float(np.percentile(base, 90)),
        "ratio_to_naive": float(np.median(ours) / np.median(base)),
        "best_median_ms": float(np.median(ours.reshape(repeats, -1).min(0))),
        "naive_best_median_ms": float(np.median(base.reshape(repeats, -1).min(0))),
    }


# --- a hand-built scene for the benchmark --------------------------------------------------------

_LANE_WIDTH_M = 3.5


def _straight_lane(lane_id: int, start: tuple[float, float], yaw: float, length_m: float, offset_m: float,
                   **kwargs) -> Lane:
    s = np.linspace(0.0, length_m, max(int(length_m / 2.0), 2) + 1)
    direction = np.array([np.cos(yaw), np.sin(yaw)])
    normal = np.array([-direction[1], direction[0]])
    centre = np.asarray(start) + s[:, None] * direction + offset_m * normal
    return Lane(id=lane_id, centreline=centre, left_boundary=offset_polyline(centre, _LANE_WIDTH_M / 2),
                right_boundary=offset_polyline(centre, -_LANE_WIDTH_M / 2), **kwargs)


def _bench_map() -> tuple[MapData, tuple[int, ...]]:
    """A four-lane east-west road (lanes 1, 2 east, 3, 4 west) from x = -100 to 400 m crossed at
    x = 150 by a two-lane north-south road (lanes 5 north, 6 south), lights 0 (east-west) and
    1 (north-south), crosswalks on the four arms. Returns the map and the lanes' ids."""
    lanes = (  # lane 2 is lane 1's right neighbour (further from the centre line), 4 is 3's
        _straight_lane(1, (-100.0, 0.0), 0.0, 500.0, -1.75, right_neighbour=2, light_id=0),
        _straight_lane(2, (-100.0, 0.0), 0.0, 500.0, -5.25, left_neighbour=1, light_id=0),
        _straight_lane(3, (400.0, 0.0), np.pi, 500.0, -1.75, right_neighbour=4, light_id=0),
        _straight_lane(4, (400.0, 0.0), np.pi, 500.0, -5.25, left_neighbour=3, light_id=0),
        _straight_lane(5, (150.0, -150.0), np.pi / 2, 300.0, -1.75, light_id=1),
        _straight_lane(6, (150.0, 150.0), -np.pi / 2, 300.0, -1.75, light_id=1),
    )
    ew = np.array([[-100.0, -7.3], [400.0, -7.3], [400.0, 7.3], [-100.0, 7.3]])
    ns = np.array([[146.2, -150.0], [153.8, -150.0], [153.8, 150.0], [146.2, 150.0]])
    crosswalks = tuple(
        np.array([[cx - 2.0, cy - hw], [cx + 2.0, cy - hw], [cx + 2.0, cy + hw], [cx - 2.0, cy + hw]])
        for cx, cy, hw in ((140.0, 0.0, 7.3), (160.0, 0.0, 7.3))
    ) + tuple(
        np.array([[cx - hw, cy - 2.0], [cx + hw, cy - 2.0], [cx + hw, cy + 2.0], [cx - hw, cy + 2.0]])
        for cx, cy, hw in ((150.0, -10.0, 3.8), (150.0, 10.0, 3.8))
    )
    return MapData(lanes=lanes, crosswalks=crosswalks, drivable_areas=(ew, ns)), tuple(ln.id for ln in lanes)


def make_bench_scene(num_agents: int, seed: int = 0, num_steps: int = 151) -> Scene:
    """The bench map at rush hour: the ego creeps east along lane 1 at 2 m/s from x = 110 m
    towards the junction at x = 150 m, and `num_agents` others crowd its view: vehicles queued
    in 7 m slots on every lane near the junction (each lane at its own crawl speed, so none
    collide; the crossing road waits at its red light) and, one in eight, pedestrians walking
    the pavements. Nearly every agent is in view at every step: a worst case for box drawing."""
    rng = np.random.default_rng(seed)
    map_data, _ = _bench_map()
    dt = 0.1
    time_s = np.arange(num_steps) * dt
    ego = EgoTrack(x=110.0 + 2.0 * time_s, y=np.full(num_steps, -1.75), yaw=np.zeros(num_steps),
                   speed=np.full(num_steps, 2.0))
    vehicle_slots, pedestrian_slots = [], []
    for lane in map_data.lanes:
        start, end = lane.centreline[0], lane.centreline[-1]
        heading = float(np.arctan2(end[1] - start[1], end[0] - start[0]))
        direction = np.array([np.cos(heading), np.sin(heading)])
        crossing = lane.id in (5, 6)
        for s in np.arange(0.0, 500.0, 7.0):
            pos = start + s * direction
            near = abs(pos[1]) < 40.0 if crossing else 95.0 < pos[0] < 200.0
            in_junction = crossing and abs(pos[1]) < 12.0
            if near and not in_junction:
                vehicle_slots.append((lane.id, pos, heading))
    for s in np.arange(96.0, 190.0, 4.0):
        pedestrian_slots += [(0, np.array([s, y]), h) for y, h in ((-9.0, 0.0), (9.0, np.pi))]
    n_ped = min(num_agents // 8, len(pedestrian_slots))
    n_veh = num_agents - n_ped
    if n_veh > len(vehicle_slots):
        raise ValueError(f"the bench scene holds at most {len(vehicle_slots) + n_ped} agents, asked for {num_agents}")
    speed_of_lane = {1: rng.uniform(1.0, 3.0), 2: rng.uniform(1.0, 3.0), 3: rng.uniform(1.0, 3.0),
                     4: rng.uniform(1.0, 3.0), 5: 0.0, 6: 0.0, 0: 1.4}
    chosen = [vehicle_slots[i] for i in rng.choice(len(vehicle_slots), n_veh, replace=False)]
    chosen += [pedestrian_slots[i] for i in rng.choice(len(pedestrian_slots), n_ped, replace=False)]
    lane_of = np.array([c[0] for c in chosen])
    pos = np.array([c[1] for c in chosen]).reshape(-1, 2)
    heading = np.array([c[2] for c in chosen])
    v = np.array([speed_of_lane[int(i)] for i in lane_of])
    pedestrian = lane_of == 0
    xs = pos[:, 0] + np.cos(heading) * v * time_s[:, None]  # (T, N)
    ys = pos[:, 1] + np.sin(heading) * v * time_s[:, None]
    full = np.ones((num_steps, num_agents))
    length = np.where(pedestrian, 0.6, rng.uniform(4.2, 5.2, num_agents))
    width = np.where(pedestrian, 0.6, rng.uniform(1.8, 2.0, num_agents))
    tracks = Tracks(
        x=xs, y=ys, yaw=heading * full, vx=np.cos(heading) * v * full, vy=np.sin(heading) * v * full,
        length=length * full, width=width * full, valid=np.ones((num_steps, num_agents), bool),
        kind=np.where(pedestrian, AgentKind.PEDESTRIAN, AgentKind.VEHICLE).astype(np.int8),
        track_ids=np.arange(num_agents, dtype=np.int64),
    )
    phase = time_s % 12.0  # east-west green 5 s, yellow 1 s, red 6 s; north-south the other way
    ew = np.select([phase < 5.0, phase < 6.0], [LightState.GREEN, LightState.YELLOW], LightState.RED)
    ns = np.select([phase < 6.0, phase < 11.0], [LightState.RED, LightState.GREEN], LightState.YELLOW)
    route = Route(lane_ids=(1,), polyline=map_data.lane(1).centreline)
    return Scene(id=f"bench-{num_agents}-agents", source="benchmark", category=Category.INTERSECTION, dt=dt,
                 map=map_data, agents=tracks, ego=ego, route=route,
                 light_states=np.stack([ew, ns], 1).astype(np.int8))
