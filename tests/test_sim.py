import numpy as np
import pytest

from planner_core import simulation as sim
from planner_core.metrics import EventKind
from planner_core.models.base import PlanOutput
from planner_core.models.log import LogPlanner
from planner_core.models.registry import UnknownPlannerError, build_planner
from planner_core.world.scene import EgoState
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
    state = EgoState.from_log(scene.ego, 10, 10)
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


# ---------------------------------------------------------------- the kinematic ego


def test_kinematic_step_lands_on_a_feasible_waypoint_and_limits_an_infeasible_one():
    scene = straight_scene()
    state = EgoState.from_log(scene.ego, 10, 10)  # 10 m/s straight ahead
    limits = sim.KinematicLimits()
    wps = np.zeros((20, 3))
    wps[0] = [1.01, 0.0, 0.0]  # 10.1 m/s: within +0.4 m/s per step
    nxt = sim.step(state, PlanOutput(waypoints=wps), 0.1, limits)
    assert (nxt.x, nxt.y, nxt.yaw) == pytest.approx((state.x + 1.01, 0.0, 0.0))
    wps[0] = [1.0, 3.0, 0.0]  # 3 m sideways in 0.1 s
    nxt = sim.step(state, PlanOutput(waypoints=wps), 0.1, limits)
    # curvature from 0 can grow by 1.5 / m / s * 0.1 s; the speed to 10.4 (max accel); arc of 1.02 m
    ds = 0.5 * (10.0 + 10.4) * 0.1
    assert nxt.speed == pytest.approx(10.4) and nxt.yaw == pytest.approx(0.15 * ds)
    assert nxt.y == pytest.approx((1 - np.cos(0.15 * ds)) / 0.15)  # on the circle of radius 1 / 0.15
    wps[0] = [3.0, 0.0, 0.0]  # 30 m/s from 10
    nxt = sim.step(state, PlanOutput(waypoints=wps), 0.1, limits)
    assert nxt.speed == pytest.approx(10.0 + limits.max_accel_mps2 * 0.1)
    wps[0] = [-1.0, 0.0, 0.0]  # behind: no reversing, it brakes
    nxt = sim.step(state, PlanOutput(waypoints=wps), 0.1, limits)
    assert nxt.speed == pytest.approx(10.0 - limits.max_brake_mps2 * 0.1) and nxt.x > state.x


def test_step_is_pure():
    scene = straight_scene()
    state = EgoState.from_log(scene.ego, 10, 10)
    history = state.history.copy()
    wps = np.zeros((20, 3))
    wps[:, 0] = np.arange(1, 21) * 1.0
    plan = PlanOutput(waypoints=wps)
    a = sim.step(state, plan, 0.1, sim.KinematicLimits())
    b = sim.step(state, plan, 0.1, sim.KinematicLimits())
    assert (a.pose, a.speed) == (b.pose, b.speed)
    np.testing.assert_array_equal(a.history, b.history)
    np.testing.assert_array_equal(state.history, history)
    np.testing.assert_array_equal(plan.waypoints, wps)


def test_kinematic_limits_are_checked():
    with pytest.raises(sim.SimConfigError, match="positive and finite"):
        sim.KinematicLimits(max_accel_mps2=-1.0)
    with pytest.raises(sim.SimConfigError, match="ego_model must be one of tracker, tracker-heading, waypoint, ideal"):
        sim.SimConfig(ego_model="fast")


# ---------------------------------------------------------------- planner faults


class NanAfter:
    """Follows the log, then returns NaN waypoints from step `t_bad` on."""

    name = "nan"

    def __init__(self, t_bad: int, raise_instead: bool = False) -> None:
        self.t_bad, self.raise_instead, self.log = t_bad, raise_instead, LogPlanner()

    def reset(self, scene):
        pass

    def plan(self, obs):
        plan = self.log.plan(obs)
        if obs.t < self.t_bad:
            return plan
        if self.raise_instead:
            raise RuntimeError("network\nexploded")
        return PlanOutput(waypoints=np.full((20, 3), np.nan), speeds=plan.speeds)


@pytest.mark.parametrize("raise_instead", [False, True])
def test_a_faulty_planner_is_a_planner_fault_the_ego_brakes_and_the_scene_fails(raise_instead):
    scene = straight_scene()
    run = sim.run_scene(scene, NanAfter(30, raise_instead), sim.SimConfig(num_steps=60))
    faults = [e for e in run.events if e.kind is EventKind.PLANNER_FAULT]
    assert faults[0].t == 30 and len(faults) == 40 and "\n" not in faults[0].message
    assert ("RuntimeError" in faults[0].message) == raise_instead
    speed = run.rollout.speed
    k = 30 - 10
    np.testing.assert_allclose(np.diff(speed[k:k + 20]), -0.4, atol=1e-9)  # 4 m/s^2 braking
    assert speed[-1] == 0.0 and np.isfinite(run.rollout.x).all()
    assert not run.result.passed
    assert run.result.failures[0].reason.value == "planner_fault" and run.result.failures[0].t == 30


def test_a_raising_planner_ends_the_run_when_asked():
    with pytest.raises(RuntimeError, match="exploded"):
        list(sim.run(straight_scene(), NanAfter(12, True), None, sim.SimConfig(catch_planner_errors=False)))


# ---------------------------------------------------------------- reactive agents


def test_reactive_follower_brakes_for_the_ego_instead_of_rear_ending_it():
    scene = straight_scene(agents=[(-20.0, 0.0, 0.0, 15.0)])  # rear-ends the ego in the log replay
    replay = sim.run_scene(scene, LogPlanner(), sim.SimConfig())
    assert replay.result.num_rear_collisions == 1
    reactive = sim.run_scene(scene, LogPlanner(), sim.SimConfig(agents=sim.AgentsMode.REACTIVE))
    assert reactive.result.collisions == ()
    gap = reactive.rollout.x - reactive.rollout.agents.x[:, 0]
    assert gap.min() > 4.4  # bumper to bumper > 0
    # ahead of the ego and unhindered, a reactive vehicle replays its log
    ahead = straight_scene(agents=[(60.0, 0.0, 0.0, 12.0)])
    run = sim.run_scene(ahead, LogPlanner(), sim.SimConfig(agents=sim.AgentsMode.REACTIVE))
    np.testing.assert_allclose(run.rollout.agents.x[:, 0], ahead.agents.x[run.rollout.t, 0], atol=1e-6)


def test_reactive_raster_and_observation_show_the_simulated_agents():
    from planner_core.bev.raster import RasterConfig, Rasterizer

    scene = straight_scene(agents=[(-20.0, 0.0, 0.0, 15.0)])  # in the log it drives into the ego
    rasterizer = Rasterizer(scene, RasterConfig())
    seen = []

    class Recorder(LogPlanner):
        def plan(self, obs):
            seen.append((obs.t, float(obs.scene.agents.x[obs.t, 0]), float(obs.scene.agents.x[obs.t - 1, 0])))
            return super().plan(obs)

    config = sim.SimConfig(agents=sim.AgentsMode.REACTIVE, num_steps=60)
    records = list(sim.run(scene, Recorder(), rasterizer, config))

    def col(record, x):
        return record.raster.frame.world_to_pixel(np.array([x, 0.0]))[1]

    # a step where the follower has fallen behind its log and both positions are in view
    k, last = next((k, r) for k, r in enumerate(records) if k > 0
                   and scene.agents.x[r.t, 0] - r.agents.x[0] > 3.0 and 4 < col(r, r.agents.x[0]) < 120
                   and 4 < col(r, scene.agents.x[r.t, 0]) < 120)
    simulated_x = float(last.agents.x[0])
    t, now_x, before_x = seen[k]
    assert t == last.t and now_x == pytest.approx(simulated_x)
    assert before_x == pytest.approx(float(records[k - 1].agents.x[0]))  # history is the simulated one too
    # the raster draws the follower where the simulation has it, not where the log does
    cols = np.flatnonzero((last.raster.channel("agents_t0") >= 128).any(0))
    assert abs(cols.mean() - col(last, simulated_x)) < 1.0
    assert abs(cols.mean() - col(last, scene.agents.x[last.t, 0])) > 5.0
    hist_cols = np.flatnonzero((last.raster.channel("agents_t-1") >= 128).any(0))
    assert abs(hist_cols.mean() - col(last, records[k - 1].agents.x[0])) < 1.0


# ---------------------------------------------------------------- procedural families

FAMILY_SCENES = [f"{family}-{seed:04d}" for family in ("follow", "lanechange", "intersection", "nudge", "slowlead")
                 for seed in (0, 1)]


@pytest.fixture(scope="module")
def family_scenes():
    from planner_core.sources import load_scene

    return {sid: load_scene(sid) for sid in FAMILY_SCENES}


@pytest.mark.parametrize("scene_id", FAMILY_SCENES)
def test_log_planner_reproduces_the_log_and_passes_every_family(family_scenes, scene_id):
    scene = family_scenes[scene_id]
    run = sim.run_scene(scene, LogPlanner(), sim.SimConfig())
    r = run.rollout
    np.testing.assert_allclose(r.x, scene.ego.x[r.t], atol=1e-9)
    np.testing.assert_allclose(r.y, scene.ego.y[r.t], atol=1e-9)
    np.testing.assert_allclose(r.speed, scene.ego.speed[r.t], atol=1e-9)
    assert run.result.passed, run.result.failures
    assert run.events == ()


@pytest.mark.parametrize("scene_id", FAMILY_SCENES[::2])
def test_expert_passes_its_own_scenes(family_scenes, scene_id):
    run = sim.run_scene(family_scenes[scene_id], build_planner("expert"), sim.SimConfig())
    assert run.result.passed, run.result.failures
    assert run.result.collisions == ()
