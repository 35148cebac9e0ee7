"""The staff dashboard in a real headless Chromium against the real service (subprocess, temp SQLite).

Each test reads the current map over REST first, so the order of the tests does not matter.
"""
from __future__ import annotations

import math
import time

import pytest

from dashboard_helpers import (count_check_answers, drag, element_centre, free_spot, hold_first_check, login,
                               open_dashboard, wait_for_settled_view, world_to_client)

pytestmark = pytest.mark.browser


def active_map(service) -> dict:
    return service.get("/api/map")


# -- the page itself ------------------------------------------------------------------------------
def test_an_anonymous_visit_a_login_and_a_logout_log_no_console_error(page, service):
    """A staff member opening the browser's console sees no red: an anonymous visitor is not an
    error (the page once asked /api/auth/me, whose 401 Chromium logs as a failed resource)."""
    errors = []
    page.on("console", lambda msg: errors.append(msg.text) if msg.type == "error" else None)
    failed = []
    page.on("response", lambda r: failed.append((r.status, r.url)) if r.status >= 400 else None)
    open_dashboard(page, service)
    page.wait_for_function("() => document.querySelector('#who').textContent === 'Not logged in'")
    for tab in ("history", "map"):
        page.click(f".tabs [data-tab={tab}]")
    login(page, "ed", service.tokens["ed"])
    page.wait_for_function("() => /^ed /.test(document.querySelector('#who').textContent)")
    page.click("#logout-button")
    page.wait_for_function("() => document.querySelector('#who').textContent === 'Not logged in'")
    page.wait_for_timeout(500)  # answers still in flight would log their errors now
    assert failed == [] and errors == [], (failed, errors)
    assert page.js_errors == []


# -- the map ---------------------------------------------------------------------------------------
def test_seeded_tables_walls_and_tags_are_drawn_with_y_up(page, service, artifacts_dir):
    m = active_map(service)
    assert len(m["tables"]) >= 12, "the demo restaurant should be seeded"
    open_dashboard(page, service)
    page.wait_for_function("n => document.querySelectorAll('#map .table').length === n", arg=len(m["tables"]))
    drawn = sorted(int(n) for n in page.eval_on_selector_all("#map .table", "els => els.map(e => e.dataset.number)"))
    assert drawn == sorted(t["number"] for t in m["tables"])
    labels = sorted(int(t) for t in page.eval_on_selector_all("#map .table-label", "els => els.map(e => e.textContent)"))
    assert labels == drawn
    assert page.locator("#map .tag").count() == len(m["tags"])
    assert page.locator("#map .wall").count() == len(m["walls"])
    assert page.locator("#map .pantry").count() == (1 if m["pantry"] else 0)

    # REP 103: north (larger y) is up on the screen, east (larger x) is right.
    lo = min(m["tables"], key=lambda t: (t["y"], t["x"]))
    hi = max(m["tables"], key=lambda t: (t["y"], -t["x"]))
    _, y_lo = element_centre(page, f"#map .table[data-number='{lo['number']}'] .table-top")
    _, y_hi = element_centre(page, f"#map .table[data-number='{hi['number']}'] .table-top")
    assert y_hi < y_lo, "a table further north must be drawn higher up"
    west = min(m["tables"], key=lambda t: t["x"])
    east = max(m["tables"], key=lambda t: t["x"])
    assert element_centre(page, f"#map .table[data-number='{west['number']}'] .table-top")[0] < \
        element_centre(page, f"#map .table[data-number='{east['number']}'] .table-top")[0]
    # Each table is drawn where the view says it is (within a pixel).
    for t in m["tables"][:4]:
        cx, cy = element_centre(page, f"#map .table[data-number='{t['number']}'] .table-top")
        ex, ey = world_to_client(page, t["x"], t["y"])
        assert abs(cx - ex) < 1.5 and abs(cy - ey) < 1.5
    # Readable at arm's length: the table numbers are at least 16 px tall on a tablet-sized screen.
    h = page.eval_on_selector("#map .table-label", "e => e.getBoundingClientRect().height")
    assert h >= 16
    page.screenshot(path=str(artifacts_dir / "dashboard-map.png"))
    assert page.js_errors == []


def test_wheel_zoom_keeps_the_point_under_the_cursor_and_drag_pans(page, service):
    m = active_map(service)
    open_dashboard(page, service)
    t = m["tables"][0]
    sel = f"#map .table[data-number='{t['number']}'] .table-top"
    page.wait_for_selector(sel)
    cx, cy = element_centre(page, sel)
    scale0 = float(page.get_attribute("#map", "data-scale"))
    page.mouse.move(cx, cy)
    page.mouse.wheel(0, -400)
    page.wait_for_function("s => Number(document.querySelector('#map').dataset.scale) > s * 1.3", arg=scale0)
    cx2, cy2 = element_centre(page, sel)
    assert abs(cx2 - cx) < 2 and abs(cy2 - cy) < 2, "the table under the cursor must stay under it"
    # Dragging empty floor pans by exactly the drag.
    spot = free_spot(m)
    sx, sy = world_to_client(page, *spot)
    drag(page, (sx, sy), (sx + 120, sy + 60))
    cx3, cy3 = element_centre(page, sel)
    assert abs(cx3 - (cx2 + 120)) < 3 and abs(cy3 - (cy2 + 60)) < 3
    page.click("#fit")
    assert abs(float(page.get_attribute("#map", "data-scale")) - scale0) < 1e-3 * scale0


def test_on_a_phone_the_legend_covers_no_table(browser, service):
    # At phone width the legend wraps to several lines over the map's bottom edge; the map is
    # fitted above it (before, the bottom row of tables lay under it).
    ctx = browser.new_context(viewport={"width": 360, "height": 640}, has_touch=True, is_mobile=True)
    page = ctx.new_page()
    try:
        open_dashboard(page, service)
        page.wait_for_function("() => document.querySelectorAll('#map .table').length > 0", timeout=30000)
        wait_for_settled_view(page)
        legend = page.locator("#legend").bounding_box()
        assert legend is not None and legend["height"] > 0
        boxes = page.evaluate("""() => [...document.querySelectorAll('#map .table .table-top')].map(e => {
            const r = e.getBoundingClientRect(); return [r.left, r.top, r.right, r.bottom]; })""")
        assert boxes
        covered = [b for b in boxes if b[0] < legend["x"] + legend["width"] and b[2] > legend["x"]
                   and b[1] < legend["y"] + legend["height"] and b[3] > legend["y"]]
        assert covered == [], (legend, covered)
    finally:
        ctx.close()


def test_pinch_zooms_the_map(browser, service):
    """Two fingers moving apart zoom in about their midpoint (touch events through CDP)."""
    ctx = browser.new_context(viewport={"width": 1024, "height": 768}, has_touch=True, is_mobile=False)
    page = ctx.new_page()
    try:
        open_dashboard(page, service)
        box = page.locator("#map").bounding_box()
        mx, my = box["x"] + box["width"] * 0.4, box["y"] + box["height"] * 0.5
        before = page.evaluate("() => ({...window.tableside.mapView.view})")
        cdp = ctx.new_cdp_session(page)

        def touch(kind, pts):
            cdp.send("Input.dispatchTouchEvent", {"type": kind, "touchPoints": [
                {"x": x, "y": y, "id": i} for i, (x, y) in enumerate(pts)]})

        touch("touchStart", [(mx - 40, my), (mx + 40, my)])
        for k in range(1, 9):
            touch("touchMove", [(mx - 40 - 10 * k, my), (mx + 40 + 10 * k, my)])
        touch("touchEnd", [])
        after = page.evaluate("() => ({...window.tableside.mapView.view})")
        assert after["scale"] / before["scale"] == pytest.approx(240 / 80, rel=0.05)  # fingers 80 px apart, then 240 px
        # The world point at the pinch midpoint stays put.
        wx_before = (mx - box["x"] - before["tx"]) / before["scale"]
        wx_after = (mx - box["x"] - after["tx"]) / after["scale"]
        assert wx_after == pytest.approx(wx_before, abs=0.05)
    finally:
        ctx.close()


def test_covariance_ellipse_and_waiter_words_in_the_browser(page, service):
    """The pure functions the map and the panels use, run in the browser itself, against numpy."""
    import numpy as np

    open_dashboard(page, service)
    rng = np.random.default_rng(7)
    covs = []
    for _ in range(60):
        a = rng.normal(size=(3, 3)) * rng.uniform(0.001, 0.5)
        covs.append((a @ a.T + np.eye(3) * 1e-8).reshape(-1).tolist())
    got = page.evaluate("""async (covs) => { const g = await import('/js/geometry.js');
        return covs.map(c => g.covEllipse(c)); }""", covs)
    for cov, e in zip(covs, got):
        c2 = np.array(cov).reshape(3, 3)[:2, :2]
        w, v = np.linalg.eigh(c2)
        k = -2 * math.log(0.05)
        assert e["rx"] == pytest.approx(math.sqrt(k * w[1]), rel=1e-6, abs=1e-9)
        assert e["ry"] == pytest.approx(math.sqrt(max(k * w[0], 0)), rel=1e-5, abs=1e-7)
        major = v[:, 1]
        # The ellipse's major axis is the eigenvector (up to sign) whenever the axes differ.
        if w[1] - w[0] > 1e-9 * max(w[1], 1e-12):
            assert abs(math.sin(e["angle"] - math.atan2(major[1], major[0]))) < 1e-5

    words = page.evaluate("""async () => { const w = await import('/js/words.js');
        const pose = (sx, mode) => ({x: 1, y: 2, yaw: 0, cov: [sx*sx, 0, 0, 0, sx*sx, 0, 0, 0, 0.01], mode});
        return {
          tight: w.describeState(pose(0.008, 'tracking')),
          loose: w.describeState(pose(0.3, 'tracking')),
          lost: w.describeState(pose(0.05, 'lost')),
          wheels: w.describeState(pose(0.05, 'odometry')),
          stale: w.describeState(pose(0.01, 'tracking'), {ageSec: 30}),
          none: w.describeState(null),
          mm: w.formatPlusMinus(0.004), cm: w.formatPlusMinus(0.0196),
        }; }""")
    # 95 % bound of sigma 8 mm is 2.45 * 8 = 19.6 mm -> "±2 cm".
    assert words["tight"]["headline"] == "Knows where it is (±2 cm)" and words["tight"]["level"] == "good"
    assert words["loose"]["level"] in ("warn", "lost") and "±73 cm" in words["loose"]["headline"]
    assert words["lost"]["headline"] == "Searching for table signs"
    assert words["wheels"]["headline"].startswith("Going by its wheels")
    assert words["stale"]["level"] == "stale" and "30 s" in words["stale"]["headline"]
    assert words["none"]["headline"] == "Not located yet"
    assert words["mm"] == "±4 mm" and words["cm"] == "±2 cm"


# -- editing -----------------------------------------------------------------------------------
def start_editing(page, service, who="ed"):
    open_dashboard(page, service)
    login(page, who, service.tokens[who])
    page.click("#edit-toggle")
    page.wait_for_selector("#edit-tools:not([hidden])")
    wait_for_settled_view(page)  # the edit tools shrink the map; page coordinates are taken after its re-fit


def save_and_wait(page) -> str:
    # Forget the previous message so an old "Saved" is not mistaken for this save's answer.
    page.evaluate("() => { document.querySelector('#banner-title').textContent = ''; }")
    assert page.is_enabled("#save"), "nothing to save: the edit did not reach the draft"
    page.click("#save")
    page.wait_for_function("() => /Saved as version|Not saved/.test(document.querySelector('#banner-title').textContent)",
                           timeout=30000)
    wait_for_settled_view(page)  # the next step's page coordinates must be those of the settled map
    return page.text_content("#banner-title")


def test_drag_a_table_is_stored_and_survives_a_reload(page, service, artifacts_dir):
    m = active_map(service)
    t = m["tables"][0]
    target = free_spot(m)
    start_editing(page, service)
    start = element_centre(page, f"#map .table[data-number='{t['number']}'] .table-top")
    drag(page, start, world_to_client(page, *target), steps=20)
    page.wait_for_selector("#draft-status:has-text('Unsaved')")
    page.screenshot(path=str(artifacts_dir / "dashboard-editing.png"))
    title = save_and_wait(page)
    assert title.startswith("Saved as version"), f"{title}: {page.text_content('#banner')}"

    status, headers, stored = service.request("GET", f"/api/tables/{t['number']}")
    assert status == 200
    tol = 3 / float(page.get_attribute("#map", "data-scale")) + 0.01  # a few pixels of drag rounding
    assert stored["x"] == pytest.approx(target[0], abs=tol) and stored["y"] == pytest.approx(target[1], abs=tol)
    new = active_map(service)
    assert new["version"] > m["version"]
    # Nothing else was touched by the drag.
    others = {x["number"]: x for x in new["tables"] if x["number"] != t["number"]}
    assert others == {x["number"]: x for x in m["tables"] if x["number"] != t["number"]}

    page.reload()
    page.wait_for_selector("body[data-ready='1']")
    cx, cy = element_centre(page, f"#map .table[data-number='{t['number']}'] .table-top")
    ex, ey = world_to_client(page, stored["x"], stored["y"])
    assert abs(cx - ex) < 1.5 and abs(cy - ey) < 1.5


def test_add_renumber_turn_then_delete_with_undo(page, service):
    m = active_map(service)
    spot = free_spot(m)
    start_editing(page, service)
    page.click("button[data-tool='add-table']")
    page.mouse.click(*world_to_client(page, *spot))
    form = page.locator("#selection-form form")
    form.wait_for()
    used = {t["number"] for t in m["tables"]}
    number = max(used) + 30
    form.locator("input[name=number]").fill(str(number))
    form.locator("input[name=sign_yaw]").fill("90")
    form.locator("input[name=sign_height]").fill("1.3")
    form.locator("button[type=submit]").click()
    page.wait_for_selector(f"#map .table[data-number='{number}']")
    title = save_and_wait(page)
    assert title.startswith("Saved"), page.text_content("#banner")
    status, _, t = service.request("GET", f"/api/tables/{number}")
    assert status == 200, t
    assert t["sign_yaw"] == pytest.approx(math.pi / 2, abs=1e-3) and t["sign_height"] == pytest.approx(1.3)
    assert t["x"] == pytest.approx(spot[0], abs=0.05) and t["y"] == pytest.approx(spot[1], abs=0.05)

    # Turn it by dragging its round handle to the south-east of the table: the sign faces -45°.
    page.click(f"#map .table[data-number='{number}'] .table-top")
    handle = element_centre(page, f"#map .turn-handle[data-number='{number}']")
    drag(page, handle, world_to_client(page, t["x"] + 0.6, t["y"] - 0.6), steps=15)
    assert save_and_wait(page).startswith("Saved"), page.text_content("#banner")
    assert service.request("GET", f"/api/tables/{number}")[2]["sign_yaw"] == pytest.approx(-math.pi / 4, abs=0.03)

    # Renumbering onto a table that exists is refused with a reason, and changes nothing.
    page.click(f"#map .table[data-number='{number}'] .table-top")
    taken = m["tables"][0]["number"]
    page.locator("#selection-form input[name=number]").fill(str(taken))
    page.locator("#selection-form button[type=submit]").click()
    assert f"Table {taken} already exists" in page.text_content("#banner-title")
    assert page.locator(f"#map .table[data-number='{number}']").count() == 1

    # Select it, delete it, undo: it is back; delete again and save: gone from the server.
    page.click(f"#map .table[data-number='{number}'] .table-top")
    page.click("#selection-form button.danger")
    assert page.locator(f"#map .table[data-number='{number}']").count() == 0
    page.click("#undo")
    page.wait_for_selector(f"#map .table[data-number='{number}']")
    page.click(f"#map .table[data-number='{number}'] .table-top")
    page.keyboard.press("Delete")
    assert page.locator(f"#map .table[data-number='{number}']").count() == 0
    assert save_and_wait(page).startswith("Saved")
    assert service.request("GET", f"/api/tables/{number}")[0] == 404


def test_backspace_after_apply_does_not_delete_the_table(page, service):
    # Pressing Apply leaves the focus on the button; a Backspace then (to correct a field, say)
    # deleted the selected table. Delete and Backspace now act only with the map focused.
    m = active_map(service)
    t = m["tables"][0]
    start_editing(page, service)
    page.click(f"#map .table[data-number='{t['number']}'] .table-top")
    form = page.locator("#selection-form form")
    form.wait_for()
    form.locator("input[name=radius]").fill(f"{t['radius'] + 0.05:.2f}")
    form.locator("button[type=submit]").click()
    page.keyboard.press("Backspace")
    assert page.locator(f"#map .table[data-number='{t['number']}']").count() == 1, "Backspace on the Apply button deleted the table"
    # With the map focused (a click on it), Delete still deletes the selected table.
    page.click(f"#map .table[data-number='{t['number']}'] .table-top")
    page.keyboard.press("Delete")
    assert page.locator(f"#map .table[data-number='{t['number']}']").count() == 0


def test_a_click_that_moves_nothing_keeps_redo(page, service):
    # Undo, then a click on a table to look at it, then Redo: the click changed nothing, so the
    # undone step is still there (before, any press on a table cleared Redo).
    m = active_map(service)
    t = m["tables"][0]
    target = free_spot(m)
    start_editing(page, service)
    table = f"#map .table[data-number='{t['number']}'] .table-top"
    drag(page, element_centre(page, table), world_to_client(page, *target), steps=10)
    page.wait_for_selector("#draft-status:has-text('Unsaved')")
    page.click("#undo")
    assert page.is_enabled("#redo")
    page.click(table)   # select it: a press and release on the spot
    assert page.is_enabled("#redo"), "a click that moved nothing cleared Redo"
    page.click("#redo")
    centre = element_centre(page, table)
    back = world_to_client(page, *target)
    assert math.hypot(centre[0] - back[0], centre[1] - back[1]) < 6, (centre, back)


def test_overlapping_tables_are_refused_before_saving_and_nothing_is_stored(page, service, artifacts_dir):
    m = active_map(service)
    a, b = m["tables"][0], m["tables"][1]
    start_editing(page, service)
    drag(page, element_centre(page, f"#map .table[data-number='{a['number']}'] .table-top"),
         world_to_client(page, b["x"] + 0.05, b["y"]), steps=15)
    page.wait_for_selector("#draft-problems li", timeout=30000)
    assert page.locator("#map .problem-ring").count() >= 1
    problems = page.text_content("#draft-problems")
    assert str(a["number"]) in problems or str(b["number"]) in problems
    title = save_and_wait(page)
    assert title.startswith("Not saved")
    page.screenshot(path=str(artifacts_dir / "dashboard-validation.png"))
    assert active_map(service)["version"] == m["version"], "a refused edit must not make a version"
    # Undo brings the table back and the problem goes away.
    page.click("#undo")
    page.wait_for_function("() => document.querySelectorAll('#draft-problems li').length === 0", timeout=30000)


def test_a_robot_driving_over_a_table_does_not_take_the_editors_drag(page, service):
    # The simulated robot drives through the aisles, where an earlier test had moved table 1: its
    # disc over the table took the editor's press, the drag panned the map and the table stayed put
    # (the overlapping-tables test above failed whenever the robot passed, 36-39 s after start).
    # A robot is put on the table from the page here, so the test does not wait for that moment.
    m = active_map(service)
    a, b = m["tables"][0], m["tables"][1]
    start_editing(page, service)
    page.evaluate("([x, y]) => window.tableside.mapView.updateRobot('robot-over-table', {x, y, yaw: 0}, 'good')",
                  [a["x"], a["y"]])
    start = element_centre(page, f"#map .table[data-number='{a['number']}'] .table-top")
    # The robot is really on top there (outside editing, a press on it would take it) …
    page.evaluate("() => document.body.classList.remove('editing')")
    assert page.evaluate("([x, y]) => !!document.elementFromPoint(x, y).closest('.robot')", list(start))
    page.evaluate("() => document.body.classList.add('editing')")
    # … and while editing, the press goes through it to the table.
    assert page.evaluate("([x, y]) => !!document.elementFromPoint(x, y).closest('.table')", list(start))
    drag(page, start, world_to_client(page, b["x"] + 0.05, b["y"]), steps=15)
    page.wait_for_selector("#draft-problems li", timeout=30000)


def test_a_late_check_of_an_undone_edit_does_not_circle_problems_that_are_gone(page, service):
    # The editor checks the draft on the server after each change. Answers can arrive out of
    # order: here the check of an overlap arrives after the undo's check said the map is fine.
    # Before, that stale answer was shown, circling a problem that no longer existed.
    count_check_answers(page)
    held = hold_first_check(page)
    m = active_map(service)
    a, b = m["tables"][0], m["tables"][1]
    start_editing(page, service)
    drag(page, element_centre(page, f"#map .table[data-number='{a['number']}'] .table-top"),
         world_to_client(page, b["x"] + 0.05, b["y"]), steps=15)
    page.wait_for_function("() => document.querySelector('#undo') && !document.querySelector('#undo').disabled")
    deadline = time.monotonic() + 30
    while not held:  # the overlap's check has been sent (and is held back)
        assert time.monotonic() < deadline, "the editor never checked the dragged map"
        page.wait_for_timeout(50)
    page.click("#undo")
    page.wait_for_function("() => window.__validated >= 1", timeout=30000)  # the undo's check: fine
    route = held[0]
    response = route.fetch()  # the held request's body is the overlapping draft
    assert response.json()["problems"], "the held check should have found the overlap"
    route.fulfill(response=response)
    page.wait_for_function("() => window.__validated >= 2", timeout=30000)
    page.evaluate("() => new Promise(r => requestAnimationFrame(() => requestAnimationFrame(r)))")
    assert page.locator("#draft-problems li").count() == 0, page.text_content("#draft-problems")
    assert page.locator("#map .problem-ring").count() == 0


def test_the_editor_links_print_sheets_that_hold_every_table(page, service):
    # Regression: the one "print all" link asked for all 14 demo signs on one sheet, which the
    # server refuses (two 0.30 m signs fit an A2 page at 300 dpi).
    import urllib.parse
    m = active_map(service)
    start_editing(page, service)
    page.wait_for_selector("#sign-sheets a", timeout=30000)
    hrefs = page.eval_on_selector_all("#sign-sheets a", "els => els.map(a => a.getAttribute('href'))")
    tables = [int(n) for h in hrefs
              for n in urllib.parse.parse_qs(urllib.parse.urlparse(h).query)["tables"][0].split(",")]
    assert sorted(tables) == sorted(t["number"] for t in m["tables"])
    assert len(hrefs) > 1 and all(h.startswith("/api/signs/sheet.png?") for h in hrefs)


def edit_first_table(page, service):
    """Log in as an editor, start editing and open the first table's form: (table, form)."""
    t = active_map(service)["tables"][0]
    start_editing(page, service)
    page.click(f"#map .table[data-number='{t['number']}'] .table-top")
    form = page.locator("#selection-form form")
    form.wait_for()
    return t, form


def test_a_blank_field_is_refused_not_taken_as_zero_and_an_untouched_angle_keeps_its_radians(page, service):
    # A tester cleared a tag's x and y, pressed Apply and Save: the tag was stored at (0, 0).
    t, form = edit_first_table(page, service)
    form.locator("input[name=x]").fill("")
    form.locator("button[type=submit]").click()
    page.wait_for_function("() => /not a number/.test(document.querySelector('#banner-title').textContent)")
    draft = page.evaluate(f"() => window.tableside.state.draft.table({t['number']})")
    assert draft["x"] == pytest.approx(t["x"])
    # Only the radius changed: the sign keeps its direction to the radian, not to the whole degree.
    form.locator("input[name=x]").fill(str(t["x"]))
    form.locator("input[name=radius]").fill(str(round(t["radius"] + 0.01, 2)))
    form.locator("button[type=submit]").click()
    page.wait_for_function(f"() => window.tableside.state.draft.table({t['number']}).radius !== {t['radius']}")
    assert page.evaluate(f"() => window.tableside.state.draft.table({t['number']}).sign_yaw") == t["sign_yaw"]


def test_a_session_ended_mid_edit_offers_the_login_and_keeps_the_draft(page, service):
    # A tester logged out in a second tab: the first still showed the editor, its save said
    # "Log in (top right)" with no login button, and logging out threw the draft away.
    t, form = edit_first_table(page, service)
    form.locator("input[name=radius]").fill(str(round(t["radius"] + 0.03, 2)))
    form.locator("button[type=submit]").click()
    page.evaluate("() => fetch('/api/auth/logout', { method: 'POST' })")       # the other tab
    page.click("#save")
    page.wait_for_selector("#login-dialog[open]", timeout=30000)
    assert "no longer logged in" in page.text_content("#banner-title")
    assert page.evaluate("() => window.tableside.state.draft.dirty") is True
    page.fill("#login-dialog input[name=name]", "ed")
    page.fill("#login-dialog input[name=token]", service.tokens["ed"])
    page.click("#login-dialog button[value=login]")
    page.wait_for_selector("#logout-button:not([hidden])", timeout=30000)
    assert save_and_wait(page).startswith("Saved"), page.text_content("#banner")
    saved = next(x for x in active_map(service)["tables"] if x["number"] == t["number"])
    assert saved["radius"] == pytest.approx(t["radius"] + 0.03)


def test_the_pantry_form_follows_undo_and_takes_millimetres(page, service):
    # A tester: after Undo the form still showed the undone x, and the next Apply put it back; and a
    # pantry stored at 5.005 m could not be applied at all (the browser's step="0.01" refused it).
    m = active_map(service)
    p = m["pantry"]
    start_editing(page, service)
    page.click("#pantry-details summary")
    pf = page.locator("#pantry-form")
    pf.locator("input[name=x]").fill(f"{p['x'] + 0.005:.3f}")
    pf.locator("button").click()
    page.wait_for_function(f"() => Math.abs(window.tableside.state.draft.map.pantry.x - {p['x'] + 0.005}) < 1e-9")
    page.click("#undo")
    page.wait_for_function(f"() => window.tableside.state.draft.map.pantry.x === {p['x']}")
    assert float(pf.locator("input[name=x]").input_value()) == pytest.approx(p["x"])
    pf.locator("input[name=width]").fill(f"{p['width'] + 0.1:.2f}")
    pf.locator("button").click()
    page.wait_for_function(f"() => Math.abs(window.tableside.state.draft.map.pantry.width - {p['width'] + 0.1}) < 1e-9")
    pantry = page.evaluate("() => window.tableside.state.draft.map.pantry")
    assert pantry["x"] == pytest.approx(p["x"]) and pantry["yaw"] == p["yaw"]


def test_carrying_changes_over_names_a_table_the_other_editor_deleted(page, service):
    # A tester edited table 9 while someone else deleted it: "Put my changes on their map" brought it
    # back without a word. It is now named among the things both changed.
    open_dashboard(page, service)
    both = page.evaluate("""async () => {
        const { MapDraft } = await import('/js/editor.js');
        const base = { version: 1, tables: [{ number: 9, x: 1, y: 1, radius: 0.4, sign_height: 1.3, sign_yaw: 0 },
                                            { number: 10, x: 3, y: 1, radius: 0.4, sign_height: 1.3, sign_yaw: 0 }],
                       tags: [], pantry: null };
        const d = new MapDraft(base);
        d.updateTable(9, { radius: 0.5 });
        d.updateTable(10, { radius: 0.5 });
        const theirs = { ...base, version: 2, tables: [base.tables[1]] };   // they deleted table 9
        return d.rebase(theirs).conflicts;
    }""")
    assert len(both) == 1 and both[0].startswith("table 9: they removed it"), both


def test_a_concurrent_edit_is_a_conflict_that_says_what_to_do(page, service, artifacts_dir):
    m = active_map(service)
    t, other = m["tables"][2], m["tables"][3]
    start_editing(page, service)
    page.click(f"#map .table[data-number='{t['number']}'] .table-top")
    page.locator("#selection-form input[name=radius]").fill(str(round(t["radius"] + 0.05, 2)))
    page.locator("#selection-form button[type=submit]").click()
    page.wait_for_selector("#draft-status:has-text('Unsaved')")
    # Someone else changes another table over REST while this editor has unsaved changes.
    status, _, _ = service.request("PATCH", f"/api/tables/{other['number']}", {"sign_height": 1.11},
                                   token=service.tokens["ed"], headers={"If-Match": f'"{m["version"]}"'})
    assert status == 200
    # The page hears of it over the WebSocket and warns before the editor even presses save.
    page.wait_for_function("() => /while you edit/.test(document.querySelector('#banner-title').textContent)",
                           timeout=30000)
    title = save_and_wait(page)
    text = page.text_content("#banner")
    assert title.startswith("Not saved")
    assert "someone else saved the map first" in text and "Put my changes on their map" in text
    page.screenshot(path=str(artifacts_dir / "dashboard-conflict.png"))
    now = active_map(service)
    mine = next(x for x in now["tables"] if x["number"] == t["number"])
    theirs = next(x for x in now["tables"] if x["number"] == other["number"])
    assert mine["radius"] == t["radius"], "the stale edit must not be applied"
    assert theirs["sign_height"] == pytest.approx(1.11), "the other edit must not be lost"

    # Carry the change over onto their version and save: both edits are kept.
    page.click("#rebase")
    page.wait_for_function("v => document.querySelector('#draft-version').textContent === String(v)", arg=now["version"])
    assert save_and_wait(page).startswith("Saved"), page.text_content("#banner")
    final = active_map(service)
    assert next(x for x in final["tables"] if x["number"] == t["number"])["radius"] == pytest.approx(t["radius"] + 0.05)
    assert next(x for x in final["tables"] if x["number"] == other["number"])["sign_height"] == pytest.approx(1.11)


def test_tags_one_by_one_and_the_pantry_grid(page, service):
    m = active_map(service)
    spot = free_spot(m)
    start_editing(page, service)
    page.click("button[data-tool='add-tag']")
    page.mouse.click(*world_to_client(page, *spot))
    form = page.locator("#selection-form form")
    form.wait_for()
    form.locator("input[name=uid]").fill("not-hex")
    form.locator("button[type=submit]").click()
    assert "hexadecimal" in page.text_content("#banner-title")
    form.locator("input[name=uid]").fill("0aBC1234")
    form.locator("button[type=submit]").click()
    assert save_and_wait(page).startswith("Saved"), page.text_content("#banner")
    status, _, tag = service.request("GET", "/api/tags/0ABC1234")
    assert status == 200 and tag["x"] == pytest.approx(spot[0], abs=0.05)
    # A tag can be dragged like a table (its target is finger-sized though the tag is 2.8 cm).
    target = (tag["x"] + 0.3, tag["y"] - 0.2)
    page.click("button[data-tool='select']")  # "Add tag" stays on to place many; "Move" drags
    drag(page, element_centre(page, "#map .tag[data-uid='0ABC1234'] rect"), world_to_client(page, *target))
    assert save_and_wait(page).startswith("Saved"), page.text_content("#banner")
    moved = service.request("GET", "/api/tags/0ABC1234")[2]
    assert moved["x"] == pytest.approx(target[0], abs=0.05) and moved["y"] == pytest.approx(target[1], abs=0.05)

    # The grid: a 3 x 2 patch at 5 cm in a free corner of the floor, as one new version.
    before = active_map(service)
    gx, gy = free_spot(before, avoid=[spot])
    page.click("#pantry-details summary")
    grid = page.locator("#grid-form")
    for name, value in (("x0", gx), ("y0", gy), ("x1", gx + 0.10), ("y1", gy + 0.05), ("spacing", 5)):
        grid.locator(f"input[name={name}]").fill(f"{value:.3f}")
    # Too dense first: the preview says what the server would refuse, rather than "0 tags".
    grid.locator("input[name=x1]").fill(f"{gx + 2.0:.3f}")
    grid.locator("input[name=y1]").fill(f"{gy + 2.0:.3f}")
    grid.locator("input[name=spacing]").fill("2")   # closer than a tag's side (2.8 cm): refused as such
    page.click("#grid-preview")
    assert "2.0 cm is not allowed" in page.text_content("#banner-title"), page.text_content("#banner")
    grid.locator("input[name=spacing]").fill("3")
    page.click("#grid-preview")
    assert "more than 2000" in page.text_content("#banner-title"), page.text_content("#banner")
    assert page.locator("#map .preview-tag").count() == 0
    grid.locator("input[name=x1]").fill(f"{gx + 0.10:.3f}")
    grid.locator("input[name=y1]").fill(f"{gy + 0.05:.3f}")
    grid.locator("input[name=spacing]").fill("5")
    page.click("#grid-preview")
    assert page.locator("#map .preview-tag").count() == 6
    grid.locator("button.primary").click()
    page.wait_for_function("() => /Tag grid/.test(document.querySelector('#banner-title').textContent)", timeout=30000)
    assert "added" in page.text_content("#banner-title"), page.text_content("#banner")
    after = active_map(service)
    assert after["version"] == before["version"] + 1
    assert len(after["tags"]) == len(before["tags"]) + 6


def test_history_shows_the_diff_and_rolls_back(page, service, artifacts_dir):
    before = active_map(service)
    t = before["tables"][-1]
    status, _, _ = service.request("PATCH", f"/api/tables/{t['number']}", {"sign_yaw": round(t["sign_yaw"] + 0.5, 4)},
                                   token=service.tokens["ed"], headers={"If-Match": f'"{before["version"]}"'})
    assert status == 200
    open_dashboard(page, service)
    login(page, "ed", service.tokens["ed"])
    page.click(".tabs [data-tab=history]")
    row = page.locator(f"#versions tbody tr[data-version='{before['version']}']")
    row.click()
    page.wait_for_selector("#diff li")
    diff = page.text_content("#diff")
    assert f"change table {t['number']}" in diff and "sign direction" in diff
    # The old version is drawn beside the diff, with the changed table ringed.
    page.wait_for_selector("#preview-map .change-ring")
    assert page.locator("#preview-map .table").count() == len(before["tables"])
    ring = page.locator("#preview-map .change-ring").first.bounding_box()
    table = page.locator(f"#preview-map .table[data-number='{t['number']}'] .table-top").bounding_box()
    assert abs((ring["x"] + ring["width"] / 2) - (table["x"] + table["width"] / 2)) < 2
    page.screenshot(path=str(artifacts_dir / "dashboard-history.png"))
    page.click("#activate")
    page.wait_for_function("() => /is active again/.test(document.querySelector('#banner-title').textContent)")
    now = active_map(service)
    assert now["version"] > before["version"] + 1
    back = next(x for x in now["tables"] if x["number"] == t["number"])
    assert back["sign_yaw"] == pytest.approx(t["sign_yaw"])


# -- roles ---------------------------------------------------------------------------------------
def test_a_viewer_sees_no_editing_controls_and_the_server_refuses_anyway(page, service, artifacts_dir):
    m = active_map(service)
    open_dashboard(page, service)
    assert not page.is_visible("#edit-toggle"), "not logged in: no editing"
    login(page, "vera", service.tokens["vera"])
    assert page.text_content("#who").startswith("vera (viewer)")
    for sel in ("#edit-toggle", "#edit-tools", "#editor-panel", ".set-pose"):
        assert not page.is_visible(sel), f"{sel} must be hidden from a viewer"
    page.click(".tabs [data-tab=history]")
    page.locator("#versions tbody tr").first.click()
    assert not page.is_visible("#activate")
    page.screenshot(path=str(artifacts_dir / "dashboard-viewer.png"))
    # Forcing the request from the viewer's logged-in page: refused, nothing stored.
    spot = free_spot(m)
    status = page.evaluate("""async ([x, y, v]) => (await fetch('/api/tables', {method: 'POST',
        headers: {'Content-Type': 'application/json', 'If-Match': `"${v}"`},
        body: JSON.stringify({number: 777, x, y, radius: 0.4, sign_height: 1.2, sign_yaw: 0})})).status""",
                           [spot[0], spot[1], m["version"]])
    assert status == 403
    status = page.evaluate("""async (v) => (await fetch('/api/map', {method: 'PUT',
        headers: {'Content-Type': 'application/json', 'If-Match': `"${v}"`}, body: JSON.stringify({tables: []})})).status""",
                           m["version"])
    assert status == 403
    assert active_map(service) == m


def test_a_wrong_token_says_so_and_logs_nobody_in(page, service):
    open_dashboard(page, service)
    page.click("#login-button")
    page.fill("#login-dialog input[name=name]", "ed")
    page.fill("#login-dialog input[name=token]", "not-the-token")
    page.click("#login-dialog button[value=login]")
    page.wait_for_function("() => document.querySelector('#login-error').textContent.length > 0")
    assert "do not match" in page.text_content("#login-error")
    assert page.get_attribute("body", "data-role") == "none"


# -- robots and the 3D view (need the ENGINE's simulated fleet and the SERVICE's viser scene) ------
def running_robots(service) -> list[dict]:
    return [r for r in service.get("/api/robots") if r.get("mode") != "offline"]


def test_robot_markers_move_and_panels_explain(page, service, artifacts_dir):
    robots = running_robots(service)
    if not robots:
        pytest.skip(f"no simulated robots are running in this build: {service.get('/api/health').get('problems')}")
    open_dashboard(page, service)
    login(page, "ed", service.tokens["ed"])
    rid = robots[0]["id"]
    card = page.locator(f".robot-card[data-robot='{rid}']")
    card.wait_for()
    sel = f"#map .robot[data-robot='{rid}']"
    if service.request("GET", f"/api/robots/{rid}/pose")[0] != 200:
        # Not localized yet (it starts lost): an editor tells it where it is, through its panel.
        headline = card.locator(".headline").text_content()
        assert any(w in headline for w in ("Searching", "Starting", "Not located yet")), headline
        x, y = free_spot(active_map(service))
        card.locator(".set-pose summary").click()
        form = card.locator(".set-pose form")
        form.locator("input[name=x]").fill(str(x))
        form.locator("input[name=y]").fill(str(y))
        form.locator("input[name=yaw]").fill("90")
        form.locator("button.primary").click()
        page.wait_for_function("() => /position set/.test(document.querySelector('#banner-title').textContent)",
                               timeout=30000)
    page.wait_for_selector(f"{sel}[data-x]", timeout=40000)

    def pos():
        return float(page.get_attribute(sel, "data-x")), float(page.get_attribute(sel, "data-y"))

    p0 = pos()
    # It may be turning on the spot or waiting at a table (a few seconds): allow for a whole stop.
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline and math.hypot(pos()[0] - p0[0], pos()[1] - p0[1]) < 0.05:
        page.wait_for_timeout(250)
    assert math.hypot(pos()[0] - p0[0], pos()[1] - p0[1]) >= 0.05, "the robot marker should move"
    # The marker is where the service says the robot is (it keeps moving: allow a little travel).
    # Measured until they agree within a deadline: the page's marker trails the REST answer by the
    # stream's latency, which a loaded machine stretches.
    deadline = time.monotonic() + 15
    while True:
        status, _, rest = service.request("GET", f"/api/robots/{rid}/pose")
        apart = math.hypot(rest["x"] - pos()[0], rest["y"] - pos()[1]) if status == 200 else math.inf
        if apart < 1.0 or time.monotonic() > deadline:
            break
        page.wait_for_timeout(200)
    assert apart < 1.0, (status, rest, pos())
    headline = card.locator(".headline").text_content()
    assert any(w in headline for w in ("Knows", "Searching", "Going by", "Not sure", "Lost", "Exactly", "Working"))
    assert page.locator(f"{sel} .cov").get_attribute("visibility") == "visible"
    assert len(page.get_attribute(f"#map .trail[data-robot='{rid}']", "points").split()) >= 2
    # Device health and the estimator's reasons are listed.
    page.wait_for_function("rid => document.querySelector(`.robot-card[data-robot='${rid}'] .devices li`) !== null", arg=rid)
    assert "connected" in card.locator(".devices").text_content().lower()
    page.wait_for_function("rid => document.querySelector(`.robot-card[data-robot='${rid}'] .diag`).textContent.length > 0", arg=rid)
    # The camera view: the picture when the service has one, otherwise a message saying why not.
    if service.request("GET", f"/api/robots/{rid}/camera.jpg")[0] == 200:
        page.wait_for_function("rid => Number(document.querySelector(`.robot-card[data-robot='${rid}'] img.camera`).dataset.loaded || 0) > 0",
                               arg=rid, timeout=20000)
    else:
        page.wait_for_function("rid => /No picture: .+/.test(document.querySelector(`.robot-card[data-robot='${rid}'] .img-msg`).textContent)",
                               arg=rid, timeout=20000)
    page.evaluate("() => { document.querySelector('#banner').hidden = true; document.querySelector('.side').scrollTop = 0; }")
    page.screenshot(path=str(artifacts_dir / "dashboard-robots.png"))


def test_a_camera_that_is_down_is_asked_less_and_less_often_and_its_picture_comes_back(page, service):
    rid = service.get("/api/robots")[0]["id"]
    asked = []
    down = {"on": True}

    def camera(route):
        asked.append(time.monotonic())
        if down["on"]:
            route.fulfill(status=503, content_type="application/json", body='{"detail": "camera not connected"}')
        else:
            route.continue_()

    page.route("**/camera.jpg*", camera)
    open_dashboard(page, service)
    card = f".robot-card[data-robot='{rid}']"
    page.wait_for_function("sel => document.querySelector(sel + ' img.camera') !== null", arg=card)
    page.wait_for_timeout(9000)
    # Polled every second that would be 9 tries; backing off (2, 4, 8 s) it is at most 5, counting
    # the page's one question for the reason ("No picture: …").
    assert 2 <= len(asked) <= 5, [round(t - asked[0], 1) for t in asked]
    assert "No picture" in page.text_content(f"{card} .img-msg")
    down["on"] = False
    page.wait_for_function("sel => Number(document.querySelector(sel + ' img.camera').dataset.loaded || 0) > 0",
                           arg=card, timeout=15000)
    assert page.get_attribute(f"{card} img.camera", "data-failures") == "0"


def test_the_3d_view_loads_in_its_tab(page, service, artifacts_dir):
    status, _, viz = service.request("GET", "/api/viz")
    if status != 200:
        pytest.skip(f"the viser scene is not running in this build: {viz}")
    open_dashboard(page, service)
    page.click(".tabs [data-tab=viz]")
    frame_el = page.wait_for_selector("#viz-frame[src]")
    assert str(service.viz_port) in frame_el.get_attribute("src")
    frame = frame_el.content_frame()
    frame.wait_for_load_state("load", timeout=20000)
    # viser draws the scene in a WebGL canvas once its websocket is up.
    frame.wait_for_function("() => [...document.querySelectorAll('canvas')].some(c => c.width > 0 && c.height > 0)",
                            timeout=60000)
    page.wait_for_timeout(1500)
    page.screenshot(path=str(artifacts_dir / "dashboard-3d.png"))


def test_fixes_refusals_and_diffs_are_put_in_words(page, service):
    """The panel's and the history's sentences, from the shapes the engine and the service answer."""
    open_dashboard(page, service)
    out = page.evaluate("""async () => { const a = await import('/js/app.js');
        return {
          fix: a.describeFix({t: 10, source: 'landmark', signs: [{number: 4, score: 0.934}, {number: 8, score: 0.88}], residuals: [0.012, 0.021]}),
          tag: a.describeFix({t: 11, source: 'rfid', tags: [{uid: '04AB12', reader: 'middle'}]}),
          engineTag: a.describeFix({t: 11, source: 'rfid', uid: '04AB12', reader: 'left', x: 5.0, y: 7.05}),
          engineSigns: a.describeFix({t: 12, source: 'landmark', signs: [3, 7], x: 2.5, y: 1.25}),
          rej: a.describeRejection({t: 8, kind: 'landmark', reason: 'unknown_number', detail: 'read 31, not on the map'}, 12),
          gated: a.describeRejection({t: 8, kind: 'landmark', reason: 'gate', detail: 'signs [4, 8] d2=36.0 > 9.2'}, 10),
          gatedGyro: a.describeRejection({t: 8, kind: 'gyro', reason: 'gate', detail: 'd2=16.0'}, 10),
          fitted: a.describeFix({t: 12, source: 'landmark', signs: [3], d2: 2.25, x: 2.5, y: 1.25}),
          diff: a.diffLines({tables: {added: [{number: 20, x: 1, y: 2}], removed: [{number: 3}],
                                      changed: [{number: 5, fields: {sign_yaw: {from: 0, to: Math.PI / 2}, x: {from: 1.5, to: 2.25}}}]},
                             tags: {added: Array.from({length: 9}, (_, i) => ({uid: 'a' + i, x: 0, y: 0})), removed: [], changed: []},
                             pantry: null, walls: null}),
          words: a.sourceWords('rfid') + '|' + a.sourceWords('odometry') + '|' + a.sourceWords('something_new'),
        }; }""")
    assert out["fix"] == "table sign: table 4 (score 0.93), table 8 (score 0.88) · residuals 1.2 cm, 2.1 cm"
    assert out["tag"] == "floor tag: tags 04AB12 (middle)"
    assert out["engineTag"] == "floor tag: tag 04AB12 under the left reader · → (5.00, 7.05) m"
    assert out["engineSigns"] == "table sign: table 3, table 7 · → (2.50, 1.25) m"
    assert out["rej"] == "table sign: unknown number — read 31, not on the map (4 s ago)"
    # No "d2" jargon: the gate's distance is said as times the expected error.
    assert out["gated"] == ("table sign: did not agree with the estimate — signs [4, 8] off by 6.0× its "
                            "expected error (at most 3.0× is taken) (2 s ago)")
    assert "off by 4.0× its expected error" in out["gatedGyro"] and "d2" not in out["gatedGyro"]
    assert out["fitted"] == "table sign: table 3 · off by 1.5× its expected error · → (2.50, 1.25) m"
    assert out["diff"] == ["add table 20 at (1, 2) m", "remove table 3",
                           "change table 5 (sign direction 0° → 90°, x 1.50 m → 2.25 m)", "add 9 tags"]
    assert out["words"] == "floor tag|wheels|something new"
