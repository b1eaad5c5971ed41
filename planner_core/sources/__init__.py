"""Where scenes come from. A scene id names its source by an explicit prefix:

- `<family>-<NNNN>` (no prefix): the built-in procedural world, e.g. `nudge-0007`;
- `lyft:<path to .zarr>#<scene index>` (index 0 when left out): a Lyft Level 5 log in L5Kit's
  zarr layout (planner_core/sources/lyft.py);
- `av2:<folder>`: an Argoverse 2 sensor log or motion-forecasting scenario
  (planner_core/sources/av2.py).

The real-log adapters and their readers (zarr, pyarrow) are imported only when such an id is
loaded. Every failure to load is a SceneIdError (a ValueError) with a one-line message; bad
files raise its subclass real_log.LogReadError, which names the file.
"""

from __future__ import annotations

from pathlib import Path

from planner_core.sources.scene_ids import (  # re-exported: the package's public names
    AGENT_THRESHOLD_RANGE,
    LYFT_AGENT_THRESHOLD,
    REAL_DATA_PREFIXES,
    SceneIdError,
    check_agent_threshold,
)
from planner_core.world.scene import Scene

__all__ = ["AGENT_THRESHOLD_RANGE", "LYFT_AGENT_THRESHOLD", "REAL_DATA_PREFIXES", "SceneIdError", "check_agent_threshold",
           "describe_source", "load_scene"]


def _split(scene_id: str) -> tuple[str, str]:
    prefix, sep, rest = scene_id.partition(":")
    if not sep:
        return "", scene_id
    if prefix not in REAL_DATA_PREFIXES:
        raise SceneIdError(
            f"scene id {scene_id!r} has unknown source prefix {prefix!r}; valid prefixes: "
            f"{', '.join(REAL_DATA_PREFIXES)}, or none for a built-in scene (see `heatviz list`)"
        )
    if not rest:
        raise SceneIdError(f"scene id {scene_id!r} names no path; expected "
                           + ("lyft:<path to .zarr>#<scene index>" if prefix == "lyft" else "av2:<folder>"))
    return prefix, rest


def load_scene(scene_id: str, agent_threshold: float = LYFT_AGENT_THRESHOLD) -> Scene:
    """The scene a scene id names. Raises SceneIdError with a one-line explanation.
    `agent_threshold` is the Lyft agents' label filter (check_agent_threshold); the other
    sources carry no label probabilities and keep every agent."""
    check_agent_threshold(agent_threshold)
    prefix, rest = _split(scene_id)
    if prefix == "lyft":
        from planner_core.sources.lyft import load_lyft_scene, parse_lyft_id

        path, index = parse_lyft_id(rest)
        return load_lyft_scene(path, index, scene_id, agent_threshold)
    if prefix == "av2":
        from planner_core.sources.av2 import load_av2_scene

        return load_av2_scene(Path(rest), scene_id)
    from planner_core.sources.synthetic.suites import parse_scene_id
    from planner_core.sources.synthetic.world import make_scene

    parsed = parse_scene_id(scene_id)
    return make_scene(parsed.family, parsed.seed)


def describe_source(source: str) -> list[str]:
    """Lines listing the scenes of a real log, `lyft:<path to .zarr>` (one line per scene: id,
    frames, host) or `av2:<folder>` (its one scene). Raises SceneIdError."""
    prefix, rest = _split(source)
    if prefix == "lyft":
        from planner_core.sources.lyft import list_scenes, parse_lyft_id
        from planner_core.sources.real_log import existing_path

        path, _ = parse_lyft_id(rest.partition("#")[0])
        scenes = list_scenes(existing_path(path, source))
        return [f"lyft:{path}#{s.index}  {s.num_frames} frames at 10 Hz ({s.num_frames * 0.1:.1f} s), host {s.host}"
                for s in scenes]
    if prefix == "av2":
        from planner_core.sources.av2 import describe

        return [f"av2:{rest}  {describe(Path(rest))}"]
    raise SceneIdError(f"source {source!r} is not a real log; expected lyft:<path to .zarr> or av2:<folder>")
