"""Divergence from the log (issue 16, item 5): the distance from the logged ego pose each step, the
`diverged_from_log` event (more than 8 m for more than 2 s), and its failure where no map can
judge the ego's path. Hand-built scenes: the straight two-lane road of tests/handmade.py, and the
same scene with its map and route taken away (as a Lyft log without its semantic map)."""

import numpy as np
import pytest

from planner_core import metrics as M
from planner_core import simulation as sim
from planner_core.world.scene import MapData
from tests.handmade import StopPlanner, straight_scene
from tests.rrd_query import rows_of, scalars_of

START, END = 10, 160  # the closed loop's log steps on a 181-step scene; the log ego is at x = t m


def mapless(scene):
    return scene.replace(map=MapData(), route=None)


def rollout(scene, x, y, speed):
    t = np.arange(START, END + 1)
    return M.Rollout.from_log_agents(scene, t, x, y, np.zeros_like(x), speed)


def lagging(scene):
    """The ego at 5 m/s behind a log at 10 m/s: 0.5 m further behind it each step (k = t - 10)."""
    k = np.arange(END - START + 1)
    return rollout(scene, (START + k) - 0.5 * k, np.zeros(len(k)), np.full(len(k), 5.0))


def sideways(scene, offset_m, *stretches):
    """The ego on its logged x, `offset_m` to the left during each stretch [k0, k1) of steps."""
    k = np.arange(END - START + 1)
    y = np.zeros(len(k))
    for k0, k1 in stretches:
        y[k0:k1] = offset_m
    return rollout(scene, (START + k).astype(float), y, np.full(len(k), 10.0))


def divergences(scene, r):
    return [(e.t, e.level) for e in M.rollout_events(scene, r) if e.kind is M.EventKind.DIVERGED_FROM_LOG]


def test_distance_from_the_log_and_time_diverged_of_a_lagging_ego():
    scene = mapless(straight_scene())
    r = lagging(scene)
    distance = M.compute_metric("log_distance_m", scene, r)
    np.testing.assert_allclose(distance.values, 0.5 * np.arange(r.num_steps), atol=1e-12)
    assert distance.valid.all()
    # over 8 m from k = 17 (8.5 m; 8.0 m at k = 16 is not more): 0.1 s more each step
    diverged = M.compute_metric("diverged_s", scene, r).values
    np.testing.assert_allclose(diverged[:17], 0.0)
    np.testing.assert_allclose(diverged[17:], 0.1 * np.arange(1, r.num_steps - 16), atol=1e-9)


def test_divergence_is_an_event_on_every_scene_and_a_failure_only_without_a_map():
    # more than 2 s beyond 8 m: the 21st step beyond, k = 37 (t = 47), 18.5 m behind the log
    for scene, level in ((straight_scene(), M.EventLevel.WARN), (mapless(straight_scene()), M.EventLevel.ERROR)):
        assert divergences(scene, lagging(scene)) == [(47, level)]
    bare = mapless(straight_scene())
    (event,) = [e for e in M.rollout_events(bare, lagging(bare)) if e.kind is M.EventKind.DIVERGED_FROM_LOG]
    assert event.message == ("ego 18.5 m from its logged pose, more than 8 m for 2.1 s; "
                             "no map to judge its path by, so a failure")
    assert M.map_checks_unavailable(bare) and not M.map_checks_unavailable(straight_scene())

    result = M.evaluate_rollout(bare, lagging(bare))
    assert [(f.reason, f.t) for f in result.failures] == [(M.FailReason.DIVERGED_FROM_LOG, 47)]
    assert result.failures[0].message == ("18.5 m from the logged ego, more than 8 m for over 2 s, "
                                          "and no map to judge its path by")
    mapped = M.evaluate_rollout(straight_scene(), lagging(straight_scene()))  # the route's progress judges it
    assert [f.reason for f in mapped.failures] == [M.FailReason.INSUFFICIENT_PROGRESS]


def test_a_map_with_only_a_drivable_area_or_only_a_route_still_judges_the_path():
    scene = straight_scene()
    for partial in (scene.replace(route=None), scene.replace(map=MapData(drivable_areas=scene.map.drivable_areas),
                                                              route=None)):
        assert not M.map_checks_unavailable(partial)
        assert divergences(partial, lagging(partial)) == [(47, M.EventLevel.WARN)]
        reasons = [f.reason for f in M.evaluate_rollout(partial, lagging(partial)).failures]
        assert M.FailReason.DIVERGED_FROM_LOG not in reasons


def test_two_seconds_beyond_is_not_diverged_21_steps_are_and_each_stretch_is_one_event():
    scene = mapless(straight_scene())
    r = sideways(scene, 9.0, (20, 40), (60, 81), (100, 130))  # 20, 21 and 30 steps 9 m to the side
    assert divergences(scene, r) == [(START + 80, M.EventLevel.ERROR), (START + 120, M.EventLevel.ERROR)]
    result = M.evaluate_rollout(scene, r)
    assert [(f.reason, f.t) for f in result.failures] == [(M.FailReason.DIVERGED_FROM_LOG, START + 80)]
    assert M.evaluate_rollout(scene, sideways(scene, 9.0, (20, 40))).passed
    exactly = sideways(scene, 8.0, (0, END - START + 1))  # 8 m is not more than 8 m
    assert divergences(scene, exactly) == [] and M.evaluate_rollout(scene, exactly).passed


def test_the_closed_loop_reports_per_step_what_the_verdict_judges_over_the_run():
    scene = mapless(straight_scene())
    judged = sim.JudgedRun(scene, StopPlanner(), config=sim.SimConfig(num_steps=60))
    records = list(judged)
    r = judged.rollout
    online = np.array([[rec.metrics.log_distance_m, rec.metrics.diverged_s] for rec in records])
    np.testing.assert_allclose(online[:, 0], np.hypot(r.x - scene.ego.x[r.t], r.y - scene.ego.y[r.t]), atol=1e-12)
    np.testing.assert_allclose(online[:, 1], M.diverged_time(scene, r).values, atol=1e-9)
    # the tracker brakes from 10 m/s within its limits (jerk 10 m/s^3 up to 6 m/s^2): by hand, 10.3 m
    # covered after 19 steps while the log drives on at 1 m a step, so the gap passes 8 m at step 19
    first_far = int(np.argmax(online[:, 0] > M.LOG_DIVERGENCE_M))
    assert 17 <= first_far <= 21
    events = [e for rec in records for e in rec.events if e.kind is M.EventKind.DIVERGED_FROM_LOG]
    assert [e.t for e in events] == [START + first_far + 20]
    assert [(f.reason, f.t) for f in judged.result.failures] == [(M.FailReason.DIVERGED_FROM_LOG, START + first_far + 20)]


def test_the_recording_holds_the_distance_and_the_event(tmp_path):
    from heatviz.replay import record_to_file

    scene = mapless(straight_scene())
    path = tmp_path / "stop.rrd"
    stats = record_to_file(scene, [StopPlanner()], path, sim.SimConfig(num_steps=40), progress=False)
    distance = scalars_of(path, "/stop/metrics/log_distance_m")
    assert sorted(distance) == list(range(START, START + 40))
    assert distance[START] == pytest.approx(0.0) and distance[START + 39] > 25.0
    (t,) = [f.t for f in stats.verdicts["stop"].failures]
    texts = [(frame, text[0]) for frame, text in rows_of(path, "/stop/events", "TextLog:text")]
    diverged = [frame for frame, text in texts if text.startswith(f"[diverged_from_log] step {frame}: ego ")]
    assert diverged == [t]
    assert any("FAIL" in text and "diverged_from_log at step" in text for _, text in texts)
