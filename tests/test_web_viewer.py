"""Rerun's web viewer, served by `heatviz view --viewer web` on 127.0.0.1, opened in Debian's
headless Chromium: each panel of a compare recording of a failing replay shows its data (the BEV
panels the planners' rasters, pixel for pixel up to the viewer's zoom, with the heatmap on its
goal region; the heatmap planner's ground-truth tab its target heatmap; the world something
coloured; the metrics as one plot per unit, with the failure's red marker). The screenshot is
kept under tests/artifacts/."""

from __future__ import annotations

import re
import shutil
import socket
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from heatviz.blueprint import METRIC_GROUPS
from heatviz.replay import record_to_file
from heatviz.rerun_sink import HEATMAP_OPACITY, shown_heatmap
from planner_core.bev.targets import target_config
from planner_core.models.registry import build_planner
from planner_core.simulation.config import SimConfig
from planner_core.sources import load_scene

ARTIFACTS = Path(__file__).resolve().parent / "artifacts"
HEATVIZ = shutil.which("heatviz", path=str(Path(sys.executable).parent)) or "heatviz"


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def chromium_driver(width: int = 1600, height: int = 1000):
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    chromium, driver = shutil.which("chromium") or "/usr/bin/chromium", shutil.which("chromedriver")
    assert Path(chromium).exists() and driver, "install Debian's chromium and chromium-driver (.ci/run does)"
    options = webdriver.ChromeOptions()
    options.binary_location = chromium
    for arg in ("--headless=new", "--no-sandbox", "--disable-dev-shm-usage", f"--window-size={width},{height}",
                "--use-angle=swiftshader", "--enable-unsafe-swiftshader", "--ignore-gpu-blocklist"):
        options.add_argument(arg)
    return webdriver.Chrome(options=options, service=Service(driver))


def screenshot(browser, path: Path) -> np.ndarray | None:
    """The page as RGB (also written to `path`), or None while the renderer is too busy to answer."""
    import cv2
    from selenium.common.exceptions import TimeoutException

    try:  # the software rasterizer can keep the renderer busy past the driver's 10 s
        png = browser.get_screenshot_as_png()
    except TimeoutException:
        return None
    path.write_bytes(png)
    return cv2.cvtColor(cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)


def viridis(values: np.ndarray) -> np.ndarray:
    from matplotlib import colormaps

    return np.round(colormaps["viridis"](np.clip(values, 0.0, 1.0))[..., :3] * 255).astype(np.uint8)


@dataclass(frozen=True)
class ExpectedPanels:
    """What the last frame's image panels should show, rendered here from the closed loops
    themselves (not read back from the recording, which a logging bug would spoil alike)."""

    bev: dict[str, np.ndarray]  # planner -> (H, W, 3) uint8: its raster composite, a heatmap over it
    ground_truth: dict[str, np.ndarray]  # heatmap planner -> the target heatmap inside its loss region, viridis


def expected_panels(scene, planner_ids, config: SimConfig, step: int) -> ExpectedPanels:
    """The panels at log step `step` (where the time cursor stands)."""
    from planner_core import simulation as sim
    from planner_core.bev.raster import Rasterizer

    bev, ground_truth = {}, {}
    for planner_id in planner_ids:
        (last,) = [r for r in sim.run(scene, build_planner(planner_id), Rasterizer(scene), config, target_config("M2d"))
                   if r.t == step]
        image = last.raster.composite().astype(np.float64)
        if last.plan.heatmap is not None:  # viridis on the goal region over the raster, opacity the squared value
            overlay, _ = shown_heatmap(last.plan, last.raster, last.plan.heatmap)
            alpha = overlay[..., 3:].astype(np.float64) / 255 * HEATMAP_OPACITY
            image = image * (1.0 - alpha) + overlay[..., :3] * alpha
            row0, col0, row1, col1 = last.target.patch  # logged on the loss region, its box drawn on the edge
            ground_truth[planner_id] = viridis(last.target.heatmap[row0 + 1:row1 - 1, col0 + 1:col1 - 1])
        bev[planner_id] = np.round(image).astype(np.uint8)
    return ExpectedPanels(bev, ground_truth)


def match(region: np.ndarray, template: np.ndarray, scale: float) -> float:
    """The best normalised correlation of `template`, scaled by `scale`, anywhere in `region`."""
    import cv2

    size = round(template.shape[1] * scale), round(template.shape[0] * scale)
    if size[0] > region.shape[1] or size[1] > region.shape[0]:
        return 0.0
    scores = cv2.matchTemplate(region, cv2.resize(template, size, interpolation=cv2.INTER_NEAREST),
                               cv2.TM_CCOEFF_NORMED)
    return float(np.nan_to_num(scores).max())


def display_scale(region: np.ndarray, template: np.ndarray) -> float:
    """The zoom at which the viewer draws `template` in `region` (coarse, then fine)."""
    coarse = max(np.arange(1.0, 4.0, 0.1), key=lambda s: match(region, template, s))
    return float(max(np.arange(coarse - 0.1, coarse + 0.1, 0.01), key=lambda s: match(region, template, s)))


def saturated_pixels(region: np.ndarray) -> int:
    """Coloured pixels: the viewer's own chrome, and a 'No data' panel, are greys."""
    import cv2

    hsv = cv2.cvtColor(np.ascontiguousarray(region), cv2.COLOR_RGB2HSV)
    return int(((hsv[..., 1] > 100) & (hsv[..., 2] > 60)).sum())


def red_marker_pixels(region: np.ndarray) -> int:
    """Pixels of the failure marker's red (heatviz.rerun_sink.FAILURE_MARKER, 230, 30, 30)."""
    r, g, b = (region[..., i].astype(int) for i in range(3))
    return int(((r > 180) & (g < 80) & (b < 80)).sum())


def plot_panes(region: np.ndarray, rows: int = 3, columns: int = 2) -> int:
    """Cells of the metrics grid (rows x columns over `region`) that show coloured lines and the
    failure's red marker."""
    height, width = region.shape[:2]
    cells = [region[r * height // rows:(r + 1) * height // rows, c * width // columns:(c + 1) * width // columns]
             for r in range(rows) for c in range(columns)]
    return sum(saturated_pixels(cell) >= 100 and red_marker_pixels(cell) >= 5 for cell in cells)


def panel_problems(image: np.ndarray, expected: ExpectedPanels, planner_ids) -> list[str]:
    """What the screenshot fails to show, one line per panel; empty when every panel shows its data.

    The blueprint (heatviz.blueprint.blueprint) lays the page out in equal columns, one per
    planner and the last for the 3D world (top 2/5) over the metrics (3/5); a planner's column
    holds its BEV over its kind's tabs over its events (rows 3:3:2); the time panel, expanded
    since the replay failed, sits below."""
    height, width = image.shape[:2]
    columns = len(planner_ids) + 1

    def column(i: int, top: float, bottom: float) -> np.ndarray:
        return image[int(top * height):int(bottom * height), i * width // columns:(i + 1) * width // columns]

    bev_thresholds = {"M0": 0.9, "M2d": 0.7}  # M2d's BEV carries labelled goals and a colour bar over the heatmap
    scale = display_scale(column(planner_ids.index("M0"), 0.0, 0.45), expected.bev["M0"])
    problems = []
    for i, planner_id in enumerate(planner_ids):
        score = match(column(i, 0.0, 0.45), expected.bev[planner_id], scale)
        if score < bev_thresholds[planner_id]:
            problems.append(f"{planner_id} BEV: correlation {score:.2f} with its raster < {bev_thresholds[planner_id]}")
        if planner_id in expected.ground_truth:
            score = match(column(i, 0.25, 0.75), expected.ground_truth[planner_id], scale)
            if score < 0.7:
                problems.append(f"{planner_id} ground truth: correlation {score:.2f} with its target heatmap < 0.7")
    for name, top, bottom in (("world", 0.05, 0.3), ("metrics", 0.35, 0.8)):
        coloured = saturated_pixels(column(columns - 1, top, bottom))
        if coloured < 200:
            problems.append(f"{name}: {coloured} coloured pixels, an empty panel")
    red = red_marker_pixels(column(columns - 1, 0.35, 0.8))
    if red < 10:
        problems.append(f"metrics: {red} red pixels, no failure marker")
    plots = plot_panes(column(columns - 1, 0.35, 0.82))
    if plots < sum(g.main for g in METRIC_GROUPS):
        problems.append(f"metrics: {plots} plots with data, not one per unit")
    return problems


FAILING_SCENE = "slowlead-0001"  # M0 does not get past the slow leader in 40 steps (fails at step 49)


def test_web_viewer_shows_a_failing_compare_recording_in_its_panels_in_headless_chromium(tmp_path, sessions):
    scene, planner_ids, config = load_scene(FAILING_SCENE), ["M2d", "M0"], SimConfig(num_steps=40)
    recording = tmp_path / "compare.rrd"
    stats = record_to_file(scene, [build_planner(p) for p in planner_ids], recording, config, progress=False,
                           target_config=target_config("M2d"))
    assert not stats.verdicts["M0"].passed, "the scene no longer fails: pick another failing one"
    last_step = config.start_step + config.num_steps - 1
    expected = expected_panels(scene, planner_ids, config, last_step)  # the viewer opens at the end
    port = free_port()
    server = sessions.popen([HEATVIZ, "view", str(recording), "--viewer", "web", "--web-port", str(port)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    browser = None
    ARTIFACTS.mkdir(exist_ok=True)
    shot = ARTIFACTS / "web_viewer_compare.png"
    try:
        line = server.stdout.readline()
        url = re.search(r"(http://127\.0\.0\.1:\d+/\S+)", line)
        assert url, line + server.stderr.read() if server.poll() is not None else line
        browser = chromium_driver()
        browser.get(url.group(1))
        assert browser.execute_script("return document.querySelectorAll('canvas').length") >= 1
        # the viewer opens at the end of the timeline; wait until it has drawn every panel, then check
        deadline, problems = time.monotonic() + 420, ["no screenshot"]  # only stops a hang: a slow VM takes minutes
        while problems and time.monotonic() < deadline:
            time.sleep(5)
            image = screenshot(browser, shot)
            if image is not None:
                problems = panel_problems(image, expected, planner_ids)
        assert not problems, f"the viewer does not show the recording (see {shot}): " + "; ".join(problems)
    finally:
        if browser is not None:
            browser.quit()
        server.send_signal(2)  # Ctrl-C: the viewer stops and nothing is left listening
        server.wait(timeout=30)
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", port))  # free again


@pytest.mark.parametrize("bad", ["--web-port=0", "--web-port=70000"])
def test_view_rejects_out_of_range_ports(tmp_path, bad):
    proc = subprocess.run([HEATVIZ, "view", str(tmp_path / "x.rrd"), "--viewer", "web", bad], capture_output=True,
                          text=True)
    assert proc.returncode == 2 and "1-65535" in proc.stderr, proc.stderr
