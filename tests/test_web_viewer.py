"""Rerun's web viewer, served by `heatviz view --viewer web` on 127.0.0.1, opened in Debian's
headless Chromium: it renders a compare recording into a canvas that is not blank. The
screenshot is kept under tests/artifacts/."""

from __future__ import annotations

import os
import re
import shutil
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from heatviz.replay import record_to_file
from planner_core.models.registry import build_planner
from planner_core.sim import SimConfig
from planner_core.sources import load_scene
from planner_core.targets import target_config

ARTIFACTS = Path(__file__).resolve().parent / "artifacts"
HEATVIZ = shutil.which("heatviz", path=str(Path(sys.executable).parent)) or "heatviz"


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def chromium_driver(width: int = 1280, height: int = 720):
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


def screenshot_when_drawn(browser, path: Path, timeout_s: float = 150.0) -> np.ndarray:
    """Screenshots until the page shows the viewer's panels (many distinct colours), as RGB."""
    import cv2
    from selenium.common.exceptions import TimeoutException

    deadline, image = time.monotonic() + timeout_s, None
    while time.monotonic() < deadline:
        time.sleep(5)
        try:  # the software rasterizer can keep the renderer busy past the driver's 10 s
            png = browser.get_screenshot_as_png()
        except TimeoutException:
            continue
        image = cv2.cvtColor(cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
        path.write_bytes(png)
        if len(np.unique(image.reshape(-1, 3) // 8, axis=0)) > 200:
            break
    assert image is not None, "no screenshot within the time limit"
    return image


def test_web_viewer_renders_a_compare_recording_in_headless_chromium(tmp_path, sessions):
    recording = tmp_path / "compare.rrd"
    record_to_file(load_scene("nudge-0003"), [build_planner("M2d"), build_planner("expert")], recording,
                   SimConfig(num_steps=15), progress=False, target_config=target_config("M2d"))
    port = free_port()
    server = sessions.popen([HEATVIZ, "view", str(recording), "--viewer", "web", "--web-port", str(port)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    browser = None
    try:
        line = server.stdout.readline()
        url = re.search(r"(http://127\.0\.0\.1:\d+/\S+)", line)
        assert url, line + server.stderr.read() if server.poll() is not None else line
        browser = chromium_driver()
        browser.get(url.group(1))
        assert browser.execute_script("return document.querySelectorAll('canvas').length") >= 1
        ARTIFACTS.mkdir(exist_ok=True)
        shot = ARTIFACTS / "web_viewer_compare.png"
        image = screenshot_when_drawn(browser, shot)
        colours = len(np.unique(image.reshape(-1, 3) // 8, axis=0))
        assert colours > 200, f"the viewer drew {colours} colours: blank or still loading (see {shot})"
        assert image.std() > 20
    finally:
        if browser is not None:
            browser.quit()
        server.send_signal(2)  # Ctrl-C: the viewer stops and nothing is left listening
        server.wait(timeout=30)
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", port))  # free again
    assert os.path.exists(shot)


@pytest.mark.parametrize("bad", ["--web-port=0", "--web-port=70000"])
def test_view_rejects_out_of_range_ports(tmp_path, bad):
    proc = subprocess.run([HEATVIZ, "view", str(tmp_path / "x.rrd"), "--viewer", "web", bad], capture_output=True,
                          text=True)
    assert proc.returncode == 2 and "1-65535" in proc.stderr, proc.stderr
