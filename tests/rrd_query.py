"""Read back what a recording holds: entity paths, timelines, static entities."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import rerun.chunk as rrc


@dataclass(frozen=True)
class RecordingContents:
    entities: frozenset[str]
    static_entities: frozenset[str]
    timelines: frozenset[str]
    rows_per_entity: dict[str, int]


def read_contents(path: Path) -> RecordingContents:
    entities, static, timelines, rows = set(), set(), set(), {}
    for chunk in rrc.RrdReader(path).stream():
        entity = str(chunk.entity_path)
        entities.add(entity)
        if chunk.is_static:
            static.add(entity)
        timelines.update(chunk.timeline_names)
        rows[entity] = rows.get(entity, 0) + chunk.num_rows
    return RecordingContents(frozenset(entities), frozenset(static), frozenset(timelines), rows)
