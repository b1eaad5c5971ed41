"""The Lyft Level 5 adapter on the real L5Kit scene in ../shared/data/lyft (docs/design.md, "Real data")."""

from __future__ import annotations

import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from planner_core import metrics as M
from planner_core import simulation as sim
from planner_core.bev.raster import MAP_CHANNELS, Rasterizer
from planner_core.models.log import LogPlanner
from planner_core.sources import SceneIdError, describe_source, load_scene
from planner_core.sources.lyft import EGO_LENGTH_M, LABEL_KINDS, LABELS, load_lyft_scene, read_traffic_light_faces
from planner_core.sources.real_log import LogReadError
from planner_core.world.scene import AgentKind, EgoState, LightState
from tests.real_data import assert_box_drawn, corrupt_copy, isolated_vehicle, real_data, rerun_executable
from tests.rrd_query import rows_of

STORE = "lyft/single_scene.zarr"


@pytest.fixture(scope="module")
def store():
    return real_data(STORE)


@pytest.fixture(scope="module")
def raw(store):
    import zarr

    group = zarr.open_group(str(store), mode="r")
    return {name: group[name][:] for name in ("scenes", "frames", "agents", "traffic_light_faces")}


@pytest.fixture(scope="module")
def scene(store):
    return load_scene(f"lyft:{store}#0")


@pytest.fixture(scope="module")
def unfiltered(store):
    return load_scene(f"lyft:{store}#0", agent_threshold=-1.0)


def test_counts_match_the_file(unfiltered, raw):
    scene = unfiltered
    assert len(raw["frames"]) == 248 and len(raw["agents"]) == 20_802  # the README's figures
    assert scene.num_steps == len(raw["frames"])
    assert int(scene.agents.valid.sum()) == len(raw["agents"])  # every agent row is one valid entry
    assert scene.agents.num_agents == len(np.unique(raw["agents"]["track_id"]))
    per_frame = np.diff(raw["frames"]["agent_index_interval"], axis=1)[:, 0]
    np.testing.assert_array_equal(scene.agents.valid.sum(1), per_frame)
    assert scene.dt == pytest.approx(0.1)
    assert scene.agent_filter.tracks_dropped == 0 and scene.agent_filter.rows_dropped == 0


def kept_rows(raw, threshold):
    """(frame, track id) of the agent rows L5Kit keeps, computed from the raw array: label
    probabilities summed over CAR (index 3) to ANIMAL (index 15) above the threshold."""
    rows = raw["agents"]
    keep = rows["label_probabilities"][:, 3:16].astype(np.float64).sum(1) > threshold
    frame = np.repeat(np.arange(len(raw["frames"])), np.diff(raw["frames"]["agent_index_interval"], axis=1)[:, 0])
    return frame[keep], rows["track_id"][keep].astype(np.int64)


@pytest.mark.parametrize("threshold", [0.5, 0.0, 0.99])
def test_agents_per_frame_are_the_rows_l5kit_keeps(store, raw, threshold):
    scene = load_scene(f"lyft:{store}#0", agent_threshold=threshold)
    frame, track = kept_rows(raw, threshold)
    np.testing.assert_array_equal(scene.agents.valid.sum(1), np.bincount(frame, minlength=248))
    t, j = np.nonzero(scene.agents.valid)  # each track valid exactly at the frames of its kept rows
    assert sorted(zip(t.tolist(), scene.agents.track_ids[j].tolist())) == sorted(zip(frame.tolist(), track.tolist()))
    f = scene.agent_filter
    assert (f.threshold, f.rows_kept, f.rows_dropped) == (threshold, len(frame), len(raw["agents"]) - len(frame))
    assert (f.tracks_kept, f.tracks_kept + f.tracks_dropped) == (len(np.unique(track)),
                                                                 len(np.unique(raw["agents"]["track_id"])))


def test_the_default_filter_drops_the_unknown_tracks_and_says_so(scene, raw):
    rows = raw["agents"]
    unknown = rows["label_probabilities"].argmax(1) == LABELS.index("PERCEPTION_LABEL_UNKNOWN")
    ids = rows["track_id"].astype(np.int64)
    dropped = np.setdiff1d(ids, scene.agents.track_ids)
    only_unknown = np.setdiff1d(ids[unknown], ids[~unknown])  # tracks none of whose rows is a known class
    np.testing.assert_array_equal(dropped, only_unknown)
    assert scene.agent_filter.tracks_dropped == len(dropped) > 1000
    assert not np.isin(scene.agents.kind, [AgentKind.UNKNOWN]).any()
    assert scene.agents.width[scene.agents.valid].max() < 5.0  # the 20 m wide UNKNOWN slabs are gone
    per_frame = scene.agents.valid.sum(1)
    note = [n for n in scene.notes if n.startswith("agents filtered as L5Kit does")]
    assert note == [f"agents filtered as L5Kit does (label probability of a known class > 0.5; --agent-threshold -1 "
                    f"keeps all): kept {scene.agents.num_agents} of {len(np.unique(ids))} tracks, "
                    f"dropped {len(dropped)}; "
                    f"kept {int(per_frame.sum())} of {len(rows)} rows, {per_frame.min()}-{per_frame.max()} "
                    f"(median {np.median(per_frame):g}) agents a frame of 52-145 (median 79)"]


def test_an_agent_threshold_outside_its_range_is_refused(store):
    for bad in (1.5, -1.01, float("nan"), True):
        with pytest.raises(ValueError, match=r"agent threshold must be a number in \[-1, 1\]"):
            load_scene(f"lyft:{store}#0", agent_threshold=bad)


def test_scene_id_defaults_to_index_0(store, scene):
    assert load_scene(f"lyft:{store}").num_steps == scene.num_steps
    assert scene.id == f"lyft:{store}#0" and scene.source == "lyft"


def test_first_ego_pose_equals_the_files(scene, raw):
    frame = raw["frames"][0]
    assert scene.ego.x[0] == pytest.approx(frame["ego_translation"][0], abs=1e-9)
    assert scene.ego.y[0] == pytest.approx(frame["ego_translation"][1], abs=1e-9)
    rotation = frame["ego_rotation"]
    assert scene.ego.yaw[0] == pytest.approx(math.atan2(rotation[1, 0], rotation[0, 0]), abs=1e-9)
    assert scene.ego.length == pytest.approx(EGO_LENGTH_M)
    # the rest of the path is smoothed, by centimetres only
    t = raw["frames"]["ego_translation"]
    assert np.hypot(scene.ego.x - t[:, 0], scene.ego.y - t[:, 1]).max() < 0.1


def test_agent_rows_land_in_their_tracks(unfiltered, raw):
    scene = unfiltered
    rows = raw["agents"]
    f = raw["frames"][100]
    a0, a1 = f["agent_index_interval"]
    for row in rows[a0:a1][:10]:
        j = int(np.flatnonzero(scene.agents.track_ids == row["track_id"])[0])
        assert scene.agents.valid[100, j]
        assert scene.agents.x[100, j] == pytest.approx(row["centroid"][0])
        assert scene.agents.length[100, j] == pytest.approx(max(row["extent"][0], 0.05), rel=1e-6)
        kind = LABEL_KINDS.get(LABELS[int(np.argmax(row["label_probabilities"]))], AgentKind.UNKNOWN)
        if row["label_probabilities"].max() == 1.0:  # a certain label decides the track's kind
            assert scene.agents.kind[j] == kind
    assert (scene.agents.kind == AgentKind.VEHICLE).sum() > 100
    assert (scene.agents.kind == AgentKind.PEDESTRIAN).any()


def test_no_semantic_map_says_so_and_leaves_map_channels_empty(scene):
    assert scene.map.is_empty and scene.route is None
    assert any("no semantic map" in note for note in scene.notes)
    assert (scene.light_states == LightState.UNKNOWN).all()
    raster = Rasterizer(scene).rasterize(20, EgoState.from_log(scene.ego, 20, 10))
    for name in MAP_CHANNELS:
        assert raster.channel(name).max() == 0, name
    assert raster.channel("agents_t0").max() == 255 and raster.channel("ego_t0").max() == 255


def test_traffic_light_faces(store, raw, scene):
    faces = read_traffic_light_faces(store, 0)
    assert faces.seen.shape == (248, len(np.unique(raw["traffic_light_faces"]["face_id"])))
    rows = raw["traffic_light_faces"]
    step = np.repeat(np.arange(248), np.diff(raw["frames"]["traffic_light_faces_index_interval"], axis=1)[:, 0])
    assert int(faces.seen.sum()) == len({(int(t), str(f)) for t, f in zip(step, rows["face_id"])})
    assert 0 < faces.active.sum() < faces.seen.sum()
    assert scene.light_states.shape == (248, len(set(faces.light_ids)))


def test_an_agents_box_lands_on_the_expected_pixels(scene):
    t, j = isolated_vehicle(scene)
    assert_box_drawn(scene, t, j)


def test_log_planner_retraces_its_log_without_at_fault_collisions(scene):
    config = sim.SimConfig(with_metrics=False)
    records = list(sim.run(scene, LogPlanner(), config=config))
    t = np.array([r.t for r in records])
    rollout = M.Rollout.from_log_agents(scene, t, [r.ego.x for r in records], [r.ego.y for r in records],
                                        [r.ego.yaw for r in records], [r.ego.speed for r in records])
    assert len(t) == 248 - 20 - 10  # start step 10, a 2 s future at the end
    assert np.hypot(rollout.x - scene.ego.x[t], rollout.y - scene.ego.y[t]).max() < 0.01
    assert not [c for c in M.collisions(rollout) if c.at_fault]


def test_map_metrics_are_unavailable_not_zero(scene):
    result = sim.run_scene(scene, LogPlanner(), sim.SimConfig(num_steps=10)).result
    assert math.isnan(result.progress_m) and math.isnan(result.progress_ratio)
    assert result.drivable_compliant is None
    assert result.passed


def test_replay_writes_a_recording_rerun_verifies(scene, tmp_path):
    from heatviz.replay import record_to_file

    out = tmp_path / "lyft.rrd"
    stats = record_to_file(scene, [LogPlanner()], out, sim.SimConfig(num_steps=3), progress=False)
    assert stats.steps == 3 and out.stat().st_size > 0
    f = scene.agent_filter
    for name, value in (("threshold", 0.5), ("tracks_kept", f.tracks_kept), ("tracks_dropped", f.tracks_dropped),
                        ("rows_kept", f.rows_kept), ("rows_dropped", f.rows_dropped)):
        assert rows_of(out, "/__properties/agent_filter", name) == [(-1, [value])], name
    notes = [text for _, (text,) in rows_of(out, "/scene/notes", "TextLog:text")]
    assert any(note.startswith("agents filtered as L5Kit does") and f"dropped {f.tracks_dropped}" in note
               for note in notes)
    proc = subprocess.run([rerun_executable(), "rrd", "verify", str(out)], capture_output=True, text=True,
                          timeout=120, check=False)
    assert proc.returncode == 0, proc.stderr


def test_list_source_names_the_scenes(store):
    lines = describe_source(f"lyft:{store}")
    assert len(lines) == 1 and lines[0].startswith(f"lyft:{store}#0") and "248 frames" in lines[0]
    assert "host-a101" in lines[0]


@pytest.mark.parametrize("relative, how", [
    ("agents/0", "truncate"), ("agents/1", "flip_head"), ("frames/0", "truncate"), ("frames/0", "flip_head"),
    ("frames/0", "delete"), ("scenes/0", "flip_head"), ("traffic_light_faces/0", "flip_middle"),
    ("traffic_light_faces/0", "delete"), ("agents/.zarray", "truncate"), ("frames/.zarray", "flip_middle"),
    (".zattrs", "flip_middle"), ("agents/0", "delete"),
])
def test_corrupt_store_is_a_one_line_error_naming_the_file(store, tmp_path, relative, how):
    copy = corrupt_copy(store, tmp_path, relative, how)
    with pytest.raises(LogReadError) as err:
        load_lyft_scene(copy, 0)
    message = str(err.value)
    assert "\n" not in message and str(copy) in message
    assert "expected" in message or "cannot read" in message
    array = relative.split("/")[0]
    assert array in message or relative in message


@pytest.mark.parametrize("suffix, needle", [
    ("#1", "scene index 1 is out of range"), ("#-1", "not a whole number"), ("#one", "not a whole number"),
])
def test_bad_scene_index_is_a_scene_id_error(store, suffix, needle):
    with pytest.raises(SceneIdError, match=needle):
        load_scene(f"lyft:{store}{suffix}")


def test_missing_or_wrong_path_is_a_one_line_error(tmp_path, store):
    with pytest.raises(SceneIdError, match="does not exist"):
        load_scene(f"lyft:{tmp_path / 'nope.zarr'}#0")
    with pytest.raises(LogReadError, match="expected an L5Kit zarr store"):
        load_scene(f"lyft:{store.parent / 'meta.json'}")
    with pytest.raises(LogReadError, match="cannot read a zarr v2 group|missing"):
        load_scene(f"lyft:{tmp_path}")


def test_cli_lists_the_stores_scenes_and_refuses_a_bad_path(store, tmp_path):
    heatviz = str(Path(sys.executable).parent / "heatviz")
    ok = subprocess.run([heatviz, "list", "--source", f"lyft:{store}"], capture_output=True, text=True, timeout=120,
                        check=False)
    assert ok.returncode == 0, ok.stderr
    assert "248 frames" in ok.stdout and "host-a101" in ok.stdout
    bad = subprocess.run([heatviz, "list", "--source", f"lyft:{tmp_path / 'missing.zarr'}"], capture_output=True,
                         text=True, timeout=120, check=False)
    assert bad.returncode != 0 and "does not exist" in bad.stderr and len(bad.stderr.strip().splitlines()) == 1
