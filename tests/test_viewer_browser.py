"""End to end in a real browser: Debian chromium driven by Playwright against ``gvio serve``'s app.

Opens the page, waits until it has connected, starts the replay with the GUI, cuts GNSS and
checks the badge says VIO-only, moves a threshold slider and checks the API reports the new
value, downloads a TUM export through the GUI and checks it, and saves screenshots (path
printed; ``GVIO_TEST_ARTIFACTS`` chooses the directory).
"""

from __future__ import annotations

import os
import tempfile
import time
from pathlib import Path

import httpx
import numpy as np
import pytest
from conftest import serving

CHROMIUM = Path("/usr/bin/chromium")
FLAGS = [
    "--headless=new",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
]

pytestmark = [
    pytest.mark.browser,
    pytest.mark.skipif(
        not CHROMIUM.exists(), reason="needs Debian chromium at /usr/bin/chromium (apt-get install chromium)"
    ),
]


def launch_chromium(playwright, **options):
    """Debian's headless chromium with a fresh profile and a 1600x1000 page (``options`` added)."""
    return playwright.chromium.launch_persistent_context(
        tempfile.mkdtemp(prefix="gvio-chromium-"),
        executable_path=str(CHROMIUM),
        headless=True,
        args=FLAGS,
        viewport={"width": 1600, "height": 1000},
        **options,
    )


@pytest.fixture(scope="module")
def served(tmp_path_factory):
    from gvio.app.sim.simulate import simulate
    from gvio.app.viewer.server import ViewerApp

    d = tmp_path_factory.mktemp("viewer_browser")
    simulate("tiny", 1, d / "clean.mcap", images=False, with_faults=False, progress=False)
    viewer = ViewerApp(d / "clean.mcap", speed=2.0)
    with serving(viewer) as base:
        yield viewer, base


def _artifacts() -> Path:
    d = Path(os.environ.get("GVIO_TEST_ARTIFACTS", Path(tempfile.gettempdir()) / "gvio-test-artifacts"))
    d.mkdir(parents=True, exist_ok=True)
    return d


def _badge_mode(page) -> str | None:
    return page.evaluate(
        "() => { const b = document.querySelector('#gvio-mode-badge'); return b ? b.dataset.mode : null }"
    )


def _wait(pred, timeout: float, what: str) -> None:
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        if pred():
            return
        time.sleep(0.1)
    raise AssertionError(f"timed out after {timeout:.0f} s waiting for {what}")


def test_viewer_end_to_end(served):
    from playwright.sync_api import sync_playwright

    _, base = served
    api = httpx.Client(base_url=base, timeout=30)
    art = _artifacts()
    with sync_playwright() as p:
        ctx = launch_chromium(p, accept_downloads=True)
        try:
            page = ctx.new_page()
            page.goto(base + "/")
            page.wait_for_function(
                "() => document.body && document.body.innerText.length > 0 && "
                "!document.body.innerText.includes('Connecting...')",
                timeout=30000,
                polling=100,
            )
            page.wait_for_selector("#gvio-mode-badge", timeout=30000)
            assert page.title() == "gvio viewer"
            assert _badge_mode(page) == "INITIALIZING"

            # start the replay with the GUI's Play button
            page.get_by_role("button", name="Play", exact=True).click()
            _wait(lambda: api.get("/api/status").json()["playing"], 10, "the replay to play")
            _wait(lambda: _badge_mode(page) == "FUSED", 60, "the badge to show Fused")

            # cut GNSS from the GUI: the badge must switch to VIO-only
            page.get_by_role("button", name="Cut GNSS now").click()
            _wait(lambda: api.get("/api/outages").json()["gnss_cut"], 10, "the cut to reach the API")
            _wait(lambda: _badge_mode(page) == "VIO_ONLY", 30, "the badge to show VIO-only")
            assert page.locator("#gvio-mode-label").inner_text().strip() == "VIO-only"
            page.get_by_role("button", name="Pause", exact=True).click()
            _wait(lambda: not api.get("/api/status").json()["playing"], 10, "the replay to pause")
            page.screenshot(path=str(art / "viewer_vio_only.png"))
            # restore and play on: the badge returns to Fused
            page.get_by_role("button", name="Restore GNSS").click()
            _wait(lambda: not api.get("/api/outages").json()["gnss_cut"], 10, "GNSS to be restored")
            page.get_by_role("button", name="Play", exact=True).click()
            _wait(lambda: _badge_mode(page) == "FUSED", 60, "the badge to return to Fused")
            assert not api.get("/api/status").json()["finished"]

            # move the sigma_RMS slider with the keyboard: the API must report the new value
            before = api.get("/api/params").json()["params"]["sigma_rms_threshold_m"]
            slider_id = page.get_by_text("sigma_RMS (m)", exact=True).first.get_attribute("for")
            thumb = page.locator(f"[id='{slider_id}'] [role=slider]")
            thumb.focus()
            for _ in range(5):
                thumb.press("ArrowRight")
            _wait(
                lambda: api.get("/api/params").json()["params"]["sigma_rms_threshold_m"] > before + 0.25,
                10,
                "the slider change to reach the API",
            )
            after = api.get("/api/params").json()["params"]["sigma_rms_threshold_m"]
            assert after == pytest.approx(before + 0.5, abs=1e-6)
            assert float(thumb.get_attribute("aria-valuenow")) == pytest.approx(after)

            # download the TUM export of the global trajectory through the GUI (paused, so it matches the API)
            api.post("/api/playback", json={"action": "pause"})
            time.sleep(0.3)
            with page.expect_download(timeout=30000) as dl:
                page.get_by_role("button", name="Download").click()
            path = art / dl.value.suggested_filename
            dl.value.save_as(path)
            assert path.name == "clean_global.txt"
            text = path.read_text()
            rows = np.loadtxt(text.splitlines(), ndmin=2)
            assert rows.shape[1] == 8 and len(rows) == api.get("/api/status").json()["figures"]["global_poses"]
            assert np.all(np.diff(rows[:, 0]) > 0)
            assert np.allclose(np.linalg.norm(rows[:, 4:], axis=1), 1.0, atol=1e-6)
            assert text == api.get("/api/trajectories/global", params={"format": "tum"}).text

            shot = art / "viewer_e2e.png"
            page.screenshot(path=str(shot))
            print(f"screenshots: {shot} {art / 'viewer_vio_only.png'}")
        finally:
            ctx.close()
    assert api.get("/api/status").status_code == 200  # the server outlives the browser
