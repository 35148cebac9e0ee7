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


def save_and_wait(page) -> str:
    page.evaluate("() => { document.querySelector('#banner-title').textContent = ''; }")
    page.click("#save")
    page.wait_for_function("() => /Saved as version|Not saved|not a number|radius|number/.test(document.querySelector('#banner-title').textContent)",
                           timeout=30000)
    return banner_title(page)


def test_a_typed_value_not_applied_is_saved_not_dropped(page, service):
    # A tester typed a radius and pressed Save without Apply: "Saved", yet the server kept the old
    # radius while the form went on showing the typed one.
    m = active_map(service)
    t = m["tables"][1]
    new_r = round(t["radius"] - 0.03, 2)
    start_editing(page, service)
    form = select_table(page, t["number"])
    form.locator("input[name=radius]").fill(str(new_r))
    assert page.is_enabled("#save"), "a typed value is an edit that can be saved"
    assert save_and_wait(page).startswith("Saved"), page.text_content("#banner")
    saved = next(x for x in active_map(service)["tables"] if x["number"] == t["number"])
    assert saved["radius"] == pytest.approx(new_r)
    shown = float(page.locator(f"#selection-form form[data-table='{t['number']}'] input[name=radius]").input_value())
    assert shown == pytest.approx(saved["radius"])


def test_picking_another_table_applies_the_typed_value_or_stays(page, service):
    m = active_map(service)
    t, other = m["tables"][2], m["tables"][3]
    start_editing(page, service)
    form = select_table(page, t["number"])
    form.locator("input[name=sign_height]").fill(str(round(t["sign_height"] + 0.07, 2)))
    select_table(page, other["number"])
    draft = page.evaluate(f"() => window.tableside.state.draft.table({t['number']})")
    assert draft["sign_height"] == pytest.approx(t["sign_height"] + 0.07), "the typed value went into the draft"
    # A value that cannot be applied keeps the form (and its message) instead of vanishing.
    form = page.locator(f"#selection-form form[data-table='{other['number']}']")
    form.locator("input[name=x]").fill("")
    page.click(f"#map .table[data-number='{t['number']}'] .table-top")
    page.wait_for_function("() => /not a number/.test(document.querySelector('#banner-title').textContent)")
    assert page.locator(f"#selection-form form[data-table='{other['number']}']").count() == 1
    assert page.evaluate("() => window.tableside.state.selected.id") == other["number"]
    # Save refuses too, and nothing is stored.
    before = active_map(service)["version"]
    page.click("#save")
    page.wait_for_function("() => /not a number/.test(document.querySelector('#banner-title').textContent)")
    assert active_map(service)["version"] == before
