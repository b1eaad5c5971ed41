"""The training mix (issue 17): interaction, overtake and red-light flags on hand-built scenes
(red lights also on procedural intersections), the capped draw weights, the mix of a small seed range against counts made from the scenes themselves, and
the mix in the checkpoint's sidecar."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from planner_core.models.zoo import build_network, default_model_config
from planner_core.sources import load_scene
from planner_core.sources.synthetic.families import Family
from planner_core.sources.synthetic.world import make_scene_from_id
from planner_core.training.checkpoint import CheckpointError, read_info, save_checkpoint, sidecar_path
from planner_core.training.hard_cases import (
    CORRIDOR_HALF_WIDTH_M,
    box_distances,
    ego_path,
    interaction_agents,
    is_interaction,
    is_overtake,
    is_red_light,
    overtaken_agents,
    red_light_stops,
)
from planner_core.training.samples import SampleSpec, TurnClass, build_samples, scene_refs, turn_class
from planner_core.training.sampling import (
    EQUALISED_SAMPLING,
    HARD_CASE_SAMPLING,
    SampleMix,
    SamplingConfig,
    SamplingError,
    TurnWeighting,
    draw_weights,
    format_mix,
    mix_of,
    sample_families,
    sample_mix,
    turn_class_weights,
    weighted_median,
    weights_of,
)
from planner_core.training.train import WEIGHTS_DIR, TrainConfig, build_parser, config_from_args, epoch_indices, main
from planner_core.world.geometry import heading_near
from planner_core.world.scene import EgoTrack, LightState, MapData, StopLine
from tests.handmade import constant_velocity_tracks, straight_lane, straight_scene
from tests.test_checkpoint import CHANNELS, make_info

T = 10  # the step the flags are taken at; the ego of straight_scene (10 m/s from x = 0) is at x = 10 m
S, L, R = TurnClass.STRAIGHT, TurnClass.LEFT, TurnClass.RIGHT


def scene_with(*agents: tuple[float, float, float, float], ego_speed: float = 10.0):
    """straight_scene with agents (x, y, yaw, speed) given at step T (constant velocity)."""
    starts = [(x - np.cos(yaw) * v * T * 0.1, y - np.sin(yaw) * v * T * 0.1, yaw, v) for x, y, yaw, v in agents]
    return straight_scene(ego_speed=ego_speed, agents=starts)


# --- the flags on hand-built scenes ---------------------------------------------------------------


def test_box_distances_by_hand():
    points = np.array([[0.0, 0.0], [3.0, 0.0], [0.0, 4.0], [5.0, 5.0]])
    # a 4 x 2 m box at (0, 0) heading +x, and the same box turned by 90 degrees
    d = box_distances(points, np.zeros(2), np.zeros(2), np.array([0.0, np.pi / 2]), np.full(2, 4.0),
                      np.full(2, 2.0))
    np.testing.assert_allclose(d[0], [0.0, 1.0, 3.0, np.hypot(3.0, 4.0)])
    np.testing.assert_allclose(d[1], [0.0, 2.0, 2.0, np.hypot(4.0, 3.0)], atol=1e-12)


def test_the_path_follows_the_log_then_runs_straight_from_the_front_bumper():
    path = ego_path(straight_scene(ego_speed=10.0), T)
    np.testing.assert_allclose(path[0], [10.0 + 2.4, 0.0])  # the ego is 4.8 m long, at x = 10 m
    np.testing.assert_allclose(path[-1], [10.0 + 2.4 + 30.0, 0.0])
    assert len(path) == 61 and np.allclose(path[:, 1], 0.0)
    standing = straight_scene(ego_speed=0.0)  # no logged motion: straight on along the heading
    np.testing.assert_allclose(ego_path(standing, T)[[0, -1]], [[2.4, 0.0], [32.4, 0.0]])


def test_a_parked_car_ahead_in_the_lane_is_an_interaction_not_one_beside_or_behind():
    ahead = (25.0, -1.2, 0.0, 0.0)  # 15 m ahead, half into the lane (its inner edge 0.2 m off the path)
    cases = {
        "ahead": (ahead, True),
        "parked at the kerb, clear of the corridor": ((25.0, -2.8, 0.0, 0.0), False),  # inner edge 1.8 m off
        "in the next lane": ((25.0, 3.5, 0.0, 0.0), False),
        "behind": ((-5.0, 0.0, 0.0, 0.0), False),
        # the window ends 30 m past the front bumper (x = 42.4 m), the corridor half a lane beyond
        "beyond 30 m": ((42.4 + CORRIDOR_HALF_WIDTH_M + 0.1 + 2.0, 0.0, 0.0, 0.0), False),  # its rear 1.85 m on
        "at the far end of the window": ((42.4 + CORRIDOR_HALF_WIDTH_M - 0.1 + 2.0, 0.0, 0.0, 0.0), True),
        "slow leader (3 m/s, under half the ego's 10)": ((25.0, 0.0, 0.0, 3.0), True),
        "leader at 6 m/s": ((25.0, 0.0, 0.0, 6.0), False),
        "pedestrian crossing at 1.4 m/s": ((20.0, 1.0, np.pi / 2, 1.4), True),
    }
    for name, (agent, expected) in cases.items():
        assert is_interaction(scene_with(agent), T) is expected, name
    flags = interaction_agents(scene_with(ahead, (25.0, 3.5, 0.0, 0.0), (-5.0, 0.0, 0.0, 0.0)), T)
    assert flags.tolist() == [True, False, False]


def test_the_corridor_edge_is_half_a_lane_from_the_path():
    inside = 1.0 + CORRIDOR_HALF_WIDTH_M - 0.05  # centre of a 2 m wide box, its inner edge 1.70 m off the path
    outside = 1.0 + CORRIDOR_HALF_WIDTH_M + 0.05
    assert is_interaction(scene_with((25.0, -inside, 0.0, 0.0)), T)
    assert not is_interaction(scene_with((25.0, -outside, 0.0, 0.0)), T)


def test_the_corridor_follows_a_turning_log():
    scene = straight_scene(ego_speed=10.0)
    radius, n = 25.0, scene.num_steps  # a left turn on a 25 m circle centred at (0, 25), from t = 0
    angle = np.arange(n) * 0.1 * 10.0 / radius
    yaw = np.arctan2(np.sin(angle), np.cos(angle))
    ego = EgoTrack(x=radius * np.sin(angle), y=radius * (1 - np.cos(angle)), yaw=yaw, speed=np.full(n, 10.0))
    turning = scene.replace(ego=ego)
    assert turn_class(turning, T) == TurnClass.LEFT
    arc = 30.0 / radius  # the logged position at t + 2 s, 30 m along the circle
    on_arc = (radius * np.sin(arc), radius * (1 - np.cos(arc)))
    pose = ego.pose(T)
    straight_on = (pose[0] + 20.0 * np.cos(pose[2]), pose[1] + 20.0 * np.sin(pose[2]))  # 20 m along the heading
    end_yaw = ego.yaw[T + 20]  # the log ends 20 m along the arc; 8 m further along its last heading:
    extension = (on_arc[0] + 8.0 * np.cos(end_yaw), on_arc[1] + 8.0 * np.sin(end_yaw))
    parked = [(x, y, 0.0, 0.0) for x, y in (on_arc, straight_on, extension)]
    agents = constant_velocity_tracks(n, 0.1, parked, size=(1.0, 1.0))
    assert interaction_agents(turning.replace(agents=agents), T).tolist() == [True, False, True]


def test_overtake_is_getting_past_slower_traffic_within_two_seconds():
    cases = {
        "slow car in the next lane 10 m ahead (passed after 1.4 s)": ((20.0, 3.5, 0.0, 3.0), True),
        "the same car 20 m ahead (passed after 2.9 s)": ((30.0, 3.5, 0.0, 3.0), False),
        "a parked car (a nudge, not an overtake)": ((20.0, 3.5, 0.0, 0.0), False),
        "oncoming slow car": ((20.0, 3.5, np.pi, 3.0), False),
        "car at the ego's speed": ((20.0, 3.5, 0.0, 9.0), False),
        "slow car two lanes away (8 m)": ((20.0, 8.0, 0.0, 3.0), False),
        "slow car already beside the ego": ((9.0, 3.5, 0.0, 3.0), False),
    }
    for name, (agent, expected) in cases.items():
        assert is_overtake(scene_with(agent), T) is expected, name
    flags = overtaken_agents(scene_with((20.0, 3.5, 0.0, 3.0), (30.0, 3.5, 0.0, 3.0)), T)
    assert flags.tolist() == [True, False]


def test_a_red_or_yellow_light_whose_stop_line_is_on_the_path_is_a_red_light_frame():
    # straight_scene(with_light=True): lane 1 eastwards, its stop line across it at x = 200 m under
    # light 0, red throughout; the ego (4.8 m long, 10 m/s from x = 0) is at x = t m at step t,
    # its path runs from its front bumper (t + 2.4 m) to 30 m beyond (t + 32.4 m)
    scene = straight_scene(num_steps=241, with_light=True)
    cases = {
        "the line 30.6 m past the bumper, beyond the path": (167, False),
        "the line 29.6 m past the bumper": (168, True),
        "the bumper 0.6 m before the line": (197, True),
        "the bumper 0.4 m past the line": (198, False),
    }
    for name, (t, expected) in cases.items():
        assert is_red_light(scene, t) is expected, name
    assert red_light_stops(scene, 180).tolist() == [True] and red_light_stops(scene, 230).tolist() == [False]
    t = 190
    lights = scene.light_states.copy()
    for state, expected in ((LightState.RED, True), (LightState.YELLOW, True), (LightState.GREEN, False),
                            (LightState.UNKNOWN, False)):
        lights[t, 0] = state
        assert is_red_light(scene.replace(light_states=lights), t) is expected, state.name
    stop = scene.map.stop_lines[0]
    sign = MapData(lanes=scene.map.lanes, drivable_areas=scene.map.drivable_areas,
                   stop_lines=(StopLine(stop.points, stop.lane_id, light_id=None),))  # a stop sign
    assert not is_red_light(scene.replace(map=sign), t)
    # the same line across a westbound lane: the ego crosses it against the lane's direction
    westbound = straight_lane(1, 0.0, x0=250.0, x1=-50.0, light_id=0)
    oncoming = MapData(lanes=(westbound,) + scene.map.lanes[1:], drivable_areas=scene.map.drivable_areas,
                       stop_lines=scene.map.stop_lines)
    assert not is_red_light(scene.replace(map=oncoming), t)
    assert not is_red_light(straight_scene(), t)  # no stop lines at all


def test_red_light_frames_of_intersections_last_until_green_or_past_the_line():
    """On procedural intersections, a stop line is flagged at steps where its light is red or
    yellow and the ego's front bumper is before it (along its lane); once flagged, it stays so
    until the light turns green or the bumper passes the line. The training seeds 1000-1009 hold
    runs that end either way (a stop and go at a red light; a drive through on yellow)."""
    runs, ends = 0, {"green": 0, "passed": 0}
    for seed in range(1000, 1010):
        scene = make_scene_from_id(f"intersection-{seed}")
        ego, stops, lanes = scene.ego, scene.map.stop_lines, scene.map.lanes_by_id
        last = scene.num_steps - 1
        flags = np.stack([red_light_stops(scene, t) for t in range(last + 1)])  # (T, stop lines)
        assert flags.shape == (last + 1, len(stops))
        for j in np.flatnonzero(flags.any(0)):
            stop = stops[j]
            middle = stop.points.mean(0)
            _, lane_heading = heading_near(lanes[stop.lane_id].centreline, middle)
            along = np.array([np.cos(lane_heading), np.sin(lane_heading)])
            bumper = np.stack([ego.x, ego.y], -1) + ego.length / 2 * np.stack([np.cos(ego.yaw), np.sin(ego.yaw)], -1)
            ahead = (middle - bumper) @ along  # (T,) m from the bumper on to the line, along the lane
            state = scene.light_states[:, stop.light_id]
            on = np.flatnonzero(flags[:, j])
            assert stop.light_id is not None and np.isin(state[on], [LightState.RED, LightState.YELLOW]).all()
            assert (ahead[on] > 0).all() and (ahead[on] < 31.0).all()
            for t in on[~np.isin(on + 1, on) & (on < last)]:  # the last step of each run
                runs += 1
                green, passed = state[t + 1] == LightState.GREEN, ahead[t + 1] <= 0
                assert green or passed, (seed, int(j), int(t))
                ends["green" if green else "passed"] += 1
    assert runs >= 2 and ends["green"] >= 1 and ends["passed"] >= 1, ends


# --- weights --------------------------------------------------------------------------------------


def turns(straight: int, left: int, right: int) -> np.ndarray:
    return np.array([S] * straight + [L] * left + [R] * right, np.int8)


def test_turn_weights_are_capped_equalised_or_off():
    turn = turns(960, 20, 40)
    np.testing.assert_allclose(turn_class_weights(turn, SamplingConfig()), [1.0, 4.0, 4.0])
    np.testing.assert_allclose(turn_class_weights(turn, SamplingConfig(turn_cap=30.0)), [1.0, 30.0, 24.0])
    np.testing.assert_allclose(turn_class_weights(turn, EQUALISED_SAMPLING), [1.0, 48.0, 24.0])
    np.testing.assert_allclose(turn_class_weights(turn, SamplingConfig(TurnWeighting.NONE)), [1.0, 1.0, 1.0])
    np.testing.assert_allclose(turn_class_weights(turns(10, 20, 0), SamplingConfig()), [1.0, 0.5, 1.0])
    np.testing.assert_allclose(turn_class_weights(turns(0, 5, 3), SamplingConfig()), [1.0, 1.0, 1.0])


def test_no_turn_class_weighs_more_than_the_cap_times_straight():
    rng = np.random.default_rng(0)
    for cap in (1.0, 2.5, 4.0, 10.0):
        for _ in range(20):
            turn = rng.choice(3, size=int(rng.integers(20, 400)), p=rng.dirichlet([8.0, 1.0, 1.0])).astype(np.int8)
            hard = rng.random(len(turn)) < 0.1
            none = np.zeros(len(turn), bool)
            weights = draw_weights(turn, hard, none, none, SamplingConfig(turn_cap=cap))
            straight = weights[(turn == S) & ~hard]
            assert np.all(straight == 1.0) and weights.max() <= max(cap, 3.0) * straight.max()
            assert np.all(weights[hard] >= 3.0)
            counts = np.bincount(turn, minlength=3)
            for c in (L, R):  # below the cap a class keeps equalisation's weight
                plain = (turn == c) & ~hard
                if plain.any() and counts[S]:
                    assert weights[plain][0] == pytest.approx(min(cap, counts[S] / counts[c]))


def test_a_sample_takes_the_largest_of_its_turn_and_hard_case_weights():
    turn = np.array([S, S, S, S, L, S, S, S, S, S], np.int8)  # 9 straight, 1 left: the left is capped at 4
    interaction = np.array([0, 1, 0, 1, 1, 0, 0, 0, 0, 0], bool)
    overtake = np.array([0, 0, 1, 1, 0, 0, 0, 0, 0, 0], bool)
    red_light = np.array([0, 0, 0, 1, 1, 1, 0, 0, 0, 0], bool)
    config = SamplingConfig(interaction_weight=2.0, overtake_weight=5.0, red_light_weight=7.0)
    np.testing.assert_allclose(draw_weights(turn, interaction, overtake, red_light, config),
                               [1, 2, 5, 7, 7, 7, 1, 1, 1, 1])
    config = SamplingConfig(interaction_weight=2.0, overtake_weight=5.0, red_light_weight=1.0)  # not up-weighted
    np.testing.assert_allclose(draw_weights(turn, interaction, overtake, red_light, config),
                               [1, 2, 5, 5, 4, 1, 1, 1, 1, 1])
    np.testing.assert_allclose(draw_weights(turn, interaction, overtake, red_light,
                                            SamplingConfig(interaction_weight=6.0)), [1, 6, 3, 6, 6, 3, 1, 1, 1, 1])
    np.testing.assert_allclose(draw_weights(turn, interaction, overtake, red_light, HARD_CASE_SAMPLING),
                               [1, 3, 3, 3, 4, 3, 1, 1, 1, 1])
    with pytest.raises(SamplingError, match="alike"):
        draw_weights(turn, interaction[:3], overtake, red_light, HARD_CASE_SAMPLING)
    with pytest.raises(SamplingError, match="alike"):
        draw_weights(turn, interaction, overtake, red_light[:3], HARD_CASE_SAMPLING)
    with pytest.raises(SamplingError, match="not turn classes"):
        draw_weights(np.array([0, 3]), np.zeros(2, bool), np.zeros(2, bool), np.zeros(2, bool), HARD_CASE_SAMPLING)


@pytest.mark.parametrize("changes, message", [
    ({"turn_cap": 0.5}, "turn_cap must be a number in \\[1, 100\\], got 0.5"),
    ({"interaction_weight": float("nan")}, "interaction_weight must be a number"),
    ({"overtake_weight": True}, "overtake_weight must be a number"),
    ({"red_light_weight": 0.5}, "red_light_weight must be a number in \\[1, 100\\], got 0.5"),
    ({"red_light_weight": 101.0}, "red_light_weight must be a number"),
    ({"turns": "capped"}, "turns must be one of \\['none', 'capped', 'equalise'\\]"),
])
def test_sampling_config_is_checked(changes, message):
    with pytest.raises(SamplingError, match=message):
        SamplingConfig(**changes)


def test_weighted_median_splits_the_weight_in_half():
    values = np.array([5.0, 1.0, 3.0, 9.0])
    assert weighted_median(values, np.ones(4)) == 3.0
    assert weighted_median(values, np.array([1.0, 1.0, 1.0, 10.0])) == 9.0
    assert weighted_median(values, np.array([0.0, 10.0, 1.0, 1.0])) == 1.0


# --- the mix of a small seed range ----------------------------------------------------------------


@pytest.fixture(scope="module")
def small_set():
    """Two scenes per family (seeds 1000-1009), one sample every 20 steps, no heatmap."""
    return build_samples(scene_refs(1000, 10), SampleSpec(step_stride=20))


def test_sample_flags_are_those_of_the_logged_scenes(small_set):
    expected = {"turn": [], "interaction": [], "overtake": [], "red_light": [], "family": [], "speed": []}
    for ref in small_set.refs:
        scene = load_scene(ref.id)
        for t in small_set.spec.steps(scene.num_steps):
            expected["turn"].append(turn_class(scene, int(t)))
            expected["interaction"].append(is_interaction(scene, int(t)))
            expected["overtake"].append(is_overtake(scene, int(t)))
            expected["red_light"].append(is_red_light(scene, int(t)))
            expected["family"].append(list(Family).index(ref.family))
            expected["speed"].append(scene.ego.speed[int(t)])
    assert len(small_set) == len(expected["turn"]) == 80
    np.testing.assert_array_equal(small_set.turn, expected["turn"])
    np.testing.assert_array_equal(small_set.interaction, expected["interaction"])
    np.testing.assert_array_equal(small_set.overtake, expected["overtake"])
    np.testing.assert_array_equal(small_set.red_light, expected["red_light"])
    np.testing.assert_array_equal(sample_families(small_set), expected["family"])
    np.testing.assert_allclose(small_set.speed, expected["speed"], rtol=1e-6)
    # the range holds every kind of frame, so that the mix below is tested on all of them
    assert small_set.interaction.any() and small_set.overtake.any() and small_set.red_light.any()
    assert (small_set.turn != S).any()
    # red-light frames come from the intersection scenes, the only family with traffic lights
    assert (sample_families(small_set)[small_set.red_light] == list(Family).index(Family.INTERSECTION)).all()


def test_mix_counts_and_shares_of_a_small_seed_range(small_set):
    weights = weights_of(small_set, HARD_CASE_SAMPLING)
    mix = mix_of(small_set, weights)
    turn, n = np.asarray(small_set.turn), len(small_set)
    straight = int((turn == S).sum())
    by_hand = np.empty(n)  # the rule written out sample by sample
    for i in range(n):
        w = 1.0 if turn[i] == S else min(4.0, straight / int((turn == turn[i]).sum()))
        hard = small_set.interaction[i] or small_set.overtake[i] or small_set.red_light[i]
        by_hand[i] = max(w, 3.0 if hard else 1.0)
    np.testing.assert_allclose(weights, by_hand)
    total = by_hand.sum()
    family = sample_families(small_set)
    assert mix.num_samples == n == 80
    for i, part in enumerate(mix.families):
        assert part.name == list(Family)[i].value and part.samples == 16  # 2 scenes x 8 steps
        assert part.share == pytest.approx(by_hand[family == i].sum() / total, abs=1e-6)
    for c, part in enumerate(mix.turns):
        assert part.name == TurnClass.NAMES[c] and part.samples == int((turn == c).sum())
        assert part.share == pytest.approx(by_hand[turn == c].sum() / total, abs=1e-6)
    for part, flags in ((mix.interaction, small_set.interaction), (mix.overtake, small_set.overtake),
                        (mix.red_light, small_set.red_light)):
        assert part.samples == int(flags.sum())
        assert part.share == pytest.approx(by_hand[flags].sum() / total, abs=1e-6)
        assert part.share > part.samples / n  # up-weighted
    assert sum(p.share for p in mix.families) == pytest.approx(1.0, abs=1e-5)
    speed = np.asarray(small_set.speed, np.float64)
    m = mix.median_speed_mps
    assert by_hand[speed < m - 1e-3].sum() < total / 2 <= by_hand[speed <= m + 1e-3].sum()
    assert mix.sample_median_speed_mps == pytest.approx(np.median(speed), abs=1e-3)
    # an epoch's draws follow the weights
    drawn = np.concatenate([epoch_indices(small_set, weights, 0, e, 0, 1) for e in range(400)])
    for c, part in enumerate(mix.turns):
        assert np.mean(turn[drawn] == c) == pytest.approx(part.share, abs=0.01)
    table = format_mix(mix)
    assert table.count("\n") == 1 + len(Family) + 3 + 4 and "interaction" in table and "median ego speed" in table
    assert "red_light" in table and "pull_away" in table


def test_uniform_mix_is_the_share_of_samples(small_set):
    mix = mix_of(small_set, weights_of(small_set, None))
    for part in mix.families + mix.turns + (mix.interaction, mix.overtake, mix.red_light):
        assert part.share == pytest.approx(part.samples / len(small_set), abs=1e-6)
    assert mix.median_speed_mps == pytest.approx(np.sort(small_set.speed)[len(small_set) // 2 - 1], abs=1e-3)
    with pytest.raises(SamplingError, match="not all 0"):
        sample_mix(np.zeros(2), np.zeros(2), np.zeros(2), np.zeros(2), np.zeros(2), np.ones(2), np.zeros(2))
    with pytest.raises(SamplingError, match="alike"):
        sample_mix(np.zeros(2), np.zeros(2), np.zeros(2), np.zeros(2), np.zeros(3), np.ones(2), np.ones(2))


# --- the recipe, the command line and the sidecar -------------------------------------------------


def test_weighted_models_get_the_hard_case_sampling_the_ablation_none():
    config = TrainConfig()
    assert {m: config.sampling_of(m) for m in ("M0", "M1", "M2d")} == dict.fromkeys(("M0", "M1", "M2d"),
                                                                                  HARD_CASE_SAMPLING)
    assert [config.sampling_of(m) for m in ("M2a", "M2b", "M2c")] == [None, None, None]
    assert HARD_CASE_SAMPLING == SamplingConfig(TurnWeighting.CAPPED, 4.0, 3.0, 3.0, 3.0)
    assert (EQUALISED_SAMPLING.interaction_weight, EQUALISED_SAMPLING.overtake_weight,
            EQUALISED_SAMPLING.red_light_weight) == (1.0, 1.0, 1.0)  # the rule before: no hard cases


def test_cli_rejects_a_cap_below_one(capsys):
    assert main(["M2d", "--turn-cap", "0.5", "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert err == "heatviz train: error: turn_cap must be a number in [1, 100], got 0.5\n"
    assert main(["M2d", "--red-light-weight", "0.5", "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert err == "heatviz train: error: red_light_weight must be a number in [1, 100], got 0.5\n"


def test_cli_red_light_weight_reaches_the_sampling():
    parser = build_parser()
    assert config_from_args(parser.parse_args(["M2d"])).sampling == HARD_CASE_SAMPLING
    sampling = config_from_args(parser.parse_args(["M2d", "--red-light-weight", "5"])).sampling
    assert sampling == SamplingConfig(red_light_weight=5.0)


def test_cli_perturbation_flags_change_only_the_perturbation_of_the_models_recipe(capsys):
    from planner_core.training.samples import METHOD_AUGMENTATION, NO_AUGMENTATION, AugmentConfig

    parser = build_parser()
    assert config_from_args(parser.parse_args(["M2d"])).augmentation("M2d") == METHOD_AUGMENTATION
    assert METHOD_AUGMENTATION.perturb_prob == 0.1 and METHOD_AUGMENTATION.perturb_lateral_m == 1.0
    changed = config_from_args(parser.parse_args(["M1", "--perturb", "0.2", "--perturb-lateral-m", "0.5"]))
    assert changed.augmentation("M1") == AugmentConfig(
        turn_balance=True, rotation_max_rad=METHOD_AUGMENTATION.rotation_max_rad, perturb_prob=0.2,
        perturb_lateral_m=0.5, perturb_heading_rad=METHOD_AUGMENTATION.perturb_heading_rad)
    ablation = config_from_args(parser.parse_args(["M2a", "--perturb-heading", "0.1"])).augmentation("M2a")
    assert ablation == AugmentConfig(perturb_heading_rad=0.1) and ablation.perturb_prob == NO_AUGMENTATION.perturb_prob
    assert main(["M2d", "--perturb", "1.5", "--no-progress"]) == 2
    assert capsys.readouterr().err == "heatviz train: error: perturb_prob must lie in [0, 1], got 1.5\n"


def test_the_schedule_and_raster_flags_reach_the_config():
    parser = build_parser()
    default = config_from_args(parser.parse_args(["M2d"]))
    assert (default.train_scenes, default.lr, default.lr_schedule) == (500, 1e-4, "constant")
    assert not default.raster.junction_lights
    given = config_from_args(parser.parse_args(["M2d", "--train-scenes", "1000", "--lr", "2e-4", "--lr-schedule",
                                                "cosine", "--junction-lights"]))
    assert (given.train_scenes, given.lr, given.lr_schedule) == (1000, 2e-4, "cosine") and given.raster.junction_lights
    assert not config_from_args(parser.parse_args(["M0", "--no-junction-lights"])).raster.junction_lights


def test_sidecar_keeps_the_mix_and_older_sidecars_load_without_it(tmp_path, small_set):
    import dataclasses

    torch.manual_seed(0)
    net = build_network(default_model_config("M2d", len(CHANNELS), width=8)).eval()
    info = make_info("M2d", net)
    mix = mix_of(small_set, weights_of(small_set, HARD_CASE_SAMPLING))
    info = dataclasses.replace(info, training=dataclasses.replace(info.training, sampling=HARD_CASE_SAMPLING,
                                                                  mix=mix))
    path = save_checkpoint(tmp_path / "M2d.safetensors", net, info)
    back = read_info(path).training
    assert back.sampling == HARD_CASE_SAMPLING and back.mix == mix and isinstance(back.mix, SampleMix)
    side = sidecar_path(path)
    data = json.loads(side.read_text())
    assert data["training"]["sampling"]["turns"] == "capped"
    assert [f["name"] for f in data["training"]["mix"]["families"]] == [f.value for f in Family]
    data["training"]["mix"]["families"][0]["extra"] = 1
    side.write_text(json.dumps(data))
    with pytest.raises(CheckpointError, match="unknown key 'extra'"):
        read_info(path)
    del data["training"]["mix"]["families"][0]["extra"]
    assert data["training"]["sampling"]["red_light_weight"] == 3.0 and data["training"]["mix"]["red_light"]
    # a sidecar from before the red-light flag: its sampler did not up-weight red-light frames and
    # its mix did not count them
    del data["training"]["sampling"]["red_light_weight"], data["training"]["mix"]["red_light"]
    side.write_text(json.dumps(data))
    before_flag = read_info(path).training
    assert before_flag.sampling == SamplingConfig(red_light_weight=1.0) and before_flag.mix.red_light is None
    assert before_flag.mix == dataclasses.replace(mix, red_light=None)
    assert "red_light" not in format_mix(before_flag.mix) and "overtake" in format_mix(before_flag.mix)
    shipped = read_info(WEIGHTS_DIR / "M2d.safetensors").training  # trained with the red-light flag
    assert shipped.sampling == SamplingConfig() and shipped.mix.red_light.samples > 0
    del data["training"]["sampling"], data["training"]["mix"]  # a sidecar from before issue 17
    side.write_text(json.dumps(data))
    old = read_info(path).training
    assert old.sampling is None and old.mix is None


def test_benchmark_prints_the_mix_before_and_after(capsys):
    from benchmarks.training_mix import main as mix_main

    assert mix_main(["--scenes", "5", "--stride", "40"]) == 0  # one scene per family, 4 samples each
    out = capsys.readouterr().out
    tables = out.split("\n\n")[1:4]
    assert [t.splitlines()[0].split(" (")[0] for t in tables] == [
        "uniform", "before: turn classes equalised",
        "after: turns capped at 4x, interaction x3, overtake x3, red light x3"]

    def share(table: str, name: str) -> str:
        rows = [line for line in table.splitlines()[1:] if name in line.split()]
        return rows[0].split("->")[1].strip()

    # intersection-1002 turns left at step 130 only (1 of 20 samples) and brakes for a red light
    # at steps 50 and 90 (2 red-light frames; green from step 105), nudge-1003 has the parked car
    # ahead at steps 10 and 50 (2 interaction frames), slowlead-1004's expert pulls out late and
    # passes its leader around step 90 (1 overtake frame); before: 19 straight x 1 and the left x 19
    # (the hard cases not up-weighted); after: weights 14 x 1, 5 x 3 (2 interaction, 2 red-light,
    # 1 overtake) and 4 for the left, 33 in all
    assert [share(t, "left") for t in tables] == ["5.0%", "50.0%", f"{4 / 33:.1%}"]
    assert [share(t, "straight") for t in tables] == ["95.0%", "50.0%", f"{29 / 33:.1%}"]
    assert [share(t, "interaction") for t in tables] == ["10.0%", f"{2 / 38:.1%}", f"{6 / 33:.1%}"]
    assert [share(t, "overtake") for t in tables] == ["5.0%", f"{1 / 38:.1%}", f"{3 / 33:.1%}"]
    assert [share(t, "red_light") for t in tables] == ["10.0%", f"{2 / 38:.1%}", f"{6 / 33:.1%}"]


def test_pull_away_samples_are_read_off_the_label_and_weighted_only_when_asked():
    from planner_core.training.hard_cases import pull_away

    speed = np.array([0.0, 0.0, 2.0, 2.0, 8.0])
    reach = np.array([2.5, 1.5, 6.5, 5.0, 30.0])  # metres to the label's last waypoint
    waypoints = np.zeros((5, 20, 3))
    waypoints[:, -1, 0] = reach
    # 0 m/s -> at least 2 m; 2 m/s -> at least 6 m; 8 m/s is no pull-away however far its goal
    np.testing.assert_array_equal(pull_away(speed, waypoints), [True, False, True, False, False])
    straight = np.zeros(5, np.int64)
    none = np.zeros(5, bool)
    pulling = pull_away(speed, waypoints)
    np.testing.assert_allclose(draw_weights(straight, none, none, none, SamplingConfig(), pulling), 1.0)
    np.testing.assert_allclose(draw_weights(straight, none, none, none, SamplingConfig(pull_away_weight=5.0), pulling),
                               [5, 1, 5, 1, 1])
    with pytest.raises(SamplingError, match="pull_away_weight must be a number in \\[1, 100\\], got 0.5"):
        SamplingConfig(pull_away_weight=0.5)
    mix = sample_mix(np.zeros(5), straight, none, none, none, speed, np.where(pulling, 5.0, 1.0), pulling)
    assert mix.pull_away.samples == 2 and mix.pull_away.share == pytest.approx(10 / 13, abs=1e-6)
