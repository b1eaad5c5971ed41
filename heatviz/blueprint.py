"""The Rerun viewer's layout for a replay: one column per planner (its BEV, the tabs its kind has,
its events), the 3D world, and the metrics plotted by unit; the time panel on the step to look at
(the first failure).

The layout is built from a `Layout`, which the sink sends as the recording property `layout` so
that `heatviz view FILE --at STEP` can rebuild the same layout later (a blueprint is replaced as a
whole; the viewer keeps the last one sent).
"""

from __future__ import annotations

import dataclasses
import enum
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

TIMELINE = "step"  # sequence = log step index t; "time" is t x dt seconds
FAILURES = "events/failures"  # under <planner>/: a TextLog (ERROR) and a marker plotted at 0 per failure
LAYOUT_PROPERTY = "layout"


class PlannerKind(enum.Enum):
    """What a planner predicts besides its plan, so its column shows those tabs and no empty ones."""

    HEATMAP = "heatmap"  # M2a-M2d, M3: ground truth, predicted, predicted - truth
    COST_MAP = "cost_map"  # M1: cost map and candidate trajectories
    PLAN = "plan"  # M0, log, expert: the plan only


@dataclass(frozen=True)
class MetricGroup:
    """One time-series plot: metrics of one unit. `paths` are relative to the planner's subtree."""

    name: str
    paths: tuple[str, ...]
    main: bool = True  # shown in the grid; the others sit in tabs beside it


def _metrics(*names: str) -> tuple[str, ...]:
    return tuple(f"metrics/{n}" for n in names)


METRIC_GROUPS: tuple[MetricGroup, ...] = (
    MetricGroup("speed (m/s)", _metrics("speed_mps")),
    MetricGroup("acceleration (m/s²), jerk (m/s³)", _metrics("accel_mps2", "lat_accel_mps2", "jerk_mps3")),
    MetricGroup("distances (m)", _metrics("min_agent_distance_m", "goal_error_m", "route_distance_m", "off_road_m",
                                          "log_distance_m", "goal_jump_m", "last_waypoint_to_goal_m")),
    MetricGroup("heatmap (max, entropy nats, modes, shares)",
                _metrics("heatmap_max", "heatmap_entropy_nats", "heatmap_modes", "heatmap_at_logged_goal",
                         "mass_off_road", "mass_on_agents", "target_loss")),
    MetricGroup("score, sigma (px)", ("metrics/score", "gt/sigma_px")),
    MetricGroup("yaw rate (rad/s)", _metrics("yaw_rate_rps"), main=False),
    MetricGroup("times (s)", _metrics("ttc_s", "stuck_s", "diverged_s"), main=False),
    MetricGroup("progress (m)", _metrics("progress_m"), main=False),
    MetricGroup("inference (ms)", _metrics("inference_ms"), main=False),
)
HEATMAP_GROUP = METRIC_GROUPS[3].name  # only heatmap planners log these


def group_of(path: str) -> MetricGroup:
    """The plot a logged scalar (e.g. "metrics/speed_mps", relative to its planner) belongs to."""
    matches = [g for g in METRIC_GROUPS if path in g.paths]
    if len(matches) != 1:
        raise KeyError(f"scalar {path!r} is in {len(matches)} metric groups, not one")
    return matches[0]


@dataclass(frozen=True)
class Layout:
    """What the layout depends on: the planners in column order and their kinds, the BEV raster's
    (H, W) and channel names, the first planner's start pose (x, y, yaw) for the 3D camera, the
    two heatmap planners compared (if any)."""

    planners: tuple[str, ...]
    kinds: Mapping[str, PlannerKind]
    bev_shape: tuple[int, int] = (128, 128)
    start_pose: tuple[float, float, float] = (0.0, 0.0, 0.0)
    channels: tuple[str, ...] = ()
    heatmap_pair: tuple[str, str] | None = None
    failure_steps: Mapping[str, tuple[int, ...]] = field(default_factory=dict)  # planner -> steps

    def kind(self, planner: str) -> PlannerKind:
        return self.kinds.get(planner, PlannerKind.PLAN)

    @property
    def first_failure(self) -> int | None:
        steps = [t for ts in self.failure_steps.values() for t in ts]
        return min(steps) if steps else None

    def as_property(self) -> rr.AnyValues:
        pair = list(self.heatmap_pair) if self.heatmap_pair else []
        failures = [(p, t) for p, ts in self.failure_steps.items() for t in ts]
        return rr.AnyValues(planners=list(self.planners), kinds=[self.kind(p).value for p in self.planners],
                            bev_shape=list(self.bev_shape), start_pose=[float(v) for v in self.start_pose],
                            channels=list(self.channels), heatmap_pair=pair,
                            failure_planners=[p for p, _ in failures], failure_steps=[int(t) for _, t in failures])

    @classmethod
    def from_property(cls, values: Mapping[str, list]) -> Layout:
        """Inverse of as_property: `values` maps each field to its list of values."""
        planners = tuple(values["planners"])
        pair = tuple(values.get("heatmap_pair") or ())
        failures: dict[str, list[int]] = {}
        for planner, step in zip(values.get("failure_planners") or (), values.get("failure_steps") or ()):
            failures.setdefault(planner, []).append(int(step))
        return cls(planners=planners, kinds={p: PlannerKind(k) for p, k in zip(planners, values["kinds"])},
                   bev_shape=tuple(int(v) for v in values["bev_shape"]),
                   start_pose=tuple(float(v) for v in values["start_pose"]),
                   channels=tuple(values.get("channels") or ()), heatmap_pair=pair if len(pair) == 2 else None,
                   failure_steps={p: tuple(ts) for p, ts in failures.items()})


def _bev_bounds(bev_shape: tuple[int, int]) -> rrb.VisualBounds2D:
    height, width = bev_shape
    return rrb.VisualBounds2D(x_range=[-0.5, width - 0.5], y_range=[-0.5, height - 0.5])


def _channels_view(planner: str, layout: Layout) -> rrb.Container | rrb.View:
    """The raster channels (logged with --channels all): a grid, one view per channel. Each view
    shows one image, which the viewer fits: bounds would cost 2 KB of blueprint a view."""
    origin = f"{planner}/bev/channels"
    if not layout.channels:
        return rrb.Spatial2DView(origin=origin, name=f"{planner} channels", visual_bounds=_bev_bounds(layout.bev_shape))
    return rrb.Grid(*[rrb.Spatial2DView(origin=f"{origin}/{c}", name=c, contents=["$origin"]) for c in layout.channels],
                    name=f"{planner} channels")


def _kind_tabs(planner: str, layout: Layout) -> list[rrb.View | rrb.Container]:
    bounds = _bev_bounds(layout.bev_shape)
    kind = layout.kind(planner)
    if kind is PlannerKind.HEATMAP:
        return [
            rrb.Spatial2DView(origin=f"{planner}/gt", name=f"{planner} ground truth", visual_bounds=bounds,
                              contents=["$origin/heatmap", "$origin/patch", "$origin/goal",
                                        "$origin/legend/heatmap/**"]),
            rrb.Spatial2DView(origin=f"{planner}/pred", name=f"{planner} predicted", visual_bounds=bounds,
                              contents=["$origin/heatmap", "$origin/legend/heatmap/**", f"{planner}/bev/heatmap/goal",
                                        f"{planner}/bev/heatmap/modes", f"{planner}/gt/goal"]),
            rrb.Spatial2DView(origin=f"{planner}/gt", name=f"{planner} predicted − truth", visual_bounds=bounds,
                              contents=["$origin/difference", "$origin/legend/difference/**", "$origin/goal",
                                        f"{planner}/bev/heatmap/goal"]),
        ]
    if kind is PlannerKind.COST_MAP:
        return [rrb.Spatial2DView(origin=f"{planner}/pred", name=f"{planner} cost map", visual_bounds=bounds,
                                  contents=["$origin/cost_map", "$origin/legend/cost_map/**",
                                            f"{planner}/bev/candidates/**", f"{planner}/gt/goal"])]
    return []


def _planner_column(planner: str, layout: Layout) -> rrb.Vertical:
    """BEV with its overlays (the masked heatmap shown, the full one hidden), below it the tabs of
    the planner's kind and its raster channels, then its events (failures included)."""
    bev = rrb.Spatial2DView(origin=f"{planner}/bev", name=f"{planner} BEV", visual_bounds=_bev_bounds(layout.bev_shape),
                            contents=["+ $origin/**", "- $origin/channels/**"],
                            overrides={f"{planner}/bev/heatmap_band": rrb.EntityBehavior(visible=False)})
    tabs = rrb.Tabs(*_kind_tabs(planner, layout), _channels_view(planner, layout))
    events = rrb.TextLogView(origin=f"{planner}/events", name=f"{planner} events")
    return rrb.Vertical(bev, tabs, events, row_shares=[3, 3, 2])


LEGEND_MAX_SERIES = 4  # beyond this a legend covers the lines; hover names each series instead


def _legend(series: int) -> rrb.PlotLegend:
    # bottom left: speeds, distances and heatmap figures mostly sit above their axis's start
    return rrb.PlotLegend(corner=rrb.components.Corner2D.LeftBottom, visible=series <= LEGEND_MAX_SERIES)


def _plotted(group: MetricGroup, layout: Layout) -> list[str]:
    planners = [p for p in layout.planners
                if group.name != HEATMAP_GROUP or layout.kind(p) is PlannerKind.HEATMAP]
    return [f"{p}/{path}" for p in planners for path in group.paths]


def series_name(path: str) -> str:
    """'M2d speed_mps' for M2d/metrics/speed_mps: legends and hovers name a line by its planner
    and metric, short enough that a legend stays in its corner. The recording names each series
    so (a static rr.SeriesLines), at about a quarter of the bytes of a blueprint override."""
    return f"{path.split('/', 1)[0]} {path.rsplit('/', 1)[-1]}"


def _metric_view(group: MetricGroup, layout: Layout) -> rrb.TimeSeriesView:
    """One plot per unit; every plot also shows the failure markers (at 0) of the planners."""
    series = _plotted(group, layout)
    markers = [f"{p}/{FAILURES}" for p in layout.planners]
    return rrb.TimeSeriesView(origin="/", name=group.name, contents=series + markers, plot_legend=_legend(len(series)))


def metric_views(layout: Layout) -> rrb.Grid:
    """The main groups in a grid (heatmap statistics only with a heatmap planner), the rest as
    tabs in its last cell."""
    groups = [g for g in METRIC_GROUPS if _plotted(g, layout)]
    main = [_metric_view(g, layout) for g in groups if g.main]
    more = rrb.Tabs(*[_metric_view(g, layout) for g in groups if not g.main])
    return rrb.Grid(*main, more, grid_columns=2, name="metrics")


def time_panel(at_step: int | None) -> rrb.TimePanel:
    """The time panel on the `step` timeline; with `at_step`, expanded (the failure markers' rows
    show) and the steps [at_step, at_step + 1] selected.

    Rerun 0.41's blueprint has no field for the time cursor, and its web viewer reads no #when=
    for a live stream (both tried; a loop over the selection did not hold the cursor there
    either): the viewer opens at the end as always, and a click on the failure's row in the
    events table, or on its marker, moves the cursor there."""
    if at_step is None:
        return rrb.TimePanel(timeline=TIMELINE, state="collapsed")
    return rrb.TimePanel(timeline=TIMELINE, state="expanded",
                         time_selection=rrb.components.AbsoluteTimeRange(at_step, at_step + 1))


def blueprint(layout: Layout, at_step: int | None = None) -> rrb.Blueprint:
    """One column per planner; the 3D world, whose camera rides behind the first planner's ego,
    over the metrics by unit; with a heatmap pair (A, B), an A − B heatmap view. `at_step`
    (default: the first failure, if any) is where the time panel stands."""
    at_step = layout.first_failure if at_step is None else at_step
    x, y, yaw = layout.start_pose
    behind = np.array([x - 25.0 * np.cos(yaw), y - 25.0 * np.sin(yaw), 18.0])
    ahead = np.array([x + 15.0 * np.cos(yaw), y + 15.0 * np.sin(yaw), 0.0])
    eye = rrb.EyeControls3D(position=behind, look_target=ahead, eye_up=[0, 0, 1],
                            tracking_entity=f"world/{layout.planners[0]}/ego")
    right: list = [rrb.Spatial3DView(origin="world", name="world", eye_controls=eye), metric_views(layout)]
    shares = [2, 3]
    if layout.heatmap_pair is not None:
        a, b = layout.heatmap_pair
        right.append(rrb.Spatial2DView(origin="compare", name=f"heatmap {a} − {b}",
                                       visual_bounds=_bev_bounds(layout.bev_shape),
                                       contents=["$origin/heatmap_difference"]))
        shares = [2, 3, 2]
    return rrb.Blueprint(
        rrb.Horizontal(*[_planner_column(p, layout) for p in layout.planners], rrb.Vertical(*right, row_shares=shares)),
        time_panel(at_step),
        collapse_panels=True,
    )


def with_failures(layout: Layout, failures: Mapping[str, Sequence[int]]) -> Layout:
    return dataclasses.replace(layout, failure_steps={p: tuple(sorted(ts)) for p, ts in failures.items()})


def layout_at_first_step(layout: Layout, record) -> Layout:
    """`layout` with what the first StepRecord fixes: the BEV size and channels, the start pose."""
    raster = record.raster
    if raster is None:
        return dataclasses.replace(layout, start_pose=tuple(float(v) for v in record.ego.pose))
    return dataclasses.replace(layout, bev_shape=tuple(int(v) for v in raster.data.shape[1:]),
                               channels=tuple(raster.channel_names),
                               start_pose=tuple(float(v) for v in record.ego.pose))


@dataclass(frozen=True)
class RecordedLayout:
    """What a saved recording says about its layout: the Layout (from its `layout` property, or
    rebuilt from its entities for recordings made before it existed) and its range of steps
    (None without a `step` timeline)."""

    layout: Layout
    steps: tuple[int, int] | None


def _layout_from_entities(planners: Sequence[str], entities: set[str]) -> Layout:
    def kind(p: str) -> PlannerKind:
        if f"/{p}/pred/heatmap" in entities:
            return PlannerKind.HEATMAP
        return PlannerKind.COST_MAP if f"/{p}/pred/cost_map" in entities else PlannerKind.PLAN

    prefix = f"/{planners[0]}/bev/channels/" if planners else None
    channels = sorted({e.rsplit("/", 1)[1] for e in entities if prefix and e.startswith(prefix)})
    return Layout(tuple(planners), {p: kind(p) for p in planners}, channels=tuple(channels))


def read_layout(path) -> RecordedLayout:
    """The layout and step range of the recording at `path` (one pass over its chunks)."""
    import pyarrow.compute as pc
    import rerun.chunk as rrc

    properties: dict[str, dict[str, list]] = {}
    entities: set[str] = set()
    first, last = None, None
    for chunk in rrc.RrdReader(path).stream():
        entity = str(chunk.entity_path)
        entities.add(entity)
        if entity in (f"/__properties/{LAYOUT_PROPERTY}", "/__properties/heatviz"):
            batch = chunk.to_record_batch()
            properties[entity] = {name: batch.column(name).to_pylist()[-1] for name in batch.schema.names}
        if TIMELINE in chunk.timeline_names:
            bounds = pc.min_max(chunk.to_record_batch().column(TIMELINE))
            low, high = bounds["min"].as_py(), bounds["max"].as_py()
            if low is not None:
                first, last = (low, high) if first is None else (min(first, low), max(last, high))
    steps = (first, last) if first is not None else None
    if f"/__properties/{LAYOUT_PROPERTY}" in properties:
        return RecordedLayout(Layout.from_property(properties[f"/__properties/{LAYOUT_PROPERTY}"]), steps)
    planners = properties.get("/__properties/heatviz", {}).get("planners") or []
    return RecordedLayout(_layout_from_entities(planners, entities), steps)
