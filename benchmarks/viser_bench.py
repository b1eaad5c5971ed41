"""The viser explorer: time per slider step while scrubbing a recorded scene, and memory served."""

from __future__ import annotations

import shutil
import socket
import statistics
import time

import numpy as np

from heatviz.viser_app import ExploreApp, ServeConfig, record_runs
from planner_core import simulation as sim
from planner_core.bev.targets import target_config
from planner_core.models.registry import build_planner
from planner_core.world.scene import Scene


def _rss_bytes() -> int:
    with open("/proc/self/status") as status:
        for line in status:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) * 1024
    return 0


def _free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def _scrub_ms(app: ExploreApp, repeats: int) -> list[float]:
    """Milliseconds per slider move, stepping through every recorded step `repeats` times."""
    times = []
    for _ in range(repeats):
        for index in (*range(1, app.recording.num_steps), 0):
            started = time.perf_counter()
            app.gui.step.value = app.recording.steps[index]  # the slider's value is the log step; its callback redraws it
            times.append(1e3 * (time.perf_counter() - started))
    return times


def _headless_browser(url: str):
    """A headless Chromium showing `url` (Debian's chromium and chromedriver), or None."""
    if shutil.which("chromium") is None or shutil.which("chromedriver") is None:
        return None
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service
    from selenium.webdriver.common.by import By

    options = webdriver.ChromeOptions()
    options.binary_location = shutil.which("chromium")
    for flag in ("--headless=new", "--no-sandbox", "--disable-dev-shm-usage", "--window-size=1000,750",
                 "--use-angle=swiftshader", "--enable-unsafe-swiftshader"):
        options.add_argument(flag)
    browser = webdriver.Chrome(service=Service(shutil.which("chromedriver")), options=options)
    browser.get(url)
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline and not browser.find_elements(By.TAG_NAME, "canvas"):
        time.sleep(0.2)
    return browser


def measure_viser(scene: Scene, planner_id: str, repeats: int, num_steps: int | None = None,
                  with_browser: bool = True) -> dict:
    """Median time per slider step of a served recording (no client, then a headless browser
    connected when one is installed) and the process memory the served scene adds."""
    planner = build_planner(planner_id)
    rss_before = _rss_bytes()
    recording = record_runs(scene, [planner], sim.SimConfig(num_steps=num_steps), target_config("M2d"))
    steps = recording.num_steps
    records = recording.runs[0].records
    record_bytes = sum(r.raster.data.nbytes + r.plan.heatmap.nbytes + sum(
        getattr(r.target, name).nbytes for name in ("heatmap", "positive", "negative", "road_mask", "loss_weight",
                                                    "patch_mask")) for r in records)
    with ExploreApp(recording, [planner], ServeConfig(port=_free_port())) as app:
        _scrub_ms(app, 1)  # warm-up
        alone = _scrub_ms(app, repeats)
        rss_served = _rss_bytes()
        browser = _headless_browser(app.url) if with_browser else None
        try:
            watched = _scrub_ms(app, repeats) if browser is not None else []
        finally:
            if browser is not None:
                browser.quit()
    result = {
        "scene": scene.id,
        "planner": planner_id,
        "steps": steps,
        "repeats": repeats,
        "step_ms_median": statistics.median(alone),
        "step_ms_p90": float(np.percentile(alone, 90)),
        "step_ms_max": max(alone),
        "rss_added_bytes": rss_served - rss_before,
        "records_array_bytes": record_bytes,
    }
    if watched:
        result.update(browser_step_ms_median=statistics.median(watched),
                      browser_step_ms_p90=float(np.percentile(watched, 90)), browser_step_ms_max=max(watched))
    return result
