"""Events: what happened at one step of a run, with its level, as the monitor reports them."""

from __future__ import annotations

import enum
from dataclasses import dataclass


class EventKind(enum.Enum):
    COLLISION = "collision"
    OFF_ROAD = "off_road"
    OFF_ROUTE = "off_route"
    RED_LIGHT = "red_light"
    STUCK = "stuck"
    GOAL_JUMP = "goal_jump"
    PLANNER_FAULT = "planner_fault"
    DIVERGED_FROM_LOG = "diverged_from_log"


class EventLevel(enum.Enum):
    INFO = "info"
    WARN = "warn"
    ERROR = "error"


@dataclass(frozen=True)
class Event:
    """Something that happened at log step `t`; `message` is one line; `agent_id` is the track
    id of the agent involved, where one is."""

    kind: EventKind
    t: int
    level: EventLevel
    message: str
    agent_id: int | None = None

    def __post_init__(self) -> None:
        if "\n" in self.message:
            raise ValueError(f"event message must be one line, got {self.message!r}")

    def __str__(self) -> str:
        return f"[{self.kind.value}] step {self.t}: {self.message}"
