"""The viewer layout (heatviz.blueprint): metric plots by unit, tabs by planner kind, the hidden
full heatmap, the time panel at the first failure, and the layout's round trip through a
recording."""

from __future__ import annotations

import dataclasses

import pytest
import rerun.blueprint as rrb

from heatviz.blueprint import (
    FAILURES,
    HEATMAP_GROUP,
    METRIC_GROUPS,
    Layout,
    PlannerKind,
    blueprint,
    group_of,
    read_layout,
    series_name,
)
from planner_core.metrics import StepMetrics
from planner_core.models.plan_diagnostics import PlanDiagnostics

CHANNELS = ("agents_t0", "ego_t0", "drivable_area")
KINDS = {"M2d": PlannerKind.HEATMAP, "M1": PlannerKind.COST_MAP, "M0": PlannerKind.PLAN, "expert": PlannerKind.PLAN}


def layout(*planners: str, **changes) -> Layout:
    return dataclasses.replace(Layout(planners, {p: KINDS[p] for p in planners}, channels=CHANNELS), **changes)


def views(part) -> list:
    """Every view under a container, depth first."""
    if isinstance(part, rrb.View):
        return [part]
    return [v for child in part.contents for v in views(child)]


def column(bp: rrb.Blueprint, planner: str) -> rrb.Container:
    (found,) = [c for c in bp.root_container.contents
                if isinstance(c, rrb.Container) and any(v.name == f"{planner} BEV" for v in views(c))]
    return found


def names(part) -> set[str]:
    return {str(v.name) for v in views(part)}


def logged_scalar_paths() -> set[str]:
    """What the sink logs per planner: every StepMetrics and PlanDiagnostics field, the verdict's
    score, the target's sigma."""
    fields = [f.name for f in dataclasses.fields(StepMetrics)] + [f.name for f in dataclasses.fields(PlanDiagnostics)]
    return {f"metrics/{name}" for name in fields} | {"metrics/score", "gt/sigma_px"}


def test_every_logged_metric_is_in_exactly_one_unit_group():
    for path in logged_scalar_paths():
        assert sum(path in g.paths for g in METRIC_GROUPS) == 1, path
        assert path in group_of(path).paths
    assert group_of("metrics/speed_mps").name == "speed (m/s)"
    assert group_of("metrics/jerk_mps3") is group_of("metrics/accel_mps2")
    assert group_of("metrics/goal_error_m") is group_of("metrics/min_agent_distance_m")
    assert group_of("metrics/heatmap_entropy_nats").name == HEATMAP_GROUP
    assert group_of("gt/sigma_px") is group_of("metrics/score")
    with pytest.raises(KeyError, match="in 0 metric groups"):
        group_of("metrics/no_such_metric")
    # nothing in the groups that is never logged
    assert {p for g in METRIC_GROUPS for p in g.paths} == logged_scalar_paths()


def test_a_replay_logs_only_scalars_that_have_a_group(small_recording):
    from tests.rrd_query import read_contents

    scalars = {e.split("/", 2)[2] for e in read_contents(small_recording).entities
               if e.startswith(("/M1/metrics/", "/M2d/metrics/", "/M1/gt/sigma", "/M2d/gt/sigma"))}
    assert "metrics/speed_mps" in scalars and "metrics/heatmap_max" in scalars
    for path in scalars:
        group_of(path)


def test_metric_plots_by_unit_with_the_failure_markers_and_legends_off_crowded_plots():
    bp = blueprint(layout("M2d", "M0"))
    plots = {str(v.name): v for v in views(bp.root_container) if isinstance(v, rrb.TimeSeriesView)}
    assert set(plots) == {g.name for g in METRIC_GROUPS}
    speed, distances = plots["speed (m/s)"], plots["distances (m)"]
    assert set(speed.contents) == {"M2d/metrics/speed_mps", "M0/metrics/speed_mps", f"M2d/{FAILURES}", f"M0/{FAILURES}"}
    assert all(f"M0/{FAILURES}" in p.contents for p in plots.values())
    # heatmap statistics only for the heatmap planner
    assert "M2d/metrics/heatmap_max" in plots[HEATMAP_GROUP].contents
    assert not any(c.startswith("M0/") for c in plots[HEATMAP_GROUP].contents if "metrics" in c)

    def legend_visible(view) -> bool:
        return bool(view.properties["PlotLegend"].visible.as_arrow_array().to_pylist()[0])

    assert legend_visible(speed) and not legend_visible(distances)  # 2 series vs 14
    # the recording names each line (test_replay_recording): no override in the blueprint
    assert not speed.visualizer_overrides and series_name("M0/metrics/speed_mps") == "M0 speed_mps"


def test_no_heatmap_plot_without_a_heatmap_planner():
    plots = {str(v.name) for v in views(blueprint(layout("M0", "expert")).root_container)
             if isinstance(v, rrb.TimeSeriesView)}
    assert HEATMAP_GROUP not in plots and "speed (m/s)" in plots


def test_each_planner_kind_gets_its_own_tabs_and_no_empty_ones():
    bp = blueprint(layout("M2d", "M1", "M0"))
    heatmap, cost_map, plan = (names(column(bp, p)) for p in ("M2d", "M1", "M0"))
    assert {"M2d ground truth", "M2d predicted", "M2d predicted − truth"} <= heatmap
    assert "M2d cost map" not in heatmap
    assert "M1 cost map" in cost_map and not any("truth" in n or "predicted" in n for n in cost_map)
    assert not any("truth" in n or "predicted" in n or "cost map" in n for n in plan)
    (cost_view,) = [v for v in views(column(bp, "M1")) if v.name == "M1 cost map"]
    assert cost_view.origin == "M1/pred" and "$origin/cost_map" in cost_view.contents
    assert "M1/bev/candidates/**" in cost_view.contents and "$origin/legend/cost_map/**" in cost_view.contents
    (truth,) = [v for v in views(column(bp, "M2d")) if v.name == "M2d ground truth"]
    assert "$origin/legend/heatmap/**" in truth.contents  # each colour-mapped view shows its colour bar
    # every kind has its raster channels, one view per channel
    for planner in ("M2d", "M1", "M0"):
        channel_views = [v for v in views(column(bp, planner)) if str(v.origin).startswith(f"{planner}/bev/channels/")]
        assert [str(v.origin).rsplit("/", 1)[1] for v in channel_views] == list(CHANNELS)
    # the events table has room: a row share of its own, not a sliver
    shares = column(bp, "M0").row_shares
    assert len(shares) == 3 and shares[2] / sum(shares) >= 0.2


def test_the_full_heatmap_is_hidden_in_the_bev_and_the_masked_one_shown():
    bp = blueprint(layout("M2d"))
    (bev,) = [v for v in views(bp.root_container) if v.name == "M2d BEV"]
    (behaviour,) = [bev.visualizer_overrides["M2d/bev/heatmap_band"]]
    assert isinstance(behaviour, rrb.EntityBehavior)
    assert behaviour.visible.as_arrow_array().to_pylist() == [False]
    assert "M2d/bev/heatmap" not in bev.visualizer_overrides  # shown, as its contents "+ $origin/**" say
    assert "- $origin/channels/**" in bev.contents


def test_the_time_panel_stands_at_the_first_failure_or_the_step_asked_for():
    failing = layout("M2d", "M0", failure_steps={"M0": (59, 120), "M2d": (73,)})
    panel = blueprint(failing).time_panel
    assert panel.timeline == "step" and panel.time_selection == rrb.components.AbsoluteTimeRange(59, 60)
    assert panel.state == "expanded"  # the failure rows show in the panel
    assert panel.play_state is None and panel.loop_mode is None  # the viewer's own: it opens at the end
    panel = blueprint(failing, at_step=90).time_panel
    assert panel.time_selection == rrb.components.AbsoluteTimeRange(90, 91)
    passing = blueprint(layout("M2d")).time_panel
    assert passing.timeline == "step" and passing.time_selection is None and passing.play_state is None


def test_the_layout_round_trips_through_a_recording(small_recording):
    recorded = read_layout(small_recording)
    assert recorded.layout.planners == ("M1", "M2d")
    assert recorded.layout.kinds == {"M1": PlannerKind.COST_MAP, "M2d": PlannerKind.HEATMAP}
    assert recorded.layout.bev_shape == (128, 128) and "drivable_area" in recorded.layout.channels
    assert recorded.steps == (10, 17)


@pytest.fixture(scope="module")
def small_recording(tmp_path_factory):
    from heatviz.replay import record_to_file
    from planner_core.models.registry import build_planner
    from planner_core.simulation.config import SimConfig
    from planner_core.sources import load_scene

    path = tmp_path_factory.mktemp("blueprint") / "m1-m2d.rrd"
    record_to_file(load_scene("nudge-0003"), [build_planner("M1"), build_planner("M2d")], path,
                   SimConfig(num_steps=8), progress=False)
    return path


def test_a_recording_without_the_layout_property_gets_its_layout_from_its_entities():
    from heatviz.blueprint import _layout_from_entities

    entities = {"/M2d/pred/heatmap", "/M1/pred/cost_map", "/M0/bev/plan", "/M2d/bev/channels/route",
                "/M2d/bev/channels/agents_t0", "/M1/bev/channels/route"}
    layout = _layout_from_entities(["M2d", "M1", "M0"], entities)
    assert layout.planners == ("M2d", "M1", "M0")
    assert [layout.kind(p) for p in layout.planners] == [PlannerKind.HEATMAP, PlannerKind.COST_MAP, PlannerKind.PLAN]
    assert layout.channels == ("agents_t0", "route")
    assert _layout_from_entities([], entities).planners == ()
