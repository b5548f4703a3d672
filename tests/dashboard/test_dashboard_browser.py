"""End to end in real headless Chromium (Playwright): the live page against a paced twin trap,
and the dataset viewer. Screenshots are kept (see the artifacts_dir fixture)."""

from __future__ import annotations

import re

import numpy as np

from ekstretch.dashboard.hub import LiveHub
from ekstretch.dashboard.pacing import pace_instrument
from ekstretch.dashboard.server import DashboardServer
from ekstretch.dashboard.viewer import DatasetViewer


def _image_seq(page) -> int:
    return int(page.get_attribute("#roi", "data-image-seq"))


def test_live_page_watches_and_steers_a_twin_trap(trap_rig, page, artifacts_dir):
    rig = trap_rig(hold_s=120.0, gain=1.1)  # ended by the Stop button
    pace_instrument(rig.instrument, speed=2.0)
    hub = LiveHub("trap bead190 (test)")
    server = DashboardServer(hub, port=0).start()  # its own process, as in the commands
    try:
        rig.start(hub)
        page.goto(server.url)
        # the image updates
        page.wait_for_function("Number(document.querySelector('#roi').dataset.imageSeq) > 0",
                               timeout=30_000)
        first = _image_seq(page)
        page.wait_for_function(
            f"Number(document.querySelector('#roi').dataset.imageSeq) > {first + 2}",
            timeout=10_000)
        assert page.locator("#conn").inner_text() == "live"
        # wait until the bead is held, then change the gain from the page
        page.wait_for_function("document.querySelector('#state').dataset.state === 'hold'",
                               timeout=40_000)
        page.wait_for_timeout(600)  # some traces to show
        page.screenshot(path=str(artifacts_dir / "live-hold.png"), full_page=True)
        page.fill("#gain", "1000")
        page.click("#set-gain")
        page.wait_for_function("document.querySelector('#msg').textContent.includes('outside')")
        page.fill("#gain", "2.5")
        page.click("#set-gain")
        page.wait_for_function("document.querySelector('#msg').textContent.includes('applied')")
        page.wait_for_function(
            "document.querySelector('#stat-gain').textContent.startsWith('2.500')")
        # pause and resume
        page.click("#pause")
        page.wait_for_function("document.querySelector('#state').textContent.includes('paused')")
        assert page.locator("#pause").inner_text() == "Resume"
        page.wait_for_timeout(400)
        page.click("#pause")
        page.wait_for_function(
            "!document.querySelector('#state').textContent.includes('paused')")
        page.wait_for_timeout(800)
        page.screenshot(path=str(artifacts_dir / "live-after-gain.png"), full_page=True)
        # stop: the run ends cleanly, outputs at 0 V
        page.click("#stop")
        res = rig.join(15)
        page.wait_for_function(
            "document.querySelector('#state').textContent === 'finished: stopped by user'",
            timeout=10_000)
        page.screenshot(path=str(artifacts_dir / "live-stopped.png"), full_page=True)
        assert page.locator("#stop").is_disabled()
        assert page.js_errors == []
    finally:
        server.close()
    assert res.stop_reason == "stopped by user"
    assert rig.instrument.output.v == (0.0, 0.0)
    ctl = [(d["action"], d["accepted"]) for d in rig.controls()]
    assert ctl == [("gain", False), ("gain", True), ("pause", True), ("resume", True),
                   ("stop", True)]
    t_change = next(d["t_s"] for d in rig.controls() if d["accepted"])
    # the records show the new gain at work: (V1 − V2)/2 = 2.5·x after the change
    rec = rig.records()
    after = (rec["state"].astype(str) == "hold") & (rec["t_s"] > t_change)
    x = rec["x_um"][after].astype(float)
    v1, v2 = rec["V1_V"][after], rec["V2_V"][after]
    ok = np.isfinite(x) & (np.abs(x) > 0.05) & (v2 > 0) & (v1 > 0)
    assert ok.sum() > 10
    assert np.allclose((v1 - v2)[ok] / 2 / x[ok], 2.5)
    assert (rec["state"].astype(str) == "paused").sum() > 3
    assert [a["action"] for a in hub.actions] == ["gain", "pause", "resume"]


def test_view_page_browses_a_recorded_dataset(dataset, page, artifacts_dir):
    viewer = DatasetViewer(dataset)
    server = DashboardServer(viewer=viewer, port=0).start()
    try:
        page.goto(server.url)
        rows = page.locator("#view-molecules tbody tr")
        rows.first.wait_for()
        assert rows.count() == 2
        page.wait_for_function("document.querySelector('#frame').dataset.k === '0'")
        assert page.locator("#flags").inner_text().strip() == "no flags"
        rows.nth(1).click()
        page.wait_for_function("document.querySelector('#view-heading').textContent"
                               ".startsWith('molecule 2')")
        assert page.locator("#flags").inner_text().strip() == "perturbed"
        page.locator("#slider").fill("7")
        page.wait_for_function("document.querySelector('#frame').dataset.k === '7'")
        info = page.locator("#frame-info").inner_text()
        assert re.match(r"frame 8 / 12 — t = 20\.35 s, extension 12\.5 µm", info), info
        page.screenshot(path=str(artifacts_dir / "view-molecule.png"), full_page=True)
        page.click("#play")
        page.wait_for_function("document.querySelector('#frame').dataset.k !== '7'")
        page.click("#play")
        assert page.js_errors == []
    finally:
        server.close()
        viewer.close()


def test_page_loads_no_external_resources(dataset, page):
    """No CDN: every request the page makes goes to the dashboard itself."""
    viewer = DatasetViewer(dataset)
    server = DashboardServer(viewer=viewer, port=0).start()
    seen: list[str] = []
    page.on("request", lambda req: seen.append(req.url))
    try:
        page.goto(server.url)
        page.locator("#view-molecules tbody tr").first.wait_for()
        page.wait_for_function("document.querySelector('#frame').dataset.k === '0'")
    finally:
        server.close()
        viewer.close()
    origin = f"http://127.0.0.1:{server.port}/"
    assert seen and all(u.startswith(origin) for u in seen), seen
