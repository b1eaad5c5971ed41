"""The rollouts and labels of a DAgger round (planner_core.training.dagger): the current network
drives a training scene in closed loop, the expert says at every step what it would drive from
there, and every few steps the state becomes a sample with the expert's plan as its future,
goal and target, rendered in the raster the network saw.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from planner_core.bev.raster import EGO_PAST_PREFIX, SPEED_LIMIT_CHANNEL, Rasterizer
from planner_core.bev.targets import TargetBuilder, road_mask_of
from planner_core.models.base import NUM_WAYPOINTS, Observation, Planner, PlanOutput
from planner_core.models.expert import ExpertPlanner
from planner_core.simulation.config import SimConfig
from planner_core.simulation.expert import ExpertError
from planner_core.simulation.loop import run as run_closed_loop
from planner_core.simulation.perturb import PerturbConfig, perturb
from planner_core.simulation.tracker import TrackerLimits
from planner_core.sources.synthetic.families import Family
from planner_core.training.dagger import DaggerConfig, DaggerRound
from planner_core.training.hard_cases import is_interaction, is_overtake, is_red_light
from planner_core.training.samples import FIELDS, TURN_THRESHOLD_RAD, SampleSpec, SceneRef, TurnClass
from planner_core.world.geometry import local_to_world, wrap_angle
from planner_core.world.scene import Scene

PERTURB_SEED_BASE = 7000  # perturbed training starts draw their shifts apart from the evaluation's (seed 0)


@dataclass
class _Visit:
    t: int
    observation: Observation
    expert: PlanOutput
    model: PlanOutput


class RelabellingPlanner:
    """Drives with `model` and asks `expert` at every step what it would drive; keeps every
    `stride`-th observation with both plans (`visits`). The expert runs every step so that its
    own state follows the drive."""

    def __init__(self, model: Planner, expert: ExpertPlanner, stride: int) -> None:
        self.model, self.expert, self.stride = model, expert, stride
        self.name = getattr(model, "name", "model")
        self.visits: list[_Visit] = []
        self.refusals = 0
        self._first_t: int | None = None

    def reset(self, scene: Scene) -> None:
        self.model.reset(scene)
        self.expert.reset(scene)
        self.visits, self.refusals, self._first_t = [], 0, None

    def plan(self, obs: Observation) -> PlanOutput:
        plan = self.model.plan(obs)
        if self._first_t is None:
            self._first_t = obs.t
        try:
            label = self.expert.plan(obs)
        except ExpertError:
            self.refusals += 1
            return plan
        if (obs.t - self._first_t) % self.stride == 0 and obs.t + NUM_WAYPOINTS < obs.scene.num_steps:
            self.visits.append(_Visit(obs.t, obs, label, plan))
        return plan


def drive_of(observation: Observation, plan: PlanOutput) -> np.ndarray:
    """(21, 3) world poses: the ego's pose at the observation, then the plan's 20 waypoints."""
    ego = observation.ego
    xy = local_to_world(ego.pose, plan.waypoints[:, :2])
    yaw = wrap_angle(plan.waypoints[:, 2] + ego.yaw)
    return np.concatenate([[[ego.x, ego.y, ego.yaw]], np.concatenate([xy, yaw[:, None]], -1)])


def _turn_of(plan: PlanOutput) -> int:
    change = float(wrap_angle(plan.waypoints[-1, 2]))
    return TurnClass.LEFT if change > TURN_THRESHOLD_RAD else TurnClass.RIGHT if change < -TURN_THRESHOLD_RAD \
        else TurnClass.STRAIGHT


def relabel_scene(model: Planner, ref: SceneRef, spec: SampleSpec, stride: int, perturb_seed: int | None,
                  scene: Scene | None = None, tracker: TrackerLimits = TrackerLimits()
                  ) -> tuple[dict[str, np.ndarray], int, list[float], bool]:
    """One closed-loop run of `model` on training scene `ref` (from a perturbed start drawn with
    `perturb_seed`, or the logged one for None or a start the generator rejects as unrealistic),
    driven by the shared tracker with `tracker`'s limits, relabelled by the expert. Returns the samples (SampleSet fields, samples along axis 0), the
    expert's refusals, the goal disagreements (m) and whether the start was perturbed."""
    from planner_core.sources import load_scene

    scene = load_scene(ref.id) if scene is None else scene
    history = spec.raster.history_steps
    config = SimConfig(history_steps=history, with_metrics=False, tracker=tracker)
    start = None
    if perturb_seed is not None:
        case = perturb(scene, config.start_step, history, PerturbConfig(), perturb_seed)
        if case.rejected is None:
            scene, start = case.scene, case.start
    labeller = RelabellingPlanner(model, ExpertPlanner(), stride)
    for _ in run_closed_loop(scene, labeller, Rasterizer(scene, spec.raster), config, start=start):
        pass
    builder = TargetBuilder(scene) if spec.target is not None else None
    out: dict[str, list] = {k: [] for k in FIELDS}
    disagreements = []
    # the logged samples' dropouts, drawn here per state (planner_core.training.samples)
    dropout = spec.augment.speed_limit_dropout_prob if spec.raster.speed_limit else 0.0
    history_dropout = spec.augment.history_dropout_prob
    rng = np.random.default_rng([spec.seed, list(Family).index(ref.family), ref.seed,
                                 0 if perturb_seed is None else 1 + perturb_seed])
    for visit in labeller.visits:
        obs, label = visit.observation, visit.expert
        frame = obs.raster.frame
        drive = drive_of(obs, label)
        raster = obs.raster.data
        if history_dropout and rng.random() < history_dropout:
            raster = raster.copy()  # what rasterizing the ego with no valid past draws
            raster[[i for i, name in enumerate(obs.raster.channel_names) if name.startswith(EGO_PAST_PREFIX)]] = 0
        if dropout and rng.random() < dropout:
            raster = raster.copy()
            raster[obs.raster.channel_names.index(SPEED_LIMIT_CHANNEL)] = 0
        out["raster"].append(raster)
        out["waypoints"].append(label.waypoints.astype(np.float32))  # the raster is not turned: raster metres
        out["goal_px"].append(frame.world_to_pixel(drive[-1, :2]).astype(np.float32))
        out["speed"].append(np.float32(obs.ego.speed))
        out["rotation"].append(np.float32(0.0))
        out["turn"].append(np.int8(_turn_of(label)))
        out["interaction"].append(is_interaction(scene, visit.t))
        out["overtake"].append(is_overtake(scene, visit.t))
        out["red_light"].append(is_red_light(scene, visit.t))
        out["perturbed"].append(start is not None)
        out["t"].append(np.int16(visit.t))
        out["scene"].append(np.int32(ref.seed))
        if builder is not None:
            road = None if scene.map.is_empty else road_mask_of(obs.raster)
            out["heatmap"].append(builder.build(visit.t, frame, road, spec.target, drive).heatmap)
        disagreements.append(float(np.hypot(*(visit.model.waypoints[-1, :2] - label.waypoints[-1, :2]))))
    arrays = {k: np.stack(v) for k, v in out.items() if v}
    return arrays, labeller.refusals, disagreements, start is not None


def relabelled_samples(model: Planner, refs: tuple[SceneRef, ...], spec: SampleSpec, config: DaggerConfig,
                       round_index: int, progress: bool = False) -> tuple[dict[str, np.ndarray], DaggerRound]:
    """One round's rollouts and labels over `refs` (see the module docstring): the samples'
    arrays (empty dict when no state was labelled) and the round's record (steps and wall time
    0: the caller fine-tunes and fills them in)."""
    from planner_core.runtime.progress import progress_bar

    rng = np.random.default_rng([PERTURB_SEED_BASE, round_index])
    tracker = TrackerLimits(lookahead_s=config.rollout_lookahead_s)
    perturbed = rng.random(len(refs)) < config.perturbed_share
    parts, refusals, disagreements, starts = [], 0, [], 0
    bar = progress_bar(total=len(refs), desc=f"DAgger round {round_index + 1}: rollouts", unit="scene",
                       disable=not progress)
    for ref, shifted in zip(refs, perturbed):
        seed = PERTURB_SEED_BASE + round_index if shifted else None
        arrays, refused, gaps, was_perturbed = relabel_scene(model, ref, spec, config.step_stride, seed, tracker=tracker)
        if arrays:
            parts.append(arrays)
        refusals += refused
        disagreements += gaps
        starts += int(was_perturbed)
        bar.update()
    bar.close()
    arrays = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]} if parts else {}
    record = DaggerRound(index=round_index, scene_seeds=tuple(r.seed for r in refs), perturbed_starts=starts,
                         states=len(arrays.get("t", ())), expert_refusals=refusals,
                         goal_disagreement_median_m=round(float(np.median(disagreements)), 3) if disagreements
                         else 0.0, steps=0, wall_time_s=0.0)
    return arrays, record


def round_scenes(train_refs: tuple[SceneRef, ...], config: DaggerConfig, round_index: int) -> tuple[SceneRef, ...]:
    """The training scenes round `round_index` rolls out: the next `scenes_per_round` of them,
    wrapping around."""
    n = len(train_refs)
    return tuple(train_refs[(round_index * config.scenes_per_round + i) % n]
                 for i in range(min(config.scenes_per_round, n)))


def merged(first: dict[str, np.ndarray], second: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Two sets of sample arrays as one (either may be empty)."""
    if not first:
        return dict(second)
    if not second:
        return dict(first)
    return {k: np.concatenate([first[k], second[k]]) for k in first}
