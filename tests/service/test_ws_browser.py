"""Flow control with the dashboard's own client, a real headless Chromium: the browser answers the
server's pings by itself (the dashboard's code has no part in it), so poses keep coming at the capped
rate. Were the pongs not answered, the page would get one batch and then nothing."""
from __future__ import annotations

import shutil
from pathlib import Path

import pytest

from test_ws_live import ROBOTS, Publisher, live_server, live_server_with  # noqa: F401  (fixtures)

pytestmark = pytest.mark.browser
CHROMIUM = "/usr/bin/chromium"


def test_chromium_answers_the_pings_and_streams_at_the_capped_rate(live_server):
    if not Path(CHROMIUM).exists() and not shutil.which("chromium"):
        pytest.skip("Debian chromium is not installed (make test installs it)")
    from playwright.sync_api import sync_playwright

    app, port = live_server
    cap = app.state.settings.ws_rate_hz
    with Publisher(app.state.runtime.bus), sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, args=["--no-sandbox", "--disable-gpu"])
        try:
            page = browser.new_page()
            page.goto(f"http://127.0.0.1:{port}/api/health")        # same origin as the socket
            got = page.evaluate("""(url) => new Promise((resolve, reject) => {
                const seen = [];
                const ws = new WebSocket(url);
                ws.onmessage = (ev) => { const m = JSON.parse(ev.data);
                                         if (m.type === 'pose') seen.push([Date.now() / 1000, m.robot, m.stamp]); };
                ws.onerror = () => reject(new Error('websocket error'));
                ws.onopen = () => { const opened = Date.now() / 1000;
                                    setTimeout(() => { ws.close(); resolve({opened, closed: Date.now() / 1000, seen}); }, 2000); };
            })""", f"ws://127.0.0.1:{port}/api/ws")
        finally:
            browser.close()
    span, got = got["closed"] - got["opened"], got["seen"]
    assert span > 1.5 and got, "no pose reached the browser"
    for robot in ROBOTS:
        n = sum(1 for _, r, _ in got if r == robot)
        assert 0.6 * cap * span <= n <= cap * span + 2, (robot, n, span)
    ages = sorted(t - stamp for t, _, stamp in got)
    assert ages[len(ages) // 2] < 0.2, ages[len(ages) // 2]
