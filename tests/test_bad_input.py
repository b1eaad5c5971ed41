"""The bad-input table (docs/bad-input.md): each bad input, given to the command a user would
type, is one line on stderr naming the problem and what is valid, exit status 2 (usage) or 1
(data: a file or checkpoint that cannot be used), and no output left behind. Rows already
covered elsewhere are named in the table; these are the rest."""

from __future__ import annotations

import dataclasses
import errno
import os
import resource
import shutil
import signal
import subprocess
import sys
import tempfile
from pathlib import Path

import pytest
import torch
from real_data import real_data
from test_checkpoint import CHANNELS, make_info

from heatviz import cli
from planner_core.bev.raster import RasterConfig, channel_names
from planner_core.models import registry
from planner_core.models.zoo import build_network, default_model_config
from planner_core.training.checkpoint import save_checkpoint

HEATVIZ = Path(sys.executable).parent / "heatviz"
LYFT = "lyft/single_scene.zarr"
SENSOR = "av2/sensor/adcf7d18-0510-35b0-a2fa-b4cea13a6d76"
SCENARIO = "av2/forecasting/0a1e6f0a-1817-4a98-b02e-db8c9327d151"
NO_OUTPUT = ["--no-save", "--viewer", "none", "--no-progress"]


def run(argv: list[str], capsys) -> tuple[int, list[str]]:
    """`heatviz <argv>` in this process: its exit status and its stderr lines."""
    try:
        code = cli.main(argv)
    except SystemExit as exit_:  # argparse
        code = exit_.code
    return code, capsys.readouterr().err.strip().splitlines()


def assert_one_line(code: int, err: list[str], expected_code: int, excerpt: str) -> None:
    assert code == expected_code, err
    assert len(err) == 1 and excerpt in err[0], err


@pytest.fixture()
def empty_cwd(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    return tmp_path


# --- scene ids, sources, models, flags --------------------------------------------------------

USAGE_ROWS = {
    "lyft prefix without a path": (["replay", "lyft:", *NO_OUTPUT], "names no path; expected lyft:<path to .zarr>"),
    "av2 prefix without a path": (["replay", "av2:", *NO_OUTPUT], "names no path; expected av2:<folder>"),
    "lyft scene index out of range": (["replay", "lyft:{lyft}#3", *NO_OUTPUT],
                                      "scene index 3 is out of range: {lyft} has 1 scene(s), valid indices 0..0"),
    "lyft scene index not a number": (["replay", "lyft:{lyft}#one", *NO_OUTPUT], "scene index 'one' is not a whole"),
    "lyft store missing": (["replay", "lyft:{tmp}/missing.zarr#0", *NO_OUTPUT], "missing.zarr does not exist"),
    "av2 folder missing": (["replay", "av2:{tmp}/missing", *NO_OUTPUT], "missing does not exist"),
    "source with unknown prefix": (["list", "--source", "nope:x"], "unknown source prefix 'nope'; valid prefixes"),
    "source that is no real log": (["list", "--source", "follow-0001"],
                                   "is not a real log; expected lyft:<path to .zarr> or av2:<folder>"),
    "unknown suite (list)": (["list", "--suite", "paper-51"], "unknown suite 'paper-51'; valid suites: paper-50"),
    "unknown suite (eval)": (["eval", "--models", "log", "--suite", "paper-51", "--out", "{tmp}/ev"],
                             "unknown suite 'paper-51'; valid suites: paper-50"),
    "unknown scene (eval)": (["eval", "--models", "log", "--scenes", "bogus-0001", "--workers", "1", "--out",
                              "{tmp}/ev", "--no-progress"], "bad scene id 'bogus-0001': unknown family 'bogus'"),
    "planner named twice": (["replay", "follow-0001", "--compare", "log", "log", *NO_OUTPUT],
                            "--models names a planner twice: log log"),
    "unknown planner (explore)": (["explore", "follow-0001", "--models", "M9", "--port", "{port}"],
                                  "unknown planner 'M9'; valid planners: log, expert, M0"),
    "model named twice (eval)": (["eval", "--models", "log", "log", "--out", "{tmp}/ev"],
                                 "models must be distinct, got log, log"),
    "channels not a mode": (["replay", "follow-0001", "--channels", "some", *NO_OUTPUT],
                            "argument --channels: invalid choice: 'some' (choose from"),
    "targets not a configuration": (["replay", "follow-0001", "--targets", "M4", *NO_OUTPUT],
                                    "argument --targets: invalid choice: 'M4'"),
    "web port 0": (["replay", "follow-0001", "--viewer", "web", "--web-port", "0", "--no-save"],
                   "argument --web-port: expected a port number 1-65535, got 0"),
    "web port above 65535 (view)": (["view", "x.rrd", "--viewer", "web", "--web-port", "70000"],
                                    "argument --web-port: expected a port number 1-65535, got 70000"),
    "explore port not a number": (["explore", "follow-0001", "--port", "http"],
                                  "argument --port: expected a port number 1-65535, got 'http'"),
    "inspect step below 0": (["inspect", "follow-0001", "--step", "-1", "--out", "{tmp}/f.png"],
                             "step -1 is outside scene follow-0001 (181 log steps, each needing a 2 s future): "
                             "valid steps are 0..160"),
    "train width 0": (["train", "M2d", "--width", "0"], "width must be an integer >= 1, got 0"),
    "train epochs -1": (["train", "M2d", "--epochs", "-1"], "epochs must be an integer >= 0, got -1"),
    "train epochs 0 from scratch": (["train", "M2d", "--epochs", "0"],
                                    "epochs 0 trains nothing from scratch: give init_from (--init-from WEIGHTS)"),
    "train from missing weights": (["train", "M3", "--init-from", "missing.safetensors", "--epochs", "0"],
                                   "missing.safetensors"),
    "train weights path without .safetensors": (["train", "M3", "--out", "{tmp}/M3"],
                                                "--out {tmp}/M3: the weights file must end in .safetensors (its "
                                                "sidecar .json is written beside it), e.g. M3.safetensors"),
    "train batch size 0": (["train", "M2d", "--batch-size", "0"], "batch_size must be an integer >= 1, got 0"),
    "train learning rate negative": (["train", "M2d", "--lr=-1e-4"], "lr must be a positive number, got -0.0001"),
    "train learning rate nan": (["train", "M2d", "--lr", "nan"], "lr must be a positive number, got nan"),
    "train seeds of the evaluation suites": (["train", "M2d", "--first-seed", "5"],
                                             "scene seeds 5-534 leave the training seeds 1000-9999"),
    "train max steps 0": (["train", "M2d", "--max-steps", "0"], "max_steps must be a positive integer or None"),
    "train width not a number": (["train", "M2d", "--width", "wide"], "argument --width: invalid int value: 'wide'"),
    "eval workers 0": (["eval", "--models", "log", "--workers", "0", "--out", "{tmp}/ev"], "workers must be >= 1, got 0"),
    "eval steps 0": (["eval", "--models", "log", "--steps", "0", "--out", "{tmp}/ev"],
                     "steps must be a positive number, got 0"),
    "eval steps beyond the log": (["eval", "--models", "log", "--scenes", "follow-0001", "--steps", "1000",
                                   "--workers", "1", "--no-ood", "--out", "{tmp}/ev", "--no-progress"],
                                  "steps must be in 1..151 for scene follow-0001"),
    "agent threshold above 1": (["replay", "lyft:{lyft}#0", "--agent-threshold", "1.5", *NO_OUTPUT],
                                "argument --agent-threshold: expected a label probability threshold in [-1, 1] "
                                "(-1 keeps every agent), got '1.5'"),
    "agent threshold not a number (inspect)": (["inspect", "follow-0001", "--frame", "10", "--out", "{tmp}/f.png",
                                                "--agent-threshold", "half"],
                                               "argument --agent-threshold: expected a label probability threshold "
                                               "in [-1, 1] (-1 keeps every agent), got 'half'"),
    "agent threshold nan (explore)": (["explore", "follow-0001", "--agent-threshold", "nan", "--port", "{port}"],
                                      "argument --agent-threshold: expected a label probability threshold in [-1, 1]"),
    "planner under an unknown ego model": (["replay", "follow-0001", "--models", "M3:warp", *NO_OUTPUT],
                                           "--models M3:warp: give PLANNER:EGO_MODEL with an ego model of tracker, "
                                           "tracker-heading, waypoint, ideal"),
    "planner:ego model pair outside replay and explore": (["inspect", "follow-0001", "--models", "M3:tracker-heading",
                                                           "--frame", "20", "--out", "{tmp}/f.png"],
                                                          "--models M3:tracker-heading: a PLANNER:EGO_MODEL or "
                                                          "PLANNER:NAME=VALUE pair is for replay and explore; here give "
                                                          "the planner and --ego-model"),
    "planner under tracker limits the tracker refuses": (["replay", "follow-0001", "--models", "M3:lookahead_s=0",
                                                          *NO_OUTPUT],
                                                         "--models M3:lookahead_s=0: tracker limit lookahead_s must be "
                                                         "positive and finite, got 0.0"),
    "planner under an unknown tracker limit": (["replay", "follow-0001", "--models", "M3:lookahead=1", *NO_OUTPUT],
                                               "--models M3:lookahead=1: expected NAME=VALUE with NAME one of "
                                               "lookahead_s, min_lookahead_m, anticipation_s,"),
    "agent threshold below -1 (eval)": (["eval", "--models", "log", "--agent-threshold=-2", "--out", "{tmp}/ev"],
                                        "argument --agent-threshold: expected a label probability threshold in "
                                        "[-1, 1] (-1 keeps every agent), got '-2'"),
}


@pytest.mark.parametrize("row", list(USAGE_ROWS))
def test_usage_errors_are_one_line_exit_2_and_leave_nothing(row, empty_cwd, capsys):
    import socket

    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    argv, excerpt = USAGE_ROWS[row]
    values = {"lyft": str(real_data(LYFT)) if "{lyft}" in " ".join(argv) else "", "tmp": str(empty_cwd),
              "port": str(port)}
    code, err = run([a.format(**values) for a in argv], capsys)
    assert_one_line(code, err, 2, excerpt.format(**values))
    assert list(empty_cwd.iterdir()) == []


WRONG_TYPE_ROWS = {
    "lyft path is a JSON file": ("lyft:{data}/lyft/meta.json", "meta.json: expected an L5Kit zarr store"),
    "av2 path is a file": (f"av2:{{data}}/{SENSOR}/annotations.feather",
                           "annotations.feather: expected a folder holding an Argoverse 2 sensor log"),
    "av2 folder of neither layout": ("av2:{data}/lyft", "lyft: expected an Argoverse 2 sensor log"),
}


@pytest.mark.parametrize("row", list(WRONG_TYPE_ROWS))
def test_a_path_of_the_wrong_type_is_a_data_error(row, empty_cwd, capsys):
    scene_id, excerpt = WRONG_TYPE_ROWS[row]
    data = real_data(LYFT).parents[1]
    code, err = run(["replay", scene_id.format(data=data), *NO_OUTPUT], capsys)
    assert_one_line(code, err, 1, excerpt)


# --- every real-data file: truncated, bit-flipped, of the wrong type ---------------------------

REAL_FILES = [(LYFT, name) for name in (".zattrs", ".zgroup", "agents/.zarray", "agents/0", "agents/1",
                                        "frames/.zarray", "frames/0", "scenes/.zarray", "scenes/0",
                                        "traffic_light_faces/.zarray", "traffic_light_faces/0")] + [
    (SENSOR, "annotations.feather"), (SENSOR, "city_SE3_egovehicle.feather"),
    (SENSOR, "map/log_map_archive_adcf7d18-0510-35b0-a2fa-b4cea13a6d76____PIT_city_57819.json"),
    (SCENARIO, "scenario_0a1e6f0a-1817-4a98-b02e-db8c9327d151.parquet"),
    (SCENARIO, "log_map_archive_0a1e6f0a-1817-4a98-b02e-db8c9327d151.json"),
]
DAMAGES = ("truncated", "bit-flipped", "wrong type")


def damaged(data: bytes, how: str, name: str) -> bytes:
    """truncated: the first half; bit-flipped: every bit of the first 16 bytes inverted (where
    each format keeps its magic number and header; flips deeper in the data are the fuzzer's,
    test_fuzz.py); wrong type: a file of another format in its place (JSON where binary belongs,
    binary where JSON belongs)."""
    if how == "truncated":
        return data[: len(data) // 2]
    if how == "bit-flipped":
        return bytes(b ^ 0xFF for b in data[:16]) + data[16:]
    is_json = name.endswith(".json") or Path(name).name.startswith(".z")
    return b"PAR1\x00\x01\x02\x03 not JSON \xff\xfe" * 8 if is_json else b'{"this is": "JSON, not a table or chunk"}'


@pytest.mark.parametrize("how", DAMAGES)
@pytest.mark.parametrize("log, name", REAL_FILES, ids=[name for _, name in REAL_FILES])
def test_each_real_data_file_damaged_is_a_one_line_data_error_naming_it(log, name, how, tmp_path, capsys):
    source = real_data(log)
    copy = tmp_path / source.name
    shutil.copytree(source, copy)
    target = copy / name
    target.chmod(0o644)
    target.write_bytes(damaged(source.joinpath(name).read_bytes(), how, name))
    scene_id = f"lyft:{copy}#0" if log == LYFT else f"av2:{copy}"
    code, err = run(["replay", scene_id, "--planner", "log", *NO_OUTPUT], capsys)
    assert code == 1 and len(err) == 1, err
    assert err[0].startswith("heatviz replay: error: ") and ("expected" in err[0] or "cannot read" in err[0]), err
    named = [str(target), str(target.parent)] if log == LYFT else [str(target)]
    assert any(n in err[0] for n in named), err


# --- checkpoints ------------------------------------------------------------------------------


def _network(channels: tuple[str, ...] = CHANNELS):
    torch.manual_seed(0)
    return build_network(default_model_config("M2d", len(channels), width=4))


def checkpoint_case(folder: Path, case: str) -> None:
    """Write planner_core/weights-like files for M2d into `folder`, damaged as `case` says."""
    if case == "of another model":
        torch.manual_seed(0)
        m0 = build_network(default_model_config("M0", len(CHANNELS), width=4))
        weights = save_checkpoint(folder / "M0.safetensors", m0, make_info("M0", m0))
        weights.rename(folder / "M2d.safetensors")
        (folder / "M0.json").rename(folder / "M2d.json")
        return
    if case == "with other raster channels":
        raster = RasterConfig(history_steps=2)
        channels = channel_names(raster)
        network = _network(channels)
        info = dataclasses.replace(make_info("M2d", _network()), architecture=network.config, raster_channels=channels,
                                   raster_config=raster)
        save_checkpoint(folder / "M2d.safetensors", network, info)
        return
    network = _network()
    weights = save_checkpoint(folder / "M2d.safetensors", network, make_info("M2d", network))
    sidecar = folder / "M2d.json"
    if case == "weights missing":
        weights.unlink()
    elif case == "sidecar missing":
        sidecar.unlink()
    elif case == "weights truncated":
        weights.write_bytes(weights.read_bytes()[:1000])
    elif case == "weights bit-flipped":
        data = bytearray(weights.read_bytes())
        data[len(data) // 2] ^= 0x01
        weights.write_bytes(bytes(data))
    elif case == "sidecar truncated":
        sidecar.write_text(sidecar.read_text()[:300])
    elif case == "sidecar edited":
        sidecar.write_text(sidecar.read_text().replace('"model_kind": "heatmap"', '"model_kind": "heatmaps"'))
    elif case == "sidecar of the wrong type":
        sidecar.write_bytes(weights.read_bytes()[:4096])


CHECKPOINT_ROWS = {
    "weights missing": "M2d.safetensors: not found; train it with `heatviz train M2d`",
    "sidecar missing": "M2d.json: sidecar not found",
    "weights truncated": "M2d.safetensors: weights file is 1000 bytes, the sidecar says",
    "weights bit-flipped": "weights do not match the sidecar's SHA-256 (tampered or corrupted)",
    "sidecar truncated": "M2d.json: sidecar is not valid JSON (truncated or edited?)",
    "sidecar edited": "sidecar does not match the schema: sidecar.model_kind: 'heatmaps' is not one of",
    "sidecar of the wrong type": "M2d.json: sidecar is not valid JSON",
    "of another model": "holds model M0, not M2d",
    "with other raster channels": "trained on 14 raster channels [agents_t0, agents_t-1, agents_t-2, ego_t0",
}


@pytest.mark.parametrize("case", list(CHECKPOINT_ROWS))
def test_a_bad_checkpoint_is_a_one_line_data_error_before_any_step(case, tmp_path, monkeypatch, capsys):
    weights = tmp_path / "weights"
    weights.mkdir()
    checkpoint_case(weights, case)
    monkeypatch.setattr(registry, "WEIGHTS_DIR", weights)
    work = tmp_path / "work"
    work.mkdir()
    monkeypatch.chdir(work)
    code, err = run(["replay", "follow-0001", "--planner", "M2d", "--save", str(work / "r.rrd"), "--viewer", "none",
                     "--no-progress"], capsys)
    assert_one_line(code, err, 1, CHECKPOINT_ROWS[case])
    assert list(work.iterdir()) == []


def test_a_bad_checkpoint_stops_eval_with_exit_1(tmp_path, monkeypatch, capsys):
    weights = tmp_path / "weights"
    weights.mkdir()
    checkpoint_case(weights, "weights bit-flipped")
    monkeypatch.setattr(registry, "WEIGHTS_DIR", weights)
    code, err = run(["eval", "--models", "M2d", "--scenes", "follow-0001", "--workers", "1", "--out",
                     str(tmp_path / "ev"), "--no-progress"], capsys)
    assert_one_line(code, err, 1, "SHA-256")
    assert not (tmp_path / "ev").exists()


# --- the recordings folder --------------------------------------------------------------------


def test_a_recordings_folder_that_cannot_be_created(empty_cwd, capsys):
    (empty_cwd / "recordings").write_text("a file where the folder would go")
    code, err = run(["replay", "follow-0001", "--planner", "log", "--steps", "3", "--viewer", "none"], capsys)
    assert_one_line(code, err, 2, "cannot create")
    assert "pass --save PATH or --no-save" in err[0]


def test_a_full_recordings_folder_is_refused_before_replaying(empty_cwd, monkeypatch, capsys):
    """As a full disk answers the probe's write (ENOSPC); see also the real file-size limit below."""

    class FullDisk:
        def __init__(self, *args, **kwargs):
            pass

        def __enter__(self):
            return self

        def __exit__(self, *exc):
            return False

        def write(self, data):
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(tempfile, "NamedTemporaryFile", FullDisk)
    code, err = run(["replay", "follow-0001", "--planner", "log", "--steps", "3", "--viewer", "none",
                     "--save", str(empty_cwd / "r.rrd")], capsys)
    assert_one_line(code, err, 2, f"folder '{empty_cwd}' is full (No space left on device); pass --save PATH")
    assert list(empty_cwd.iterdir()) == []


def _file_size_limit(limit: int):
    def apply():
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # a write past the limit fails (EFBIG), as on a full disk
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))

    return apply


def test_a_disk_that_fills_during_the_replay_is_one_line_and_leaves_no_file(tmp_path):
    """A real process whose writes stop at 200 kB, as a disk that fills up part-way through."""
    out = tmp_path / "r.rrd"
    proc = subprocess.run([str(HEATVIZ), "replay", "follow-0001", "--planner", "log", "--steps", "20",
                           "--save", str(out), "--viewer", "none", "--no-progress"], cwd=tmp_path,
                          preexec_fn=_file_size_limit(200_000), capture_output=True, text=True, timeout=300,
                          check=False)
    err = proc.stderr.strip().splitlines()
    assert proc.returncode == 1 and len(err) == 1, proc.stderr
    assert err[0].startswith(f"heatviz replay: error: cannot write the recording {out}: File too large; nothing was saved")
    assert list(tmp_path.iterdir()) == []  # neither the recording nor its .partial


def test_a_file_size_limit_of_zero_is_refused_before_replaying(tmp_path):
    proc = subprocess.run([str(HEATVIZ), "replay", "follow-0001", "--planner", "log", "--steps", "3",
                           "--save", str(tmp_path / "r.rrd"), "--viewer", "none"], cwd=tmp_path,
                          preexec_fn=_file_size_limit(0), capture_output=True, text=True, timeout=300, check=False)
    err = proc.stderr.strip().splitlines()
    assert proc.returncode == 2 and len(err) == 1 and "is not writable (File too large)" in err[0], proc.stderr
    assert list(tmp_path.iterdir()) == []
