"""Planner ids -> built planners: the reference planners (log, expert) and the learned models
M0, M1, M2a-M2d and our M3 with their shipped weights (planner_core/weights/<id>.safetensors)."""

from __future__ import annotations

from collections.abc import Callable
from functools import partial
from pathlib import Path

from planner_core.models.base import Planner
from planner_core.runtime.command_line import did_you_mean

WEIGHTS_DIR = Path(__file__).resolve().parents[1] / "weights"
TRAINED_IDS = ("M0", "M1", "M2a", "M2b", "M2c", "M2d", "M3")  # what `heatviz train` makes
# Earlier checkpoints kept for before/after comparisons (planner id -> the model they hold):
# M2d-prev is the M2d of before issue 17 (no speed input, logged goals only, the old targets,
# training mix and route), which drove by landing on its first waypoint.
ARCHIVED_IDS = {"M2d-prev": "M2d"}
LEARNED_IDS = TRAINED_IDS + tuple(ARCHIVED_IDS)


class UnknownPlannerError(ValueError):
    """A planner id that is not registered."""


def _log() -> Planner:
    from planner_core.models.log import LogPlanner

    return LogPlanner()


def _expert() -> Planner:
    from planner_core.models.expert import ExpertPlanner

    return ExpertPlanner()


def shipped_weights(model_id: str) -> Path:
    """Where the shipped checkpoint of a learned model lives."""
    return WEIGHTS_DIR / f"{model_id}.safetensors"


def check_displayable(info, path: Path) -> None:
    """A CheckpointError unless `info` (a CheckpointInfo) was trained on the grid and the channels
    that replays display and compare side by side (the speed limit and ego speed channels after
    them are drawn for the model alone): each checkpoint is shown the raster it was trained on
    (learned.raster_config_for)."""
    from planner_core.bev.raster import RasterConfig, channel_names
    from planner_core.training.checkpoint import CheckpointError

    rendered = channel_names(RasterConfig())
    accepted = {channel_names(RasterConfig(speed_limit=a, ego_speed=b)) for a in (False, True) for b in (False, True)}
    if info.raster_channels not in accepted \
            or info.raster_config.bev != RasterConfig().bev:
        raise CheckpointError(
            f"checkpoint {path}: trained on {len(info.raster_channels)} raster channels "
            f"[{', '.join(info.raster_channels)}] on another grid or with other channels than the "
            f"{len(rendered)} channels heatviz renders; retrain it with `heatviz train {info.model_id}`")


def _learned(model_id: str, goal_selection=None) -> Planner:
    """The shipped checkpoint of `model_id`; a missing one is a CheckpointError naming the file
    and the command that trains it. `goal_selection` (goal_selection.GoalSelection) replaces the
    checkpoint's own rule (its sidecar's, the argmax unless it names another) for the heatmap models."""
    from planner_core.models.learned import LearnedPlanner
    from planner_core.training.checkpoint import CheckpointError

    path = shipped_weights(model_id)
    if not path.is_file():
        how = f"train it with `heatviz train {model_id}`" if model_id in TRAINED_IDS else \
            "it is an archived checkpoint: restore it from the repository (git checkout -- planner_core/weights)"
        raise CheckpointError(f"checkpoint {path}: not found; {how}")
    planner = LearnedPlanner.from_checkpoint(path, ARCHIVED_IDS.get(model_id, model_id), goal_selection)
    planner.name = model_id
    check_displayable(planner.info, path)
    return planner


PLANNERS: dict[str, Callable[[], Planner]] = {
    "log": _log, "expert": _expert, **{m: partial(_learned, m) for m in LEARNED_IDS},
}


HEATMAP_IDS = ("M2a", "M2b", "M2c", "M2d", "M3", "M2d-prev")


def build_planner(planner_id: str, goal_selection=None) -> Planner:
    """The planner `planner_id` names. `goal_selection` (goal_selection.GoalSelection, None for
    each checkpoint's own rule) applies to the heatmap models and is ignored by the others."""
    try:
        factory = PLANNERS[planner_id]
    except (KeyError, TypeError):
        hint = did_you_mean(planner_id, PLANNERS) if isinstance(planner_id, str) else ""
        raise UnknownPlannerError(
            f"unknown planner {planner_id!r}; valid planners: {', '.join(PLANNERS)}" + (f"; {hint}" if hint else "")
        ) from None
    if goal_selection is not None and planner_id in HEATMAP_IDS:
        return factory(goal_selection=goal_selection)
    return factory()
