"""What one step of a clip shows, as plain arrays: per planner the BEV layers the Rerun sink logs
under <planner>/bev and the world-frame layers it logs under world/, built from a closed loop's
StepRecords through rerun_sink's own helpers (so a clip and a recording draw the same things).
Steps are log steps, as the replay's events and Rerun's `step` timeline name them."""

from __future__ import annotations

import dataclasses
import enum
from collections.abc import Iterator, Sequence
from dataclasses import dataclass

import numpy as np

from heatviz.palette import EGO_COLOURS
from heatviz.rerun_sink import HEATMAP_OPACITY, agent_boxes, goal_label, light_lines, region_overlay
from heatviz.step_view import log_future_line, plan_line, step_view
from planner_core.bev.raster import RasterConfig
from planner_core.simulation.loop import StepRecord
from planner_core.world.scene import Scene


class ExportError(ValueError):
    """An export that cannot be made; the message names the problem and what would be valid."""


class View(enum.Enum):
    BEV = "bev"
    WORLD = "world"
    COMPARE = "compare"


@dataclass(frozen=True)
class BevLayers:
    """One planner's BEV at one step, in its raster's pixels, as the Rerun sink logs it under
    <planner>/bev. composite (H, W, 3) uint8 or None (not recorded); heatmap_rgba (H, W, 4) uint8
    overlay on the goal region (rerun_sink.shown_heatmap, the BEV's default) or None, drawn at
    heatmap_opacity; plan_uv and log_future_uv
    (P, 2) as (col, row) or None; goal_uv (2,) or None with goal_text; modes_uv (K, 2);
    heatmap_range (low, high) of the values the overlay shows (its colour bar), or None."""

    planner: str
    shape: tuple[int, int]
    composite: np.ndarray | None
    heatmap_rgba: np.ndarray | None
    heatmap_opacity: float
    plan_uv: np.ndarray | None
    log_future_uv: np.ndarray | None
    goal_uv: np.ndarray | None
    goal_text: str
    modes_uv: np.ndarray
    heatmap_range: tuple[float, float] | None = None


@dataclass(frozen=True)
class WorldBoxes:
    """Oriented boxes in the world, all (N, ...): centres (N, 2), half length and width (N, 2),
    yaw (N,), colours (N, 3) uint8 RGB."""

    centres: np.ndarray
    half_sizes: np.ndarray
    yaw: np.ndarray
    colours: np.ndarray

    @staticmethod
    def empty() -> WorldBoxes:
        return WorldBoxes(np.zeros((0, 2)), np.zeros((0, 2)), np.zeros(0), np.zeros((0, 3), np.uint8))


@dataclass(frozen=True)
class EgoLayers:
    """One planner's ego (pose (x, y, yaw), half length and width, colour) and its plan, a (P, 2)
    world polyline from the ego, or None (a faulty plan)."""

    planner: str
    pose: tuple[float, float, float]
    half_size: tuple[float, float]
    colour: tuple[int, int, int]
    plan: np.ndarray | None


@dataclass(frozen=True)
class WorldLayers:
    """The world-frame picture of one step: the other agents (those of the first planner's run
    where agents react to the ego), the light-controlled stop lines (P, 2) in their light's
    colour, every planner's ego and plan, the logged ego's 2 s future (P, 2) or None."""

    agents: WorldBoxes
    lights: tuple[np.ndarray, ...]
    light_colours: tuple[tuple[int, int, int], ...]
    egos: tuple[EgoLayers, ...]
    log_future: np.ndarray | None


@dataclass(frozen=True)
class ExportStep:
    """What the clip shows at log step t: the BEV of each planner (in planner order) and, for
    --view world, the world layers."""

    t: int
    time_s: float  # t x dt on the scene's clock
    bev: tuple[BevLayers, ...]
    world: WorldLayers | None


def bev_layers(scene: Scene, planner: str, record: StepRecord) -> BevLayers:
    """The BEV of `record` as rerun_sink.log_bev, log_trajectories and log_heatmap log it."""
    raster = record.raster
    shape = tuple(raster.frame.config.shape) if raster is not None else RasterConfig().bev.shape
    view = step_view(scene, record)
    heatmap = view.heatmap
    plan_uv = future_uv = goal_uv = None
    modes_uv = np.zeros((0, 2))
    if view.frame is not None and view.plan_world is not None:  # the sink draws the log future only beside a plan
        plan_uv, future_uv = view.frame.world_to_uv(view.plan_world), view.frame.world_to_uv(view.log_future_world)
    goal = view.goal_px
    if heatmap is not None:  # the sink draws goal and modes only with a heatmap
        goal_uv = goal[::-1] if goal is not None else None
        modes_uv = view.modes_px[:, ::-1]
    overlay = heatmap_range = None
    if heatmap is not None:
        overlay = region_overlay(heatmap, view.goal_region)
        shown = heatmap[view.goal_region]
        heatmap_range = (float(shown.min()), float(shown.max())) if shown.size else None
    return BevLayers(planner=planner, shape=shape, composite=raster.composite() if raster is not None else None,
                     heatmap_rgba=overlay, heatmap_opacity=HEATMAP_OPACITY, plan_uv=plan_uv, log_future_uv=future_uv,
                     goal_uv=goal_uv, goal_text=goal_label(heatmap, goal) if goal_uv is not None else "",
                     modes_uv=modes_uv, heatmap_range=heatmap_range)


def world_layers(scene: Scene, planners: Sequence[str], records: Sequence[StepRecord]) -> WorldLayers:
    """The world at one step of the planners' runs (`records` in planner order), as the Rerun
    sink logs it under world/."""
    first = records[0]
    boxes = agent_boxes(scene, first.t, first.agents)
    agents = WorldBoxes(boxes.centres, boxes.half_sizes, boxes.yaw,
                        np.array(boxes.colours, np.uint8).reshape(-1, 3))
    lines, colours = light_lines(scene, first.t)
    egos = tuple(EgoLayers(planner=name, pose=record.ego.pose, half_size=(scene.ego.length / 2, scene.ego.width / 2),
                           colour=EGO_COLOURS[k % len(EGO_COLOURS)], plan=plan_line(record))
                 for k, (name, record) in enumerate(zip(planners, records)))
    return WorldLayers(agents=agents, lights=tuple(lines), light_colours=tuple(colours), egos=egos,
                       log_future=log_future_line(scene, first.t))


def scene_step_range(scene: Scene, start_step: int) -> tuple[int, int]:
    """The first and last log step of `scene`'s closed loop from `start_step`."""
    from planner_core.simulation.config import max_closed_loop_steps

    return start_step, start_step + max_closed_loop_steps(scene, start_step) - 1


def check_steps(first: int | None, last: int | None, valid: tuple[int, int], where: str) -> tuple[int, int]:
    """--from and --to (None: the ends of `valid`) checked against the `valid` step range of
    `where` (a scene's closed loop or a recording)."""
    low, high = valid
    first = low if first is None else first
    last = high if last is None else last
    for flag, step in (("--from", first), ("--to", last)):
        if not low <= step <= high:
            raise ExportError(f"{flag} {step} is outside {where}: steps are log steps {low}..{high}")
    if first > last:
        raise ExportError(f"--from {first} is after --to {last}; give --from <= --to, within steps {low}..{high}")
    return first, last


def steps_from_scene(scene: Scene, planners: Sequence, sim_config, first: int, last: int,
                     with_world: bool, raster_config: RasterConfig = RasterConfig()) -> Iterator[ExportStep]:
    """Run every planner's closed loop on `scene` in lockstep from sim_config.start_step to step
    `last`, and yield what steps `first`..`last` show. The steps before `first` are simulated
    too, since they lead to the state at `first`."""
    from planner_core import simulation as sim
    from planner_core.models.learned import Rasterizers
    from planner_core.runtime.threads import inference_threads

    config = dataclasses.replace(sim_config, num_steps=last - sim_config.start_step + 1, with_metrics=False)
    rasterizers = Rasterizers(scene, raster_config)
    names = [p.name for p in planners]
    runs = [sim.run(scene, p, rasterizers.for_planner(p), config) for p in planners]
    with inference_threads():
        for records in zip(*runs):
            t = records[0].t
            if t < first:
                continue
            yield ExportStep(t=t, time_s=t * scene.dt,
                             bev=tuple(bev_layers(scene, n, r) for n, r in zip(names, records)),
                             world=world_layers(scene, names, records) if with_world else None)
