"""The Argoverse 2 adapter on the real sensor log and scenario in ../shared/data/av2 (docs/design.md, "Real data")."""

from __future__ import annotations

import json
import math
import subprocess

import numpy as np
import pytest

from planner_core import metrics as M
from planner_core import simulation as sim
from planner_core.bev.raster import LIGHT_CHANNELS, Rasterizer
from planner_core.models.log import LogPlanner
from planner_core.sources import SceneIdError, describe_source, load_scene
from planner_core.sources.av2 import Layout, find_files, load_av2_scene, quaternion_matrices
from planner_core.sources.real_log import LogReadError
from planner_core.world.geometry import project_to_polyline, wrap_angle
from planner_core.world.scene import AgentKind, EgoState
from tests.real_data import assert_box_drawn, corrupt_copy, isolated_vehicle, real_data, rerun_executable

SENSOR = "av2/sensor/adcf7d18-0510-35b0-a2fa-b4cea13a6d76"
SCENARIO = "av2/forecasting/0a1e6f0a-1817-4a98-b02e-db8c9327d151"


def table(path):
    import pyarrow.parquet as pq
    from pyarrow import feather

    t = pq.read_table(path) if path.suffix == ".parquet" else feather.read_table(path)
    return {name: np.array(t.column(name).to_pylist()) for name in t.column_names}


@pytest.fixture(scope="module")
def sensor_dir():
    return real_data(SENSOR)


@pytest.fixture(scope="module")
def scenario_dir():
    return real_data(SCENARIO)


@pytest.fixture(scope="module")
def sensor(sensor_dir):
    return load_scene(f"av2:{sensor_dir}")


@pytest.fixture(scope="module")
def scenario(scenario_dir):
    return load_scene(f"av2:{scenario_dir}")


def test_layouts_are_recognised(sensor_dir, scenario_dir):
    assert find_files(sensor_dir).layout is Layout.SENSOR
    assert find_files(scenario_dir).layout is Layout.SCENARIO


def test_sensor_log_counts_match_the_file(sensor, sensor_dir):
    rows = table(sensor_dir / "annotations.feather")
    assert sensor.num_steps == len(np.unique(rows["timestamp_ns"])) == 156  # the README's figures
    assert sensor.agents.num_agents == len(np.unique(rows["track_uuid"])) == 146
    assert int(sensor.agents.valid.sum()) == len(rows["timestamp_ns"])
    assert sensor.dt == pytest.approx(0.1) and sensor.id == f"av2:{sensor_dir}" and sensor.source == "av2"


def test_sensor_categories_become_kinds(sensor, sensor_dir):
    rows = table(sensor_dir / "annotations.feather")
    first = {}
    for uuid, category in zip(rows["track_uuid"], rows["category"]):
        first.setdefault(uuid, category)
    expected = {"REGULAR_VEHICLE": AgentKind.VEHICLE, "BUS": AgentKind.VEHICLE, "PEDESTRIAN": AgentKind.PEDESTRIAN,
                "BOLLARD": AgentKind.STATIC, "CONSTRUCTION_CONE": AgentKind.STATIC, "BICYCLE": AgentKind.CYCLIST}
    kinds = dict(zip(first, sensor.agents.kind))  # columns in order of first appearance
    for uuid, category in first.items():
        if category in expected:
            assert kinds[uuid] == expected[category], category


def test_sensor_ego_pose_at_the_first_frame_equals_the_files(sensor, sensor_dir):
    poses = table(sensor_dir / "city_SE3_egovehicle.feather")
    t0 = np.unique(table(sensor_dir / "annotations.feather")["timestamp_ns"])[0]
    i = int(np.flatnonzero(poses["timestamp_ns"] == t0)[0])  # the log has a pose at each sweep
    rotation = quaternion_matrices(*(np.array([poses[k][i]]) for k in ("qw", "qx", "qy", "qz")))[0]
    assert sensor.ego.x[0] == pytest.approx(poses["tx_m"][i], abs=1e-9)
    assert sensor.ego.y[0] == pytest.approx(poses["ty_m"][i], abs=1e-9)
    assert sensor.ego.yaw[0] == pytest.approx(math.atan2(rotation[1, 0], rotation[0, 0]), abs=1e-9)
    driven = np.hypot(np.diff(sensor.ego.x), np.diff(sensor.ego.y)).sum()
    assert 30.0 < driven < 50.0  # "the ego drives about 40 m"


def test_sensor_cuboids_are_moved_into_the_city_frame(sensor, sensor_dir):
    rows = table(sensor_dir / "annotations.feather")
    poses = table(sensor_dir / "city_SE3_egovehicle.feather")
    k = 0
    i = int(np.flatnonzero(poses["timestamp_ns"] == rows["timestamp_ns"][k])[0])
    rotation = quaternion_matrices(*(np.array([poses[q][i]]) for q in ("qw", "qx", "qy", "qz")))[0]
    local = np.array([rows["tx_m"][k], rows["ty_m"][k], rows["tz_m"][k]])
    city = rotation @ local + np.array([poses["tx_m"][i], poses["ty_m"][i], poses["tz_m"][i]])
    t = int(np.searchsorted(np.unique(rows["timestamp_ns"]), rows["timestamp_ns"][k]))
    assert sensor.agents.valid[t, 0]
    assert (sensor.agents.x[t, 0], sensor.agents.y[t, 0]) == pytest.approx((city[0], city[1]), abs=1e-6)
    assert sensor.agents.length[t, 0] == pytest.approx(rows["length_m"][k])


def test_scenario_counts_and_ego_match_the_file(scenario, scenario_dir):
    path = next(scenario_dir.glob("scenario_*.parquet"))
    rows = table(path)
    assert scenario.num_steps == int(rows["timestep"].max()) + 1 == 110
    ids = set(rows["track_id"])
    assert scenario.agents.num_agents == len(ids) - 1  # all but the AV, which is the ego
    assert int(scenario.agents.valid.sum()) == int((rows["track_id"] != "AV").sum())
    av = (rows["track_id"] == "AV") & (rows["timestep"] == 0)
    assert scenario.ego.x[0] == pytest.approx(rows["position_x"][av][0], abs=1e-9)
    assert scenario.ego.y[0] == pytest.approx(rows["position_y"][av][0], abs=1e-9)
    assert scenario.ego.yaw[0] == pytest.approx(float(wrap_angle(rows["heading"][av][0])), abs=1e-9)
    j = int(np.flatnonzero(scenario.agents.track_ids == int(rows["track_id"][0]))[0])
    assert scenario.agents.x[rows["timestep"][0], j] == pytest.approx(rows["position_x"][0])


@pytest.mark.parametrize("which", ["sensor", "scenario"])
def test_map_matches_the_json(which, request):
    scene = request.getfixturevalue(which)
    folder = request.getfixturevalue(f"{which}_dir")
    data = json.loads(find_files(folder).map.read_text())
    assert len(scene.map.lanes) == len(data["lane_segments"])
    assert len(scene.map.drivable_areas) == len(data["drivable_areas"])
    assert len(scene.map.crosswalks) == len(data["pedestrian_crossings"])
    lanes = scene.map.lanes_by_id
    assert sum(lane.is_intersection for lane in lanes.values()) == sum(
        bool(s["is_intersection"]) for s in data["lane_segments"].values())
    for key, seg in data["lane_segments"].items():
        lane = lanes[int(key)]
        assert set(lane.successors) == {s for s in seg["successors"] if s in lanes}
        left = np.array([[p["x"], p["y"]] for p in seg["left_lane_boundary"]])
        np.testing.assert_allclose(lane.left_boundary[[0, -1]], left[[0, -1]])
        for neighbour in (lane.left_neighbour, lane.right_neighbour):
            if neighbour is not None:  # kept neighbours run the same way
                assert neighbour in (seg.get("left_neighbor_id"), seg.get("right_neighbor_id"))


@pytest.mark.parametrize("which", ["sensor", "scenario"])
def test_route_follows_the_logged_path(which, request):
    scene = request.getfixturevalue(which)
    assert scene.route is not None and len(scene.route.lane_ids) >= 2
    lanes = scene.map.lanes_by_id
    for a, b in zip(scene.route.lane_ids[:-1], scene.route.lane_ids[1:]):
        lane = lanes[a]
        assert b in lane.successors or b in (lane.left_neighbour, lane.right_neighbour)
    _, offset = project_to_polyline(np.stack([scene.ego.x, scene.ego.y], -1), scene.route.polyline)
    assert np.abs(offset).max() < 1.5  # the logged ego drives along its route
    end_s, _ = project_to_polyline(np.array([[scene.ego.x[-1], scene.ego.y[-1]]]), scene.route.polyline)
    assert np.linalg.norm(np.diff(scene.route.polyline, axis=0), axis=-1).sum() > end_s[0] + 20.0  # route ahead


@pytest.mark.parametrize("which", ["sensor", "scenario"])
def test_no_light_states_says_so_and_leaves_light_channels_empty(which, request):
    scene = request.getfixturevalue(which)
    assert scene.light_states.shape == (scene.num_steps, 0)
    assert any("no traffic-light states" in note for note in scene.notes)
    raster = Rasterizer(scene).rasterize(20, EgoState.from_log(scene.ego, 20, 10))
    for name in LIGHT_CHANNELS.values():
        assert raster.channel(name).max() == 0
    for name in ("drivable_area", "lane_boundaries", "lane_centrelines", "route"):
        assert raster.channel(name).max() == 255, name


def test_an_agents_box_lands_on_the_expected_pixels(sensor):
    t, j = isolated_vehicle(sensor)
    assert_box_drawn(sensor, t, j)


@pytest.mark.parametrize("which", ["sensor", "scenario"])
def test_log_planner_has_no_at_fault_collision_and_stays_on_the_drivable_area(which, request):
    scene = request.getfixturevalue(which)
    run = sim.run_scene(scene, LogPlanner())
    r = run.rollout
    assert r.num_steps == scene.num_steps - 30
    assert np.hypot(r.x - scene.ego.x[r.t], r.y - scene.ego.y[r.t]).max() < 0.01  # it retraces its log
    assert run.result.num_at_fault_collisions == 0
    off_road = M.off_road_distance(scene, r)
    assert off_road.valid.all() and off_road.values.max() <= M.OFF_ROAD_TOLERANCE_M
    assert run.result.drivable_compliant is True and run.result.passed
    assert run.result.progress_ratio == pytest.approx(1.0)


@pytest.mark.parametrize("which", ["sensor", "scenario"])
def test_replay_writes_a_recording_rerun_verifies(which, request, tmp_path):
    from heatviz.replay import record_to_file

    scene = request.getfixturevalue(which)
    out = tmp_path / f"{which}.rrd"
    stats = record_to_file(scene, [LogPlanner()], out, sim.SimConfig(num_steps=3), progress=False)
    assert stats.steps == 3
    proc = subprocess.run([rerun_executable(), "rrd", "verify", str(out)], capture_output=True, text=True,
                          timeout=120, check=False)
    assert proc.returncode == 0, proc.stderr


def test_list_source_describes_the_folder(scenario_dir):
    (line,) = describe_source(f"av2:{scenario_dir}")
    assert "motion-forecasting scenario" in line and "110 steps" in line


SENSOR_MAP = "map/log_map_archive_adcf7d18-0510-35b0-a2fa-b4cea13a6d76____PIT_city_57819.json"


@pytest.mark.parametrize("relative, how", [
    ("annotations.feather", "truncate"), ("annotations.feather", "flip_middle"), ("annotations.feather", "flip_head"),
    ("city_SE3_egovehicle.feather", "truncate"), ("city_SE3_egovehicle.feather", "flip_middle"),
    ("city_SE3_egovehicle.feather", "delete"), (SENSOR_MAP, "truncate"), (SENSOR_MAP, "flip_middle"),
    (SENSOR_MAP, "delete"),
])
def test_corrupt_sensor_log_is_a_one_line_error_naming_the_file(sensor_dir, tmp_path, relative, how):
    copy = corrupt_copy(sensor_dir, tmp_path, relative, how)
    with pytest.raises(LogReadError) as err:
        load_av2_scene(copy)
    message = str(err.value)
    assert "\n" not in message
    assert "expected" in message or "cannot read" in message
    assert str(copy / relative) in message or (how == "delete" and str(copy) in message)


@pytest.mark.parametrize("pattern, how", [
    ("scenario_*.parquet", "truncate"), ("scenario_*.parquet", "flip_middle"), ("scenario_*.parquet", "flip_head"),
    ("log_map_archive_*.json", "truncate"), ("log_map_archive_*.json", "flip_middle"),
])
def test_corrupt_scenario_is_a_one_line_error_naming_the_file(scenario_dir, tmp_path, pattern, how):
    relative = next(scenario_dir.glob(pattern)).name
    copy = corrupt_copy(scenario_dir, tmp_path, relative, how)
    with pytest.raises(LogReadError) as err:
        load_av2_scene(copy)
    message = str(err.value)
    assert "\n" not in message and str(copy / relative) in message


def test_map_json_with_the_wrong_shape_is_a_clean_error(scenario_dir, tmp_path):
    copy = corrupt_copy(scenario_dir, tmp_path, next(scenario_dir.glob("log_map_archive_*.json")).name, "truncate")
    target = next(copy.glob("log_map_archive_*.json"))
    target.write_text(json.dumps({"lane_segments": {"1": {"left_lane_boundary": [{"x": 0}]}}}))
    with pytest.raises(LogReadError, match="lane_segments, drivable_areas and pedestrian_crossings"):
        load_av2_scene(copy)


def test_folder_of_neither_layout_or_missing_is_a_one_line_error(tmp_path, sensor_dir):
    with pytest.raises(LogReadError, match="expected an Argoverse 2 sensor log .* or motion-forecasting scenario"):
        load_scene(f"av2:{tmp_path}")
    with pytest.raises(SceneIdError, match="does not exist"):
        load_scene(f"av2:{tmp_path / 'missing'}")
    with pytest.raises(LogReadError, match="a folder"):
        load_scene(f"av2:{sensor_dir / 'annotations.feather'}")
