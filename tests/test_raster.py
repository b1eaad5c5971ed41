"""The BEV rasterizer against hand-computed pixels.

Default grid: 128 x 128 px at 0.5 m/px, ego at column 32, row 64, heading along +col, its left
(+y in the ego frame) up (-row). Pixel centres sit at integer (row, col).
"""

from __future__ import annotations

import dataclasses
import warnings

import cv2
import numpy as np
import pytest
from handmade import straight_lane

from planner_core.bev.frame import BevConfig
from planner_core.bev.raster import (
    MAP_CHANNELS,
    Raster,
    RasterConfig,
    RasterError,
    Rasterizer,
    channel_names,
    render_map_channels,
)
from planner_core.world.geometry import offset_polyline
from planner_core.world.json_values import from_json_value
from planner_core.world.scene import (
    AgentKind,
    EgoState,
    EgoTrack,
    Lane,
    LightState,
    MapData,
    Route,
    Scene,
    Tracks,
)

EGO = (100.0, 50.0, 0.0)
# OpenCV's anti-aliased fill snaps a polygon's filled span to whole rows and blends its edge on
# top, so pixels a polygon fully covers along its top or bottom edge can read a little under 255
FULL = 0.8 * 255


def _tracks(poses: np.ndarray, size=(4.0, 2.0), valid: np.ndarray | None = None) -> Tracks:
    """Tracks from poses (T, N, 3) of (x, y, yaw), every agent `size` = (length, width)."""
    t, n, _ = poses.shape
    full = np.ones((t, n))
    return Tracks(x=poses[..., 0].copy(), y=poses[..., 1].copy(), yaw=poses[..., 2].copy(), vx=0 * full,
                  vy=0 * full, length=size[0] * full, width=size[1] * full,
                  valid=np.ones((t, n), bool) if valid is None else valid,
                  kind=np.full(n, AgentKind.VEHICLE, np.int8), track_ids=np.arange(n, dtype=np.int64))


def _scene(num_steps: int = 20, map_data: MapData = MapData(), tracks: Tracks | None = None,
           ego_pose=EGO, light_states: np.ndarray | None = None, route: Route | None = None,
           ego_speed: float = 0.0) -> Scene:
    """A scene whose logged ego drives from `ego_pose` straight ahead at `ego_speed`."""
    time_s = np.arange(num_steps) * 0.1
    x0, y0, yaw = ego_pose
    ego = EgoTrack(x=x0 + np.cos(yaw) * ego_speed * time_s, y=y0 + np.sin(yaw) * ego_speed * time_s,
                   yaw=np.full(num_steps, yaw), speed=np.full(num_steps, ego_speed))
    lights = np.zeros((num_steps, 0), np.int8) if light_states is None else light_states
    return Scene(id="raster-test", source="test", category=None, dt=0.1, map=map_data,
                 agents=Tracks.empty(num_steps) if tracks is None else tracks, ego=ego, route=route,
                 light_states=lights)


def _still_ego(pose=EGO, history_steps: int = 10) -> EgoState:
    return EgoState(*pose, 0.0, np.zeros((history_steps, 3)), np.zeros(history_steps, bool))


def _centroid(image: np.ndarray) -> np.ndarray:
    """Coverage-weighted (row, col) centre of an (H, W) channel."""
    rows, cols = np.indices(image.shape)
    w = image.astype(np.float64)
    return np.array([(rows * w).sum(), (cols * w).sum()]) / w.sum()


def _principal_angle(image: np.ndarray) -> float:
    """Angle atan2(d_row, d_col) of the main axis of a channel's coverage, in (-pi/2, pi/2]."""
    rows, cols = np.indices(image.shape)
    w = image.astype(np.float64).ravel()
    pts = np.stack([rows.ravel(), cols.ravel()], -1) - _centroid(image)
    cov = (pts * w[:, None]).T @ pts / w.sum()
    vals, vecs = np.linalg.eigh(cov)
    d_row, d_col = vecs[:, -1]
    angle = np.arctan2(d_row, d_col)
    return float(angle - np.pi if angle > np.pi / 2 else angle + np.pi if angle <= -np.pi / 2 else angle)


def _agent_raster(agent_pose, ego_pose=EGO, size=(4.0, 2.0)) -> Raster:
    tracks = _tracks(np.array([[agent_pose]], float).repeat(5, 0), size)
    scene = _scene(num_steps=5, tracks=tracks, ego_pose=ego_pose)
    return Rasterizer(scene).rasterize(4, _still_ego(ego_pose))


# --- channels and config -----------------------------------------------------------------------


def test_channel_names_are_ordered_agents_ego_then_map():
    names = channel_names(RasterConfig(history_steps=2))
    assert names == ("agents_t0", "agents_t-1", "agents_t-2", "ego_t0", "ego_t-1", "ego_t-2") + MAP_CHANNELS
    assert len(channel_names(RasterConfig())) == 2 * 11 + 8


@pytest.mark.parametrize(
    "kwargs, words",
    [
        ({"history_steps": -1}, "history_steps"),
        ({"history_steps": 2.5}, "history_steps"),
        ({"map_pixel_size_m": 0.0}, "map_pixel_size_m"),
        ({"map_pixel_size_m": 1.0}, "map_pixel_size_m"),
        ({"map_tile_px": 8}, "map_tile_px"),
        ({"map_tile_px": 256.0}, "map_tile_px"),
        ({"bev": "128x128"}, "BevConfig"),
    ],
)
def test_config_rejects_bad_values_naming_them(kwargs, words):
    with pytest.raises(RasterError, match=words):
        RasterConfig(**kwargs)
    assert issubclass(RasterError, ValueError)


def test_unknown_channel_name_lists_valid_ones():
    raster = Rasterizer(_scene()).rasterize(0, _still_ego())
    with pytest.raises(KeyError, match=r"no raster channel 'agents_now'.*valid channels: agents_t0, agents_t-1"):
        raster.channel("agents_now")


def test_raster_validates_its_arrays():
    frame = BevConfig().frame(EGO)
    names = channel_names(RasterConfig())
    with pytest.raises(RasterError, match="uint8"):
        Raster(np.zeros((len(names), 128, 128), np.float32), names, frame)
    with pytest.raises(RasterError, match="names"):
        Raster(np.zeros((3, 128, 128), np.uint8), names, frame)
    with pytest.raises(RasterError, match="frame"):
        Raster(np.zeros((len(names), 64, 64), np.uint8), names, frame)


def test_rasterize_rejects_steps_outside_the_scene():
    rasterizer = Rasterizer(_scene(num_steps=5))
    with pytest.raises(RasterError, match=r"\[0, 5\)"):
        rasterizer.rasterize(5, _still_ego())


# --- boxes ---------------------------------------------------------------------------------------


def test_agent_box_lands_on_hand_computed_pixels():
    # 10 m ahead -> col 32 + 20 = 52; 4 m left -> row 64 - 8 = 56. A 4 x 2 m box spans cols
    # 48..56 and rows 54..58 (edges through pixel centres): cols 49..55, rows 55..57 fully inside,
    # cols 48, 56 and rows 54, 58 half covered, everything else outside.
    image = _agent_raster((110.0, 54.0, 0.0)).channel("agents_t0")
    inside = np.zeros(image.shape, bool)
    inside[55:58, 49:56] = True
    edge = np.zeros(image.shape, bool)
    edge[54:59, 48:57] = True
    edge &= ~inside
    outside = ~inside & ~edge
    # OpenCV's anti-aliasing is approximate: interior pixels get at least 85% coverage, and its
    # rim leaks at most 3% into the pixels just outside; two pixels out, nothing
    assert image[inside].min() >= 0.85 * 255 and np.median(image[inside]) == 255
    assert image[outside].max() <= 8
    ring = np.ones(image.shape, bool)
    ring[53:60, 47:58] = False
    assert image[ring].max() == 0
    assert 0.2 * 255 < image[edge].mean() < 0.8 * 255
    # the drawn mass matches the box's area, its centre the box's centre
    # (OpenCV snaps the filled span to whole rows, so a box is up to half a row short or long)
    assert abs(image.sum() / 255 - 8 * 4) < 0.2 * 32
    np.testing.assert_allclose(_centroid(image), [56.0, 52.0], atol=0.1)


def test_agent_box_follows_the_ego_frame_when_the_ego_turns():
    # ego heading north (+y): 10 m ahead is +y, 4 m left is -x
    turned = _agent_raster((96.0, 60.0, np.pi / 2), ego_pose=(100.0, 50.0, np.pi / 2)).channel("agents_t0")
    straight = _agent_raster((110.0, 54.0, 0.0)).channel("agents_t0")
    assert np.abs(turned.astype(int) - straight).max() <= 2
    np.testing.assert_allclose(_centroid(turned), [56.0, 52.0], atol=0.1)


def test_ego_box_is_centred_on_the_ego_pixel_and_points_along_columns():
    raster = Rasterizer(_scene()).rasterize(0, _still_ego())
    ego = raster.channel("ego_t0")
    np.testing.assert_allclose(_centroid(ego), [64.0, 32.0], atol=0.05)
    # a uniform footprint of extent e has variance e^2 / 12 along that axis
    rows, cols = np.indices(ego.shape)
    w = ego / ego.sum()
    extent_cols = np.sqrt(12 * (w * (cols - 32.0) ** 2).sum())
    extent_rows = np.sqrt(12 * (w * (rows - 64.0) ** 2).sum())
    assert abs(extent_cols - 4.8 / 0.5) < 0.6  # the ego's length along +col
    assert abs(extent_rows - 1.9 / 0.5) < 0.6
    assert raster.channel("agents_t0").max() == 0


def test_small_agents_stay_visible():
    image = _agent_raster((110.0, 54.0, 0.3), size=(0.5, 0.5)).channel("agents_t0")
    assert image.max() > 64
    assert np.abs(_centroid(image) - [56.0, 52.0]).max() < 0.3


def test_history_channels_hold_past_positions_shifted_by_speed():
    # the agent drives +x at 5 m/s: 0.5 m = 1 px per step; the ego drives +x at 2 m/s: 0.4 px per step
    num_steps, t = 20, 15
    x = 110.0 + 5.0 * 0.1 * np.arange(num_steps)
    poses = np.stack([x, np.full(num_steps, 54.0), np.zeros(num_steps)], -1)[:, None]
    valid = np.ones((num_steps, 1), bool)
    valid[t - 3] = False  # the agent was not seen 3 steps ago
    scene = _scene(num_steps=num_steps, tracks=_tracks(poses, valid=valid), ego_speed=2.0)
    ego = EgoState.from_log(scene.ego, t, 10)
    raster = Rasterizer(scene).rasterize(t, ego)
    for k in range(11):
        suffix = "t0" if k == 0 else f"t-{k}"
        agent = raster.channel(f"agents_{suffix}")
        if k == 3:
            assert agent.max() == 0
        else:
            # relative to the ego now: agent at x(t - k), ego at 100 + 0.2 t
            expected_col = 32 + (x[t - k] - scene.ego.x[t]) / 0.5
            np.testing.assert_allclose(_centroid(agent), [56.0, expected_col], atol=0.05)
        ego_col = 32 + (scene.ego.x[t - k] - scene.ego.x[t]) / 0.5
        np.testing.assert_allclose(_centroid(raster.channel(f"ego_{suffix}")), [64.0, ego_col], atol=0.05)


def test_history_before_the_scene_start_is_empty():
    poses = np.array([[[110.0, 54.0, 0.0]]]).repeat(10, 0)
    scene = _scene(num_steps=10, tracks=_tracks(poses))
    raster = Rasterizer(scene).rasterize(4, EgoState.from_log(scene.ego, 4, 10))
    for k in range(11):
        suffix = "t0" if k == 0 else f"t-{k}"
        drawn = raster.channel(f"agents_{suffix}").max() > 0, raster.channel(f"ego_{suffix}").max() > 0
        assert drawn == (k <= 4, k <= 4)


def test_invalid_track_entries_may_hold_zero_sizes():
    poses = np.array([[[110.0, 54.0, 0.0]]]).repeat(3, 0)
    tracks = _tracks(poses, valid=np.array([[True], [False], [True]]))
    tracks = dataclasses.replace(tracks, length=np.where(tracks.valid, 4.0, 0.0), width=np.where(tracks.valid, 2.0, 0.0))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        raster = Rasterizer(_scene(num_steps=3, tracks=tracks)).rasterize(2, _still_ego())
    assert raster.channel("agents_t0").max() == 255
    assert raster.channel("agents_t-1").max() == 0 and raster.channel("agents_t-2").max() == 255


def test_overlapping_boxes_draw_their_union():
    # two 4 x 2 m boxes overlapping by 1 m: OpenCV's joint fill would hollow out the overlap
    poses = np.array([[[110.0, 54.0, 0.0], [113.0, 54.0, 0.0]]]).repeat(3, 0)
    raster = Rasterizer(_scene(num_steps=3, tracks=_tracks(poses))).rasterize(2, _still_ego())
    image = raster.channel("agents_t0")
    assert (image[55:58, 49:62] >= FULL).all()  # cols 48..62 edge to edge
    assert (image[56, 49:62] == 255).all()


def test_boxes_far_outside_the_view_are_not_drawn():
    poses = np.array([[[100.0 + 200.0, 50.0, 0.0], [100.0 - 30.0, 50.0, 0.0]]]).repeat(3, 0)
    raster = Rasterizer(_scene(num_steps=3, tracks=_tracks(poses))).rasterize(2, _still_ego())
    assert raster.data[:11].max() == 0


# --- map layers ---------------------------------------------------------------------------------


def _three_lane_map(lights: bool = True) -> MapData:
    """Eastbound lanes at y = 50 (id 1, light 0), 53.5 (id 2, no light), 46.5 (id 3, light 1)."""
    return MapData(lanes=(
        straight_lane(1, 50.0, x0=0.0, x1=300.0, light_id=0 if lights else None),
        straight_lane(2, 53.5, x0=0.0, x1=300.0),
        straight_lane(3, 46.5, x0=0.0, x1=300.0, light_id=1 if lights else None),
    ))


def test_lights_colour_the_lanes_they_control_by_state():
    states = np.array([[LightState.RED, LightState.GREEN],
                       [LightState.YELLOW, LightState.RED],
                       [LightState.GREEN, LightState.UNKNOWN]], np.int8)
    rasterizer = Rasterizer(_scene(num_steps=3, map_data=_three_lane_map(), light_states=states))
    # lanes are 3.5 m = 7 px wide: lane 1 rows 60.5..67.5, lane 2 rows 53.5..60.5, lane 3 rows 67.5..74.5
    lane_rows = {0: slice(61, 68), 1: slice(68, 75)}  # light -> fully covered rows
    names = {LightState.RED: "light_red", LightState.YELLOW: "light_yellow", LightState.GREEN: "light_green"}
    for t in range(3):
        raster = rasterizer.rasterize(t, _still_ego())
        for state, name in names.items():
            image = raster.channel(name)
            expected = np.zeros(image.shape, bool)
            for light in range(2):
                if states[t, light] == state:
                    expected[lane_rows[light]] = True
                    assert (image[lane_rows[light]] >= FULL).all()
            far = ~expected & ~np.roll(expected, 1, 0) & ~np.roll(expected, -1, 0)
            assert (image[far] == 0).all(), (t, name)
    raster = rasterizer.rasterize(2, _still_ego())  # light 1 UNKNOWN: lane 3 in no light channel
    assert all(raster.channel(n)[69:76].max() == 0 for n in names.values())
    assert all(raster.channel(n)[54:60].max() == 0 for n in names.values())  # lane 2 has no light


def test_junction_lights_colour_only_the_junction_lanes_so_the_colour_starts_at_the_stop_line():
    approach = straight_lane(1, 50.0, x0=0.0, x1=110.0, light_id=0, successors=(2,))  # ends at the stop line x=110
    junction = straight_lane(2, 50.0, x0=110.0, x1=300.0, light_id=0, is_intersection=True)
    scene = _scene(num_steps=1, map_data=MapData(lanes=(approach, junction)),
                   light_states=np.array([[LightState.RED]], np.int8))
    ego = _still_ego()  # at x=100, facing +x: the stop line 10 m = 20 px ahead
    red = Rasterizer(scene, RasterConfig(junction_lights=True)).rasterize(0, ego).channel("light_red")
    default = Rasterizer(scene).rasterize(0, ego).channel("light_red")
    lit = np.flatnonzero(red[61:68].min(0) >= FULL)
    assert lit.min() == pytest.approx(32 + 20, abs=1) and red[:, :32 + 19].max() == 0
    assert np.flatnonzero(default[61:68].min(0) >= FULL).min() == 0  # the approach lane too, up to the raster's edge
    assert not RasterConfig().junction_lights and not from_json_value(RasterConfig, {}, "raster").junction_lights


def test_route_channel_covers_route_lanes_only():
    map_data = _three_lane_map(lights=False)
    route = Route(lane_ids=(2,), polyline=map_data.lane(2).centreline)
    raster = Rasterizer(_scene(map_data=map_data, route=route)).rasterize(0, _still_ego())
    image = raster.channel("route")
    assert (image[54:61] >= FULL).all()  # lane 2: rows 53.5..60.5
    assert (image[:53] == 0).all() and (image[62:] == 0).all()
    drivable = raster.channel("drivable_area")  # lane areas are drivable
    assert (drivable[54:75] >= FULL).all() and (drivable[:53] == 0).all() and (drivable[76:] == 0).all()
    no_route = Rasterizer(_scene(map_data=map_data)).rasterize(0, _still_ego())
    assert no_route.channel("route").max() == 0


def test_lane_lines_land_on_their_rows():
    raster = Rasterizer(_scene(map_data=_three_lane_map(lights=False))).rasterize(0, _still_ego())
    centre = raster.channel("lane_centrelines")
    assert centre[64].min() > 200 and centre[57].min() > 200 and centre[71].min() > 200
    assert centre[60:62].max() == 0
    boundaries = raster.channel("lane_boundaries")
    # boundaries at y = 51.75, 48.25, ... -> rows 60.5, 67.5 (between two pixel rows), 53.5, 74.5
    profile = boundaries[:, 40:100].mean(1)
    for edge in (53.5, 60.5, 67.5, 74.5):
        rows = [int(edge - 0.5), int(edge + 0.5)]
        assert profile[rows].sum() > 200
    assert profile[62:66].max() == 0


def test_rotation_offset_turns_the_map_about_the_ego():
    map_data = MapData(lanes=(straight_lane(1, 50.0, x0=0.0, x1=300.0),))
    rasterizer = Rasterizer(_scene(map_data=map_data))
    for offset in (0.3, -0.5):
        raster = rasterizer.rasterize(0, _still_ego(), rotation_offset_rad=offset)
        # the lane's point 20 m ahead sits at (64 + 40 sin(offset), 32 + 40 cos(offset))
        centre = raster.channel("lane_centrelines")
        assert abs(_principal_angle(centre) - offset) < 0.01
        assert centre[int(round(64 + 40 * np.sin(offset))), int(round(32 + 40 * np.cos(offset)))] > 128
        np.testing.assert_allclose(_centroid(raster.channel("ego_t0")), [64.0, 32.0], atol=0.05)
        assert abs(_principal_angle(raster.channel("ego_t0")) - offset) < 0.1  # a 10 x 4 px box
    still = rasterizer.rasterize(0, _still_ego())
    assert abs(_principal_angle(still.channel("lane_centrelines"))) < 0.01


def test_empty_map_gives_zero_map_channels():
    poses = np.array([[[110.0, 54.0, 0.0]]]).repeat(3, 0)
    raster = Rasterizer(_scene(num_steps=3, tracks=_tracks(poses))).rasterize(2, _still_ego(), 0.2)
    assert all(raster.channel(n).max() == 0 for n in MAP_CHANNELS)
    assert raster.channel("agents_t0").max() == 255 and raster.channel("ego_t0").max() == 255


def test_view_off_the_map_gives_zero_map_channels():
    rasterizer = Rasterizer(_scene(map_data=_three_lane_map(lights=False)))
    raster = rasterizer.rasterize(0, _still_ego((1000.0, 1000.0, 0.0)))
    assert all(raster.channel(n).max() == 0 for n in MAP_CHANNELS)


# --- the cached map against direct drawing ------------------------------------------------------


def _junction_map() -> tuple[MapData, np.ndarray]:
    """A curved lane (light 0) next to a straight one (light 1), a crossing lane, crosswalks and
    an L-shaped drivable area; returns the map and light states over 4 steps."""
    s = np.linspace(0.0, np.pi / 2, 60)
    arc = np.stack([60.0 + 40.0 * np.sin(s), 10.0 + 40.0 * (1 - np.cos(s))], -1) + [0.0, 36.25]
    arc_lane = Lane(id=1, centreline=arc, left_boundary=offset_polyline(arc, 1.75),
                    right_boundary=offset_polyline(arc, -1.75), light_id=0)
    straight = straight_lane(2, 50.0, x0=0.0, x1=200.0, light_id=1)
    cross_c = np.stack([np.full(41, 120.0), np.linspace(0.0, 100.0, 41)], -1)
    cross = Lane(id=3, centreline=cross_c, left_boundary=offset_polyline(cross_c, 1.75),
                 right_boundary=offset_polyline(cross_c, -1.75), light_id=0)
    drivable = np.array([[0.0, 44.0], [130.0, 44.0], [130.0, 0.0], [110.0, 0.0], [110.0, 56.0], [0.0, 56.0]])
    crosswalks = (np.array([[104.0, 44.0], [108.0, 44.0], [108.0, 56.0], [104.0, 56.0]]),
                  np.array([[110.0, 30.0], [130.0, 30.0], [131.0, 34.0], [111.0, 34.0]]))
    states = np.array([[1, 3], [2, 1], [3, 1], [0, 2]], np.int8)
    return MapData(lanes=(arc_lane, straight, cross), crosswalks=crosswalks, drivable_areas=(drivable,)), states


@pytest.mark.parametrize("ego_pose, offset, t", [
    ((100.0, 50.0, 0.0), 0.0, 0), ((110.0, 45.0, 0.7), 0.25, 1), ((95.0, 52.0, -2.9), -0.4, 2),
    ((118.0, 30.0, 1.6), 0.1, 3),
])
def test_cached_map_matches_direct_drawing(ego_pose, offset, t):
    map_data, states = _junction_map()
    route = Route(lane_ids=(2, 3), polyline=map_data.lane(2).centreline)
    scene = _scene(num_steps=4, map_data=map_data, light_states=states, route=route)
    rasterizer = Rasterizer(scene)
    raster = rasterizer.rasterize(t, _still_ego(ego_pose), offset)
    direct = render_map_channels(rasterizer.geometry, raster.frame, states[t],
                                 rasterizer.geometry.lane_indices((2, 3)), line_width_m=0.5)
    kernel = np.ones((3, 3), np.uint8)
    for i, name in enumerate(MAP_CHANNELS):
        cached, drawn = raster.channel(name) >= 128, direct[i] >= 128
        if not (cached.any() or drawn.any()):
            continue
        # within a pixel of each other, everywhere
        assert (cached & (cv2.dilate(drawn.astype(np.uint8), kernel) > 0)).sum() >= 0.97 * cached.sum(), name
        assert (drawn & (cv2.dilate(cached.astype(np.uint8), kernel) > 0)).sum() >= 0.97 * drawn.sum(), name
        if name not in ("lane_boundaries", "lane_centrelines"):  # areas: same coverage, same pixels
            iou = (cached & drawn).sum() / (cached | drawn).sum()
            assert iou > (0.95 if name == "drivable_area" else 0.9), (name, iou)
            mass = raster.channel(name).sum() / direct[i].sum()
            assert 0.92 < mass < 1.08, (name, mass)


def test_the_tiled_map_follows_an_ego_that_leaves_its_log_and_still_matches():
    # a 2 km road: the ego jumps far beyond what its log sees, and the map still matches the direct drawing
    map_data = MapData(lanes=tuple(straight_lane(i + 1, 50.0 + 3.5 * i, x0=0.0, x1=2000.0) for i in range(2)))
    scene = _scene(num_steps=5, map_data=map_data)
    rasterizer = Rasterizer(scene)
    for x in (100.0, 400.0, 1500.0, 120.0, 63.9, 64.1):
        raster = rasterizer.rasterize(0, _still_ego((x, 51.0, 0.3)))
        direct = render_map_channels(rasterizer.geometry, raster.frame, np.zeros(0, np.int8),
                                     np.zeros(0, int), line_width_m=0.5)
        a, b = raster.channel("drivable_area") >= 128, direct[0] >= 128
        assert (a & b).sum() / (a | b).sum() > 0.95, x
        i0, j0, i1, j1 = rasterizer._mosaic.tiles  # the view reaches 2 or 3 tiles per axis
        assert 2 <= i1 - i0 + 1 <= 3 and 1 <= j1 - j0 + 1 <= 3


def _walk_and_compare(scene: Scene, frames: list[tuple[int, EgoState]], rng: np.random.Generator) -> None:
    """Each (t, ego) rasterized by a fresh Rasterizer equals, byte for byte, the same request made
    to one Rasterizer after a random walk of other poses and times."""
    fresh = [Rasterizer(scene).rasterize(t, ego).data for t, ego in frames]
    walked = Rasterizer(scene)
    x, y = scene.ego.x, scene.ego.y
    for _ in range(3):
        for k in rng.permutation(len(frames)):
            for _ in range(int(rng.integers(1, 6))):  # other poses first, some far from the log
                t = int(rng.integers(0, scene.num_steps))
                spot = (x[t] + rng.uniform(-150, 150), y[t] + rng.uniform(-150, 150), rng.uniform(-np.pi, np.pi))
                walked.rasterize(t, _still_ego(spot), rotation_offset_rad=float(rng.uniform(-0.5, 0.5)))
            t, ego = frames[k]
            assert np.array_equal(walked.rasterize(t, ego).data, fresh[k]), (t, ego.pose)


def test_a_pose_rasterizes_to_the_same_bytes_whatever_was_rasterized_before():
    from planner_core.sources import load_scene

    rng = np.random.default_rng(7)
    for scene_id in ("intersection-0003", "slowlead-0002"):  # lights and a route; a long straight drive
        scene = load_scene(scene_id)
        steps = (0, scene.num_steps // 2, scene.num_steps - 1)
        frames = [(t, EgoState.from_log(scene.ego, t, 10)) for t in steps]
        # and poses the log never visits: beside it, and past where it ends
        frames.append((steps[1], _still_ego((scene.ego.x[0] + 3.0, scene.ego.y[0] - 2.0, scene.ego.yaw[0] + 0.4))))
        frames.append((steps[2], _still_ego((scene.ego.x[-1] + 120.0, scene.ego.y[-1] + 40.0, 1.0))))
        _walk_and_compare(scene, frames, rng)


def test_a_pose_beside_a_tile_edge_rasterizes_the_same_from_either_side():
    # the ego crosses a tile edge (64 m at the defaults): a frame just before and after the
    # crossing uses another mosaic, yet poses met again give the same bytes
    map_data = MapData(lanes=tuple(straight_lane(i + 1, 50.0 + 3.5 * i, x0=0.0, x1=600.0) for i in range(3)))
    scene = _scene(num_steps=5, map_data=map_data)
    frames = [(0, _still_ego((x, 53.0, 0.1))) for x in (127.9, 128.0, 128.1, 191.99, 192.01)]
    _walk_and_compare(scene, frames, np.random.default_rng(3))


# --- display ------------------------------------------------------------------------------------


def test_composite_is_an_rgb_image_with_distinct_ego_and_agents():
    map_data = _three_lane_map()
    poses = np.array([[[110.0, 54.0, 0.0]]]).repeat(3, 0)
    states = np.array([[LightState.RED, LightState.GREEN]] * 3, np.int8)
    route = Route(lane_ids=(1,), polyline=map_data.lane(1).centreline)
    scene = _scene(num_steps=3, map_data=map_data, tracks=_tracks(poses), light_states=states, route=route)
    rgb = Rasterizer(scene).rasterize(2, _still_ego()).composite()
    assert rgb.shape == (128, 128, 3) and rgb.dtype == np.uint8
    r, g, b = (rgb[..., i].astype(int) for i in range(3))
    assert r[64, 32] > b[64, 32] + 60  # ego: orange
    assert b[56, 52] > r[56, 52] + 60  # agent: blue
    assert g[73, 10] > r[73, 10] + 40  # lane 3 under a green light
    assert r[10, 10] < 40 and g[10, 10] < 40  # off the road: dark


def _composite_by_hand(raster) -> np.ndarray:
    """The composite's definition, one whole-image over-blend a channel: background, the map
    layers in _MAP_STYLE's order, then agents and ego, each history oldest first, fading."""
    from planner_core.bev.raster import _AGENT_COLOUR, _BACKGROUND, _EGO_COLOUR, _MAP_STYLE

    rgb = np.empty((*raster.shape, 3), np.float32)
    rgb[:] = _BACKGROUND
    layers = [(name, colour, alpha) for name, colour, alpha in _MAP_STYLE if name in raster.channel_names]
    for prefix, colour in (("agents", _AGENT_COLOUR), ("ego", _EGO_COLOUR)):
        history = [n for n in raster.channel_names if n.startswith(prefix + "_t")]
        for age, name in reversed(list(enumerate(history))):
            fade = 1.0 - 0.75 * age / max(len(history) - 1, 1)
            layers.append((name, colour * (0.55 + 0.45 * fade), 0.35 + 0.65 * fade))
    for name, colour, alpha in layers:
        a = raster.channel(name).astype(np.float32)[..., None] * np.float32(alpha / 255.0)
        rgb += a * (colour - rgb)
    return np.clip(rgb + 0.5, 0, 255).astype(np.uint8)


@pytest.mark.parametrize("scene_id, step", [("intersection-0003", 60), ("nudge-0007", 30), ("follow-0000", 20)])
def test_the_composite_is_its_definition_pixel_for_pixel(scene_id, step):
    from planner_core.sources import load_scene
    from planner_core.world.scene import EgoState

    scene = load_scene(scene_id)
    raster = Rasterizer(scene).rasterize(step, EgoState.from_log(scene.ego, step, 10, scene.dt))
    assert raster.data.any(axis=(1, 2)).sum() > 10  # map layers and histories to blend
    np.testing.assert_array_equal(raster.composite(), _composite_by_hand(raster))


def test_the_route_channel_holds_the_overtaking_lane_the_log_drives_in():
    from planner_core.map.route import route_neighbour_lane_ids
    from planner_core.sources import load_scene

    scene = load_scene("slowlead-9001")  # a fresh seed: the ego's lane has a slow leader, a free lane to its left
    lanes = scene.map.lanes_by_id
    beside = route_neighbour_lane_ids(scene)
    assert beside and all(lanes[i].left_neighbour in scene.route.lane_ids or lanes[i].right_neighbour
                          in scene.route.lane_ids for i in beside)
    assert not set(beside) & set(scene.route.lane_ids)
    wide, narrow = Rasterizer(scene), Rasterizer(scene, RasterConfig(route_neighbours=False))
    # where the logged drive is over the 2 s after each step, as the route channel shows it
    on_wide, on_narrow = [], []
    for t in range(10, scene.num_steps - 20, 10):
        ego = EgoState.from_log(scene.ego, t, 10)
        a, b = wide.rasterize(t, ego), narrow.rasterize(t, ego)
        px = np.rint(a.frame.world_to_pixel(np.stack([scene.ego.x[t + 20], scene.ego.y[t + 20]]))).astype(int)
        if 0 <= px[0] < 128 and 0 <= px[1] < 128:
            on_wide.append(int(a.channel("route")[px[0], px[1]]))
            on_narrow.append(int(b.channel("route")[px[0], px[1]]))
        values = set(np.unique(a.channel("route")).tolist())
        assert values <= set(range(256)) and (128 in values or 255 in values)
        assert (a.channel("route") >= b.channel("route")).all()  # the route itself is unchanged
        assert (a.channel("route")[b.channel("route") == 255] == 255).all()
    # the log overtakes: in the narrow route its goal leaves the route, in the wide one never
    assert min(on_wide) >= 128 and min(on_narrow) == 0
