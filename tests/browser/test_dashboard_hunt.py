"""The dashboard problems a UI tester found (unsaved drafts, merges, stale views, wording), each
checked in a real headless Chromium against the real service.

Each test reads the current map over REST first, so the order of the tests does not matter.
"""
from __future__ import annotations

import pytest

from dashboard_helpers import drag, element_centre, login, open_dashboard, wait_for_settled_view, wall_bounds, world_to_client

pytestmark = pytest.mark.browser


def active_map(service) -> dict:
    return service.get("/api/map")


def start_editing(page, service, who="ed"):
    open_dashboard(page, service)
    login(page, who, service.tokens[who])
    page.click("#edit-toggle")
    page.wait_for_selector("#edit-tools:not([hidden])")
    wait_for_settled_view(page)


def select_table(page, number):
    page.click(f"#map .table[data-number='{number}'] .table-top")
    form = page.locator(f"#selection-form form[data-table='{number}']")
    form.wait_for()
    return form


def banner_title(page) -> str:
    return page.text_content("#banner-title") or ""


def test_reloading_with_an_unsaved_draft_asks_first(page, service):
    # A tester applied a change and reloaded: no prompt, and the draft was gone.
    t = active_map(service)["tables"][0]
    start_editing(page, service)
    form = select_table(page, t["number"])
    form.locator("input[name=radius]").fill(str(round(t["radius"] + 0.02, 2)))
    form.locator("button[type=submit]").click()
    page.wait_for_selector("#draft-status:has-text('Unsaved')")
    dialogs = []

    def on_dialog(d):
        dialogs.append(d.type)
        d.accept()   # leave anyway: the reload goes on

    page.on("dialog", on_dialog)
    page.reload()
    page.wait_for_selector("body[data-ready='1']", timeout=30000)
    assert dialogs == ["beforeunload"]


def test_no_prompt_once_the_draft_is_back_to_the_saved_map(page, service):
    t = active_map(service)["tables"][0]
    start_editing(page, service)
    form = select_table(page, t["number"])
    form.locator("input[name=radius]").fill(str(round(t["radius"] + 0.02, 2)))
    form.locator("button[type=submit]").click()
    page.wait_for_selector("#draft-status:has-text('Unsaved')")
    page.click("#undo")
    page.wait_for_selector("#draft-status:has-text('No changes')")
    dialogs = []
    page.on("dialog", lambda d: (dialogs.append(d.type), d.accept()))
    page.reload()
    page.wait_for_selector("body[data-ready='1']", timeout=30000)
    assert dialogs == []
