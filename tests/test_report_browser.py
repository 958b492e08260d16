"""The report as a reader sees it: ``index.html`` opened in a real headless browser (Debian's
chromium, driven by Playwright through its executable path; no browser download). Every image,
video and 3-D replay loads, the replay draws the robot, and nothing logs an error."""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from hil.config import load_params
from hil.robot.execute import execute_run
from hil.robot.object_path import ObjectPath, offset_after_pickup
from hil.robot.sources import replay_source
from hil.task import ORIGINAL_LOCATION, Task
from tests.test_report import execution_only

# Root cannot use chromium's sandbox; swiftshader gives WebGL without a GPU.
CHROMIUM_ARGS = ["--no-sandbox", "--use-angle=swiftshader", "--enable-unsafe-swiftshader"]


def chromium() -> str:
    """The chromium executable (``$HIL_CHROMIUM`` or on PATH); the test is skipped without one."""
    exe = os.environ.get("HIL_CHROMIUM") or shutil.which("chromium") or shutil.which("chromium-browser")
    if not exe:
        pytest.skip("no chromium on PATH (.ci/run installs Debian's)")
    return exe


def open_report(page_path: Path, screenshot: Path | None = None) -> dict[str, Any]:
    """Open ``page_path`` in headless chromium; returns what loaded and what went wrong:
    ``errors`` (console errors, page errors, failed requests, in the page and its frames),
    ``images`` / ``videos`` / ``replays`` as ``(src, loaded)`` and, per replay, how many distinct
    colours it drew (a blank WebGL canvas has one)."""
    from playwright.sync_api import sync_playwright

    errors: list[str] = []
    with sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=chromium(), headless=True, args=CHROMIUM_ARGS)
        try:
            page = browser.new_page(viewport={"width": 1200, "height": 900})
            page.on(
                "console",
                lambda m: errors.append(f"console {m.type}: {m.text}") if m.type == "error" else None,
            )
            page.on("pageerror", lambda e: errors.append(f"page error: {e}"))
            page.on("requestfailed", lambda r: errors.append(f"request failed: {r.url} {r.failure}"))
            page.goto(page_path.resolve().as_uri(), wait_until="load")
            images = page.eval_on_selector_all(
                "img", "els => els.map(e => [e.getAttribute('src'), e.complete && e.naturalWidth > 0])"
            )
            videos = []
            for video in page.query_selector_all("video"):
                video.scroll_into_view_if_needed()
                loaded = video.evaluate(
                    """v => new Promise(done => {
                        if (v.readyState >= 2) return done(true);
                        v.addEventListener('loadeddata', () => done(true));
                        v.addEventListener('error', () => done(false));
                        v.load();
                        setTimeout(() => done(v.readyState >= 2), 15000);
                    })"""
                )
                size = video.evaluate("v => [v.videoWidth, v.videoHeight, v.duration]")
                videos.append((video.get_attribute("src"), bool(loaded), size))
            replays = []
            for frame_el in page.query_selector_all("iframe"):
                frame_el.scroll_into_view_if_needed()
                frame = frame_el.content_frame()
                assert frame is not None
                frame.wait_for_load_state("load")
                frame.wait_for_selector("canvas", timeout=30000)
                page.wait_for_timeout(1500)  # a few animation frames drawn
                shot = frame_el.screenshot()
                replays.append((frame_el.get_attribute("src"), True, _colours(shot)))
            if screenshot is not None:
                page.screenshot(path=str(screenshot), full_page=False)
        finally:
            browser.close()
    return {"errors": errors, "images": images, "videos": videos, "replays": replays}


def _colours(png: bytes) -> int:
    import io

    import matplotlib.image as mpimg

    pixels = mpimg.imread(io.BytesIO(png), format="png")[..., :3].reshape(-1, 3)
    return len(np.unique(np.round(pixels, 2), axis=0))


@pytest.mark.slow
def test_every_image_video_and_replay_of_the_report_loads_in_chromium(tmp_path: Path) -> None:
    from hil.report import write_report
    from hil.robot.execute import table3_cell

    chromium()
    params = load_params(None, ["runtime.workers=1", "execute.key_frames=1"])
    task = Task(location=ORIGINAL_LOCATION)
    replay = replay_source(params.execute, task, "sim:1")

    def too_low(pickup: np.ndarray, seed: int) -> ObjectPath:
        """The demonstrated path aimed 3 cm under the grid: the tile never seats (a failed trial)."""
        return offset_after_pickup(replay(pickup, seed), np.array([0.0, 0.0, -0.03]))

    evals = tmp_path / "eval"
    table: dict[str, Any] = {"D1": {}}
    for where, make in (("original", replay), ("new", too_low)):
        src = {"kind": "replay", "demo": "sim:1"}
        s = execute_run(
            params.execute, params.trajectory, task, make, evals / "D1" / where, trials=2, source=src
        )
        table["D1"][where] = table3_cell("D1", where, s, src)
    assert table["D1"]["original"]["success_rate"] == 1.0 and table["D1"]["new"]["success_rate"] == 0.0
    metrics = tmp_path / "execution.json"
    metrics.write_text(json.dumps({"table3": table}, default=str))
    page = write_report(tmp_path / "report", execution_only(tmp_path, metrics, evals))

    seen = open_report(page)
    assert seen["errors"] == []
    assert seen["images"] and all(ok for _, ok in seen["images"]), seen["images"]
    # A successful trial of the first task and the failed trial with a key frame, on video.
    assert len(seen["videos"]) == 2 and all(ok for _, ok, _ in seen["videos"]), seen["videos"]
    assert all(w > 0 and h > 0 and d > 1.0 for _, _, (w, h, d) in seen["videos"]), seen["videos"]
    # One 3-D replay per task, each drawing the scene (the robot, the grid: many colours, not blank).
    assert len(seen["replays"]) == 2, seen["replays"]
    assert all(colours > 50 for _, _, colours in seen["replays"]), seen["replays"]
