"""The viewer page in headless Chromium through a relay: it draws frames of an
attached job, says "job disconnected" when the job is killed, and draws the
frames of a restarted job without a reload (the same page, the same socket)."""

from __future__ import annotations

import pytest

pytest.importorskip("aiohttp", reason="pip install aiohttp to run the relay")
sync_api = pytest.importorskip("playwright.sync_api", reason="pip install playwright (the Python package)")

from test_browser import CHROMIUM, FLAGS, frames  # noqa: E402  (skips when there is no chromium)
from test_relay import Job, RelayProcess  # noqa: E402


def test_the_page_through_a_relay_survives_a_job_restart(tmp_path):
    relay = RelayProcess(tmp_path / "secret")
    args = ("--demo", "ct-phantom", "--demo-size", 32, "--size", "160x160")
    job = Job(relay, *args)
    try:
        with sync_api.sync_playwright() as p:
            browser = p.chromium.launch(executable_path=CHROMIUM, args=FLAGS)
            page = browser.new_page(viewport={"width": 1000, "height": 700})
            errors = []
            page.on("pageerror", lambda e: errors.append(str(e)))
            page.goto(f"http://127.0.0.1:{relay.port}/?token={relay.token}")
            page.wait_for_function("(+document.getElementById('view').dataset.frames || 0) >= 1", timeout=30000)
            assert page.inner_text("#volume-name").startswith("ct-phantom")
            job.kill()
            page.wait_for_function("document.getElementById('connection').textContent.includes('job disconnected')",
                                   timeout=30000)
            before = frames(page)
            nav = page.evaluate("performance.getEntriesByType('navigation').length")
            job = Job(relay, *args)
            page.wait_for_function(f"(+document.getElementById('view').dataset.frames || 0) > {before}",
                                   timeout=30000)
            assert page.inner_text("#connection") == "connected"
            assert page.evaluate("performance.getEntriesByType('navigation').length") == nav, "no reload"
            browser.close()
        assert not errors, errors
    finally:
        job.kill()
        relay.stop()
