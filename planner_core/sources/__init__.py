"""Where scenes come from. A scene id names its source by an explicit prefix:

- `<family>-<NNNN>` (no prefix): the built-in procedural world, e.g. `nudge-0007`;
- `lyft:<path to .zarr>#<scene index>` and `av2:<folder>`: real logs (their adapters are not
  part of this release yet).
"""

from __future__ import annotations

from planner_core.scene import Scene


class SceneIdError(ValueError):
    """A scene id that names no scene; the message says what would be valid."""


REAL_DATA_PREFIXES = ("lyft", "av2")


def load_scene(scene_id: str) -> Scene:
    """The scene a scene id names. Raises SceneIdError with a one-line explanation."""
    prefix, sep, rest = scene_id.partition(":")
    if sep:
        if prefix in REAL_DATA_PREFIXES:
            raise SceneIdError(
                f"scene id {scene_id!r}: the {prefix} adapter is not available in this version; "
                "use a built-in scene id (see `heatviz list`)"
            )
        raise SceneIdError(
            f"scene id {scene_id!r} has unknown source prefix {prefix!r}; valid prefixes: "
            f"{', '.join(REAL_DATA_PREFIXES)}, or none for a built-in scene (see `heatviz list`)"
        )
    from planner_core.sources.synthetic.suites import parse_scene_id
    from planner_core.sources.synthetic.world import make_scene

    parsed = parse_scene_id(scene_id)
    return make_scene(parsed.family, parsed.seed)
