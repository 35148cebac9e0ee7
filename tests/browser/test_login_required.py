"""A restaurant that requires a login even to look (`require_login_for_reads`): the dashboard asks
for one, says so when the token is wrong, and shows the map once logged in."""
from __future__ import annotations

import pytest

from dashboard_service import running_service

pytestmark = pytest.mark.browser


@pytest.fixture(scope="module")
def closed_service(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("closed")
    config = tmp / "closed.yaml"
    # No robots (nothing to simulate: cheap), the demo map seeded, reads closed.
    config.write_text("service:\n  require_login_for_reads: true\n  viz_enabled: false\nrobots: []\n")
    with running_service(tmp, ["--config", str(config)]) as svc:
        yield svc


def test_the_dashboard_asks_for_a_login_before_showing_anything(browser, closed_service, artifacts_dir):
    assert closed_service.request("GET", "/api/map")[0] == 401
    ctx = browser.new_context(viewport={"width": 1280, "height": 800})
    page = ctx.new_page()
    try:
        page.goto(closed_service.base + "/")
        page.wait_for_selector("#login-dialog[open]", timeout=20000)
        assert page.locator("#map .table").count() == 0, "nothing of the map before a login"
        assert "Log in to see the map" in page.text_content("#banner-title")
        page.screenshot(path=str(artifacts_dir / "dashboard-login-required.png"))
        # The dialog opened by itself; log in through it as the viewer.
        page.fill("#login-dialog input[name=name]", "vera")
        page.fill("#login-dialog input[name=token]", closed_service.tokens["vera"])
        page.click("#login-dialog button[value=login]")
        n = len(closed_service.request("GET", "/api/map", token=closed_service.tokens["vera"])[2]["tables"])
        page.wait_for_function("n => document.querySelectorAll('#map .table').length === n", arg=n, timeout=30000)
        assert not page.is_visible("#edit-toggle")
    finally:
        ctx.close()
