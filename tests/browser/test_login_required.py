"""A restaurant that requires a login even to look (`require_login_for_reads`): the dashboard asks
for one, says so when the token is wrong, and shows the map once logged in."""
from __future__ import annotations

import pytest

from dashboard_helpers import answer_login_dialog, count_check_answers, hold_first_check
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


def test_a_late_refusal_from_before_a_new_login_does_not_log_the_page_out_again(browser, closed_service):
    # On a site that needs a login to read, the editor's background check of the draft is refused
    # once the session has ended. A check sent under the old session whose refusal arrives after
    # the editor has logged in again is about that old session: before, it opened the login once
    # more and hid "Log out", and the next Save was blocked behind the dialog.
    import time

    ctx = browser.new_context(viewport={"width": 1280, "height": 800})
    page = ctx.new_page()
    count_check_answers(page)
    try:
        page.goto(closed_service.base + "/")
        page.wait_for_selector("#login-dialog[open]", timeout=20000)
        answer_login_dialog(page, "ed", closed_service.tokens["ed"], timeout_ms=20000)
        page.click("#edit-toggle")
        page.wait_for_selector("#edit-tools:not([hidden])")
        held = hold_first_check(page)
        # Edit 1: its check is held back (sent under the session that is about to end).
        page.click("#map .table .table-top")
        page.keyboard.press("Delete")
        deadline = time.monotonic() + 20
        while not held:
            assert time.monotonic() < deadline, "the editor never checked the draft"
            page.wait_for_timeout(50)
        # The session ends (logged out elsewhere); edit 2's check is refused and the page asks for a login.
        assert page.request.post(closed_service.base + "/api/auth/logout").ok
        page.click("#undo")
        page.wait_for_selector("#login-dialog[open]", timeout=20000)
        stale = held[0].fetch()  # the held check reaches the service now: refused, old session
        assert stale.status == 401
        page.fill("#login-dialog input[name=name]", "ed")
        page.fill("#login-dialog input[name=token]", closed_service.tokens["ed"])
        page.click("#login-dialog button[value=login]")
        page.wait_for_selector("#logout-button:not([hidden])", timeout=20000)
        answered = page.evaluate("() => window.__validated")
        held[0].fulfill(response=stale)  # … and its refusal arrives after the new login
        page.wait_for_function("n => window.__validated > n", arg=answered, timeout=20000)
        page.evaluate("() => new Promise(r => requestAnimationFrame(() => requestAnimationFrame(r)))")
        assert not page.is_visible("#login-dialog"), "a stale refusal reopened the login"
        assert page.is_visible("#logout-button")
        assert "ed" in page.text_content("#who")
    finally:
        ctx.close()
