"""End-to-end: Debian's chromium, driven by Playwright, against a running explorer.

Needs ``apt-get install -y chromium`` and ``pip install playwright`` (never ``playwright
install``: the browser is Debian's, at /usr/bin/chromium). Skips with the reason otherwise.

The page connects, a slider typed to a new value changes the robot (env.alpha and a scene
node's scale, checked in Python), a button click starts a background job (a Jacobian) and
its result appears in the page. The same setup takes the README screenshot at an
intermediate α: set ``HERD_UPDATE_SCREENSHOT=1`` to write ``static_scenes/explorer.png``.
Timings here mean nothing: WebGL runs on SwiftShader (about 1.5 frames/s on two cores).
"""

from __future__ import annotations

import os
import shutil
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import viser

from app.explorer import Explorer, ExplorerConfig
from app.scene import SceneConfig
from app.work import DepsSettings

CHROMIUM = Path("/usr/bin/chromium")
# The flags known to give headless WebGL2 here (shared/reference/viser-and-mujoco.md §3.3);
# never --use-gl=swiftshader, which breaks WebGL. The network flags stop Chromium's own
# background connections, which this machine's closed network refuses.
CHROMIUM_ARGS = ["--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                 "--disable-background-networking", "--disable-component-update",
                 "--disable-sync", "--enable-unsafe-swiftshader"]
SCREENSHOT = Path(__file__).resolve().parent.parent / "static_scenes" / "explorer.png"

if not CHROMIUM.exists():
    pytest.skip("Debian chromium is not installed (apt-get install -y chromium)",
                allow_module_level=True)
sync_api = pytest.importorskip("playwright.sync_api",
                               reason="playwright is not installed (pip install playwright)")


@pytest.fixture(scope="module")
def explorer() -> Iterator[Explorer]:
    server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    # Decimated meshes (272k faces → about 40k): SwiftShader draws every frame on the CPU,
    # and the page's responsiveness (every Playwright action) follows its frame rate. The
    # README screenshot shows the full meshes, as the explorer sends them.
    faces = None if os.environ.get("HERD_UPDATE_SCREENSHOT") == "1" else 3000
    ex = Explorer(server, ExplorerConfig(sampler_workers=0, envs_per_worker=1,
                                         deps=DepsSettings(horizon=3),
                                         scene=SceneConfig(max_mesh_faces=faces)),
                  owns_server=True).start()
    yield ex
    ex.stop()


@pytest.fixture(scope="module")
def page(explorer: Explorer) -> Iterator:
    with sync_api.sync_playwright() as p:
        browser = p.chromium.launch(executable_path=str(CHROMIUM), headless=True,
                                    args=CHROMIUM_ARGS)
        context = browser.new_context(viewport={"width": 1000, "height": 640})
        # Everything the page needs is served by viser itself: refuse anything else.
        context.route("**/*", lambda route: route.continue_()
                      if route.request.url.startswith("http://127.0.0.1") or
                      route.request.url.startswith("ws://127.0.0.1") or
                      route.request.url.startswith("data:") or
                      route.request.url.startswith("blob:") else route.abort())
        pg = context.new_page()
        pg.set_default_timeout(60_000)
        try:
            yield pg
        finally:
            context.close()
            browser.close()


def _slider_box(page, label: str):
    # viser puts a number box next to every slider (shared/reference §4).
    return page.locator(f"xpath=//label[normalize-space()='{label}']"
                        "/ancestor::div[contains(@class,'Flex-root')][1]"
                        "//input[not(@type='hidden')]").first


def test_page_connects_slider_changes_robot_and_job_runs(explorer: Explorer, page,
                                                         tmp_path: Path) -> None:
    ex = explorer
    page.goto(f"http://127.0.0.1:{ex.server.get_port()}/")
    # Poll on a timer: the default polls every animation frame, which SwiftShader
    # delivers about once a second.
    page.wait_for_function("() => document.body && document.body.innerText.includes("
                           "'overall progress') && !document.body.innerText.includes("
                           "'Connecting')", polling=250)
    _wait(lambda: len(ex.server.get_clients()) >= 1, "the page never counted as a client")

    # A slider typed to a new value changes the robot.
    gripper = ex.env.model.geom("gripper0_r_finger").id
    node = ex.scene.node(gripper)
    before = np.array(node.handle.batched_scales[node.index])
    # focus + keyboard, not click/fill: those wait for the element to be "stable" over two
    # animation frames, which costs seconds each at SwiftShader's frame rate.
    box = _slider_box(page, "overall progress")
    box.focus()
    page.keyboard.press("Control+A")
    page.keyboard.type("0.45")
    page.keyboard.press("Enter")
    sync_api.expect(box).to_have_value("0.45", timeout=60_000)
    # The value travels page -> websocket -> callback -> simulation thread.
    _wait(lambda: ex.settle() or np.allclose(ex.env.alpha, 0.45), "α never reached 0.45")
    after = np.array(node.handle.batched_scales[node.index])
    assert np.all(after > before) and np.allclose(after, 0.45, atol=0.05)  # gripper grows

    # The README screenshot: the robot half-way (α = 0.45·1), control panel open.
    page.wait_for_timeout(4000)  # SwiftShader needs a few frames
    for close in page.locator("button.mantine-Notification-closeButton").all():
        close.click(force=True)  # the "software WebGL" notice
    shot = tmp_path / "explorer.png"
    page.screenshot(path=str(shot))
    if os.environ.get("HERD_UPDATE_SCREENSHOT") == "1":
        _save_small_png(shot, SCREENSHOT)

    # A button click starts a background job and its result shows in the page.
    # A forced click lands even while SwiftShader is still busy with frames, and may then be
    # lost by the page: click the tab again until its panel shows.
    jacobian = page.get_by_role("button", name="Estimate Jacobian")
    for _ in range(6):
        page.get_by_role("tab", name="DEPS").click(force=True)
        try:
            jacobian.wait_for(state="visible", timeout=20_000)
            break
        except sync_api.TimeoutError:
            continue
    # The click itself can be lost the same way (seen in CI): click again until the server
    # has the job (running, or already done).
    def job_taken() -> bool:
        return ex.jobs.busy is not None or "angle to the straight line" in ex.deps_md.content
    for _ in range(5):
        jacobian.click(force=True)
        deadline = time.perf_counter() + 15.0
        while not job_taken() and time.perf_counter() < deadline:
            time.sleep(0.1)
        if job_taken():
            break
    assert job_taken(), f"the Jacobian never ran or ended; DEPS panel: {ex.deps_md.content!r}"
    page.wait_for_function("() => document.body.innerText.includes("
                           "'angle to the straight line')", polling=250, timeout=120_000)
    assert ex.wait_for_jobs()
    assert ex.job_bar.value == 100.0
    bars = page.locator("[data-bar]")
    assert bars.count() >= ex.space.dim  # J (and the step chart) drawn in the DOM
    assert ex.viewer.running


def _wait(cond, message: str, timeout: float = 90.0) -> None:
    deadline = time.perf_counter() + timeout
    while not cond():
        assert time.perf_counter() < deadline, message
        time.sleep(0.1)


def _save_small_png(src: Path, dst: Path) -> None:
    """Quantised PNG: a README picture, not a 1 MB lossless capture."""
    from PIL import Image

    dst.parent.mkdir(parents=True, exist_ok=True)
    with Image.open(src) as im:
        im.convert("RGB").quantize(colors=128, method=Image.Quantize.MEDIANCUT).save(
            dst, optimize=True)
    if dst.stat().st_size > 400_000:  # keep the repository light
        shutil.copyfile(src, dst)
