"""Closed-loop replay: wall time and recording size, against the same loop with no sink."""

from __future__ import annotations

import statistics
import tempfile
import time
from pathlib import Path

from heatviz.replay import record_to_file, run_replay
from heatviz.rerun_sink import ChannelMode, SinkConfig
from planner_core import simulation as sim
from planner_core.bev.targets import target_config
from planner_core.models.registry import build_planner
from planner_core.sources import load_scene
from planner_core.world.scene import Scene

TARGETS = target_config("M2d")  # what `heatviz replay` logs by default


def _no_sink_loop(scene: Scene, planner_id: str, config: sim.SimConfig) -> float:
    """The replay's own loop (same threads, targets and metrics) with nothing logged."""
    started = time.perf_counter()
    run_replay(scene, [build_planner(planner_id)], None, config, progress=False, target_config=TARGETS)
    return time.perf_counter() - started


def measure_replay(scene: Scene, planner_id: str, repeats: int, num_steps: int | None = None) -> dict:
    """Median wall time of a replay to .rrd (default sink settings) and of the bare loop, run in
    turns (logged, bare, logged, ...) so that a machine whose speed drifts weighs on both alike."""
    config = sim.SimConfig(num_steps=num_steps)
    steps = sim.resolve_num_steps(scene, config)
    logged, sizes, bare = [], [], []
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "bench.rrd"
        record_to_file(scene, [build_planner(planner_id)], path, config, SinkConfig(), progress=False,
                       target_config=TARGETS)  # warm-up
        for _ in range(repeats):
            stats = record_to_file(scene, [build_planner(planner_id)], path, config, SinkConfig(), progress=False,
                                   target_config=TARGETS)
            logged.append(stats.wall_s)
            sizes.append(stats.size_bytes)
            bare.append(_no_sink_loop(scene, planner_id, config))
    median_logged, median_bare = statistics.median(logged), statistics.median(bare)
    return {
        "scene": scene.id,
        "planner": planner_id,
        "steps": steps,
        "repeats": repeats,
        "sink": f"rrd file, channels={SinkConfig().channels.value}, targets M2d",
        "replay_wall_s_median": median_logged,
        "replay_wall_s_min": min(logged),
        "replay_wall_s_max": max(logged),
        "no_sink_steps_per_s": steps / median_bare,
        "replay_steps_per_s": steps / median_logged,
        "no_sink_wall_s_median": median_bare,
        "logging_overhead_ratio": median_logged / median_bare,
        "rrd_bytes": statistics.median(sizes),
        "rrd_bytes_per_step": statistics.median(sizes) / steps,
    }


def measure_recording_sizes(scene: Scene, planner_id: str, num_steps: int | None = None) -> dict:
    """Recording bytes per step per planner at each --channels setting (targets M2d)."""
    config = sim.SimConfig(num_steps=num_steps)
    steps = sim.resolve_num_steps(scene, config)
    sizes = {}
    with tempfile.TemporaryDirectory() as tmp:
        for mode in ChannelMode:
            stats = record_to_file(scene, [build_planner(planner_id)], Path(tmp) / f"{mode.value}.rrd", config,
                                   SinkConfig(channels=mode), progress=False, target_config=TARGETS)
            sizes[mode.value] = stats.size_bytes / steps
    return {"scene": scene.id, "planner": planner_id, "steps": steps, "rrd_bytes_per_step_by_channels": sizes}


def measure_real_log_sizes(scene_ids: list[str], planner_id: str, num_steps: int | None = None) -> list[dict]:
    """Recording bytes per step of `planner_id` on each real log, at the default sink settings."""
    results = []
    with tempfile.TemporaryDirectory() as tmp:
        for scene_id in scene_ids:
            scene = load_scene(scene_id)
            config = sim.SimConfig(num_steps=num_steps)
            stats = record_to_file(scene, [build_planner(planner_id)], Path(tmp) / "real.rrd", config, SinkConfig(),
                                   progress=False, target_config=TARGETS)
            results.append({"scene": scene_id, "planner": planner_id, "steps": stats.steps,
                            "rrd_bytes": stats.size_bytes, "rrd_bytes_per_step": stats.size_bytes / stats.steps})
    return results


# What each part of a heatmap planner's recording takes: entity paths under /<planner>/, an entry
# ending in "/" stands for everything under it
RECORDING_PARTS = {
    "composite raster": ("bev/raster",),
    "raster channels": ("bev/channels/",),
    "pred/heatmap (values on the loss region)": ("pred/heatmap",),
    "bev/heatmap (RGBA overlay)": ("bev/heatmap",),
    "ground truth's parts": ("gt/heatmap", "gt/positive", "gt/negative", "gt/loss_weight"),
    "bev/heatmap_band": ("bev/heatmap_band",),
    "gt/difference": ("gt/difference",),
}


def measure_recording_parts(path: Path, planner: str, steps: int, parts: dict = RECORDING_PARTS) -> dict:
    """KB a step of each part of the recording at `path` (its size less the size `rerun rrd filter
    --drop-entity` leaves without that part's entities; the other chunks are kept as they are), and
    of its blueprint (the recording's own layout sent alone)."""
    import subprocess
    import sys

    import rerun.chunk as rrc

    from heatviz.blueprint import blueprint, read_layout
    from heatviz.recording import RecordingSpec

    rerun_cli = Path(sys.executable).with_name("rerun")
    entities = {str(chunk.entity_path) for chunk in rrc.RrdReader(path).stream()}
    size, sizes = path.stat().st_size, {}
    with tempfile.TemporaryDirectory() as tmp:
        for name, paths in parts.items():
            full = [f"/{planner}/{p}" for p in paths]
            dropped = sorted(e for e in entities if any(e == p or (p.endswith("/") and e.startswith(p)) for p in full))
            out = Path(tmp) / "without.rrd"
            subprocess.run([str(rerun_cli), "rrd", "filter", *[a for e in dropped for a in ("--drop-entity", e)],
                            str(path), "-o", str(out)], check=True, capture_output=True)
            sizes[name] = (size - out.stat().st_size) / steps / 1000
    rec, stream = RecordingSpec("blueprint-size", "blueprint size").open()
    stream.read(flush=True)
    rec.send_blueprint(blueprint(read_layout(path).layout))
    blueprint_bytes = len(stream.read(flush=True) or b"")
    return {"recording": str(path), "steps": steps, "kb_per_step": sizes, "blueprint_bytes": blueprint_bytes}
