"""What a replay recording holds, read back from the .rrd: entities of every planner, scalars that
agree with the logged arrays, the `step` and `time` timelines, the heatmap on its goal region with
its colour bar, M1's cost map and candidates, nothing heatmap-like for M0, the A - B heatmap view,
properties, events, determinism, interrupts and `heatviz view`."""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import rerun as rr
import torch
from handmade import DriftingStop, straight_scene
from progress_bars import read_until_done
from rrd_query import images_of, read_contents, rows_of, scalars_of, static_rows_of, times_of

from heatviz.palette import heatmap_overlay
from heatviz.replay import ReplayInterrupted, record_to_file
from heatviz.rerun_sink import (
    COMPARE_DIFFERENCE,
    OUTSIDE,
    decode_costs,
    decode_values,
    label_anchor,
    label_box,
    time_at,
)
from planner_core.bev.frame import BevConfig
from planner_core.bev.raster import RasterConfig, channel_names
from planner_core.bev.targets import target_config
from planner_core.models.learned import LearnedPlanner
from planner_core.models.registry import build_planner
from planner_core.models.zoo import build_network, default_model_config
from planner_core.simulation.config import SimConfig
from planner_core.sources import load_scene

SCENE = "follow-0001"
STEPS = 12
RERUN = shutil.which("rerun", path=str(Path(sys.executable).parent)) or "rerun"
HEATVIZ = shutil.which("heatviz", path=str(Path(sys.executable).parent)) or "heatviz"


def untrained_heatmap_planner(model_id: str = "M2c") -> LearnedPlanner:
    """A second heatmap planner (random weights, fixed seed) to compare against the shipped M2d."""
    torch.manual_seed(0)
    channels = channel_names(RasterConfig())
    return LearnedPlanner(build_network(default_model_config(model_id, len(channels))), model_id, channels)


@pytest.fixture(scope="module")
def compare_recording(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("rec") / "compare.rrd"
    record_to_file(load_scene(SCENE), [build_planner("M2d"), untrained_heatmap_planner(), build_planner("expert")],
                   path, SimConfig(num_steps=STEPS), progress=False, target_config=target_config("M2d"),
                   flags={"compare": "M2d M2c expert"})
    return path


def test_recording_verifies_with_rerun(compare_recording):
    proc = subprocess.run([RERUN, "rrd", "verify", str(compare_recording)], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr


@pytest.mark.parametrize("planner", ["M2d", "M2c"])
def test_every_entity_of_a_heatmap_planner_is_there_on_both_timelines(compare_recording, planner):
    contents = read_contents(compare_recording)
    assert {"step", "time"} <= contents.timelines and not {"frame", "sim_time"} & contents.timelines
    per_step = [f"/{planner}/bev/raster", f"/{planner}/bev/heatmap", f"/{planner}/bev/heatmap_band",
                f"/{planner}/bev/legend/heatmap", f"/{planner}/bev/legend/heatmap/range",
                f"/{planner}/bev/heatmap/goal", f"/{planner}/bev/heatmap/goal/label", f"/{planner}/bev/heatmap/modes",
                f"/{planner}/bev/plan", f"/{planner}/bev/log_future",
                f"/{planner}/pred/heatmap", f"/{planner}/gt/heatmap", f"/{planner}/gt/positive",
                f"/{planner}/gt/negative", f"/{planner}/gt/road_mask", f"/{planner}/gt/loss_weight",
                f"/{planner}/gt/patch", f"/{planner}/gt/goal", f"/{planner}/gt/difference",
                f"/world/{planner}/ego", f"/world/{planner}/plan", f"/world/{planner}/log_future"]
    per_step += [f"/{planner}/bev/channels/{name}" for name in channel_names(RasterConfig())]
    for entity in per_step:
        assert entity in contents.entities, entity
        assert contents.rows_per_entity[entity] >= STEPS, entity
    for name in ("heatmap_max", "heatmap_entropy_nats", "heatmap_modes", "heatmap_at_logged_goal", "goal_error_m",
                 "target_loss", "mass_off_road", "mass_on_agents", "last_waypoint_to_goal_m", "speed_mps",
                 "accel_mps2", "min_agent_distance_m", "inference_ms"):
        assert f"/{planner}/metrics/{name}" in contents.entities, name
    assert {"/world/map/drivable_area", "/world/map/lane_boundaries"} <= contents.static_entities
    assert f"/{planner}/events" in contents.entities


def test_images_have_the_raster_shape(compare_recording):
    shape = BevConfig().shape
    raster = images_of(compare_recording, "/M2d/bev/raster")
    heatmap = images_of(compare_recording, "/M2d/pred/heatmap", "DepthImage")
    assert len(raster) == STEPS and len(heatmap) == STEPS
    assert all(image.shape == (*shape, 3) and image.dtype == np.uint8 for image in raster.values())
    assert all(image.shape == shape and image.dtype == np.uint16 for image in heatmap.values())
    channel = images_of(compare_recording, "/M2d/bev/channels/drivable_area")
    assert all(image.shape == shape for image in channel.values())
    assert any(image.any() for image in channel.values())


def test_heatmap_scalars_agree_with_the_logged_heatmap(compare_recording):
    heatmaps = {f: decode_values(h) for f, h in images_of(compare_recording, "/M2d/pred/heatmap", "DepthImage").items()}
    maxima = scalars_of(compare_recording, "/M2d/metrics/heatmap_max")
    assert set(maxima) == set(heatmaps)
    for frame, heatmap in heatmaps.items():
        assert maxima[frame] == pytest.approx(float(heatmap.max()), abs=1e-4)
    # the chosen goal is the logged heatmap's argmax within the goal search box (the whole
    # heatmap's maximum may lie outside it, where the model was never trained)
    r0, c0, r1, c1 = build_planner("M2d").network.config.goal_search_box
    goals = dict(rows_of(compare_recording, "/M2d/bev/heatmap/goal", "Points2D:positions"))
    for frame, ((col, row),) in goals.items():
        assert r0 <= round(row) < r1 and c0 <= round(col) < c1
        box_max = float(heatmaps[frame][r0:r1, c0:c1].max())
        assert heatmaps[frame][round(row), round(col)] == pytest.approx(box_max, abs=1e-4)


def test_goal_error_agrees_with_the_logged_goals(compare_recording):
    pixel_size_m = BevConfig().pixel_size_m
    chosen = dict(rows_of(compare_recording, "/M2d/bev/heatmap/goal", "Points2D:positions"))
    logged = dict(rows_of(compare_recording, "/M2d/gt/goal", "Points2D:positions"))
    errors = scalars_of(compare_recording, "/M2d/metrics/goal_error_m")
    assert set(errors) == set(chosen) == set(logged)
    for frame, error in errors.items():
        pixels = np.hypot(*(np.subtract(chosen[frame][0], logged[frame][0])))
        # the logged goal's metres are exact, its pixel is rounded: at most half a pixel diagonal apart
        assert error == pytest.approx(pixels * pixel_size_m, abs=0.5 * np.sqrt(2) * pixel_size_m + 1e-6)


def test_ground_truth_parts_are_exact_values_on_the_loss_region(compare_recording):
    gt = {f: decode_values(h) for f, h in images_of(compare_recording, "/M2d/gt/heatmap", "DepthImage").items()}
    weights = {f: decode_values(w)
               for f, w in images_of(compare_recording, "/M2d/gt/loss_weight", "DepthImage").items()}
    config = target_config("M2d")
    patch = _box(BevConfig().shape, build_planner("M2d").network.config.goal_search_box)  # M2d's loss region
    for frame, heatmap in gt.items():
        assert heatmap.max() == pytest.approx(1.0, abs=1e-4)  # the kernel peaks at the goal
        np.testing.assert_allclose(np.unique(np.round(weights[frame][patch], 4)), sorted({config.relaxed_weight, 1.0}),
                                   atol=1e-4)
        assert not heatmap[~patch].any() and not weights[frame][~patch].any()  # no loss sees the band


def test_the_first_two_heatmap_planners_get_an_a_minus_b_view(compare_recording):
    differences = images_of(compare_recording, f"/{COMPARE_DIFFERENCE}")
    assert set(differences) == set(images_of(compare_recording, "/M2c/pred/heatmap", "DepthImage"))
    m2d = images_of(compare_recording, "/M2d/pred/heatmap", "DepthImage")
    m2c = images_of(compare_recording, "/M2c/pred/heatmap", "DepthImage")
    both = _box(BevConfig().shape, build_planner("M2d").network.config.goal_search_box)  # where both logged values
    both &= _box(both.shape, untrained_heatmap_planner().network.config.goal_search_box)
    for frame, image in differences.items():
        delta = decode_values(m2d[frame]) - decode_values(m2c[frame])
        red_above = image[..., 0].astype(int) > image[..., 2].astype(int)
        clear = both & (np.abs(delta) > 0.05)
        assert clear.any() and np.array_equal(red_above[clear], (delta > 0)[clear])


def test_blueprint_and_properties_are_sent(compare_recording):
    import rerun.chunk as rrc

    reader = rrc.RrdReader(compare_recording)
    assert len(reader.blueprints()) == 1 and len(reader.recordings()) == 1
    (props,) = rows_of(compare_recording, "/__properties/heatviz", "scene_id")
    assert props[1] == [SCENE]
    (planners,) = rows_of(compare_recording, "/__properties/heatviz", "planners")
    assert planners[1] == ["M2d", "M2c", "expert"]
    (checkpoints,) = rows_of(compare_recording, "/__properties/heatviz", "checkpoints")
    assert checkpoints[1][0].startswith("M2d sha256:") and checkpoints[1][2] == "none"
    assert checkpoints[1][0].endswith(", goals: argmax")  # the rule each heatmap model drove with
    (flags,) = rows_of(compare_recording, "/__properties/heatviz", "flags")
    assert flags[1] == ["--compare M2d M2c expert"]


def test_every_plotted_series_is_named_by_its_planner_and_metric(compare_recording):
    """Legends and hovers say "M2d speed_mps", not the entity path: the recording names each
    scalar series once, statically, the blueprint holds no override for it."""
    contents = read_contents(compare_recording)
    series = [e for e in contents.entities if "/metrics/" in e or e.endswith("/gt/sigma_px")]
    assert {"/M2d/metrics/speed_mps", "/M2d/metrics/heatmap_max", "/expert/metrics/score", "/M2d/gt/sigma_px"} \
        <= set(series)
    for entity in series:
        planner, name = entity.split("/")[1], entity.rsplit("/", 1)[1]
        assert static_rows_of(compare_recording, entity, "SeriesLines:names") == [[f"{planner} {name}"]], entity


def test_a_step_is_on_both_timelines_at_t_times_dt(tmp_path):
    path = tmp_path / "clock.rrd"
    rec = rr.RecordingStream("heatviz-clock-test")
    rec.save(path)
    time_at(rec, 59, 0.1)
    rec.log("probe", rr.Scalars(1.0))
    rec.flush()
    rec.disconnect()
    assert times_of(path, "/probe") == {59: pytest.approx(5.9)}


def test_the_recordings_steps_are_log_steps_at_their_scene_time(compare_recording):
    start = SimConfig().start_step
    times = times_of(compare_recording, "/M2d/bev/raster")
    assert sorted(times) == list(range(start, start + STEPS))
    for step, seconds in times.items():
        assert seconds == pytest.approx(step * load_scene(SCENE).dt)


class KeepingPlanner:
    """A planner that keeps what it saw and said at every step, to compare with the recording."""

    def __init__(self, inner):
        self.inner, self.name, self.seen = inner, inner.name, []

    def __getattr__(self, name):
        return getattr(self.inner, name)

    def reset(self, scene):
        self.seen = []
        self.inner.reset(scene)

    def plan(self, obs):
        plan = self.inner.plan(obs)
        self.seen.append((obs.raster, plan))
        return plan


@pytest.fixture(scope="module")
def kinds_recording(tmp_path_factory):
    """A heatmap planner (M2d), the cost-map planner (M1) and the regression planner (M0), the
    first two keeping their observations and plans by step."""
    path = tmp_path_factory.mktemp("kinds") / "kinds.rrd"
    m2d, m1 = KeepingPlanner(build_planner("M2d")), KeepingPlanner(build_planner("M1"))
    record_to_file(load_scene(SCENE), [m2d, m1, build_planner("M0")], path, SimConfig(num_steps=STEPS),
                   progress=False, target_config=target_config("M2d"))
    start = SimConfig().start_step
    return path, {name: dict(zip(range(start, start + STEPS), p.seen)) for name, p in (("M2d", m2d), ("M1", m1))}


def _box(shape, box) -> np.ndarray:
    r0, c0, r1, c1 = box
    inside = np.zeros(shape, bool)
    inside[r0:r1, c0:c1] = True
    return inside


def _goal_region(raster, box) -> np.ndarray:
    inside = _box(raster.data.shape[1:], box)
    on_road = inside & (raster.channel("drivable_area") >= 128)
    return on_road if on_road.any() else inside


def test_the_heatmap_overlay_shows_only_the_goal_region(kinds_recording):
    path, seen = kinds_recording
    overlays = images_of(path, "/M2d/bev/heatmap")
    assert set(overlays) == set(seen["M2d"])
    for step, (raster, plan) in seen["M2d"].items():
        region = _goal_region(raster, plan.search_box)
        assert 0 < region.sum() < region.size
        overlay = overlays[step]
        assert overlay.shape == (*region.shape, 4)
        assert not overlay[~region].any()  # alpha (and colour) 0 outside
        np.testing.assert_array_equal(overlay[region], heatmap_overlay(plan.heatmap)[region])


def test_the_values_are_kept_where_the_argmax_searched(kinds_recording):
    """pred/heatmap: exact on the loss region (the searched box, the road and the off-road in it),
    0 on the unsupervised band around it."""
    path, seen = kinds_recording
    values = {step: decode_values(image) for step, image in images_of(path, "/M2d/pred/heatmap", "DepthImage").items()}
    assert set(values) == set(seen["M2d"])
    for step, (_, plan) in seen["M2d"].items():
        box = _box(plan.heatmap.shape, plan.search_box)
        assert 0 < box.sum() < box.size
        np.testing.assert_allclose(values[step][box], np.clip(plan.heatmap, 0, 1)[box], atol=1 / 65535)
        assert not values[step][~box].any()
    lows = dict(rows_of(path, "/M2d/pred/legend/heatmap/range", "low"))
    highs = dict(rows_of(path, "/M2d/pred/legend/heatmap/range", "high"))
    for step, (_, plan) in seen["M2d"].items():
        trained = plan.heatmap[_box(plan.heatmap.shape, plan.search_box)]
        assert (lows[step][0], highs[step][0]) == pytest.approx((float(trained.min()), float(trained.max())))


def test_the_band_around_the_goal_region_is_there_as_levels_with_its_colour_map(kinds_recording):
    path, seen = kinds_recording
    levels = images_of(path, "/M2d/bev/heatmap_band", "SegmentationImage")
    assert set(levels) == set(seen["M2d"])
    for step, (raster, plan) in seen["M2d"].items():
        region = _goal_region(raster, plan.search_box)
        expected = np.round(np.clip(plan.heatmap, 0, 1) * 31).astype(np.uint8)  # 32 levels
        np.testing.assert_array_equal(levels[step][~region], expected[~region])
        assert not levels[step][region].any()  # clear where bev/heatmap shows the values
    ((context,),) = static_rows_of(path, "/M2d/bev/heatmap_band", "AnnotationContext:context")
    assert len(context) == 32
    alpha = {c["class_id"]: c["class_description"]["info"]["color"] & 255 for c in context}
    labels = {c["class_id"]: c["class_description"]["info"]["label"] for c in context}
    assert alpha[0] == 0 and alpha[31] == 255 and alpha[16] == round((16 / 31) ** 2 * 255)  # as heatmap_overlay
    assert labels[0] == "0.00" and labels[31] == "1.00"  # hover shows the value


def test_the_difference_to_the_truth_is_there_as_signed_levels_on_the_loss_region(compare_recording):
    differences = images_of(compare_recording, "/M2d/gt/difference", "SegmentationImage")
    predicted = images_of(compare_recording, "/M2d/pred/heatmap", "DepthImage")
    truth = images_of(compare_recording, "/M2d/gt/heatmap", "DepthImage")
    patch = _box(BevConfig().shape, build_planner("M2d").network.config.goal_search_box)  # M2d's loss region
    assert set(differences) == set(predicted) and len(differences) == STEPS
    for step, levels in differences.items():
        delta = decode_values(predicted[step]) - decode_values(truth[step])
        np.testing.assert_allclose(levels[patch] / 254 * 2 - 1, delta[patch], atol=1 / 254 + 1e-4)
        assert (levels[~patch] == OUTSIDE).all()
    ((context,),) = static_rows_of(compare_recording, "/M2d/gt/difference", "AnnotationContext:context")
    colours = {c["class_id"]: c["class_description"]["info"]["color"] for c in context}
    labels = {c["class_id"]: c["class_description"]["info"]["label"] for c in context}
    red, blue = colours[254] >> 24, (colours[0] >> 8) & 255
    assert red > 150 and blue > 150 and colours[254] & 255 == 255  # red above, blue below, opaque
    assert labels[127] == "+0.00" and colours[127] >> 8 == 0xFFFFFF  # zero difference: white, a level of its own
    assert colours[OUTSIDE] & 255 == 0 and labels[OUTSIDE] == "outside the loss region"


def test_the_heatmap_colour_bar_spans_the_shown_regions_values(kinds_recording):
    path, seen = kinds_recording
    entity = "/M2d/bev/legend/heatmap/range"
    lows, highs = dict(rows_of(path, entity, "low")), dict(rows_of(path, entity, "high"))
    labels = dict(rows_of(path, entity, "Points2D:labels"))
    assert set(lows) == set(seen["M2d"])
    for step, (raster, plan) in seen["M2d"].items():
        shown = plan.heatmap[_goal_region(raster, plan.search_box)]
        assert lows[step] == [pytest.approx(float(shown.min()))] and highs[step] == [pytest.approx(float(shown.max()))]
        assert labels[step] == [f"{shown.min():.2f}", f"{shown.max():.2f}"]
    segments = dict(rows_of(path, "/M2d/bev/legend/heatmap", "LineStrips2D:strips"))
    assert all(len(strips) == 20 for strips in segments.values())


def _covers(box, point_uv) -> bool:
    u0, v0, u1, v1 = box
    return u0 <= point_uv[0] <= u1 and v0 <= point_uv[1] <= v1


def _bar_range(path, entity) -> dict[int, tuple[float, float]]:
    lows, highs = dict(rows_of(path, f"{entity}/range", "low")), dict(rows_of(path, f"{entity}/range", "high"))
    return {step: (lows[step][0], highs[step][0]) for step in lows}


def test_every_values_view_has_a_colour_bar_of_its_range(compare_recording):
    predicted = images_of(compare_recording, "/M2d/pred/heatmap", "DepthImage")
    truth = images_of(compare_recording, "/M2d/gt/heatmap", "DepthImage")
    differences = images_of(compare_recording, "/M2d/gt/difference", "SegmentationImage")
    bars = {name: _bar_range(compare_recording, f"/M2d/{name}")
            for name in ("pred/legend/heatmap", "gt/legend/heatmap", "gt/legend/difference")}
    assert all(set(bar) == set(predicted) for bar in bars.values())
    patch = _box(BevConfig().shape, build_planner("M2d").network.config.goal_search_box)
    for step in predicted:
        for name, values in (("pred/legend/heatmap", decode_values(predicted[step])[patch]),
                             ("gt/legend/heatmap", decode_values(truth[step]))):
            assert bars[name][step] == pytest.approx((values.min(), values.max()), abs=1e-4)
        low, high = bars["gt/legend/difference"][step]
        shown = differences[step][patch]
        assert low < 0 < high and (low, high) == pytest.approx(
            (shown.min() / 127 - 1, shown.max() / 127 - 1), abs=1 / 254 + 1e-4)
    colours = dict(rows_of(compare_recording, "/M2d/gt/legend/difference", "LineStrips2D:colors"))
    first, last = colours[min(colours)][0], colours[min(colours)][-1]
    assert (first >> 8) & 255 > first >> 24 and last >> 24 > (last >> 8) & 255  # blue at the low end, red at the high


def test_m1_cost_map_views_share_one_colour_bar(kinds_recording):
    path, seen = kinds_recording
    assert _bar_range(path, "/M1/pred/legend/cost_map") == _bar_range(path, "/M1/bev/legend/cost_map")
    assert len(_bar_range(path, "/M1/pred/legend/cost_map")) == len(seen["M1"])


def test_the_goal_label_is_set_off_the_goal_and_its_modes_and_modes_show_scores_on_hover(kinds_recording):
    path, seen = kinds_recording
    goals = dict(rows_of(path, "/M2d/bev/heatmap/goal", "Points2D:positions"))
    anchors = dict(rows_of(path, "/M2d/bev/heatmap/goal/label", "Points2D:positions"))
    labels = dict(rows_of(path, "/M2d/bev/heatmap/goal/label", "Points2D:labels"))
    modes = dict(rows_of(path, "/M2d/bev/heatmap/modes", "Points2D:positions"))
    assert set(anchors) == set(goals) == set(seen["M2d"])
    for step, (_, plan) in seen["M2d"].items():
        (goal,), (anchor,), (label,) = goals[step], anchors[step], labels[step]
        row, col = np.round(plan.goal_px).astype(int)
        assert label == f"goal {plan.heatmap[row, col]:.2f}"
        box = label_box(np.asarray(anchor), label)
        assert not _covers(box, goal)
        assert not any(_covers(box, mode) for mode in modes[step] if np.hypot(*np.subtract(mode, goal)) > 1)
    for entity in ("/M2d/bev/heatmap/goal", "/M2d/bev/heatmap/modes"):
        assert {v[0] for _, v in rows_of(path, entity, "Points2D:show_labels")} == {False}


def test_a_label_goes_where_nothing_else_is():
    point, text = np.array([60.0, 60.0]), "goal 0.82"
    above = np.array([[60.0 + du, 50.0] for du in range(-20, 21)])  # a car's pixels just above the point
    anchor = label_anchor(point, text, above, (128, 128))
    box = label_box(anchor, text)
    assert box[1] > point[1] and not any(_covers(box, p) for p in above)  # below the point, clear of the car
    free = label_box(label_anchor(point, text, np.zeros((0, 2)), (128, 128)), text)
    assert free[3] < point[1]  # with nothing around: above the point
    corner = label_box(label_anchor(np.array([1.0, 1.0]), text, np.zeros((0, 2)), (128, 128)), text)
    assert corner[0] >= 0 and corner[1] >= 0 and not _covers(corner, (1.0, 1.0))  # inside the image


def test_m1_logs_its_cost_map_as_values_and_overlay(kinds_recording):
    path, seen = kinds_recording
    values = images_of(path, "/M1/pred/cost_map", "DepthImage")
    meters = dict(rows_of(path, "/M1/pred/cost_map", "DepthImage:meter"))
    levels = images_of(path, "/M1/bev/cost_map", "SegmentationImage")
    lows = dict(rows_of(path, "/M1/bev/legend/cost_map/range", "low"))
    highs = dict(rows_of(path, "/M1/bev/legend/cost_map/range", "high"))
    assert set(values) == set(levels) == set(seen["M1"])
    for step, (_, plan) in seen["M1"].items():
        cost_map = plan.extras["cost_map"]
        assert values[step].dtype == np.int16
        decoded = decode_costs(values[step], meters[step][0])
        np.testing.assert_allclose(decoded, cost_map, atol=np.abs(cost_map).max() / 32767)
        low, high = float(cost_map.min()), float(cost_map.max())
        assert lows[step] == [pytest.approx(low)] and highs[step] == [pytest.approx(high)]
        expected = np.round((cost_map - low) / (high - low) * 255)
        assert np.abs(levels[step].astype(int) - expected).max() <= 1
    assert static_rows_of(path, "/M1/bev/cost_map", "AnnotationContext:context")


def test_m1_logs_every_candidate_with_its_cost_and_the_chosen_cheapest(kinds_recording):
    path, seen = kinds_recording
    strips = dict(rows_of(path, "/M1/bev/candidates", "LineStrips2D:strips"))
    labels = dict(rows_of(path, "/M1/bev/candidates", "LineStrips2D:labels"))
    chosen = dict(rows_of(path, "/M1/bev/candidates/chosen", "LineStrips2D:strips"))
    chosen_cost = dict(rows_of(path, "/M1/bev/candidates/chosen", "cost"))
    chosen_index = dict(rows_of(path, "/M1/bev/candidates/chosen", "index"))
    assert set(strips) == set(chosen) == set(seen["M1"])
    for step, (raster, plan) in seen["M1"].items():
        costs, candidates = plan.extras["candidate_costs"], plan.extras["candidates_px"]
        assert len(strips[step]) == len(costs) == build_planner("M1").network.config.lattice.num_candidates
        assert labels[step] == [f"cost {c:.2f}" for c in costs]
        for strip, waypoints in zip(strips[step], candidates):
            line = np.asarray(strip)
            assert line.shape == (21, 2)  # from the ego through the 20 waypoints
            np.testing.assert_allclose(line[1:], waypoints[:, ::-1], atol=1 / 64)
        assert chosen_index[step] == [int(np.argmin(costs))]
        assert chosen_cost[step] == [pytest.approx(float(costs.min()))]
        (line,) = chosen[step]
        np.testing.assert_allclose(np.asarray(line)[-1], plan.goal_px[::-1], atol=1 / 64)  # the plan ends there


def test_each_planner_logs_only_what_it_has(kinds_recording):
    path, _ = kinds_recording
    entities = read_contents(path).entities
    def under(planner, *parts):
        return {e for e in entities if any(e.startswith(f"/{planner}/{part}") for part in parts)}
    assert not under("M0", "bev/heatmap", "bev/cost_map", "bev/candidates", "bev/legend", "pred", "gt/difference")
    assert "/M0/bev/plan" in entities and "/M0/bev/raster" in entities
    assert not under("M1", "bev/heatmap", "pred/heatmap", "bev/legend/heatmap", "gt/difference")
    assert not under("M2d", "bev/cost_map", "pred/cost_map", "bev/candidates", "bev/legend/cost_map")


def test_a_scene_built_to_collide_logs_the_collision_and_the_failing_verdict(tmp_path):
    scene = straight_scene(agents=[(50.0, 0.0, 0.0, 0.0)])  # a stopped car in the ego's lane
    path = tmp_path / "crash.rrd"
    stats = record_to_file(scene, [build_planner("log")], path, SimConfig(num_steps=45), progress=False)
    assert not stats.verdicts["log"].passed
    events = rows_of(path, "/log/events", "TextLog:text")
    levels = dict(rows_of(path, "/log/events", "TextLog:level"))
    collisions = [(frame, text[0]) for frame, text in events if "collision" in text[0]]
    assert collisions and collisions[0][0] == 46 and levels[46] == ["ERROR"]
    assert events[-1][1][0].startswith("FAIL handmade-straight")


def _data_only(path: Path, out: Path, planners: list[str]) -> Path:
    """The recording without its wall-clock measurements (inference time)."""
    drops = [arg for p in planners for arg in ("--drop-entity", f"/{p}/metrics/inference_ms")]
    subprocess.run([RERUN, "rrd", "filter", *drops, "-o", str(out), str(path)], check=True, capture_output=True)
    return out


def test_the_same_command_twice_gives_equal_data(tmp_path):
    paths = []
    for run in ("a", "b"):
        path = tmp_path / f"{run}.rrd"
        proc = subprocess.run([HEATVIZ, "replay", "nudge-0003", "--compare", "M2d", "expert", "--steps", "6",
                               "--channels", "composite", "--save", str(path), "--viewer", "none", "--no-progress"],
                              capture_output=True, text=True)
        assert proc.returncode == 0, proc.stderr
        paths.append(_data_only(path, tmp_path / f"{run}-data.rrd", ["M2d", "expert"]))
    same = subprocess.run([RERUN, "rrd", "compare", "--unordered", *map(str, paths)], capture_output=True, text=True)
    assert same.returncode == 0, same.stdout + same.stderr
    other = tmp_path / "c.rrd"
    subprocess.run([HEATVIZ, "replay", "nudge-0003", "--compare", "M2d", "expert", "--steps", "7", "--channels",
                    "composite", "--save", str(other), "--viewer", "none", "--no-progress"], check=True,
                   capture_output=True)
    differs = subprocess.run([RERUN, "rrd", "compare", "--unordered", str(paths[0]),
                              str(_data_only(other, tmp_path / "c-data.rrd", ["M2d", "expert"]))], capture_output=True)
    assert differs.returncode != 0  # the comparison can fail


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_an_interrupted_replay_keeps_a_valid_recording_of_the_steps_done(tmp_path, sig):
    path = tmp_path / "cut.rrd"
    proc = subprocess.Popen([HEATVIZ, "replay", "intersection-0002", "--compare", "M2d", "expert", "--save",
                             str(path), "--viewer", "none"], stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    read_until_done(proc, 10, total=151, timeout_s=180.0)
    proc.send_signal(sig)
    _, rest = proc.communicate(timeout=60)
    err = rest.decode(errors="replace")
    assert proc.returncode == 130, err
    partial = path.with_name(path.name + ".partial")
    assert path.is_file() and not partial.exists()
    verify = subprocess.run([RERUN, "rrd", "verify", str(path)], capture_output=True, text=True)
    assert verify.returncode == 0, verify.stderr
    message = err.strip().splitlines()[-1]
    assert message.startswith("heatviz replay: interrupted after") and str(path) in message
    steps = int(message.split("interrupted after ")[1].split()[0])
    assert 10 <= steps < 2 * 151
    logged = len(images_of(path, "/M2d/bev/raster")) + len(images_of(path, "/expert/bev/raster"))
    assert steps - 1 <= logged <= steps  # the interrupted step may be cut short
    last = "/M2d/events" if steps < 151 else "/expert/events"
    texts = [text[0] for _, text in rows_of(path, last, "TextLog:text")]
    assert texts[-1].startswith("interrupted after step")


def test_record_to_file_raises_replay_interrupted_with_the_file_kept(tmp_path):
    class Interrupting:
        name = "stopper"

        def __init__(self):
            self.inner, self.calls = build_planner("log"), 0

        def reset(self, scene):
            self.inner.reset(scene)

        def plan(self, obs):
            self.calls += 1
            if self.calls == 4:
                raise KeyboardInterrupt
            return self.inner.plan(obs)

    path = tmp_path / "stopped.rrd"
    with pytest.raises(ReplayInterrupted) as caught:
        record_to_file(load_scene(SCENE), [Interrupting()], path, SimConfig(num_steps=20), progress=False)
    assert caught.value.steps == 3 and caught.value.stats.path == path
    assert path.is_file() and caught.value.stats.size_bytes == path.stat().st_size
    assert len(images_of(path, "/stopper/bev/raster")) == 3


def run_view(*args: str, cwd: Path) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY")}
    return subprocess.run([HEATVIZ, "view", *args], capture_output=True, text=True, cwd=cwd, env=env, timeout=60)


def test_view_headless_says_how_to_open_the_file(compare_recording, tmp_path):
    proc = run_view(str(compare_recording), cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.splitlines() == [f"open it with: rerun {compare_recording} (needs a display)",
                                        f"or in a browser: heatviz view {compare_recording} --viewer web"]


@pytest.mark.parametrize("make, expected", [
    (lambda d: d / "missing.rrd", "does not exist"),
    (lambda d: d, "is not a file"),
    (lambda d: (d / "notes.rrd").write_text("hello") and d / "notes.rrd", "not a readable Rerun recording"),
    (lambda d: (d / "empty.rrd").write_bytes(b"") or d / "empty.rrd", "not a readable Rerun recording"),
])
def test_view_rejects_what_is_not_a_recording(tmp_path, make, expected):
    proc = run_view(str(make(tmp_path)), cwd=tmp_path)
    assert proc.returncode == 1
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and expected in lines[0], proc.stderr


def test_view_rejects_a_truncated_recording(compare_recording, tmp_path):
    cut = tmp_path / "cut.rrd"
    cut.write_bytes(compare_recording.read_bytes()[: compare_recording.stat().st_size // 2])
    proc = run_view(str(cut), cwd=tmp_path)
    assert proc.returncode == 1 and "not a readable Rerun recording" in proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1


def test_each_planner_drives_under_its_own_ego_model_where_one_is_given():
    from heatviz.replay import run_replay
    from planner_core.simulation.config import EgoModel, PlannerDrive

    planners = [DriftingStop("arc"), DriftingStop("heading")]
    replayed = run_replay(straight_scene(), planners, None, SimConfig(num_steps=60), progress=False,
                          keep_records=True, drives={"heading": PlannerDrive(ego_model=EgoModel.TRACKER_HEADING)})
    end = {run.name: run.records[-1].ego.speed for run in replayed.recording.runs}
    assert end["heading"] == 0.0  # the plan's forward progress is nil: it stops
    assert end["arc"] > 0.5  # the arc counts the drift and the jitter: it creeps on
