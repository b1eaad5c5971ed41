"""Planner ids -> built planners."""

from __future__ import annotations

from collections.abc import Callable

from planner_core.models.base import Planner


class UnknownPlannerError(ValueError):
    """A planner id that is not registered."""


def _log() -> Planner:
    from planner_core.models.log import LogPlanner

    return LogPlanner()


def _expert() -> Planner:
    from planner_core.models.expert import ExpertPlanner

    return ExpertPlanner()


PLANNERS: dict[str, Callable[[], Planner]] = {"log": _log, "expert": _expert}


def build_planner(planner_id: str) -> Planner:
    try:
        factory = PLANNERS[planner_id]
    except KeyError:
        raise UnknownPlannerError(
            f"unknown planner {planner_id!r}; valid planners: {', '.join(PLANNERS)}"
        ) from None
    return factory()
