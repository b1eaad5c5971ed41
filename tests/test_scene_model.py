import dataclasses

import numpy as np
import pytest

from planner_core.bev.frame import BevConfig
from planner_core.world.scene import AgentStates, EgoState, MapData, SceneError, Tracks
from tests.handmade import straight_lane, straight_scene


def test_handmade_scene_validates():
    scene = straight_scene(agents=[(20.0, 0.0, 0.0, 8.0)])
    assert scene.num_steps == 181 and scene.agents.num_agents == 1
    assert scene.duration_s == pytest.approx(18.0)


def test_tracks_shape_mismatch_is_named():
    tracks = straight_scene(agents=[(20.0, 0.0, 0.0, 8.0)]).agents
    with pytest.raises(SceneError, match="tracks x must be"):
        dataclasses.replace(tracks, x=tracks.x[:, :0])


def test_tracks_non_finite_where_valid_rejected_but_ignored_where_invalid():
    tracks = straight_scene(agents=[(20.0, 0.0, 0.0, 8.0)]).agents
    x = tracks.x.copy()
    x[5, 0] = np.nan
    with pytest.raises(SceneError, match="non-finite"):
        dataclasses.replace(tracks, x=x)
    valid = tracks.valid.copy()
    valid[5, 0] = False
    dataclasses.replace(tracks, x=x, valid=valid)  # fine: invalid entries are ignored


def test_unwrapped_yaw_and_bad_dtype_rejected():
    ego = straight_scene().ego
    with pytest.raises(SceneError, match="yaw must be wrapped"):
        dataclasses.replace(ego, yaw=ego.yaw + 4.0)
    with pytest.raises(SceneError, match="float64"):
        dataclasses.replace(ego, x=ego.x.astype(np.float32))


def test_map_rejects_unknown_successor_and_duplicate_ids():
    with pytest.raises(SceneError, match="unknown lanes"):
        MapData(lanes=(straight_lane(1, 0.0, successors=(9,)),))
    with pytest.raises(SceneError, match="unique"):
        MapData(lanes=(straight_lane(1, 0.0), straight_lane(1, 3.5)))


def test_scene_rejects_light_and_route_references():
    scene = straight_scene(with_light=True)
    with pytest.raises(SceneError, match="refers to light"):
        scene.replace(light_states=scene.light_states[:, :0])
    with pytest.raises(SceneError, match="agent tracks have"):
        scene.replace(agents=Tracks.empty(10))


def test_ego_state_from_log_history_order_and_validity():
    scene = straight_scene(ego_speed=10.0)
    state = EgoState.from_log(scene.ego, 3, history_steps=5)
    assert state.x == pytest.approx(3.0)
    np.testing.assert_allclose(state.history[:3, 0], [2.0, 1.0, 0.0])
    np.testing.assert_array_equal(state.history_valid, [True, True, True, False, False])
    nxt = state.advanced(4.0, 0.0, 0.0, 10.0)
    np.testing.assert_allclose(nxt.history[:4, 0], [3.0, 2.0, 1.0, 0.0])
    np.testing.assert_array_equal(nxt.history_valid, [True, True, True, True, False])


def test_bev_ego_pixel_and_hand_computed_points():
    cfg = BevConfig()
    assert (cfg.ego_row, cfg.ego_col) == (64, 32)
    frame = cfg.frame((100.0, 50.0, 0.0))
    # 10 m ahead, 4 m left -> 20 px right of col 32, 8 px above row 64
    np.testing.assert_allclose(frame.world_to_pixel(np.array([110.0, 54.0])), [56.0, 52.0])
    turned = cfg.frame((100.0, 50.0, np.pi / 2))  # facing +y: ahead is +y, left is -x
    np.testing.assert_allclose(turned.world_to_pixel(np.array([96.0, 60.0])), [56.0, 52.0], atol=1e-9)
    pix = np.array([[0.0, 0.0], [127.0, 5.5]])
    np.testing.assert_allclose(turned.world_to_pixel(turned.pixel_to_world(pix)), pix, atol=1e-9)


def test_bev_rotation_offset_keeps_ego_pixel_and_rotates_world():
    frame = BevConfig().frame((0.0, 0.0, 0.0), rotation_offset_rad=np.pi / 2)
    np.testing.assert_allclose(frame.world_to_pixel(np.array([0.0, 0.0])), [64, 32])
    # with the frame turned left by 90 degrees, a point 10 m ahead of the ego appears 10 m to the right
    np.testing.assert_allclose(frame.world_to_pixel(np.array([10.0, 0.0])), [84.0, 32.0], atol=1e-9)


def test_bev_config_validation():
    with pytest.raises(ValueError, match="pixel_size_m must be positive"):
        BevConfig(pixel_size_m=0.0)
    with pytest.raises(ValueError, match="ego_fraction_col"):
        BevConfig(ego_fraction_col=1.5)


def test_tracks_slice_by_step_and_agent_and_give_one_steps_agent_states():
    tracks = straight_scene(agents=[(20.0, 0.0, 0.0, 5.0), (40.0, 3.5, 0.0, 0.0), (-30.0, 0.0, 0.0, 12.0)]).agents
    part = tracks.steps(slice(5, 9)).columns(np.array([2, 0]))
    assert part.valid.shape == (4, 2) and part.num_steps == 4 and part.num_agents == 2
    np.testing.assert_array_equal(part.x, tracks.x[5:9][:, [2, 0]])
    np.testing.assert_array_equal(part.track_ids, tracks.track_ids[[2, 0]])
    picked = tracks.steps(np.array([3, 7]))
    np.testing.assert_array_equal(picked.y, tracks.y[[3, 7]])
    now = tracks.at(7)
    assert isinstance(now, AgentStates) and now.count == 3
    np.testing.assert_array_equal(now.x, tracks.x[7])
    np.testing.assert_array_equal(now.velocity, np.stack([tracks.vx[7], tracks.vy[7]], -1))
    np.testing.assert_array_equal(now.track_ids, tracks.track_ids)


def test_agent_states_keep_only_the_valid_agents_and_check_their_shapes():
    tracks = straight_scene(agents=[(20.0, 0.0, 0.0, 5.0), (40.0, 3.5, 0.0, 0.0)]).agents
    valid = tracks.valid.copy()
    valid[4, 0] = False
    states = dataclasses.replace(tracks, valid=valid).at(4).valid_only()
    assert states.count == 1 and states.track_ids.tolist() == [tracks.track_ids[1]]
    assert states.valid.all() and states.x[0] == tracks.x[4, 1]
    assert AgentStates.empty().count == 0
    with pytest.raises(SceneError, match="agent states y must be shaped like x"):
        AgentStates(*(np.zeros(2) if name != "y" else np.zeros(3) for name in AgentStates.FIELDS))
