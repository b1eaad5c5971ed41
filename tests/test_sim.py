import numpy as np
import pytest

from planner_core import sim
from planner_core.models.base import PlanOutput
from planner_core.models.log import LogPlanner
from planner_core.models.registry import UnknownPlannerError, build_planner

from tests.handmade import straight_scene


def curving_scene():
    """The ego drives a circle of radius 50 m at 10 m/s (yaw crosses +-pi during the scene)."""
    scene = straight_scene()
    t = np.arange(scene.num_steps) * scene.dt
    phase = 10.0 * t / 50.0 + 2.0
    ego = scene.ego.__class__(x=50 * np.cos(phase), y=50 * np.sin(phase),
                              yaw=np.angle(np.exp(1j * (phase + np.pi / 2))), speed=np.full(len(t), 10.0))
    return scene.replace(ego=ego)


@pytest.mark.parametrize("make", [straight_scene, curving_scene])
def test_log_planner_reproduces_the_log(make):
    scene = make()
    records = list(sim.run(scene, LogPlanner(), None, sim.SimConfig()))
    assert len(records) == 151 and records[0].t == 10 and records[-1].t == 160
    xs = np.array([r.ego.x for r in records])
    ys = np.array([r.ego.y for r in records])
    yaws = np.array([r.ego.yaw for r in records])
    ts = np.array([r.t for r in records])
    np.testing.assert_allclose(xs, scene.ego.x[ts], atol=1e-9)
    np.testing.assert_allclose(ys, scene.ego.y[ts], atol=1e-9)
    np.testing.assert_allclose(np.angle(np.exp(1j * (yaws - scene.ego.yaw[ts]))), 0.0, atol=1e-9)
    np.testing.assert_allclose([r.sim_time_s for r in records[:3]], [0.0, 0.1, 0.2])


def test_step_moves_to_first_waypoint_in_ego_frame():
    scene = straight_scene()
    state = sim.EgoState.from_log(scene.ego, 10, 10)
    wps = np.zeros((20, 3))
    wps[0] = [1.0, 0.5, 0.1]
    nxt = sim.step(state, PlanOutput(waypoints=wps), 0.1)
    assert (nxt.x, nxt.y, nxt.yaw) == pytest.approx((state.x + 1.0, 0.5, 0.1))
    assert nxt.speed == pytest.approx(np.hypot(1.0, 0.5) / 0.1)
    np.testing.assert_allclose(nxt.history[0], [state.x, state.y, state.yaw])


def test_step_counts_validated_against_scene():
    scene = straight_scene()
    assert sim.resolve_num_steps(scene, sim.SimConfig()) == 151
    assert sim.resolve_num_steps(scene, sim.SimConfig(num_steps=40)) == 40
    with pytest.raises(sim.SimConfigError, match=r"steps must be in 1\.\.151"):
        sim.resolve_num_steps(scene, sim.SimConfig(num_steps=500))
    with pytest.raises(sim.SimConfigError, match="positive"):
        sim.SimConfig(num_steps=0)


def test_scene_is_not_modified_by_a_rollout():
    scene = straight_scene(agents=[(30.0, 0.0, 0.0, 5.0)])
    before = scene.ego.x.copy(), scene.agents.x.copy()
    list(sim.run(scene, LogPlanner(), None, sim.SimConfig(num_steps=20)))
    np.testing.assert_array_equal(scene.ego.x, before[0])
    np.testing.assert_array_equal(scene.agents.x, before[1])


def test_registry_names_valid_planners():
    assert build_planner("log").name == "log"
    with pytest.raises(UnknownPlannerError, match="unknown planner 'M9'; valid planners: log, expert"):
        build_planner("M9")
